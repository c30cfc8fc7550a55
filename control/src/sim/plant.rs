//! The simulated arm: a perturbed copy of the controller's model, joint friction, the arm's own
//! low-level controllers (torque pass-through, the 250 Hz joint position servo, gravity compensation
//! for manual guidance), the probe's contact, and a linearly-implicit integrator.
//!
//! # Plant
//! `M(q) q̈ + c(q, q̇) + g(q) = τ_m + τ_f(q̇) + Jᵀ w_ext` (METHOD.md's plant, with the contact and hand
//! wrench `w_ext` acting at the probe frame `E`). `M`, `c`, `g` come from a copy of the controller's
//! [`RobotModel`] whose masses are perturbed (payload ×1.10, arm links ×(1 + U(−0.05, 0.05))), so a
//! controller that trusts its own model sees the model error it would see on the real arm.
//! `τ_m` is the motor torque (clipped at the URDF effort limits), `τ_f = −b q̇ − F_c tanh(q̇/ε_q)` the
//! joint friction of the harmonic drives.
//!
//! # The arm's own controllers
//! - Torque: the commanded `τ` is held over the period (zero-order hold) and clipped.
//! - Servo (the xArm's mode 1): a joint PID tracks the latest active target `q_t`,
//!   `τ_m = g(q) + K_p (q_t − q) + K_d (q̇_t − q̇) + K_i ∫ (q_t − q) dt`, clipped. Gains follow the
//!   diagonal of `M` at the start configuration, floored at a drive inertia `I_min`:
//!   `K_p = m_i ω²`, `K_d = 2 ζ m_i ω`, `K_i = K_p/T_i` with `m_i = max(M_ii, I_min)` (ω = 2π·16 Hz,
//!   ζ = 1, T_i = 50 ms, I_min = 0.05 kg·m² by default; see [`PlantConfig`] for why the floor and the
//!   integral). The clip is an active set inside the implicit step (see `Plant::substep`). A target
//!   becomes active one 250 Hz period
//!   (4 ms) after it was written, i.e. at the next write of a loop running at that rate; `q̇_t`
//!   is the difference of successive targets over their write interval, and lapses when the writes
//!   stop. `g` is the plant's own gravity: the arm's firmware knows its arm.
//! - Manual (mode 2): `τ_m = g(q) + c_m (b q̇ + F_c tanh(q̇/ε_q))`, gravity plus a fraction `c_m` of
//!   the friction, so that a hand wrench (see [`Plant::set_hand_wrench`]) moves the arm and the
//!   arm stops when released.
//!
//! # Integration
//! Fixed substeps `h` (default 0.25 ms). The stiff terms — viscous and Coulomb friction, the servo PD,
//! the contact's stiffness `K_c` and damping `C_c` — are taken implicitly through their
//! linearisation, everything else (gravity, Coriolis, the contact wrench itself) explicitly:
//!
//! ```text
//! (M + h (D + Jᵀ C_c J) + h² (K + Jᵀ K_c J)) Δq̇ = h (τ_m + τ_f + Jᵀ w_ext − c − g − h (K + Jᵀ K_c J) q̇)
//! q̇⁺ = q̇ + Δq̇,   q⁺ = q + h q̇⁺
//! ```
//!
//! with `D`, `K` joint-diagonal. Coulomb friction enters `D` through its secant `F_c tanh(q̇/ε_q)/q̇`
//! (Picard linearisation), not its tangent: the tangent of `tanh` vanishes while sliding, so the
//! tangent step lets friction reverse the velocity within one step and chatter; the secant cannot,
//! and still equals the tangent `F_c/ε_q` at rest, which is what makes friction hold the arm.
//! The same reasoning gives the secant friction of the probe on the surface (see
//! [`super::contact`]). `M + h D + h² K` is symmetric positive definite, factorised in place by
//! [`cholesky_in_place`]. Nothing in a step allocates.

use super::contact::{ContactState, ProbeContact, Surface};
use super::ft300::{DistalTool, Ft300};
use super::{SimConfig, SimError};
use crate::hardware::{
    Actuation, Arm, ArmCommand, ArmState, CycleStatus, HardwareError, Truth, MAX_JOINTS,
};
use crate::model::{cholesky_in_place, cholesky_solve_in_place, FrameId, ModelData, RobotModel};
use crate::rng::Rng;
use nalgebra::{DMatrix, DVector, Isometry3, Matrix6, Vector3, Vector6};

mod arm;
mod build;
mod holder;
mod servo;

use build::*;
use holder::Holder;
use servo::*;

/// Configuration of the arm: model perturbation, joint friction, the arm's internal controllers.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantConfig {
    /// Links of the tool payload whose mass is misjudged by the controller's model.
    pub payload_links: Vec<String>,
    /// The plant's payload mass over the model's (a 10 % heavier tool than configured).
    pub payload_mass_scale: f64,
    /// Arm links whose masses are perturbed at random.
    pub arm_links: Vec<String>,
    /// Each arm link's mass is scaled by `1 + U(−spread, spread)`, drawn from the seed.
    pub arm_mass_spread: f64,
    /// Viscous joint friction `b_i`, N·m·s/rad, one per joint.
    pub viscous_friction_n_m_s_per_rad: Vec<f64>,
    /// Coulomb joint friction `F_c,i`, N·m, one per joint.
    pub coulomb_friction_n_m: Vec<f64>,
    /// Regularisation velocity `ε_q` of the Coulomb friction `F_c tanh(q̇/ε_q)`, rad/s. Under a torque
    /// `τ < F_c` the joint creeps at `ε_q atanh(τ/F_c)`; small values make friction hold.
    pub coulomb_velocity_rad_per_s: f64,
    /// Bandwidth of the arm's joint position servo, Hz (the natural frequency of each joint's PD).
    pub servo_bandwidth_hz: f64,
    /// Damping ratio of the servo PD (1: critically damped).
    pub servo_damping_ratio: f64,
    /// The servo's gains are scaled by `max(M_ii(q0), this)`, kg·m². The wrist links alone
    /// (`M_66` ≈ 5.5e-4 kg·m²) would give a servo far softer than the joint's own friction
    /// (0.15 N·m against `K_p` ≈ 6 N·m/rad: 25 mrad of error); a real drive is tuned for its rotor
    /// inertia reflected through the gear, so its stiffness does not drop with the link's.
    pub servo_min_inertia_kg_m2: f64,
    /// Integral time `T_i` of the servo (`K_i = K_p / T_i`), s; 0 disables the integral. The PD's
    /// gains follow the small link inertias of the wrist, so without an integral the wrist's Coulomb
    /// friction alone would leave errors of tens of mrad (0.15 N·m against K_p ≈ 6 N·m/rad on joint 6).
    pub servo_integral_time_s: f64,
    /// Delay between writing a servo target and the servo acting on it, s (one 250 Hz period).
    pub servo_latency_s: f64,
    /// Whether the servo feeds forward the target velocity (the difference of successive targets).
    pub servo_velocity_feedforward: bool,
    /// Fraction of the joint friction the arm's manual (gravity-compensation) mode compensates.
    pub manual_friction_compensation: f64,
}

impl Default for PlantConfig {
    fn default() -> Self {
        Self {
            payload_links: vec!["ft300".into(), "probe_holder".into(), "probe_body".into()],
            payload_mass_scale: 1.10,
            arm_links: (1..=6).map(|i| format!("link{i}")).collect(),
            arm_mass_spread: 0.05,
            viscous_friction_n_m_s_per_rad: vec![0.6, 0.6, 0.4, 0.2, 0.2, 0.1],
            coulomb_friction_n_m: vec![1.0, 1.0, 0.6, 0.3, 0.3, 0.15],
            coulomb_velocity_rad_per_s: 1e-4,
            servo_bandwidth_hz: 16.0,
            servo_damping_ratio: 1.0,
            servo_min_inertia_kg_m2: 0.05,
            servo_integral_time_s: 0.05,
            servo_latency_s: 0.004,
            servo_velocity_feedforward: true,
            manual_friction_compensation: 0.5,
        }
    }
}

/// The simulated arm. Implements [`Arm`]: physics advances inside [`Arm::read`].
pub struct Plant {
    model: RobotModel,
    data: ModelData,
    mass_scales: Vec<(String, f64)>,
    n: usize,
    probe: FrameId,
    sensor: FrameId,
    tool: DistalTool,
    contact: ProbeContact,
    surface: Box<dyn Surface>,
    contact_state: ContactState,
    ft: Ft300,
    actuation: Actuation,
    /// Substep, s.
    h: f64,
    /// Substeps taken; the plant's time is `steps · h`.
    steps: u64,
    q: DVector<f64>,
    qd: DVector<f64>,
    qdd: DVector<f64>,
    tau_motor: [f64; MAX_JOINTS],
    effort: [f64; MAX_JOINTS],
    viscous: [f64; MAX_JOINTS],
    coulomb: [f64; MAX_JOINTS],
    coulomb_velocity: f64,
    kp: [f64; MAX_JOINTS],
    kd: [f64; MAX_JOINTS],
    ki: [f64; MAX_JOINTS],
    /// `∫ (q_t − q) dt` of the servo's integral, rad·s.
    servo_integral: [f64; MAX_JOINTS],
    servo: Servo,
    servo_latency_s: f64,
    servo_feedforward: bool,
    manual_compensation: f64,
    torque_command: Option<[f64; MAX_JOINTS]>,
    hand_wrench: Vector6<f64>,
    /// The whole surface's movement (a patient's), base frame.
    surface_motion: SurfaceMotion,
    /// The hand holds the arm above the FT300 (its wrench does not pass through the sensor).
    hand_above_sensor: bool,
    probe_pose: Isometry3<f64>,
    /// The compliant probe holder (`[tool.holder]`); `None`: a rigid tool.
    holder: Option<Holder>,
    faulted: bool,
    // Workspace, allocated once.
    system_base: DMatrix<f64>,
    system: DMatrix<f64>,
    rhs_base: DVector<f64>,
    rhs: DVector<f64>,
    /// Per joint: 0, or the sign of the effort limit the servo is held at this substep.
    saturated: [f64; MAX_JOINTS],
    jac: DMatrix<f64>,
    jac_sensor: DMatrix<f64>,
    tmp: DMatrix<f64>,
}

impl std::fmt::Debug for Plant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Plant")
            .field("model", &self.model.name())
            .field("actuation", &self.actuation)
            .field("t", &self.time_s())
            .field("q", &self.q.as_slice())
            .finish_non_exhaustive()
    }
}

impl Plant {
    /// Builds the plant from the controller's model (perturbed here), at rest at `q0`. All randomness
    /// comes from `rng` through named sub-streams (1: masses, 2: sensor bias, 3: sensor noise).
    /// Everything the cycle needs is allocated here.
    pub fn new(
        nominal: &RobotModel,
        cfg: &SimConfig,
        surface: Box<dyn Surface>,
        q0: &[f64],
        actuation: Actuation,
        rng: &Rng,
    ) -> Result<Self, SimError> {
        cfg.validate()?;
        let n = nominal.nv();
        if n == 0 || n > MAX_JOINTS {
            return Err(SimError::JointCount {
                what: "the robot model".into(),
                expected: MAX_JOINTS,
                got: n,
            });
        }
        if q0.len() != n {
            return Err(SimError::JointCount {
                what: "q0".into(),
                expected: n,
                got: q0.len(),
            });
        }
        if !q0.iter().all(|x| x.is_finite()) {
            return Err(SimError::InitialState("q0 is not finite".into()));
        }
        let pc = &cfg.plant;
        for (field, v) in [
            (
                "plant.viscous_friction_n_m_s_per_rad",
                &pc.viscous_friction_n_m_s_per_rad,
            ),
            ("plant.coulomb_friction_n_m", &pc.coulomb_friction_n_m),
        ] {
            if v.len() != n {
                return Err(SimError::JointCount {
                    what: field.into(),
                    expected: n,
                    got: v.len(),
                });
            }
        }

        // The plant's own masses.
        let mut model = nominal.clone();
        let mut mass_rng = rng.fork(1);
        let mut mass_scales = Vec::new();
        for link in &pc.payload_links {
            set_scale(
                &mut model,
                "plant.payload_links",
                link,
                pc.payload_mass_scale,
            )?;
            mass_scales.push((link.clone(), pc.payload_mass_scale));
        }
        for link in &pc.arm_links {
            let s = 1.0 + mass_rng.range(-pc.arm_mass_spread, pc.arm_mass_spread);
            set_scale(&mut model, "plant.arm_links", link, s)?;
            mass_scales.push((link.clone(), s));
        }

        let probe = frame(&model, "contact.probe_frame", &cfg.contact.probe_frame)?;
        let sensor = frame(&model, "ft300.sensor_frame", &cfg.ft300.sensor_frame)?;
        let tool = distal_tool(&model, sensor, &cfg.ft300.distal_links)?;

        let mut data = ModelData::new(&model);
        model.crba(&mut data, q0);
        let omega = 2.0 * std::f64::consts::PI * pc.servo_bandwidth_hz;
        let mut kp = [0.0; MAX_JOINTS];
        let mut kd = [0.0; MAX_JOINTS];
        let mut ki = [0.0; MAX_JOINTS];
        let mut effort = [0.0; MAX_JOINTS];
        let mut viscous = [0.0; MAX_JOINTS];
        let mut coulomb = [0.0; MAX_JOINTS];
        for i in 0..n {
            let m_ii = data.mass_matrix()[(i, i)].max(pc.servo_min_inertia_kg_m2);
            kp[i] = m_ii * omega * omega;
            kd[i] = 2.0 * pc.servo_damping_ratio * m_ii * omega;
            if pc.servo_integral_time_s > 0.0 {
                ki[i] = kp[i] / pc.servo_integral_time_s;
            }
            effort[i] = model.joints()[i].effort;
            viscous[i] = pc.viscous_friction_n_m_s_per_rad[i];
            coulomb[i] = pc.coulomb_friction_n_m[i];
        }

        let c = &cfg.contact;
        let contact = ProbeContact::new(c.face_size_m, c.face_grid, c.slip_velocity_m_per_s);
        let mut bias_rng = rng.fork(2);
        let ft = Ft300::new(&cfg.ft300, &mut bias_rng, rng.fork(3));
        let mut plant = Self {
            data,
            mass_scales,
            n,
            probe,
            sensor,
            tool,
            contact,
            surface,
            contact_state: ContactState::default(),
            ft,
            actuation,
            h: 1e-3 / f64::from(cfg.substeps_per_ms),
            steps: 0,
            q: DVector::from_column_slice(q0),
            qd: DVector::zeros(n),
            qdd: DVector::zeros(n),
            tau_motor: [0.0; MAX_JOINTS],
            effort,
            viscous,
            coulomb,
            coulomb_velocity: pc.coulomb_velocity_rad_per_s,
            kp,
            kd,
            ki,
            servo_integral: [0.0; MAX_JOINTS],
            servo: Servo::new(q0),
            servo_latency_s: pc.servo_latency_s,
            servo_feedforward: pc.servo_velocity_feedforward,
            manual_compensation: pc.manual_friction_compensation,
            torque_command: None,
            hand_wrench: Vector6::zeros(),
            surface_motion: SurfaceMotion::default(),
            hand_above_sensor: false,
            probe_pose: Isometry3::identity(),
            holder: cfg.holder.as_ref().map(Holder::new),
            faulted: false,
            system_base: DMatrix::zeros(n, n),
            system: DMatrix::zeros(n, n),
            rhs_base: DVector::zeros(n),
            rhs: DVector::zeros(n),
            saturated: [0.0; MAX_JOINTS],
            jac: DMatrix::zeros(6, n),
            jac_sensor: DMatrix::zeros(6, n),
            tmp: DMatrix::zeros(6, n),
            model,
        };
        // The motor torque at rest, the contact at q0 and the sensor's first sample (taken at rest,
        // q̈ = 0), so that state, truth and sensor are meaningful before the first step.
        plant.model.gravity_torques(&mut plant.data, q0);
        for (i, limit) in effort.iter().enumerate().take(n) {
            plant.tau_motor[i] = plant.data.gravity()[i].clamp(-limit, *limit);
        }
        plant.refresh_contact();
        plant.sample_sensor(0.0);
        Ok(plant)
    }

    /// The plant's (perturbed) robot model.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// The mass scale applied to each link, `(link, scale)`, payload links first.
    pub fn mass_scales(&self) -> &[(String, f64)] {
        &self.mass_scales
    }

    /// Simulated time, s.
    pub fn time_s(&self) -> f64 {
        self.steps as f64 * self.h
    }

    /// The integration substep `h`, s.
    pub fn substep_s(&self) -> f64 {
        self.h
    }

    pub fn q(&self) -> &[f64] {
        self.q.as_slice()
    }

    pub fn qd(&self) -> &[f64] {
        self.qd.as_slice()
    }

    /// Joint accelerations of the last substep, rad/s².
    pub fn qdd(&self) -> &[f64] {
        self.qdd.as_slice()
    }

    pub fn actuation(&self) -> Actuation {
        self.actuation
    }

    /// The servo's per-joint stiffness `K_p` (N·m/rad), damping `K_d` (N·m·s/rad) and integral
    /// gain `K_i` (N·m/(rad·s)).
    pub fn servo_gains(&self) -> (&[f64], &[f64], &[f64]) {
        (&self.kp[..self.n], &self.kd[..self.n], &self.ki[..self.n])
    }

    /// The contact at the current state.
    pub fn contact_state(&self) -> &ContactState {
        &self.contact_state
    }

    /// The probe face's contact model.
    pub fn probe_contact(&self) -> &ProbeContact {
        &self.contact
    }

    /// The rigid tool beyond the FT300's sensing plane, with the plant's masses.
    pub fn distal_tool(&self) -> &DistalTool {
        &self.tool
    }

    pub fn ft300(&self) -> &Ft300 {
        &self.ft
    }

    pub fn ft300_mut(&mut self) -> &mut Ft300 {
        &mut self.ft
    }

    /// Replaces the surface the probe touches (not real-time: the old one is dropped here).
    pub fn set_surface(&mut self, surface: Box<dyn Surface>) {
        self.surface = surface;
        self.refresh_contact();
    }

    /// A wrench a hand applies to the probe, `[force; torque about the probe origin]`, world-aligned,
    /// N and N·m. It acts in every actuation (it is what moves the arm in manual mode) and, like the
    /// contact, passes through the FT300.
    pub fn set_hand_wrench(&mut self, wrench: Vector6<f64>) {
        self.hand_wrench = wrench;
    }

    /// Moves the whole surface from where it is now by `shift` (base frame, m) over `duration_s`
    /// from the plant's present time, smoothly (`3x² − 2x³`; 0 s: at once): a patient moving under
    /// the probe. The contact sees the surface's velocity too (its Hunt–Crossley damping and
    /// friction act on the probe's velocity relative to the moving surface). Real-time safe.
    pub fn move_surface(&mut self, shift: Vector3<f64>, duration_s: f64) {
        let t = self.time_s();
        let from = self.surface_motion.at(t).0;
        self.surface_motion = SurfaceMotion {
            from,
            by: shift,
            t0: t,
            duration_s: duration_s.max(0.0),
        };
    }

    /// Where the hand holds: on the probe (the default; its wrench passes through the FT300 with the
    /// contact's) or on a handle on the flange, above the sensor, as when demonstrating, so that
    /// the sensor measures the contact alone. The arm's motion is the same either way (all of it is
    /// one rigid body); only what the sensor sees differs.
    pub fn set_hand_above_sensor(&mut self, above: bool) {
        self.hand_above_sensor = above;
    }

    pub fn hand_wrench(&self) -> &Vector6<f64> {
        &self.hand_wrench
    }

    /// The compliant holder's compression, m (0 for a rigid tool).
    pub fn holder_deflection_m(&self) -> f64 {
        self.holder.map_or(0.0, |h| h.d)
    }

    /// Ground truth at the current state: the probe face's pose (behind the URDF's probe frame by
    /// the holder's compression), the surface's wrench on the face.
    pub fn truth(&self) -> Truth {
        let axis = self.probe_pose.rotation * Vector3::z();
        let face = Isometry3::from_parts(
            (self.probe_pose.translation.vector - axis * self.holder_deflection_m()).into(),
            self.probe_pose.rotation,
        );
        let k = &self.contact_state.stiffness;
        let mut contact_stiffness_n_per_m = 0.0;
        for i in 0..3 {
            for j in 0..3 {
                contact_stiffness_n_per_m += axis[i] * k[(i, j)] * axis[j];
            }
        }
        Truth {
            t: self.time_s(),
            probe_pose: face,
            contact_wrench: self.contact_state.wrench,
            contact_normal_force: self.contact_state.normal_force_n,
            in_contact: self.contact_state.in_contact(),
            contact_stiffness_n_per_m,
        }
    }

    /// Advances the plant to time `t` in whole substeps. Returns `false` if the state is no longer
    /// finite (the plant then stays faulted).
    pub fn advance_to(&mut self, t: f64) -> bool {
        if self.faulted {
            return false;
        }
        let target = (t / self.h + 1e-6).floor();
        let now = self.steps as f64;
        if target > now {
            for _ in 0..(target - now) as u64 {
                if !self.substep() {
                    self.faulted = true;
                    return false;
                }
            }
            self.refresh_contact();
        }
        true
    }

    /// Forward kinematics of the probe and the contact at the current state (for truth and for the
    /// state the arm reports).
    fn refresh_contact(&mut self) {
        self.model
            .forward_kinematics(&mut self.data, self.q.as_slice());
        self.model
            .frame_jacobian(&self.data, self.probe, &mut self.jac);
        self.probe_pose = self.model.frame_pose(&self.data, self.probe);
        let twist = mul_jac(&self.jac, &self.qd);
        self.evaluate_contact(twist, false);
    }

    /// The contact at the present probe pose and `twist`. A moved surface is met as the probe
    /// moved the other way, at the probe's velocity relative to the surface (same wrench, same
    /// torques about the probe origin). With a compliant holder the face is met where the slide
    /// holds it, and with `settle` (once per substep) the slide takes its step and the state
    /// becomes what the arm receives through it (see `holder`).
    fn evaluate_contact(&mut self, mut twist: Vector6<f64>, settle: bool) {
        let (mut shift, velocity) = self.surface_motion.at(self.time_s());
        for a in 0..3 {
            twist[a] -= velocity[a];
        }
        let axis = self.probe_pose.rotation * Vector3::z();
        if let Some(h) = &self.holder {
            let (offset, rate) = h.face_offset(&axis);
            shift -= offset;
            for a in 0..3 {
                twist[a] += rate[a];
            }
        }
        let met = Isometry3::from_parts(
            (self.probe_pose.translation.vector - shift).into(),
            self.probe_pose.rotation,
        );
        self.contact
            .evaluate(self.surface.as_ref(), &met, &twist, &mut self.contact_state);
        if let (true, Some(h)) = (settle, self.holder.as_mut()) {
            h.settle(&axis, &mut self.contact_state, self.h);
        }
    }

    /// One linearly-implicit Euler substep from `t = steps · h` (equations in the module docs).
    ///
    /// The servo's effort limit is handled as an active set: the step is first solved with every
    /// servo joint's PD implicit; a joint whose implicit end-of-step torque exceeds its limit is then
    /// held at the limit (an explicit constant torque) and the step solved again. Clipping the
    /// explicit start-of-step PD instead would be unstable: on the light wrist, `h K_d / M_ii` is
    /// well above 2, so an explicit PD torque flips between the limits every substep.
    fn substep(&mut self) -> bool {
        let n = self.n;
        let h = self.h;
        let t = self.time_s();
        self.servo.activate_due(t + 0.5 * h, n);

        self.model.compute_all(
            &mut self.data,
            self.q.as_slice(),
            self.qd.as_slice(),
            self.probe,
        );
        self.jac.copy_from(self.data.jacobian());
        self.probe_pose = *self.data.frame_pose();
        let twist = mul_jac(&self.jac, &self.qd);
        self.evaluate_contact(twist, true);

        let needs_gravity = !matches!(
            (self.actuation, self.torque_command),
            (Actuation::Torque, Some(_))
        );
        if needs_gravity {
            // Leaves M, c + g and the probe Jacobian of `compute_all` in place.
            self.model
                .gravity_torques(&mut self.data, self.q.as_slice());
        }

        self.assemble(t, twist, needs_gravity);
        let servo = self.actuation == Actuation::Servo;
        if !self.solve_active_set(servo) {
            return false;
        }
        if servo {
            self.settle_servo();
        }
        for i in 0..n {
            self.qdd[i] = self.rhs[i] / h;
        }
        if self.ft.due(t, 0.5 * h) {
            self.sample_sensor(t);
        }
        for i in 0..n {
            self.qd[i] += self.rhs[i];
            self.q[i] += h * self.qd[i];
        }
        self.steps += 1;
        self.q.iter().chain(self.qd.iter()).all(|x| x.is_finite())
    }

    /// The part of the substep's system that does not depend on the servo's active set:
    /// `M + h (1 − c_m)(b + D_s)` + contact, the explicit forces without the motor torque, and the
    /// motor torque (for the servo its start-of-step value).
    fn assemble(&mut self, t: f64, twist: Vector6<f64>, needs_gravity: bool) {
        let n = self.n;
        let h = self.h;
        let external = self.contact_state.wrench + self.hand_wrench;
        self.system_base.copy_from(self.data.mass_matrix());
        let ff_active = self.servo_feedforward && t < self.servo.feedforward_until;
        let friction_scale = match self.actuation {
            Actuation::Manual => 1.0 - self.manual_compensation,
            _ => 1.0,
        };
        for i in 0..n {
            let qd = self.qd[i];
            let limit = self.effort[i];
            let g = if needs_gravity {
                self.data.gravity()[i]
            } else {
                0.0
            };
            // Coulomb secant and the friction torque τ_f = −(b + D_s) q̇. In manual mode the arm's
            // compensation cancels a fraction of it; the net −(1 − c)(b + D_s) q̇ is taken implicitly.
            let friction_d =
                self.viscous[i] + coulomb_secant(self.coulomb[i], self.coulomb_velocity, qd);
            self.system_base[(i, i)] += h * friction_scale * friction_d;
            let mut f = -friction_d * qd - self.data.nle()[i];
            for r in 0..6 {
                f += self.jac[(r, i)] * external[r];
            }
            self.rhs_base[i] = f;
            // Motor torque: explicit for torque and manual; for the servo its start-of-step value.
            self.tau_motor[i] = match self.actuation {
                Actuation::Torque => self.torque_command.map_or(g, |c| c[i]).clamp(-limit, limit),
                Actuation::Manual => {
                    (g + self.manual_compensation * friction_d * qd).clamp(-limit, limit)
                }
                Actuation::Servo => {
                    let qd_t = if ff_active {
                        self.servo.target_velocity[i]
                    } else {
                        0.0
                    };
                    g + self.kp[i] * (self.servo.target[i] - self.q[i])
                        + self.kd[i] * (qd_t - qd)
                        + self.ki[i] * self.servo_integral[i]
                }
            };
            self.saturated[i] = 0.0;
        }
        if self.contact_state.in_contact() {
            // Contact: M += h Jᵀ C_c J + h² Jᵀ K_c J, rhs −= h Jᵀ K_c J q̇.
            let cs = &self.contact_state;
            let combined: Matrix6<f64> = cs.damping * h + cs.stiffness * (h * h);
            add_jt_x_j(&mut self.system_base, &self.jac, &combined, &mut self.tmp);
            let kv = cs.stiffness * twist;
            for i in 0..n {
                let mut s = 0.0;
                for r in 0..6 {
                    s += self.jac[(r, i)] * kv[r];
                }
                self.rhs_base[i] -= h * s;
            }
        }
    }

    /// Solves the substep's system for `Δq̇` (into `rhs`); for the servo, again with each newly
    /// saturated joint held at its limit. `false` if the system is not positive definite.
    fn solve_active_set(&mut self, servo: bool) -> bool {
        let n = self.n;
        let h = self.h;
        let passes = if servo { n + 1 } else { 1 };
        for _ in 0..passes {
            self.system.copy_from(&self.system_base);
            for i in 0..n {
                let mut r = self.rhs_base[i];
                if servo && self.saturated[i] == 0.0 {
                    self.system[(i, i)] += h * self.kd[i] + h * h * self.kp[i];
                    r += self.tau_motor[i] - h * self.kp[i] * self.qd[i];
                } else if servo {
                    r += self.saturated[i] * self.effort[i];
                } else {
                    r += self.tau_motor[i];
                }
                self.rhs[i] = h * r;
            }
            if !cholesky_in_place(&mut self.system) {
                return false;
            }
            cholesky_solve_in_place(&self.system, &mut self.rhs);
            if !servo {
                break;
            }
            // `rhs` holds Δq̇. The PD torque at the end of the step, as the implicit step applied it.
            let mut changed = false;
            for i in 0..n {
                if self.saturated[i] != 0.0 {
                    continue;
                }
                let end = self.tau_motor[i]
                    - self.kd[i] * self.rhs[i]
                    - h * self.kp[i] * (self.qd[i] + self.rhs[i]);
                if end.abs() > self.effort[i] {
                    self.saturated[i] = end.signum();
                    changed = true;
                }
            }
            if !changed {
                break;
            }
        }
        true
    }

    /// Takes an FT300 sample of the current state with the accelerations in `qdd` and the external
    /// wrench of the current contact state.
    fn sample_sensor(&mut self, t: f64) {
        let q = self.q.as_slice();
        let qd = self.qd.as_slice();
        let bias = self
            .model
            .frame_jdot_qdot(&mut self.data, q, qd, self.sensor);
        self.model
            .frame_jacobian(&self.data, self.sensor, &mut self.jac_sensor);
        let sensor_pose = self.model.frame_pose(&self.data, self.sensor);
        let probe_origin = self
            .model
            .frame_pose(&self.data, self.probe)
            .translation
            .vector;
        let vel = mul_jac(&self.jac_sensor, &self.qd);
        let acc = mul_jac(&self.jac_sensor, &self.qdd) + bias;
        let omega = Vector3::new(vel[3], vel[4], vel[5]);
        let alpha = Vector3::new(acc[3], acc[4], acc[5]);
        let accel = Vector3::new(acc[0], acc[1], acc[2]);
        let external = if self.hand_above_sensor {
            self.contact_state.wrench
        } else {
            self.contact_state.wrench + self.hand_wrench
        };
        let w = self.tool.sensor_wrench(
            &sensor_pose,
            &omega,
            &alpha,
            &accel,
            &self.model.gravity(),
            &external,
            &probe_origin,
        );
        self.ft.record(t, &w);
    }
}
