//! Issue 10, requirements 4 and 7 on the service's own loop in real time: too many overruns in a
//! row fault the running scan (a backend whose cycle has become slower than the period, as on a
//! machine taken over by another process), and a scan refuses to start while the force sensor sends
//! nothing, saying why.
use control::controller::Fault;
use control::hardware::{
    Actuation, Arm, CycleStatus, ForceSensor, Hardware, HardwareError, Truth, WrenchSample,
};
use control::model::RobotModel;
use control::phantom::{Phantom, ProbePlacement};
use control::rt::Speed;
use control::service::{
    CommandError, RobotService, ScanEnd, ScanRequest, ServiceConfig, ServiceEvent,
};
use control::sim::Simulator;
use std::time::{Duration, Instant};

fn setup() -> (ServiceConfig, Simulator) {
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let model =
        RobotModel::from_urdf_file(format!("{root}/config/robots/xarm6.urdf")).expect("urdf");
    let phantom =
        Phantom::from_file(format!("{root}/config/phantoms/straight.toml")).expect("phantom");
    let probe = model.frame_id("probe").expect("probe frame");
    let reach = phantom.reach_report(&model, probe).expect("reach");
    let park = phantom.probe_pose(&ProbePlacement {
        press_m: -0.08,
        ..Default::default()
    });
    let q0 = control::ik::solve(&model, probe, &park, &reach.q[0]).expect("ik");
    let mut cfg = ServiceConfig::new(model.clone(), phantom.clone(), Actuation::Servo);
    cfg.speed = Speed::Realtime;
    let sim = Simulator::new(
        &model,
        &cfg.sim,
        Box::new(phantom.surface().clone()),
        &q0,
        Actuation::Servo,
        1,
    )
    .expect("sim");
    (cfg, sim)
}

/// The simulator, with every cycle made slower than the period once `slow_after` has passed.
struct Slow {
    sim: Simulator,
    start: Instant,
    slow_after: Duration,
}

impl Hardware for Slow {
    fn arm(&mut self) -> &mut dyn Arm {
        if self.start.elapsed() > self.slow_after {
            // Called twice a cycle (read and write): 2 × 5 ms, more than two 4 ms periods, so that
            // every cycle misses its deadline even after the loop skips the missed ones.
            std::thread::sleep(Duration::from_millis(5));
        }
        self.sim.arm()
    }
    fn sensor(&mut self) -> &mut dyn ForceSensor {
        self.sim.sensor()
    }
    fn truth(&self) -> Option<Truth> {
        self.sim.truth()
    }
}

#[test]
fn consecutive_overruns_fault_the_scan() {
    let (cfg, sim) = setup();
    let mut req = ScanRequest::new(1, 10.0);
    req.length_m = Some(0.02);
    let hw = Slow {
        sim,
        start: Instant::now(),
        slow_after: Duration::from_secs(2),
    };
    let svc = RobotService::start_with_scan_on(cfg, req, Box::new(hw)).expect("service");
    let t0 = Instant::now();
    let result = loop {
        match svc.wait_event(Duration::from_millis(200)) {
            Some(ServiceEvent::ScanFinished(r)) => break r,
            Some(ServiceEvent::Frame(f)) => svc.recycle(f.frame),
            Some(_) | None => assert!(t0.elapsed() < Duration::from_secs(60), "no end"),
        }
    };
    let stats = svc.shutdown().expect("stats");
    eprintln!(
        "end {:?}, faults {:?}, overruns {}",
        result.end, result.faults, stats.overruns
    );
    assert!(
        matches!(result.end, ScanEnd::Faulted { fault: Fault::Overruns { count } } if count > 10),
        "{:?}",
        result.end
    );
    assert!(stats.overruns > 10);
}

/// A force sensor that never delivers a sample.
struct Dead(WrenchSample);

impl ForceSensor for Dead {
    fn configure(&mut self) -> Result<(), HardwareError> {
        Ok(())
    }
    fn deactivate(&mut self) -> Result<(), HardwareError> {
        Ok(())
    }
    fn read(&mut self, _t: f64, sample: &mut WrenchSample) -> CycleStatus {
        *sample = self.0;
        CycleStatus::Stale
    }
}

struct DeadSensor {
    sim: Simulator,
    dead: Dead,
}

impl Hardware for DeadSensor {
    fn arm(&mut self) -> &mut dyn Arm {
        self.sim.arm()
    }
    fn sensor(&mut self) -> &mut dyn ForceSensor {
        &mut self.dead
    }
}

#[test]
fn a_scan_refuses_to_start_while_the_sensor_sends_nothing() {
    let (cfg, sim) = setup();
    let hw = DeadSensor {
        sim,
        dead: Dead(WrenchSample::default()),
    };
    let svc = RobotService::start_on(cfg, Box::new(hw)).expect("service");
    std::thread::sleep(Duration::from_millis(200));
    let err = svc
        .start_scan(ScanRequest::new(1, 10.0), Duration::from_secs(2))
        .expect_err("refused");
    assert_eq!(
        err,
        CommandError::Refused("the force sensor sends no data"),
        "{err}"
    );
    svc.shutdown();
}
