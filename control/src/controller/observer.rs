//! The joint disturbance observer of the torque controller: a first-order filter of what the
//! nominal model leaves over,
//! `τ̂_d ← τ̂_d + α (τ + J_cᵀ f_c + J_uᵀ f_u − M q̈ − ĉ − ĝ − τ̂_f − τ̂_d)`, `α = 1 − e^{−2π f_o Δt}`,
//! with `q̈` from the velocity difference and the sensed contact wrench taken out, so that it learns
//! the model's error (link masses, payload, friction) and not the contact. Its estimate is added to
//! `c + g`. The safe state keeps, as its feed-forward, a slow average of it (time constant
//! [`SLOW_TIME_CONSTANT_S`]): the model's error is constant or slow, while the fast estimate also
//! holds whatever contact the sensor has not reported yet — a back jumping at the probe between
//! two FT300 samples — which, frozen at the fault, would go on pushing the probe into the patient.
//! Real-time: no allocation, no panic.

use super::contact::ContactMaps;
use crate::hardware::MAX_JOINTS;
use nalgebra::{DMatrix, DVector};

/// The time constant of the slow estimate the safe state keeps, s.
pub const SLOW_TIME_CONSTANT_S: f64 = 1.0;

/// The estimate `τ̂_d`, and the last velocity and applied torque it needs.
#[derive(Debug, Clone)]
pub struct DisturbanceObserver {
    /// `α`; zero turns the observer off.
    alpha: f64,
    estimate: [f64; MAX_JOINTS],
    /// `estimate` low-passed with [`SLOW_TIME_CONSTANT_S`].
    slow: [f64; MAX_JOINTS],
    /// The slow filter's coefficient.
    alpha_slow: f64,
    qd_prev: [f64; MAX_JOINTS],
    tau_prev: [f64; MAX_JOINTS],
    ready: bool,
}

impl DisturbanceObserver {
    /// An observer of bandwidth `hz` (0: off) sampled every `dt` s.
    pub fn new(hz: f64, dt: f64) -> Self {
        let alpha = if hz > 0.0 {
            1.0 - (-2.0 * std::f64::consts::PI * hz * dt).exp()
        } else {
            0.0
        };
        Self {
            alpha,
            estimate: [0.0; MAX_JOINTS],
            slow: [0.0; MAX_JOINTS],
            alpha_slow: 1.0 - (-dt / SLOW_TIME_CONSTANT_S).exp(),
            qd_prev: [0.0; MAX_JOINTS],
            tau_prev: [0.0; MAX_JOINTS],
            ready: false,
        }
    }

    /// One observer step at velocity `qd` (n joints) with the model's `M` and `c + g + τ̂_f`
    /// (`nle`, before the estimate is added), the contact maps and the sensed forces. The first
    /// step only records the velocity.
    #[allow(clippy::too_many_arguments)]
    pub fn observe(
        &mut self,
        mass_matrix: &DMatrix<f64>,
        nle: &DVector<f64>,
        contact: &ContactMaps,
        fc_meas: &[f64],
        fu: &[f64],
        qd: &[f64],
        dt: f64,
    ) {
        if self.alpha == 0.0 {
            return;
        }
        let n = qd.len();
        if !self.ready {
            self.qd_prev[..n].copy_from_slice(qd);
            self.ready = true;
            return;
        }
        let (nc, nu) = (contact.nc(), contact.nu());
        for i in 0..n {
            // Plant: M q̈ + c + g + τ_d = τ + J_cᵀ f_c + J_uᵀ f_u, so τ_d is what is left over.
            let mut r = self.tau_prev[i] - nle[i];
            for j in 0..n {
                r -= mass_matrix[(i, j)] * (qd[j] - self.qd_prev[j]) / dt;
            }
            for c in 0..nc {
                r += contact.jc[(c, i)] * fc_meas[c];
            }
            for k in 0..nu {
                r += contact.ju[(k, i)] * fu[k];
            }
            self.estimate[i] += self.alpha * (r - self.estimate[i]);
            self.slow[i] += self.alpha_slow * (self.estimate[i] - self.slow[i]);
        }
        self.qd_prev[..n].copy_from_slice(qd);
    }

    /// Adds the estimate to `torque` (n joints).
    pub fn add_to(&self, torque: &mut DVector<f64>) {
        for (t, e) in torque.iter_mut().zip(&self.estimate) {
            *t += e;
        }
    }

    /// Records the torque applied this tick (the next step's `τ`).
    pub fn record_torque(&mut self, tau: &[f64; MAX_JOINTS]) {
        self.tau_prev = *tau;
    }

    /// The estimate `τ̂_d` as it is (for checks).
    pub fn estimate(&self) -> &[f64; MAX_JOINTS] {
        &self.estimate
    }

    /// The slow estimate (the model's error, without a recent contact transient), or zeros if it
    /// is not finite (a feed-forward must never be NaN).
    pub fn finite_slow_estimate(&self) -> [f64; MAX_JOINTS] {
        if self.slow.iter().all(|v| v.is_finite()) {
            self.slow
        } else {
            [0.0; MAX_JOINTS]
        }
    }
}
