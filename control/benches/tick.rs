//! Timings of one control tick of the two-loop controller, torque actuation, with the probe pressing
//! on a rigid board in the embedded simulator (the board experiment's setup).
//!
//! - `tick/torque_contact`: `Controller::tick` (model terms, contact maps, force estimate, outer
//!   loop, inner QP built and solved: in closed form when no bound binds, else with Clarabel).
//!   Between two timed ticks the simulator advances 1 ms in closed loop (untimed), so every tick
//!   sees a new, realistic state: the probe slides up and down the board while pressing 10 ± 5 N.
//! - `tick/qp_solve`: `InnerQp::solve` alone (build, then the closed form, or Clarabel when a bound
//!   binds) on inputs recorded along the same trajectory; `tick/qp_solve_clarabel`: the same with
//!   the closed form off, so that Clarabel solves every one (its cost when an inequality binds).
//!   The controller's own QP inputs are private, so they are rebuilt here from public API: `M⁻¹`,
//!   `J_c`, `J_u`, `J̇q̇` and `c + g` exactly as the controller computes them, the contact wrench
//!   from the simulator's ground truth, and a simplified outer loop (no disturbance observer,
//!   friction compensation or force integral). `P` and the constraint matrix are the controller's;
//!   `q` and the right-hand sides differ slightly.
//! - After criterion, the per-tick distribution (p50/p99/p99.9/max over 20 000 ticks, timed with
//!   `Instant`) of the three, with the shares of solutions the closed form gave and of Clarabel's
//!   that were polished on their active set (`polish.rs`), and Clarabel with and without the
//!   polish alternating problem by problem (`qp_solve_clarabel_paired_*`: the polish's cost under
//!   the same load), printed as one line
//!   `tick-percentiles {json}` on stdout.
//!
//! `cargo bench -p spinesweep-control --bench tick`
use control::controller::contact::ContactKind;
use control::controller::qp::{InnerQp, QpInputs};
use control::controller::{Controller, Mode, NormalReference, Reference};
use control::experiments::board::{paper_rotation, BoardSetup, ForceProfile};
use control::hardware::{Actuation, ArmCommand, ArmState, Hardware, WrenchSample};
use control::model::{cholesky_in_place, FrameId, ModelData, RobotModel};
use control::sim::contact::{ContactMaterial, FlatBoard};
use control::sim::Simulator;
use control::so3;
use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{
    DMatrix, DVector, Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3,
};
use std::hint::black_box;
use std::time::{Duration, Instant};

const URDF: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/robots/xarm6.urdf");
/// The board's surface is the plane `x = BOARD_X`, as in the board experiment.
const BOARD_X: f64 = 0.45;
const ZERO_S: f64 = 0.3;
const APPROACH_SPEED: f64 = 0.01;
const TOUCH_N: f64 = 1.0;
const RAMP_S: f64 = 0.5;
/// Simulated time before the timed ticks start (zeroing, approach, force ramp, settling).
const SETTLE_UNTIL_S: f64 = 1.5;
/// The sliding motion once in contact: `z = z_c + A (1 − cos ωt)`.
const SLIDE_AMPLITUDE_M: f64 = 0.05;
const SLIDE_PERIOD_S: f64 = 6.0;

#[derive(Clone, Copy, PartialEq)]
enum Phase {
    Zero,
    Approach,
    Contact { t0: f64, f0: f64, p: Vector3<f64> },
}

/// The simulator and the controller in closed loop, as the real-time loop would run them.
struct Rig {
    model: RobotModel,
    probe: FrameId,
    sim: Simulator,
    controller: Controller,
    arm: ArmState,
    ft: WrenchSample,
    command: ArmCommand,
    start_pose: Isometry3<f64>,
    r_d: Matrix3<f64>,
    phase: Phase,
    k: u64,
    period: f64,
    last_force: f64,
    last_iterations: u32,
    reference: Reference,
}

impl Rig {
    /// Builds the board setup and runs it until the probe has pressed steadily for a while.
    fn settled() -> Self {
        let model = RobotModel::from_urdf_file(URDF).expect("config/robots/xarm6.urdf loads");
        let setup = BoardSetup::new(ForceProfile::Sine, Actuation::Torque);
        let probe = model
            .frame_id(&setup.controller.probe_frame)
            .expect("probe frame");
        let r_d = paper_rotation();
        let start_pose = Isometry3::from_parts(
            Translation3::new(BOARD_X - 0.005, 0.0, 0.15),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r_d)),
        );
        let seed = [0.0, -0.3, -1.2, 0.0, 1.5, 0.0];
        let q0 =
            control::ik::solve(&model, probe, &start_pose, &seed).expect("start pose reachable");
        let board = FlatBoard::new(
            Vector3::new(BOARD_X, 0.0, 0.0),
            -Vector3::x(),
            ContactMaterial::rigid_board(),
        )
        .expect("board");
        let sim = Simulator::new(
            &model,
            &setup.sim,
            Box::new(board),
            &q0,
            Actuation::Torque,
            1,
        )
        .expect("simulator");
        let mut controller = Controller::new(
            model.clone(),
            setup.controller.clone(),
            Actuation::Torque,
            &q0,
        )
        .expect("controller");
        controller.set_posture(&q0);
        let mut rig = Self {
            arm: ArmState::new(model.nv()),
            model,
            probe,
            sim,
            controller,
            ft: WrenchSample::default(),
            command: ArmCommand::Hold,
            start_pose,
            r_d,
            phase: Phase::Zero,
            k: 0,
            period: Actuation::Torque.period_s(),
            last_force: 0.0,
            last_iterations: 0,
            reference: Reference::hold(&start_pose),
        };
        while rig.t() < SETTLE_UNTIL_S {
            rig.step();
        }
        assert!(
            matches!(rig.phase, Phase::Contact { .. }) && rig.last_force > 5.0,
            "the probe should press on the board after {SETTLE_UNTIL_S} s (force {:.2} N)",
            rig.last_force
        );
        rig
    }

    fn t(&self) -> f64 {
        self.k as f64 * self.period
    }

    fn update_reference(&mut self, t: f64) {
        let mut r = Reference::hold(&self.start_pose);
        r.rotation = self.r_d;
        match self.phase {
            Phase::Zero => r.zero_sensor = true,
            Phase::Approach => {
                r.normal = NormalReference::Velocity {
                    speed_m_per_s: APPROACH_SPEED,
                }
            }
            Phase::Contact { t0, f0, p } => {
                let tc = t - t0;
                let s = (tc / RAMP_S).clamp(0.0, 1.0);
                let blend = s * s * (3.0 - 2.0 * s);
                let (f_target, rate_target) = ForceProfile::Sine.at(tc);
                let ramp_rate = 6.0 * s * (1.0 - s) / RAMP_S;
                r.normal = NormalReference::Force {
                    force_n: f0 + (f_target - f0) * blend,
                    rate_n_per_s: (f_target - f0) * ramp_rate + rate_target * blend,
                };
                let w = 2.0 * std::f64::consts::PI / SLIDE_PERIOD_S;
                let a = SLIDE_AMPLITUDE_M;
                r.position = p + Vector3::z() * (a * (1.0 - (w * tc).cos()));
                r.velocity = Vector3::z() * (a * w * (w * tc).sin());
                r.acceleration = Vector3::z() * (a * w * w * (w * tc).cos());
            }
        }
        self.reference = r;
    }

    /// Advances the simulator to the next tick, runs the controller and returns the time
    /// `Controller::tick` took (the simulator's step is not timed).
    fn step(&mut self) -> Duration {
        self.k += 1;
        let t = self.t();
        assert!(
            !self.sim.arm().read(t, &mut self.arm).is_fault(),
            "arm read"
        );
        let _ = self.sim.sensor().read(t, &mut self.ft);
        match self.phase {
            Phase::Zero if t >= ZERO_S => self.phase = Phase::Approach,
            Phase::Approach if self.last_force > TOUCH_N => {
                let p = self.controller_pose().translation.vector;
                self.phase = Phase::Contact {
                    t0: t,
                    f0: self.last_force,
                    p,
                };
            }
            _ => {}
        }
        self.update_reference(t);
        let t0 = Instant::now();
        let report = self.controller.tick(
            black_box(t),
            black_box(&self.arm),
            black_box(&self.ft),
            black_box(&self.reference),
            &mut self.command,
        );
        let dt = t0.elapsed();
        black_box(&self.command);
        assert!(
            report.mode == Mode::Running,
            "controller left Running at t = {t:.3} s: {:?}",
            report.fault
        );
        self.last_force = report.measured_force_n;
        self.last_iterations = report.qp_iterations;
        assert!(
            !self.sim.arm().write(t, &self.command).is_fault(),
            "arm write"
        );
        dt
    }

    fn controller_pose(&self) -> Isometry3<f64> {
        let mut d = ModelData::new(&self.model);
        let zeros = vec![0.0; self.model.nv()];
        self.model
            .compute_all(&mut d, self.arm.q(), &zeros, self.probe);
        *d.frame_pose()
    }
}

/// One tick's QP inputs, owned (rebuilt from public API, see the header).
struct QpSnapshot {
    minv: DMatrix<f64>,
    nle: DVector<f64>,
    jc: DMatrix<f64>,
    jc_dot_qd: Vec<f64>,
    ju: DMatrix<f64>,
    ju_dot_qd: Vec<f64>,
    fu: Vec<f64>,
    v_star: Vec<f64>,
    a_n: Vec<f64>,
}

/// Rebuilds QP inputs from the rig's current state, as the controller's tick would.
struct QpRecorder {
    data: ModelData,
    contact: control::controller::contact::ContactMaps,
    chol: DMatrix<f64>,
    weights: Vec<f64>,
    u_min: Vec<f64>,
    u_max: Vec<f64>,
    mu: f64,
}

impl QpRecorder {
    fn new(rig: &Rig) -> Self {
        let cfg = rig.controller.config();
        assert_eq!(
            cfg.contact,
            ContactKind::Normal,
            "the bench assumes n_c = 1"
        );
        let n = rig.model.nv();
        let contact = control::controller::contact::ContactMaps::new(cfg.contact, n);
        let nc = contact.nc();
        let nu = 6 - nc;
        let mut weights = vec![cfg.weights[3]; n + 6];
        for (i, w) in weights.iter_mut().enumerate() {
            if i < n {
                *w = cfg.weights[0];
            } else if i < n + nu {
                *w = if contact.free_axis(i - n) < 3 {
                    cfg.weights[1]
                } else {
                    cfg.weights[2]
                };
            }
        }
        let mut u_min = vec![0.0; n + nc];
        let mut u_max = vec![cfg.force_max_n; n + nc];
        for (i, j) in rig.model.joints().iter().enumerate() {
            u_min[i] = -j.effort;
            u_max[i] = j.effort;
        }
        Self {
            data: ModelData::new(&rig.model),
            contact,
            chol: DMatrix::zeros(n, n),
            weights,
            u_min,
            u_max,
            mu: cfg.friction_mu,
        }
    }

    fn inputs<'a>(&'a self, s: &'a QpSnapshot) -> QpInputs<'a> {
        QpInputs {
            minv: &s.minv,
            nle: &s.nle,
            jc: &s.jc,
            jc_dot_qd: &s.jc_dot_qd,
            ju: &s.ju,
            ju_dot_qd: &s.ju_dot_qd,
            fu: &s.fu,
            v_star: &s.v_star,
            a_n: &s.a_n,
            weights: &self.weights,
            u_min: &self.u_min,
            u_max: &self.u_max,
            mu: self.mu,
        }
    }

    fn record(&mut self, rig: &Rig) -> QpSnapshot {
        let cfg = rig.controller.config();
        let n = rig.model.nv();
        let nc = self.contact.nc();
        let nu = 6 - nc;
        let (q, qd) = (rig.arm.q(), rig.arm.qd());
        rig.model.compute_all(&mut self.data, q, qd, rig.probe);
        let pose = *self.data.frame_pose();
        let r = pose.rotation.to_rotation_matrix().into_inner();
        self.contact
            .update(&r, self.data.jacobian(), self.data.jdot_qdot(), qd);
        // M⁻¹ through the Cholesky factor.
        self.chol.copy_from(self.data.mass_matrix());
        assert!(cholesky_in_place(&mut self.chol), "M is SPD");
        let mut minv = DMatrix::zeros(n, n);
        for c in 0..n {
            for i in 0..n {
                let mut s = if i == c { 1.0 } else { 0.0 };
                for k in 0..i {
                    s -= self.chol[(i, k)] * minv[(k, c)];
                }
                minv[(i, c)] = s / self.chol[(i, i)];
            }
            for i in (0..n).rev() {
                let mut s = minv[(i, c)];
                for k in (i + 1)..n {
                    s -= self.chol[(k, i)] * minv[(k, c)];
                }
                minv[(i, c)] = s / self.chol[(i, i)];
            }
        }
        // Contact wrench on the probe in probe axes, from the simulator's ground truth.
        let truth = rig.sim.truth().expect("the simulator has ground truth");
        let rt = r.transpose();
        let w = truth.contact_wrench;
        let f = rt * Vector3::new(w[0], w[1], w[2]);
        let m = rt * Vector3::new(w[3], w[4], w[5]);
        let body = nalgebra::Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z);
        let mut fc = [0.0; 1];
        let mut fu = vec![0.0; nu];
        self.contact.split_wrench(&body, &mut fc, &mut fu);
        // Simplified outer loop (the controller's gains).
        let g = &cfg.gains;
        let reference = &rig.reference;
        let mut v_star = vec![0.0; n + 6];
        for i in 0..n {
            v_star[i] = -g.posture_kd * qd[i];
        }
        let tw = self.contact.body_twist;
        let e_p = rt * (pose.translation.vector - reference.position);
        let e_v = Vector3::new(tw[0], tw[1], tw[2]) - rt * reference.velocity;
        let e_r = so3::orientation_error(&r, &reference.rotation);
        let e_w = Vector3::new(tw[3], tw[4], tw[5]) - rt * reference.angular_velocity;
        let a_d = rt * reference.acceleration;
        for k in 0..nu {
            let axis = self.contact.free_axis(k);
            v_star[n + k] = if axis < 3 {
                a_d[axis] - g.position_kd[axis] * e_v[axis] - g.position_kp[axis] * e_p[axis]
            } else {
                let a = axis - 3;
                -g.orientation_kd[a] * e_w[a] - g.orientation_kp[a] * e_r[a]
            };
        }
        let (f_d, f_rate) = match reference.normal {
            NormalReference::Force {
                force_n,
                rate_n_per_s,
            } => (force_n, rate_n_per_s),
            NormalReference::Velocity { .. } => (0.0, 0.0),
        };
        let f_meas = fc[0];
        v_star[n + nu] = f_d - g.force_kp * (f_meas - f_d);
        let v_n: f64 = (0..n).map(|j| self.contact.jc[(nc - 1, j)] * qd[j]).sum();
        let k_env = cfg.admittance.stiffness_estimate_n_per_m;
        let v_ff = if k_env > 0.0 { -f_rate / k_env } else { 0.0 };
        let a_n = vec![-cfg.contact_damping_per_s * (v_n - v_ff)];
        QpSnapshot {
            minv,
            nle: self.data.nle().clone(),
            jc: self.contact.jc.clone(),
            jc_dot_qd: self.contact.jc_dot_qd.clone(),
            ju: self.contact.ju.clone(),
            ju_dot_qd: self.contact.ju_dot_qd.clone(),
            fu,
            v_star,
            a_n,
        }
    }
}

/// Snapshots of the QP inputs along `count` ticks of the closed loop, and the controller's
/// `P` at the last of them for a consistency check.
fn record_qp_inputs(count: usize) -> (QpRecorder, Vec<QpSnapshot>, DMatrix<f64>) {
    let mut rig = Rig::settled();
    let mut rec = QpRecorder::new(&rig);
    let mut snaps = Vec::with_capacity(count);
    for _ in 0..count {
        rig.step();
        snaps.push(rec.record(&rig));
    }
    let (p, ..) = rig.controller.qp().problem();
    (rec, snaps, p)
}

fn new_qp(rec: &QpRecorder, first: &QpSnapshot) -> InnerQp {
    let n = first.minv.nrows();
    InnerQp::new(n, first.jc.nrows(), &rec.inputs(first)).expect("QP builds")
}

fn tick_benches(c: &mut Criterion) {
    let mut group = c.benchmark_group("tick");
    let mut rig = Rig::settled();
    group.bench_function("torque_contact", |b| {
        b.iter_custom(|iters| (0..iters).map(|_| rig.step()).sum())
    });

    let (rec, snaps, p_ctl) = record_qp_inputs(2000);
    let mut qp = new_qp(&rec, &snaps[0]);
    // The rebuilt inputs give the controller's P (it depends on M⁻¹, J_c, J_u and W only).
    qp.solve(&rec.inputs(snaps.last().expect("snapshots")))
        .expect("QP solves");
    let (p_bench, ..) = qp.problem();
    let dp = (&p_bench - &p_ctl).abs().max() / p_ctl.abs().max();
    assert!(
        dp < 1e-9,
        "rebuilt P differs from the controller's by {dp:e}"
    );
    for (name, closed_form) in [("qp_solve", true), ("qp_solve_clarabel", false)] {
        qp.set_closed_form(closed_form);
        let mut i = 0;
        group.bench_function(name, |b| {
            b.iter(|| {
                i = (i + 1) % snaps.len();
                qp.solve(black_box(&rec.inputs(&snaps[i])))
                    .expect("QP solves");
                black_box(qp.u());
            })
        });
    }
    group.finish();
}

/// `p`-quantile (nearest rank) of sorted durations, µs.
fn quantile_us(sorted: &[Duration], p: f64) -> f64 {
    let idx = ((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[idx].as_secs_f64() * 1e6
}

/// One distribution as JSON; `iterations`, `closed_form` and `polished` (Clarabel's solutions
/// polished on their active set) are totals over its solutions.
fn summary(mut d: Vec<Duration>, iterations: u64, closed_form: u64, polished: u64) -> String {
    d.sort_unstable();
    let mean = d.iter().sum::<Duration>().as_secs_f64() * 1e6 / d.len() as f64;
    format!(
        "{{\"n\": {}, \"qp_iterations_mean\": {:.2}, \"closed_form_share\": {:.3}, \"polished_share\": {:.3}, \"mean_us\": {:.2}, \"p50_us\": {:.2}, \"p99_us\": {:.2}, \"p999_us\": {:.2}, \"max_us\": {:.2}}}",
        d.len(),
        iterations as f64 / d.len() as f64,
        closed_form as f64 / d.len() as f64,
        polished as f64 / d.len() as f64,
        mean,
        quantile_us(&d, 0.5),
        quantile_us(&d, 0.99),
        quantile_us(&d, 0.999),
        d.last().map_or(0.0, |x| x.as_secs_f64() * 1e6),
    )
}

/// Per-tick percentiles over 20 000 ticks (criterion reports means and medians only). Under
/// `cargo test --benches` (no `--bench` flag) only a few hundred ticks are run.
fn percentiles(_c: &mut Criterion) {
    let ticks = if std::env::args().any(|a| a == "--bench") {
        20_000
    } else {
        500
    };
    // Measured the way the control loop runs: on its own thread under SCHED_FIFO when the OS
    // allows it (otherwise other processes preempt it for whole time slices).
    std::thread::spawn(move || percentiles_on_this_thread(ticks))
        .join()
        .expect("percentile thread");
}

fn percentiles_on_this_thread(ticks: usize) {
    let realtime = control::rt::make_current_thread_realtime(80).is_ok();
    let mut rig = Rig::settled();
    for _ in 0..200 {
        rig.step();
    }
    let (mut tick_iterations, mut tick_closed, mut tick_polished) = (0u64, 0u64, 0u64);
    let tick: Vec<Duration> = (0..ticks)
        .map(|_| {
            let dt = rig.step();
            tick_iterations += u64::from(rig.last_iterations);
            tick_closed += u64::from(rig.controller.qp().solved_in_closed_form());
            tick_polished += u64::from(rig.controller.qp().polished());
            dt
        })
        .collect();

    let (rec, snaps, _) = record_qp_inputs(2000);
    let mut qp = new_qp(&rec, &snaps[0]);
    let mut solves = |closed_form: bool| {
        qp.set_closed_form(closed_form);
        let (mut iterations, mut closed, mut polished) = (0u64, 0u64, 0u64);
        let d: Vec<Duration> = (0..ticks)
            .map(|k| {
                let x = rec.inputs(&snaps[k % snaps.len()]);
                let t0 = Instant::now();
                qp.solve(black_box(&x)).expect("QP solves");
                let dt = t0.elapsed();
                black_box(qp.u());
                iterations += u64::from(qp.iterations());
                closed += u64::from(qp.solved_in_closed_form());
                polished += u64::from(qp.polished());
                dt
            })
            .collect();
        summary(d, iterations, closed, polished)
    };
    let solve = solves(true);
    let clarabel = solves(false);
    // Clarabel with and without the polish, alternating problem by problem in the same window
    // (so that load on the machine falls on both alike): what the polish costs.
    qp.set_closed_form(false);
    let (mut with, mut without) = (Vec::with_capacity(ticks), Vec::with_capacity(ticks));
    let (mut it_with, mut it_without, mut polished) = (0u64, 0u64, 0u64);
    for k in 0..ticks {
        let x = rec.inputs(&snaps[k % snaps.len()]);
        for polish in [k % 2 == 0, k % 2 != 0] {
            qp.set_polish(polish);
            let t0 = Instant::now();
            qp.solve(black_box(&x)).expect("QP solves");
            let dt = t0.elapsed();
            black_box(qp.u());
            if polish {
                with.push(dt);
                it_with += u64::from(qp.iterations());
                polished += u64::from(qp.polished());
            } else {
                without.push(dt);
                it_without += u64::from(qp.iterations());
            }
        }
    }
    qp.set_polish(true);
    let paired_with = summary(with, it_with, 0, polished);
    let paired_without = summary(without, it_without, 0, 0);
    println!(
        "tick-percentiles {{\"tick\": {}, \"qp_solve\": {solve}, \"qp_solve_clarabel\": {clarabel}, \"qp_solve_clarabel_paired_polished\": {paired_with}, \"qp_solve_clarabel_paired_unpolished\": {paired_without}, \"realtime_policy\": {realtime}}}",
        summary(tick, tick_iterations, tick_closed, tick_polished),
    );
}

criterion_group!(benches, tick_benches, percentiles);
criterion_main!(benches);
