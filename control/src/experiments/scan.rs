//! The autonomous scan on the embedded simulator: the probe climbs a phantom's back from L5 at
//! constant speed under force control while the spinous process is kept centred in the ultrasound
//! image by what the detector sees.
//!
//! A run goes: zero the sensor 5 mm above the skin (0.3 s), approach at 5 mm/s until touch, ramp
//! the force to the setpoint and settle (1.5 s), then sweep until the probe reaches the requested
//! length (default: the phantom's L5–T1 length). Frames are rendered at 10 fps from the plant's true
//! probe pose and contact force (what a real probe would see), in the loop's read phase, and the
//! detection of each frame feeds the guidance. The lateral error is the probe centre against the
//! phantom's true spinous-process line, which nothing in the loop reads.

use crate::controller::{Controller, ControllerConfig, Fault, Mode, NormalReference, Reference};
use crate::detector::{Detection, DetectorConfig, SpinousDetector};
use crate::experiments::board::ErrorFigures;
use crate::guidance::{force_for_bmi, Guidance, GuidanceConfig};
use crate::hardware::{Actuation, Hardware};
use crate::lfd::schedule::{GainSchedule, ScheduleInput};
use crate::model::RobotModel;
use crate::phantom::Phantom;
use crate::phantom::ProbePlacement;
use crate::rt::{self, Cycle, Flow, LoopStats, Speed};
use crate::sim::{SimConfig, Simulator};
use crate::ultrasound::{Frame, UltrasoundConfig, UltrasoundRenderer};
use nalgebra::{Isometry3, Vector3};

/// Settings of one scan.
#[derive(Clone)]
pub struct ScanSetup {
    pub actuation: Actuation,
    pub speed: Speed,
    pub seed: u64,
    /// Force setpoint, N (`None`: from the phantom's BMI).
    pub force_n: Option<f64>,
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
}

impl ScanSetup {
    pub fn new(actuation: Actuation) -> Self {
        Self {
            actuation,
            speed: Speed::Max,
            seed: 1,
            force_n: None,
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
}

/// One frame's record: when, where, and what the detector said (its pixels are in
/// [`ScanOutcome::pixels`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRecord {
    pub t: f64,
    pub pose: Isometry3<f64>,
    pub detection: Detection,
    /// True lateral offset of the process in the image, m (evaluation only), if one was visible.
    pub true_offset_m: Option<f64>,
}

/// What a scan measured.
pub struct ScanOutcome {
    pub rows: Vec<ScanRow>,
    pub frames: Vec<FrameRecord>,
    /// The sweep frames' pixels, frame-major: frame `k` of `frames` is
    /// `pixels[k·w·h .. (k+1)·w·h]` with `(w, h) = frame_size` (row-major, as [`Frame::pixels`]).
    pub pixels: Vec<u8>,
    pub frame_size: (usize, usize),
    pub force_setpoint_n: f64,
    /// Sweep duration (simulated), s.
    pub duration_s: f64,
    pub force: ErrorFigures,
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
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Zero,
    Approach,
    Settle { t0: f64 },
    Sweep { t0: f64, s0: f64 },
}

const ZERO_S: f64 = 0.3;
const APPROACH_SPEED: f64 = 0.005;
const TOUCH_N: f64 = 1.0;
const RAMP_S: f64 = 0.8;
const SETTLE_S: f64 = 1.5;
const APPROACH_TIMEOUT_S: f64 = 6.0;
const ROW_EVERY_S: f64 = 0.02;

struct ScanCycle {
    controller: Controller,
    guidance: Guidance,
    phantom: Phantom,
    renderer: UltrasoundRenderer,
    detector: SpinousDetector,
    frame: Frame,
    frame_period: f64,
    next_frame_t: f64,
    /// The last frame's detection: frame time, probe pose, offset, depth, confidence.
    pending: Option<(f64, Isometry3<f64>, f64, f64, f64)>,
    force_n: f64,
    length_m: f64,
    profile: Option<GainSchedule>,
    start_pose: Isometry3<f64>,
    io: super::HardwareIo,
    phase: Phase,
    rows: Vec<ScanRow>,
    frames: Vec<FrameRecord>,
    /// Pixels of the kept frames, reserved for as many frames as `frames` holds.
    pixels: Vec<u8>,
    faults: Vec<Fault>,
    completed: bool,
    last_force: f64,
    last_pose: Isometry3<f64>,
    last_moment: Vector3<f64>,
    approach_t0: f64,
    next_row_t: f64,
    fault_t: Option<f64>,
    dt: f64,
}

impl ScanCycle {
    fn local(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.phantom.frame().to_local(p)
    }
}

impl<H: Hardware + ?Sized> Cycle<H> for ScanCycle {
    fn read(&mut self, t: f64, hw: &mut H) {
        self.io.read(t, hw);
        // The ultrasound machine: a frame every 1/10 s from where the probe really is.
        if t + 1e-9 >= self.next_frame_t {
            self.next_frame_t += self.frame_period;
            if let Some(truth) = self.io.truth {
                let ft = self.renderer.render(
                    t,
                    &truth.probe_pose,
                    truth.contact_normal_force,
                    &mut self.frame,
                );
                let det = self.detector.detect(&self.frame);
                let offset = self.detector.offset_m(&det);
                let depth = self.detector.depth_m(&det);
                self.pending = Some((t, truth.probe_pose, offset, depth, det.confidence));
                if self.frames.len() < self.frames.capacity()
                    && matches!(self.phase, Phase::Sweep { .. })
                    && self.pixels.capacity() - self.pixels.len() >= self.frame.pixels.len()
                {
                    // Within the reserved capacity: no allocation.
                    self.pixels.extend_from_slice(&self.frame.pixels);
                    self.frames.push(FrameRecord {
                        t,
                        pose: truth.probe_pose,
                        detection: det,
                        true_offset_m: ft
                            .process
                            .filter(|p| p.visibility > 0.5)
                            .map(|p| p.offset_m),
                    });
                }
            }
        }
    }

    fn update(&mut self, t: f64) -> Flow {
        if let Some(f) = self.io.apply_fault(&mut self.controller, t) {
            super::push_bounded(&mut self.faults, f);
        }
        if let Some((t_frame, pose, offset, depth, confidence)) = self.pending.take() {
            if matches!(self.phase, Phase::Settle { .. } | Phase::Sweep { .. }) {
                self.guidance
                    .on_detection(t_frame, &pose, offset, depth, confidence);
            }
        }
        let here = self.last_pose.translation.vector;
        match self.phase {
            Phase::Zero if t >= ZERO_S => {
                self.phase = Phase::Approach;
                self.approach_t0 = t;
            }
            Phase::Approach => {
                if self.last_force > TOUCH_N {
                    self.guidance.position = here;
                    self.phase = Phase::Settle { t0: t };
                } else if t - self.approach_t0 > APPROACH_TIMEOUT_S {
                    return Flow::Stop;
                }
            }
            Phase::Settle { t0 } if t - t0 >= SETTLE_S => {
                let s0 = self.local(&here).y;
                self.phase = Phase::Sweep { t0: t, s0 };
            }
            Phase::Sweep { s0, .. } => {
                let s = self.local(&here).y;
                if s - s0 >= self.length_m {
                    self.completed = true;
                    return Flow::Stop;
                }
            }
            _ => {}
        }
        let (sweeping, progress) = match self.phase {
            Phase::Sweep { s0, .. } => (
                true,
                ((self.local(&here).y - s0) / self.length_m).clamp(0.0, 1.0),
            ),
            _ => (false, 0.0),
        };
        let in_contact = matches!(self.phase, Phase::Settle { .. } | Phase::Sweep { .. });
        if in_contact {
            self.guidance
                .step(self.dt, &here, &self.last_moment, sweeping);
        }
        let mut reference = Reference::hold(&self.start_pose);
        match self.phase {
            Phase::Zero => reference.zero_sensor = true,
            Phase::Approach => {
                reference.normal = NormalReference::Velocity {
                    speed_m_per_s: APPROACH_SPEED,
                }
            }
            Phase::Settle { t0 } => {
                let s = ((t - t0) / RAMP_S).clamp(0.0, 1.0);
                let blend = s * s * (3.0 - 2.0 * s);
                let f0 = TOUCH_N;
                let rate = if s < 1.0 {
                    (self.force_n - f0) * 6.0 * s * (1.0 - s) / RAMP_S
                } else {
                    0.0
                };
                reference.normal = NormalReference::Force {
                    force_n: f0 + (self.force_n - f0) * blend,
                    rate_n_per_s: rate,
                };
            }
            Phase::Sweep { .. } => {
                reference.normal = NormalReference::Force {
                    force_n: self.force_n,
                    rate_n_per_s: 0.0,
                };
            }
        }
        if in_contact {
            reference.position = self.guidance.position;
            reference.velocity = self.guidance.velocity;
            reference.rotation = self.guidance.rotation;
            reference.angular_velocity = self.guidance.angular_velocity;
        }
        if let (Some(profile), true) = (&self.profile, sweeping) {
            let r_e = self.last_pose.rotation.to_rotation_matrix().into_inner();
            reference.gains =
                Some(profile.reference_gains(ScheduleInput::Progress(progress), &r_e));
        }
        let report = self.controller.tick(
            t,
            &self.io.arm,
            &self.io.ft,
            &reference,
            &mut self.io.command,
        );
        if let Some(f) = report.fault {
            super::push_bounded(&mut self.faults, f);
        }
        self.last_force = report.measured_force_n;
        self.last_pose = report.probe_pose;
        self.last_moment = self.controller.contact_moment();
        if let (Phase::Sweep { t0, .. }, Some(truth)) = (self.phase, self.io.truth) {
            if t >= self.next_row_t && self.rows.len() < self.rows.capacity() {
                self.next_row_t = t + ROW_EVERY_S;
                let p = truth.probe_pose.translation.vector;
                let l = self.local(&p);
                let line_r = self.phantom.lateral_offset_m(l.y);
                self.rows.push(ScanRow {
                    t: t - t0,
                    force_true_n: truth.contact_normal_force,
                    force_measured_n: report.measured_force_n,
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
        }
        if report.mode == Mode::Safe
            && super::safe_state_done(&self.controller, t, &mut self.fault_t)
        {
            return Flow::Stop;
        }
        Flow::Continue
    }

    fn write(&mut self, t: f64, hw: &mut H) {
        self.io.write(t, hw);
    }
}

/// Why a scan could not start.
#[derive(Debug, thiserror::Error)]
pub enum ScanError {
    #[error("{0}")]
    Setup(String),
}

/// Runs an autonomous scan of `phantom` on the embedded simulator.
pub fn run(
    model: &RobotModel,
    phantom: &Phantom,
    setup: ScanSetup,
) -> Result<ScanOutcome, ScanError> {
    setup.guidance.validate().map_err(ScanError::Setup)?;
    let probe = model
        .frame_id(&setup.controller.probe_frame)
        .ok_or_else(|| ScanError::Setup(format!("no frame '{}'", setup.controller.probe_frame)))?;
    // Refuse a phantom the arm cannot scan before anything moves; its first configuration seeds
    // the start pose's IK so the arm starts in the configuration the whole path was checked in.
    let reach = phantom
        .reach_report(model, probe)
        .map_err(ScanError::Setup)?;
    let force_n = setup
        .force_n
        .unwrap_or_else(|| force_for_bmi(phantom.bmi()));
    if !(3.0..=20.0).contains(&force_n) {
        return Err(ScanError::Setup(format!(
            "force setpoint {force_n} N is outside [3, 20] N"
        )));
    }
    let length_m = setup
        .length_m
        .unwrap_or(phantom.spine_length_m() - setup.start_s_m);
    if !(length_m > 0.0 && setup.start_s_m + length_m <= phantom.spine_length_m() + 1e-9) {
        return Err(ScanError::Setup(format!(
            "scan length {length_m} m from {} m does not fit the phantom's {} m spine",
            setup.start_s_m,
            phantom.spine_length_m()
        )));
    }
    let start_pose = phantom.probe_pose(&ProbePlacement {
        s_m: setup.start_s_m,
        lateral_m: setup.start_lateral_m,
        press_m: -0.005,
        ..Default::default()
    });
    let seed_q = reach
        .q
        .first()
        .cloned()
        .unwrap_or_else(|| vec![0.0; model.nv()]);
    let q0 = crate::ik::solve(model, probe, &start_pose, &seed_q)
        .map_err(|e| ScanError::Setup(format!("start pose unreachable: {e}")))?;
    let sim = Simulator::new(
        model,
        &setup.sim,
        Box::new(phantom.surface().clone()),
        &q0,
        setup.actuation,
        setup.seed,
    )
    .map_err(|e| ScanError::Setup(e.to_string()))?;
    let mut controller_cfg = setup.controller.clone();
    if controller_cfg.admittance.stiffness_estimate_n_per_m <= 0.0 {
        controller_cfg.admittance.stiffness_estimate_n_per_m = phantom.material().stiffness_n_per_m;
    }
    let mut controller = Controller::new(model.clone(), controller_cfg, setup.actuation, &q0)
        .map_err(|e| ScanError::Setup(e.to_string()))?;
    controller.set_posture(&q0);
    let mut us_cfg = setup.ultrasound;
    us_cfg.seed = us_cfg.seed.wrapping_add(setup.seed);
    let renderer = UltrasoundRenderer::new(phantom, us_cfg).map_err(ScanError::Setup)?;
    let detector =
        SpinousDetector::new(renderer.geometry(), setup.detector).map_err(ScanError::Setup)?;
    let mut guidance_cfg = setup.guidance;
    guidance_cfg.confidence_threshold = detector.threshold();
    let guidance = Guidance::new(
        guidance_cfg,
        start_pose.translation.vector,
        phantom.nominal_rotation(),
    );
    let period = setup.actuation.period_s();
    let sweep_s = length_m / guidance_cfg.speed_m_per_s;
    let total_s = ZERO_S + APPROACH_TIMEOUT_S + SETTLE_S + sweep_s * 1.5 + 5.0;
    let frame = Frame::new(renderer.geometry());
    let frame_capacity = (total_s * us_cfg.frame_rate_hz) as usize + 16;
    let frame_size = (frame.width, frame.height);
    let cycle = ScanCycle {
        controller,
        guidance,
        phantom: phantom.clone(),
        frame_period: 1.0 / us_cfg.frame_rate_hz,
        next_frame_t: 0.0,
        renderer,
        detector,
        frame,
        pending: None,
        force_n,
        length_m,
        profile: setup.profile.clone(),
        start_pose,
        io: super::HardwareIo::new(model.nv()),
        phase: Phase::Zero,
        rows: Vec::with_capacity((total_s / ROW_EVERY_S) as usize + 16),
        frames: Vec::with_capacity(frame_capacity),
        pixels: Vec::with_capacity(frame_capacity * frame_size.0 * frame_size.1),
        faults: Vec::with_capacity(64),
        completed: false,
        last_force: 0.0,
        last_pose: start_pose,
        last_moment: Vector3::zeros(),
        approach_t0: 0.0,
        next_row_t: 0.0,
        fault_t: None,
        dt: period,
    };
    let max_ticks = (total_s / period).ceil() as u64;
    let handle = rt::spawn(
        period,
        setup.speed,
        max_ticks,
        setup.rt_priority,
        sim,
        cycle,
    )
    .map_err(|e| ScanError::Setup(format!("cannot start the real-time thread: {e}")))?;
    let (stats, _sim, cycle) = handle
        .join()
        .map_err(|_| ScanError::Setup("the real-time thread panicked".into()))?;
    let force = ErrorFigures::of(cycle.rows.iter().map(|r| r.force_true_n - r.force_ref_n));
    let lateral_mm = ErrorFigures::of(cycle.rows.iter().map(|r| r.lateral_error_m * 1000.0));
    let thr = cycle.detector.threshold();
    let mut errors: Vec<f64> = Vec::new();
    let (mut visible, mut hits, mut gaps, mut false_pos) = (0usize, 0usize, 0usize, 0usize);
    for f in &cycle.frames {
        match f.true_offset_m {
            Some(truth) => {
                visible += 1;
                if f.detection.is_confident(thr) {
                    hits += 1;
                    errors.push((cycle.detector.offset_m(&f.detection) - truth).abs() * 1000.0);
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
    Ok(ScanOutcome {
        duration_s: cycle.rows.last().map_or(0.0, |r| r.t),
        force,
        lateral_mm,
        detector_error_p50_mm: q(0.5),
        detector_error_p95_mm: q(0.95),
        detector_hit_rate: if visible > 0 {
            hits as f64 / visible as f64
        } else {
            0.0
        },
        detector_false_positive_rate: if gaps > 0 {
            false_pos as f64 / gaps as f64
        } else {
            0.0
        },
        faults: cycle.faults,
        completed: cycle.completed,
        force_setpoint_n: force_n,
        stats,
        rows: cycle.rows,
        frames: cycle.frames,
        pixels: cycle.pixels,
        frame_size,
    })
}
