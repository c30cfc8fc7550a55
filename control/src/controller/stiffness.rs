//! The contact stiffness the normal direction assumes, estimated online from the measured force
//! against the measured indentation (`admittance.stiffness_estimate_n_per_m = 0`), or fixed by the
//! configuration (`> 0`).
//!
//! # What is measured
//! At each new force/torque sample in contact (pressing force above [`CONTACT_N`]) the estimator
//! takes the pressing force `f` from the sensor and the probe's position along its own axis `x`
//! (into the back positive), from the model's forward kinematics at the *measured* joints. Nothing
//! comes from the plant or the phantom.
//!
//! # The estimator: instrumental-variable least squares on increments, with forgetting
//! Over increments of at least [`INCREMENT_S`] between samples, `Δf ≈ k Δx`: the *tangent*
//! stiffness at the current indentation, which is what the force loop's gain needs, on a linear
//! spring as on tissue that stiffens as it is pressed (the estimate follows the local slope). Plain
//! least squares on these increments is biased in a closed force loop: holding a constant force
//! over a surface that moves (a spinous-process bump, a breath, a stiffer region) gives `Δx ≠ 0`
//! with `Δf ≈ 0`, which reads as a softer back. So the increments are weighted by an instrument `z`
//! that is correlated with the indentation but not with the surface's own motion: the increment
//! the *reference* asks for (`Δf_d` with a force reference, `k̂ v_d Δt` with an inward velocity
//! reference, both in newtons),
//! ```text
//! S_zf ← λ S_zf + z Δf,   S_zx ← λ S_zx + z Δx,   k̂ = S_zf / S_zx
//! ```
//! Forgetting runs only on increments that carry an instrument (directional forgetting): while the
//! reference is constant (a constant-force sweep) the estimate is held, not forgotten; whenever the
//! reference moves (the approach from contact onset, the force ramp, a varying force profile, the
//! lift) it is updated. The memory runs along the reference-driven force, not time,
//! `λ = exp(−|z| / F_mem)` ([`MEMORY_N`]): the estimate is the slope over the last few newtons of
//! loading, the contact's tangent near the force it now presses with (on a curved back the face
//! touches with more of itself as it presses: the slope at 2 N is not the slope at 10 N). Each
//! increment's residual
//! `Δf − k̂ Δx` is clipped (Huber) at [`RESIDUAL_CLIP_N`] plus 30 % of the prediction (until the
//! estimate has converged, the priors' geometric mean predicts), so that a surface jump, the transient of
//! touching a stiff surface or a sensor spike cannot pull the estimate far. Sensor bias is removed by the
//! zeroing and cancels in increments; the sensor's white noise averages out in the sums.
//!
//! # Before the estimate exists: which error is safe
//! The admittance gain is `ω_f / k`: a stiffness taken too *high* makes the force loop slower but
//! never unstable, too low makes it faster than the arm can follow. The yield reflex gives way at
//! `ḟ / k`: a stiffness taken too *low* yields faster than the surface comes (the force drops, the
//! probe comes back), too high yields too slowly (the force peaks). So until the instrument has
//! accumulated [`CONVERGED_N`] of reference-driven force the gain (and the rate feed-forward) uses
//! `stiffness_prior_max_n_per_m` and the yield reflex `stiffness_prior_min_n_per_m`; from then on
//! both use the estimate, bounded to `[prior_min / 4, 4 prior_max]`.
//!
//! Real-time: no allocation, no panic; non-finite inputs are ignored.

use nalgebra::Vector3;

/// Pressing force above which a sample is taken to be in contact, N (five times the FT300's noise).
pub const CONTACT_N: f64 = 0.5;
/// Shortest time an increment spans, s (two FT300 samples: the noise of a difference over one
/// sample would dominate at approach speeds).
pub const INCREMENT_S: f64 = 0.02;
/// Longest gap between the two ends of an increment, s: beyond it the increment is dropped.
const MAX_GAP_S: f64 = 0.1;
/// Memory of the estimate along the force the reference moves through, N.
pub const MEMORY_N: f64 = 2.0;
/// Reference-driven force the instrument must have accumulated before the estimate is used, N.
pub const CONVERGED_N: f64 = 1.5;
/// The constant part of the residual clip, N (a few times the noise of a difference).
pub const RESIDUAL_CLIP_N: f64 = 0.5;

/// What the reference asks of the normal direction this tick: the instrument's source.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Excitation {
    /// A force reference, N.
    Force(f64),
    /// A normal speed into the back, m/s.
    Velocity(f64),
}

/// The stiffnesses the normal direction uses this tick, N/m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StiffnessUse {
    /// For the admittance gain and the rate feed-forward (a high prior before the estimate).
    pub gain_n_per_m: f64,
    /// For the yield reflex (a low prior before the estimate).
    pub yield_n_per_m: f64,
}

#[derive(Debug, Clone, Copy)]
struct Sample {
    t: f64,
    p: Vector3<f64>,
    f: f64,
    excitation: Excitation,
}

/// The online estimator (or the fixed stiffness). See the module docs.
#[derive(Debug, Clone)]
pub struct StiffnessEstimator {
    fixed: Option<f64>,
    prior_min: f64,
    prior_max: f64,
    s_zf: f64,
    s_zx: f64,
    /// `Σ λ |z|`, N: how much reference-driven force the estimate rests on.
    excitation_n: f64,
    estimate: f64,
    last_seq: Option<u64>,
    anchor: Option<Sample>,
}

impl StiffnessEstimator {
    /// `fixed > 0`: that stiffness, always; otherwise estimated, with the priors `prior_min`
    /// (yield reflex) and `prior_max` (gain) until it has converged (N/m, `0 < min ≤ max`).
    pub fn new(fixed: f64, prior_min: f64, prior_max: f64) -> Self {
        Self {
            fixed: (fixed > 0.0 && fixed.is_finite()).then_some(fixed),
            prior_min,
            prior_max,
            s_zf: 0.0,
            s_zx: 0.0,
            excitation_n: 0.0,
            estimate: f64::NAN,
            last_seq: None,
            anchor: None,
        }
    }

    /// Whether the stiffness is the configured one (no estimation).
    pub fn is_fixed(&self) -> bool {
        self.fixed.is_some()
    }

    /// Whether the estimate rests on enough reference-driven force to be used.
    pub fn converged(&self) -> bool {
        self.excitation_n >= CONVERGED_N && self.estimate.is_finite()
    }

    /// The current estimate, N/m (the fixed value when configured; NaN before any increment).
    pub fn estimate_n_per_m(&self) -> f64 {
        self.fixed.unwrap_or(self.estimate)
    }

    /// The reference-driven force the estimate rests on, N (after forgetting).
    pub fn excitation_n(&self) -> f64 {
        self.excitation_n
    }

    /// The stiffnesses to use now.
    pub fn use_now(&self) -> StiffnessUse {
        if let Some(k) = self.fixed {
            return StiffnessUse {
                gain_n_per_m: k,
                yield_n_per_m: k,
            };
        }
        if self.converged() {
            let k = self
                .estimate
                .clamp(0.25 * self.prior_min, 4.0 * self.prior_max);
            StiffnessUse {
                gain_n_per_m: k,
                yield_n_per_m: k,
            }
        } else {
            StiffnessUse {
                gain_n_per_m: self.prior_max,
                yield_n_per_m: self.prior_min,
            }
        }
    }

    /// Whether [`observe`](Self::observe) would take sensor sample `seq`: the estimate is not
    /// fixed and the sample is not the one it last took (the sensor's 100 Hz samples span several
    /// ticks), so a caller can skip preparing an observation that would be dropped.
    pub fn takes(&self, seq: u64) -> bool {
        self.fixed.is_none() && self.last_seq != Some(seq)
    }

    /// Takes the sensor sample `seq` (taken at `t`, s) with the pressing force `f_n`, the probe's
    /// measured position `p_m` and its axis `axis` (unit, into the back), under the reference's
    /// `excitation`. An increment's indentation is `axis · (p − p_start)` with this sample's axis
    /// (a tilt of the probe moves no indentation). A sample already seen, or one out of contact,
    /// updates nothing (out of contact the next increment starts afresh; the estimate is kept: the
    /// same back).
    pub fn observe(
        &mut self,
        seq: u64,
        t: f64,
        p_m: &Vector3<f64>,
        axis: &Vector3<f64>,
        f_n: f64,
        excitation: Excitation,
    ) {
        if !self.takes(seq) {
            return;
        }
        self.last_seq = Some(seq);
        let finite = t.is_finite()
            && f_n.is_finite()
            && p_m.iter().chain(axis.iter()).all(|v| v.is_finite());
        let excitation_finite = match excitation {
            Excitation::Force(v) | Excitation::Velocity(v) => v.is_finite(),
        };
        if !finite || !excitation_finite || f_n < CONTACT_N {
            self.anchor = None;
            return;
        }
        let now = Sample {
            t,
            p: *p_m,
            f: f_n,
            excitation,
        };
        let Some(a) = self.anchor else {
            self.anchor = Some(now);
            return;
        };
        let dt = t - a.t;
        if !(0.0..=MAX_GAP_S).contains(&dt) {
            self.anchor = Some(now);
            return;
        }
        if dt < INCREMENT_S {
            return;
        }
        self.anchor = Some(now);
        let z = self.instrument(&a, &now, dt);
        if z == 0.0 {
            return;
        }
        let (dx, mut df) = (axis.dot(&(p_m - a.p)), f_n - a.f);
        // Until the estimate has converged the prediction is the priors' geometric mean's: the
        // first increments after touch (an impact's transient on a stiff surface, a ratio of
        // small sums) cannot seed it.
        let k_pred = if self.converged() {
            self.estimate
        } else {
            (self.prior_min * self.prior_max).sqrt()
        };
        let predicted = k_pred * dx;
        let clip = RESIDUAL_CLIP_N + 0.3 * predicted.abs();
        df = predicted + (df - predicted).clamp(-clip, clip);
        // Forgetting as much as the increment brings.
        let lambda = (-z.abs() / MEMORY_N).exp();
        self.s_zf = lambda * self.s_zf + z * df;
        self.s_zx = lambda * self.s_zx + z * dx;
        self.excitation_n = lambda * self.excitation_n + z.abs();
        // The ratio means something once the instrument and the indentation agree in sign.
        let k = self.s_zf / self.s_zx;
        if k.is_finite() && k > 0.0 && self.s_zx * self.s_zf > 0.0 {
            self.estimate = k;
        }
    }

    /// The instrument of the increment from `a` to `b`, N: the force increment the reference asked
    /// for. A velocity reference asks for `k v Δt`, taken with the priors' geometric mean for `k`
    /// (not the running estimate: that carries the sensor's last noise, which the increment's `Δf`
    /// carries too, and the two would correlate into a bias); a switch between reference kinds
    /// carries none.
    fn instrument(&self, a: &Sample, b: &Sample, dt: f64) -> f64 {
        match (a.excitation, b.excitation) {
            (Excitation::Force(fa), Excitation::Force(fb)) => fb - fa,
            (Excitation::Velocity(va), Excitation::Velocity(vb)) => {
                0.5 * (va + vb) * dt * (self.prior_min * self.prior_max).sqrt()
            }
            _ => 0.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// A probe position `x` along the axis, far from the base (as on the arm).
    fn along(x: f64) -> Vector3<f64> {
        Vector3::new(0.3, -0.2, 0.4 + x)
    }

    /// An independent force/indentation series: the probe indents `x(t)` into a surface whose own
    /// position `h(t)` moves (a sweep over bumps), with `f = k (x − h)` plus the sensor's white
    /// noise and a constant bias (the zeroing's leftover).
    fn series(
        k: f64,
        samples: usize,
        mut x: impl FnMut(f64) -> f64,
        mut h: impl FnMut(f64) -> f64,
        mut excitation: impl FnMut(f64) -> Excitation,
        noise_n: f64,
        seed: u64,
    ) -> StiffnessEstimator {
        let mut est = StiffnessEstimator::new(0.0, 1000.0, 10_000.0);
        let mut rng = Rng::new(seed);
        for i in 0..samples {
            let t = i as f64 * 0.01;
            let f = k * (x(t) - h(t)) + 0.2 + noise_n * rng.normal();
            est.observe(i as u64, t, &along(x(t)), &Vector3::z(), f, excitation(t));
        }
        est
    }

    #[test]
    fn the_estimate_converges_on_a_noisy_force_ramp() {
        for (seed, k) in [(1, 1500.0), (2, 4000.0), (3, 8000.0)] {
            // 1 → 10 N over 0.8 s (the scan's ramp), the probe indenting as the force asks.
            let ramp = |t: f64| 1.0 + 9.0 * (t / 0.8).min(1.0);
            let est = series(
                k,
                120,
                |t| ramp(t) / k,
                |_| 0.0,
                |t| Excitation::Force(ramp(t)),
                0.1,
                seed,
            );
            let e = est.estimate_n_per_m();
            assert!(est.converged(), "k {k}: not converged");
            assert!((e - k).abs() < 0.1 * k, "k {k}: estimate {e}");
            assert_eq!(est.use_now().gain_n_per_m, e);
        }
    }

    #[test]
    fn a_surface_that_moves_under_a_constant_force_does_not_pull_the_estimate() {
        // Approach at 5 mm/s into a 3 N/mm back from x = 0, then hold 10 N while the surface moves
        // ±1 mm (the force loop follows it: x = h + f/k). Plain least squares on these increments
        // would read Δf ≈ 0 against Δx ≠ 0 as a soft back.
        let k = 3000.0;
        let h = |t: f64| {
            if t < 0.8 {
                0.0
            } else {
                0.001 * (3.0 * (t - 0.8)).sin()
            }
        };
        let f_of = |t: f64| {
            if t < 0.4 {
                k * 0.005 * t
            } else {
                6.0 + 4.0 * ((t - 0.4) / 0.4).min(1.0)
            }
        };
        let x = |t: f64| h(t) + f_of(t) / k;
        let exc = |t: f64| {
            if t < 0.4 {
                Excitation::Velocity(0.005)
            } else {
                Excitation::Force(f_of(t))
            }
        };
        let est = series(k, 800, x, h, exc, 0.1, 7);
        let e = est.estimate_n_per_m();
        assert!((e - k).abs() < 0.15 * k, "estimate {e}");
    }

    #[test]
    fn on_tissue_that_stiffens_the_estimate_follows_the_local_slope() {
        // f = a (exp(b δ) − 1): the slope a b exp(b δ) grows fivefold over the ramp. A slow force
        // ramp 1 → 15 N over 3 s; the estimate at the end is the recent slope, not the secant.
        let (a, b) = (2.0, 250.0);
        let delta = |f: f64| (f / a + 1.0).ln() / b;
        let ramp = |t: f64| 1.0 + 14.0 * (t / 3.0).min(1.0);
        let mut est = StiffnessEstimator::new(0.0, 1000.0, 10_000.0);
        let mut rng = Rng::new(3);
        for i in 0..300 {
            let t = i as f64 * 0.01;
            let f = ramp(t);
            est.observe(
                i,
                t,
                &along(delta(f)),
                &Vector3::z(),
                f + 0.05 * rng.normal(),
                Excitation::Force(f),
            );
        }
        // The local slope over the estimator's memory (the last 1.5 s of the ramp: 8 → 15 N),
        // and the secant from first contact.
        let slope = |f: f64| a * b * (b * delta(f)).exp();
        let (recent, now) = (slope(ramp(1.5)), slope(15.0));
        let secant = 15.0 / delta(15.0);
        let e = est.estimate_n_per_m();
        assert!(
            recent < e && e < now,
            "{e} outside the recent slopes [{recent}, {now}]"
        );
        assert!(e > 1.4 * secant, "{e} is near the secant {secant}");
    }

    #[test]
    fn before_convergence_the_gain_uses_the_high_prior_and_the_yield_the_low_one() {
        let mut est = StiffnessEstimator::new(0.0, 1000.0, 10_000.0);
        let u = est.use_now();
        assert_eq!((u.gain_n_per_m, u.yield_n_per_m), (10_000.0, 1000.0));
        // Out of contact nothing is learned.
        for i in 0..100 {
            let t = i as f64 * 0.01;
            let p = along(0.005 * t);
            est.observe(i, t, &p, &Vector3::z(), 0.1, Excitation::Velocity(0.005));
        }
        assert!(!est.converged() && est.estimate_n_per_m().is_nan());
        // A fixed stiffness is used as it is.
        let fixed = StiffnessEstimator::new(2500.0, 1000.0, 10_000.0);
        assert_eq!(fixed.use_now().gain_n_per_m, 2500.0);
        assert_eq!(fixed.use_now().yield_n_per_m, 2500.0);
    }

    #[test]
    fn non_finite_samples_are_ignored() {
        let ramp = |t: f64| 1.0 + 9.0 * t;
        let mut est = StiffnessEstimator::new(0.0, 1000.0, 10_000.0);
        for i in 0..100u64 {
            let t = i as f64 * 0.01;
            let x = if i % 7 == 3 {
                f64::NAN
            } else {
                ramp(t) / 2000.0
            };
            est.observe(
                i,
                t,
                &along(x),
                &Vector3::z(),
                ramp(t),
                Excitation::Force(ramp(t)),
            );
        }
        let e = est.estimate_n_per_m();
        assert!((e - 2000.0).abs() < 100.0, "{e}");
    }
}
