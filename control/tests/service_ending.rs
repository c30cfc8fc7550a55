//! Every way the loop can stop ends in the safe state (issue 20, requirements 1, 3 and 7), on the
//! embedded simulator at a simulated clock, watched from outside the loop through a recording
//! decorator of the hardware (every command written, and the simulator's truth after it):
//! (a) `loop-panic`: a panic inside the loop's update is caught; a fallback without the QP backs
//!     the probe off (servo and torque): the scan ends `faulted` with `LoopPanic`, and its final
//!     figures show the true force gone and the probe off the skin by the back-off;
//! (b) dropping the service mid-sweep, and its `shutdown()`: the loop ends only after the safe
//!     state, the scan `aborted` with `Fault::Shutdown`;
//! (c) every servo target streamed over a scan and its abort moves each joint within its URDF
//!     velocity limit and accelerates it within `limits.joint_accel_max_rad_s2`.
//! The command channel's disconnect is tested beside the handle (`service::handle`'s tests), where
//! the channel can be cut without a shutdown command.

use control::controller::{Fault, LimitsConfig, SafeConfig};
use control::experiments::scan::{self, ScanSetup};
use control::hardware::{
    Actuation, Arm, ArmCommand, ArmState, CycleStatus, Disturbance, ForceSensor, Hand, Hardware,
    Truth, WrenchSample, MAX_JOINTS,
};
use control::model::RobotModel;
use control::phantom::Phantom;
use control::rt::Speed;
use control::service::{
    Activity, Backend, RobotService, ScanEnd, ScanRequest, ServiceConfig, ServiceEvent,
};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

mod common;

const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

fn model() -> RobotModel {
    RobotModel::from_urdf_file(format!("{ROOT}/config/robots/xarm6.urdf")).expect("urdf")
}

fn phantom() -> Phantom {
    Phantom::from_file(format!("{ROOT}/config/phantoms/straight.toml")).expect("phantom")
}

/// What the loop wrote, and the truth after each write.
#[derive(Default)]
struct Log {
    /// Every period's servo target (`None`: the command was not one).
    servo: Vec<Option<[f64; MAX_JOINTS]>>,
    truth: Option<Truth>,
    writes: usize,
}

/// The backend seen through a recorder (test code: it allocates, which the loop's own code may
/// not).
struct Recorder {
    inner: Backend,
    log: Arc<Mutex<Log>>,
}

impl Hardware for Recorder {
    fn arm(&mut self) -> &mut dyn Arm {
        self.inner.arm()
    }
    fn sensor(&mut self) -> &mut dyn ForceSensor {
        self.inner.sensor()
    }
    fn read_arm(&mut self, t: f64, state: &mut ArmState) -> CycleStatus {
        self.inner.read_arm(t, state)
    }
    fn read_sensor(&mut self, t: f64, sample: &mut WrenchSample) -> CycleStatus {
        self.inner.read_sensor(t, sample)
    }
    fn write_arm(&mut self, t: f64, command: &ArmCommand) -> CycleStatus {
        let status = self.inner.write_arm(t, command);
        let mut log = self.log.lock().expect("log");
        log.servo.push(match command {
            ArmCommand::Servo { q, .. } => Some(*q),
            _ => None,
        });
        log.truth = self.inner.truth();
        log.writes += 1;
        status
    }
    fn truth(&self) -> Option<Truth> {
        self.inner.truth()
    }
    fn disturb(&mut self, d: &Disturbance) -> bool {
        self.inner.disturb(d)
    }
    fn hand(&mut self) -> Option<&mut dyn Hand> {
        self.inner.hand()
    }
}

/// A 30 mm scan at 8 N started with the service, seen through a recorder.
fn recorded_scan(actuation: Actuation) -> (RobotService, Arc<Mutex<Log>>) {
    let mut cfg = ServiceConfig::new(model(), phantom(), actuation);
    cfg.speed = Speed::Max;
    let mut req = ScanRequest::new(1, 8.0);
    req.length_m = Some(0.03);
    let log = Arc::new(Mutex::new(Log::default()));
    let to_log = log.clone();
    let svc = RobotService::start_with_scan_through(cfg, req, None, move |hw, _| {
        Box::new(Recorder {
            inner: hw,
            log: to_log,
        })
    })
    .expect("starts");
    (svc, log)
}

/// Recycles frames until the sweep has run `after_s` (loop time).
fn wait_for_sweep(svc: &RobotService, after_s: f64) {
    let mut telemetry = svc.subscribe();
    let start = Instant::now();
    let mut t0 = None;
    loop {
        assert!(start.elapsed() < Duration::from_secs(60), "no sweep");
        for s in telemetry.by_ref() {
            if s.activity == Activity::Sweep && t0.is_none() {
                t0 = Some(s.t);
            }
            if t0.is_some_and(|t0| s.t > t0 + after_s) {
                return;
            }
        }
        if let Some(ServiceEvent::Frame(f)) = svc.wait_event(Duration::from_millis(2)) {
            svc.recycle(f.frame);
        }
    }
}

/// The true probe face's distance off the skin along its axis, m (what the scan's final figures
/// report as truth).
fn off_the_skin_m(truth: &Truth) -> f64 {
    use control::sim::Surface;
    let ph = phantom();
    let axis = truth.probe_pose.rotation * nalgebra::Vector3::z();
    let p = truth.probe_pose.translation.vector;
    let mut d = 0.0;
    for _ in 0..8 {
        let q = ph.surface().query(&(p + axis * d));
        d += q.signed_distance_m / (-q.normal.dot(&axis)).max(0.2);
    }
    d
}

/// How far off the skin a probe backed off by the safe state's distance from pressing `force_n`
/// must be at least, m: the distance less the tissue's compression at that force (on its softest
/// part), less 2 mm.
fn backed_off_floor_m(force_n: f64) -> f64 {
    let k = phantom().stiffness_profile().range().0;
    SafeConfig::default().retract_distance_m - force_n / k - 0.002
}

fn loop_panic_backs_off(actuation: Actuation) {
    let mut setup = ScanSetup::new(actuation);
    setup.force_n = Some(8.0);
    setup.length_m = Some(0.03);
    setup.injections = vec!["loop-panic@1".parse().expect("spec")];
    let out = scan::run(&model(), &phantom(), setup).expect("the scan runs to its end");
    assert_eq!(out.end, "faulted", "{:?}", out.faults);
    assert!(out.faults.contains(&Fault::LoopPanic), "{:?}", out.faults);
    let ev = &out.injections[0];
    assert_eq!(ev.outcome, "faulted", "{ev:?}");
    assert_eq!(ev.fault, Some(Fault::LoopPanic));
    let reaction = ev.reaction_ms.expect("the loop went to its safe state");
    assert!(reaction < 10.0, "{reaction} ms");
    let f = out.final_state;
    let force = f.force_true_n.expect("the simulator's truth");
    assert!(
        force < 1.0,
        "{actuation:?}: still pressing {force} N at the end"
    );
    let retract_mm = f.retract_mm.expect("a pose");
    let floor_mm = backed_off_floor_m(8.0) * 1e3;
    assert!(
        retract_mm >= floor_mm,
        "{actuation:?}: the probe ends {retract_mm} mm off the skin (at least {floor_mm} mm)"
    );
    assert!(
        f.retract_source.starts_with("truth"),
        "{}",
        f.retract_source
    );
}

#[test]
fn servo_a_loop_panic_is_caught_and_the_fallback_backs_the_probe_off() {
    loop_panic_backs_off(Actuation::Servo);
}

#[test]
fn torque_a_loop_panic_is_caught_and_the_fallback_backs_the_probe_off() {
    loop_panic_backs_off(Actuation::Torque);
}

#[test]
fn dropping_the_service_mid_sweep_ends_in_the_safe_state() {
    let (svc, log) = recorded_scan(Actuation::Servo);
    wait_for_sweep(&svc, 0.5);
    let pressing = log.lock().expect("log").truth.expect("truth");
    assert!(pressing.contact_normal_force > 4.0, "{pressing:?}");
    drop(svc);
    let log = log.lock().expect("log");
    let end = log.truth.expect("truth");
    assert!(
        end.contact_normal_force < 1.0,
        "the loop ended with the probe pressing {} N",
        end.contact_normal_force
    );
    let off = off_the_skin_m(&end);
    assert!(off >= backed_off_floor_m(8.0), "{off} m off the skin");
}

#[test]
fn shutdown_mid_sweep_aborts_the_scan_through_the_safe_state() {
    let (svc, log) = recorded_scan(Actuation::Torque);
    wait_for_sweep(&svc, 0.5);
    let t0 = Instant::now();
    let stats = svc.shutdown().expect("the loop ended within the bound");
    assert!(t0.elapsed() <= svc.shutdown_bound());
    assert!(stats.ticks > 0);
    let end = log.lock().expect("log").truth.expect("truth");
    assert!(end.contact_normal_force < 1.0, "{end:?}");
    assert!(off_the_skin_m(&end) >= backed_off_floor_m(8.0), "{end:?}");
    // The scan came back: aborted, for the shutdown, its final figures those of the end.
    let result = loop {
        match svc.wait_event(Duration::from_secs(1)) {
            Some(ServiceEvent::ScanFinished(r)) => break r,
            Some(ServiceEvent::Frame(f)) => svc.recycle(f.frame),
            Some(ServiceEvent::DemoFinished(_)) => panic!("no demonstration"),
            None => panic!("the finished scan was not handed back"),
        }
    };
    assert_eq!(result.end, ScanEnd::Aborted);
    assert!(
        result.faults.contains(&Fault::Shutdown),
        "{:?}",
        result.faults
    );
    assert!(result.final_state.force_true_n.is_some_and(|f| f < 1.0));
}

#[test]
fn every_streamed_servo_target_is_within_the_joint_rate_limits() {
    let m = model();
    // A scan to its end, and one aborted mid-sweep (the safe state's own targets).
    for abort in [false, true] {
        let (svc, log) = recorded_scan(Actuation::Servo);
        let deadline = Instant::now() + Duration::from_secs(90);
        let mut aborted = false;
        let mut telemetry = svc.subscribe();
        let result = loop {
            assert!(Instant::now() < deadline, "the scan did not end");
            if abort
                && !aborted
                && telemetry.any(|s| s.activity == Activity::Sweep && s.progress > 0.2)
            {
                svc.abort(Duration::from_secs(5)).expect("aborted");
                aborted = true;
            }
            match svc.wait_event(Duration::from_millis(2)) {
                Some(ServiceEvent::ScanFinished(r)) => break r,
                Some(ServiceEvent::Frame(f)) => svc.recycle(f.frame),
                _ => {}
            }
        };
        let expected = if abort {
            ScanEnd::Aborted
        } else {
            ScanEnd::Completed
        };
        assert_eq!(result.end, expected, "{:?}", result.faults);
        svc.shutdown().expect("ends");
        let log = log.lock().expect("log");
        assert!(log.servo.len() > 2000, "{} targets", log.servo.len());
        let accel_max = LimitsConfig::default().joint_accel_max_rad_s2;
        let (v, a) =
            common::rates::check_rates(&m, accel_max, &log.servo, Actuation::Servo.period_s());
        // Well inside: a scan needs a fraction of either limit.
        assert!(
            v < 0.5 && a < 1.0,
            "abort {abort}: speed {v}, acceleration {a} of the limits"
        );
    }
}
