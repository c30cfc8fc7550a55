//! The board experiment (the paper's simulation, on the embedded simulator) against the issue's
//! targets, for seeds 1..=5, both force references and both actuations:
//! - torque actuation: true-force error rms ≤ 0.05 N, max ≤ 0.3 N;
//! - servo actuation: true-force error rms ≤ 0.25 N, max ≤ 0.8 N;
//! - both: position rms ≤ 1 mm, orientation ≤ 1°, no QP failure, the stroke completed;
//! - the controller is not told the board's stiffness: its online estimate is within 20 % of the
//!   plant's at the stroke's start and end, and every target holds at 0.5× and 2× the board's
//!   default stiffness (seed 1).

use control::experiments::board::{run, BoardOutcome, BoardSetup, ForceProfile};
use control::hardware::Actuation;
use control::model::RobotModel;
use control::rt::Speed;

fn model() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("config/robots/xarm6.urdf loads")
}

fn run_one(
    model: &RobotModel,
    profile: ForceProfile,
    actuation: Actuation,
    seed: u64,
    stiffness_n_per_m: f64,
) -> BoardOutcome {
    let mut setup = BoardSetup::new(profile, actuation);
    setup.seed = seed;
    setup.board_stiffness_n_per_m = stiffness_n_per_m;
    setup.speed = Speed::Max;
    run(model, setup).expect("the board run starts")
}

/// `x ≤ limit`, and false for NaN.
fn within(x: f64, limit: f64) -> bool {
    x <= limit
}

/// Runs every seed and reference for one actuation and checks all targets, reporting every
/// violation at once (with the figures) rather than the first.
fn check_actuation(actuation: Actuation, force_rms_max: f64, force_abs_max: f64) {
    check_runs(actuation, force_rms_max, force_abs_max, 1..=5, &[1.0]);
}

/// The board's default stiffness in the plant, N/m (the rigid board's 20 N/mm).
const BOARD_N_PER_M: f64 = 20_000.0;

fn check_runs(
    actuation: Actuation,
    force_rms_max: f64,
    force_abs_max: f64,
    seeds: std::ops::RangeInclusive<u64>,
    scales: &[f64],
) {
    let model = model();
    let mut failures = Vec::new();
    for &scale in scales {
        for profile in [ForceProfile::Sine, ForceProfile::Step] {
            for seed in seeds.clone() {
                let k_true = scale * BOARD_N_PER_M;
                let o = run_one(&model, profile, actuation, seed, k_true);
                let tag = format!("{actuation:?} {profile:?} seed {seed} stiffness ×{scale}");
                // The truth only in the check.
                let first = o.rows.first().map_or(0.0, |r| r.stiffness_estimate_n_per_m);
                let last = o.rows.last().map_or(0.0, |r| r.stiffness_estimate_n_per_m);
                eprintln!(
                    "{tag}: stiffness estimate at start {:.0}, end {:.0} N/m (true {k_true:.0})",
                    first, last
                );
                eprintln!(
                "{tag}: force rms {:.4} max {:.4} N, position rms {:.4} mm, orientation max {:.4}°, \
                 qp failures {}, faults {:?}, completed {}, rows {}",
                o.force_true.rms,
                o.force_true.max_abs,
                o.position_mm.rms,
                o.orientation_max_deg,
                o.qp_failures,
                o.faults,
                o.completed,
                o.rows.len()
            );
                let mut fail = |what: String| failures.push(format!("{tag}: {what}"));
                for (when, k) in [("start", first), ("end", last)] {
                    if !within((k - k_true).abs(), 0.2 * k_true) {
                        fail(format!(
                        "stiffness estimate at the stroke's {when} {k:.0} N/m, true {k_true:.0}"
                    ));
                    }
                }
                if !o.completed {
                    fail("the stroke did not complete".into());
                }
                if o.qp_failures != 0 || !o.faults.is_empty() {
                    fail(format!(
                        "{} QP failures, faults {:?}",
                        o.qp_failures, o.faults
                    ));
                }
                // A completed stroke has (almost) one row per tick of its 6 s.
                let expected_rows = (6.0 / actuation.period_s()) as usize;
                if o.rows.len() + 2 < expected_rows {
                    fail(format!(
                        "only {} telemetry rows of {expected_rows}",
                        o.rows.len()
                    ));
                }
                if !within(o.force_true.rms, force_rms_max) {
                    fail(format!(
                        "force rms {:.4} N > {force_rms_max}",
                        o.force_true.rms
                    ));
                }
                if !within(o.force_true.max_abs, force_abs_max) {
                    fail(format!(
                        "force max {:.4} N > {force_abs_max}",
                        o.force_true.max_abs
                    ));
                }
                if !within(o.position_mm.rms, 1.0) {
                    fail(format!("position rms {:.4} mm > 1", o.position_mm.rms));
                }
                if !within(o.orientation_max_deg, 1.0) {
                    fail(format!("orientation max {:.4}° > 1", o.orientation_max_deg));
                }
                // The telemetry itself must be sane: the reference is the paper's, the probe on the board.
                let f_ref_ok = o.rows.iter().all(|r| {
                    let (f, _) = profile.at(r.t);
                    (r.force_ref_n - f).abs() < 1e-9 && r.force_true_n.is_finite()
                });
                if !f_ref_ok {
                    fail("the telemetry's force reference is not the profile's".into());
                }
            }
        }
    }
    assert!(
        failures.is_empty(),
        "targets missed:\n{}",
        failures.join("\n")
    );
}

#[test]
fn torque_actuation_meets_the_targets() {
    check_actuation(Actuation::Torque, 0.05, 0.3);
}

#[test]
fn servo_actuation_meets_the_targets() {
    check_actuation(Actuation::Servo, 0.25, 0.8);
}

#[test]
fn torque_actuation_meets_the_targets_at_half_and_twice_the_stiffness() {
    check_runs(Actuation::Torque, 0.05, 0.3, 1..=1, &[0.5, 2.0]);
}

#[test]
fn servo_actuation_meets_the_targets_at_half_and_twice_the_stiffness() {
    check_runs(Actuation::Servo, 0.25, 0.8, 1..=1, &[0.5, 2.0]);
}
