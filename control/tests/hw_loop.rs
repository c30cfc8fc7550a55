//! Backend selection by configuration, end to end: a `[hardware]` table that points the arm at a
//! virtual xArm (loopback TCP) and the sensor at a virtual FT300 (a pty) that streams the same
//! simulated arm's sensor; the real drivers then run under the real-time loop (`control::rt`, wall
//! clock, 250 Hz) while it streams servo targets. Bounded: 375 ticks. The freshness bounds are
//! relaxed here (100 ms, 200 ms): other tests check them; this one checks the loop.
#![cfg(feature = "emulators")]
use control::hardware::{
    Actuation, Arm, ArmCommand, ArmState, CycleStatus, ForceSensor, Hardware, WrenchSample,
    MAX_JOINTS,
};
use control::hw::config::{DriverHardware, HardwareConfig};
use control::hw::ft300_emulator::{Ft300Emulator, Ft300EmulatorConfig, SimulatedWrench};
use control::hw::xarm_emulator::{board_start, XArmEmulator, XArmEmulatorConfig};
use control::model::RobotModel;
use control::rt::{self, Cycle, Flow, Speed};
use control::sim::{NoSurface, SimConfig, Simulator};

struct Ramp {
    q0: [f64; MAX_JOINTS],
    n: usize,
    arm: ArmState,
    ft: WrenchSample,
    command: ArmCommand,
    faults: Vec<(f64, CycleStatus)>,
    samples: Vec<[f64; 6]>,
}

const RAMP_RAD: f64 = 0.05;

impl Cycle<DriverHardware> for Ramp {
    fn read(&mut self, t: f64, hw: &mut DriverHardware) {
        let s = hw.arm().read(t, &mut self.arm);
        if s.is_fault() && self.faults.len() < self.faults.capacity() {
            self.faults.push((t, s));
        }
        let s = hw.sensor().read(t, &mut self.ft);
        if s == CycleStatus::Ok && self.samples.len() < self.samples.capacity() {
            let w = self.ft.wrench;
            self.samples.push([w[0], w[1], w[2], w[3], w[4], w[5]]);
        }
        if s.is_fault() && self.faults.len() < self.faults.capacity() {
            self.faults.push((t, s));
        }
    }

    fn update(&mut self, t: f64) -> Flow {
        let s = (t / 1.0).min(1.0);
        let mut q = self.q0;
        q[0] += RAMP_RAD * s * s * (3.0 - 2.0 * s);
        self.command = ArmCommand::Servo { n: self.n, q };
        Flow::Continue
    }

    fn write(&mut self, t: f64, hw: &mut DriverHardware) {
        let s = hw.arm().write(t, &self.command);
        if s.is_fault() && self.faults.len() < self.faults.capacity() {
            self.faults.push((t, s));
        }
    }
}

#[test]
fn drivers_selected_by_configuration_run_under_the_real_time_loop() {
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
        3,
    )
    .expect("sim");
    let arm = XArmEmulator::start(sim, &model, XArmEmulatorConfig::loopback_any_ports())
        .expect("virtual arm");
    let dir = std::env::temp_dir().join(format!("spinesweep-hwloop-{}", std::process::id()));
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
    let cfg = HardwareConfig::from_toml_str(&text).expect("config");
    let mut hw = cfg
        .open(&control::controller::LimitsConfig::default())
        .expect("drivers configure")
        .expect("real drivers");
    hw.arm.activate(Actuation::Servo).expect("servo mode");

    let n = q0.len();
    let mut q = [0.0; MAX_JOINTS];
    q[..n].copy_from_slice(&q0);
    let cycle = Ramp {
        q0: q,
        n,
        arm: ArmState::new(n),
        ft: WrenchSample::default(),
        command: ArmCommand::Hold,
        faults: Vec::with_capacity(64),
        samples: Vec::with_capacity(1000),
    };
    let handle = rt::spawn(0.004, Speed::Realtime, 375, None, hw, cycle).expect("rt thread");
    let (stats, mut hw, cycle) = handle.join().expect("loop");
    assert!(cycle.faults.is_empty(), "faults: {:?}", cycle.faults);
    assert_eq!(stats.ticks, 375);
    // 1.5 s of a 100 Hz stream.
    assert!(
        cycle.samples.len() >= 130,
        "{} sensor samples",
        cycle.samples.len()
    );
    let status = arm.status();
    assert!(
        (status.q[0] - (q0[0] + RAMP_RAD)).abs() < 0.01,
        "arm at {} for {}",
        status.q[0],
        q0[0] + RAMP_RAD
    );
    // The sensor the driver reads is the simulated arm's own: the tool's weight and the bias.
    let truth = arm.core().lock().expect("core").ft300_wrench();
    let last = &cycle.samples[cycle.samples.len() - 20..];
    for i in 0..3 {
        let mean = last.iter().map(|s| s[i]).sum::<f64>() / last.len() as f64;
        assert!(
            (mean - truth[i]).abs() < 0.5,
            "axis {i}: driver {mean}, simulation {}",
            truth[i]
        );
    }
    hw.arm.deactivate().expect("deactivate arm");
    hw.sensor.deactivate().expect("stop the stream");
    drop(hw);
    sensor.shutdown();
    arm.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
}
