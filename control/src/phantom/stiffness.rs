//! How stiff the back is under the probe face, along the spine and from patient to patient: the
//! simulator's contact model reads it at every face point; the controller never does (it
//! estimates it, see `controller::stiffness`).
//!
//! # The default profile (no `tissue_stiffness_n_per_mm` in the file)
//! ```text
//! k(s) = k_bmi · p · m(s)
//! k_bmi = clamp(4 − 0.1 (bmi − 22), 1.5, 6) N/mm     (spec::default_stiffness_n_per_mm)
//! p     = exp(U(−ln 1.25, ln 1.25)), from the phantom's seed: the patient, 0.8× to 1.25×
//! m(s)  = 0.8 over the lumbar spine (below L1's tip), 1.25 over the thoracic (above T10's),
//!         a smooth step between
//! ```
//! Soft lumbar paraspinal muscle and fascia over the stiffer thoracic cage: the lumbar back is
//! 0.64× as stiff as the thoracic. Over BMI 18 to 32 (k_bmi 4.4 to 3.0 N/mm) the local stiffness
//! ranges from 3.0 · 0.8 · 0.8 = 1.9 N/mm to 4.4 · 1.25 · 1.25 = 6.9 N/mm; over the allowed
//! BMI 15 to 60 from 0.96 to 9.4 N/mm. `tissue_stiffness_n_per_mm` in the file overrides it all
//! with one uniform stiffness.

use crate::rng::Rng;

/// The lumbar and thoracic factors of the profile `m(s)`.
pub const LUMBAR_FACTOR: f64 = 0.8;
pub const THORACIC_FACTOR: f64 = 1.25;
/// The patient factor `p` lies within `[1/PATIENT_SPREAD, PATIENT_SPREAD]`.
pub const PATIENT_SPREAD: f64 = 1.25;
/// The random stream of the phantom's seed the patient factor is drawn from.
const PATIENT_STREAM: u64 = 0x5717_f0e5;

/// The stiffness of the back along the spine, N/m under the whole probe face.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StiffnessProfile {
    lumbar_n_per_m: f64,
    thoracic_n_per_m: f64,
    /// The smooth step runs from `s_lumbar_m` (L1's tip) to `s_thoracic_m` (T10's).
    s_lumbar_m: f64,
    s_thoracic_m: f64,
}

impl StiffnessProfile {
    /// One stiffness everywhere (the file's `tissue_stiffness_n_per_mm`).
    pub fn uniform(k_n_per_m: f64) -> Self {
        Self {
            lumbar_n_per_m: k_n_per_m,
            thoracic_n_per_m: k_n_per_m,
            s_lumbar_m: 0.0,
            s_thoracic_m: 1.0,
        }
    }

    /// The default profile for a patient of stiffness `k_bmi_n_per_m` and `seed`, graded between
    /// the heights `s_l1_m` and `s_t10_m` of L1's and T10's tips.
    pub fn default_for(k_bmi_n_per_m: f64, seed: u64, s_l1_m: f64, s_t10_m: f64) -> Self {
        let p = patient_factor(seed);
        let k = k_bmi_n_per_m * p;
        Self {
            lumbar_n_per_m: k * LUMBAR_FACTOR,
            thoracic_n_per_m: k * THORACIC_FACTOR,
            s_lumbar_m: s_l1_m,
            s_thoracic_m: s_t10_m.max(s_l1_m + 1e-3),
        }
    }

    /// The stiffness at height `s` along the spine, N/m. Does not allocate.
    #[inline]
    pub fn at(&self, s: f64) -> f64 {
        let t = ((s - self.s_lumbar_m) / (self.s_thoracic_m - self.s_lumbar_m)).clamp(0.0, 1.0);
        let w = t * t * (3.0 - 2.0 * t);
        self.lumbar_n_per_m + (self.thoracic_n_per_m - self.lumbar_n_per_m) * w
    }

    /// The softest and the stiffest values, N/m.
    pub fn range(&self) -> (f64, f64) {
        (
            self.lumbar_n_per_m.min(self.thoracic_n_per_m),
            self.lumbar_n_per_m.max(self.thoracic_n_per_m),
        )
    }

    /// The mean of the lumbar and thoracic values, N/m.
    pub fn mean(&self) -> f64 {
        0.5 * (self.lumbar_n_per_m + self.thoracic_n_per_m)
    }

    /// The same profile `factor` times as stiff.
    pub fn scaled(&self, factor: f64) -> Self {
        Self {
            lumbar_n_per_m: self.lumbar_n_per_m * factor,
            thoracic_n_per_m: self.thoracic_n_per_m * factor,
            ..*self
        }
    }
}

/// The patient's factor `p` from the phantom's seed.
pub fn patient_factor(seed: u64) -> f64 {
    let mut rng = Rng::new(seed).fork(PATIENT_STREAM);
    let l = PATIENT_SPREAD.ln();
    rng.range(-l, l).exp()
}

impl StiffnessProfile {
    /// The profile of a phantom file: its `tissue_stiffness_n_per_mm` everywhere when it has one,
    /// otherwise [`StiffnessProfile::default_for`] its BMI's stiffness, its seed and the heights of
    /// L1 and T10 among the tips' `heights` (by level index).
    pub(super) fn of_spec(spec: &super::PhantomSpec, heights: &[f64]) -> Self {
        use super::Level;
        match spec.tissue_stiffness_n_per_mm {
            Some(k) => Self::uniform(k * 1000.0),
            None => Self::default_for(
                spec.stiffness_n_per_mm() * 1000.0,
                spec.seed.unwrap_or(1),
                heights[Level::L1.index()],
                heights[Level::T10.index()],
            ),
        }
    }
}

impl super::Phantom {
    /// The back's stiffness along the spine (truth).
    pub fn stiffness_profile(&self) -> &StiffnessProfile {
        &self.stiffness
    }

    /// The back's stiffness under the probe face at height `s` along the spine, N/m (truth).
    pub fn stiffness_at_n_per_m(&self, s: f64) -> f64 {
        self.stiffness.at(s)
    }

    /// Makes the whole back `factor` times as stiff (for evaluations over stiffness; `factor` > 0).
    pub fn scale_stiffness(&mut self, factor: f64) {
        self.stiffness = self.stiffness.scaled(factor);
        self.material.stiffness_n_per_m = self.stiffness.mean();
        self.surface = super::BackSurface::new(self);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn soft_lumbar_stiff_thoracic_and_patients_differ() {
        let p = StiffnessProfile::default_for(4000.0, 1, 0.15, 0.25);
        let f = patient_factor(1);
        assert!((p.at(0.0) - 4000.0 * f * 0.8).abs() < 1e-9);
        assert!((p.at(0.4) - 4000.0 * f * 1.25).abs() < 1e-9);
        let mid = p.at(0.2);
        assert!(p.at(0.0) < mid && mid < p.at(0.4));
        let factors: Vec<f64> = (1..=20).map(patient_factor).collect();
        assert!(factors.iter().all(|f| (0.8..=1.25).contains(f)));
        let (lo, hi) = factors
            .iter()
            .fold((f64::MAX, 0.0f64), |(a, b), f| (a.min(*f), b.max(*f)));
        assert!(hi / lo > 1.3, "patients barely differ: {lo}..{hi}");
        let u = StiffnessProfile::uniform(2500.0);
        assert_eq!((u.at(0.0), u.at(0.4)), (2500.0, 2500.0));
        assert_eq!(p.scaled(2.0).at(0.3), 2.0 * p.at(0.3));
    }
}
