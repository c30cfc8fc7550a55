//! The xArm driver against the virtual xArm over real sockets (loopback TCP and Unix sockets):
//! servo streaming moves the simulated arm, the arm's refusals reach the loop as device errors,
//! and injected faults (silent reports, slow or lost replies) become faults within their bounds.
//! The arm's own protections: set at connect, read back, and enforced by the virtual arm after
//! the host is gone. Every loop here is bounded in count and in wall time.
#![cfg(feature = "emulators")]
use control::hardware::{
    Actuation, Arm, ArmCommand, ArmState, CycleStatus, HardwareError, MAX_JOINTS,
};
use control::hw::xarm_driver::{XArmConfig, XArmDriver};
use control::hw::xarm_emulator::{board_start, XArmEmulator, XArmEmulatorConfig, XArmFaults};
use control::hw::xarm_proto::error_code;
use control::hw::xarm_safety;
use control::model::RobotModel;
use control::sim::{NoSurface, SimConfig, Simulator};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The tests of this file run one at a time: each runs device threads against wall-clock
/// bounds (tens of milliseconds) that several at once on a 2-core machine would blur.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn model() -> RobotModel {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/robots/xarm6.urdf");
    RobotModel::from_urdf_file(path).expect("xarm6.urdf")
}

fn emulator(cfg: XArmEmulatorConfig) -> (XArmEmulator, Vec<f64>) {
    let m = model();
    let (q0, _) = board_start(&m).expect("start configuration");
    let sim = Simulator::new(
        &m,
        &SimConfig::default(),
        Box::new(NoSurface),
        &q0,
        Actuation::Servo,
        1,
    )
    .expect("simulator");
    (
        XArmEmulator::start(sim, &m, cfg).expect("emulator starts"),
        q0,
    )
}

fn tcp_config() -> XArmEmulatorConfig {
    XArmEmulatorConfig::loopback_any_ports()
}

/// A driver with a lenient report-age bound (10 periods), for the tests of everything but that
/// bound: a machine loaded by other work can hold a thread off the CPU for tens of milliseconds.
fn driver_for(emu: &XArmEmulator) -> XArmDriver {
    driver_with(emu, 10.0)
}

fn driver_with(emu: &XArmEmulator, stale_periods: f64) -> XArmDriver {
    let e = emu.endpoints();
    XArmDriver::new(XArmConfig {
        address: "127.0.0.1".into(),
        command_port: e.command.expect("tcp").port(),
        report_port: e.report.expect("tcp").port(),
        stale_periods,
        ..XArmConfig::default()
    })
    .expect("driver")
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("spinesweep-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// Streams a smooth move of joint 1 by `delta` over `secs` at 250 Hz in wall time; returns every
/// status `read` and `write` gave, and the last state.
fn stream_move(
    drv: &mut XArmDriver,
    q0: &[f64],
    delta: f64,
    secs: f64,
) -> (Vec<CycleStatus>, ArmState) {
    stream_ticks(drv, q0, delta, secs, (secs / 0.004) as usize + 100)
}

/// The same move, stopped after `stop_after_s`: the host dies mid-motion.
fn stream_dying(drv: &mut XArmDriver, q0: &[f64], delta: f64, secs: f64, stop_after_s: f64) {
    let _ = stream_ticks(drv, q0, delta, secs, (stop_after_s / 0.004) as usize);
}

fn stream_ticks(
    drv: &mut XArmDriver,
    q0: &[f64],
    delta: f64,
    secs: f64,
    ticks: usize,
) -> (Vec<CycleStatus>, ArmState) {
    let n = q0.len();
    let mut st = ArmState::new(n);
    let mut statuses = Vec::new();
    let period = 0.004;
    let start = Instant::now();
    for k in 0..ticks {
        let t = k as f64 * period;
        statuses.push(drv.read(t, &mut st));
        let s = (t / secs).min(1.0);
        let mut q = [0.0; MAX_JOINTS];
        q[..n].copy_from_slice(q0);
        q[0] += delta * s * s * (3.0 - 2.0 * s);
        statuses.push(drv.write(t, &ArmCommand::Servo { n, q }));
        let next = start + Duration::from_secs_f64((k + 1) as f64 * period);
        if let Some(d) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }
    (statuses, st)
}

#[test]
fn servo_streaming_over_tcp_moves_the_virtual_arm() {
    let _serial = one_at_a_time();
    let (emu, q0) = emulator(tcp_config());
    let mut drv = driver_for(&emu);
    drv.configure().expect("configure");
    assert!(drv.version().ends_with("v2.3.0"), "{}", drv.version());
    assert!(
        drv.activate(Actuation::Torque).is_err(),
        "the xArm has no torque interface"
    );
    drv.activate(Actuation::Servo).expect("servo mode");
    let (statuses, st) = stream_move(&mut drv, &q0, 0.1, 1.0);
    let faults: Vec<_> = statuses.iter().filter(|s| s.is_fault()).collect();
    assert!(faults.is_empty(), "faults while streaming: {faults:?}");
    let status = emu.status();
    assert!(
        (status.q[0] - (q0[0] + 0.1)).abs() < 0.01,
        "arm at {} for a target {}",
        status.q[0],
        q0[0] + 0.1
    );
    assert!(
        (st.q[0] - status.q[0]).abs() < 0.01,
        "driver sees {}",
        st.q[0]
    );
    let (sent, replies) = drv.servo_counts();
    assert!(
        sent > 150 && replies + 3 >= sent,
        "sent {sent}, replies {replies}"
    );
    assert_eq!(status.error_code, 0);
    drv.deactivate().expect("deactivate");
    emu.shutdown();
}

#[test]
fn the_arm_refuses_a_target_too_far_and_the_loop_sees_its_code() {
    let _serial = one_at_a_time();
    let (emu, q0) = emulator(tcp_config());
    let mut drv = driver_for(&emu);
    drv.configure().expect("configure");
    drv.activate(Actuation::Servo).expect("servo mode");
    let n = q0.len();
    let mut q = [0.0; MAX_JOINTS];
    q[..n].copy_from_slice(&q0);
    // 0.2 rad at the shoulder moves the probe by several centimetres in one step.
    q[1] += 0.2;
    assert_eq!(drv.write(0.0, &ArmCommand::Servo { n, q }), CycleStatus::Ok);
    let mut st = ArmState::new(n);
    let t0 = Instant::now();
    let mut seen = None;
    while t0.elapsed() < Duration::from_secs(2) {
        let w = drv.write(0.0, &ArmCommand::Hold);
        let r = drv.read(0.0, &mut st);
        if w.is_fault() && r.is_fault() {
            seen = Some((w, r));
            break;
        }
        std::thread::sleep(Duration::from_millis(4));
    }
    let code = u16::from(error_code::SERVOJ_LINEAR_SPEED);
    assert_eq!(
        seen,
        Some((
            CycleStatus::DeviceError(code),
            CycleStatus::DeviceError(code)
        ))
    );
    assert_eq!(emu.status().error_code, error_code::SERVOJ_LINEAR_SPEED);
    // The arm did not go there.
    assert!((emu.status().q[1] - q0[1]).abs() < 0.01);
    // Activation is refused until the error is cleared.
    assert!(drv.activate(Actuation::Servo).is_err());
    drv.clear_errors().expect("clear");
    drv.activate(Actuation::Servo).expect("servo mode again");
    assert_eq!(drv.write(0.0, &ArmCommand::Hold), CycleStatus::Ok);
    emu.shutdown();
}

#[test]
fn joint_limits_are_refused_with_error_23() {
    let _serial = one_at_a_time();
    let (emu, q0) = emulator(tcp_config());
    let mut drv = driver_for(&emu);
    drv.configure().expect("configure");
    drv.activate(Actuation::Servo).expect("servo mode");
    let n = q0.len();
    let mut q = [0.0; MAX_JOINTS];
    q[..n].copy_from_slice(&q0);
    q[2] = 0.5; // joint 3's upper limit is 0.19 rad
    let _ = drv.write(0.0, &ArmCommand::Servo { n, q });
    let t0 = Instant::now();
    while emu.status().error_code == 0 && t0.elapsed() < Duration::from_secs(2) {
        std::thread::sleep(Duration::from_millis(5));
    }
    assert_eq!(emu.status().error_code, error_code::JOINT_LIMIT);
    assert_eq!(drv.error_codes().expect("codes").0, error_code::JOINT_LIMIT);
    emu.shutdown();
}

#[test]
fn servo_streaming_over_unix_sockets() {
    let _serial = one_at_a_time();
    let dir = temp_dir("xarm-uds");
    let cfg = XArmEmulatorConfig {
        bind: None,
        uds_dir: Some(dir.clone()),
        ..XArmEmulatorConfig::default()
    };
    let (emu, q0) = emulator(cfg);
    assert_eq!(emu.endpoints().uds.len(), 3);
    assert!(dir.join("xarmcontroller_uds_502").exists());
    let mut drv = XArmDriver::new(XArmConfig {
        uds_dir: Some(dir.clone()),
        ..XArmConfig::default()
    })
    .expect("driver");
    drv.configure().expect("configure over uds");
    drv.activate(Actuation::Servo).expect("servo mode");
    let (statuses, _) = stream_move(&mut drv, &q0, -0.05, 0.5);
    assert!(statuses.iter().all(|s| !s.is_fault()), "{statuses:?}");
    assert!((emu.status().q[0] - (q0[0] - 0.05)).abs() < 0.01);
    drop(drv);
    emu.shutdown();
    assert!(
        !dir.join("xarmcontroller_uds_502").exists(),
        "sockets removed"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn reports_that_stop_are_a_fault_within_three_periods() {
    let _serial = one_at_a_time();
    let cfg = XArmEmulatorConfig {
        faults: XArmFaults {
            reports_stop_after_s: Some(0.6),
            ..XArmFaults::default()
        },
        ..tcp_config()
    };
    let (emu, q0) = emulator(cfg);
    let mut drv = driver_with(&emu, 3.0);
    drv.configure().expect("configure");
    let mut st = ArmState::new(q0.len());
    let t0 = Instant::now();
    let mut last_ok = None;
    let mut fault_at = None;
    while t0.elapsed() < Duration::from_secs(3) {
        match drv.read(0.0, &mut st) {
            CycleStatus::Ok | CycleStatus::Stale => last_ok = Some(t0.elapsed()),
            s => {
                assert_eq!(s, CycleStatus::Disconnected);
                fault_at = Some(t0.elapsed());
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let (ok, fault) = (
        last_ok.expect("reports at first"),
        fault_at.expect("a fault"),
    );
    assert!(ok.as_secs_f64() > 0.4, "reports stopped early: {ok:?}");
    // Three 10 ms periods after the last report, plus scheduling slack.
    assert!(
        (fault - ok).as_secs_f64() < 0.05,
        "fault {fault:?} after last good read {ok:?}"
    );
    emu.shutdown();
}

#[test]
fn lost_replies_fail_the_lifecycle_and_late_ones_fault_the_stream() {
    let _serial = one_at_a_time();
    let (emu, _) = emulator(XArmEmulatorConfig {
        faults: XArmFaults {
            drop_reply_every: 1,
            ..XArmFaults::default()
        },
        ..tcp_config()
    });
    let mut drv = driver_for(&emu);
    assert!(
        drv.configure().is_err(),
        "a lost reply fails the lifecycle call"
    );
    emu.shutdown();

    let (emu, q0) = emulator(XArmEmulatorConfig {
        faults: XArmFaults {
            reply_delay_s: 0.2,
            ..XArmFaults::default()
        },
        ..tcp_config()
    });
    let mut drv = driver_for(&emu);
    // Lifecycle requests wait up to a second: late replies still arrive.
    drv.configure().expect("configure");
    drv.activate(Actuation::Servo).expect("servo mode");
    let (statuses, _) = stream_move(&mut drv, &q0, 0.02, 0.5);
    assert!(
        statuses.contains(&CycleStatus::Disconnected),
        "servo replies 200 ms late must become a fault"
    );
    emu.shutdown();
}

#[test]
fn report_jitter_below_the_staleness_bound_is_tolerated_and_above_it_is_a_fault() {
    let _serial = one_at_a_time();
    for (jitter_s, expect_fault) in [(0.005, false), (0.060, true)] {
        let (emu, q0) = emulator(XArmEmulatorConfig {
            faults: XArmFaults {
                report_jitter_s: jitter_s,
                ..XArmFaults::default()
            },
            ..tcp_config()
        });
        let mut drv = driver_with(&emu, 3.0);
        drv.configure().expect("configure");
        drv.activate(Actuation::Servo).expect("servo mode");
        let (statuses, _) = stream_move(&mut drv, &q0, 0.02, 0.6);
        let faulted = statuses.contains(&CycleStatus::Disconnected);
        assert_eq!(
            faulted, expect_fault,
            "report jitter {jitter_s} s: fault seen {faulted}"
        );
        emu.shutdown();
    }
}

/// A driver whose workspace box has its `+y` face `margin_m` beside the probe's start (the
/// virtual arm's TCP is the probe frame), so that a short move of joint 1 heads out of it.
fn driver_with_box(emu: &XArmEmulator, y_max_m: f64, speed_mm_s: f64) -> XArmDriver {
    driver_protected(emu, y_max_m, speed_mm_s, true)
}

fn driver_protected(
    emu: &XArmEmulator,
    y_max_m: f64,
    speed_mm_s: f64,
    protect: bool,
) -> XArmDriver {
    let e = emu.endpoints();
    let mut cfg = XArmConfig {
        address: "127.0.0.1".into(),
        command_port: e.command.expect("tcp").port(),
        report_port: e.report.expect("tcp").port(),
        stale_periods: 10.0,
        ..XArmConfig::default()
    };
    cfg.workspace_m.1[1] = y_max_m;
    cfg.protection.reduced_max_tcp_speed_mm_s = speed_mm_s;
    cfg.protection.enabled = protect;
    XArmDriver::new(cfg).expect("driver")
}

fn probe_position(emu: &XArmEmulator) -> [f64; 3] {
    let p = emu
        .status()
        .truth
        .expect("truth")
        .probe_pose
        .translation
        .vector;
    [p.x, p.y, p.z]
}

#[test]
fn configure_sets_the_arms_protections_and_reads_them_back() {
    let _serial = one_at_a_time();
    let (emu, _) = emulator(tcp_config());
    let before = emu.status().protection;
    assert!(!before.states.fence_mode && !before.states.reduced_mode);
    let mut drv = driver_for(&emu);
    drv.configure().expect("configure");
    // What the driver read back, and what the arm holds.
    let read = *drv.protections().expect("read back at configure");
    let held = emu.status().protection;
    assert_eq!(read, held.states);
    assert!(held.states.fence_mode && held.states.reduced_mode);
    // The controller's default workspace box, in mm, as the boundary.
    assert_eq!(held.states.boundary.min, [300, -200, -50]);
    assert_eq!(held.states.boundary.max, [700, 200, 550]);
    assert_eq!(held.states.tcp_speed_mm_s, 500.0);
    assert_eq!(held.collision_sensitivity, 5);
    assert_eq!(drv.read_protections().expect("query"), held.states);
    emu.shutdown();
}

#[test]
fn a_refused_protection_is_a_connect_error() {
    let _serial = one_at_a_time();
    let (emu, _) = emulator(XArmEmulatorConfig {
        faults: XArmFaults {
            refuse_registers: vec![xarm_safety::reg::SET_FENCE_ON],
            ..XArmFaults::default()
        },
        ..tcp_config()
    });
    let mut drv = driver_for(&emu);
    let e = drv.configure().expect_err("the arm refused set_fence_mode");
    let text = e.to_string();
    assert!(text.contains("set_fence_mode"), "{text}");
    assert!(matches!(e, HardwareError::Connect { .. }), "{e:?}");
    emu.shutdown();
}

/// The host streams a move toward the outside of the box and dies mid-motion (the driver is
/// dropped: its sockets close, no stop is sent). The arm refused the first target outside the
/// boundary (C35), stopped, and stays inside.
#[test]
fn a_host_that_dies_mid_motion_toward_outside_leaves_the_arm_inside_the_box() {
    let _serial = one_at_a_time();
    // The +y face 20 mm from the probe; joint 1 by 0.1 rad moves the probe about 45 mm in +y.
    // Without the protections (as before issue 20) the same host leaves the arm outside.
    let (emu, q0) = emulator(tcp_config());
    let start = probe_position(&emu);
    let y_max = start[1] + 0.020;
    let mut drv = driver_protected(&emu, y_max, 500.0, false);
    drv.configure().expect("configure");
    drv.activate(Actuation::Servo).expect("servo mode");
    stream_dying(&mut drv, &q0, 0.1, 1.0, 0.8);
    drop(drv);
    std::thread::sleep(Duration::from_millis(300));
    let unprotected = probe_position(&emu);
    assert!(
        unprotected[1] > y_max + 0.010,
        "unprotected: y {:.4}",
        unprotected[1]
    );
    emu.shutdown();

    let (emu, q0) = emulator(tcp_config());
    let mut drv = driver_with_box(&emu, y_max, 500.0);
    drv.configure().expect("configure");
    drv.activate(Actuation::Servo).expect("servo mode");
    // 0.8 s of the 1 s move: the last targets are well outside.
    stream_dying(&mut drv, &q0, 0.1, 1.0, 0.8);
    drop(drv);
    std::thread::sleep(Duration::from_millis(300));
    let a = probe_position(&emu);
    std::thread::sleep(Duration::from_millis(500));
    let b = probe_position(&emu);
    let status = emu.status();
    assert_eq!(status.error_code, error_code::SAFETY_BOUNDARY);
    assert_eq!(status.state, control::hw::xarm_proto::state::STOPPED);
    // Inside the box (within the servo's follow-through of 1 mm), and still.
    assert!(
        b[1] <= y_max + 0.001,
        "probe y {:.4} beyond the box's {y_max:.4}",
        b[1]
    );
    assert!(
        b[1] > start[1] + 0.010,
        "the probe moved toward the face: {:.4}",
        b[1]
    );
    let still = (0..3).map(|k| (a[k] - b[k]).abs()).fold(0.0, f64::max);
    assert!(still < 2e-4, "the arm moved {still} m after the host died");
    emu.shutdown();
}

#[test]
fn a_target_faster_than_the_reduced_tcp_speed_stops_the_arm() {
    let _serial = one_at_a_time();
    let (emu, q0) = emulator(tcp_config());
    // 0.1 rad of joint 1 in 0.4 s moves the probe at up to about 170 mm/s: above 1.2 × 50 mm/s,
    // far below the 10 mm-per-target rule (0.7 mm a target at 250 Hz).
    let mut drv = driver_with_box(&emu, 0.20, 50.0);
    drv.configure().expect("configure");
    drv.activate(Actuation::Servo).expect("servo mode");
    let (statuses, _) = stream_move(&mut drv, &q0, 0.1, 0.4);
    let code = u16::from(error_code::SERVOJ_LINEAR_SPEED);
    assert!(
        statuses.contains(&CycleStatus::DeviceError(code)),
        "{statuses:?}"
    );
    assert_eq!(emu.status().error_code, error_code::SERVOJ_LINEAR_SPEED);
    assert!(
        (emu.status().q[0] - q0[0]).abs() < 0.05,
        "the arm stopped early"
    );
    drop(drv);
    emu.shutdown();
    // The same move under the default 500 mm/s passes.
    let (emu, q0) = emulator(tcp_config());
    let mut drv = driver_for(&emu);
    drv.configure().expect("configure");
    drv.activate(Actuation::Servo).expect("servo mode");
    let (statuses, _) = stream_move(&mut drv, &q0, 0.1, 0.4);
    assert!(statuses.iter().all(|s| !s.is_fault()), "{statuses:?}");
    emu.shutdown();
}

#[test]
fn a_large_external_force_stops_the_arm_by_its_collision_sensitivity() {
    let _serial = one_at_a_time();
    let (emu, _) = emulator(tcp_config());
    let mut drv = driver_for(&emu);
    drv.configure().expect("configure");
    drv.activate(Actuation::Servo).expect("servo mode");
    let push = |f: f64| {
        let core = emu.core();
        let mut c = core.lock().unwrap_or_else(|e| e.into_inner());
        c.simulator_mut()
            .set_hand_wrench(nalgebra::Vector6::new(f, 0.0, 0.0, 0.0, 0.0, 0.0));
    };
    // Sensitivity 5 (the default): 30 N is below its 35 N, 45 N above.
    push(30.0);
    std::thread::sleep(Duration::from_millis(200));
    assert_eq!(emu.status().error_code, 0);
    push(45.0);
    let t0 = Instant::now();
    while emu.status().error_code == 0 && t0.elapsed() < Duration::from_secs(1) {
        std::thread::sleep(Duration::from_millis(2));
    }
    assert_eq!(emu.status().error_code, error_code::COLLISION);
    // Within a few physics ticks (4 ms each; slack for a loaded machine).
    assert!(
        t0.elapsed() < Duration::from_millis(200),
        "{:?}",
        t0.elapsed()
    );
    push(0.0);
    drop(drv);
    emu.shutdown();
}
