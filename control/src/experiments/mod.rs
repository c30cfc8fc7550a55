//! Whole experiments on the embedded simulator, driven by the real-time loop exactly as a clinical
//! run would be: they measure what the paper measured.
pub mod board;
pub mod demonstrate;
pub mod scan;

use crate::controller::{Controller, Fault};
use crate::hardware::{ArmCommand, ArmState, CycleStatus, Hardware, Truth, WrenchSample};

/// `Fault::External` codes of a hardware link that broke or timed out, and of a reading that was
/// not finite or out of the device's range (a device's own error code is passed through).
pub const FAULT_DISCONNECTED: u16 = 0xD1;
pub const FAULT_INVALID_DATA: u16 = 0xD2;

/// What an experiment's cycle exchanges with the hardware each period: the state read, the command
/// to write, the simulator's ground truth, and a hardware fault waiting for the next update.
pub(crate) struct HardwareIo {
    pub arm: ArmState,
    pub ft: WrenchSample,
    pub command: ArmCommand,
    pub truth: Option<Truth>,
    fault: Option<CycleStatus>,
}

impl HardwareIo {
    pub fn new(joints: usize) -> Self {
        Self {
            arm: ArmState::new(joints),
            ft: WrenchSample::default(),
            command: ArmCommand::Hold,
            truth: None,
            fault: None,
        }
    }

    /// Reads the arm and the sensor at `t`, remembering a fault.
    pub fn read<H: Hardware + ?Sized>(&mut self, t: f64, hw: &mut H) {
        let s = hw.arm().read(t, &mut self.arm);
        if s.is_fault() {
            self.fault = Some(s);
        }
        let s = hw.sensor().read(t, &mut self.ft);
        if s.is_fault() {
            self.fault = Some(s);
        }
        self.truth = hw.truth();
    }

    /// Writes this period's command, remembering a fault.
    pub fn write<H: Hardware + ?Sized>(&mut self, t: f64, hw: &mut H) {
        let s = hw.arm().write(t, &self.command);
        if s.is_fault() {
            self.fault = Some(s);
        }
    }

    /// A hardware fault seen since the last update sends the controller to its safe state and is
    /// returned, for the caller to record.
    pub fn apply_fault(&mut self, controller: &mut Controller, t: f64) -> Option<Fault> {
        let status = self.fault.take()?;
        let code = match status {
            CycleStatus::DeviceError(c) => c,
            CycleStatus::Disconnected => FAULT_DISCONNECTED,
            CycleStatus::InvalidData => FAULT_INVALID_DATA,
            CycleStatus::Ok | CycleStatus::Stale => 1,
        };
        Some(controller.enter_safe_state(t, Fault::External { code }))
    }
}

/// Appends to a record whose capacity was reserved before the loop: full means dropped, never a
/// reallocation on the real-time thread.
pub(crate) fn push_bounded<T>(record: &mut Vec<T>, value: T) {
    if record.len() < record.capacity() {
        record.push(value);
    }
}

/// Whether a run in its safe state has had time to ramp the force down and back the probe off (then
/// it ends); `fault_t` remembers when the safe state began.
pub(crate) fn safe_state_done(controller: &Controller, t: f64, fault_t: &mut Option<f64>) -> bool {
    let t_fault = *fault_t.get_or_insert(t);
    let sc = &controller.config().safe;
    t > t_fault + sc.force_ramp_s + sc.retract_distance_m / sc.retract_speed_m_per_s.max(1e-6) + 0.5
}
