//! The free-motion tasks of the probe, in its body frame, on the directions the contact leaves free:
//! ```text
//! position:     p̈*_u = p̈_d − K_u^D (ṗ_u − ṗ_d) − K_u^P (p_u − p_d)
//! orientation:  ω̇*_E = ω̇_d − K_R^D (ω_E − ω_d) − K_R^P e_R,   e_R = ½ (R_Eᵀ R_d − R_dᵀ R_E)^∨
//! ```
//! Errors and desired values are taken into probe axes (`Rᵀ`), where the gains (diagonal, or a
//! learned schedule's full matrices) are expressed. Each task fills only the free directions it
//! owns: `x, y` (n_c = 1) or none (n_c = 3) for the position, `ω_x, ω_y, ω_z` for the orientation.

use super::{Task, TaskState};
use crate::so3;
use nalgebra::Vector3;
use std::ops::Range;

/// Which of the two free-motion tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FreeMotion {
    /// `p̈*_u`, on the free linear directions.
    Position,
    /// `ω̇*_E`, on the free angular directions.
    Orientation,
}

/// A free-motion task: the rows it owns, its weight, and per row the body axis (0..3 of the
/// linear or the angular part of the twist).
pub struct FreeMotionTask {
    motion: FreeMotion,
    rows: Range<usize>,
    weight: f64,
    axes: [usize; 3],
}

impl FreeMotionTask {
    /// The task on `rows`, whose twist indices (`[v; ω]`, 0..6) are `axes`, in order.
    pub fn new(motion: FreeMotion, rows: Range<usize>, weight: f64, axes: &[usize]) -> Self {
        let mut own = [0; 3];
        for (o, a) in own.iter_mut().zip(axes) {
            *o = a % 3;
        }
        Self {
            motion,
            rows,
            weight,
            axes: own,
        }
    }

    /// The task's law in probe axes, all three components.
    fn desired(&self, x: &TaskState) -> Vector3<f64> {
        let rt = x.rotation.transpose();
        let (reference, gains, tw) = (x.reference, x.gains, &x.contact.body_twist);
        match self.motion {
            FreeMotion::Position => {
                let e_p = rt * (x.position - reference.position);
                let e_v = Vector3::new(tw[0], tw[1], tw[2]) - rt * reference.velocity;
                let a_d = rt * reference.acceleration;
                a_d - gains.ku_d * e_v - gains.ku_p * e_p
            }
            FreeMotion::Orientation => {
                let e_r = so3::orientation_error(x.rotation, &reference.rotation);
                let e_w = Vector3::new(tw[3], tw[4], tw[5]) - rt * reference.angular_velocity;
                let wd_d = rt * reference.angular_acceleration;
                wd_d - gains.kr_d * e_w - gains.kr_p * e_r
            }
        }
    }
}

impl Task for FreeMotionTask {
    fn rows(&self) -> Range<usize> {
        self.rows.clone()
    }
    fn weight(&self) -> f64 {
        self.weight
    }
    fn fill(&mut self, x: &TaskState, v_star: &mut [f64]) {
        if v_star.is_empty() {
            return;
        }
        let star = self.desired(x);
        for (v, &axis) in v_star.iter_mut().zip(&self.axes) {
            *v = star[axis];
        }
    }
}
