//! The paper's board experiment through the real drivers: the xArm driver on loopback TCP to the
//! virtual xArm, the FT300 driver on a pty to the virtual FT300 streaming that arm's sensor, the
//! loop on the wall clock at 250 Hz (servo, the only mode the arm has). The figures are taken
//! against the emulated plant's truth, read without ever blocking the loop (`try_lock`, keeping the
//! last value).
//!
//! Measured here, medians: on a quiet machine (load 0.3–1.3, 9 runs) step, true force rms 0.22 N,
//! max 0.51 N, position rms 0.27 mm; sine, 0.23 N, max 0.51 N, 0.28 mm (two of the 18 maxima 1.3
//! and 2.1 N, the others 0.43–0.55 N). With the 2 cores shared with another engineer's builds (load
//! about 2.5, 6 runs): step 0.20 N, max 1.2 N (0.50–2.1), 0.34 mm; sine 0.23 N, max 1.06 N
//! (0.58–2.1), 0.35 mm. On the embedded simulator: 0.17 / 0.45 N (step), 0.17 / 0.48 N (sine).
//! Before the drivers and emulators stopped adding delay of their own (a servo target left the
//! driver 1.9 ms late on average and waited for the virtual arm's next physics step, 2 ms more; a
//! force sample reached the loop 7.7 ms after it was measured instead of 2.1 ms, and the virtual
//! FT300 re-sampled the simulated one on a clock of its own, repeating and skipping samples), it
//! was 0.48 / 3.3 N (step) and 0.39 / 1.85 N (sine).
//!
//! The servo targets of the controller issue (0.25 / 0.8 N) are met on the median, but without
//! margin on the rms and not in every run on the max: the outliers are single events where the
//! whole process (loop, emulator physics, sensor stream alike) is off the CPU for 8–50 ms, more
//! often the busier the machine. So this test guards completion, the pose targets and a looser
//! force bound, and prints the figures. The freshness bounds are relaxed (100 ms, 200 ms) as in
//! `hw_loop.rs`: on a loaded machine the 30 ms defaults fault the run (correctly); `hw_xarm.rs` and
//! `hw_ft300.rs` check them.
#![cfg(feature = "emulators")]
use control::experiments::board::{self, BoardSetup, ForceProfile};
use control::hardware::{Actuation, Arm, ForceSensor, Hardware, Truth};
use control::hw::config::{DriverHardware, HardwareConfig};
use control::hw::ft300_emulator::{Ft300Emulator, Ft300EmulatorConfig, SimulatedWrench};
use control::hw::xarm_emulator::{board_start, ArmCore, XArmEmulator, XArmEmulatorConfig};
use control::model::RobotModel;
use control::rt::Speed;
use control::sim::{SimConfig, Simulator};
use std::cell::Cell;
use std::sync::{Arc, Mutex};

/// The drivers, plus the emulator's ground truth for evaluation.
struct Evaluated {
    hw: DriverHardware,
    core: Arc<Mutex<ArmCore>>,
    last: Cell<Option<Truth>>,
}

impl Hardware for Evaluated {
    fn arm(&mut self) -> &mut dyn Arm {
        &mut self.hw.arm
    }
    fn sensor(&mut self) -> &mut dyn ForceSensor {
        &mut self.hw.sensor
    }
    fn truth(&self) -> Option<Truth> {
        if let Ok(mut core) = self.core.try_lock() {
            self.last.set(core.simulator_mut().truth());
        }
        self.last.get()
    }
}

fn run(profile: ForceProfile) -> board::BoardOutcome {
    let model = RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("urdf");
    let (q0, surface) = board_start(&model).expect("start");
    let sim = Simulator::new(
        &model,
        &SimConfig::default(),
        Box::new(surface),
        &q0,
        Actuation::Servo,
        5,
    )
    .expect("sim");
    let arm = XArmEmulator::start(sim, &model, XArmEmulatorConfig::loopback_any_ports())
        .expect("virtual arm");
    let dir = std::env::temp_dir().join(format!(
        "spinesweep-hwboard-{}-{profile:?}",
        std::process::id()
    ));
    std::fs::create_dir_all(&dir).expect("dir");
    let pty = dir.join("ft300");
    let sensor = Ft300Emulator::start(
        Ft300EmulatorConfig {
            pty: pty.clone(),
            ..Ft300EmulatorConfig::default()
        },
        Box::new(SimulatedWrench(arm.core())),
    )
    .expect("virtual sensor");
    let e = arm.endpoints();
    let text = format!(
        "arm = \"xarm\"\narm_address = \"127.0.0.1:{}\"\nforce_sensor = \"ft300\"\nserial_port = \"{}\"\n[xarm]\nreport_port = {}\nstale_periods = 10.0\n[ft300]\nstale_s = 0.2\n",
        e.command.expect("tcp").port(),
        pty.display(),
        e.report.expect("tcp").port()
    );
    let mut setup = BoardSetup::new(profile, Actuation::Servo);
    let hw = HardwareConfig::from_toml_str(&text)
        .expect("config")
        .open(&setup.controller.limits)
        .expect("drivers configure")
        .expect("real drivers");
    setup.speed = Speed::Realtime;
    let hw = Evaluated {
        hw,
        core: arm.core(),
        last: Cell::new(None),
    };
    let out = board::run_with_hardware(&model, setup, hw).expect("board run");
    sensor.shutdown();
    arm.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
    out
}

fn check(profile: ForceProfile) {
    let mut out = run(profile);
    // A starved machine (two cores shared with other test binaries or builds) can stall the
    // emulator's threads past even the relaxed freshness bounds: the drivers then rightly report
    // the link lost (0xD1) and the stroke stops. That says nothing of the control path, so such a
    // run is printed and repeated once; any other failure, or a second one, fails the test.
    let link_lost = |o: &board::BoardOutcome| {
        !o.completed
            && !o.faults.is_empty()
            && o.faults.iter().all(|f| {
                matches!(f, control::controller::Fault::External { code } if *code == control::experiments::FAULT_DISCONNECTED)
            })
    };
    if link_lost(&out) {
        eprintln!(
            "{profile:?}: the link to the emulator was lost on a loaded machine (overruns {}, faults {:?}); running once more",
            out.stats.overruns, out.faults
        );
        out = run(profile);
    }
    let ft = out.force_true;
    let fm = out.force_measured;
    eprintln!(
        "{profile:?} through the drivers: true force rms {:.3} max {:.3} N; measured rms {:.3} max {:.3} N; position rms {:.3} mm; orientation max {:.3}°; overruns {}; faults {:?}",
        ft.rms, ft.max_abs, fm.rms, fm.max_abs, out.position_mm.rms, out.orientation_max_deg, out.stats.overruns, out.faults
    );
    assert!(
        out.completed,
        "the stroke did not complete: {:?}",
        out.faults
    );
    assert_eq!(out.qp_failures, 0);
    assert!(ft.rms <= 1.0 && ft.max_abs <= 4.0, "true force {ft:?}");
    assert!(out.position_mm.rms <= 1.0, "position {:?}", out.position_mm);
    assert!(out.orientation_max_deg <= 1.0);
}

/// One test, both references in turn: each run is two emulator threads and a wall-clock loop.
#[test]
fn board_runs_through_the_drivers() {
    check(ForceProfile::Step);
    check(ForceProfile::Sine);
}
