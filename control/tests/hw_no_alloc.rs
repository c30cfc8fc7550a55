//! The drivers' cycle (`XArmDriver::read`/`write`, `Ft300Driver::read`) runs on the real-time
//! thread and must not touch the heap: a counting global allocator checks it while the drivers
//! stream to the virtual xArm (loopback TCP) and read the virtual FT300 (a pty). Allocations by
//! the drivers' own I/O threads are not counted (the count is per thread), only the loop's.
#![cfg(feature = "emulators")]

use control::hardware::{
    Actuation, Arm, ArmCommand, ArmState, CycleStatus, ForceSensor, WrenchSample, MAX_JOINTS,
};
use control::hw::ft300_driver::{Ft300Config, Ft300Driver};
use control::hw::ft300_emulator::{ConstantWrench, Ft300Emulator, Ft300EmulatorConfig};
use control::hw::xarm_driver::{XArmConfig, XArmDriver};
use control::hw::xarm_emulator::{board_start, XArmEmulator, XArmEmulatorConfig};
use control::model::RobotModel;
use control::sim::{NoSurface, SimConfig, Simulator};
use std::time::{Duration, Instant};

mod common;
use common::alloc::allocations;

#[test]
fn driver_cycles_do_not_allocate() {
    let model = RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("urdf");
    let (q0, _) = board_start(&model).expect("start");
    let sim = Simulator::new(
        &model,
        &SimConfig::default(),
        Box::new(NoSurface),
        &q0,
        Actuation::Servo,
        1,
    )
    .expect("sim");
    let emu = XArmEmulator::start(sim, &model, XArmEmulatorConfig::loopback_any_ports())
        .expect("virtual arm");
    let dir = std::env::temp_dir().join(format!("spinesweep-hwalloc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let pty = dir.join("ft300");
    let ft_emu = Ft300Emulator::start(
        Ft300EmulatorConfig {
            pty: pty.clone(),
            ..Ft300EmulatorConfig::default()
        },
        Box::new(ConstantWrench::new(
            [0.0, 0.0, -5.0, 0.0, 0.0, 0.0],
            0.05,
            0.001,
            2,
        )),
    )
    .expect("virtual sensor");
    let e = emu.endpoints();
    let mut arm = XArmDriver::new(XArmConfig {
        address: "127.0.0.1".into(),
        command_port: e.command.expect("tcp").port(),
        report_port: e.report.expect("tcp").port(),
        // Lenient freshness: this test counts allocations, not milliseconds.
        stale_periods: 10.0,
        ..XArmConfig::default()
    })
    .expect("driver");
    arm.configure().expect("configure");
    arm.activate(Actuation::Servo).expect("servo");
    let mut ft = Ft300Driver::new(Ft300Config {
        serial_port: pty.clone(),
        stale_s: 0.2,
        ..Ft300Config::default()
    })
    .expect("ft300 driver");
    ft.configure().expect("configure ft300");

    let n = q0.len();
    let mut q = [0.0; MAX_JOINTS];
    q[..n].copy_from_slice(&q0);
    let mut st = ArmState::new(n);
    let mut ws = WrenchSample::default();
    let (mut ok_arm, mut ok_ft, mut faults) = (0u32, 0u32, 0u32);
    let t0 = Instant::now();
    let before = allocations();
    for k in 0..300u32 {
        let t = f64::from(k) * 0.004;
        match arm.read(t, &mut st) {
            CycleStatus::Ok => ok_arm += 1,
            CycleStatus::Stale => {}
            _ => faults += 1,
        }
        match ft.read(t, &mut ws) {
            CycleStatus::Ok => ok_ft += 1,
            CycleStatus::Stale => {}
            _ => faults += 1,
        }
        q[0] = q0[0] + 0.02 * (t / 1.2);
        if arm.write(t, &ArmCommand::Servo { n, q }).is_fault() {
            faults += 1;
        }
        let next = t0 + Duration::from_secs_f64(f64::from(k + 1) * 0.004);
        if let Some(d) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }
    let allocated = allocations() - before;
    assert_eq!(
        allocated, 0,
        "the drivers' cycle allocated {allocated} times"
    );
    // Faults are not this test's subject (a loaded machine can starve the device threads); the
    // fresh-data paths must have run, though.
    let _ = faults;
    assert!(
        ok_arm > 20 && ok_ft > 20,
        "fresh states {ok_arm}, samples {ok_ft}"
    );
    drop(arm);
    drop(ft);
    ft_emu.shutdown();
    emu.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
}
