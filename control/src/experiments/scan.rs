//! The autonomous scan on the embedded simulator: the probe climbs a phantom's back from L5 at
//! constant speed under force control while the spinous process is kept centred in the ultrasound
//! image by what the detector sees.
//!
//! A scan runs through [`crate::service::RobotService`], the same real-time loop the server uses:
//! the probe is parked 8 cm above the start, moves down, zeroes the sensor 5 mm above the skin
//! (0.3 s), approaches at 5 mm/s until touch, ramps the force to the setpoint and settles (1.5 s),
//! sweeps until the probe reaches the requested length (default: the phantom's L5–T1 length), and
//! lifts off. Frames are rendered at 10 fps from the plant's true probe pose and contact force (what
//! a real probe would see) on the service's ultrasound thread, and each frame's detection feeds the
//! guidance. Here, on the caller's thread, the sweep's frames are kept and — when asked — compounded
//! into the reconstruction as they arrive. The lateral error is the probe centre against the
//! phantom's true spinous-process line, which nothing in the loop reads.

use crate::controller::{ControllerConfig, Fault};
use crate::detector::{Detection, DetectorConfig};
use crate::guidance::{ForcePolicy, GuidanceConfig};
use crate::hardware::Actuation;
use crate::inject::Plan;
use crate::lfd::schedule::GainSchedule;
use crate::model::RobotModel;
use crate::phantom::{Phantom, ProbePlacement};
use crate::recon::{Incremental, ProbeCalibration, ReconConfig, ReconError, Reconstruction};
use crate::rt::{LoopStats, Speed};
use crate::service::{
    ErrorFigures, RobotService, ScanEnd, ScanRequest, ServiceConfig, ServiceError, ServiceEvent,
};
use crate::sim::SimConfig;
use crate::ultrasound::{UltrasoundConfig, UltrasoundRenderer};
use nalgebra::{Isometry3, Vector3};
use std::time::{Duration, Instant};

/// Settings of one scan.
#[derive(Clone)]
pub struct ScanSetup {
    pub actuation: Actuation,
    pub speed: Speed,
    pub seed: u64,
    /// Force setpoint, N (`None`: from the phantom's BMI by `force_policy`).
    pub force_n: Option<f64>,
    /// The BMI → force policy (the configuration file's `[server.force_policy]`, as the server's).
    pub force_policy: ForcePolicy,
    /// Length of the sweep along the spine from the start, m (`None`: to T1).
    pub length_m: Option<f64>,
    /// Lateral error of the start point from the spinous-process line, m (toward the patient's right).
    pub start_lateral_m: f64,
    /// Height of the start above L5's tip, m.
    pub start_s_m: f64,
    pub guidance: GuidanceConfig,
    pub controller: ControllerConfig,
    pub sim: SimConfig,
    pub ultrasound: UltrasoundConfig,
    pub detector: DetectorConfig,
    /// A learned impedance schedule, read at the scan's progress (`None`: the configured gains).
    pub profile: Option<GainSchedule>,
    pub rt_priority: Option<u8>,
    /// Reconstruct while the scan runs, with these settings (`None`: keep the frames only).
    pub reconstruction: Option<(ReconConfig, ProbeCalibration)>,
    /// The probe calibration loaded for this rig (`None`: none, and the scan refuses to start;
    /// the default is the simulated probe's; see [`ServiceConfig::probe_calibration`]).
    pub probe_calibration: Option<ProbeCalibration>,
    /// Faults to inject (see [`crate::inject`]).
    pub injections: Vec<crate::inject::Injection>,
    /// The loop's checks of the hardware's freshness and saturation.
    pub watchdog: crate::service::Watchdog,
}

impl ScanSetup {
    pub fn new(actuation: Actuation) -> Self {
        Self {
            actuation,
            speed: Speed::Max,
            seed: 1,
            force_n: None,
            force_policy: ForcePolicy::default(),
            length_m: None,
            start_lateral_m: 0.005,
            start_s_m: 0.0,
            guidance: GuidanceConfig::default(),
            controller: ControllerConfig::default(),
            sim: SimConfig::default(),
            ultrasound: UltrasoundConfig::default(),
            detector: DetectorConfig::default(),
            profile: None,
            rt_priority: None,
            reconstruction: None,
            probe_calibration: Some(ProbeCalibration::default()),
            injections: Vec::new(),
            watchdog: crate::service::Watchdog::default(),
        }
    }
}

pub use crate::service::{FrameRecord, ScanRow};

/// What a scan measured.
pub struct ScanOutcome {
    pub rows: Vec<ScanRow>,
    /// The controller's contact-stiffness estimate over the sweep against the phantom's local
    /// stiffness (truth).
    pub stiffness: super::tissue::StiffnessFigures,
    pub frames: Vec<FrameRecord>,
    /// The sweep frames' pixels, frame-major: frame `k` of `frames` is
    /// `pixels[k·w·h .. (k+1)·w·h]` with `(w, h) = frame_size` (row-major, as [`Frame::pixels`]).
    pub pixels: Vec<u8>,
    pub frame_size: (usize, usize),
    pub force_setpoint_n: f64,
    /// Sweep duration (simulated), s.
    pub duration_s: f64,
    /// Force against the setpoint: true force on the simulator, measured on the drivers.
    pub force: ErrorFigures,
    pub force_is_true: bool,
    /// Lateral error of the probe centre from the true spinous-process line, mm.
    pub lateral_mm: ErrorFigures,
    /// Detector on the scan's own frames: lateral error p50/p95 (mm) on frames with a visible
    /// process and a confident detection, the share of confident detections on visible frames, and
    /// the false-positive rate on frames with none.
    pub detector_error_p50_mm: f64,
    pub detector_error_p95_mm: f64,
    pub detector_hit_rate: f64,
    pub detector_false_positive_rate: f64,
    pub faults: Vec<Fault>,
    pub stats: LoopStats,
    pub completed: bool,
    /// How the scan ended: `completed`, `aborted`, `faulted`, `no_contact`.
    pub end: &'static str,
    /// The largest pressing force of the whole scan, every tick (true on the simulator), N.
    pub peak_force_n: f64,
    /// What each injected fault did.
    pub injections: Vec<crate::inject::InjectionReport>,
    /// Where the scan left the patient: the true force at the end and the probe's distance off
    /// the skin.
    pub final_state: crate::service::FinalState,
    /// Sweep frames the loop recorded that did not reach this thread (the service drops a frame
    /// rather than wait for a slow reader in real time); always 0 at [`Speed::Max`].
    pub frames_dropped: usize,
    /// The reconstruction made during the scan, if asked for.
    pub reconstruction: Option<Result<Reconstruction, ReconError>>,
    /// Wall time from the last sweep frame's arrival to the reconstruction being ready, s.
    pub volume_ready_s: Option<f64>,
}

/// Why a scan could not start.
#[derive(Debug, thiserror::Error)]
pub enum ScanError {
    /// The ultrasound machine refused its configuration (its reason).
    #[error(transparent)]
    Ultrasound(crate::ultrasound::UltrasoundError),
    #[error("reconstruction: {0}")]
    Reconstruction(ReconError),
    #[error(transparent)]
    Service(#[from] ServiceError),
    #[error("the control loop sent nothing for {} s", .0.as_secs())]
    Silent(Duration),
    #[error("the real-time thread panicked")]
    Panicked,
}

/// How far the planned reconstruction grid reaches across the back on either side of the straight
/// L5–T1 axis, m: room for the curve the guidance follows (the largest shipped curve strays about
/// 30 mm).
pub const PLAN_LATERAL_M: f64 = 0.045;

/// ... and how far it may be tilted from the nominal orientation, rad.
const PLAN_TILT_RAD: f64 = 0.15;

/// The wall time a scan may go without any word from the loop.
const SILENCE_LIMIT: Duration = Duration::from_secs(30);

/// Runs an autonomous scan of `phantom` on the embedded simulator.
pub fn run(
    model: &RobotModel,
    phantom: &Phantom,
    setup: ScanSetup,
) -> Result<ScanOutcome, ScanError> {
    run_inner(model, phantom, setup, None)
}

/// Runs an autonomous scan of `phantom` on the given arm and sensor (the drivers of `[hardware]`,
/// e.g. against `spinesweep emulate xarm --phantom`): real time and servo only. The probe starts
/// wherever the arm is. Without ground truth, frames and errors use the model's pose at the
/// measured joints, and the force figures the measured force ([`ScanOutcome::force_is_true`]).
pub fn run_on(
    model: &RobotModel,
    phantom: &Phantom,
    setup: ScanSetup,
    hardware: crate::service::Backend,
) -> Result<ScanOutcome, ScanError> {
    run_inner(model, phantom, setup, Some(hardware))
}

fn run_inner(
    model: &RobotModel,
    phantom: &Phantom,
    setup: ScanSetup,
    hardware: Option<crate::service::Backend>,
) -> Result<ScanOutcome, ScanError> {
    let force_n = setup
        .force_n
        .unwrap_or_else(|| setup.force_policy.force_for_bmi(phantom.bmi()));
    let mut cfg = ServiceConfig::new(model.clone(), phantom.clone(), setup.actuation);
    cfg.speed = setup.speed;
    cfg.rt_priority = setup.rt_priority;
    cfg.seed = setup.seed;
    cfg.controller = setup.controller.clone();
    cfg.guidance = setup.guidance;
    cfg.sim = setup.sim.clone();
    cfg.ultrasound = setup.ultrasound;
    cfg.detector = setup.detector;
    cfg.watchdog = setup.watchdog;
    cfg.probe_calibration = setup.probe_calibration;
    let plan = Plan::new(
        setup.injections.clone(),
        cfg.heartbeat_timeout_s,
        cfg.controller.safe.force_cap_n,
    );
    let mut req = ScanRequest::new(0, force_n);
    req.heartbeat = plan.needs_heartbeat();
    req.detection_filter = plan.detection_filter();
    req.speed_m_per_s = setup.guidance.speed_m_per_s;
    req.start_s_m = setup.start_s_m;
    req.length_m = setup.length_m;
    req.start_lateral_m = setup.start_lateral_m;
    req.profile = setup.profile.clone();
    // Checked before anything starts (the service checks it again).
    let length_m = setup
        .length_m
        .unwrap_or(phantom.spine_length_m() - setup.start_s_m);
    let geometry = *UltrasoundRenderer::new(phantom, setup.ultrasound)
        .map_err(ScanError::Ultrasound)?
        .geometry();
    let frame_size = (geometry.width_px, geometry.height_px);
    let mut recon = match setup.reconstruction {
        Some((rcfg, calib)) => {
            let plan = planned_path(phantom, setup.start_s_m, length_m);
            Some(
                Incremental::new(&plan, frame_size, &calib, &rcfg)
                    .map_err(ScanError::Reconstruction)?,
            )
        }
        None => None,
    };
    let service =
        RobotService::start_with_scan_through(cfg, req, hardware, |hw, op| plan.wrap(hw, op))?;
    let capacity = (length_m / setup.guidance.speed_m_per_s * 10.0 * 1.2) as usize + 64;
    let mut frames: Vec<FrameRecord> = Vec::with_capacity(capacity);
    let mut pixels: Vec<u8> = Vec::with_capacity(capacity * frame_size.0 * frame_size.1);
    let mut last_frame = Instant::now();
    let mut heard = Instant::now();
    // The volume is finished as soon as the sweep is over (the first frame after it, or the end):
    // the reconstruction, and how long after the last sweep frame it was ready.
    let mut finished: Option<(Result<Reconstruction, ReconError>, f64)> = None;
    let finish = |recon: &mut Option<Incremental>, last: Instant| {
        recon
            .take()
            .map(|r| (r.finish(), last.elapsed().as_secs_f64()))
    };
    let result = loop {
        match service.wait_event(Duration::from_millis(250)) {
            Some(ServiceEvent::Frame(f)) => {
                heard = Instant::now();
                if !f.sweep && !frames.is_empty() && finished.is_none() {
                    finished = finish(&mut recon, last_frame);
                }
                if f.sweep {
                    last_frame = heard;
                    pixels.extend_from_slice(&f.frame.pixels);
                    frames.push(FrameRecord {
                        t: f.frame.t,
                        pose: f.frame.pose,
                        detection: f.detection,
                        true_offset_m: f.true_offset_m,
                    });
                    if let Some(r) = recon.as_mut() {
                        r.add(&f.frame.pose, f.detection, &f.frame.pixels);
                    }
                }
                service.recycle(f.frame);
            }
            Some(ServiceEvent::ScanFinished(r)) => break r,
            // No demonstration runs beside a scan.
            Some(ServiceEvent::DemoFinished(_)) => {}
            None if heard.elapsed() > SILENCE_LIMIT => {
                return Err(ScanError::Silent(SILENCE_LIMIT))
            }
            None => {}
        }
    };
    let stats = service.shutdown().ok_or(ScanError::Panicked)?;
    if finished.is_none() {
        finished = finish(&mut recon, last_frame);
    }
    let (reconstruction, volume_ready_s) = match finished {
        Some((r, s)) => (Some(r), Some(s)),
        None => (None, None),
    };
    let thr = setup.detector.threshold;
    let offset_m = |d: &Detection| d.offset_px * geometry.lateral_m_per_px();
    let mut errors: Vec<f64> = Vec::new();
    let (mut visible, mut hits, mut gaps, mut false_pos) = (0usize, 0usize, 0usize, 0usize);
    for f in &frames {
        match f.true_offset_m {
            Some(truth) => {
                visible += 1;
                if f.detection.is_confident(thr) {
                    hits += 1;
                    errors.push((offset_m(&f.detection) - truth).abs() * 1000.0);
                }
            }
            None => {
                gaps += 1;
                if f.detection.is_confident(thr) {
                    false_pos += 1;
                }
            }
        }
    }
    errors.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| {
        if errors.is_empty() {
            0.0
        } else {
            errors[((p * errors.len() as f64).ceil() as usize).clamp(1, errors.len()) - 1]
        }
    };
    let rate = |n: usize, d: usize| if d > 0 { n as f64 / d as f64 } else { 0.0 };
    Ok(ScanOutcome {
        duration_s: result.duration_s,
        force: result.force,
        force_is_true: result.force_is_true,
        lateral_mm: result.lateral_mm,
        detector_error_p50_mm: q(0.5),
        detector_error_p95_mm: q(0.95),
        detector_hit_rate: rate(hits, visible),
        detector_false_positive_rate: rate(false_pos, gaps),
        faults: result.faults.clone(),
        completed: result.end == ScanEnd::Completed,
        end: match result.end {
            ScanEnd::Completed => "completed",
            ScanEnd::Aborted => "aborted",
            ScanEnd::Faulted { .. } => "faulted",
            ScanEnd::NoContact => "no_contact",
        },
        peak_force_n: result.peak_force_n,
        final_state: result.final_state,
        injections: plan.reports(&result),
        force_setpoint_n: result.force_setpoint_n,
        stats,
        frames_dropped: result.frames.len().saturating_sub(frames.len()),
        stiffness: super::tissue::StiffnessFigures::of(result.rows.iter().map(|r| {
            (
                r.stiffness_estimate_n_per_m,
                r.contact_stiffness_true_n_per_m,
                r.stiffness_true_n_per_m,
            )
        })),
        rows: result.rows,
        frames,
        pixels,
        frame_size,
        reconstruction,
        volume_ready_s,
    })
}

/// The sweep's planned path for sizing the reconstruction grid: the probe on the skin over the
/// straight L5–T1 axis at the sweep's two ends, shifted [`PLAN_LATERAL_M`] to either side. It does
/// not read the spine's curve.
fn planned_path(phantom: &Phantom, start_s_m: f64, length_m: f64) -> Vec<Isometry3<f64>> {
    let frame = phantom.frame();
    let mut plan = Vec::with_capacity(20);
    for s in [start_s_m, start_s_m + length_m] {
        let on_line = phantom.probe_pose(&ProbePlacement {
            s_m: s,
            ..Default::default()
        });
        let depth = frame.to_local(&on_line.translation.vector).z;
        let nominal: nalgebra::UnitQuaternion<f64> =
            nalgebra::Rotation3::from_matrix_unchecked(phantom.nominal_rotation()).into();
        for r in [-PLAN_LATERAL_M, PLAN_LATERAL_M] {
            let at = frame.to_world(r, s, depth);
            // Tilted as far as the orientation estimate may take the probe, about its x and y.
            for tilt in [
                Vector3::zeros(),
                Vector3::x() * PLAN_TILT_RAD,
                -Vector3::x() * PLAN_TILT_RAD,
                Vector3::y() * PLAN_TILT_RAD,
                -Vector3::y() * PLAN_TILT_RAD,
            ] {
                let rotation = nominal * nalgebra::UnitQuaternion::from_scaled_axis(tilt);
                plan.push(Isometry3::from_parts(at.into(), rotation));
            }
        }
    }
    plan
}
