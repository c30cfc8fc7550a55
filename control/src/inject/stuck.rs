//! The stuck detector: a [`DetectionFilter`] on the ultrasound machine's output.

use crate::service::{DetectionFilter, Steer};
use std::sync::atomic::{AtomicU64, Ordering};

/// A detector locked onto a wrong structure: of every frame taken from the onset on, the loop is
/// told of a process `offset_m` aside, with full confidence. Deciding by the frame's own time keeps
/// a batch run deterministic: the onset is set on the loop's thread before that frame is requested.
pub struct StuckDetector {
    offset_m: f64,
    /// Loop time of the onset, as `f64` bits (infinite until then).
    onset: AtomicU64,
}

impl StuckDetector {
    pub(super) fn new(offset_m: f64) -> Self {
        Self {
            offset_m,
            onset: AtomicU64::new(f64::INFINITY.to_bits()),
        }
    }

    /// The fault begins at loop time `t` (the decorator, on the loop's thread).
    pub(super) fn begin(&self, t: f64) {
        self.onset.store(t.to_bits(), Ordering::Release);
    }
}

impl DetectionFilter for StuckDetector {
    fn filter(&self, t_frame: f64, steer: &mut Steer) {
        let onset = f64::from_bits(self.onset.load(Ordering::Acquire));
        if t_frame >= onset {
            steer.offset_m = self.offset_m;
            steer.confidence = 1.0;
        }
    }
}
