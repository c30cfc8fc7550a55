//! [`ModelData`], the preallocated workspace the algorithms fill.

use super::RobotModel;
use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Vector3, Vector6};

/// Preallocated workspace for one [`RobotModel`]. Build it once, outside the real-time loop.
#[derive(Debug, Clone)]
pub struct ModelData {
    pub(super) pose: Vec<Isometry3<f64>>,
    pub(super) rot: Vec<Matrix3<f64>>,
    pub(super) pos: Vec<Vector3<f64>>,
    pub(super) axis: Vec<Vector3<f64>>,
    pub(super) s_ang: Vec<Vector3<f64>>,
    pub(super) s_lin: Vec<Vector3<f64>>,
    pub(super) i_mass: Vec<f64>,
    pub(super) i_h: Vec<Vector3<f64>>,
    pub(super) i_rot: Vec<Matrix3<f64>>,
    pub(super) c_mass: Vec<f64>,
    pub(super) c_h: Vec<Vector3<f64>>,
    pub(super) c_rot: Vec<Matrix3<f64>>,
    pub(super) v_ang: Vec<Vector3<f64>>,
    pub(super) v_lin: Vec<Vector3<f64>>,
    pub(super) a_ang: Vec<Vector3<f64>>,
    pub(super) a_lin: Vec<Vector3<f64>>,
    pub(super) f_ang: Vec<Vector3<f64>>,
    pub(super) f_lin: Vec<Vector3<f64>>,
    pub(super) tau: DVector<f64>,
    pub(super) nle: DVector<f64>,
    pub(super) gravity: DVector<f64>,
    pub(super) qdd: DVector<f64>,
    pub(super) rhs: DVector<f64>,
    pub(super) zero: Vec<f64>,
    pub(super) mass_matrix: DMatrix<f64>,
    pub(super) chol: DMatrix<f64>,
    pub(super) jac: DMatrix<f64>,
    pub(super) jac_tmp: DMatrix<f64>,
    pub(super) djdq: Vector6<f64>,
    pub(super) frame_pose: Isometry3<f64>,
}

impl ModelData {
    pub fn new(model: &RobotModel) -> Self {
        let n = model.nv();
        Self {
            pose: vec![Isometry3::identity(); n],
            rot: vec![Matrix3::identity(); n],
            pos: vec![Vector3::zeros(); n],
            axis: vec![Vector3::zeros(); n],
            s_ang: vec![Vector3::zeros(); n],
            s_lin: vec![Vector3::zeros(); n],
            i_mass: vec![0.0; n],
            i_h: vec![Vector3::zeros(); n],
            i_rot: vec![Matrix3::zeros(); n],
            c_mass: vec![0.0; n],
            c_h: vec![Vector3::zeros(); n],
            c_rot: vec![Matrix3::zeros(); n],
            v_ang: vec![Vector3::zeros(); n],
            v_lin: vec![Vector3::zeros(); n],
            a_ang: vec![Vector3::zeros(); n],
            a_lin: vec![Vector3::zeros(); n],
            f_ang: vec![Vector3::zeros(); n],
            f_lin: vec![Vector3::zeros(); n],
            tau: DVector::zeros(n),
            nle: DVector::zeros(n),
            gravity: DVector::zeros(n),
            qdd: DVector::zeros(n),
            rhs: DVector::zeros(n),
            zero: vec![0.0; n],
            mass_matrix: DMatrix::zeros(n, n),
            chol: DMatrix::zeros(n, n),
            jac: DMatrix::zeros(6, n),
            jac_tmp: DMatrix::zeros(6, n),
            djdq: Vector6::zeros(),
            frame_pose: Isometry3::identity(),
        }
    }

    /// Joint torques from the last [`RobotModel::rnea`].
    pub fn tau(&self) -> &DVector<f64> {
        &self.tau
    }
    /// `c + g` from the last [`RobotModel::nonlinear_effects`] or [`RobotModel::compute_all`].
    pub fn nle(&self) -> &DVector<f64> {
        &self.nle
    }
    /// `g` from the last [`RobotModel::gravity_torques`].
    pub fn gravity(&self) -> &DVector<f64> {
        &self.gravity
    }
    /// `q̈` from the last [`RobotModel::forward_dynamics`].
    pub fn qdd(&self) -> &DVector<f64> {
        &self.qdd
    }
    /// `M` from the last CRBA (also filled by `compute_all` and `forward_dynamics`).
    pub fn mass_matrix(&self) -> &DMatrix<f64> {
        &self.mass_matrix
    }
    /// The Cholesky factor `L` (lower triangle) of `M` from the last `forward_dynamics`.
    pub fn mass_cholesky(&self) -> &DMatrix<f64> {
        &self.chol
    }
    /// The frame Jacobian from the last `compute_all`.
    pub fn jacobian(&self) -> &DMatrix<f64> {
        &self.jac
    }
    /// `J̇q̇` from the last `compute_all`.
    pub fn jdot_qdot(&self) -> &Vector6<f64> {
        &self.djdq
    }
    /// Frame pose from the last `compute_all`.
    pub fn frame_pose(&self) -> &Isometry3<f64> {
        &self.frame_pose
    }
    /// World pose of a body (after forward kinematics).
    pub fn body_pose(&self, body: usize) -> &Isometry3<f64> {
        &self.pose[body]
    }
}
