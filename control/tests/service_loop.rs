//! The robot service end to end on the embedded simulator at a simulated clock: a scan started
//! through the handle transits, touches, sweeps and lifts; telemetry and frames come out; an abort
//! is acknowledged and ends the scan in the safe state; bad requests and a second scan are refused.

use control::controller::Fault;
use control::hardware::Actuation;
use control::model::RobotModel;
use control::phantom::Phantom;
use control::rt::Speed;
use control::service::{
    Activity, CommandError, DemoEnd, DemoRequest, DemoResult, RobotService, ScanEnd, ScanRequest,
    ScanResult, ServiceConfig, ServiceEvent, ABORT_CODE,
};
use std::time::{Duration, Instant};

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

fn service(actuation: Actuation) -> RobotService {
    let model =
        RobotModel::from_urdf_file(format!("{ROOT}/config/robots/xarm6.urdf")).expect("urdf");
    let phantom =
        Phantom::from_file(format!("{ROOT}/config/phantoms/straight.toml")).expect("phantom");
    let mut cfg = ServiceConfig::new(model, phantom, actuation);
    cfg.speed = Speed::Max;
    RobotService::start(cfg).expect("service starts")
}

const ACK: Duration = Duration::from_secs(5);

/// Drains events and telemetry until the scan ends (or `deadline`), recycling frames. Calls
/// `on_sample` for every telemetry sample read.
fn run_until_finished(
    svc: &RobotService,
    rec: &mut control::service::TelemetryCursor,
    deadline: Duration,
    mut on_sample: impl FnMut(&control::service::Sample) -> bool,
) -> (Box<ScanResult>, usize, Vec<control::service::Sample>) {
    let start = Instant::now();
    let mut frames = 0usize;
    let mut samples = Vec::new();
    let mut last = None;
    loop {
        assert!(
            start.elapsed() < deadline,
            "the scan did not finish in {deadline:?}; last sample {last:?}"
        );
        for s in rec.by_ref() {
            last = Some(s);
            if on_sample(&s) {
                samples.push(s);
            }
        }
        match svc.wait_event(Duration::from_millis(5)) {
            Some(ServiceEvent::Frame(f)) => {
                assert_eq!(f.frame.pixels.len(), f.frame.width * f.frame.height);
                frames += 1;
                svc.recycle(f.frame);
            }
            Some(ServiceEvent::ScanFinished(r)) => {
                for s in rec.by_ref() {
                    if on_sample(&s) {
                        samples.push(s);
                    }
                }
                assert_eq!(
                    rec.lost(),
                    0,
                    "the recorder lost samples at a simulated clock"
                );
                return (r, frames, samples);
            }
            Some(ServiceEvent::DemoFinished(_)) => panic!("no demonstration was started"),
            None => {}
        }
    }
}

#[test]
fn a_scan_runs_through_the_service_and_reports() {
    let svc = service(Actuation::Servo);
    let mut req = ScanRequest::new(7, 10.0);
    req.length_m = Some(0.06);
    req.speed_m_per_s = 0.006;
    let mut rec = svc.recorder();
    svc.start_scan(req.clone(), ACK).unwrap();
    // A second scan while one runs is refused, and nothing of it runs.
    let mut other = req.clone();
    other.scan_id = 8;
    assert_eq!(
        svc.start_scan(other, ACK),
        Err(CommandError::Refused("a scan is running"))
    );
    let mut seen = Vec::new();
    let (r, frames, samples) = run_until_finished(&svc, &mut rec, Duration::from_secs(40), |s| {
        if seen.last() != Some(&s.activity) {
            seen.push(s.activity);
        }
        true
    });
    assert_eq!(r.scan_id, 7);
    assert_eq!(r.end, ScanEnd::Completed, "faults {:?}", r.faults);
    // Idle before the scan is picked up and after it ends (when the event is read after an idle
    // tick), never in between.
    let first = seen.iter().position(|a| *a != Activity::Idle).unwrap();
    let end = seen.iter().rposition(|a| *a != Activity::Idle).unwrap();
    assert_eq!(
        seen[first..=end],
        [
            Activity::Transit,
            Activity::Zeroing,
            Activity::Approach,
            Activity::Settle,
            Activity::Sweep,
            Activity::Lift
        ],
        "activities in order"
    );
    // 6 cm at 6 mm/s: 10 s of sweep, rows at 50 Hz.
    assert!(
        (r.duration_s - 10.0).abs() < 0.5,
        "sweep {} s",
        r.duration_s
    );
    assert!(r.rows.len() > 450, "{} rows", r.rows.len());
    assert!(
        r.force.rms < 0.4 && r.force.max_abs < 1.5,
        "force {:?}",
        r.force
    );
    assert!(r.lateral_mm.max_abs < 6.0, "lateral {:?}", r.lateral_mm);
    // Frames at 10 fps from touch to the end of the lift (≈ 1.5 + 10 + 4 s).
    assert!(frames > 130, "{frames} frames");
    assert!(r.frames.len() > 95, "{} sweep frames", r.frames.len());
    // Telemetry: every tick, in order, tagged with the scan while it ran, progress reaching 1.
    assert!(samples.windows(2).all(|w| w[1].seq == w[0].seq + 1));
    let sweep: Vec<_> = samples
        .iter()
        .filter(|s| s.activity == Activity::Sweep)
        .collect();
    assert!(sweep.iter().all(|s| s.scan_id == Some(7)));
    assert!(sweep.iter().any(|s| s.progress > 0.98));
    let in_sweep_err = sweep
        .iter()
        .map(|s| (s.force_true_n - 10.0).abs())
        .fold(0.0f64, f64::max);
    assert!(
        in_sweep_err < 1.5,
        "true force off by {in_sweep_err} N in the sweep"
    );
    // Back to idle, holding, and ready for the next scan.
    let mut cur = svc.subscribe();
    std::thread::sleep(Duration::from_millis(50));
    let last = cur.latest().expect("telemetry continues");
    assert_eq!(last.activity, Activity::Idle);
    assert_eq!(last.scan_id, None);
    assert!(
        last.force_true_n < 0.01,
        "probe off the back: {} N",
        last.force_true_n
    );
    let stats = svc.shutdown().unwrap();
    assert!(stats.ticks > 5000);
}

#[test]
fn an_abort_backs_off_and_ends_the_scan() {
    let svc = service(Actuation::Torque);
    let mut req = ScanRequest::new(3, 12.0);
    req.length_m = Some(0.2);
    let mut rec = svc.recorder();
    svc.start_scan(req, ACK).unwrap();
    let mut aborted_at: Option<f64> = None;
    let mut peak_after = 0.0f64;
    let mut max_force_after_2s = 0.0f64;
    let mut max_measured_after_2s = 0.0f64;
    let (r, _, samples) = run_until_finished(&svc, &mut rec, Duration::from_secs(40), |s| {
        if aborted_at.is_none() && s.activity == Activity::Sweep && s.progress > 0.05 {
            svc.abort(ACK).unwrap();
            aborted_at = Some(s.t);
        }
        if let Some(t0) = aborted_at {
            peak_after = peak_after.max(s.force_true_n);
            if s.t > t0 + 2.0 {
                max_force_after_2s = max_force_after_2s.max(s.force_true_n);
                max_measured_after_2s = max_measured_after_2s.max(s.force_measured_n.abs());
            }
        }
        true
    });
    assert!(aborted_at.is_some(), "the sweep was reached");
    assert_eq!(r.end, ScanEnd::Aborted);
    // Measured (at a simulated clock the loop may be waiting for this very thread's recorder or
    // frame recycling while it sends the abort, so only its presence is checked here; the
    // real-time figure is `abort_reaction_on_the_wall_clock`).
    assert!(r.abort_reaction_s.is_some());
    assert!(
        r.faults.contains(&Fault::External { code: ABORT_CODE }),
        "{:?}",
        r.faults
    );
    assert!(samples
        .iter()
        .any(|s| s.activity == Activity::Safe && s.fault_code == ABORT_CODE));
    assert!(
        peak_after < 14.0,
        "force after the abort peaked at {peak_after} N"
    );
    // The scan's force error is the sweep's, not the safe state's ramp to zero against the 12 N
    // setpoint: no larger than the sweep's own telemetry shows (its rows are some of those ticks).
    let sweep_max_abs = samples
        .iter()
        .filter(|s| s.activity == Activity::Sweep)
        .map(|s| (s.force_true_n - s.force_ref_n).abs())
        .fold(0.0f64, f64::max);
    assert!(
        r.force.max_abs <= sweep_max_abs + 1e-9 && r.force.max_abs < 3.0,
        "force error {:?} of the scan; the sweep's telemetry peaks at {sweep_max_abs} N",
        r.force
    );
    assert!(
        max_force_after_2s < 0.05,
        "still pressing {max_force_after_2s} N 2 s after the abort"
    );
    // Telemetry follows the force down in the safe state (it is not frozen at the fault).
    assert!(
        max_measured_after_2s < 1.0,
        "measured {max_measured_after_2s} N off the back"
    );
    // Nothing to abort now.
    assert_eq!(
        svc.abort(ACK),
        Err(CommandError::Refused("no scan is running"))
    );
    // And a new scan may start from the safe hold.
    let mut again = ScanRequest::new(4, 10.0);
    again.length_m = Some(0.02);
    svc.start_scan(again, ACK).unwrap();
    let (r2, _, _) = run_until_finished(&svc, &mut rec, Duration::from_secs(40), |_| false);
    assert_eq!(r2.scan_id, 4);
    assert_eq!(r2.end, ScanEnd::Completed, "faults {:?}", r2.faults);
}

#[test]
fn bad_requests_are_refused_before_anything_moves() {
    let svc = service(Actuation::Servo);
    for (req, what) in [
        (ScanRequest::new(1, 25.0), "force setpoint"),
        (ScanRequest::new(1, f64::NAN), "force setpoint"),
        (
            ScanRequest {
                speed_m_per_s: 0.5,
                ..ScanRequest::new(1, 10.0)
            },
            "speed",
        ),
        (
            ScanRequest {
                length_m: Some(0.9),
                ..ScanRequest::new(1, 10.0)
            },
            "scan length",
        ),
    ] {
        match svc.start_scan(req, ACK) {
            Err(CommandError::Invalid(msg)) => assert!(msg.to_string().contains(what), "{msg}"),
            other => panic!("expected Invalid({what}), got {other:?}"),
        }
    }
    let mut cur = svc.subscribe();
    std::thread::sleep(Duration::from_millis(20));
    assert_eq!(cur.latest().unwrap().activity, Activity::Idle);
}

/// On the wall clock, as `serve` runs: the abort is applied at the next cycle boundary (≤ one 4 ms
/// servo period after it is sent), and the first back-off command is computed in that update. The
/// figure is printed; the bound is loose (a loaded CI machine may delay a wake-up), the requirement
/// (≤ 10 ms) is quoted from the printed figures, not asserted by timing.
#[test]
fn abort_reaction_on_the_wall_clock() {
    let model =
        RobotModel::from_urdf_file(format!("{ROOT}/config/robots/xarm6.urdf")).expect("urdf");
    let phantom =
        Phantom::from_file(format!("{ROOT}/config/phantoms/straight.toml")).expect("phantom");
    let cfg = ServiceConfig::new(model, phantom, Actuation::Servo);
    let svc = RobotService::start(cfg).unwrap();
    let mut reactions = Vec::new();
    for id in 0..5 {
        svc.start_scan(ScanRequest::new(id, 10.0), ACK).unwrap();
        std::thread::sleep(Duration::from_millis(150 + 37 * id as u64));
        svc.abort(ACK).unwrap();
        let r = loop {
            match svc.wait_event(Duration::from_secs(10)) {
                Some(ServiceEvent::ScanFinished(r)) => break r,
                Some(ServiceEvent::Frame(f)) => svc.recycle(f.frame),
                Some(ServiceEvent::DemoFinished(_)) => panic!("no demonstration was started"),
                None => panic!("the aborted scan did not end"),
            }
        };
        assert_eq!(r.end, ScanEnd::Aborted);
        reactions.push(r.abort_reaction_s.unwrap() * 1000.0);
    }
    reactions.sort_by(f64::total_cmp);
    eprintln!("abort reaction on the wall clock, ms (5 aborts, sorted): {reactions:.2?}");
    assert!(reactions[4] < 100.0, "{reactions:?}");
}

/// Waits for the demonstration's end, draining telemetry into `samples`.
fn demo_finished(
    svc: &RobotService,
    rec: &mut control::service::TelemetryCursor,
    samples: &mut Vec<control::service::Sample>,
) -> Box<DemoResult> {
    let start = Instant::now();
    loop {
        assert!(start.elapsed() < Duration::from_secs(120), "no end");
        samples.extend(rec.by_ref());
        match svc.wait_event(Duration::from_millis(5)) {
            Some(ServiceEvent::DemoFinished(r)) => {
                samples.extend(rec.by_ref());
                return r;
            }
            Some(ServiceEvent::Frame(f)) => svc.recycle(f.frame),
            Some(ServiceEvent::ScanFinished(_)) => panic!("no scan was started"),
            None => {}
        }
    }
}

/// A demonstration through the service loop: the probe is brought to the start, the arm goes to
/// manual mode, the simulated expert's hand guides it up the back while it is recorded, lifts it
/// off, and the arm goes back to servo holding there; a scan refused meanwhile runs afterwards. A
/// second demonstration stopped early keeps what it recorded.
#[test]
fn a_demonstration_is_recorded_in_manual_mode_through_the_service() {
    use control::experiments::demonstrate::HandConfig;
    let svc = service(Actuation::Servo);
    let mut rec = svc.recorder();
    let hand = HandConfig {
        length_m: 0.05,
        ..HandConfig::default()
    };
    svc.start_demonstration(DemoRequest::new(1, Some((hand, 3))), ACK)
        .expect("accepted");
    assert_eq!(
        svc.start_scan(ScanRequest::new(9, 10.0), ACK),
        Err(CommandError::Refused("a demonstration is being recorded"))
    );
    assert_eq!(
        svc.start_demonstration(DemoRequest::new(2, Some((hand, 4))), ACK),
        Err(CommandError::Refused("a demonstration is being recorded"))
    );
    let mut samples = Vec::new();
    let r = demo_finished(&svc, &mut rec, &mut samples);
    assert_eq!(r.demo_id, 1);
    assert_eq!(r.end, DemoEnd::Completed);
    let d = &r.demonstration;
    // 5 cm at about 10 mm/s, every 0.05 s.
    assert!((70..=140).contains(&d.len()), "{} samples", d.len());
    let summary = r.summary.expect("the expert's figures");
    assert!(
        (summary.force_mean_n - 10.0).abs() < 2.0,
        "true force {:.2} N (the straight phantom's BMI setpoint is 10 N)",
        summary.force_mean_n
    );
    assert!(summary.lateral_max_m < 0.01, "{summary:?}");
    let rise = d.position.last().expect("last").z - d.position[0].z;
    assert!((0.035..0.06).contains(&rise), "rose {rise} m");
    let sensed: f64 = d
        .force
        .as_ref()
        .expect("force")
        .iter()
        .map(|f| f.norm())
        .sum::<f64>()
        / d.len() as f64;
    assert!(
        (sensed - summary.force_mean_n).abs() < 1.5,
        "sensed {sensed} N"
    );
    let manual = samples
        .iter()
        .filter(|s| s.activity == Activity::Demonstrate)
        .count();
    assert!(manual > 1000, "{manual} samples in manual mode");
    assert!(samples.iter().all(|s| s.fault_code == 0), "no fault");
    // Back in servo, holding where the hand left the probe (lifted off the back).
    std::thread::sleep(Duration::from_millis(300));
    let held: Vec<_> = rec.by_ref().collect();
    assert!(held
        .iter()
        .all(|s| s.activity == Activity::Idle && s.fault_code == 0));
    let (a, b) = (held.first().expect("held"), held.last().expect("held"));
    let drift = (0..3)
        .map(|i| (a.position[i] - b.position[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    assert!(drift < 0.002, "the held probe drifted {drift} m");
    assert!(b.force_measured_n.abs() < 1.0, "{b:?}");
    eprintln!(
        "demonstration: {} samples, rose {:.1} mm, true force {:.2} ± {:.2} N, sensed {sensed:.2} N, \
         lateral max {:.2} mm, {manual} ticks in manual mode, held drift {:.3} mm",
        d.len(),
        rise * 1e3,
        summary.force_mean_n,
        summary.force_std_n,
        summary.lateral_max_m * 1e3,
        drift * 1e3
    );

    // A scan runs after it.
    let mut req = ScanRequest::new(10, 10.0);
    req.length_m = Some(0.03);
    req.speed_m_per_s = 0.01;
    svc.start_scan(req, ACK)
        .expect("a scan after the demonstration");
    let (r, _, _) = run_until_finished(&svc, &mut rec, Duration::from_secs(120), |_| false);
    assert_eq!(r.end, ScanEnd::Completed, "{:?}", r.faults);

    // Stopped after 1 s of stroke: what was recorded is kept.
    let hand = HandConfig {
        length_m: 0.2,
        ..HandConfig::default()
    };
    svc.start_demonstration(DemoRequest::new(2, Some((hand, 5))), ACK)
        .expect("accepted");
    let mut samples = Vec::new();
    let mut from = None;
    loop {
        samples.extend(rec.by_ref());
        let t = samples
            .iter()
            .rev()
            .find(|s| s.activity == Activity::Demonstrate)
            .map(|s| s.t);
        if let Some(t) = t {
            if t - *from.get_or_insert(t) > 2.8 {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    svc.stop_demonstration(ACK).expect("stopped");
    let r = demo_finished(&svc, &mut rec, &mut samples);
    assert_eq!(r.end, DemoEnd::Stopped);
    let n = r.demonstration.len();
    // 2.8 s of manual mode less 1.8 s of zeroing and pressing: about 1 s of stroke.
    eprintln!(
        "stopped demonstration: {n} samples, reached {:?} m",
        r.reached_m
    );
    assert!((15..=40).contains(&n), "{n} samples");
    assert!(r.reached_m.expect("reached") < 0.05, "{:?}", r.reached_m);
    assert_eq!(
        svc.stop_demonstration(ACK),
        Err(CommandError::Refused("no demonstration is being recorded"))
    );
}
