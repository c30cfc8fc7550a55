//! Property tests of the rigid-body model (`control::model`): kinematic derivatives against finite
//! differences, the structure of the dynamics (M symmetric positive definite, RNEA = M q̈ + c + g,
//! forward dynamics inverting RNEA, Ṁ − 2C skew, energy conservation), gravity torques worked out by
//! hand, URDF loading with a hand-computed forward kinematics, and the loader's errors.
//!
//! Random states come from a splitmix64 generator written here, so every run sees the same numbers.

use control::model::{FrameId, JointKind, ModelData, ModelError, RobotModel};
use nalgebra::{DMatrix, DVector, Matrix3, Matrix4, Point3, SymmetricEigen, Vector3, Vector6};
use std::f64::consts::{FRAC_1_SQRT_2, FRAC_PI_2, PI};

const G: f64 = 9.81;

/// splitmix64 (Steele, Lea, Flood 2014): tiny, deterministic, good enough for test inputs.
struct Rng(u64);

impl Rng {
    fn new(seed: u64) -> Self {
        Self(seed)
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [lo, hi).
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        let u = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        lo + (hi - lo) * u
    }

    fn vec(&mut self, n: usize, lo: f64, hi: f64) -> Vec<f64> {
        (0..n).map(|_| self.uniform(lo, hi)).collect()
    }
}

fn xarm() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("config/robots/xarm6.urdf loads")
}

fn frame(model: &RobotModel, name: &str) -> FrameId {
    model
        .frame_id(name)
        .unwrap_or_else(|| panic!("frame '{name}' exists"))
}

fn max_abs(v: impl IntoIterator<Item = f64>) -> f64 {
    v.into_iter().fold(0.0, |m, x| m.max(x.abs()))
}

fn jacobian_at(model: &RobotModel, d: &mut ModelData, q: &[f64], f: FrameId) -> DMatrix<f64> {
    let mut jac = DMatrix::zeros(6, model.nv());
    model.forward_kinematics(d, q);
    model.frame_jacobian(d, f, &mut jac);
    jac
}

fn mass_matrix_at(model: &RobotModel, d: &mut ModelData, q: &[f64]) -> DMatrix<f64> {
    model.crba(d, q);
    d.mass_matrix().clone()
}

fn gravity_at(model: &RobotModel, d: &mut ModelData, q: &[f64]) -> DVector<f64> {
    model.gravity_torques(d, q);
    d.gravity().clone()
}

/// `q + s dq`.
fn along(q: &[f64], dq: &[f64], s: f64) -> Vec<f64> {
    q.iter().zip(dq).map(|(a, b)| a + s * b).collect()
}

// ---------------------------------------------------------------------------------------------
// A small model with a continuous and a prismatic joint, non-unit axes and rpy origins; its forward
// kinematics is composed by hand below.
// ---------------------------------------------------------------------------------------------

const LOADER_URDF: &str = r#"<?xml version="1.0"?>
<robot name="loader">
  <link name="base"/>
  <joint name="spin" type="continuous">
    <parent link="base"/>
    <child link="turret"/>
    <origin xyz="0.1 0.2 0.3" rpy="0 0 1.5707963267948966"/>
    <axis xyz="0 0 2.5"/>
  </joint>
  <link name="turret">
    <inertial>
      <origin xyz="0.05 -0.02 0.1" rpy="0.2 0.1 -0.3"/>
      <mass value="1.7"/>
      <inertia ixx="0.02" iyy="0.03" izz="0.015" ixy="0.001" ixz="-0.002" iyz="0.0005"/>
    </inertial>
  </link>
  <joint name="slide" type="prismatic">
    <parent link="turret"/>
    <child link="carriage"/>
    <origin xyz="0.5 0 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 3 4"/>
    <limit lower="-0.1" upper="0.4" effort="200" velocity="0.5"/>
  </joint>
  <link name="carriage">
    <inertial>
      <origin xyz="0.01 0.03 -0.02" rpy="0 0 0"/>
      <mass value="0.9"/>
      <inertia ixx="0.004" iyy="0.005" izz="0.006" ixy="0" ixz="0.0003" iyz="0"/>
    </inertial>
  </link>
  <joint name="tip_mount" type="fixed">
    <parent link="carriage"/>
    <child link="tip"/>
    <origin xyz="0 0 0.25" rpy="0.3 -0.4 0.5"/>
  </joint>
  <link name="tip">
    <inertial>
      <origin xyz="0 0.02 0.03" rpy="0 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.001" iyy="0.001" izz="0.002" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
</robot>
"#;

fn rx(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

fn ry(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

fn rz(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

fn homogeneous(r: Matrix3<f64>, p: Vector3<f64>) -> Matrix4<f64> {
    let mut t = Matrix4::identity();
    t.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    t.fixed_view_mut::<3, 1>(0, 3).copy_from(&p);
    t
}

/// World transform of frame `tip` in `LOADER_URDF`, composed from the URDF by hand
/// (URDF rpy: R = Rz(yaw) Ry(pitch) Rx(roll)).
fn loader_tip_by_hand(theta: f64, s: f64) -> Matrix4<f64> {
    let spin_origin = homogeneous(rz(FRAC_PI_2), Vector3::new(0.1, 0.2, 0.3));
    let spin = homogeneous(rz(theta), Vector3::zeros()); // axis (0, 0, 2.5) is +z
    let slide_origin = homogeneous(rx(FRAC_PI_2), Vector3::new(0.5, 0.0, 0.0));
    let slide = homogeneous(Matrix3::identity(), s * Vector3::new(0.0, 0.6, 0.8)); // (0,3,4)/5
    let tip = homogeneous(rz(0.5) * ry(-0.4) * rx(0.3), Vector3::new(0.0, 0.0, 0.25));
    spin_origin * spin * slide_origin * slide * tip
}

#[test]
fn urdf_loading_continuous_prismatic_axes_and_rpy() {
    let model = RobotModel::from_urdf_str(LOADER_URDF).expect("loader URDF loads");
    let mut d = ModelData::new(&model);
    assert_eq!(model.name(), "loader");
    assert_eq!(model.nv(), 2);
    let joints = model.joints();
    assert_eq!(joints[0].name, "spin");
    assert_eq!(joints[0].kind, JointKind::Revolute);
    assert_eq!(joints[0].lower, f64::NEG_INFINITY);
    assert_eq!(joints[0].upper, f64::INFINITY);
    assert_eq!(joints[1].name, "slide");
    assert_eq!(joints[1].kind, JointKind::Prismatic);
    assert_eq!((joints[1].lower, joints[1].upper), (-0.1, 0.4));
    assert_eq!((joints[1].effort, joints[1].velocity), (200.0, 0.5));
    // The fixed link `tip` is merged into the carriage body: 0.9 + 0.4 kg.
    assert!((model.body_inertia(1).mass - 1.3).abs() < 1e-15);
    assert!((model.moving_mass() - 3.0).abs() < 1e-15);

    let tip = frame(&model, "tip");
    let tip_mount = frame(&model, "tip_mount");
    let base = frame(&model, "base");

    // Literal positions worked out on paper.
    let cases: [([f64; 2], [f64; 3]); 3] = [
        ([0.0, 0.0], [0.35, 0.7, 0.3]),
        ([0.0, 0.1], [0.43, 0.7, 0.36]),
        ([FRAC_PI_2, 0.1], [-0.4, 0.53, 0.36]),
    ];
    for (q, p) in cases {
        model.forward_kinematics(&mut d, &q);
        let x = model.frame_pose(&d, tip).translation.vector;
        let err = (x - Vector3::from(p)).abs().max();
        assert!(err < 1e-15, "tip at q = {q:?}: {x:?}, expected {p:?}");
    }

    // Rotation and position against the hand composition at random joint values.
    let mut rng = Rng::new(7);
    for _ in 0..50 {
        let q = [rng.uniform(-PI, PI), rng.uniform(-0.1, 0.4)];
        model.forward_kinematics(&mut d, &q);
        let t = model.frame_pose(&d, tip).to_homogeneous();
        let expected = loader_tip_by_hand(q[0], q[1]);
        let err = (t - expected).abs().max();
        assert!(err < 1e-14, "tip pose at q = {q:?} off by {err:e}");
        // The fixed-joint frame sits at the tip link's origin with the same orientation.
        let tm = model.frame_pose(&d, tip_mount).to_homogeneous();
        assert!((tm - expected).abs().max() < 1e-14);
        // A frame on the fixed base does not move.
        assert_eq!(
            model.frame_pose(&d, base).to_homogeneous(),
            Matrix4::identity()
        );
        // The prismatic column of the Jacobian is the world slide axis, with no angular part; the
        // revolute column's angular part is world +z (the normalised axis).
        let jac = jacobian_at(&model, &mut d, &q, tip);
        let axis_world = (spin_rot(q[0]) * rx(FRAC_PI_2)) * Vector3::new(0.0, 0.6, 0.8);
        for r in 0..3 {
            assert!((jac[(r, 1)] - axis_world[r]).abs() < 1e-15);
            assert!(jac[(r + 3, 1)].abs() < 1e-15);
        }
        assert!((jac[(3, 0)]).abs() < 1e-15 && (jac[(4, 0)]).abs() < 1e-15);
        assert!((jac[(5, 0)] - 1.0).abs() < 1e-15);
    }
}

fn spin_rot(theta: f64) -> Matrix3<f64> {
    rz(FRAC_PI_2) * rz(theta)
}

#[test]
fn urdf_rpy_order_is_fixed_axis_roll_pitch_yaw() {
    // A single fixed joint with all three angles: R must be Rz(y) Ry(p) Rx(r).
    let urdf = r#"<robot name="rpy">
      <link name="a"/>
      <joint name="j" type="fixed">
        <parent link="a"/><child link="b"/>
        <origin xyz="1 2 3" rpy="0.7 -1.1 2.3"/>
      </joint>
      <link name="b"/>
    </robot>"#;
    let model = RobotModel::from_urdf_str(urdf).expect("loads");
    assert_eq!(model.nv(), 0);
    let d = ModelData::new(&model);
    let t = model.frame_pose(&d, frame(&model, "b")).to_homogeneous();
    let expected = homogeneous(rz(2.3) * ry(-1.1) * rx(0.7), Vector3::new(1.0, 2.0, 3.0));
    assert!((t - expected).abs().max() < 1e-15, "{t} vs {expected}");
}

// ---------------------------------------------------------------------------------------------
// Kinematic derivatives.
// ---------------------------------------------------------------------------------------------

/// Largest deviation between the model's Jacobian and central differences of its FK.
fn jacobian_fd_error(model: &RobotModel, f: FrameId, seed: u64, samples: usize) -> f64 {
    let n = model.nv();
    let mut d = ModelData::new(model);
    let mut rng = Rng::new(seed);
    let h = 1e-5;
    let mut worst: f64 = 0.0;
    for _ in 0..samples {
        let q = rng.vec(n, -PI, PI);
        let jac = jacobian_at(model, &mut d, &q, f);
        let x0 = model.frame_pose(&d, f);
        for j in 0..n {
            let mut e = vec![0.0; n];
            e[j] = 1.0;
            model.forward_kinematics(&mut d, &along(&q, &e, h));
            let xp = model.frame_pose(&d, f);
            model.forward_kinematics(&mut d, &along(&q, &e, -h));
            let xm = model.frame_pose(&d, f);
            let dp = (xp.translation.vector - xm.translation.vector) / (2.0 * h);
            // World-frame rotation vectors: log(R(q ± h) R(q)ᵀ).
            let wp = (xp.rotation * x0.rotation.inverse()).scaled_axis();
            let wm = (xm.rotation * x0.rotation.inverse()).scaled_axis();
            let dw = (wp - wm) / (2.0 * h);
            for r in 0..3 {
                worst = worst.max((jac[(r, j)] - dp[r]).abs());
                worst = worst.max((jac[(r + 3, j)] - dw[r]).abs());
            }
        }
    }
    worst
}

#[test]
fn jacobian_matches_finite_differences_of_fk() {
    let model = xarm();
    for (name, seed) in [("probe", 1), ("link3", 2), ("ft_sensor", 3)] {
        let err = jacobian_fd_error(&model, frame(&model, name), seed, 300);
        assert!(err < 1e-9, "frame {name}: |J - J_fd| = {err:e}");
    }
    let loader = RobotModel::from_urdf_str(LOADER_URDF).expect("loads");
    let err = jacobian_fd_error(&loader, frame(&loader, "tip"), 4, 300);
    assert!(err < 1e-9, "loader tip: |J - J_fd| = {err:e}");
}

#[test]
fn link3_jacobian_has_no_wrist_columns() {
    let model = xarm();
    let mut d = ModelData::new(&model);
    let mut rng = Rng::new(5);
    let f = frame(&model, "link3");
    for _ in 0..20 {
        let jac = jacobian_at(&model, &mut d, &rng.vec(6, -PI, PI), f);
        assert_eq!(max_abs(jac.columns(3, 3).iter().copied()), 0.0);
    }
}

/// Largest deviation of `J̇q̇` from `d/dt [J(q) q̇]` along `q(t) = q + t q̇`, relative to the size of
/// `J̇q̇`, together with the largest deviation between `frame_jdot_qdot` and `compute_all`.
fn jdot_qdot_fd_error(model: &RobotModel, f: FrameId, seed: u64, samples: usize) -> (f64, f64) {
    let n = model.nv();
    let mut d = ModelData::new(model);
    let mut rng = Rng::new(seed);
    let h = 1e-5;
    let (mut worst, mut worst_all): (f64, f64) = (0.0, 0.0);
    for _ in 0..samples {
        let q = rng.vec(n, -PI, PI);
        let qd = rng.vec(n, -2.0, 2.0);
        let qd_v = DVector::from_column_slice(&qd);
        let a = model.frame_jdot_qdot(&mut d, &q, &qd, f);
        let jp = jacobian_at(model, &mut d, &along(&q, &qd, h), f);
        let jm = jacobian_at(model, &mut d, &along(&q, &qd, -h), f);
        let fd = (jp - jm) * &qd_v / (2.0 * h);
        let scale = 1.0 + a.norm();
        worst = worst.max(max_abs((0..6).map(|r| a[r] - fd[r])) / scale);
        model.compute_all(&mut d, &q, &qd, f);
        worst_all = worst_all.max(max_abs((d.jdot_qdot() - a).iter().copied()));
    }
    (worst, worst_all)
}

#[test]
fn jdot_qdot_matches_finite_differences_of_j_qdot() {
    let model = xarm();
    for (name, seed) in [("probe", 11), ("link3", 12)] {
        let (err, err_all) = jdot_qdot_fd_error(&model, frame(&model, name), seed, 300);
        assert!(err < 3e-9, "frame {name}: |J̇q̇ - fd| / (1+|J̇q̇|) = {err:e}");
        assert!(
            err_all < 1e-14,
            "frame {name}: compute_all J̇q̇ differs by {err_all:e}"
        );
    }
    let loader = RobotModel::from_urdf_str(LOADER_URDF).expect("loads");
    let (err, _) = jdot_qdot_fd_error(&loader, frame(&loader, "tip"), 13, 300);
    assert!(err < 3e-9, "loader tip: {err:e}");
}

// ---------------------------------------------------------------------------------------------
// Dynamics structure.
// ---------------------------------------------------------------------------------------------

#[test]
fn mass_matrix_is_symmetric_positive_definite() {
    let model = xarm();
    let mut d = ModelData::new(&model);
    let mut rng = Rng::new(21);
    let mut min_eig = f64::INFINITY;
    for _ in 0..1000 {
        let q = rng.vec(6, -PI, PI);
        let m = mass_matrix_at(&model, &mut d, &q);
        let asym = max_abs((&m - m.transpose()).iter().copied());
        assert!(
            asym <= 1e-15 * m.norm(),
            "M not symmetric at {q:?}: {asym:e}"
        );
        assert!(
            m.clone().cholesky().is_some(),
            "Cholesky of M fails at {q:?}"
        );
        let eig = SymmetricEigen::new(m.clone()).eigenvalues.min();
        assert!(eig > 0.0, "M has eigenvalue {eig:e} at {q:?}");
        min_eig = min_eig.min(eig);
        // Joint 6 spins link6 and the whole tool about its own axis, a constant worked out from
        // the URDF: izz of link6 + m6 (cx² + cy²) + izz of the FT300, holder and probe (their COMs
        // lie on the axis and their frames are flange-aligned).
        let m66 = 1.32e-4 + 0.17 * 0.00677 * 0.00677 + 2.109e-4 + 9.0e-5 + 1.1e-4;
        assert!(
            (m[(5, 5)] - m66).abs() < 1e-15,
            "M66 = {} vs {m66}",
            m[(5, 5)]
        );
    }
    // Not only positive but bounded away from zero, near the wrist's M66 (seen: 4.95e-4).
    assert!(min_eig > 4e-4, "smallest eigenvalue seen {min_eig:e}");
}

#[test]
fn rnea_equals_m_qdd_plus_nle() {
    let model = xarm();
    let mut d = ModelData::new(&model);
    let mut rng = Rng::new(31);
    for _ in 0..500 {
        let q = rng.vec(6, -PI, PI);
        let qd = rng.vec(6, -3.0, 3.0);
        let qdd = rng.vec(6, -10.0, 10.0);
        model.rnea(&mut d, &q, &qd, &qdd);
        let tau = d.tau().clone();
        model.nonlinear_effects(&mut d, &q, &qd);
        let nle = d.nle().clone();
        let m = mass_matrix_at(&model, &mut d, &q);
        let rhs = &m * DVector::from_column_slice(&qdd) + &nle;
        let err = max_abs((&tau - &rhs).iter().copied());
        assert!(
            err < 2e-14 * (1.0 + tau.amax()),
            "RNEA {tau} vs M q̈ + nle {rhs}: {err:e}"
        );
        // RNEA with q̈ = 0 is nle, with q̇ = q̈ = 0 it is g.
        model.rnea(&mut d, &q, &qd, &[0.0; 6]);
        assert!(max_abs((d.tau() - &nle).iter().copied()) < 1e-13);
        let g = gravity_at(&model, &mut d, &q);
        model.rnea(&mut d, &q, &[0.0; 6], &[0.0; 6]);
        assert!(max_abs((d.tau() - &g).iter().copied()) < 1e-13);
        // compute_all agrees with the separate calls.
        model.compute_all(&mut d, &q, &qd, frame(&model, "probe"));
        assert!(max_abs((d.nle() - &nle).iter().copied()) < 1e-13);
        assert!(max_abs((d.mass_matrix() - &m).iter().copied()) < 1e-15);
    }
}

#[test]
fn forward_dynamics_inverts_rnea() {
    let model = xarm();
    let mut d = ModelData::new(&model);
    let mut rng = Rng::new(41);
    let probe = frame(&model, "probe");
    let link3 = frame(&model, "link3");
    for k in 0..500 {
        let q = rng.vec(6, -PI, PI);
        let qd = rng.vec(6, -3.0, 3.0);
        let qdd = rng.vec(6, -10.0, 10.0);
        model.rnea(&mut d, &q, &qd, &qdd);
        let tau = d.tau().clone();
        assert!(model.forward_dynamics(&mut d, &q, &qd, tau.as_slice(), None));
        let err = max_abs((0..6).map(|i| d.qdd()[i] - qdd[i]));
        assert!(err < 5e-11, "FD(RNEA(q̈)) - q̈ = {err:e} at {q:?}");

        // With an external wrench at a frame: τ = RNEA(q̈) − Jᵀ w must give back q̈.
        let f = if k % 2 == 0 { probe } else { link3 };
        let w = Vector6::from_column_slice(&rng.vec(6, -20.0, 20.0));
        let jac = jacobian_at(&model, &mut d, &q, f);
        let tau_w = &tau - jac.transpose() * DVector::from_column_slice(w.as_slice());
        assert!(model.forward_dynamics(&mut d, &q, &qd, tau_w.as_slice(), Some((f, &w))));
        let err = max_abs((0..6).map(|i| d.qdd()[i] - qdd[i]));
        assert!(err < 5e-11, "FD with wrench: {err:e} at {q:?}");
        // The Cholesky factor reproduces M.
        let l = d.mass_cholesky().clone();
        let m = mass_matrix_at(&model, &mut d, &q);
        assert!(max_abs((&l * l.transpose() - m).iter().copied()) < 1e-15);
    }
}

#[test]
fn mdot_minus_two_c_is_skew_along_qdot() {
    // q̇ᵀ Ṁ q̇ = 2 q̇ᵀ c(q, q̇), with c = nle − g and Ṁ by central differences along q̇.
    let model = xarm();
    let mut d = ModelData::new(&model);
    let mut rng = Rng::new(51);
    let h = 1e-5;
    for _ in 0..500 {
        let q = rng.vec(6, -PI, PI);
        let qd = rng.vec(6, -3.0, 3.0);
        let v = DVector::from_column_slice(&qd);
        let mp = mass_matrix_at(&model, &mut d, &along(&q, &qd, h));
        let mm = mass_matrix_at(&model, &mut d, &along(&q, &qd, -h));
        let mdot = (mp - mm) / (2.0 * h);
        let lhs = v.dot(&(&mdot * &v));
        model.nonlinear_effects(&mut d, &q, &qd);
        let nle = d.nle().clone();
        let c = nle - gravity_at(&model, &mut d, &q);
        let rhs = 2.0 * v.dot(&c);
        assert!(
            (lhs - rhs).abs() < 1e-8 * (1.0 + rhs.abs()),
            "q̇ᵀṀq̇ = {lhs} vs 2q̇ᵀc = {rhs} at q = {q:?}, q̇ = {qd:?}"
        );
    }
}

fn potential_energy(model: &RobotModel, d: &mut ModelData, q: &[f64]) -> f64 {
    model.forward_kinematics(d, q);
    let g = model.gravity();
    (0..model.nv())
        .map(|i| {
            let inertia = model.body_inertia(i);
            let com = d.body_pose(i) * Point3::from(inertia.com());
            -inertia.mass * g.dot(&com.coords)
        })
        .sum()
}

fn kinetic_energy(model: &RobotModel, d: &mut ModelData, q: &[f64], qd: &[f64]) -> f64 {
    let m = mass_matrix_at(model, d, q);
    let v = DVector::from_column_slice(qd);
    0.5 * v.dot(&(m * &v))
}

/// Releases the unactuated, undamped xArm at rest from `q0` and integrates with RK4 at step `dt`
/// for `duration` seconds. Returns (largest |E(t) − E(0)|, largest kinetic energy, largest |q̇_i|).
fn free_fall(q0: &[f64], dt: f64, duration: f64) -> (f64, f64, f64) {
    let model = xarm();
    let mut d = ModelData::new(&model);
    let n = model.nv();
    let zero = vec![0.0; n];
    let mut q = q0.to_vec();
    let mut qd = vec![0.0; n];
    let accel = |d: &mut ModelData, q: &[f64], qd: &[f64]| -> Vec<f64> {
        assert!(model.forward_dynamics(d, q, qd, &zero, None));
        d.qdd().as_slice().to_vec()
    };
    let e0 = potential_energy(&model, &mut d, &q);
    let (mut max_drift, mut max_kin, mut max_qd): (f64, f64, f64) = (0.0, 0.0, 0.0);
    let steps = (duration / dt).round() as usize;
    for _ in 0..steps {
        let k1v = accel(&mut d, &q, &qd);
        let q2 = along(&q, &qd, 0.5 * dt);
        let qd2 = along(&qd, &k1v, 0.5 * dt);
        let k2v = accel(&mut d, &q2, &qd2);
        let q3 = along(&q, &qd2, 0.5 * dt);
        let qd3 = along(&qd, &k2v, 0.5 * dt);
        let k3v = accel(&mut d, &q3, &qd3);
        let q4 = along(&q, &qd3, dt);
        let qd4 = along(&qd, &k3v, dt);
        let k4v = accel(&mut d, &q4, &qd4);
        for i in 0..n {
            q[i] += dt / 6.0 * (qd[i] + 2.0 * qd2[i] + 2.0 * qd3[i] + qd4[i]);
            qd[i] += dt / 6.0 * (k1v[i] + 2.0 * k2v[i] + 2.0 * k3v[i] + k4v[i]);
        }
        let kin = kinetic_energy(&model, &mut d, &q, &qd);
        let e = kin + potential_energy(&model, &mut d, &q);
        max_kin = max_kin.max(kin);
        max_drift = max_drift.max((e - e0).abs());
        max_qd = max_qd.max(max_abs(qd.iter().copied()));
    }
    (max_drift, max_kin, max_qd)
}

#[test]
fn free_fall_conserves_energy() {
    // A generic configuration, released at rest. Without joint limits or damping the arm whips its
    // wrist up to 100–200 rad/s, so at 1 kHz RK4's own truncation error shows: the drift measured
    // is 6.8e-6 of the largest kinetic energy (not < 1e-6), falling as dt⁴ with the step
    // (1.0e-4, 6.8e-6, 6.4e-7, 1.7e-8 at 2, 1, 0.5, 0.25 ms). Over 12 releases (this one and 11
    // uniform in [-2, 2] rad per joint, seed 7) the 1 kHz drift spread from 3.5e-7 to 6.8e-6,
    // growing with the peak joint speed reached (75 to 250 rad/s, i.e. up to 0.25 rad per step);
    // 6 of 12 were under 1e-6. A dynamics inconsistency would leave a
    // drift that does not vanish with the step, so the test checks both the 1 kHz run and a 4 kHz
    // run, and that the drift shrank by at least the 4th-order factor's order of magnitude.
    let q0 = [0.3, -0.7, -1.1, 0.9, 0.6, -0.4];
    let (drift_1k, kin_1k, qd_1k) = free_fall(&q0, 1e-3, 5.0);
    let (drift_4k, kin_4k, _) = free_fall(&q0, 2.5e-4, 5.0);
    // The arm must actually have fallen, or the test proves nothing.
    assert!(
        kin_1k > 50.0 && kin_4k > 50.0,
        "largest kinetic energy {kin_1k} J"
    );
    assert!(qd_1k > 50.0, "largest joint speed {qd_1k} rad/s");
    // Relative to the energy exchanged between potential and kinetic (the potential's zero is
    // arbitrary, so |E0| would be a meaningless denominator).
    let (rel_1k, rel_4k) = (drift_1k / kin_1k, drift_4k / kin_4k);
    assert!(
        rel_1k < 1e-5,
        "1 kHz: drift {drift_1k:e} J of {kin_1k} J: {rel_1k:e}"
    );
    assert!(
        rel_4k < 1e-7,
        "4 kHz: drift {drift_4k:e} J of {kin_4k} J: {rel_4k:e}"
    );
    assert!(
        rel_4k < rel_1k / 50.0,
        "drift does not converge: {rel_1k:e} → {rel_4k:e}"
    );
}

// ---------------------------------------------------------------------------------------------
// Gravity torques worked out by hand.
// ---------------------------------------------------------------------------------------------

/// Planar two-link arm swinging about horizontal y axes, with a tool rigidly fixed to the forearm
/// (pitched by 90°, so its COM hangs below the forearm's axis when stretched).
const PLANAR_URDF: &str = r#"<robot name="planar">
  <link name="base"/>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.5" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="1"/>
  </joint>
  <link name="upper">
    <inertial>
      <origin xyz="0.2 0 0" rpy="0.3 0.2 0.1"/>
      <mass value="2.0"/>
      <inertia ixx="1e-3" iyy="2e-3" izz="3e-3" ixy="1e-4" ixz="-2e-4" iyz="3e-4"/>
    </inertial>
  </link>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="fore"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="1"/>
  </joint>
  <link name="fore">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="1e-3" iyy="1e-3" izz="1e-3" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
  <joint name="tool_mount" type="fixed">
    <parent link="fore"/><child link="tool"/>
    <origin xyz="0.3 0 0" rpy="0 1.5707963267948966 0"/>
  </joint>
  <link name="tool">
    <inertial>
      <origin xyz="0.05 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="1e-4" iyy="1e-4" izz="1e-4" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>
</robot>"#;

/// `g(q) = ∂V/∂q` for `PLANAR_URDF`. A rotation θ about +y takes a point (x, 0, z) of a link to
/// height `−x sin θ + z cos θ`, so its mass m contributes `−m g (x cos θ + z sin θ)` to ∂V/∂θ.
fn planar_gravity_by_hand(q1: f64, q2: f64) -> [f64; 2] {
    let (m1, c1, l1) = (2.0, 0.2, 0.4);
    // Forearm points in the forearm frame: its COM (0.15, 0, 0) and the tool COM, which the 90°
    // pitch puts at (0.3, 0, 0) + Ry(π/2) (0.05, 0, 0) = (0.3, 0, −0.05).
    let fore = [(1.5, 0.15, 0.0), (0.5, 0.3, -0.05)];
    let t12 = q1 + q2;
    let outer: f64 = fore
        .iter()
        .map(|&(m, x, z)| m * (x * t12.cos() + z * t12.sin()))
        .sum();
    let m_fore: f64 = fore.iter().map(|p| p.0).sum();
    let g1 = -G * (m1 * c1 * q1.cos() + m_fore * l1 * q1.cos() + outer);
    let g2 = -G * outer;
    [g1, g2]
}

#[test]
fn gravity_torques_of_a_planar_arm_by_hand() {
    let model = RobotModel::from_urdf_str(PLANAR_URDF).expect("planar URDF loads");
    let mut d = ModelData::new(&model);
    // Stretched horizontally: every lever arm is the full horizontal distance.
    // g1 = −9.81 (2·0.2 + 2·0.4 + 1.5·0.15 + 0.5·0.3), g2 = −9.81 (1.5·0.15 + 0.5·0.3).
    let g = gravity_at(&model, &mut d, &[0.0, 0.0]);
    assert!((g[0] - (-15.45075)).abs() < 1e-13, "g1 = {}", g[0]);
    assert!((g[1] - (-3.67875)).abs() < 1e-13, "g2 = {}", g[1]);
    // Hanging straight down (q1 = π/2): only the tool's offset below the forearm's axis, now
    // horizontal, leaves a torque: m_tool · 0.05 · 9.81 on both joints.
    // The tool COM sits 0.05 m behind the joints, so holding it takes a positive torque.
    let g = gravity_at(&model, &mut d, &[FRAC_PI_2, 0.0]);
    assert!((g[0] - 0.5 * 0.05 * G).abs() < 1e-13, "g1 = {}", g[0]);
    assert!((g[1] - 0.5 * 0.05 * G).abs() < 1e-13, "g2 = {}", g[1]);
    let configs = [
        [0.3, -0.4],
        [-1.2, 2.0],
        [2.5, 0.7],
        [PI, 0.0],
        [-0.6, -2.9],
    ];
    for q in configs {
        let g = gravity_at(&model, &mut d, &q);
        let expected = planar_gravity_by_hand(q[0], q[1]);
        for i in 0..2 {
            assert!(
                (g[i] - expected[i]).abs() < 1e-13,
                "q = {q:?}: g = {g}, by hand {expected:?}"
            );
        }
    }
}

/// `M(q)` of `PLANAR_URDF` by hand. Both axes are +y, so every body turns about y only and only the
/// yy entry of each COM inertia counts; the upper arm's comes from its inertial rpy (0.3, 0.2, 0.1).
/// With the forearm and tool COMs at (x_k, z_k) in the forearm frame, d_k² = x_k² + z_k² and
/// e_k = x_k cos q2 + z_k sin q2:
/// M22 = Σ (I_k + m_k d_k²), M12 = Σ (I_k + m_k (d_k² + l1 e_k)),
/// M11 = I1 + m1 c1² + Σ (I_k + m_k (l1² + d_k² + 2 l1 e_k)).
fn planar_mass_matrix_by_hand(q2: f64) -> [[f64; 2]; 2] {
    let i_upper = Matrix3::new(1e-3, 1e-4, -2e-4, 1e-4, 2e-3, 3e-4, -2e-4, 3e-4, 3e-3);
    let r = rz(0.1) * ry(0.2) * rx(0.3);
    let i1 = (r * i_upper * r.transpose())[(1, 1)];
    let (m1, c1, l1) = (2.0, 0.2, 0.4);
    // (mass, x, z, I_yy): forearm, and the tool (its 90° pitch about y leaves its I_yy = 1e-4).
    let fore = [(1.5, 0.15, 0.0, 1e-3), (0.5, 0.3, -0.05, 1e-4)];
    let (mut m11, mut m12, mut m22) = (i1 + m1 * c1 * c1, 0.0, 0.0);
    for (m, x, z, iyy) in fore {
        let d2 = x * x + z * z;
        let e = x * q2.cos() + z * q2.sin();
        m11 += iyy + m * (l1 * l1 + d2 + 2.0 * l1 * e);
        m12 += iyy + m * (d2 + l1 * e);
        m22 += iyy + m * d2;
    }
    [[m11, m12], [m12, m22]]
}

#[test]
fn mass_matrix_of_a_planar_arm_by_hand() {
    let model = RobotModel::from_urdf_str(PLANAR_URDF).expect("planar URDF loads");
    let mut d = ModelData::new(&model);
    for q in [
        [0.0, 0.0],
        [0.3, -0.4],
        [-1.2, 2.0],
        [2.5, 0.7],
        [PI, FRAC_PI_2],
    ] {
        let m = mass_matrix_at(&model, &mut d, &q);
        let expected = planar_mass_matrix_by_hand(q[1]);
        for (i, row) in expected.iter().enumerate() {
            for (j, e) in row.iter().enumerate() {
                assert!(
                    (m[(i, j)] - e).abs() < 1e-15,
                    "q = {q:?}: M = {m}, by hand {expected:?}"
                );
            }
        }
    }
}

#[test]
fn gravity_on_prismatic_sliders_and_merged_fixed_links() {
    // Two sliders on one base: a vertical one carrying a carriage plus a fixed payload, and one
    // along the non-unit axis (1, 0, 1), i.e. 45° up.
    let urdf = r#"<robot name="sliders">
      <link name="base"/>
      <joint name="lift" type="prismatic">
        <parent link="base"/><child link="carriage"/>
        <origin xyz="0.3 0 0.1" rpy="0 0 0"/>
        <axis xyz="0 0 1"/>
        <limit lower="0" upper="1" effort="500" velocity="1"/>
      </joint>
      <link name="carriage">
        <inertial>
          <origin xyz="0.1 0.2 0.3" rpy="0 0 0"/>
          <mass value="3.2"/>
          <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>
        </inertial>
      </link>
      <joint name="payload_mount" type="fixed">
        <parent link="carriage"/><child link="payload"/>
        <origin xyz="0.5 0 0" rpy="0.4 0.5 0.6"/>
      </joint>
      <link name="payload">
        <inertial>
          <origin xyz="0 0 0.2" rpy="0 0 0"/>
          <mass value="0.8"/>
          <inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/>
        </inertial>
      </link>
      <joint name="ramp" type="prismatic">
        <parent link="base"/><child link="sled"/>
        <origin xyz="-0.3 0 0" rpy="0 0 0"/>
        <axis xyz="1 0 1"/>
        <limit lower="0" upper="1" effort="500" velocity="1"/>
      </joint>
      <link name="sled">
        <inertial>
          <origin xyz="0 0 0" rpy="0 0 0"/>
          <mass value="1.0"/>
          <inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/>
        </inertial>
      </link>
    </robot>"#;
    let model = RobotModel::from_urdf_str(urdf).expect("sliders URDF loads");
    let mut d = ModelData::new(&model);
    assert_eq!(model.nv(), 2);
    let index = |name: &str| {
        model
            .joints()
            .iter()
            .position(|j| j.name == name)
            .unwrap_or_else(|| panic!("joint {name}"))
    };
    let (lift, ramp) = (index("lift"), index("ramp"));
    for q in [[0.0, 0.0], [0.4, 0.9], [-2.0, 1.5]] {
        let g = gravity_at(&model, &mut d, &q);
        assert!((g[lift] - 4.0 * G).abs() < 1e-13, "lift: {}", g[lift]);
        assert!(
            (g[ramp] - 1.0 * G * FRAC_1_SQRT_2).abs() < 1e-13,
            "ramp: {}",
            g[ramp]
        );
    }
}

#[test]
fn sibling_joints_are_numbered_in_urdf_order() {
    // `from_urdf` says "Push children in reverse so that the first listed joint is numbered first",
    // but the body index is assigned while pushing, so siblings come out last-listed first.
    let urdf = r#"<robot name="fork">
      <link name="base"/><link name="left"/><link name="right"/><link name="tip"/>
      <joint name="first" type="revolute">
        <parent link="base"/><child link="left"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/>
      </joint>
      <joint name="second" type="revolute">
        <parent link="base"/><child link="right"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/>
      </joint>
      <joint name="third" type="revolute">
        <parent link="left"/><child link="tip"/><axis xyz="0 0 1"/>
        <limit lower="-1" upper="1" effort="1" velocity="1"/>
      </joint>
    </robot>"#;
    let model = RobotModel::from_urdf_str(urdf).expect("loads");
    let names: Vec<&str> = model.joints().iter().map(|j| j.name.as_str()).collect();
    // Depth-first in URDF order, as Pinocchio numbers them.
    assert_eq!(names, ["first", "third", "second"]);
}

/// Bodies in the subtree rooted at `root` (the bodies a joint moves).
fn outboard(model: &RobotModel, root: usize) -> Vec<usize> {
    (0..model.nv())
        .filter(|&i| {
            let mut k = Some(i);
            while let Some(b) = k {
                if b == root {
                    return true;
                }
                k = model.parent(b);
            }
            false
        })
        .collect()
}

/// Static torque on joint `j` from the weights of the bodies it carries, summed directly:
/// `Σ m_i 9.81 · ((a × (c_i − p)) · e_z)` = `9.81 Σ m_i · (horizontal lever arm)`, with the joint axis
/// `a` and a point `p` on it from the joint frame's pose, the COMs from the body poses.
fn static_joint_torque(model: &RobotModel, d: &mut ModelData, q: &[f64], j: usize) -> f64 {
    model.forward_kinematics(d, q);
    let jf = model.frame_pose(d, frame(model, &model.joints()[j].name));
    let a = jf.rotation * Vector3::z(); // every xArm joint turns about its frame's z
    let p = jf.translation.vector;
    let lever_dir = Vector3::z().cross(&a); // (a × r)·e_z = r·(e_z × a)
    outboard(model, j)
        .into_iter()
        .map(|i| {
            let inertia = model.body_inertia(i);
            let com = d.body_pose(i) * Point3::from(inertia.com());
            inertia.mass * G * lever_dir.dot(&(com.coords - p))
        })
        .sum()
}

#[test]
fn xarm_gravity_torques_match_summed_weights_times_lever_arms() {
    let model = xarm();
    let mut d = ModelData::new(&model);
    // Masses from the URDF, tool included (FT300, holder, probe are fixed links on link6).
    let arm = [2.3814, 2.2675, 1.875, 1.3192, 1.33854, 0.17];
    let tool = 0.300 + 0.120 + 0.200;
    for (i, m) in arm.iter().enumerate() {
        let expected = if i == 5 { m + tool } else { *m };
        assert!((model.body_inertia(i).mass - expected).abs() < 1e-14);
    }
    let outboard_of_joint2: f64 = outboard(&model, 1)
        .iter()
        .map(|&i| model.body_inertia(i).mass)
        .sum();
    assert!((outboard_of_joint2 - 7.59024).abs() < 1e-14);

    // Stretched horizontally: upper arm (joint2 → joint3 = (0.0535, −0.2845) in link2) and forearm
    // (joint3 → joint4 = (0.0775, 0.3425) in link3) both level, wrist at zero.
    let q2 = 0.2845f64.atan2(0.0535);
    let q3 = (-0.3425f64).atan2(0.0775) - q2;
    let stretched = [0.0, q2, q3, 0.0, 0.0, 0.0];
    model.forward_kinematics(&mut d, &stretched);
    let z = |name: &str| model.frame_pose(&d, frame(&model, name)).translation.z;
    let x = |name: &str| model.frame_pose(&d, frame(&model, name)).translation.x;
    // (The URDF's 1.5708 is not exactly π/2, hence micrometres, not exact zeros.)
    assert!((z("joint3") - z("joint2")).abs() < 1e-5);
    assert!((z("joint4") - z("joint2")).abs() < 1e-5);
    assert!(
        x("joint4") - x("joint2") > 0.6,
        "the arm reaches out along +x"
    );

    let g = gravity_at(&model, &mut d, &stretched);
    let by_levers = static_joint_torque(&model, &mut d, &stretched, 1);
    assert!(
        (g[1] - by_levers).abs() < 5e-14 * by_levers.abs(),
        "joint2: model {} vs Σ m g lever {by_levers}",
        g[1]
    );
    // Sanity of the magnitude: ~7.6 kg acting some 0.3–0.7 m out.
    assert!(by_levers < -15.0 && by_levers > -45.0, "{by_levers}");

    // The same balance holds for every joint at any configuration (joint1 is vertical: zero).
    let mut rng = Rng::new(61);
    for _ in 0..200 {
        let q = rng.vec(6, -PI, PI);
        let g = gravity_at(&model, &mut d, &q);
        for j in 0..6 {
            let expected = static_joint_torque(&model, &mut d, &q, j);
            assert!(
                (g[j] - expected).abs() < 5e-14 * (1.0 + expected.abs()),
                "joint {j} at {q:?}: model {} vs Σ m g lever {expected}",
                g[j]
            );
        }
        assert!(g[0].abs() < 1e-13);
    }
}

// ---------------------------------------------------------------------------------------------
// Loader errors.
// ---------------------------------------------------------------------------------------------

fn load_err(urdf: &str) -> ModelError {
    match RobotModel::from_urdf_str(urdf) {
        Ok(_) => panic!("the URDF should not load:\n{urdf}"),
        Err(e) => e,
    }
}

#[test]
fn loader_errors() {
    let e = load_err(r#"<robot name="x"><link name="a"></robot"#);
    assert!(matches!(e, ModelError::Malformed(_)), "{e:?}");

    let e = load_err(
        r#"<robot name="x">
          <link name="a"/><link name="b"/>
          <joint name="free" type="floating"><parent link="a"/><child link="b"/></joint>
        </robot>"#,
    );
    match e {
        ModelError::UnsupportedJoint { joint, kind } => {
            assert_eq!((joint.as_str(), kind.as_str()), ("free", "floating"));
        }
        other => panic!("expected UnsupportedJoint, got {other:?}"),
    }

    let e = load_err(
        r#"<robot name="x">
          <link name="a"/><link name="b"/><link name="c"/>
          <joint name="j" type="fixed"><parent link="a"/><child link="b"/></joint>
        </robot>"#,
    );
    match e {
        ModelError::Malformed(msg) => {
            assert!(msg.contains("more than one root"), "{msg}");
            assert!(msg.contains('a') && msg.contains('c'), "{msg}");
        }
        other => panic!("expected Malformed (two roots), got {other:?}"),
    }

    let e = load_err(
        r#"<robot name="x">
          <link name="a"/><link name="b"/>
          <joint name="j" type="revolute">
            <parent link="a"/><child link="ghost"/><axis xyz="0 0 1"/>
            <limit lower="-1" upper="1" effort="1" velocity="1"/>
          </joint>
        </robot>"#,
    );
    match e {
        ModelError::Malformed(msg) => {
            assert!(msg.contains("unknown link 'ghost'"), "{msg}");
        }
        other => panic!("expected Malformed (unknown link), got {other:?}"),
    }

    let e = load_err(
        r#"<robot name="x">
          <link name="a"/><link name="b"/>
          <joint name="j" type="revolute">
            <parent link="a"/><child link="b"/><axis xyz="0 0 0"/>
            <limit lower="-1" upper="1" effort="1" velocity="1"/>
          </joint>
        </robot>"#,
    );
    assert!(matches!(&e, ModelError::ZeroAxis(j) if j == "j"), "{e:?}");

    let e = load_err(
        r#"<robot name="x">
          <link name="a"/><link name="b"/><link name="c"/>
          <joint name="j" type="revolute">
            <parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
            <limit lower="-1" upper="1" effort="1" velocity="1"/>
          </joint>
          <joint name="k" type="revolute">
            <parent link="b"/><child link="c"/><axis xyz="0 0 1"/>
            <limit lower="-1" upper="1" effort="1" velocity="1"/>
            <mimic joint="j" multiplier="1" offset="0"/>
          </joint>
        </robot>"#,
    );
    assert!(matches!(&e, ModelError::Mimic(j) if j == "k"), "{e:?}");

    match RobotModel::from_urdf_file("/nonexistent/robot.urdf") {
        Err(ModelError::Read { path, .. }) => assert_eq!(path, "/nonexistent/robot.urdf"),
        other => panic!("expected Read, got {other:?}"),
    }

    let mut model = xarm();
    assert!(matches!(
        model.set_link_mass_scale("no_such_link", 2.0),
        Err(ModelError::UnknownLink(l)) if l == "no_such_link"
    ));
}
