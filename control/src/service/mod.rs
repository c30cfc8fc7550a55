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
//! Everything that allocates happens on the caller's thread: a scan (guidance, ultrasound renderer,
//! detector, its record buffers with their capacity reserved) is built by
//! [`RobotService::start_scan`] and moved into the loop; when it ends it is moved back out in a
//! [`ServiceEvent::ScanFinished`] with what it recorded, so even its memory is freed off the
//! real-time thread. The loop never waits on the server: every channel operation on its side is a
//! `try_`; a full channel drops a telemetry sample or a frame (counted) — except at
//! [`Speed::Max`], a simulated clock, where the loop waits for the recorder instead so that batch
//! runs and tests lose nothing.
//!
//! Between scans the controller holds the probe where it is. A scan: transit from wherever the
//! probe is to 8 cm above the start point (minimum jerk) and down to 5 mm above the skin, zero the
//! sensor, approach until touch, ramp the force and settle, sweep up the spine under guidance, then
//! ramp the force down and lift 3 cm off. An abort (or any fault) sends the controller to its safe
//! state (force ramped to zero, probe backed off along its axis, hold) and ends the scan.

use crate::controller::{
    Controller, ControllerConfig, ControllerError, Fault, Mode, NormalReference, Reference,
};
use crate::detector::{Detection, DetectorConfig, SpinousDetector};
use crate::experiments::board::ErrorFigures;
use crate::experiments::scan::{FrameRecord, ScanRow};
use crate::experiments::{push_bounded, Watchdog};
use crate::guidance::{Guidance, GuidanceConfig};
use crate::hardware::{Actuation, Hardware};
use crate::hardware::{CycleStatus, Disturbance, WrenchSample};
use crate::hw::ft300_proto;
use crate::hw::slot::{f64_to_word, word_to_f64, SeqSlot, Words};
use crate::inject::{InjectKind, Injection};
use crate::lfd::schedule::{GainSchedule, ScheduleInput};
use crate::model::RobotModel;
use crate::phantom::{Phantom, ProbePlacement};
use crate::recon::ProbeCalibration;
use crate::rt::{self, Cycle, Flow, LoopStats, Speed};
use crate::sim::{SimConfig, Simulator};

/// The backend the loop runs on: the embedded simulator or the configured drivers.
pub type Backend = Box<dyn Hardware>;
use crate::ultrasound::{Frame, UltrasoundConfig, UltrasoundRenderer};
use imaging::{Acquire, Imaged, Imager, Imaging, ToImager};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TryRecvError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

mod demo;
mod imaging;

use demo::DemoTask;
pub use demo::{DemoEnd, DemoRequest, DemoResult};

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
    /// Faults to inject (tests of the safety paths; see [`crate::inject`]).
    pub injections: Vec<Injection>,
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
            injections: Vec::new(),
        }
    }
}

/// Why a command was not carried out.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandError {
    /// The request itself is wrong (nothing was sent to the loop).
    #[error("{0}")]
    Invalid(String),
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

/// What the loop is doing, as telemetry reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Activity {
    Idle,
    Transit,
    Zeroing,
    Approach,
    Settle,
    Sweep,
    Lift,
    /// The controller's safe state: force ramped down, probe backed off, holding.
    Safe,
    /// A demonstration: the arm in manual mode, moved by hand and recorded.
    Demonstrate,
}

impl Activity {
    fn code(self) -> u64 {
        self as u64
    }
    fn from_code(c: u64) -> Self {
        use Activity::*;
        [
            Idle,
            Transit,
            Zeroing,
            Approach,
            Settle,
            Sweep,
            Lift,
            Safe,
            Demonstrate,
        ]
        .get(c as usize)
        .copied()
        .unwrap_or(Safe)
    }
}

/// One tick's telemetry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Tick number since the service started.
    pub seq: u64,
    /// Loop time, s.
    pub t: f64,
    /// The running scan (`None` between scans).
    pub scan_id: Option<i64>,
    pub activity: Activity,
    /// Code of the last fault (`Fault::External` codes, or one of `FAULT_*`), 0 for none.
    pub fault_code: u16,
    pub q: [f64; 6],
    /// Probe pose from the controller's model: position (m) and quaternion `[w, x, y, z]`.
    pub position: [f64; 3],
    pub quaternion: [f64; 4],
    pub force_measured_n: f64,
    pub force_ref_n: f64,
    /// The simulator's true contact force (NaN on hardware).
    pub force_true_n: f64,
    /// Guidance's filtered lateral offset of the spinous process in the image, m.
    pub lateral_offset_m: f64,
    /// Progress of the sweep, 0–1, and the time it still needs, s.
    pub progress: f64,
    pub eta_s: f64,
    /// Compute time of the last update, µs.
    pub update_us: f64,
    /// Frames and telemetry samples dropped so far because the server was behind.
    pub dropped: u64,
    /// The force/torque sensor's last reading, whole: `[fx, fy, fz, mx, my, mz]` in N and N·m,
    /// sensor frame, as the device gives it (before the controller's zeroing in the air).
    pub ft_wrench: [f64; 6],
}

/// Fault codes in telemetry for the controller's own faults.
pub const FAULT_NON_FINITE: u16 = 0xF1;
pub const FAULT_QP: u16 = 0xF2;
pub const FAULT_FORCE_LIMIT: u16 = 0xF3;
pub const FAULT_SENSOR_SILENT: u16 = 0xF4;
pub const FAULT_SENSOR_SATURATED: u16 = 0xF5;
pub const FAULT_ARM_STALE: u16 = 0xF6;
pub const FAULT_HEARTBEAT: u16 = 0xF7;
pub const FAULT_OVERRUNS: u16 = 0xF8;
pub const FAULT_LIMITS: u16 = 0xF9;
pub const FAULT_OFF_BACK: u16 = 0xFA;
pub const FAULT_ZERO: u16 = 0xFB;

/// The telemetry code of a fault.
pub fn fault_code(f: &Fault) -> u16 {
    match f {
        Fault::NonFiniteMeasurement => FAULT_NON_FINITE,
        Fault::QpFailed { .. } | Fault::QpNonFiniteData => FAULT_QP,
        Fault::ForceLimit { .. } => FAULT_FORCE_LIMIT,
        Fault::JointLimit { .. } | Fault::Workspace { .. } => FAULT_LIMITS,
        Fault::OffBack { .. } => FAULT_OFF_BACK,
        Fault::ZeroFailed { .. } => FAULT_ZERO,
        Fault::External { code } => *code,
        Fault::SensorSilent { .. } => FAULT_SENSOR_SILENT,
        Fault::SensorSaturated { .. } => FAULT_SENSOR_SATURATED,
        Fault::ArmStale { .. } => FAULT_ARM_STALE,
        Fault::Heartbeat { .. } => FAULT_HEARTBEAT,
        Fault::Overruns { .. } => FAULT_OVERRUNS,
    }
}

const SAMPLE_WORDS: usize = 32;

impl Words<SAMPLE_WORDS> for Sample {
    fn to_words(&self, w: &mut [u64; SAMPLE_WORDS]) {
        w[0] = self.seq;
        w[1] = f64_to_word(self.t);
        w[2] = self.scan_id.map_or(u64::MAX, |id| id as u64);
        w[3] = self.activity.code();
        w[4] = u64::from(self.fault_code);
        for i in 0..6 {
            w[5 + i] = f64_to_word(self.q[i]);
        }
        for i in 0..3 {
            w[11 + i] = f64_to_word(self.position[i]);
        }
        for i in 0..4 {
            w[14 + i] = f64_to_word(self.quaternion[i]);
        }
        w[18] = f64_to_word(self.force_measured_n);
        w[19] = f64_to_word(self.force_ref_n);
        w[20] = f64_to_word(self.force_true_n);
        w[21] = f64_to_word(self.lateral_offset_m);
        w[22] = f64_to_word(self.progress);
        w[23] = f64_to_word(self.eta_s);
        w[24] = f64_to_word(self.update_us);
        w[25] = self.dropped;
        for i in 0..6 {
            w[26 + i] = f64_to_word(self.ft_wrench[i]);
        }
    }
    fn from_words(w: &[u64; SAMPLE_WORDS]) -> Self {
        Self {
            seq: w[0],
            t: word_to_f64(w[1]),
            scan_id: (w[2] != u64::MAX).then_some(w[2] as i64),
            activity: Activity::from_code(w[3]),
            fault_code: w[4] as u16,
            q: std::array::from_fn(|i| word_to_f64(w[5 + i])),
            position: std::array::from_fn(|i| word_to_f64(w[11 + i])),
            quaternion: std::array::from_fn(|i| word_to_f64(w[14 + i])),
            force_measured_n: word_to_f64(w[18]),
            force_ref_n: word_to_f64(w[19]),
            force_true_n: word_to_f64(w[20]),
            lateral_offset_m: word_to_f64(w[21]),
            progress: word_to_f64(w[22]),
            eta_s: word_to_f64(w[23]),
            update_us: word_to_f64(w[24]),
            dropped: w[25],
            ft_wrench: std::array::from_fn(|i| word_to_f64(w[26 + i])),
        }
    }
}

/// A ring of seqlock slots with one writer (the loop) and any number of independent readers.
struct TelemetryRing {
    slots: Vec<SeqSlot<SAMPLE_WORDS>>,
    /// Samples written so far.
    head: AtomicU64,
}

impl TelemetryRing {
    fn new(capacity: usize) -> Self {
        Self {
            slots: (0..capacity.max(2)).map(|_| SeqSlot::new()).collect(),
            head: AtomicU64::new(0),
        }
    }
    fn push(&self, s: &Sample) {
        let h = self.head.load(Ordering::Relaxed);
        self.slots[(h % self.slots.len() as u64) as usize].write(s);
        self.head.store(h + 1, Ordering::Release);
    }
}

/// A reader's position in the telemetry. Never blocks the loop; a reader that falls more than the
/// ring's length behind skips ahead and counts what it lost.
pub struct TelemetryCursor {
    ring: Arc<TelemetryRing>,
    next: u64,
    lost: u64,
    /// Shared with the loop when this cursor gates a [`Speed::Max`] run (the recorder).
    progress: Option<Arc<AtomicU64>>,
}

/// `next()` gives the next sample if one was written since, and never blocks. The iterator is not
/// fused: after `None`, a later call may give a sample.
impl Iterator for TelemetryCursor {
    type Item = Sample;

    fn next(&mut self) -> Option<Sample> {
        let len = self.ring.slots.len() as u64;
        loop {
            let head = self.ring.head.load(Ordering::Acquire);
            if self.next >= head {
                return None;
            }
            // Keep a margin of one slot: the writer may be overwriting the oldest.
            if head - self.next >= len {
                let skip_to = head - len + 1;
                self.lost += skip_to - self.next;
                self.next = skip_to;
            }
            let slot = &self.ring.slots[(self.next % len) as usize];
            match slot.try_read::<Sample>() {
                Some((s, _)) if s.seq == self.next => {
                    self.next += 1;
                    if let Some(p) = &self.progress {
                        p.store(self.next, Ordering::Release);
                    }
                    return Some(s);
                }
                // Overwritten meanwhile (or torn): skip it.
                _ => {
                    self.lost += 1;
                    self.next += 1;
                }
            }
        }
    }
}

impl TelemetryCursor {
    /// The newest sample, skipping everything older (for displays).
    pub fn latest(&mut self) -> Option<Sample> {
        let head = self.ring.head.load(Ordering::Acquire);
        if head == 0 {
            return None;
        }
        if head > self.next + 1 {
            self.next = head - 1;
        }
        self.next()
    }

    /// Samples this cursor skipped because it fell behind.
    pub fn lost(&self) -> u64 {
        self.lost
    }
}

/// One ultrasound frame with its pose and detection. Its buffer belongs to the service's pool:
/// give it back with [`RobotService::recycle`] once written out.
pub struct FrameMsg {
    pub scan_id: i64,
    /// Frame number within the scan, from 0.
    pub index: u32,
    pub frame: Frame,
    pub detection: Detection,
    /// The detection's lateral offset and depth in metres, and whether it counts.
    pub offset_m: f64,
    pub depth_m: f64,
    pub confident: bool,
    /// Taken during the sweep: the frames a reconstruction compounds (the scan's
    /// [`ScanResult::frames`] records these, in order).
    pub sweep: bool,
    /// The true lateral offset of a visible spinous process in the image, m (simulator only, for
    /// evaluation; nothing in the loop reads it).
    pub true_offset_m: Option<f64>,
}

/// How a scan ended.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ScanEnd {
    Completed,
    Aborted,
    Faulted {
        fault: Fault,
    },
    /// The probe found no skin within the approach distance.
    NoContact,
}

/// What a scan recorded, handed back when it ends.
pub struct ScanResult {
    pub scan_id: i64,
    pub end: ScanEnd,
    pub force_setpoint_n: f64,
    /// Sweep rows at 50 Hz (empty if the sweep never began).
    pub rows: Vec<ScanRow>,
    pub frames: Vec<FrameRecord>,
    pub faults: Vec<Fault>,
    /// Force against the setpoint over the sweep: the true contact force on the simulator, the
    /// measured one on the drivers (see `force_is_true`).
    pub force: ErrorFigures,
    pub force_is_true: bool,
    /// Lateral error of the probe from the phantom's spinous-process line over the sweep, mm: at
    /// the true probe pose on the simulator, at the model's pose at the measured joints on the
    /// drivers (meaningful when the arm scans that phantom, as the virtual xArm does).
    pub lateral_mm: ErrorFigures,
    /// Sweep duration, s.
    pub duration_s: f64,
    /// For an abort: wall time from the caller's `abort` to the control thread's first safe-state
    /// command (the back-off begins in that same update), s.
    pub abort_reaction_s: Option<f64>,
    /// The largest pressing force of the whole scan, every tick: true on the simulator, measured
    /// on the drivers, N.
    pub peak_force_n: f64,
    /// What each injected fault did.
    pub injections: Vec<InjectionReport>,
}

/// What an injected fault did.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct InjectionReport {
    pub kind: InjectKind,
    /// When it was due, s after the sweep began.
    pub t_s: f64,
    pub value: f64,
    /// Loop time from the fault's onset (for a heartbeat loss: from the moment the heartbeat was
    /// overdue) to the first tick in the safe state, ms; `None` if the loop did not stop.
    pub reaction_ms: Option<f64>,
    /// The largest pressing force from the onset on, N.
    pub peak_force_n: f64,
    /// `faulted`, `aborted`, `survived` (the scan went on and ended by itself), `not reached` (the
    /// scan ended first), `unsupported` (this backend cannot make it), `already stopped`.
    pub outcome: &'static str,
    /// The fault the loop raised for it.
    pub fault: Option<Fault>,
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

enum Command {
    StartScan(Box<ScanTask>),
    StartDemo(Box<DemoTask>),
    StopDemo,
    /// When the caller sent it, for the reaction time.
    Abort(std::time::Instant),
    Shutdown,
}

type Ack = Result<(), &'static str>;

/// The handle: thread-safe, cheap to share behind an `Arc`.
pub struct RobotService {
    cfg: ServiceConfig,
    commands: SyncSender<Command>,
    acks: Mutex<Receiver<Ack>>,
    events: Mutex<Receiver<Internal>>,
    frames_free: SyncSender<Frame>,
    ring: Arc<TelemetryRing>,
    recorder_progress: Arc<AtomicU64>,
    running: Arc<AtomicBool>,
    heartbeats: Arc<AtomicU64>,
    thread: Mutex<Option<std::thread::JoinHandle<(LoopStats, Backend, ServiceCycle)>>>,
    imager: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl RobotService {
    /// Starts the loop on the embedded simulator, the probe parked 8 cm above L5.
    pub fn start(cfg: ServiceConfig) -> Result<Self, String> {
        Self::launch(cfg, None, None)
    }

    /// Starts the loop on the given arm and sensor (the drivers of `[hardware]`: the real devices
    /// or their emulators), holding the probe wherever the arm is. Only in real time and servo
    /// actuation: the xArm has no torque interface and runs on the wall clock. There is no ground
    /// truth then: frames are rendered, and errors measured, at the probe pose of the model at the
    /// measured joints, and force figures come from the measured force.
    pub fn start_on(cfg: ServiceConfig, hardware: Backend) -> Result<Self, String> {
        Self::launch(cfg, None, Some(hardware))
    }

    /// Starts the loop with a scan that begins at its first cycle: a batch run whose every tick,
    /// at [`Speed::Max`], is the same from run to run (with [`RobotService::start_scan`] the scan
    /// begins whenever the command arrives, after some ticks of holding).
    pub fn start_with_scan(cfg: ServiceConfig, req: ScanRequest) -> Result<Self, CommandError> {
        calibration_loaded(&cfg)?;
        let task = ScanTask::new(&cfg, req).map_err(CommandError::Invalid)?;
        Self::launch(cfg, Some(Box::new(task)), None).map_err(CommandError::Invalid)
    }

    /// [`RobotService::start_with_scan`] on the given arm and sensor (see
    /// [`RobotService::start_on`]).
    pub fn start_with_scan_on(
        cfg: ServiceConfig,
        req: ScanRequest,
        hardware: Backend,
    ) -> Result<Self, CommandError> {
        calibration_loaded(&cfg)?;
        let task = ScanTask::new(&cfg, req).map_err(CommandError::Invalid)?;
        Self::launch(cfg, Some(Box::new(task)), Some(hardware)).map_err(CommandError::Invalid)
    }

    fn launch(
        cfg: ServiceConfig,
        task: Option<Box<ScanTask>>,
        hardware: Option<Backend>,
    ) -> Result<Self, String> {
        cfg.guidance.validate()?;
        cfg.ultrasound.validate()?;
        let model = &cfg.model;
        let probe = model
            .frame_id(&cfg.controller.probe_frame)
            .ok_or_else(|| format!("no frame '{}'", cfg.controller.probe_frame))?;
        let reach = cfg.phantom.reach_report(model, probe)?;
        let park = cfg.phantom.probe_pose(&ProbePlacement {
            press_m: -PARK_HEIGHT_M,
            ..Default::default()
        });
        let (q0, hold, hw): (Vec<f64>, Isometry3<f64>, Backend) = match hardware {
            None => {
                let seed_q = reach
                    .q
                    .first()
                    .cloned()
                    .unwrap_or_else(|| vec![0.0; model.nv()]);
                let q0 = crate::ik::solve(model, probe, &park, &seed_q)
                    .map_err(|e| format!("park pose unreachable: {e}"))?;
                let sim = Simulator::new(
                    model,
                    &cfg.sim,
                    Box::new(cfg.phantom.surface().clone()),
                    &q0,
                    cfg.actuation,
                    cfg.seed,
                )
                .map_err(|e| e.to_string())?;
                (q0, park, Box::new(sim))
            }
            Some(mut hw) => {
                if cfg.speed != Speed::Realtime {
                    return Err("the drivers run on the wall clock: use speed realtime".into());
                }
                if cfg.actuation != Actuation::Servo {
                    return Err(format!(
                        "the arm is driven in servo mode; {:?} actuation needs the simulator",
                        cfg.actuation
                    ));
                }
                hw.arm()
                    .activate(cfg.actuation)
                    .map_err(|e| format!("cannot activate the arm: {e}"))?;
                let q0 = first_state(hw.as_mut(), model.nv())?;
                let mut data = crate::model::ModelData::new(model);
                model.forward_kinematics(&mut data, &q0);
                let here = model.frame_pose(&data, probe);
                (q0, here, hw)
            }
        };
        let mut controller_cfg = cfg.controller.clone();
        if controller_cfg.admittance.stiffness_estimate_n_per_m <= 0.0 {
            controller_cfg.admittance.stiffness_estimate_n_per_m =
                cfg.phantom.material().stiffness_n_per_m;
        }
        let mut controller = Controller::new(model.clone(), controller_cfg, cfg.actuation, &q0)
            .map_err(|e: ControllerError| e.to_string())?;
        controller.set_posture(&q0);

        let (cmd_tx, cmd_rx) = sync_channel(1);
        let (ack_tx, ack_rx) = sync_channel(1);
        let event_capacity = cfg.frame_pool + 8;
        let (ev_tx, ev_rx) = sync_channel(event_capacity);
        let (free_tx, free_rx) = sync_channel(cfg.frame_pool);
        let geometry = *UltrasoundRenderer::new(&cfg.phantom, cfg.ultrasound)?.geometry();
        for _ in 0..cfg.frame_pool {
            free_tx
                .try_send(Frame::new(&geometry))
                .map_err(|_| "frame pool".to_string())?;
        }
        let imager = imaging::spawn(free_rx, cfg.speed == Speed::Max)
            .map_err(|e| format!("cannot start the ultrasound thread: {e}"))?;
        let Imager {
            to: imager_tx,
            from: imaged_rx,
            thread: imager_thread,
        } = imager;
        let ring = Arc::new(TelemetryRing::new(cfg.telemetry_capacity));
        let recorder_progress = Arc::new(AtomicU64::new(u64::MAX));
        let running = Arc::new(AtomicBool::new(true));
        let heartbeats = Arc::new(AtomicU64::new(0));
        let cycle = ServiceCycle {
            controller,
            io: crate::experiments::HardwareIo::new(model.nv()).with_watchdog(cfg.watchdog),
            hold,
            task,
            demo: None,
            pending_demo: None,
            commands: cmd_rx,
            acks: ack_tx,
            events: ev_tx,
            pending_result: None,
            imager: imager_tx,
            imaged: imaged_rx,
            frames_back: free_tx.clone(),
            ring: ring.clone(),
            recorder_progress: recorder_progress.clone(),
            speed: cfg.speed,
            seq: 0,
            dropped: 0,
            last_fault: 0,
            last_update_us: 0.0,
            last_tick: None,
            heartbeats: heartbeats.clone(),
            max_consecutive_overruns: cfg.max_consecutive_overruns,
            overran: None,
        };
        let period = cfg.actuation.period_s();
        let handle = rt::spawn(period, cfg.speed, u64::MAX, cfg.rt_priority, hw, cycle)
            .map_err(|e| format!("cannot start the real-time thread: {e}"))?;
        Ok(Self {
            cfg,
            commands: cmd_tx,
            acks: Mutex::new(ack_rx),
            events: Mutex::new(ev_rx),
            frames_free: free_tx,
            ring,
            recorder_progress,
            running,
            heartbeats,
            thread: Mutex::new(Some(handle)),
            imager: Mutex::new(Some(imager_thread)),
        })
    }

    pub fn config(&self) -> &ServiceConfig {
        &self.cfg
    }

    /// The force the controller may command at most, N.
    pub fn force_max_n(&self) -> f64 {
        self.cfg.controller.force_max_n
    }

    fn send(&self, cmd: Command, timeout: Duration) -> Result<(), CommandError> {
        if !self.running.load(Ordering::Acquire) {
            return Err(CommandError::Stopped);
        }
        // One command in flight at a time, so that an ack answers the command just sent.
        let acks = self.acks.lock().map_err(|_| CommandError::Stopped)?;
        while acks.try_recv().is_ok() {}
        send_within(&self.commands, cmd, timeout)?;
        match acks.recv_timeout(timeout) {
            Ok(Ok(())) => Ok(()),
            Ok(Err(why)) => Err(CommandError::Refused(why)),
            Err(RecvTimeoutError::Timeout) => Err(CommandError::Timeout(timeout)),
            Err(RecvTimeoutError::Disconnected) => Err(CommandError::Stopped),
        }
    }

    /// Builds a scan (on the caller's thread) and hands it to the loop, which starts it at its next
    /// cycle if no scan is running.
    pub fn start_scan(&self, req: ScanRequest, timeout: Duration) -> Result<(), CommandError> {
        calibration_loaded(&self.cfg)?;
        let task = ScanTask::new(&self.cfg, req).map_err(CommandError::Invalid)?;
        self.send(Command::StartScan(Box::new(task)), timeout)
    }

    /// Builds a demonstration (on the caller's thread) and hands it to the loop, which starts it at
    /// its next cycle if neither a scan nor another demonstration is running.
    pub fn start_demonstration(
        &self,
        req: DemoRequest,
        timeout: Duration,
    ) -> Result<(), CommandError> {
        let task = DemoTask::new(&self.cfg, req).map_err(CommandError::Invalid)?;
        self.send(Command::StartDemo(Box::new(task)), timeout)
    }

    /// Stops the demonstration being recorded: what was recorded is kept, the hand lifts the
    /// probe off, and a [`ServiceEvent::DemoFinished`] follows. Without one it is refused.
    pub fn stop_demonstration(&self, timeout: Duration) -> Result<(), CommandError> {
        self.send(Command::StopDemo, timeout)
    }

    /// Aborts the running scan: the controller enters its safe state (force ramped to zero, probe
    /// backed off along its axis). Acknowledged once the loop has applied it. Without a scan it is
    /// refused.
    pub fn abort(&self, timeout: Duration) -> Result<(), CommandError> {
        self.send(Command::Abort(std::time::Instant::now()), timeout)
    }

    /// A new reader of the telemetry, starting at the newest sample.
    /// The operator's console is alive: a scan that needs the heartbeat faults when none has come
    /// for `heartbeat_timeout_s`. Never blocks.
    pub fn heartbeat(&self) {
        self.heartbeats.fetch_add(1, Ordering::AcqRel);
    }

    pub fn subscribe(&self) -> TelemetryCursor {
        let head = self.ring.head.load(Ordering::Acquire);
        TelemetryCursor {
            ring: self.ring.clone(),
            next: head.saturating_sub(1),
            lost: 0,
            progress: None,
        }
    }

    /// The reader that records: at [`Speed::Max`] the loop waits for it rather than overwrite what
    /// it has not read. Only one should exist; it starts at the newest sample.
    pub fn recorder(&self) -> TelemetryCursor {
        let mut c = self.subscribe();
        self.recorder_progress.store(c.next, Ordering::Release);
        c.progress = Some(self.recorder_progress.clone());
        c
    }

    /// The next event, if any; never blocks.
    pub fn next_event(&self) -> Option<ServiceEvent> {
        let rx = self.events.lock().ok()?;
        loop {
            match rx.try_recv().ok()? {
                Internal::Frame(f) => return Some(ServiceEvent::Frame(f)),
                Internal::Finished(task) => {
                    return Some(ServiceEvent::ScanFinished(task.into_result()))
                }
                Internal::DemoFinished(task) => {
                    return Some(ServiceEvent::DemoFinished(task.into_result()))
                }
                Internal::Refused(task) => drop(task),
                Internal::DemoRefused(task) => drop(task),
            }
        }
    }

    /// Waits up to `timeout` for the next event.
    pub fn wait_event(&self, timeout: Duration) -> Option<ServiceEvent> {
        let rx = self.events.lock().ok()?;
        let deadline = std::time::Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            match rx.recv_timeout(left).ok()? {
                Internal::Frame(f) => return Some(ServiceEvent::Frame(f)),
                Internal::Finished(task) => {
                    return Some(ServiceEvent::ScanFinished(task.into_result()))
                }
                Internal::DemoFinished(task) => {
                    return Some(ServiceEvent::DemoFinished(task.into_result()))
                }
                Internal::Refused(task) => drop(task),
                Internal::DemoRefused(task) => drop(task),
            }
        }
    }

    /// Gives a frame's buffer back to the pool.
    pub fn recycle(&self, frame: Frame) {
        let _ = self.frames_free.try_send(frame);
    }

    /// Stops the loop (the arm holds where it is) and returns its statistics.
    pub fn shutdown(&self) -> Option<LoopStats> {
        if self.running.swap(false, Ordering::AcqRel) {
            let _ = self.commands.send(Command::Shutdown);
        }
        let handle = self.thread.lock().ok()?.take()?;
        let stats = handle.join().ok().map(|(stats, _, _)| stats);
        // The loop's end of the imager's channel went with the loop: the imager ends too.
        if let Some(imager) = self.imager.lock().ok().and_then(|mut g| g.take()) {
            let _ = imager.join();
        }
        stats
    }
}

impl Drop for RobotService {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

/// The arm's first state on the drivers: its report thread may need a few periods after activation.
fn first_state(hw: &mut dyn Hardware, joints: usize) -> Result<Vec<f64>, String> {
    let mut state = crate::hardware::ArmState::new(joints);
    let mut last = crate::hardware::CycleStatus::Stale;
    for _ in 0..100 {
        last = hw.arm().read(0.0, &mut state);
        if !last.is_fault() {
            return Ok(state.q().to_vec());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Err(format!("the arm sent no state within 1 s ({last:?})"))
}

/// `SyncSender::send` with a deadline (std has none): retries `try_send` until it fits. The slot is
/// empty in practice (one command in flight, the loop takes it at its next cycle); it is full only
/// when the loop has stopped taking commands.
fn send_within<T>(tx: &SyncSender<T>, mut value: T, timeout: Duration) -> Result<(), CommandError> {
    let start = std::time::Instant::now();
    loop {
        match tx.try_send(value) {
            Ok(()) => return Ok(()),
            Err(std::sync::mpsc::TrySendError::Disconnected(_)) => {
                return Err(CommandError::Stopped)
            }
            Err(std::sync::mpsc::TrySendError::Full(v)) => {
                if start.elapsed() >= timeout {
                    return Err(CommandError::Timeout(timeout));
                }
                value = v;
                std::thread::sleep(Duration::from_micros(200));
            }
        }
    }
}

const PARK_HEIGHT_M: f64 = 0.08;
const ZERO_S: f64 = 0.3;
/// A zeroing needs at least half the FT300 samples of `ZERO_S` (100 Hz), with no force axis spread
/// more than this (noise is 0.1 N; a touch or a swinging cable shows).
const ZERO_MIN_SAMPLES: u32 = 15;
const ZERO_MAX_STD_N: f64 = 1.0;
const APPROACH_SPEED: f64 = 0.005;
const APPROACH_TIMEOUT_S: f64 = 6.0;
const TOUCH_N: f64 = 1.0;
const RAMP_S: f64 = 0.8;
const SETTLE_S: f64 = 1.5;
const ROW_EVERY_S: f64 = 0.02;
const TRANSIT_SPEED: f64 = 0.08;
const LIFT_RAMP_S: f64 = 1.0;
const LIFT_SPEED: f64 = 0.01;
const LIFT_S: f64 = 3.0;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// Minimum-jerk move from `from` to `to` starting at `t0`, lasting `duration`.
    Transit {
        from: Isometry3<f64>,
        to: Isometry3<f64>,
        t0: f64,
        duration: f64,
        last: bool,
    },
    Zero {
        t0: f64,
    },
    Approach {
        t0: f64,
    },
    Settle {
        t0: f64,
    },
    Sweep {
        t0: f64,
        s0: f64,
    },
    Lift {
        t0: f64,
    },
}

/// Where the probe is and how hard it presses: the simulator's ground truth, or on the drivers the
/// model's pose at the measured joints and the measured force.
#[derive(Debug, Clone, Copy)]
struct Seen {
    pose: Isometry3<f64>,
    force_n: f64,
    /// Whether `force_n` is the true contact force (the simulator) or the measured one.
    true_force: bool,
}

impl Seen {
    fn of(
        truth: Option<&crate::hardware::Truth>,
        last: Option<&crate::controller::TickReport>,
    ) -> Option<Self> {
        match (truth, last) {
            (Some(tr), _) => Some(Self {
                pose: tr.probe_pose,
                force_n: tr.contact_normal_force,
                true_force: true,
            }),
            (None, Some(r)) => Some(Self {
                pose: r.probe_pose,
                force_n: r.measured_force_n,
                true_force: false,
            }),
            (None, None) => None,
        }
    }
}

/// What the injections need of this cycle's reads: the last cycle's readings, whether the arm's
/// read was fresh, where the probe is, and whether the loop is in its safe state.
struct Cycled<'a> {
    ft_prev: &'a WrenchSample,
    arm_prev: &'a crate::hardware::ArmState,
    arm_ok: bool,
    seen: Option<Seen>,
    in_safe: bool,
}

/// How far across the straight L5–T1 axis the probe may be while in contact, m: the planned
/// reconstruction band (±45 mm, room for the largest shipped curve) and 15 mm more.
const BACK_REGION_LATERAL_M: f64 = 0.060;

/// ... and how far before the scan's start or past its end along the axis, m.
const BACK_REGION_ALONG_M: f64 = 0.030;

/// The fault of a probe in contact at `local` (the phantom's frame: x across the axis, y along it)
/// outside the back region of a scan from `s0` to `s1` along the axis, if it is outside.
fn off_back(local: &Vector3<f64>, s0: f64, s1: f64) -> Option<Fault> {
    let inside = local.x.abs() <= BACK_REGION_LATERAL_M
        && local.y >= s0 - BACK_REGION_ALONG_M
        && local.y <= s1 + BACK_REGION_ALONG_M;
    (!inside || !local.x.is_finite() || !local.y.is_finite()).then_some(Fault::OffBack {
        lateral_m: local.x,
        s_m: local.y,
    })
}

/// An injected fault as the loop carries it out.
struct InjectState {
    inj: Injection,
    /// Loop time it began.
    began: Option<f64>,
    /// Whether the loop was already stopped then.
    safe_before: bool,
    supported: bool,
    /// Loop time of the first tick in the safe state after it began.
    detected: Option<f64>,
    fault: Option<Fault>,
    peak_n: f64,
    /// Toward the probe (a surface jump).
    dir: Vector3<f64>,
    /// Readings left to spoil (ft-nan).
    left: u32,
    /// Where its reaction time counts from, when not from `began` (a heartbeat loss: the moment
    /// the heartbeat was overdue).
    origin: Option<f64>,
}

impl InjectState {
    fn new(inj: Injection) -> Self {
        Self {
            inj,
            began: None,
            safe_before: false,
            supported: true,
            detected: None,
            fault: None,
            peak_n: 0.0,
            dir: Vector3::zeros(),
            left: inj.value as u32,
            origin: None,
        }
    }

    /// Whether the fault is under way at `t` (an instant kind: only at its first tick).
    fn active(&self, t: f64) -> bool {
        self.began
            .is_some_and(|b| t == b || t - b < self.inj.duration_s() - 1e-9)
    }

    fn report(&self) -> InjectionReport {
        let origin = self.origin.or(self.began);
        let outcome = match (self.began, self.detected) {
            (None, _) => "not reached",
            _ if !self.supported => "unsupported",
            _ if self.safe_before => "already stopped",
            (Some(_), None) => "survived",
            (Some(_), Some(_)) => match self.fault {
                Some(Fault::External { code: ABORT_CODE }) => "aborted",
                _ => "faulted",
            },
        };
        InjectionReport {
            kind: self.inj.kind,
            t_s: self.inj.t_s,
            value: self.inj.value,
            reaction_ms: match (origin, self.detected) {
                (Some(o), Some(d)) if !self.safe_before => Some((d - o) * 1e3),
                _ => None,
            },
            peak_force_n: self.peak_n,
            outcome,
            fault: self.fault,
        }
    }
}

/// A scan, built off the real-time thread and run by it.
struct ScanTask {
    scan_id: i64,
    guidance: Guidance,
    phantom: Phantom,
    /// The renderer and detector, until they are handed to the imager at the scan's first cycle.
    imaging: Option<Box<Imaging>>,
    frame_period: f64,
    /// The machine's delay: at a simulated clock the loop waits for a frame once it has passed.
    frame_latency: f64,
    next_frame_t: f64,
    frame_index: u32,
    /// The acquisition the imager has not answered yet: its index and time.
    awaiting: Option<(u32, f64)>,
    /// The newest detection for the guidance: frame time, probe pose, offset, depth, confidence.
    /// It is applied once the machine's delay from the frame time has passed, never earlier (so a
    /// run does not depend on how fast the imager happened to be).
    pending: Option<(f64, Isometry3<f64>, f64, f64, f64)>,
    force_n: f64,
    length_m: f64,
    speed_m_per_s: f64,
    profile: Option<GainSchedule>,
    start_pose: Isometry3<f64>,
    above_pose: Isometry3<f64>,
    phase: Option<Phase>,
    rows: Vec<ScanRow>,
    frames: Vec<FrameRecord>,
    faults: Vec<Fault>,
    end: Option<ScanEnd>,
    fault_t: Option<f64>,
    last_moment: Vector3<f64>,
    next_row_t: f64,
    force_ref_n: f64,
    progress: f64,
    abort_reaction_s: Option<f64>,
    injections: Vec<InjectState>,
    /// Loop time the sweep began (the injections' clock).
    sweep_t0: Option<f64>,
    peak_force_n: f64,
    /// The operator's heartbeat: needed, its timeout, the count last seen and when it last changed.
    heartbeat: bool,
    heartbeat_timeout_s: f64,
    beats_seen: u64,
    beat_t: f64,
    /// The FT300 stream decoder the sensor's samples pass through when CRC errors are injected.
    ft_stream: Option<Box<ft300_proto::StreamParser>>,
    /// The scan's range along the spine's axis, m, and the fault of a probe off the back region,
    /// until the loop raises it.
    s_range: (f64, f64),
    off_back: Option<Fault>,
}

impl ScanTask {
    fn new(cfg: &ServiceConfig, req: ScanRequest) -> Result<Self, String> {
        let phantom = &cfg.phantom;
        if !(3.0..=20.0).contains(&req.force_n) || !req.force_n.is_finite() {
            return Err(format!(
                "force setpoint {} N is outside [3, 20] N",
                req.force_n
            ));
        }
        if !(req.speed_m_per_s > 0.0 && req.speed_m_per_s <= 0.02) {
            return Err(format!(
                "speed {} m/s is outside (0, 0.02] m/s",
                req.speed_m_per_s
            ));
        }
        let spine = phantom.spine_length_m();
        if !(0.0..spine).contains(&req.start_s_m) {
            return Err(format!(
                "start {} m is outside the phantom's {spine} m spine",
                req.start_s_m
            ));
        }
        let length_m = req.length_m.unwrap_or(spine - req.start_s_m);
        if !(length_m > 0.0 && req.start_s_m + length_m <= spine + 1e-9) {
            return Err(format!(
                "scan length {length_m} m from {} m does not fit the phantom's {spine} m spine",
                req.start_s_m
            ));
        }
        if req.start_lateral_m.abs() > 0.03 || !req.start_lateral_m.is_finite() {
            return Err(format!(
                "start lateral offset {} m is outside ±0.03 m",
                req.start_lateral_m
            ));
        }
        let place = |press_m| {
            phantom.probe_pose(&ProbePlacement {
                s_m: req.start_s_m,
                lateral_m: req.start_lateral_m,
                press_m,
                ..Default::default()
            })
        };
        let start_pose = place(-0.005);
        let above_pose = place(-PARK_HEIGHT_M);
        let mut us_cfg = cfg.ultrasound;
        us_cfg.seed = us_cfg
            .seed
            .wrapping_add(cfg.seed)
            .wrapping_add(req.scan_id as u64);
        let renderer = UltrasoundRenderer::new(phantom, us_cfg)?;
        let detector = SpinousDetector::new(renderer.geometry(), cfg.detector)?;
        let mut gcfg = cfg.guidance;
        gcfg.confidence_threshold = detector.threshold();
        gcfg.speed_m_per_s = req.speed_m_per_s;
        gcfg.validate()?;
        let guidance = Guidance::new(
            gcfg,
            start_pose.translation.vector,
            phantom.nominal_rotation(),
        );
        // Capacity for the sweep and its margins (the loop never grows these).
        let total_s = 60.0 + length_m / req.speed_m_per_s * 1.5;
        Ok(Self {
            scan_id: req.scan_id,
            guidance,
            phantom: phantom.clone(),
            imaging: Some(Box::new(Imaging {
                scan_id: req.scan_id,
                renderer,
                detector,
            })),
            frame_period: 1.0 / us_cfg.frame_rate_hz,
            frame_latency: us_cfg.latency_s,
            next_frame_t: f64::INFINITY,
            frame_index: 0,
            awaiting: None,
            pending: None,
            force_n: req.force_n,
            length_m,
            speed_m_per_s: req.speed_m_per_s,
            profile: req.profile,
            start_pose,
            above_pose,
            phase: None,
            rows: Vec::with_capacity((total_s / ROW_EVERY_S) as usize + 16),
            frames: Vec::with_capacity((total_s * us_cfg.frame_rate_hz) as usize + 16),
            faults: Vec::with_capacity(64),
            end: None,
            fault_t: None,
            last_moment: Vector3::zeros(),
            next_row_t: 0.0,
            force_ref_n: 0.0,
            progress: 0.0,
            abort_reaction_s: None,
            ft_stream: req
                .injections
                .iter()
                .any(|i| i.kind == InjectKind::FtCrcBurst)
                .then(|| Box::new(ft300_proto::StreamParser::new())),
            heartbeat: req.heartbeat
                || req
                    .injections
                    .iter()
                    .any(|i| i.kind == InjectKind::HeartbeatLoss),
            injections: req.injections.into_iter().map(InjectState::new).collect(),
            sweep_t0: None,
            s_range: (req.start_s_m, req.start_s_m + length_m),
            off_back: None,
            peak_force_n: 0.0,
            heartbeat_timeout_s: cfg.heartbeat_timeout_s,
            beats_seen: 0,
            beat_t: f64::NAN,
        })
    }

    fn activity(&self) -> Activity {
        match self.phase {
            None | Some(Phase::Transit { .. }) => Activity::Transit,
            Some(Phase::Zero { .. }) => Activity::Zeroing,
            Some(Phase::Approach { .. }) => Activity::Approach,
            Some(Phase::Settle { .. }) => Activity::Settle,
            Some(Phase::Sweep { .. }) => Activity::Sweep,
            Some(Phase::Lift { .. }) => Activity::Lift,
        }
    }

    /// Whether the lift (force ramped down, probe lifted off) has run its course.
    fn lift_over(&self, t: f64) -> bool {
        matches!(self.phase, Some(Phase::Lift { t0 }) if t - t0 >= LIFT_RAMP_S + LIFT_S)
    }

    fn local_s(&self, p: &Vector3<f64>) -> f64 {
        self.phantom.frame().to_local(p).y
    }

    fn eta_s(&self) -> f64 {
        let sweep_left = (1.0 - self.progress) * self.length_m / self.speed_m_per_s;
        match self.phase {
            Some(Phase::Sweep { .. }) => sweep_left,
            Some(Phase::Lift { .. }) => 0.0,
            _ => sweep_left + SETTLE_S,
        }
    }

    /// The ultrasound machine's trigger: a frame every 1/10 s from where the probe really is. The
    /// imager renders it; a full queue (the imager far behind, real time only) drops it, counted.
    fn acquire(
        &mut self,
        t: f64,
        seen: Option<Seen>,
        imager: &SyncSender<ToImager>,
        dropped: &mut u64,
    ) {
        if let Some(imaging) = self.imaging.take() {
            if let Err(e) = imager.try_send(ToImager::Begin(imaging)) {
                // Not yet (the queue is full): again next cycle.
                let (std::sync::mpsc::TrySendError::Full(back)
                | std::sync::mpsc::TrySendError::Disconnected(back)) = e;
                if let ToImager::Begin(i) = back {
                    self.imaging = Some(i);
                }
                return;
            }
        }
        if t + 1e-9 < self.next_frame_t {
            return;
        }
        self.next_frame_t += self.frame_period;
        let Some(seen) = seen else { return };
        let req = Acquire {
            scan_id: self.scan_id,
            index: self.frame_index,
            t,
            pose: seen.pose,
            force_n: seen.force_n,
            sweep: matches!(self.phase, Some(Phase::Sweep { .. })),
        };
        self.frame_index += 1;
        match imager.try_send(ToImager::Acquire(req)) {
            Ok(()) => self.awaiting = Some((req.index, t)),
            Err(_) => *dropped += 1,
        }
    }

    /// Whether the loop, at a simulated clock, should wait for the imager now.
    fn frame_due(&self, t: f64) -> bool {
        self.awaiting
            .is_some_and(|(_, t0)| t + 1e-9 >= t0 + self.frame_latency)
    }

    /// Takes in what the imager made of an acquisition: the detection for the guidance, the record,
    /// and the frame to publish.
    fn collect(&mut self, r: Imaged) -> Option<FrameMsg> {
        let req = r.req;
        if self.awaiting.is_some_and(|(i, _)| i == req.index) {
            self.awaiting = None;
        }
        self.pending = Some((
            req.t,
            req.pose,
            r.offset_m,
            r.depth_m,
            r.detection.confidence,
        ));
        if req.sweep && self.frames.len() < self.frames.capacity() {
            self.frames.push(FrameRecord {
                t: req.t,
                pose: req.pose,
                detection: r.detection,
                true_offset_m: r.true_offset_m,
            });
        }
        r.frame.map(|frame| FrameMsg {
            scan_id: self.scan_id,
            index: req.index,
            frame,
            detection: r.detection,
            offset_m: r.offset_m,
            depth_m: r.depth_m,
            confident: r.confident,
            sweep: req.sweep,
            true_offset_m: r.true_offset_m,
        })
    }

    /// This tick's reference; sets `end` when the scan is over.
    fn reference(
        &mut self,
        t: f64,
        pose: &Isometry3<f64>,
        measured_force: f64,
        controller: &Controller,
    ) -> Reference {
        let ready = self
            .pending
            .is_some_and(|(t_frame, ..)| t + 1e-9 >= t_frame + self.frame_latency);
        if let Some((t_frame, fpose, offset, depth, confidence)) = self.pending.take_if(|_| ready) {
            if matches!(self.phase, Some(Phase::Settle { .. } | Phase::Sweep { .. })) {
                // Fault injection: a detector locked onto a wrong structure.
                let stuck = self
                    .injections
                    .iter()
                    .find(|st| st.inj.kind == InjectKind::DetectorStuck && st.active(t))
                    .map(|st| st.inj.value / 1000.0);
                let (offset, confidence) = match stuck {
                    Some(o) => (o, 1.0),
                    None => (offset, confidence),
                };
                self.guidance
                    .on_detection(t_frame, &fpose, offset, depth, confidence);
            }
        }
        let here = pose.translation.vector;
        let phase = match self.phase {
            None => {
                let d = transit_duration(pose, &self.above_pose);
                Phase::Transit {
                    from: *pose,
                    to: self.above_pose,
                    t0: t,
                    duration: d,
                    last: false,
                }
            }
            Some(p) => p,
        };
        let next = match phase {
            Phase::Transit {
                to,
                t0,
                duration,
                last,
                ..
            } if t - t0 >= duration => {
                if last {
                    Phase::Zero { t0: t }
                } else {
                    Phase::Transit {
                        from: to,
                        to: self.start_pose,
                        t0: t,
                        duration: transit_duration(&to, &self.start_pose),
                        last: true,
                    }
                }
            }
            Phase::Zero { t0 } if t - t0 >= ZERO_S => Phase::Approach { t0: t },
            Phase::Approach { t0 } => {
                if measured_force > TOUCH_N {
                    self.guidance.position = here;
                    self.next_frame_t = t;
                    Phase::Settle { t0: t }
                } else if t - t0 > APPROACH_TIMEOUT_S {
                    self.end = Some(ScanEnd::NoContact);
                    Phase::Lift { t0: t }
                } else {
                    phase
                }
            }
            Phase::Settle { t0 } if t - t0 >= SETTLE_S => Phase::Sweep {
                t0: t,
                s0: self.local_s(&here),
            },
            Phase::Sweep { s0, .. } if self.local_s(&here) - s0 >= self.length_m => {
                self.progress = 1.0;
                Phase::Lift { t0: t }
            }
            Phase::Lift { .. } if self.lift_over(t) => {
                if self.end.is_none() {
                    self.end = Some(ScanEnd::Completed);
                }
                phase
            }
            p => p,
        };
        self.phase = Some(next);
        let sweeping = matches!(next, Phase::Sweep { .. });
        if sweeping && self.sweep_t0.is_none() {
            self.sweep_t0 = Some(t);
        }
        if let Phase::Sweep { s0, .. } = next {
            self.progress = ((self.local_s(&here) - s0) / self.length_m).clamp(0.0, 1.0);
        }
        let in_contact = matches!(next, Phase::Settle { .. } | Phase::Sweep { .. });
        if in_contact && !controller.in_safe_state() {
            let local = self.phantom.frame().to_local(&here);
            self.off_back = off_back(&local, self.s_range.0, self.s_range.1);
        }
        if in_contact {
            self.guidance
                .step(controller.period_s(), &here, &self.last_moment, sweeping);
        }
        let mut r = Reference::hold(&self.start_pose);
        self.force_ref_n = 0.0;
        match next {
            Phase::Transit {
                from,
                to,
                t0,
                duration,
                ..
            } => {
                min_jerk(&from, &to, t - t0, duration, &mut r);
                // The probe axis is velocity-controlled out of contact: feed the path's velocity
                // along it, and correct the position error along it.
                let z = pose.rotation * Vector3::z();
                let speed = z.dot(&r.velocity) + 5.0 * z.dot(&(r.position - here));
                r.normal = NormalReference::Velocity {
                    speed_m_per_s: speed,
                };
            }
            Phase::Zero { .. } => r.zero_sensor = true,
            Phase::Approach { .. } => {
                r.normal = NormalReference::Velocity {
                    speed_m_per_s: APPROACH_SPEED,
                }
            }
            Phase::Settle { t0 } => {
                let s = ((t - t0) / RAMP_S).clamp(0.0, 1.0);
                let blend = s * s * (3.0 - 2.0 * s);
                let rate = if s < 1.0 {
                    (self.force_n - TOUCH_N) * 6.0 * s * (1.0 - s) / RAMP_S
                } else {
                    0.0
                };
                self.force_ref_n = TOUCH_N + (self.force_n - TOUCH_N) * blend;
                r.normal = NormalReference::Force {
                    force_n: self.force_ref_n,
                    rate_n_per_s: rate,
                };
            }
            Phase::Sweep { .. } => {
                self.force_ref_n = self.force_n;
                r.normal = NormalReference::Force {
                    force_n: self.force_n,
                    rate_n_per_s: 0.0,
                };
            }
            Phase::Lift { t0 } => {
                let e = t - t0;
                r.position = self.guidance.position;
                r.rotation = self.guidance.rotation;
                if e < LIFT_RAMP_S && self.end.is_none() {
                    let s = e / LIFT_RAMP_S;
                    self.force_ref_n = self.force_n + (TOUCH_N - self.force_n) * s;
                    r.normal = NormalReference::Force {
                        force_n: self.force_ref_n,
                        rate_n_per_s: (TOUCH_N - self.force_n) / LIFT_RAMP_S,
                    };
                } else {
                    r.normal = NormalReference::Velocity {
                        speed_m_per_s: -LIFT_SPEED,
                    };
                }
            }
        }
        if in_contact {
            r.position = self.guidance.position;
            r.velocity = self.guidance.velocity;
            r.rotation = self.guidance.rotation;
            r.angular_velocity = self.guidance.angular_velocity;
        }
        if let (Some(profile), true) = (&self.profile, sweeping) {
            let r_e = pose.rotation.to_rotation_matrix().into_inner();
            r.gains = Some(profile.reference_gains(ScheduleInput::Progress(self.progress), &r_e));
        }
        r
    }

    fn record_row(&mut self, t: f64, seen: Option<Seen>, measured: f64, reference: &Reference) {
        let (Some(Phase::Sweep { t0, .. }), Some(seen)) = (self.phase, seen) else {
            return;
        };
        if t < self.next_row_t || self.rows.len() >= self.rows.capacity() {
            return;
        }
        self.next_row_t = t + ROW_EVERY_S;
        let p = seen.pose.translation.vector;
        let l = self.phantom.frame().to_local(&p);
        let line_r = self.phantom.lateral_offset_m(l.y);
        self.rows.push(ScanRow {
            t: t - t0,
            force_true_n: if seen.true_force {
                seen.force_n
            } else {
                f64::NAN
            },
            force_measured_n: measured,
            force_ref_n: self.force_n,
            position: p,
            position_ref: reference.position,
            s_m: l.y,
            lateral_error_m: l.x - line_r,
            line_r_m: line_r,
            probe_r_m: l.x,
            offset_filtered_m: self.guidance.offset_m(),
            locked: self.guidance.locked(),
        });
    }

    /// Starts the injections that are due, and spoils this cycle's readings as the active ones
    /// say (`ft_prev`, `arm_prev`: the readings of the last cycle). Returns whether the arm's
    /// state counts as fresh.
    fn inject_reads<H: Hardware + ?Sized>(
        &mut self,
        t: f64,
        hw: &mut H,
        io: &mut crate::experiments::HardwareIo,
        c: Cycled<'_>,
    ) -> bool {
        let Cycled {
            ft_prev,
            arm_prev,
            mut arm_ok,
            seen,
            in_safe,
        } = c;
        let fresh_ft = io.ft.seq != ft_prev.seq;
        let ts = self.sweep_t0.map(|t0| t - t0);
        let mut crc_burst = false;
        for st in self.injections.iter_mut() {
            if st.began.is_none() && ts.is_some_and(|ts| ts + 1e-9 >= st.inj.t_s) {
                st.began = Some(t);
                st.safe_before = in_safe;
                if let Some(seen) = seen {
                    // Toward the probe: against its axis, which points into the back.
                    st.dir = -(seen.pose.rotation * Vector3::z());
                }
            }
            let Some(began) = st.began else { continue };
            let active = st.active(t);
            match st.inj.kind {
                InjectKind::SurfaceJump if began == t => {
                    // The simulator moves its surface along the whole jump itself, with the
                    // surface's velocity in the contact.
                    st.supported = hw.disturb(&Disturbance::SurfaceMove {
                        shift: st.dir * (st.inj.value / 1000.0),
                        duration_s: crate::inject::SURFACE_JUMP_S,
                    });
                }
                InjectKind::FtSilent if active => io.ft = *ft_prev,
                InjectKind::FtCrcBurst if active => crc_burst = true,
                InjectKind::FtSaturate if active => {
                    for v in io.ft.wrench.iter_mut().take(3) {
                        *v = ft300_proto::SATURATED_COUNTS as f64
                            * ft300_proto::FORCE_N_PER_COUNT
                            * v.signum();
                    }
                }
                InjectKind::FtNan if fresh_ft && st.left > 0 => {
                    st.left -= 1;
                    io.ft.wrench.fill(f64::NAN);
                }
                InjectKind::ArmReportStale if active => {
                    io.arm = *arm_prev;
                    arm_ok = false;
                }
                InjectKind::ArmError => {
                    // A real arm stays in error until it is cleared.
                    io.inject_status(CycleStatus::DeviceError(st.inj.value as u16));
                }
                _ => {}
            }
        }
        if let (Some(parser), true) = (self.ft_stream.as_mut(), fresh_ft) {
            // The sample travels as an FT300 stream frame through the driver's decoder; in a
            // burst its CRC is broken, and the decoder (which resyncs on its own) drops it.
            let mut w = [0.0; 6];
            w.copy_from_slice(io.ft.wrench.as_slice());
            let counts = ft300_proto::wrench_to_counts(&w);
            let mut frame = [0u8; ft300_proto::STREAM_FRAME_LEN];
            ft300_proto::encode_stream_frame(&mut frame, &counts);
            if crc_burst {
                frame[ft300_proto::STREAM_FRAME_LEN - 1] ^= 0xA5;
            }
            let mut decoded = None;
            for b in frame {
                if let Some(c) = parser.push(b) {
                    decoded = Some(c);
                }
            }
            match decoded {
                Some(c) => {
                    let w = ft300_proto::counts_to_wrench(&c);
                    for (dst, src) in io.ft.wrench.iter_mut().zip(w) {
                        *dst = src;
                    }
                }
                None => io.ft = *ft_prev,
            }
        }
        arm_ok
    }

    /// The injections that act on the controller or the operator's side, and the heartbeat.
    /// Returns a fault to raise.
    fn inject_update(&mut self, t: f64, controller: &mut Controller, beats: u64) -> Option<Fault> {
        let heartbeat_timeout_s = self.heartbeat_timeout_s;
        let mut fault = None;
        let mut feeding = false;
        for st in self.injections.iter_mut() {
            match (st.inj.kind, st.began) {
                (InjectKind::QpInfeasible, Some(b)) if b == t => controller.inject_infeasible_qp(),
                (InjectKind::Abort, Some(b)) if b == t => {
                    fault = Some(Fault::External { code: ABORT_CODE })
                }
                // Until the loss, the injection stands in for the console.
                (InjectKind::HeartbeatLoss, None) => feeding = true,
                _ => {}
            }
        }
        if self.heartbeat {
            if feeding || beats != self.beats_seen || self.beat_t.is_nan() {
                self.beats_seen = beats;
                self.beat_t = t;
            } else if t - self.beat_t > heartbeat_timeout_s && !controller.in_safe_state() {
                fault.get_or_insert(Fault::Heartbeat {
                    ms: (t - self.beat_t) * 1e3,
                });
                let due = self.beat_t + heartbeat_timeout_s;
                for st in self.injections.iter_mut() {
                    if st.inj.kind == InjectKind::HeartbeatLoss && st.began.is_some() {
                        st.origin.get_or_insert(due);
                    }
                }
            }
        }
        fault
    }

    /// After the tick: the peak force, and the first safe tick of each injection under way.
    fn inject_after(&mut self, t: f64, force_n: f64, safe: bool) {
        if force_n.is_finite() {
            self.peak_force_n = self.peak_force_n.max(force_n);
        }
        for st in self.injections.iter_mut() {
            if st.began.is_some() {
                if force_n.is_finite() {
                    st.peak_n = st.peak_n.max(force_n);
                }
                if safe && st.detected.is_none() {
                    st.detected = Some(t);
                }
            }
        }
    }

    /// The first fault after an injection began is its fault.
    fn inject_fault(&mut self, f: Fault) {
        for st in self.injections.iter_mut() {
            if st.began.is_some() && st.fault.is_none() && !st.safe_before {
                st.fault = Some(f);
            }
        }
    }

    fn into_result(self: Box<Self>) -> Box<ScanResult> {
        // Without ground truth (the drivers) the force error is the measured one.
        let truth = self.rows.iter().all(|r| r.force_true_n.is_finite());
        // The figures are the sweep's: after a fault the rows go on through the safe state (its
        // back-off is checked on them), whose ramp of the force to zero against the setpoint is
        // no tracking error (issue 23).
        let (sweep_t0, fault_t) = (self.sweep_t0.unwrap_or(0.0), self.fault_t);
        let sweep = || {
            self.rows
                .iter()
                .filter(move |r| fault_t.is_none_or(|tf| sweep_t0 + r.t < tf))
        };
        let force = ErrorFigures::of(sweep().map(|r| {
            if truth {
                r.force_true_n - r.force_ref_n
            } else {
                r.force_measured_n - r.force_ref_n
            }
        }));
        let lateral_mm = ErrorFigures::of(sweep().map(|r| r.lateral_error_m * 1000.0));
        let me = *self;
        Box::new(ScanResult {
            scan_id: me.scan_id,
            end: me.end.unwrap_or(ScanEnd::Aborted),
            force_setpoint_n: me.force_n,
            duration_s: me.rows.last().map_or(0.0, |r| r.t),
            rows: me.rows,
            frames: me.frames,
            faults: me.faults,
            force,
            force_is_true: truth,
            lateral_mm,
            abort_reaction_s: me.abort_reaction_s,
            peak_force_n: me.peak_force_n,
            injections: me.injections.iter().map(InjectState::report).collect(),
        })
    }
}

/// Duration of a minimum-jerk move: peak speed `TRANSIT_SPEED` (1.875 × mean), at least 1 s, and
/// at most 0.5 rad/s of peak rotation rate.
fn transit_duration(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    let d = (b.translation.vector - a.translation.vector).norm();
    let ang = (a.rotation.inverse() * b.rotation).angle();
    (1.875 * d / TRANSIT_SPEED).max(1.875 * ang / 0.5).max(1.0)
}

/// Fills `r`'s pose, velocity and acceleration along a minimum-jerk move (straight line, slerp).
fn min_jerk(a: &Isometry3<f64>, b: &Isometry3<f64>, t: f64, duration: f64, r: &mut Reference) {
    let x = (t / duration).clamp(0.0, 1.0);
    let s = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x);
    let (sd, sdd) = if t < duration {
        (
            30.0 * x * x * (1.0 - x) * (1.0 - x) / duration,
            60.0 * x * (1.0 - x) * (1.0 - 2.0 * x) / (duration * duration),
        )
    } else {
        (0.0, 0.0)
    };
    let dp = b.translation.vector - a.translation.vector;
    r.position = a.translation.vector + dp * s;
    r.velocity = dp * sd;
    r.acceleration = dp * sdd;
    let rel: UnitQuaternion<f64> = a.rotation.inverse() * b.rotation;
    let axis_angle = rel.scaled_axis();
    let q = a.rotation * UnitQuaternion::from_scaled_axis(axis_angle * s);
    r.rotation = q.to_rotation_matrix().into_inner();
    let w = a.rotation * axis_angle;
    r.angular_velocity = w * sd;
    r.angular_acceleration = w * sdd;
}

struct ServiceCycle {
    controller: Controller,
    io: crate::experiments::HardwareIo,
    /// Where the probe is held between scans.
    hold: Isometry3<f64>,
    task: Option<Box<ScanTask>>,
    /// The demonstration being recorded, and one that ended waiting for room in the event
    /// channel.
    demo: Option<Box<DemoTask>>,
    pending_demo: Option<Box<DemoTask>>,
    commands: Receiver<Command>,
    acks: SyncSender<Ack>,
    events: SyncSender<Internal>,
    /// A finished scan waiting for room in the event channel.
    pending_result: Option<Box<ScanTask>>,
    imager: SyncSender<ToImager>,
    imaged: Receiver<Imaged>,
    /// Where the buffer of a frame that cannot be published goes back (the pool has room for every
    /// buffer, so this never fails or allocates).
    frames_back: SyncSender<Frame>,
    ring: Arc<TelemetryRing>,
    recorder_progress: Arc<AtomicU64>,
    speed: Speed,
    seq: u64,
    dropped: u64,
    last_fault: u16,
    last_update_us: f64,
    last_tick: Option<crate::controller::TickReport>,
    /// The operator's heartbeats so far ([`RobotService::heartbeat`]).
    heartbeats: Arc<AtomicU64>,
    max_consecutive_overruns: u64,
    /// Overruns in a row past the limit, for the next update.
    overran: Option<u64>,
}

impl ServiceCycle {
    /// At a simulated clock, waits for the recorder instead of overwriting what it has not read
    /// and for frame buffers instead of dropping frames. Never called in real time.
    fn pace(&self) {
        if self.speed != Speed::Max {
            return;
        }
        let half = self.ring.slots.len() as u64 / 2;
        for _ in 0..20_000 {
            let read = self.recorder_progress.load(Ordering::Acquire);
            if read == u64::MAX || self.seq.saturating_sub(read) < half {
                break;
            }
            std::thread::sleep(Duration::from_micros(100));
        }
    }

    fn handle_command(&mut self, t: f64) -> Flow {
        let cmd = match self.commands.try_recv() {
            Ok(c) => c,
            Err(TryRecvError::Empty) => return Flow::Continue,
            Err(TryRecvError::Disconnected) => return Flow::Stop,
        };
        match cmd {
            Command::StartScan(task) => {
                if self.demo.is_some() || self.pending_demo.is_some() {
                    let _ = self.acks.try_send(Err("a demonstration is being recorded"));
                    self.return_task(task);
                } else if self.task.is_some() {
                    let _ = self.acks.try_send(Err("a scan is running"));
                    // Hand the refused task back to be freed off this thread.
                    self.return_task(task);
                } else if self.pending_result.is_some() {
                    let _ = self
                        .acks
                        .try_send(Err("the last scan's records are not collected"));
                    self.return_task(task);
                } else if let Some(why) = self.io.not_ready(t) {
                    let _ = self.acks.try_send(Err(why));
                    self.return_task(task);
                } else {
                    if self.controller.in_safe_state() {
                        // The previous scan ended in the safe state with the probe backed off;
                        // a new scan starts from there.
                        self.controller.clear_safe_state();
                    }
                    self.io.rearm(t);
                    // A zeroing an earlier scan left unfinished is not this scan's.
                    let _ = self.controller.take_zero_report();
                    self.task = Some(task);
                    let _ = self.acks.try_send(Ok(()));
                }
            }
            Command::Abort(sent) => match self.task.as_mut() {
                Some(task) => {
                    // The safe state's first command is computed in this very update: the
                    // reaction time is from the caller's send to here.
                    task.abort_reaction_s = Some(sent.elapsed().as_secs_f64());
                    let f = self
                        .controller
                        .enter_safe_state(t, Fault::External { code: ABORT_CODE });
                    self.record_fault(f);
                    let _ = self.acks.try_send(Ok(()));
                }
                None => {
                    let _ = self.acks.try_send(Err("no scan is running"));
                }
            },
            Command::StartDemo(demo) => {
                let why = if self.task.is_some() {
                    Some("a scan is running")
                } else if self.pending_result.is_some() {
                    Some("the last scan's records are not collected")
                } else if self.demo.is_some() {
                    Some("a demonstration is being recorded")
                } else if self.pending_demo.is_some() {
                    Some("the last demonstration's record is not collected")
                } else {
                    None
                };
                match why {
                    Some(why) => {
                        let _ = self.acks.try_send(Err(why));
                        let _ = self.events.try_send(Internal::DemoRefused(demo));
                    }
                    None => {
                        if self.controller.in_safe_state() {
                            self.controller.clear_safe_state();
                        }
                        self.demo = Some(demo);
                        let _ = self.acks.try_send(Ok(()));
                    }
                }
            }
            Command::StopDemo => match self.demo.as_mut() {
                Some(demo) => {
                    demo.stop(t);
                    let _ = self.acks.try_send(Ok(()));
                }
                None => {
                    let _ = self
                        .acks
                        .try_send(Err("no demonstration is being recorded"));
                }
            },
            Command::Shutdown => {
                let _ = self.acks.try_send(Ok(()));
                return Flow::Stop;
            }
        }
        Flow::Continue
    }

    /// Every fault, whatever raised it (the controller, the hardware, an abort), is recorded the
    /// same way: its code in telemetry, and in the running scan's record and end.
    fn record_fault(&mut self, f: Fault) {
        self.last_fault = fault_code(&f);
        if let Some(task) = self.task.as_mut() {
            task.inject_fault(f);
            // A device that stays down reports the same fault every cycle: it is recorded once.
            if task.faults.last() != Some(&f) {
                push_bounded(&mut task.faults, f);
            }
            task.end.get_or_insert(match f {
                Fault::External { code: ABORT_CODE } => ScanEnd::Aborted,
                _ => ScanEnd::Faulted { fault: f },
            });
        }
    }

    fn return_task(&mut self, task: Box<ScanTask>) {
        // The event channel has room for this in practice (the caller waits for the ack before it
        // can send another); if not, the task is freed here, which is the one case the loop frees.
        let _ = self.events.try_send(Internal::Refused(task));
    }

    fn finish_scan(&mut self) {
        if let Some(task) = self.task.take() {
            self.hold = self.controller_pose();
            self.pending_result = Some(task);
            // Frees the scan's renderer and detector on the imager's thread. If its queue is full
            // they go when the next scan begins.
            let _ = self.imager.try_send(ToImager::End);
        }
    }

    fn controller_pose(&self) -> Isometry3<f64> {
        self.last_tick.map_or(self.hold, |r| r.probe_pose)
    }

    fn flush_events(&mut self) {
        if let Some(demo) = self.pending_demo.take() {
            match self.events.try_send(Internal::DemoFinished(demo)) {
                Ok(()) => {}
                Err(std::sync::mpsc::TrySendError::Full(Internal::DemoFinished(demo))) => {
                    self.pending_demo = Some(demo)
                }
                Err(_) => {}
            }
        }
        if let Some(task) = self.pending_result.take() {
            match self.events.try_send(Internal::Finished(task)) {
                Ok(()) => {}
                Err(std::sync::mpsc::TrySendError::Full(Internal::Finished(task))) => {
                    self.pending_result = Some(task)
                }
                Err(_) => {}
            }
        }
    }
}

impl<H: Hardware + ?Sized> Cycle<H> for ServiceCycle {
    fn read(&mut self, t: f64, hw: &mut H) {
        self.pace();
        let ft_prev = self.io.ft;
        let arm_prev = self.io.arm;
        self.io.read(t, hw);
        let mut arm_ok = self.io.arm_status == CycleStatus::Ok;
        let seen = Seen::of(self.io.truth.as_ref(), self.last_tick.as_ref());
        let in_safe = self.controller.in_safe_state();
        if let Some(task) = self.task.as_mut() {
            arm_ok = task.inject_reads(
                t,
                hw,
                &mut self.io,
                Cycled {
                    ft_prev: &ft_prev,
                    arm_prev: &arm_prev,
                    arm_ok,
                    seen,
                    in_safe,
                },
            );
        }
        self.io.watch(t, arm_ok);
        self.collect_frames(t);
        if let Some(task) = self.task.as_mut() {
            task.acquire(t, seen, &self.imager, &mut self.dropped);
        }
    }

    fn update(&mut self, t: f64) -> Flow {
        if self.handle_command(t) == Flow::Stop {
            return Flow::Stop;
        }
        self.flush_events();
        if let Some(f) = self.io.apply_fault(&mut self.controller, t) {
            self.record_fault(f);
            if let Some(demo) = self.demo.as_mut() {
                demo.fail(t, "a hardware fault");
            }
        }
        if let Some(count) = self.overran.take() {
            if self.task.is_some() {
                let f = Fault::Overruns {
                    count: count.min(u32::MAX as u64) as u32,
                };
                let f = self.controller.enter_safe_state(t, f);
                self.record_fault(f);
            }
        }
        let beats = self.heartbeats.load(Ordering::Acquire);
        let injected = self
            .task
            .as_mut()
            .and_then(|task| task.inject_update(t, &mut self.controller, beats));
        if let Some(f) = injected {
            let f = self.controller.enter_safe_state(t, f);
            self.record_fault(f);
        }
        let pose = self.controller_pose();
        let measured = self.last_tick.map_or(0.0, |r| r.measured_force_n);
        let reference = match (self.task.as_mut(), self.demo.as_mut()) {
            (Some(task), _) => task.reference(t, &pose, measured, &self.controller),
            (None, Some(demo)) if demo.controlled() => demo.transit_reference(t, &pose),
            _ => Reference::hold(&self.hold),
        };
        // Requirement: the probe never leaves the scan's back region while it touches the back.
        // Raised once: the reference checks again only out of the safe state.
        if let Some(f) = self.task.as_mut().and_then(|task| task.off_back.take()) {
            let f = self.controller.enter_safe_state(t, f);
            self.record_fault(f);
        }
        // Pre-contact check: the sensor was zeroed in the air, on enough still samples. A scan
        // zeroes once, and the report comes (once) from the first approach tick's update: the
        // probe is still 5 mm above the skin.
        let bad_zero = match self.task {
            Some(_) => self.controller.take_zero_report().filter(|z| {
                let spread_ok = z.force_std_n.is_finite() && z.force_std_n <= ZERO_MAX_STD_N;
                z.samples < ZERO_MIN_SAMPLES || !spread_ok
            }),
            None => None,
        };
        if let Some(z) = bad_zero {
            let f = self.controller.enter_safe_state(
                t,
                Fault::ZeroFailed {
                    samples: z.samples,
                    force_std_n: z.force_std_n,
                },
            );
            self.record_fault(f);
        }
        if let Some(demo) = self.demo.as_mut().filter(|d| !d.controlled()) {
            // Manual mode: the arm is moved by hand, the controller commands nothing.
            demo.manual_update(t, &self.io);
            self.io.command = crate::hardware::ArmCommand::Hold;
            let (pose, force) = (demo.pose, demo.force_n);
            self.publish_demo(t, &pose, force);
            return Flow::Continue;
        }
        let u0 = std::time::Instant::now();
        let report = self.controller.tick(
            t,
            &self.io.arm,
            &self.io.ft,
            &reference,
            &mut self.io.command,
        );
        self.last_update_us = u0.elapsed().as_secs_f64() * 1e6;
        self.last_tick = Some(report);
        if let Some(f) = report.fault {
            self.record_fault(f);
        }
        let seen = Seen::of(self.io.truth.as_ref(), Some(&report));
        let mut done = false;
        if let Some(task) = self.task.as_mut() {
            task.last_moment = self.controller.contact_moment();
            task.inject_after(
                t,
                seen.map_or(f64::NAN, |s| s.force_n),
                report.mode == Mode::Safe,
            );
            task.record_row(t, seen, report.measured_force_n, &reference);
            if report.mode == Mode::Safe {
                if task.end.is_none() {
                    task.end = Some(ScanEnd::Aborted);
                }
                done = crate::experiments::safe_state_done(&self.controller, t, &mut task.fault_t);
            } else {
                // Completed or no contact, and the lift has run its course.
                done = task.end.is_some() && task.lift_over(t);
            }
        }
        self.publish(t, &report);
        if done {
            self.finish_scan();
        }
        Flow::Continue
    }

    fn write(&mut self, t: f64, hw: &mut H) {
        if let Some(demo) = self.demo.as_mut() {
            if !demo.apply(hw) {
                demo.fail(t, "the arm refused manual mode, or has no simulated hand");
            }
        }
        self.io.write(t, hw);
        if self.demo.as_ref().is_some_and(|d| d.over()) {
            self.finish_demo();
        }
    }

    fn overrun(&mut self, consecutive: u64) {
        if consecutive > self.max_consecutive_overruns {
            self.overran = Some(consecutive);
        }
    }
}

impl ServiceCycle {
    /// Takes in the imager's results. At a simulated clock it waits (up to 2 s) for a frame whose
    /// delay has passed; in real time it never waits.
    fn collect_frames(&mut self, t: f64) {
        loop {
            let wait =
                self.speed == Speed::Max && self.task.as_ref().is_some_and(|k| k.frame_due(t));
            let r = if wait {
                match self.imaged.recv_timeout(Duration::from_secs(2)) {
                    Ok(r) => r,
                    Err(_) => {
                        // The imager is gone or stuck: stop waiting for this frame.
                        if let Some(task) = self.task.as_mut() {
                            task.awaiting = None;
                        }
                        self.dropped += 1;
                        return;
                    }
                }
            } else {
                match self.imaged.try_recv() {
                    Ok(r) => r,
                    Err(_) => return,
                }
            };
            let msg = match self.task.as_mut() {
                Some(task) if task.scan_id == r.req.scan_id => task.collect(r),
                // A late frame of a scan that has ended: its buffer goes back.
                _ => {
                    if let Some(frame) = r.frame {
                        let _ = self.frames_back.try_send(frame);
                    }
                    None
                }
            };
            if let Some(msg) = msg {
                if let Err(e) = self.events.try_send(Internal::Frame(msg)) {
                    // The server is behind: the frame is dropped, its buffer goes back.
                    self.dropped += 1;
                    let (std::sync::mpsc::TrySendError::Full(back)
                    | std::sync::mpsc::TrySendError::Disconnected(back)) = e;
                    if let Internal::Frame(m) = back {
                        let _ = self.frames_back.try_send(m.frame);
                    }
                }
            }
        }
    }

    /// The demonstration is over and the arm back in the service's actuation: the controller
    /// starts again from the measured state and holds where the hand left the probe.
    fn finish_demo(&mut self) {
        let Some(demo) = self.demo.take() else { return };
        if demo.manual {
            self.hold = demo.pose;
            self.last_tick = None;
            self.controller.clear_safe_state();
        } else {
            self.hold = self.controller_pose();
        }
        self.pending_demo = Some(demo);
    }

    /// Telemetry while the arm is in manual mode: the pose by forward kinematics at the measured
    /// joints, the sensed force's magnitude.
    fn publish_demo(&mut self, t: f64, pose: &Isometry3<f64>, force_n: f64) {
        let q = pose.rotation;
        let mut qa = [0.0; 6];
        let n = self.io.arm.q().len().min(6);
        qa[..n].copy_from_slice(&self.io.arm.q()[..n]);
        let sample = Sample {
            seq: self.seq,
            t,
            scan_id: None,
            activity: Activity::Demonstrate,
            fault_code: self.last_fault,
            q: qa,
            position: pose.translation.vector.into(),
            quaternion: [q.w, q.i, q.j, q.k],
            force_measured_n: force_n,
            force_ref_n: 0.0,
            force_true_n: self.io.truth.map_or(f64::NAN, |tr| tr.contact_normal_force),
            lateral_offset_m: 0.0,
            progress: 0.0,
            eta_s: 0.0,
            update_us: 0.0,
            dropped: self.dropped,
            ft_wrench: self.io.ft.wrench.into(),
        };
        self.ring.push(&sample);
        self.seq += 1;
    }

    fn publish(&mut self, t: f64, report: &crate::controller::TickReport) {
        let pose = report.probe_pose;
        let q = pose.rotation;
        let mut qa = [0.0; 6];
        let n = self.io.arm.q().len().min(6);
        qa[..n].copy_from_slice(&self.io.arm.q()[..n]);
        let (scan_id, activity, progress, eta, offset) = match self.task.as_ref() {
            Some(task) => (
                Some(task.scan_id),
                if report.mode == Mode::Safe {
                    Activity::Safe
                } else {
                    task.activity()
                },
                task.progress,
                task.eta_s(),
                task.guidance.offset_m(),
            ),
            None => (
                None,
                if report.mode == Mode::Safe {
                    Activity::Safe
                } else if let Some(demo) = self.demo.as_ref() {
                    demo.activity()
                } else {
                    Activity::Idle
                },
                0.0,
                0.0,
                0.0,
            ),
        };
        let force_ref = self.task.as_ref().map_or(0.0, |task| task.force_ref_n);
        let sample = Sample {
            seq: self.seq,
            t,
            scan_id,
            activity,
            fault_code: self.last_fault,
            q: qa,
            position: pose.translation.vector.into(),
            quaternion: [q.w, q.i, q.j, q.k],
            force_measured_n: report.measured_force_n,
            force_ref_n: force_ref,
            force_true_n: self.io.truth.map_or(f64::NAN, |tr| tr.contact_normal_force),
            lateral_offset_m: offset,
            progress,
            eta_s: eta,
            update_us: self.last_update_us,
            dropped: self.dropped,
            ft_wrench: self.io.ft.wrench.into(),
        };
        self.ring.push(&sample);
        self.seq += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_back_region_is_the_band_over_the_axis_and_the_range_with_margins() {
        let (s0, s1) = (0.10, 0.20);
        for inside in [
            Vector3::new(0.0, 0.15, 0.0),
            Vector3::new(0.059, 0.10, 0.0),
            Vector3::new(-0.059, 0.20, 0.0),
            Vector3::new(0.03, 0.071, 0.0),
            Vector3::new(0.03, 0.229, 0.0),
        ] {
            assert_eq!(off_back(&inside, s0, s1), None, "{inside:?}");
        }
        for outside in [
            Vector3::new(0.061, 0.15, 0.0),
            Vector3::new(-0.07, 0.15, 0.0),
            Vector3::new(0.0, 0.069, 0.0),
            Vector3::new(0.0, 0.231, 0.0),
            Vector3::new(f64::NAN, 0.15, 0.0),
        ] {
            let f = off_back(&outside, s0, s1).expect("outside");
            assert!(matches!(f, Fault::OffBack { .. }), "{outside:?}");
            assert_eq!(fault_code(&f), FAULT_OFF_BACK);
        }
    }
}
