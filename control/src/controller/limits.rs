//! Where targets may be sent: every joint inside its position limits less `joint_margin_rad`, and
//! the probe origin inside the workspace box (base frame); and how fast they may move: no servo
//! target moves a joint faster than its URDF velocity limit or accelerates it beyond
//! `joint_accel_max_rad_s2` (QP accelerations beyond it are scaled down together,
//! [`TargetLimits::scale_accel`], and fault when that lasts; a speed beyond the limit faults at
//! once; the safe state ramps its own targets within both, [`TargetLimits::ramp_velocity`]). A servo target is checked before it is
//! sent (its forward kinematics in the controller's model data, which the next tick then starts
//! from); in torque actuation, where there is no
//! position target, the measured state is held to the same limits. A breach of a position limit is a
//! [`Fault`], never a clamp. Real-time: no allocation, no panic.

use super::config::LimitsConfig;
use super::{ControllerError, Fault};
use crate::hardware::MAX_JOINTS;
use crate::model::{FrameId, ModelData, RobotModel};
use nalgebra::Vector3;

/// The joint ranges and the box.
pub struct TargetLimits {
    /// Per joint, the range a target must stay in: position limits less the margin.
    joint_bounds: [(f64, f64); MAX_JOINTS],
    workspace_min_m: [f64; 3],
    workspace_max_m: [f64; 3],
    /// Per joint, the URDF velocity limit, rad/s (infinite where the URDF gives none).
    velocity_max: [f64; MAX_JOINTS],
    accel_max_rad_s2: f64,
}

impl TargetLimits {
    /// The ranges of `model`'s joints less the margin; an error if a margin leaves a joint nothing.
    pub fn new(model: &RobotModel, cfg: &LimitsConfig) -> Result<Self, ControllerError> {
        let mut joint_bounds = [(f64::NEG_INFINITY, f64::INFINITY); MAX_JOINTS];
        let margin = cfg.joint_margin_rad;
        for (b, j) in joint_bounds.iter_mut().zip(model.joints()) {
            let (lo, hi) = (j.lower + margin, j.upper - margin);
            if lo.is_nan() || hi.is_nan() || lo >= hi {
                return Err(ControllerError::JointMargin {
                    joint: j.name.clone(),
                    lower: j.lower,
                    upper: j.upper,
                });
            }
            *b = (lo, hi);
        }
        let mut velocity_max = [f64::INFINITY; MAX_JOINTS];
        for (v, j) in velocity_max.iter_mut().zip(model.joints()) {
            // URDF: a velocity of 0 (or none) means the description sets no limit.
            if j.velocity.is_finite() && j.velocity > 0.0 {
                *v = j.velocity;
            }
        }
        Ok(Self {
            joint_bounds,
            workspace_min_m: cfg.workspace_min_m,
            workspace_max_m: cfg.workspace_max_m,
            velocity_max,
            accel_max_rad_s2: cfg.joint_accel_max_rad_s2,
        })
    }

    /// Whether a servo target that moves the joints at `qd` (rad/s) after `qd_prev` one period
    /// `dt` earlier may be sent: every joint within its velocity limit and the acceleration
    /// `(qd − qd_prev)/dt` within the limit.
    pub fn check_rate(&self, qd_prev: &[f64], qd: &[f64], dt: f64) -> Result<(), Fault> {
        for (j, ((&v, &v0), &vmax)) in qd.iter().zip(qd_prev).zip(&self.velocity_max).enumerate() {
            if v.is_nan() || v.abs() > vmax {
                return Err(Fault::JointSpeed {
                    joint: j as u8,
                    qd_rad_s: v,
                    limit_rad_s: vmax,
                });
            }
            let a = (v - v0) / dt;
            // (1e-9: the rounding of a step scaled to the limit exactly, `scale_accel`.)
            if a.is_nan() || a.abs() > self.accel_max_rad_s2 * (1.0 + 1e-9) {
                return Err(Fault::JointAccel {
                    joint: j as u8,
                    qdd_rad_s2: a,
                    limit_rad_s2: self.accel_max_rad_s2,
                });
            }
        }
        Ok(())
    }

    /// The QP's joint accelerations `qdd` scaled down together, when one exceeds the limit, so
    /// that the largest is at it: the joint-space direction of the motion is kept, only slower.
    /// Returns the largest demand, its joint and value (rad/s²), when it was beyond the limit and
    /// `qdd` was scaled; `None` when nothing was, or when a demand is not finite (left as it is
    /// for [`Self::check_rate`] to refuse).
    pub fn scale_accel(&self, qdd: &mut [f64]) -> Option<(u8, f64)> {
        let mut worst = (0_u8, 0.0_f64);
        for (j, &a) in qdd.iter().enumerate() {
            if !a.is_finite() {
                return None;
            }
            if a.abs() > worst.1.abs() {
                worst = (j as u8, a);
            }
        }
        let ratio = worst.1.abs() / self.accel_max_rad_s2;
        if ratio <= 1.0 {
            return None;
        }
        for a in qdd.iter_mut() {
            *a /= ratio;
        }
        Some(worst)
    }

    /// The safe state's ramp: `qd` brought within `qd_prev ± a_max·dt` and within each joint's
    /// velocity limit, so that its targets always pass [`Self::check_rate`]. A non-finite entry
    /// becomes `qd_prev` (then clamped).
    pub fn ramp_velocity(&self, qd_prev: &[f64], qd: &mut [f64], dt: f64) {
        let step = self.accel_max_rad_s2 * dt;
        for ((v, &v0), &vmax) in qd.iter_mut().zip(qd_prev).zip(&self.velocity_max) {
            let want = if v.is_finite() { *v } else { v0 };
            let lo = (v0 - step).max(-vmax);
            let hi = (v0 + step).min(vmax);
            // When the previous velocity is itself beyond the limit, decelerate toward it.
            *v = if lo <= hi {
                want.clamp(lo, hi)
            } else {
                v0 - step * v0.signum()
            };
        }
    }

    /// The URDF velocity limit of each joint, rad/s.
    pub fn velocity_max(&self) -> &[f64; MAX_JOINTS] {
        &self.velocity_max
    }

    /// `limits.joint_accel_max_rad_s2`.
    pub fn accel_max_rad_s2(&self) -> f64 {
        self.accel_max_rad_s2
    }

    /// Whether a servo target may be sent: finite, every joint inside its limits less the margin,
    /// and the probe origin at that target inside the workspace box. Leaves the forward
    /// kinematics at `q` in `data`.
    pub fn check_target(
        &self,
        model: &RobotModel,
        data: &mut ModelData,
        probe: FrameId,
        q: &[f64],
    ) -> Result<(), Fault> {
        if !q.iter().all(|v| v.is_finite()) {
            return Err(Fault::QpNonFiniteData);
        }
        self.check_joints(q)?;
        model.forward_kinematics(data, q);
        let p = model.frame_pose(data, probe).translation.vector;
        self.check_workspace(&p)
    }

    /// Every joint of `q` inside its range.
    pub fn check_joints(&self, q: &[f64]) -> Result<(), Fault> {
        for (j, (&v, &(lo, hi))) in q.iter().zip(&self.joint_bounds).enumerate() {
            if !(v >= lo && v <= hi) {
                return Err(Fault::JointLimit {
                    joint: j as u8,
                    q_rad: v,
                    bound_rad: if v < lo { lo } else { hi },
                });
            }
        }
        Ok(())
    }

    /// The probe origin `p` inside the workspace box.
    pub fn check_workspace(&self, p: &Vector3<f64>) -> Result<(), Fault> {
        for k in 0..3 {
            let (lo, hi) = (self.workspace_min_m[k], self.workspace_max_m[k]);
            if !(p[k] >= lo && p[k] <= hi) {
                return Err(Fault::Workspace {
                    axis: k as u8,
                    position_m: p[k],
                    bound_m: if p[k] < lo { lo } else { hi },
                });
            }
        }
        Ok(())
    }
}
