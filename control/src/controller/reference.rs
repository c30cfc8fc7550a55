//! The desired values of the tasks at one tick, as guidance or an experiment sets them, and the
//! gains a learned impedance schedule may swap in.

use super::config::Gains;
use nalgebra::{Isometry3, Matrix3, Vector3};

/// Gains in the form the outer loop uses (probe-frame matrices).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TaskGains {
    pub ku_p: Matrix3<f64>,
    pub ku_d: Matrix3<f64>,
    pub kr_p: Matrix3<f64>,
    pub kr_d: Matrix3<f64>,
}

impl TaskGains {
    pub fn from_config(g: &Gains) -> Self {
        let d = |v: [f64; 3]| Matrix3::from_diagonal(&Vector3::from(v));
        Self {
            ku_p: d(g.position_kp),
            ku_d: d(g.position_kd),
            kr_p: d(g.orientation_kp),
            kr_d: d(g.orientation_kd),
        }
    }
}

/// What the normal direction should do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NormalReference {
    /// Press with `force_n` (rate `rate_n_per_s`).
    Force { force_n: f64, rate_n_per_s: f64 },
    /// Move along the probe axis at this speed (positive into the back), with no pressing force.
    Velocity { speed_m_per_s: f64 },
}

/// The desired values of the tasks at one tick (world-aligned).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
    pub acceleration: Vector3<f64>,
    pub rotation: Matrix3<f64>,
    pub angular_velocity: Vector3<f64>,
    pub angular_acceleration: Vector3<f64>,
    pub normal: NormalReference,
    /// While true the sensor is being zeroed (the probe must be in the air and still).
    pub zero_sensor: bool,
    /// Gains to use this tick (`None`: the configured ones).
    pub gains: Option<TaskGains>,
}

impl Reference {
    /// Hold a pose with no pressing force.
    pub fn hold(pose: &Isometry3<f64>) -> Self {
        Self {
            position: pose.translation.vector,
            velocity: Vector3::zeros(),
            acceleration: Vector3::zeros(),
            rotation: pose.rotation.to_rotation_matrix().into_inner(),
            angular_velocity: Vector3::zeros(),
            angular_acceleration: Vector3::zeros(),
            normal: NormalReference::Velocity { speed_m_per_s: 0.0 },
            zero_sensor: false,
            gains: None,
        }
    }
}
