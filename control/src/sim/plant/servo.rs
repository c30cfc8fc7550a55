//! The arm's joint position servo (targets in flight, one servo period of latency) and the
//! surface's scripted motion, as the plant integrates them.

use crate::hardware::MAX_JOINTS;
use nalgebra::Vector3;

/// A movement of the whole surface: from `from` by `by`, over `duration_s` from `t0` (plant time),
/// along the smooth step `3x² − 2x³` (zero velocity at both ends).
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct SurfaceMotion {
    pub(super) from: Vector3<f64>,
    pub(super) by: Vector3<f64>,
    pub(super) t0: f64,
    pub(super) duration_s: f64,
}

impl SurfaceMotion {
    /// Shift from the configured place and velocity at time `t`.
    pub(super) fn at(&self, t: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (s, ds) = if self.duration_s > 0.0 {
            let x = ((t - self.t0) / self.duration_s).clamp(0.0, 1.0);
            (
                x * x * (3.0 - 2.0 * x),
                6.0 * x * (1.0 - x) / self.duration_s,
            )
        } else {
            // At once.
            (if t >= self.t0 { 1.0 } else { 0.0 }, 0.0)
        };
        (self.from + self.by * s, self.by * ds)
    }
}

/// Servo targets in flight (written, not yet active). More than enough for a 4 ms latency at any
/// sane write rate; when full, the oldest pending target is dropped.
pub(super) const SERVO_QUEUE: usize = 16;

/// A loop clock jump larger than this in one `read` is a fault, not something to integrate through.
pub(super) const MAX_CATCH_UP_S: f64 = 60.0;

#[derive(Debug, Clone, Copy)]
pub(super) struct ServoTarget {
    pub(super) active_at: f64,
    pub(super) written_at: f64,
    pub(super) q: [f64; MAX_JOINTS],
}

/// The arm's joint position servo: the active target and the targets still in flight.
#[derive(Debug, Clone)]
pub(super) struct Servo {
    pub(super) queue: [ServoTarget; SERVO_QUEUE],
    pub(super) head: usize,
    pub(super) len: usize,
    pub(super) target: [f64; MAX_JOINTS],
    pub(super) target_velocity: [f64; MAX_JOINTS],
    /// Write time of the active target.
    pub(super) written_at: f64,
    /// The velocity feedforward lapses after one write interval without a new target.
    pub(super) feedforward_until: f64,
}

impl Servo {
    pub(super) fn new(q: &[f64]) -> Self {
        let mut s = Self {
            queue: [ServoTarget {
                active_at: 0.0,
                written_at: 0.0,
                q: [0.0; MAX_JOINTS],
            }; SERVO_QUEUE],
            head: 0,
            len: 0,
            target: [0.0; MAX_JOINTS],
            target_velocity: [0.0; MAX_JOINTS],
            written_at: f64::NEG_INFINITY,
            feedforward_until: f64::NEG_INFINITY,
        };
        s.hold(q);
        s
    }

    /// Drops everything in flight and holds `q`.
    pub(super) fn hold(&mut self, q: &[f64]) {
        self.len = 0;
        self.target[..q.len()].copy_from_slice(q);
        self.target_velocity = [0.0; MAX_JOINTS];
        self.written_at = f64::NEG_INFINITY;
        self.feedforward_until = f64::NEG_INFINITY;
    }

    pub(super) fn push(&mut self, t: f64, latency: f64, q: &[f64]) {
        if self.len == SERVO_QUEUE {
            self.head = (self.head + 1) % SERVO_QUEUE;
            self.len -= 1;
        }
        let slot = (self.head + self.len) % SERVO_QUEUE;
        self.queue[slot].active_at = t + latency;
        self.queue[slot].written_at = t;
        self.queue[slot].q[..q.len()].copy_from_slice(q);
        self.len += 1;
    }

    /// Makes every target due by time `t` active, in order.
    pub(super) fn activate_due(&mut self, t: f64, n: usize) {
        while self.len > 0 && self.queue[self.head].active_at <= t {
            let next = self.queue[self.head];
            self.head = (self.head + 1) % SERVO_QUEUE;
            self.len -= 1;
            let dt = next.written_at - self.written_at;
            for i in 0..n {
                self.target_velocity[i] = if dt > 1e-6 && dt.is_finite() {
                    (next.q[i] - self.target[i]) / dt
                } else {
                    0.0
                };
                self.target[i] = next.q[i];
            }
            self.feedforward_until = if dt > 1e-6 && dt.is_finite() {
                t + dt
            } else {
                f64::NEG_INFINITY
            };
            self.written_at = next.written_at;
        }
    }
}

impl super::Plant {
    /// The servo's motor torque as the implicit step applied it, and its integral.
    pub(super) fn settle_servo(&mut self) {
        let n = self.n;
        let h = self.h;
        for i in 0..n {
            if self.saturated[i] == 0.0 {
                let e = self.servo.target[i] - self.q[i];
                self.tau_motor[i] -=
                    self.kd[i] * self.rhs[i] + h * self.kp[i] * (self.qd[i] + self.rhs[i]);
                // The integral is explicit (it is slow); it only integrates unsaturated.
                self.servo_integral[i] += h * e;
            } else {
                self.tau_motor[i] = self.saturated[i] * self.effort[i];
            }
        }
    }
}
