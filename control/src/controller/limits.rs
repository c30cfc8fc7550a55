//! Where targets may be sent: every joint inside its position limits less `joint_margin_rad`, and
//! the probe origin inside the workspace box (base frame). A servo target is checked before it is
//! sent (its forward kinematics in the controller's model data, which the next tick then starts
//! from); in torque actuation, where there is no
//! position target, the measured state is held to the same limits. A breach is a [`Fault`], never
//! a clamp. Real-time: no allocation, no panic.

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
        Ok(Self {
            joint_bounds,
            workspace_min_m: cfg.workspace_min_m,
            workspace_max_m: cfg.workspace_max_m,
        })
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
