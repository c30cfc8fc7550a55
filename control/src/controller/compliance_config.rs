//! The `[controller.compliance]` table of the servo compliance (`compliance.rs`), apart from the
//! law so that the controller's configuration does not import the law (which imports the
//! reference's gains, which import the configuration).

use serde::Deserialize;

/// The `[controller.compliance]` table.
#[derive(Debug, Clone, Copy, Deserialize, serde::Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ComplianceConfig {
    /// Virtual mass of the probe's tangential motion, kg; 0 turns the compliance off (the free
    /// directions are then position-controlled, as before).
    pub mass_kg: f64,
    /// Virtual inertia of its rotation, kg·m².
    pub inertia_kg_m2: f64,
    /// Damping ratio `ζ` of `D = 2ζ√(M K)`.
    pub damping_ratio: f64,
    /// Capacity of the energy tank, J (it starts full).
    pub tank_capacity_j: f64,
    /// Cut-off of the first-order low-pass the controller puts on the sensed wrench before it
    /// reaches the law (the sensor's moment noise would otherwise jitter the tilt), Hz.
    pub wrench_filter_hz: f64,
}

impl Default for ComplianceConfig {
    fn default() -> Self {
        Self {
            mass_kg: 4.0,
            inertia_kg_m2: 0.01,
            damping_ratio: 1.0,
            tank_capacity_j: 0.005,
            wrench_filter_hz: 4.0,
        }
    }
}

impl ComplianceConfig {
    /// The first field that is out of range, with the reason.
    pub fn check(&self) -> Result<(), (&'static str, &'static str)> {
        let ok = |v: f64| v.is_finite() && v >= 0.0;
        if !ok(self.mass_kg) {
            return Err(("compliance.mass_kg", "must be finite and ≥ 0"));
        }
        if self.mass_kg > 0.0 && !(self.inertia_kg_m2.is_finite() && self.inertia_kg_m2 > 0.0) {
            return Err(("compliance.inertia_kg_m2", "must be finite and > 0"));
        }
        if !(self.damping_ratio.is_finite() && self.damping_ratio > 0.0) {
            return Err(("compliance.damping_ratio", "must be finite and > 0"));
        }
        if !(self.wrench_filter_hz.is_finite() && self.wrench_filter_hz > 0.0) {
            return Err(("compliance.wrench_filter_hz", "must be finite and > 0"));
        }
        if !ok(self.tank_capacity_j) {
            return Err(("compliance.tank_capacity_j", "must be finite and ≥ 0"));
        }
        Ok(())
    }

    /// Whether the compliance acts.
    pub fn enabled(&self) -> bool {
        self.mass_kg > 0.0
    }
}
