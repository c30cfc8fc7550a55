//! The parts of a demonstration that any loop running one needs (issue #4, METHOD.md "Impedance
//! from demonstrations"): the simulated expert's hand ([`SimulatedExpert`], [`HandConfig`]) and
//! the [`Recorder`] of the probe pose and the sensed force. The service's demonstration task and
//! the `demonstrate` experiment both build on them; this module uses neither.
//!
//! The arm is in manual mode, as an xArm in mode 2: the plant compensates gravity (and part of the
//! joint friction) and nothing else, so whatever moves the probe is the hand. The simulated expert's
//! hand holds the probe like a person does — a stiff but compliant grip: a spring-damper in the
//! plane of the back toward where the expert means the probe to be, a push into the back with the
//! force the expert means to press with, and a rotational spring-damper toward the orientation the
//! expert means to hold. What the expert means varies as a person's would, smoothly along the back:
//! the intended lateral position, tilt and force wander about the spinous-process line (which the
//! expert sees in the image) with a spread that is wider over the bony thoracic region and tighter
//! over the thick soft tissue of the lumbar region (both configurable), and the pace is uneven.
//!
//! The hand holds the handle on the flange, above the FT300, so the sensor measures the contact.
//! What is recorded every `sample_period_s`, as a real demonstration would be: the probe pose from
//! the model's forward kinematics at the measured joints, and the sensed force (the FT300 zeroed in
//! the air before the demonstration, rotated into the base frame).

use crate::bounds::OutOfRange;
use crate::hardware::{ArmState, CycleStatus, Hardware, Truth, WrenchSample};
use crate::lfd::demo::Demonstration;
use crate::model::{ModelData, RobotModel};
use crate::phantom::{Phantom, ProbePlacement};
use crate::rng::Rng;
use nalgebra::{Matrix3, UnitQuaternion, Vector3, Vector6};

/// The simulated expert and their hand.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HandConfig {
    /// Mean pace up the spine, m/s.
    pub speed_m_per_s: f64,
    /// Relative unevenness of the pace, (0, 0.5).
    pub pace_jitter: f64,
    /// Length of the stroke from L5 up the spine, m (`0`: to T1).
    pub length_m: f64,
    /// Mean pressing force, N (`0`: the phantom's BMI setpoint).
    pub force_n: f64,
    /// Spread of the pressing force, N.
    pub force_spread_n: f64,
    /// Spread of the intended lateral position about the line over bony and over soft regions, m.
    pub spread_bony_m: f64,
    pub spread_soft_m: f64,
    /// Spread of the intended tilt over bony and soft regions, rad.
    pub tilt_bony_rad: f64,
    pub tilt_soft_rad: f64,
    /// The grip: translational stiffness and damping in the plane of the back, N/m and N·s/m;
    /// damping along the push, N·s/m; rotational stiffness and damping, N·m/rad and N·m·s/rad.
    pub grip_stiffness_n_per_m: f64,
    pub grip_damping_n_s_per_m: f64,
    pub push_damping_n_s_per_m: f64,
    pub grip_rot_stiffness_nm_per_rad: f64,
    pub grip_rot_damping_nm_s_per_rad: f64,
    /// Recording period, s (the paper: 0.05).
    pub sample_period_s: f64,
}

impl Default for HandConfig {
    fn default() -> Self {
        Self {
            speed_m_per_s: 0.01,
            pace_jitter: 0.15,
            length_m: 0.0,
            force_n: 0.0,
            force_spread_n: 0.8,
            spread_bony_m: 0.004,
            spread_soft_m: 0.001,
            tilt_bony_rad: 0.05,
            tilt_soft_rad: 0.012,
            grip_stiffness_n_per_m: 600.0,
            grip_damping_n_s_per_m: 80.0,
            push_damping_n_s_per_m: 40.0,
            grip_rot_stiffness_nm_per_rad: 6.0,
            grip_rot_damping_nm_s_per_rad: 0.6,
            sample_period_s: 0.05,
        }
    }
}

/// Why a simulated expert or a recorder could not be set up.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DemonstrationError {
    /// A value of the hand's configuration is out of its range.
    #[error(transparent)]
    Hand(#[from] OutOfRange),
    #[error("hand.length_m: {length_m} m is longer than the phantom's {spine_m} m spine")]
    LongerThanSpine { length_m: f64, spine_m: f64 },
    #[error("the model has no '{0}' frame")]
    NoFrame(&'static str),
}

/// The arm's first failed read while recording: when, and what the read returned.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("the arm's read failed at {t_s:.3} s: {status:?}")]
pub struct ReadFailed {
    pub t_s: f64,
    pub status: CycleStatus,
}

impl HandConfig {
    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), OutOfRange> {
        let range =
            |f: &'static str, x: f64, lo: f64, hi: f64| OutOfRange::check("hand", f, x, lo, hi);
        range("speed_m_per_s", self.speed_m_per_s, 0.001, 0.05)?;
        range("pace_jitter", self.pace_jitter, 0.0, 0.5)?;
        range("length_m", self.length_m, 0.0, 1.0)?;
        range("force_n", self.force_n, 0.0, 20.0)?;
        range("force_spread_n", self.force_spread_n, 0.0, 5.0)?;
        range("spread_bony_m", self.spread_bony_m, 0.0, 0.02)?;
        range("spread_soft_m", self.spread_soft_m, 0.0, 0.02)?;
        range("tilt_bony_rad", self.tilt_bony_rad, 0.0, 0.3)?;
        range("tilt_soft_rad", self.tilt_soft_rad, 0.0, 0.3)?;
        range(
            "grip_stiffness_n_per_m",
            self.grip_stiffness_n_per_m,
            10.0,
            1e4,
        )?;
        range(
            "grip_damping_n_s_per_m",
            self.grip_damping_n_s_per_m,
            1.0,
            1e3,
        )?;
        range(
            "push_damping_n_s_per_m",
            self.push_damping_n_s_per_m,
            0.0,
            1e3,
        )?;
        range(
            "grip_rot_stiffness_nm_per_rad",
            self.grip_rot_stiffness_nm_per_rad,
            0.1,
            100.0,
        )?;
        range(
            "grip_rot_damping_nm_s_per_rad",
            self.grip_rot_damping_nm_s_per_rad,
            0.01,
            10.0,
        )?;
        range("sample_period_s", self.sample_period_s, 0.004, 1.0)
    }
}

/// A smooth random function of height along the spine with unit spread: a sum of sinusoids with
/// wavelengths of 4–15 cm and random phases.
#[derive(Debug, Clone, Copy)]
struct Wander {
    waves: [(f64, f64, f64); 4],
}

impl Wander {
    fn new(rng: &mut Rng) -> Self {
        let mut waves = [(0.0, 0.0, 0.0); 4];
        for w in &mut waves {
            let wavelength = 0.04 + 0.11 * rng.uniform();
            *w = (
                std::f64::consts::TAU / wavelength,
                std::f64::consts::TAU * rng.uniform(),
                0.5 + rng.uniform(),
            );
        }
        // Unit root-mean-square: the sinusoids' mean squares add.
        let norm = (waves.iter().map(|w| w.2 * w.2 / 2.0).sum::<f64>()).sqrt();
        for w in &mut waves {
            w.2 /= norm;
        }
        Self { waves }
    }

    fn at(&self, s: f64) -> f64 {
        self.waves
            .iter()
            .map(|(k, p, a)| a * (k * s + p).sin())
            .sum()
    }
}

/// What the demonstrations did, besides their records.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoSummary {
    /// Per demonstration: duration, s; samples; the true normal force's mean and spread, N; the
    /// largest lateral distance of the probe from the true line, m.
    pub duration_s: f64,
    pub samples: usize,
    pub force_mean_n: f64,
    pub force_std_n: f64,
    pub lateral_max_m: f64,
}

/// The first part of a demonstration, with the probe in the air and nobody touching it: the
/// sensor is zeroed on it, s.
pub const ZERO_S: f64 = 0.3;
const PRESS_S: f64 = 1.5;

/// Where a demonstration starts: the probe 5 mm above the skin over L5, facing the back.
pub fn start_pose(phantom: &Phantom) -> nalgebra::Isometry3<f64> {
    phantom.probe_pose(&ProbePlacement {
        press_m: -0.005,
        ..Default::default()
    })
}

/// What the simulated expert's hand does at one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HandStep {
    /// The wrench the hand applies at the probe (world-aligned `[force; torque]`).
    Wrench(Vector6<f64>),
    /// The expert has reached the end of the stroke.
    Done,
}

/// One demonstration by the simulated expert: what they mean to do along the back (drawn from a
/// seed) and their hand's grip, from the probe's true pose (the person sees and feels where the
/// probe is). Time `t` is from the start of the demonstration: still for [`ZERO_S`] (the sensor
/// is zeroed), pressing for 1.5 s, then up the spine until `length_m`. Never allocates.
#[derive(Clone)]
pub struct SimulatedExpert {
    hand: HandConfig,
    phantom: Phantom,
    length: f64,
    spine: f64,
    force_n: f64,
    nominal: UnitQuaternion<f64>,
    lat: Wander,
    tilt_x: Wander,
    tilt_y: Wander,
    push: Wander,
    pace: Wander,
    last: Option<(Vector3<f64>, UnitQuaternion<f64>)>,
    v: Vector3<f64>,
    w: Vector3<f64>,
    s_target: f64,
    f_sum: f64,
    f_sq: f64,
    f_n: usize,
    lat_max: f64,
}

impl SimulatedExpert {
    /// The expert of one demonstration on `phantom`, their wandering drawn from `seed`.
    pub fn new(
        phantom: &Phantom,
        hand: &HandConfig,
        seed: u64,
    ) -> Result<Self, DemonstrationError> {
        hand.validate()?;
        let spine = phantom.spine_length_m();
        let length = if hand.length_m > 0.0 {
            hand.length_m
        } else {
            spine
        };
        if length > spine + 1e-9 {
            return Err(DemonstrationError::LongerThanSpine {
                length_m: length,
                spine_m: spine,
            });
        }
        let force_n = if hand.force_n > 0.0 {
            hand.force_n
        } else {
            // A simulated person presses as the default BMI policy says.
            crate::guidance::ForcePolicy::default().force_for_bmi(phantom.bmi())
        };
        let nominal: UnitQuaternion<f64> =
            nalgebra::Rotation3::from_matrix_unchecked(phantom.nominal_rotation()).into();
        let mut rng = Rng::new(seed);
        Ok(Self {
            hand: *hand,
            phantom: phantom.clone(),
            length,
            spine,
            force_n,
            nominal,
            lat: Wander::new(&mut rng),
            tilt_x: Wander::new(&mut rng),
            tilt_y: Wander::new(&mut rng),
            push: Wander::new(&mut rng),
            pace: Wander::new(&mut rng),
            last: None,
            v: Vector3::zeros(),
            w: Vector3::zeros(),
            s_target: 0.0,
            f_sum: 0.0,
            f_sq: 0.0,
            f_n: 0,
            lat_max: 0.0,
        })
    }

    /// The stroke's length, m.
    pub fn length_m(&self) -> f64 {
        self.length
    }

    /// Whether the expert is moving up the back at `t` (what a demonstration records).
    pub fn moving(t: f64) -> bool {
        t >= ZERO_S + PRESS_S
    }

    /// How long the demonstration may take at most, s (three times the mean pace, and margins).
    pub fn time_limit_s(&self) -> f64 {
        ZERO_S + PRESS_S + 3.0 * self.length / self.hand.speed_m_per_s + 10.0
    }

    /// How far up the spine the expert means the probe to be, m.
    pub fn s_target_m(&self) -> f64 {
        self.s_target
    }

    /// The hand's wrench at `t` (from the demonstration's start), `dt` after the last call, with
    /// the probe where `truth` says.
    pub fn step(&mut self, t: f64, dt: f64, truth: &Truth) -> HandStep {
        let (p, r) = self.feel_motion(dt, truth);
        let hand = &self.hand;
        let phantom = &self.phantom;
        let frame = *phantom.frame();
        if t < ZERO_S {
            // In the air, still: the recorder zeroes the sensor on this.
            return HandStep::Wrench(Vector6::zeros());
        }
        // Pace: uneven but never backwards.
        let pressing = t < ZERO_S + PRESS_S;
        let ramp = ((t - ZERO_S) / PRESS_S).clamp(0.0, 1.0);
        let ds = if pressing {
            0.0
        } else {
            hand.speed_m_per_s * (1.0 + hand.pace_jitter * self.pace.at(self.s_target)).max(0.2)
        };
        self.s_target += ds * dt;
        if self.s_target >= self.length {
            return HandStep::Done;
        }
        let s_target = self.s_target;
        // Bony (thoracic) from about a quarter of the way up: L5–L1 are the lowest five of 17.
        let b = {
            let x = ((s_target / self.spine - 5.0 / 17.0) / 0.08 + 0.5).clamp(0.0, 1.0);
            x * x * (3.0 - 2.0 * x)
        };
        let spread = hand.spread_soft_m + (hand.spread_bony_m - hand.spread_soft_m) * b;
        let tilt = hand.tilt_soft_rad + (hand.tilt_bony_rad - hand.tilt_soft_rad) * b;
        let line_r = phantom.lateral_offset_m(s_target);
        let local = frame.to_local(&p);
        let target = frame.to_world(line_r + spread * self.lat.at(s_target), s_target, local.z);
        let n = frame.out;
        let e = target - p;
        let e_t = e - n * n.dot(&e);
        let v_target = frame.up * ds;
        let dv = v_target - self.v;
        let dv_t = dv - n * n.dot(&dv);
        let force = (self.force_n + hand.force_spread_n * self.push.at(s_target)).max(1.0)
            * (ramp * ramp * (3.0 - 2.0 * ramp));
        let f = hand.grip_stiffness_n_per_m * e_t + hand.grip_damping_n_s_per_m * dv_t
            - n * force
            - n * (hand.push_damping_n_s_per_m * n.dot(&self.v));
        let r_target = self.nominal
            * UnitQuaternion::from_scaled_axis(Vector3::new(
                tilt * self.tilt_x.at(s_target),
                tilt * self.tilt_y.at(s_target),
                0.0,
            ));
        let e_r = (r_target * r.inverse()).scaled_axis();
        let tau =
            hand.grip_rot_stiffness_nm_per_rad * e_r - hand.grip_rot_damping_nm_s_per_rad * self.w;
        if !pressing {
            let tn = truth.contact_normal_force;
            self.f_sum += tn;
            self.f_sq += tn * tn;
            self.f_n += 1;
            self.lat_max = self
                .lat_max
                .max((local.x - phantom.lateral_offset_m(local.y)).abs());
        }
        HandStep::Wrench(Vector6::new(f.x, f.y, f.z, tau.x, tau.y, tau.z))
    }

    /// Once the stroke is over (or stopped): the hand lifts the probe off the back, `t` s after
    /// it began to, at 3 cm/s for 1 s, then holds it still; `None` after 1.5 s, when it lets go.
    /// The hand feels the probe's motion (filtered finite differences of where `truth` says it
    /// is); returns the probe's position and orientation.
    fn feel_motion(&mut self, dt: f64, truth: &Truth) -> (Vector3<f64>, UnitQuaternion<f64>) {
        let p = truth.probe_pose.translation.vector;
        let r = truth.probe_pose.rotation;
        if let Some((p0, r0)) = self.last {
            self.v = 0.8 * self.v + 0.2 * (p - p0) / dt;
            self.w = 0.8 * self.w + 0.2 * (r * r0.inverse()).scaled_axis() / dt;
        }
        self.last = Some((p, r));
        (p, r)
    }

    pub fn release(&mut self, t: f64, dt: f64, truth: &Truth) -> Option<Vector6<f64>> {
        if t >= 1.5 {
            return None;
        }
        self.feel_motion(dt, truth);
        let out = self.phantom.frame().out;
        let v_target = if t < 1.0 {
            out * 0.03
        } else {
            Vector3::zeros()
        };
        let f = self.hand.grip_damping_n_s_per_m * (v_target - self.v);
        let tau = -self.hand.grip_rot_damping_nm_s_per_rad * self.w;
        Some(Vector6::new(f.x, f.y, f.z, tau.x, tau.y, tau.z))
    }

    /// The figures of the demonstration so far, with its record.
    pub fn summary(&self, demo: &Demonstration) -> DemoSummary {
        let mean = self.f_sum / self.f_n.max(1) as f64;
        DemoSummary {
            duration_s: demo.t.last().copied().unwrap_or(0.0),
            samples: demo.len(),
            force_mean_n: mean,
            force_std_n: (self.f_sq / self.f_n.max(1) as f64 - mean * mean)
                .max(0.0)
                .sqrt(),
            lateral_max_m: self.lat_max,
        }
    }
}

/// What a demonstration records, from any arm and sensor: the probe pose by forward kinematics at
/// the measured joints and the sensed force, zeroed on the first [`ZERO_S`] (the probe in the air,
/// nobody touching it) and rotated into the base frame, every `period` s. Its buffers are reserved
/// for `capacity` samples, so recording allocates nothing.
pub struct Recorder {
    model: RobotModel,
    probe: crate::model::FrameId,
    sensor: crate::model::FrameId,
    data: ModelData,
    state: ArmState,
    sample: WrenchSample,
    bias: Vector6<f64>,
    bias_n: usize,
    period: f64,
    next: f64,
    t0: Option<f64>,
    demo: Demonstration,
    capacity: usize,
    /// The first failed read of the arm, if any.
    pub fault: Option<ReadFailed>,
}

impl Recorder {
    pub fn new(
        model: &RobotModel,
        period: f64,
        capacity: usize,
    ) -> Result<Self, DemonstrationError> {
        let frame = |n: &'static str| model.frame_id(n).ok_or(DemonstrationError::NoFrame(n));
        let mut demo = Demonstration::new("demo", true);
        demo.t.reserve(capacity);
        demo.position.reserve(capacity);
        demo.rotation.reserve(capacity);
        if let Some(f) = demo.force.as_mut() {
            f.reserve(capacity);
        }
        Ok(Self {
            probe: frame("probe")?,
            sensor: frame("ft_sensor")?,
            data: ModelData::new(model),
            state: ArmState::new(model.nv()),
            sample: WrenchSample::default(),
            bias: Vector6::zeros(),
            bias_n: 0,
            period,
            next: 0.0,
            t0: None,
            demo,
            capacity,
            fault: None,
            model: model.clone(),
        })
    }

    /// Reads the arm and the sensor at loop time `t`; zeroes the sensor while `t < ZERO_S`, and
    /// records a sample when one is due and `recording` (times from the first recorded sample).
    /// Returns false once the arm has faulted.
    pub fn step(&mut self, t: f64, hw: &mut (impl Hardware + ?Sized), recording: bool) -> bool {
        let status = hw.arm().read(t, &mut self.state);
        if status.is_fault() {
            self.fault.get_or_insert(ReadFailed { t_s: t, status });
            return false;
        }
        let _ = hw.sensor().read(t, &mut self.sample);
        self.take(t, recording);
        true
    }

    /// As [`step`](Self::step), with the arm and the sensor already read by the caller (the
    /// robot service's loop): `t` from the start of the demonstration.
    pub fn observe(&mut self, t: f64, state: &ArmState, sample: &WrenchSample, recording: bool) {
        self.state = *state;
        self.sample = *sample;
        self.take(t, recording);
    }

    /// Samples recorded so far.
    pub fn len(&self) -> usize {
        self.demo.len()
    }

    pub fn is_empty(&self) -> bool {
        self.demo.len() == 0
    }

    /// The newest sample's probe position (m) and sensed force (N, base frame), if any.
    pub fn last_sample(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let p = *self.demo.position.last()?;
        let f = self
            .demo
            .force
            .as_ref()
            .and_then(|f| f.last().copied())
            .unwrap_or_else(Vector3::zeros);
        Some((p, f))
    }

    fn take(&mut self, t: f64, recording: bool) {
        if t < ZERO_S {
            self.bias += self.sample.wrench;
            self.bias_n += 1;
            return;
        }
        if !recording || t + 1e-9 < self.next || self.demo.len() >= self.capacity {
            return;
        }
        self.next = t + self.period;
        let t0 = *self.t0.get_or_insert(t);
        self.model
            .forward_kinematics(&mut self.data, self.state.q());
        let pose = self.model.frame_pose(&self.data, self.probe);
        let rs: Matrix3<f64> = self
            .model
            .frame_pose(&self.data, self.sensor)
            .rotation
            .to_rotation_matrix()
            .into_inner();
        let bias = self.bias / self.bias_n.max(1) as f64;
        let sensed = rs * (self.sample.wrench - bias).fixed_rows::<3>(0);
        self.demo.push(
            t - t0,
            pose.translation.vector,
            pose.rotation.to_rotation_matrix().into_inner(),
            Some(sensed),
        );
    }

    pub fn into_demonstration(self, name: impl Into<String>) -> Demonstration {
        let mut d = self.demo;
        d.name = name.into();
        d
    }
}
