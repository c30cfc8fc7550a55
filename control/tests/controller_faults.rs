//! Faults and the closed loop's basic directions:
//! (a) a QP that Clarabel finds infeasible gives `Fault::QpFailed` and the safe state, whose next
//!     ticks ramp the force down and back the probe off along its −z (torque and servo actuation;
//!     the infeasibility comes from a demanded normal acceleration far beyond the joints' effort
//!     limits, or from effort limits far below gravity);
//! (b) a non-finite measurement (wrench, q or q̇) gives `Fault::NonFiniteMeasurement` and the safe
//!     state, never a panic;
//! (c) the orientation error's sign: 3° away from `R_d` in free space, the closed loop (torque
//!     actuation) brings the angle below 0.05° within 1 s;
//! (d) a 5 → 15 N force step on the board settles within 5 % in under 1 s (torque actuation).

use control::controller::qp::QpStatus;
use control::controller::{
    Controller, ControllerConfig, Fault, Mode, NormalReference, Reference, TickReport,
};
use control::experiments::board::paper_rotation;
use control::hardware::{Actuation, ArmCommand, ArmState, Hardware, Truth, WrenchSample};
use control::model::RobotModel;
use control::sim::{ContactMaterial, FlatBoard, NoSurface, SimConfig, Simulator, Surface};
use control::so3;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

const BOARD_X: f64 = 0.45;
const URDF: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/robots/xarm6.urdf");

fn model() -> RobotModel {
    RobotModel::from_urdf_file(URDF).expect("config/robots/xarm6.urdf loads")
}

fn pose(p: Vector3<f64>, r: Matrix3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(p),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    )
}

/// In front of the board (4 mm away), probe along base +x, with the paper's `R_d`.
fn board_pose() -> Isometry3<f64> {
    pose(Vector3::new(BOARD_X - 0.004, 0.0, 0.3), paper_rotation())
}

fn ik(model: &RobotModel, target: &Isometry3<f64>) -> Vec<f64> {
    let probe = model.frame_id("probe").expect("probe frame");
    control::ik::solve(model, probe, target, &[0.0, -0.3, -1.2, 0.0, 1.5, 0.0])
        .expect("the pose is reachable")
}

fn board() -> Box<dyn Surface> {
    Box::new(
        FlatBoard::new(
            Vector3::new(BOARD_X, 0.0, 0.0),
            -Vector3::x(),
            ContactMaterial::rigid_board(),
        )
        .expect("board"),
    )
}

/// The controller ticking against the simulator, as the real-time loop drives it.
struct Rig {
    sim: Simulator,
    ctrl: Controller,
    arm: ArmState,
    ft: WrenchSample,
    cmd: ArmCommand,
    k: u64,
    period: f64,
}

impl Rig {
    /// `plant_model` drives the simulator, `ctrl_model` the controller (they may differ in limits).
    fn new(
        plant_model: &RobotModel,
        ctrl_model: &RobotModel,
        sim_cfg: &SimConfig,
        surface: Box<dyn Surface>,
        q0: &[f64],
        actuation: Actuation,
        cfg: ControllerConfig,
    ) -> Self {
        let sim = Simulator::new(plant_model, sim_cfg, surface, q0, actuation, 3).expect("sim");
        let mut ctrl = Controller::new(ctrl_model.clone(), cfg, actuation, q0).expect("controller");
        ctrl.set_posture(q0);
        Self {
            sim,
            ctrl,
            arm: ArmState::new(plant_model.nv()),
            ft: WrenchSample::default(),
            cmd: ArmCommand::Hold,
            k: 0,
            period: actuation.period_s(),
        }
    }

    fn on_board(actuation: Actuation) -> Self {
        let m = model();
        let q0 = ik(&m, &board_pose());
        Self::new(
            &m,
            &m,
            &SimConfig::default(),
            board(),
            &q0,
            actuation,
            ControllerConfig::default(),
        )
    }

    fn t(&self) -> f64 {
        self.k as f64 * self.period
    }

    fn truth(&self) -> Truth {
        self.sim.truth().expect("the simulator has truth")
    }

    /// Reads the hardware; `corrupt` may alter the measurements before the controller sees them.
    fn step_with(
        &mut self,
        reference: &Reference,
        corrupt: impl FnOnce(&mut ArmState, &mut WrenchSample),
    ) -> TickReport {
        let t = self.t();
        self.sim.arm().read(t, &mut self.arm);
        self.sim.sensor().read(t, &mut self.ft);
        let (mut arm, mut ft) = (self.arm, self.ft);
        corrupt(&mut arm, &mut ft);
        let report = self.ctrl.tick(t, &arm, &ft, reference, &mut self.cmd);
        self.sim.arm().write(t, &self.cmd);
        self.k += 1;
        report
    }

    fn step(&mut self, reference: &Reference) -> TickReport {
        self.step_with(reference, |_, _| {})
    }

    /// Zeroes the sensor in the air (0.3 s), approaches the board at 10 mm/s and ramps the force to
    /// `force_n` over 0.5 s, then holds it for `hold_s`. Returns the reference in use at the end.
    fn press(&mut self, force_n: f64, hold_s: f64) -> Reference {
        let mut reference = Reference::hold(&board_pose());
        reference.zero_sensor = true;
        while self.t() < 0.3 {
            assert_eq!(self.step(&reference).mode, Mode::Running);
        }
        reference.zero_sensor = false;
        reference.normal = NormalReference::Velocity {
            speed_m_per_s: 0.01,
        };
        let t_touch = loop {
            let r = self.step(&reference);
            assert_eq!(r.mode, Mode::Running, "fault {:?} in the air", r.fault);
            if r.measured_force_n > 1.0 {
                break self.t();
            }
            assert!(self.t() < 2.0, "the probe did not touch the board");
        };
        let ramp_s = 0.5;
        while self.t() - t_touch < ramp_s + hold_s {
            let s = ((self.t() - t_touch) / ramp_s).clamp(0.0, 1.0);
            reference.normal = NormalReference::Force {
                force_n: 1.0 + (force_n - 1.0) * s * s * (3.0 - 2.0 * s),
                rate_n_per_s: if s < 1.0 {
                    (force_n - 1.0) * 6.0 * s * (1.0 - s) / ramp_s
                } else {
                    0.0
                },
            };
            let r = self.step(&reference);
            assert_eq!(r.mode, Mode::Running, "fault {:?} on the board", r.fault);
        }
        reference
    }
}

/// How long the safe state gets to take the force off and back away. Servo: 1 s. Torque: 1.5 s,
/// because of a library weakness (see `torque_safe_state_backs_off_within_one_second`): the torque
/// safe state compensates gravity with the nominal model only, without the disturbance observer's
/// estimate, so the plant's model error keeps pressing for ~0.6 s after the force ramp has ended.
fn back_off_window_s(actuation: Actuation) -> f64 {
    match actuation {
        Actuation::Torque => 1.5,
        _ => 1.0,
    }
}

/// After a fault at the rig's current tick, runs the safe state for `window_s` (with `reference`
/// still asking for whatever it asked) and checks it: every tick in `Mode::Safe` with no new fault, a
/// real command (not `Hold`) of the actuation's kind, the pressing force ramped to ~0 and the probe
/// backed off along its own −z, without sliding sideways or turning.
fn check_safe_back_off(rig: &mut Rig, reference: &Reference, label: &str, window_s: f64) {
    let truth0 = rig.truth();
    let p0 = truth0.probe_pose.translation.vector;
    let r0 = truth0.probe_pose.rotation.to_rotation_matrix().into_inner();
    let z0 = r0.column(2).into_owned();
    let t0 = rig.t();
    let mut max_force_late = 0.0f64;
    let mut min_back = f64::INFINITY;
    while rig.t() < t0 + window_s {
        let r = rig.step(reference);
        assert_eq!(
            r.mode,
            Mode::Safe,
            "{label}: left the safe state at t = {}",
            rig.t()
        );
        assert_eq!(r.fault, None, "{label}: a new fault in the safe state");
        match (rig.ctrl.actuation(), rig.cmd) {
            (Actuation::Torque, ArmCommand::Torque { tau, .. }) => {
                assert!(tau.iter().all(|x| x.is_finite()), "{label}: {tau:?}");
            }
            (Actuation::Servo, ArmCommand::Servo { q, .. }) => {
                assert!(q.iter().all(|x| x.is_finite()), "{label}: {q:?}");
            }
            (a, c) => panic!("{label}: {a:?} actuation commanded {c:?} in the safe state"),
        }
        let tr = rig.truth();
        let back = -(tr.probe_pose.translation.vector - p0).dot(&z0);
        if rig.t() > t0 + window_s - 0.15 {
            max_force_late = max_force_late.max(tr.contact_normal_force);
            min_back = min_back.min(back);
        }
    }
    let tr = rig.truth();
    let d = tr.probe_pose.translation.vector - p0;
    let back = -d.dot(&z0);
    let sideways = (d + z0 * back).norm();
    let turned = so3::angle_between(
        &tr.probe_pose.rotation.to_rotation_matrix().into_inner(),
        &r0,
    )
    .to_degrees();
    eprintln!(
        "{label}: after {window_s} s of the safe state: backed off {:.2} mm along −z, {:.2} mm \
         sideways, turned {turned:.3}°, force {:.3} N (largest in the last 0.15 s \
         {max_force_late:.3} N, was {:.2} N)",
        back * 1e3,
        sideways * 1e3,
        tr.contact_normal_force,
        truth0.contact_normal_force
    );
    // 0.5 s force ramp then 10 mm/s from the pressed pose (0.75 mm into the board): 4 to 5 mm back
    // after 1 s, less the servo's lag.
    assert!(
        back > 0.003,
        "{label}: backed off only {:.2} mm",
        back * 1e3
    );
    assert!(min_back > 0.0, "{label}: the probe went into the board");
    assert!(
        sideways < 0.002,
        "{label}: slid {:.2} mm sideways",
        sideways * 1e3
    );
    assert!(turned < 1.0, "{label}: turned {turned:.3}°");
    assert!(
        tr.contact_normal_force < 0.05 && max_force_late < 0.05,
        "{label}: contact force {} N (largest in the last 0.15 s {max_force_late} N)",
        tr.contact_normal_force
    );
}

/// Presses 15 N on the board, then asks for 50 m/s into the board: `a_n = −60/s · 50 m/s`,
/// thousands of m/s² inward, which the joints' effort limits cannot give and the contact force
/// (pushing outward, `f_c ≥ 0`) cannot help. Returns the rig just after the failing tick.
fn infeasible_on_the_board(actuation: Actuation) -> (Rig, Reference) {
    let mut rig = Rig::on_board(actuation);
    let mut reference = rig.press(15.0, 0.5);
    let f_before = rig.truth().contact_normal_force;
    assert!(
        (f_before - 15.0).abs() < 1.0,
        "{actuation:?}: pressing {f_before} N"
    );
    reference.normal = NormalReference::Velocity {
        speed_m_per_s: 50.0,
    };
    let r = rig.step(&reference);
    assert_eq!(
        r.fault,
        Some(Fault::QpFailed {
            status: QpStatus::PrimalInfeasible
        }),
        "{actuation:?}: report {r:?}"
    );
    assert_eq!(r.mode, Mode::Safe);
    assert_eq!(rig.ctrl.mode(), Mode::Safe);
    (rig, reference)
}

#[test]
fn an_infeasible_qp_faults_and_the_probe_backs_off_servo() {
    let (mut rig, reference) = infeasible_on_the_board(Actuation::Servo);
    check_safe_back_off(&mut rig, &reference, "servo infeasible", 1.0);
}

#[test]
fn an_infeasible_qp_faults_and_the_probe_backs_off_torque() {
    let (mut rig, reference) = infeasible_on_the_board(Actuation::Torque);
    let w = back_off_window_s(Actuation::Torque);
    check_safe_back_off(&mut rig, &reference, "torque infeasible", w);
}

/// The brief's requirement for the torque safe state: force ~0 and the probe backing off within
/// one second. It fails today (force ≈ 1.2–1.8 N at 1 s, 5.3 N at 0.7 s; 0.7 mm back), because
/// `Controller::safe_tick` (torque branch) compensates `c + g` from the nominal model and drops the
/// disturbance observer's estimate `tau_dist` (and the friction compensation) that the running
/// controller used: the 10 % heavier payload and the arm's mass spread then press the probe into
/// the board through the 1500 N/m fallback impedance.
#[test]
fn torque_safe_state_backs_off_within_one_second() {
    let (mut rig, reference) = infeasible_on_the_board(Actuation::Torque);
    check_safe_back_off(&mut rig, &reference, "torque infeasible (1 s)", 1.0);
}

/// The xArm 6 URDF with every joint's effort limit replaced by `effort`.
fn urdf_with_effort(effort: f64) -> String {
    let text = std::fs::read_to_string(URDF).expect("read the URDF");
    let mut out = String::with_capacity(text.len());
    let mut rest = text.as_str();
    let mut replaced = 0;
    while let Some(i) = rest.find("effort=\"") {
        out.push_str(&rest[..i]);
        let after = &rest[i + 8..];
        let j = after.find('"').expect("closing quote");
        out.push_str(&format!("effort=\"{effort}\""));
        rest = &after[j + 1..];
        replaced += 1;
    }
    out.push_str(rest);
    assert_eq!(replaced, 6, "six joints with effort limits");
    out
}

#[test]
fn effort_limits_below_gravity_make_the_qp_infeasible() {
    // The controller believes its joints give at most 1 mN·m, far below what holding the arm up
    // takes: no u satisfies the contact constraint. (Servo actuation, so that the safe state does
    // not depend on those limits; the plant has the real ones.)
    let real = model();
    let weak = RobotModel::from_urdf_str(&urdf_with_effort(1e-3)).expect("the URDF parses");
    assert!(weak.joints().iter().all(|j| j.effort == 1e-3));
    let q0 = ik(&real, &board_pose());
    let mut rig = Rig::new(
        &real,
        &weak,
        &SimConfig::default(),
        board(),
        &q0,
        Actuation::Servo,
        ControllerConfig::default(),
    );
    let mut reference = Reference::hold(&board_pose());
    reference.zero_sensor = true;
    let r = rig.step(&reference);
    assert_eq!(
        r.fault,
        Some(Fault::QpFailed {
            status: QpStatus::PrimalInfeasible
        }),
        "report {r:?}"
    );
    assert_eq!(r.mode, Mode::Safe);
    // Nothing was pressed; the safe state holds the arm still (in the air) and then backs off.
    let p0 = rig.truth().probe_pose.translation.vector;
    let z0 = board_pose().rotation * Vector3::z();
    while rig.t() < 1.5 {
        let r = rig.step(&reference);
        assert_eq!(r.mode, Mode::Safe);
        assert!(matches!(rig.cmd, ArmCommand::Servo { .. }));
    }
    let d = rig.truth().probe_pose.translation.vector - p0;
    let back = -d.dot(&z0);
    assert!(
        back > 0.005 && (d + z0 * back).norm() < 0.002,
        "backed off {back} m, moved {d:?}"
    );
}

#[test]
fn non_finite_measurements_fault_to_the_safe_state() {
    type Corrupt = fn(&mut ArmState, &mut WrenchSample);
    let cases: [(&str, Corrupt); 5] = [
        ("NaN force", |_, ft| ft.wrench[2] = f64::NAN),
        ("NaN torque", |_, ft| ft.wrench[4] = f64::NAN),
        ("NaN q", |arm, _| arm.q[1] = f64::NAN),
        ("infinite q̇", |arm, _| arm.qd[3] = f64::INFINITY),
        ("NaN everywhere", |arm, ft| {
            arm.q = [f64::NAN; 7];
            arm.qd = [f64::NAN; 7];
            ft.wrench.fill(f64::NAN);
        }),
    ];
    for actuation in [Actuation::Torque, Actuation::Servo] {
        for (name, corrupt) in cases {
            let label = format!("{actuation:?} {name}");
            let mut rig = Rig::on_board(actuation);
            let reference = rig.press(15.0, 0.3);
            // Three corrupted ticks in a row: each reports the fault, the command holds, no panic.
            for k in 0..3 {
                let r = rig.step_with(&reference, corrupt);
                assert_eq!(
                    r.fault,
                    Some(Fault::NonFiniteMeasurement),
                    "{label}, corrupted tick {k}: {r:?}"
                );
                assert_eq!(r.mode, Mode::Safe, "{label}");
                assert_eq!(
                    rig.cmd,
                    ArmCommand::Hold,
                    "{label}: nothing to compute with"
                );
                assert!(r
                    .probe_pose
                    .translation
                    .vector
                    .iter()
                    .all(|x| x.is_finite()));
            }
            // With good data again, the safe state continues from where the fault happened.
            check_safe_back_off(&mut rig, &reference, &label, back_off_window_s(actuation));
        }
    }
}

#[test]
fn a_fault_in_the_air_before_anything_else_does_not_panic() {
    // The very first tick is corrupted: the controller has no history at all.
    for actuation in [Actuation::Torque, Actuation::Servo] {
        let mut rig = Rig::on_board(actuation);
        let reference = Reference::hold(&board_pose());
        let r = rig.step_with(&reference, |arm, ft| {
            arm.q[0] = f64::NAN;
            ft.wrench[0] = f64::NEG_INFINITY;
        });
        assert_eq!(r.fault, Some(Fault::NonFiniteMeasurement));
        assert_eq!(rig.cmd, ArmCommand::Hold);
        for _ in 0..200 {
            let r = rig.step(&reference);
            assert_eq!(r.mode, Mode::Safe);
            assert_ne!(
                rig.cmd,
                ArmCommand::Hold,
                "{actuation:?}: good data, a real command"
            );
        }
    }
}

#[test]
fn the_orientation_loop_turns_the_probe_back_to_the_desired_rotation() {
    let m = model();
    let r_d = paper_rotation();
    // The board's start pose, in free space (well away from the wrist singularity: q5 ≈ 0.63 rad;
    // at [0.35, 0, 0.3], where q5 ≈ 0.17 rad, the same loop is still 0.086° off after 1 s).
    let p = board_pose().translation.vector;
    let deg = 3.0f64.to_radians();
    let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), deg).into_inner();
    let ry = Rotation3::from_axis_angle(&Vector3::y_axis(), deg).into_inner();
    // A sensor without bias, so that no zeroing is needed in free space.
    let mut sim_cfg = SimConfig::default();
    sim_cfg.ft300.force_bias_max_n = 0.0;
    sim_cfg.ft300.torque_bias_max_n_m = 0.0;
    let cases = [
        ("about probe x", r_d * rx),
        ("about probe y", r_d * ry),
        ("about probe x then y", r_d * rx * ry),
        ("about probe x, negative", r_d * rx.transpose()),
    ];
    for (name, r0) in cases {
        let start = pose(p, r0);
        let q0 = ik(&m, &start);
        let mut rig = Rig::new(
            &m,
            &m,
            &sim_cfg,
            Box::new(NoSurface),
            &q0,
            Actuation::Torque,
            ControllerConfig::default(),
        );
        let mut reference = Reference::hold(&start);
        reference.rotation = r_d;
        reference.normal = NormalReference::Velocity { speed_m_per_s: 0.0 };
        let angle = |rig: &Rig| {
            let r = rig
                .truth()
                .probe_pose
                .rotation
                .to_rotation_matrix()
                .into_inner();
            so3::angle_between(&r, &r_d).to_degrees()
        };
        let a0 = angle(&rig);
        assert!((a0 - 3.0).abs() < 1.5, "{name}: starts {a0}° away");
        let mut a_50ms = f64::NAN;
        let mut worst_late = 0.0f64;
        while rig.t() < 1.5 {
            let r = rig.step(&reference);
            assert_eq!(r.mode, Mode::Running, "{name}: fault {:?}", r.fault);
            let a = angle(&rig);
            if rig.k == 50 {
                a_50ms = a;
            }
            assert!(
                a < a0 + 0.2,
                "{name}: the angle grew to {a}° (from {a0}°): wrong sign?"
            );
            if rig.t() >= 1.0 {
                worst_late = worst_late.max(a);
            }
        }
        eprintln!(
            "{name}: {a0:.3}° at start, {a_50ms:.3}° after 50 ms, at most {worst_late:.4}° after 1 s"
        );
        assert!(a_50ms < a0, "{name}: not turning back ({a0}° → {a_50ms}°)");
        assert!(
            worst_late < 0.05,
            "{name}: still {worst_late:.4}° off after 1 s"
        );
    }
}

#[test]
fn a_force_step_settles_within_five_percent_in_under_a_second() {
    let mut rig = Rig::on_board(Actuation::Torque);
    let mut reference = rig.press(5.0, 1.0);
    let f0 = rig.truth().contact_normal_force;
    assert!((f0 - 5.0).abs() < 0.25, "pressing {f0} N before the step");
    reference.normal = NormalReference::Force {
        force_n: 15.0,
        rate_n_per_s: 0.0,
    };
    let t_step = rig.t();
    let mut last_outside = t_step;
    let mut peak = 0.0f64;
    while rig.t() < t_step + 2.0 {
        let r = rig.step(&reference);
        assert_eq!(r.mode, Mode::Running, "fault {:?}", r.fault);
        let f = rig.truth().contact_normal_force;
        peak = peak.max(f);
        if (f - 15.0).abs() > 0.05 * 15.0 {
            last_outside = rig.t();
        }
    }
    let settle = last_outside - t_step;
    eprintln!(
        "force step 5 → 15 N: settled within 5 % after {settle:.3} s, peak {peak:.2} N, final {:.3} N",
        rig.truth().contact_normal_force
    );
    assert!(
        settle < 1.0,
        "settled only after {settle:.3} s (peak {peak:.2} N)"
    );
}

/// The force cap: one sensor sample above `f_cap` is noise and passes; two in a row fault, and the
/// probe backs off at once (no force ramp) along its axis.
fn force_cap(actuation: Actuation) {
    let mut rig = Rig::on_board(actuation);
    let reference = rig.press(15.0, 0.3);
    let cap = rig.ctrl.config().safe.force_cap_n;
    // Doubling the raw reading makes the measured pressing force ≈ 30 N, above the cap.
    let first_seq = rig.ft.seq + 1;
    let mut k_seen = 0;
    // One sample (all ticks that see it) above the cap: no fault.
    while k_seen < 3 {
        let seq_before = rig.ft.seq;
        let r = rig.step_with(&reference, |_, ft| {
            if ft.seq == first_seq {
                ft.wrench *= 2.0;
            }
        });
        assert_eq!(
            r.mode,
            Mode::Running,
            "{actuation:?}: one sample faulted: {:?}",
            r.fault
        );
        if rig.ft.seq != seq_before {
            k_seen += 1;
        }
    }
    // The single spike may have made the yield reflex give way (it reads the spike as the back
    // coming at the probe); the force settles back at the setpoint before the two-sample spike.
    let t_spike = rig.t();
    while (rig.ctrl.measured_force_n() - 15.0).abs() > 0.5 {
        assert_eq!(rig.step(&reference).mode, Mode::Running);
        assert!(
            rig.t() - t_spike < 2.0,
            "{actuation:?}: the force did not settle after the spike"
        );
    }
    // Two samples: fault on the second, force over the cap. The reading sticks at twice the first
    // one's (a sensor fault): doubling each live sample would let the yield reflex, which takes the
    // first for the back coming at the probe, unload the probe below half the cap within one
    // sample (servo: 13 → 5 N in 10 ms on the rigid board), and no second sample would be over it.
    let start_seq = rig.ft.seq + 1;
    let mut stuck = None;
    let fault = loop {
        let r = rig.step_with(&reference, |_, ft| {
            if ft.seq >= start_seq {
                ft.wrench = *stuck.get_or_insert(ft.wrench * 2.0);
            }
        });
        if let Some(f) = r.fault {
            assert!(rig.ft.seq > start_seq, "faulted on the first sample");
            break f;
        }
        assert!(
            rig.ft.seq <= start_seq + 2,
            "{actuation:?}: no fault after two samples"
        );
    };
    match fault {
        Fault::ForceLimit { force_n } => assert!(force_n > cap, "{force_n} N"),
        other => panic!("{actuation:?}: expected a force-limit fault, got {other:?}"),
    }
    // Backing off at once: no 0.5 s ramp while pressing; the probe is off the board within 0.3 s
    // and 20 mm back (±3 mm) after 2 s, never faster than 50 mm/s.
    let t_fault = rig.t();
    let x0 = rig.truth().probe_pose.translation.x;
    let mut off_at = None;
    let mut last_x = x0;
    let mut max_speed: f64 = 0.0;
    while rig.t() < t_fault + 2.0 {
        rig.step(&reference);
        let tr = rig.truth();
        let x = tr.probe_pose.translation.x;
        max_speed = max_speed.max((last_x - x).abs() / rig.period);
        last_x = x;
        if off_at.is_none() && tr.contact_normal_force < 0.05 {
            off_at = Some(rig.t() - t_fault);
        }
    }
    let off = off_at.expect("the probe left the board");
    assert!(off < 0.3, "{actuation:?}: off the board after {off:.3} s");
    let backed = (x0 - last_x) * 1000.0;
    assert!(
        (backed - 20.0).abs() < 3.0,
        "{actuation:?}: backed off {backed:.1} mm"
    );
    assert!(
        max_speed <= 0.05,
        "{actuation:?}: backed off at {max_speed:.3} m/s"
    );
}

#[test]
fn the_force_cap_faults_on_two_samples_and_backs_off_servo() {
    force_cap(Actuation::Servo);
}

#[test]
fn the_force_cap_faults_on_two_samples_and_backs_off_torque() {
    force_cap(Actuation::Torque);
}
