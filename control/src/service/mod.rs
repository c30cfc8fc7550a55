//! The robot service: one long-lived real-time thread that owns the hardware and the controller,
//! and the non-real-time handle the server talks to.
//!
//! ```text
//!  server threads                          spinesweep-rt (std::thread, fixed period)
//!  ──────────────                          ─────────────────────────────────────────
//!  RobotService::start_scan ── Command ──▶  [1-slot channel] applied at a cycle boundary
//!                            ◀── Ack ─────  [1-slot channel] accepted / refused, with why
//!  RobotService::subscribe   ◀── Sample ──  TelemetryRing: lock-free seqlock slots, every tick
//!  RobotService::next_event  ◀── Event ───  [bounded channel] scan finished (its records), frames
//!  (frame buffers go back)   ── Frame ───▶  [pool] ──▶ spinesweep-us (the ultrasound machine)
//!                                           renders and detects; the loop sends it the probe pose
//!                                           and takes back the detection and the frame (bounded
//!                                           channels, `try_` on the loop's side)
//! ```
//!
//! ## Where the code runs
//!
//! The files are split by the thread that runs them, named as ros2_control names the two halves:
//! **prepare** on the caller's thread, **perform** on the loop's.
//!
//! | file | thread | what |
//! |---|---|---|
//! | `handle.rs` | caller (prepare) | [`RobotService`]: builds the backend, the controller, the channels, each scan and demonstration; takes them back and frees them |
//! | `cycle.rs` | loop (perform) | `ServiceCycle`: read → supervise → reference → tick → record → publish → write, every period |
//! | `supervisor.rs` | loop | the one supervisor: watchdog and device status, overruns, heartbeat, back region, zeroing; at most one fault per cycle |
//! | `scan.rs` | loop | a scan's phase machine as plain functions of the phase and the tick's inputs |
//! | `task.rs` | both | `ScanTask`: `new` and `into_result` on the caller, the rest on the loop |
//! | `telemetry.rs` | loop writes, anyone reads | [`Sample`], the lock-free ring, fault codes |
//! | `ending.rs` | loop | how the loop ends: shutdown and disconnect through the safe state, a panic caught and handed to the fallback |
//! | `fallback.rs` | both | the back-off after a panic, without the controller: built by the handle, run by the loop |
//! | `io.rs` | loop | [`io::HardwareIo`] (the cycle's reads and writes) and the [`Watchdog`] |
//! | `record.rs` | both | what a scan records and hands back ([`ScanResult`]) |
//! | `imaging.rs` | ultrasound thread | the simulated ultrasound machine: rendering and detection |
//! | `demo.rs` | both | a demonstration, like a scan |
//!
//! A line of code on the loop's side may read and write the hardware, call the controller, move
//! boxed tasks in and out, append to records whose capacity was reserved, and use channels with
//! `try_` only. It may not allocate, free, lock, log, sleep or panic — except at [`Speed::Max`], a
//! simulated clock, where the loop waits for the recorder and the imager so that batch runs and
//! tests lose nothing. Everything that allocates happens on the caller's thread: a scan (guidance,
//! ultrasound renderer, detector, its record buffers with their capacity reserved) is built by
//! [`RobotService::start_scan`] and moved into the loop; when it ends it is moved back out in a
//! [`ServiceEvent::ScanFinished`] with what it recorded, so even its memory is freed off the
//! real-time thread. A full channel drops a telemetry sample or a frame (counted).
//!
//! Between scans the controller holds the probe where it is. An abort, or any fault the
//! supervisor or the controller raises, sends the controller to its safe state (force ramped to
//! zero, probe backed off along its axis, hold) and ends the scan. Fault injection is not here: it
//! wraps the hardware ([`crate::inject::Injecting`]) and acts through the operator's command path
//! ([`Operator`]).

use crate::bounds::OutOfRange;
use crate::controller::ControllerConfig;
use crate::detector::DetectorConfig;
use crate::guidance::{GuidanceConfig, FORCE_SETPOINT_N, SWEEP_SPEED_M_PER_S};
use crate::hardware::{Actuation, Hardware};
use crate::lfd::schedule::GainSchedule;
use crate::model::RobotModel;
use crate::phantom::Phantom;
use crate::recon::ProbeCalibration;
use crate::rt::Speed;
use crate::sim::SimConfig;
use crate::ultrasound::UltrasoundConfig;
use std::sync::Arc;
use std::time::Duration;

mod cycle;
mod demo;
mod ending;
mod fallback;
mod handle;
mod imaging;
pub mod io;
pub mod record;
mod scan;
mod supervisor;
mod task;
pub mod telemetry;

pub use demo::{DemoEnd, DemoRequest, DemoResult};
pub use handle::{Operator, RobotService};
pub use imaging::{DetectionFilter, Steer};
pub use io::Watchdog;
pub use record::{
    ErrorFigures, FinalState, FrameMsg, FrameRecord, ScanEnd, ScanResult, ScanRow,
    RETRACT_FROM_MODEL, RETRACT_FROM_TRUTH,
};
pub use telemetry::*;

use demo::DemoTask;
use task::ScanTask;

/// The backend the loop runs on: the embedded simulator or the configured drivers.
pub type Backend = Box<dyn Hardware>;

/// Fault code of an operator's abort (`Fault::External { code }`).
pub const ABORT_CODE: u16 = 0xAB;

/// Everything the service needs to start.
#[derive(Clone)]
pub struct ServiceConfig {
    pub model: RobotModel,
    /// The back being scanned (the simulator's surface and ultrasound phantom).
    pub phantom: Phantom,
    pub actuation: Actuation,
    pub speed: Speed,
    pub rt_priority: Option<u8>,
    pub seed: u64,
    pub controller: ControllerConfig,
    pub guidance: GuidanceConfig,
    pub sim: SimConfig,
    pub ultrasound: UltrasoundConfig,
    pub detector: DetectorConfig,
    /// Telemetry ring length, samples (one per tick).
    pub telemetry_capacity: usize,
    /// Frame buffers circulating between the loop and the server.
    pub frame_pool: usize,
    /// The loop's checks of the sensor's and the arm's freshness and of saturation.
    pub watchdog: Watchdog,
    /// A scan that asks for the operator's heartbeat faults after this long without one, s.
    pub heartbeat_timeout_s: f64,
    /// In real time, this many overruns in a row fault the running scan.
    pub max_consecutive_overruns: u64,
    /// The probe calibration (image pixel → probe frame) the scan's frames are to be placed in
    /// space with. `None`: none was loaded, and a scan refuses to start. The default is the
    /// simulated probe's own geometry, exact on the simulator; a real probe needs its measured
    /// calibration (the `[probe_calibration]` table).
    pub probe_calibration: Option<ProbeCalibration>,
}

impl ServiceConfig {
    /// Defaults for everything but the model, the phantom and the actuation.
    pub fn new(model: RobotModel, phantom: Phantom, actuation: Actuation) -> Self {
        Self {
            model,
            phantom,
            actuation,
            speed: Speed::Realtime,
            rt_priority: None,
            seed: 1,
            controller: ControllerConfig::default(),
            guidance: GuidanceConfig::default(),
            sim: SimConfig::default(),
            ultrasound: UltrasoundConfig::default(),
            detector: DetectorConfig::default(),
            telemetry_capacity: 8192,
            frame_pool: 32,
            watchdog: Watchdog::default(),
            heartbeat_timeout_s: 2.0,
            max_consecutive_overruns: 10,
            probe_calibration: Some(ProbeCalibration::default()),
        }
    }
}

/// Pre-scan check: a scan's frames must be placeable in space, so a valid probe calibration must
/// be loaded.
fn calibration_loaded(cfg: &ServiceConfig) -> Result<(), CommandError> {
    match &cfg.probe_calibration {
        None => Err(CommandError::Refused(
            "no probe calibration is loaded (a [probe_calibration] table)",
        )),
        Some(c) if c.validate().is_err() => {
            Err(CommandError::Refused("the probe calibration is not valid"))
        }
        Some(_) => Ok(()),
    }
}

/// What a scan should do.
#[derive(Clone)]
pub struct ScanRequest {
    /// The caller's id, echoed in telemetry and events.
    pub scan_id: i64,
    pub force_n: f64,
    pub speed_m_per_s: f64,
    /// Start height above L5 along the spine, m.
    pub start_s_m: f64,
    /// Sweep length, m (`None`: to T1).
    pub length_m: Option<f64>,
    /// Lateral error of the start point, m (toward the patient's right).
    pub start_lateral_m: f64,
    /// A learned impedance schedule, read at the scan's progress.
    pub profile: Option<GainSchedule>,
    /// Whether the scan needs the operator's heartbeat ([`RobotService::heartbeat`]) at least
    /// every `heartbeat_timeout_s`.
    pub heartbeat: bool,
    /// Something between the detector and the guidance (fault injection's stuck detector), run on
    /// the ultrasound thread.
    pub detection_filter: Option<Arc<dyn DetectionFilter>>,
}

impl ScanRequest {
    pub fn new(scan_id: i64, force_n: f64) -> Self {
        Self {
            scan_id,
            force_n,
            speed_m_per_s: GuidanceConfig::default().speed_m_per_s,
            start_s_m: 0.0,
            length_m: None,
            start_lateral_m: 0.0,
            profile: None,
            heartbeat: false,
            detection_filter: None,
        }
    }
}

/// Why the service could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The guidance table of the configuration is not usable.
    #[error(transparent)]
    Guidance(#[from] OutOfRange),
    /// The ultrasound table of the configuration is not usable (the renderer's reason).
    #[error(transparent)]
    Ultrasound(crate::ultrasound::UltrasoundError),
    #[error(transparent)]
    Controller(#[from] crate::controller::ControllerError),
    #[error(transparent)]
    Simulator(#[from] crate::sim::SimError),
    #[error("cannot fill the frame pool")]
    FramePool,
    #[error("no frame '{0}' in the robot model")]
    NoProbeFrame(String),
    /// The phantom's back is out of the arm's reach (the reach check's reason).
    #[error(transparent)]
    Unreachable(crate::phantom::ReachError),
    #[error("park pose unreachable: {0}")]
    ParkUnreachable(crate::ik::IkError),
    /// The scan to start with was refused.
    #[error(transparent)]
    Command(#[from] CommandError),
    #[error("the drivers run on the wall clock: use speed realtime")]
    DriversNeedRealtime,
    #[error("the arm is driven in servo mode; {0:?} actuation needs the simulator")]
    DriversNeedServo(Actuation),
    #[error("cannot activate the arm: {0}")]
    Activate(#[from] crate::hardware::HardwareError),
    #[error("the arm sent no state within 1 s ({0:?})")]
    NoArmState(crate::hardware::CycleStatus),
    #[error("cannot start the {thread} thread: {source}")]
    Thread {
        thread: &'static str,
        source: std::io::Error,
    },
}

/// Why a scan or demonstration request is wrong (checked on the caller's thread, before anything
/// is sent to the loop).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RequestError {
    #[error("force setpoint {force_n} N is outside [{}, {}] N", FORCE_SETPOINT_N.0, FORCE_SETPOINT_N.1)]
    ForceSetpoint { force_n: f64 },
    #[error("speed {m_per_s} m/s is outside [{}, {}] m/s", SWEEP_SPEED_M_PER_S.0, SWEEP_SPEED_M_PER_S.1)]
    Speed { m_per_s: f64 },
    #[error("start {start_m} m is outside the phantom's {spine_m} m spine")]
    Start { start_m: f64, spine_m: f64 },
    #[error(
        "scan length {length_m} m from {start_m} m does not fit the phantom's {spine_m} m spine"
    )]
    Length {
        length_m: f64,
        start_m: f64,
        spine_m: f64,
    },
    #[error("start lateral offset {0} m is outside ±0.03 m")]
    StartLateral(f64),
    #[error("longest recording {0} s is outside (0, 600] s")]
    LongestRecording(f64),
    #[error("sample period {0} s is outside [0.004, 1] s")]
    SamplePeriod(f64),
    /// The ultrasound machine refused its configuration (its reason).
    #[error(transparent)]
    Ultrasound(crate::ultrasound::UltrasoundError),
    /// The detector refused its configuration (its reason).
    #[error(transparent)]
    Detector(crate::detector::DetectorError),
    #[error(transparent)]
    Guidance(#[from] OutOfRange),
    #[error(transparent)]
    Demonstration(#[from] crate::demonstration::DemonstrationError),
    #[error("no frame '{0}' in the robot model")]
    NoProbeFrame(String),
}

/// Why a command was not carried out.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// The request itself is wrong (nothing was sent to the loop).
    #[error(transparent)]
    Invalid(#[from] RequestError),
    /// The loop refused it in its current state (e.g. a scan is already running).
    #[error("refused: {0}")]
    Refused(&'static str),
    /// The loop did not acknowledge within the timeout.
    #[error("the control thread did not answer within {0:?}")]
    Timeout(Duration),
    /// The loop has stopped.
    #[error("the control thread is not running")]
    Stopped,
}

/// What the loop reports besides telemetry.
pub enum ServiceEvent {
    Frame(FrameMsg),
    ScanFinished(Box<ScanResult>),
    DemoFinished(Box<DemoResult>),
}

/// What travels from the loop to the handle: a finished (or refused) scan goes back as the task
/// itself, so that turning it into a [`ScanResult`] — and freeing it — happens on the caller's
/// thread.
enum Internal {
    Frame(FrameMsg),
    Finished(Box<ScanTask>),
    Refused(Box<ScanTask>),
    DemoFinished(Box<DemoTask>),
    DemoRefused(Box<DemoTask>),
}

/// What the caller (the handle, or an [`Operator`]) asks of the loop.
enum Command {
    StartScan(Box<ScanTask>),
    StartDemo(Box<DemoTask>),
    StopDemo,
    /// When the caller sent it, for the reaction time.
    Abort(std::time::Instant),
    /// The next QP is given crossing force bounds (fault injection: the solver's failure path).
    FailNextQp,
    /// The loop's update panics (fault injection: `loop-panic`, the path a bug would take).
    Panic,
    /// The loop ends once what it is doing has ended in the safe state.
    Shutdown,
}

type Ack = Result<(), &'static str>;
