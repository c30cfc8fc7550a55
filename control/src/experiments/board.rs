//! The paper's simulation experiment, on the embedded simulator: the probe perpendicular to a rigid
//! board slides a 0.3 m stroke at 0.05 m/s for 6 s while tracking a force reference
//! (`f1 = 5 sin(πt/3) + 10` N or `f2 = 15` N), with the paper's constant `R_d`.
//!
//! The paper's coordinates (start `[0.6, 0, 0.6]`, end `[0.6, 0, 0.9]`) are outside an xArm 6's reach
//! with the probe mounted; the stroke keeps its length, speed, direction (base `+z`) and orientation
//! and is placed on a board whose surface is the plane `x = 0.45 m`, from `z = 0.15` to `0.45 m`.
//!
//! A run goes: zero the sensor in the air (0.3 s), approach at 10 mm/s until the probe touches, ramp
//! the force to the reference's starting value and settle, accelerate smoothly into the stroke (the
//! reference reaches the start point at full speed), then the 6 s stroke, which is what is measured.

use crate::controller::{
    Controller, ControllerConfig, Fault, NormalReference, Reference, TickReport,
};
use crate::hardware::{Actuation, ArmCommand, Hardware};
use crate::model::RobotModel;
use crate::rt::{self, Cycle, Flow, LoopStats, Speed};
use crate::service::io::{safe_state_done, HardwareIo};
use crate::service::record::push_bounded;
use crate::sim::{contact::ContactMaterial, contact::FlatBoard, SimConfig, Simulator};
use crate::so3;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The force reference of the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ForceProfile {
    /// `f1 = 5 sin(πt/3) + 10` N.
    Sine,
    /// `f2 = 15` N.
    Step,
}

/// A force reference name that is neither `sine` nor `step`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown reference '{0}' (sine or step)")]
pub struct UnknownProfile(pub String);

impl std::str::FromStr for ForceProfile {
    type Err = UnknownProfile;
    fn from_str(s: &str) -> Result<Self, UnknownProfile> {
        match s {
            "sine" => Ok(ForceProfile::Sine),
            "step" => Ok(ForceProfile::Step),
            other => Err(UnknownProfile(other.to_string())),
        }
    }
}

impl ForceProfile {
    /// Force and its rate at stroke time `t`.
    pub fn at(self, t: f64) -> (f64, f64) {
        let w = std::f64::consts::PI / 3.0;
        match self {
            ForceProfile::Sine => (5.0 * (w * t).sin() + 10.0, 5.0 * w * (w * t).cos()),
            ForceProfile::Step => (15.0, 0.0),
        }
    }
}

/// Settings of one board run.
#[derive(Debug, Clone)]
pub struct BoardSetup {
    pub profile: ForceProfile,
    pub actuation: Actuation,
    pub duration_s: f64,
    pub seed: u64,
    pub speed: Speed,
    pub controller: ControllerConfig,
    pub sim: SimConfig,
    /// The board's surface plane `x = board_x_m`, outward normal `−x`.
    pub board_x_m: f64,
    /// The board's contact stiffness in the plant, N/m (default the rigid board's 20 N/mm). The
    /// controller is not told it (it estimates it) unless `controller.admittance` fixes one.
    pub board_stiffness_n_per_m: f64,
    /// Stroke start height and direction.
    pub start_z_m: f64,
    pub stroke_speed_m_per_s: f64,
    /// SCHED_FIFO priority for the loop thread (`None`: the default policy).
    pub rt_priority: Option<u8>,
}

impl BoardSetup {
    pub fn new(profile: ForceProfile, actuation: Actuation) -> Self {
        let mut controller = ControllerConfig::default();
        // The controller estimates the board's stiffness online; the operator only says it is a
        // board, so the priors span boards (5 to 50 N/mm), not backs.
        controller.admittance.stiffness_prior_min_n_per_m = 5_000.0;
        controller.admittance.stiffness_prior_max_n_per_m = 50_000.0;
        Self {
            profile,
            actuation,
            duration_s: 6.0,
            seed: 1,
            speed: Speed::Max,
            controller,
            sim: SimConfig::default(),
            board_x_m: 0.45,
            board_stiffness_n_per_m: ContactMaterial::rigid_board().stiffness_n_per_m,
            start_z_m: 0.15,
            stroke_speed_m_per_s: 0.05,
            rt_priority: None,
        }
    }
}

/// METHOD.md's `R_d`: probe x = base −z, probe y = base y, probe z = base x (into the board).
pub fn paper_rotation() -> Matrix3<f64> {
    Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0)
}

/// One telemetry row of the stroke.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoardRow {
    pub t: f64,
    pub force_true_n: f64,
    pub force_measured_n: f64,
    pub force_ref_n: f64,
    pub position: Vector3<f64>,
    pub position_ref: Vector3<f64>,
    pub rotation_error_deg: f64,
    pub command: [f64; 6],
    /// The controller's estimate of the contact stiffness, N/m (0: none yet).
    pub stiffness_estimate_n_per_m: f64,
    /// Truth: the plant's contact stiffness along the probe axis, N/m (NaN on drivers).
    pub contact_stiffness_true_n_per_m: f64,
}

pub use crate::service::ErrorFigures;

/// What a board run measured.
#[derive(Debug, Clone)]
pub struct BoardOutcome {
    pub rows: Vec<BoardRow>,
    /// True (plant) contact force against the reference, after the first 0.5 s, N.
    pub force_true: ErrorFigures,
    /// Sensor force (zeroed, weight-compensated) against the reference, after the first 0.5 s, N.
    pub force_measured: ErrorFigures,
    /// Probe position against its reference in the board plane, mm.
    pub position_mm: ErrorFigures,
    /// Largest angle between the probe and `R_d`, degrees.
    pub orientation_max_deg: f64,
    pub qp_failures: u64,
    pub faults: Vec<Fault>,
    pub stats: LoopStats,
    /// Whether the stroke ran to its end.
    pub completed: bool,
    /// The controller's estimate of the board's stiffness over the stroke against the plant's.
    pub stiffness: super::tissue::StiffnessFigures,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Zero,
    Approach,
    Settle {
        t0: f64,
        f0: f64,
        contact: Vector3<f64>,
    },
    Stroke {
        t0: f64,
        contact: Vector3<f64>,
    },
    Done,
}

const ZERO_S: f64 = 0.3;
const APPROACH_SPEED: f64 = 0.01;
const TOUCH_N: f64 = 1.0;
const RAMP_S: f64 = 0.5;
const SETTLE_S: f64 = 1.0;
/// The reference accelerates over this time before the stroke starts, reaching full speed at t = 0.
const PREROLL_S: f64 = 0.3;
const APPROACH_TIMEOUT_S: f64 = 5.0;

struct BoardCycle {
    controller: Controller,
    setup: BoardSetup,
    r_d: Matrix3<f64>,
    start_pose: Isometry3<f64>,
    io: HardwareIo,
    phase: Phase,
    rows: Vec<BoardRow>,
    faults: Vec<Fault>,
    qp_failures: u64,
    completed: bool,
    last: Option<TickReport>,
    approach_t0: f64,
    fault_t: Option<f64>,
}

impl BoardCycle {
    fn reference(&mut self, t: f64) -> Reference {
        let dir = Vector3::z();
        let mut r = Reference::hold(&self.start_pose);
        r.rotation = self.r_d;
        match self.phase {
            Phase::Zero => {
                r.zero_sensor = true;
            }
            Phase::Approach => {
                r.normal = NormalReference::Velocity {
                    speed_m_per_s: APPROACH_SPEED,
                };
            }
            Phase::Settle { t0, f0, contact } => {
                let (f_target, _) = self.setup.profile.at(0.0);
                let s = ((t - t0) / RAMP_S).clamp(0.0, 1.0);
                let blend = s * s * (3.0 - 2.0 * s);
                let rate = if s < 1.0 {
                    (f_target - f0) * 6.0 * s * (1.0 - s) / RAMP_S
                } else {
                    0.0
                };
                r.normal = NormalReference::Force {
                    force_n: f0 + (f_target - f0) * blend,
                    rate_n_per_s: rate,
                };
                r.position = contact;
                // Pre-roll: during the last PREROLL_S of settling, accelerate so that the reference
                // passes the contact point at full speed when the stroke starts.
                let tau = t - (t0 + SETTLE_S - PREROLL_S);
                if tau > 0.0 {
                    let (s, v, a) = preroll(tau, self.setup.stroke_speed_m_per_s);
                    r.position = contact + dir * s;
                    r.velocity = dir * v;
                    r.acceleration = dir * a;
                }
            }
            Phase::Stroke { t0, contact } => {
                let ts = t - t0;
                let v = self.setup.stroke_speed_m_per_s;
                let (pre, _, _) = preroll(PREROLL_S, v);
                r.position = contact + dir * (pre + v * ts);
                r.velocity = dir * v;
                let (f, rate) = self.setup.profile.at(ts);
                r.normal = NormalReference::Force {
                    force_n: f,
                    rate_n_per_s: rate,
                };
            }
            Phase::Done => {}
        }
        r
    }
}

/// Position, speed and acceleration after `tau` s of a smooth (cubic-in-velocity) acceleration that
/// reaches speed `v` at `PREROLL_S`.
fn preroll(tau: f64, v: f64) -> (f64, f64, f64) {
    let t = PREROLL_S;
    let s = (tau / t).clamp(0.0, 1.0);
    let vel = v * s * s * (3.0 - 2.0 * s);
    let acc = v * 6.0 * s * (1.0 - s) / t;
    let pos = v * t * (s * s * s - 0.5 * s * s * s * s);
    (pos, vel, acc)
}

impl<H: Hardware + ?Sized> Cycle<H> for BoardCycle {
    fn read(&mut self, t: f64, hw: &mut H) {
        self.io.read(t, hw);
    }

    fn update(&mut self, t: f64) -> Flow {
        if let Some(f) = self.io.take_fault() {
            let f = self.controller.enter_safe_state(t, f);
            push_bounded(&mut self.faults, f);
        }
        // Phase transitions.
        match self.phase {
            Phase::Zero if t >= ZERO_S => {
                self.phase = Phase::Approach;
                self.approach_t0 = t;
            }
            Phase::Approach => {
                let touching = self.last.is_some_and(|l| l.measured_force_n > TOUCH_N);
                if touching {
                    let p = self.last.map_or(self.start_pose.translation.vector, |l| {
                        l.probe_pose.translation.vector
                    });
                    let f0 = self.last.map_or(0.0, |l| l.measured_force_n);
                    self.phase = Phase::Settle {
                        t0: t,
                        f0,
                        contact: p,
                    };
                } else if t - self.approach_t0 > APPROACH_TIMEOUT_S {
                    return Flow::Stop;
                }
            }
            Phase::Settle { t0, contact, .. } if t - t0 >= SETTLE_S => {
                self.phase = Phase::Stroke { t0: t, contact };
            }
            Phase::Stroke { t0, .. } if t - t0 > self.setup.duration_s + 1e-9 => {
                self.phase = Phase::Done;
                self.completed = true;
                return Flow::Stop;
            }
            _ => {}
        }
        let reference = self.reference(t);
        let report = self.controller.tick(
            t,
            &self.io.arm,
            &self.io.ft,
            &reference,
            &mut self.io.command,
        );
        if let Some(f) = report.fault {
            if matches!(f, Fault::QpFailed { .. } | Fault::QpNonFiniteData) {
                self.qp_failures += 1;
            }
            push_bounded(&mut self.faults, f);
        }
        self.last = Some(report);
        if let Phase::Stroke { t0, .. } = self.phase {
            if self.rows.len() < self.rows.capacity() {
                let mut cmd = [0.0; 6];
                match self.io.command {
                    ArmCommand::Torque { tau, .. } => cmd.copy_from_slice(&tau[..6]),
                    ArmCommand::Servo { q, .. } => cmd.copy_from_slice(&q[..6]),
                    ArmCommand::Hold => {}
                }
                let f_ref = match reference.normal {
                    NormalReference::Force { force_n, .. } => force_n,
                    NormalReference::Velocity { .. } => 0.0,
                };
                // The plant's truth where there is one (the simulator); on drivers the pose is the
                // model's at the measured joints and there is no true force.
                let (pose, force_true) = match self.io.truth {
                    Some(truth) => (truth.probe_pose, truth.contact_normal_force),
                    None => (report.probe_pose, f64::NAN),
                };
                let r_true = pose.rotation.to_rotation_matrix().into_inner();
                self.rows.push(BoardRow {
                    t: t - t0,
                    force_true_n: force_true,
                    force_measured_n: report.measured_force_n,
                    force_ref_n: f_ref,
                    position: pose.translation.vector,
                    position_ref: reference.position,
                    rotation_error_deg: so3::angle_between(&r_true, &self.r_d).to_degrees(),
                    command: cmd,
                    stiffness_estimate_n_per_m: report.stiffness_estimate_n_per_m,
                    contact_stiffness_true_n_per_m: self
                        .io
                        .truth
                        .map_or(f64::NAN, |tr| tr.contact_stiffness_n_per_m),
                });
            }
        }
        // A run that faulted ends once the safe state has backed the probe off.
        if report.mode == crate::controller::Mode::Safe
            && safe_state_done(&self.controller, t, &mut self.fault_t)
        {
            return Flow::Stop;
        }
        Flow::Continue
    }

    fn write(&mut self, t: f64, hw: &mut H) {
        self.io.write(t, hw);
    }
}

/// Why a board run could not start.
#[derive(Debug, thiserror::Error)]
pub enum BoardError {
    #[error("{0}")]
    Setup(String),
}

/// Runs the board experiment on the embedded simulator.
pub fn run(model: &RobotModel, setup: BoardSetup) -> Result<BoardOutcome, BoardError> {
    let probe = model
        .frame_id(&setup.controller.probe_frame)
        .ok_or_else(|| BoardError::Setup(format!("no frame '{}'", setup.controller.probe_frame)))?;
    let start_pose = start_pose(&setup);
    // A seed with the elbow up and the wrist pointing forward.
    let seed = [0.0, -0.3, -1.2, 0.0, 1.5, 0.0];
    let q0 = crate::ik::solve(model, probe, &start_pose, &seed[..model.nv()])
        .map_err(|e| BoardError::Setup(format!("start pose unreachable: {e}")))?;
    // The whole stroke must be reachable too.
    let end = Isometry3::from_parts(
        Translation3::from(Vector3::new(
            setup.board_x_m,
            0.0,
            setup.start_z_m + setup.stroke_speed_m_per_s * setup.duration_s,
        )),
        start_pose.rotation,
    );
    crate::ik::solve(model, probe, &end, &q0)
        .map_err(|e| BoardError::Setup(format!("stroke end unreachable: {e}")))?;

    let board = FlatBoard::new(
        Vector3::new(setup.board_x_m, 0.0, 0.0),
        -Vector3::x(),
        ContactMaterial {
            stiffness_n_per_m: setup.board_stiffness_n_per_m,
            ..ContactMaterial::rigid_board()
        },
    )
    .ok_or_else(|| BoardError::Setup("bad board".into()))?;
    let sim = Simulator::new(
        model,
        &setup.sim,
        Box::new(board),
        &q0,
        setup.actuation,
        setup.seed,
    )
    .map_err(|e| BoardError::Setup(e.to_string()))?;
    run_on(model, setup, sim, &q0, start_pose)
}

/// The start pose of the board run: 5 mm in front of the board, one pre-roll distance below the
/// stroke start, probe perpendicular (the paper's `R_d`). An emulated or real arm must be there.
pub fn start_pose(setup: &BoardSetup) -> Isometry3<f64> {
    let (pre, _, _) = preroll(PREROLL_S, setup.stroke_speed_m_per_s);
    let start = Vector3::new(setup.board_x_m - 0.005, 0.0, setup.start_z_m - pre);
    Isometry3::from_parts(
        Translation3::from(start),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(paper_rotation())),
    )
}

/// Runs the board experiment through any hardware: drivers to a real or emulated arm and sensor.
/// The arm must already hold the probe at [`start_pose`]: the run checks the measured joints put
/// it within 5 mm and 2° of it before anything moves. Without the simulator's truth the
/// true-force figures are NaN and positions are the model's at the measured joints.
pub fn run_with_hardware<H: Hardware + 'static>(
    model: &RobotModel,
    setup: BoardSetup,
    mut hw: H,
) -> Result<BoardOutcome, BoardError> {
    let probe = model
        .frame_id(&setup.controller.probe_frame)
        .ok_or_else(|| BoardError::Setup(format!("no frame '{}'", setup.controller.probe_frame)))?;
    hw.arm()
        .activate(setup.actuation)
        .map_err(|e| BoardError::Setup(format!("cannot activate the arm: {e}")))?;
    let mut state = crate::hardware::ArmState::new(model.nv());
    let status = hw.arm().read(0.0, &mut state);
    if status.is_fault() {
        return Err(BoardError::Setup(format!(
            "the arm's first read failed: {status:?}"
        )));
    }
    let q0 = state.q().to_vec();
    let mut data = crate::model::ModelData::new(model);
    model.forward_kinematics(&mut data, &q0);
    let pose = model.frame_pose(&data, probe);
    let want = start_pose(&setup);
    let dp = (pose.translation.vector - want.translation.vector).norm();
    let da = (pose.rotation.inverse() * want.rotation).angle();
    if dp > 0.005 || da > 2f64.to_radians() {
        return Err(BoardError::Setup(format!(
            "the arm is {:.1} mm and {:.1}° from the board start pose; move it there first",
            dp * 1000.0,
            da.to_degrees()
        )));
    }
    // No plant here: the board's true stiffness is not known.
    let mut out = run_on(model, setup, hw, &q0, want)?;
    out.stiffness = super::tissue::StiffnessFigures::of(
        out.rows
            .iter()
            .map(|r| (r.stiffness_estimate_n_per_m, f64::NAN, f64::NAN)),
    );
    Ok(out)
}

fn run_on<H: Hardware + 'static>(
    model: &RobotModel,
    setup: BoardSetup,
    hw: H,
    q0: &[f64],
    start_pose: Isometry3<f64>,
) -> Result<BoardOutcome, BoardError> {
    let r_d = paper_rotation();
    let mut controller =
        Controller::new(model.clone(), setup.controller.clone(), setup.actuation, q0)
            .map_err(|e| BoardError::Setup(e.to_string()))?;
    controller.set_posture(q0);
    let period = setup.actuation.period_s();
    let stroke_ticks = (setup.duration_s / period).ceil() as usize + 2;
    let cycle = BoardCycle {
        controller,
        r_d,
        start_pose,
        io: HardwareIo::new(model.nv()),
        phase: Phase::Zero,
        rows: Vec::with_capacity(stroke_ticks),
        faults: Vec::with_capacity(64),
        qp_failures: 0,
        completed: false,
        last: None,
        approach_t0: 0.0,
        fault_t: None,
        setup: setup.clone(),
    };
    let total_s = ZERO_S + APPROACH_TIMEOUT_S + SETTLE_S + setup.duration_s + 1.0;
    let max_ticks = (total_s / period).ceil() as u64;
    let handle = rt::spawn(period, setup.speed, max_ticks, setup.rt_priority, hw, cycle)
        .map_err(|e| BoardError::Setup(format!("cannot start the real-time thread: {e}")))?;
    let (stats, _hw, cycle) = handle
        .join()
        .map_err(|_| BoardError::Setup("the real-time thread panicked".into()))?;
    let rows = cycle.rows;
    let normal = r_d.column(2).into_owned();
    let after = |r: &&BoardRow| r.t >= 0.5;
    let force_true = ErrorFigures::of(
        rows.iter()
            .filter(after)
            .map(|r| r.force_true_n - r.force_ref_n),
    );
    let force_measured = ErrorFigures::of(
        rows.iter()
            .filter(after)
            .map(|r| r.force_measured_n - r.force_ref_n),
    );
    let position_mm = ErrorFigures::of(rows.iter().map(|r| {
        let e = r.position - r.position_ref;
        (e - normal * normal.dot(&e)).norm() * 1000.0
    }));
    let orientation_max_deg = rows
        .iter()
        .map(|r| r.rotation_error_deg)
        .fold(0.0, f64::max);
    let k_true = setup.board_stiffness_n_per_m;
    let stiffness = super::tissue::StiffnessFigures::of(rows.iter().map(|r| {
        (
            r.stiffness_estimate_n_per_m,
            r.contact_stiffness_true_n_per_m,
            k_true,
        )
    }));
    Ok(BoardOutcome {
        stiffness,
        force_true,
        force_measured,
        position_mm,
        orientation_max_deg,
        qp_failures: cycle.qp_failures,
        faults: cycle.faults,
        completed: cycle.completed,
        stats,
        rows,
    })
}
