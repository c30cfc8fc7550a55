//! Demonstrations through the robot service (issue 8): the loop that owns the arm records them.
//!
//! A demonstration is a task of the loop like a scan, and never runs beside one. The controller
//! first brings the probe (servo, minimum jerk) to 8 cm above the start over L5 and down to 5 mm
//! above the skin; then the arm is switched to manual mode (gravity compensated, the xArm's mode 2)
//! and the controller stops commanding it: whoever holds the handle moves it, and the
//! [`Recorder`] samples the pose (forward kinematics at the measured joints) and the zeroed sensor
//! every `sample_period_s`. On the simulator that is the simulated expert
//! ([`SimulatedExpert`]), whose hand reaches the plant through [`Hardware::hand`]; on an arm
//! without one a person guides it until stopped. The recording ends when the expert reaches the
//! end of the stroke, at `max_duration_s`, or at the operator's stop (what was recorded is kept);
//! the hand then lifts the probe off the back, the arm goes back to the service's actuation and
//! the controller holds where the probe was left.
//!
//! Like a scan, the task is built on the caller's thread with its record's capacity reserved, and
//! goes back out whole when it ends, so the loop never allocates or frees it.

use super::io::HardwareIo;
use super::scan::{min_jerk, transit_duration, PARK_HEIGHT_M};
use super::telemetry::Activity;
use super::{RequestError, ServiceConfig};
use crate::controller::{NormalReference, Reference};
use crate::demonstration::{
    self, DemoSummary, HandConfig, HandStep, Recorder, SimulatedExpert, ZERO_S,
};
use crate::hardware::{Actuation, Hardware};
use crate::lfd::demo::Demonstration;
use crate::model::{FrameId, ModelData, RobotModel};
use crate::phantom::ProbePlacement;
use nalgebra::{Isometry3, Vector3, Vector6};

/// Still at the start pose after the approach, before the arm is switched to manual mode, s.
const STILL_S: f64 = 0.3;

/// What a demonstration should do.
#[derive(Debug, Clone)]
pub struct DemoRequest {
    /// The caller's id, echoed in the result.
    pub demo_id: i64,
    /// The simulated expert's hand and the seed of what they mean to do; `None`: a person guides
    /// the arm (recorded until stopped or `max_duration_s`).
    pub expert: Option<(HandConfig, u64)>,
    /// The longest recording, s, in (0, 600].
    pub max_duration_s: f64,
    /// Recording period, s (the paper: 0.05).
    pub sample_period_s: f64,
}

impl DemoRequest {
    pub fn new(demo_id: i64, expert: Option<(HandConfig, u64)>) -> Self {
        Self {
            demo_id,
            expert,
            max_duration_s: 120.0,
            sample_period_s: 0.05,
        }
    }
}

/// How a demonstration ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum DemoEnd {
    /// The expert reached the end of the stroke, or the longest recording was reached.
    Completed,
    /// The operator stopped it; what was recorded until then is kept.
    Stopped,
    /// The arm or the backend failed; what was recorded until then is kept.
    Faulted { why: &'static str },
}

/// What a demonstration recorded, handed back when it ends.
pub struct DemoResult {
    pub demo_id: i64,
    pub end: DemoEnd,
    /// The record (`t` from its first sample; pose; sensed force in the base frame).
    pub demonstration: Demonstration,
    /// The simulated expert's figures (true force, lateral distance from the line).
    pub summary: Option<DemoSummary>,
    /// How far up the spine the expert got, m (simulated expert only).
    pub reached_m: Option<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Transit {
        from: Isometry3<f64>,
        to: Isometry3<f64>,
        t0: f64,
        duration: f64,
        last: bool,
    },
    Manual {
        t0: f64,
    },
    Release {
        t0: f64,
    },
    Done,
}

/// A demonstration, built off the real-time thread and run by it.
pub(super) struct DemoTask {
    pub(super) demo_id: i64,
    expert: Option<SimulatedExpert>,
    recorder: Recorder,
    above_pose: Isometry3<f64>,
    start_pose: Isometry3<f64>,
    phase: Option<Phase>,
    end: Option<DemoEnd>,
    limit_s: f64,
    period_s: f64,
    model: RobotModel,
    data: ModelData,
    probe: FrameId,
    /// The probe's pose by forward kinematics at the measured joints (manual mode).
    pub(super) pose: Isometry3<f64>,
    /// The sensed force's magnitude at the last sample, N.
    pub(super) force_n: f64,
    /// An actuation to switch the arm to at the next write.
    pub(super) switch_to: Option<Actuation>,
    /// The simulated hand's wrench for the next write.
    pub(super) hand_wrench: Option<Vector6<f64>>,
    /// The service's actuation, which the arm goes back to.
    actuation: Actuation,
    /// Whether the arm was switched to manual mode.
    pub(super) manual: bool,
}

impl DemoTask {
    pub(super) fn new(cfg: &ServiceConfig, req: DemoRequest) -> Result<Self, RequestError> {
        if !(req.max_duration_s > 0.0 && req.max_duration_s <= 600.0) {
            return Err(RequestError::LongestRecording(req.max_duration_s));
        }
        if !(0.004..=1.0).contains(&req.sample_period_s) {
            return Err(RequestError::SamplePeriod(req.sample_period_s));
        }
        let expert = match &req.expert {
            Some((hand, seed)) => Some(SimulatedExpert::new(&cfg.phantom, hand, *seed)?),
            None => None,
        };
        let limit_s = expert.as_ref().map_or(req.max_duration_s, |e| {
            e.time_limit_s().min(req.max_duration_s)
        });
        let capacity = ((ZERO_S + limit_s) / req.sample_period_s) as usize + 8;
        let recorder = Recorder::new(&cfg.model, req.sample_period_s, capacity)?;
        let probe = cfg
            .model
            .frame_id(&cfg.controller.probe_frame)
            .ok_or_else(|| RequestError::NoProbeFrame(cfg.controller.probe_frame.clone()))?;
        let start_pose = demonstration::start_pose(&cfg.phantom);
        let above_pose = cfg.phantom.probe_pose(&ProbePlacement {
            press_m: -PARK_HEIGHT_M,
            ..Default::default()
        });
        Ok(Self {
            demo_id: req.demo_id,
            expert,
            recorder,
            above_pose,
            start_pose,
            phase: None,
            end: None,
            limit_s,
            period_s: cfg.actuation.period_s(),
            data: ModelData::new(&cfg.model),
            model: cfg.model.clone(),
            probe,
            pose: start_pose,
            force_n: 0.0,
            switch_to: None,
            hand_wrench: None,
            actuation: cfg.actuation,
            manual: false,
        })
    }

    /// Whether the controller drives the arm now (the approach); otherwise it is in manual mode.
    pub(super) fn controlled(&self) -> bool {
        matches!(self.phase, None | Some(Phase::Transit { .. }))
    }

    pub(super) fn done(&self) -> bool {
        matches!(self.phase, Some(Phase::Done))
    }

    pub(super) fn activity(&self) -> Activity {
        if self.controlled() {
            Activity::Transit
        } else {
            Activity::Demonstrate
        }
    }

    /// The controller's reference while it brings the probe to the start; at the end of the
    /// approach the arm is switched to manual mode (at the next write).
    pub(super) fn transit_reference(&mut self, t: f64, pose: &Isometry3<f64>) -> Reference {
        let phase = match self.phase {
            None => Phase::Transit {
                from: *pose,
                to: self.above_pose,
                t0: t,
                duration: transit_duration(pose, &self.above_pose),
                last: false,
            },
            Some(p) => p,
        };
        let Phase::Transit {
            from,
            to,
            t0,
            duration,
            last,
        } = phase
        else {
            return Reference::hold(pose);
        };
        let next = if last && t - t0 >= duration + STILL_S {
            self.switch_to = Some(Actuation::Manual);
            self.hand_wrench = Some(Vector6::zeros());
            self.manual = true;
            Phase::Manual { t0: t }
        } else if !last && t - t0 >= duration {
            Phase::Transit {
                from: to,
                to: self.start_pose,
                t0: t,
                duration: transit_duration(&to, &self.start_pose),
                last: true,
            }
        } else {
            phase
        };
        self.phase = Some(next);
        let mut r = Reference::hold(&self.start_pose);
        if let Phase::Transit {
            from,
            to,
            t0,
            duration,
            ..
        } = next
        {
            min_jerk(&from, &to, t - t0, duration, &mut r);
        } else {
            min_jerk(&from, &to, duration, duration, &mut r);
        }
        // As in a scan's transit: the probe axis is velocity-controlled out of contact.
        let here = pose.translation.vector;
        let z = pose.rotation * Vector3::z();
        let speed = z.dot(&r.velocity) + 5.0 * z.dot(&(r.position - here));
        r.normal = NormalReference::Velocity {
            speed_m_per_s: speed,
        };
        r
    }

    /// One tick in manual mode: records, and has the simulated hand act.
    pub(super) fn manual_update(&mut self, t: f64, io: &HardwareIo) {
        self.forward_kinematics(io);
        match self.phase {
            Some(Phase::Manual { t0 }) => {
                let tr = t - t0;
                let recording = match self.expert {
                    Some(_) => SimulatedExpert::moving(tr),
                    None => tr >= ZERO_S,
                };
                self.recorder.observe(tr, &io.arm, &io.ft, recording);
                if let Some((_, f)) = self.recorder.last_sample() {
                    self.force_n = f.norm();
                }
                if tr > ZERO_S + self.limit_s {
                    self.release(t, DemoEnd::Completed);
                    return;
                }
                let Some(expert) = self.expert.as_mut() else {
                    return;
                };
                let Some(truth) = io.truth else {
                    self.release(
                        t,
                        DemoEnd::Faulted {
                            why: "the simulated expert needs the simulator's probe pose",
                        },
                    );
                    return;
                };
                match expert.step(tr, self.period_s, &truth) {
                    HandStep::Wrench(w) => self.hand_wrench = Some(w),
                    HandStep::Done => self.release(t, DemoEnd::Completed),
                }
            }
            Some(Phase::Release { t0 }) => {
                let w = match (self.expert.as_mut(), io.truth) {
                    (Some(e), Some(truth)) => e.release(t - t0, self.period_s, &truth),
                    _ => None,
                };
                match w {
                    Some(w) => self.hand_wrench = Some(w),
                    None => self.finish(),
                }
            }
            _ => {}
        }
    }

    /// The operator's stop: in manual mode the hand lifts the probe off and what was recorded is
    /// kept; during the approach the demonstration ends at once with nothing recorded.
    pub(super) fn stop(&mut self, t: f64) {
        match self.phase {
            Some(Phase::Manual { .. }) => self.release(t, DemoEnd::Stopped),
            Some(Phase::Release { .. } | Phase::Done) => {}
            None | Some(Phase::Transit { .. }) => {
                self.end.get_or_insert(DemoEnd::Stopped);
                self.phase = Some(Phase::Done);
            }
        }
    }

    /// The arm or the backend failed.
    pub(super) fn fail(&mut self, t: f64, why: &'static str) {
        if self.controlled() {
            self.end.get_or_insert(DemoEnd::Faulted { why });
            self.phase = Some(Phase::Done);
        } else {
            self.release(t, DemoEnd::Faulted { why });
        }
    }

    fn release(&mut self, t: f64, end: DemoEnd) {
        self.end.get_or_insert(end);
        if matches!(self.phase, Some(Phase::Manual { .. })) {
            self.phase = Some(Phase::Release { t0: t });
            self.hand_wrench = Some(Vector6::zeros());
        }
    }

    /// The hand has let go: back to the service's actuation at the next write.
    fn finish(&mut self) {
        self.phase = Some(Phase::Done);
        self.hand_wrench = Some(Vector6::zeros());
        self.switch_to = Some(self.actuation);
    }

    /// Whether the task is over and the arm back in the service's actuation.
    pub(super) fn over(&self) -> bool {
        self.done() && self.switch_to.is_none()
    }

    fn forward_kinematics(&mut self, io: &HardwareIo) {
        self.model.forward_kinematics(&mut self.data, io.arm.q());
        self.pose = self.model.frame_pose(&self.data, self.probe);
    }

    /// Applies what the update decided to the hardware: the actuation switch and the hand's
    /// wrench. Returns false if the arm refused the switch.
    pub(super) fn apply<H: Hardware + ?Sized>(&mut self, hw: &mut H) -> bool {
        let mut ok = true;
        if let Some(a) = self.switch_to.take() {
            // A lifecycle call from the loop, between two cycles of a task that commands nothing:
            // the simulator switches at once; a driver's mode change is one exchange with the arm.
            ok = hw.arm().activate(a).is_ok();
            if let Some(h) = hw.hand() {
                h.hold_above_sensor(a == Actuation::Manual);
            }
        }
        if let Some(w) = self.hand_wrench.take() {
            match hw.hand() {
                Some(h) => h.set_wrench(w),
                None if self.expert.is_some() && w != Vector6::zeros() => ok = false,
                None => {}
            }
        }
        ok
    }

    pub(super) fn into_result(self: Box<Self>) -> Box<DemoResult> {
        let me = *self;
        let demonstration = me
            .recorder
            .into_demonstration(format!("demo_{}", me.demo_id));
        let summary = me.expert.as_ref().map(|e| e.summary(&demonstration));
        Box::new(DemoResult {
            demo_id: me.demo_id,
            end: me.end.unwrap_or(DemoEnd::Stopped),
            reached_m: me.expert.as_ref().map(SimulatedExpert::s_target_m),
            demonstration,
            summary,
        })
    }
}
