//! The tick's two adaptive steps, beside [`Controller::tick`](super::Controller)'s pipeline: the
//! servo compliance, which moves the reference by the admittance's offset under the measured
//! wrench (`compliance.rs`), and the feed of the online contact-stiffness estimator
//! (`stiffness.rs`) with the measured force against the probe's measured position.

use super::compliance::Compliance;
use super::reference::{NormalReference, Reference, TaskGains};
use super::stiffness::{Excitation, StiffnessEstimator};
use super::Controller;
use crate::hardware::{Actuation, ArmState, WrenchSample};
use nalgebra::{Isometry3, Matrix3, Vector2, Vector3, Vector6};

impl Controller {
    /// The sensed contact wrench on the probe at the last tick (probe axes, about the probe
    /// origin), N and N·m.
    pub fn contact_wrench(&self) -> &Vector6<f64> {
        &self.last_contact_wrench
    }

    /// The contact stiffness estimator (or the configured stiffness).
    pub fn stiffness(&self) -> &StiffnessEstimator {
        &self.stiffness
    }

    /// The back's stiffness as the controller estimates it, N/m (0 before any estimate; the
    /// configured value when fixed). With a compliant holder the estimate, taken from the arm's
    /// side of the spring, is the series stiffness `k k_h / (k + k_h)`; this is `k`, the back's
    /// (the series value itself once it is within 5 % of `k_h`: the holder on its stop).
    pub fn stiffness_estimate_n_per_m(&self) -> f64 {
        let k_s = self.stiffness.estimate_n_per_m();
        if !(k_s.is_finite() && k_s > 0.0) {
            return 0.0;
        }
        if self.stiffness.is_fixed() {
            return self.cfg.admittance.stiffness_estimate_n_per_m.max(0.0);
        }
        match &self.cfg.holder {
            Some(h) if k_s < 0.95 * h.stiffness_n_per_m() => {
                let k_h = h.stiffness_n_per_m();
                k_s * k_h / (k_h - k_s)
            }
            _ => k_s,
        }
    }

    /// Servo actuation with the compliance on: steps the admittance of the free directions under
    /// the measured wrench (low-passed at `compliance.wrench_filter_hz`) with the stiffness of
    /// this tick's learned gains, and returns the reference moved by its offset, with the
    /// configured gains to track it (the learned ones act through the admittance). With no
    /// learned gains in the reference (the configured ones are tracking gains, not an impedance),
    /// and before and while the sensor is zeroed (its wrench is not trusted), the wrench is taken
    /// as zero and the offset relaxes at the configured stiffness. Otherwise (torque actuation:
    /// the paper's formulation) the reference and the gains as they are.
    pub(super) fn comply(
        &mut self,
        r: &Matrix3<f64>,
        reference: &Reference,
        gains: TaskGains,
    ) -> (Reference, TaskGains) {
        let c = *self.compliance.config();
        if self.actuation != Actuation::Servo || !c.enabled() {
            return (*reference, gains);
        }
        let active =
            reference.gains.is_some() && self.estimator.is_zeroed() && !reference.zero_sensor;
        let (x, v, _) = self.compliance.linear.state();
        let (th, om, _) = self.compliance.angular.state();
        let at_rest = x == Vector2::zeros()
            && v == Vector2::zeros()
            && th == Vector3::zeros()
            && om == Vector3::zeros()
            && self.compliance_wrench == Vector6::zeros();
        if !active && at_rest {
            // Nothing to relax: the reference as it is (no profile, or not yet in contact).
            return (*reference, self.gains);
        }
        let w = if active {
            self.last_contact_wrench
        } else {
            Vector6::zeros()
        };
        let h = self.period_s;
        let alpha = 1.0 - (-std::f64::consts::TAU * c.wrench_filter_hz * h).exp();
        self.compliance_wrench += (w - self.compliance_wrench) * alpha;
        let wf = &self.compliance_wrench;
        // Along the sweep (probe y) the probe does not yield: the friction of sliding is there all
        // the time and would only make it lag.
        let force = Vector2::new(wf[0], 0.0);
        let moment = Vector3::new(wf[3], wf[4], wf[5]);
        self.compliance.update(&gains, &force, &moment, h);
        let (x, v, a) = self.compliance.linear.state();
        let (th, om, al) = self.compliance.angular.state();
        let lift = |p: &Vector2<f64>| r * Vector3::new(p[0], p[1], 0.0);
        let mut moved = *reference;
        moved.position += lift(&x);
        moved.velocity += lift(&v);
        moved.acceleration += lift(&a);
        moved.rotation = reference.rotation * crate::so3::exp(&th);
        moved.angular_velocity += r * om;
        moved.angular_acceleration += r * al;
        (moved, self.gains)
    }

    /// The compliance's state (servo actuation), for checks and telemetry.
    pub fn compliance(&self) -> &Compliance {
        &self.compliance
    }

    /// Feeds the stiffness estimator this tick's sensor sample: the measured force against the
    /// probe's position at the *measured* joints (in servo actuation the model is evaluated at the
    /// commanded ones, so the forward kinematics are run again at the measured ones), under the
    /// reference's normal excitation.
    pub(super) fn estimate_stiffness(
        &mut self,
        arm: &ArmState,
        ft: &WrenchSample,
        reference: &Reference,
        pose: &Isometry3<f64>,
        f_meas: f64,
    ) {
        // Only a new sensor sample is observed: the forward kinematics below are not run again on
        // the ticks between the FT300's samples.
        if !self.stiffness.takes(ft.seq) {
            return;
        }
        let measured = match self.actuation {
            Actuation::Servo => {
                self.model
                    .forward_kinematics(&mut self.measured_data, arm.q());
                self.model.frame_pose(&self.measured_data, self.probe)
            }
            _ => *pose,
        };
        let axis = measured.rotation * Vector3::z();
        let excitation = match reference.normal {
            NormalReference::Force { force_n, .. } => Excitation::Force(force_n),
            NormalReference::Velocity { speed_m_per_s } => Excitation::Velocity(speed_m_per_s),
        };
        self.stiffness.observe(
            ft.seq,
            ft.t,
            &measured.translation.vector,
            &axis,
            f_meas,
            excitation,
        );
    }
}
