//! How the loop ends (loop side, `impl ServiceCycle`): every way out runs the safe state to its end
//! before the thread exits.
//!
//! - **Shutdown or disconnect** ([`super::RobotService::shutdown`], its drop, the command channel
//!   gone): a running scan is stopped with [`Fault::Shutdown`] (ended `aborted`) and the loop goes
//!   on until the safe state has ramped the force to zero and backed the probe off; a
//!   demonstration is stopped and ends as it does for the operator; between scans the loop stops
//!   at once, unless the probe presses on something, when the safe state runs first.
//! - **A panic in the cycle** (caught by `catch_unwind` around each of read, update and write):
//!   the controller, the scan task and the supervisor may have been left half-way through a tick,
//!   so none of them computes anything again. The [`Fallback`] backs the probe off from the last
//!   measured pose with its own model; the scan's record gets [`Fault::LoopPanic`] (its end,
//!   `faulted`, with that reason), telemetry the activity `safe` and the fault code, and the scan
//!   is handed back once the back-off is over. Commands are still answered (a new scan is
//!   refused); a shutdown ends the loop once the back-off is over.
//!
//! Why `AssertUnwindSafe` is sound here: after a caught panic the only state the loop still reads
//! to control the arm is the fallback's own (its model data, written only by the fallback, which
//! runs only after the panic) and the hardware I/O buffers (plain arrays overwritten by every
//! read). The scan task is only written to append its fault and its final figures (pushes into
//! reserved vectors, which a panic cannot leave half-done) and is handed back to be freed on the
//! caller's thread; a panic inside the fallback itself leaves the arm told to hold.

use super::cycle::ServiceCycle;
use super::io::{safe_state_done, SAFE_STATE_SETTLE_S};
use super::task::Seen;
use super::telemetry::{fault_code, Activity, FAULT_LOOP_PANIC};
use super::{Command, Internal};
use crate::controller::Fault;
use crate::hardware::{ArmCommand, Hardware};
use crate::rt::Flow;
use std::panic::{catch_unwind, AssertUnwindSafe};

/// Between scans, a measured pressing force above this means the probe presses on something, N:
/// a shutdown then runs the safe state before the loop ends.
const PRESSING_N: f64 = 1.0;

/// What a command is told after a panic.
const PANICKED: &str = "the control loop panicked: the probe was backed off; restart the service";

impl ServiceCycle {
    /// The cycle's read, a panic in it caught.
    pub(super) fn guarded_read<H: Hardware + ?Sized>(&mut self, t: f64, hw: &mut H) {
        if self.ending.panicked {
            let read = catch_unwind(AssertUnwindSafe(|| self.io.read(t, hw)));
            if read.is_err() {
                self.ending.dead = true;
            }
            return;
        }
        if catch_unwind(AssertUnwindSafe(|| self.read_running(t, hw))).is_err() {
            self.on_panic(t);
        }
    }

    /// The cycle's update, a panic in it caught.
    pub(super) fn guarded_update(&mut self, t: f64) -> Flow {
        if !self.ending.panicked {
            match catch_unwind(AssertUnwindSafe(|| self.update_running(t))) {
                Ok(flow) => return flow,
                Err(_) => self.on_panic(t),
            }
        }
        if self.ending.dead {
            self.io.command = ArmCommand::Hold;
            return self.flow_when_dead();
        }
        match catch_unwind(AssertUnwindSafe(|| self.update_after_panic(t))) {
            Ok(flow) => flow,
            Err(_) => {
                self.ending.dead = true;
                self.io.command = ArmCommand::Hold;
                self.flow_when_dead()
            }
        }
    }

    /// The cycle's write, a panic in it caught.
    pub(super) fn guarded_write<H: Hardware + ?Sized>(&mut self, t: f64, hw: &mut H) {
        if self.ending.panicked {
            if catch_unwind(AssertUnwindSafe(|| self.io.write(t, hw))).is_err() {
                self.ending.dead = true;
            }
            return;
        }
        if catch_unwind(AssertUnwindSafe(|| self.write_running(t, hw))).is_err() {
            self.on_panic(t);
        }
    }

    /// The loop was asked to stop at `t`: what must end first begins to end (once).
    pub(super) fn begin_stop(&mut self, t: f64) {
        if self.ending.stopping.is_some() {
            return;
        }
        self.ending.stopping = Some(t);
        if self.ending.panicked {
            // The fallback's back-off runs to its end.
            return;
        }
        if self.task.is_some() {
            self.stop(t, Fault::Shutdown);
        } else if let Some(demo) = self.demo.as_mut() {
            demo.stop(t);
        } else if !self.controller.in_safe_state() && self.pressing() {
            let f = self.controller.enter_safe_state(t, Fault::Shutdown);
            self.last_fault = fault_code(&f);
            self.ending.idle_safe_t = Some(t);
        }
    }

    /// Whether the loop, asked to stop, may end now: the scan, the demonstration, the safe state or
    /// the fallback's back-off has run its course. The finished scan or demonstration is handed
    /// back first (if the event channel has room).
    pub(super) fn stop_complete(&mut self, t: f64) -> bool {
        if self.ending.stopping.is_none() {
            return false;
        }
        let over = if self.ending.panicked {
            !self.fallback.active() || self.fallback.done(t, SAFE_STATE_SETTLE_S)
        } else if self.task.is_some() || self.demo.is_some() {
            false
        } else {
            match self.ending.idle_safe_t {
                None => true,
                Some(_) => safe_state_done(&self.controller, t, &mut self.ending.idle_safe_t),
            }
        };
        if over {
            self.flush_events();
        }
        over
    }

    fn pressing(&self) -> bool {
        self.last_tick
            .is_some_and(|r| r.measured_force_n.abs() > PRESSING_N)
    }

    fn flow_when_dead(&self) -> Flow {
        if self.ending.stopping.is_some() {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }

    /// The cycle panicked at `t`: the fallback takes over from the last measured state.
    fn on_panic(&mut self, t: f64) {
        if self.ending.panicked {
            return;
        }
        self.ending.panicked = true;
        self.last_fault = FAULT_LOOP_PANIC;
        if !self.fallback.begin(t, &self.io.arm) {
            self.io.command = ArmCommand::Hold;
        }
        if let Some(task) = self.task.as_mut() {
            task.record_fault(t, Fault::LoopPanic);
            task.fault_t = Some(t);
        }
        if let Some(mut demo) = self.demo.take() {
            demo.fail(t, "control loop panic");
            self.pending_demo = Some(demo);
        }
    }

    /// One update after a panic: commands answered, the fallback's command, the scan handed back
    /// once the back-off is over, telemetry.
    fn update_after_panic(&mut self, t: f64) -> Flow {
        self.command_after_panic(t);
        self.flush_events();
        let pose = self.fallback.tick(t, &self.io.arm, &mut self.io.command);
        let over = !self.fallback.active() || self.fallback.done(t, SAFE_STATE_SETTLE_S);
        if over && self.task.is_some() {
            let seen = match self.io.truth.as_ref() {
                Some(tr) => Seen::of(Some(tr), None),
                None => pose.map(|p| Seen {
                    pose: p,
                    force_n: f64::NAN,
                    true_force: false,
                }),
            };
            self.finish_scan(seen);
        }
        let shown = pose.unwrap_or_else(|| self.controller_pose());
        let mut sample = self.sample(t, &shown);
        sample.activity = Activity::Safe;
        // The fallback estimates no force (the controller's estimator is not used again); the
        // sensor's raw reading is in `ft_wrench`.
        sample.force_measured_n = f64::NAN;
        sample.update_us = 0.0;
        if let Some(task) = self.task.as_ref() {
            sample.scan_id = Some(task.scan_id);
            sample.progress = task.progress;
        }
        self.ring.push(&sample);
        self.seq += 1;
        if self.stop_complete(t) {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }

    /// After a panic the loop still answers: a shutdown, an abort of the scan the fallback is
    /// ending; everything else is refused (a refused task goes back to be freed).
    fn command_after_panic(&mut self, t: f64) {
        let Some(cmd) = self.next_command(t) else {
            return;
        };
        let ack = match cmd {
            Command::Shutdown => {
                self.begin_stop(t);
                Ok(())
            }
            Command::Abort(_) if self.task.is_some() => Ok(()),
            Command::Abort(_) => Err("no scan is running"),
            Command::StartScan(task) => {
                let _ = self.events.try_send(Internal::Refused(task));
                Err(PANICKED)
            }
            Command::StartDemo(demo) => {
                let _ = self.events.try_send(Internal::DemoRefused(demo));
                Err(PANICKED)
            }
            Command::StopDemo | Command::FailNextQp | Command::Panic => Err(PANICKED),
        };
        let _ = self.acks.try_send(ack);
    }
}
