//! What a tick reports: the fault that sent the controller to its safe state (as data, with the
//! values that triggered it, for the operator), the mode, and the tick's figures.

use super::qp::QpStatus;
use nalgebra::Isometry3;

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
    /// A servo target would move `joint` (0-based) at `qd_rad_s`, beyond its URDF velocity limit
    /// `limit_rad_s`. Not sent.
    JointSpeed {
        joint: u8,
        qd_rad_s: f64,
        limit_rad_s: f64,
    },
    /// A servo target would accelerate `joint` (0-based) at `qdd_rad_s2`, beyond
    /// `limits.joint_accel_max_rad_s2` (`limit_rad_s2`). Not sent.
    JointAccel {
        joint: u8,
        qdd_rad_s2: f64,
        limit_rad_s2: f64,
    },
    /// The control loop's update panicked: the controller is not used again, and a fallback
    /// without the QP backs the probe off from the last measured pose.
    LoopPanic,
    /// The control thread was asked to stop (its handle's shutdown or drop, or the command channel
    /// disconnected): the scan is aborted through the safe state before the thread ends.
    Shutdown,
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
            Fault::JointSpeed {
                joint,
                qd_rad_s,
                limit_rad_s,
            } => write!(
                f,
                "joint {} target moves at {qd_rad_s:.2} rad/s, beyond its velocity limit ({limit_rad_s:.2} rad/s); not sent",
                joint + 1
            ),
            Fault::JointAccel {
                joint,
                qdd_rad_s2,
                limit_rad_s2,
            } => write!(
                f,
                "joint {} target accelerates at {qdd_rad_s2:.1} rad/s², beyond the limit ({limit_rad_s2:.1} rad/s²); not sent",
                joint + 1
            ),
            Fault::LoopPanic => f.write_str(
                "control loop panic: the controller was stopped and a fallback without the QP backed the probe off",
            ),
            Fault::Shutdown => f.write_str(
                "the control thread was stopped (shutdown): the probe was backed off first",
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
    /// The probe face's pose: `probe_pose` moved back along the probe axis by the compliant
    /// holder's compression under the measured force (equal to `probe_pose` on a rigid tool).
    /// Where images are taken; targets and holds stay in the probe frame.
    pub face_pose: Isometry3<f64>,
    pub qp_iterations: u32,
    /// The back's contact stiffness as the controller estimates it (or as configured), N/m; 0
    /// before any estimate. See [`super::Controller::stiffness_estimate_n_per_m`].
    pub stiffness_estimate_n_per_m: f64,
}
