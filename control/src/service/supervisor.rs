//! The supervisor: every cycle, before the reference is computed, it looks at what could make the
//! loop stop — the hardware (the watchdog's findings, a device's status), overruns, the operator's
//! heartbeat, the back region, the sensor's zeroing — and returns at most one fault, the first in
//! that order. The cycle enters the safe state for it and records it in one place
//! ([`super::cycle`]'s `stop`). Perform side: nothing here allocates or blocks.

use super::io::HardwareIo;
use super::scan::{self, ZERO_MAX_STD_N, ZERO_MIN_SAMPLES};
use super::task::ScanTask;
use crate::controller::{Controller, Fault};
use nalgebra::Isometry3;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

pub(super) struct Supervisor {
    max_consecutive_overruns: u64,
    /// Overruns in a row past the limit, for the next check.
    overran: Option<u64>,
    /// The operator's heartbeats so far ([`super::RobotService::heartbeat`]).
    heartbeats: Arc<AtomicU64>,
    heartbeat_timeout_s: f64,
    /// The count last seen, and the loop time it last changed (NaN: not yet seen this scan).
    beats_seen: u64,
    beat_t: f64,
}

impl Supervisor {
    pub(super) fn new(
        max_consecutive_overruns: u64,
        heartbeats: Arc<AtomicU64>,
        heartbeat_timeout_s: f64,
    ) -> Self {
        Self {
            max_consecutive_overruns,
            overran: None,
            heartbeats,
            heartbeat_timeout_s,
            beats_seen: 0,
            beat_t: f64::NAN,
        }
    }

    /// A scan starts: its heartbeat clock starts at its first check.
    pub(super) fn begin_scan(&mut self) {
        self.beats_seen = 0;
        self.beat_t = f64::NAN;
    }

    /// In real time, after a tick that overran: how many in a row have.
    pub(super) fn overrun(&mut self, consecutive: u64) {
        if consecutive > self.max_consecutive_overruns {
            self.overran = Some(consecutive);
        }
    }

    /// This cycle's fault, if any (at most one): the hardware's (always), then with a scan running
    /// the overruns, the heartbeat (when the scan needs it), the back region (probe at `pose`, in
    /// contact) and the zeroing (its report, once per scan). Every source is looked at each cycle,
    /// so that none reports a stale finding later.
    pub(super) fn check(
        &mut self,
        t: f64,
        io: &mut HardwareIo,
        controller: &mut Controller,
        task: Option<&ScanTask>,
        pose: &Isometry3<f64>,
    ) -> Option<Fault> {
        let hardware = io.take_fault();
        let overruns = self.overran.take();
        let Some(task) = task else {
            return hardware;
        };
        let in_safe = controller.in_safe_state();
        let overruns = overruns.map(|count| Fault::Overruns {
            count: count.min(u32::MAX as u64) as u32,
        });
        let heartbeat = if task.needs_heartbeat {
            self.heartbeat(t, in_safe)
        } else {
            None
        };
        // Requirement: the probe never leaves the scan's back region while it touches the back.
        // Raised once: checked only out of the safe state.
        let off_back = match task.contact_local(pose) {
            Some((local, (s0, s1))) if !in_safe => scan::off_back(&local, s0, s1),
            _ => None,
        };
        // Pre-contact check: the sensor was zeroed in the air, on enough still samples. A scan
        // zeroes once, and the report comes (once) from the first approach tick: the probe is
        // still 5 mm above the skin.
        let bad_zero = controller
            .take_zero_report()
            .filter(|z| {
                let spread_ok = z.force_std_n.is_finite() && z.force_std_n <= ZERO_MAX_STD_N;
                z.samples < ZERO_MIN_SAMPLES || !spread_ok
            })
            .map(|z| Fault::ZeroFailed {
                samples: z.samples,
                force_std_n: z.force_std_n,
            });
        hardware
            .or(overruns)
            .or(heartbeat)
            .or(off_back)
            .or(bad_zero)
    }

    /// The operator's heartbeat: a fault once none has come for the timeout (out of the safe
    /// state).
    fn heartbeat(&mut self, t: f64, in_safe: bool) -> Option<Fault> {
        let beats = self.heartbeats.load(Ordering::Acquire);
        if beats != self.beats_seen || self.beat_t.is_nan() {
            self.beats_seen = beats;
            self.beat_t = t;
            None
        } else if t - self.beat_t > self.heartbeat_timeout_s && !in_safe {
            Some(Fault::Heartbeat {
                ms: (t - self.beat_t) * 1e3,
            })
        } else {
            None
        }
    }
}
