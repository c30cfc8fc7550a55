//! Abort first, record second: the lane that hands an abort to the control thread before anything
//! else is read or written ([`AbortLane`]), and what this process has running there
//! ([`Activity`]).
//!
//! The lane is a thread of its own. The robot's commands block until the control thread
//! acknowledges them (one cycle, 4 ms), and on tokio's shared blocking pool an abort once queued
//! behind every password hash of a login flood. The lane waits for nothing but the control thread.
//! It stops whatever runs: the scan, or else the demonstration being recorded, whatever the
//! database says (a record can be behind, or wrong).
use crate::robot::{Robot, RobotError};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, watch};

/// What an abort stopped on the control thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Stopped {
    /// The running scan: it goes into its safe state (force ramped to zero, probe backed off).
    Scan,
    /// The demonstration being recorded: it ends, keeping what was recorded.
    Demonstration,
}

struct AbortRequest {
    reason: String,
    reply: oneshot::Sender<Result<Stopped, RobotError>>,
}

/// The sending side of the lane (cheap to clone). Its thread ends with the last handle.
#[derive(Clone)]
pub struct AbortLane {
    tx: mpsc::Sender<AbortRequest>,
}

impl AbortLane {
    /// Starts the lane's thread (`spinesweep-abort`); each command waits at most `timeout` for the
    /// control thread. With `rt_priority` (the control thread's) the lane asks for SCHED_FIFO one
    /// below it, so that no other process delays an abort for a time slice; refused, it goes on.
    pub fn start(
        robot: Arc<dyn Robot>,
        timeout: Duration,
        rt_priority: Option<u8>,
    ) -> std::io::Result<Self> {
        let (tx, mut rx) = mpsc::channel::<AbortRequest>(8);
        std::thread::Builder::new()
            .name("spinesweep-abort".into())
            .spawn(move || {
                if let Some(p) = rt_priority {
                    if let Err(e) =
                        control::rt::make_current_thread_realtime(p.saturating_sub(1).max(1))
                    {
                        tracing::warn!("the abort thread runs at the default priority: {e}");
                    }
                }
                while let Some(req) = rx.blocking_recv() {
                    let _ = req.reply.send(stop(robot.as_ref(), &req.reason, timeout));
                }
            })?;
        Ok(AbortLane { tx })
    }

    /// Stops whatever runs on the control thread. `Err(RobotError::Refused)`: nothing ran.
    pub async fn abort(&self, reason: &str) -> Result<Stopped, RobotError> {
        let (reply, answer) = oneshot::channel();
        let req = AbortRequest {
            reason: reason.to_string(),
            reply,
        };
        self.tx.send(req).await.map_err(|_| RobotError::Stopped)?;
        answer.await.map_err(|_| RobotError::Stopped)?
    }
}

/// The scan if one runs, else the demonstration.
fn stop(robot: &dyn Robot, reason: &str, timeout: Duration) -> Result<Stopped, RobotError> {
    match robot.abort(reason, timeout) {
        Ok(()) => Ok(Stopped::Scan),
        Err(RobotError::Refused(no_scan)) => match robot.stop_demonstration(timeout) {
            Ok(()) => Ok(Stopped::Demonstration),
            Err(RobotError::Refused(no_demo)) => {
                Err(RobotError::Refused(format!("{no_scan}; {no_demo}")))
            }
            Err(e) => Err(e),
        },
        Err(e) => Err(e),
    }
}

/// A task this process started on the control thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    /// A scan, and the account of the operator who started it (whose console's heartbeat keeps it
    /// alive).
    Scan {
        scan_id: i64,
        operator_id: i64,
    },
    Demonstration {
        demo_id: i64,
    },
}

/// What runs on the control thread as this process started it, the ends recorded since the start,
/// and whether the server is shutting down (no new task then).
#[derive(Debug)]
pub struct Activity {
    task: Mutex<Option<Task>>,
    ends: watch::Sender<u64>,
    closing: AtomicBool,
}

impl Default for Activity {
    fn default() -> Self {
        Activity {
            task: Mutex::new(None),
            ends: watch::Sender::new(0),
            closing: AtomicBool::new(false),
        }
    }
}

impl Activity {
    /// The control thread took this task.
    pub fn started(&self, task: Task) {
        *self.lock() = Some(task);
    }

    pub fn running(&self) -> Option<Task> {
        *self.lock()
    }

    /// Whether a heartbeat from `user_id`'s socket on scan `scan_id`'s stream keeps a scan alive:
    /// only when that scan runs and that user started it.
    pub fn keeps_alive(&self, scan_id: i64, user_id: i64) -> bool {
        matches!(*self.lock(), Some(Task::Scan { scan_id: s, operator_id: u }) if s == scan_id && u == user_id)
    }

    /// A scan's end is recorded (the task is over).
    pub fn scan_ended(&self, scan_id: i64) {
        self.ended(|t| matches!(t, Task::Scan { scan_id: s, .. } if s == scan_id));
    }

    /// A demonstration's end is recorded.
    pub fn demonstration_ended(&self, demo_id: i64) {
        self.ended(|t| matches!(t, Task::Demonstration { demo_id: d } if d == demo_id));
    }

    fn ended(&self, is_it: impl Fn(Task) -> bool) {
        {
            let mut task = self.lock();
            if task.is_some_and(&is_it) {
                *task = None;
            }
        }
        self.ends.send_modify(|n| *n += 1);
    }

    /// How many ends have been recorded, and a receiver that sees the next ones.
    pub fn ends(&self) -> watch::Receiver<u64> {
        self.ends.subscribe()
    }

    /// From now on no scan or demonstration starts (the server is shutting down).
    pub fn close(&self) {
        self.closing.store(true, Ordering::Release);
    }

    pub fn is_closing(&self) -> bool {
        self.closing.load(Ordering::Acquire)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Option<Task>> {
        self.task.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::{DemoCommand, RobotEvent, SampleCursor, ScanCommand};

    /// A robot that answers as the control thread would, and counts what it was asked.
    #[derive(Default)]
    struct Answers {
        scan: bool,
        demo: bool,
        asked: Mutex<Vec<&'static str>>,
    }

    impl Robot for Answers {
        fn start_scan(&self, _: &ScanCommand, _: Duration) -> Result<(), RobotError> {
            Err(RobotError::Stopped)
        }
        fn abort(&self, _: &str, _: Duration) -> Result<(), RobotError> {
            self.asked.lock().expect("lock").push("abort");
            match self.scan {
                true => Ok(()),
                false => Err(RobotError::Refused("no scan is running".into())),
            }
        }
        fn start_demonstration(&self, _: &DemoCommand, _: Duration) -> Result<(), RobotError> {
            Err(RobotError::Stopped)
        }
        fn stop_demonstration(&self, _: Duration) -> Result<(), RobotError> {
            self.asked.lock().expect("lock").push("stop_demonstration");
            match self.demo {
                true => Ok(()),
                false => Err(RobotError::Refused("no demonstration".into())),
            }
        }
        fn subscribe(&self) -> Box<dyn SampleCursor> {
            crate::robot::Offline.subscribe()
        }
        fn next_event(&self) -> Option<RobotEvent> {
            None
        }
    }

    #[tokio::test]
    async fn the_lane_stops_the_scan_else_the_demonstration() {
        for (scan, demo, want, asked) in [
            (true, false, Ok(Stopped::Scan), vec!["abort"]),
            (
                false,
                true,
                Ok(Stopped::Demonstration),
                vec!["abort", "stop_demonstration"],
            ),
            (
                false,
                false,
                Err(RobotError::Refused(
                    "no scan is running; no demonstration".into(),
                )),
                vec!["abort", "stop_demonstration"],
            ),
        ] {
            let robot = Arc::new(Answers {
                scan,
                demo,
                ..Default::default()
            });
            let lane = AbortLane::start(robot.clone(), Duration::from_secs(1), None).expect("lane");
            assert_eq!(lane.abort("test").await, want);
            assert_eq!(*robot.asked.lock().expect("lock"), asked);
        }
    }

    #[test]
    fn only_the_starting_operator_keeps_the_running_scan_alive() {
        let a = Activity::default();
        assert!(!a.keeps_alive(1, 7));
        a.started(Task::Scan {
            scan_id: 1,
            operator_id: 7,
        });
        assert!(a.keeps_alive(1, 7));
        assert!(!a.keeps_alive(1, 8), "another user");
        assert!(!a.keeps_alive(2, 7), "another scan's stream");
        let ends = a.ends();
        a.scan_ended(2);
        assert!(a.keeps_alive(1, 7), "another scan's end");
        a.scan_ended(1);
        assert!(!a.keeps_alive(1, 7));
        assert_eq!(*ends.borrow(), 2);
    }
}
