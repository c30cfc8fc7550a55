//! The rigid-body algorithms on a [`RobotModel`] and its [`ModelData`] workspace: forward
//! kinematics, frame Jacobians and `J̇q̇`, RNEA, CRBA, forward dynamics, and `compute_all`, the one
//! pass a control tick needs. None of them allocates.

use super::inertia::{inertia_apply, skew};
use super::linalg::{cholesky_in_place, cholesky_solve_in_place};
use super::{FrameId, JointKind, ModelData, RobotModel};
use nalgebra::{DMatrix, Isometry3, Translation3, UnitQuaternion, Vector3, Vector6};

impl RobotModel {
    /// Forward kinematics: places every body in the world. Must precede the frame queries.
    pub fn forward_kinematics(&self, d: &mut ModelData, q: &[f64]) {
        debug_assert_eq!(q.len(), self.nv());
        for (i, b) in self.bodies.iter().enumerate() {
            let joint = match b.kind {
                JointKind::Revolute => Isometry3::from_parts(
                    Translation3::identity(),
                    UnitQuaternion::from_scaled_axis(b.axis * q[i]),
                ),
                JointKind::Prismatic => Isometry3::from_parts(
                    Translation3::from(b.axis * q[i]),
                    UnitQuaternion::identity(),
                ),
            };
            let local = b.tree * joint;
            let world = match b.parent {
                Some(p) => d.pose[p] * local,
                None => local,
            };
            d.pose[i] = world;
            d.rot[i] = world.rotation.to_rotation_matrix().into_inner();
            d.pos[i] = world.translation.vector;
            d.axis[i] = d.rot[i] * b.axis;
            let (s_ang, s_lin) = match b.kind {
                JointKind::Revolute => (d.axis[i], d.pos[i].cross(&d.axis[i])),
                JointKind::Prismatic => (Vector3::zeros(), d.axis[i]),
            };
            d.s_ang[i] = s_ang;
            d.s_lin[i] = s_lin;
            // Spatial inertia in world coordinates about the world origin.
            let inertia = b.inertia;
            let com_w = d.rot[i] * inertia.com() + d.pos[i];
            let cx = skew(&inertia.com());
            let i_com_body = inertia.rot_origin + inertia.mass * cx * cx;
            let i_com_w = d.rot[i] * i_com_body * d.rot[i].transpose();
            let cwx = skew(&com_w);
            d.i_mass[i] = inertia.mass;
            d.i_h[i] = inertia.mass * com_w;
            d.i_rot[i] = i_com_w - inertia.mass * cwx * cwx;
        }
    }

    /// World pose of a frame (after [`forward_kinematics`](Self::forward_kinematics)).
    pub fn frame_pose(&self, d: &ModelData, f: FrameId) -> Isometry3<f64> {
        let fr = &self.frames[f.0];
        match fr.body {
            Some(b) => d.pose[b] * fr.placement,
            None => fr.placement,
        }
    }

    /// World-aligned Jacobian of the frame origin, 6×n, linear rows first (after forward kinematics).
    pub fn frame_jacobian(&self, d: &ModelData, f: FrameId, jac: &mut DMatrix<f64>) {
        debug_assert_eq!(jac.shape(), (6, self.nv()));
        jac.fill(0.0);
        let fr = &self.frames[f.0];
        let Some(b) = fr.body else { return };
        let p = (d.pose[b] * fr.placement).translation.vector;
        for &j in &self.support[b] {
            let lin = d.s_lin[j] + d.s_ang[j].cross(&p);
            for r in 0..3 {
                jac[(r, j)] = lin[r];
                jac[(r + 3, j)] = d.s_ang[j][r];
            }
        }
    }

    /// Forward velocity and bias-acceleration pass (q̈ = 0, no gravity); fills the spatial velocity and
    /// acceleration of every body. Needs forward kinematics at the same `q`.
    fn velocity_pass(&self, d: &mut ModelData, qd: &[f64], qdd: Option<&[f64]>) {
        for (i, b) in self.bodies.iter().enumerate() {
            let (pw, pv, paw, pav) = match b.parent {
                Some(p) => (d.v_ang[p], d.v_lin[p], d.a_ang[p], d.a_lin[p]),
                None => (
                    Vector3::zeros(),
                    Vector3::zeros(),
                    Vector3::zeros(),
                    Vector3::zeros(),
                ),
            };
            let sw = d.s_ang[i] * qd[i];
            let sv = d.s_lin[i] * qd[i];
            let w = pw + sw;
            let v = pv + sv;
            // a_i = a_λ + S q̈ + v_i ×m (S q̇)
            let mut aw = paw + w.cross(&sw);
            let mut av = pav + w.cross(&sv) + v.cross(&sw);
            if let Some(qdd) = qdd {
                aw += d.s_ang[i] * qdd[i];
                av += d.s_lin[i] * qdd[i];
            }
            d.v_ang[i] = w;
            d.v_lin[i] = v;
            d.a_ang[i] = aw;
            d.a_lin[i] = av;
        }
    }

    /// Classical acceleration of the frame origin at zero joint acceleration, `[linear; angular]`,
    /// world-aligned. Needs forward kinematics and a velocity pass at the same state.
    fn frame_bias_from_pass(&self, d: &ModelData, f: FrameId) -> Vector6<f64> {
        let fr = &self.frames[f.0];
        let Some(b) = fr.body else {
            return Vector6::zeros();
        };
        let p = (d.pose[b] * fr.placement).translation.vector;
        let (w, v, aw, av) = (d.v_ang[b], d.v_lin[b], d.a_ang[b], d.a_lin[b]);
        let vp = v + w.cross(&p);
        let lin = av + aw.cross(&p) + w.cross(&vp);
        Vector6::new(lin.x, lin.y, lin.z, aw.x, aw.y, aw.z)
    }

    /// `J̇q̇` of a frame: the classical acceleration of its origin at zero joint acceleration.
    pub fn frame_jdot_qdot(
        &self,
        d: &mut ModelData,
        q: &[f64],
        qd: &[f64],
        f: FrameId,
    ) -> Vector6<f64> {
        self.forward_kinematics(d, q);
        self.velocity_pass(d, qd, None);
        self.frame_bias_from_pass(d, f)
    }

    /// Backward pass of RNEA from the accelerations left by a velocity pass; adds gravity and writes
    /// joint torques into `d.tau`.
    fn force_pass(&self, d: &mut ModelData, with_gravity: bool) {
        let g = if with_gravity {
            -self.gravity
        } else {
            Vector3::zeros()
        };
        for i in 0..self.bodies.len() {
            let (m, h, irot) = (d.i_mass[i], d.i_h[i], d.i_rot[i]);
            let (w, v) = (d.v_ang[i], d.v_lin[i]);
            let (aw, av) = (d.a_ang[i], d.a_lin[i] + g);
            // f = I a + v ×* (I v)
            let (iv_n, iv_f) = inertia_apply(m, &h, &irot, &w, &v);
            let (ia_n, ia_f) = inertia_apply(m, &h, &irot, &aw, &av);
            d.f_ang[i] = ia_n + w.cross(&iv_n) + v.cross(&iv_f);
            d.f_lin[i] = ia_f + w.cross(&iv_f);
        }
        for i in (0..self.bodies.len()).rev() {
            d.tau[i] = d.s_ang[i].dot(&d.f_ang[i]) + d.s_lin[i].dot(&d.f_lin[i]);
            if let Some(p) = self.bodies[i].parent {
                let (fa, fl) = (d.f_ang[i], d.f_lin[i]);
                d.f_ang[p] += fa;
                d.f_lin[p] += fl;
            }
        }
    }

    /// Inverse dynamics `τ = M(q) q̈ + c(q, q̇) + g(q)` by RNEA, into `d.tau()`.
    pub fn rnea(&self, d: &mut ModelData, q: &[f64], qd: &[f64], qdd: &[f64]) {
        self.forward_kinematics(d, q);
        self.velocity_pass(d, qd, Some(qdd));
        self.force_pass(d, true);
    }

    /// `c(q, q̇) + g(q)` into `d.nle()`.
    pub fn nonlinear_effects(&self, d: &mut ModelData, q: &[f64], qd: &[f64]) {
        self.forward_kinematics(d, q);
        self.velocity_pass(d, qd, None);
        self.force_pass(d, true);
        d.nle.copy_from(&d.tau);
    }

    /// Gravity torques `g(q)` into `d.gravity()`.
    pub fn gravity_torques(&self, d: &mut ModelData, q: &[f64]) {
        self.forward_kinematics(d, q);
        d.zero.fill(0.0);
        let zero = std::mem::take(&mut d.zero);
        self.velocity_pass(d, zero.as_slice(), None);
        d.zero = zero;
        self.force_pass(d, true);
        d.gravity.copy_from(&d.tau);
    }

    /// Joint-space inertia matrix `M(q)` by the composite-rigid-body algorithm, into `d.mass_matrix()`.
    /// Needs forward kinematics at `q` (call [`forward_kinematics`](Self::forward_kinematics) first).
    pub fn crba_after_fk(&self, d: &mut ModelData) {
        let n = self.bodies.len();
        // Bodies on different branches do not couple: their entries stay zero.
        d.mass_matrix.fill(0.0);
        for i in 0..n {
            d.c_mass[i] = d.i_mass[i];
            d.c_h[i] = d.i_h[i];
            d.c_rot[i] = d.i_rot[i];
        }
        for i in (0..n).rev() {
            if let Some(p) = self.bodies[i].parent {
                let (m, h, r) = (d.c_mass[i], d.c_h[i], d.c_rot[i]);
                d.c_mass[p] += m;
                d.c_h[p] += h;
                d.c_rot[p] += r;
            }
        }
        for i in 0..n {
            let (fn_, ff) = inertia_apply(
                d.c_mass[i],
                &d.c_h[i],
                &d.c_rot[i],
                &d.s_ang[i],
                &d.s_lin[i],
            );
            let mut j = Some(i);
            while let Some(k) = j {
                let mij = d.s_ang[k].dot(&fn_) + d.s_lin[k].dot(&ff);
                d.mass_matrix[(k, i)] = mij;
                d.mass_matrix[(i, k)] = mij;
                j = self.bodies[k].parent;
            }
        }
    }

    /// `M(q)` into `d.mass_matrix()`.
    pub fn crba(&self, d: &mut ModelData, q: &[f64]) {
        self.forward_kinematics(d, q);
        self.crba_after_fk(d);
    }

    /// Forward dynamics `q̈ = M⁻¹ (τ + J_fᵀ w − c − g)` into `d.qdd()`, with an optional external
    /// wrench `w = [force; torque]` (world-aligned, torque about the frame origin) acting at a frame.
    /// Returns `false` if `M` is not positive definite (then `d.qdd()` is left zero).
    pub fn forward_dynamics(
        &self,
        d: &mut ModelData,
        q: &[f64],
        qd: &[f64],
        tau: &[f64],
        wrench: Option<(FrameId, &Vector6<f64>)>,
    ) -> bool {
        self.nonlinear_effects(d, q, qd);
        self.crba_after_fk(d);
        let n = self.nv();
        for i in 0..n {
            d.rhs[i] = tau[i] - d.nle[i];
        }
        if let Some((f, w)) = wrench {
            let mut jac = std::mem::replace(&mut d.jac_tmp, DMatrix::zeros(0, 0));
            self.frame_jacobian(d, f, &mut jac);
            for i in 0..n {
                let mut s = 0.0;
                for r in 0..6 {
                    s += jac[(r, i)] * w[r];
                }
                d.rhs[i] += s;
            }
            d.jac_tmp = jac;
        }
        d.chol.copy_from(&d.mass_matrix);
        if !cholesky_in_place(&mut d.chol) {
            d.qdd.fill(0.0);
            return false;
        }
        d.qdd.copy_from(&d.rhs);
        cholesky_solve_in_place(&d.chol, &mut d.qdd);
        true
    }

    /// Everything one control tick needs at `(q, q̇)` for one frame, in one pass: the frame pose, its
    /// Jacobian and `J̇q̇`, `M(q)` and `c + g`. Results are read from `d` afterwards
    /// ([`ModelData::frame_pose`], [`ModelData::jacobian`], [`ModelData::jdot_qdot`],
    /// [`ModelData::mass_matrix`], [`ModelData::nle`]).
    pub fn compute_all(&self, d: &mut ModelData, q: &[f64], qd: &[f64], f: FrameId) {
        self.forward_kinematics(d, q);
        self.compute_all_after_fk(d, qd, f);
    }

    /// [`compute_all`](Self::compute_all) when `d` already holds the forward kinematics at the
    /// same `q` (a servo target checked before it was sent is the next tick's control state).
    pub fn compute_all_after_fk(&self, d: &mut ModelData, qd: &[f64], f: FrameId) {
        self.velocity_pass(d, qd, None);
        d.djdq = self.frame_bias_from_pass(d, f);
        self.force_pass(d, true);
        d.nle.copy_from(&d.tau);
        self.crba_after_fk(d);
        let mut jac = std::mem::replace(&mut d.jac, DMatrix::zeros(0, 0));
        self.frame_jacobian(d, f, &mut jac);
        d.jac = jac;
        d.frame_pose = self.frame_pose(d, f);
    }
}
