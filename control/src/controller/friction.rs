//! Nominal joint friction the torque controller compensates (the plant's is not known exactly):
//! `τ_f,i = b_i q̇_i + c_i tanh(q̇_d,i / ε)`, added to `c + g`. Viscous on the measured velocity,
//! Coulomb on the sign of the *desired* one, faded out below `ε`: the measured sign chatters at
//! rest. Real-time: no allocation, no panic.

use super::config::FrictionCompensation;
use crate::hardware::MAX_JOINTS;
use nalgebra::DVector;

/// Per-joint friction coefficients, zero where none is configured.
#[derive(Debug, Clone)]
pub struct JointFriction {
    viscous_nms_per_rad: [f64; MAX_JOINTS],
    coulomb_nm: [f64; MAX_JOINTS],
    velocity_eps_rad_per_s: f64,
}

impl JointFriction {
    /// From the configuration (empty lists: no friction on any joint).
    pub fn new(cfg: &FrictionCompensation) -> Self {
        let mut viscous_nms_per_rad = [0.0; MAX_JOINTS];
        let mut coulomb_nm = [0.0; MAX_JOINTS];
        for (o, v) in viscous_nms_per_rad.iter_mut().zip(&cfg.viscous_nms_per_rad) {
            *o = *v;
        }
        for (o, v) in coulomb_nm.iter_mut().zip(&cfg.coulomb_nm) {
            *o = *v;
        }
        Self {
            viscous_nms_per_rad,
            coulomb_nm,
            velocity_eps_rad_per_s: cfg.velocity_eps_rad_per_s,
        }
    }

    /// Adds `τ_f` at measured velocity `qd` and desired velocity `qd_d` to `torque`.
    pub fn add_to(&self, torque: &mut DVector<f64>, qd: &[f64], qd_d: &[f64]) {
        for (i, t) in torque.iter_mut().enumerate() {
            let (b, c) = (self.viscous_nms_per_rad[i], self.coulomb_nm[i]);
            *t += b * qd[i] + c * (qd_d[i] / self.velocity_eps_rad_per_s).tanh();
        }
    }
}
