//! The spinous-process line from the detections and the coronal image, and each curve's angle by the
//! phantom's ground-truth definition (see the module docs of [`crate::recon`]).

use super::coronal::Coronal;
pub use super::tips::{detected_tips, DetectedTip};
use super::ReconConfig;
use crate::phantom::{measure_curve_angles, CurveKind, Level, Side};

/// One spinous process found along the scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VertebraPoint {
    /// Counted from the bottom of the scan (L5 first).
    pub level: Level,
    pub s_m: f64,
    /// Lateral position used for the line (toward the patient's right): the median of the
    /// detections within 3 mm of the tip's height, m.
    pub lateral_m: f64,
    /// The detections' median lateral position, m.
    pub lateral_detected_m: f64,
    /// The coronal image's centroid of the process's echo, if it was found (reported, not used
    /// for the line), m.
    pub lateral_image_m: Option<f64>,
    /// Detections in the run.
    pub detections: usize,
}

/// One measured curve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeasuredCurveReport {
    pub kind: CurveKind,
    pub apex: Level,
    pub angle_deg: f64,
    pub side: Side,
    /// `(s, lateral, tilt_deg)` of the lower and upper end points.
    pub lower: (f64, f64, f64),
    pub upper: (f64, f64, f64),
    pub lower_level: Level,
    pub upper_level: Level,
    pub apex_s_m: f64,
    pub apex_lateral_m: f64,
}

/// The measurement: the vertebrae found, the line `(s, lateral)` every 0.5 mm, and the curves.
#[derive(Debug, Clone, PartialEq)]
pub struct Measurement {
    pub vertebrae: Vec<VertebraPoint>,
    pub line: Vec<(f64, f64)>,
    pub curves: Vec<MeasuredCurveReport>,
}

/// A new run starts after this much height without a confident detection, m.
const GAP_M: f64 = 0.003;
/// Runs shorter than this many detections are dropped (stray false positives).
const MIN_RUN: usize = 5;
/// The detections within this height of a tip give its lateral position, m.
const TIP_HALF_M: f64 = 0.003;
/// Search half-width for the tip echo on the coronal image, m.
const IMAGE_HALF_M: f64 = 0.0025;
/// An apex must stand out of the line by this much (hysteresis), m.
const APEX_PROMINENCE_M: f64 = 0.001;
const LINE_STEP_M: f64 = 0.0005;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        f64::NAN
    } else if v.len() % 2 == 1 {
        v[v.len() / 2]
    } else {
        0.5 * (v[v.len() / 2 - 1] + v[v.len() / 2])
    }
}

/// Splits the tips into runs (one per spinous process) and makes one point per run.
pub fn vertebra_points(tips: &[DetectedTip], coronal: Option<&Coronal>) -> Vec<VertebraPoint> {
    let mut sorted: Vec<&DetectedTip> = tips.iter().collect();
    sorted.sort_by(|a, b| a.s_m.total_cmp(&b.s_m));
    let mut runs: Vec<Vec<&DetectedTip>> = Vec::new();
    for t in sorted {
        match runs.last_mut() {
            Some(r) if r.last().is_some_and(|l| t.s_m - l.s_m <= GAP_M) => r.push(t),
            _ => runs.push(vec![t]),
        }
    }
    runs.retain(|r| r.len() >= MIN_RUN);
    let mut out = Vec::with_capacity(runs.len());
    for (rank, run) in runs.iter().enumerate() {
        let mut lat: Vec<f64> = run.iter().map(|t| t.lateral_m).collect();
        let lat_det = median(&mut lat);
        // Drop outliers (> 2 mm from the run's median) before averaging.
        let kept: Vec<&&DetectedTip> = run
            .iter()
            .filter(|t| (t.lateral_m - lat_det).abs() <= 0.002)
            .collect();
        let s_mean = kept.iter().map(|t| t.s_m).sum::<f64>() / kept.len().max(1) as f64;
        let s = tip_height(&kept, s_mean).unwrap_or(s_mean);
        let lat_mean = kept.iter().map(|t| t.lateral_m).sum::<f64>() / kept.len().max(1) as f64;
        let image = coronal.and_then(|c| image_centroid(c, run, lat_mean));
        // The line passes through the tips: the lateral position is that of the echoes at the
        // tip's height (the median of the detections within `TIP_HALF_M` of it), not the run's
        // mean, which a process slanted or rotated axially moves off the tip (0.5 mm on the
        // double curve's lumbar vertebrae, 2.5° of angle).
        let mut near: Vec<f64> = run
            .iter()
            .filter(|t| (t.s_m - s).abs() <= TIP_HALF_M)
            .map(|t| t.lateral_m)
            .collect();
        let lateral = if near.len() >= 3 {
            median(&mut near)
        } else {
            lat_mean
        };
        let level = Level::from_index(16usize.saturating_sub(rank)).unwrap_or(Level::T1);
        out.push(VertebraPoint {
            level,
            s_m: s,
            lateral_m: lateral,
            lateral_detected_m: lat_det,
            lateral_image_m: image,
            detections: run.len(),
        });
    }
    out
}

/// The tip's height: the vertex of a parabola fitted to the echo's depth along the run (the
/// process's posterior edge is shallowest at its tip and deepens toward both ends), if the fit
/// curves the right way and its vertex lies within the run; a run cut short by the scan's start or
/// end keeps its tip this way where its centroid would not.
fn tip_height(run: &[&&DetectedTip], s_mean: f64) -> Option<f64> {
    if run.len() < 8 {
        return None;
    }
    let (lo, hi) = (run.first()?.s_m, run.last()?.s_m);
    let mut ata = nalgebra::Matrix3::<f64>::zeros();
    let mut atb = nalgebra::Vector3::<f64>::zeros();
    for t in run {
        let x = (t.s_m - s_mean) * 100.0;
        let row = nalgebra::Vector3::new(1.0, x, x * x);
        ata += row * row.transpose();
        atb += row * t.k;
    }
    let c = ata.lu().solve(&atb)?;
    if c[2] <= 1e-9 {
        return None;
    }
    let vertex = s_mean - c[1] / (2.0 * c[2]) / 100.0;
    (vertex >= lo - 0.001 && vertex <= hi + 0.001).then_some(vertex)
}

/// The intensity-weighted centroid of the tip echo on the coronal image, over the run's middle
/// rows, within ±2.5 mm of the detections' lateral position.
fn image_centroid(c: &Coronal, run: &[&DetectedTip], lateral: f64) -> Option<f64> {
    let j0 = run.first()?.j;
    let j1 = run.last()?.j;
    let (a, b) = (j0 + 0.2 * (j1 - j0), j1 - 0.2 * (j1 - j0));
    let (ja, jb) = (
        a.round().max(0.0) as usize,
        (b.round().max(0.0) as usize).min(c.ny - 1),
    );
    let i_c = -lateral / c.spacing;
    let half = IMAGE_HALF_M / c.spacing;
    let ia = (i_c - half).round().max(0.0) as usize;
    let ib = ((i_c + half).round().max(0.0) as usize).min(c.nx.saturating_sub(1));
    if ja > jb || ia >= ib {
        return None;
    }
    let (mut sw, mut swx) = (0.0, 0.0);
    for j in ja..=jb {
        let vals: Vec<f64> = (ia..=ib).map(|i| c.at(i, j) as f64).collect();
        let hi = vals.iter().cloned().fold(0.0, f64::max);
        let mean = vals.iter().sum::<f64>() / vals.len() as f64;
        let thr = 0.5 * (hi + mean);
        for (n, v) in vals.iter().enumerate() {
            if *v > thr {
                let w = v - thr;
                sw += w;
                swx += w * (ia + n) as f64;
            }
        }
    }
    (sw > 0.0).then(|| -(swx / sw) * c.spacing)
}

/// A not-a-knot cubic spline through `(x, y)` (x increasing, at least 4 points).
struct Spline {
    x: Vec<f64>,
    y: Vec<f64>,
    m: Vec<f64>,
}

impl Spline {
    fn new(x: &[f64], y: &[f64]) -> Option<Spline> {
        let n = x.len();
        if n < 4 || y.len() != n || !x.windows(2).all(|w| w[1] > w[0]) {
            return None;
        }
        let h: Vec<f64> = x.windows(2).map(|w| w[1] - w[0]).collect();
        let mut a = nalgebra::DMatrix::<f64>::zeros(n, n);
        let mut r = nalgebra::DVector::<f64>::zeros(n);
        for k in 1..n - 1 {
            a[(k, k - 1)] = h[k - 1];
            a[(k, k)] = 2.0 * (h[k - 1] + h[k]);
            a[(k, k + 1)] = h[k];
            r[k] = 6.0 * ((y[k + 1] - y[k]) / h[k] - (y[k] - y[k - 1]) / h[k - 1]);
        }
        // Not-a-knot: the third derivative is continuous at x[1] and x[n−2].
        a[(0, 0)] = h[1];
        a[(0, 1)] = -(h[0] + h[1]);
        a[(0, 2)] = h[0];
        a[(n - 1, n - 3)] = h[n - 2];
        a[(n - 1, n - 2)] = -(h[n - 3] + h[n - 2]);
        a[(n - 1, n - 1)] = h[n - 3];
        let m = a.lu().solve(&r)?;
        Some(Spline {
            x: x.to_vec(),
            y: y.to_vec(),
            m: m.iter().cloned().collect(),
        })
    }

    fn eval(&self, s: f64) -> f64 {
        let n = self.x.len();
        let k = match self.x.iter().position(|&xk| xk > s) {
            Some(0) => 0,
            Some(p) => (p - 1).min(n - 2),
            None => n - 2,
        };
        let (x0, x1) = (self.x[k], self.x[k + 1]);
        let h = x1 - x0;
        let (m0, m1) = (self.m[k], self.m[k + 1]);
        let (a, b) = (x1 - s, s - x0);
        m0 * a * a * a / (6.0 * h)
            + m1 * b * b * b / (6.0 * h)
            + (self.y[k] / h - m0 * h / 6.0) * a
            + (self.y[k + 1] / h - m1 * h / 6.0) * b
    }
}

/// The curve kind of an apex level: T2..T11 thoracic, T12..L1 thoracolumbar, L2.. lumbar.
pub fn kind_of_apex(apex: Level) -> CurveKind {
    match apex.index() {
        0..=10 => CurveKind::Thoracic,
        11 | 12 => CurveKind::Thoracolumbar,
        _ => CurveKind::Lumbar,
    }
}

/// Apices: the line's local extrema standing out by `APEX_PROMINENCE_M` (a zig-zag with that
/// hysteresis), away from its two ends; a maximum (toward the patient's right) is a right curve.
fn apices(line: &[(f64, f64)]) -> Vec<(f64, Side)> {
    let n = line.len();
    if n < 3 {
        return Vec::new();
    }
    let h = APEX_PROMINENCE_M;
    let mut ext: Vec<(usize, Side)> = Vec::new();
    let (mut hi, mut lo) = (0usize, 0usize);
    let mut dir = 0i8;
    for k in 1..n {
        let r = line[k].1;
        if dir >= 0 && r > line[hi].1 {
            hi = k;
        }
        if dir <= 0 && r < line[lo].1 {
            lo = k;
        }
        if dir >= 0 && line[hi].1 - r >= h {
            ext.push((hi, Side::Right));
            dir = -1;
            lo = k;
        } else if dir <= 0 && r - line[lo].1 >= h {
            ext.push((lo, Side::Left));
            dir = 1;
            hi = k;
        }
    }
    // Both-sided prominence: a maximum must stand `h` above the lowest point between it and the
    // line's end on each side (a minimum likewise below), so that the flat stretch beyond a lone
    // curve's foot is no apex.
    let edge = (0.003 / LINE_STEP_M) as usize;
    ext.into_iter()
        .filter(|&(k, side)| {
            if k <= edge || k + edge >= n {
                return false;
            }
            let sg = side.sign();
            let r = sg * line[k].1;
            let left = line[..k]
                .iter()
                .map(|p| sg * p.1)
                .fold(f64::INFINITY, f64::min);
            let right = line[k + 1..]
                .iter()
                .map(|p| sg * p.1)
                .fold(f64::INFINITY, f64::min);
            r - left >= h && r - right >= h
        })
        .map(|(k, side)| (line[k].0, side))
        .collect()
}

/// Measures the curves from the detected tips and the coronal image.
pub fn measure(tips: &[DetectedTip], coronal: Option<&Coronal>, cfg: &ReconConfig) -> Measurement {
    measure_points(vertebra_points(tips, coronal), cfg)
}

/// Measures the curves on the line through a set of vertebra points (height increasing).
pub fn measure_points(vertebrae: Vec<VertebraPoint>, cfg: &ReconConfig) -> Measurement {
    let xs: Vec<f64> = vertebrae.iter().map(|v| v.s_m).collect();
    let ys: Vec<f64> = vertebrae.iter().map(|v| v.lateral_m).collect();
    let Some(spline) = Spline::new(&xs, &ys) else {
        return Measurement {
            vertebrae,
            line: Vec::new(),
            curves: Vec::new(),
        };
    };
    let (s0, s1) = (xs[0], xs[xs.len() - 1]);
    let steps = ((s1 - s0) / LINE_STEP_M).ceil().max(2.0) as usize;
    let line: Vec<(f64, f64)> = (0..=steps)
        .map(|k| {
            let s = s0 + (s1 - s0) * k as f64 / steps as f64;
            (s, spline.eval(s))
        })
        .collect();
    let apx = apices(&line);
    let measured = measure_curve_angles(&line, &apx).unwrap_or_default();
    let nearest = |s: f64| {
        vertebrae
            .iter()
            .min_by(|a, b| (a.s_m - s).abs().total_cmp(&(b.s_m - s).abs()))
            .map_or(Level::T1, |v| v.level)
    };
    let mut curves = Vec::new();
    for (m, &(s_apex, side)) in measured.iter().zip(&apx) {
        if m.angle_deg < cfg.min_curve_deg {
            continue;
        }
        let apex = nearest(s_apex);
        curves.push(MeasuredCurveReport {
            kind: kind_of_apex(apex),
            apex,
            angle_deg: m.angle_deg,
            side,
            lower: (m.lower.0, spline.eval(m.lower.0), m.lower.1),
            upper: (m.upper.0, spline.eval(m.upper.0), m.upper.1),
            lower_level: nearest(m.lower.0),
            upper_level: nearest(m.upper.0),
            apex_s_m: s_apex,
            apex_lateral_m: spline.eval(s_apex),
        });
    }
    Measurement {
        vertebrae,
        line,
        curves,
    }
}
