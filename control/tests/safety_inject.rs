//! Issue 10: faults injected into shortened scans on the simulator, each survived: the loop
//! detects it, goes to its safe state (force ramped down or dropped at once, probe backed off along
//! its axis) and the scan ends faulted or aborted — or, for a patient's movement, goes on.

use control::controller::Fault;
use control::experiments::scan::{self, ScanOutcome, ScanSetup};
use control::hardware::Actuation;
use control::inject::{InjectKind, Injection};
use control::model::RobotModel;
use control::phantom::Phantom;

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

/// Torque actuation: the back jumping 10 mm at the probe ends, as every fault must, with the force
/// at zero and the probe off the skin — the skin where the jump left it, 10 mm nearer than
/// `retract_mm`'s reference. The safe state's torque feed-forward is the disturbance observer's
/// slow estimate: the fast one, frozen at the force-cap fault, still held the contact the FT300
/// had not reported yet, and kept the probe pressing 8.6 N, 9 mm out (1 mm into the moved back),
/// 685 ms above f_cap.
#[test]
fn torque_a_surface_jump_ends_with_the_probe_off_the_moved_back() {
    for t in ["2", "2.003"] {
        let mut setup = ScanSetup::new(Actuation::Torque);
        setup.length_m = Some(0.03);
        setup.injections = vec![format!("surface-jump@{t}:10").parse().expect("injection")];
        let out = scan::run(&model(), &phantom(), setup).expect("scan runs");
        let ev = &out.injections[0];
        let fin = &out.final_state;
        eprintln!(
            "torque surface-jump@{t}:10: {} peak {:.2} N, {:.1} ms above f_cap; final {:?} N, {:?} mm",
            ev.outcome, ev.peak_force_n, ev.above_cap_ms, fin.force_true_n, fin.retract_mm
        );
        assert_eq!(ev.outcome, "faulted", "{}", out.end);
        let force = fin.force_true_n.expect("the simulator's truth");
        assert!(force < 0.5, "still pressing {force:.2} N at the end");
        let off_moved_skin_mm = fin.retract_mm.expect("a pose") - 10.0;
        assert!(
            off_moved_skin_mm > 5.0,
            "the probe ends {off_moved_skin_mm:.2} mm off the moved back"
        );
        assert!(
            ev.above_cap_ms < 200.0,
            "{} ms above f_cap",
            ev.above_cap_ms
        );
    }
}

/// Issue 10's target for a 10 mm jump within 50 ms is a peak true force below f_cap + 3 = 23 N.
/// It is NOT met, and cannot be on this plant: the simulated back (4 N/mm, Hunt–Crossley damping
/// 20 s/m) coming at the probe at up to 0.3 m/s presses 28 N after 4 ms and 48 N after 8 ms on a
/// probe that has not moved, before the FT300's next 10 ms sample can tell the loop anything. The
/// peak measured is 86–108 N depending on where the jump falls between samples (109–114 N with the
/// yield reflex off), with the joints held to the xArm's 20 rad/s² (issue 20, requirement 7: the
/// reflex asks 43–98 rad/s², which was 64–92 N with targets the arm could not have followed).
/// What the test holds the loop to: the force cap faults the scan, the reflex does not raise the
/// peak, and the safe state never moves the probe toward the patient — it follows the
/// arm out if the arm is already farther out than the back-off — and backs off at least 15 mm.
#[test]
fn the_back_jumping_10_mm_toward_the_probe_faults_cleanly_and_is_never_pushed_into() {
    for t in ["2", "2.003", "2.006", "3.1"] {
        let out = jump_scan(t, true);
        let ev = &out.injections[0];
        let stiff = jump_scan(t, false).peak_force_n;
        eprintln!(
            "surface-jump@{t}:10: {} peak {:.2} N (reflex off {stiff:.2} N) faults {:?}",
            ev.outcome, ev.peak_force_n, out.faults
        );
        assert_eq!(ev.kind, InjectKind::SurfaceJump);
        // Issue 20 (requirement 7): the reflex's give-way asks the joints for more than the
        // xArm's 20 rad/s² (43–98 rad/s² measured). Its accelerations are scaled down to the
        // limit (a fault only if that lasted 0.1 s): it still gives way, as fast as the arm may,
        // until the force cap faults (86–108 N peaks against 109–114 N with the reflex off; a
        // fault at the first saturated tick instead gave 107–110 N). It must not raise the peak.
        assert!(
            ev.peak_force_n <= stiff + 0.5,
            "the reflex raised the peak: {:.2} N vs {stiff:.2} N",
            ev.peak_force_n
        );
        assert_eq!(ev.outcome, "faulted", "{}", out.end);
        assert!(
            matches!(
                ev.fault,
                Some(Fault::ForceLimit { .. } | Fault::JointAccel { .. })
            ),
            "{:?}",
            ev.fault
        );
        // From the fault on, the probe only ever goes out of the back along its axis (into the
        // back is +x on the shipped phantoms' placement, the probe's z): its targets never do, and
        // the arm's own servo settles within 0.5 mm (0.21 mm measured).
        let t_fault = ev.t_s + ev.reaction_ms.unwrap_or(0.0) / 1e3;
        let after: Vec<_> = out.rows.iter().filter(|r| r.t >= t_fault).collect();
        let (mut outermost, mut back_in) = (f64::INFINITY, 0.0f64);
        for r in &after {
            back_in = back_in.max(r.position.x - outermost);
            outermost = outermost.min(r.position.x);
        }
        eprintln!(
            "  largest move back toward the patient {:.3} mm",
            back_in * 1e3
        );
        assert!(
            back_in <= 5e-4,
            "moved {:.2} mm back toward the patient",
            back_in * 1e3
        );
        let (first, last) = (after[0], after[after.len() - 1]);
        assert!(
            first.position.x - last.position.x >= 0.015,
            "backed off only {:.1} mm",
            (first.position.x - last.position.x) * 1e3
        );
        assert!(
            last.force_true_n < 0.5,
            "still pressing {:.2} N",
            last.force_true_n
        );
        // Once the yield's own speed is spent, the back-off is at most 50 mm/s.
        for w in after.windows(2).filter(|w| w[0].t >= t_fault + 0.1) {
            let v = (w[1].position - w[0].position).norm() / (w[1].t - w[0].t).max(1e-6);
            assert!(v <= 0.050, "probe moved at {:.1} mm/s", v * 1e3);
        }
    }
}

#[test]
fn an_injection_after_the_scan_is_not_reached() {
    let out = scan_with("abort@600");
    assert_eq!(out.injections[0].outcome, "not reached");
    assert!(out.completed);
}

/// Requirement 7, sensor zeroed: a sensor whose readings spread 2 N while the probe is still in the
/// air (a failing sensor, or something touching the probe) cannot be zeroed, and the scan faults
/// before the probe touches the back, saying why.
#[test]
fn a_sensor_that_cannot_be_zeroed_stops_the_scan_before_contact() {
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.length_m = Some(0.03);
    setup.sim.ft300.force_noise_n = 2.0;
    let out = scan::run(&model(), &phantom(), setup).expect("scan runs");
    eprintln!(
        "{} {:?} peak {:.2} N",
        out.end, out.faults, out.peak_force_n
    );
    assert_eq!(out.end, "faulted");
    match out.faults.first() {
        Some(Fault::ZeroFailed {
            samples,
            force_std_n,
        }) => {
            assert!(*samples >= 25, "{samples} samples");
            assert!(*force_std_n > 1.5 && *force_std_n < 2.5, "{force_std_n} N");
        }
        other => panic!("expected a zeroing fault, got {other:?}"),
    }
    assert!(
        out.peak_force_n < 0.5,
        "touched the back: {:.2} N",
        out.peak_force_n
    );
}

/// Requirement 7, calibration loaded: without a probe calibration a scan refuses to start.
#[test]
fn a_scan_without_a_probe_calibration_is_refused() {
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.probe_calibration = None;
    let Err(e) = scan::run(&model(), &phantom(), setup) else {
        panic!("a scan without a calibration ran");
    };
    assert!(e.to_string().contains("no probe calibration"), "{e}");
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.probe_calibration = Some(control::recon::ProbeCalibration {
        u_axis_m_per_px: [0.0; 3],
        ..Default::default()
    });
    let Err(e) = scan::run(&model(), &phantom(), setup) else {
        panic!("a scan with an invalid calibration ran");
    };
    assert!(e.to_string().contains("not valid"), "{e}");
}

/// Requirement 5, the probe never leaves the back region: a detector locked onto a wrong structure
/// (it reports the spinous process 15 mm to the side, confidently, from then on) makes guidance
/// steer the probe sideways at its speed limit; the loop's back-region check faults the scan as the
/// probe passes 60 mm across the spine's axis, and the probe backs off there.
#[test]
fn a_stuck_detector_cannot_steer_the_probe_off_the_back() {
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.length_m = Some(0.08);
    setup.injections = vec!["detector-stuck@1:15".parse().expect("injection")];
    let out = scan::run(&model(), &phantom(), setup).expect("scan runs");
    let ev = &out.injections[0];
    eprintln!(
        "detector-stuck@1:15: {} after {:?} ms, fault {:?}",
        ev.outcome, ev.reaction_ms, ev.fault
    );
    assert_eq!(ev.outcome, "faulted");
    match ev.fault {
        Some(Fault::OffBack { lateral_m, .. }) => {
            assert!(
                lateral_m.abs() >= 0.060 && lateral_m.abs() < 0.0605,
                "{lateral_m}"
            )
        }
        other => panic!("expected off_back, got {other:?}"),
    }
    // It took the drift (6 mm/s at most) several seconds to get there.
    assert!(ev.reaction_ms.expect("reaction") > 5000.0);
    // Across the axis while touching the back (backing off along the tilted probe axis, the probe
    // in the air moves a few mm farther across).
    let widest = out
        .rows
        .iter()
        .filter(|r| r.force_true_n > 0.2)
        .map(|r| r.probe_r_m.abs())
        .fold(0.0, f64::max);
    // The check trips at 60 mm; the true probe, and the back-off along the tilted axis while the
    // force ramps down, add 0.6 mm.
    assert!(
        widest < 0.062,
        "the probe went {:.1} mm across",
        widest * 1e3
    );
    assert!(
        widest > 0.055,
        "the probe went only {:.1} mm across",
        widest * 1e3
    );
    let t_fault = ev.t_s + ev.reaction_ms.unwrap_or(0.0) / 1e3;
    assert_backed_off(&out, t_fault);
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
    scan::run(&model(), &phantom(), setup).expect("scan runs")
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
