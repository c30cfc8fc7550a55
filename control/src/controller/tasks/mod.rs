//! The outer loop of METHOD.md: each task turns its error into its rows of the virtual input `v*`,
//! ```text
//! v* = [ q̈_d − K_q^D (q̇ − q̇_d) − K_q^P (q − q_d)            posture       (n rows)
//!        p̈_d − K_u^D (ṗ_u − ṗ_d) − K_u^P (p_u − p_d)          free motion   (linear free directions)
//!        ω̇_d − K_R^D (ω_E − ω_d) − K_R^P e_R                  orientation   (angular free directions)
//!        f_d − K_c^P (f_c − f_d) − K_c^I ∫ (f_c − f_d) dt ]   contact force (n_c rows)
//! ```
//! and the normal task sets `a_n`, the commanded acceleration along the constrained directions
//! (the right-hand side of the contact constraint): damping in torque actuation, the admittance law
//! in servo actuation, a speed when the reference asks for one.
//!
//! As in tsid's `TaskBase`, a task knows its dimension and its rows and fills them in place; its
//! weight fills the same rows of `W` once, at set-up. [`OuterLoop::update`] runs them in
//! METHOD.md's order. The rows follow `v = [q̈; free directions of the contact model; f_c]`, the
//! free directions in the order of [`ContactMaps::free_axis`] (linear before angular), so each task
//! owns one contiguous range. Real-time: nothing here allocates, locks or panics after `new`.

mod contact_force;
mod free_motion;
mod normal;
mod posture;

pub use contact_force::ContactForceTask;
pub use free_motion::{FreeMotion, FreeMotionTask};
pub use normal::NormalTask;
pub use posture::PostureTask;

use super::config::ControllerConfig;
use super::contact::ContactMaps;
use super::reference::{Reference, TaskGains};
use crate::hardware::Actuation;
use nalgebra::{DMatrix, Matrix3, Vector3, Vector6};
use std::ops::Range;

/// What the tasks read at one tick: the control state, the model's probe terms, the contact maps,
/// the reference and the measured pressing force.
pub struct TaskState<'a> {
    pub q: &'a [f64],
    pub qd: &'a [f64],
    /// `R_E` and the probe origin, world frame.
    pub rotation: &'a Matrix3<f64>,
    pub position: &'a Vector3<f64>,
    /// World-aligned probe Jacobian (6 × n) and `J̇q̇`.
    pub jacobian: &'a DMatrix<f64>,
    pub jdot_qdot: &'a Vector6<f64>,
    pub contact: &'a ContactMaps,
    pub reference: &'a Reference,
    /// This tick's gains (a schedule's or the configured ones).
    pub gains: &'a TaskGains,
    /// Pressing force from the sensor, N, and its rate, N/s.
    pub measured_force_n: f64,
    pub measured_force_rate_n_per_s: f64,
    /// The contact stiffness the normal direction assumes this tick (estimated or configured).
    pub stiffness: crate::controller::stiffness::StiffnessUse,
    /// Control period, s.
    pub dt: f64,
}

/// One task of the outer loop.
pub trait Task {
    /// The rows of `v*` (and `W`) it owns.
    fn rows(&self) -> Range<usize>;
    /// Its dimension.
    fn dim(&self) -> usize {
        self.rows().len()
    }
    /// Its weight in `W`.
    fn weight(&self) -> f64;
    /// Fills its rows of `v*` (`v_star` is exactly those rows).
    fn fill(&mut self, x: &TaskState, v_star: &mut [f64]);
}

/// The tasks, `v*`, `W` and `a_n`, preallocated.
pub struct OuterLoop {
    pub posture: PostureTask,
    pub position: FreeMotionTask,
    pub orientation: FreeMotionTask,
    pub contact_force: ContactForceTask,
    pub normal: NormalTask,
    v_star: Vec<f64>,
    weights: Vec<f64>,
    a_n: Vec<f64>,
}

impl OuterLoop {
    /// The tasks of `n` joints under contact model `contact`, starting at posture `q0`.
    pub fn new(
        cfg: &ControllerConfig,
        actuation: Actuation,
        contact: &ContactMaps,
        q0: &[f64],
    ) -> Self {
        let n = q0.len();
        let (nu, nc) = (contact.nu(), contact.nc());
        // The free directions, linear ones first: position rows, then orientation rows.
        let linear = (0..nu).filter(|&k| contact.free_axis(k) < 3).count();
        debug_assert!((0..nu).all(|k| (contact.free_axis(k) < 3) == (k < linear)));
        // Per free row, its axis in the body twist `[v; ω]`.
        let mut axes = [0usize; 6];
        for (k, a) in axes.iter_mut().enumerate().take(nu) {
            *a = contact.free_axis(k);
        }
        let axes = &axes[..nu];
        let free = n..n + nu;
        let mut me = Self {
            posture: PostureTask::new(&cfg.gains, cfg.weights[0], q0),
            position: FreeMotionTask::new(
                FreeMotion::Position,
                free.start..free.start + linear,
                cfg.weights[1],
                &axes[..linear],
            ),
            orientation: FreeMotionTask::new(
                FreeMotion::Orientation,
                free.start + linear..free.end,
                cfg.weights[2],
                &axes[linear..],
            ),
            contact_force: ContactForceTask::new(
                free.end..free.end + nc,
                cfg.weights[3],
                &cfg.gains,
                cfg.force_max_n,
            ),
            normal: NormalTask::new(cfg, actuation, nc),
            v_star: vec![0.0; n + 6],
            weights: vec![0.0; n + 6],
            a_n: vec![0.0; nc],
        };
        for (rows, w) in [
            (me.posture.rows(), me.posture.weight()),
            (me.position.rows(), me.position.weight()),
            (me.orientation.rows(), me.orientation.weight()),
            (me.contact_force.rows(), me.contact_force.weight()),
        ] {
            me.weights[rows].fill(w);
        }
        me
    }

    /// This tick's `v*` and `a_n`, task by task.
    pub fn update(&mut self, x: &TaskState) {
        self.posture.update_reference(x);
        fill(&mut self.posture, x, &mut self.v_star);
        fill(&mut self.position, x, &mut self.v_star);
        fill(&mut self.orientation, x, &mut self.v_star);
        fill(&mut self.contact_force, x, &mut self.v_star);
        self.normal.fill(x, &mut self.a_n);
    }

    /// Clears the integrators (the safe state was left).
    pub fn reset(&mut self) {
        self.contact_force.reset();
        self.normal.reset();
    }

    pub fn v_star(&self) -> &[f64] {
        &self.v_star
    }
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }
    pub fn a_n(&self) -> &[f64] {
        &self.a_n
    }
}

fn fill(task: &mut impl Task, x: &TaskState, v_star: &mut [f64]) {
    let rows = task.rows();
    task.fill(x, &mut v_star[rows]);
}
