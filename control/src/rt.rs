//! The real-time loop: a dedicated `std::thread` that runs read → update → write at a fixed period,
//! sleeping to absolute deadlines (as ros2_control's node does), counting overruns and recording
//! each tick's compute time in a preallocated histogram. Nothing in the loop allocates.
//!
//! `Speed::Max` steps the same code on a simulated clock as fast as the machine allows (tests, batch
//! runs); `Speed::Realtime` runs on the wall clock.

use crate::hardware::Hardware;
use std::time::{Duration, Instant};

/// How the loop's clock advances.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Speed {
    /// Wall clock: sleep to each absolute deadline.
    Realtime,
    /// Simulated clock: the next tick starts as soon as this one ends.
    Max,
}

impl Speed {
    /// The name a configuration file and the command line use (`realtime`, `max`).
    pub fn name(self) -> &'static str {
        match self {
            Speed::Realtime => "realtime",
            Speed::Max => "max",
        }
    }
}

impl std::fmt::Display for Speed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A speed name that is neither `realtime` nor `max`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown speed '{0}' (realtime or max)")]
pub struct UnknownSpeed(pub String);

impl std::str::FromStr for Speed {
    type Err = UnknownSpeed;
    fn from_str(s: &str) -> Result<Self, UnknownSpeed> {
        match s {
            "realtime" => Ok(Speed::Realtime),
            "max" => Ok(Speed::Max),
            other => Err(UnknownSpeed(other.to_string())),
        }
    }
}

/// Histogram of durations with 0.1 µs bins up to 50 ms, preallocated; percentiles by bin.
#[derive(Debug, Clone)]
pub struct TickHistogram {
    bins: Vec<u32>,
    overflow: u64,
    count: u64,
    max_ns: u64,
    sum_ns: u128,
}

const BIN_NS: u64 = 100;
const N_BINS: usize = 500_000;

impl Default for TickHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl TickHistogram {
    pub fn new() -> Self {
        Self {
            bins: vec![0; N_BINS],
            overflow: 0,
            count: 0,
            max_ns: 0,
            sum_ns: 0,
        }
    }

    pub fn record(&mut self, d: Duration) {
        let ns = d.as_nanos().min(u64::MAX as u128) as u64;
        let bin = (ns / BIN_NS) as usize;
        match self.bins.get_mut(bin) {
            Some(b) => *b = b.saturating_add(1),
            None => self.overflow += 1,
        }
        self.count += 1;
        self.max_ns = self.max_ns.max(ns);
        self.sum_ns += ns as u128;
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    /// The `p`-th percentile (0..=100) in µs (bin upper edge), or 0 with no samples.
    pub fn percentile_us(&self, p: f64) -> f64 {
        if self.count == 0 {
            return 0.0;
        }
        // The nearest-rank percentile; the small slack keeps 99.9 % of 1000 at rank 999, not 1000.
        let rank = ((p / 100.0) * self.count as f64 - 1e-9).ceil().max(1.0) as u64;
        let mut seen = 0u64;
        for (i, &b) in self.bins.iter().enumerate() {
            seen += b as u64;
            if seen >= rank {
                return ((i as u64 + 1) * BIN_NS) as f64 / 1000.0;
            }
        }
        self.max_ns as f64 / 1000.0
    }

    pub fn max_us(&self) -> f64 {
        self.max_ns as f64 / 1000.0
    }

    pub fn mean_us(&self) -> f64 {
        if self.count == 0 {
            0.0
        } else {
            self.sum_ns as f64 / self.count as f64 / 1000.0
        }
    }
}

/// Figures of one run of the loop.
#[derive(Debug, Clone)]
pub struct LoopStats {
    pub ticks: u64,
    /// Ticks whose work did not finish before the next deadline (realtime), or whose update took
    /// longer than the period (max speed).
    pub overruns: u64,
    /// Compute time of the controller update alone.
    pub update_time: TickHistogram,
    /// Compute time of the whole cycle (read, update, write; includes the simulator's physics).
    pub cycle_time: TickHistogram,
    /// Wall time of the run, s.
    pub wall_s: f64,
    /// Whether the loop thread got the real-time scheduling policy it asked for.
    pub realtime_policy: bool,
}

/// What the loop should do after a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

/// The work of one period, split so the loop can time the update alone. Implementations must not
/// allocate, block or panic in any of these.
pub trait Cycle<H: Hardware + ?Sized> {
    /// Read the hardware at loop time `t`.
    fn read(&mut self, t: f64, hw: &mut H);
    /// Compute this tick's command (the part that is timed as "update").
    fn update(&mut self, t: f64) -> Flow;
    /// Write the command.
    fn write(&mut self, t: f64, hw: &mut H);
    /// In real time, after a tick that overran its deadline: how many in a row have (the loop
    /// skips the missed deadlines). The cycle may fault on too many.
    fn overrun(&mut self, _consecutive: u64) {}
}

/// Runs the loop on the calling thread until the cycle says stop or `max_ticks` have run.
pub fn run<H: Hardware + ?Sized, C: Cycle<H>>(
    period_s: f64,
    speed: Speed,
    max_ticks: u64,
    hw: &mut H,
    cycle: &mut C,
) -> LoopStats {
    let mut stats = LoopStats {
        ticks: 0,
        overruns: 0,
        update_time: TickHistogram::new(),
        cycle_time: TickHistogram::new(),
        wall_s: 0.0,
        realtime_policy: false,
    };
    let period = Duration::from_secs_f64(period_s);
    let start = Instant::now();
    let mut deadline = start;
    let mut consecutive = 0u64;
    for k in 0..max_ticks {
        let t = k as f64 * period_s;
        let c0 = Instant::now();
        cycle.read(t, hw);
        let u0 = Instant::now();
        let flow = cycle.update(t);
        let u1 = Instant::now();
        cycle.write(t, hw);
        let c1 = Instant::now();
        stats.update_time.record(u1 - u0);
        stats.cycle_time.record(c1 - c0);
        stats.ticks += 1;
        deadline += period;
        match speed {
            Speed::Realtime => {
                let now = Instant::now();
                if now > deadline {
                    stats.overruns += 1;
                    consecutive += 1;
                    cycle.overrun(consecutive);
                    // Skip the missed deadlines rather than bursting to catch up.
                    while deadline < now {
                        deadline += period;
                    }
                } else {
                    consecutive = 0;
                    std::thread::sleep(deadline - now);
                }
            }
            Speed::Max => {
                // On the simulated clock the cycle also carries the simulator's own work (physics,
                // rendering), which hardware does elsewhere; an overrun is an update that would
                // not have fitted in its period.
                if u1 - u0 > period {
                    stats.overruns += 1;
                }
            }
        }
        if flow == Flow::Stop {
            break;
        }
    }
    stats.wall_s = start.elapsed().as_secs_f64();
    stats
}

/// Asks the OS to schedule the calling thread first-in-first-out at `priority` (1–99), as a
/// real-time control thread must be so that other processes cannot preempt it for a whole time
/// slice. Needs the privilege to do so (root, or `CAP_SYS_NICE`, or an rtprio limit).
pub fn make_current_thread_realtime(priority: u8) -> Result<(), RealtimeError> {
    use thread_priority::{
        set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy,
        ThreadPriority, ThreadPriorityValue, ThreadSchedulePolicy,
    };
    let value = ThreadPriorityValue::try_from(priority)
        .map_err(|reason| RealtimeError::Priority { priority, reason })?;
    set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Crossplatform(value),
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    )
    .map_err(RealtimeError::Policy)
}

/// Why the calling thread could not be made real-time.
#[derive(Debug, thiserror::Error)]
pub enum RealtimeError {
    /// The priority is not one the OS's real-time policies accept.
    #[error("priority {priority}: {reason}")]
    Priority { priority: u8, reason: String },
    /// The OS refused the policy (typically: no privilege to use it).
    #[error("cannot switch to SCHED_FIFO: {0:?}")]
    Policy(thread_priority::Error),
}

/// Runs the loop on a dedicated thread (named `spinesweep-rt`) and returns its handle; the hardware
/// and the cycle come back with the statistics when it ends. With `rt_priority`, the thread asks
/// for SCHED_FIFO at that priority first; if the OS refuses, the loop still runs (a warning goes
/// to stderr before the loop starts) and `LoopStats::realtime_policy` says so.
pub fn spawn<H, C>(
    period_s: f64,
    speed: Speed,
    max_ticks: u64,
    rt_priority: Option<u8>,
    mut hw: H,
    mut cycle: C,
) -> std::io::Result<std::thread::JoinHandle<(LoopStats, H, C)>>
where
    H: Hardware + 'static,
    C: Cycle<H> + Send + 'static,
{
    std::thread::Builder::new()
        .name("spinesweep-rt".into())
        .spawn(move || {
            let realtime = match rt_priority.map(make_current_thread_realtime) {
                Some(Ok(())) => true,
                Some(Err(e)) => {
                    eprintln!("spinesweep: real-time loop runs without a real-time policy: {e}");
                    false
                }
                None => false,
            };
            let mut stats = run(period_s, speed, max_ticks, &mut hw, &mut cycle);
            stats.realtime_policy = realtime;
            (stats, hw, cycle)
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_percentiles() {
        let mut h = TickHistogram::new();
        for us in 1..=1000u64 {
            h.record(Duration::from_micros(us));
        }
        assert!(
            (h.percentile_us(50.0) - 500.1).abs() < 0.2,
            "{}",
            h.percentile_us(50.0)
        );
        assert!((h.percentile_us(99.9) - 999.1).abs() < 0.2);
        assert_eq!(h.max_us(), 1000.0);
        h.record(Duration::from_secs(1));
        assert_eq!(h.count(), 1001);
        assert_eq!(h.max_us(), 1e6);
    }
}
