//! Figures of the controller's contact-stiffness estimate against the plant's truth (evaluation
//! only: the truth is read here, never in the loop).

/// The stiffness estimate over a sweep or a stroke against the truth: the contact's stiffness
/// along the probe axis in the plant (what force against indentation truly is, which the estimate
/// is compared with) and the material's local stiffness (the phantom's or board's property; the two
/// differ while only part of the face touches a curved back).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct StiffnessFigures {
    /// At the first row of the sweep (the estimate from the approach and the force ramp), N/m.
    pub estimate_start_n_per_m: f64,
    /// Truth at that row: the contact's stiffness along the probe axis, N/m.
    pub true_start_n_per_m: f64,
    /// Truth at that row: the material's, N/m.
    pub material_start_n_per_m: f64,
    /// At the last row, N/m.
    pub estimate_end_n_per_m: f64,
    /// Truth at the last row, N/m.
    pub true_end_n_per_m: f64,
    pub material_end_n_per_m: f64,
    /// `|estimate − contact truth| / contact truth` over every row: median and largest, %.
    pub error_median_pct: f64,
    pub error_max_pct: f64,
}

impl StiffnessFigures {
    /// From `(estimate, contact truth, material truth)` in time order, N/m (a missing estimate,
    /// 0, counts as 100 % off). NaN figures when there are none.
    pub fn of(rows: impl Iterator<Item = (f64, f64, f64)>) -> Self {
        let nan3 = (f64::NAN, f64::NAN, f64::NAN);
        let mut first = None;
        let mut last = nan3;
        let mut errors: Vec<f64> = Vec::new();
        for row in rows {
            first.get_or_insert(row);
            last = row;
            errors.push((row.0 - row.1).abs() / row.1 * 100.0);
        }
        errors.sort_by(f64::total_cmp);
        let first = first.unwrap_or(nan3);
        Self {
            estimate_start_n_per_m: first.0,
            true_start_n_per_m: first.1,
            material_start_n_per_m: first.2,
            estimate_end_n_per_m: last.0,
            true_end_n_per_m: last.1,
            material_end_n_per_m: last.2,
            error_median_pct: errors.get(errors.len() / 2).copied().unwrap_or(f64::NAN),
            error_max_pct: errors.last().copied().unwrap_or(f64::NAN),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_of_a_series() {
        let f = StiffnessFigures::of(
            [
                (900.0, 1000.0, 1.0),
                (1000.0, 1000.0, 2.0),
                (1300.0, 1000.0, 3.0),
            ]
            .into_iter(),
        );
        assert_eq!(
            (f.material_start_n_per_m, f.material_end_n_per_m),
            (1.0, 3.0)
        );
        assert_eq!(f.estimate_start_n_per_m, 900.0);
        assert_eq!(f.estimate_end_n_per_m, 1300.0);
        assert!((f.error_median_pct - 10.0).abs() < 1e-9);
        assert!((f.error_max_pct - 30.0).abs() < 1e-9);
        assert!(StiffnessFigures::of(std::iter::empty())
            .error_max_pct
            .is_nan());
    }
}
