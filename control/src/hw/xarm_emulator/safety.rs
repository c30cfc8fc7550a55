//! The virtual arm's own protections (see [`crate::hw::xarm_safety`] for the registers): it stores
//! what the host sets and enforces it on every target and every physics step, as the real
//! controller does, whether or not a host is still connected.
//!
//! - Safety boundary (fence mode on): a servo target, or a joint-velocity step, that puts the TCP
//!   outside the boundary raises C35 and stops the arm where it is.
//! - Reduced mode on: a servo target whose TCP moves faster than 1.2 times the reduced TCP speed
//!   since the previous target raises C60 (the real arm's servo-mode speed error), as does a
//!   joint-velocity step; the 10 mm-per-target rule holds in every mode.
//! - Collision detection (sensitivity 1–5): the real arm compares its motor currents with its
//!   model; the virtual arm has the external force itself (contact and hand, at the probe) and
//!   stops with C31 when it exceeds [`COLLISION_FORCE_N`] for the sensitivity. UFACTORY publishes
//!   no thresholds: these are the emulator's, chosen so that sensitivity 5 trips above the
//!   controller's largest force cap (25 N) and the rigid surface jump's peak (28 N).

use super::*;
use crate::hw::xarm_safety::{
    reg as sreg, ReducedStates, TcpBoundaryMm, REDUCED_STATES_LEN, SERVOJ_SPEED_LIMIT_FACTOR,
};
use nalgebra::Vector3;

/// External force above which collision detection stops the arm, N, by sensitivity 0–5
/// (0: off).
pub const COLLISION_FORCE_N: [f64; 6] = [f64::INFINITY, 120.0, 95.0, 70.0, 50.0, 35.0];

/// What the host set. The defaults are a new arm's: collision sensitivity 3, reduced and fence
/// mode off, no boundary.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Protection {
    pub collision_sensitivity: u8,
    pub states: ReducedStates,
}

impl Default for Protection {
    fn default() -> Self {
        Self {
            collision_sensitivity: 3,
            states: ReducedStates {
                reduced_mode: false,
                boundary: TcpBoundaryMm::unlimited(),
                tcp_speed_mm_s: 1000.0,
                joint_speed_rad_s: std::f32::consts::PI,
                joint_range_rad: std::array::from_fn(|i| {
                    let tau = 2.0 * std::f32::consts::PI;
                    if i % 2 == 0 {
                        -tau
                    } else {
                        tau
                    }
                }),
                fence_mode: false,
                collision_rebound: false,
            },
        }
    }
}

impl Protection {
    /// Answers a protection register: the reply's data length, `Some(None)` for invalid
    /// parameters, `None` when the register is not one of these.
    pub fn handle(&mut self, register: u8, p: &[u8], out: &mut [u8]) -> Option<Option<usize>> {
        let flag = |p: &[u8]| match p {
            [b @ (0 | 1)] => Some(*b != 0),
            _ => None,
        };
        let s = &mut self.states;
        Some(match register {
            sreg::SET_COLLIS_SENS => match p {
                [v @ 0..=5] => {
                    self.collision_sensitivity = *v;
                    Some(0)
                }
                _ => None,
            },
            sreg::SET_REDUCED_TRSV => match <[u8; 4]>::try_from(p).map(f32::from_le_bytes) {
                Ok(v) if v.is_finite() && v > 0.0 => {
                    s.tcp_speed_mm_s = v;
                    Some(0)
                }
                _ => None,
            },
            sreg::SET_LIMIT_XYZ => match TcpBoundaryMm::decode_limits(p) {
                Ok(b) if b.is_ordered() => {
                    s.boundary = b;
                    Some(0)
                }
                _ => None,
            },
            sreg::SET_FENCE_ON => flag(p).map(|on| {
                s.fence_mode = on;
                0
            }),
            sreg::SET_REDUCED_MODE => flag(p).map(|on| {
                s.reduced_mode = on;
                0
            }),
            sreg::GET_REDUCED_MODE => {
                out[0] = u8::from(s.reduced_mode);
                Some(1)
            }
            sreg::GET_REDUCED_STATE => {
                let mut d = [0u8; REDUCED_STATES_LEN];
                s.encode(&mut d);
                out[..REDUCED_STATES_LEN].copy_from_slice(&d);
                Some(REDUCED_STATES_LEN)
            }
            _ => return None,
        })
    }

    /// The external force that stops the arm, N.
    pub fn collision_force_n(&self) -> f64 {
        COLLISION_FORCE_N[usize::from(self.collision_sensitivity.min(5))]
    }

    /// The error a move of the TCP from `from` to `to` (m) in `dt` s raises, if any.
    pub fn refusal(&self, from: &Vector3<f64>, to: &Vector3<f64>, dt: f64) -> Option<u8> {
        let s = &self.states;
        if s.fence_mode && !s.boundary.contains_m(&[to.x, to.y, to.z]) {
            return Some(error_code::SAFETY_BOUNDARY);
        }
        let step = (to - from).norm();
        if step > MAX_SERVO_STEP_M {
            return Some(error_code::SERVOJ_LINEAR_SPEED);
        }
        let limit_m_s = f64::from(s.tcp_speed_mm_s) * 1e-3 * SERVOJ_SPEED_LIMIT_FACTOR;
        if s.reduced_mode && dt > 0.0 && step / dt > limit_m_s {
            return Some(error_code::SERVOJ_LINEAR_SPEED);
        }
        None
    }
}

impl ArmCore {
    /// `move_servoj`'s target `q`, arrived now: handed to the servo, or refused with the arm's
    /// error code (and the arm stopped).
    pub(super) fn servo_target(&mut self, q: [f64; MAX_JOINTS]) {
        if !self.within_limits(&q) {
            self.raise(error_code::JOINT_LIMIT);
            return;
        }
        let last = self.last_target;
        let previous_slot = self.last_slot;
        let arrival = self.now();
        let from = self.tcp_position(&last);
        let to = self.tcp_position(&q);
        // The time since the previous target on the servo's grid (at least one cycle).
        let slot = self.servo_slot(arrival);
        let dt = (slot - previous_slot).max(self.servo_period);
        if let Some(code) = self.protection.refusal(&from, &to, dt) {
            self.raise(code);
            return;
        }
        self.servo_targets += 1;
        self.last_target = q;
        // To the servo at once, stamped with the servo cycle it arrives in: the plant's servo acts
        // on it `servo_latency_s` (one 250 Hz period) after that, as the simulator's servo does
        // for a target the loop writes. Holding it for the next physics step as well would add a
        // second, random 0–4 ms.
        let _ = self
            .sim
            .arm()
            .write(slot, &ArmCommand::Servo { n: self.n, q });
        self.last_target_t = slot;
    }

    /// A joint-velocity step to `q` over `dt`: the error it raises, if any.
    pub(super) fn velocity_step_refusal(&mut self, q: &[f64; MAX_JOINTS], dt: f64) -> Option<u8> {
        if !self.within_limits(q) {
            return Some(error_code::JOINT_LIMIT);
        }
        let from_q = self.velocity_q;
        let from = self.tcp_position(&from_q);
        let to = self.tcp_position(q);
        self.protection.refusal(&from, &to, dt)
    }

    /// Collision detection: the external force at the probe (contact and hand) above the
    /// sensitivity's threshold stops a movable arm with C31.
    pub(super) fn detect_collision(&mut self) {
        if !self.movable() {
            return;
        }
        let limit = self.protection.collision_force_n();
        if !limit.is_finite() {
            return;
        }
        let contact = self.sim.truth().map_or(Vector3::zeros(), |t| {
            t.contact_wrench.fixed_rows::<3>(0).into_owned()
        });
        let hand = self
            .sim
            .plant()
            .hand_wrench()
            .fixed_rows::<3>(0)
            .into_owned();
        if (contact + hand).norm() > limit {
            self.raise(error_code::COLLISION);
        }
    }
}
