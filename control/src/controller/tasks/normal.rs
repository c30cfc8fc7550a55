//! The normal task: `a_n`, the commanded acceleration along the constrained directions, which the
//! QP's contact constraint `J_c q̈ + J̇_c q̇ = a_n` imposes (METHOD.md's rigid contact is `a_n = 0`).
//! With `v_n = J_c q̇` along the normal, positive out of the back:
//! ```text
//! force reference, torque:  a_n = −D_n (v_n − v_ff),   v_ff = −ḟ_d / k_env   (the contact is a spring;
//!                                                    k_env configured or estimated: stiffness.rs)
//! force reference, servo:   a_n = g (−v_in − v_n),      v_in from the admittance law
//! speed reference:          a_n = g_v (−v_d − v_n)
//! tangential (n_c = 3):     a_t = −D_n v_t
//! ```

use super::TaskState;
use crate::controller::admittance::Admittance;
use crate::controller::config::ControllerConfig;
use crate::controller::reference::NormalReference;
use crate::hardware::Actuation;

/// The gains of the normal direction and the admittance law.
pub struct NormalTask {
    actuation: Actuation,
    nc: usize,
    damping_per_s: f64,
    velocity_gain_per_s: f64,
    admittance: Admittance,
}

impl NormalTask {
    pub fn new(cfg: &ControllerConfig, actuation: Actuation, nc: usize) -> Self {
        Self {
            actuation,
            nc,
            damping_per_s: cfg.contact_damping_per_s,
            velocity_gain_per_s: cfg.normal_velocity_gain_per_s,
            admittance: Admittance::new(&cfg.admittance, cfg.normal_velocity_gain_per_s),
        }
    }

    /// Rows of `a_n`: one per contact force.
    pub fn dim(&self) -> usize {
        self.nc
    }

    /// Fills `a_n` (n_c rows, the last one the normal).
    pub fn fill(&mut self, x: &TaskState, a_n: &mut [f64]) {
        let nc = self.nc;
        // J_c q̇ along row c (outward positive for the normal).
        let velocity = |c: usize| {
            let mut s = 0.0;
            for j in 0..x.qd.len() {
                s += x.contact.jc[(c, j)] * x.qd[j];
            }
            s
        };
        let v_n = velocity(nc - 1);
        for (c, a) in a_n.iter_mut().enumerate().take(nc - 1) {
            *a = -self.damping_per_s * velocity(c);
        }
        a_n[nc - 1] = match x.reference.normal {
            NormalReference::Force {
                force_n,
                rate_n_per_s,
            } => match self.actuation {
                Actuation::Servo => {
                    let s = self.admittance.speed(
                        force_n,
                        rate_n_per_s,
                        x.measured_force_n,
                        x.measured_force_rate_n_per_s,
                        x.dt,
                        x.stiffness,
                    );
                    // v_n is outward; the admittance speed is inward.
                    s.gain_per_s * (-s.speed_in_m_per_s - v_n)
                }
                _ => {
                    // Damp the normal velocity about the one the force reference's rate needs on
                    // a contact of the expected stiffness (outward positive, so the sign flips).
                    let k = x.stiffness.gain_n_per_m;
                    let v_ff = if k > 0.0 { -rate_n_per_s / k } else { 0.0 };
                    -self.damping_per_s * (v_n - v_ff)
                }
            },
            NormalReference::Velocity { speed_m_per_s } => {
                self.admittance.reset();
                self.velocity_gain_per_s * (-speed_m_per_s - v_n)
            }
        };
    }

    /// Clears the admittance law's integral.
    pub fn reset(&mut self) {
        self.admittance.reset();
    }
}
