//! Issue 10: faults injected into shortened scans on the simulator, each survived: the loop
//! detects it, goes to its safe state (force ramped down or dropped at once, probe backed off along
//! its axis) and the scan ends faulted or aborted — or, for a patient's movement, goes on.

use control::controller::Fault;
use control::experiments::scan::{self, ScanOutcome, ScanSetup};
use control::hardware::Actuation;
use control::inject::{InjectKind, Injection};
use control::model::RobotModel;
use control::phantom::{Phantom, PhantomSpec};

fn model() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("urdf")
}

fn phantom() -> Phantom {
    Phantom::from_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/phantoms/straight.toml"
    ))
    .expect("phantom")
}

/// A 30 mm scan with `spec` injected.
fn scan_with(spec: &str) -> ScanOutcome {
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.length_m = Some(0.03);
    setup.injections = vec![spec.parse::<Injection>().expect("injection")];
    scan::run(&model(), &phantom(), setup).expect("scan runs")
}

/// The probe backed off after the fault: the last sweep row is at least 15 mm from where the probe
/// was when the fault came, and no two rows (20 ms apart) are more than 50 mm/s apart.
fn assert_backed_off(out: &ScanOutcome, t_fault: f64) {
    let at = out
        .rows
        .iter()
        .find(|r| r.t >= t_fault)
        .expect("a row after the fault");
    let last = out.rows.last().expect("rows");
    let moved = (last.position - at.position).norm();
    assert!(moved >= 0.015, "backed off only {:.1} mm", moved * 1e3);
    for w in out.rows.windows(2) {
        let v = (w[1].position - w[0].position).norm() / (w[1].t - w[0].t).max(1e-6);
        assert!(v <= 0.050, "probe moved at {:.1} mm/s", v * 1e3);
    }
    assert!(
        last.force_true_n < 0.5,
        "still pressing {:.2} N",
        last.force_true_n
    );
}

fn check(spec: &str, outcome: &str, reaction_ms: (f64, f64), fault: fn(&Fault) -> bool) {
    let out = scan_with(spec);
    assert_eq!(out.injections.len(), 1);
    let ev = &out.injections[0];
    eprintln!(
        "{spec}: outcome {} reaction {:?} ms peak {:.2} N fault {:?} (scan {})",
        ev.outcome, ev.reaction_ms, out.peak_force_n, ev.fault, out.end
    );
    assert_eq!(ev.outcome, outcome, "{spec}: {ev:?}");
    let r = ev.reaction_ms.expect("a reaction");
    assert!(
        (reaction_ms.0..=reaction_ms.1).contains(&r),
        "{spec}: reaction {r} ms outside {reaction_ms:?}"
    );
    let f = ev.fault.expect("a fault");
    assert!(fault(&f), "{spec}: fault {f:?}");
    assert!(!out.completed);
    assert!(
        out.peak_force_n < 20.0,
        "{spec}: peak {:.2} N",
        out.peak_force_n
    );
    assert_backed_off(&out, ev.t_s + r / 1e3);
}

#[test]
fn a_silent_sensor_faults_after_30_ms() {
    // 100 Hz samples: the watchdog sees the silence at the first tick past 30 ms.
    // The silence counts from the last sample, up to 10 ms before the onset.
    check(
        "ft-silent@2:200",
        "faulted",
        (20.0, 45.0),
        |f| matches!(f, Fault::SensorSilent { ms } if *ms > 30.0),
    );
}

#[test]
fn a_burst_of_crc_errors_through_the_stream_decoder_faults() {
    check("ft-crc-burst@2:8", "faulted", (20.0, 60.0), |f| {
        matches!(f, Fault::SensorSilent { .. })
    });
}

#[test]
fn a_burst_shorter_than_the_timeout_is_survived() {
    // Two bad frames are 20 ms without a sample: under the 30 ms limit, and the decoder resyncs.
    let out = scan_with("ft-crc-burst@2:2");
    let ev = &out.injections[0];
    assert_eq!(ev.outcome, "survived", "{ev:?}");
    assert!(out.completed && out.faults.is_empty(), "{:?}", out.faults);
}

#[test]
fn a_saturated_sensor_faults_at_its_next_sample() {
    check(
        "ft-saturate@2",
        "faulted",
        (0.0, 12.0),
        |f| matches!(f, Fault::SensorSaturated { value, .. } if value.abs() > 300.0),
    );
}

#[test]
fn a_nan_reading_faults_at_once() {
    check("ft-nan@2", "faulted", (0.0, 12.0), |f| {
        matches!(f, Fault::NonFiniteMeasurement)
    });
}

#[test]
fn a_stale_arm_report_faults_after_30_ms() {
    check("arm-report-stale@2:100", "faulted", (20.0, 45.0), |f| {
        matches!(f, Fault::ArmStale { .. })
    });
}

#[test]
fn an_arm_error_code_stops_the_scan() {
    check("arm-error@2:31", "faulted", (0.0, 8.0), |f| {
        matches!(f, Fault::External { code: 31 })
    });
}

#[test]
fn an_infeasible_qp_holds_and_backs_off() {
    check("qp-infeasible@2", "faulted", (0.0, 8.0), |f| {
        matches!(f, Fault::QpFailed { .. })
    });
}

#[test]
fn an_abort_backs_off_within_10_ms() {
    check("abort@2", "aborted", (0.0, 10.0), |f| {
        matches!(f, Fault::External { code: 0xAB })
    });
}

#[test]
fn a_lost_heartbeat_backs_off_within_10_ms_of_the_timeout() {
    check(
        "heartbeat-loss@2",
        "faulted",
        (0.0, 10.0),
        |f| matches!(f, Fault::Heartbeat { ms } if *ms > 2000.0),
    );
}

/// A 30 mm scan with the back jumping 10 mm toward the probe within 50 ms, `t` s into the sweep;
/// `yield_reflex: false` switches the servo admittance's yield reflex off.
fn jump_scan(t: &str, yield_reflex: bool) -> ScanOutcome {
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.length_m = Some(0.03);
    if !yield_reflex {
        setup.controller.admittance.yield_margin_n = 1e3;
    }
    setup.injections = vec![format!("surface-jump@{t}:10").parse().expect("injection")];
    scan::run(&model(), &phantom(), setup).expect("scan runs")
}

/// Issue 20, requirement 8: the 1.5 N/mm, 12 mm compliant holder of `[tool.holder]`, for the plant
/// and the controller alike (as the configuration file's loaders set them), at `force_n`.
fn holder_jump_scan(t: &str, force_n: f64) -> ScanOutcome {
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.length_m = Some(0.03);
    setup.force_n = Some(force_n);
    let holder = Some(control::tool::HolderConfig {
        stiffness_n_per_mm: 1.5,
        travel_mm: 12.0,
    });
    setup.sim.holder = holder;
    setup.controller.holder = holder;
    setup.injections = vec![format!("surface-jump@{t}:10").parse().expect("injection")];
    scan::run(&model(), &four_n_per_mm_back(), setup).expect("scan runs")
}

/// The straight phantom with a uniform 4 N/mm back (its file's BMI default, without the profile
/// along the spine and across patients): the travel budget below is worked out for it. A stiffer
/// back puts more of the jump into the spring (k / (k + k_h)); from about 4.3 N/mm on, 7 N of
/// preload plus that share exceed the 12 mm travel and the slide reaches its stop.
fn four_n_per_mm_back() -> Phantom {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/phantoms/straight.toml"
    ))
    .expect("phantom file");
    let mut spec = PhantomSpec::from_toml_str(&text, "straight.toml").expect("phantom spec");
    spec.tissue_stiffness_n_per_mm = Some(4.0);
    Phantom::from_spec(spec, "straight.toml").expect("phantom")
}

/// With the compliant holder, the back jumping 10 mm toward the probe within 50 ms peaks at or
/// below f_cap + 3 = 23 N true force, wherever the jump falls between the FT300's samples, as long
/// as the slide does not reach its stop. In series with the 4 N/mm back the spring takes
/// 4 / (4 + 1.5) of the jump, 7.3 mm, on top of its preload `f / k_h`: at 7 N (4.7 mm) that fits
/// the 12 mm travel even with the arm standing still (peak 7 + 10 × 1.09 = 17.9 N at most).
#[test]
fn with_a_compliant_holder_a_10_mm_jump_peaks_at_or_below_23_n() {
    for t in ["2", "2.003", "2.006", "3.1"] {
        let out = holder_jump_scan(t, 7.0);
        let ev = &out.injections[0];
        eprintln!(
            "holder, 7 N, surface-jump@{t}:10: {} peak {:.2} N above f_cap {:.1} ms faults {:?}",
            ev.outcome, ev.peak_force_n, ev.above_cap_ms, out.faults
        );
        assert_eq!(ev.kind, InjectKind::SurfaceJump);
        assert!(
            ev.peak_force_n <= 23.0,
            "holder: peak {:.2} N",
            ev.peak_force_n
        );
        assert_eq!(ev.above_cap_ms, 0.0);
    }
}

/// At 10 N (the straight phantom's BMI) the preload is 6.7 mm and 6.7 + 7.3 = 13.9 mm exceeds the
/// travel: the slide reaches its stop about 30 ms into the jump, before the arm (which learns of the
/// jump from the FT300's first sample 2 N above the reference, 14–24 ms in, and follows with its
/// 4 ms latency and 16 Hz servo) has backed off the 2.7 mm that would avoid it; the back then meets
/// a rigid tool at up to 0.3 m/s. 23 N is out of reach there; the holder still lowers the peak
/// and the time above f_cap against the rigid tool at every phase.
#[test]
fn at_10_n_the_holder_bottoms_but_still_lowers_the_peak_and_the_time_above_the_cap() {
    for t in ["2", "2.003"] {
        let soft = holder_jump_scan(t, 10.0);
        let rigid = jump_scan(t, true);
        let (s, r) = (&soft.injections[0], &rigid.injections[0]);
        eprintln!(
            "surface-jump@{t}:10 at 10 N: holder peak {:.2} N, {:.1} ms above f_cap; rigid {:.2} N, {:.1} ms",
            s.peak_force_n, s.above_cap_ms, r.peak_force_n, r.above_cap_ms
        );
        assert!(s.peak_force_n < r.peak_force_n);
        assert!(s.above_cap_ms < r.above_cap_ms);
    }
}

/// Without the holder, each jump's event reports how long the pressing force stayed above f_cap
/// (issue 20's target: at most 60 ms; the figures are printed, see the README).
#[test]
fn each_jump_reports_its_time_above_the_force_cap() {
    for t in ["2", "2.006"] {
        let out = jump_scan(t, true);
        let ev = &out.injections[0];
        eprintln!(
            "rigid, surface-jump@{t}:10: peak {:.2} N above f_cap {:.1} ms",
            ev.peak_force_n, ev.above_cap_ms
        );
        // The peak is far above f_cap = 20 N, so some time above it was seen, and it ended.
        assert!(ev.peak_force_n > 20.0);
        assert!(
            ev.above_cap_ms > 0.0 && ev.above_cap_ms < 1000.0,
            "{} ms",
            ev.above_cap_ms
        );
        // The rows (every 20 ms) above the cap after the onset fit in that time, give or take a
        // row at each end.
        let above_rows = out
            .rows
            .iter()
            .filter(|r| r.t >= ev.t_s && r.force_true_n > 20.0)
            .count() as f64;
        assert!(
            (above_rows - 2.0) * 20.0 <= ev.above_cap_ms,
            "{above_rows} rows above the cap, {} ms",
            ev.above_cap_ms
        );
    }
}
