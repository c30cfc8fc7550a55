//! The safe state, where every fault and every way of stopping leads: hold the pose while the
//! pressing force ramps to zero (at once for the force cap), then back the probe off along its axis
//! by `retract_distance_m` at the retract speed, then hold. It uses no QP (the QP may be what
//! failed): a resolved rate toward the target on the servo, a Cartesian impedance with gravity and
//! the disturbance observer's estimate as feed-forward in torque actuation. The target never moves
//! toward the patient: its depth along the held probe axis only decreases, and on the servo it
//! follows the arm out when the arm is already farther out. Real-time: no allocation, no panic.

use super::contact::frame_velocity;
use super::{Controller, Fault, Mode, TickReport};
use crate::hardware::{Actuation, ArmCommand, ArmState, MAX_JOINTS};
use crate::so3;
use nalgebra::{Isometry3, Matrix3, Vector3, Vector6};

/// Where the safe state is.
#[derive(Debug, Clone, Copy)]
pub(super) struct SafeState {
    t_start: f64,
    hold_pose: Isometry3<f64>,
    force_at_fault_n: f64,
    /// Back off at once, without ramping the force down first (the force cap).
    immediate: bool,
    /// The disturbance observer's slow estimate at the fault, kept as a feed-forward: without it
    /// the plant's model error (heavier payload, link masses) pushes the probe back into the
    /// patient; the fast estimate would also keep an unreported contact transient pushing.
    tau_dist: [f64; MAX_JOINTS],
    /// The back-off reached a limit (servo): the arm holds its last target from then on, and the
    /// fault has been reported.
    limited: bool,
    /// The deepest the target may still be along the held probe axis (into the back), m: it only
    /// ever decreases, and follows the arm out when the arm is already farther out than the
    /// back-off (a fault while the probe was yielding fast), so the safe state never moves the
    /// probe toward the patient.
    depth_m: f64,
}

/// This tick's target of the safe state.
struct SafeTarget {
    position: Vector3<f64>,
    rotation: Matrix3<f64>,
    /// The fraction of the pressing force at the fault still to apply (torque feed-forward).
    force_ramp: f64,
    /// Servo, the arm out beyond its commanded state: the joint rates that would bring the
    /// commanded state to the arm in one period (added to the back-off's, then ramped).
    catch_up: [f64; MAX_JOINTS],
}

/// Gain of the resolved rate toward the target (servo), 1/s, and its largest speed, m/s.
const SERVO_GAIN_PER_S: f64 = 5.0;
const SERVO_MAX_SPEED_M_PER_S: f64 = 0.02;
/// Damping of the resolved rate's pseudo-inverse, `λ²`.
const SERVO_LAMBDA2: f64 = 1e-4;

impl Controller {
    /// Enters the safe state from outside (hardware fault, operator abort), or from a tick's own
    /// fault; a second fault keeps the first safe state. Returns the fault. Never allocates.
    pub fn enter_safe_state(&mut self, t: f64, fault: Fault) -> Fault {
        if self.safe.is_none() {
            let axis = self.last_pose.rotation * Vector3::z();
            self.safe = Some(SafeState {
                t_start: t,
                hold_pose: self.last_pose,
                force_at_fault_n: self.last_measured_force.max(0.0),
                immediate: matches!(fault, Fault::ForceLimit { .. }),
                tau_dist: self.observer.finite_slow_estimate(),
                limited: false,
                depth_m: axis.dot(&self.last_pose.translation.vector),
            });
        }
        fault
    }

    /// The safe state skips what is left of its force ramp and backs off from now on (the force
    /// is above the cap). Never allocates.
    pub(super) fn back_off_now(&mut self) {
        if let Some(s) = self.safe.as_mut() {
            s.immediate = true;
        }
    }

    /// One tick of the safe state; `fault` is reported with it, `state_ok` is false when the
    /// measured state is not usable (the arm then holds where it is).
    pub(super) fn safe_tick(
        &mut self,
        t: f64,
        arm: &ArmState,
        command: &mut ArmCommand,
        fault: Option<Fault>,
        state_ok: bool,
    ) -> TickReport {
        // The model data serve the safe state's own poses; a running tick starts afresh.
        self.data_at_q_cmd = false;
        let measured_force_n = self.last_measured_force;
        let stiffness_estimate_n_per_m = self.stiffness_estimate_n_per_m();
        let report = move |pose, fault| TickReport {
            fault,
            mode: Mode::Safe,
            measured_force_n,
            commanded_force_n: 0.0,
            probe_pose: pose,
            face_pose: pose,
            qp_iterations: 0,
            stiffness_estimate_n_per_m,
        };
        let Some(safe) = self.safe else {
            *command = ArmCommand::Hold;
            return report(self.last_pose, fault);
        };
        if !state_ok {
            // Nothing trustworthy to compute with: the arm holds where it is.
            *command = ArmCommand::Hold;
            return report(self.last_pose, fault);
        }
        let target = self.safe_target(&safe, t, arm);
        let n = self.n;
        let (qs, qds) = self.control_state(arm);
        let (q, qd) = (&qs[..n], &qds[..n]);
        self.model.compute_all(&mut self.data, q, qd, self.probe);
        let pose = *self.data.frame_pose();
        self.last_pose = pose;
        match self.actuation {
            Actuation::Servo => {
                let limit = self.safe_servo(&safe, &target, &pose, command);
                report(pose, fault.or(limit))
            }
            _ => {
                self.safe_torque(&safe, &target, &pose, qd, command);
                report(pose, fault)
            }
        }
    }

    /// The hold pose backed off along −z (out of the back): never deeper than it was or than the
    /// arm is now (servo). After the force ramp the target backs off at the retract speed, from
    /// where it is, to `retract_distance_m` out of the hold point.
    fn safe_target(&mut self, safe: &SafeState, t: f64, arm: &ArmState) -> SafeTarget {
        let sc = &self.cfg.safe;
        let elapsed = (t - safe.t_start).max(0.0);
        let ramp_s = if safe.immediate { 0.0 } else { sc.force_ramp_s };
        let force_ramp = if ramp_s > 0.0 {
            (1.0 - elapsed / ramp_s).max(0.0)
        } else {
            0.0
        };
        let rotation = safe.hold_pose.rotation.to_rotation_matrix().into_inner();
        let axis = rotation.column(2).into_owned();
        let hold_depth = axis.dot(&safe.hold_pose.translation.vector);
        let step = if elapsed >= ramp_s {
            sc.retract_speed_m_per_s * self.period_s
        } else {
            0.0
        };
        // `depth_m` never goes below the floor, so neither does this.
        let floor = hold_depth - sc.retract_distance_m;
        let mut depth = (safe.depth_m - step).max(floor);
        // On the servo, follow the arm out (down to the back-off's end) rather than pull it back
        // in: the target is never deeper than the arm. (The torque-mode fallback is an impedance
        // about the target: following the arm would take its stiffness away.)
        let arm_is_out = self.actuation == Actuation::Servo && {
            self.model.forward_kinematics(&mut self.data, arm.q());
            let p = self.model.frame_pose(&self.data, self.probe);
            let measured_depth = axis.dot(&p.translation.vector);
            let out = measured_depth < depth && measured_depth >= floor;
            if out {
                depth = measured_depth;
            }
            out
        };
        if let Some(s) = self.safe.as_mut() {
            s.depth_m = depth;
        }
        let mut catch_up = [0.0; MAX_JOINTS];
        if arm_is_out && !safe.limited {
            // The arm is out beyond its target (it was moving out fast when the fault came): the
            // commanded state catches up with where the arm is, so the servo does not pull it
            // back in — as fast as the joints' rate limits allow (`safe_servo`'s ramp), never
            // by a jump of the streamed target.
            let n = self.n;
            for (c, (&q, &q_cmd)) in catch_up[..n]
                .iter_mut()
                .zip(arm.q().iter().zip(&self.q_cmd))
            {
                *c = (q - q_cmd) / self.period_s;
            }
        }
        SafeTarget {
            position: safe.hold_pose.translation.vector - axis * (hold_depth - depth),
            rotation,
            force_ramp,
            catch_up,
        }
    }

    /// Resolved rate toward the target, on the commanded state. Returns the limit fault if the
    /// back-off itself would leave the limits (the arm then stops where the last target put it).
    fn safe_servo(
        &mut self,
        safe: &SafeState,
        target: &SafeTarget,
        pose: &Isometry3<f64>,
        command: &mut ArmCommand,
    ) -> Option<Fault> {
        let n = self.n;
        let r = pose.rotation.to_rotation_matrix().into_inner();
        let e_p = target.position - pose.translation.vector;
        let e_r = -r * so3::orientation_error(&r, &target.rotation);
        let k = SERVO_GAIN_PER_S;
        let mut twist = [0.0; 6];
        for i in 0..3 {
            twist[i] = (k * e_p[i]).clamp(-SERVO_MAX_SPEED_M_PER_S, SERVO_MAX_SPEED_M_PER_S);
            twist[i + 3] = k * e_r[i];
        }
        let jac = self.data.jacobian();
        let mut qd_out = [0.0; MAX_JOINTS];
        if self.safe_dls.factor(jac, SERVO_LAMBDA2) {
            self.safe_dls.joint_velocity(jac, &twist, &mut qd_out[..n]);
        }
        for (v, c) in qd_out[..n].iter_mut().zip(&target.catch_up) {
            *v += c;
        }
        // The back-off's targets stay within the joints' velocity and acceleration limits: from
        // the motion the fault caught, the rate is ramped, never stepped.
        self.limits
            .ramp_velocity(&self.qd_cmd[..n], &mut qd_out[..n], self.period_s);
        let mut q_out = [0.0; MAX_JOINTS];
        for j in 0..n {
            q_out[j] = self.q_cmd[j] + qd_out[j] * self.period_s;
        }
        if safe.limited {
            self.qd_cmd = [0.0; MAX_JOINTS];
            *command = ArmCommand::Hold;
            return None;
        }
        match self
            .limits
            .check_target(&self.model, &mut self.data, self.probe, &q_out[..n])
        {
            Ok(()) => {
                self.q_cmd = q_out;
                self.qd_cmd = qd_out;
                *command = ArmCommand::Servo { n, q: q_out };
                None
            }
            Err(f) => {
                self.qd_cmd = [0.0; MAX_JOINTS];
                *command = ArmCommand::Hold;
                if let Some(s) = self.safe.as_mut() {
                    s.limited = true;
                }
                Some(f)
            }
        }
    }

    /// Cartesian impedance about the target, a feed-forward of the ramped pressing force, and
    /// gravity compensation: `τ = c + g + τ̂_d + Jᵀ w − D_q q̇`, within the effort limits.
    fn safe_torque(
        &mut self,
        safe: &SafeState,
        target: &SafeTarget,
        pose: &Isometry3<f64>,
        qd: &[f64],
        command: &mut ArmCommand,
    ) {
        let (n, sc) = (self.n, &self.cfg.safe);
        let jac = self.data.jacobian();
        let r = pose.rotation.to_rotation_matrix().into_inner();
        let (v, w) = frame_velocity(jac, qd);
        let axis = target.rotation.column(2).into_owned();
        let e_p = target.position - pose.translation.vector;
        let e_r = -r * so3::orientation_error(&r, &target.rotation);
        let f = sc.stiffness_n_per_m * e_p - sc.damping_n_s_per_m * v
            + axis * (safe.force_at_fault_n * target.force_ramp);
        let m = sc.rot_stiffness_nm_per_rad * e_r - sc.rot_damping_nm_s_per_rad * w;
        let wrench = Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z);
        let mut tau = [0.0; MAX_JOINTS];
        let nle = self.data.nle();
        for j in 0..n {
            let mut s = nle[j] + safe.tau_dist[j] - sc.joint_damping_nm_s_per_rad * qd[j];
            for k in 0..6 {
                s += jac[(k, j)] * wrench[k];
            }
            tau[j] = s.clamp(self.u_min[j], self.u_max[j]);
        }
        *command = ArmCommand::Torque { n, tau };
    }
}
