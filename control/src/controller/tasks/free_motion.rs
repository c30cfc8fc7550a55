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

/// Probe position along the free linear directions.
pub struct PositionTask {
    rows: Range<usize>,
    weight: f64,
    /// Per row, the body axis (0..3).
    axes: [usize; 3],
}

impl PositionTask {
    /// The task on `rows`, whose body axes are `axes[..]` (linear: 0..3).
    pub fn new(rows: Range<usize>, weight: f64, axes: &[usize]) -> Self {
        let mut own = [0; 3];
        for (o, a) in own.iter_mut().zip(&axes[..rows.len()]) {
            *o = *a;
        }
        Self {
            rows,
            weight,
            axes: own,
        }
    }
}

impl Task for PositionTask {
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
        let rt = x.rotation.transpose();
        let reference = x.reference;
        let tw = &x.contact.body_twist;
        let e_p = rt * (x.position - reference.position);
        let e_v = Vector3::new(tw[0], tw[1], tw[2]) - rt * reference.velocity;
        let a_d = rt * reference.acceleration;
        let star = a_d - x.gains.ku_d * e_v - x.gains.ku_p * e_p;
        for (v, &axis) in v_star.iter_mut().zip(&self.axes) {
            *v = star[axis];
        }
    }
}

/// Probe orientation about the free angular directions.
pub struct OrientationTask {
    rows: Range<usize>,
    weight: f64,
    /// Per row, the angular body axis (0..3).
    axes: [usize; 3],
}

impl OrientationTask {
    /// The task on `rows`, whose twist axes are `axes[first free row..]` (angular: 3..6).
    pub fn new(rows: Range<usize>, weight: f64, axes: &[usize]) -> Self {
        let skip = axes.len() - rows.len();
        let mut own = [0; 3];
        for (o, a) in own.iter_mut().zip(&axes[skip..]) {
            *o = *a - 3;
        }
        Self {
            rows,
            weight,
            axes: own,
        }
    }
}

impl Task for OrientationTask {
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
        let rt = x.rotation.transpose();
        let reference = x.reference;
        let tw = &x.contact.body_twist;
        let e_r = so3::orientation_error(x.rotation, &reference.rotation);
        let e_w = Vector3::new(tw[3], tw[4], tw[5]) - rt * reference.angular_velocity;
        let wd_d = rt * reference.angular_acceleration;
        let star = wd_d - x.gains.kr_d * e_w - x.gains.kr_p * e_r;
        for (v, &axis) in v_star.iter_mut().zip(&self.axes) {
            *v = star[axis];
        }
    }
}
