//! The loop's I/O with the hardware, and its watchdog: what a cycle reads from the arm and the
//! sensor, the command it writes, and the loop's own checks of what any backend delivers (sensor and
//! arm freshness, saturation). Used by the service's cycle and by the experiments' own loops.
//!
//! Everything here is real-time unless its doc says otherwise: no allocation, no blocking.

use crate::controller::{Controller, Fault};
use crate::hardware::{ArmCommand, ArmState, CycleStatus, Hardware, Truth, WrenchSample};

/// `Fault::External` codes of a hardware link that broke or timed out, and of a reading that was
/// not finite or out of the device's range (a device's own error code is passed through).
pub const FAULT_DISCONNECTED: u16 = 0xD1;
pub const FAULT_INVALID_DATA: u16 = 0xD2;

/// What a cycle exchanges with the hardware each period: the state read, the command to write, the
/// simulator's ground truth, and a hardware fault waiting for the supervisor.
pub(crate) struct HardwareIo {
    pub arm: ArmState,
    pub ft: WrenchSample,
    pub command: ArmCommand,
    pub truth: Option<Truth>,
    fault: Option<CycleStatus>,
    watchdog: Option<Watchdog>,
    /// A fault the watchdog found, for the next update; and whether it has found one since it was
    /// last rearmed.
    watched: Option<Fault>,
    latched: bool,
    ft_seq: u64,
    ft_fresh_t: f64,
    arm_fresh_t: f64,
    /// The last statuses the arm and the sensor returned.
    pub arm_status: CycleStatus,
    pub sensor_status: CycleStatus,
}

/// The loop's own checks of what the hardware delivers, whatever the backend (the drivers have
/// theirs too; the simulator's devices never time out by themselves).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Watchdog {
    /// No new force/torque sample for longer than this is a fault, s.
    pub sensor_timeout_s: f64,
    /// No fresh arm state for longer than this is a fault, s.
    pub arm_timeout_s: f64,
    /// A force axis at or above this magnitude is saturated, N; a torque axis, N·m.
    pub saturation_n: f64,
    pub saturation_nm: f64,
}

impl Default for Watchdog {
    /// The FT300 streams at 100 Hz and the xArm reports at 100 Hz: three periods each. The FT300
    /// saturates at ±32767 counts (327.67 N, 32.767 N·m); a reading within 2 % of that is taken as
    /// saturated, since the device's zeroing has been taken off it.
    fn default() -> Self {
        use crate::hw::ft300_proto::{FORCE_N_PER_COUNT, SATURATED_COUNTS, TORQUE_N_M_PER_COUNT};
        let full_scale = SATURATED_COUNTS as f64;
        Self {
            sensor_timeout_s: 0.030,
            arm_timeout_s: 0.030,
            saturation_n: 0.98 * full_scale * FORCE_N_PER_COUNT,
            saturation_nm: 0.98 * full_scale * TORQUE_N_M_PER_COUNT,
        }
    }
}

impl HardwareIo {
    pub fn new(joints: usize) -> Self {
        Self {
            arm: ArmState::new(joints),
            ft: WrenchSample::default(),
            command: ArmCommand::Hold,
            truth: None,
            fault: None,
            watchdog: None,
            watched: None,
            latched: false,
            ft_seq: u64::MAX,
            ft_fresh_t: f64::NAN,
            arm_fresh_t: f64::NAN,
            arm_status: CycleStatus::Stale,
            sensor_status: CycleStatus::Stale,
        }
    }

    /// Checks every reading against `w` from now on.
    pub fn with_watchdog(mut self, w: Watchdog) -> Self {
        self.watchdog = Some(w);
        self
    }

    /// The watchdog's view of this cycle's readings: freshness of the sensor sample and of the arm
    /// state (the arm's read returned `Ok`), and saturation. Real-time.
    pub fn watch(&mut self, t: f64) {
        let Some(w) = self.watchdog else { return };
        let arm_ok = self.arm_status == CycleStatus::Ok;
        // One fault per stop: once one is found the loop is in its safe state for it, and the
        // clocks go on for the checks before the next scan.
        let mut found = None;
        // Every tick, whether or not the sample is new: nothing saturated reaches the controller.
        for (axis, v) in self.ft.wrench.iter().enumerate() {
            let limit = if axis < 3 {
                w.saturation_n
            } else {
                w.saturation_nm
            };
            if v.abs() >= limit && found.is_none() {
                found = Some(Fault::SensorSaturated {
                    axis: axis as u8,
                    value: *v,
                });
            }
        }
        if self.ft.seq != self.ft_seq {
            self.ft_seq = self.ft.seq;
            self.ft_fresh_t = t;
        } else if t - self.ft_fresh_t > w.sensor_timeout_s && found.is_none() {
            found = Some(Fault::SensorSilent {
                ms: (t - self.ft_fresh_t) * 1e3,
            });
        }
        if arm_ok || self.arm_fresh_t.is_nan() {
            self.arm_fresh_t = t;
        } else if t - self.arm_fresh_t > w.arm_timeout_s && found.is_none() {
            found = Some(Fault::ArmStale {
                ms: (t - self.arm_fresh_t) * 1e3,
            });
        }
        if !self.latched && self.watched.is_none() {
            self.watched = found;
        }
    }

    /// Why a scan cannot start on this hardware now, if it cannot: the arm or the sensor in
    /// fault, or the sensor silent.
    pub fn not_ready(&self, t: f64) -> Option<&'static str> {
        if self.arm_status.is_fault() {
            return Some("the arm reports a fault: clear its error and enable it first");
        }
        if self.sensor_status.is_fault() {
            return Some("the force sensor reports a fault");
        }
        let timeout = self.watchdog.map_or(f64::INFINITY, |w| w.sensor_timeout_s);
        let age = t - self.ft_fresh_t;
        if age.is_nan() || age > timeout {
            return Some("the force sensor sends no data");
        }
        None
    }

    /// Starts the watchdog's clocks again (after a stop: a new scan does not inherit the silence
    /// that faulted the last one).
    pub fn rearm(&mut self, t: f64) {
        self.arm_fresh_t = t;
        self.watched = None;
        self.latched = false;
    }

    /// Reads the arm and the sensor at `t`, remembering a fault and the statuses. Real-time.
    pub fn read<H: Hardware + ?Sized>(&mut self, t: f64, hw: &mut H) {
        let arm = hw.read_arm(t, &mut self.arm);
        if arm.is_fault() {
            self.fault = Some(arm);
        }
        let s = hw.read_sensor(t, &mut self.ft);
        if s.is_fault() {
            self.fault = Some(s);
        }
        self.arm_status = arm;
        self.sensor_status = s;
        self.truth = hw.truth();
    }

    /// Writes this period's command, remembering a fault. Real-time.
    pub fn write<H: Hardware + ?Sized>(&mut self, t: f64, hw: &mut H) {
        let s = hw.write_arm(t, &self.command);
        if s.is_fault() {
            self.fault = Some(s);
        }
    }

    /// The hardware's fault since the last call, if any: the watchdog's finding first, else a
    /// device's status. The caller enters the safe state for it. Real-time.
    pub fn take_fault(&mut self) -> Option<Fault> {
        if let Some(f) = self.watched.take() {
            self.latched = true;
            self.fault = None;
            return Some(f);
        }
        let status = self.fault.take()?;
        let code = match status {
            CycleStatus::DeviceError(c) => c,
            CycleStatus::Disconnected => FAULT_DISCONNECTED,
            CycleStatus::InvalidData => FAULT_INVALID_DATA,
            CycleStatus::Ok | CycleStatus::Stale => 1,
        };
        Some(Fault::External { code })
    }
}

/// After the back-off, the time the arm is given to settle before a stopped run ends, s.
pub(crate) const SAFE_STATE_SETTLE_S: f64 = 0.5;

/// Whether a run in its safe state has had time to ramp the force down and back the probe off (then
/// it ends); `fault_t` remembers when the safe state began.
pub(crate) fn safe_state_done(controller: &Controller, t: f64, fault_t: &mut Option<f64>) -> bool {
    let t_fault = *fault_t.get_or_insert(t);
    t > t_fault + controller.config().safe.back_off_s() + SAFE_STATE_SETTLE_S
}
