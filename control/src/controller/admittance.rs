//! The admittance law of the normal direction in servo actuation (an arm that takes position
//! targets cannot be told a force): the measured force error sets the probe's speed into the back,
//! ```text
//! v_in = k_p e_f + k_i ∫ e_f dt + ḟ_d / k_env,   e_f = f_d − f_meas,   |v_in| ≤ v_max
//! ```
//! with `k_p = ω_f / k_env` for the contact stiffness `k_env` (configured or estimated, see
//! `stiffness.rs`; the gain's and the yield reflex's may differ before the estimate converges) (the force loop as fast
//! on soft tissue as on a board), and the yield reflex: when the pressing force is more than the
//! margin above its reference (a patient moving toward the probe), the probe gives way as fast as
//! the force's rate says the surface comes (`ḟ / k_env`), plus a gain per newton of the excess, up
//! to the yield speed. The normal task turns `v_in` into the constraint's acceleration
//! `a_n = g (−v_in − v_n)`. Real-time: no allocation, no panic.

use super::config::AdmittanceConfig;
use super::stiffness::StiffnessUse;

/// The law's gains and its integral state.
#[derive(Debug, Clone)]
pub struct Admittance {
    cfg: AdmittanceConfig,
    /// Gain of the normal-velocity loop outside the yield reflex, 1/s.
    velocity_gain_per_s: f64,
    /// `k_i ∫ e_f dt`, m/s, bounded by the largest speed.
    integral_m_per_s: f64,
}

/// What the normal direction should do this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalSpeed {
    /// Speed into the back, m/s.
    pub speed_in_m_per_s: f64,
    /// Gain with which the normal velocity is driven to it, 1/s.
    pub gain_per_s: f64,
}

impl Admittance {
    pub fn new(cfg: &AdmittanceConfig, velocity_gain_per_s: f64) -> Self {
        Self {
            cfg: cfg.clone(),
            velocity_gain_per_s,
            integral_m_per_s: 0.0,
        }
    }

    /// The speed into the back for the force reference `f_d` (rate `f_d_rate`) and the measured
    /// force `f_meas` (rate `f_meas_rate`, N/s), one period `dt` on, on a contact of stiffness `k`
    /// (a non-positive stiffness: the fixed gain `kp_m_per_s_per_n`, no feed-forward).
    pub fn speed(
        &mut self,
        f_d: f64,
        f_d_rate: f64,
        f_meas: f64,
        f_meas_rate: f64,
        dt: f64,
        k: StiffnessUse,
    ) -> NormalSpeed {
        let c = &self.cfg;
        let (k_env, k_yield) = (k.gain_n_per_m, k.yield_n_per_m);
        let e_f = f_d - f_meas;
        self.integral_m_per_s = (self.integral_m_per_s + c.ki_m_per_s2_per_n * e_f * dt)
            .clamp(-c.max_speed_m_per_s, c.max_speed_m_per_s);
        let ff = if k_env > 0.0 { f_d_rate / k_env } else { 0.0 };
        let kp = if k_env > 0.0 {
            c.force_bandwidth_per_s / k_env
        } else {
            c.kp_m_per_s_per_n
        };
        let mut v_in = (kp * e_f + self.integral_m_per_s + ff)
            .clamp(-c.max_speed_m_per_s, c.max_speed_m_per_s);
        let excess = -e_f - c.yield_margin_n;
        let mut gain = self.velocity_gain_per_s;
        if excess > 0.0 {
            // Give way as fast as the surface comes, and more with the excess.
            let surface = if k_yield > 0.0 {
                f_meas_rate.max(0.0) / k_yield
            } else {
                0.0
            };
            v_in = (v_in.min(0.0) - surface - c.yield_gain_m_per_s_per_n * excess)
                .max(-c.yield_max_speed_m_per_s);
            // Reach the yield speed within a few ticks.
            gain = gain.max(c.yield_accel_gain_per_s);
        }
        NormalSpeed {
            speed_in_m_per_s: v_in,
            gain_per_s: gain,
        }
    }

    /// Clears the integral (no force reference, or the safe state was left).
    pub fn reset(&mut self) {
        self.integral_m_per_s = 0.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn law() -> Admittance {
        let cfg = AdmittanceConfig {
            yield_gain_m_per_s_per_n: 0.01,
            ..AdmittanceConfig::default()
        };
        Admittance::new(&cfg, 60.0)
    }

    fn k(gain: f64, yielding: f64) -> StiffnessUse {
        StiffnessUse {
            gain_n_per_m: gain,
            yield_n_per_m: yielding,
        }
    }

    #[test]
    fn too_little_force_moves_in_and_too_much_yields_out() {
        let mut a = law();
        let s = a.speed(10.0, 0.0, 8.0, 0.0, 0.004, k(0.0, 0.0));
        // k_p e_f = 1.2e-3 · 2 N, into the back, at the normal gain.
        assert!((s.speed_in_m_per_s - 2.4e-3).abs() < 1e-12, "{s:?}");
        assert_eq!(s.gain_per_s, 60.0);
        // 4 N over the reference, 2 N past the margin: out at 0.01 m/s/N · 2 N on top of k_p e_f.
        let s = a.speed(10.0, 0.0, 14.0, 0.0, 0.004, k(0.0, 0.0));
        assert!(
            (s.speed_in_m_per_s - (-4.8e-3 - 0.02)).abs() < 1e-12,
            "{s:?}"
        );
        assert_eq!(s.gain_per_s, 60.0);
    }

    #[test]
    fn with_a_stiffness_the_surface_rate_sets_the_yield_speed() {
        let mut a = law();
        // The force rises at 200 N/s on 2000 N/m: the surface comes at 0.1 m/s.
        let s = a.speed(10.0, 0.0, 13.0, 200.0, 0.004, k(2000.0, 2000.0));
        let kp_part = (24.0 / 2000.0 * -3.0f64).clamp(-0.02, 0.02);
        let want = kp_part - 0.1 - 0.01 * 1.0;
        assert!((s.speed_in_m_per_s - want).abs() < 1e-12, "{s:?} vs {want}");
        // The gain and the yield reflex each take their own stiffness: the gain the high prior
        // (8000 N/m: a slower loop), the reflex the low one (1000 N/m: the surface at 0.2 m/s).
        let s = a.speed(10.0, 0.0, 13.0, 200.0, 0.004, k(8000.0, 1000.0));
        let kp_part = (24.0 / 8000.0 * -3.0f64).clamp(-0.02, 0.02);
        let want = kp_part - 0.2 - 0.01 * 1.0;
        assert!((s.speed_in_m_per_s - want).abs() < 1e-12, "{s:?} vs {want}");
    }
}
