//! The server's view of the robot: a narrow trait over the real-time control thread
//! (`control::service::RobotService`), so that handlers and the live fan-out do not depend on how
//! the thread is built.
//!
//! Every method returns quickly or within its timeout; none may be called on an async worker when it
//! can block (`start_scan`, `abort`: use `spawn_blocking`).
use serde::Serialize;
use std::time::Duration;
use utoipa::ToSchema;

/// What a scan should do, in the control thread's units.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanCommand {
    pub scan_id: i64,
    pub force_n: f64,
    pub speed_m_per_s: f64,
    /// Start height above L5 along the spine, m.
    pub start_s_m: f64,
    /// Sweep length, m (`None`: to T1).
    pub length_m: Option<f64>,
    /// A learned gain schedule (the JSON of `spinesweep learn`).
    pub profile_json: Option<String>,
}

/// Why a command was not carried out.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RobotError {
    /// The control thread (or the request's own check) said no, and why.
    #[error("{0}")]
    Refused(String),
    /// No acknowledgement within the timeout.
    #[error("the control thread did not acknowledge within {0} ms")]
    Timeout(u64),
    /// There is no control thread.
    #[error("the control thread is not running")]
    Stopped,
}

/// One telemetry sample, as sent on the live streams.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct LiveSample {
    pub seq: u64,
    /// Control-thread time, s.
    pub t: f64,
    pub scan_id: Option<i64>,
    /// `idle`, `transit`, `approach`, `sweep`, `retract`, `safe`, ...
    pub activity: String,
    /// 0: no fault.
    pub fault_code: u16,
    /// Joint angles, rad.
    pub q: [f64; 6],
    /// Probe position in the base frame, m.
    pub position: [f64; 3],
    /// Probe orientation, `[x, y, z, w]`.
    pub quaternion: [f64; 4],
    pub force_measured_n: f64,
    pub force_ref_n: f64,
    /// Detected spinous process's offset across the back, m.
    pub lateral_offset_m: f64,
    /// 0–1 along the planned sweep.
    pub progress: f64,
    pub eta_s: f64,
    /// Duration of the control update of this tick, µs.
    pub update_us: f64,
    /// Samples the control thread could not publish (slow reader).
    pub dropped: u64,
}

/// How a scan ended on the control thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ScanOutcome {
    Completed,
    Aborted,
    Faulted,
}

/// A scan's end, with its figures.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanEnded {
    pub scan_id: i64,
    pub outcome: ScanOutcome,
    pub reason: String,
    /// Figures of the whole scan (force error, lateral error, duration, faults), JSON.
    pub figures: serde_json::Value,
}

/// One ultrasound frame, pose-stamped, as an encoded PNG.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveFrame {
    pub scan_id: i64,
    pub index: u32,
    pub t: f64,
    pub position: [f64; 3],
    pub quaternion: [f64; 4],
    pub offset_m: Option<f64>,
    pub confident: bool,
    pub png: Vec<u8>,
}

/// What the control thread reports besides telemetry.
#[derive(Debug, Clone, PartialEq)]
pub enum RobotEvent {
    Ended(ScanEnded),
    Frame(LiveFrame),
}

/// A reader of the telemetry stream; `next` never blocks.
pub trait SampleCursor: Send {
    fn next(&mut self) -> Option<LiveSample>;
}

/// The control thread, seen from the server.
pub trait Robot: Send + Sync + 'static {
    /// Starts a scan; blocks at most `timeout` for the acknowledgement.
    fn start_scan(&self, cmd: &ScanCommand, timeout: Duration) -> Result<(), RobotError>;
    /// Aborts the running scan (the probe backs off); blocks at most `timeout`.
    fn abort(&self, reason: &str, timeout: Duration) -> Result<(), RobotError>;
    /// A new reader of the telemetry, from now on.
    fn subscribe(&self) -> Box<dyn SampleCursor>;
    /// The next event, if any; never blocks.
    fn next_event(&self) -> Option<RobotEvent>;
}

/// No control thread at all: every command is refused. For `serve --no-robot`-like uses and for
/// tests of the paths that must never reach a robot.
#[derive(Debug, Default)]
pub struct Offline;

struct NoSamples;

impl SampleCursor for NoSamples {
    fn next(&mut self) -> Option<LiveSample> {
        None
    }
}

impl Robot for Offline {
    fn start_scan(&self, _: &ScanCommand, _: Duration) -> Result<(), RobotError> {
        Err(RobotError::Stopped)
    }
    fn abort(&self, _: &str, _: Duration) -> Result<(), RobotError> {
        Err(RobotError::Stopped)
    }
    fn subscribe(&self) -> Box<dyn SampleCursor> {
        Box::new(NoSamples)
    }
    fn next_event(&self) -> Option<RobotEvent> {
        None
    }
}
