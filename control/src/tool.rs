//! The tool between the FT300 and the skin (`[tool]`): today its compliant probe holder.
//!
//! # The holder (`[tool.holder]`)
//! Robotic ultrasound mounts the probe on a spring-loaded slide: a series spring of stiffness `k_h`
//! between the FT300 and the probe, along the probe axis `z_E`, with a travel limit `d_max`
//! (issue 20, requirement 8: on a rigid tool, a back jumping 10 mm toward the probe within 50 ms
//! presses 28 N within 4 ms, before the FT300's next sample). The probe is light next to the arm,
//! so the slide is quasi-static: its compression `d` carries the pressing force,
//! `f = k_h d` for `0 ≤ d < d_max`, and at `d = d_max` the slide is on its stop and the tool is
//! rigid again.
//!
//! - The plant ([`crate::sim`]) puts the probe face `d` behind where the arm's kinematics put it
//!   and solves `k_h d = f(d)` at every substep (see `sim::plant::holder`).
//! - The FT300 sits on the arm's side of the spring: it reads the spring's force.
//! - The controller knows the probe frame of the URDF (the slide at rest) and the configured
//!   `k_h`, `d_max`; it places the probe face at `d = clamp(f_meas / k_h, 0, d_max)` behind it
//!   ([`HolderConfig::deflection_m`]), from the force it measured, never from the plant.
//!
//! Absent, the tool is rigid, as before.

use crate::bounds::OutOfRange;

/// A compliant probe holder: a spring along the probe axis with a travel limit.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HolderConfig {
    /// The spring's stiffness `k_h`, N/mm.
    pub stiffness_n_per_mm: f64,
    /// The slide's travel `d_max`, mm: compressed this far, the holder is on its stop (rigid).
    pub travel_mm: f64,
}

impl HolderConfig {
    /// Stiffness within `[0.1, 50]` N/mm, travel within `[1, 40]` mm.
    pub fn validate(&self) -> Result<(), OutOfRange> {
        OutOfRange::check(
            "tool.holder",
            "stiffness_n_per_mm",
            self.stiffness_n_per_mm,
            0.1,
            50.0,
        )?;
        OutOfRange::check("tool.holder", "travel_mm", self.travel_mm, 1.0, 40.0)
    }

    pub fn stiffness_n_per_m(&self) -> f64 {
        self.stiffness_n_per_mm * 1e3
    }

    pub fn travel_m(&self) -> f64 {
        self.travel_mm * 1e-3
    }

    /// The spring's compression for a pressing force `f` (N), m: `clamp(f / k_h, 0, d_max)`. A
    /// non-finite force gives 0 (the controller faults on it anyway).
    pub fn deflection_m(&self, pressing_force_n: f64) -> f64 {
        if !pressing_force_n.is_finite() {
            return 0.0;
        }
        (pressing_force_n / self.stiffness_n_per_m()).clamp(0.0, self.travel_m())
    }
}

/// The `[tool]` table.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ToolConfig {
    /// The compliant holder; `None`: the probe is mounted rigidly.
    pub holder: Option<HolderConfig>,
}

/// Why a `[tool]` table was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ToolConfigError {
    #[error("[tool]: {0}")]
    Syntax(String),
    #[error(transparent)]
    Range(#[from] OutOfRange),
}

#[derive(Debug, Default, serde::Deserialize)]
struct FileWithTool {
    #[serde(default)]
    tool: Option<toml::Value>,
}

impl ToolConfig {
    /// Reads the `[tool]` table of a whole configuration file strictly (unknown fields refused,
    /// naming them; the rigid default when there is none) and validates it.
    pub fn from_config_file_str(text: &str) -> Result<Self, ToolConfigError> {
        let file: FileWithTool =
            toml::from_str(text).map_err(|e| ToolConfigError::Syntax(e.message().to_string()))?;
        let cfg: Self = match file.tool {
            None => Self::default(),
            Some(v) => {
                let t = toml::to_string(&v).map_err(|e| ToolConfigError::Syntax(e.to_string()))?;
                toml::from_str(&t).map_err(|e| ToolConfigError::Syntax(e.message().to_string()))?
            }
        };
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ToolConfigError> {
        if let Some(h) = &self.holder {
            h.validate()?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_holder_table_is_read_and_checked() {
        let rigid = ToolConfig::from_config_file_str("[controller]\nforce_max_n = 20.0\n")
            .expect("no [tool]");
        assert_eq!(rigid.holder, None);
        let c = ToolConfig::from_config_file_str(
            "[tool.holder]\nstiffness_n_per_mm = 1.5\ntravel_mm = 12.0\n",
        )
        .expect("valid");
        let h = c.holder.expect("holder");
        assert_eq!((h.stiffness_n_per_m(), h.travel_m()), (1500.0, 0.012));
        assert!((h.deflection_m(9.0) - 0.006).abs() < 1e-12);
        assert_eq!(h.deflection_m(30.0), 0.012);
        assert_eq!(h.deflection_m(-1.0), 0.0);
        for bad in [
            "[tool.holder]\nstiffness_n_per_mm = 0.0\ntravel_mm = 12.0\n",
            "[tool.holder]\nstiffness_n_per_mm = 1.5\ntravel_mm = -1.0\n",
            "[tool.holder]\nstiffness_n_per_mm = 1.5\n",
            "[tool.holder]\nstiffness_n_per_mm = 1.5\ntravel_mm = 12.0\nstroke_mm = 3.0\n",
            "[tool]\nspring = 1\n",
        ] {
            let e = ToolConfig::from_config_file_str(bad).expect_err(bad);
            assert!(e.to_string().contains("tool"), "{bad}: {e}");
        }
    }
}
