//! Configured numbers checked against their allowed ranges, with an error that names the field.

use std::fmt;

/// A configured number that is not finite or lies outside its allowed range `[lo, hi]`: the
/// field, with its table when it has one (`guidance.speed_m_per_s`), the value and the range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutOfRange {
    /// The table the field belongs to (`""`: the caller names the table).
    pub table: &'static str,
    pub field: &'static str,
    pub value: f64,
    pub lo: f64,
    pub hi: f64,
}

impl OutOfRange {
    /// `Ok` when `value` is finite and within `[lo, hi]`.
    pub fn check(
        table: &'static str,
        field: &'static str,
        value: f64,
        lo: f64,
        hi: f64,
    ) -> Result<(), OutOfRange> {
        if value.is_finite() && value >= lo && value <= hi {
            Ok(())
        } else {
            Err(OutOfRange {
                table,
                field,
                value,
                lo,
                hi,
            })
        }
    }
}

impl fmt::Display for OutOfRange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if !self.table.is_empty() {
            write!(f, "{}.", self.table)?;
        }
        write!(
            f,
            "{}: {} is outside [{}, {}]",
            self.field, self.value, self.lo, self.hi
        )
    }
}

impl std::error::Error for OutOfRange {}

#[cfg(test)]
mod tests {
    use super::OutOfRange;

    #[test]
    fn names_the_field_and_refuses_what_is_not_a_number() {
        assert!(OutOfRange::check("t", "x", 1.0, 1.0, 2.0).is_ok());
        assert!(OutOfRange::check("t", "x", 2.0, 1.0, 2.0).is_ok());
        let e = OutOfRange::check("t", "x", 2.5, 1.0, 2.0).unwrap_err();
        assert_eq!(e.to_string(), "t.x: 2.5 is outside [1, 2]");
        let e = OutOfRange::check("", "y", f64::NAN, 0.0, 1.0).unwrap_err();
        assert_eq!(e.to_string(), "y: NaN is outside [0, 1]");
    }
}
