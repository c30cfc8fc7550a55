//! The embedded simulator backend: a plant the controller cannot tell from the real xArm 6 + FT300.
//!
//! [`Simulator`] implements [`Hardware`]: its arm is the [`Plant`] (a perturbed copy of the
//! controller's model with joint friction, the arm's internal torque / servo / manual controllers, and
//! the probe's contact with a [`Surface`]), its sensor the simulated [`Ft300`]. Physics advances inside
//! [`Arm::read`]: the plant integrates from its own time up to the loop time in fixed substeps, so
//! the loop's clock drives the simulation exactly as it would drive the real arm. Everything the cycle
//! needs is allocated by [`Simulator::new`]; `read` and `write` neither allocate nor panic.
//!
//! What a simulator can tell and hardware cannot (the probe pose, the true contact wrench) is
//! available as [`Hardware::truth`], for metrics and tests only.

pub mod contact;
pub mod ft300;
pub mod plant;

pub use contact::{
    ContactMaterial, ContactState, FlatBoard, NoSurface, ProbeContact, Surface, SurfaceQuery,
};
pub use ft300::{DistalTool, Ft300, Ft300Config};
pub use plant::{Plant, PlantConfig};

use crate::hardware::{Actuation, Arm, ForceSensor, Hand, Hardware, Truth};
use crate::model::{ModelError, RobotModel};
use crate::rng::Rng;
use nalgebra::Vector6;

/// Device error code the simulated arm returns for a command of the wrong kind for its actuation
/// (e.g. a torque command while in servo mode); the command is ignored.
pub const ERR_COMMAND_MISMATCH: u16 = 1;

/// Why a simulator could not be built.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("invalid simulator configuration: {field}: {reason}")]
    InvalidConfig { field: String, reason: String },
    #[error("cannot parse the simulator configuration: {0}")]
    Parse(String),
    #[error("{field}: the robot model has no link '{link}' with mass")]
    UnknownLink { field: String, link: String },
    #[error("{field}: the robot model has no frame '{frame}' on a moving body")]
    UnknownFrame { field: String, frame: String },
    #[error("{what}: expected {expected} joint value(s), got {got}")]
    JointCount {
        what: String,
        expected: usize,
        got: usize,
    },
    #[error("invalid initial state: {0}")]
    InitialState(String),
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// Probe-face contact settings (the material belongs to the [`Surface`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactConfig {
    /// The frame at the centre of the probe face, `z` into the patient.
    pub probe_frame: String,
    /// Size of the face, `[along probe x, along probe y]`, m (the Sonoptek probe's 80 × 15 mm).
    pub face_size_m: [f64; 2],
    /// Sample points of the face, `[along x, along y]`.
    pub face_grid: [usize; 2],
    /// Regularisation velocity `ε` of the tangential Coulomb friction, m/s (gel: about 2 mm/s).
    pub slip_velocity_m_per_s: f64,
}

impl Default for ContactConfig {
    fn default() -> Self {
        Self {
            probe_frame: "probe".into(),
            face_size_m: [0.080, 0.015],
            face_grid: [7, 3],
            slip_velocity_m_per_s: 0.002,
        }
    }
}

/// Everything about the simulated hardware, as read from the `[sim]` part of a configuration file.
/// Every field has a default; unknown fields are refused.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Integration substeps per millisecond (`h = 1 ms / substeps`). 1 integrates at 1 kHz.
    pub substeps_per_ms: u32,
    pub plant: PlantConfig,
    pub contact: ContactConfig,
    pub ft300: Ft300Config,
    /// The compliant probe holder between the FT300 and the probe: the file's `[tool.holder]`
    /// (one table for the plant and the controller, see [`crate::tool`]), set by whoever reads
    /// the file; `None`: a rigid tool.
    #[serde(skip)]
    pub holder: Option<crate::tool::HolderConfig>,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            substeps_per_ms: 4,
            plant: PlantConfig::default(),
            contact: ContactConfig::default(),
            ft300: Ft300Config::default(),
            holder: None,
        }
    }
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> SimError {
    SimError::InvalidConfig {
        field: field.into(),
        reason: reason.into(),
    }
}

/// `lo <= x <= hi` (or `<` at the open ends), finite.
fn check_range(field: &str, x: f64, lo: f64, hi: f64, open_lo: bool) -> Result<(), SimError> {
    let ok = x.is_finite() && x <= hi && if open_lo { x > lo } else { x >= lo };
    if ok {
        Ok(())
    } else {
        let lo_bracket = if open_lo { "(" } else { "[" };
        Err(invalid(
            field,
            format!("{x} is outside {lo_bracket}{lo}, {hi}]"),
        ))
    }
}

impl SimConfig {
    /// Parses a TOML document (the `[sim]` table's contents) and validates it.
    pub fn from_toml_str(text: &str) -> Result<Self, SimError> {
        let cfg: SimConfig = toml::from_str(text).map_err(|e| SimError::Parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every value's range; the error names the offending field. Joint-count and name checks
    /// need the robot model and happen in [`Simulator::new`].
    pub fn validate(&self) -> Result<(), SimError> {
        if !(1..=100).contains(&self.substeps_per_ms) {
            return Err(invalid(
                "substeps_per_ms",
                format!("{} is outside [1, 100]", self.substeps_per_ms),
            ));
        }
        if let Some(h) = &self.holder {
            h.validate()
                .map_err(|e| invalid(format!("{}.{}", e.table, e.field), e.to_string()))?;
        }
        let p = &self.plant;
        check_range(
            "plant.payload_mass_scale",
            p.payload_mass_scale,
            0.0,
            10.0,
            true,
        )?;
        check_range("plant.arm_mass_spread", p.arm_mass_spread, 0.0, 0.9, false)?;
        for (name, v) in [
            (
                "plant.viscous_friction_n_m_s_per_rad",
                &p.viscous_friction_n_m_s_per_rad,
            ),
            ("plant.coulomb_friction_n_m", &p.coulomb_friction_n_m),
        ] {
            for (i, &x) in v.iter().enumerate() {
                check_range(&format!("{name}[{i}]"), x, 0.0, 1e3, false)?;
            }
        }
        check_range(
            "plant.coulomb_velocity_rad_per_s",
            p.coulomb_velocity_rad_per_s,
            0.0,
            1.0,
            true,
        )?;
        check_range(
            "plant.servo_bandwidth_hz",
            p.servo_bandwidth_hz,
            0.0,
            200.0,
            true,
        )?;
        check_range(
            "plant.servo_damping_ratio",
            p.servo_damping_ratio,
            0.0,
            10.0,
            true,
        )?;
        check_range(
            "plant.servo_min_inertia_kg_m2",
            p.servo_min_inertia_kg_m2,
            0.0,
            10.0,
            false,
        )?;
        check_range(
            "plant.servo_integral_time_s",
            p.servo_integral_time_s,
            0.0,
            100.0,
            false,
        )?;
        // PID with a critically damped PD: the integral is stable for T_i > 1/(2 ζ ω); ask for twice that.
        let omega = 2.0 * std::f64::consts::PI * p.servo_bandwidth_hz;
        let t_i_min = 1.0 / (p.servo_damping_ratio * omega);
        if p.servo_integral_time_s != 0.0 && p.servo_integral_time_s < t_i_min {
            return Err(invalid(
                "plant.servo_integral_time_s",
                format!(
                    "{} s is too short for a {} Hz servo (0 or at least {t_i_min:.4} s)",
                    p.servo_integral_time_s, p.servo_bandwidth_hz
                ),
            ));
        }
        check_range("plant.servo_latency_s", p.servo_latency_s, 0.0, 1.0, false)?;
        check_range(
            "plant.manual_friction_compensation",
            p.manual_friction_compensation,
            0.0,
            1.0,
            false,
        )?;
        let c = &self.contact;
        if c.probe_frame.is_empty() {
            return Err(invalid("contact.probe_frame", "must name a frame"));
        }
        check_range("contact.face_size_m[0]", c.face_size_m[0], 0.0, 1.0, true)?;
        check_range("contact.face_size_m[1]", c.face_size_m[1], 0.0, 1.0, true)?;
        for (i, &g) in c.face_grid.iter().enumerate() {
            if !(1..=64).contains(&g) {
                return Err(invalid(
                    format!("contact.face_grid[{i}]"),
                    format!("{g} is outside [1, 64]"),
                ));
            }
        }
        check_range(
            "contact.slip_velocity_m_per_s",
            c.slip_velocity_m_per_s,
            0.0,
            1.0,
            true,
        )?;
        let f = &self.ft300;
        if f.sensor_frame.is_empty() {
            return Err(invalid("ft300.sensor_frame", "must name a frame"));
        }
        check_range(
            "ft300.sample_rate_hz",
            f.sample_rate_hz,
            0.0,
            10_000.0,
            true,
        )?;
        check_range("ft300.force_noise_n", f.force_noise_n, 0.0, 100.0, false)?;
        check_range(
            "ft300.torque_noise_n_m",
            f.torque_noise_n_m,
            0.0,
            10.0,
            false,
        )?;
        check_range(
            "ft300.force_bias_max_n",
            f.force_bias_max_n,
            0.0,
            300.0,
            false,
        )?;
        check_range(
            "ft300.torque_bias_max_n_m",
            f.torque_bias_max_n_m,
            0.0,
            30.0,
            false,
        )?;
        check_range(
            "ft300.force_resolution_n",
            f.force_resolution_n,
            0.0,
            1.0,
            true,
        )?;
        check_range(
            "ft300.torque_resolution_n_m",
            f.torque_resolution_n_m,
            0.0,
            1.0,
            true,
        )?;
        Ok(())
    }
}

/// The simulated xArm 6 with its FT300 and probe: a [`Hardware`] backend.
#[derive(Debug)]
pub struct Simulator {
    plant: Plant,
}

impl Simulator {
    /// Builds a simulator whose plant is the controller's `model` perturbed as `cfg` says (the draws
    /// from `seed`), at rest at `q0`, with `actuation` active and the probe facing `surface`.
    pub fn new(
        model: &RobotModel,
        cfg: &SimConfig,
        surface: Box<dyn Surface>,
        q0: &[f64],
        actuation: Actuation,
        seed: u64,
    ) -> Result<Self, SimError> {
        let rng = Rng::new(seed);
        Ok(Self {
            plant: Plant::new(model, cfg, surface, q0, actuation, &rng)?,
        })
    }

    /// The plant: state, gains, contact and sensor internals.
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The plant's perturbed robot model (not the controller's).
    pub fn plant_model(&self) -> &RobotModel {
        self.plant.model()
    }

    /// The mass scale of each perturbed link, `(link, scale)`.
    pub fn mass_scales(&self) -> &[(String, f64)] {
        self.plant.mass_scales()
    }

    /// Replaces the surface the probe touches. Not real-time.
    pub fn set_surface(&mut self, surface: Box<dyn Surface>) {
        self.plant.set_surface(surface);
    }

    /// The wrench a hand applies at the probe (see [`Plant::set_hand_wrench`]).
    pub fn set_hand_wrench(&mut self, wrench: Vector6<f64>) {
        self.plant.set_hand_wrench(wrench);
    }

    /// Where the hand holds (see [`Plant::set_hand_above_sensor`]).
    pub fn set_hand_above_sensor(&mut self, above: bool) {
        self.plant.set_hand_above_sensor(above);
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.plant.time_s()
    }

    /// The simulated FT300 (its bias, its latest noise-free sample).
    pub fn ft300(&self) -> &Ft300 {
        self.plant.ft300()
    }
}

impl Hardware for Simulator {
    fn arm(&mut self) -> &mut dyn Arm {
        &mut self.plant
    }

    fn sensor(&mut self) -> &mut dyn ForceSensor {
        self.plant.ft300_mut()
    }

    fn truth(&self) -> Option<Truth> {
        Some(self.plant.truth())
    }

    fn disturb(&mut self, d: &crate::hardware::Disturbance) -> bool {
        match *d {
            crate::hardware::Disturbance::SurfaceMove { shift, duration_s } => {
                self.plant.move_surface(shift, duration_s)
            }
        }
        true
    }

    fn hand(&mut self) -> Option<&mut dyn Hand> {
        Some(self)
    }
}

impl Hand for Simulator {
    fn set_wrench(&mut self, wrench: Vector6<f64>) {
        self.plant.set_hand_wrench(wrench);
    }

    fn hold_above_sensor(&mut self, above: bool) {
        self.plant.set_hand_above_sensor(above);
    }
}
