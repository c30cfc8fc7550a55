//! What a scan records and hands back: its rows, frames, faults and figures. The loop appends to
//! records whose capacity was reserved when the scan was prepared ([`push_bounded`]); the caller
//! turns them into a [`ScanResult`].

use crate::controller::Fault;
use crate::detector::Detection;
use crate::ultrasound::Frame;
use nalgebra::{Isometry3, Vector3};

/// Root-mean-square and largest absolute value.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ErrorFigures {
    pub rms: f64,
    pub max_abs: f64,
}

impl ErrorFigures {
    pub fn of(values: impl Iterator<Item = f64>) -> Self {
        let (mut s2, mut m, mut k) = (0.0, 0.0f64, 0usize);
        for v in values {
            s2 += v * v;
            m = m.max(v.abs());
            k += 1;
        }
        Self {
            rms: if k > 0 { (s2 / k as f64).sqrt() } else { 0.0 },
            max_abs: m,
        }
    }
}

/// One telemetry row (every tick of the sweep, decimated to 50 Hz).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanRow {
    pub t: f64,
    pub force_true_n: f64,
    pub force_measured_n: f64,
    pub force_ref_n: f64,
    /// True probe position and the reference, base frame.
    pub position: Vector3<f64>,
    pub position_ref: Vector3<f64>,
    /// Height along the spine and lateral error of the probe centre from the true line, m.
    pub s_m: f64,
    pub lateral_error_m: f64,
    /// The true line's lateral offset at that height, m (phantom's right).
    pub line_r_m: f64,
    pub probe_r_m: f64,
    pub offset_filtered_m: f64,
    pub locked: bool,
    /// The controller's estimate of the back's contact stiffness, N/m (0: none yet).
    pub stiffness_estimate_n_per_m: f64,
    /// Truth: the phantom's material stiffness at the probe's height `s_m`, N/m (evaluation only).
    pub stiffness_true_n_per_m: f64,
    /// Truth: the contact's stiffness along the probe axis in the plant (the points of the face in
    /// contact now; see [`crate::hardware::Truth`]), N/m; NaN without a simulator.
    pub contact_stiffness_true_n_per_m: f64,
}

/// One frame's record: when, where, and what the detector said.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRecord {
    pub t: f64,
    pub pose: Isometry3<f64>,
    pub detection: Detection,
    /// True lateral offset of the process in the image, m (evaluation only), if one was visible.
    pub true_offset_m: Option<f64>,
}

/// One ultrasound frame with its pose and detection. Its buffer belongs to the service's pool:
/// give it back with [`super::RobotService::recycle`] once written out.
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

/// Where a scan left the patient, at its end (every end: completed, aborted, faulted, a panic).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FinalState {
    /// The true contact force at the end, N: ground truth from the simulator; `None` on the
    /// drivers, which have none.
    pub force_true_n: Option<f64>,
    /// How far the probe face is off the skin at the end, along the probe axis, mm (negative:
    /// pressed in); `None` if no pose was known.
    pub retract_mm: Option<f64>,
    /// What `retract_mm` compares: [`RETRACT_FROM_TRUTH`] or [`RETRACT_FROM_MODEL`].
    pub retract_source: &'static str,
}

/// `retract_mm` on the simulator: a truth figure.
pub const RETRACT_FROM_TRUTH: &str =
    "truth: the simulator's probe pose against the phantom's skin surface (before any injected surface jump)";
/// `retract_mm` on the drivers: measured geometry.
pub const RETRACT_FROM_MODEL: &str =
    "measured: the model's probe pose at the controller's joints against the configured phantom's skin surface";

/// What a scan recorded, handed back when it ends.
pub struct ScanResult {
    pub scan_id: i64,
    pub end: ScanEnd,
    pub force_setpoint_n: f64,
    /// Sweep rows at 50 Hz (empty if the sweep never began).
    pub rows: Vec<ScanRow>,
    pub frames: Vec<FrameRecord>,
    /// The faults raised, in order (a fault repeated cycle after cycle once), and the loop time
    /// each was raised at, s.
    pub faults: Vec<Fault>,
    pub fault_times_s: Vec<f64>,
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
    /// Loop time the sweep began, s (`None`: it never did).
    pub sweep_t0_s: Option<f64>,
    /// For an abort: wall time from the caller's `abort` to the control thread's first safe-state
    /// command (the back-off begins in that same update), s.
    pub abort_reaction_s: Option<f64>,
    /// The largest pressing force of the whole scan, every tick: true on the simulator, measured
    /// on the drivers, N.
    pub peak_force_n: f64,
    /// Where the scan left the patient.
    pub final_state: FinalState,
}

impl ScanResult {
    /// The first fault raised at or after loop time `t`, s.
    pub fn first_fault_from(&self, t: f64) -> Option<Fault> {
        self.faults
            .iter()
            .zip(&self.fault_times_s)
            .find(|(_, &ft)| ft >= t)
            .map(|(f, _)| *f)
    }
}

/// Appends to a record whose capacity was reserved before the loop: full means dropped, never a
/// reallocation on the real-time thread.
pub(crate) fn push_bounded<T>(record: &mut Vec<T>, value: T) {
    if record.len() < record.capacity() {
        record.push(value);
    }
}
