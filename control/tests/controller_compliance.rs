//! The servo compliance's passivity under adversarial stiffness schedules (`compliance.rs`).
//!
//! The storage `H = ½ vᵀMv + ½ xᵀKx` is computed here from the law's state and the stiffness it
//! took, the external work `W = Σ wᵀ(x⁺ − x)` from the wrench this test applied and the offsets it
//! read; the bound is `H_k ≤ H_0 + T_0 + W_k` at every tick (`T_0` the tank's start). The adversary
//! raises the stiffness 16-fold when the offset is far from zero (and lowers it near zero): a
//! parametric pump. Each case also runs with the tank's guard removed and checks that the bound
//! is then broken, so the test fails if the guard goes.

use control::controller::compliance::{Compliance, ComplianceConfig};
use control::controller::TaskGains;
use nalgebra::{Matrix3, Vector2, Vector3};

const H: f64 = 0.004;

fn cfg() -> ComplianceConfig {
    ComplianceConfig {
        // Light damping, so that the pump would win without the tank.
        damping_ratio: 0.05,
        ..ComplianceConfig::default()
    }
}

fn gains(k: f64) -> TaskGains {
    TaskGains {
        ku_p: Matrix3::identity() * k,
        ku_d: Matrix3::identity() * 60.0,
        kr_p: Matrix3::new(k, 0.1 * k, 0.0, 0.1 * k, 0.8 * k, 0.0, 0.0, 0.0, 0.6 * k),
        kr_d: Matrix3::identity() * 60.0,
    }
}

/// `½ m|v|² + ½ xᵀKx` of both blocks, from their state and stiffness.
fn storage(c: &Compliance, cfg: &ComplianceConfig) -> f64 {
    let (x, v, _) = c.linear.state();
    let (r, w, _) = c.angular.state();
    0.5 * cfg.mass_kg * v.norm_squared()
        + 0.5 * x.dot(&(c.linear.stiffness() * x))
        + 0.5 * cfg.inertia_kg_m2 * w.norm_squared()
        + 0.5 * r.dot(&(c.angular.stiffness() * r))
}

/// What a run showed: the largest `H_k − (H_0 + T_0 + W_k)`, the final storage and work.
#[derive(Debug)]
struct Ledger {
    worst_excess_j: f64,
    final_storage_j: f64,
    final_work_j: f64,
    bound_j: f64,
}

/// Runs `ticks` of the law under the adversary; `environment(x, rot, t)` gives the wrench on the
/// probe from the offsets.
fn run(
    guard: bool,
    ticks: usize,
    environment: impl Fn(&Vector2<f64>, &Vector3<f64>, f64) -> (Vector2<f64>, Vector3<f64>),
) -> Ledger {
    let cfg = cfg();
    let mut c = Compliance::new(&cfg);
    c.set_guard(guard);
    let (k_lo, k_hi) = (100.0, 1600.0);
    let mut k = k_lo;
    c.update(&gains(k), &Vector2::zeros(), &Vector3::zeros(), H);
    let h0 = storage(&c, &cfg);
    let t0 = c.tank_j();
    let mut work = 0.0;
    let mut worst = f64::NEG_INFINITY;
    // Scale of "far": the offset's running peak.
    let mut peak: f64 = 1e-6;
    for i in 0..ticks {
        let t = i as f64 * H;
        let (x, ..) = c.linear.state();
        let (r, ..) = c.angular.state();
        let size = x.norm().max(r.norm() * 0.05);
        peak = peak.max(size);
        // The pump: stiff when far out, soft near the middle.
        k = if size > 0.7 * peak {
            k_hi
        } else if size < 0.3 * peak {
            k_lo
        } else {
            k
        };
        let (f, m) = environment(&x, &r, t);
        c.update(&gains(k), &f, &m, H);
        let (x1, ..) = c.linear.state();
        let (r1, ..) = c.angular.state();
        work += f.dot(&(x1 - x)) + m.dot(&(r1 - r));
        let excess = storage(&c, &cfg) - (h0 + t0 + work);
        worst = worst.max(excess);
    }
    Ledger {
        worst_excess_j: worst,
        final_storage_j: storage(&c, &cfg),
        final_work_j: work,
        bound_j: h0 + t0 + work,
    }
}

/// A push of `f` N and `m` N·m for the first 0.2 s, then nothing: the free oscillation.
fn kicked(x: &Vector2<f64>, r: &Vector3<f64>, t: f64) -> (Vector2<f64>, Vector3<f64>) {
    let _ = (x, r);
    if t < 0.2 {
        (Vector2::new(3.0, -2.0), Vector3::new(0.05, -0.03, 0.02))
    } else {
        (Vector2::zeros(), Vector3::zeros())
    }
}

/// A steady push toward a stiff one-sided wall 1 mm out along `x` (and a rotational one at
/// 0.02 rad about `y`): the probe rattling against a contact.
fn against_a_wall(x: &Vector2<f64>, r: &Vector3<f64>, t: f64) -> (Vector2<f64>, Vector3<f64>) {
    let push = if t < 0.3 { 4.0 } else { 0.0 };
    let wall = |d: f64, k: f64| if d > 0.0 { -k * d } else { 0.0 };
    (
        Vector2::new(push + wall(x[0] - 1e-3, 2e4), 0.5 * push),
        Vector3::new(0.0, 0.1 * push + wall(r[1] - 0.02, 20.0), 0.0),
    )
}

/// The wrench on the probe from its offsets and the time.
type Environment = fn(&Vector2<f64>, &Vector3<f64>, f64) -> (Vector2<f64>, Vector3<f64>);

fn check(name: &str, env: Environment) {
    let guarded = run(true, 5000, env);
    let unguarded = run(false, 5000, env);
    eprintln!("{name}: guarded {guarded:?}");
    eprintln!("{name}: unguarded {unguarded:?}");
    // With the tank: never above the start's energy plus the work done, to rounding.
    assert!(
        guarded.worst_excess_j <= 1e-12,
        "{name}: storage exceeded the bound by {} J",
        guarded.worst_excess_j
    );
    assert!(guarded.final_storage_j <= guarded.bound_j + 1e-12);
    assert!(guarded.final_work_j.is_finite());
    // Without it, the same schedule pumps energy in: the test would see the guard go.
    assert!(
        unguarded.worst_excess_j > 10.0 * guarded.bound_j.abs().max(1e-3),
        "{name}: the unguarded law stayed within {} J of the bound: the adversary is too weak",
        unguarded.worst_excess_j
    );
}

#[test]
fn stiffness_pumping_cannot_inject_energy_in_a_free_oscillation() {
    check("free", kicked);
}

#[test]
fn stiffness_pumping_cannot_inject_energy_against_a_contact() {
    check("contact", against_a_wall);
}

#[test]
fn at_a_fixed_stiffness_a_step_changes_storage_by_the_work_less_the_dissipation() {
    let cfg = ComplianceConfig::default();
    let mut c = Compliance::new(&cfg);
    let g = gains(700.0);
    c.update(
        &g,
        &Vector2::new(2.0, 1.0),
        &Vector3::new(0.02, 0.0, -0.01),
        H,
    );
    for i in 0..500 {
        let f = Vector2::new((i as f64 * 0.03).sin() * 2.0, 1.0);
        let m = Vector3::new(0.0, (i as f64 * 0.05).cos() * 0.03, 0.01);
        let (x, v, _) = c.linear.state();
        let (r, w, _) = c.angular.state();
        let h_before = storage(&c, &cfg);
        c.update(&g, &f, &m, H);
        let (x1, v1, _) = c.linear.state();
        let (r1, w1, _) = c.angular.state();
        // Dissipation computed here: h v̄ᵀ D v̄ with D = 2ζ√(mK) for the diagonal K.
        let vb = (v + v1) * 0.5;
        let wb = (w + w1) * 0.5;
        let d_lin = 2.0 * cfg.damping_ratio * (cfg.mass_kg * cfg.mass_kg * 700.0).sqrt();
        let k_rot = g.kr_p * cfg.inertia_kg_m2;
        let eig = k_rot.symmetric_eigen();
        let root = eig.eigenvectors
            * Matrix3::from_diagonal(&eig.eigenvalues.map(f64::sqrt))
            * eig.eigenvectors.transpose();
        let d_rot = root * (2.0 * cfg.damping_ratio * cfg.inertia_kg_m2.sqrt());
        let dissipated = H * (d_lin * vb.norm_squared() + wb.dot(&(d_rot * wb)));
        let work = f.dot(&(x1 - x)) + m.dot(&(r1 - r));
        let change = storage(&c, &cfg) - h_before;
        assert!(
            (change - (work - dissipated)).abs() < 1e-12 * (1.0 + h_before),
            "tick {i}: ΔH {change} vs W − dissipation {}",
            work - dissipated
        );
    }
}
