//! The xArm's own protections, which hold when the host is gone: collision detection, reduced mode
//! (a TCP speed limit) and the safety boundary (a box the TCP may not leave, "fence mode"). Pure
//! codecs of their registers and the `[hardware.xarm.protection]` table; the driver
//! ([`super::xarm_driver`]) sets them at connect, the virtual arm (`super::xarm_emulator`)
//! stores and enforces them.
//!
//! Checked against UFACTORY's Python SDK 1.18.4/1.18.5, named as the SDK names them:
//! - `set_collision_sensitivity(value)` → `set_collis_sens`: register 37, one byte 0–5 (0: off);
//!   the SDK reads the value back from the rich report (byte 131), there is no getter register;
//! - `set_reduced_max_tcp_speed(mm/s)` → `set_reduced_linespeed`: register 47, one `f32` LE;
//! - `set_reduced_tcp_boundary([x_max, x_min, y_max, y_min, z_max, z_min])` → `set_xyz_limits`:
//!   register 52, six `i32` LE in mm (the SDK puts each pair's larger value first);
//! - `set_fence_mode(on)` → `set_fence_on`: register 59, one byte (the boundary is enforced while on);
//! - `set_reduced_mode(on)` → register 50, one byte (the reduced speeds apply while on);
//!   `get_reduced_mode` → register 49, one byte;
//! - `get_reduced_states` → register 53, 79 bytes from firmware 1.2.11: reduced mode on (u8), the
//!   boundary as six `i16` **big-endian** (`BytesData.to_s16_list`), TCP speed and joint speed
//!   (`f32` LE), fourteen joint-range `f32` LE, fence on (u8), collision rebound (u8).
//!
//! What the real controller does when one trips (the SDK's `ControllerErrorCodeMap`): C31
//! "Collision Caused Abnormal Current", C35 "Safety Boundary Limit", C60 "Linear speed exceeded
//! limit in servo_j mode" (limit: the maximum TCP speed times the linear speed limit factor, 1.2
//! by default, `set_linear_spd_limit_factor`). Each stops the arm (state 4) until the error is
//! cleaned.

use super::xarm_proto::{get_f32s, put_f32s, FrameError};
use crate::bounds::OutOfRange;

/// Registers (the SDK's `XCONF.UxbusReg`).
pub mod reg {
    pub const SET_COLLIS_SENS: u8 = 37;
    pub const SET_REDUCED_TRSV: u8 = 47;
    pub const GET_REDUCED_MODE: u8 = 49;
    pub const SET_REDUCED_MODE: u8 = 50;
    pub const SET_LIMIT_XYZ: u8 = 52;
    pub const GET_REDUCED_STATE: u8 = 53;
    pub const SET_FENCE_ON: u8 = 59;
}

/// The servo-mode TCP speed limit is the maximum TCP speed times this factor (the SDK's
/// `set_linear_spd_limit_factor`, "default is 1.2").
pub const SERVOJ_SPEED_LIMIT_FACTOR: f64 = 1.2;

/// Length of `get_reduced_states`' reply data (firmware 1.2.11 and later).
pub const REDUCED_STATES_LEN: usize = 79;

/// The safety boundary, integer mm in the base frame, as the arm stores it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TcpBoundaryMm {
    pub min: [i32; 3],
    pub max: [i32; 3],
}

impl TcpBoundaryMm {
    /// The largest integer-mm box inside `[min_m, max_m]`: rounded inwards, so the arm's limit is
    /// never looser than the controller's workspace box.
    pub fn inside_box_m(min_m: &[f64; 3], max_m: &[f64; 3]) -> Self {
        Self {
            min: std::array::from_fn(|k| (min_m[k] * 1000.0 - 1e-6).ceil() as i32),
            max: std::array::from_fn(|k| (max_m[k] * 1000.0 + 1e-6).floor() as i32),
        }
    }

    /// Whether the point `p` (m, base frame) is inside, bounds included.
    pub fn contains_m(&self, p: &[f64; 3]) -> bool {
        (0..3).all(|k| {
            let mm = p[k] * 1000.0;
            mm.is_finite() && mm >= f64::from(self.min[k]) && mm <= f64::from(self.max[k])
        })
    }

    /// `set_xyz_limits`' params: `[x_max, x_min, y_max, y_min, z_max, z_min]`, `i32` LE.
    pub fn encode_limits(&self, out: &mut [u8; 24]) {
        for k in 0..3 {
            out[8 * k..8 * k + 4].copy_from_slice(&self.max[k].to_le_bytes());
            out[8 * k + 4..8 * k + 8].copy_from_slice(&self.min[k].to_le_bytes());
        }
    }

    /// Decodes `set_xyz_limits`' params (see [`Self::is_ordered`] for a usable box).
    pub fn decode_limits(p: &[u8]) -> Result<Self, FrameError> {
        if p.len() != 24 {
            return Err(FrameError::PayloadSize {
                expected: 24,
                got: p.len(),
            });
        }
        let at =
            |i: usize| i32::from_le_bytes([p[4 * i], p[4 * i + 1], p[4 * i + 2], p[4 * i + 3]]);
        Ok(Self {
            max: [at(0), at(2), at(4)],
            min: [at(1), at(3), at(5)],
        })
    }

    /// Whether every axis has its maximum at or above its minimum (the SDK always sends the larger
    /// value of each pair first).
    pub fn is_ordered(&self) -> bool {
        (0..3).all(|k| self.max[k] >= self.min[k])
    }

    /// The SDK's default "no boundary" (`[9999, -9999, …]`).
    pub fn unlimited() -> Self {
        Self {
            min: [-9999; 3],
            max: [9999; 3],
        }
    }
}

/// What `get_reduced_states` returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReducedStates {
    pub reduced_mode: bool,
    pub boundary: TcpBoundaryMm,
    pub tcp_speed_mm_s: f32,
    pub joint_speed_rad_s: f32,
    /// `[min, max]` per joint, rad, seven joints.
    pub joint_range_rad: [f32; 14],
    pub fence_mode: bool,
    pub collision_rebound: bool,
}

impl ReducedStates {
    /// The 79-byte reply data. The boundary travels as `i16` (the arm's reach is well inside it).
    pub fn encode(&self, out: &mut [u8; REDUCED_STATES_LEN]) {
        out[0] = u8::from(self.reduced_mode);
        let b = &self.boundary;
        let pairs = [b.max[0], b.min[0], b.max[1], b.min[1], b.max[2], b.min[2]];
        for (i, v) in pairs.iter().enumerate() {
            let v16 = (*v).clamp(i32::from(i16::MIN), i32::from(i16::MAX)) as i16;
            out[1 + 2 * i..3 + 2 * i].copy_from_slice(&v16.to_be_bytes());
        }
        let _ = put_f32s(
            &mut out[13..21],
            &[self.tcp_speed_mm_s, self.joint_speed_rad_s],
        );
        let _ = put_f32s(&mut out[21..77], &self.joint_range_rad);
        out[77] = u8::from(self.fence_mode);
        out[78] = u8::from(self.collision_rebound);
    }

    pub fn decode(d: &[u8]) -> Result<Self, FrameError> {
        if d.len() < REDUCED_STATES_LEN {
            return Err(FrameError::PayloadSize {
                expected: REDUCED_STATES_LEN,
                got: d.len(),
            });
        }
        let s16 = |i: usize| i32::from(i16::from_be_bytes([d[1 + 2 * i], d[2 + 2 * i]]));
        let mut speeds = [0f32; 2];
        get_f32s(&d[13..21], &mut speeds)?;
        let mut joint_range_rad = [0f32; 14];
        get_f32s(&d[21..77], &mut joint_range_rad)?;
        Ok(Self {
            reduced_mode: d[0] != 0,
            boundary: TcpBoundaryMm {
                max: [s16(0), s16(2), s16(4)],
                min: [s16(1), s16(3), s16(5)],
            },
            tcp_speed_mm_s: speeds[0],
            joint_speed_rad_s: speeds[1],
            joint_range_rad,
            fence_mode: d[77] != 0,
            collision_rebound: d[78] != 0,
        })
    }
}

/// The protections the driver sets at connect (`[hardware.xarm.protection]`). The boundary is
/// not configured here: it is the controller's workspace box (`[controller.limits]`), handed to
/// the driver by whoever opens it ([`super::config::HardwareConfig::open`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct XArmProtection {
    /// Set the protections at connect (off only for an arm whose protections are managed
    /// elsewhere; the operator then answers for them).
    pub enabled: bool,
    /// `set_collision_sensitivity`, 1 (least sensitive) to 5. The contact force of a scan is an
    /// external force too: the default, 5, lets the virtual arm stop above 35 N (see
    /// `xarm_emulator`), above the controller's force cap (at most 25 N) and the rigid surface
    /// jump's 28 N peak.
    pub collision_sensitivity: u8,
    /// `set_reduced_max_tcp_speed`, mm/s; servo targets faster than 1.2 times this stop the arm
    /// (C60). Above the controller's fastest motion (the yield reflex, at most
    /// `yield_max_speed_m_per_s`, 0.5 m/s by default), or the arm stops where the controller backs
    /// off.
    pub reduced_max_tcp_speed_mm_s: f64,
}

impl Default for XArmProtection {
    fn default() -> Self {
        Self {
            enabled: true,
            collision_sensitivity: 5,
            reduced_max_tcp_speed_mm_s: 500.0,
        }
    }
}

impl XArmProtection {
    pub fn validate(&self) -> Result<(), ProtectionError> {
        if !(1..=5).contains(&self.collision_sensitivity) {
            return Err(ProtectionError::Sensitivity(self.collision_sensitivity));
        }
        OutOfRange::check(
            "protection",
            "reduced_max_tcp_speed_mm_s",
            self.reduced_max_tcp_speed_mm_s,
            1.0,
            1000.0,
        )?;
        Ok(())
    }
}

/// Why an [`XArmProtection`] or a workspace box for the arm is not usable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtectionError {
    #[error("protection.collision_sensitivity: {0} is outside [1, 5]")]
    Sensitivity(u8),
    #[error(transparent)]
    Range(#[from] OutOfRange),
    #[error("the workspace box {min_m:?}..{max_m:?} m holds no whole millimetre on some axis")]
    EmptyBox { min_m: [f64; 3], max_m: [f64; 3] },
}

/// The workspace box as the arm's boundary, refused when rounding inwards leaves nothing.
pub fn boundary_of_box(
    min_m: &[f64; 3],
    max_m: &[f64; 3],
) -> Result<TcpBoundaryMm, ProtectionError> {
    let b = TcpBoundaryMm::inside_box_m(min_m, max_m);
    let finite = min_m
        .iter()
        .chain(max_m)
        .all(|x| x.is_finite() && x.abs() < 30.0);
    if !finite || (0..3).any(|k| b.max[k] <= b.min[k]) {
        return Err(ProtectionError::EmptyBox {
            min_m: *min_m,
            max_m: *max_m,
        });
    }
    Ok(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_travel_as_the_sdk_sends_them() {
        // set_reduced_tcp_boundary([700, 300, 200, -200, 550, -50]) → set_xyz_limits.
        let b = TcpBoundaryMm::inside_box_m(&[0.30, -0.20, -0.05], &[0.70, 0.20, 0.55]);
        assert_eq!((b.min, b.max), ([300, -200, -50], [700, 200, 550]));
        let mut p = [0u8; 24];
        b.encode_limits(&mut p);
        assert_eq!(&p[0..4], &700i32.to_le_bytes());
        assert_eq!(&p[4..8], &300i32.to_le_bytes());
        assert_eq!(&p[20..24], &(-50i32).to_le_bytes());
        assert_eq!(TcpBoundaryMm::decode_limits(&p).expect("valid"), b);
        assert!(TcpBoundaryMm::decode_limits(&p[..20]).is_err());
        // Inward rounding: 0.3004 m gives 301 mm, 0.6999 m 699 mm.
        let r = TcpBoundaryMm::inside_box_m(&[0.3004, 0.0, 0.0], &[0.6999, 0.1, 0.1]);
        assert_eq!((r.min[0], r.max[0]), (301, 699));
        assert!(b.contains_m(&[0.5, 0.0, 0.1]) && !b.contains_m(&[0.5, 0.21, 0.1]));
        assert!(boundary_of_box(&[0.5, 0.0, 0.0], &[0.5004, 0.1, 0.1]).is_err());
    }

    #[test]
    fn reduced_states_round_trip_at_the_sdk_offsets() {
        let s = ReducedStates {
            reduced_mode: true,
            boundary: TcpBoundaryMm::inside_box_m(&[0.30, -0.20, -0.05], &[0.70, 0.20, 0.55]),
            tcp_speed_mm_s: 500.0,
            joint_speed_rad_s: 2.5,
            joint_range_rad: [0.5; 14],
            fence_mode: true,
            collision_rebound: false,
        };
        let mut d = [0u8; REDUCED_STATES_LEN];
        s.encode(&mut d);
        // The SDK: ret[2:14] (data 1..13) six big-endian i16, ret[14:22] two f32.
        assert_eq!(&d[1..3], &700i16.to_be_bytes());
        assert_eq!(&d[13..17], &500f32.to_le_bytes());
        assert_eq!((d[77], d[78]), (1, 0));
        assert_eq!(ReducedStates::decode(&d).expect("valid"), s);
    }

    #[test]
    fn protection_table_is_checked() {
        assert!(XArmProtection::default().validate().is_ok());
        let bad = XArmProtection {
            collision_sensitivity: 0,
            ..XArmProtection::default()
        };
        assert!(bad.validate().is_err());
        let slow = XArmProtection {
            reduced_max_tcp_speed_mm_s: 0.0,
            ..XArmProtection::default()
        };
        assert!(slow.validate().is_err());
    }
}
