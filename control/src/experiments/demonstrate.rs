//! Demonstrations by an expert's hand on the simulator (issue #4, METHOD.md "Impedance from
//! demonstrations").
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

//!
//! The hand and the recorder are [`crate::demonstration`]'s; this module runs them on the simulator
//! (or records from any arm and sensor) through its own loop.

pub use crate::demonstration::{
    start_pose, DemoSummary, DemonstrationError, HandConfig, HandStep, ReadFailed, Recorder,
    SimulatedExpert, ZERO_S,
};

/// The simulated hand's step, s (the loop's period in servo and manual actuation).
const DT: f64 = 0.004;

use crate::hardware::{Actuation, Hardware, HardwareError};
use crate::lfd::demo::Demonstration;
use crate::model::RobotModel;
use crate::phantom::Phantom;
use crate::rt::{self, Cycle, Flow, Speed};
use crate::sim::{SimConfig, Simulator};
/// Why demonstrations could not be recorded.
#[derive(Debug, thiserror::Error)]
pub enum DemonstrateError {
    /// The hand, the expert or the recorder could not be set up.
    #[error(transparent)]
    Setup(#[from] DemonstrationError),
    #[error("at least one demonstration")]
    NoDemonstrations,
    #[error("the model has no 'probe' frame")]
    NoProbeFrame,
    /// The phantom's back is out of the arm's reach.
    #[error(transparent)]
    Reach(crate::phantom::ReachError),
    #[error("start pose unreachable: {0}")]
    StartUnreachable(#[from] crate::ik::IkError),
    #[error(transparent)]
    Simulator(#[from] crate::sim::SimError),
    #[error("the simulator has no truth")]
    NoTruth,
    #[error("demonstration {demo} did not reach its length in {limit_s:.0} s")]
    TooLong { demo: usize, limit_s: f64 },
    #[error("demonstration {demo}: {fault}")]
    ReadFailed { demo: usize, fault: ReadFailed },
    #[error("duration {0} s is outside (0, 600] s")]
    Duration(f64),
    #[error("sample period {0} s is outside [0.004, 1] s")]
    SamplePeriod(f64),
    #[error("cannot switch the arm to manual mode: {0}")]
    Manual(HardwareError),
    #[error("cannot start the recording thread: {0}")]
    Thread(std::io::Error),
    #[error("the recording thread panicked")]
    Panicked,
    /// The arm's read failed while recording on the hardware.
    #[error(transparent)]
    Read(ReadFailed),
}

/// Records `count` demonstrations of `hand` on `phantom`, demonstration `i` from seed `seed + i`.
pub fn run(
    model: &RobotModel,
    phantom: &Phantom,
    sim_cfg: &SimConfig,
    hand: &HandConfig,
    count: usize,
    seed: u64,
) -> Result<(Vec<Demonstration>, Vec<DemoSummary>), DemonstrateError> {
    hand.validate().map_err(DemonstrationError::Hand)?;
    if count == 0 {
        return Err(DemonstrateError::NoDemonstrations);
    }
    let probe = model
        .frame_id("probe")
        .ok_or(DemonstrateError::NoProbeFrame)?;
    let reach = phantom
        .reach_report(model, probe)
        .map_err(DemonstrateError::Reach)?;
    // Checks the length against the spine before anything runs.
    SimulatedExpert::new(phantom, hand, seed)?;
    let start = start_pose(phantom);
    let seed_q = reach
        .q
        .first()
        .cloned()
        .unwrap_or_else(|| vec![0.0; model.nv()]);
    let q0 = crate::ik::solve(model, probe, &start, &seed_q)?;
    let mut demos = Vec::with_capacity(count);
    let mut summaries = Vec::with_capacity(count);
    for i in 0..count {
        let mut expert = SimulatedExpert::new(phantom, hand, seed.wrapping_add(i as u64))?;
        let mut sim = Simulator::new(
            model,
            sim_cfg,
            Box::new(phantom.surface().clone()),
            &q0,
            Actuation::Manual,
            seed.wrapping_add(1000 + i as u64),
        )?;
        // The expert guides the arm by the handle on the flange, above the sensor, which then
        // measures the contact alone (holding the probe itself, the sensor would see the hand's
        // push and the skin's reaction cancel).
        sim.set_hand_above_sensor(true);
        let limit_s = expert.time_limit_s();
        let mut recorder = Recorder::new(
            model,
            hand.sample_period_s,
            (limit_s / hand.sample_period_s) as usize + 8,
        )?;
        let mut k = 0u64;
        loop {
            let t = k as f64 * DT;
            k += 1;
            if t > limit_s {
                return Err(DemonstrateError::TooLong {
                    demo: i + 1,
                    limit_s,
                });
            }
            if !recorder.step(t, &mut sim, SimulatedExpert::moving(t)) {
                if let Some(fault) = recorder.fault.take() {
                    return Err(DemonstrateError::ReadFailed { demo: i + 1, fault });
                }
            }
            let truth = sim.truth().ok_or(DemonstrateError::NoTruth)?;
            match expert.step(t, DT, &truth) {
                HandStep::Wrench(w) => sim.set_hand_wrench(w),
                HandStep::Done => break,
            }
        }
        let demo = recorder.into_demonstration(format!("demo_{}", i + 1));
        summaries.push(expert.summary(&demo));
        demos.push(demo);
    }
    Ok((demos, summaries))
}

struct RecordCycle {
    recorder: Recorder,
}

impl<H: Hardware + ?Sized> Cycle<H> for RecordCycle {
    fn read(&mut self, t: f64, hw: &mut H) {
        self.recorder.step(t, hw, true);
    }

    fn update(&mut self, _t: f64) -> Flow {
        if self.recorder.fault.is_some() {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }

    fn write(&mut self, _t: f64, _hw: &mut H) {}
}

/// A demonstration on a real (or emulated) arm through its drivers: the arm is switched to manual
/// mode (xArm mode 2: gravity compensated, moved by hand) and `duration_s` of the operator's
/// guiding is recorded on the wall clock. The first 0.3 s zero the sensor: the probe must be in
/// the air and nobody touching the arm when it starts.
pub fn record_with_hardware<H: Hardware + 'static>(
    model: &RobotModel,
    mut hw: H,
    duration_s: f64,
    sample_period_s: f64,
) -> Result<Demonstration, DemonstrateError> {
    if !(duration_s > 0.0 && duration_s <= 600.0) {
        return Err(DemonstrateError::Duration(duration_s));
    }
    if !(0.004..=1.0).contains(&sample_period_s) {
        return Err(DemonstrateError::SamplePeriod(sample_period_s));
    }
    hw.arm()
        .activate(Actuation::Manual)
        .map_err(DemonstrateError::Manual)?;
    let capacity = (duration_s / sample_period_s) as usize + 8;
    let cycle = RecordCycle {
        recorder: Recorder::new(model, sample_period_s, capacity)?,
    };
    let period = Actuation::Manual.period_s();
    let ticks = ((ZERO_S + duration_s) / period).ceil() as u64;
    let handle = rt::spawn(period, Speed::Realtime, ticks, None, hw, cycle)
        .map_err(DemonstrateError::Thread)?;
    let (_stats, mut hw, cycle) = handle.join().map_err(|_| DemonstrateError::Panicked)?;
    // Leave the arm holding where the operator left it.
    let _ = hw.arm().deactivate();
    if let Some(f) = cycle.recorder.fault {
        return Err(DemonstrateError::Read(f));
    }
    Ok(cycle.recorder.into_demonstration("demo"))
}
