//! The loop's side of the service ([`ServiceCycle`], run by [`crate::rt`] on `spinesweep-rt`):
//! every period it performs **read → supervise → reference → tick → record → publish → write**.
//!
//! Every line here runs on the real-time thread. It may: read and write the hardware through
//! [`HardwareIo`], call the controller, move boxed tasks in and out, append to records whose
//! capacity was reserved, and use channels only with `try_` (except at [`Speed::Max`], a simulated
//! clock, where it waits for the recorder and the imager so that batch runs lose nothing). It may
//! not allocate, free, lock, log or panic: what needs that is prepared on the caller's thread
//! ([`super::handle`]) and handed back to it.

use super::demo::DemoTask;
use super::fallback::Fallback;
use super::imaging::{Imaged, ToImager};
use super::io::{safe_state_done, HardwareIo};
use super::record::ScanEnd;
use super::supervisor::Supervisor;
use super::task::{ScanTask, Seen};
use super::telemetry::{fault_code, Activity, Sample, TelemetryRing};
use super::{Ack, Command, Internal, ABORT_CODE};
use crate::controller::{Controller, Fault, Mode, Reference, TickReport};
use crate::hardware::{ArmCommand, Hardware};
use crate::rt::{Cycle, Flow, Speed};
use crate::ultrasound::Frame;
use nalgebra::Isometry3;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The longest a cycle at a simulated clock waits for the telemetry recorder to catch up.
const PACE_LIMIT: Duration = Duration::from_secs(2);

pub(super) struct ServiceCycle {
    pub controller: Controller,
    pub io: HardwareIo,
    pub supervisor: Supervisor,
    /// Where the probe is held between scans.
    pub hold: Isometry3<f64>,
    pub task: Option<Box<ScanTask>>,
    /// The demonstration being recorded, and one that ended waiting for room in the event
    /// channel.
    pub demo: Option<Box<DemoTask>>,
    pub pending_demo: Option<Box<DemoTask>>,
    pub commands: Receiver<Command>,
    pub acks: SyncSender<Ack>,
    pub events: SyncSender<Internal>,
    /// A finished scan waiting for room in the event channel.
    pub pending_result: Option<Box<ScanTask>>,
    pub imager: SyncSender<ToImager>,
    pub imaged: Receiver<Imaged>,
    /// Where the buffer of a frame that cannot be published goes back (the pool has room for every
    /// buffer, so this never fails or allocates).
    pub frames_back: SyncSender<Frame>,
    pub ring: Arc<TelemetryRing>,
    pub recorder_progress: Arc<AtomicU64>,
    pub speed: Speed,
    pub seq: u64,
    pub dropped: u64,
    pub last_fault: u16,
    pub last_update_us: f64,
    pub last_tick: Option<TickReport>,
    /// The back-off after a panic, prepared with the loop ([`super::fallback`]).
    pub fallback: Box<Fallback>,
    /// Whether the loop is stopping or has panicked ([`super::ending`]).
    pub ending: Ending,
}

/// The loop's state of ending ([`super::ending`] acts on it).
#[derive(Debug, Default)]
pub(super) struct Ending {
    /// Loop time the loop was asked to stop (shutdown, or the command channel gone).
    pub stopping: Option<f64>,
    /// Between scans, the safe state the stop began (the probe pressed on something).
    pub idle_safe_t: Option<f64>,
    /// The cycle panicked: only the fallback runs from then on.
    pub panicked: bool,
    /// The fallback itself panicked: the arm is told to hold, nothing else runs.
    pub dead: bool,
}

/// Each step runs guarded: a panic in it is caught and the fallback takes over
/// ([`super::ending`]).
impl<H: Hardware + ?Sized> Cycle<H> for ServiceCycle {
    fn read(&mut self, t: f64, hw: &mut H) {
        self.guarded_read(t, hw);
    }

    fn update(&mut self, t: f64) -> Flow {
        self.guarded_update(t)
    }

    fn write(&mut self, t: f64, hw: &mut H) {
        self.guarded_write(t, hw);
    }

    fn overrun(&mut self, consecutive: u64) {
        self.supervisor.overrun(consecutive);
    }
}

impl ServiceCycle {
    pub(super) fn read_running<H: Hardware + ?Sized>(&mut self, t: f64, hw: &mut H) {
        self.pace();
        self.io.read(t, hw);
        self.io.watch(t);
        self.collect_frames(t);
        let seen = Seen::of(self.io.truth.as_ref(), self.last_tick.as_ref());
        if let Some(task) = self.task.as_mut() {
            task.acquire(t, seen, &self.imager, &mut self.dropped);
        }
    }

    pub(super) fn update_running(&mut self, t: f64) -> Flow {
        self.handle_command(t);
        self.flush_events();
        let pose = self.controller_pose();
        let fault = self.supervisor.check(
            t,
            &mut self.io,
            &mut self.controller,
            self.task.as_deref(),
            &pose,
        );
        if let Some(f) = fault {
            self.stop(t, f);
            if let Some(demo) = self.demo.as_mut() {
                // Without a scan the supervisor's faults are the hardware's.
                demo.fail(t, "a hardware fault");
            }
        }
        let measured = self.last_tick.map_or(0.0, |r| r.measured_force_n);
        let period_s = self.controller.period_s();
        let reference = match (self.task.as_mut(), self.demo.as_mut()) {
            (Some(task), _) => task.reference(t, &pose, measured, period_s),
            (None, Some(demo)) if demo.controlled() => demo.transit_reference(t, &pose),
            _ => Reference::hold(&self.hold),
        };
        if let Some(demo) = self.demo.as_mut().filter(|d| !d.controlled()) {
            // Manual mode: the arm is moved by hand, the controller commands nothing.
            demo.manual_update(t, &self.io);
            self.io.command = ArmCommand::Hold;
            let (pose, force) = (demo.pose, demo.force_n);
            self.publish_demo(t, &pose, force);
            return self.flow(t);
        }
        let report = self.tick(t, &reference);
        let done = self.record(t, &report, &reference);
        self.publish(t, &report);
        if done {
            let seen = Seen::of(self.io.truth.as_ref(), Some(&report));
            self.finish_scan(seen);
        }
        self.flow(t)
    }

    /// Whether the loop goes on: it ends only once asked to and once what it was doing has ended
    /// in the safe state.
    fn flow(&mut self, t: f64) -> Flow {
        if self.stop_complete(t) {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }

    pub(super) fn write_running<H: Hardware + ?Sized>(&mut self, t: f64, hw: &mut H) {
        if let Some(demo) = self.demo.as_mut() {
            if !demo.apply(hw) {
                demo.fail(t, "the arm refused manual mode, or has no simulated hand");
            }
        }
        self.io.write(t, hw);
        if self.demo.as_ref().is_some_and(|d| d.over()) {
            self.finish_demo();
        }
    }

    /// The one place the loop stops for a fault: the controller enters its safe state (force
    /// ramped to zero, probe backed off along its axis, hold) and the fault is recorded.
    pub(super) fn stop(&mut self, t: f64, f: Fault) {
        let f = self.controller.enter_safe_state(t, f);
        self.record_fault(t, f);
    }

    /// Every fault, whatever raised it (the supervisor, the controller, an abort), is recorded the
    /// same way: its code in telemetry, and in the running scan's record and end.
    fn record_fault(&mut self, t: f64, f: Fault) {
        self.last_fault = fault_code(&f);
        if let Some(task) = self.task.as_mut() {
            task.record_fault(t, f);
        }
    }

    /// The controller's tick on this cycle's readings, timed; its own fault is recorded.
    fn tick(&mut self, t: f64, reference: &Reference) -> TickReport {
        let u0 = std::time::Instant::now();
        let report = self.controller.tick(
            t,
            &self.io.arm,
            &self.io.ft,
            reference,
            &mut self.io.command,
        );
        self.last_update_us = u0.elapsed().as_secs_f64() * 1e6;
        self.last_tick = Some(report);
        if let Some(f) = report.fault {
            // The controller entered its safe state itself.
            self.record_fault(t, f);
        }
        report
    }

    /// The scan's records of this tick; returns whether the scan is over (it ended and the safe
    /// state or the lift has run its course).
    fn record(&mut self, t: f64, report: &TickReport, reference: &Reference) -> bool {
        let seen = Seen::of(self.io.truth.as_ref(), Some(report));
        let Some(task) = self.task.as_mut() else {
            return false;
        };
        task.last_moment = self.controller.contact_moment();
        task.note_force(seen.map_or(f64::NAN, |s| s.force_n));
        task.record_row(
            t,
            seen,
            report.measured_force_n,
            reference,
            report.stiffness_estimate_n_per_m,
            self.io
                .truth
                .map_or(f64::NAN, |tr| tr.contact_stiffness_n_per_m),
        );
        if report.mode == Mode::Safe {
            task.end.get_or_insert(ScanEnd::Aborted);
            safe_state_done(&self.controller, t, &mut task.fault_t)
        } else {
            // Completed or no contact, and the lift has run its course.
            task.end.is_some() && task.lift_over(t)
        }
    }

    /// At a simulated clock, waits for the recorder instead of overwriting what it has not read
    /// and for frame buffers instead of dropping frames. Never called in real time. The wait is
    /// bounded by the wall clock (2 s), not by a count of sleeps, which a loaded machine stretches
    /// past the callers' command timeouts.
    fn pace(&self) {
        if self.speed != Speed::Max {
            return;
        }
        let half = self.ring.len() / 2;
        let deadline = Instant::now() + PACE_LIMIT;
        loop {
            let read = self.recorder_progress.load(Ordering::Acquire);
            if read == u64::MAX
                || self.seq.saturating_sub(read) < half
                || Instant::now() >= deadline
            {
                break;
            }
            std::thread::sleep(Duration::from_micros(100));
        }
    }

    /// The caller's command, if one came; the channel gone begins the loop's end
    /// ([`Self::begin_stop`]).
    pub(super) fn next_command(&mut self, t: f64) -> Option<Command> {
        match self.commands.try_recv() {
            Ok(c) => Some(c),
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) => {
                self.begin_stop(t);
                None
            }
        }
    }

    /// The caller's command, if one came, applied at this cycle boundary and acknowledged. A
    /// shutdown, or the channel gone, begins the loop's end ([`Self::begin_stop`]).
    fn handle_command(&mut self, t: f64) {
        let Some(cmd) = self.next_command(t) else {
            return;
        };
        let ack = match cmd {
            Command::StartScan(task) => self.start_scan(t, task),
            Command::Abort(sent) => match self.task.as_mut() {
                Some(task) => {
                    // The safe state's first command is computed in this very update: the
                    // reaction time is from the caller's send to here.
                    task.abort_reaction_s = Some(sent.elapsed().as_secs_f64());
                    self.stop(t, Fault::External { code: ABORT_CODE });
                    Ok(())
                }
                None => Err("no scan is running"),
            },
            Command::FailNextQp => {
                self.controller.inject_infeasible_qp();
                Ok(())
            }
            Command::StartDemo(demo) => self.start_demo(demo),
            Command::StopDemo => match self.demo.as_mut() {
                Some(demo) => {
                    demo.stop(t);
                    Ok(())
                }
                None => Err("no demonstration is being recorded"),
            },
            Command::Shutdown => {
                self.begin_stop(t);
                Ok(())
            }
            Command::Panic => {
                let _ = self.acks.try_send(Ok(()));
                // Fault injection (`loop-panic`): the panic a bug in the update would raise,
                // caught by the guard around it.
                panic!("injected loop panic (fault injection)");
            }
        };
        let _ = self.acks.try_send(ack);
    }

    fn start_scan(&mut self, t: f64, task: Box<ScanTask>) -> Ack {
        let why = if self.demo.is_some() || self.pending_demo.is_some() {
            Some("a demonstration is being recorded")
        } else if self.task.is_some() {
            Some("a scan is running")
        } else if self.pending_result.is_some() {
            Some("the last scan's records are not collected")
        } else {
            self.io.not_ready(t)
        };
        if let Some(why) = why {
            // Hand the refused task back to be freed off this thread. The event channel has room
            // for it in practice (the caller waits for the ack before it can send another); if
            // not, the task is freed here, which is the one case the loop frees.
            let _ = self.events.try_send(Internal::Refused(task));
            return Err(why);
        }
        if self.controller.in_safe_state() {
            // The previous scan ended in the safe state with the probe backed off; a new scan
            // starts from there.
            self.controller.clear_safe_state();
        }
        self.io.rearm(t);
        // A zeroing an earlier scan left unfinished is not this scan's.
        let _ = self.controller.take_zero_report();
        self.supervisor.begin_scan();
        self.task = Some(task);
        Ok(())
    }

    fn start_demo(&mut self, demo: Box<DemoTask>) -> Ack {
        let why = if self.task.is_some() {
            Some("a scan is running")
        } else if self.pending_result.is_some() {
            Some("the last scan's records are not collected")
        } else if self.demo.is_some() {
            Some("a demonstration is being recorded")
        } else if self.pending_demo.is_some() {
            Some("the last demonstration's record is not collected")
        } else {
            None
        };
        if let Some(why) = why {
            let _ = self.events.try_send(Internal::DemoRefused(demo));
            return Err(why);
        }
        if self.controller.in_safe_state() {
            self.controller.clear_safe_state();
        }
        self.demo = Some(demo);
        Ok(())
    }

    /// The scan is over: its final figures are taken from `seen` (where the probe is and how hard
    /// it presses at the end), and it waits to be handed back.
    pub(super) fn finish_scan(&mut self, seen: Option<Seen>) {
        if let Some(mut task) = self.task.take() {
            task.note_final(seen);
            self.hold = self.controller_pose();
            self.pending_result = Some(task);
            // Frees the scan's renderer and detector on the imager's thread. If its queue is full
            // they go when the next scan begins.
            let _ = self.imager.try_send(ToImager::End);
        }
    }

    pub(super) fn controller_pose(&self) -> Isometry3<f64> {
        self.last_tick.map_or(self.hold, |r| r.probe_pose)
    }

    pub(super) fn flush_events(&mut self) {
        if let Some(demo) = self.pending_demo.take() {
            if let Err(TrySendError::Full(Internal::DemoFinished(demo))) =
                self.events.try_send(Internal::DemoFinished(demo))
            {
                self.pending_demo = Some(demo)
            }
        }
        if let Some(task) = self.pending_result.take() {
            if let Err(TrySendError::Full(Internal::Finished(task))) =
                self.events.try_send(Internal::Finished(task))
            {
                self.pending_result = Some(task)
            }
        }
    }

    /// Takes in the imager's results. At a simulated clock it waits (up to 2 s) for a frame whose
    /// delay has passed; in real time it never waits.
    fn collect_frames(&mut self, t: f64) {
        loop {
            let wait =
                self.speed == Speed::Max && self.task.as_ref().is_some_and(|k| k.frame_due(t));
            let r = if wait {
                match self.imaged.recv_timeout(Duration::from_secs(2)) {
                    Ok(r) => r,
                    Err(_) => {
                        // The imager is gone or stuck: stop waiting for this frame.
                        if let Some(task) = self.task.as_mut() {
                            task.awaiting = None;
                        }
                        self.dropped += 1;
                        return;
                    }
                }
            } else {
                match self.imaged.try_recv() {
                    Ok(r) => r,
                    Err(_) => return,
                }
            };
            let msg = match self.task.as_mut() {
                Some(task) if task.scan_id == r.req.scan_id => task.collect(r),
                // A late frame of a scan that has ended: its buffer goes back.
                _ => {
                    if let Some(frame) = r.frame {
                        let _ = self.frames_back.try_send(frame);
                    }
                    None
                }
            };
            if let Some(msg) = msg {
                if let Err(e) = self.events.try_send(Internal::Frame(msg)) {
                    // The server is behind: the frame is dropped, its buffer goes back.
                    self.dropped += 1;
                    let (TrySendError::Full(back) | TrySendError::Disconnected(back)) = e;
                    if let Internal::Frame(m) = back {
                        let _ = self.frames_back.try_send(m.frame);
                    }
                }
            }
        }
    }

    /// The demonstration is over and the arm back in the service's actuation: the controller
    /// starts again from the measured state and holds where the hand left the probe.
    fn finish_demo(&mut self) {
        let Some(demo) = self.demo.take() else { return };
        if demo.manual {
            self.hold = demo.pose;
            self.last_tick = None;
            self.controller.clear_safe_state();
        } else {
            self.hold = self.controller_pose();
        }
        self.pending_demo = Some(demo);
    }

    /// Telemetry while the arm is in manual mode: the pose by forward kinematics at the measured
    /// joints, the sensed force's magnitude.
    fn publish_demo(&mut self, t: f64, pose: &Isometry3<f64>, force_n: f64) {
        let mut sample = self.sample(t, pose);
        sample.activity = Activity::Demonstrate;
        sample.force_measured_n = force_n;
        sample.update_us = 0.0;
        self.ring.push(&sample);
        self.seq += 1;
    }

    fn publish(&mut self, t: f64, report: &TickReport) {
        let mut sample = self.sample(t, &report.face_pose);
        let safe = report.mode == Mode::Safe;
        sample.force_measured_n = report.measured_force_n;
        sample.activity = match (self.task.as_ref(), self.demo.as_ref()) {
            _ if safe => Activity::Safe,
            (Some(task), _) => task.activity(),
            (None, Some(demo)) => demo.activity(),
            (None, None) => Activity::Idle,
        };
        if let Some(task) = self.task.as_ref() {
            sample.scan_id = Some(task.scan_id);
            sample.progress = task.progress;
            sample.eta_s = task.eta_s();
            sample.lateral_offset_m = task.guidance.offset_m();
            sample.force_ref_n = task.force_ref_n;
        }
        self.ring.push(&sample);
        self.seq += 1;
    }

    /// This tick's sample with the probe at `pose`, between scans.
    pub(super) fn sample(&self, t: f64, pose: &Isometry3<f64>) -> Sample {
        let q = pose.rotation;
        let mut qa = [0.0; 6];
        let n = self.io.arm.q().len().min(6);
        qa[..n].copy_from_slice(&self.io.arm.q()[..n]);
        Sample {
            seq: self.seq,
            t,
            scan_id: None,
            activity: Activity::Idle,
            fault_code: self.last_fault,
            q: qa,
            position: pose.translation.vector.into(),
            quaternion: [q.w, q.i, q.j, q.k],
            force_measured_n: 0.0,
            force_ref_n: 0.0,
            force_true_n: self.io.truth.map_or(f64::NAN, |tr| tr.contact_normal_force),
            lateral_offset_m: 0.0,
            progress: 0.0,
            eta_s: 0.0,
            update_us: self.last_update_us,
            dropped: self.dropped,
            ft_wrench: self.io.ft.wrench.into(),
            stiffness_estimate_n_per_m: self.controller.stiffness_estimate_n_per_m(),
        }
    }
}
