//! The loop's last resort after a panic in its cycle ([`Fallback`]). A panic can stop the
//! controller anywhere inside a tick, so nothing of the controller is used again: with its own copy
//! of the model and the limits, made on the caller's thread before the loop started, the fallback
//! backs the probe off along the probe axis it had at the panic, from the last **measured** pose,
//! at the safe state's retract speed and by its retract distance (`[controller.safe]`), then holds
//! there. There is no QP and no force ramp first: the back-off itself takes the force away.
//!
//! - **Servo**: a resolved rate (damped least squares through the probe Jacobian) toward the
//!   backed-off target, fed forward with the target's own speed, integrated into joint targets
//!   that start at the measured joints and are ramped within the joints' velocity and
//!   acceleration limits; a target outside the joint ranges or the workspace box is not sent (the
//!   arm holds the last one).
//! - **Torque**: a Cartesian impedance about the same target from the measured state, with the
//!   model's gravity and velocity terms, `τ = c + g + Jᵀ [K e_p − D v; K_R e_R − D_R ω] − D_q q̇`
//!   within the effort limits (the safe state's gains). The controller's disturbance estimate and
//!   force feed-forward are not used (they lived in the controller): the stiffness carries the
//!   model's error, a few millimetres against a 20 mm back-off.
//!
//! Real-time once built: no allocation, no panic in its paths (finite checks before use).

use crate::controller::contact::frame_velocity;
use crate::controller::dls::DampedLeastSquares;
use crate::controller::limits::TargetLimits;
use crate::controller::{ControllerConfig, ControllerError, SafeConfig};
use crate::hardware::{Actuation, ArmCommand, ArmState, MAX_JOINTS};
use crate::model::{FrameId, ModelData, RobotModel};
use crate::so3;
use nalgebra::{Isometry3, Matrix3, Vector3};

/// Gain of the servo's resolved rate toward the target, 1/s.
const SERVO_GAIN_PER_S: f64 = 5.0;
/// Damping of the resolved rate's pseudo-inverse, `λ²`.
const SERVO_LAMBDA2: f64 = 1e-4;

/// The back-off with no controller.
pub(super) struct Fallback {
    model: RobotModel,
    data: ModelData,
    probe: FrameId,
    limits: TargetLimits,
    dls: DampedLeastSquares,
    safe: SafeConfig,
    actuation: Actuation,
    period_s: f64,
    n: usize,
    effort: [f64; MAX_JOINTS],
    run: Option<Run>,
}

/// One back-off: where it began and the servo's commanded state.
#[derive(Debug, Clone, Copy)]
struct Run {
    t0: f64,
    /// The measured probe pose when it began: the back-off is along its z axis.
    hold: Isometry3<f64>,
    q_cmd: [f64; MAX_JOINTS],
    qd_cmd: [f64; MAX_JOINTS],
    /// A servo target would have left the limits: the arm holds its last one.
    limited: bool,
}

impl Fallback {
    /// Prepare (the caller's thread): the model, its buffers and the limits, from the same
    /// configuration the controller is built from.
    pub(super) fn new(
        model: &RobotModel,
        cfg: &ControllerConfig,
        actuation: Actuation,
    ) -> Result<Self, ControllerError> {
        let probe = model
            .frame_id(&cfg.probe_frame)
            .ok_or_else(|| ControllerError::NoFrame(cfg.probe_frame.clone()))?;
        let mut effort = [0.0; MAX_JOINTS];
        for (e, j) in effort.iter_mut().zip(model.joints()) {
            *e = j.effort;
        }
        Ok(Self {
            data: ModelData::new(model),
            limits: TargetLimits::new(model, &cfg.limits)?,
            model: model.clone(),
            probe,
            dls: DampedLeastSquares::new(),
            safe: cfg.safe.clone(),
            actuation,
            period_s: actuation.period_s(),
            n: model.nv().min(MAX_JOINTS),
            effort,
            run: None,
        })
    }

    /// Perform: begins the back-off at `t` from the measured state (once; later calls keep the
    /// first). Returns `false` when the measured state is not usable: the arm is then only told
    /// to hold.
    pub(super) fn begin(&mut self, t: f64, arm: &ArmState) -> bool {
        if self.run.is_some() {
            return true;
        }
        let n = self.n;
        let (q, qd) = (&arm.q()[..n], &arm.qd()[..n]);
        if !q.iter().all(|v| v.is_finite()) {
            return false;
        }
        self.model.forward_kinematics(&mut self.data, q);
        let hold = self.model.frame_pose(&self.data, self.probe);
        let mut run = Run {
            t0: t,
            hold,
            q_cmd: [0.0; MAX_JOINTS],
            qd_cmd: [0.0; MAX_JOINTS],
            limited: false,
        };
        run.q_cmd[..n].copy_from_slice(q);
        for (c, &v) in run.qd_cmd[..n].iter_mut().zip(qd) {
            *c = if v.is_finite() { v } else { 0.0 };
        }
        self.run = Some(run);
        true
    }

    /// Whether a back-off has begun.
    pub(super) fn active(&self) -> bool {
        self.run.is_some()
    }

    /// Whether the back-off has run its course and the arm has had `settle_s` to stop.
    pub(super) fn done(&self, t: f64, settle_s: f64) -> bool {
        let s = &self.safe;
        self.run.is_some_and(|r| {
            t > r.t0 + s.retract_distance_m / s.retract_speed_m_per_s.max(1e-6) + settle_s
        })
    }

    /// Perform: this period's command toward the backed-off target; returns the probe pose the
    /// model gives (at the commanded joints on the servo, the measured ones in torque), or `None`
    /// when the arm was told to hold.
    pub(super) fn tick(
        &mut self,
        t: f64,
        arm: &ArmState,
        command: &mut ArmCommand,
    ) -> Option<Isometry3<f64>> {
        let Some(run) = self.run else {
            *command = ArmCommand::Hold;
            return None;
        };
        let (target, speed) = self.target(&run, t);
        let rotation = run.hold.rotation.to_rotation_matrix().into_inner();
        match self.actuation {
            Actuation::Servo => self.servo(run, &target, speed, &rotation, command),
            _ => self.torque(arm, &target, &rotation, command),
        }
    }

    /// The target position along the held axis at `t`, and its speed out of the back, m/s.
    fn target(&self, run: &Run, t: f64) -> (Vector3<f64>, f64) {
        let s = &self.safe;
        let axis = run.hold.rotation * Vector3::z();
        let out_m = (s.retract_speed_m_per_s * (t - run.t0).max(0.0)).min(s.retract_distance_m);
        let speed = if out_m < s.retract_distance_m {
            s.retract_speed_m_per_s
        } else {
            0.0
        };
        (run.hold.translation.vector - axis * out_m, speed)
    }

    fn servo(
        &mut self,
        mut run: Run,
        target: &Vector3<f64>,
        speed: f64,
        rotation: &Matrix3<f64>,
        command: &mut ArmCommand,
    ) -> Option<Isometry3<f64>> {
        let (n, dt) = (self.n, self.period_s);
        if run.limited {
            *command = ArmCommand::Hold;
            return None;
        }
        self.model.compute_all(
            &mut self.data,
            &run.q_cmd[..n],
            &run.qd_cmd[..n],
            self.probe,
        );
        let pose = *self.data.frame_pose();
        let r = pose.rotation.to_rotation_matrix().into_inner();
        let axis = rotation.column(2).into_owned();
        let e_p = target - pose.translation.vector;
        let e_r = -r * so3::orientation_error(&r, rotation);
        // Feed-forward of the target's speed out of the back, and a gain on the error; the
        // translation at most twice the retract speed.
        let v_max = 2.0 * self.safe.retract_speed_m_per_s;
        let mut twist = [0.0; 6];
        for i in 0..3 {
            let v = -axis[i] * speed + SERVO_GAIN_PER_S * e_p[i];
            twist[i] = v.clamp(-v_max, v_max);
            twist[i + 3] = SERVO_GAIN_PER_S * e_r[i];
        }
        let mut qd = [0.0; MAX_JOINTS];
        let jac = self.data.jacobian();
        if self.dls.factor(jac, SERVO_LAMBDA2) {
            self.dls.joint_velocity(jac, &twist, &mut qd[..n]);
        }
        self.limits
            .ramp_velocity(&run.qd_cmd[..n], &mut qd[..n], dt);
        let mut q = [0.0; MAX_JOINTS];
        for j in 0..n {
            q[j] = run.q_cmd[j] + qd[j] * dt;
        }
        let ok = self
            .limits
            .check_target(&self.model, &mut self.data, self.probe, &q[..n])
            .is_ok();
        if ok {
            run.q_cmd = q;
            run.qd_cmd = qd;
            *command = ArmCommand::Servo { n, q };
        } else {
            run.limited = true;
            *command = ArmCommand::Hold;
        }
        self.run = Some(run);
        Some(pose)
    }

    fn torque(
        &mut self,
        arm: &ArmState,
        target: &Vector3<f64>,
        rotation: &Matrix3<f64>,
        command: &mut ArmCommand,
    ) -> Option<Isometry3<f64>> {
        let n = self.n;
        let (q, qd) = (&arm.q()[..n], &arm.qd()[..n]);
        if !q.iter().chain(qd).all(|v| v.is_finite()) {
            *command = ArmCommand::Hold;
            return None;
        }
        self.model.compute_all(&mut self.data, q, qd, self.probe);
        let pose = *self.data.frame_pose();
        let r = pose.rotation.to_rotation_matrix().into_inner();
        let jac = self.data.jacobian();
        let (v, w) = frame_velocity(jac, qd);
        let s = &self.safe;
        let e_p = target - pose.translation.vector;
        let e_r = -r * so3::orientation_error(&r, rotation);
        let f = s.stiffness_n_per_m * e_p - s.damping_n_s_per_m * v;
        let m = s.rot_stiffness_nm_per_rad * e_r - s.rot_damping_nm_s_per_rad * w;
        let wrench = [f.x, f.y, f.z, m.x, m.y, m.z];
        let nle = self.data.nle();
        let mut tau = [0.0; MAX_JOINTS];
        for j in 0..n {
            let mut t = nle[j] - s.joint_damping_nm_s_per_rad * qd[j];
            for (k, wk) in wrench.iter().enumerate() {
                t += jac[(k, j)] * wk;
            }
            tau[j] = if t.is_finite() {
                t.clamp(-self.effort[j], self.effort[j])
            } else {
                0.0
            };
        }
        *command = ArmCommand::Torque { n, tau };
        Some(pose)
    }
}
