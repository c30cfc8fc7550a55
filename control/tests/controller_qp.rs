//! The inner QP's solutions, checked independently of Clarabel:
//! - KKT residuals at many ticks of closed-loop runs against the simulated board (in the air, during
//!   the force ramp, pressing, sliding), both actuations, `n_c = 1` and `n_c = 3`: primal feasibility
//!   of the equality and inequality rows, dual feasibility `z ≥ 0`, stationarity
//!   `P u + q + A_conᵀ z = 0` and complementarity `s_i z_i = 0`, all relative to the data's scale;
//! - the reported objective against `½ uᵀPu + qᵀu`, and, whenever no inequality is active, against
//!   the closed-form solution of the equality-constrained problem (its KKT system solved with
//!   nalgebra; objective values are compared, not decision vectors, as the Hessian is
//!   ill-conditioned);
//! - for `n_c = 3`, the friction pyramid `|f_x|, |f_y| ≤ μ/√2 · f_n` on every solution, and its
//!   activity when a tangential force task pushes hard.

use control::controller::contact::{ContactKind, ContactMaps};
use control::controller::qp::{InnerQp, QpInputs};
use control::controller::{
    Controller, ControllerConfig, Mode, NormalReference, Reference, TickReport,
};
use control::experiments::board::paper_rotation;
use control::hardware::{Actuation, ArmCommand, ArmState, Hardware, WrenchSample};
use control::model::{ModelData, RobotModel};
use control::sim::{ContactMaterial, FlatBoard, SimConfig, Simulator};
use nalgebra::{DMatrix, DVector, Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};

const BOARD_X: f64 = 0.45;

fn model() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("config/robots/xarm6.urdf loads")
}

fn start_pose() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(BOARD_X - 0.004, 0.0, 0.3),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(paper_rotation())),
    )
}

fn start_q(model: &RobotModel) -> Vec<f64> {
    let probe = model.frame_id("probe").expect("probe frame");
    control::ik::solve(
        model,
        probe,
        &start_pose(),
        &[0.0, -0.3, -1.2, 0.0, 1.5, 0.0],
    )
    .expect("the start pose is reachable")
}

/// The controller ticking against the simulated board, as the real-time loop would drive it.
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
    fn board(model: &RobotModel, actuation: Actuation, cfg: ControllerConfig) -> Self {
        let q0 = start_q(model);
        let board = FlatBoard::new(
            Vector3::new(BOARD_X, 0.0, 0.0),
            -Vector3::x(),
            ContactMaterial::rigid_board(),
        )
        .expect("board");
        let sim = Simulator::new(
            model,
            &SimConfig::default(),
            Box::new(board),
            &q0,
            actuation,
            7,
        )
        .expect("simulator");
        let mut ctrl = Controller::new(model.clone(), cfg, actuation, &q0).expect("controller");
        ctrl.set_posture(&q0);
        Self {
            sim,
            ctrl,
            arm: ArmState::new(model.nv()),
            ft: WrenchSample::default(),
            cmd: ArmCommand::Hold,
            k: 0,
            period: actuation.period_s(),
        }
    }

    fn t(&self) -> f64 {
        self.k as f64 * self.period
    }

    fn step(&mut self, reference: &Reference) -> TickReport {
        let t = self.t();
        self.sim.arm().read(t, &mut self.arm);
        self.sim.sensor().read(t, &mut self.ft);
        let report = self
            .ctrl
            .tick(t, &self.arm, &self.ft, reference, &mut self.cmd);
        self.sim.arm().write(t, &self.cmd);
        self.k += 1;
        report
    }
}

/// Which part of the run a tick belongs to.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Air,
    Ramp,
    Press,
    Slide,
}

/// Zeroes the sensor, approaches the board, ramps the force to `force_n`, holds, then slides along
/// base `+z` at 5 cm/s; `check` sees every tick after the sensor is zeroed.
fn press_and_slide(rig: &mut Rig, force_n: f64, mut check: impl FnMut(&Rig, Phase, &TickReport)) {
    let mut reference = Reference::hold(&start_pose());
    let p0 = reference.position;
    reference.zero_sensor = true;
    while rig.t() < 0.3 {
        let r = rig.step(&reference);
        assert_eq!(r.mode, Mode::Running);
    }
    reference.zero_sensor = false;
    reference.normal = NormalReference::Velocity {
        speed_m_per_s: 0.01,
    };
    let t_touch = loop {
        let r = rig.step(&reference);
        assert_eq!(r.mode, Mode::Running, "fault {:?} in the air", r.fault);
        check(rig, Phase::Air, &r);
        if r.measured_force_n > 1.0 {
            break rig.t();
        }
        assert!(rig.t() < 2.0, "the probe did not touch the board");
    };
    let (ramp_s, press_s, slide_s) = (0.5, 0.5, 0.5);
    loop {
        let tau = rig.t() - t_touch;
        if tau > ramp_s + press_s + slide_s {
            break;
        }
        let s = (tau / ramp_s).clamp(0.0, 1.0);
        let f = 1.0 + (force_n - 1.0) * s * s * (3.0 - 2.0 * s);
        let rate = if s < 1.0 {
            (force_n - 1.0) * 6.0 * s * (1.0 - s) / ramp_s
        } else {
            0.0
        };
        reference.normal = NormalReference::Force {
            force_n: f,
            rate_n_per_s: rate,
        };
        let phase = if tau < ramp_s {
            Phase::Ramp
        } else if tau < ramp_s + press_s {
            Phase::Press
        } else {
            let ts = tau - ramp_s - press_s;
            // A smooth start of the slide (velocity ramps over 0.1 s).
            let v = 0.05;
            let (pos, vel) = if ts < 0.1 {
                (v * ts * ts / 0.2, v * ts / 0.1)
            } else {
                (v * (ts - 0.05), v)
            };
            reference.position = p0 + Vector3::z() * pos;
            reference.velocity = Vector3::z() * vel;
            Phase::Slide
        };
        let r = rig.step(&reference);
        assert_eq!(r.mode, Mode::Running, "fault {:?} on the board", r.fault);
        check(rig, phase, &r);
    }
}

/// KKT figures of one solution, each relative to its own scale.
#[derive(Debug, Clone, Copy, Default)]
struct Kkt {
    eq: f64,
    ineq: f64,
    dual: f64,
    stationarity: f64,
    complementarity: f64,
    objective: f64,
    /// Whether any inequality is active (slack below 1e-6 of its scale).
    any_active: bool,
}

impl Kkt {
    fn worst(&self, other: &Kkt) -> Kkt {
        Kkt {
            eq: self.eq.max(other.eq),
            ineq: self.ineq.max(other.ineq),
            dual: self.dual.max(other.dual),
            stationarity: self.stationarity.max(other.stationarity),
            complementarity: self.complementarity.max(other.complementarity),
            objective: self.objective.max(other.objective),
            any_active: self.any_active || other.any_active,
        }
    }
}

fn inf_norm(v: &DVector<f64>) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// Residuals of the last solution of `qp`.
fn kkt(qp: &InnerQp) -> Kkt {
    let (p, q, a, b, n_eq) = qp.problem();
    let m = p.nrows();
    let u = DVector::from_column_slice(qp.u());
    let z = DVector::from_column_slice(qp.dual());
    let q = DVector::from_vec(q);
    let b = DVector::from_vec(b);
    assert_eq!(z.len(), a.nrows(), "one dual per constraint row");
    assert_eq!(u.len(), m);
    let au = &a * &u;
    let s = &b - &au;
    let mut out = Kkt::default();
    let mut compl = Vec::new();
    // The scale of row i: its data, |b_i| and Σ|A_ij u_j|.
    let row_scale = |i: usize| -> f64 {
        let mut s = b[i].abs();
        let mut t = 0.0;
        for j in 0..m {
            t += (a[(i, j)] * u[j]).abs();
        }
        s = s.max(t);
        s.max(1e-9)
    };
    let u_scale = inf_norm(&u).max(1.0);
    let pu = &p * &u;
    let atz = a.transpose() * &z;
    let r = &pu + &q + &atz;
    let st_scale = inf_norm(&pu).max(inf_norm(&q)).max(inf_norm(&atz));
    out.stationarity = inf_norm(&r) / st_scale;
    let obj = 0.5 * u.dot(&pu) + q.dot(&u);
    let obj_scale = obj.abs().max(u.dot(&pu).abs()).max(q.dot(&u).abs());
    for i in 0..a.nrows() {
        let sc = row_scale(i);
        if i < n_eq {
            out.eq = out.eq.max(s[i].abs() / sc);
        } else {
            out.ineq = out.ineq.max((-s[i]).max(0.0) / sc);
            // The row's size: its data, or its coefficients times the decision's size (at least
            // 1 N or N·m: a slack of a nano-newton is a bound reached, whatever the row's scale).
            let row_norm = (0..m).fold(0.0, |acc: f64, j| acc.max(a[(i, j)].abs()));
            let size = sc.max(row_norm * u_scale);
            // z_i · size is in the objective's units.
            out.dual = out.dual.max((-z[i]).max(0.0) * size / obj_scale);
            compl.push((s[i] * z[i]).abs());
            // Active: at its bound to 1e-6 of its size, or its dual not negligible.
            if s[i] < 1e-6 * size || z[i] * size > 1e-6 * obj_scale {
                out.any_active = true;
            }
        }
    }
    out.objective = (qp.objective() - obj).abs() / obj_scale;
    // s_i z_i is in the objective's units.
    out.complementarity = compl.iter().fold(0.0, |m: f64, x| m.max(*x)) / obj_scale;
    out
}

/// The equality-constrained minimum: `[P A_eqᵀ; A_eq 0] [u; λ] = [−q; b_eq]`, solved with a
/// full-pivot LU; returns `u` and its objective.
fn equality_only_solution(qp: &InnerQp) -> (DVector<f64>, f64) {
    let (p, q, a, b, n_eq) = qp.problem();
    let m = p.nrows();
    let mut k = DMatrix::zeros(m + n_eq, m + n_eq);
    k.view_mut((0, 0), (m, m)).copy_from(&p);
    for i in 0..n_eq {
        for j in 0..m {
            k[(m + i, j)] = a[(i, j)];
            k[(j, m + i)] = a[(i, j)];
        }
    }
    let mut rhs = DVector::zeros(m + n_eq);
    for j in 0..m {
        rhs[j] = -q[j];
    }
    for i in 0..n_eq {
        rhs[m + i] = b[i];
    }
    let sol = k
        .full_piv_lu()
        .solve(&rhs)
        .expect("the KKT matrix is regular");
    let u = sol.rows(0, m).into_owned();
    let qv = DVector::from_vec(q);
    let obj = 0.5 * u.dot(&(&p * &u)) + qv.dot(&u);
    (u, obj)
}

/// Tolerances (relative to each quantity's scale, see `kkt`).
const TOL_FEAS: f64 = 1e-7;
const TOL_STAT: f64 = 1e-8;
const TOL_COMP: f64 = 1e-7;
const TOL_OBJ: f64 = 1e-9;
const TOL_OBJ_CLOSED_FORM: f64 = 1e-8;

/// Runs a board sequence and checks every `every`-th solution; returns the worst figures and how
/// many solutions with no active inequality were compared with the closed form.
fn check_run(actuation: Actuation, cfg: ControllerConfig, every: u64) -> (Kkt, usize, usize) {
    let (worst, checked, closed, by_controller) = check_run_with(actuation, cfg, every, true);
    // The controller's own closed form took part (in contact, where no bound binds).
    assert!(
        by_controller > 0,
        "{actuation:?}: no solution came from the closed form"
    );
    (worst, checked, closed)
}

/// As `check_run`, with the controller's closed form on or off (then Clarabel solves every
/// tick); also returns how many checked solutions the controller took from its closed form.
fn check_run_with(
    actuation: Actuation,
    cfg: ControllerConfig,
    every: u64,
    use_closed_form: bool,
) -> (Kkt, usize, usize, usize) {
    let model = model();
    let mut rig = Rig::board(&model, actuation, cfg);
    rig.ctrl.set_qp_closed_form(use_closed_form);
    let mut by_controller = 0usize;
    let mut worst = Kkt::default();
    let (mut checked, mut closed_form) = (0usize, 0usize);
    let mut worst_closed = 0.0f64;
    let mut fc_by_phase: Vec<(Phase, f64, f64)> = Vec::new();
    let mut phases = Vec::new();
    press_and_slide(&mut rig, 15.0, |rig, phase, _report| {
        if rig.k % every != 0 {
            return;
        }
        let qp = rig.ctrl.qp();
        by_controller += usize::from(qp.solved_in_closed_form());
        let f = kkt(qp);
        let label = format!("{actuation:?} tick {} ({phase:?})", rig.k);
        assert!(f.eq <= TOL_FEAS, "{label}: equality residual {:e}", f.eq);
        assert!(
            f.ineq <= TOL_FEAS,
            "{label}: inequality violation {:e}",
            f.ineq
        );
        assert!(f.dual <= TOL_FEAS, "{label}: negative dual {:e}", f.dual);
        assert!(
            f.stationarity <= TOL_STAT,
            "{label}: stationarity {:e}",
            f.stationarity
        );
        assert!(
            f.complementarity <= TOL_COMP,
            "{label}: complementarity {:e}",
            f.complementarity
        );
        assert!(
            f.objective <= TOL_OBJ,
            "{label}: objective mismatch {:e}",
            f.objective
        );
        if !f.any_active {
            let (u_eq, obj_eq) = equality_only_solution(qp);
            let obj = qp.objective();
            let (p, q, _, _, _) = qp.problem();
            let u = DVector::from_column_slice(qp.u());
            let q = DVector::from_vec(q);
            let scale = (u.dot(&(&p * &u)))
                .abs()
                .max(q.dot(&u).abs())
                .max(obj.abs());
            let rel = (obj - obj_eq).abs() / scale;
            assert!(
                rel <= TOL_OBJ_CLOSED_FORM,
                "{label}: objective {obj} vs closed form {obj_eq} (relative {rel:e})"
            );
            // The closed-form minimiser of the relaxation is no better than Clarabel's beyond the
            // tolerance, and with nothing active it satisfies the bounds too.
            let (_, _, a, b, n_eq) = qp.problem();
            let s = DVector::from_vec(b) - &a * &u_eq;
            for i in n_eq..s.len() {
                assert!(
                    s[i] > -1e-6 * (1.0 + s[i].abs()),
                    "{label}: closed form violates row {i}"
                );
            }
            closed_form += 1;
            worst_closed = worst_closed.max(rel);
        }
        worst = worst.worst(&f);
        checked += 1;
        let fc = qp.u()[qp.u().len() - 1];
        match fc_by_phase.iter_mut().find(|e| e.0 == phase) {
            Some(e) => {
                e.1 = e.1.min(fc);
                e.2 = e.2.max(fc);
            }
            None => fc_by_phase.push((phase, fc, fc)),
        }
        if !phases.contains(&phase) {
            phases.push(phase);
        }
    });
    assert_eq!(
        phases.len(),
        4,
        "{actuation:?}: not every phase was checked: {phases:?}"
    );
    eprintln!(
        "{actuation:?}: {checked} solutions checked ({closed_form} against the closed form, worst \
         relative objective difference {worst_closed:e}; {by_controller} from the controller's \
         closed form), worst {worst:?}; f_c range by phase {fc_by_phase:?}"
    );
    (worst, checked, closed_form, by_controller)
}

#[test]
fn torque_actuation_solutions_satisfy_kkt() {
    let (_, checked, closed) = check_run(Actuation::Torque, ControllerConfig::default(), 7);
    assert!(checked > 200);
    assert!(
        closed > 100,
        "only {closed} solutions compared with the closed form"
    );
}

/// Clarabel's own solutions, on every tick of the same runs (the closed form off): the KKT
/// residuals stay within the same bounds.
#[test]
fn clarabel_solutions_satisfy_kkt_in_both_actuations() {
    for (actuation, every) in [(Actuation::Torque, 7), (Actuation::Servo, 3)] {
        let (_, checked, closed, by_controller) =
            check_run_with(actuation, ControllerConfig::default(), every, false);
        assert_eq!(by_controller, 0, "{actuation:?}: the closed form was off");
        assert!(
            checked > 100 && closed > 50,
            "{actuation:?}: {checked}, {closed}"
        );
    }
}

#[test]
fn servo_actuation_solutions_satisfy_kkt() {
    let (_, checked, closed) = check_run(Actuation::Servo, ControllerConfig::default(), 3);
    assert!(checked > 100);
    assert!(
        closed > 50,
        "only {closed} solutions compared with the closed form"
    );
}

/// `|f_x|, |f_y| ≤ μ/√2 f_n` at the last solution, with `rel` slack relative to `f_n`.
fn pyramid_violation(qp: &InnerQp, n: usize, mu: f64) -> f64 {
    let u = qp.u();
    let (fx, fy, fn_) = (u[n], u[n + 1], u[n + 2]);
    let bound = mu / std::f64::consts::SQRT_2 * fn_;
    (fx.abs() - bound).max(fy.abs() - bound)
}

#[test]
fn sticking_contact_solutions_satisfy_kkt_and_the_pyramid() {
    let cfg = ControllerConfig {
        contact: ContactKind::Sticking,
        ..Default::default()
    };
    let mu = cfg.friction_mu;
    let model = model();
    let n = model.nv();
    for actuation in [Actuation::Torque, Actuation::Servo] {
        let mut rig = Rig::board(&model, actuation, cfg.clone());
        let mut checked = 0usize;
        let mut worst = Kkt::default();
        press_and_slide(&mut rig, 10.0, |rig, phase, _| {
            if rig.k % 5 != 0 {
                return;
            }
            let qp = rig.ctrl.qp();
            let label = format!("sticking {actuation:?} tick {} ({phase:?})", rig.k);
            let (_, _, a, _, n_eq) = qp.problem();
            assert_eq!(n_eq, 3);
            assert_eq!(a.ncols(), n + 3);
            // The pyramid rows are the last four, with −μ/√2 on the normal force.
            let base = a.nrows() - 4;
            for r in 0..4 {
                let c = a[(base + r, n + 2)];
                assert!(
                    (c + mu / std::f64::consts::SQRT_2).abs() < 1e-15,
                    "{label}: row {r} has {c}"
                );
            }
            let f = kkt(qp);
            assert!(f.eq <= TOL_FEAS, "{label}: equality residual {:e}", f.eq);
            assert!(
                f.ineq <= TOL_FEAS,
                "{label}: inequality violation {:e}",
                f.ineq
            );
            assert!(f.dual <= TOL_FEAS, "{label}: negative dual {:e}", f.dual);
            assert!(
                f.stationarity <= TOL_STAT,
                "{label}: stationarity {:e}",
                f.stationarity
            );
            assert!(
                f.complementarity <= TOL_COMP,
                "{label}: complementarity {:e}",
                f.complementarity
            );
            assert!(
                f.objective <= TOL_OBJ,
                "{label}: objective mismatch {:e}",
                f.objective
            );
            let fn_ = qp.u()[n + 2];
            let v = pyramid_violation(qp, n, mu);
            assert!(
                v <= 1e-7 * fn_.max(1.0),
                "{label}: pyramid violated by {v} N (f_n {fn_})"
            );
            worst = worst.worst(&f);
            checked += 1;
        });
        eprintln!("sticking {actuation:?}: {checked} solutions, worst {worst:?}");
        assert!(checked > 50);
    }
}

/// The QP built directly from the model at the board's start state, with `n_c = 3` and the given
/// desired contact forces `[f_x, f_y, f_n]` (the outer loop's force rows of `v*`).
fn sticking_qp(model: &RobotModel, f_des: [f64; 3], mu: f64) -> (InnerQp, Result<(), String>) {
    let n = model.nv();
    let q0 = start_q(model);
    let probe = model.frame_id("probe").expect("probe");
    let mut d = ModelData::new(model);
    let qd: Vec<f64> = (0..n).map(|i| 0.02 * (i as f64 - 2.5)).collect();
    model.compute_all(&mut d, &q0, &qd, probe);
    let r = d.frame_pose().rotation.to_rotation_matrix().into_inner();
    let mut maps = ContactMaps::new(ContactKind::Sticking, n);
    maps.update(&r, d.jacobian(), d.jdot_qdot(), &qd);
    let minv = d
        .mass_matrix()
        .clone()
        .try_inverse()
        .expect("M is invertible");
    let nle = d.nle().clone();
    let fu = vec![0.0; 3];
    let mut v_star = vec![0.0; n + 6];
    v_star[n + 3..n + 6].copy_from_slice(&f_des);
    let a_n = vec![0.0; 3];
    let weights = vec![0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
    let mut u_min: Vec<f64> = model.joints().iter().map(|j| -j.effort).collect();
    let mut u_max: Vec<f64> = model.joints().iter().map(|j| j.effort).collect();
    u_min.extend([-40.0, -40.0, 0.0]);
    u_max.extend([40.0, 40.0, 40.0]);
    let inputs = QpInputs {
        minv: &minv,
        nle: &nle,
        jc: &maps.jc,
        jc_dot_qd: &maps.jc_dot_qd,
        ju: &maps.ju,
        ju_dot_qd: &maps.ju_dot_qd,
        fu: &fu,
        v_star: &v_star,
        a_n: &a_n,
        weights: &weights,
        u_min: &u_min,
        u_max: &u_max,
        mu,
    };
    let mut qp = InnerQp::new(n, 3, &inputs).expect("the QP builds");
    let res = qp.solve(&inputs).map_err(|e| format!("{e:?}"));
    (qp, res)
}

#[test]
fn a_hard_tangential_task_makes_the_pyramid_active() {
    let model = model();
    let n = model.nv();
    let mu = 0.15;
    let k = mu / std::f64::consts::SQRT_2;
    // Gentle: the desired tangential force is well inside the pyramid and is met (nothing active).
    let (qp, res) = sticking_qp(&model, [0.3, -0.2, 10.0], mu);
    res.expect("the gentle QP solves");
    let u = qp.u();
    let f = kkt(&qp);
    assert!(
        f.stationarity <= TOL_STAT && f.eq <= TOL_FEAS && f.ineq <= TOL_FEAS,
        "{f:?}"
    );
    assert!(!f.any_active, "nothing should be active: {f:?}, u = {u:?}");
    assert!(
        (u[n] - 0.3).abs() < 1e-3 && (u[n + 1] + 0.2).abs() < 1e-3,
        "u = {u:?}"
    );
    let (_, obj_eq) = equality_only_solution(&qp);
    assert!(
        (qp.objective() - obj_eq).abs() <= TOL_OBJ_CLOSED_FORM * qp.objective().abs().max(1.0),
        "objective {} vs closed form {obj_eq}",
        qp.objective()
    );

    // Hard: 20 N sideways in x and −15 N in y against 10 N pressing (bound ≈ 1.06 N).
    for f_des in [[20.0, 0.0, 10.0], [0.0, -20.0, 10.0], [20.0, -15.0, 10.0]] {
        let (qp, res) = sticking_qp(&model, f_des, mu);
        res.unwrap_or_else(|e| panic!("{f_des:?}: the QP did not solve: {e}"));
        let f = kkt(&qp);
        let label = format!("{f_des:?}");
        assert!(f.eq <= TOL_FEAS, "{label}: {f:?}");
        assert!(f.ineq <= TOL_FEAS, "{label}: {f:?}");
        assert!(f.dual <= TOL_FEAS, "{label}: {f:?}");
        assert!(f.stationarity <= TOL_STAT, "{label}: {f:?}");
        assert!(f.complementarity <= TOL_COMP, "{label}: {f:?}");
        assert!(f.any_active, "{label}: no active inequality");
        let u = qp.u();
        let (fx, fy, fn_) = (u[n], u[n + 1], u[n + 2]);
        assert!(fn_ > 0.0);
        let bound = k * fn_;
        for (axis, (want, got)) in [(0, (f_des[0], fx)), (1, (f_des[1], fy))] {
            if want == 0.0 {
                assert!(
                    got.abs() <= bound + 1e-7 * fn_,
                    "{label}: axis {axis}: {got} beyond {bound}"
                );
            } else {
                // Pushed hard: on the face of the pyramid, on the side of the push.
                assert!(
                    (got.abs() - bound).abs() <= 1e-6 * fn_,
                    "{label}: axis {axis}: |f| = {} but μ/√2 f_n = {bound}",
                    got.abs()
                );
                assert_eq!(got.signum(), want.signum(), "{label}: axis {axis}");
                // And the face's dual is positive: the constraint holds the force back.
                let (_, _, a, _, _) = qp.problem();
                let base = a.nrows() - 4;
                let row = base + 2 * axis + usize::from(want < 0.0);
                let z = qp.dual()[row];
                assert!(
                    z > 1e-3,
                    "{label}: axis {axis}: dual of the active face {z}"
                );
            }
        }
    }
}
