//! Hardware traits: what the real-time loop needs from an arm and a force/torque sensor.
//!
//! As in ros2_control, each trait splits the **lifecycle** (`configure`, `activate`, `deactivate`:
//! may block, may allocate, may fail, never called from the real-time loop) from the **cycle**
//! (`read`, `write`: called once per period from the real-time thread; they must not block, allocate
//! or panic, and they report trouble by returning a [`CycleStatus`]).
//!
//! The embedded simulator, the xArm TCP driver and the FT300 driver all implement these traits; the
//! controller cannot tell them apart.

use nalgebra::Vector6;

/// Maximum number of joints any backend reports. Arrays of this size keep the cycle allocation-free.
pub const MAX_JOINTS: usize = 7;

/// How the arm is driven.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Actuation {
    /// Joint torques applied directly (simulator; research arms with a torque interface).
    Torque,
    /// Joint position targets streamed at a fixed rate (the xArm's servo mode, mode 1).
    Servo,
    /// Gravity compensation / manual guidance (the xArm's mode 2): the arm is moved by hand.
    Manual,
}

impl std::fmt::Display for Actuation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Actuation {
    /// The name a configuration file and the command line use (`torque`, `servo`, `manual`).
    pub fn name(self) -> &'static str {
        match self {
            Actuation::Torque => "torque",
            Actuation::Servo => "servo",
            Actuation::Manual => "manual",
        }
    }

    /// The control period this actuation runs at, in seconds.
    pub fn period_s(self) -> f64 {
        match self {
            Actuation::Torque => 0.001,
            Actuation::Servo | Actuation::Manual => 0.004,
        }
    }
}

/// Result of one cycle call. Anything but `Ok` makes the loop go to its safe state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CycleStatus {
    Ok,
    /// No fresh data this cycle (e.g. the sensor's 100 Hz sample has not changed); not a fault.
    Stale,
    /// The device reported an error (a code from the device, if any).
    DeviceError(u16),
    /// The link to the device is broken or timed out.
    Disconnected,
    /// The value read is not finite or out of the device's range.
    InvalidData,
}

impl CycleStatus {
    pub fn is_fault(self) -> bool {
        !matches!(self, CycleStatus::Ok | CycleStatus::Stale)
    }
}

/// Why a lifecycle transition failed.
#[derive(Debug, thiserror::Error)]
pub enum HardwareError {
    #[error("cannot connect to {device}: {reason}")]
    Connect { device: String, reason: String },
    #[error("{device} refused the request: {reason}")]
    Refused { device: String, reason: String },
    #[error("{device}: {reason}")]
    Other { device: String, reason: String },
}

/// The arm's measured state at one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    /// Time of the measurement, seconds on the loop's clock.
    pub t: f64,
    pub n: usize,
    /// Joint positions, rad.
    pub q: [f64; MAX_JOINTS],
    /// Joint velocities, rad/s (measured, or estimated by the driver).
    pub qd: [f64; MAX_JOINTS],
    /// Joint torques as the arm reports them (estimates from motor currents on the xArm), N·m.
    pub tau: [f64; MAX_JOINTS],
}

impl ArmState {
    pub fn new(n: usize) -> Self {
        Self {
            t: 0.0,
            n,
            q: [0.0; MAX_JOINTS],
            qd: [0.0; MAX_JOINTS],
            tau: [0.0; MAX_JOINTS],
        }
    }
    pub fn q(&self) -> &[f64] {
        &self.q[..self.n]
    }
    pub fn qd(&self) -> &[f64] {
        &self.qd[..self.n]
    }
}

/// The command written to the arm at one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ArmCommand {
    /// Joint torques, N·m.
    Torque { n: usize, tau: [f64; MAX_JOINTS] },
    /// Joint position targets, rad.
    Servo { n: usize, q: [f64; MAX_JOINTS] },
    /// Nothing new: the arm holds (servo) or applies gravity compensation (torque/manual).
    Hold,
}

/// One force/torque sample as the sensor reports it, in the sensor's own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WrenchSample {
    /// Time the sample was taken, seconds on the loop's clock.
    pub t: f64,
    /// Increments with every new sample from the device.
    pub seq: u64,
    /// `[fx, fy, fz, mx, my, mz]` in N and N·m, sensor frame, after the device's own zeroing.
    pub wrench: Vector6<f64>,
}

impl Default for WrenchSample {
    fn default() -> Self {
        Self {
            t: 0.0,
            seq: 0,
            wrench: Vector6::zeros(),
        }
    }
}

/// A robot arm.
pub trait Arm: Send {
    /// Lifecycle: connect, check the model matches, read limits. Not real-time.
    fn configure(&mut self) -> Result<(), HardwareError>;
    /// Lifecycle: enable the motors in the given actuation. Not real-time.
    fn activate(&mut self, actuation: Actuation) -> Result<(), HardwareError>;
    /// Lifecycle: stop streaming and leave the arm holding its position. Not real-time.
    fn deactivate(&mut self) -> Result<(), HardwareError>;
    /// Number of joints.
    fn joint_count(&self) -> usize;
    /// Cycle: the latest state at loop time `t`. Real-time: must not block, allocate or panic.
    fn read(&mut self, t: f64, state: &mut ArmState) -> CycleStatus;
    /// Cycle: send this cycle's command. Real-time: must not block, allocate or panic.
    fn write(&mut self, t: f64, command: &ArmCommand) -> CycleStatus;
}

/// A six-axis force/torque sensor.
pub trait ForceSensor: Send {
    /// Lifecycle: open the port, start the data stream. Not real-time.
    fn configure(&mut self) -> Result<(), HardwareError>;
    /// Lifecycle: stop the stream, close the port. Not real-time.
    fn deactivate(&mut self) -> Result<(), HardwareError>;
    /// Cycle: the latest sample at loop time `t` (`Stale` if it is the same as last cycle).
    /// Real-time: must not block, allocate or panic.
    fn read(&mut self, t: f64, sample: &mut WrenchSample) -> CycleStatus;
}

/// Ground truth that only a simulator can give, for metrics and tests (never for control).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    /// Simulation time, s.
    pub t: f64,
    /// Pose of the probe frame in the base frame.
    pub probe_pose: nalgebra::Isometry3<f64>,
    /// Wrench the surface exerts on the probe, `[force; torque about the probe origin]`, world-aligned.
    pub contact_wrench: Vector6<f64>,
    /// Normal force the probe presses on the surface with, N (≥ 0; zero out of contact).
    pub contact_normal_force: f64,
    /// Whether any part of the probe face touches the surface.
    pub in_contact: bool,
    /// The contact's stiffness along the probe axis `a`, `aᵀ K_pp a` with `K_pp` the translational
    /// block of the contact model's `−∂w/∂x`, N/m: what pressing the face 1 m further along its
    /// axis would add to the force, with the points in contact now (less than the material's
    /// stiffness while only part of the face touches a curved back). 0 out of contact.
    pub contact_stiffness_n_per_m: f64,
}

/// A change to the world only a simulator can make (fault-injection tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Disturbance {
    /// The surface the probe touches moves by `shift` (base frame, m) from where it is, smoothly
    /// over `duration_s` from now, the contact feeling its velocity (a patient's movement).
    SurfaceMove {
        shift: nalgebra::Vector3<f64>,
        duration_s: f64,
    },
}

/// A simulated person's hand on the arm's handle, for demonstrations in manual mode (a real arm is
/// moved by a real hand, and has none of this).
pub trait Hand {
    /// The wrench the hand applies at the probe, `[force; torque]` world-aligned, N and N·m, from
    /// now on. Real-time: must not block, allocate or panic.
    fn set_wrench(&mut self, wrench: Vector6<f64>);
    /// Whether the hand holds the handle above the force/torque sensor (the sensor then measures
    /// the contact alone) or the probe below it.
    fn hold_above_sensor(&mut self, above: bool);
}

/// Everything the real-time loop drives: an arm and a force/torque sensor.
///
/// The loop reads and writes through [`Hardware::read_arm`], [`Hardware::read_sensor`] and
/// [`Hardware::write_arm`], which go to the devices unless a decorator stands in between (as
/// [`crate::inject::Injecting`] does, the way openrr wraps a client in a `JointPositionLimiter`).
pub trait Hardware: Send {
    /// The arm, for its lifecycle calls (and its cycle calls, by default).
    fn arm(&mut self) -> &mut dyn Arm;
    /// The sensor, for its lifecycle calls (and its cycle calls, by default).
    fn sensor(&mut self) -> &mut dyn ForceSensor;
    /// Cycle: the arm's state at loop time `t` ([`Arm::read`]). Real-time.
    fn read_arm(&mut self, t: f64, state: &mut ArmState) -> CycleStatus {
        self.arm().read(t, state)
    }
    /// Cycle: the sensor's latest sample at loop time `t` ([`ForceSensor::read`]). Real-time.
    fn read_sensor(&mut self, t: f64, sample: &mut WrenchSample) -> CycleStatus {
        self.sensor().read(t, sample)
    }
    /// Cycle: this period's command to the arm ([`Arm::write`]). Real-time.
    fn write_arm(&mut self, t: f64, command: &ArmCommand) -> CycleStatus {
        self.arm().write(t, command)
    }
    /// Ground truth, where the backend has it (the simulator); `None` on real hardware.
    fn truth(&self) -> Option<Truth> {
        None
    }
    /// Applies a disturbance; `false` if this backend cannot (real hardware). Real-time safe.
    fn disturb(&mut self, _d: &Disturbance) -> bool {
        false
    }
    /// A simulated hand, where the backend has one (the simulator); `None` on real hardware.
    fn hand(&mut self) -> Option<&mut dyn Hand> {
        None
    }
}

/// A boxed backend is a backend: the service runs on whichever one the configuration names (the
/// simulator, or the drivers), behind one pointer.
impl<H: Hardware + ?Sized> Hardware for Box<H> {
    fn arm(&mut self) -> &mut dyn Arm {
        (**self).arm()
    }
    fn sensor(&mut self) -> &mut dyn ForceSensor {
        (**self).sensor()
    }
    fn read_arm(&mut self, t: f64, state: &mut ArmState) -> CycleStatus {
        (**self).read_arm(t, state)
    }
    fn read_sensor(&mut self, t: f64, sample: &mut WrenchSample) -> CycleStatus {
        (**self).read_sensor(t, sample)
    }
    fn write_arm(&mut self, t: f64, command: &ArmCommand) -> CycleStatus {
        (**self).write_arm(t, command)
    }
    fn truth(&self) -> Option<Truth> {
        (**self).truth()
    }
    fn disturb(&mut self, d: &Disturbance) -> bool {
        (**self).disturb(d)
    }
    fn hand(&mut self) -> Option<&mut dyn Hand> {
        (**self).hand()
    }
}
