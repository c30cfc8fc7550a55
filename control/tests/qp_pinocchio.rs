//! The inner QP checked against an independent rebuild (issue 21): at 100 random states (seeded;
//! joints inside their limits, random velocities, references, sensed wrenches, gains, both
//! actuations, `n_c = 1` and `n_c = 3`) the controller ticks, and its [`QpSnapshot`] (the task data
//! `v*`, `W`, `a_n`, the bounds, `μ`, `f_u`, the torque compensations' inputs, and its solution) is
//! written as JSON. `tests/python/check_qp_pinocchio.py` computes `M`, `J`, `J̇q̇` and `c + g` with
//! Pinocchio from the URDF and the snapshot's state, builds METHOD.md's QP from them and solves it
//! with ProxQP, and once more written over `[q̈; τ; f_c]` with the plant as an equality (no `M⁻¹`,
//! `A` or `b`). The test asserts, at every state, against both,
//! on both paths (the closed form, and Clarabel's solution polished on its active set, `polish.rs`)
//! `‖u_rust − u_python‖∞ ≤ 1e-6 · max(1, ‖u_python‖∞)` (τ in N·m and f_c in N share the norm: both
//! are of order 1–50) and the same for the joint accelerations (Rust's `A u + b` rows against
//! Pinocchio's ABA at Pinocchio's `u`); that Rust's `u` is feasible on Pinocchio's QP; at every
//! state that Rust's `q̈` rows equal Pinocchio's ABA at Rust's `u`; that `P` is positive definite at
//! every state (Pinocchio's `P`, its smallest eigenvalue: the minimiser is unique, so `u` itself is
//! comparable, with no regularisation on either side); and that both paths occurred, Clarabel with
//! bounds and the friction pyramid active. Clarabel alone stops at a relative duality gap of 1e-7,
//! which leaves `u` up to 0.12 of its scale off the optimum here (the objective is of order
//! 10⁵–10⁶ and nearly flat where a pressing force trades against torques); the polish is what
//! brings it to 1e-6, and a state where it failed its checks fails here.
//!
//! Unlike `controller_qp` (KKT residuals of Clarabel's solution against the data the controller
//! built), a sign error in `A`, `b`, the contact rows or the contact Jacobian's drift fails here.
//! The Python with Pinocchio, qpsolvers and proxsuite is `$SPINESWEEP_PYTHON`, or else
//! `target/pyenv/bin/python` of the workspace (`scripts/test` installs both); without it this test
//! fails rather than skips.

use control::controller::contact::ContactKind;
use control::controller::{
    Controller, ControllerConfig, Mode, NormalReference, QpSnapshot, Reference, TaskGains,
};
use control::hardware::{Actuation, ArmCommand, ArmState, WrenchSample};
use control::model::{ModelData, RobotModel};
use control::rng::Rng;
use control::so3;
use nalgebra::{Matrix3, Vector3};
use std::path::{Path, PathBuf};
use std::process::Command;

const STATES: usize = 100;
/// Rust's solutions (the closed form's, and Clarabel's polished: exact up to rounding) against
/// Pinocchio's, relative.
const TOL: f64 = 1e-6;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The Python interpreter with Pinocchio, qpsolvers and proxsuite, or a panic telling how to get one.
fn python(root: &Path) -> PathBuf {
    let python = match std::env::var_os("SPINESWEEP_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => root.join("target/pyenv/bin/python"),
    };
    let ok = Command::new(&python)
        .args(["-c", "import pinocchio, qpsolvers, proxsuite"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    assert!(
        ok,
        "no Python with pinocchio, qpsolvers and proxsuite at {} (from SPINESWEEP_PYTHON or \
         target/pyenv): run scripts/test, which installs tests/python/requirements.txt",
        python.display()
    );
    python
}

fn vec3(rng: &mut Rng, a: f64) -> Vector3<f64> {
    Vector3::new(rng.range(-a, a), rng.range(-a, a), rng.range(-a, a))
}

/// One random case: the controller's configuration, the state, the reference and the wrench.
struct Case {
    actuation: Actuation,
    cfg: ControllerConfig,
    q: Vec<f64>,
    qd: Vec<f64>,
    q_posture: Vec<f64>,
    reference: Reference,
    wrench: [f64; 6],
}

/// Every other case is gentle (small errors and velocities, a force inside `[0, f_max]`, the
/// configured gains), where the closed form usually holds; the others push the bounds.
fn draw_case(model: &RobotModel, rng: &mut Rng, i: usize) -> Case {
    let n = model.nv();
    let g = if i % 2 == 0 { 0.25 } else { 1.0 };
    let actuation = if i % 4 == 3 {
        Actuation::Servo
    } else {
        Actuation::Torque
    };
    let contact = if i % 3 == 2 {
        ContactKind::Sticking
    } else {
        ContactKind::Normal
    };
    let mut cfg = ControllerConfig {
        contact,
        friction_mu: rng.range(0.1, 0.6),
        ..Default::default()
    };
    // The state is anywhere in the joint ranges: the workspace box is opened up (it is a target
    // check, not part of the QP).
    cfg.limits.workspace_min_m = [-2.0; 3];
    cfg.limits.workspace_max_m = [2.0; 3];
    cfg.friction_compensation.viscous_nms_per_rad = (0..n).map(|_| rng.range(0.0, 2.0)).collect();
    cfg.friction_compensation.coulomb_nm = (0..n).map(|_| rng.range(0.0, 1.5)).collect();
    let q: Vec<f64> = model
        .joints()
        .iter()
        .map(|j| rng.range(j.lower + 0.1, j.upper - 0.1))
        .collect();
    let qd: Vec<f64> = (0..n).map(|_| rng.range(-0.6, 0.6) * g).collect();
    let q_posture = q.iter().map(|v| v + rng.range(-0.2, 0.2) * g).collect();
    let probe = model.frame_id("probe").expect("probe frame");
    let mut data = ModelData::new(model);
    model.compute_all(&mut data, &q, &qd, probe);
    let pose = *data.frame_pose();
    let r: Matrix3<f64> = pose.rotation.to_rotation_matrix().into_inner();
    let normal = if rng.uniform() < 0.7 {
        NormalReference::Force {
            force_n: if g < 1.0 {
                rng.range(3.0, 15.0)
            } else {
                rng.range(0.0, 30.0)
            },
            rate_n_per_s: rng.range(-20.0, 20.0) * g,
        }
    } else {
        NormalReference::Velocity {
            speed_m_per_s: rng.range(-0.02, 0.02),
        }
    };
    let gains = if g == 1.0 && rng.uniform() < 0.6 {
        let mut g = TaskGains::from_config(&cfg.gains);
        let s = rng.range(0.2, 5.0);
        g.ku_p *= s;
        g.kr_p *= s;
        g.ku_d *= s.sqrt();
        g.kr_d *= s.sqrt();
        Some(g)
    } else {
        None
    };
    let reference = Reference {
        position: pose.translation.vector + vec3(rng, 0.03 * g),
        velocity: vec3(rng, 0.05 * g),
        acceleration: vec3(rng, 0.5 * g),
        rotation: r * so3::exp(&vec3(rng, 0.2 * g)),
        angular_velocity: vec3(rng, 0.3 * g),
        angular_acceleration: vec3(rng, 1.0 * g),
        normal,
        zero_sensor: false,
        gains,
    };
    let mut wrench = [0.0; 6];
    for (k, w) in wrench.iter_mut().enumerate() {
        *w = if k < 3 {
            rng.range(-6.0, 6.0) * g
        } else {
            rng.range(-0.5, 0.5) * g
        };
    }
    Case {
        actuation,
        cfg,
        q,
        qd,
        q_posture,
        reference,
        wrench,
    }
}

/// Ticks a fresh controller at the case's state (torque: twice, so that the disturbance observer
/// has an estimate; servo: three times from rest, so that the commanded velocity is not zero) and
/// returns the last tick's snapshot, or the fault that stopped it.
fn run_case(model: &RobotModel, case: &Case) -> Result<QpSnapshot, String> {
    let n = model.nv();
    let mut ctrl = Controller::new(model.clone(), case.cfg.clone(), case.actuation, &case.q)
        .map_err(|e| format!("controller: {e}"))?;
    ctrl.set_posture(&case.q_posture);
    let mut arm = ArmState::new(n);
    let mut ft = WrenchSample::default();
    let mut cmd = ArmCommand::Hold;
    let dt = case.actuation.period_s();
    let ticks = if case.actuation == Actuation::Torque {
        2
    } else {
        3
    };
    for k in 0..ticks {
        let t = k as f64 * dt;
        // The previous tick a little slower, so that the observer sees an acceleration.
        let slower = if k + 1 < ticks { 0.99 } else { 1.0 };
        let back = dt * (k as f64 + 1.0 - ticks as f64);
        for (((q, v), q0), v0) in arm
            .q
            .iter_mut()
            .zip(arm.qd.iter_mut())
            .zip(&case.q)
            .zip(&case.qd)
        {
            *v = v0 * slower;
            *q = q0 + *v * back;
        }
        arm.t = t;
        ft.t = t;
        ft.seq = k as u64;
        for (w, v) in ft.wrench.iter_mut().zip(&case.wrench) {
            *w = *v;
        }
        let report = ctrl.tick(t, &arm, &ft, &case.reference, &mut cmd);
        if report.mode != Mode::Running {
            return Err(format!("{:?}", report.fault));
        }
    }
    ctrl.qp_snapshot()
        .ok_or_else(|| "no snapshot after a running tick".into())
}

fn inf_norm(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m: f64, x| m.max(x.abs()))
}

/// `‖a − b‖∞ / max(1, ‖b‖∞)`.
fn rel_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let d = a
        .iter()
        .zip(b)
        .fold(0.0, |m: f64, (x, y)| m.max((x - y).abs()));
    d / inf_norm(b).max(1.0)
}

fn floats(v: &serde_json::Value, key: &str) -> Vec<f64> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("result has no '{key}'"))
        .iter()
        .map(|x| x.as_f64().expect("a number"))
        .collect()
}

#[test]
fn the_qp_agrees_with_a_pinocchio_rebuild_solved_by_proxqp() {
    let root = root();
    let python = python(&root);
    let model = RobotModel::from_urdf_file(root.join("config/robots/xarm6.urdf"))
        .expect("config/robots/xarm6.urdf loads");
    let mut rng = Rng::new(0x51_2021);
    let (mut snapshots, mut faults) = (Vec::new(), Vec::new());
    let mut i = 0;
    while snapshots.len() < STATES {
        assert!(i < 4 * STATES, "too many faults: {faults:?}");
        let case = draw_case(&model, &mut rng, i);
        match run_case(&model, &case) {
            Ok(s) => snapshots.push(s),
            Err(e) => faults.push(e),
        }
        i += 1;
    }
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let input = dir.join("qp_pinocchio_snapshots.json");
    let output = dir.join("qp_pinocchio_results.json");
    std::fs::write(
        &input,
        serde_json::to_string(&snapshots).expect("snapshots serialise"),
    )
    .expect("write the snapshots");
    let script = root.join("tests/python/check_qp_pinocchio.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg("--urdf")
        .arg(root.join("config/robots/xarm6.urdf"))
        .arg("--snapshots")
        .arg(&input)
        .arg("--out")
        .arg(&output)
        .output()
        .expect("run the Pinocchio rebuild");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    print!("{stdout}");
    eprint!("{stderr}");
    assert!(out.status.success(), "{} failed", script.display());
    let results: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&output).expect("read the results"))
            .expect("results are JSON");
    assert_eq!(results.len(), snapshots.len());

    let mut report = Report::default();
    for (k, (s, r)) in snapshots.iter().zip(&results).enumerate() {
        report.add(k, s, r);
    }
    eprintln!(
        "qp_pinocchio: {} states ({} drawn, faults skipped: {:?})",
        snapshots.len(),
        i,
        faults
    );
    report.print();
    report.check();
}

/// The figures of the comparison and what the states covered.
#[derive(Default)]
struct Report {
    /// Worst `u` and `q̈` differences, by path (closed form, Clarabel), with their state.
    u_closed: (f64, usize),
    u_clarabel: (f64, usize),
    u_dyn: f64,
    /// Python's two forms against each other.
    forms: f64,
    qdd_closed: f64,
    qdd_clarabel: f64,
    /// Rust's rows of `A u + b` against Pinocchio's ABA at the controller's own `u`.
    qdd_own: f64,
    /// Clarabel's `u` on Pinocchio's QP: its objective above the optimum, relative to
    /// `max(1, |f*|)`, and its worst equality and bound residuals (relative).
    suboptimality: (f64, usize),
    infeasibility: f64,
    rotation: f64,
    stationarity: f64,
    equality: f64,
    closed_form: usize,
    clarabel: usize,
    clarabel_active: usize,
    /// Clarabel's solutions polished on their active set.
    polished: usize,
    /// Pinocchio's `P`: the smallest of its smallest eigenvalues, the largest condition number.
    p_eig_min: f64,
    p_cond: f64,
    torque_bound: usize,
    force_bound: usize,
    pyramid: usize,
    sticking: usize,
    servo: usize,
    failures: Vec<String>,
}

fn worst(slot: &mut (f64, usize), value: f64, k: usize) {
    if value > slot.0 {
        *slot = (value, k);
    }
}

impl Report {
    fn add(&mut self, k: usize, s: &QpSnapshot, r: &serde_json::Value) {
        let u_py = floats(r, "u");
        let d_u = rel_diff(&s.u, &u_py);
        // The Python QP written over [q̈; τ; f_c] with the plant as an equality (no M⁻¹, A, b).
        let u_dyn = floats(r, "u_dynamics_form");
        let d_dyn = rel_diff(&s.u, &u_dyn);
        self.forms = self.forms.max(rel_diff(&u_dyn, &u_py));
        let d_qdd = rel_diff(&s.qdd, &floats(r, "qdd"));
        let d_own = rel_diff(&s.qdd, &floats(r, "qdd_of_rust_u"));
        let num = |key: &str| r[key].as_f64().unwrap_or(f64::INFINITY);
        let f_star = num("objective");
        let subopt = (num("objective_of_rust_u") - f_star) / f_star.abs().max(1.0);
        let infeasible = num("equality_of_rust_u").max(num("inequality_of_rust_u"));
        let (eig_min, eig_max) = (num("p_eig_min"), num("p_eig_max"));
        if k == 0 || eig_min < self.p_eig_min {
            self.p_eig_min = eig_min;
        }
        self.p_cond = self.p_cond.max(eig_max / eig_min);
        let active: Vec<String> = r["active"]
            .as_array()
            .expect("active")
            .iter()
            .map(|a| a.as_str().expect("a name").to_string())
            .collect();
        self.qdd_own = self.qdd_own.max(d_own);
        worst(&mut self.suboptimality, subopt, k);
        self.infeasibility = self.infeasibility.max(infeasible);
        self.rotation = self
            .rotation
            .max(num("rotation_diff"))
            .max(num("position_diff"));
        self.stationarity = self.stationarity.max(num("stationarity"));
        self.equality = self.equality.max(num("equality"));
        if s.closed_form {
            self.closed_form += 1;
            worst(&mut self.u_closed, d_u.max(d_dyn), k);
            self.qdd_closed = self.qdd_closed.max(d_qdd);
        } else {
            self.clarabel += 1;
            self.clarabel_active += usize::from(!active.is_empty());
            self.polished += usize::from(s.polished);
            worst(&mut self.u_clarabel, d_u.max(d_dyn), k);
            self.qdd_clarabel = self.qdd_clarabel.max(d_qdd);
        }
        let convex = eig_min.is_finite() && eig_min > 0.0;
        let ok = d_u <= TOL && d_dyn <= TOL && d_qdd <= TOL && convex;
        self.u_dyn = self.u_dyn.max(d_dyn);
        self.torque_bound += usize::from(active.iter().any(|a| a.starts_with("tau")));
        self.force_bound += usize::from(active.iter().any(|a| a.starts_with('f')));
        self.pyramid += usize::from(active.iter().any(|a| a.starts_with("pyr")));
        self.sticking += usize::from(s.contact == ContactKind::Sticking);
        self.servo += usize::from(s.actuation == Actuation::Servo);
        if !(ok && d_own <= TOL && infeasible <= TOL) {
            let path = if s.closed_form {
                "closed form".to_string()
            } else {
                format!(
                    "Clarabel, {} iterations, {}",
                    s.iterations,
                    if s.polished {
                        "polished"
                    } else {
                        "not polished"
                    }
                )
            };
            self.failures.push(format!(
                "state {k} ({:?}, {:?}, {path}): u differs by {d_u:.2e} (dynamics form \
                 {d_dyn:.2e}), q̈ by {d_qdd:.2e}, q̈ of Rust's u by {d_own:.2e}, Rust's u \
                 {subopt:.2e} above the optimum and infeasible by {infeasible:.1e}; active \
                 {active:?}\n  u rust   {:?}\n  u python {:?}",
                s.actuation, s.contact, s.u, u_py
            ));
        }
    }

    fn print(&self) {
        eprintln!(
            "qp_pinocchio: closed form ({} states): worst ‖Δu‖∞/max(1,‖u‖∞) {:.2e} (state {}), \
             ‖Δq̈‖∞/max(1,‖q̈‖∞) {:.2e}; Clarabel ({} states, {} with an inequality active at \
             the Pinocchio solution, {} polished): worst ‖Δu‖∞/max(1,‖u‖∞) {:.2e} (state {}), ‖Δq̈‖ {:.2e}, \
             objective above Pinocchio's optimum {:.2e} of max(1,|f*|) (state {}); Rust's u \
             infeasible on Pinocchio's QP by {:.1e}; Rust against the dynamics form {:.2e}, \
             Python's two forms against each other {:.2e}",
            self.closed_form,
            self.u_closed.0,
            self.u_closed.1,
            self.qdd_closed,
            self.clarabel,
            self.clarabel_active,
            self.polished,
            self.u_clarabel.0,
            self.u_clarabel.1,
            self.qdd_clarabel,
            self.suboptimality.0,
            self.suboptimality.1,
            self.infeasibility,
            self.u_dyn,
            self.forms
        );
        eprintln!(
            "qp_pinocchio: Rust's q̈ vs ABA at Rust's u {:.2e}; probe pose vs Pinocchio {:.1e}; \
             ProxQP stationarity {:.1e}, equality {:.1e} (absolute); states with a torque bound \
             active {}, a force bound {}, the pyramid {}; {} sticking (n_c = 3), {} servo; \
             Pinocchio's P: smallest eigenvalue {:.2e}, largest condition number {:.1e}",
            self.qdd_own,
            self.rotation,
            self.stationarity,
            self.equality,
            self.torque_bound,
            self.force_bound,
            self.pyramid,
            self.sticking,
            self.servo,
            self.p_eig_min,
            self.p_cond
        );
    }

    fn check(&self) {
        assert!(
            self.failures.is_empty(),
            "{} of the states fail:\n{}",
            self.failures.len(),
            self.failures.join("\n")
        );
        assert!(self.rotation <= 1e-9, "probe pose {:e}", self.rotation);
        assert!(
            self.forms <= TOL,
            "Python's two forms differ by {:e}",
            self.forms
        );
        // Both paths and every kind of inequality were exercised.
        assert!(self.closed_form >= 10, "closed form {}", self.closed_form);
        assert!(
            self.clarabel_active >= 10,
            "Clarabel {}",
            self.clarabel_active
        );
        assert!(
            self.torque_bound > 0 && self.force_bound > 0 && self.pyramid > 0,
            "torque {}, force {}, pyramid {}",
            self.torque_bound,
            self.force_bound,
            self.pyramid
        );
    }
}
