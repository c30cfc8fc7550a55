//! The `[controller]` table of the configuration file: every field with its default, read strictly
//! (unknown fields are refused, naming them) and validated at load. Nothing here runs on the
//! real-time path.

use super::contact::ContactKind;
use serde::Deserialize;

/// Controller configuration (the `[controller]` table of the config file).
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    /// Frame of the probe face (METHOD.md's `E`).
    pub probe_frame: String,
    /// Measuring frame of the force/torque sensor.
    pub sensor_frame: String,
    /// Links beyond the sensing plane whose weight the sensor sees.
    pub tool_links: Vec<String>,
    /// `normal` (n_c = 1) or `sticking` (n_c = 3, friction pyramid).
    pub contact: ContactKind,
    /// Friction coefficient of the pyramid (n_c = 3).
    pub friction_mu: f64,
    /// Task weights for `[q̈, p̈_u, ω̇_E, f_c]` (METHOD.md: 0.1, 1, 1, 1).
    pub weights: [f64; 4],
    /// Upper bound of the pressing force the QP may command (`f_max`), N; at most `safe.force_cap_n`.
    pub force_max_n: f64,
    pub gains: Gains,
    /// Damping of the normal velocity in the contact constraint (torque actuation), 1/s.
    pub contact_damping_per_s: f64,
    /// Gain of the normal-velocity loop when the normal direction is velocity-controlled, 1/s.
    pub normal_velocity_gain_per_s: f64,
    pub admittance: AdmittanceConfig,
    /// Servo actuation: the admittance of the free directions on the measured wrench
    /// (`compliance.rs`).
    pub compliance: super::compliance_config::ComplianceConfig,
    pub friction_compensation: FrictionCompensation,
    /// Bandwidth of the joint disturbance observer (torque actuation), Hz; 0 turns it off. It
    /// estimates what the nominal model misses (link masses, friction) from the measured motion,
    /// the applied torque and the sensed contact wrench, and adds it to `c + g`.
    pub disturbance_observer_hz: f64,
    pub safe: SafeConfig,
    pub limits: LimitsConfig,
    /// The compliant probe holder: the file's `[tool.holder]` (one table for the plant and the
    /// controller, see [`crate::tool`]), set by whoever reads the file; `None`: a rigid tool. The
    /// probe face is then placed behind the probe frame by `f_meas / k_h` (see
    /// [`Controller::tick`](super::Controller::tick)).
    #[serde(skip)]
    pub holder: Option<crate::tool::HolderConfig>,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            probe_frame: "probe".into(),
            sensor_frame: "ft_sensor".into(),
            tool_links: vec!["probe_holder".into(), "probe_body".into()],
            contact: ContactKind::Normal,
            friction_mu: 0.15,
            weights: [0.1, 1.0, 1.0, 1.0],
            force_max_n: 20.0,
            gains: Gains::default(),
            contact_damping_per_s: 400.0,
            normal_velocity_gain_per_s: 60.0,
            admittance: AdmittanceConfig::default(),
            compliance: super::compliance_config::ComplianceConfig::default(),
            friction_compensation: FrictionCompensation::default(),
            disturbance_observer_hz: 80.0,
            safe: SafeConfig::default(),
            limits: LimitsConfig::default(),
            holder: None,
        }
    }
}

/// Outer-loop gains. Position and orientation gains are diagonal in the probe frame here; a learned
/// schedule supplies full matrices through [`TaskGains`](super::TaskGains).
#[derive(Debug, Clone, Copy, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct Gains {
    /// `K_q^P`, `K_q^D`: joint posture (toward `q_d`, with `q̇_d` from the Cartesian reference).
    pub posture_kp: f64,
    pub posture_kd: f64,
    /// `K_u^P`, `K_u^D` along probe x, y, z, 1/s² and 1/s.
    pub position_kp: [f64; 3],
    pub position_kd: [f64; 3],
    /// `K_R^P`, `K_R^D` about probe x, y, z.
    pub orientation_kp: [f64; 3],
    pub orientation_kd: [f64; 3],
    /// `K_c^P` (dimensionless) and `K_c^I` (1/s) of the force PI.
    pub force_kp: f64,
    pub force_ki: f64,
    /// Anti-windup: bound of `K_c^I ∫(f_c − f_d)`, N.
    pub force_integral_limit_n: f64,
}

impl Default for Gains {
    fn default() -> Self {
        Self {
            posture_kp: 0.0,
            posture_kd: 20.0,
            position_kp: [900.0, 900.0, 900.0],
            position_kd: [60.0, 60.0, 60.0],
            orientation_kp: [900.0, 900.0, 900.0],
            orientation_kd: [60.0, 60.0, 60.0],
            force_kp: 0.2,
            force_ki: 3.0,
            force_integral_limit_n: 10.0,
        }
    }
}

/// Admittance of the normal direction in servo actuation:
/// `v_in = k_p e_f + k_i ∫ e_f + ḟ_d / k_env`, `e_f = f_d − f_meas`, `v_in` positive into the back.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdmittanceConfig {
    pub kp_m_per_s_per_n: f64,
    /// With a stiffness estimate, the proportional gain is `force_bandwidth_per_s / k_env` instead of
    /// `kp_m_per_s_per_n`, so the force loop is as fast on soft tissue as on a board, 1/s.
    pub force_bandwidth_per_s: f64,
    pub ki_m_per_s2_per_n: f64,
    /// Contact stiffness for the gain, the feed-forward of the force reference's rate and the
    /// yield reflex, N/m: `> 0` fixes it; `0` estimates it online from the measured force against
    /// the measured indentation (see [`super::stiffness`]).
    pub stiffness_estimate_n_per_m: f64,
    /// The estimator's priors, N/m, used until its estimate has converged: the gain and the rate
    /// feed-forward assume the stiffest contact expected (`max`: a slower force loop, never an
    /// unstable one), the yield reflex the softest (`min`: it gives way faster than the surface
    /// comes, never slower). `0 < min ≤ max`.
    pub stiffness_prior_min_n_per_m: f64,
    pub stiffness_prior_max_n_per_m: f64,
    /// Largest normal speed the admittance may command, m/s.
    pub max_speed_m_per_s: f64,
    /// The yield reflex (a patient moving toward the probe): when the pressing force is more than
    /// `yield_margin_n` above its reference, the probe gives way as fast as the force's rate says
    /// the surface comes (rate over `stiffness_estimate_n_per_m`), plus `yield_gain` per newton of
    /// the excess, up to `yield_max_speed_m_per_s`, N, m/s/N and m/s.
    pub yield_margin_n: f64,
    pub yield_gain_m_per_s_per_n: f64,
    pub yield_max_speed_m_per_s: f64,
    /// Gain of the normal velocity loop while yielding (instead of `normal_velocity_gain_per_s`), 1/s.
    pub yield_accel_gain_per_s: f64,
}

impl Default for AdmittanceConfig {
    fn default() -> Self {
        Self {
            kp_m_per_s_per_n: 1.2e-3,
            force_bandwidth_per_s: 24.0,
            ki_m_per_s2_per_n: 0.0,
            stiffness_estimate_n_per_m: 0.0,
            stiffness_prior_min_n_per_m: 1_000.0,
            stiffness_prior_max_n_per_m: 10_000.0,
            max_speed_m_per_s: 0.02,
            yield_margin_n: 2.0,
            yield_gain_m_per_s_per_n: 0.0,
            yield_max_speed_m_per_s: 0.5,
            yield_accel_gain_per_s: 60.0,
        }
    }
}

/// Nominal joint friction the torque controller compensates (the plant's is not known exactly).
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct FrictionCompensation {
    pub viscous_nms_per_rad: Vec<f64>,
    pub coulomb_nm: Vec<f64>,
    /// Velocity below which the Coulomb term is faded out, rad/s.
    pub velocity_eps_rad_per_s: f64,
}

impl Default for FrictionCompensation {
    fn default() -> Self {
        Self {
            viscous_nms_per_rad: vec![],
            coulomb_nm: vec![],
            velocity_eps_rad_per_s: 0.01,
        }
    }
}

/// The safe state's motion.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafeConfig {
    /// The force cap `f_cap`, N (at most 25): a measured pressing force above it on two
    /// consecutive sensor samples faults, and the probe backs off at once, with no force ramp.
    pub force_cap_n: f64,
    /// Time over which the pressing force is ramped to zero while the pose is held, s.
    pub force_ramp_s: f64,
    /// Speed and distance of the retraction along the probe axis, m/s and m.
    pub retract_speed_m_per_s: f64,
    pub retract_distance_m: f64,
    /// Cartesian stiffness and damping of the torque-mode fallback (translation, rotation).
    pub stiffness_n_per_m: f64,
    pub damping_n_s_per_m: f64,
    pub rot_stiffness_nm_per_rad: f64,
    pub rot_damping_nm_s_per_rad: f64,
    pub joint_damping_nm_s_per_rad: f64,
}

impl SafeConfig {
    /// How long the safe state takes to run its course: the force ramp, then the back-off at the
    /// retract speed, s. The one source of this figure (the loop's end of a stopped scan, the
    /// shutdown's bound).
    pub fn back_off_s(&self) -> f64 {
        (self.force_ramp_s + self.retract_distance_m / self.retract_speed_m_per_s.max(1e-6))
            .max(0.0)
    }
}

impl Default for SafeConfig {
    fn default() -> Self {
        Self {
            force_cap_n: 20.0,
            force_ramp_s: 0.5,
            retract_speed_m_per_s: 0.02,
            retract_distance_m: 0.02,
            stiffness_n_per_m: 4000.0,
            damping_n_s_per_m: 150.0,
            rot_stiffness_nm_per_rad: 150.0,
            rot_damping_nm_s_per_rad: 5.0,
            joint_damping_nm_s_per_rad: 0.5,
        }
    }
}

/// Where targets may be sent (`[controller.limits]`). No servo target closer than
/// `joint_margin_rad` to a joint's position limit, or placing the probe origin outside the
/// workspace box (base frame), is ever written: such a target faults
/// ([`Fault::JointLimit`](super::Fault::JointLimit), [`Fault::Workspace`](super::Fault::Workspace))
/// and the controller goes to its safe state instead. In torque actuation, where there is no
/// position target, the measured state is held to the same limits.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// Distance kept from every joint's position limit (rad; m for a prismatic joint).
    pub joint_margin_rad: f64,
    /// Lower corner of the box the probe origin must stay in, base frame, m.
    pub workspace_min_m: [f64; 3],
    /// Upper corner of that box, m.
    pub workspace_max_m: [f64; 3],
    /// The largest joint acceleration a streamed servo target may ask for, rad/s² (every joint).
    /// QP accelerations beyond it are scaled down together, and fault
    /// ([`Fault::JointAccel`](super::Fault::JointAccel)) when that lasts more than
    /// [`ACCEL_SATURATION_MAX_S`](super::ACCEL_SATURATION_MAX_S); a QP output beyond a joint's
    /// URDF velocity limit faults at once ([`Fault::JointSpeed`](super::Fault::JointSpeed)); the
    /// safe state's own targets are ramped within both. Default 20 rad/s²: the xArm's own ceiling for joint acceleration (the vendor
    /// SDK's `_max_joint_acc`, `xarm/x3/base.py`), far above what a scan needs.
    pub joint_accel_max_rad_s2: f64,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            joint_margin_rad: 0.05,
            workspace_min_m: WORKSPACE_MIN_M,
            workspace_max_m: WORKSPACE_MAX_M,
            joint_accel_max_rad_s2: JOINT_ACCEL_MAX_RAD_S2,
        }
    }
}

/// The default `limits.joint_accel_max_rad_s2`: the xArm's largest joint acceleration, rad/s².
pub const JOINT_ACCEL_MAX_RAD_S2: f64 = 20.0;

/// The default workspace box: in front of the arm, around the shipped phantoms' backs (skin near
/// `x = 0.55 m`, L5 at `z = 0.05 m` to T1 at `z = 0.45 m`, the probe parked 80 mm off the skin)
/// and the board experiment's board (`x = 0.45 m`, `z` 0.15–0.45 m).
pub const WORKSPACE_MIN_M: [f64; 3] = [0.30, -0.20, -0.05];
pub const WORKSPACE_MAX_M: [f64; 3] = [0.70, 0.20, 0.55];

/// The largest force cap the configuration may set, N (issue 10: `f_cap` never above 25 N).
pub const FORCE_CAP_MAX_N: f64 = 25.0;

/// Why a `[controller]` table was refused: the message names the field and the rule.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: not a finite number")]
    NonFinite { path: String },
    #[error("{field}: {reason}")]
    Compliance {
        field: &'static str,
        reason: &'static str,
    },
    #[error("force_max_n must be positive")]
    ForceMaxNotPositive,
    #[error("safe.force_cap_n: {force_cap_n} N is outside (0, {FORCE_CAP_MAX_N}] N")]
    ForceCapOutOfRange { force_cap_n: f64 },
    #[error("force_max_n ({force_max_n} N) must not exceed safe.force_cap_n ({force_cap_n} N)")]
    ForceMaxAboveCap { force_max_n: f64, force_cap_n: f64 },
    #[error("safe.retract_speed_m_per_s: {0} is outside (0, 0.05] m/s")]
    RetractSpeed(f64),
    #[error("safe.retract_distance_m must be in [0, 0.1] m and safe.force_ramp_s in [0, 5] s")]
    RetractDistanceOrRamp,
    #[error("limits.joint_margin_rad: {0} is outside [0, 0.5] rad")]
    JointMargin(f64),
    #[error("limits.joint_accel_max_rad_s2: {0} is outside (0, {JOINT_ACCEL_MAX_RAD_S2}] rad/s²")]
    JointAccel(f64),
    #[error(
        "limits.workspace_min_m[{axis}] ({min_m}) must be finite and below \
         limits.workspace_max_m[{axis}] ({max_m})"
    )]
    WorkspaceBox { axis: usize, min_m: f64, max_m: f64 },
    #[error(transparent)]
    Holder(crate::bounds::OutOfRange),
    #[error(
        "admittance.stiffness_prior_min_n_per_m ({min}) and stiffness_prior_max_n_per_m ({max}) \
         must satisfy 0 < min <= max, and admittance.stiffness_estimate_n_per_m ({fixed}) must be \
         >= 0"
    )]
    StiffnessPrior { min: f64, max: f64, fixed: f64 },
    /// The configuration could not be turned into TOML to be checked (not expected).
    #[error("{0}")]
    Serialize(String),
}

/// Why the `[controller]` table of a configuration file could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigFileError {
    /// The file is not TOML.
    #[error("{0}")]
    Syntax(String),
    /// A field of the table is unknown or of the wrong type.
    #[error("[controller]: {0}")]
    Field(String),
    /// The table reads but breaks a rule.
    #[error("[controller]: {0}")]
    Invalid(#[from] ConfigError),
}

impl LimitsConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if !(0.0..=0.5).contains(&self.joint_margin_rad) {
            return Err(ConfigError::JointMargin(self.joint_margin_rad));
        }
        let a = self.joint_accel_max_rad_s2;
        if !(a > 0.0 && a <= JOINT_ACCEL_MAX_RAD_S2) {
            return Err(ConfigError::JointAccel(a));
        }
        for axis in 0..3 {
            let (min_m, max_m) = (self.workspace_min_m[axis], self.workspace_max_m[axis]);
            if !(min_m.is_finite() && max_m.is_finite() && min_m < max_m) {
                return Err(ConfigError::WorkspaceBox { axis, min_m, max_m });
            }
        }
        Ok(())
    }
}

/// Only the `[controller]` table of a whole configuration file.
#[derive(Debug, Default, Deserialize)]
struct FileWithController {
    #[serde(default)]
    controller: Option<toml::Value>,
}

/// The first number in a TOML value that is not finite, by its dotted path.
fn non_finite(v: &toml::Value, path: &mut String) -> bool {
    match v {
        toml::Value::Float(x) => !x.is_finite(),
        toml::Value::Array(a) => a.iter().enumerate().any(|(i, x)| {
            let len = path.len();
            path.push_str(&format!("[{i}]"));
            let bad = non_finite(x, path);
            if !bad {
                path.truncate(len);
            }
            bad
        }),
        toml::Value::Table(t) => t.iter().any(|(k, x)| {
            let len = path.len();
            if !path.is_empty() {
                path.push('.');
            }
            path.push_str(k);
            let bad = non_finite(x, path);
            if !bad {
                path.truncate(len);
            }
            bad
        }),
        _ => false,
    }
}

impl ControllerConfig {
    /// Reads the `[controller]` table of a whole configuration file strictly (unknown fields are
    /// refused, naming them; defaults when there is no table; other tables are left to their
    /// owners) and validates it.
    pub fn from_config_file_str(text: &str) -> Result<Self, ConfigFileError> {
        let file: FileWithController =
            toml::from_str(text).map_err(|e| ConfigFileError::Syntax(e.message().to_string()))?;
        let cfg = match file.controller {
            None => Self::default(),
            Some(v) => {
                let t = toml::to_string(&v).map_err(|e| ConfigFileError::Syntax(e.to_string()))?;
                toml::from_str::<Self>(&t)
                    .map_err(|e| ConfigFileError::Field(e.message().to_string()))?
            }
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// The checks that need no model: every number finite, the force bounds (`force_max_n` ≤
    /// `safe.force_cap_n` ≤ 25 N), the safe state's motion and the limits. [`Controller::new`]
    /// runs them too.
    ///
    /// [`Controller::new`]: super::Controller::new
    pub fn validate(&self) -> Result<(), ConfigError> {
        let v = toml::Value::try_from(self).map_err(|e| ConfigError::Serialize(e.to_string()))?;
        let mut path = String::new();
        if non_finite(&v, &mut path) {
            return Err(ConfigError::NonFinite { path });
        }
        if !(self.force_max_n > 0.0 && self.force_max_n.is_finite()) {
            return Err(ConfigError::ForceMaxNotPositive);
        }
        let sc = &self.safe;
        if !(sc.force_cap_n > 0.0 && sc.force_cap_n <= FORCE_CAP_MAX_N) {
            return Err(ConfigError::ForceCapOutOfRange {
                force_cap_n: sc.force_cap_n,
            });
        }
        if self.force_max_n > sc.force_cap_n {
            return Err(ConfigError::ForceMaxAboveCap {
                force_max_n: self.force_max_n,
                force_cap_n: sc.force_cap_n,
            });
        }
        if !(sc.retract_speed_m_per_s > 0.0 && sc.retract_speed_m_per_s <= 0.05) {
            return Err(ConfigError::RetractSpeed(sc.retract_speed_m_per_s));
        }
        if !((0.0..=0.1).contains(&sc.retract_distance_m) && (0.0..=5.0).contains(&sc.force_ramp_s))
        {
            return Err(ConfigError::RetractDistanceOrRamp);
        }
        self.compliance
            .check()
            .map_err(|(field, reason)| ConfigError::Compliance { field, reason })?;
        if let Some(h) = &self.holder {
            h.validate().map_err(ConfigError::Holder)?;
        }
        let a = &self.admittance;
        let (min, max, fixed) = (
            a.stiffness_prior_min_n_per_m,
            a.stiffness_prior_max_n_per_m,
            a.stiffness_estimate_n_per_m,
        );
        if !(min > 0.0 && min <= max && fixed >= 0.0) {
            return Err(ConfigError::StiffnessPrior { min, max, fixed });
        }
        self.limits.validate()
    }
}
