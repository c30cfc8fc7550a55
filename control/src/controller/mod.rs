//! The two-loop controller of METHOD.md.
//!
//! [`Controller::tick`] runs once per control period on the real-time thread, in METHOD.md's order
//! (`control_tick` reads as that sequence):
//! 1. the model terms at the control state (pose, `J`, `J̇q̇`, `M`, `c + g`) and the contact maps
//!    (`contact.rs`); in torque actuation the measured state is held to the limits (`limits.rs`);
//! 2. the contact wrench from the force/torque sensor (`force.rs`: zeroing, tool weight), the
//!    pressing force's rate (`force_rate.rs`) and the force cap (`force_cap.rs`);
//! 3. `M⁻¹`, and `c + g` plus the nominal joint friction (`friction.rs`) and the disturbance
//!    observer's estimate (`observer.rs`) in torque actuation;
//! 4. the outer loop, task by task (`tasks/`): posture, free-motion position, orientation and
//!    contact force fill their rows of `v*`, and the normal task sets `a_n` (damping in torque
//!    actuation, the admittance law of `admittance.rs` in servo actuation); in servo actuation
//!    with a learned profile's gains the reference of the free directions is first moved by the
//!    compliance (`compliance.rs`): the profile's stiffness as an admittance on the sensed wrench;
//! 5. the inner QP over `u = [τ; f_c]` (`qp.rs`): solved in closed form when no inequality binds
//!    (`equality_qp.rs`), otherwise by Clarabel, built once and updated in place;
//! 6. the command: `τ` (torque), or the QP's joint accelerations integrated into a joint target
//!    that is sent only inside the limits (servo: the model is evaluated on that commanded state).
//!
//! Any fault (non-finite measurement, QP not solved, force cap, limit) puts the controller into its
//! safe state (`safe.rs`): hold the pose, ramp the pressing force to zero, back the probe off along
//! its axis. Configuration is `config.rs`, the reference `reference.rs`, faults and the tick's
//! report `fault.rs`; `snapshot.rs` gives checks the last QP's task data and solution (not on the
//! real-time path).
//!
//! **Code on the real-time path** (everything `tick` reaches) never allocates (every buffer is
//! made by [`Controller::new`]; Clarabel's own per-solve allocation is kept away, see `qp.rs`),
//! never locks, never blocks, never logs and never panics (no `unwrap`, no indexing that can fail
//! for a built controller, non-finite data checked before use). It returns a status: a
//! [`TickReport`] whose fault is data. `controller_no_alloc` checks the allocation part.
//!
//! Fault injection has one hook here, [`Controller::inject_infeasible_qp`]: a solver failure
//! cannot be produced from the hardware's side without tripping another check first (a NaN reading
//! faults before the QP), so the QP's pressing-force bounds are crossed for one solve and Clarabel
//! fails on them exactly as on a real infeasible problem.

mod adapt;
pub mod admittance;
pub mod compliance;
pub mod compliance_config;
pub mod config;
pub mod contact;
pub mod dls;
pub mod equality_qp;
pub mod fault;
pub mod force;
pub mod force_cap;
pub mod force_rate;
pub mod friction;
pub mod limits;
pub mod observer;
pub mod polish;
pub mod qp;
pub mod reference;
mod safe;
pub mod snapshot;
pub mod stiffness;
pub mod tasks;

pub use config::{
    AdmittanceConfig, ConfigError, ConfigFileError, ControllerConfig, FrictionCompensation, Gains,
    LimitsConfig, SafeConfig, FORCE_CAP_MAX_N, JOINT_ACCEL_MAX_RAD_S2, WORKSPACE_MAX_M,
    WORKSPACE_MIN_M,
};
pub use fault::{Fault, Mode, TickReport};
pub use reference::{NormalReference, Reference, TaskGains};
pub use snapshot::QpSnapshot;

use crate::hardware::{Actuation, ArmCommand, ArmState, WrenchSample, MAX_JOINTS};
use crate::model::{invert_spd_in_place, FrameId, ModelData, ModelError, RobotModel};
use compliance::Compliance;
use contact::ContactMaps;
use dls::DampedLeastSquares;
use force::ForceEstimator;
use force_cap::ForceCap;
use force_rate::ForceRate;
use friction::JointFriction;
use limits::TargetLimits;
use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Vector3, Vector6};
use observer::DisturbanceObserver;
use qp::{InnerQp, QpFailure, QpInputs, QpSetupError};
use safe::SafeState;
use stiffness::StiffnessEstimator;
use tasks::{OuterLoop, TaskState};

/// The two-loop controller. Build once; call [`tick`](Self::tick) every period.
pub struct Controller {
    model: RobotModel,
    data: ModelData,
    /// The joint ranges and the workspace box targets are checked against.
    limits: TargetLimits,
    probe: FrameId,
    /// `R_probe_in_sensorᵀ`, fixed by the tool: `R_sensor = R_probe · this`.
    sensor_from_probe_rot: Matrix3<f64>,
    cfg: ControllerConfig,
    gains: TaskGains,
    actuation: Actuation,
    period_s: f64,
    n: usize,
    contact: ContactMaps,
    estimator: ForceEstimator,
    force_rate: ForceRate,
    force_cap: ForceCap,
    friction: JointFriction,
    observer: DisturbanceObserver,
    outer: OuterLoop,
    /// Servo actuation: the free directions' admittance on the measured wrench.
    compliance: Compliance,
    /// The wrench the compliance takes, low-passed (probe axes).
    compliance_wrench: Vector6<f64>,
    qp: InnerQp,
    /// `M⁻¹`, the Cholesky factor's buffer, and `c + g` with the torque compensations.
    minv: DMatrix<f64>,
    chol: DMatrix<f64>,
    nle_f: DVector<f64>,
    /// Sensed forces along the contact and the free directions.
    fc_meas: Vec<f64>,
    fu: Vec<f64>,
    u_min: Vec<f64>,
    u_max: Vec<f64>,
    /// How the last zeroing of the sensor went, until taken.
    zero_report: Option<force::ZeroReport>,
    /// Servo actuation: the commanded state.
    q_cmd: [f64; MAX_JOINTS],
    qd_cmd: [f64; MAX_JOINTS],
    /// The state the model was last evaluated at, and whether that tick solved its QP (for
    /// [`Controller::qp_snapshot`]).
    state_q: [f64; MAX_JOINTS],
    state_qd: [f64; MAX_JOINTS],
    qp_solved: bool,
    /// `data` holds the forward kinematics at `q_cmd` (the target checked last tick, servo):
    /// the next tick does not compute them again.
    data_at_q_cmd: bool,
    /// Servo: consecutive ticks whose QP accelerations were scaled down to the joint limit.
    accel_saturated_ticks: u32,
    started: bool,
    safe: Option<SafeState>,
    /// The safe state's resolved rate.
    safe_dls: DampedLeastSquares,
    last_pose: Isometry3<f64>,
    last_measured_force: f64,
    /// The contact wrench on the probe from the last tick, probe axes, about the probe origin.
    last_contact_wrench: Vector6<f64>,
    /// The contact stiffness: configured, or estimated from the measured force against the
    /// indentation at the measured joints (series with the holder's spring, if there is one).
    stiffness: StiffnessEstimator,
    /// Servo: the forward kinematics at the measured joints (the model is evaluated at the
    /// commanded ones), for the stiffness estimate's indentation.
    measured_data: ModelData,
}

/// How long the QP's joint accelerations may stay scaled down to the limit before it is a fault
/// ([`Fault::JointAccel`]), s: longer than a disturbance's transient (a 10 mm surface jump
/// saturates for a few ticks), far shorter than the safe state's 0.5 s ramp.
pub const ACCEL_SATURATION_MAX_S: f64 = 0.1;

/// Why a controller could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    #[error("controller config: {0}")]
    Config(#[from] ConfigError),
    #[error("controller config: the model has {model} joints, q0 has {q0}")]
    JointCount { model: usize, q0: usize },
    #[error("controller config: manual actuation has no controller")]
    ManualActuation,
    #[error("controller config: no frame '{0}' in the model")]
    NoFrame(String),
    #[error("controller config: '{sensor}' and '{probe}' are not on one body")]
    NotOneBody { sensor: String, probe: String },
    #[error("controller config: {field}: {values} values for {joints} joints")]
    PerJointLength {
        field: &'static str,
        values: usize,
        joints: usize,
    },
    #[error(
        "controller config: joint '{joint}': limits [{lower}, {upper}] leave nothing inside \
         limits.joint_margin_rad"
    )]
    JointMargin {
        joint: String,
        lower: f64,
        upper: f64,
    },
    #[error("controller config: M(q0) is not positive definite")]
    MassMatrix,
    #[error("model: {0}")]
    Model(#[from] ModelError),
    #[error("QP: {0}")]
    Qp(#[from] QpSetupError),
}

/// The bounds of `u = [τ; f_c]`: the URDF's effort limits, the pressing force in `[0, f_max]` and
/// tangential forces in `[−f_max, f_max]`.
fn decision_bounds(model: &RobotModel, nc: usize, force_max_n: f64) -> (Vec<f64>, Vec<f64>) {
    let n = model.nv();
    let (mut u_min, mut u_max) = (vec![0.0; n + nc], vec![0.0; n + nc]);
    for (i, j) in model.joints().iter().enumerate() {
        u_min[i] = -j.effort;
        u_max[i] = j.effort;
    }
    for c in 0..nc {
        let normal = c == nc - 1;
        u_min[n + c] = if normal { 0.0 } else { -force_max_n };
        u_max[n + c] = force_max_n;
    }
    (u_min, u_max)
}

/// The checks of a configuration against the model that `validate` cannot make.
fn check_against_model(
    model: &RobotModel,
    cfg: &ControllerConfig,
    actuation: Actuation,
    q0: &[f64],
) -> Result<(), ControllerError> {
    let n = model.nv();
    if n > MAX_JOINTS || q0.len() != n {
        return Err(ControllerError::JointCount {
            model: n,
            q0: q0.len(),
        });
    }
    if actuation == Actuation::Manual {
        return Err(ControllerError::ManualActuation);
    }
    let fc = &cfg.friction_compensation;
    for (field, v) in [
        (
            "friction_compensation.viscous_nms_per_rad",
            &fc.viscous_nms_per_rad,
        ),
        ("friction_compensation.coulomb_nm", &fc.coulomb_nm),
    ] {
        if !v.is_empty() && v.len() != n {
            return Err(ControllerError::PerJointLength {
                field,
                values: v.len(),
                joints: n,
            });
        }
    }
    Ok(())
}

impl Controller {
    /// Builds the controller around the nominal model, for an arm starting at `q0`.
    pub fn new(
        model: RobotModel,
        cfg: ControllerConfig,
        actuation: Actuation,
        q0: &[f64],
    ) -> Result<Self, ControllerError> {
        check_against_model(&model, &cfg, actuation, q0)?;
        let mut cfg = cfg;
        if let Some(h) = &cfg.holder {
            // Through the holder's spring the probe meets the back in series with it: the force
            // loop and the yield reflex (force rate over stiffness: how fast the back comes) use
            // the series stiffness while the slide is free. A configured stiffness and the priors
            // are the back's; an estimate (from the arm's side of the spring) is already in series.
            let a = &mut cfg.admittance;
            let k_h = h.stiffness_n_per_m();
            for k in [
                &mut a.stiffness_estimate_n_per_m,
                &mut a.stiffness_prior_min_n_per_m,
                &mut a.stiffness_prior_max_n_per_m,
            ] {
                if *k > 0.0 {
                    *k = *k * k_h / (*k + k_h);
                }
            }
        }
        let n = model.nv();
        let frame = |name: &str| {
            model
                .frame_id(name)
                .ok_or_else(|| ControllerError::NoFrame(name.to_string()))
        };
        let probe = frame(&cfg.probe_frame)?;
        let sensor = frame(&cfg.sensor_frame)?;
        let probe_in_sensor =
            model
                .relative_placement(sensor, probe)
                .ok_or_else(|| ControllerError::NotOneBody {
                    sensor: cfg.sensor_frame.clone(),
                    probe: cfg.probe_frame.clone(),
                })?;
        let tool = model.links_inertia_in_frame(&cfg.tool_links, sensor)?;
        cfg.validate()?;
        let nc = cfg.contact.nc();
        let mut contact = ContactMaps::new(cfg.contact, n);
        let (u_min, u_max) = decision_bounds(&model, nc, cfg.force_max_n);
        let limits = TargetLimits::new(&model, &cfg.limits)?;
        let mut data = ModelData::new(&model);
        let zeros = vec![0.0; n];
        model.compute_all(&mut data, q0, &zeros, probe);
        let pose = *data.frame_pose();
        let r = pose.rotation.to_rotation_matrix().into_inner();
        contact.update(&r, data.jacobian(), data.jdot_qdot(), &zeros);
        let mut chol = data.mass_matrix().clone();
        let mut minv = DMatrix::zeros(n, n);
        if !invert_spd_in_place(&mut chol, &mut minv) {
            return Err(ControllerError::MassMatrix);
        }
        let outer = OuterLoop::new(&cfg, actuation, &contact, q0);
        let fu = vec![0.0; 6 - nc];
        let nle = data.nle().clone();
        let first = QpInputs {
            minv: &minv,
            nle: &nle,
            jc: &contact.jc,
            jc_dot_qd: &contact.jc_dot_qd,
            ju: &contact.ju,
            ju_dot_qd: &contact.ju_dot_qd,
            fu: &fu,
            v_star: outer.v_star(),
            a_n: outer.a_n(),
            weights: outer.weights(),
            u_min: &u_min,
            u_max: &u_max,
            mu: cfg.friction_mu,
        };
        let qp = InnerQp::new(n, nc, &first)?;
        let mut q_cmd = [0.0; MAX_JOINTS];
        q_cmd[..n].copy_from_slice(q0);
        let period_s = actuation.period_s();
        let measured_data = ModelData::new(&model);
        Ok(Self {
            estimator: ForceEstimator::new(tool, probe_in_sensor),
            force_rate: ForceRate::new(),
            force_cap: ForceCap::new(cfg.safe.force_cap_n),
            friction: JointFriction::new(&cfg.friction_compensation),
            observer: DisturbanceObserver::new(cfg.disturbance_observer_hz, period_s),
            period_s,
            gains: TaskGains::from_config(&cfg.gains),
            sensor_from_probe_rot: probe_in_sensor
                .rotation
                .to_rotation_matrix()
                .into_inner()
                .transpose(),
            model,
            data,
            limits,
            probe,
            actuation,
            n,
            contact,
            outer,
            compliance: Compliance::new(&cfg.compliance),
            compliance_wrench: Vector6::zeros(),
            qp,
            minv,
            chol,
            nle_f: nle,
            fc_meas: vec![0.0; nc],
            fu,
            u_min,
            u_max,
            zero_report: None,
            q_cmd,
            qd_cmd: [0.0; MAX_JOINTS],
            state_q: [0.0; MAX_JOINTS],
            state_qd: [0.0; MAX_JOINTS],
            qp_solved: false,
            data_at_q_cmd: false,
            accel_saturated_ticks: 0,
            started: false,
            safe: None,
            safe_dls: DampedLeastSquares::new(),
            last_pose: pose,
            last_measured_force: 0.0,
            last_contact_wrench: Vector6::zeros(),
            stiffness: StiffnessEstimator::new(
                cfg.admittance.stiffness_estimate_n_per_m,
                cfg.admittance.stiffness_prior_min_n_per_m,
                cfg.admittance.stiffness_prior_max_n_per_m,
            ),
            measured_data,
            cfg,
        })
    }

    pub fn model(&self) -> &RobotModel {
        &self.model
    }
    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }
    pub fn actuation(&self) -> Actuation {
        self.actuation
    }
    pub fn period_s(&self) -> f64 {
        self.period_s
    }
    pub fn mode(&self) -> Mode {
        if self.safe.is_some() {
            Mode::Safe
        } else {
            Mode::Running
        }
    }
    pub fn probe_frame(&self) -> FrameId {
        self.probe
    }
    /// Whether the sensor has been zeroed.
    pub fn sensor_zeroed(&self) -> bool {
        self.estimator.is_zeroed()
    }
    /// The inner QP (for checks and benchmarks).
    pub fn qp(&self) -> &InnerQp {
        &self.qp
    }

    /// For checks and benchmarks: whether the QP tries its closed form before Clarabel (default
    /// `true`; with `false` Clarabel solves every tick). Never allocates.
    pub fn set_qp_closed_form(&mut self, enabled: bool) {
        self.qp.set_closed_form(enabled);
    }

    /// Sets the posture reference `q_d` of the joint task.
    pub fn set_posture(&mut self, q_d: &[f64]) {
        self.outer.posture.set_posture(q_d);
    }

    /// Leaves the safe state (an operator's reset once the probe is off the patient): the next
    /// tick starts again from the measured state, as after [`new`](Self::new). The disturbance
    /// observer's estimate (the model's error) is kept. Never allocates.
    pub fn clear_safe_state(&mut self) {
        self.safe = None;
        self.started = false;
        self.outer.reset();
        self.compliance.reset();
        self.compliance_wrench = Vector6::zeros();
        self.force_cap.reset();
    }

    /// Fault injection's solver-failure hook: the next tick's QP is given crossing bounds on the
    /// pressing force (`f_max + 1 ≤ f_c ≤ f_max`), so that it is infeasible and the solver-failure
    /// path runs exactly as for a real one (hold, then back off). Never allocates.
    pub fn inject_infeasible_qp(&mut self) {
        self.qp.fail_next_solve();
    }

    /// Whether the controller is in its safe state.
    pub fn in_safe_state(&self) -> bool {
        self.safe.is_some()
    }

    /// How the last zeroing of the sensor went, once (the tick after the reference stopped asking
    /// for it); `None` if none ended since the last call.
    pub fn take_zero_report(&mut self) -> Option<force::ZeroReport> {
        self.zero_report.take()
    }

    /// The sensed moment on the probe about its origin (probe axes) at the last tick, N·m.
    pub fn contact_moment(&self) -> Vector3<f64> {
        Vector3::new(
            self.last_contact_wrench[3],
            self.last_contact_wrench[4],
            self.last_contact_wrench[5],
        )
    }

    /// The force measured by the last tick, N.
    pub fn measured_force_n(&self) -> f64 {
        self.last_measured_force
    }

    /// One control tick: reads the state, computes the command. Real-time: never allocates,
    /// locks or panics; a fault is reported in the [`TickReport`] and leads to the safe state.
    ///
    /// With a compliant holder (`cfg.holder`) the report's `face_pose` is the probe frame moved
    /// back along its axis by the spring's compression under the measured force,
    /// `clamp(f_meas / k_h, 0, d_max)` ([`crate::tool::HolderConfig::deflection_m`]): from the
    /// measurement and the configuration, never the plant.
    pub fn tick(
        &mut self,
        t: f64,
        arm: &ArmState,
        ft: &WrenchSample,
        reference: &Reference,
        command: &mut ArmCommand,
    ) -> TickReport {
        let mut report = self.tick_at_probe_frame(t, arm, ft, reference, command);
        if let Some(h) = &self.cfg.holder {
            let pose = &report.probe_pose;
            let back = pose.rotation * Vector3::z() * h.deflection_m(report.measured_force_n);
            report.face_pose =
                Isometry3::from_parts((pose.translation.vector - back).into(), pose.rotation);
        }
        report
    }

    fn tick_at_probe_frame(
        &mut self,
        t: f64,
        arm: &ArmState,
        ft: &WrenchSample,
        reference: &Reference,
        command: &mut ArmCommand,
    ) -> TickReport {
        let n = self.n;
        self.qp_solved = false;
        let finite = arm.q().iter().chain(arm.qd()).all(|v| v.is_finite())
            && ft.wrench.iter().all(|v| v.is_finite());
        if !self.started {
            self.started = true;
            self.data_at_q_cmd = false;
            self.accel_saturated_ticks = 0;
            if finite {
                self.q_cmd[..n].copy_from_slice(arm.q());
                self.qd_cmd[..n].fill(0.0);
            }
        }
        if !finite {
            let fault = self.enter_safe_state(t, Fault::NonFiniteMeasurement);
            return self.safe_tick(t, arm, command, Some(fault), false);
        }
        if self.safe.is_some() {
            self.measure_force_in_safe_state(ft);
            return self.safe_tick(t, arm, command, None, true);
        }
        match self.control_tick(arm, ft, reference, command) {
            Ok(report) => report,
            Err(fault) => {
                let fault = self.enter_safe_state(t, fault);
                self.safe_tick(t, arm, command, Some(fault), true)
            }
        }
    }

    /// METHOD.md's sequence, once: model terms, sensed contact, dynamics terms, the outer loop's
    /// tasks, the inner QP, the command.
    fn control_tick(
        &mut self,
        arm: &ArmState,
        ft: &WrenchSample,
        reference: &Reference,
        command: &mut ArmCommand,
    ) -> Result<TickReport, Fault> {
        let n = self.n;
        let (qs, qds) = self.control_state(arm);
        (self.state_q, self.state_qd) = (qs, qds);
        let (q, qd) = (&qs[..n], &qds[..n]);
        let pose = self.evaluate_model(q, qd)?;
        let r = pose.rotation.to_rotation_matrix().into_inner();
        let f_meas = self.sense_contact(&r, ft, reference)?;
        self.estimate_stiffness(arm, ft, reference, &pose, f_meas);
        self.invert_mass_matrix()?;
        let gains = reference.gains.unwrap_or(self.gains);
        let (moved, gains) = self.comply(&r, reference, gains);
        let reference = &moved;
        self.outer.update(&TaskState {
            q,
            qd,
            rotation: &r,
            position: &pose.translation.vector,
            jacobian: self.data.jacobian(),
            jdot_qdot: self.data.jdot_qdot(),
            contact: &self.contact,
            reference,
            gains: &gains,
            measured_force_n: f_meas,
            measured_force_rate_n_per_s: self.force_rate.rate_n_per_s(),
            stiffness: self.stiffness.use_now(),
            dt: self.period_s,
        });
        self.compensate_joint_torques(qd);
        self.solve_qp()?;
        self.write_command(command)?;
        self.qp_solved = true;
        Ok(TickReport {
            fault: None,
            mode: Mode::Running,
            measured_force_n: f_meas,
            commanded_force_n: self.qp.pressing_force_n(),
            probe_pose: pose,
            face_pose: pose,
            qp_iterations: self.qp.iterations(),
            stiffness_estimate_n_per_m: self.stiffness_estimate_n_per_m(),
        })
    }

    /// The model terms and the contact maps at the control state; in torque actuation, where
    /// there is no position target to check, the measured state is held to the limits.
    fn evaluate_model(&mut self, q: &[f64], qd: &[f64]) -> Result<Isometry3<f64>, Fault> {
        if std::mem::take(&mut self.data_at_q_cmd) {
            self.model
                .compute_all_after_fk(&mut self.data, qd, self.probe);
        } else {
            self.model.compute_all(&mut self.data, q, qd, self.probe);
        }
        let pose = *self.data.frame_pose();
        self.last_pose = pose;
        if self.actuation != Actuation::Servo {
            self.limits.check_joints(q)?;
            self.limits.check_workspace(&pose.translation.vector)?;
        }
        let r = pose.rotation.to_rotation_matrix().into_inner();
        self.contact
            .update(&r, self.data.jacobian(), self.data.jdot_qdot(), qd);
        Ok(pose)
    }

    /// The contact wrench from the sensor after this tick's zeroing step, its split into `f_c`
    /// and `f_u`, the pressing force's rate and the force cap. Returns the pressing force, N.
    fn sense_contact(
        &mut self,
        r: &Matrix3<f64>,
        ft: &WrenchSample,
        reference: &Reference,
    ) -> Result<f64, Fault> {
        if reference.zero_sensor {
            let r_sensor = r * self.sensor_from_probe_rot;
            self.estimator
                .accumulate_zero(ft.seq, &ft.wrench, &r_sensor);
        } else if let Some(z) = self.estimator.finish_zero() {
            self.zero_report = Some(z);
        }
        let (w_env, fc_meas, fu) = self.sensed_contact(r, ft);
        let (nc, nu) = (self.contact.nc(), self.contact.nu());
        self.last_contact_wrench = w_env;
        let f_meas = fc_meas[nc - 1];
        self.last_measured_force = f_meas;
        self.force_rate.update(ft.seq, ft.t, f_meas);
        self.fc_meas.copy_from_slice(&fc_meas[..nc]);
        // The free-direction forces enter Γ as forces on the robot.
        self.fu.copy_from_slice(&fu[..nu]);
        self.force_cap.check(ft.seq, f_meas)?;
        Ok(f_meas)
    }

    /// Keeps the reported pressing force current while the safe state backs off (at the last
    /// pose: the sensor's frame moves with it), so that telemetry shows the force going.
    fn measure_force_in_safe_state(&mut self, ft: &WrenchSample) {
        let r = self.last_pose.rotation.to_rotation_matrix().into_inner();
        let (_, fc, _) = self.sensed_contact(&r, ft);
        self.last_measured_force = fc[self.contact.nc() - 1];
        // Above the force cap the probe backs off at once, whatever fault began the safe state
        // (a pose held while the force ramps would keep it pressing).
        if self.last_measured_force > self.cfg.safe.force_cap_n {
            self.back_off_now();
        }
    }

    /// The contact wrench the sensor measures with the probe at rotation `r` (probe axes, about
    /// the probe origin), and its split: along the contact directions the pressing force `f_c`
    /// (METHOD.md's sign, see contact.rs), along the free ones `f_u`, the force on the robot.
    fn sensed_contact(
        &self,
        r: &Matrix3<f64>,
        ft: &WrenchSample,
    ) -> (Vector6<f64>, [f64; 3], [f64; 6]) {
        // The sensor and the probe share a body.
        let r_sensor = r * self.sensor_from_probe_rot;
        let w_env = self
            .estimator
            .contact_wrench(&ft.wrench, &r_sensor, &self.model.gravity());
        let nc = self.contact.nc();
        let mut fc = [0.0; 3];
        let mut fu = [0.0; 6];
        self.contact
            .split_wrench(&w_env, &mut fc[..nc], &mut fu[..6 - nc]);
        (w_env, fc, fu)
    }

    /// `M⁻¹` by Cholesky; a mass matrix that is not positive definite is non-finite data.
    fn invert_mass_matrix(&mut self) -> Result<(), Fault> {
        self.chol.copy_from(self.data.mass_matrix());
        if !invert_spd_in_place(&mut self.chol, &mut self.minv) {
            return Err(Fault::QpNonFiniteData);
        }
        Ok(())
    }

    /// `c + g`, plus in torque actuation the nominal joint friction (at the measured velocity and
    /// the posture task's desired one) and the disturbance observer's estimate.
    fn compensate_joint_torques(&mut self, qd: &[f64]) {
        self.nle_f.copy_from(self.data.nle());
        if self.actuation != Actuation::Torque {
            return;
        }
        self.friction
            .add_to(&mut self.nle_f, qd, self.outer.posture.qd_d());
        self.observer.observe(
            self.data.mass_matrix(),
            &self.nle_f,
            &self.contact,
            &self.fc_meas,
            &self.fu,
            qd,
            self.period_s,
        );
        self.observer.add_to(&mut self.nle_f);
    }

    /// Builds and solves this tick's QP from the outer loop's `v*`, `W` and `a_n`.
    fn solve_qp(&mut self) -> Result<(), Fault> {
        let inputs = QpInputs {
            minv: &self.minv,
            nle: &self.nle_f,
            jc: &self.contact.jc,
            jc_dot_qd: &self.contact.jc_dot_qd,
            ju: &self.contact.ju,
            ju_dot_qd: &self.contact.ju_dot_qd,
            fu: &self.fu,
            v_star: self.outer.v_star(),
            a_n: self.outer.a_n(),
            weights: self.outer.weights(),
            u_min: &self.u_min,
            u_max: &self.u_max,
            mu: self.cfg.friction_mu,
        };
        match self.qp.solve(&inputs) {
            Ok(()) => Ok(()),
            Err(QpFailure::Status(status)) => Err(Fault::QpFailed { status }),
            Err(QpFailure::NonFiniteData) => Err(Fault::QpNonFiniteData),
        }
    }

    /// The command from the QP's solution: `τ` (torque), or the joint accelerations integrated
    /// into the next target (servo), which becomes the commanded state only once it is known to
    /// be inside the limits.
    fn write_command(&mut self, command: &mut ArmCommand) -> Result<(), Fault> {
        let (n, dt) = (self.n, self.period_s);
        match self.actuation {
            Actuation::Servo => {
                let mut q_out = [0.0; MAX_JOINTS];
                let mut qd_out = [0.0; MAX_JOINTS];
                let mut qdd = [0.0; MAX_JOINTS];
                for (i, a) in qdd[..n].iter_mut().enumerate() {
                    *a = self.qp.task_value(i);
                }
                // A demand beyond the joint acceleration limit (a surface jump meeting the
                // admittance, say) is followed as fast as the arm may: all joints scaled together.
                // One that lasts is no transient but a reference the arm cannot follow: a fault,
                // as a speed beyond a joint's velocity limit is at once (never a silent clamp of
                // one joint; the safe state's ramp then takes over).
                if let Some((joint, qdd_rad_s2)) = self.limits.scale_accel(&mut qdd[..n]) {
                    self.accel_saturated_ticks += 1;
                    if f64::from(self.accel_saturated_ticks) * dt > ACCEL_SATURATION_MAX_S {
                        return Err(Fault::JointAccel {
                            joint,
                            qdd_rad_s2,
                            limit_rad_s2: self.limits.accel_max_rad_s2(),
                        });
                    }
                } else {
                    self.accel_saturated_ticks = 0;
                }
                for i in 0..n {
                    qd_out[i] = self.qd_cmd[i] + qdd[i] * dt;
                    q_out[i] = self.q_cmd[i] + qd_out[i] * dt;
                }
                self.limits
                    .check_rate(&self.qd_cmd[..n], &qd_out[..n], dt)?;
                self.limits
                    .check_target(&self.model, &mut self.data, self.probe, &q_out[..n])?;
                self.q_cmd = q_out;
                self.qd_cmd = qd_out;
                self.data_at_q_cmd = true;
                *command = ArmCommand::Servo { n, q: q_out };
            }
            _ => {
                let mut tau = [0.0; MAX_JOINTS];
                tau[..n].copy_from_slice(&self.qp.u()[..n]);
                self.observer.record_torque(&tau);
                *command = ArmCommand::Torque { n, tau };
            }
        }
        Ok(())
    }

    /// Servo: for how many consecutive ticks, up to this one, the QP's joint accelerations were
    /// scaled down to `limits.joint_accel_max_rad_s2` (0 when this tick's were within it).
    pub fn accel_saturated_ticks(&self) -> u32 {
        self.accel_saturated_ticks
    }

    /// The state the model is evaluated at: measured (torque) or commanded (servo).
    fn control_state(&self, arm: &ArmState) -> ([f64; MAX_JOINTS], [f64; MAX_JOINTS]) {
        match self.actuation {
            Actuation::Servo => (self.q_cmd, self.qd_cmd),
            _ => (arm.q, arm.qd),
        }
    }
}
