//! A scan's phase machine, as plain functions of the phase and this tick's inputs: where the probe
//! goes next ([`advance`]) and the reference each phase asks for ([`phase_reference`]). Perform
//! side: called by the loop every tick, they neither allocate nor block.
//!
//! A scan: transit from wherever the probe is to 8 cm above the start point (minimum jerk) and
//! down to 5 mm above the skin, zero the sensor, approach until touch, ramp the force and settle,
//! sweep up the spine under guidance, then ramp the force down and lift 3 cm off.

use crate::controller::{Fault, NormalReference, Reference};
use nalgebra::{Isometry3, UnitQuaternion, Vector3};

/// Height above the skin the probe is parked at between scans and before one, m.
pub(super) const PARK_HEIGHT_M: f64 = 0.08;
/// How long the sensor is zeroed in the air, s.
pub(super) const ZERO_S: f64 = 0.3;
/// A zeroing needs at least half the FT300 samples of `ZERO_S` (100 Hz), with no force axis spread
/// more than this (noise is 0.1 N; a touch or a swinging cable shows).
pub(super) const ZERO_MIN_SAMPLES: u32 = 15;
pub(super) const ZERO_MAX_STD_N: f64 = 1.0;
const APPROACH_SPEED: f64 = 0.005;
const APPROACH_TIMEOUT_S: f64 = 6.0;
const TOUCH_N: f64 = 1.0;
const RAMP_S: f64 = 0.8;
pub(super) const SETTLE_S: f64 = 1.5;
const TRANSIT_SPEED: f64 = 0.08;
const LIFT_RAMP_S: f64 = 1.0;
const LIFT_SPEED: f64 = 0.01;
const LIFT_S: f64 = 3.0;

/// How far across the straight L5–T1 axis the probe may be while in contact, m: the planned
/// reconstruction band (±45 mm, room for the largest shipped curve) and 15 mm more.
const BACK_REGION_LATERAL_M: f64 = 0.060;

/// ... and how far before the scan's start or past its end along the axis, m.
const BACK_REGION_ALONG_M: f64 = 0.030;

#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Phase {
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

impl Phase {
    /// The probe touches the back and the guidance steers it.
    pub(super) fn in_contact(self) -> bool {
        matches!(self, Phase::Settle { .. } | Phase::Sweep { .. })
    }

    /// Whether the lift (force ramped down, probe lifted off) has run its course at `t`.
    pub(super) fn lift_over(self, t: f64) -> bool {
        matches!(self, Phase::Lift { t0 } if t - t0 >= LIFT_RAMP_S + LIFT_S)
    }
}

/// What a scan's phases are built from (fixed when the scan is prepared).
#[derive(Debug, Clone, Copy)]
pub(super) struct ScanPlan {
    /// 5 mm above the skin over the start, and 8 cm above it.
    pub start_pose: Isometry3<f64>,
    pub above_pose: Isometry3<f64>,
    pub force_n: f64,
    pub length_m: f64,
}

/// This tick's inputs to the phase machine.
#[derive(Debug, Clone, Copy)]
pub(super) struct PhaseInputs {
    pub t: f64,
    /// The probe pose from the controller's last tick.
    pub pose: Isometry3<f64>,
    /// Its height along the spine's axis, m (the phantom's frame).
    pub s_m: f64,
    pub measured_force_n: f64,
    /// The scan already has an end (a fault, an abort, no contact).
    pub ended: bool,
}

/// What a transition means for the rest of the scan.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Event {
    /// The probe touched the back: guidance starts from here, frames start now.
    Touched,
    /// No skin within the approach's time: the scan ends, lifting off.
    NoContact,
    /// The sweep covered its length.
    SweepDone,
    /// The lift has run its course.
    LiftOver,
}

/// The phase after this tick (`None`: the scan's first tick, which starts the transit from where
/// the probe is), and what the transition means.
pub(super) fn advance(
    phase: Option<Phase>,
    plan: &ScanPlan,
    i: &PhaseInputs,
) -> (Phase, Option<Event>) {
    let t = i.t;
    let phase = phase.unwrap_or_else(|| Phase::Transit {
        from: i.pose,
        to: plan.above_pose,
        t0: t,
        duration: transit_duration(&i.pose, &plan.above_pose),
        last: false,
    });
    match phase {
        Phase::Transit {
            to,
            t0,
            duration,
            last,
            ..
        } if t - t0 >= duration => {
            let next = if last {
                Phase::Zero { t0: t }
            } else {
                Phase::Transit {
                    from: to,
                    to: plan.start_pose,
                    t0: t,
                    duration: transit_duration(&to, &plan.start_pose),
                    last: true,
                }
            };
            (next, None)
        }
        Phase::Zero { t0 } if t - t0 >= ZERO_S => (Phase::Approach { t0: t }, None),
        Phase::Approach { t0 } => {
            if i.measured_force_n > TOUCH_N {
                (Phase::Settle { t0: t }, Some(Event::Touched))
            } else if t - t0 > APPROACH_TIMEOUT_S {
                (Phase::Lift { t0: t }, Some(Event::NoContact))
            } else {
                (phase, None)
            }
        }
        Phase::Settle { t0 } if t - t0 >= SETTLE_S => (Phase::Sweep { t0: t, s0: i.s_m }, None),
        Phase::Sweep { s0, .. } if i.s_m - s0 >= plan.length_m => {
            (Phase::Lift { t0: t }, Some(Event::SweepDone))
        }
        Phase::Lift { .. } if phase.lift_over(t) => (phase, Some(Event::LiftOver)),
        p => (p, None),
    }
}

/// Fills `r` as `phase` asks at `t` (in contact the guidance then sets the pose), and returns the
/// force reference, N (0 out of contact). `lift_from` is where the lift starts: the guidance's
/// last position and orientation.
pub(super) fn phase_reference(
    phase: Phase,
    plan: &ScanPlan,
    i: &PhaseInputs,
    lift_from: (Vector3<f64>, nalgebra::Matrix3<f64>),
    r: &mut Reference,
) -> f64 {
    let t = i.t;
    let force_n = plan.force_n;
    match phase {
        Phase::Transit {
            from,
            to,
            t0,
            duration,
            ..
        } => {
            min_jerk(&from, &to, t - t0, duration, r);
            // The probe axis is velocity-controlled out of contact: feed the path's velocity
            // along it, and correct the position error along it.
            let here = i.pose.translation.vector;
            let z = i.pose.rotation * Vector3::z();
            let speed = z.dot(&r.velocity) + 5.0 * z.dot(&(r.position - here));
            r.normal = NormalReference::Velocity {
                speed_m_per_s: speed,
            };
            0.0
        }
        Phase::Zero { .. } => {
            r.zero_sensor = true;
            0.0
        }
        Phase::Approach { .. } => {
            r.normal = NormalReference::Velocity {
                speed_m_per_s: APPROACH_SPEED,
            };
            0.0
        }
        Phase::Settle { t0 } => {
            let s = ((t - t0) / RAMP_S).clamp(0.0, 1.0);
            let blend = s * s * (3.0 - 2.0 * s);
            let rate = if s < 1.0 {
                (force_n - TOUCH_N) * 6.0 * s * (1.0 - s) / RAMP_S
            } else {
                0.0
            };
            let force_ref_n = TOUCH_N + (force_n - TOUCH_N) * blend;
            r.normal = NormalReference::Force {
                force_n: force_ref_n,
                rate_n_per_s: rate,
            };
            force_ref_n
        }
        Phase::Sweep { .. } => {
            r.normal = NormalReference::Force {
                force_n,
                rate_n_per_s: 0.0,
            };
            force_n
        }
        Phase::Lift { t0 } => {
            let e = t - t0;
            (r.position, r.rotation) = lift_from;
            if e < LIFT_RAMP_S && !i.ended {
                let s = e / LIFT_RAMP_S;
                let force_ref_n = force_n + (TOUCH_N - force_n) * s;
                r.normal = NormalReference::Force {
                    force_n: force_ref_n,
                    rate_n_per_s: (TOUCH_N - force_n) / LIFT_RAMP_S,
                };
                force_ref_n
            } else {
                r.normal = NormalReference::Velocity {
                    speed_m_per_s: -LIFT_SPEED,
                };
                0.0
            }
        }
    }
}

/// The time the scan still needs at `progress` (0–1) of a sweep of `length_m` at `speed_m_per_s`.
pub(super) fn eta_s(phase: Option<Phase>, progress: f64, length_m: f64, speed_m_per_s: f64) -> f64 {
    let sweep_left = (1.0 - progress) * length_m / speed_m_per_s;
    match phase {
        Some(Phase::Sweep { .. }) => sweep_left,
        Some(Phase::Lift { .. }) => 0.0,
        _ => sweep_left + SETTLE_S,
    }
}

/// The fault of a probe in contact at `local` (the phantom's frame: x across the axis, y along it)
/// outside the back region of a scan from `s0` to `s1` along the axis, if it is outside.
pub(super) fn off_back(local: &Vector3<f64>, s0: f64, s1: f64) -> Option<Fault> {
    let inside = local.x.abs() <= BACK_REGION_LATERAL_M
        && local.y >= s0 - BACK_REGION_ALONG_M
        && local.y <= s1 + BACK_REGION_ALONG_M;
    (!inside || !local.x.is_finite() || !local.y.is_finite()).then_some(Fault::OffBack {
        lateral_m: local.x,
        s_m: local.y,
    })
}

/// Duration of a minimum-jerk move: peak speed `TRANSIT_SPEED` (1.875 × mean), at least 1 s, and
/// at most 0.5 rad/s of peak rotation rate.
pub(super) fn transit_duration(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    let d = (b.translation.vector - a.translation.vector).norm();
    let ang = (a.rotation.inverse() * b.rotation).angle();
    (1.875 * d / TRANSIT_SPEED).max(1.875 * ang / 0.5).max(1.0)
}

/// Fills `r`'s pose, velocity and acceleration along a minimum-jerk move (straight line, slerp).
pub(super) fn min_jerk(
    a: &Isometry3<f64>,
    b: &Isometry3<f64>,
    t: f64,
    duration: f64,
    r: &mut Reference,
) {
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
            assert_eq!(
                super::super::telemetry::fault_code(&f),
                super::super::telemetry::FAULT_OFF_BACK
            );
        }
    }
}
