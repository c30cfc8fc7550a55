//! The detections' echo tops placed in the reconstruction grid: the lowest layer of the
//! measurement, which the coronal projection and the curvature both read.

use super::{Grid, ProbeCalibration};
use crate::detector::Detection;
use nalgebra::Isometry3;

/// A confident detection's echo top, placed in the grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectedTip {
    pub frame: usize,
    /// Continuous voxel coordinates.
    pub i: f64,
    pub j: f64,
    pub k: f64,
    /// Height along the grid's `y` (the sweep), m from the grid origin.
    pub s_m: f64,
    /// Lateral toward the patient's right (`−x` of the grid), m from the grid origin.
    pub lateral_m: f64,
    pub confidence: f64,
}

/// The echo tops of the detections at or above `threshold`, in the grid.
pub fn detected_tips(
    grid: &Grid,
    calib: &ProbeCalibration,
    frame_width: usize,
    frames: &[(Isometry3<f64>, Detection)],
    threshold: f64,
) -> Vec<DetectedTip> {
    let centre_u = frame_width as f64 / 2.0;
    frames
        .iter()
        .enumerate()
        .filter(|(_, (_, d))| d.is_confident(threshold))
        .filter_map(|(n, (pose, d))| {
            let p = calib.pixel_to_probe(centre_u + d.offset_px, d.depth_px);
            let w = pose * nalgebra::Point3::from(p);
            let g = grid.to_voxel(&w.coords);
            g.iter().all(|x| x.is_finite()).then(|| DetectedTip {
                frame: n,
                i: g.x,
                j: g.y,
                k: g.z,
                s_m: g.y * grid.spacing,
                lateral_m: -g.x * grid.spacing,
                confidence: d.confidence,
            })
        })
        .collect()
}
