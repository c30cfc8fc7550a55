//! Closed-loop scans on the simulator: the guidance keeps the probe over the spinous-process line by
//! what the detector sees, under force control (issue #5's targets on shortened scans).

use control::experiments::scan::{self, ScanSetup};
use control::hardware::Actuation;
use control::model::RobotModel;
use control::phantom::Phantom;

fn model() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("urdf")
}

fn phantom(name: &str) -> Phantom {
    Phantom::from_file(format!(
        "{}/../config/phantoms/{name}.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .expect("phantom")
}

#[test]
fn a_shortened_scan_on_a_curved_phantom_meets_the_targets() {
    let mut setup = ScanSetup::new(Actuation::Servo);
    // From L5 half way up, into the right thoracic curve (apex T8) where the line bends.
    setup.length_m = Some(0.20);
    let out = scan::run(&model(), &phantom("right-thoracic-25"), setup).expect("scan runs");
    assert!(out.completed, "the scan did not reach its length");
    assert!(out.faults.is_empty(), "faults: {:?}", out.faults);
    assert!(
        out.force.rms <= 0.3 && out.force.max_abs <= 1.0,
        "force {:?}",
        out.force
    );
    assert!(
        out.lateral_mm.rms <= 1.5 && out.lateral_mm.max_abs <= 4.0,
        "lateral {:?}",
        out.lateral_mm
    );
    assert!(out.frames.len() > 300, "{} frames", out.frames.len());
    stiffness_converged_before_the_sweep(&out, "right-thoracic-25");
}

/// The controller's own estimate of the back's stiffness (never told it) is within 20 % of the
/// true local stiffness when the sweep starts: the plant's contact stiffness along the probe axis
/// there (the face's points in contact on the phantom's material; the truth only in the check).
fn stiffness_converged_before_the_sweep(out: &scan::ScanOutcome, tag: &str) {
    let s = &out.stiffness;
    let (est, truth) = (s.estimate_start_n_per_m, s.true_start_n_per_m);
    eprintln!(
        "{tag}: stiffness estimate at the sweep's start {est:.0} N/m, true contact {truth:.0}, \
         material {:.0}; over the sweep median error {:.1} %, max {:.1} %",
        s.material_start_n_per_m, s.error_median_pct, s.error_max_pct
    );
    assert!(
        truth > 0.0 && (est - truth).abs() <= 0.2 * truth,
        "{tag}: stiffness estimate {est:.0} N/m at the sweep's start, true {truth:.0}"
    );
}

/// The force target holds on a back half and twice as stiff as the default (the controller
/// estimating the stiffness, not told it), and the estimate converges on both.
#[test]
fn scans_on_half_and_twice_the_stiffness_meet_the_force_target() {
    for scale in [0.5, 2.0] {
        let mut ph = phantom("straight");
        ph.scale_stiffness(scale);
        let mut setup = ScanSetup::new(Actuation::Servo);
        setup.length_m = Some(0.02);
        let out = scan::run(&model(), &ph, setup).expect("scan runs");
        let tag = format!("straight ×{scale}");
        assert!(
            out.completed && out.faults.is_empty(),
            "{tag}: {:?}",
            out.faults
        );
        assert!(
            out.force.rms <= 0.3 && out.force.max_abs <= 1.0,
            "{tag}: force {:?}",
            out.force
        );
        stiffness_converged_before_the_sweep(&out, &tag);
    }
}

#[test]
fn the_probe_recovers_from_a_10_mm_start_offset() {
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.start_lateral_m = 0.010;
    setup.length_m = Some(0.05);
    let out = scan::run(&model(), &phantom("straight"), setup).expect("scan runs");
    assert!(out.completed && out.faults.is_empty());
    // The settle phase centres the probe before the sweep; the last 4 s are within 1.5 mm.
    let tail: Vec<f64> = out
        .rows
        .iter()
        .rev()
        .take(200)
        .map(|r| r.lateral_error_m.abs())
        .collect();
    let worst = tail.iter().copied().fold(0.0, f64::max);
    assert!(worst < 0.0015, "lateral error {worst} m at the end");
    assert!(
        out.lateral_mm.max_abs <= 4.0,
        "lateral {:?}",
        out.lateral_mm
    );
}

#[test]
fn the_guidance_holds_through_intervertebral_gaps() {
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.length_m = Some(0.06);
    let out = scan::run(&model(), &phantom("straight"), setup).expect("scan runs");
    let gaps = out.rows.iter().filter(|r| !r.locked).count();
    assert!(gaps > 50, "the scan crossed no gap ({gaps} rows unlocked)");
    // Over the gaps the probe stays over the (straight) line.
    let worst_in_gaps = out
        .rows
        .iter()
        .filter(|r| !r.locked)
        .map(|r| r.lateral_error_m.abs())
        .fold(0.0, f64::max);
    assert!(
        worst_in_gaps < 0.002,
        "{worst_in_gaps} m off the line in a gap"
    );
}

#[test]
fn an_unreachable_or_oversized_scan_is_refused_before_anything_moves() {
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.length_m = Some(0.5);
    let err = scan::run(&model(), &phantom("straight"), setup)
        .err()
        .expect("refused");
    assert!(err.to_string().contains("does not fit"), "{err}");
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.force_n = Some(25.0);
    let err = scan::run(&model(), &phantom("straight"), setup)
        .err()
        .expect("refused");
    assert!(err.to_string().contains("outside [3, 20] N"), "{err}");
}

/// Without a given force the scan takes its setpoint from the phantom's BMI by the configured
/// policy (the `[server.force_policy]` table the server reads too), not from a built-in table.
#[test]
fn the_setpoint_comes_from_the_configured_bmi_policy() {
    let straight = phantom("straight");
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.length_m = Some(0.005);
    setup.force_policy = control::guidance::ForcePolicy {
        bmi_below: vec![straight.bmi() + 1.0],
        force_n: vec![13.0, 4.0],
        ..Default::default()
    };
    let out = scan::run(&model(), &straight, setup).expect("scan runs");
    assert_eq!(out.force_setpoint_n, 13.0);
    assert_ne!(
        control::guidance::ForcePolicy::default().force_for_bmi(straight.bmi()),
        13.0
    );
}
