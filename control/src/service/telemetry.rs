//! Telemetry: what the loop publishes every tick ([`Sample`]), the lock-free ring it goes through
//! (one writer, the loop; any number of readers, none of which can hold the loop up), and the
//! fault codes a sample carries.
//!
//! The loop only calls [`TelemetryRing::push`] (seqlock slots, no allocation, no lock); readers
//! are [`TelemetryCursor`]s on any thread.

use crate::controller::Fault;
use crate::hw::slot::{f64_to_word, word_to_f64, SeqSlot, Words};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// What the loop is doing, as telemetry reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Activity {
    Idle,
    Transit,
    Zeroing,
    Approach,
    Settle,
    Sweep,
    Lift,
    /// The controller's safe state: force ramped down, probe backed off, holding.
    Safe,
    /// A demonstration: the arm in manual mode, moved by hand and recorded.
    Demonstrate,
}

impl Activity {
    /// Every activity, in the order of their codes.
    pub const ALL: [Activity; 9] = [
        Activity::Idle,
        Activity::Transit,
        Activity::Zeroing,
        Activity::Approach,
        Activity::Settle,
        Activity::Sweep,
        Activity::Lift,
        Activity::Safe,
        Activity::Demonstrate,
    ];

    /// The activity's name on the wire (as it serialises): `idle`, `transit`, `sweep`, ...
    pub fn name(self) -> &'static str {
        match self {
            Activity::Idle => "idle",
            Activity::Transit => "transit",
            Activity::Zeroing => "zeroing",
            Activity::Approach => "approach",
            Activity::Settle => "settle",
            Activity::Sweep => "sweep",
            Activity::Lift => "lift",
            Activity::Safe => "safe",
            Activity::Demonstrate => "demonstrate",
        }
    }

    pub(super) fn code(self) -> u64 {
        self as u64
    }
    pub(super) fn from_code(c: u64) -> Self {
        Self::ALL.get(c as usize).copied().unwrap_or(Activity::Safe)
    }
}

/// One tick's telemetry: what the loop publishes, and, serialised, what the server sends on its
/// live streams, stores and records (field names and order are the wire format; the truth,
/// `force_true_n`, stays off the wire). With the `openapi` feature it is the API's `LiveSample`
/// schema.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema), schema(as = LiveSample))]
pub struct Sample {
    /// Tick number since the service started.
    pub seq: u64,
    /// Control-thread time, s.
    pub t: f64,
    /// The running scan (`None` between scans).
    pub scan_id: Option<i64>,
    /// `idle`, `transit`, `zeroing`, `approach`, `settle`, `sweep`, `lift`, `safe` or
    /// `demonstrate`.
    #[cfg_attr(feature = "openapi", schema(value_type = String))]
    pub activity: Activity,
    /// Code of the last fault (`Fault::External` codes, or one of `FAULT_*`); 0: no fault.
    pub fault_code: u16,
    /// Joint angles, rad.
    pub q: [f64; 6],
    /// Probe position in the base frame, m.
    pub position: [f64; 3],
    /// Probe orientation, `[w, x, y, z]`.
    pub quaternion: [f64; 4],
    pub force_measured_n: f64,
    pub force_ref_n: f64,
    /// The simulator's true contact force (NaN on hardware). Truth: never serialised.
    #[serde(skip)]
    pub force_true_n: f64,
    /// Detected spinous process's offset across the back, m.
    pub lateral_offset_m: f64,
    /// 0–1 along the planned sweep.
    pub progress: f64,
    pub eta_s: f64,
    /// Duration of the control update of this tick, µs.
    pub update_us: f64,
    /// Samples the control thread could not publish (slow reader).
    pub dropped: u64,
    /// The FT300's last reading, whole: `[fx, fy, fz, mx, my, mz]` in N and N·m, sensor frame,
    /// as the sensor gives it (`force_measured_n` is the controller's estimate of the contact
    /// force from it).
    pub ft_wrench: [f64; 6],
    /// The controller's estimate of the back's contact stiffness, N/m (0 before any estimate; the
    /// configured one when fixed).
    pub stiffness_estimate_n_per_m: f64,
}

/// The fields of a serialised [`Sample`], in their order: the wire format (`force_true_n` is not
/// one of them).
pub const SAMPLE_FIELDS: [&str; 17] = [
    "seq",
    "t",
    "scan_id",
    "activity",
    "fault_code",
    "q",
    "position",
    "quaternion",
    "force_measured_n",
    "force_ref_n",
    "lateral_offset_m",
    "progress",
    "eta_s",
    "update_us",
    "dropped",
    "ft_wrench",
    "stiffness_estimate_n_per_m",
];

/// Fault codes in telemetry for the controller's own faults.
pub const FAULT_NON_FINITE: u16 = 0xF1;
pub const FAULT_QP: u16 = 0xF2;
pub const FAULT_FORCE_LIMIT: u16 = 0xF3;
pub const FAULT_SENSOR_SILENT: u16 = 0xF4;
pub const FAULT_SENSOR_SATURATED: u16 = 0xF5;
pub const FAULT_ARM_STALE: u16 = 0xF6;
pub const FAULT_HEARTBEAT: u16 = 0xF7;
pub const FAULT_OVERRUNS: u16 = 0xF8;
pub const FAULT_LIMITS: u16 = 0xF9;
pub const FAULT_OFF_BACK: u16 = 0xFA;
pub const FAULT_ZERO: u16 = 0xFB;
/// A servo target beyond a joint's velocity or acceleration limit (not sent).
pub const FAULT_JOINT_RATE: u16 = 0xFC;
/// The loop's update panicked; the fallback backs the probe off.
pub const FAULT_LOOP_PANIC: u16 = 0xFD;
/// The control thread was stopped (shutdown, drop, or its command channel gone).
pub const FAULT_SHUTDOWN: u16 = 0xFE;

/// The telemetry code of a fault.
pub fn fault_code(f: &Fault) -> u16 {
    match f {
        Fault::NonFiniteMeasurement => FAULT_NON_FINITE,
        Fault::QpFailed { .. } | Fault::QpNonFiniteData => FAULT_QP,
        Fault::ForceLimit { .. } => FAULT_FORCE_LIMIT,
        Fault::JointLimit { .. } | Fault::Workspace { .. } => FAULT_LIMITS,
        Fault::OffBack { .. } => FAULT_OFF_BACK,
        Fault::ZeroFailed { .. } => FAULT_ZERO,
        Fault::JointSpeed { .. } | Fault::JointAccel { .. } => FAULT_JOINT_RATE,
        Fault::LoopPanic => FAULT_LOOP_PANIC,
        Fault::Shutdown => FAULT_SHUTDOWN,
        Fault::External { code } => *code,
        Fault::SensorSilent { .. } => FAULT_SENSOR_SILENT,
        Fault::SensorSaturated { .. } => FAULT_SENSOR_SATURATED,
        Fault::ArmStale { .. } => FAULT_ARM_STALE,
        Fault::Heartbeat { .. } => FAULT_HEARTBEAT,
        Fault::Overruns { .. } => FAULT_OVERRUNS,
    }
}

const SAMPLE_WORDS: usize = 33;

impl Words<SAMPLE_WORDS> for Sample {
    fn to_words(&self, w: &mut [u64; SAMPLE_WORDS]) {
        w[0] = self.seq;
        w[1] = f64_to_word(self.t);
        w[2] = self.scan_id.map_or(u64::MAX, |id| id as u64);
        w[3] = self.activity.code();
        w[4] = u64::from(self.fault_code);
        for i in 0..6 {
            w[5 + i] = f64_to_word(self.q[i]);
        }
        for i in 0..3 {
            w[11 + i] = f64_to_word(self.position[i]);
        }
        for i in 0..4 {
            w[14 + i] = f64_to_word(self.quaternion[i]);
        }
        w[18] = f64_to_word(self.force_measured_n);
        w[19] = f64_to_word(self.force_ref_n);
        w[20] = f64_to_word(self.force_true_n);
        w[21] = f64_to_word(self.lateral_offset_m);
        w[22] = f64_to_word(self.progress);
        w[23] = f64_to_word(self.eta_s);
        w[24] = f64_to_word(self.update_us);
        w[25] = self.dropped;
        for i in 0..6 {
            w[26 + i] = f64_to_word(self.ft_wrench[i]);
        }
        w[32] = f64_to_word(self.stiffness_estimate_n_per_m);
    }
    fn from_words(w: &[u64; SAMPLE_WORDS]) -> Self {
        Self {
            seq: w[0],
            t: word_to_f64(w[1]),
            scan_id: (w[2] != u64::MAX).then_some(w[2] as i64),
            activity: Activity::from_code(w[3]),
            fault_code: w[4] as u16,
            q: std::array::from_fn(|i| word_to_f64(w[5 + i])),
            position: std::array::from_fn(|i| word_to_f64(w[11 + i])),
            quaternion: std::array::from_fn(|i| word_to_f64(w[14 + i])),
            force_measured_n: word_to_f64(w[18]),
            force_ref_n: word_to_f64(w[19]),
            force_true_n: word_to_f64(w[20]),
            lateral_offset_m: word_to_f64(w[21]),
            progress: word_to_f64(w[22]),
            eta_s: word_to_f64(w[23]),
            update_us: word_to_f64(w[24]),
            dropped: w[25],
            ft_wrench: std::array::from_fn(|i| word_to_f64(w[26 + i])),
            stiffness_estimate_n_per_m: word_to_f64(w[32]),
        }
    }
}

/// A ring of seqlock slots with one writer (the loop) and any number of independent readers.
pub(super) struct TelemetryRing {
    slots: Vec<SeqSlot<SAMPLE_WORDS>>,
    /// Samples written so far.
    head: AtomicU64,
}

impl TelemetryRing {
    /// Prepare (the caller): allocates every slot.
    pub(super) fn new(capacity: usize) -> Self {
        Self {
            slots: (0..capacity.max(2)).map(|_| SeqSlot::new()).collect(),
            head: AtomicU64::new(0),
        }
    }

    /// Perform (the loop): writes the next sample over the oldest. Never blocks or allocates.
    pub(super) fn push(&self, s: &Sample) {
        let h = self.head.load(Ordering::Relaxed);
        self.slots[(h % self.slots.len() as u64) as usize].write(s);
        self.head.store(h + 1, Ordering::Release);
    }

    /// Samples written so far.
    pub(super) fn head(&self) -> u64 {
        self.head.load(Ordering::Acquire)
    }

    /// Slots in the ring.
    pub(super) fn len(&self) -> u64 {
        self.slots.len() as u64
    }

    /// A reader starting at the newest sample; with `progress`, one the loop waits for at
    /// [`Speed::Max`](crate::rt::Speed::Max) (the recorder).
    pub(super) fn cursor(self: &Arc<Self>, progress: Option<Arc<AtomicU64>>) -> TelemetryCursor {
        let next = self.head().saturating_sub(1);
        if let Some(p) = &progress {
            p.store(next, Ordering::Release);
        }
        TelemetryCursor {
            ring: self.clone(),
            next,
            lost: 0,
            progress,
        }
    }
}

/// A reader's position in the telemetry. Never blocks the loop; a reader that falls more than the
/// ring's length behind skips ahead and counts what it lost.
pub struct TelemetryCursor {
    ring: Arc<TelemetryRing>,
    next: u64,
    lost: u64,
    /// Shared with the loop when this cursor gates a [`Speed::Max`] run (the recorder).
    progress: Option<Arc<AtomicU64>>,
}

/// `next()` gives the next sample if one was written since, and never blocks. The iterator is not
/// fused: after `None`, a later call may give a sample.
impl Iterator for TelemetryCursor {
    type Item = Sample;

    fn next(&mut self) -> Option<Sample> {
        let len = self.ring.slots.len() as u64;
        loop {
            let head = self.ring.head.load(Ordering::Acquire);
            if self.next >= head {
                return None;
            }
            // Keep a margin of one slot: the writer may be overwriting the oldest.
            if head - self.next >= len {
                let skip_to = head - len + 1;
                self.lost += skip_to - self.next;
                self.next = skip_to;
            }
            let slot = &self.ring.slots[(self.next % len) as usize];
            match slot.try_read::<Sample>() {
                Some((s, _)) if s.seq == self.next => {
                    self.next += 1;
                    if let Some(p) = &self.progress {
                        p.store(self.next, Ordering::Release);
                    }
                    return Some(s);
                }
                // Overwritten meanwhile (or torn): skip it.
                _ => {
                    self.lost += 1;
                    self.next += 1;
                }
            }
        }
    }
}

/// A recorder that is gone holds nothing up: the loop stops waiting for it (a stopping loop runs
/// its safe state to the end whether or not anyone still reads).
impl Drop for TelemetryCursor {
    fn drop(&mut self) {
        if let Some(p) = &self.progress {
            p.store(u64::MAX, Ordering::Release);
        }
    }
}

impl TelemetryCursor {
    /// The newest sample, skipping everything older (for displays).
    pub fn latest(&mut self) -> Option<Sample> {
        let head = self.ring.head.load(Ordering::Acquire);
        if head == 0 {
            return None;
        }
        if head > self.next + 1 {
            self.next = head - 1;
        }
        self.next()
    }

    /// Samples this cursor skipped because it fell behind.
    pub fn lost(&self) -> u64 {
        self.lost
    }
}

#[cfg(test)]
mod tests {
    use super::{Activity, Sample, SAMPLE_FIELDS};

    /// The serialised sample is the server's wire format (live streams, telemetry table,
    /// recordings): these names in this order, the activity as its lowercase name, and no truth.
    #[test]
    fn a_sample_serialises_as_the_wire_format_without_the_truth() {
        let s = Sample {
            seq: 7,
            t: 1.5,
            scan_id: Some(3),
            activity: Activity::Sweep,
            fault_code: 0,
            q: [0.0; 6],
            position: [0.1, 0.2, 0.3],
            quaternion: [1.0, 0.0, 0.0, 0.0],
            force_measured_n: 9.5,
            force_ref_n: 10.0,
            force_true_n: 9.75,
            lateral_offset_m: 0.001,
            progress: 0.5,
            eta_s: 3.0,
            update_us: 40.0,
            dropped: 0,
            ft_wrench: [0.0, 0.0, 9.5, 0.0, 0.0, 0.0],
            stiffness_estimate_n_per_m: 3000.0,
        };
        let text = serde_json::to_string(&s).expect("serialises");
        let names = SAMPLE_FIELDS;
        let at: Vec<usize> = names
            .iter()
            .map(|n| {
                text.find(&format!("\"{n}\":"))
                    .unwrap_or_else(|| panic!("no {n} in {text}"))
            })
            .collect();
        assert!(at.windows(2).all(|w| w[0] < w[1]), "order: {text}");
        assert_eq!(text.matches("\":").count(), names.len(), "{text}");
        assert!(
            !text.contains("force_true") && !text.contains("9.75"),
            "{text}"
        );
        assert!(text.contains("\"activity\":\"sweep\""), "{text}");
        for a in Activity::ALL {
            let json = serde_json::to_string(&a).expect("serialises");
            assert_eq!(json, format!("\"{}\"", a.name()));
        }
    }
}
