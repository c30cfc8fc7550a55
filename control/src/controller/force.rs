//! Contact wrench from the force/torque sensor: bias removal by zeroing in the air, compensation of
//! the tool's weight as the probe turns, and transport to the probe frame.
//!
//! The sensor reports the wrench the tool exerts on it, in its own frame, about its own origin. In
//! quasi-static conditions that is the contact wrench plus the tool's weight, so
//! `w_env = raw − z₀ − (W(R) − W(R₀))`, where `z₀` is the reading at zeroing (bias plus the weight at
//! the zeroing orientation `R₀`) and `W(R)` the tool's weight wrench at orientation `R`.

use crate::model::Inertia;
use nalgebra::{Isometry3, Matrix3, Vector3, Vector6};

#[derive(Debug, Clone)]
pub struct ForceEstimator {
    /// The tool beyond the sensing plane, in the sensor frame (mass and centre of mass are used).
    tool: Inertia,
    /// Placement of the probe frame in the sensor frame.
    probe_in_sensor: Isometry3<f64>,
    zero_sum: Vector6<f64>,
    /// Sum of the squared force readings while zeroing (for their spread).
    zero_sq_sum: Vector3<f64>,
    zero_rot_sum: Matrix3<f64>,
    zero_count: u32,
    /// A zeroing is under way (asked for since the last [`ForceEstimator::finish_zero`]), even if
    /// no sample has come.
    zeroing: bool,
    last_seq: u64,
    zero: Option<(Vector6<f64>, Matrix3<f64>)>,
}

/// How a zeroing went: the samples averaged, and the largest standard deviation of a force axis
/// among them (the probe should have been still in the air: noise only).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ZeroReport {
    pub samples: u32,
    pub force_std_n: f64,
}

impl ForceEstimator {
    pub fn new(tool: Inertia, probe_in_sensor: Isometry3<f64>) -> Self {
        Self {
            tool,
            probe_in_sensor,
            zero_sum: Vector6::zeros(),
            zero_sq_sum: Vector3::zeros(),
            zero_rot_sum: Matrix3::zeros(),
            zero_count: 0,
            zeroing: false,
            last_seq: u64::MAX,
            zero: None,
        }
    }

    pub fn tool_mass_kg(&self) -> f64 {
        self.tool.mass
    }

    /// Whether the sensor has been zeroed.
    pub fn is_zeroed(&self) -> bool {
        self.zero.is_some()
    }

    /// Adds one sample to the zeroing average (each sensor sample counts once).
    pub fn accumulate_zero(&mut self, seq: u64, raw: &Vector6<f64>, r_sensor: &Matrix3<f64>) {
        self.zeroing = true;
        if seq == self.last_seq {
            return;
        }
        self.last_seq = seq;
        self.zero_sum += raw;
        for a in 0..3 {
            self.zero_sq_sum[a] += raw[a] * raw[a];
        }
        self.zero_rot_sum += r_sensor;
        self.zero_count += 1;
    }

    /// Ends a zeroing under way: the average of the accumulated samples becomes the zero (with no
    /// sample, the previous zero, if any, stays). Returns how it went; `None` if no zeroing was
    /// under way.
    pub fn finish_zero(&mut self) -> Option<ZeroReport> {
        if !std::mem::take(&mut self.zeroing) {
            return None;
        }
        let n = self.zero_count;
        let mut force_std_n: f64 = 0.0;
        if n > 0 {
            let avg = self.zero_sum / n as f64;
            for a in 0..3 {
                let var = self.zero_sq_sum[a] / n as f64 - avg[a] * avg[a];
                force_std_n = force_std_n.max(var.max(0.0).sqrt());
            }
            // Average rotation: fine for the small motions during zeroing; re-orthonormalise.
            let r = nalgebra::Rotation3::from_matrix(&(self.zero_rot_sum / n as f64)).into_inner();
            self.zero = Some((avg, r));
        }
        self.zero_sum = Vector6::zeros();
        self.zero_sq_sum = Vector3::zeros();
        self.zero_rot_sum = Matrix3::zeros();
        self.zero_count = 0;
        Some(ZeroReport {
            samples: n,
            force_std_n,
        })
    }

    /// The tool's weight as the sensor sees it at sensor orientation `r_sensor` (world from sensor).
    pub fn tool_weight(&self, r_sensor: &Matrix3<f64>, gravity: &Vector3<f64>) -> Vector6<f64> {
        let f = r_sensor.transpose() * (self.tool.mass * gravity);
        let m = self.tool.com().cross(&f);
        Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z)
    }

    /// Wrench the environment exerts on the probe, `[f; m]` about the probe origin, in probe axes.
    /// Before zeroing, the raw reading minus the nominal tool weight is used.
    pub fn contact_wrench(
        &self,
        raw: &Vector6<f64>,
        r_sensor: &Matrix3<f64>,
        gravity: &Vector3<f64>,
    ) -> Vector6<f64> {
        let w_now = self.tool_weight(r_sensor, gravity);
        let at_sensor = match &self.zero {
            Some((z, r0)) => raw - z - (w_now - self.tool_weight(r0, gravity)),
            None => raw - w_now,
        };
        let f_s = Vector3::new(at_sensor[0], at_sensor[1], at_sensor[2]);
        let m_s = Vector3::new(at_sensor[3], at_sensor[4], at_sensor[5]);
        let r = self.probe_in_sensor.translation.vector;
        let rot_t = self
            .probe_in_sensor
            .rotation
            .to_rotation_matrix()
            .into_inner()
            .transpose();
        let m_p = m_s - r.cross(&f_s);
        let f = rot_t * f_s;
        let m = rot_t * m_p;
        Vector6::new(f.x, f.y, f.z, m.x, m.y, m.z)
    }
}
