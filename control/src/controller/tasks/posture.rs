//! The joint posture task: `q̈* = q̈_d − K_q^D (q̇ − q̇_d) − K_q^P (q − q_d)`, on all n joints.
//!
//! Its joint-space reference follows the Cartesian one, so that it does not fight the other tasks:
//! `q̇_d = J⁺ V_d` and `q̈_d = J⁺ (A_d − J̇q̇)` (damped least squares, `λ² = 10⁻⁶`), with a
//! commanded normal speed part of `V_d`. `q_d` is the posture set by
//! [`Controller::set_posture`](crate::controller::Controller::set_posture) (`K_q^P` is 0 by default).

use super::{Task, TaskState};
use crate::controller::config::Gains;
use crate::controller::dls::DampedLeastSquares;
use crate::controller::reference::NormalReference;
use nalgebra::Vector3;
use std::ops::Range;

/// Damping of the pseudo-inverse, `λ²`.
const LAMBDA2: f64 = 1e-6;

/// `q_d`, `q̇_d`, `q̈_d`, the gains and the pseudo-inverse's buffers.
pub struct PostureTask {
    weight: f64,
    kp: f64,
    kd: f64,
    q_d: Vec<f64>,
    qd_d: Vec<f64>,
    qdd_d: Vec<f64>,
    dls: DampedLeastSquares,
}

impl PostureTask {
    pub fn new(gains: &Gains, weight: f64, q0: &[f64]) -> Self {
        let n = q0.len();
        Self {
            weight,
            kp: gains.posture_kp,
            kd: gains.posture_kd,
            q_d: q0.to_vec(),
            qd_d: vec![0.0; n],
            qdd_d: vec![0.0; n],
            dls: DampedLeastSquares::new(),
        }
    }

    /// Sets `q_d`.
    pub fn set_posture(&mut self, q_d: &[f64]) {
        let n = self.q_d.len();
        self.q_d.copy_from_slice(&q_d[..n]);
    }

    /// `q̇_d` of this tick (the friction compensation takes the Coulomb term's sign from it).
    pub fn qd_d(&self) -> &[f64] {
        &self.qd_d
    }

    /// `q̇_d = J⁺ V_d`, `q̈_d = J⁺ (A_d − J̇q̇)`; zero if `J Jᵀ + λ² I` cannot be factored.
    pub fn update_reference(&mut self, x: &TaskState) {
        let reference = x.reference;
        // A commanded normal speed is part of the desired twist too.
        let v_normal = match reference.normal {
            NormalReference::Velocity { speed_m_per_s } => x.rotation.column(2) * speed_m_per_s,
            NormalReference::Force { .. } => Vector3::zeros(),
        };
        if !self.dls.factor(x.jacobian, LAMBDA2) {
            self.qd_d.fill(0.0);
            self.qdd_d.fill(0.0);
            return;
        }
        let (vd, wd) = (reference.velocity + v_normal, reference.angular_velocity);
        let (ad, alpha_d) = (reference.acceleration, reference.angular_acceleration);
        let j = x.jdot_qdot;
        let twist = [vd.x, vd.y, vd.z, wd.x, wd.y, wd.z];
        let accel = [
            ad.x - j[0],
            ad.y - j[1],
            ad.z - j[2],
            alpha_d.x - j[3],
            alpha_d.y - j[4],
            alpha_d.z - j[5],
        ];
        self.dls.joint_velocity(x.jacobian, &twist, &mut self.qd_d);
        self.dls.joint_velocity(x.jacobian, &accel, &mut self.qdd_d);
    }
}

impl Task for PostureTask {
    fn rows(&self) -> Range<usize> {
        0..self.q_d.len()
    }
    fn weight(&self) -> f64 {
        self.weight
    }
    fn fill(&mut self, x: &TaskState, v_star: &mut [f64]) {
        for (i, v) in v_star.iter_mut().enumerate() {
            *v = self.qdd_d[i]
                - self.kd * (x.qd[i] - self.qd_d[i])
                - self.kp * (x.q[i] - self.q_d[i]);
        }
    }
}
