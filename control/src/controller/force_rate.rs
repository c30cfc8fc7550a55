//! The pressing force's rate, `ḟ ≈ (f_k − f_{k−1}) / max(t_k − t_{k−1}, 10 ms)`, between distinct
//! sensor samples: the yield reflex's estimate of how fast the surface comes at the probe.
//!
//! The difference is taken over at least the FT300's 10 ms period: through a driver, samples can
//! arrive in bursts with timestamps close together, and a difference over a millisecond would read
//! as a surface coming at metres per second. Samples more than 50 ms apart (or out of order) give
//! no rate. Real-time: no allocation, no panic.

/// The shortest time the pressing force's rate is taken over, s (the FT300 streams at 100 Hz).
const MIN_RATE_DT_S: f64 = 0.01;

/// The longest gap between two samples a rate is taken over, s.
const MAX_RATE_DT_S: f64 = 0.05;

/// The rate between the last two samples, and the last sample's sequence number, time and force.
#[derive(Debug, Clone)]
pub struct ForceRate {
    rate_n_per_s: f64,
    seq: Option<u64>,
    t_s: f64,
    force_n: f64,
}

impl Default for ForceRate {
    fn default() -> Self {
        Self::new()
    }
}

impl ForceRate {
    pub fn new() -> Self {
        Self {
            rate_n_per_s: 0.0,
            seq: None,
            t_s: 0.0,
            force_n: 0.0,
        }
    }

    /// Takes the pressing force `force_n` of the sample `seq` measured at `t_s` (a sample seen
    /// before changes nothing) and returns the current rate, N/s.
    pub fn update(&mut self, seq: u64, t_s: f64, force_n: f64) -> f64 {
        if self.seq == Some(seq) {
            return self.rate_n_per_s;
        }
        let dt_s = t_s - self.t_s;
        self.rate_n_per_s = if self.seq.is_some() && dt_s > 0.0 && dt_s < MAX_RATE_DT_S {
            (force_n - self.force_n) / dt_s.max(MIN_RATE_DT_S)
        } else {
            0.0
        };
        self.seq = Some(seq);
        self.t_s = t_s;
        self.force_n = force_n;
        self.rate_n_per_s
    }

    /// The rate at the last sample, N/s.
    pub fn rate_n_per_s(&self) -> f64 {
        self.rate_n_per_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rate_is_taken_between_distinct_samples_over_at_least_ten_ms() {
        let mut r = ForceRate::new();
        assert_eq!(r.update(1, 0.0, 5.0), 0.0, "one sample has no rate");
        assert!((r.update(2, 0.01, 6.0) - 100.0).abs() < 1e-9);
        assert!(
            (r.update(2, 0.011, 9.0) - 100.0).abs() < 1e-9,
            "same sample"
        );
        // A burst 1 ms apart counts as 10 ms.
        assert!((r.update(3, 0.011, 6.5) - 50.0).abs() < 1e-9);
        // A gap of 60 ms gives no rate.
        assert_eq!(r.update(4, 0.071, 20.0), 0.0);
    }
}
