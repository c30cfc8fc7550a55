//! The probe's compliance in servo actuation: an admittance on the measured contact wrench in
//! the directions the contact leaves free (probe `x`, `y`, and the three rotations; the normal has
//! its own force admittance, `admittance.rs`),
//! ```text
//! M ẍ + D ẋ + K(t) x = w,     K = M K_u^P (or M K_R^P),     D = 2ζ √(M K)
//! ```
//! where `x` is the offset of the commanded pose from the guidance's reference (probe axes:
//! `[x, y]` in m, a rotation vector in rad), `w` the contact wrench on the probe (N, N·m), `M` a
//! virtual mass / inertia, and `K_u^P`, `K_R^P` this tick's stiffness gains, so the probe yields
//! sideways and in tilt as the profile says. Damping is coordinated with stiffness at a fixed
//! damping ratio `ζ` (`√` the symmetric matrix square root); a profile's learned damping gains are
//! not used here. The controller (`Controller::comply`) feeds it only while a learned profile's
//! gains are in the reference, with the wrench low-passed and its component along the sweep
//! (probe `y`) zeroed, and tracks the moved reference with the configured gains.
//!
//! **Passivity.** With storage `H = ½ ẋᵀMẋ + ½ xᵀKx`, a time-varying stiffness adds
//! `½ xᵀK̇x` to `Ḣ`: raising `K` while `x ≠ 0` pumps energy in (a swing, pushed at the ends).
//! The discrete law here cannot:
//! 1. It steps by the implicit midpoint rule, `x⁺ = x + h v̄`, `M (v⁺ − v) = h (w − D v̄ − K x̄)`
//!    (`v̄`, `x̄` the step's means), for which, exactly, `H⁺ − H = wᵀ(x⁺ − x) − h v̄ᵀD v̄`: at a
//!    fixed `K` the step never makes energy (no integrator drift either way).
//! 2. An energy tank `T ∈ [0, T_max]` collects the dissipated `h v̄ᵀD v̄` and pays for every
//!    stiffness change `ΔH = ½ xᵀ(K_new − K)x` (a decrease refills it). A change the tank cannot
//!    pay is taken only in part, `K + s (K_new − K)`, `s = T / ΔH` (a convex combination, still
//!    positive definite), and the tank empties.
//!
//! So at every tick `H_k + T_k ≤ H_0 + T_0 + Σ wᵀΔx`: the storage never exceeds the tank's
//! start plus the work the wrench did. `tests` check the identity of step 1 and, under an
//! adversarial stiffness schedule, the bound (which fails with the tank removed).
//!
//! Real-time: fixed-size matrices only, no allocation, no panic (the matrix square root is in
//! closed form; non-finite or indefinite gains are refused and the law keeps its last ones).

use super::reference::TaskGains;
use nalgebra::{Matrix2, Matrix3, SMatrix, SVector, Vector2, Vector3};

pub use super::compliance_config::ComplianceConfig;

/// One block of the admittance (`N` = 2: translation, 3: rotation): its mass, stiffness, damping
/// and state.
#[derive(Debug, Clone, Copy)]
pub struct Block<const N: usize> {
    mass: f64,
    k: SMatrix<f64, N, N>,
    d: SMatrix<f64, N, N>,
    x: SVector<f64, N>,
    v: SVector<f64, N>,
    a: SVector<f64, N>,
}

impl<const N: usize> Block<N> {
    fn new(mass: f64) -> Self {
        Self {
            mass,
            k: SMatrix::zeros(),
            d: SMatrix::zeros(),
            x: SVector::zeros(),
            v: SVector::zeros(),
            a: SVector::zeros(),
        }
    }

    /// `½ vᵀMv + ½ xᵀKx`, J.
    pub fn storage_j(&self) -> f64 {
        0.5 * self.mass * self.v.norm_squared() + 0.5 * self.x.dot(&(self.k * self.x))
    }

    /// The energy a change of stiffness to `k` would add now, J.
    fn stiffness_work(&self, k: &SMatrix<f64, N, N>) -> f64 {
        0.5 * self.x.dot(&((k - self.k) * self.x))
    }

    /// Sets the stiffness and its damping (from `coordinated2` or `coordinated3`); false (and nothing changed) if
    /// there are none.
    fn set(&mut self, kd: Option<(SMatrix<f64, N, N>, SMatrix<f64, N, N>)>) -> bool {
        match kd {
            Some((k, d)) => {
                (self.k, self.d) = (k, d);
                true
            }
            None => false,
        }
    }

    /// One implicit-midpoint step of `m ẍ + D ẋ + K x = w` over `h`; returns the energy the
    /// damping dissipated, `h v̄ᵀD v̄`, J (0 and nothing changed if the step cannot be solved).
    fn step(&mut self, w: &SVector<f64, N>, h: f64) -> f64
    where
        nalgebra::Const<N>: nalgebra::DimMin<nalgebra::Const<N>, Output = nalgebra::Const<N>>,
    {
        // (2M + hD + h²/2 K) v̄ = 2M v + h w − h K x.
        let lhs = SMatrix::<f64, N, N>::identity() * (2.0 * self.mass)
            + self.d * h
            + self.k * (0.5 * h * h);
        let rhs = self.v * (2.0 * self.mass) + w * h - self.k * self.x * h;
        let Some(v_bar) = lhs.lu().solve(&rhs) else {
            return 0.0;
        };
        if !v_bar.iter().all(|v| v.is_finite()) {
            return 0.0;
        }
        let v_new = v_bar * 2.0 - self.v;
        self.a = (v_new - self.v) / h;
        self.v = v_new;
        self.x += v_bar * h;
        h * v_bar.dot(&(self.d * v_bar))
    }

    fn reset(&mut self) {
        self.x = SVector::zeros();
        self.v = SVector::zeros();
        self.a = SVector::zeros();
    }

    /// The offset, its rate and its acceleration (probe axes).
    pub fn state(&self) -> (SVector<f64, N>, SVector<f64, N>, SVector<f64, N>) {
        (self.x, self.v, self.a)
    }

    /// The stiffness in effect, N/m or N·m/rad.
    pub fn stiffness(&self) -> &SMatrix<f64, N, N> {
        &self.k
    }
}

/// The 5-D admittance and its energy tank.
#[derive(Debug, Clone)]
pub struct Compliance {
    cfg: ComplianceConfig,
    /// Probe `x`, `y`.
    pub linear: Block<2>,
    /// Rotation vector about probe `x`, `y`, `z`.
    pub angular: Block<3>,
    tank_j: f64,
    /// Whether the tank's guard is applied (always, outside tests of what it prevents).
    guard: bool,
    /// Whether a stiffness has been set (the first one is free: nothing is displaced yet).
    initialised: bool,
}

impl Compliance {
    pub fn new(cfg: &ComplianceConfig) -> Self {
        Self {
            cfg: *cfg,
            linear: Block::new(cfg.mass_kg),
            angular: Block::new(cfg.inertia_kg_m2),
            tank_j: cfg.tank_capacity_j,
            guard: true,
            initialised: false,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &ComplianceConfig {
        &self.cfg
    }

    /// For tests of what the tank prevents only: without the guard every stiffness change is
    /// taken whole.
    #[doc(hidden)]
    pub fn set_guard(&mut self, on: bool) {
        self.guard = on;
    }

    /// The tank's energy, J.
    pub fn tank_j(&self) -> f64 {
        self.tank_j
    }

    /// The storage `H` of both blocks, J.
    pub fn storage_j(&self) -> f64 {
        self.linear.storage_j() + self.angular.storage_j()
    }

    /// One period `h`: takes this tick's stiffness gains (`K = M · K^P`, the part of the change the
    /// tank can pay), then steps under the wrench `w` (`[f_x, f_y]` N, `[m_x, m_y, m_z]` N·m,
    /// probe axes, on the probe). Real-time.
    pub fn update(
        &mut self,
        gains: &TaskGains,
        force: &Vector2<f64>,
        moment: &Vector3<f64>,
        h: f64,
    ) {
        let k_lin: Matrix2<f64> = gains.ku_p.fixed_view::<2, 2>(0, 0) * self.cfg.mass_kg;
        let k_rot: Matrix3<f64> = gains.kr_p * self.cfg.inertia_kg_m2;
        self.take_stiffness(&k_lin, &k_rot);
        if !self.initialised {
            // No valid stiffness yet: no law to step (a mass alone would drift under the wrench).
            return;
        }
        let dissipated = self.linear.step(force, h) + self.angular.step(moment, h);
        self.tank_j = (self.tank_j + dissipated).min(self.cfg.tank_capacity_j);
    }

    /// Moves the stiffness toward `(k_lin, k_rot)` as far as the tank pays for.
    fn take_stiffness(&mut self, k_lin: &Matrix2<f64>, k_rot: &Matrix3<f64>) {
        let zeta = self.cfg.damping_ratio;
        if !self.initialised {
            let (l, r) = (
                coordinated2(k_lin, self.linear.mass, zeta),
                coordinated3(k_rot, self.angular.mass, zeta),
            );
            self.initialised = l.is_some() && r.is_some();
            if self.initialised {
                self.linear.set(l);
                self.angular.set(r);
            }
            return;
        }
        if *k_lin == self.linear.k && *k_rot == self.angular.k {
            return;
        }
        let cost = self.linear.stiffness_work(k_lin) + self.angular.stiffness_work(k_rot);
        if !cost.is_finite() {
            return;
        }
        let s = if !self.guard || cost <= self.tank_j {
            1.0
        } else {
            (self.tank_j / cost).clamp(0.0, 1.0)
        };
        let kl = self.linear.k + (k_lin - self.linear.k) * s;
        let kr = self.angular.k + (k_rot - self.angular.k) * s;
        let (l, r) = (
            coordinated2(&kl, self.linear.mass, zeta),
            coordinated3(&kr, self.angular.mass, zeta),
        );
        if l.is_some() && r.is_some() {
            self.linear.set(l);
            self.angular.set(r);
            self.tank_j = (self.tank_j - cost * s).clamp(0.0, self.cfg.tank_capacity_j);
        }
    }

    /// Back to no offset, the tank full (the safe state was left).
    pub fn reset(&mut self) {
        self.linear.reset();
        self.angular.reset();
        self.tank_j = self.cfg.tank_capacity_j;
    }
}

/// `(K, 2ζ√(m K))` for a stiffness `k` (symmetrised), or `None` if it is not finite, symmetric
/// positive semi-definite. `√` is the symmetric square root in closed form (no iteration): for
/// 2×2, `√A = (A + √det A · I) / √(tr A + 2√det A)`; for 3×3, from the eigenvalues `λ` (the
/// trigonometric solution of the characteristic cubic) and `μ = √λ`,
/// `√A = (p₁p₃ I + (p₁² − p₂) A − A²) / (p₁p₂ − p₃)` with `p` the elementary symmetric
/// polynomials of `μ`.
fn coordinated2(k: &Matrix2<f64>, mass: f64, zeta: f64) -> Option<(Matrix2<f64>, Matrix2<f64>)> {
    if !k.iter().all(|v| v.is_finite()) {
        return None;
    }
    let a = (k + k.transpose()) * 0.5;
    let (tr, det) = (a.trace(), a.determinant());
    let scale = 1e-12 * (1.0 + tr.abs());
    if tr < -scale || det < -scale * scale.max(tr.abs()) || a[(0, 0)] < -scale || a[(1, 1)] < -scale
    {
        return None;
    }
    let s = det.max(0.0).sqrt();
    let t = (tr + 2.0 * s).max(0.0).sqrt();
    let root = if t > 0.0 {
        (a + Matrix2::identity() * s) / t
    } else {
        Matrix2::zeros()
    };
    Some((a, root * (2.0 * zeta * mass.sqrt())))
}

/// See [`coordinated2`].
fn coordinated3(k: &Matrix3<f64>, mass: f64, zeta: f64) -> Option<(Matrix3<f64>, Matrix3<f64>)> {
    if !k.iter().all(|v| v.is_finite()) {
        return None;
    }
    let a = (k + k.transpose()) * 0.5;
    let l = symmetric_eigenvalues3(&a);
    let scale = 1e-9 * (1.0 + l[0].abs().max(l[2].abs()));
    if l.iter().any(|&x| x < -scale) {
        return None;
    }
    let mu = l.map(|x| x.max(0.0).sqrt());
    let p1 = mu[0] + mu[1] + mu[2];
    let p2 = mu[0] * mu[1] + mu[0] * mu[2] + mu[1] * mu[2];
    let p3 = mu[0] * mu[1] * mu[2];
    let den = p1 * p2 - p3;
    let root = if den > 1e-300 {
        (Matrix3::identity() * (p1 * p3) + a * (p1 * p1 - p2) - a * a) / den
    } else if p1 > 0.0 {
        // At most one non-zero eigenvalue: √A = A / √λ.
        a / p1
    } else {
        Matrix3::zeros()
    };
    Some((a, root * (2.0 * zeta * mass.sqrt())))
}

/// The eigenvalues of a symmetric 3×3 matrix, descending (the trigonometric solution of its
/// characteristic cubic).
fn symmetric_eigenvalues3(a: &Matrix3<f64>) -> [f64; 3] {
    let p1 = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    let q = a.trace() / 3.0;
    if p1 <= 1e-300 {
        let mut d = [a[(0, 0)], a[(1, 1)], a[(2, 2)]];
        d.sort_by(|x, y| y.total_cmp(x));
        return d;
    }
    let p2 = (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    let b = (a - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let e1 = q + 2.0 * p * phi.cos();
    let e3 = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
    [e1, 3.0 * q - e1 - e3, e3]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gains(kp: f64) -> TaskGains {
        TaskGains {
            ku_p: Matrix3::identity() * kp,
            ku_d: Matrix3::identity() * 60.0,
            kr_p: Matrix3::identity() * kp,
            kr_d: Matrix3::identity() * 60.0,
        }
    }

    #[test]
    fn the_damping_is_coordinated_with_the_stiffness() {
        let mut c = Compliance::new(&ComplianceConfig::default());
        c.update(&gains(900.0), &Vector2::zeros(), &Vector3::zeros(), 0.004);
        // K = 4 kg · 900 /s² = 3600 N/m; D = 2 · 1 · √(4 · 3600) = 240 N·s/m.
        assert!((c.linear.k[(0, 0)] - 3600.0).abs() < 1e-9);
        assert!((c.linear.d[(1, 1)] - 240.0).abs() < 1e-9, "{}", c.linear.d);
        // A full matrix: D² = 4 m K.
        let mut g = gains(900.0);
        g.kr_p = Matrix3::new(900.0, 200.0, 0.0, 200.0, 500.0, 50.0, 0.0, 50.0, 300.0);
        let mut c = Compliance::new(&ComplianceConfig::default());
        c.update(&g, &Vector2::zeros(), &Vector3::zeros(), 0.004);
        let d = c.angular.d;
        let want = c.angular.k * (4.0 * 0.01);
        assert!((d * d - want).norm() < 1e-9, "{}", d * d - want);
    }

    #[test]
    fn a_steady_force_displaces_by_force_over_stiffness() {
        let mut c = Compliance::new(&ComplianceConfig::default());
        for _ in 0..2000 {
            c.update(
                &gains(900.0),
                &Vector2::new(1.8, 0.0),
                &Vector3::new(0.0, 0.09, 0.0),
                0.004,
            );
        }
        let (x, ..) = c.linear.state();
        let (r, ..) = c.angular.state();
        assert!((x[0] - 1.8 / 3600.0).abs() < 1e-9, "{x}");
        assert!((r[1] - 0.09 / 9.0).abs() < 1e-9, "{r}");
    }

    #[test]
    fn bad_settings_are_refused_naming_the_field() {
        let bad = ComplianceConfig {
            damping_ratio: 0.0,
            ..ComplianceConfig::default()
        };
        let cfg = crate::controller::ControllerConfig {
            compliance: bad,
            ..Default::default()
        };
        let e = cfg.validate().expect_err("ζ = 0 is refused").to_string();
        assert!(e.contains("compliance.damping_ratio"), "{e}");
        let bad = ComplianceConfig {
            wrench_filter_hz: -1.0,
            ..ComplianceConfig::default()
        };
        assert_eq!(bad.check().unwrap_err().0, "compliance.wrench_filter_hz");
    }

    #[test]
    fn an_indefinite_or_non_finite_stiffness_is_refused_and_the_last_kept() {
        let mut c = Compliance::new(&ComplianceConfig::default());
        c.update(&gains(900.0), &Vector2::zeros(), &Vector3::zeros(), 0.004);
        let mut g = gains(900.0);
        g.kr_p[(2, 2)] = -50.0;
        c.update(&g, &Vector2::zeros(), &Vector3::zeros(), 0.004);
        assert_eq!(c.angular.k[(2, 2)], 9.0);
        g.kr_p[(2, 2)] = f64::NAN;
        c.update(&g, &Vector2::zeros(), &Vector3::zeros(), 0.004);
        assert_eq!(c.angular.k[(2, 2)], 9.0);
    }
}
