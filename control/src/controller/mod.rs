//! The two-loop controller of METHOD.md.
//!
//! Each tick: the model terms at the current state (pose, `J`, `J̇q̇`, `M`, `c + g`), the contact maps,
//! the contact wrench from the force/torque sensor, the outer loop's virtual input `v*`, and the
//! inner QP over `u = [τ; f_c]`. Two actuations share all of it:
//! - **torque**: `τ` from the QP is applied; the constraint row carries a damping term on the normal
//!   velocity (`a_n = −D_n J_c q̇`), because the real contact is a spring, not the rigid constraint;
//! - **servo**: the QP's joint accelerations are integrated into joint targets, the model is evaluated
//!   on that commanded state, and the normal direction follows an admittance law on the measured force
//!   (`a_n` drives the normal velocity to `v_adm`).
//!
//! Nothing here allocates after [`Controller::new`] (Clarabel's solve makes one small allocation of
//! its own, see `qp.rs`); a tick returns a [`TickReport`] whose status is data. Any fault (non-finite measurement, QP not solved, force limit) puts the controller into its
//! safe state: hold the pose, ramp the pressing force to zero, back the probe off along its axis.

pub mod contact;
pub mod force;
pub mod qp;

use crate::hardware::{Actuation, ArmCommand, ArmState, WrenchSample, MAX_JOINTS};
use crate::model::{cholesky_in_place, cholesky_solve_in_place, FrameId, ModelData, RobotModel};
use crate::so3;
use contact::{ContactKind, ContactMaps};
use force::ForceEstimator;
use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Vector3, Vector6};
use qp::{InnerQp, QpFailure, QpInputs, QpStatus};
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
    pub friction_compensation: FrictionCompensation,
    /// Bandwidth of the joint disturbance observer (torque actuation), Hz; 0 turns it off. It
    /// estimates what the nominal model misses (link masses, friction) from the measured motion,
    /// the applied torque and the sensed contact wrench, and adds it to `c + g`.
    pub disturbance_observer_hz: f64,
    pub safe: SafeConfig,
    pub limits: LimitsConfig,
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
            friction_compensation: FrictionCompensation::default(),
            disturbance_observer_hz: 80.0,
            safe: SafeConfig::default(),
            limits: LimitsConfig::default(),
        }
    }
}

/// Outer-loop gains. Position and orientation gains are diagonal in the probe frame here; a learned
/// schedule supplies full matrices through [`TaskGains`].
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
    /// Expected contact stiffness, for the feed-forward of the force reference's rate.
    pub stiffness_estimate_n_per_m: f64,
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
/// workspace box (base frame), is ever written: such a target faults ([`Fault::JointLimit`],
/// [`Fault::Workspace`]) and the controller goes to its safe state instead. In torque actuation,
/// where there is no position target, the measured state is held to the same limits.
#[derive(Debug, Clone, PartialEq, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsConfig {
    /// Distance kept from every joint's position limit (rad; m for a prismatic joint).
    pub joint_margin_rad: f64,
    /// Lower corner of the box the probe origin must stay in, base frame, m.
    pub workspace_min_m: [f64; 3],
    /// Upper corner of that box, m.
    pub workspace_max_m: [f64; 3],
}

impl Default for LimitsConfig {
    fn default() -> Self {
        Self {
            joint_margin_rad: 0.05,
            workspace_min_m: WORKSPACE_MIN_M,
            workspace_max_m: WORKSPACE_MAX_M,
        }
    }
}

/// The default workspace box: in front of the arm, around the shipped phantoms' backs (skin near
/// `x = 0.55 m`, L5 at `z = 0.05 m` to T1 at `z = 0.45 m`, the probe parked 80 mm off the skin)
/// and the board experiment's board (`x = 0.45 m`, `z` 0.15–0.45 m).
pub const WORKSPACE_MIN_M: [f64; 3] = [0.30, -0.20, -0.05];
pub const WORKSPACE_MAX_M: [f64; 3] = [0.70, 0.20, 0.55];

/// The largest force cap the configuration may set, N (issue 10: `f_cap` never above 25 N).
pub const FORCE_CAP_MAX_N: f64 = 25.0;

impl LimitsConfig {
    fn validate(&self) -> Result<(), String> {
        if !(0.0..=0.5).contains(&self.joint_margin_rad) {
            return Err(format!(
                "limits.joint_margin_rad: {} is outside [0, 0.5] rad",
                self.joint_margin_rad
            ));
        }
        for k in 0..3 {
            let (lo, hi) = (self.workspace_min_m[k], self.workspace_max_m[k]);
            if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                return Err(format!(
                    "limits.workspace_min_m[{k}] ({lo}) must be finite and below \
                     limits.workspace_max_m[{k}] ({hi})"
                ));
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
    pub fn from_config_file_str(text: &str) -> Result<Self, String> {
        let file: FileWithController = toml::from_str(text).map_err(|e| e.message().to_string())?;
        let cfg = match file.controller {
            None => Self::default(),
            Some(v) => {
                let t = toml::to_string(&v).map_err(|e| e.to_string())?;
                toml::from_str::<Self>(&t).map_err(|e| format!("[controller]: {}", e.message()))?
            }
        };
        cfg.validate().map_err(|e| format!("[controller]: {e}"))?;
        Ok(cfg)
    }

    /// The checks that need no model: every number finite, the force bounds (`force_max_n` ≤
    /// `safe.force_cap_n` ≤ 25 N), the safe state's motion and the limits. [`Controller::new`]
    /// runs them too.
    pub fn validate(&self) -> Result<(), String> {
        let v = toml::Value::try_from(self).map_err(|e| e.to_string())?;
        let mut path = String::new();
        if non_finite(&v, &mut path) {
            return Err(format!("{path}: not a finite number"));
        }
        if !(self.force_max_n > 0.0 && self.force_max_n.is_finite()) {
            return Err("force_max_n must be positive".into());
        }
        let sc = &self.safe;
        if !(sc.force_cap_n > 0.0 && sc.force_cap_n <= FORCE_CAP_MAX_N) {
            return Err(format!(
                "safe.force_cap_n: {} N is outside (0, {FORCE_CAP_MAX_N}] N",
                sc.force_cap_n
            ));
        }
        if self.force_max_n > sc.force_cap_n {
            return Err(format!(
                "force_max_n ({} N) must not exceed safe.force_cap_n ({} N)",
                self.force_max_n, sc.force_cap_n
            ));
        }
        if !(sc.retract_speed_m_per_s > 0.0 && sc.retract_speed_m_per_s <= 0.05) {
            return Err(format!(
                "safe.retract_speed_m_per_s: {} is outside (0, 0.05] m/s",
                sc.retract_speed_m_per_s
            ));
        }
        if !((0.0..=0.1).contains(&sc.retract_distance_m) && (0.0..=5.0).contains(&sc.force_ramp_s))
        {
            return Err(
                "safe.retract_distance_m must be in [0, 0.1] m and safe.force_ramp_s in [0, 5] s"
                    .into(),
            );
        }
        self.limits.validate()
    }
}

/// Gains in the form the outer loop uses (probe-frame matrices).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskGains {
    pub ku_p: Matrix3<f64>,
    pub ku_d: Matrix3<f64>,
    pub kr_p: Matrix3<f64>,
    pub kr_d: Matrix3<f64>,
}

impl TaskGains {
    pub fn from_config(g: &Gains) -> Self {
        let d = |v: [f64; 3]| Matrix3::from_diagonal(&Vector3::from(v));
        Self {
            ku_p: d(g.position_kp),
            ku_d: d(g.position_kd),
            kr_p: d(g.orientation_kp),
            kr_d: d(g.orientation_kd),
        }
    }
}

/// What the normal direction should do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NormalReference {
    /// Press with `force_n` (rate `rate_n_per_s`).
    Force { force_n: f64, rate_n_per_s: f64 },
    /// Move along the probe axis at this speed (positive into the back), with no pressing force.
    Velocity { speed_m_per_s: f64 },
}

/// The desired values of the tasks at one tick (world-aligned).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
    pub acceleration: Vector3<f64>,
    pub rotation: Matrix3<f64>,
    pub angular_velocity: Vector3<f64>,
    pub angular_acceleration: Vector3<f64>,
    pub normal: NormalReference,
    /// While true the sensor is being zeroed (the probe must be in the air and still).
    pub zero_sensor: bool,
    /// Gains to use this tick (`None`: the configured ones).
    pub gains: Option<TaskGains>,
}

impl Reference {
    /// Hold a pose with no pressing force.
    pub fn hold(pose: &Isometry3<f64>) -> Self {
        Self {
            position: pose.translation.vector,
            velocity: Vector3::zeros(),
            acceleration: Vector3::zeros(),
            rotation: pose.rotation.to_rotation_matrix().into_inner(),
            angular_velocity: Vector3::zeros(),
            angular_acceleration: Vector3::zeros(),
            normal: NormalReference::Velocity { speed_m_per_s: 0.0 },
            zero_sensor: false,
            gains: None,
        }
    }
}

/// The shortest time the pressing force's rate is taken over, s (the FT300 streams at 100 Hz).
const MIN_RATE_DT_S: f64 = 0.01;

/// A fault that sent the controller to its safe state.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Fault {
    /// A joint position, velocity or force reading was not a finite number.
    NonFiniteMeasurement,
    /// The QP did not solve.
    QpFailed { status: QpStatus },
    /// The QP's data held a non-finite number.
    QpNonFiniteData,
    /// The measured pressing force exceeded the configured maximum.
    ForceLimit { force_n: f64 },
    /// The hardware reported a fault or the loop was asked to abort (by code).
    External { code: u16 },
    /// No new force/torque sample for this long, ms (the loop's watchdog).
    SensorSilent { ms: f64 },
    /// A force/torque axis read at the sensor's full scale (saturated): its index and value.
    SensorSaturated { axis: u8, value: f64 },
    /// No fresh arm state for this long, ms (the loop's watchdog).
    ArmStale { ms: f64 },
    /// The operator's console sent no heartbeat for this long, ms.
    Heartbeat { ms: f64 },
    /// This many consecutive control periods overran their deadline.
    Overruns { count: u32 },
    /// A servo target for `joint` (0-based) was `q_rad`, beyond `bound_rad`, its position limit
    /// less `limits.joint_margin_rad` (torque actuation: the measured position). Not sent.
    JointLimit {
        joint: u8,
        q_rad: f64,
        bound_rad: f64,
    },
    /// A servo target put the probe origin at `position_m` along base `axis` (0 = x, 1 = y,
    /// 2 = z), beyond `bound_m`, the face of the workspace box (torque actuation: the measured
    /// pose). Not sent.
    Workspace {
        axis: u8,
        position_m: f64,
        bound_m: f64,
    },
    /// In contact, the probe left the back region of the scan: `lateral_m` across the straight
    /// L5–T1 axis and `s_m` along it (the phantom's frame).
    OffBack { lateral_m: f64, s_m: f64 },
    /// The sensor could not be zeroed before contact: too few samples, or readings spread too far
    /// for a probe held still in the air (something touching it, or a failing sensor).
    ZeroFailed { samples: u32, force_std_n: f64 },
}

impl std::fmt::Display for Fault {
    /// The cause, with the values that triggered it, for the operator.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Fault::NonFiniteMeasurement => {
                f.write_str("a joint or force/torque reading was not a finite number")
            }
            Fault::QpFailed { status } => write!(f, "the control QP did not solve ({status:?})"),
            Fault::QpNonFiniteData => f.write_str("the control QP's data was not finite"),
            Fault::ForceLimit { force_n } => {
                write!(f, "pressing force {force_n:.1} N above the force cap")
            }
            Fault::External { code: 0xAB } => f.write_str("aborted"),
            Fault::External { code: 0xD1 } => f.write_str("a hardware link broke or timed out"),
            Fault::External { code: 0xD2 } => f.write_str("a device sent invalid data"),
            Fault::External { code } => write!(f, "the arm reported error code {code}"),
            Fault::SensorSilent { ms } => write!(f, "no force/torque sample for {ms:.0} ms"),
            Fault::SensorSaturated { axis, value } => write!(
                f,
                "force/torque axis {} saturated at {value:.1}",
                ["Fx", "Fy", "Fz", "Mx", "My", "Mz"][(*axis as usize).min(5)]
            ),
            Fault::ArmStale { ms } => write!(f, "no fresh arm state for {ms:.0} ms"),
            Fault::Heartbeat { ms } => {
                write!(f, "no heartbeat from the operator's console for {ms:.0} ms")
            }
            Fault::Overruns { count } => {
                write!(f, "{count} control periods in a row overran their deadline")
            }
            Fault::JointLimit {
                joint,
                q_rad,
                bound_rad,
            } => write!(
                f,
                "joint {} target {q_rad:.3} rad beyond its limit less the margin ({bound_rad:.3} rad); not sent",
                joint + 1
            ),
            Fault::Workspace {
                axis,
                position_m,
                bound_m,
            } => write!(
                f,
                "probe target {:.1} mm along base {} beyond the workspace box ({:.1} mm); not sent",
                position_m * 1e3,
                ["x", "y", "z"][(*axis as usize).min(2)],
                bound_m * 1e3
            ),
            Fault::OffBack { lateral_m, s_m } => write!(
                f,
                "the probe left the back region: {:.1} mm across the spine's axis at {:.1} mm along it",
                lateral_m * 1e3,
                s_m * 1e3
            ),
            Fault::ZeroFailed {
                samples,
                force_std_n,
            } => write!(
                f,
                "the force sensor could not be zeroed: {samples} samples with a spread of {force_std_n:.2} N (the probe must be still in the air)"
            ),
        }
    }
}

/// The controller's mode.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Running,
    /// The safe state: ramping the force down, retracting, then holding.
    Safe,
}

/// What one tick did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickReport {
    /// The fault raised this tick, if any.
    pub fault: Option<Fault>,
    pub mode: Mode,
    /// Pressing force from the sensor, after zeroing and weight compensation, N.
    pub measured_force_n: f64,
    /// Contact force the QP chose, N.
    pub commanded_force_n: f64,
    /// Probe pose from the model at the controller's state.
    pub probe_pose: Isometry3<f64>,
    pub qp_iterations: u32,
}

/// Where the safe state is.
#[derive(Debug, Clone, Copy)]
struct SafeState {
    t_start: f64,
    hold_pose: Isometry3<f64>,
    force_at_fault_n: f64,
    /// Back off at once, without ramping the force down first (the force cap).
    immediate: bool,
    /// The disturbance observer's estimate at the fault, kept as a feed-forward: without it the
    /// plant's model error (heavier payload, link masses) pushes the probe back into the patient.
    tau_dist: [f64; MAX_JOINTS],
    /// The back-off reached a limit (servo): the arm holds its last target from then on, and the
    /// fault has been reported.
    limited: bool,
    /// The deepest the target may still be along the held probe axis (into the back), m: it only
    /// ever decreases, and follows the arm out when the arm is already farther out than the
    /// back-off (a fault while the probe was yielding fast), so the safe state never moves the
    /// probe toward the patient.
    depth_m: f64,
}

/// The two-loop controller. Build once; call [`tick`](Self::tick) every period.
pub struct Controller {
    model: RobotModel,
    data: ModelData,
    /// Forward kinematics of a servo target before it is sent (kept apart from `data`).
    target_data: ModelData,
    /// Per joint, the range a target must stay in: position limits less the margin.
    joint_bounds: [(f64, f64); MAX_JOINTS],
    probe: FrameId,
    /// `R_probe_in_sensorᵀ`, fixed by the tool: `R_sensor = R_probe · this`.
    sensor_from_probe_rot: Matrix3<f64>,
    cfg: ControllerConfig,
    gains: TaskGains,
    actuation: Actuation,
    period_s: f64,
    n: usize,
    contact: ContactMaps,
    estimator: ForceEstimator,
    qp: InnerQp,
    minv: DMatrix<f64>,
    chol: DMatrix<f64>,
    nle_f: DVector<f64>,
    v_star: Vec<f64>,
    a_n: Vec<f64>,
    fu: Vec<f64>,
    fc_meas: Vec<f64>,
    weights: Vec<f64>,
    u_min: Vec<f64>,
    u_max: Vec<f64>,
    /// The pressing force's rate between the last two samples, N/s, and that sample's seq, time
    /// and force.
    force_rate: f64,
    rate_seq: u64,
    rate_t: f64,
    rate_f: f64,
    /// Fault injection: make the next QP infeasible; the bound to put back after it.
    infeasible_next: bool,
    /// How the last zeroing went, until taken.
    zero_report: Option<force::ZeroReport>,
    infeasible_restore: Option<f64>,
    q_d: Vec<f64>,
    qd_d: Vec<f64>,
    qdd_d: Vec<f64>,
    jjt: DMatrix<f64>,
    y6: DVector<f64>,
    force_integral: f64,
    admittance_integral: f64,
    /// Force cap: consecutive sensor samples above it, and the last sample counted.
    cap_count: u32,
    cap_seq: u64,
    /// Servo actuation: the commanded state.
    q_cmd: [f64; MAX_JOINTS],
    qd_cmd: [f64; MAX_JOINTS],
    started: bool,
    /// Disturbance observer: estimate, and the last velocity and torque.
    tau_dist: [f64; MAX_JOINTS],
    qd_prev: [f64; MAX_JOINTS],
    tau_prev: [f64; MAX_JOINTS],
    dob_ready: bool,
    safe: Option<SafeState>,
    last_pose: Isometry3<f64>,
    last_measured_force: f64,
    /// The contact wrench on the probe from the last tick, probe axes, about the probe origin.
    last_contact_wrench: Vector6<f64>,
}

/// Why a controller could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    #[error("controller config: {0}")]
    Config(String),
    #[error("model: {0}")]
    Model(#[from] crate::model::ModelError),
    #[error("QP: {0}")]
    Qp(String),
}

impl Controller {
    /// Builds the controller around the nominal model, for an arm starting at `q0`.
    pub fn new(
        model: RobotModel,
        cfg: ControllerConfig,
        actuation: Actuation,
        q0: &[f64],
    ) -> Result<Self, ControllerError> {
        let n = model.nv();
        if n > MAX_JOINTS || q0.len() != n {
            return Err(ControllerError::Config(format!(
                "the model has {n} joints, q0 has {}",
                q0.len()
            )));
        }
        if actuation == Actuation::Manual {
            return Err(ControllerError::Config(
                "manual actuation has no controller".into(),
            ));
        }
        let frame = |name: &str| {
            model
                .frame_id(name)
                .ok_or_else(|| ControllerError::Config(format!("no frame '{name}' in the model")))
        };
        let probe = frame(&cfg.probe_frame)?;
        let sensor = frame(&cfg.sensor_frame)?;
        let probe_in_sensor = model.relative_placement(sensor, probe).ok_or_else(|| {
            ControllerError::Config(format!(
                "'{}' and '{}' are not on one body",
                cfg.sensor_frame, cfg.probe_frame
            ))
        })?;
        let tool = model.links_inertia_in_frame(&cfg.tool_links, sensor)?;
        for (name, v) in [
            (
                "friction_compensation.viscous_nms_per_rad",
                &cfg.friction_compensation.viscous_nms_per_rad,
            ),
            (
                "friction_compensation.coulomb_nm",
                &cfg.friction_compensation.coulomb_nm,
            ),
        ] {
            if !v.is_empty() && v.len() != n {
                return Err(ControllerError::Config(format!(
                    "{name}: {} values for {n} joints",
                    v.len()
                )));
            }
        }
        cfg.validate().map_err(ControllerError::Config)?;
        let nc = cfg.contact.nc();
        let m = n + nc;
        let mut contact = ContactMaps::new(cfg.contact, n);
        let mut weights = vec![0.0; n + 6];
        for (i, w) in weights.iter_mut().enumerate() {
            let nu = 6 - nc;
            *w = if i < n {
                cfg.weights[0]
            } else if i < n + nu {
                // Linear free directions take the position weight, angular ones the orientation weight.
                let axis = contact.free_axis(i - n);
                if axis < 3 {
                    cfg.weights[1]
                } else {
                    cfg.weights[2]
                }
            } else {
                cfg.weights[3]
            };
        }
        let mut u_min = vec![0.0; m];
        let mut u_max = vec![0.0; m];
        for (i, j) in model.joints().iter().enumerate() {
            u_min[i] = -j.effort;
            u_max[i] = j.effort;
        }
        for c in 0..nc {
            let normal = c == nc - 1;
            u_min[n + c] = if normal { 0.0 } else { -cfg.force_max_n };
            u_max[n + c] = cfg.force_max_n;
        }
        let mut joint_bounds = [(f64::NEG_INFINITY, f64::INFINITY); MAX_JOINTS];
        let margin = cfg.limits.joint_margin_rad;
        for (b, j) in joint_bounds.iter_mut().zip(model.joints()) {
            let (lo, hi) = (j.lower + margin, j.upper - margin);
            if lo.is_nan() || hi.is_nan() || lo >= hi {
                return Err(ControllerError::Config(format!(
                    "joint '{}': limits [{}, {}] leave nothing inside limits.joint_margin_rad",
                    j.name, j.lower, j.upper
                )));
            }
            *b = (lo, hi);
        }
        let mut data = ModelData::new(&model);
        let target_data = ModelData::new(&model);
        let zeros = vec![0.0; n];
        model.compute_all(&mut data, q0, &zeros, probe);
        let pose = *data.frame_pose();
        let r = pose.rotation.to_rotation_matrix().into_inner();
        contact.update(&r, data.jacobian(), data.jdot_qdot(), &zeros);
        let mut chol = data.mass_matrix().clone();
        let mut minv = DMatrix::zeros(n, n);
        if !invert_spd(&mut chol, &mut minv) {
            return Err(ControllerError::Config(
                "M(q0) is not positive definite".into(),
            ));
        }
        let v_star = vec![0.0; n + 6];
        let a_n = vec![0.0; nc];
        let fu = vec![0.0; 6 - nc];
        let nle = data.nle().clone();
        let first = QpInputs {
            minv: &minv,
            nle: &nle,
            jc: &contact.jc,
            jc_dot_qd: &contact.jc_dot_qd,
            ju: &contact.ju,
            ju_dot_qd: &contact.ju_dot_qd,
            fu: &fu,
            v_star: &v_star,
            a_n: &a_n,
            weights: &weights,
            u_min: &u_min,
            u_max: &u_max,
            mu: cfg.friction_mu,
        };
        let qp = InnerQp::new(n, nc, &first).map_err(ControllerError::Qp)?;
        let mut q_cmd = [0.0; MAX_JOINTS];
        q_cmd[..n].copy_from_slice(q0);
        let gains = TaskGains::from_config(&cfg.gains);
        Ok(Self {
            estimator: ForceEstimator::new(tool, probe_in_sensor),
            period_s: actuation.period_s(),
            gains,
            model,
            data,
            target_data,
            joint_bounds,
            probe,
            sensor_from_probe_rot: probe_in_sensor
                .rotation
                .to_rotation_matrix()
                .into_inner()
                .transpose(),
            actuation,
            n,
            contact,
            qp,
            minv,
            chol,
            nle_f: nle,
            v_star,
            a_n,
            fu,
            fc_meas: vec![0.0; nc],
            weights,
            u_min,
            u_max,
            infeasible_next: false,
            zero_report: None,
            infeasible_restore: None,
            force_rate: 0.0,
            rate_seq: u64::MAX,
            rate_t: 0.0,
            rate_f: 0.0,
            q_d: q0.to_vec(),
            qd_d: vec![0.0; n],
            qdd_d: vec![0.0; n],
            jjt: DMatrix::zeros(6, 6),
            y6: DVector::zeros(6),
            force_integral: 0.0,
            admittance_integral: 0.0,
            cap_count: 0,
            cap_seq: u64::MAX,
            q_cmd,
            qd_cmd: [0.0; MAX_JOINTS],
            started: false,
            tau_dist: [0.0; MAX_JOINTS],
            qd_prev: [0.0; MAX_JOINTS],
            tau_prev: [0.0; MAX_JOINTS],
            dob_ready: false,
            safe: None,
            last_pose: pose,
            last_measured_force: 0.0,
            last_contact_wrench: Vector6::zeros(),
            cfg,
        })
    }

    pub fn model(&self) -> &RobotModel {
        &self.model
    }
    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }
    pub fn actuation(&self) -> Actuation {
        self.actuation
    }
    pub fn period_s(&self) -> f64 {
        self.period_s
    }
    pub fn mode(&self) -> Mode {
        if self.safe.is_some() {
            Mode::Safe
        } else {
            Mode::Running
        }
    }
    pub fn probe_frame(&self) -> FrameId {
        self.probe
    }
    /// Whether the sensor has been zeroed.
    pub fn sensor_zeroed(&self) -> bool {
        self.estimator.is_zeroed()
    }
    /// The inner QP (for checks and benchmarks).
    pub fn qp(&self) -> &InnerQp {
        &self.qp
    }

    /// Sets the posture reference `q_d` of the joint task.
    pub fn set_posture(&mut self, q_d: &[f64]) {
        self.q_d.copy_from_slice(&q_d[..self.n]);
    }

    /// Leaves the safe state (an operator's reset once the probe is off the patient): the next
    /// tick starts again from the measured state, as after [`new`](Self::new). The disturbance
    /// observer's estimate (the model's error) is kept. Never allocates.
    pub fn clear_safe_state(&mut self) {
        self.safe = None;
        self.started = false;
        self.force_integral = 0.0;
        self.admittance_integral = 0.0;
        self.cap_count = 0;
    }

    /// Fault injection: the next tick's QP is given crossing bounds on the pressing force
    /// (`f_max + 1 ≤ f_c ≤ f_max`), so that it is infeasible and the solver-failure path runs
    /// exactly as for a real one (hold, then back off). Never allocates.
    pub fn inject_infeasible_qp(&mut self) {
        self.infeasible_next = true;
    }

    /// Whether the controller is in its safe state.
    pub fn in_safe_state(&self) -> bool {
        self.safe.is_some()
    }

    /// How the last zeroing of the sensor went, once (the tick after the reference stopped asking
    /// for it); `None` if none ended since the last call.
    pub fn take_zero_report(&mut self) -> Option<force::ZeroReport> {
        self.zero_report.take()
    }

    /// Enters the safe state from outside (hardware fault, operator abort).
    pub fn enter_safe_state(&mut self, t: f64, fault: Fault) -> Fault {
        if self.safe.is_none() {
            let tau_dist = if self.tau_dist.iter().all(|v| v.is_finite()) {
                self.tau_dist
            } else {
                [0.0; MAX_JOINTS]
            };
            self.safe = Some(SafeState {
                t_start: t,
                hold_pose: self.last_pose,
                force_at_fault_n: self.last_measured_force.max(0.0),
                immediate: matches!(fault, Fault::ForceLimit { .. }),
                tau_dist,
                limited: false,
                depth_m: {
                    let axis = self.last_pose.rotation * Vector3::z();
                    axis.dot(&self.last_pose.translation.vector)
                },
            });
        }
        fault
    }

    /// One control tick: reads the state, computes the command. Never allocates or panics.
    pub fn tick(
        &mut self,
        t: f64,
        arm: &ArmState,
        ft: &WrenchSample,
        reference: &Reference,
        command: &mut ArmCommand,
    ) -> TickReport {
        let n = self.n;
        let finite = arm.q().iter().chain(arm.qd()).all(|v| v.is_finite())
            && ft.wrench.iter().all(|v| v.is_finite());
        if !self.started {
            self.started = true;
            if finite {
                self.q_cmd[..n].copy_from_slice(arm.q());
                self.qd_cmd[..n].fill(0.0);
            }
        }
        if !finite {
            let fault = self.enter_safe_state(t, Fault::NonFiniteMeasurement);
            return self.safe_tick(t, arm, command, Some(fault), false);
        }
        if self.safe.is_some() {
            self.measure_force_in_safe_state(ft);
            return self.safe_tick(t, arm, command, None, true);
        }
        match self.control_tick(t, arm, ft, reference, command) {
            Ok(report) => report,
            Err(fault) => {
                let fault = self.enter_safe_state(t, fault);
                self.safe_tick(t, arm, command, Some(fault), true)
            }
        }
    }

    /// Keeps the reported pressing force current while the safe state backs off (at the last
    /// pose: the sensor's frame moves with it), so that telemetry shows the force going.
    fn measure_force_in_safe_state(&mut self, ft: &WrenchSample) {
        let r = self.last_pose.rotation.to_rotation_matrix().into_inner();
        let (_, fc, _) = self.sensed_contact(&r, ft);
        self.last_measured_force = fc[self.contact.nc() - 1];
    }

    /// The contact wrench the sensor measures with the probe at rotation `r` (probe axes, about
    /// the probe origin), and its split: along the contact directions the pressing force `f_c`
    /// (METHOD.md's sign, see contact.rs), along the free ones `f_u`, the force on the robot.
    fn sensed_contact(
        &self,
        r: &Matrix3<f64>,
        ft: &WrenchSample,
    ) -> (Vector6<f64>, [f64; 3], [f64; 6]) {
        // The sensor and the probe share a body.
        let r_sensor = r * self.sensor_from_probe_rot;
        let w_env = self
            .estimator
            .contact_wrench(&ft.wrench, &r_sensor, &self.model.gravity());
        let nc = self.contact.nc();
        let mut fc = [0.0; 3];
        let mut fu = [0.0; 6];
        self.contact
            .split_wrench(&w_env, &mut fc[..nc], &mut fu[..6 - nc]);
        (w_env, fc, fu)
    }

    /// The state the model is evaluated at: measured (torque) or commanded (servo).
    fn control_state(&self, arm: &ArmState) -> ([f64; MAX_JOINTS], [f64; MAX_JOINTS]) {
        match self.actuation {
            Actuation::Servo => (self.q_cmd, self.qd_cmd),
            _ => (arm.q, arm.qd),
        }
    }

    fn control_tick(
        &mut self,
        _t: f64,
        arm: &ArmState,
        ft: &WrenchSample,
        reference: &Reference,
        command: &mut ArmCommand,
    ) -> Result<TickReport, Fault> {
        let n = self.n;
        let nc = self.contact.nc();
        let nu = 6 - nc;
        let dt = self.period_s;
        let (qs, qds) = self.control_state(arm);
        let (q, qd) = (&qs[..n], &qds[..n]);
        self.model.compute_all(&mut self.data, q, qd, self.probe);
        let pose = *self.data.frame_pose();
        self.last_pose = pose;
        let r = pose.rotation.to_rotation_matrix().into_inner();
        let p = pose.translation.vector;
        if self.actuation != Actuation::Servo {
            // No position target to check: the measured state is held to the limits instead.
            self.check_joints(q)?;
            self.check_workspace(&p)?;
        }
        self.contact
            .update(&r, self.data.jacobian(), self.data.jdot_qdot(), qd);

        // Contact wrench from the sensor, after this tick's zeroing step.
        if reference.zero_sensor {
            let r_sensor = r * self.sensor_from_probe_rot;
            self.estimator
                .accumulate_zero(ft.seq, &ft.wrench, &r_sensor);
        } else if let Some(z) = self.estimator.finish_zero() {
            self.zero_report = Some(z);
        }
        let (w_env, fc_meas, fu) = self.sensed_contact(&r, ft);
        self.last_contact_wrench = w_env;
        let f_meas = fc_meas[nc - 1];
        self.last_measured_force = f_meas;
        // The pressing force's rate, from distinct samples (the yield reflex's estimate of how
        // fast the surface comes at the probe).
        if ft.seq != self.rate_seq {
            // Over at least the FT300's 10 ms period: through a driver, samples can arrive in
            // bursts with timestamps close together, and a difference over a millisecond would
            // read as a surface coming at metres per second.
            let dt_s = ft.t - self.rate_t;
            self.force_rate = if self.rate_seq != u64::MAX && dt_s > 0.0 && dt_s < 0.05 {
                (f_meas - self.rate_f) / dt_s.max(MIN_RATE_DT_S)
            } else {
                0.0
            };
            self.rate_seq = ft.seq;
            self.rate_t = ft.t;
            self.rate_f = f_meas;
        }
        self.fc_meas[..nc].copy_from_slice(&fc_meas[..nc]);
        // The free-direction forces enter Γ as forces on the robot.
        self.fu[..nu].copy_from_slice(&fu[..nu]);
        // The force cap, on distinct sensor samples.
        if ft.seq != self.cap_seq {
            self.cap_seq = ft.seq;
            if f_meas > self.cfg.safe.force_cap_n {
                self.cap_count += 1;
            } else {
                self.cap_count = 0;
            }
        }
        if self.cap_count >= 2 {
            return Err(Fault::ForceLimit { force_n: f_meas });
        }

        // M⁻¹ and c + g + friction compensation.
        self.chol.copy_from(self.data.mass_matrix());
        if !invert_spd(&mut self.chol, &mut self.minv) {
            return Err(Fault::QpNonFiniteData);
        }
        // Outer loop: v*.
        let gains = reference.gains.unwrap_or(self.gains);
        self.posture_reference(reference, &r);
        let gcfg = self.cfg.gains;
        self.nle_f.copy_from(self.data.nle());
        if self.actuation == Actuation::Torque {
            // Nominal joint friction: viscous on the measured velocity, Coulomb on the sign of the
            // desired one (the measured sign chatters at rest).
            let fc = &self.cfg.friction_compensation;
            for i in 0..n {
                let b = fc.viscous_nms_per_rad.get(i).copied().unwrap_or(0.0);
                let c = fc.coulomb_nm.get(i).copied().unwrap_or(0.0);
                self.nle_f[i] += b * qd[i] + c * (self.qd_d[i] / fc.velocity_eps_rad_per_s).tanh();
            }
            self.observe_disturbance(qd, dt);
            for i in 0..n {
                self.nle_f[i] += self.tau_dist[i];
            }
        }
        for i in 0..n {
            self.v_star[i] = self.qdd_d[i]
                - gcfg.posture_kd * (qd[i] - self.qd_d[i])
                - gcfg.posture_kp * (q[i] - self.q_d[i]);
        }
        let rt = r.transpose();
        let e_p = rt * (p - reference.position);
        let tw = self.contact.body_twist;
        let v_body = Vector3::new(tw[0], tw[1], tw[2]);
        let w_body = Vector3::new(tw[3], tw[4], tw[5]);
        let e_v = v_body - rt * reference.velocity;
        let a_d = rt * reference.acceleration;
        let e_r = so3::orientation_error(&r, &reference.rotation);
        let e_w = w_body - rt * reference.angular_velocity;
        let wd_d = rt * reference.angular_acceleration;
        let pos_star = a_d - gains.ku_d * e_v - gains.ku_p * e_p;
        let rot_star = wd_d - gains.kr_d * e_w - gains.kr_p * e_r;
        for k in 0..nu {
            let axis = self.contact.free_axis(k);
            self.v_star[n + k] = if axis < 3 {
                pos_star[axis]
            } else {
                rot_star[axis - 3]
            };
        }
        // Force task and the normal-direction command a_n.
        let v_n = {
            // J_c q̇ along the normal (outward positive).
            let mut s = 0.0;
            for j in 0..n {
                s += self.contact.jc[(nc - 1, j)] * qd[j];
            }
            s
        };
        let (f_d, f_rate) = match reference.normal {
            NormalReference::Force {
                force_n,
                rate_n_per_s,
            } => (force_n, rate_n_per_s),
            NormalReference::Velocity { .. } => (0.0, 0.0),
        };
        for c in 0..nc - 1 {
            // Tangential forces (sticking contact): no desired value but zero.
            self.v_star[n + nu + c] = 0.0;
            let mut s = 0.0;
            for j in 0..n {
                s += self.contact.jc[(c, j)] * qd[j];
            }
            self.a_n[c] = -self.cfg.contact_damping_per_s * s;
        }
        let force_row = n + nu + nc - 1;
        match reference.normal {
            NormalReference::Force { .. } => {
                let err = f_meas - f_d;
                // Anti-windup: integrate only while the command is not pinned at a bound.
                let candidate = self.force_integral + gcfg.force_ki * err * dt;
                let lim = gcfg.force_integral_limit_n;
                let cmd = f_d - gcfg.force_kp * err - candidate;
                if cmd > 0.0 && cmd < self.cfg.force_max_n {
                    self.force_integral = candidate.clamp(-lim, lim);
                }
                self.v_star[force_row] = f_d - gcfg.force_kp * err - self.force_integral;
                self.a_n[nc - 1] = match self.actuation {
                    Actuation::Servo => {
                        let adm = &self.cfg.admittance;
                        let e_f = f_d - f_meas;
                        self.admittance_integral = (self.admittance_integral
                            + adm.ki_m_per_s2_per_n * e_f * dt)
                            .clamp(-adm.max_speed_m_per_s, adm.max_speed_m_per_s);
                        let ff = if adm.stiffness_estimate_n_per_m > 0.0 {
                            f_rate / adm.stiffness_estimate_n_per_m
                        } else {
                            0.0
                        };
                        let kp = if adm.stiffness_estimate_n_per_m > 0.0 {
                            adm.force_bandwidth_per_s / adm.stiffness_estimate_n_per_m
                        } else {
                            adm.kp_m_per_s_per_n
                        };
                        let mut v_in = (kp * e_f + self.admittance_integral + ff)
                            .clamp(-adm.max_speed_m_per_s, adm.max_speed_m_per_s);
                        let excess = -e_f - adm.yield_margin_n;
                        let mut gain = self.cfg.normal_velocity_gain_per_s;
                        if excess > 0.0 {
                            // Give way as fast as the surface comes (the force's rate over the
                            // contact's stiffness), and more with the excess.
                            let k_env = adm.stiffness_estimate_n_per_m;
                            let surface = if k_env > 0.0 {
                                self.force_rate.max(0.0) / k_env
                            } else {
                                0.0
                            };
                            v_in =
                                (v_in.min(0.0) - surface - adm.yield_gain_m_per_s_per_n * excess)
                                    .max(-adm.yield_max_speed_m_per_s);
                            // Reach the yield speed within a few ticks.
                            gain = gain.max(adm.yield_accel_gain_per_s);
                        }
                        // v_n is outward; the admittance speed is inward.
                        gain * (-v_in - v_n)
                    }
                    _ => {
                        // Damp the normal velocity about the one the force reference's rate needs on
                        // a contact of the expected stiffness (outward positive, so the sign flips).
                        let k = self.cfg.admittance.stiffness_estimate_n_per_m;
                        let v_ff = if k > 0.0 { -f_rate / k } else { 0.0 };
                        -self.cfg.contact_damping_per_s * (v_n - v_ff)
                    }
                };
            }
            NormalReference::Velocity { speed_m_per_s } => {
                self.force_integral = 0.0;
                self.admittance_integral = 0.0;
                self.v_star[force_row] = 0.0;
                self.a_n[nc - 1] = self.cfg.normal_velocity_gain_per_s * (-speed_m_per_s - v_n);
            }
        }

        if self.infeasible_next {
            // Fault injection: this tick's pressing-force bounds cross (f_max + 1 ≤ f ≤ f_max).
            self.infeasible_next = false;
            self.infeasible_restore = Some(self.u_min[n + nc - 1]);
            self.u_min[n + nc - 1] = self.u_max[n + nc - 1] + 1.0;
        }
        let inputs = QpInputs {
            minv: &self.minv,
            nle: &self.nle_f,
            jc: &self.contact.jc,
            jc_dot_qd: &self.contact.jc_dot_qd,
            ju: &self.contact.ju,
            ju_dot_qd: &self.contact.ju_dot_qd,
            fu: &self.fu,
            v_star: &self.v_star,
            a_n: &self.a_n,
            weights: &self.weights,
            u_min: &self.u_min,
            u_max: &self.u_max,
            mu: self.cfg.friction_mu,
        };
        let solved = self.qp.solve(&inputs);
        if let Some(lo) = self.infeasible_restore.take() {
            self.u_min[n + nc - 1] = lo;
        }
        match solved {
            Ok(()) => {}
            Err(QpFailure::Status(status)) => return Err(Fault::QpFailed { status }),
            Err(QpFailure::NonFiniteData) => return Err(Fault::QpNonFiniteData),
        }
        let u = self.qp.u();
        let commanded_force_n = u[n + nc - 1];
        match self.actuation {
            Actuation::Servo => {
                // Integrate the QP's joint accelerations into the next target; it becomes the
                // commanded state only once it is known to be inside the limits.
                let mut q_out = [0.0; MAX_JOINTS];
                let mut qd_out = [0.0; MAX_JOINTS];
                for i in 0..n {
                    let qdd = self.qp.task_value(i);
                    qd_out[i] = self.qd_cmd[i] + qdd * dt;
                    q_out[i] = self.q_cmd[i] + qd_out[i] * dt;
                }
                self.check_target(&q_out[..n])?;
                self.q_cmd = q_out;
                self.qd_cmd = qd_out;
                *command = ArmCommand::Servo { n, q: q_out };
            }
            _ => {
                let mut tau = [0.0; MAX_JOINTS];
                tau[..n].copy_from_slice(&u[..n]);
                self.tau_prev = tau;
                *command = ArmCommand::Torque { n, tau };
            }
        }
        Ok(TickReport {
            fault: None,
            mode: Mode::Running,
            measured_force_n: f_meas,
            commanded_force_n,
            probe_pose: pose,
            qp_iterations: self.qp.iterations(),
        })
    }

    /// Joint-space reference consistent with the Cartesian one: `q̇_d = J⁺ V_d`,
    /// `q̈_d = J⁺ (A_d − J̇q̇)` (damped least squares), so the posture task does not fight the others.
    fn posture_reference(&mut self, reference: &Reference, r: &Matrix3<f64>) {
        let n = self.n;
        // A commanded normal speed is part of the desired twist too.
        let v_normal = match reference.normal {
            NormalReference::Velocity { speed_m_per_s } => r.column(2) * speed_m_per_s,
            NormalReference::Force { .. } => Vector3::zeros(),
        };
        let jac = self.data.jacobian();
        let djdq = *self.data.jdot_qdot();
        let lambda2 = 1e-6;
        for a in 0..6 {
            for b in 0..6 {
                let mut s = if a == b { lambda2 } else { 0.0 };
                for j in 0..n {
                    s += jac[(a, j)] * jac[(b, j)];
                }
                self.jjt[(a, b)] = s;
            }
        }
        if !cholesky_in_place(&mut self.jjt) {
            self.qd_d.fill(0.0);
            self.qdd_d.fill(0.0);
            return;
        }
        let vd = [reference.velocity + v_normal, reference.angular_velocity];
        let ad = [reference.acceleration, reference.angular_acceleration];
        for pass in 0..2 {
            for k in 0..6 {
                let (blk, i) = (k / 3, k % 3);
                self.y6[k] = if pass == 0 {
                    vd[blk][i]
                } else {
                    ad[blk][i] - djdq[k]
                };
            }
            cholesky_solve_in_place(&self.jjt, &mut self.y6);
            let out = if pass == 0 {
                &mut self.qd_d
            } else {
                &mut self.qdd_d
            };
            for (j, o) in out.iter_mut().enumerate() {
                let mut s = 0.0;
                for k in 0..6 {
                    s += jac[(k, j)] * self.y6[k];
                }
                *o = s;
            }
        }
    }

    /// First-order disturbance observer: `τ̂_d ← τ̂_d + α (τ + J_cᵀ f_c + J_uᵀ f_u − M q̈ − ĉ − ĝ − τ̂_f − τ̂_d)`
    /// with `q̈` from the velocity difference and the sensed contact wrench taken out, so it learns
    /// the model's error and not the contact. Runs before `nle_f` gets the estimate added.
    fn observe_disturbance(&mut self, qd: &[f64], dt: f64) {
        let n = self.n;
        let hz = self.cfg.disturbance_observer_hz;
        if hz <= 0.0 {
            return;
        }
        if !self.dob_ready {
            self.qd_prev[..n].copy_from_slice(qd);
            self.dob_ready = true;
            return;
        }
        let alpha = 1.0 - (-2.0 * std::f64::consts::PI * hz * dt).exp();
        let nc = self.contact.nc();
        let nu = 6 - nc;
        let m = self.data.mass_matrix();
        for i in 0..n {
            // Plant: M q̈ + c + g + τ_d = τ + J_cᵀ f_c + J_uᵀ f_u, so τ_d is what is left over.
            let mut r = self.tau_prev[i] - self.nle_f[i];
            for j in 0..n {
                r -= m[(i, j)] * (qd[j] - self.qd_prev[j]) / dt;
            }
            for c in 0..nc {
                r += self.contact.jc[(c, i)] * self.fc_meas[c];
            }
            for k in 0..nu {
                r += self.contact.ju[(k, i)] * self.fu[k];
            }
            self.tau_dist[i] += alpha * (r - self.tau_dist[i]);
        }
        self.qd_prev[..n].copy_from_slice(qd);
    }

    /// The safe state: hold the pose while the pressing force ramps to zero, then back off along the
    /// probe axis, then hold. Uses no QP (the QP may be what failed).
    fn safe_tick(
        &mut self,
        t: f64,
        arm: &ArmState,
        command: &mut ArmCommand,
        fault: Option<Fault>,
        state_ok: bool,
    ) -> TickReport {
        let n = self.n;
        let measured_force_n = self.last_measured_force;
        let report = move |pose| TickReport {
            fault,
            mode: Mode::Safe,
            measured_force_n,
            commanded_force_n: 0.0,
            probe_pose: pose,
            qp_iterations: 0,
        };
        let Some(safe) = self.safe else {
            *command = ArmCommand::Hold;
            return report(self.last_pose);
        };
        if !state_ok {
            // Nothing trustworthy to compute with: the arm holds where it is.
            *command = ArmCommand::Hold;
            return report(self.last_pose);
        }
        let sc = &self.cfg.safe;
        let elapsed = (t - safe.t_start).max(0.0);
        let ramp_s = if safe.immediate { 0.0 } else { sc.force_ramp_s };
        let ramp = if ramp_s > 0.0 {
            (1.0 - elapsed / ramp_s).max(0.0)
        } else {
            0.0
        };
        let r_hold = safe.hold_pose.rotation.to_rotation_matrix().into_inner();
        let axis = r_hold.column(2).into_owned();
        // The hold point, backed off along −z (out of the back), and never deeper than it was or
        // than the arm is now.
        let hold_depth = axis.dot(&safe.hold_pose.translation.vector);
        // After the force ramp the target backs off at the retract speed, from where it is, to
        // `retract_distance_m` out of the hold point.
        let step = if elapsed >= ramp_s {
            sc.retract_speed_m_per_s * self.period_s
        } else {
            0.0
        };
        // `depth_m` never goes below the floor, so neither does this.
        let floor = hold_depth - sc.retract_distance_m;
        let mut depth = (safe.depth_m - step).max(floor);
        // On the servo, follow the arm out (down to the back-off's end) rather than pull it back
        // in: the target is never deeper than the arm. (The torque-mode fallback is an impedance
        // about the target: following the arm would take its stiffness away.)
        let arm_is_out = self.actuation == Actuation::Servo && {
            self.model
                .forward_kinematics(&mut self.target_data, arm.q());
            let p = self.model.frame_pose(&self.target_data, self.probe);
            let measured_depth = axis.dot(&p.translation.vector);
            let out = measured_depth < depth && measured_depth >= floor;
            if out {
                depth = measured_depth;
            }
            out
        };
        if let Some(s) = self.safe.as_mut() {
            s.depth_m = depth;
        }
        let p_target = safe.hold_pose.translation.vector - axis * (hold_depth - depth);
        if arm_is_out && !safe.limited {
            // The arm is out beyond its target (it was moving out fast when the fault came): the
            // target starts from where the arm is, so the servo does not pull it back in.
            self.q_cmd[..n].copy_from_slice(arm.q());
            self.qd_cmd[..n].fill(0.0);
        }
        let (qs, qds) = self.control_state(arm);
        let (q, qd) = (&qs[..n], &qds[..n]);
        self.model.compute_all(&mut self.data, q, qd, self.probe);
        let pose = *self.data.frame_pose();
        self.last_pose = pose;
        let jac = self.data.jacobian();
        match self.actuation {
            Actuation::Servo => {
                // Resolved rate toward the target pose, on the commanded state.
                let r = pose.rotation.to_rotation_matrix().into_inner();
                let e_p = p_target - pose.translation.vector;
                let e_r = -r * so3::orientation_error(&r, &r_hold);
                let k = 5.0;
                let mut twist = [0.0; 6];
                for i in 0..3 {
                    twist[i] = (k * e_p[i]).clamp(-0.02, 0.02);
                    twist[i + 3] = k * e_r[i];
                }
                let mut y = [0.0; 6];
                self.dls_solve(&twist, &mut y);
                let dt = self.period_s;
                let jac = self.data.jacobian();
                let mut q_out = [0.0; MAX_JOINTS];
                let mut qd_out = [0.0; MAX_JOINTS];
                for j in 0..n {
                    let mut s = 0.0;
                    for k in 0..6 {
                        s += jac[(k, j)] * y[k];
                    }
                    qd_out[j] = s;
                    q_out[j] = self.q_cmd[j] + s * dt;
                }
                if safe.limited {
                    self.qd_cmd = [0.0; MAX_JOINTS];
                    *command = ArmCommand::Hold;
                } else {
                    match self.check_target(&q_out[..n]) {
                        Ok(()) => {
                            self.q_cmd = q_out;
                            self.qd_cmd = qd_out;
                            *command = ArmCommand::Servo { n, q: q_out };
                        }
                        Err(f) => {
                            // The back-off itself would leave the limits: stop where the last
                            // target put the arm, and say why.
                            self.qd_cmd = [0.0; MAX_JOINTS];
                            *command = ArmCommand::Hold;
                            if let Some(s) = self.safe.as_mut() {
                                s.limited = true;
                            }
                            return TickReport {
                                fault: Some(fault.unwrap_or(f)),
                                ..report(pose)
                            };
                        }
                    }
                }
            }
            _ => {
                // Cartesian impedance about the target, a feed-forward of the ramped pressing force,
                // and gravity compensation: τ = c + g + Jᵀ w − D_q q̇.
                let r = pose.rotation.to_rotation_matrix().into_inner();
                let mut v = Vector3::zeros();
                let mut w = Vector3::zeros();
                for j in 0..n {
                    for k in 0..3 {
                        v[k] += jac[(k, j)] * qd[j];
                        w[k] += jac[(k + 3, j)] * qd[j];
                    }
                }
                let e_p = p_target - pose.translation.vector;
                let e_r = -r * so3::orientation_error(&r, &r_hold);
                let f = sc.stiffness_n_per_m * e_p - sc.damping_n_s_per_m * v
                    + axis * (safe.force_at_fault_n * ramp);
                let m = sc.rot_stiffness_nm_per_rad * e_r - sc.rot_damping_nm_s_per_rad * w;
                let wrench = Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z);
                let mut tau = [0.0; MAX_JOINTS];
                let nle = self.data.nle();
                for j in 0..n {
                    let mut s = nle[j] + safe.tau_dist[j] - sc.joint_damping_nm_s_per_rad * qd[j];
                    for k in 0..6 {
                        s += jac[(k, j)] * wrench[k];
                    }
                    tau[j] = s.clamp(self.u_min[j], self.u_max[j]);
                }
                *command = ArmCommand::Torque { n, tau };
            }
        }
        report(pose)
    }

    /// Whether a servo target may be sent: finite, every joint inside its limits less the margin,
    /// and the probe origin at that target inside the workspace box.
    fn check_target(&mut self, q: &[f64]) -> Result<(), Fault> {
        if !q.iter().all(|v| v.is_finite()) {
            return Err(Fault::QpNonFiniteData);
        }
        self.check_joints(q)?;
        self.model.forward_kinematics(&mut self.target_data, q);
        let p = self
            .model
            .frame_pose(&self.target_data, self.probe)
            .translation
            .vector;
        self.check_workspace(&p)
    }

    fn check_joints(&self, q: &[f64]) -> Result<(), Fault> {
        for (j, (&v, &(lo, hi))) in q.iter().zip(&self.joint_bounds).enumerate() {
            if !(v >= lo && v <= hi) {
                return Err(Fault::JointLimit {
                    joint: j as u8,
                    q_rad: v,
                    bound_rad: if v < lo { lo } else { hi },
                });
            }
        }
        Ok(())
    }

    fn check_workspace(&self, p: &Vector3<f64>) -> Result<(), Fault> {
        let l = &self.cfg.limits;
        for k in 0..3 {
            let (lo, hi) = (l.workspace_min_m[k], l.workspace_max_m[k]);
            if !(p[k] >= lo && p[k] <= hi) {
                return Err(Fault::Workspace {
                    axis: k as u8,
                    position_m: p[k],
                    bound_m: if p[k] < lo { lo } else { hi },
                });
            }
        }
        Ok(())
    }

    /// `y = (J Jᵀ + λ² I)⁻¹ x` with the current Jacobian.
    fn dls_solve(&mut self, x: &[f64; 6], y: &mut [f64; 6]) {
        let n = self.n;
        let jac = self.data.jacobian();
        for a in 0..6 {
            for b in 0..6 {
                let mut s = if a == b { 1e-4 } else { 0.0 };
                for j in 0..n {
                    s += jac[(a, j)] * jac[(b, j)];
                }
                self.jjt[(a, b)] = s;
            }
        }
        if !cholesky_in_place(&mut self.jjt) {
            *y = [0.0; 6];
            return;
        }
        for k in 0..6 {
            self.y6[k] = x[k];
        }
        cholesky_solve_in_place(&self.jjt, &mut self.y6);
        for k in 0..6 {
            y[k] = self.y6[k];
        }
    }

    /// The sensed moment on the probe about its origin (probe axes) at the last tick, N·m.
    pub fn contact_moment(&self) -> Vector3<f64> {
        Vector3::new(
            self.last_contact_wrench[3],
            self.last_contact_wrench[4],
            self.last_contact_wrench[5],
        )
    }

    /// The force measured by the last tick, N.
    pub fn measured_force_n(&self) -> f64 {
        self.last_measured_force
    }
}

/// Inverts a symmetric positive-definite matrix through its Cholesky factor; `a` is overwritten by
/// the factor. Returns `false` if `a` is not positive definite.
fn invert_spd(a: &mut DMatrix<f64>, inv: &mut DMatrix<f64>) -> bool {
    if !cholesky_in_place(a) {
        return false;
    }
    let n = a.nrows();
    for c in 0..n {
        // Solve L Lᵀ x = e_c column by column, in place in `inv`.
        for i in 0..n {
            let mut s = if i == c { 1.0 } else { 0.0 };
            for k in 0..i {
                s -= a[(i, k)] * inv[(k, c)];
            }
            inv[(i, c)] = s / a[(i, i)];
        }
        for i in (0..n).rev() {
            let mut s = inv[(i, c)];
            for k in (i + 1)..n {
                s -= a[(k, i)] * inv[(k, c)];
            }
            inv[(i, c)] = s / a[(i, i)];
        }
    }
    true
}
