//! The force cap: a measured pressing force `f > f_cap` on two consecutive distinct sensor samples
//! faults ([`Fault::ForceLimit`]), and the safe state then backs the probe off at once. One sample
//! above the cap is noise or a spike; two are a press. Real-time: no allocation, no panic.

use super::Fault;

/// Consecutive sensor samples above the cap, and the last sample counted.
#[derive(Debug, Clone)]
pub struct ForceCap {
    cap_n: f64,
    above: u32,
    seq: Option<u64>,
}

/// Samples above the cap in a row that fault.
const SAMPLES_TO_FAULT: u32 = 2;

impl ForceCap {
    pub fn new(cap_n: f64) -> Self {
        Self {
            cap_n,
            above: 0,
            seq: None,
        }
    }

    /// Counts the sample `seq` with pressing force `force_n` (a sample seen before is not counted
    /// again); the fault once two in a row were above the cap.
    pub fn check(&mut self, seq: u64, force_n: f64) -> Result<(), Fault> {
        if self.seq != Some(seq) {
            self.seq = Some(seq);
            if force_n > self.cap_n {
                self.above += 1;
            } else {
                self.above = 0;
            }
        }
        if self.above >= SAMPLES_TO_FAULT {
            return Err(Fault::ForceLimit { force_n });
        }
        Ok(())
    }

    /// Forgets the samples counted (after the safe state is left).
    pub fn reset(&mut self) {
        self.above = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_distinct_samples_in_a_row_above_the_cap_fault() {
        let mut cap = ForceCap::new(20.0);
        assert!(cap.check(1, 21.0).is_ok());
        assert!(cap.check(1, 21.0).is_ok(), "the same sample twice is one");
        assert!(
            cap.check(2, 19.0).is_ok(),
            "a sample below resets the count"
        );
        assert!(cap.check(3, 21.0).is_ok());
        assert_eq!(cap.check(4, 22.0), Err(Fault::ForceLimit { force_n: 22.0 }));
    }
}
