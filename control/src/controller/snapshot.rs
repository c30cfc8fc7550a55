//! For checks, not the real-time path: what the last tick's inner QP was given besides the model's
//! dynamics, and what it chose ([`Controller::qp_snapshot`]).
//!
//! The snapshot holds the control state the model was evaluated at, the outer loop's task data
//! (`v*`, `W`, `a_n`), the bounds of `u`, the friction coefficient, the sensed free-direction
//! forces `f_u`, the torque compensations added to `c + g` (their parameters and inputs, and the
//! disturbance observer's estimate) and the solution: `u = [τ; f_c]` and the joint accelerations
//! `q̈` (rows `0..n` of `A u + b`, before a servo target scales them down to the acceleration limit).
//! It deliberately holds no `M`, `J`, `J̇q̇` or `c + g`: an independent check computes those from the
//! URDF and the state itself (`tests/qp_pinocchio.rs` with Pinocchio), rebuilds the QP from
//! METHOD.md and compares its solution with this one.
//!
//! Filling one allocates; it reads the controller's buffers as the last tick left them, so the
//! real-time path is unchanged (it only keeps the control state, two fixed arrays).

use super::contact::ContactKind;
use super::qp::QpStatus;
use super::Controller;
use crate::hardware::Actuation;

/// The last tick's QP data that do not come from the model's dynamics, and its solution.
#[derive(Debug, Clone, serde::Serialize)]
pub struct QpSnapshot {
    /// `torque` or `servo`: in torque actuation `c + g` carries the two compensations below.
    pub actuation: Actuation,
    /// `normal` (`n_c = 1`) or `sticking` (`n_c = 3`): the selection `B_c`, `B_u` of contact.rs.
    pub contact: ContactKind,
    pub n: usize,
    pub nc: usize,
    /// The state the model was evaluated at (measured in torque actuation, commanded in servo).
    pub q: Vec<f64>,
    pub qd: Vec<f64>,
    /// The virtual input `v*` and the weights `W` (n + 6 rows: `q̈`, the free directions in
    /// contact.rs's order, `f_c`), and `a_n` (n_c rows, the normal last).
    pub v_star: Vec<f64>,
    pub weights: Vec<f64>,
    pub a_n: Vec<f64>,
    /// Bounds of `u = [τ; f_c]`.
    pub u_min: Vec<f64>,
    pub u_max: Vec<f64>,
    /// Friction coefficient `μ` of the pyramid `|f_x|, |f_y| ≤ μ/√2 f_n` (n_c = 3).
    pub mu: f64,
    /// Sensed forces along the free directions, `f_u` (6 − n_c), forces on the robot.
    pub fu: Vec<f64>,
    /// Torque actuation's nominal joint friction `τ_f,i = b_i q̇_i + c_i tanh(q̇_d,i / ε)`
    /// (friction.rs): its parameters (zeros where none is configured) and `q̇_d`, the posture
    /// task's desired joint velocity of this tick.
    pub friction_viscous: Vec<f64>,
    pub friction_coulomb: Vec<f64>,
    pub friction_eps: f64,
    pub qd_d: Vec<f64>,
    /// Torque actuation's disturbance observer estimate `τ̂_d` (observer.rs), added to `c + g`.
    pub observer_torque: Vec<f64>,
    /// The probe rotation `R_E` and origin at the control state (for diagnostics: a check computes
    /// its own).
    pub probe_rotation: [[f64; 3]; 3],
    pub probe_position: [f64; 3],
    /// The solution `u = [τ; f_c]` and the joint accelerations of `v = A u + b`.
    pub u: Vec<f64>,
    pub qdd: Vec<f64>,
    /// Whether the solution came from the closed form (no inequality binding), Clarabel's
    /// status and its iterations (0 for the closed form).
    pub closed_form: bool,
    /// Whether Clarabel's solution was polished on its active set (`polish.rs`).
    pub polished: bool,
    pub status: QpStatus,
    pub iterations: u32,
}

impl Controller {
    /// The QP of the last tick, as [`QpSnapshot`] describes; `None` unless that tick solved its
    /// QP (a tick in the safe state, or one whose QP failed, leaves none). For checks: it
    /// allocates, and is never called on the real-time path.
    pub fn qp_snapshot(&self) -> Option<QpSnapshot> {
        if !self.qp_solved {
            return None;
        }
        let n = self.n;
        let nc = self.contact.nc();
        let fc = &self.cfg.friction_compensation;
        let per_joint =
            |v: &[f64]| -> Vec<f64> { (0..n).map(|i| v.get(i).copied().unwrap_or(0.0)).collect() };
        let torque = self.actuation == Actuation::Torque;
        let observer = if torque {
            self.observer.estimate()[..n].to_vec()
        } else {
            vec![0.0; n]
        };
        let r = self.last_pose.rotation.to_rotation_matrix().into_inner();
        let mut probe_rotation = [[0.0; 3]; 3];
        for (i, row) in probe_rotation.iter_mut().enumerate() {
            for (j, x) in row.iter_mut().enumerate() {
                *x = r[(i, j)];
            }
        }
        let p = self.last_pose.translation.vector;
        Some(QpSnapshot {
            actuation: self.actuation,
            contact: self.contact.kind(),
            n,
            nc,
            q: self.state_q[..n].to_vec(),
            qd: self.state_qd[..n].to_vec(),
            v_star: self.outer.v_star().to_vec(),
            weights: self.outer.weights().to_vec(),
            a_n: self.outer.a_n().to_vec(),
            u_min: self.u_min.clone(),
            u_max: self.u_max.clone(),
            mu: self.cfg.friction_mu,
            fu: self.fu.clone(),
            friction_viscous: per_joint(&fc.viscous_nms_per_rad),
            friction_coulomb: per_joint(&fc.coulomb_nm),
            friction_eps: fc.velocity_eps_rad_per_s,
            qd_d: self.outer.posture.qd_d().to_vec(),
            observer_torque: observer,
            probe_rotation,
            probe_position: [p.x, p.y, p.z],
            u: self.qp.u().to_vec(),
            qdd: (0..n).map(|i| self.qp.task_value(i)).collect(),
            closed_form: self.qp.solved_in_closed_form(),
            polished: self.qp.polished(),
            status: self.qp.status(),
            iterations: self.qp.iterations(),
        })
    }
}
