//! The servo compliance's A/B bench: the probe pressed on a breathing, swaying back, with a learned
//! impedance profile (its stiffness acting as the admittance of `controller/compliance.rs`) or
//! with the stiff configured gains (position control of the free directions), every other thing
//! equal (seed, motion, reference).
//!
//! The back is a soft-tissue cylinder (radius 0.2 m, a back's curvature across the spine) whose
//! axis runs along the sweep (base `+z`); the probe (x across, y along, z into it) presses 10 N on
//! its crest and slides 3 mm/s along it while the reference holds the nominal crest line and
//! normal (no guidance: the bench isolates the controller). The patient's motion moves the whole
//! surface through the simulator's surface-motion disturbance ([`Disturbance::SurfaceMove`], one
//! segment per tick to the next sample of the motion; the contact feels the surface's velocity,
//! so the skin drags the probe by friction):
//! - breathing along the normal, `A (1 − cos 2πt/T) / 2`, `A` = 4 mm, `T` = 4 s;
//! - sway across the spine, six sines log-spaced over 0.05–0.5 Hz with seeded phases, 2 mm rms.
//!
//! This motion is the bench's own, to not depend on the phantom's: it should be replaced by the
//! phantom's `[motion]` table when that lands.
//!
//! Measured from the simulator's truth over the stroke (after 2 s): the tangential force on the
//! skin (the contact force's part along the moving surface), the normal force's error, the tilt
//! (the probe axis against the moving surface's normal) and the lateral tracking (the probe
//! against the moving crest line), and the probe's departure from its commanded line.

use crate::controller::{Controller, ControllerConfig, Fault, NormalReference, Reference};
use crate::hardware::{Actuation, Disturbance, Hardware};
use crate::lfd::schedule::{GainSchedule, ScheduleInput};
use crate::model::RobotModel;
use crate::rng::Rng;
use crate::rt::{self, Cycle, Flow, Speed};
use crate::service::io::HardwareIo;
use crate::service::ErrorFigures;
use crate::sim::contact::{ContactMaterial, Surface, SurfaceQuery};
use crate::sim::{SimConfig, Simulator};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// The bench's patient motion (see the module's doc; to be replaced by the phantom's `[motion]`).
#[derive(Debug, Clone)]
pub struct BenchMotion {
    pub breathing_amplitude_m: f64,
    pub breathing_period_s: f64,
    /// Sway: `(frequency Hz, amplitude m, phase rad)`.
    pub sway: [(f64, f64, f64); 6],
}

impl BenchMotion {
    /// Breathing of `amplitude_m` at `period_s`, sway of `sway_rms_m` over 0.05–0.5 Hz, phases from
    /// `seed`.
    pub fn new(amplitude_m: f64, period_s: f64, sway_rms_m: f64, seed: u64) -> Self {
        let mut rng = Rng::new(seed ^ 0x5a11_7a5e);
        let n = 6;
        // Equal amplitudes: rms = a √(n/2).
        let a = sway_rms_m / (n as f64 / 2.0).sqrt();
        let mut sway = [(0.0, 0.0, 0.0); 6];
        for (i, s) in sway.iter_mut().enumerate() {
            let f = 0.05 * 10f64.powf(i as f64 / (n - 1) as f64);
            *s = (f, a, rng.uniform() * std::f64::consts::TAU);
        }
        Self {
            breathing_amplitude_m: amplitude_m,
            breathing_period_s: period_s,
            sway,
        }
    }

    /// The surface's shift at `t`: breathing toward the probe (base `−x`), sway across (base `y`).
    pub fn shift(&self, t: f64) -> Vector3<f64> {
        let w = std::f64::consts::TAU / self.breathing_period_s;
        let b = 0.5 * self.breathing_amplitude_m * (1.0 - (w * t).cos());
        let s: f64 = self
            .sway
            .iter()
            .map(|&(f, a, ph)| a * (std::f64::consts::TAU * f * t + ph).sin())
            .sum();
        Vector3::new(-b, s, 0.0)
    }
}

/// A cylinder of soft tissue, axis along base `z` through `(x_crest + R, 0)`: its crest, facing
/// base `−x`, is the plane `x = x_crest` near `y = 0`.
#[derive(Debug, Clone, Copy)]
pub struct Cylinder {
    pub x_crest_m: f64,
    pub radius_m: f64,
    pub material: ContactMaterial,
}

impl Cylinder {
    fn centre(&self) -> (f64, f64) {
        (self.x_crest_m + self.radius_m, 0.0)
    }

    /// The outward normal at the point of the (shifted by `shift`) surface nearest `p`.
    pub fn normal(&self, p: &Vector3<f64>, shift: &Vector3<f64>) -> Vector3<f64> {
        let (cx, cy) = self.centre();
        let d = Vector3::new(p.x - cx - shift.x, p.y - cy - shift.y, 0.0);
        let n = d.norm();
        if n > 1e-12 {
            d / n
        } else {
            -Vector3::x()
        }
    }
}

impl Surface for Cylinder {
    fn query(&self, p: &Vector3<f64>) -> SurfaceQuery {
        let (cx, cy) = self.centre();
        let d = Vector3::new(p.x - cx, p.y - cy, 0.0);
        let r = d.norm();
        SurfaceQuery {
            signed_distance_m: r - self.radius_m,
            normal: if r > 1e-12 { d / r } else { -Vector3::x() },
            material: self.material,
        }
    }
}

/// Settings of one arm of the bench.
#[derive(Debug, Clone)]
pub struct BenchSetup {
    /// `Some`: the learned profile's gains each tick (by progress along the stroke); `None`: the
    /// configured (stiff) gains.
    pub profile: Option<GainSchedule>,
    pub controller: ControllerConfig,
    pub sim: SimConfig,
    pub motion: BenchMotion,
    pub seed: u64,
    pub stroke_s: f64,
    pub speed_m_per_s: f64,
    pub force_n: f64,
}

impl BenchSetup {
    /// The default bench for `seed`: 4 mm / 4 s breathing, 2 mm rms sway, 40 s at 3 mm/s, 10 N.
    pub fn new(profile: Option<GainSchedule>, seed: u64) -> Self {
        let mut controller = ControllerConfig::default();
        // As the board run: the operator tells the controller what it presses on.
        controller.admittance.stiffness_estimate_n_per_m =
            ContactMaterial::soft_tissue().stiffness_n_per_m;
        Self {
            profile,
            controller,
            sim: SimConfig::default(),
            motion: BenchMotion::new(0.004, 4.0, 0.002, seed),
            seed,
            stroke_s: 40.0,
            speed_m_per_s: 0.003,
            force_n: 10.0,
        }
    }
}

/// One row of the stroke (truth where named).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BenchRow {
    pub t: f64,
    /// Truth: the contact force along the moving surface, N; its normal part's error, N.
    pub tangential_force_n: f64,
    pub force_error_n: f64,
    /// Truth: the probe axis against the moving surface's inward normal, degrees.
    pub tilt_deg: f64,
    /// Truth: the probe across the spine against the moving crest, and against its reference, m.
    pub lateral_m: f64,
    pub off_reference_m: f64,
    /// The sensed lateral force on the probe (probe x), N, and the commanded joints.
    pub sensed_lateral_n: f64,
    pub command: [f64; 6],
}

/// What one arm measured.
#[derive(Debug, Clone)]
pub struct BenchOutcome {
    pub rows: Vec<BenchRow>,
    pub tangential_force_n: ErrorFigures,
    pub force_error_n: ErrorFigures,
    pub tilt_deg: ErrorFigures,
    pub lateral_mm: ErrorFigures,
    pub off_reference_mm: ErrorFigures,
    pub faults: Vec<Fault>,
    pub completed: bool,
}

const ZERO_S: f64 = 0.3;
const APPROACH_S: f64 = 3.0;
const SETTLE_S: f64 = 2.0;
/// Rows before this time into the stroke are not measured (the settling of the motion's start).
const MEASURE_AFTER_S: f64 = 2.0;
/// The stroke starts 5 mm before the crest.
const START_GAP_M: f64 = 0.005;

fn bench_rotation() -> Matrix3<f64> {
    // Probe x = base y (across), y = base z (along), z = base x (into the back).
    Matrix3::new(0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
}

struct BenchCycle {
    controller: Controller,
    setup: BenchSetup,
    surface: Cylinder,
    start: Isometry3<f64>,
    io: HardwareIo,
    rows: Vec<BenchRow>,
    faults: Vec<Fault>,
    touch: Option<(f64, Vector3<f64>)>,
    completed: bool,
    last_force: f64,
    last_lateral: f64,
}

impl BenchCycle {
    fn reference(&self, t: f64) -> (Reference, Option<f64>) {
        let mut r = Reference::hold(&self.start);
        if t < ZERO_S {
            r.zero_sensor = true;
            return (r, None);
        }
        let Some((t_touch, p_touch)) = self.touch else {
            r.normal = NormalReference::Velocity {
                speed_m_per_s: 0.01,
            };
            return (r, None);
        };
        let ramp = ((t - t_touch) / 0.5).clamp(0.0, 1.0);
        r.normal = NormalReference::Force {
            force_n: 1.0 + (self.setup.force_n - 1.0) * ramp,
            rate_n_per_s: if ramp < 1.0 {
                (self.setup.force_n - 1.0) / 0.5
            } else {
                0.0
            },
        };
        r.position = p_touch;
        let ts = t - t_touch - SETTLE_S;
        if ts > 0.0 {
            let v = self.setup.speed_m_per_s;
            r.position += Vector3::z() * v * ts;
            r.velocity = Vector3::z() * v;
            return (r, Some(ts));
        }
        (r, None)
    }
}

impl<H: Hardware + ?Sized> Cycle<H> for BenchCycle {
    fn read(&mut self, t: f64, hw: &mut H) {
        // The patient's motion: to the next tick's place over one period.
        let h = self.setup.controller_period();
        let _ = hw.disturb(&Disturbance::SurfaceMove {
            shift: self.setup.motion.shift(t + h) - self.setup.motion.shift(t),
            duration_s: h,
        });
        self.io.read(t, hw);
    }

    fn update(&mut self, t: f64) -> Flow {
        if let Some(f) = self.io.take_fault() {
            let f = self.controller.enter_safe_state(t, f);
            crate::service::record::push_bounded(&mut self.faults, f);
        }
        if self.touch.is_none() && t > ZERO_S && self.last_force > 1.0 {
            let p = self.io.truth.map_or(self.start.translation.vector, |tr| {
                tr.probe_pose.translation.vector
            });
            // The reference's line is the nominal crest (the motion's mean is not known to it).
            self.touch = Some((t, Vector3::new(p.x, 0.0, p.z)));
        }
        if self.touch.is_none() && t > ZERO_S + APPROACH_S {
            return Flow::Stop;
        }
        let (mut reference, stroke_t) = self.reference(t);
        if let (Some(s), Some(ts)) = (&self.setup.profile, stroke_t) {
            let progress = ts / self.setup.stroke_s;
            reference.gains =
                Some(s.reference_gains(ScheduleInput::Progress(progress), &bench_rotation()));
        }
        let report = self.controller.tick(
            t,
            &self.io.arm,
            &self.io.ft,
            &reference,
            &mut self.io.command,
        );
        self.last_force = report.measured_force_n;
        if let Some(f) = report.fault {
            crate::service::record::push_bounded(&mut self.faults, f);
            return Flow::Stop;
        }
        self.last_lateral = self.controller.contact_wrench()[0];
        if let (Some(ts), Some(truth)) = (stroke_t, self.io.truth) {
            if ts > self.setup.stroke_s {
                self.completed = true;
                return Flow::Stop;
            }
            if ts >= MEASURE_AFTER_S && self.rows.len() < self.rows.capacity() {
                let shift = self.setup.motion.shift(t);
                let p = truth.probe_pose.translation.vector;
                let n = self.surface.normal(&p, &shift);
                let f = truth.contact_wrench.fixed_rows::<3>(0).into_owned();
                let f_n = f.dot(&n);
                let axis = truth.probe_pose.rotation * Vector3::z();
                let tilt = axis.dot(&-n).clamp(-1.0, 1.0).acos().to_degrees();
                let mut command = [0.0; 6];
                if let crate::hardware::ArmCommand::Servo { q, .. } = self.io.command {
                    command.copy_from_slice(&q[..6]);
                }
                self.rows.push(BenchRow {
                    t: ts,
                    tangential_force_n: (f - n * f_n).norm(),
                    force_error_n: truth.contact_normal_force - self.setup.force_n,
                    tilt_deg: tilt,
                    lateral_m: p.y - shift.y,
                    off_reference_m: p.y - reference.position.y,
                    sensed_lateral_n: self.last_lateral,
                    command,
                });
            }
        }
        Flow::Continue
    }

    fn write(&mut self, t: f64, hw: &mut H) {
        self.io.write(t, hw);
    }
}

impl BenchSetup {
    fn controller_period(&self) -> f64 {
        Actuation::Servo.period_s()
    }
}

/// Why the bench could not run.
#[derive(Debug, thiserror::Error)]
#[error("admittance bench: {0}")]
pub struct BenchError(pub String);

/// Runs one arm of the bench (servo actuation, simulated clock).
pub fn run(model: &RobotModel, setup: BenchSetup) -> Result<BenchOutcome, BenchError> {
    let probe = model
        .frame_id(&setup.controller.probe_frame)
        .ok_or_else(|| BenchError("no probe frame".into()))?;
    let surface = Cylinder {
        x_crest_m: 0.45,
        radius_m: 0.2,
        material: ContactMaterial::soft_tissue(),
    };
    let start = Isometry3::from_parts(
        Translation3::new(surface.x_crest_m - START_GAP_M, 0.0, 0.2),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(bench_rotation())),
    );
    let seed_q = [0.0, -0.3, -1.2, 0.0, 1.5, 0.0];
    let q0 = crate::ik::solve(model, probe, &start, &seed_q[..model.nv()])
        .map_err(|e| BenchError(format!("start pose unreachable: {e}")))?;
    let sim = Simulator::new(
        model,
        &setup.sim,
        Box::new(surface),
        &q0,
        Actuation::Servo,
        setup.seed,
    )
    .map_err(|e| BenchError(e.to_string()))?;
    let mut controller = Controller::new(
        model.clone(),
        setup.controller.clone(),
        Actuation::Servo,
        &q0,
    )
    .map_err(|e| BenchError(e.to_string()))?;
    controller.set_posture(&q0);
    let period = Actuation::Servo.period_s();
    let ticks = (setup.stroke_s / period).ceil() as usize + 2;
    let cycle = BenchCycle {
        controller,
        surface,
        start,
        io: HardwareIo::new(model.nv()),
        rows: Vec::with_capacity(ticks),
        faults: Vec::with_capacity(16),
        touch: None,
        completed: false,
        last_force: 0.0,
        last_lateral: 0.0,
        setup: setup.clone(),
    };
    let total = ZERO_S + APPROACH_S + SETTLE_S + setup.stroke_s + 1.0;
    let handle = rt::spawn(
        period,
        Speed::Max,
        (total / period).ceil() as u64,
        None,
        sim,
        cycle,
    )
    .map_err(|e| BenchError(format!("cannot start the loop: {e}")))?;
    let (_stats, _sim, cycle) = handle
        .join()
        .map_err(|_| BenchError("the loop panicked".into()))?;
    let rows = cycle.rows;
    let of = |f: fn(&BenchRow) -> f64| ErrorFigures::of(rows.iter().map(f));
    Ok(BenchOutcome {
        tangential_force_n: of(|r| r.tangential_force_n),
        force_error_n: of(|r| r.force_error_n),
        tilt_deg: of(|r| r.tilt_deg),
        lateral_mm: of(|r| r.lateral_m * 1e3),
        off_reference_mm: of(|r| r.off_reference_m * 1e3),
        faults: cycle.faults,
        completed: cycle.completed,
        rows,
    })
}
