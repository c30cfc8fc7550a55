//! The contact-force task on the rows of `f_c`: the pressing force follows its reference through a
//! PI law on the measured force,
//! ```text
//! f*_n = f_d − K_c^P (f_meas − f_d) − K_c^I ∫ (f_meas − f_d) dt,   |K_c^I ∫| ≤ limit
//! ```
//! and the tangential forces of a sticking contact (n_c = 3) have no desired value but zero. The
//! integral is held while the command is pinned at a bound (`0` or `f_max`): anti-windup. A
//! reference without a force (a normal speed) clears it.

use super::{Task, TaskState};
use crate::controller::config::Gains;
use crate::controller::reference::NormalReference;
use std::ops::Range;

/// The force rows, the PI gains and the integral.
pub struct ContactForceTask {
    rows: Range<usize>,
    weight: f64,
    kp: f64,
    ki: f64,
    integral_limit_n: f64,
    force_max_n: f64,
    /// `K_c^I ∫ (f_meas − f_d) dt`, N.
    integral_n: f64,
}

impl ContactForceTask {
    /// The task on `rows` (the last is the normal force).
    pub fn new(rows: Range<usize>, weight: f64, gains: &Gains, force_max_n: f64) -> Self {
        Self {
            rows,
            weight,
            kp: gains.force_kp,
            ki: gains.force_ki,
            integral_limit_n: gains.force_integral_limit_n,
            force_max_n,
            integral_n: 0.0,
        }
    }

    /// Clears the integral.
    pub fn reset(&mut self) {
        self.integral_n = 0.0;
    }
}

impl Task for ContactForceTask {
    fn rows(&self) -> Range<usize> {
        self.rows.clone()
    }
    fn weight(&self) -> f64 {
        self.weight
    }
    fn fill(&mut self, x: &TaskState, v_star: &mut [f64]) {
        let Some((normal, tangential)) = v_star.split_last_mut() else {
            return;
        };
        tangential.fill(0.0);
        match x.reference.normal {
            NormalReference::Force { force_n: f_d, .. } => {
                let err = x.measured_force_n - f_d;
                let candidate = self.integral_n + self.ki * err * x.dt;
                let cmd = f_d - self.kp * err - candidate;
                if cmd > 0.0 && cmd < self.force_max_n {
                    let lim = self.integral_limit_n;
                    self.integral_n = candidate.clamp(-lim, lim);
                }
                *normal = f_d - self.kp * err - self.integral_n;
            }
            NormalReference::Velocity { .. } => {
                self.integral_n = 0.0;
                *normal = 0.0;
            }
        }
    }
}
