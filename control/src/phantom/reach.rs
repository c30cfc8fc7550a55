//! Probe poses on the phantom's back, and whether the arm reaches them.

use super::{Level, Phantom};
use crate::model::{FrameId, RobotModel};
use crate::sim::{ContactConfig, ContactState, ProbeContact};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};
use std::f64::consts::FRAC_PI_2;

/// Where the probe sits on the back, relative to the spinous-process line.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ProbePlacement {
    /// Height along the spine from L5, m.
    pub s_m: f64,
    /// Lateral offset of the probe centre from the spinous-process line toward the patient's right, m.
    pub lateral_m: f64,
    /// Depth of the face centre below the undeformed skin, along the probe's `z`, m.
    pub press_m: f64,
    /// Tilts of the probe in its own axes: about `x` (forward/back along the sweep), about `y`
    /// (sideways: the image plane leans) and about `z` (yaw), rad. The orientation is
    /// `R_nominal · Rx(rot_x) · Ry(rot_y) · Rz(rot_z)`.
    pub rot_x_rad: f64,
    pub rot_y_rad: f64,
    pub rot_z_rad: f64,
}

/// The arm's configurations along the scan path.
#[derive(Debug, Clone, PartialEq)]
pub struct ReachReport {
    /// Heights of the checked poses, m.
    pub s_m: Vec<f64>,
    /// Joint positions at each, rad.
    pub q: Vec<Vec<f64>>,
    /// Smallest distance of any joint from its limits along the path, rad.
    pub min_joint_margin_rad: f64,
    /// Largest joint change between consecutive poses, rad.
    pub max_joint_step_rad: f64,
}

/// Why the arm cannot scan a phantom: where along the path, and by how much it misses.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReachError {
    #[error("expected a 6-joint arm, the model has {joints} joints")]
    Joints { joints: usize },
    /// The IK does not reach the pose: its position and orientation errors there (NaN when no
    /// attempt came back with an error).
    #[error(
        "phantom '{phantom}': the probe at {level} (s = {s_m:.3} m, {:+.0} mm lateral) is \
         unreachable: position error {:.1} mm, orientation error {:.2}°",
        .lateral_m * 1000.0,
        .position_error_m * 1000.0,
        .orientation_error_rad.to_degrees()
    )]
    Unreachable {
        phantom: String,
        level: Level,
        s_m: f64,
        lateral_m: f64,
        position_error_m: f64,
        orientation_error_rad: f64,
    },
    /// Neighbouring poses need configurations a joint step of `step_rad` apart.
    #[error(
        "phantom '{phantom}': at {level} (s = {s_m:.3} m, {:+.0} mm lateral) the arm must \
         change configuration (a joint moves {step_rad:.2} rad between neighbouring poses)",
        .lateral_m * 1000.0
    )]
    ConfigurationJump {
        phantom: String,
        level: Level,
        s_m: f64,
        lateral_m: f64,
        step_rad: f64,
    },
}

/// Seeds for the first pose: elbow up, wrist forward, with the flange turned four ways.
const SEEDS: [[f64; 6]; 6] = [
    [0.0, -0.3, -1.2, 0.0, 1.5, FRAC_PI_2],
    [0.0, -0.3, -1.2, 0.0, 1.5, -FRAC_PI_2],
    [0.0, 0.2, -1.6, 0.0, 1.4, FRAC_PI_2],
    [0.0, 0.2, -1.6, 0.0, 1.4, -FRAC_PI_2],
    [0.0, -0.6, -0.8, 0.0, 1.4, FRAC_PI_2],
    [0.0, -0.6, -0.8, 0.0, 1.4, -FRAC_PI_2],
];

/// Poses along the path are 1 cm apart; a scan needs room to press and to follow the line sideways.
const PATH_STEP_M: f64 = 0.01;
const CHECK_LATERAL_M: f64 = 0.02;
const CHECK_PRESS_M: f64 = 0.008;
/// A sweep must not flip the arm's configuration between neighbouring poses.
const MAX_JOINT_STEP_RAD: f64 = 0.35;

impl Phantom {
    /// The nominal probe orientation: `z` along `−out` (into the back), `y` along `up` (the sweep,
    /// toward T1), `x = y × z` (toward the patient's left).
    pub fn nominal_rotation(&self) -> Matrix3<f64> {
        let f = self.frame();
        let z = -f.out;
        let y = f.up;
        Matrix3::from_columns(&[y.cross(&z), y, z])
    }

    /// The probe's pose for a placement (base frame).
    pub fn probe_pose(&self, p: &ProbePlacement) -> Isometry3<f64> {
        let r_local = self.lateral_offset_m(p.s_m) + p.lateral_m;
        let (skin, _) = self.surface().skin_point(r_local, p.s_m);
        let rot = self.nominal_rotation()
            * Rotation3::from_axis_angle(&Vector3::x_axis(), p.rot_x_rad).into_inner()
            * Rotation3::from_axis_angle(&Vector3::y_axis(), p.rot_y_rad).into_inner()
            * Rotation3::from_axis_angle(&Vector3::z_axis(), p.rot_z_rad).into_inner();
        let z = rot.column(2).into_owned();
        Isometry3::from_parts(
            Translation3::from(skin + z * p.press_m),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot)),
        )
    }

    /// The static normal force the simulator's probe face (default [`ContactConfig`]: 80 × 15 mm,
    /// 7 × 3 points) feels at a pose against this back, N.
    pub fn static_force_n(&self, pose: &Isometry3<f64>) -> f64 {
        let c = ContactConfig::default();
        let face = ProbeContact::new(c.face_size_m, c.face_grid, c.slip_velocity_m_per_s);
        let mut st = ContactState::default();
        face.evaluate(self.surface(), pose, &Vector6::zeros(), &mut st);
        st.normal_force_n
    }

    /// The placement's pose with `press_m` chosen (by bisection) so that the static contact force is
    /// `force_n` (within 0.01 N); returns the pose and its `press_m`.
    pub fn press_to_force(&self, p: &ProbePlacement, force_n: f64) -> (Isometry3<f64>, f64) {
        let at = |press: f64| {
            let pose = self.probe_pose(&ProbePlacement {
                press_m: press,
                ..*p
            });
            (pose, self.static_force_n(&pose))
        };
        let (mut lo, mut hi) = (-0.01, 0.05);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if at(mid).1 < force_n {
                lo = mid;
            } else {
                hi = mid;
            }
            if hi - lo < 1e-7 {
                break;
            }
        }
        let press = 0.5 * (lo + hi);
        (at(press).0, press)
    }

    /// Nominal probe poses on the skin over the spinous-process line from L5 to T1, every `step_m`.
    pub fn scan_path(&self, step_m: f64) -> Vec<Isometry3<f64>> {
        let l = self.spine_length_m();
        let n = (l / step_m.max(1e-3)).ceil().max(1.0) as usize;
        (0..=n)
            .map(|k| {
                self.probe_pose(&ProbePlacement {
                    s_m: l * k as f64 / n as f64,
                    ..Default::default()
                })
            })
            .collect()
    }

    /// Refuses a phantom the arm cannot scan: runs IK from L5 to T1 every 1 cm, for the probe
    /// pressed 8 mm into the skin over the spinous-process line and 20 mm either side of it, each
    /// pose seeded by its neighbour so that the configuration stays continuous. The error names the
    /// vertebral level and the IK's position and orientation errors (or the configuration jump).
    pub fn check_reachable(
        &self,
        model: &RobotModel,
        probe_frame: FrameId,
    ) -> Result<(), ReachError> {
        self.reach_report(model, probe_frame).map(|_| ())
    }

    /// [`Phantom::check_reachable`], returning the configurations on the line (zero lateral offset)
    /// and the joint margins over all checked poses.
    pub fn reach_report(
        &self,
        model: &RobotModel,
        probe_frame: FrameId,
    ) -> Result<ReachReport, ReachError> {
        let n = model.nv();
        if n != 6 {
            return Err(ReachError::Joints { joints: n });
        }
        let l = self.spine_length_m();
        let steps = (l / PATH_STEP_M).round().max(1.0) as usize;
        let pose = |s: f64, lat: f64| {
            self.probe_pose(&ProbePlacement {
                s_m: s,
                lateral_m: lat,
                press_m: CHECK_PRESS_M,
                ..Default::default()
            })
        };
        let margin = |q: &[f64]| {
            model
                .joints()
                .iter()
                .zip(q)
                .map(|(j, &x)| (x - j.lower).min(j.upper - x))
                .fold(f64::INFINITY, f64::min)
        };
        // First pose: the seed giving the largest joint margin.
        let first = pose(0.0, 0.0);
        let mut best: Option<(Vec<f64>, f64)> = None;
        let mut last_err = None;
        for seed in SEEDS {
            match crate::ik::solve(model, probe_frame, &first, &seed) {
                Ok(q) => {
                    let m = margin(&q);
                    if best.as_ref().is_none_or(|(_, bm)| m > *bm) {
                        best = Some((q, m));
                    }
                }
                Err(e) => last_err = Some(e),
            }
        }
        let Some((mut q_prev, _)) = best else {
            let (ep, er) = last_err.map_or((f64::NAN, f64::NAN), |e| {
                (e.position_error_m, e.orientation_error_rad)
            });
            return Err(ReachError::Unreachable {
                phantom: self.name().to_string(),
                level: Level::L5,
                s_m: 0.0,
                lateral_m: 0.0,
                position_error_m: ep,
                orientation_error_rad: er,
            });
        };
        let mut report = ReachReport {
            s_m: Vec::new(),
            q: Vec::new(),
            min_joint_margin_rad: f64::INFINITY,
            max_joint_step_rad: 0.0,
        };
        for k in 0..=steps {
            let s = l * k as f64 / steps as f64;
            let level = self.nearest_level(s);
            let mut q_here = None;
            for lat in [0.0, -CHECK_LATERAL_M, CHECK_LATERAL_M] {
                let target = pose(s, lat);
                let q = crate::ik::solve(model, probe_frame, &target, &q_prev).map_err(|e| {
                    ReachError::Unreachable {
                        phantom: self.name().to_string(),
                        level,
                        s_m: s,
                        lateral_m: lat,
                        position_error_m: e.position_error_m,
                        orientation_error_rad: e.orientation_error_rad,
                    }
                })?;
                let step = q
                    .iter()
                    .zip(&q_prev)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max);
                if step > MAX_JOINT_STEP_RAD {
                    return Err(ReachError::ConfigurationJump {
                        phantom: self.name().to_string(),
                        level,
                        s_m: s,
                        lateral_m: lat,
                        step_rad: step,
                    });
                }
                report.min_joint_margin_rad = report.min_joint_margin_rad.min(margin(&q));
                if lat == 0.0 {
                    report.max_joint_step_rad = report.max_joint_step_rad.max(step);
                    q_here = Some(q);
                }
            }
            if let Some(q) = q_here {
                report.s_m.push(s);
                report.q.push(q.clone());
                q_prev = q;
            }
        }
        Ok(report)
    }
}
