//! A scoliotic back to scan: the spine's geometry, the skin over it, and the ground truth.
//!
//! A phantom is loaded from a TOML file (`config/phantoms/*.toml`, see [`spec`] for the fields) and
//! provides:
//! - the back surface ([`BackSurface`], a [`crate::sim::Surface`] for the contact model): the spinal
//!   groove, the paraspinal muscles, the curvature of the torso, a small bump over each spinous
//!   process and the rib hump (or lumbar prominence) on the convex side of each curve;
//! - the vertebrae T1..T12, L1..L5 ([`Vertebra`]): the 3D positions of each spinous-process tip,
//!   laminae and transverse processes, and the shape the ultrasound renderer images;
//! - the ground truth: the spinous-process line ([`Phantom::spinous_line`]) and each curve's angle
//!   ([`CurveTruth`]);
//! - the probe poses along the spine and a reachability check ([`Phantom::check_reachable`]).
//!
//! # Frames
//! The phantom's local frame has its origin at the L5 spinous-process tip (`origin_m`), and axes
//! `right = up × out` (the patient's right), `up` (from L5 toward T1) and `out` (the back's outward
//! normal at the spine, toward the robot). A point is written `(r, s, n)`: lateral, along the spine,
//! outward. All spinous-process tips lie in the plane `n = 0` (the back is flat in the sagittal
//! plane: no kyphosis or lordosis); the skin over the tips is at `n = tissue_depth_m`.
//!
//! # The coronal curve
//! The spinous-process line is `r = c(s)`, `0 ≤ s ≤ spine_length_m`. Each curve adds a raised
//! cosine `±A (1 + cos(π (s − s_apex)/W)) / 2` on `|s − s_apex| < W`, centred at its apex vertebra,
//! toward its convex side; `W` is the distance between the levels `kind.half_span_levels()` above
//! and below the apex, so a lone curve's inflection points (its end vertebrae) are `W` apart. A
//! constant is subtracted so that `c(0) = 0` (L5's tip is at the origin). The amplitudes `A` are
//! solved (Newton's method, all curves together, since neighbouring bumps overlap) so that each
//! curve's measured angle, as defined below, equals its `cobb_deg`.
//!
//! # The ground-truth angle (a spinous-process angle)
//! For each curve, with `φ(s) = atan(dc/ds)` the tilt of the spinous-process line in the coronal
//! plane: on the stretch between the curve's apex and the previous apex (or L5), and between the apex
//! and the next apex (or T1), the end vertebrae are the most tilted points, where the line's tilt is
//! extreme, at its inflection points. The angle is the difference of the tilts there,
//! `|φ(s_lower) − φ(s_upper)|`, in degrees. [`measure_curve_angles`] computes it from any sampled
//! line (the reconstruction can use it on an estimated line). It is measured on the spinous
//! processes, not on the vertebral end plates as a radiographic Cobb angle is; the two differ on a
//! real patient (axial rotation), and on this phantom they are equal by construction.
//!
//! # Vertebrae
//! The 17 tips are spread over `spine_length_m` in proportion to typical adult segment heights (the
//! lumbar ones taller, 36 mm against 19 mm at T1-T2 on a 0.42 m spine). Each vertebra is rotated
//! axially toward its curve's convexity (0.3° per degree of curve at the apex), about its tip. The
//! spinous process shows in a transverse image over about 60 % of a segment's height (thoracic) or
//! 55 % (lumbar); between processes lie the intervertebral gaps, where an image shows laminae or
//! nothing bony at the midline.

mod reach;
pub mod spec;
pub mod stiffness;
mod surface;

pub use reach::{ProbePlacement, ReachError, ReachReport};
pub use spec::{CurveKind, CurveSpec, PhantomError, PhantomSpec, Side};
pub use stiffness::StiffnessProfile;
pub use surface::BackSurface;

use crate::sim::ContactMaterial;
use nalgebra::Vector3;
use std::path::Path;

/// Number of vertebral levels modelled, T1..T12 and L1..L5.
pub const LEVELS: usize = 17;

const LABELS: [&str; LEVELS] = [
    "T1", "T2", "T3", "T4", "T5", "T6", "T7", "T8", "T9", "T10", "T11", "T12", "L1", "L2", "L3",
    "L4", "L5",
];

/// Typical heights of the segments between consecutive spinous-process tips, T1-T2 .. L4-L5, mm
/// (scaled to `spine_length_m`).
const SEGMENT_MM: [f64; LEVELS - 1] = [
    19.0, 20.0, 21.0, 21.0, 22.0, 22.0, 23.0, 24.0, 25.0, 26.0, 27.0, 29.0, 33.0, 35.0, 36.0, 36.0,
];

/// A vertebral level, T1 (index 0) .. L5 (index 16).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Level(u8);

impl Level {
    pub const T1: Level = Level(0);
    pub const T2: Level = Level(1);
    pub const T10: Level = Level(9);
    pub const T11: Level = Level(10);
    pub const T12: Level = Level(11);
    pub const L1: Level = Level(12);
    pub const L4: Level = Level(15);
    pub const L5: Level = Level(16);

    /// The level of a label `T1`..`T12`, `L1`..`L5`.
    pub fn from_label(label: &str) -> Option<Level> {
        LABELS
            .iter()
            .position(|l| *l == label)
            .map(|i| Level(i as u8))
    }

    /// The level at an index 0 (T1) .. 16 (L5).
    pub fn from_index(i: usize) -> Option<Level> {
        (i < LEVELS).then_some(Level(i as u8))
    }

    pub fn label(self) -> &'static str {
        LABELS[self.0 as usize]
    }

    pub fn index(self) -> usize {
        self.0 as usize
    }

    pub fn is_lumbar(self) -> bool {
        self.0 >= 12
    }

    /// All levels, T1 first.
    pub fn all() -> impl Iterator<Item = Level> {
        (0..LEVELS as u8).map(Level)
    }
}

impl std::fmt::Display for Level {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.label())
    }
}

/// The phantom's local frame in the robot base frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhantomFrame {
    /// The L5 spinous-process tip.
    pub origin: Vector3<f64>,
    /// The patient's right, `up × out`.
    pub right: Vector3<f64>,
    /// From L5 toward T1.
    pub up: Vector3<f64>,
    /// Outward normal of the back at the spine.
    pub out: Vector3<f64>,
}

impl PhantomFrame {
    /// Base-frame point of local coordinates `(r, s, n)`.
    pub fn to_world(&self, r: f64, s: f64, n: f64) -> Vector3<f64> {
        self.origin + self.right * r + self.up * s + self.out * n
    }

    /// Local coordinates `(r, s, n)` of a base-frame point.
    pub fn to_local(&self, p: &Vector3<f64>) -> Vector3<f64> {
        let d = p - self.origin;
        Vector3::new(d.dot(&self.right), d.dot(&self.up), d.dot(&self.out))
    }

    /// Local components of a base-frame direction.
    pub fn dir_to_local(&self, v: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(v.dot(&self.right), v.dot(&self.up), v.dot(&self.out))
    }

    /// Base-frame direction of local components.
    pub fn dir_to_world(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.right * v.x + self.up * v.y + self.out * v.z
    }
}

/// `A (1 + cos(π x / W)) / 2` on `|x| < W`, `x = s − centre`: value and two derivatives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct RaisedCosine {
    pub centre: f64,
    pub half_width: f64,
    pub amplitude: f64,
}

impl RaisedCosine {
    #[inline]
    pub fn eval(&self, s: f64) -> (f64, f64, f64) {
        let x = s - self.centre;
        if x.abs() >= self.half_width {
            return (0.0, 0.0, 0.0);
        }
        let k = std::f64::consts::PI / self.half_width;
        let a = 0.5 * self.amplitude;
        let (sn, cs) = (k * x).sin_cos();
        (a * (1.0 + cs), -a * k * sn, -a * k * k * cs)
    }
}

/// The coronal offset `c(s)` of the spinous-process line: a sum of raised cosines minus `c_raw(0)`.
#[derive(Debug, Clone, PartialEq)]
pub struct CoronalCurve {
    bumps: Vec<RaisedCosine>,
    offset: f64,
}

impl CoronalCurve {
    fn new(bumps: Vec<RaisedCosine>) -> Self {
        let mut c = Self { bumps, offset: 0.0 };
        c.offset = c.eval(0.0).0;
        c
    }

    /// `(c, dc/ds, d²c/ds²)` at height `s`, m. Does not allocate.
    #[inline]
    pub fn eval(&self, s: f64) -> (f64, f64, f64) {
        let mut out = (-self.offset, 0.0, 0.0);
        for b in &self.bumps {
            let (v, d1, d2) = b.eval(s);
            out.0 += v;
            out.1 += d1;
            out.2 += d2;
        }
        out
    }
}

/// Dimensions of a vertebra's posterior elements in its transverse plane, as imaged. Coordinates
/// are taken from the spinous-process tip, after the vertebra's axial rotation: `a` lateral (toward
/// the patient's right when unrotated; the shape is symmetric), `b` depth into the body. Heights
/// along the spine (`*_s_m`) are relative to the tip's `s`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct VertebraShape {
    /// Radius of the rounded spinous-process tip (the cap `b = ρ − √(ρ² − a²)`).
    pub cap_radius_m: f64,
    /// The cap is imaged for `|a| ≤ cap_half_width_m`; beside it, beams pass down to the laminae.
    pub cap_half_width_m: f64,
    /// Span of the spinous process's posterior edge along the spine, `[below, above]` the tip.
    pub process_s_m: [f64; 2],
    /// How much deeper the posterior edge is at the ends of its span than at the tip (`∝ Δs²`).
    pub process_edge_rise_m: f64,
    /// Lamina on each side: `|a|` from `[0]` to `[1]`, depth from `[2]` (medial) to `[3]` (lateral).
    pub lamina_m: [f64; 4],
    pub lamina_s_m: [f64; 2],
    /// Transverse process on each side, as `lamina_m`.
    pub transverse_m: [f64; 4],
    pub transverse_s_m: [f64; 2],
    /// Rib (thoracic levels), as `lamina_m`; zero length at lumbar levels.
    pub rib_m: [f64; 4],
    pub rib_s_m: [f64; 2],
    /// Depths of the interlaminar window's echoes at the midline: the ligamentum flavum / dura
    /// (soft, no shadow) and the posterior wall of the vertebral body (bone).
    pub window_m: [f64; 2],
}

/// One vertebra: where its posterior elements are, and their shape.
#[derive(Debug, Clone, PartialEq)]
pub struct Vertebra {
    pub level: Level,
    /// Height of the spinous-process tip along the spine from L5, m.
    pub s_m: f64,
    /// Coronal offset of the tip toward the patient's right, `c(s_m)`, m.
    pub lateral_m: f64,
    /// Axial rotation, rad, positive when the vertebral body turns toward the patient's right.
    pub axial_rotation_rad: f64,
    /// Height of the vertebra's segment (mean of its neighbouring tip-to-tip distances), m.
    pub spacing_m: f64,
    /// Spinous-process tip, base frame.
    pub tip: Vector3<f64>,
    /// Centres of the laminae's posterior surfaces, `[left, right]`, base frame.
    pub laminae: [Vector3<f64>; 2],
    /// Tips of the transverse processes, `[left, right]`, base frame.
    pub transverse_processes: [Vector3<f64>; 2],
    pub shape: VertebraShape,
}

/// An end vertebra of a curve: where the spinous-process line is most tilted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EndPoint {
    /// Height along the spine, m.
    pub s_m: f64,
    /// The level whose tip is nearest.
    pub level: Level,
    /// Tilt `atan(dc/ds)` of the line there, degrees (positive: the line goes to the patient's
    /// right going up).
    pub tilt_deg: f64,
}

/// A curve's ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct CurveTruth {
    pub kind: CurveKind,
    pub side: Side,
    pub apex: Level,
    /// The angle the file asked for.
    pub cobb_deg: f64,
    /// The ground-truth angle measured on the spinous-process line (see the module docs).
    pub angle_deg: f64,
    pub lower_end: EndPoint,
    pub upper_end: EndPoint,
    /// Amplitude `A` of the curve's raised cosine, m.
    pub amplitude_m: f64,
}

/// One sample of the spinous-process line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinePoint {
    /// Height along the spine from L5, m.
    pub s_m: f64,
    /// Coronal offset toward the patient's right, m.
    pub lateral_m: f64,
    /// The point on the line, base frame.
    pub world: Vector3<f64>,
}

/// A curve's angle as measured on a sampled line by [`measure_curve_angles`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeasuredCurve {
    pub angle_deg: f64,
    /// `(s, tilt_deg)` of the lower and upper end points.
    pub lower: (f64, f64),
    pub upper: (f64, f64),
}

/// Measures the angle of each curve on a sampled spinous-process line (see the module docs).
///
/// `line` holds `(s, lateral)` samples in increasing `s` (at least 3); `apices` the curves' apex
/// heights and convex sides, in any order. The tilt is taken by central differences. Returns one
/// measurement per apex, in the order given; `None` if the line is too short or not increasing.
pub fn measure_curve_angles(
    line: &[(f64, f64)],
    apices: &[(f64, Side)],
) -> Option<Vec<MeasuredCurve>> {
    if line.len() < 3 || !line.windows(2).all(|w| w[1].0 > w[0].0) {
        return None;
    }
    let n = line.len();
    let tilt = |k: usize| {
        let (a, b) = (k.saturating_sub(1), (k + 1).min(n - 1));
        ((line[b].1 - line[a].1) / (line[b].0 - line[a].0))
            .atan()
            .to_degrees()
    };
    let mut order: Vec<usize> = (0..apices.len()).collect();
    order.sort_by(|&i, &j| apices[i].0.total_cmp(&apices[j].0));
    let mut out = vec![
        MeasuredCurve {
            angle_deg: 0.0,
            lower: (0.0, 0.0),
            upper: (0.0, 0.0),
        };
        apices.len()
    ];
    for (rank, &i) in order.iter().enumerate() {
        let (s_a, side) = apices[i];
        let lo = if rank == 0 {
            f64::NEG_INFINITY
        } else {
            apices[order[rank - 1]].0
        };
        let hi = if rank + 1 == order.len() {
            f64::INFINITY
        } else {
            apices[order[rank + 1]].0
        };
        let sg = side.sign();
        // Lower stretch: the line heads toward the convex side (σ φ largest); upper: away from it.
        let mut best_lo: Option<(f64, f64)> = None;
        let mut best_hi: Option<(f64, f64)> = None;
        for k in 0..n {
            let s = line[k].0;
            if s >= lo && s <= s_a {
                let t = tilt(k);
                if best_lo.is_none_or(|(_, b)| sg * t > sg * b) {
                    best_lo = Some((s, t));
                }
            }
            if s >= s_a && s <= hi {
                let t = tilt(k);
                if best_hi.is_none_or(|(_, b)| sg * t < sg * b) {
                    best_hi = Some((s, t));
                }
            }
        }
        let lower = best_lo.unwrap_or((line[0].0, tilt(0)));
        let upper = best_hi.unwrap_or((line[n - 1].0, tilt(n - 1)));
        out[i] = MeasuredCurve {
            angle_deg: sg * (lower.1 - upper.1),
            lower,
            upper,
        };
    }
    Some(out)
}

/// Sampling step of the line the amplitudes are solved on, m.
const SOLVE_STEP_M: f64 = 0.0005;

/// A loaded phantom. See the module docs.
#[derive(Debug, Clone)]
pub struct Phantom {
    spec: PhantomSpec,
    frame: PhantomFrame,
    tissue_depth_m: f64,
    fat_m: f64,
    material: ContactMaterial,
    /// The back's stiffness along the spine (see [`stiffness`]).
    stiffness: StiffnessProfile,
    /// Tip heights by level index (T1 = spine length .. L5 = 0).
    heights: [f64; LEVELS],
    coronal: CoronalCurve,
    rotation: Vec<RaisedCosine>,
    vertebrae: Vec<Vertebra>,
    curves: Vec<CurveTruth>,
    surface: BackSurface,
}

impl Phantom {
    /// Loads and checks a phantom file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, PhantomError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| PhantomError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Parses and checks a phantom document; `source_name` prefixes errors.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self, PhantomError> {
        let spec = PhantomSpec::from_toml_str(text, source_name)?;
        Self::from_spec(spec, source_name)
    }

    /// Every `*.toml` in a directory, sorted by file name.
    pub fn load_dir(dir: impl AsRef<Path>) -> Result<Vec<Self>, PhantomError> {
        let dir = dir.as_ref();
        let read_err = |e: std::io::Error| PhantomError::Read {
            path: dir.display().to_string(),
            reason: e.to_string(),
        };
        let mut paths: Vec<_> = std::fs::read_dir(dir)
            .map_err(read_err)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        paths.sort();
        paths.iter().map(Self::from_file).collect()
    }

    /// Builds the phantom of a checked spec.
    pub fn from_spec(spec: PhantomSpec, source_name: &str) -> Result<Self, PhantomError> {
        spec.validate(source_name)?;
        let out = Vector3::from(spec.out).normalize();
        let up0 = Vector3::from(spec.up).normalize();
        let up = (up0 - out * up0.dot(&out)).normalize();
        let frame = PhantomFrame {
            origin: Vector3::from(spec.origin_m),
            right: up.cross(&out),
            up,
            out,
        };
        let total: f64 = SEGMENT_MM.iter().sum();
        let mut heights = [0.0; LEVELS];
        for i in (0..LEVELS - 1).rev() {
            heights[i] = heights[i + 1] + spec.spine_length_m * SEGMENT_MM[i] / total;
        }
        let level_s = |x: f64| -> f64 {
            // Heights at a fractional level index, extrapolated past the ends.
            if x <= 0.0 {
                heights[0] + (heights[0] - heights[1]) * (-x)
            } else if x >= (LEVELS - 1) as f64 {
                heights[LEVELS - 1] - (heights[LEVELS - 2] - heights[LEVELS - 1]) * (x - 16.0)
            } else {
                let i = x.floor() as usize;
                let f = x - i as f64;
                heights[i] * (1.0 - f) + heights[i + 1] * f
            }
        };
        // The curves' bumps, their amplitudes solved together.
        let mut bumps = Vec::new();
        let mut targets = Vec::new();
        let mut apices = Vec::new();
        for c in &spec.curve {
            let apex = Level::from_label(&c.apex).ok_or_else(|| PhantomError::Field {
                source_name: source_name.into(),
                field: "curve.apex".into(),
                reason: "unknown label".into(),
            })?;
            let k = c.kind.half_span_levels();
            let a = apex.index() as f64;
            let w = level_s(a - k) - level_s(a + k);
            let centre = heights[apex.index()];
            let half = 0.5 * c.cobb_deg.to_radians();
            bumps.push(RaisedCosine {
                centre,
                half_width: w,
                amplitude: c.side.sign() * 2.0 * w / std::f64::consts::PI * half.tan(),
            });
            targets.push(c.cobb_deg);
            apices.push((centre, c.side));
        }
        let l = spec.spine_length_m;
        let measure = |bumps: &[RaisedCosine]| -> Vec<MeasuredCurve> {
            let curve = CoronalCurve::new(bumps.to_vec());
            let n = (l / SOLVE_STEP_M).round() as usize;
            let line: Vec<(f64, f64)> = (0..=n)
                .map(|k| {
                    let s = l * k as f64 / n as f64;
                    (s, curve.eval(s).0)
                })
                .collect();
            measure_curve_angles(&line, &apices).unwrap_or_default()
        };
        let nc = bumps.len();
        let mut converged = nc == 0;
        for _ in 0..40 {
            if nc == 0 {
                break;
            }
            let m = measure(&bumps);
            let r: Vec<f64> = (0..nc).map(|i| m[i].angle_deg - targets[i]).collect();
            if r.iter().all(|x| x.abs() < 1e-7) {
                converged = true;
                break;
            }
            let mut jac = nalgebra::DMatrix::zeros(nc, nc);
            for j in 0..nc {
                let mut b = bumps.clone();
                let h = 1e-6 * b[j].amplitude.abs().max(1e-3);
                b[j].amplitude += h * spec.curve[j].side.sign();
                let mj = measure(&b);
                for i in 0..nc {
                    jac[(i, j)] = (mj[i].angle_deg - m[i].angle_deg) / h;
                }
            }
            let rv = nalgebra::DVector::from_vec(r);
            let Some(step) = jac.lu().solve(&rv) else {
                break;
            };
            for j in 0..nc {
                let sg = spec.curve[j].side.sign();
                let mag = (bumps[j].amplitude.abs() - step[j]).clamp(1e-6, 0.3);
                bumps[j].amplitude = sg * mag;
            }
        }
        if !converged {
            return Err(PhantomError::Field {
                source_name: source_name.into(),
                field: "curve".into(),
                reason: "the curves' angles cannot all be realised on this spine".into(),
            });
        }
        let coronal = CoronalCurve::new(bumps.clone());
        let measured = measure(&bumps);
        let nearest_level = |s: f64| {
            let mut best = 0;
            for i in 0..LEVELS {
                if (heights[i] - s).abs() < (heights[best] - s).abs() {
                    best = i;
                }
            }
            Level(best as u8)
        };
        let curves: Vec<CurveTruth> = spec
            .curve
            .iter()
            .enumerate()
            .map(|(i, c)| CurveTruth {
                kind: c.kind,
                side: c.side,
                apex: Level::from_label(&c.apex).unwrap_or(Level::T1),
                cobb_deg: c.cobb_deg,
                angle_deg: measured[i].angle_deg,
                lower_end: EndPoint {
                    s_m: measured[i].lower.0,
                    level: nearest_level(measured[i].lower.0),
                    tilt_deg: measured[i].lower.1,
                },
                upper_end: EndPoint {
                    s_m: measured[i].upper.0,
                    level: nearest_level(measured[i].upper.0),
                    tilt_deg: measured[i].upper.1,
                },
                amplitude_m: bumps[i].amplitude.abs(),
            })
            .collect();
        // Axial rotation toward the convexity, 0.3° per degree of curve at the apex.
        let rotation: Vec<RaisedCosine> = spec
            .curve
            .iter()
            .zip(&bumps)
            .map(|(c, b)| RaisedCosine {
                centre: b.centre,
                half_width: b.half_width,
                amplitude: c.side.sign() * (0.3 * c.cobb_deg).to_radians(),
            })
            .collect();
        let tissue_depth_m = spec.tissue_depth();
        let fat_m = spec::default_fat_m(spec.bmi).min(0.7 * tissue_depth_m);
        let stiffness = StiffnessProfile::of_spec(&spec, &heights);
        let material = ContactMaterial {
            stiffness_n_per_m: stiffness.mean(),
            hunt_crossley_s_per_m: 20.0,
            friction_mu: 0.15,
            viscous_n_s_per_m: 5.0,
        };
        let mut phantom = Phantom {
            frame,
            tissue_depth_m,
            fat_m,
            material,
            stiffness,
            heights,
            coronal,
            rotation,
            vertebrae: Vec::new(),
            curves,
            surface: BackSurface::placeholder(),
            spec,
        };
        phantom.vertebrae = Level::all().map(|lv| phantom.build_vertebra(lv)).collect();
        phantom.surface = BackSurface::new(&phantom);
        Ok(phantom)
    }

    fn build_vertebra(&self, level: Level) -> Vertebra {
        let i = level.index();
        let s = self.heights[i];
        let spacing = match i {
            0 => self.heights[0] - self.heights[1],
            16 => self.heights[15] - self.heights[16],
            _ => 0.5 * (self.heights[i - 1] - self.heights[i + 1]),
        };
        // Lumbar-ness: 0 for T1..T10, 1 for L1..L5, graded over T11 and T12.
        let lam = match i {
            0..=9 => 0.0,
            10 => 1.0 / 3.0,
            11 => 2.0 / 3.0,
            _ => 1.0,
        };
        let mix = |t: f64, l: f64| t + (l - t) * lam;
        let rho = mix(0.0025, 0.0035);
        let sp_half = 0.5 * mix(0.60, 0.55) * spacing;
        let lam_a1 = mix(0.012, 0.015);
        let lam_b0 = mix(0.011, 0.017);
        let lamina_m = [0.75 * rho, lam_a1, lam_b0, lam_b0 + 0.003];
        let lam_c = mix(0.35, 0.10) * spacing;
        let lam_h = mix(0.30, 0.25) * spacing;
        let tp_b = lam_b0 + mix(0.006, 0.011);
        let transverse_m = [mix(0.014, 0.019), mix(0.027, 0.038), tp_b, tp_b + 0.001];
        let tp_h = mix(0.15, 0.12) * spacing;
        let rib_m = if lam < 0.5 {
            [transverse_m[1] - 0.003, 0.075, tp_b + 0.001, tp_b + 0.013]
        } else {
            [0.0, 0.0, 0.0, 0.0]
        };
        let rib_c = lam_c - 0.1 * spacing;
        let rib_h = 0.18 * spacing;
        let shape = VertebraShape {
            cap_radius_m: rho,
            cap_half_width_m: 0.9 * rho,
            process_s_m: [-sp_half, sp_half],
            process_edge_rise_m: mix(0.002, 0.003),
            lamina_m,
            lamina_s_m: [lam_c - lam_h, lam_c + lam_h],
            transverse_m,
            transverse_s_m: [lam_c - tp_h, lam_c + tp_h],
            rib_m,
            rib_s_m: [rib_c - rib_h, rib_c + rib_h],
            window_m: [lam_b0 + 0.005, lam_b0 + 0.028],
        };
        let (c, _, _) = self.coronal.eval(s);
        let theta = self.axial_rotation(s);
        // Vertebra (a, b) → local (r, n) about the tip.
        let (sn, cs) = theta.sin_cos();
        let place = |a: f64, b: f64, ds: f64| {
            let dr = a * cs + b * sn;
            let db = -a * sn + b * cs;
            self.frame.to_world(c + dr, s + ds, -db)
        };
        let lam_a = 0.5 * (lamina_m[0] + lamina_m[1]);
        let lam_b = 0.5 * (lamina_m[2] + lamina_m[3]);
        Vertebra {
            level,
            s_m: s,
            lateral_m: c,
            axial_rotation_rad: theta,
            spacing_m: spacing,
            tip: self.frame.to_world(c, s, 0.0),
            laminae: [place(-lam_a, lam_b, lam_c), place(lam_a, lam_b, lam_c)],
            transverse_processes: [
                place(-transverse_m[1], transverse_m[3], lam_c),
                place(transverse_m[1], transverse_m[3], lam_c),
            ],
            shape,
        }
    }

    pub fn spec(&self) -> &PhantomSpec {
        &self.spec
    }

    pub fn name(&self) -> &str {
        &self.spec.name
    }

    pub fn bmi(&self) -> f64 {
        self.spec.bmi
    }

    pub fn spine_length_m(&self) -> f64 {
        self.spec.spine_length_m
    }

    pub fn frame(&self) -> &PhantomFrame {
        &self.frame
    }

    /// Skin to spinous-process tip over the spine, m.
    pub fn tissue_depth_m(&self) -> f64 {
        self.tissue_depth_m
    }

    /// Subcutaneous fat thickness, m.
    pub fn fat_thickness_m(&self) -> f64 {
        self.fat_m
    }

    /// The seed of the tissue texture.
    pub fn seed(&self) -> u64 {
        self.spec.seed.unwrap_or(1)
    }

    /// What the probe presses into: Hunt–Crossley damping 20 s/m, gel friction μ = 0.15, viscous
    /// drag 5 N·s/m, and the tissue's stiffness, here the mean of its profile along the spine
    /// ([`Phantom::stiffness_at_n_per_m`] is the local one the contact model uses). Truth: nothing
    /// in the loop reads it.
    pub fn material(&self) -> ContactMaterial {
        self.material
    }

    /// The back surface for the contact model (a cheap clone).
    pub fn surface(&self) -> &BackSurface {
        &self.surface
    }

    /// The coronal curve `c(s)`.
    pub fn coronal(&self) -> &CoronalCurve {
        &self.coronal
    }

    /// Coronal offset of the spinous-process line at height `s`, m (toward the patient's right).
    pub fn lateral_offset_m(&self, s: f64) -> f64 {
        self.coronal.eval(s).0
    }

    /// Axial rotation of the spine at height `s`, rad.
    pub fn axial_rotation(&self, s: f64) -> f64 {
        self.rotation.iter().map(|b| b.eval(s).0).sum()
    }

    /// The 17 vertebrae, T1 first.
    pub fn vertebrae(&self) -> &[Vertebra] {
        &self.vertebrae
    }

    pub fn vertebra(&self, level: Level) -> &Vertebra {
        &self.vertebrae[level.index()]
    }

    /// The level whose spinous-process tip is nearest to height `s`.
    pub fn nearest_level(&self, s: f64) -> Level {
        let mut best = 0;
        for i in 0..LEVELS {
            if (self.heights[i] - s).abs() < (self.heights[best] - s).abs() {
                best = i;
            }
        }
        Level(best as u8)
    }

    /// The ground truth of each curve, in file order.
    pub fn curves(&self) -> &[CurveTruth] {
        &self.curves
    }

    /// The spinous-process line sampled every `step_m` (at least 0.1 mm) from L5 (`s = 0`) to T1.
    pub fn spinous_line(&self, step_m: f64) -> Vec<LinePoint> {
        let l = self.spec.spine_length_m;
        let n = (l / step_m.max(1e-4)).ceil().max(1.0) as usize;
        (0..=n)
            .map(|k| {
                let s = l * k as f64 / n as f64;
                let c = self.coronal.eval(s).0;
                LinePoint {
                    s_m: s,
                    lateral_m: c,
                    world: self.frame.to_world(c, s, 0.0),
                }
            })
            .collect()
    }

    /// Measures every curve's angle on a sampled line `(s, lateral)` (an estimate, or the truth),
    /// splitting it at this phantom's apices.
    pub fn measure_angles(&self, line: &[(f64, f64)]) -> Option<Vec<MeasuredCurve>> {
        let apices: Vec<(f64, Side)> = self
            .curves
            .iter()
            .map(|c| (self.heights[c.apex.index()], c.side))
            .collect();
        measure_curve_angles(line, &apices)
    }
}
