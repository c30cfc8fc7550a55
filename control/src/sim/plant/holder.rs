//! The compliant probe holder in the plant ([`crate::tool`]): a massless slide along the probe axis
//! `n` between the FT300 and the probe face, spring `k_h`, travel `d_max`.
//!
//! At each substep the contact is evaluated at the face, `d` behind the slide's rest position (the
//! URDF's probe frame) and moving at `−ḋ n` relative to it. The slide's equilibrium
//! `k_h d = P(d, ḋ)` (`P = −nᵀ f`, the pressing force) is then advanced by one Newton step on the
//! contact's own linearisation `∂P/∂d = −K_n`, `∂P/∂ḋ = −C_n` (`K_n = nᵀ K_c n`, `C_n = nᵀ C_c n`)
//! with `ḋ⁺ = Δ/h`:
//!
//! ```text
//! Δ = (P − k_h d + C_n ḋ) / (k_h + K_n + C_n/h),   d⁺ = clamp(d + Δ, 0, d_max)
//! ```
//!
//! What the arm (and the FT300, on the arm's side) receives: while the slide is free, the force along
//! `n` is the spring's, `f + (P − k_h d⁺) n`, and the contact's linearisation is seen through the
//! spring in series along `e = [n; 0]`, `A' = A − A e eᵀ A / (eᵀ A e + h² k_h)` for the step's
//! `A = h C_c + h² K_c` (Sherman–Morrison: the exact series compliance of one coordinate), with
//! `K' = K_c − K_c e eᵀ K_c / (eᵀ K_c e + k_h)`. On its stop the tool is rigid: the contact as it is.
//! Torques are moved from the face to the probe origin (`r = −d n`).

use crate::sim::contact::ContactState;
use crate::tool::HolderConfig;
use nalgebra::{Matrix6, Vector3, Vector6};

#[derive(Debug, Clone, Copy)]
pub(super) struct Holder {
    k: f64,
    travel: f64,
    /// Compression `d`, m, and its rate, m/s.
    pub(super) d: f64,
    pub(super) d_rate: f64,
}

impl Holder {
    pub(super) fn new(cfg: &HolderConfig) -> Self {
        Self {
            k: cfg.stiffness_n_per_m(),
            travel: cfg.travel_m(),
            d: 0.0,
            d_rate: 0.0,
        }
    }

    /// The face's offset from the slide's rest position, world: `−d n`, and its twist's linear
    /// part relative to the rest position, `−ḋ n`.
    pub(super) fn face_offset(&self, n: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
        (-n * self.d, -n * self.d_rate)
    }

    /// One Newton step of the slide with the contact `cs` evaluated at the face, then `cs` turned
    /// into what the arm receives (module docs). `h` is the substep.
    pub(super) fn settle(&mut self, n: &Vector3<f64>, cs: &mut ContactState, h: f64) {
        let e = Vector6::new(n.x, n.y, n.z, 0.0, 0.0, 0.0);
        let f = Vector3::new(cs.wrench[0], cs.wrench[1], cs.wrench[2]);
        let pressing = -n.dot(&f);
        let k_n = (e.transpose() * cs.stiffness * e)[0];
        let c_n = (e.transpose() * cs.damping * e)[0];
        let delta = (pressing - self.k * self.d + c_n * self.d_rate) / (self.k + k_n + c_n / h);
        let d_face = self.d;
        let d_new = (self.d + delta).clamp(0.0, self.travel);
        self.d_rate = (d_new - self.d) / h;
        self.d = d_new;
        let on_stop = d_new >= self.travel && pressing > self.k * self.travel;
        let mut force = f;
        if !on_stop {
            force += n * (pressing - self.k * d_new);
            let a: Matrix6<f64> = cs.damping * h + cs.stiffness * (h * h);
            let ae = a * e;
            let a_series = a - ae * ae.transpose() / ((e.transpose() * ae)[0] + h * h * self.k);
            let ke = cs.stiffness * e;
            let k_series = cs.stiffness - ke * ke.transpose() / (k_n + self.k);
            cs.stiffness = k_series;
            cs.damping = (a_series - k_series * (h * h)) / h;
        }
        // Torque about the probe origin, the face being `d n` behind it.
        let r = -n * d_face;
        let torque = Vector3::new(cs.wrench[3], cs.wrench[4], cs.wrench[5]) + r.cross(&force);
        cs.wrench = Vector6::new(force.x, force.y, force.z, torque.x, torque.y, torque.z);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A face pressing a linear 4 N/mm surface at rest: the slide settles where the spring and the
    /// surface carry the same force, the series combination of both.
    #[test]
    fn the_slide_settles_at_the_series_equilibrium() {
        let cfg = HolderConfig {
            stiffness_n_per_mm: 1.5,
            travel_mm: 12.0,
        };
        let mut h = Holder::new(&cfg);
        let n = Vector3::x();
        let k_c = 4000.0;
        // The slide's rest position 5 mm into the surface.
        let rest_penetration = 0.005;
        for _ in 0..200 {
            let pen = rest_penetration - h.d;
            let mut cs = ContactState {
                wrench: Vector6::new(-k_c * pen, 0.0, 0.0, 0.0, 0.0, 0.0),
                normal_force_n: k_c * pen,
                max_penetration_m: pen,
                points_in_contact: 1,
                stiffness: Matrix6::from_diagonal(&Vector6::new(k_c, 0.0, 0.0, 0.0, 0.0, 0.0)),
                damping: Matrix6::zeros(),
            };
            h.settle(&n, &mut cs, 2.5e-4);
            // What the arm receives is the spring's force.
            assert!((cs.wrench[0] + 1500.0 * h.d).abs() < 1e-9);
        }
        let series = 1500.0 * k_c / (1500.0 + k_c);
        assert!(
            (1500.0 * h.d - series * rest_penetration).abs() < 1e-6,
            "{}",
            h.d
        );
        // On its stop, the surface's force passes as it is.
        let mut cs = ContactState {
            wrench: Vector6::new(-40.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            stiffness: Matrix6::from_diagonal(&Vector6::new(k_c, 0.0, 0.0, 0.0, 0.0, 0.0)),
            ..ContactState::default()
        };
        h.d = 0.012;
        h.settle(&n, &mut cs, 2.5e-4);
        assert_eq!(h.d, 0.012);
        assert_eq!(cs.wrench[0], -40.0);
    }
}
