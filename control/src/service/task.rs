//! A scan as the loop runs it ([`ScanTask`]): prepared on the caller's thread ([`ScanTask::new`]:
//! the guidance, the ultrasound renderer and detector, the records with their capacity reserved),
//! performed by the loop (the methods marked perform: the ultrasound trigger, the detections, the
//! reference from the phase machine of [`super::scan`], the records), and turned into a
//! [`ScanResult`] on the caller's thread again ([`ScanTask::into_result`]) once the loop hands it
//! back.

use super::imaging::{Acquire, Imaged, Imaging, ToImager};
use super::record::{
    push_bounded, ErrorFigures, FinalState, FrameMsg, FrameRecord, ScanEnd, ScanResult, ScanRow,
    RETRACT_FROM_MODEL, RETRACT_FROM_TRUTH,
};
use super::scan::{self, Event, Phase, PhaseInputs, ScanPlan, PARK_HEIGHT_M};
use super::telemetry::Activity;
use super::{RequestError, ScanRequest, ServiceConfig, ABORT_CODE};
use crate::controller::{Fault, Reference};
use crate::detector::SpinousDetector;
use crate::guidance::{force_setpoint_ok, sweep_speed_ok, Guidance};
use crate::lfd::schedule::{GainSchedule, ScheduleInput};
use crate::phantom::{Phantom, ProbePlacement};
use crate::ultrasound::UltrasoundRenderer;
use nalgebra::{Isometry3, Vector3};
use std::sync::mpsc::{SyncSender, TrySendError};

/// Sweep rows are recorded every this long, s (50 Hz).
const ROW_EVERY_S: f64 = 0.02;

/// Where the probe is and how hard it presses: the simulator's ground truth, or on the drivers the
/// model's pose at the measured joints and the measured force. For records and the ultrasound
/// machine's rendering only: the controller and the guidance never read it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Seen {
    pub pose: Isometry3<f64>,
    pub force_n: f64,
    /// Whether `force_n` is the true contact force (the simulator) or the measured one.
    pub true_force: bool,
}

impl Seen {
    pub(super) fn of(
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
                pose: r.face_pose,
                force_n: r.measured_force_n,
                true_force: false,
            }),
            (None, None) => None,
        }
    }
}

/// The distance from the probe face at `pose` to the phantom's skin along the probe axis (its z,
/// into the back), m: positive off the skin, negative pressed in. The surface's signed distance is
/// followed along the axis (a few secant steps; the probe stands near the normal).
fn skin_distance_m(phantom: &Phantom, pose: &Isometry3<f64>) -> f64 {
    use crate::sim::Surface;
    let p = pose.translation.vector;
    let axis = pose.rotation * Vector3::z();
    let mut d = 0.0;
    for _ in 0..8 {
        let q = phantom.surface().query(&(p + axis * d));
        let along = (-q.normal.dot(&axis)).max(0.2);
        d += q.signed_distance_m / along;
    }
    d
}

/// A scan, prepared off the real-time thread and performed by it.
pub(super) struct ScanTask {
    pub scan_id: i64,
    pub guidance: Guidance,
    phantom: Phantom,
    /// The renderer and detector, until they are handed to the imager at the scan's first cycle.
    imaging: Option<Box<Imaging>>,
    frame_period: f64,
    /// The machine's delay: at a simulated clock the loop waits for a frame once it has passed.
    frame_latency: f64,
    next_frame_t: f64,
    frame_index: u32,
    /// The acquisition the imager has not answered yet: its index and time.
    pub awaiting: Option<(u32, f64)>,
    /// The newest detection for the guidance: frame time, probe pose, offset, depth, confidence.
    /// It is applied once the machine's delay from the frame time has passed, never earlier (so a
    /// run does not depend on how fast the imager happened to be).
    pending: Option<(f64, Isometry3<f64>, f64, f64, f64)>,
    plan: ScanPlan,
    speed_m_per_s: f64,
    profile: Option<GainSchedule>,
    phase: Option<Phase>,
    rows: Vec<ScanRow>,
    frames: Vec<FrameRecord>,
    faults: Vec<Fault>,
    fault_times_s: Vec<f64>,
    pub end: Option<ScanEnd>,
    /// When the safe state began (the scan ends once it has backed the probe off).
    pub fault_t: Option<f64>,
    /// The contact moment the controller estimated at the last tick (the guidance tilts on it).
    pub last_moment: Vector3<f64>,
    next_row_t: f64,
    pub force_ref_n: f64,
    pub progress: f64,
    pub abort_reaction_s: Option<f64>,
    /// Loop time the sweep began.
    sweep_t0: Option<f64>,
    peak_force_n: f64,
    /// Whether the scan needs the operator's heartbeat.
    pub needs_heartbeat: bool,
    /// The scan's range along the spine's axis, m.
    s_range: (f64, f64),
    /// Where the probe was and how hard it pressed when the scan ended.
    final_seen: Option<Seen>,
}

impl ScanTask {
    /// Prepare (the caller's thread): checks the request and builds everything the loop needs.
    pub(super) fn new(cfg: &ServiceConfig, req: ScanRequest) -> Result<Self, RequestError> {
        let phantom = &cfg.phantom;
        if !force_setpoint_ok(req.force_n) {
            return Err(RequestError::ForceSetpoint {
                force_n: req.force_n,
            });
        }
        if !sweep_speed_ok(req.speed_m_per_s) {
            return Err(RequestError::Speed {
                m_per_s: req.speed_m_per_s,
            });
        }
        let spine = phantom.spine_length_m();
        if !(0.0..spine).contains(&req.start_s_m) {
            return Err(RequestError::Start {
                start_m: req.start_s_m,
                spine_m: spine,
            });
        }
        let length_m = req.length_m.unwrap_or(spine - req.start_s_m);
        if !(length_m > 0.0 && req.start_s_m + length_m <= spine + 1e-9) {
            return Err(RequestError::Length {
                length_m,
                start_m: req.start_s_m,
                spine_m: spine,
            });
        }
        if req.start_lateral_m.abs() > 0.03 || !req.start_lateral_m.is_finite() {
            return Err(RequestError::StartLateral(req.start_lateral_m));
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
        let renderer =
            UltrasoundRenderer::new(phantom, us_cfg).map_err(RequestError::Ultrasound)?;
        let detector = SpinousDetector::new(renderer.geometry(), cfg.detector)
            .map_err(RequestError::Detector)?;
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
                filter: req.detection_filter,
            })),
            frame_period: 1.0 / us_cfg.frame_rate_hz,
            frame_latency: us_cfg.latency_s,
            next_frame_t: f64::INFINITY,
            frame_index: 0,
            awaiting: None,
            pending: None,
            plan: ScanPlan {
                start_pose,
                above_pose,
                force_n: req.force_n,
                length_m,
            },
            speed_m_per_s: req.speed_m_per_s,
            profile: req.profile,
            phase: None,
            rows: Vec::with_capacity((total_s / ROW_EVERY_S) as usize + 16),
            frames: Vec::with_capacity((total_s * us_cfg.frame_rate_hz) as usize + 16),
            faults: Vec::with_capacity(64),
            fault_times_s: Vec::with_capacity(64),
            end: None,
            fault_t: None,
            last_moment: Vector3::zeros(),
            next_row_t: 0.0,
            force_ref_n: 0.0,
            progress: 0.0,
            abort_reaction_s: None,
            needs_heartbeat: req.heartbeat,
            sweep_t0: None,
            s_range: (req.start_s_m, req.start_s_m + length_m),
            peak_force_n: 0.0,
            final_seen: None,
        })
    }

    /// Prepare (the caller's thread, once the loop handed the task back): the scan's records and
    /// figures.
    pub(super) fn into_result(self: Box<Self>) -> Box<ScanResult> {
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
        let final_state = self.final_state();
        let me = *self;
        Box::new(ScanResult {
            scan_id: me.scan_id,
            end: me.end.unwrap_or(ScanEnd::Aborted),
            force_setpoint_n: me.plan.force_n,
            duration_s: me.rows.last().map_or(0.0, |r| r.t),
            rows: me.rows,
            frames: me.frames,
            faults: me.faults,
            fault_times_s: me.fault_times_s,
            force,
            force_is_true: truth,
            lateral_mm,
            sweep_t0_s: me.sweep_t0,
            abort_reaction_s: me.abort_reaction_s,
            peak_force_n: me.peak_force_n,
            final_state,
        })
    }

    /// Prepare: the final figures from what the loop saw at the end.
    fn final_state(&self) -> FinalState {
        let seen = self.final_seen;
        let truth = seen.is_some_and(|s| s.true_force);
        FinalState {
            force_true_n: seen.filter(|s| s.true_force).map(|s| s.force_n),
            retract_mm: seen.map(|s| skin_distance_m(&self.phantom, &s.pose) * 1000.0),
            retract_source: if truth {
                RETRACT_FROM_TRUTH
            } else {
                RETRACT_FROM_MODEL
            },
        }
    }

    /// Perform: what the loop saw when the scan ended (kept for its final figures).
    pub(super) fn note_final(&mut self, seen: Option<Seen>) {
        self.final_seen = seen;
    }

    /// What telemetry says the scan is doing (out of the safe state).
    pub(super) fn activity(&self) -> Activity {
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
    pub(super) fn lift_over(&self, t: f64) -> bool {
        self.phase.is_some_and(|p| p.lift_over(t))
    }

    pub(super) fn eta_s(&self) -> f64 {
        scan::eta_s(
            self.phase,
            self.progress,
            self.plan.length_m,
            self.speed_m_per_s,
        )
    }

    /// Perform: where the probe at `pose` is in the phantom's frame while it touches the back (the
    /// supervisor's back-region check), and the scan's range along the axis.
    pub(super) fn contact_local(
        &self,
        pose: &Isometry3<f64>,
    ) -> Option<(Vector3<f64>, (f64, f64))> {
        self.phase.filter(|p| p.in_contact()).map(|_| {
            let local = self.phantom.frame().to_local(&pose.translation.vector);
            (local, self.s_range)
        })
    }

    /// Perform: the ultrasound machine's trigger, a frame every 1/10 s from where the probe really
    /// is. The imager renders it; a full queue (the imager far behind, real time only) drops it,
    /// counted.
    pub(super) fn acquire(
        &mut self,
        t: f64,
        seen: Option<Seen>,
        imager: &SyncSender<ToImager>,
        dropped: &mut u64,
    ) {
        if let Some(imaging) = self.imaging.take() {
            if let Err(e) = imager.try_send(ToImager::Begin(imaging)) {
                // Not yet (the queue is full): again next cycle.
                let (TrySendError::Full(back) | TrySendError::Disconnected(back)) = e;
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

    /// Perform: whether the loop, at a simulated clock, should wait for the imager now.
    pub(super) fn frame_due(&self, t: f64) -> bool {
        self.awaiting
            .is_some_and(|(_, t0)| t + 1e-9 >= t0 + self.frame_latency)
    }

    /// Perform: takes in what the imager made of an acquisition: the detection for the guidance,
    /// the record, and the frame to publish.
    pub(super) fn collect(&mut self, r: Imaged) -> Option<FrameMsg> {
        let req = r.req;
        if self.awaiting.is_some_and(|(i, _)| i == req.index) {
            self.awaiting = None;
        }
        self.pending = Some((
            req.t,
            req.pose,
            r.steer.offset_m,
            r.depth_m,
            r.steer.confidence,
        ));
        if req.sweep {
            push_bounded(
                &mut self.frames,
                FrameRecord {
                    t: req.t,
                    pose: req.pose,
                    detection: r.detection,
                    true_offset_m: r.true_offset_m,
                },
            );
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

    /// Perform: this tick's reference (the probe at `pose`, pressing `measured_force_n`, from the
    /// controller's last tick); sets `end` when the scan is over.
    pub(super) fn reference(
        &mut self,
        t: f64,
        pose: &Isometry3<f64>,
        measured_force_n: f64,
        period_s: f64,
    ) -> Reference {
        self.apply_detection(t);
        let here = pose.translation.vector;
        let mut inputs = PhaseInputs {
            t,
            pose: *pose,
            s_m: self.phantom.frame().to_local(&here).y,
            measured_force_n,
            ended: false,
        };
        let (next, event) = scan::advance(self.phase, &self.plan, &inputs);
        match event {
            Some(Event::Touched) => {
                self.guidance.position = here;
                self.next_frame_t = t;
            }
            Some(Event::NoContact) => self.end = Some(ScanEnd::NoContact),
            Some(Event::SweepDone) => self.progress = 1.0,
            Some(Event::LiftOver) => {
                self.end.get_or_insert(ScanEnd::Completed);
            }
            None => {}
        }
        self.phase = Some(next);
        let sweeping = matches!(next, Phase::Sweep { .. });
        if sweeping && self.sweep_t0.is_none() {
            self.sweep_t0 = Some(t);
        }
        if let Phase::Sweep { s0, .. } = next {
            self.progress = ((inputs.s_m - s0) / self.plan.length_m).clamp(0.0, 1.0);
        }
        if next.in_contact() {
            self.guidance
                .step(period_s, &here, &self.last_moment, sweeping);
        }
        let mut r = Reference::hold(&self.plan.start_pose);
        inputs.ended = self.end.is_some();
        let lift_from = (self.guidance.position, self.guidance.rotation);
        self.force_ref_n = scan::phase_reference(next, &self.plan, &inputs, lift_from, &mut r);
        if next.in_contact() {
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

    /// The newest detection goes to the guidance once the machine's delay from its frame has
    /// passed (while the probe is on the back).
    fn apply_detection(&mut self, t: f64) {
        let ready = self
            .pending
            .is_some_and(|(t_frame, ..)| t + 1e-9 >= t_frame + self.frame_latency);
        if let Some((t_frame, fpose, offset, depth, confidence)) = self.pending.take_if(|_| ready) {
            if self.phase.is_some_and(|p| p.in_contact()) {
                self.guidance
                    .on_detection(t_frame, &fpose, offset, depth, confidence);
            }
        }
    }

    /// Perform: a sweep row every `ROW_EVERY_S`.
    pub(super) fn record_row(
        &mut self,
        t: f64,
        seen: Option<Seen>,
        measured: f64,
        reference: &Reference,
        stiffness_estimate_n_per_m: f64,
        contact_stiffness_true_n_per_m: f64,
    ) {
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
            force_ref_n: self.plan.force_n,
            position: p,
            position_ref: reference.position,
            s_m: l.y,
            lateral_error_m: l.x - line_r,
            line_r_m: line_r,
            probe_r_m: l.x,
            offset_filtered_m: self.guidance.offset_m(),
            locked: self.guidance.locked(),
            stiffness_estimate_n_per_m,
            stiffness_true_n_per_m: self.phantom.stiffness_at_n_per_m(l.y),
            contact_stiffness_true_n_per_m,
        });
    }

    /// Perform: the pressing force of this tick (true on the simulator), for the scan's peak.
    pub(super) fn note_force(&mut self, force_n: f64) {
        if force_n.is_finite() {
            self.peak_force_n = self.peak_force_n.max(force_n);
        }
    }

    /// Perform: a fault raised at `t` goes in the record (once while it repeats) and ends the scan.
    pub(super) fn record_fault(&mut self, t: f64, f: Fault) {
        if self.faults.last() != Some(&f) {
            push_bounded(&mut self.faults, f);
            push_bounded(&mut self.fault_times_s, t);
        }
        self.end.get_or_insert(match f {
            Fault::External { code: ABORT_CODE } | Fault::Shutdown => ScanEnd::Aborted,
            _ => ScanEnd::Faulted { fault: f },
        });
    }
}
