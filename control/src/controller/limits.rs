//! Where targets may be sent: every joint inside its position limits less `joint_margin_rad`, and
//! the probe origin inside the workspace box (base frame). A servo target is checked before it is
//! sent (its forward kinematics in a workspace of its own); in torque actuation, where there is no
//! position target, the measured state is held to the same limits. A breach is a [`Fault`], never
//! a clamp. Real-time: no allocation, no panic.

use super::config::LimitsConfig;
use super::{ControllerError, Fault};
use crate::hardware::MAX_JOINTS;
use crate::model::{FrameId, ModelData, RobotModel};
use nalgebra::{Isometry3, Vector3};

/// The joint ranges and the box, and the forward kinematics of a target before it is sent.
pub struct TargetLimits {
    /// Per joint, the range a target must stay in: position limits less the margin.
    joint_bounds: [(f64, f64); MAX_JOINTS],
    workspace_min_m: [f64; 3],
    workspace_max_m: [f64; 3],
    /// Kept apart from the controller's model data (that is at the control state).
    target_data: ModelData,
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
            target_data: ModelData::new(model),
        })
    }

    /// Whether a servo target may be sent: finite, every joint inside its limits less the margin,
    /// and the probe origin at that target inside the workspace box.
    pub fn check_target(
        &mut self,
        model: &RobotModel,
        probe: FrameId,
        q: &[f64],
    ) -> Result<(), Fault> {
        if !q.iter().all(|v| v.is_finite()) {
            return Err(Fault::QpNonFiniteData);
        }
        self.check_joints(q)?;
        let p = self.probe_pose_at(model, probe, q).translation.vector;
        self.check_workspace(&p)
    }

    /// The probe pose at joint positions `q` (forward kinematics in this checker's workspace).
    pub fn probe_pose_at(
        &mut self,
        model: &RobotModel,
        probe: FrameId,
        q: &[f64],
    ) -> Isometry3<f64> {
        model.forward_kinematics(&mut self.target_data, q);
        model.frame_pose(&self.target_data, probe)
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
