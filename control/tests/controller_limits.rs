//! The limits of `[controller.limits]` (issue 10, requirement 5): no servo target within
//! `joint_margin_rad` of a joint's position limit, or placing the probe outside the workspace box,
//! is ever written to the arm.
//! (a) servo: a reference driven up out of the box faults with `Fault::Workspace` (axis z, the value
//!     beyond the face) and the safe state; every command written, before and after, is checked;
//! (b) servo: a reference driven sideways until joint 1 nears its (narrowed) limit faults with
//!     `Fault::JointLimit`; the safe state's back-off, which would turn joint 1 further, stops
//!     (holds) instead of crossing; every command written is checked;
//! (c) torque: no position target, so the measured state is held to the box: the fault comes on the
//!     first tick the measured probe is outside, and the safe state follows;
//! (d) the configuration: the force cap `f_cap` (default 20 N, at most 25 N), the limits' shapes,
//!     non-finite numbers, unknown fields — each refused at load, naming the field;
//! (e) the default box holds every shipped phantom's scan poses (park, the line ±20 mm, pressed)
//!     and the board stroke with 2 cm to spare, so normal runs never meet it;
//! (f) servo (issue 20, requirement 7): a reference that jumps 10 cm would need joint
//!     accelerations far beyond `joint_accel_max_rad_s2`: the QP's output faults
//!     (`Fault::JointAccel`) instead of being sent, and the safe state's own targets, from the
//!     motion the fault caught, stay within every joint's velocity and acceleration limits.
use control::controller::{
    Controller, ControllerConfig, Fault, LimitsConfig, Mode, Reference, FORCE_CAP_MAX_N,
};
use control::experiments::board::paper_rotation;
use control::hardware::{Actuation, ArmCommand, ArmState, Hardware, WrenchSample};
use control::model::{ModelData, RobotModel};
use control::sim::{NoSurface, SimConfig, Simulator};
use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};

mod common;

const URDF: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/robots/xarm6.urdf");

fn model() -> RobotModel {
    RobotModel::from_urdf_file(URDF).expect("config/robots/xarm6.urdf loads")
}

/// The arm with joint 1's limits narrowed to ±`limit` rad (the vendor's are ±2π).
fn model_with_joint1_limit(limit: f64) -> RobotModel {
    let text = std::fs::read_to_string(URDF).expect("urdf");
    let old =
        r#"<limit effort="50.0" lower="-6.28318530718" upper="6.28318530718" velocity="3.14"/>"#;
    assert_eq!(text.matches(old).count(), 1, "joint 1's limit line");
    let new = format!(r#"<limit effort="50.0" lower="-{limit}" upper="{limit}" velocity="3.14"/>"#);
    let m = RobotModel::from_urdf_str(&text.replace(old, &new)).expect("parses");
    assert_eq!(m.joints()[0].upper, limit);
    m
}

/// In free space in front of the arm, probe along base +x (the paper's `R_d`).
fn start_pose(z: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.42, 0.0, z),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(paper_rotation())),
    )
}

fn ik(model: &RobotModel, target: &Isometry3<f64>) -> Vec<f64> {
    let probe = model.frame_id("probe").expect("probe frame");
    control::ik::solve(model, probe, target, &[0.0, -0.3, -1.2, 0.0, 1.5, 0.0])
        .expect("the pose is reachable")
}

/// The controller against the simulator (free space), every command written kept.
struct Rig {
    sim: Simulator,
    ctrl: Controller,
    arm: ArmState,
    ft: WrenchSample,
    cmd: ArmCommand,
    k: u64,
    period: f64,
    written: Vec<ArmCommand>,
    faults: Vec<(f64, Fault)>,
}

impl Rig {
    fn new(model: &RobotModel, q0: &[f64], actuation: Actuation, cfg: ControllerConfig) -> Self {
        let plant = self::model();
        let sim = Simulator::new(
            &plant,
            &SimConfig::default(),
            Box::new(NoSurface),
            q0,
            actuation,
            5,
        )
        .expect("sim");
        let mut ctrl = Controller::new(model.clone(), cfg, actuation, q0).expect("controller");
        ctrl.set_posture(q0);
        Self {
            sim,
            ctrl,
            arm: ArmState::new(model.nv()),
            ft: WrenchSample::default(),
            cmd: ArmCommand::Hold,
            k: 0,
            period: actuation.period_s(),
            written: Vec::new(),
            faults: Vec::new(),
        }
    }

    fn t(&self) -> f64 {
        self.k as f64 * self.period
    }

    fn step(&mut self, reference: &Reference) -> Mode {
        let t = self.t();
        self.sim.arm().read(t, &mut self.arm);
        self.sim.sensor().read(t, &mut self.ft);
        let r = self
            .ctrl
            .tick(t, &self.arm, &self.ft, reference, &mut self.cmd);
        if let Some(f) = r.fault {
            self.faults.push((t, f));
        }
        self.sim.arm().write(t, &self.cmd);
        self.written.push(self.cmd);
        self.k += 1;
        r.mode
    }

    /// The true probe position (the plant's kinematics are the model's).
    fn probe_position(&self) -> Vector3<f64> {
        self.sim
            .truth()
            .expect("truth")
            .probe_pose
            .translation
            .vector
    }
}

/// A reference moving from `from` at `velocity` (m/s), orientation held; zeroes the sensor first.
fn moving(from: &Isometry3<f64>, velocity: Vector3<f64>, t: f64) -> Reference {
    let mut r = Reference::hold(from);
    r.zero_sensor = t < 0.3;
    let moving_t = (t - 0.3).max(0.0);
    r.position += velocity * moving_t;
    if t >= 0.3 {
        r.velocity = velocity;
    }
    r
}

/// Every servo target written: finite, each joint inside its limits less the margin, and the probe
/// (forward kinematics of the target) inside the box. Returns the number of servo targets.
fn check_every_target(model: &RobotModel, limits: &LimitsConfig, written: &[ArmCommand]) -> usize {
    let probe = model.frame_id("probe").expect("probe");
    let mut data = ModelData::new(model);
    let mut servo = 0;
    for (k, c) in written.iter().enumerate() {
        let ArmCommand::Servo { n, q } = c else {
            continue;
        };
        servo += 1;
        let q = &q[..*n];
        for (j, (v, info)) in q.iter().zip(model.joints()).enumerate() {
            assert!(
                *v >= info.lower + limits.joint_margin_rad
                    && *v <= info.upper - limits.joint_margin_rad,
                "command {k}: joint {j} target {v} rad is within {} rad of [{}, {}]",
                limits.joint_margin_rad,
                info.lower,
                info.upper
            );
        }
        model.forward_kinematics(&mut data, q);
        let p = model.frame_pose(&data, probe).translation.vector;
        for a in 0..3 {
            assert!(
                p[a] >= limits.workspace_min_m[a] && p[a] <= limits.workspace_max_m[a],
                "command {k}: the target puts the probe at {p:?}, outside the box on axis {a}"
            );
        }
    }
    servo
}

#[test]
fn servo_a_reference_out_of_the_box_faults_before_any_target_leaves_it() {
    let m = model();
    let start = start_pose(0.30);
    let q0 = ik(&m, &start);
    let mut cfg = ControllerConfig::default();
    // The top of the box 6 cm above the start; the reference climbs at 5 cm/s for 3 s (15 cm).
    cfg.limits.workspace_max_m[2] = 0.36;
    let limits = cfg.limits.clone();
    let mut rig = Rig::new(&m, &q0, Actuation::Servo, cfg);
    let v = Vector3::new(0.0, 0.0, 0.05);
    while rig.t() < 3.3 {
        let r = moving(&start, v, rig.t());
        rig.step(&r);
    }
    let (t_fault, fault) = *rig.faults.first().expect("the box faults");
    match fault {
        Fault::Workspace {
            axis,
            position_m,
            bound_m,
        } => {
            assert_eq!(axis, 2, "{fault:?}");
            assert_eq!(bound_m, 0.36);
            assert!(position_m > 0.36 && position_m < 0.362, "{fault:?}");
        }
        other => panic!("not a workspace fault: {other:?}"),
    }
    // It faulted when the probe got there (≈ 1.2 s of climbing), not before.
    assert!(t_fault > 1.3 && t_fault < 1.8, "fault at {t_fault} s");
    assert_eq!(rig.ctrl.mode(), Mode::Safe);
    let servo = check_every_target(&m, &limits, &rig.written);
    // ≈ 380 targets: the climb's, then the back-off's (it follows the arm out, which here is up
    // toward the face) until the next would cross the face, then the arm holds.
    assert!(servo > 300, "{servo} servo targets");
    // The arm itself stayed below the face (the servo follows its targets).
    let p = rig.probe_position();
    assert!(p.z < 0.362, "the probe is at {p:?}");
}

#[test]
fn servo_a_joint_driven_to_its_limit_faults_and_the_back_off_stops_short() {
    // Joint 1 (the base) limited to ±0.4 rad: with the 0.05 rad margin no target beyond 0.35 rad.
    let m = model_with_joint1_limit(0.4);
    let start = start_pose(0.30);
    let q0 = ik(&m, &start);
    assert!(q0[0].abs() < 0.05, "q0 {q0:?}");
    let cfg = ControllerConfig {
        limits: LimitsConfig {
            workspace_min_m: [-1.0; 3],
            workspace_max_m: [1.0; 3],
            ..LimitsConfig::default()
        },
        ..ControllerConfig::default()
    };
    let limits = cfg.limits.clone();
    let mut rig = Rig::new(&m, &q0, Actuation::Servo, cfg);
    // Sideways at 5 cm/s: y = 0.42 tan(0.35) ≈ 0.153 m is reached after ≈ 3 s.
    let v = Vector3::new(0.0, 0.05, 0.0);
    while rig.t() < 5.5 {
        let r = moving(&start, v, rig.t());
        rig.step(&r);
    }
    let (_, fault) = *rig.faults.first().expect("the joint limit faults");
    match fault {
        Fault::JointLimit {
            joint,
            q_rad,
            bound_rad,
        } => {
            assert_eq!(joint, 0, "{fault:?}");
            assert!((bound_rad - 0.35).abs() < 1e-12, "{fault:?}");
            assert!(q_rad > 0.35 && q_rad < 0.352, "{fault:?}");
        }
        other => panic!("not a joint-limit fault: {other:?}"),
    }
    assert_eq!(rig.ctrl.mode(), Mode::Safe);
    check_every_target(&m, &limits, &rig.written);
    // Backing off along the probe axis (−x here) at constant y turns joint 1 further, so the safe
    // state stopped short of the margin and held, and said so once.
    assert!(
        rig.written
            .iter()
            .rev()
            .take(100)
            .all(|c| *c == ArmCommand::Hold),
        "the safe state holds at the margin"
    );
    assert_eq!(rig.faults.len(), 2, "{:?}", rig.faults);
    assert!(matches!(
        rig.faults[1].1,
        Fault::JointLimit { joint: 0, .. }
    ));
}

/// The rates of every servo target written: (largest joint speed over its URDF limit, largest
/// joint acceleration over `joint_accel_max_rad_s2`), from the targets alone.
fn target_rates(m: &RobotModel, limits: &LimitsConfig, written: &[ArmCommand]) -> (f64, f64) {
    let targets: Vec<_> = written
        .iter()
        .map(|c| match c {
            ArmCommand::Servo { q, .. } => Some(*q),
            _ => None,
        })
        .collect();
    common::rates::check_rates(
        m,
        limits.joint_accel_max_rad_s2,
        &targets,
        Actuation::Servo.period_s(),
    )
}

/// Moving up at 2 cm/s, then the reference jumps 10 cm further up: K_P·e alone asks 90 m/s² of
/// the probe, several times what the joints may do. The arm follows as fast as its limits allow
/// (the QP's accelerations scaled down together for the ticks that ask too much), no target
/// moves or accelerates a joint beyond its limit, and the probe gets there.
#[test]
fn servo_a_reference_jump_that_demands_too_much_is_followed_within_the_joint_rates() {
    let m = model();
    let start = start_pose(0.30);
    let q0 = ik(&m, &start);
    let cfg = ControllerConfig::default();
    let limits = cfg.limits.clone();
    assert_eq!(limits.joint_accel_max_rad_s2, 20.0);
    let mut rig = Rig::new(&m, &q0, Actuation::Servo, cfg);
    let v = Vector3::new(0.0, 0.0, 0.02);
    while rig.t() < 0.8 {
        let r = moving(&start, v, rig.t());
        rig.step(&r);
        assert_eq!(rig.ctrl.accel_saturated_ticks(), 0, "before the jump");
    }
    assert!(rig.faults.is_empty(), "{:?}", rig.faults);
    let before = rig.written.len();
    let t_jump = rig.t();
    // (and stops there: a still target the probe can be measured against)
    let mut jumped = moving(&start, v, t_jump);
    jumped.position.z += 0.10;
    jumped.velocity = Vector3::zeros();
    let mut saturated = 0;
    while rig.t() < t_jump + 2.0 {
        rig.step(&jumped);
        saturated = saturated.max(rig.ctrl.accel_saturated_ticks());
    }
    assert!(
        saturated >= 2,
        "the jump asked for no more than the limit: {saturated} ticks"
    );
    assert!(rig.faults.is_empty(), "{:?}", rig.faults);
    assert_eq!(rig.ctrl.mode(), Mode::Running);
    check_every_target(&m, &limits, &rig.written);
    let (v_frac, a_frac) = target_rates(&m, &limits, &rig.written);
    assert!(v_frac < 1.0 && a_frac <= 1.0 + 1e-6, "{v_frac} {a_frac}");
    // Scaled, not dropped: the accelerations of the saturated ticks are at the limit.
    let (_, a_jump) = target_rates(&m, &limits, &rig.written[before - 2..before + 4]);
    assert!(
        a_jump > 0.999,
        "the jump's targets accelerate at {a_jump} of the limit"
    );
    let err_mm = (rig.probe_position() - jumped.position).norm() * 1e3;
    assert!(
        err_mm < 1.0,
        "the probe is {err_mm} mm from the jumped reference"
    );
}

/// A reference running away at 2 m/s, which no joint of the arm can keep up with: the QP's
/// accelerations stay scaled to the limit past `ACCEL_SATURATION_MAX_S` (or a joint reaches its
/// speed limit first), a fault, and the safe state's ramp takes over within the same rates.
#[test]
fn servo_a_reference_the_arm_cannot_follow_faults_and_every_target_keeps_the_rates() {
    let m = model();
    let start = start_pose(0.30);
    let q0 = ik(&m, &start);
    let cfg = ControllerConfig::default();
    let limits = cfg.limits.clone();
    let mut rig = Rig::new(&m, &q0, Actuation::Servo, cfg);
    while rig.t() < 0.5 {
        let r = moving(&start, Vector3::zeros(), rig.t());
        rig.step(&r);
    }
    let t0 = rig.t();
    let run = |t: f64| {
        let mut r = moving(&start, Vector3::zeros(), t);
        r.position.z += 2.0 * (t - t0);
        r.velocity = Vector3::new(0.0, 0.0, 2.0);
        r
    };
    while rig.t() < t0 + 2.0 {
        let r = run(rig.t());
        rig.step(&r);
    }
    let (t_fault, fault) = *rig.faults.first().expect("a runaway reference faults");
    match fault {
        Fault::JointAccel {
            qdd_rad_s2,
            limit_rad_s2,
            ..
        } => {
            assert_eq!(limit_rad_s2, 20.0);
            assert!(qdd_rad_s2.abs() > 20.0, "{fault:?}");
            assert!(
                t_fault - t0 > control::controller::ACCEL_SATURATION_MAX_S - 1e-9,
                "faulted {} s after the start: a transient, not a lasting demand",
                t_fault - t0
            );
        }
        Fault::JointSpeed { .. } => {}
        other => panic!("not a joint rate fault: {other:?}"),
    }
    assert!(
        t_fault - t0 < 0.5,
        "faulted only {} s after the start",
        t_fault - t0
    );
    assert_eq!(rig.ctrl.mode(), Mode::Safe);
    check_every_target(&m, &limits, &rig.written);
    let (v_frac, a_frac) = target_rates(&m, &limits, &rig.written);
    assert!(v_frac < 1.0 && a_frac <= 1.0 + 1e-6, "{v_frac} {a_frac}");
}

#[test]
fn torque_the_measured_probe_outside_the_box_faults_at_once() {
    let m = model();
    let start = start_pose(0.30);
    let q0 = ik(&m, &start);
    let mut cfg = ControllerConfig::default();
    cfg.limits.workspace_max_m[2] = 0.34;
    let mut rig = Rig::new(&m, &q0, Actuation::Torque, cfg);
    let v = Vector3::new(0.0, 0.0, 0.05);
    let probe = m.frame_id("probe").expect("probe");
    let mut data = ModelData::new(&m);
    // The probe's height at the measured joints, tick by tick, as the controller read them.
    let mut measured_z = Vec::new();
    while rig.t() < 2.5 && rig.faults.is_empty() {
        let r = moving(&start, v, rig.t());
        rig.step(&r);
        m.forward_kinematics(&mut data, rig.arm.q());
        measured_z.push(m.frame_pose(&data, probe).translation.vector.z);
    }
    let (_, fault) = *rig.faults.first().expect("the box faults");
    let Fault::Workspace {
        axis: 2,
        position_m,
        bound_m,
    } = fault
    else {
        panic!("not a workspace fault on z: {fault:?}");
    };
    assert_eq!(bound_m, 0.34);
    let (last, before) = measured_z.split_last().expect("ticks");
    assert!(
        (position_m - last).abs() < 1e-12 && *last > 0.34,
        "{fault:?}"
    );
    assert!(
        before.iter().all(|z| *z <= 0.34),
        "faulted on the first tick outside"
    );
    assert!(before.len() > 1000, "climbed for {} ticks", before.len());
    assert_eq!(rig.ctrl.mode(), Mode::Safe);
    for _ in 0..250 {
        let r = moving(&start, v, rig.t());
        assert_eq!(rig.step(&r), Mode::Safe);
    }
    assert!(matches!(rig.cmd, ArmCommand::Torque { .. }));
}

#[test]
fn the_default_limits_leave_room_and_are_in_the_shipped_config() {
    let c = ControllerConfig::default();
    assert_eq!(c.safe.force_cap_n, 20.0);
    assert_eq!(c.limits.joint_margin_rad, 0.05);
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/default.toml"
    ))
    .expect("default.toml");
    let shipped = ControllerConfig::from_config_file_str(&text).expect("loads");
    assert_eq!(shipped.limits, c.limits);
    assert_eq!(
        toml::to_string(&shipped).expect("toml"),
        toml::to_string(&c).expect("toml")
    );
}

#[test]
fn the_configuration_is_refused_outside_the_rules_naming_the_field() {
    let ok = |t: &str| ControllerConfig::from_config_file_str(t);
    assert!(ok("").is_ok());
    // The force cap: at most 25 N; force_max_n at most the cap.
    assert_eq!(FORCE_CAP_MAX_N, 25.0);
    assert!(
        ok("[controller]\nforce_max_n = 25.0\n[controller.safe]\nforce_cap_n = 25.0\n").is_ok()
    );
    for (text, field) in [
        ("[controller.safe]\nforce_cap_n = 25.5\n", "force_cap_n"),
        ("[controller.safe]\nforce_cap_n = 0.0\n", "force_cap_n"),
        ("[controller.safe]\nforce_cap_n = nan\n", "force_cap_n"),
        ("[controller.safe]\nforce_cap_n = 15.0\n", "force_max_n"),
        ("[controller]\nforce_max_n = inf\n", "force_max_n"),
        (
            "[controller.limits]\njoint_margin_rad = -0.01\n",
            "joint_margin_rad",
        ),
        (
            "[controller.limits]\njoint_margin_rad = 0.6\n",
            "joint_margin_rad",
        ),
        (
            "[controller.limits]\nworkspace_min_m = [0.7, -0.2, 0.0]\n",
            "workspace_min_m[0]",
        ),
        (
            "[controller.limits]\nworkspace_max_m = [0.7, 0.2, nan]\n",
            "workspace_max_m[2]",
        ),
        ("[controller.limits]\nworkspace_box = 1\n", "workspace_box"),
        (
            "[controller.gains]\nposition_kp = [900.0, nan, 900.0]\n",
            "gains.position_kp[1]",
        ),
        (
            "[controller.admittance]\nmax_speed_m_per_s = inf\n",
            "admittance.max_speed_m_per_s",
        ),
    ] {
        let e = ok(text).expect_err(text);
        assert!(e.to_string().contains(field), "{text}: {e}");
    }
}

#[test]
fn a_joint_margin_that_swallows_a_joint_range_is_refused() {
    let m = model_with_joint1_limit(0.04);
    let q0 = vec![0.0, -0.3, -1.2, 0.0, 1.5, 0.0];
    let e = Controller::new(m, ControllerConfig::default(), Actuation::Servo, &q0)
        .err()
        .expect("refused");
    assert!(e.to_string().contains("joint_margin_rad"), "{e}");
}

#[test]
fn the_default_box_holds_every_shipped_phantom_scan_and_the_board_stroke() {
    use control::phantom::{Phantom, ProbePlacement};
    let l = LimitsConfig::default();
    let inside = |p: &Vector3<f64>, room: f64| {
        (0..3).all(|a| p[a] >= l.workspace_min_m[a] + room && p[a] <= l.workspace_max_m[a] - room)
    };
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/phantoms");
    let phantoms = Phantom::load_dir(dir).expect("the shipped phantoms");
    assert_eq!(phantoms.len(), 4);
    for ph in &phantoms {
        let len = ph.spine_length_m();
        let mut s = 0.0;
        while s <= len + 1e-9 {
            // The park pose 80 mm off the skin, the line ±20 mm and pressed 8 mm (the reach
            // check's poses), with 2 cm to spare.
            for (lateral_m, press_m) in [(0.0, -0.08), (-0.02, 0.008), (0.0, 0.008), (0.02, 0.008)]
            {
                let pose = ph.probe_pose(&ProbePlacement {
                    s_m: s,
                    lateral_m,
                    press_m,
                    ..Default::default()
                });
                let p = pose.translation.vector;
                assert!(inside(&p, 0.02), "{}: s = {s:.2} m at {p:?}", ph.name());
            }
            s += 0.01;
        }
    }
    // The board experiment: x = 0.45 m, from below z = 0.15 m (the pre-roll) to 0.45 m.
    for z in [0.10, 0.15, 0.30, 0.45] {
        assert!(
            inside(&Vector3::new(0.445, 0.0, z), 0.02),
            "board at z = {z}"
        );
    }
}
