//! Tests of the embedded simulator (`control::sim`): that the plant really differs from the
//! controller's model, that joint friction holds and lets go, that the contact gives the force,
//! penetration, restoring moment and friction it should, that the FT300 samples at 100 Hz with the
//! configured noise and quantisation and feels the tool's weight, that the servo acts one period late,
//! that the integrator is stable on a rigid board at 1 kHz, and that the configuration is checked.
//!
//! The arm starts at `Q0`, a scanning pose with the probe pointing straight down at
//! (0.394, 0, 0.263) m; boards are placed relative to the probe, so no inverse kinematics is needed.

use control::hardware::{Actuation, ArmCommand, ArmState, CycleStatus, Hardware, WrenchSample};
use control::model::{ModelData, RobotModel};
use control::sim::{
    ContactMaterial, ContactState, FlatBoard, NoSurface, ProbeContact, SimConfig, SimError,
    Simulator, Surface, ERR_COMMAND_MISMATCH,
};
use nalgebra::{Isometry3, Rotation3, UnitQuaternion, Vector3, Vector6};

const Q0: [f64; 6] = [0.0, -0.3, -1.0, 0.0, 1.3, 0.0];
const G: f64 = 9.81;
const SEED: u64 = 20240611;

fn xarm() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("config/robots/xarm6.urdf loads")
}

fn no_friction(mut cfg: SimConfig) -> SimConfig {
    cfg.plant.viscous_friction_n_m_s_per_rad = vec![0.0; 6];
    cfg.plant.coulomb_friction_n_m = vec![0.0; 6];
    cfg
}

fn sim(cfg: &SimConfig, surface: Box<dyn Surface>, actuation: Actuation) -> Simulator {
    Simulator::new(&xarm(), cfg, surface, &Q0, actuation, SEED).expect("simulator builds")
}

/// Probe pose of `model` at `q`.
fn probe_pose(model: &RobotModel, q: &[f64]) -> Isometry3<f64> {
    let mut d = ModelData::new(model);
    model.forward_kinematics(&mut d, q);
    model.frame_pose(&d, model.frame_id("probe").expect("probe frame"))
}

/// A board facing the probe at `Q0`, its surface `gap_m` ahead of the probe face (negative: the
/// face starts that far inside), its outward normal against the probe's `z`.
fn board_ahead(gap_m: f64, material: ContactMaterial) -> FlatBoard {
    let pose = probe_pose(&xarm(), &Q0);
    let z = pose.rotation * Vector3::z();
    FlatBoard::new(pose.translation.vector + z * gap_m, -z, material).expect("valid board")
}

/// A torque controller's view of the plant: its own copy of the plant's model.
struct PlantModel {
    model: RobotModel,
    data: ModelData,
    jac: nalgebra::DMatrix<f64>,
}

impl PlantModel {
    fn of(sim: &Simulator) -> Self {
        let model = sim.plant_model().clone();
        let data = ModelData::new(&model);
        let jac = nalgebra::DMatrix::zeros(6, model.nv());
        Self { model, data, jac }
    }

    fn gravity(&mut self, q: &[f64]) -> [f64; 7] {
        self.model.gravity_torques(&mut self.data, q);
        let mut tau = [0.0; 7];
        tau[..6].copy_from_slice(self.data.gravity().as_slice());
        tau
    }

    /// `g(q) + Jᵀ w` with `w` a wrench at the probe, world-aligned.
    fn gravity_plus_wrench(&mut self, q: &[f64], w: &Vector6<f64>) -> [f64; 7] {
        let mut tau = self.gravity(q);
        let probe = self.model.frame_id("probe").expect("probe");
        self.model.forward_kinematics(&mut self.data, q);
        self.model.frame_jacobian(&self.data, probe, &mut self.jac);
        for (i, t) in tau.iter_mut().take(6).enumerate() {
            *t += (0..6).map(|r| self.jac[(r, i)] * w[r]).sum::<f64>();
        }
        tau
    }

    fn probe_twist(&mut self, q: &[f64], qd: &[f64]) -> Vector6<f64> {
        let probe = self.model.frame_id("probe").expect("probe");
        self.model.forward_kinematics(&mut self.data, q);
        self.model.frame_jacobian(&self.data, probe, &mut self.jac);
        let mut v = Vector6::zeros();
        for r in 0..6 {
            v[r] = (0..6).map(|i| self.jac[(r, i)] * qd[i]).sum();
        }
        v
    }
}

fn torque(tau: [f64; 7]) -> ArmCommand {
    ArmCommand::Torque { n: 6, tau }
}

/// Runs the loop at `dt` for `cycles` cycles from the simulator's current time: read, then write
/// what `control` returns. Returns the last state.
fn run(
    sim: &mut Simulator,
    dt: f64,
    cycles: usize,
    mut control: impl FnMut(&ArmState, &Simulator) -> ArmCommand,
) -> ArmState {
    let t0 = sim.time_s();
    let mut st = ArmState::new(6);
    for k in 0..cycles {
        let t = t0 + k as f64 * dt;
        assert_eq!(sim.arm().read(t, &mut st), CycleStatus::Ok, "read at {t}");
        let cmd = control(&st, sim);
        assert_eq!(sim.arm().write(t, &cmd), CycleStatus::Ok, "write at {t}");
    }
    st
}

fn max_dev(q: &[f64], q0: &[f64]) -> f64 {
    q.iter()
        .zip(q0)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max)
}

#[test]
fn the_plant_is_perturbed_as_configured() {
    let s = sim(
        &SimConfig::default(),
        Box::new(NoSurface),
        Actuation::Torque,
    );
    let nominal = xarm();
    let scales = s.mass_scales();
    assert_eq!(scales.len(), 9);
    let mut spread = 0.0_f64;
    for (link, scale) in scales {
        let m0 = nominal.link_mass(link).expect("massive link");
        let m = s.plant_model().link_mass(link).expect("massive link");
        assert!(
            (m - m0 * scale).abs() < 1e-12,
            "{link}: {m} vs {m0}·{scale}"
        );
        if ["ft300", "probe_holder", "probe_body"].contains(&link.as_str()) {
            assert_eq!(*scale, 1.10, "{link}");
        } else {
            assert!((0.95..=1.05).contains(scale), "{link}: {scale}");
            spread = spread.max((scale - 1.0).abs());
        }
    }
    assert!(spread > 0.01, "the arm links are perturbed ({spread})");
    // Deterministic for a seed, different for another.
    let again = sim(
        &SimConfig::default(),
        Box::new(NoSurface),
        Actuation::Torque,
    );
    assert_eq!(again.mass_scales(), scales);
    let other = Simulator::new(
        &xarm(),
        &SimConfig::default(),
        Box::new(NoSurface),
        &Q0,
        Actuation::Torque,
        SEED + 1,
    )
    .expect("builds");
    assert_ne!(other.mass_scales(), scales);
}

#[test]
fn plant_gravity_holds_the_free_arm_and_nominal_gravity_does_not() {
    // Without friction, so that nothing but the model error decides.
    let cfg = no_friction(SimConfig::default());
    let mut s = sim(&cfg, Box::new(NoSurface), Actuation::Torque);
    let mut pm = PlantModel::of(&s);
    let st = run(&mut s, 0.001, 2000, |st, _| torque(pm.gravity(st.q())));
    let held = max_dev(st.q(), &Q0);
    assert!(
        held < 1e-7,
        "the plant's own gravity holds the arm: drift {held}"
    );

    let mut s = sim(&cfg, Box::new(NoSurface), Actuation::Torque);
    let nominal = xarm();
    let mut d = ModelData::new(&nominal);
    let st = run(&mut s, 0.001, 1000, |st, _| {
        nominal.gravity_torques(&mut d, st.q());
        let mut tau = [0.0; 7];
        tau[..6].copy_from_slice(d.gravity().as_slice());
        torque(tau)
    });
    let drift = max_dev(st.q(), &Q0);
    assert!(
        drift > 1e-2,
        "the nominal model's gravity lets the plant drift: {drift}"
    );

    // With the default friction, the plant's gravity still holds it.
    let mut s = sim(
        &SimConfig::default(),
        Box::new(NoSurface),
        Actuation::Torque,
    );
    let mut pm = PlantModel::of(&s);
    let st = run(&mut s, 0.001, 2000, |st, _| torque(pm.gravity(st.q())));
    assert!(max_dev(st.q(), &Q0) < 1e-7);
    assert!(max_dev(st.qd(), &[0.0; 6]) < 1e-7);
}

#[test]
fn coulomb_friction_holds_below_its_level_and_lets_go_above() {
    let cfg = SimConfig::default();
    let f1 = cfg.plant.coulomb_friction_n_m[0];
    // Joint 1 is vertical: gravity never loads it.
    for (factor, moves) in [(0.5, false), (1.5, true)] {
        let mut s = sim(&cfg, Box::new(NoSurface), Actuation::Torque);
        let mut pm = PlantModel::of(&s);
        let st = run(&mut s, 0.001, 1000, |st, _| {
            let mut tau = pm.gravity(st.q());
            tau[0] += factor * f1;
            torque(tau)
        });
        let dq = (st.q[0] - Q0[0]).abs();
        if moves {
            assert!(dq > 2e-2, "{factor}·F_c makes joint 1 slip: {dq}");
        } else {
            assert!(dq < 2e-4, "{factor}·F_c is held by friction: {dq}");
        }
    }
}

/// Presses the probe on a board `gap_m` ahead with a constant force `force_n` along the probe's `z`,
/// by `τ = g + Jᵀ f` on the plant's model, for `cycles` cycles at `dt`.
fn press(
    cfg: &SimConfig,
    material: ContactMaterial,
    force_n: f64,
    dt: f64,
    cycles: usize,
) -> Simulator {
    let board = board_ahead(0.0, material);
    let normal = *board.normal();
    let mut s = sim(cfg, Box::new(board), Actuation::Torque);
    let mut pm = PlantModel::of(&s);
    let f = -normal * force_n;
    let w = Vector6::new(f.x, f.y, f.z, 0.0, 0.0, 0.0);
    run(&mut s, dt, cycles, |st, _| {
        torque(pm.gravity_plus_wrench(st.q(), &w))
    });
    s
}

#[test]
fn a_pressed_probe_settles_to_the_force_and_penetrates_by_f_over_k() {
    // Frictionless joints: the contact law alone decides where it settles (with joint friction the
    // arm sticks short of the force; see the next test).
    let material = ContactMaterial::rigid_board();
    let s = press(
        &no_friction(SimConfig::default()),
        material,
        10.0,
        0.001,
        3000,
    );
    let truth = s.truth().expect("the simulator has truth");
    assert!(truth.in_contact);
    let f = truth.contact_normal_force;
    assert!(
        (f - 10.0).abs() < 0.3,
        "normal force {f} N, want 10 N within 3 %"
    );
    // Penetration of the face centre: 10 N / 20 N/mm = 0.5 mm.
    let board = board_ahead(0.0, material);
    let p = truth.probe_pose.translation.vector;
    let depth = -board.query(&p).signed_distance_m;
    assert!(
        (depth - 0.5e-3).abs() < 0.025e-3,
        "penetration {depth} m, want 0.5 mm"
    );
    // The probe stays square to the board: no net moment, and the force is along the normal.
    let w = truth.contact_wrench;
    let tangential = (Vector3::new(w[0], w[1], w[2]) - board.normal() * f).norm();
    assert!(tangential < 0.1, "tangential force {tangential}");
    assert!(Vector3::new(w[3], w[4], w[5]).norm() < 0.05, "moment {w}");
    // The FT300 (noise-free value) feels the contact plus the tool's weight along its z (down).
    let m_tool = s.plant().distal_tool().mass_kg;
    let ft = s.ft300().latest_true();
    assert!(
        (ft[2] - (m_tool * G - 10.0)).abs() < 0.35,
        "FT300 fz {}",
        ft[2]
    );
}

#[test]
fn joint_friction_makes_an_open_loop_press_stick_off_the_force() {
    // The same press on the arm with its friction: the joints stick where the impact left them, and
    // the error creeps off only slowly, as on a real arm; a force controller needs its integral.
    let cfg = SimConfig::default();
    let material = ContactMaterial::rigid_board();
    let early = press(&cfg, material, 10.0, 0.001, 500);
    let late = press(&cfg, material, 10.0, 0.001, 3000);
    let e_early = (early.truth().expect("truth").contact_normal_force - 10.0).abs();
    let e_late = (late.truth().expect("truth").contact_normal_force - 10.0).abs();
    assert!(
        e_early > 0.2,
        "joint friction holds the probe off the force: {e_early} N"
    );
    assert!(
        e_late < e_early,
        "and the error creeps off: {e_late} < {e_early}"
    );
    // Bounded by the joint friction over the lever arms: about 2 N at most here.
    assert!(e_early < 2.0, "{e_early} N");
}

#[test]
fn on_soft_tissue_the_probe_sinks_deeper() {
    let material = ContactMaterial::soft_tissue();
    let s = press(
        &no_friction(SimConfig::default()),
        material,
        10.0,
        0.001,
        3000,
    );
    let truth = s.truth().expect("truth");
    assert!(
        (truth.contact_normal_force - 10.0).abs() < 0.3,
        "{}",
        truth.contact_normal_force
    );
    let board = board_ahead(0.0, material);
    let depth = -board
        .query(&truth.probe_pose.translation.vector)
        .signed_distance_m;
    let want = 10.0 / material.stiffness_n_per_m;
    assert!((depth - want).abs() < 0.05 * want, "{depth} vs {want}");
}

#[test]
fn a_tilted_probe_feels_a_restoring_moment() {
    let contact = ProbeContact::new([0.080, 0.015], [7, 3], 0.002);
    assert_eq!(contact.points().len(), 21);
    let material = ContactMaterial::rigid_board();
    for (axis, angle) in [
        (Vector3::y(), 0.05),
        (Vector3::y(), -0.05),
        (Vector3::x(), 0.05),
        (Vector3::x(), -0.08),
    ] {
        // Probe at the origin, face square to world z; the board is tilted by `angle` about `axis`
        // and cuts the face centre 0.3 mm deep.
        let n =
            Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle) * -Vector3::z();
        let board = FlatBoard::new(Vector3::new(0.0, 0.0, -3e-4), n, material).expect("board");
        let mut out = ContactState::default();
        contact.evaluate(&board, &Isometry3::identity(), &Vector6::zeros(), &mut out);
        assert!(out.in_contact());
        let moment = Vector3::new(out.wrench[3], out.wrench[4], out.wrench[5]);
        // The rotation that would square the probe to the board: probe z onto −n.
        let align = Vector3::z().cross(&-n);
        assert!(
            moment.dot(&align) > 0.0,
            "axis {axis:?} angle {angle}: moment {moment:?} does not turn the face toward the board"
        );
        // And it is a real lever: comparable to the force times a good fraction of the half-face.
        let half = if axis == Vector3::y() { 0.040 } else { 0.0075 };
        assert!(
            moment.norm() > 0.05 * out.normal_force_n * half,
            "{moment:?}"
        );
    }

    // In the simulator, holding the arm on its servo, against a board tilted about the probe's y.
    let pose = probe_pose(&xarm(), &Q0);
    let z = pose.rotation * Vector3::z();
    let y = pose.rotation * Vector3::y();
    let n = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(y), 0.03) * -z;
    let board = FlatBoard::new(pose.translation.vector + z * -3e-4, n, material).expect("board");
    let mut s = sim(&SimConfig::default(), Box::new(board), Actuation::Servo);
    run(&mut s, 0.004, 100, |_, _| ArmCommand::Hold);
    let truth = s.truth().expect("truth");
    assert!(truth.in_contact);
    let w = truth.contact_wrench;
    let moment = Vector3::new(w[3], w[4], w[5]);
    assert!(moment.dot(&z.cross(&-n)) > 0.0, "{moment:?}");
}

#[test]
fn sliding_on_the_board_gives_mu_times_the_normal_force() {
    let material = ContactMaterial::rigid_board();
    // The contact law alone: the probe 0.5 mm into a flat board, sliding at 20 mm/s along x.
    let contact = ProbeContact::new([0.080, 0.015], [7, 3], 0.002);
    let board = FlatBoard::new(Vector3::new(0.0, 0.0, -5e-4), -Vector3::z(), material).expect("b");
    let mut out = ContactState::default();
    let v = 0.02;
    contact.evaluate(
        &board,
        &Isometry3::identity(),
        &Vector6::new(v, 0.0, 0.0, 0.0, 0.0, 0.0),
        &mut out,
    );
    assert!(
        (out.normal_force_n - 10.0).abs() < 1e-9,
        "{}",
        out.normal_force_n
    );
    let want = material.friction_mu * out.normal_force_n * (v / 0.002_f64).tanh()
        + material.viscous_n_s_per_m * v;
    assert!(
        (-out.wrench[0] - want).abs() < 1e-9,
        "{} vs {want}",
        -out.wrench[0]
    );
    assert!(out.wrench[1].abs() < 1e-12);

    // In the simulator: pressed with 10 N and pushed along the board (probe y, the sweep direction)
    // by a force that regulates the sliding speed to 20 mm/s.
    let board = board_ahead(0.0, material);
    let normal = *board.normal();
    let pose = probe_pose(&xarm(), &Q0);
    let along = pose.rotation * Vector3::y();
    let mut s = sim(&SimConfig::default(), Box::new(board), Actuation::Torque);
    let mut pm = PlantModel::of(&s);
    let mu = material.friction_mu;
    let mut checked = 0;
    run(&mut s, 0.001, 800, |st, sim| {
        let truth = sim.truth().expect("truth");
        let v = pm.probe_twist(st.q(), st.qd());
        let v_t = Vector3::new(v[0], v[1], v[2]);
        let v_t = v_t - normal * normal.dot(&v_t);
        let push = mu * 10.0 + 300.0 * (0.02 - along.dot(&v_t));
        let f = -normal * 10.0 + along * push;
        let w = Vector6::new(f.x, f.y, f.z, 0.0, 0.0, 0.0);
        if st.t > 0.4 {
            let fw = truth.contact_wrench;
            let fc = Vector3::new(fw[0], fw[1], fw[2]);
            let f_n = fc.dot(&normal);
            let f_t = (fc - normal * f_n).norm();
            let speed = v_t.norm();
            assert!(speed > 0.008, "sliding at {speed} m/s");
            let want = mu * f_n * (speed / 0.002).tanh() + material.viscous_n_s_per_m * speed;
            assert!(
                (f_t - want).abs() < 0.03 * want,
                "t {}: {f_t} vs {want}",
                st.t
            );
            checked += 1;
        }
        torque(pm.gravity_plus_wrench(st.q(), &w))
    });
    assert!(checked > 300);
}

/// Reads the sensor once per ms for `ms` milliseconds while the arm holds still under the plant's
/// gravity; returns the new samples.
fn collect_samples(s: &mut Simulator, ms: usize) -> Vec<WrenchSample> {
    let mut pm = PlantModel::of(s);
    let mut samples = Vec::new();
    let t0 = s.time_s();
    let mut st = ArmState::new(6);
    for k in 1..=ms {
        let t = t0 + k as f64 * 0.001;
        assert_eq!(s.arm().read(t, &mut st), CycleStatus::Ok);
        let tau = pm.gravity(st.q());
        assert_eq!(s.arm().write(t, &torque(tau)), CycleStatus::Ok);
        let mut w = WrenchSample::default();
        match s.sensor().read(t, &mut w) {
            CycleStatus::Ok => samples.push(w),
            CycleStatus::Stale => {}
            other => panic!("sensor read: {other:?}"),
        }
    }
    samples
}

#[test]
fn the_ft300_samples_at_100_hz_quantised_and_with_the_configured_noise() {
    let mut s = sim(
        &SimConfig::default(),
        Box::new(NoSurface),
        Actuation::Torque,
    );
    let samples = collect_samples(&mut s, 10_000);
    assert!(
        (999..=1001).contains(&samples.len()),
        "{} samples in 10 s",
        samples.len()
    );
    for pair in samples.windows(2) {
        assert_eq!(pair[1].seq, pair[0].seq + 1);
        assert!(
            (pair[1].t - pair[0].t - 0.01).abs() < 1e-9,
            "{} {}",
            pair[0].t,
            pair[1].t
        );
    }
    for w in &samples {
        for a in 0..6 {
            let step = if a < 3 { 0.01 } else { 0.001 };
            let counts = w.wrench[a] / step;
            assert!(
                (counts - counts.round()).abs() < 1e-6,
                "axis {a}: {}",
                w.wrench[a]
            );
        }
    }
    let n = samples.len() as f64;
    let mean: Vector6<f64> = samples.iter().map(|w| w.wrench).sum::<Vector6<f64>>() / n;
    let var: Vector6<f64> = samples
        .iter()
        .map(|w| (w.wrench - mean).component_mul(&(w.wrench - mean)))
        .sum::<Vector6<f64>>()
        / (n - 1.0);
    let cfg = SimConfig::default().ft300;
    for a in 0..6 {
        let sigma = var[a].sqrt();
        let want = if a < 3 {
            cfg.force_noise_n
        } else {
            cfg.torque_noise_n_m
        };
        assert!(
            (sigma - want).abs() < 0.1 * want,
            "axis {a}: σ {sigma} vs {want}"
        );
    }

    // In the air and at rest, the reading minus the bias is the distal tool's weight, sensor frame:
    // worked out here from the URDF (holder COM 20 mm, probe body COM 90 mm beyond the sensing plane,
    // both on the axis) and the plant's masses.
    let bias = *s.ft300().bias();
    assert!(bias.iter().any(|b| b.abs() > 1e-3), "a bias was drawn");
    assert!(bias.fixed_rows::<3>(0).iter().all(|b| b.abs() <= 3.0));
    assert!(bias.fixed_rows::<3>(3).iter().all(|b| b.abs() <= 0.1));
    let m_holder = s.plant_model().link_mass("probe_holder").expect("holder");
    let m_probe = s.plant_model().link_mass("probe_body").expect("probe");
    assert!((m_holder - 0.132).abs() < 1e-12 && (m_probe - 0.22).abs() < 1e-12);
    let mut d = ModelData::new(s.plant_model());
    s.plant_model().forward_kinematics(&mut d, s.plant().q());
    let sensor = s.plant_model().frame_id("ft_sensor").expect("sensor");
    let r_s = s.plant_model().frame_pose(&d, sensor).rotation;
    let g_s = r_s.inverse() * Vector3::new(0.0, 0.0, -G);
    let f_want = (m_holder + m_probe) * g_s;
    let n_want = Vector3::new(0.0, 0.0, 0.020).cross(&(m_holder * g_s))
        + Vector3::new(0.0, 0.0, 0.090).cross(&(m_probe * g_s));
    let got = mean - bias;
    for a in 0..3 {
        assert!(
            (got[a] - f_want[a]).abs() < 0.02,
            "f{a}: {} vs {}",
            got[a],
            f_want[a]
        );
        assert!(
            (got[a + 3] - n_want[a]).abs() < 1e-3,
            "n{a}: {} vs {}",
            got[a + 3],
            n_want[a]
        );
    }
    // Pointing down: the weight is along +z of the sensor.
    assert!((got[2] - 0.352 * G).abs() < 0.02, "{}", got[2]);
}

#[test]
fn the_ft300_feels_the_inertia_of_the_moving_tool() {
    // The wrist and the base swing under sinusoidal torques (a few m/s² at the tool). The sensor's
    // noise-free force must be m (g − a_c) in its frame, with a_c the tool's centre-of-mass
    // acceleration worked out here by central differences of its forward kinematics: the tool is
    // the probe holder (0.132 kg, COM 20 mm beyond the sensing plane) and the probe body (0.22 kg,
    // COM 90 mm), both on the sensor's z axis.
    let mut s = sim(
        &SimConfig::default(),
        Box::new(NoSurface),
        Actuation::Torque,
    );
    let mut pm = PlantModel::of(&s);
    let model = s.plant_model().clone();
    let sensor = model.frame_id("ft_sensor").expect("sensor");
    let mut d = ModelData::new(&model);
    let (m_h, m_p) = (0.132, 0.22);
    let mass = m_h + m_p;
    let com = Vector3::new(0.0, 0.0, (m_h * 0.020 + m_p * 0.090) / mass);
    let mut poses = Vec::new();
    let mut samples = Vec::new();
    let mut last_seq = 0;
    run(&mut s, 0.001, 1200, |st, sim| {
        model.forward_kinematics(&mut d, st.q());
        let x = model.frame_pose(&d, sensor);
        poses.push((st.t, x.rotation, x * nalgebra::Point3::from(com)));
        let latest = *sim.ft300().latest();
        if latest.seq != last_seq {
            last_seq = latest.seq;
            samples.push((latest.t, *sim.ft300().latest_true()));
        }
        let mut tau = pm.gravity(st.q());
        let w = 2.0 * std::f64::consts::PI * 2.0;
        tau[0] += 3.0 * (w * st.t).sin();
        tau[4] += 0.5 * (w * st.t).sin();
        tau[3] += 0.2 * (1.3 * w * st.t).cos();
        torque(tau)
    });
    let mut checked = 0;
    let mut largest_accel = 0.0_f64;
    for (t, measured) in samples.iter().filter(|(t, _)| *t > 0.05 && *t < 1.1) {
        let k = poses
            .iter()
            .position(|(tp, _, _)| (tp - t).abs() < 1e-9)
            .expect("a pose at the sample time");
        let a_c = (poses[k + 1].2.coords - 2.0 * poses[k].2.coords + poses[k - 1].2.coords) / 1e-6;
        largest_accel = largest_accel.max(a_c.norm());
        let want = poses[k].1.inverse() * (mass * (Vector3::new(0.0, 0.0, -G) - a_c));
        let got = Vector3::new(measured[0], measured[1], measured[2]);
        let tol = 0.01 + 0.02 * mass * a_c.norm();
        assert!(
            (got - want).norm() < tol,
            "t {t}: {got:?} vs {want:?} (a_c {a_c:?})"
        );
        checked += 1;
    }
    assert!(checked > 100, "{checked} samples checked");
    assert!(
        largest_accel > 2.0,
        "the tool accelerated: {largest_accel} m/s²"
    );
}

#[test]
fn the_ft300_reports_stale_between_samples_and_saturates_like_the_device() {
    let mut s = sim(
        &SimConfig::default(),
        Box::new(NoSurface),
        Actuation::Torque,
    );
    let mut w = WrenchSample::default();
    // The first sample exists from the start (taken at t = 0).
    assert_eq!(s.sensor().read(0.0, &mut w), CycleStatus::Ok);
    assert_eq!(w.seq, 1);
    assert_eq!(s.sensor().read(0.0, &mut w), CycleStatus::Stale);
    assert_eq!(w.seq, 1, "a stale read still returns the latest sample");

    // 400 N on a hand-held probe saturates the force axes at 327.67 N.
    s.set_hand_wrench(Vector6::new(0.0, 0.0, 400.0, 0.0, 0.0, 0.0));
    let mut st = ArmState::new(6);
    assert_eq!(s.arm().read(0.0105, &mut st), CycleStatus::Ok);
    assert_eq!(s.sensor().read(0.0105, &mut w), CycleStatus::Ok);
    assert_eq!(w.seq, 2);
    assert!((w.wrench[2] - -327.67).abs() < 1e-9, "{}", w.wrench[2]);
}

#[test]
fn the_servo_acts_on_a_target_exactly_one_period_later() {
    let period = Actuation::Servo.period_s();
    let cycles = 150;
    let step_at = 10;
    let target = |k: usize| {
        let mut q = [0.0; 7];
        q[..6].copy_from_slice(&Q0);
        if k >= step_at {
            q[1] += 0.02;
            q[5] += 0.05;
        }
        ArmCommand::Servo { n: 6, q }
    };
    let trajectory = |latency: f64| {
        let mut cfg = SimConfig::default();
        cfg.plant.servo_latency_s = latency;
        let mut s = sim(&cfg, Box::new(NoSurface), Actuation::Servo);
        let mut qs = Vec::new();
        let mut k = 0;
        run(&mut s, period, cycles, |st, _| {
            qs.push(st.q);
            k += 1;
            target(k - 1)
        });
        qs
    };
    let late = trajectory(0.004);
    let prompt = trajectory(0.0);
    // Nothing moves before the step is active (it was written at cycle `step_at`).
    for (k, q) in late.iter().enumerate().take(step_at + 2) {
        assert!(max_dev(&q[..6], &Q0) < 1e-9, "cycle {k} moved early");
    }
    assert!(max_dev(&prompt[step_at + 1][..6], &Q0) > 1e-4);
    assert!(max_dev(&late[step_at + 2][..6], &Q0) > 1e-4);
    // Exactly one period of delay: the same trajectory, shifted by one cycle.
    for k in 0..cycles - 1 {
        let d = max_dev(&late[k + 1][..6], &prompt[k][..6]);
        assert!(d < 1e-9, "cycle {k}: {d}");
    }
    // And it tracks: within 0.1 mrad after 0.5 s.
    let end = &late[cycles - 1];
    assert!((end[1] - (Q0[1] + 0.02)).abs() < 1e-4, "{}", end[1]);
    assert!((end[5] - (Q0[5] + 0.05)).abs() < 1e-4, "{}", end[5]);
}

#[test]
fn the_servo_tracks_a_ramp() {
    let period = Actuation::Servo.period_s();
    let mut s = sim(&SimConfig::default(), Box::new(NoSurface), Actuation::Servo);
    let speed = 0.2; // rad/s on every joint
    let mut worst = 0.0_f64;
    run(&mut s, period, 250, |st, _| {
        let t = st.t;
        if t > 0.3 {
            // The target written one period ago is what the servo is tracking now.
            for (q, q0) in st.q().iter().zip(Q0) {
                let want = q0 + speed * (t - period);
                worst = worst.max((q - want).abs());
            }
        }
        let mut q = [0.0; 7];
        for (q, q0) in q.iter_mut().zip(Q0) {
            *q = q0 + speed * t;
        }
        ArmCommand::Servo { n: 6, q }
    });
    // What is left is the targets' own staircase: half a period at 0.2 rad/s is 0.4 mrad.
    assert!(worst < 6e-4, "ramp tracking error {worst} rad");
}

#[test]
fn the_integrator_is_stable_on_the_rigid_board_at_1_khz() {
    // One substep per millisecond, frictionless joints (nothing to damp the contact but itself).
    let mut cfg = no_friction(SimConfig::default());
    cfg.substeps_per_ms = 1;
    let material = ContactMaterial::rigid_board();
    // Start 2 mm above the board and push 20 N toward it: it hits at speed, then presses, then slides
    // across the probe (its x, where the arm's effective mass is smallest) at 20 mm/s.
    let board = board_ahead(0.002, material);
    let normal = *board.normal();
    let across = probe_pose(&xarm(), &Q0).rotation * Vector3::x();
    let mut s = sim(&cfg, Box::new(board), Actuation::Torque);
    let mut pm = PlantModel::of(&s);
    let mut forces = Vec::new();
    let mut tangential = Vec::new();
    let mut slip = Vec::new();
    run(&mut s, 0.001, 3000, |st, sim| {
        let truth = sim.truth().expect("truth");
        assert!(st.q().iter().chain(st.qd()).all(|x| x.is_finite()));
        assert!(
            truth.contact_normal_force < 200.0,
            "t {}: {}",
            st.t,
            truth.contact_normal_force
        );
        forces.push(truth.contact_normal_force);
        let w = truth.contact_wrench;
        let fc = Vector3::new(w[0], w[1], w[2]);
        tangential.push((fc - normal * normal.dot(&fc)).norm());
        let v = pm.probe_twist(st.q(), st.qd());
        let v_lin = Vector3::new(v[0], v[1], v[2]);
        slip.push((v_lin - normal * normal.dot(&v_lin)).norm());
        let speed = across.dot(&v_lin);
        let push = if st.t > 1.5 {
            material.friction_mu * 20.0 + 100.0 * (0.02 - speed)
        } else {
            0.0
        };
        let f = -normal * 20.0 + across * push;
        torque(pm.gravity_plus_wrench(st.q(), &Vector6::new(f.x, f.y, f.z, 0.0, 0.0, 0.0)))
    });
    // Pressed (t in 1..1.5 s) it holds 20 N without ringing.
    let settled = &forces[1000..1500];
    let mean = settled.iter().sum::<f64>() / settled.len() as f64;
    let spread = settled.iter().map(|f| (f - mean).abs()).fold(0.0, f64::max);
    assert!((mean - 20.0).abs() < 0.6, "mean {mean}");
    assert!(spread < 0.2, "ringing ±{spread} N");
    // Nothing pushes it sideways then: gel friction at rest (μ F/ε = 1500 N·s/m against about
    // 0.3 kg of arm, h μ F/(ε m) ≈ 5 at 1 kHz) must hold it, not chatter. (The frictionless arm keeps
    // a slow, smooth sway of a few 0.1 mm/s; chatter would flip the velocity every step.)
    let window = &slip[1000..1500];
    let max_slip = window.iter().fold(0.0_f64, |m, v| m.max(*v));
    let max_jump = window
        .windows(2)
        .map(|p| (p[1] - p[0]).abs())
        .fold(0.0_f64, f64::max);
    let max_tangential = tangential[1000..1500]
        .iter()
        .fold(0.0_f64, |m, v| m.max(*v));
    assert!(
        max_slip < 1e-3,
        "tangential velocity at rest {max_slip} m/s"
    );
    assert!(
        max_jump < 1e-4,
        "tangential velocity jumps by {max_jump} m/s in 1 ms"
    );
    assert!(
        max_tangential < 1.0,
        "tangential force at rest {max_tangential} N"
    );
    // Sliding (t > 2 s): still in contact, no chatter in the normal force.
    let sliding = &forces[2000..];
    let mean = sliding.iter().sum::<f64>() / sliding.len() as f64;
    let spread = sliding.iter().map(|f| (f - mean).abs()).fold(0.0, f64::max);
    assert!((mean - 20.0).abs() < 1.5, "mean while sliding {mean}");
    assert!(spread < 1.0, "chatter ±{spread} N while sliding");
}

#[test]
fn manual_mode_follows_the_hand_and_stops_when_released() {
    let mut s = sim(
        &SimConfig::default(),
        Box::new(NoSurface),
        Actuation::Manual,
    );
    let z = probe_pose(&xarm(), &Q0).translation.vector.z;
    s.set_hand_wrench(Vector6::new(0.0, 0.0, 3.0, 0.0, 0.0, 0.0));
    let st = run(&mut s, 0.004, 50, |_, _| ArmCommand::Hold);
    let lifted = probe_pose(s.plant_model(), st.q()).translation.vector.z - z;
    assert!(lifted > 0.005, "the hand lifts the probe by {lifted} m");
    s.set_hand_wrench(Vector6::zeros());
    run(&mut s, 0.004, 500, |_, _| ArmCommand::Hold);
    let st = run(&mut s, 0.004, 50, |_, _| ArmCommand::Hold);
    let before = st.q;
    let st = run(&mut s, 0.004, 50, |_, _| ArmCommand::Hold);
    assert!(
        max_dev(&st.q[..6], &before[..6]) < 1e-4,
        "released, the arm stays"
    );
}

#[test]
fn commands_of_the_wrong_kind_or_size_are_refused() {
    let mut s = sim(&SimConfig::default(), Box::new(NoSurface), Actuation::Servo);
    let arm = s.arm();
    let tau = ArmCommand::Torque {
        n: 6,
        tau: [0.0; 7],
    };
    assert_eq!(
        arm.write(0.0, &tau),
        CycleStatus::DeviceError(ERR_COMMAND_MISMATCH)
    );
    let short = ArmCommand::Servo { n: 5, q: [0.0; 7] };
    assert_eq!(arm.write(0.0, &short), CycleStatus::InvalidData);
    let mut q = [0.0; 7];
    q[2] = f64::NAN;
    assert_eq!(
        arm.write(0.0, &ArmCommand::Servo { n: 6, q }),
        CycleStatus::InvalidData
    );
    let mut st = ArmState::new(6);
    assert_eq!(arm.read(f64::NAN, &mut st), CycleStatus::InvalidData);
    assert_eq!(arm.read(0.1, &mut st), CycleStatus::Ok);
    assert!(max_dev(st.q(), &Q0) < 1e-9, "nothing bad reached the servo");
}

#[test]
fn the_configuration_is_checked() {
    let err = SimConfig::from_toml_str("substeps_per_ms = 2\nbogus_field = 1\n").unwrap_err();
    assert!(err.to_string().contains("bogus_field"), "{err}");
    let err = SimConfig::from_toml_str("[plant]\nviscous_frictoin = [0.1]\n").unwrap_err();
    assert!(err.to_string().contains("viscous_frictoin"), "{err}");
    let err = SimConfig::from_toml_str("[ft300]\nforce_noise_n = -0.1\n").unwrap_err();
    assert!(err.to_string().contains("ft300.force_noise_n"), "{err}");
    let err = SimConfig::from_toml_str("[contact]\nface_grid = [7, 0]\n").unwrap_err();
    assert!(err.to_string().contains("contact.face_grid[1]"), "{err}");
    let err = SimConfig::from_toml_str("[plant]\ncoulomb_friction_n_m = [1, 1, -1, 0, 0, 0]\n")
        .unwrap_err();
    assert!(
        err.to_string().contains("plant.coulomb_friction_n_m[2]"),
        "{err}"
    );
    let cfg = SimConfig::from_toml_str("substeps_per_ms = 2\n[ft300]\nforce_noise_n = 0.2\n")
        .expect("valid");
    assert_eq!(cfg.substeps_per_ms, 2);
    assert_eq!(cfg.ft300.force_noise_n, 0.2);
    assert_eq!(cfg.plant, SimConfig::default().plant);

    // Checks that need the model.
    let mut cfg = SimConfig::default();
    cfg.plant.viscous_friction_n_m_s_per_rad = vec![0.1; 5];
    let err =
        Simulator::new(&xarm(), &cfg, Box::new(NoSurface), &Q0, Actuation::Servo, 1).unwrap_err();
    assert!(matches!(err, SimError::JointCount { .. }), "{err}");
    assert!(
        err.to_string()
            .contains("plant.viscous_friction_n_m_s_per_rad"),
        "{err}"
    );
    let mut cfg = SimConfig::default();
    cfg.ft300.distal_links.push("no_such_link".into());
    let err =
        Simulator::new(&xarm(), &cfg, Box::new(NoSurface), &Q0, Actuation::Servo, 1).unwrap_err();
    assert!(err.to_string().contains("no_such_link"), "{err}");
    assert!(Simulator::new(
        &xarm(),
        &SimConfig::default(),
        Box::new(NoSurface),
        &Q0[..5],
        Actuation::Servo,
        1
    )
    .is_err());
}

#[test]
fn flat_boards_take_any_pose() {
    // FlatBoard in any pose: a vertical board (the paper's simulation) with a rotated normal.
    let n = UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2, 0.0) * Vector3::z();
    let board = FlatBoard::new(
        Vector3::new(0.6, 0.0, 0.6),
        n,
        ContactMaterial::rigid_board(),
    )
    .expect("board");
    assert!((board.normal().norm() - 1.0).abs() < 1e-12);
    let q = board.query(&(Vector3::new(0.6, 0.0, 0.6) + n * 0.01));
    assert!((q.signed_distance_m - 0.01).abs() < 1e-12);
    assert!(FlatBoard::new(
        Vector3::zeros(),
        Vector3::zeros(),
        ContactMaterial::rigid_board()
    )
    .is_none());
}

/// A surface moving toward a held probe (a patient's movement) is met at the probe's velocity
/// relative to it: mid-way through a 2 mm move in 40 ms (0.075 m/s), the Hunt–Crossley damping of
/// soft tissue (20 s/m) makes the force well above what the same shift gives at rest; once the
/// surface stops, the force is the elastic one again.
#[test]
fn a_moving_surface_presses_with_its_velocity() {
    use control::hardware::Disturbance;
    let material = ContactMaterial::soft_tissue();
    let pose = probe_pose(&xarm(), &Q0);
    let toward_probe = -(pose.rotation * Vector3::z());
    let force_after = |duration_s: f64, wait_ms: usize| {
        let mut s = sim(
            &SimConfig::default(),
            Box::new(board_ahead(-1e-3, material)),
            Actuation::Servo,
        );
        run(&mut s, 0.004, 50, |_, _| ArmCommand::Hold);
        assert!(s.disturb(&Disturbance::SurfaceMove {
            shift: toward_probe * if duration_s > 0.0 { 2e-3 } else { 1e-3 },
            duration_s,
        }));
        run(&mut s, 0.001, wait_ms, |_, _| ArmCommand::Hold);
        s.truth().expect("truth").contact_normal_force
    };
    // 1 mm (half of the move, the smooth step's midpoint) at rest, after settling.
    let at_rest = force_after(0.0, 100);
    let moving = force_after(0.04, 20);
    let stopped = force_after(0.04, 200);
    let k = material.stiffness_n_per_m;
    eprintln!("at rest {at_rest:.2} N, moving {moving:.2} N, 2 mm stopped {stopped:.2} N");
    assert!(
        at_rest > 0.5 * k * 2e-3 && at_rest < 1.1 * k * 2e-3,
        "{at_rest}"
    );
    assert!(
        moving > 1.8 * at_rest,
        "moving {moving} vs at rest {at_rest}"
    );
    assert!(
        stopped > 0.8 * k * 3e-3 && stopped < 1.1 * k * 3e-3,
        "{stopped}"
    );
}
