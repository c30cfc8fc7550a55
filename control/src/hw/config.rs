//! Choosing the backend by configuration: the `[hardware]` table.
//!
//! ```toml
//! [hardware]
//! arm = "xarm"                    # "sim" (default) or "xarm"
//! arm_address = "192.168.1.200"   # "host", "host:command_port", or "unix:DIR" for the Unix sockets
//! force_sensor = "ft300"          # "sim" (default) or "ft300"
//! serial_port = "/dev/ttyUSB0"
//! [hardware.xarm]                 # optional: ports, timeouts (see XArmConfig)
//! report_port = 30003
//! [hardware.xarm.protection]      # the arm's own protections, set at connect (XArmProtection)
//! collision_sensitivity = 5       # 1..5
//! reduced_max_tcp_speed_mm_s = 500.0
//! [hardware.ft300]                # optional: timing, zeroing (see Ft300Config)
//! zero_samples = 0
//! ```
//!
//! `arm = "sim"` with `force_sensor = "sim"` is the embedded simulator; `"xarm"` with `"ft300"` the
//! real drivers ([`DriverHardware`]). A simulated sensor on a real arm (or the reverse) is refused:
//! the simulated sensor measures the simulated arm's contact.
//!
//! The arm's safety boundary is not a field here: [`HardwareConfig::open`] takes the controller's
//! `[controller.limits]` and gives the driver its workspace box.

use super::ft300_driver::{Ft300Config, Ft300Driver};
use super::xarm_driver::{XArmConfig, XArmDriver};
use crate::controller::LimitsConfig;
use crate::hardware::{Arm, ForceSensor, Hardware, HardwareError};
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ArmBackend {
    #[default]
    Sim,
    Xarm,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SensorBackend {
    #[default]
    Sim,
    Ft300,
}

/// The `[hardware]` table.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HardwareConfig {
    pub arm: ArmBackend,
    /// `"host"`, `"host:command_port"` or `"unix:DIR"`; empty keeps `[hardware.xarm]`'s address.
    pub arm_address: String,
    pub force_sensor: SensorBackend,
    /// Empty keeps `[hardware.ft300]`'s port.
    pub serial_port: String,
    pub xarm: XArmConfig,
    pub ft300: Ft300Config,
}

/// Why a `[hardware]` table is not usable.
#[derive(Debug, thiserror::Error)]
pub enum HardwareConfigError {
    #[error("cannot parse the hardware configuration: {0}")]
    Parse(String),
    #[error("hardware.{field}: {reason}")]
    Invalid { field: String, reason: String },
}

fn invalid(field: &str, reason: impl Into<String>) -> HardwareConfigError {
    HardwareConfigError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// Only the `[hardware]` table of a whole configuration file; other tables are left to their
/// owners.
#[derive(Debug, Default, serde::Deserialize)]
struct FileWithHardware {
    #[serde(default)]
    hardware: Option<toml::Value>,
}

impl HardwareConfig {
    /// Parses the `[hardware]` table's contents and validates them.
    pub fn from_toml_str(text: &str) -> Result<Self, HardwareConfigError> {
        let cfg: Self =
            toml::from_str(text).map_err(|e| HardwareConfigError::Parse(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads the `[hardware]` table of a whole configuration file (the default when it has none).
    pub fn from_config_file_str(text: &str) -> Result<Self, HardwareConfigError> {
        let file: FileWithHardware =
            toml::from_str(text).map_err(|e| HardwareConfigError::Parse(e.to_string()))?;
        let cfg = match file.hardware {
            Some(v) => Self::deserialize_value(v)?,
            None => Self::default(),
        };
        cfg.validate()?;
        Ok(cfg)
    }

    fn deserialize_value(v: toml::Value) -> Result<Self, HardwareConfigError> {
        let text = toml::to_string(&v).map_err(|e| HardwareConfigError::Parse(e.to_string()))?;
        toml::from_str(&text).map_err(|e| HardwareConfigError::Parse(e.to_string()))
    }

    /// Whether this is the embedded simulator.
    pub fn is_simulated(&self) -> bool {
        self.arm == ArmBackend::Sim && self.force_sensor == SensorBackend::Sim
    }

    pub fn validate(&self) -> Result<(), HardwareConfigError> {
        match (self.arm, self.force_sensor) {
            (ArmBackend::Sim, SensorBackend::Sim) | (ArmBackend::Xarm, SensorBackend::Ft300) => {}
            (ArmBackend::Sim, SensorBackend::Ft300) => {
                return Err(invalid(
                    "force_sensor",
                    "a real FT300 cannot measure the simulated arm: use arm = \"xarm\" or force_sensor = \"sim\"",
                ))
            }
            (ArmBackend::Xarm, SensorBackend::Sim) => {
                return Err(invalid(
                    "force_sensor",
                    "the simulated sensor measures the simulated arm only: use force_sensor = \"ft300\" with arm = \"xarm\"",
                ))
            }
        }
        self.xarm_config()?
            .validate()
            .map_err(|e| invalid("xarm", e.to_string()))?;
        self.ft300_config()
            .validate()
            .map_err(|e| invalid("ft300", e.to_string()))?;
        Ok(())
    }

    /// The loop's watchdog on these drivers: `base`, loosened to the drivers' own freshness bounds
    /// where those are looser (the drivers fault first otherwise, with the same cause).
    pub fn loop_watchdog(
        &self,
        base: crate::service::Watchdog,
    ) -> Result<crate::service::Watchdog, HardwareConfigError> {
        let xarm = self.xarm_config()?;
        let mut w = base;
        w.arm_timeout_s = w
            .arm_timeout_s
            .max(xarm.stale_periods * xarm.report_period_s);
        w.sensor_timeout_s = w.sensor_timeout_s.max(self.ft300_config().stale_s);
        Ok(w)
    }

    /// The xArm driver's settings with `arm_address` applied.
    pub fn xarm_config(&self) -> Result<XArmConfig, HardwareConfigError> {
        let mut c = self.xarm.clone();
        let a = self.arm_address.trim();
        if a.is_empty() {
            return Ok(c);
        }
        if let Some(dir) = a.strip_prefix("unix:") {
            if dir.is_empty() {
                return Err(invalid("arm_address", "unix: needs a directory"));
            }
            c.uds_dir = Some(PathBuf::from(dir));
            return Ok(c);
        }
        // "host:port", but not a bare IPv6 address ("::1"); "[::1]:502" for IPv6 with a port.
        let (host, port) = if let Some(rest) = a.strip_prefix('[') {
            match rest.split_once(']') {
                Some((h, p)) => (h.to_string(), p.strip_prefix(':').map(str::to_string)),
                None => return Err(invalid("arm_address", format!("'{a}': unclosed '['"))),
            }
        } else if a.matches(':').count() == 1 {
            let (h, p) = a.split_once(':').unwrap_or((a, ""));
            (h.to_string(), Some(p.to_string()))
        } else {
            (a.to_string(), None)
        };
        if host.is_empty() {
            return Err(invalid("arm_address", format!("'{a}' names no host")));
        }
        c.address = host;
        c.uds_dir = None;
        if let Some(p) = port {
            c.command_port = p
                .parse()
                .map_err(|_| invalid("arm_address", format!("'{p}' is not a port")))?;
        }
        Ok(c)
    }

    /// The FT300 driver's settings with `serial_port` applied.
    pub fn ft300_config(&self) -> Ft300Config {
        let mut c = self.ft300.clone();
        if !self.serial_port.trim().is_empty() {
            c.serial_port = PathBuf::from(self.serial_port.trim());
        }
        c
    }

    /// Opens and configures the real drivers; `Ok(None)` for the embedded simulator (which the
    /// caller builds, as it needs the model, the surface and the start configuration). The arm's
    /// safety boundary is the workspace box of `limits`, the controller's.
    pub fn open(&self, limits: &LimitsConfig) -> Result<Option<DriverHardware>, HardwareError> {
        self.validate().map_err(|e| HardwareError::Refused {
            device: "hardware".into(),
            reason: e.to_string(),
        })?;
        if self.is_simulated() {
            return Ok(None);
        }
        let mut xarm = self.xarm_config().map_err(|e| HardwareError::Refused {
            device: "xArm".into(),
            reason: e.to_string(),
        })?;
        xarm.workspace_m = (limits.workspace_min_m, limits.workspace_max_m);
        let mut arm = XArmDriver::new(xarm)?;
        let mut sensor = Ft300Driver::new(self.ft300_config())?;
        arm.configure()?;
        sensor.configure()?;
        Ok(Some(DriverHardware { arm, sensor }))
    }
}

/// The real arm and sensor as one [`Hardware`].
#[derive(Debug)]
pub struct DriverHardware {
    pub arm: XArmDriver,
    pub sensor: Ft300Driver,
}

impl Hardware for DriverHardware {
    fn arm(&mut self) -> &mut dyn Arm {
        &mut self.arm
    }
    fn sensor(&mut self) -> &mut dyn ForceSensor {
        &mut self.sensor
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_simulator() {
        let c = HardwareConfig::from_toml_str("").expect("empty table");
        assert!(c.is_simulated());
        assert!(matches!(c.open(&LimitsConfig::default()), Ok(None)));
        let c = HardwareConfig::from_config_file_str("[controller]\nforce_max_n = 30.0\n")
            .expect("a file without [hardware]");
        assert!(c.is_simulated());
    }

    #[test]
    fn addresses_and_ports() {
        let c = HardwareConfig::from_toml_str(
            "arm = \"xarm\"\narm_address = \"127.0.0.1:5020\"\nforce_sensor = \"ft300\"\nserial_port = \"/dev/ttyUSB1\"\n[xarm]\nreport_port = 30013\n",
        )
        .expect("valid");
        let x = c.xarm_config().expect("xarm");
        assert_eq!(
            (x.address.as_str(), x.command_port, x.report_port),
            ("127.0.0.1", 5020, 30013)
        );
        assert_eq!(c.ft300_config().serial_port, PathBuf::from("/dev/ttyUSB1"));
        let u = HardwareConfig {
            arm_address: "unix:/tmp".into(),
            ..c.clone()
        };
        assert_eq!(
            u.xarm_config().expect("uds").uds_dir,
            Some(PathBuf::from("/tmp"))
        );
        let v6 = HardwareConfig {
            arm_address: "[::1]:502".into(),
            ..c.clone()
        };
        assert_eq!(v6.xarm_config().expect("v6").address, "::1");
        let bad = HardwareConfig {
            arm_address: "host:notaport".into(),
            ..c
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn mixed_backends_and_unknown_fields_are_refused() {
        let e =
            HardwareConfig::from_toml_str("arm = \"xarm\"\n").expect_err("xarm with a sim sensor");
        assert!(e.to_string().contains("force_sensor"), "{e}");
        let e = HardwareConfig::from_toml_str("arm = \"ur5\"\n").expect_err("unknown arm");
        assert!(e.to_string().contains("ur5"), "{e}");
        let e = HardwareConfig::from_toml_str("arm_adress = \"x\"\n").expect_err("typo");
        assert!(e.to_string().contains("arm_adress"), "{e}");
    }
}
