//! Simulated B-mode ultrasound: transverse images of a [`Phantom`]'s spine from the probe's pose.
//!
//! # Image and calibration
//! A frame is `width × height` 8-bit pixels (640 × 480), row-major, row 0 at the probe face. It
//! shows the probe's `x–z` plane: `u` (columns) across the 80 mm aperture, centred on the probe's
//! `z` axis and increasing toward the probe's `+x`; `v` (rows) down to 60 mm of depth along `z`.
//! [`ProbeGeometry::pixel_to_probe`] is the probe calibration: continuous pixel coordinates `(u, v)`
//! (pixel `(i, j)` covers `[i, i+1) × [j, j+1)`, its centre is `(i + ½, j + ½)`) map to the
//! probe-frame point `(x, 0, z)` with `x = (u/W − ½)·aperture`, `z = (v/H)·depth`.
//!
//! # What is rendered
//! Each image column is a beam along the probe's `z` from a point of the face. The renderer works
//! in the phantom's undeformed frame and, per column:
//! - finds where the beam enters the skin: a face point inside the skin compresses the tissue above
//!   the first bone uniformly (bone is rigid: it shows at its true distance from the face); a face
//!   point up to 1 mm outside the skin couples through gel (an anechoic band); beyond that the
//!   coupling fades out by 3 mm, and the column goes dark (a lifted, tilted probe);
//! - intersects the beam with each nearby vertebra's posterior elements (the spinous-process tip's
//!   rounded cap, the laminae, the transverse processes, the ribs at thoracic levels, the ligamentum
//!   flavum and the vertebral body's posterior wall seen through the interlaminar window): each bone
//!   echo's strength falls with the incidence angle (`cos⁴`) and fades over the elevation beam's
//!   half-width (1 mm) at the ends of its extent along the spine; below a bone, an acoustic shadow
//!   (the transmission left after each partially covering bone);
//! - fills the column with the tissue layers: skin, hypoechoic subcutaneous fat with septa, the
//!   fascia, striated muscle; attenuation `α f` (0.5 dB/cm/MHz at 7.5 MHz, both ways), 85 %
//!   compensated by the time-gain control;
//! - scales it by the coupling: the contact force (`F/(F + 4 N)`), the probe's tilt against the skin
//!   normal, and the column's contact. A weakly coupled probe also shows near-field reverberation
//!   haze: the image darkens and loses contrast at low force or tilt, and is clearer when pressed.
//!
//! Pixels are the log-compressed (60 dB) sum, in dB, of the column's echo level and Rayleigh
//! speckle (a precomputed 1024 × 1024 table of the magnitude of low-pass filtered complex Gaussian
//! noise, its grain about 0.3 mm axially and 0.6 mm laterally), floored by electronic noise (a
//! second look-up in the same table at a per-frame offset). The speckle is anchored to the tissue
//! laterally and changes every 1.5 mm along the spine (the elevation beam moving to new
//! scatterers). Rendering is a pure function of (seed, t, pose, force): the same inputs give the
//! same frame.

use crate::phantom::{BackSurface, Level, Phantom, PhantomFrame, VertebraShape};
use crate::rng::Rng;
use nalgebra::{Isometry3, Vector3};

/// The probe's image geometry (and its calibration, pixel ↔ probe frame).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProbeGeometry {
    pub width_px: usize,
    pub height_px: usize,
    /// Lateral field of view (the linear array's aperture), m.
    pub aperture_m: f64,
    /// Imaging depth, m.
    pub depth_m: f64,
}

impl Default for ProbeGeometry {
    fn default() -> Self {
        Self {
            width_px: 640,
            height_px: 480,
            aperture_m: 0.080,
            depth_m: 0.060,
        }
    }
}

impl ProbeGeometry {
    /// The probe-frame point `(x, 0, z)` imaged at continuous pixel coordinates `(u, v)`.
    pub fn pixel_to_probe(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new(
            (u / self.width_px as f64 - 0.5) * self.aperture_m,
            0.0,
            v / self.height_px as f64 * self.depth_m,
        )
    }

    /// The continuous pixel coordinates `(u, v)` of a probe-frame point (its `y` is ignored).
    pub fn probe_to_pixel(&self, p: &Vector3<f64>) -> (f64, f64) {
        (
            (p.x / self.aperture_m + 0.5) * self.width_px as f64,
            p.z / self.depth_m * self.height_px as f64,
        )
    }

    /// Metres per pixel across (x).
    pub fn lateral_m_per_px(&self) -> f64 {
        self.aperture_m / self.width_px as f64
    }

    /// Metres per pixel down (z).
    pub fn axial_m_per_px(&self) -> f64 {
        self.depth_m / self.height_px as f64
    }

    /// The `u` of the probe's centre line (`x = 0`).
    pub fn centre_u(&self) -> f64 {
        0.5 * self.width_px as f64
    }

    fn check(&self) -> Result<(), String> {
        let ok = (16..=4096).contains(&self.width_px)
            && (16..=4096).contains(&self.height_px)
            && self.aperture_m.is_finite()
            && (0.005..=0.5).contains(&self.aperture_m)
            && self.depth_m.is_finite()
            && (0.005..=0.5).contains(&self.depth_m);
        if ok {
            Ok(())
        } else {
            Err(format!("geometry: {self:?} is out of range"))
        }
    }
}

/// Renderer settings. Every field has a default (the Sonoptek probe of the paper).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct UltrasoundConfig {
    pub geometry: ProbeGeometry,
    /// Centre frequency, MHz (sets the attenuation).
    pub frequency_mhz: f64,
    /// Frame rate, Hz (for callers scheduling frames; the renderer takes the time it is given).
    pub frame_rate_hz: f64,
    /// Seed of the speckle and the electronic noise.
    pub seed: u64,
    /// Overall gain, dB.
    pub gain_db: f64,
    /// Displayed dynamic range of the log compression, dB.
    pub dynamic_range_db: f64,
    /// Tissue attenuation, dB/cm/MHz (one way).
    pub attenuation_db_per_cm_mhz: f64,
    /// Fraction of the round-trip attenuation the time-gain control compensates, [0, 1].
    pub tgc_compensation: f64,
    /// Contact force at which the coupling reaches half its full value, N.
    pub half_coupling_force_n: f64,
    /// Electronic noise level, dB below a perpendicular bone echo.
    pub noise_db: f64,
    /// Delay from acquisition to the frame (and its detection) reaching the control loop, s: the
    /// ultrasound machine's processing and transfer. The simulated machine renders on its own
    /// thread and delivers within this delay.
    pub latency_s: f64,
}

impl Default for UltrasoundConfig {
    fn default() -> Self {
        Self {
            geometry: ProbeGeometry::default(),
            frequency_mhz: 7.5,
            frame_rate_hz: 10.0,
            seed: 1,
            gain_db: 0.0,
            dynamic_range_db: 60.0,
            attenuation_db_per_cm_mhz: 0.5,
            tgc_compensation: 0.85,
            half_coupling_force_n: 4.0,
            noise_db: -56.0,
            latency_s: 0.02,
        }
    }
}

impl UltrasoundConfig {
    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        self.geometry.check()?;
        let range = |f: &str, x: f64, lo: f64, hi: f64| {
            if x.is_finite() && (lo..=hi).contains(&x) {
                Ok(())
            } else {
                Err(format!("{f}: {x} is outside [{lo}, {hi}]"))
            }
        };
        range("frequency_mhz", self.frequency_mhz, 1.0, 30.0)?;
        range("frame_rate_hz", self.frame_rate_hz, 0.1, 200.0)?;
        range("gain_db", self.gain_db, -40.0, 40.0)?;
        range("dynamic_range_db", self.dynamic_range_db, 20.0, 120.0)?;
        range(
            "attenuation_db_per_cm_mhz",
            self.attenuation_db_per_cm_mhz,
            0.0,
            5.0,
        )?;
        range("tgc_compensation", self.tgc_compensation, 0.0, 1.0)?;
        range(
            "half_coupling_force_n",
            self.half_coupling_force_n,
            0.01,
            100.0,
        )?;
        range("noise_db", self.noise_db, -120.0, 0.0)?;
        range("latency_s", self.latency_s, 0.0, 0.5)?;
        Ok(())
    }
}

/// One B-mode frame: its acquisition time, the probe pose then, and the pixels (row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Acquisition time, s.
    pub t: f64,
    /// The probe frame in the robot base frame at acquisition.
    pub pose: Isometry3<f64>,
    pub width: usize,
    pub height: usize,
    /// `width × height` bytes, row `v` at `pixels[v * width ..]`.
    pub pixels: Vec<u8>,
}

impl Frame {
    /// A black frame of the geometry's size (the preallocated buffer [`UltrasoundRenderer::render`]
    /// fills).
    pub fn new(geometry: &ProbeGeometry) -> Self {
        Self {
            t: 0.0,
            pose: Isometry3::identity(),
            width: geometry.width_px,
            height: geometry.height_px,
            pixels: vec![0; geometry.width_px * geometry.height_px],
        }
    }

    /// The pixel in column `u`, row `v`.
    #[inline]
    pub fn at(&self, u: usize, v: usize) -> u8 {
        self.pixels[v * self.width + u]
    }

    /// The frame as a binary PGM (P5) image, for looking at it.
    pub fn to_pgm(&self) -> Vec<u8> {
        let mut out = format!("P5\n{} {}\n255\n", self.width, self.height).into_bytes();
        out.extend_from_slice(&self.pixels);
        out
    }
}

/// What the renderer put in a frame, for evaluation only (a detector must not see it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameTruth {
    /// The spinous process the image plane cuts, if any (visibility above 0).
    pub process: Option<ProcessTruth>,
    /// The level whose tip is nearest to the image plane's centre.
    pub nearest_level: Level,
    /// Fraction of the columns coupled to the skin.
    pub contact_fraction: f64,
    /// The coupling factor from the contact force, (0, 1).
    pub force_coupling: f64,
}

/// A spinous process in a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProcessTruth {
    pub level: Level,
    /// Lateral offset of the tip in the probe frame (`x`), m: `offset_m / lateral_m_per_px` pixels
    /// from the centre column.
    pub offset_m: f64,
    /// Image depth of the echo's top at the tip's column, m.
    pub depth_m: f64,
    /// Pixel coordinates of the echo's top at the tip.
    pub u_px: f64,
    pub v_px: f64,
    /// 1 when the image plane cuts the process well inside its extent along the spine, falling to 0
    /// over the elevation beam's half-width beyond its ends.
    pub visibility: f64,
    /// Coupling of the tip's column (contact and tilt), [0, 1]; the force's share is separate.
    pub coupling: f64,
}

// Echo levels at normal incidence, dB relative to a perpendicular bone echo at the spinous process.
const DB_CAP: f64 = 0.0;
const DB_LAMINA: f64 = -3.0;
const DB_TRANSVERSE: f64 = -4.0;
const DB_RIB: f64 = -5.0;
const DB_BODY: f64 = -7.0;
const DB_FLAVUM: f64 = -16.0;
const DB_SKIN: f64 = -14.0;
const DB_FAT: f64 = -38.0;
const DB_SEPTUM: f64 = -24.0;
const DB_FASCIA: f64 = -13.0;
const DB_MUSCLE: f64 = -31.0;
const DB_STRIATION: f64 = -22.0;
const DB_GEL: f64 = -75.0;
const DB_DARK: f64 = -90.0;
/// Mean of the speckle's dB (the Rayleigh log's bias), removed so that the levels above are means.
const SPECKLE_MEAN_DB: f64 = -2.5;

const SKIN_M: f64 = 0.0015;
/// Decay of the reverberation haze with depth, dB/m.
const HAZE_DECAY_DB_PER_M: f64 = 300.0;
const ELEVATION_HALF_M: f64 = 0.001;
/// Half-width of the lateral beam profile: bone edges and their shadows are soft over it.
const LATERAL_HALF_M: f64 = 0.0004;
const GEL_FULL_M: f64 = 0.001;
const GEL_MAX_M: f64 = 0.003;
const STRIATION_PERIOD_M: f64 = 0.0032;
const SEPTUM_PERIOD_M: f64 = 0.0045;

const TABLE_BITS: usize = 10;
const TABLE: usize = 1 << TABLE_BITS;
const TABLE_MASK: usize = TABLE - 1;
/// Speckle table quantisation: `q = (dB + 40) · 4`.
const Q_PER_DB: f64 = 4.0;
const Q_OFFSET_DB: f64 = 40.0;

/// What a structure is made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Bone,
    Soft,
}

/// A beam's crossing of a structure.
#[derive(Debug, Clone, Copy)]
struct Hit {
    /// Distance from the face along the beam, m.
    z: f64,
    /// Echo level, dB (incidence included).
    db: f64,
    /// Fraction of the beam's elevation the structure covers, [0, 1].
    vis: f64,
    kind: Kind,
    /// Whether it is a spinous-process cap (and of which vertebra).
    cap_of: Option<usize>,
}

const MAX_HITS: usize = 12;

/// A vertebra in the renderer's terms (phantom-local).
#[derive(Debug, Clone, Copy)]
struct Vert {
    level: Level,
    s: f64,
    c: f64,
    sin: f64,
    cos: f64,
    spacing: f64,
    shape: VertebraShape,
}

/// A beam: face point and direction in phantom-local `(r, s, n)`.
#[derive(Debug, Clone, Copy)]
struct Beam {
    p: Vector3<f64>,
    d: Vector3<f64>,
}

/// Linear `x0 + x1 z` coordinates of a beam in a vertebra's frame.
#[derive(Debug, Clone, Copy)]
struct VBeam {
    a: (f64, f64),
    b: (f64, f64),
    s: (f64, f64),
}

#[inline]
fn fade(sigma: f64, lo: f64, hi: f64) -> f64 {
    let inside = (sigma - lo).min(hi - sigma);
    ((inside + ELEVATION_HALF_M) / (2.0 * ELEVATION_HALF_M)).clamp(0.0, 1.0)
}

/// Coverage of the lateral beam profile by a structure spanning `[lo, hi]` laterally at `a`.
#[inline]
fn lateral_fade(a: f64, lo: f64, hi: f64) -> f64 {
    let inside = (a - lo).min(hi - a);
    ((inside + LATERAL_HALF_M) / (2.0 * LATERAL_HALF_M)).clamp(0.0, 1.0)
}

/// `40 log10(cos θ)` of a beam against a surface gradient, floored.
#[inline]
fn incidence_db(grad: (f64, f64, f64), dir: (f64, f64, f64)) -> f64 {
    let g = (grad.0 * grad.0 + grad.1 * grad.1 + grad.2 * grad.2).sqrt();
    let d = (dir.0 * dir.0 + dir.1 * dir.1 + dir.2 * dir.2).sqrt();
    let c = ((grad.0 * dir.0 + grad.1 * dir.1 + grad.2 * dir.2).abs() / (g * d).max(1e-12))
        .clamp(0.03, 1.0);
    40.0 * c.log10()
}

impl Vert {
    fn beam(&self, beam: &Beam) -> VBeam {
        // Local (Δr, b' = −n) about the tip, then rotated into the vertebra's axes.
        let (ar0, ar1) = (beam.p.x - self.c, beam.d.x);
        let (br0, br1) = (-beam.p.z, -beam.d.z);
        VBeam {
            a: (
                ar0 * self.cos - br0 * self.sin,
                ar1 * self.cos - br1 * self.sin,
            ),
            b: (
                ar0 * self.sin + br0 * self.cos,
                ar1 * self.sin + br1 * self.cos,
            ),
            s: (beam.p.y - self.s, beam.d.y),
        }
    }

    /// Crossings of a beam with this vertebra's structures, appended to `hits`.
    fn intersect(&self, vb: &VBeam, index: usize, hits: &mut [Hit; MAX_HITS], n: &mut usize) {
        let sh = &self.shape;
        let dir = (vb.a.1, vb.b.1, vb.s.1);
        let mut push = |h: Hit| {
            if *n < MAX_HITS && h.vis > 0.0 {
                hits[*n] = h;
                *n += 1;
            }
        };
        // Spinous-process cap: a² + (b − ρ − e(σ))² = ρ², e = rise (σ/half)².
        let rho = sh.cap_radius_m;
        let half = 0.5 * (sh.process_s_m[1] - sh.process_s_m[0]);
        let mid = 0.5 * (sh.process_s_m[1] + sh.process_s_m[0]);
        if vb.b.1.abs() > 1e-6 {
            let z_tip = -vb.b.0 / vb.b.1;
            let sig = vb.s.0 + vb.s.1 * z_tip;
            let vis = fade(sig, sh.process_s_m[0], sh.process_s_m[1]);
            if vis > 0.0 {
                let x = ((sig - mid) / half).clamp(-1.5, 1.5);
                let e = sh.process_edge_rise_m * x * x;
                let de = 2.0 * sh.process_edge_rise_m * x / half;
                let bc = vb.b.0 - rho - e;
                let qa = vb.a.1 * vb.a.1 + vb.b.1 * vb.b.1;
                let qb = 2.0 * (vb.a.0 * vb.a.1 + bc * vb.b.1);
                let qc = vb.a.0 * vb.a.0 + bc * bc - rho * rho;
                let disc = qb * qb - 4.0 * qa * qc;
                if disc >= 0.0 {
                    let z = (-qb - disc.sqrt()) / (2.0 * qa);
                    let a = vb.a.0 + vb.a.1 * z;
                    let b = vb.b.0 + vb.b.1 * z;
                    if a.abs() <= sh.cap_half_width_m + LATERAL_HALF_M {
                        let gb = b - rho - e;
                        push(Hit {
                            z,
                            db: DB_CAP + incidence_db((a, gb, -gb * de), dir),
                            vis: vis * lateral_fade(a.abs(), -1.0, sh.cap_half_width_m),
                            kind: Kind::Bone,
                            cap_of: Some(index),
                        });
                    }
                }
            }
        }
        // Laminae, transverse processes, ribs: b = B0 + k (|a| − A0) on A0 ≤ |a| ≤ A1.
        let segs = [
            (&sh.lamina_m, &sh.lamina_s_m, DB_LAMINA),
            (&sh.transverse_m, &sh.transverse_s_m, DB_TRANSVERSE),
            (&sh.rib_m, &sh.rib_s_m, DB_RIB),
        ];
        for (g, srange, db0) in segs {
            if g[1] <= g[0] {
                continue;
            }
            let k = (g[3] - g[2]) / (g[1] - g[0]);
            for side in [-1.0, 1.0] {
                // b0 + b1 z = g2 + k (side (a0 + a1 z) − g0)
                let den = vb.b.1 - k * side * vb.a.1;
                if den.abs() < 1e-9 {
                    continue;
                }
                let z = (g[2] + k * (side * vb.a.0 - g[0]) - vb.b.0) / den;
                let a = side * (vb.a.0 + vb.a.1 * z);
                if a < g[0] - LATERAL_HALF_M || a > g[1] + LATERAL_HALF_M {
                    continue;
                }
                let sig = vb.s.0 + vb.s.1 * z;
                let vis = fade(sig, srange[0], srange[1]) * lateral_fade(a, g[0], g[1]);
                push(Hit {
                    z,
                    db: db0 + incidence_db((-k * side, 1.0, 0.0), dir),
                    vis,
                    kind: Kind::Bone,
                    cap_of: None,
                });
            }
        }
        // The interlaminar window: ligamentum flavum (soft) and the vertebral body (bone), flat, over
        // the vertebra's segment, at the midline.
        let seg = [
            0.5 * (sh.lamina_s_m[0] + sh.lamina_s_m[1]) - 0.5 * self.spacing,
            0.5 * (sh.lamina_s_m[0] + sh.lamina_s_m[1]) + 0.5 * self.spacing,
        ];
        for (depth, kind, db0, width) in [
            (sh.window_m[0], Kind::Soft, DB_FLAVUM, sh.lamina_m[1]),
            (sh.window_m[1], Kind::Bone, DB_BODY, 0.015),
        ] {
            if vb.b.1.abs() < 1e-6 {
                continue;
            }
            let z = (depth - vb.b.0) / vb.b.1;
            let a = vb.a.0 + vb.a.1 * z;
            if a.abs() > width + LATERAL_HALF_M {
                continue;
            }
            let sig = vb.s.0 + vb.s.1 * z;
            let vis = fade(sig, seg[0], seg[1]) * lateral_fade(a, -width, width);
            push(Hit {
                z,
                db: db0 + incidence_db((0.0, 1.0, 0.0), dir),
                vis,
                kind,
                cap_of: None,
            });
        }
    }
}

/// Renders frames of one phantom. Construction precomputes the speckle table; [`Self::render`]
/// does not allocate.
#[derive(Debug, Clone)]
pub struct UltrasoundRenderer {
    cfg: UltrasoundConfig,
    frame: PhantomFrame,
    surface: BackSurface,
    verts: Vec<Vert>,
    tissue_depth_m: f64,
    fat_m: f64,
    texture_seed: u64,
    /// Speckle magnitude in dB, quantised, `TABLE × TABLE`.
    speckle: Vec<u8>,
    /// Residual attenuation after the TGC per row, dB.
    row_att_db: Vec<f64>,
    /// Work buffers: a column's level (display units) per row, and the candidate vertebrae.
    column: Vec<f32>,
    candidates: Vec<usize>,
}

/// One column's geometry.
#[derive(Debug, Clone, Copy)]
struct ColumnGeom {
    /// Penetration of the face point into the skin along the beam, m (negative: a gap).
    delta: f64,
    /// Coupling of the column (contact, tilt), [0, 1].
    coupling: f64,
    hits: [Hit; MAX_HITS],
    n_hits: usize,
    /// Compression of the soft tissue above the first bone, (0, 1].
    kappa: f64,
    /// Undeformed depth below the skin of the first full bone (or the compressible default), m.
    bone_depth: f64,
    /// Tissue lateral coordinate of the column (for the texture).
    r: f64,
}

fn hash64(mut x: u64) -> u64 {
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
    x ^= x >> 33;
    x = x.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    x ^ (x >> 33)
}

impl UltrasoundRenderer {
    /// A renderer for `phantom`. Fails (naming the field) if the configuration is out of range.
    pub fn new(phantom: &Phantom, cfg: UltrasoundConfig) -> Result<Self, String> {
        cfg.validate()?;
        let g = cfg.geometry;
        let verts = phantom
            .vertebrae()
            .iter()
            .map(|v| Vert {
                level: v.level,
                s: v.s_m,
                c: v.lateral_m,
                sin: v.axial_rotation_rad.sin(),
                cos: v.axial_rotation_rad.cos(),
                spacing: v.spacing_m,
                shape: v.shape,
            })
            .collect();
        let alpha_round_trip_db_per_m =
            2.0 * cfg.attenuation_db_per_cm_mhz * cfg.frequency_mhz * 100.0;
        let row_att_db = (0..g.height_px)
            .map(|v| {
                let z = (v as f64 + 0.5) * g.axial_m_per_px();
                -alpha_round_trip_db_per_m * (1.0 - cfg.tgc_compensation) * z
            })
            .collect();
        Ok(Self {
            cfg,
            frame: *phantom.frame(),
            surface: phantom.surface().clone(),
            verts,
            tissue_depth_m: phantom.tissue_depth_m(),
            fat_m: phantom.fat_thickness_m(),
            texture_seed: phantom.seed(),
            speckle: speckle_table(cfg.seed, &g),
            row_att_db,
            column: vec![0.0; g.height_px],
            candidates: Vec::with_capacity(crate::phantom::LEVELS),
        })
    }

    pub fn config(&self) -> &UltrasoundConfig {
        &self.cfg
    }

    pub fn geometry(&self) -> &ProbeGeometry {
        &self.cfg.geometry
    }

    /// The coupling factor of a contact force, `F/(F + F½)`, 0 at or below zero force.
    pub fn force_coupling(&self, force_n: f64) -> f64 {
        if force_n > 0.0 {
            force_n / (force_n + self.cfg.half_coupling_force_n)
        } else {
            0.0
        }
    }

    /// Renders the frame seen at time `t` from `probe_pose` (probe frame in the base frame) pressing
    /// with `contact_force_n` into `out` (which must have this geometry's size; it is resized
    /// otherwise, allocating once). Returns what was rendered, for evaluation.
    pub fn render(
        &mut self,
        t: f64,
        probe_pose: &Isometry3<f64>,
        contact_force_n: f64,
        out: &mut Frame,
    ) -> FrameTruth {
        let g = self.cfg.geometry;
        let (w, h) = (g.width_px, g.height_px);
        if out.pixels.len() != w * h {
            out.pixels.resize(w * h, 0);
        }
        out.width = w;
        out.height = h;
        out.t = t;
        out.pose = *probe_pose;

        let rot = probe_pose.rotation.to_rotation_matrix().into_inner();
        let o = self.frame.to_local(&probe_pose.translation.vector);
        let ex = self.frame.dir_to_local(&rot.column(0).into_owned());
        let ez = self.frame.dir_to_local(&rot.column(2).into_owned());
        let q_force = self.force_coupling(contact_force_n);

        // Candidate vertebrae: those near the image plane's extent along the spine.
        self.candidates.clear();
        let mut s_lo = f64::INFINITY;
        let mut s_hi = f64::NEG_INFINITY;
        for (x, z) in [
            (-0.5 * g.aperture_m, 0.0),
            (0.5 * g.aperture_m, 0.0),
            (-0.5 * g.aperture_m, g.depth_m),
            (0.5 * g.aperture_m, g.depth_m),
        ] {
            let s = o.y + ex.y * x + ez.y * z;
            s_lo = s_lo.min(s);
            s_hi = s_hi.max(s);
        }
        for (i, v) in self.verts.iter().enumerate() {
            if v.s + v.spacing > s_lo && v.s - v.spacing < s_hi {
                self.candidates.push(i);
            }
        }
        let mut nearest = 0;
        for (i, v) in self.verts.iter().enumerate() {
            if (v.s - o.y).abs() < (self.verts[nearest].s - o.y).abs() {
                nearest = i;
            }
        }

        // Display mapping: level dB → grey, with the speckle's quantised dB added.
        let dr = self.cfg.dynamic_range_db;
        let k_disp = 255.0 / dr;
        let k_q = (k_disp / Q_PER_DB) as f32;
        let base_q = -(Q_OFFSET_DB * k_disp) as f32;
        let noise_level = ((self.cfg.noise_db + dr) * k_disp) as f32 + base_q;

        // Speckle anchoring: laterally to the tissue, renewed every 1.5 mm along the spine; noise
        // offsets per frame.
        let lat_px = (o.x / g.lateral_m_per_px()).round() as i64;
        let bucket = (o.y / 0.0015).floor() as i64 as u64;
        let hs = hash64(bucket ^ self.cfg.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let su = (hs as usize).wrapping_add(lat_px as usize) & TABLE_MASK;
        let sv = ((hs >> 20) as usize) & TABLE_MASK;
        let hn = hash64(t.to_bits() ^ self.cfg.seed.rotate_left(17) ^ 0xA5A5_5A5A);
        let nu = (hn as usize) & TABLE_MASK;
        let nv = ((hn >> 24) as usize) & TABLE_MASK;

        let mut coupled = 0usize;
        let mut truth_process: Option<ProcessTruth> = None;
        let mut best_vis = 0.0;
        for u in 0..w {
            let x = (u as f64 + 0.5) / w as f64 * g.aperture_m - 0.5 * g.aperture_m;
            let beam = Beam {
                p: o + ex * x,
                d: ez,
            };
            let geom = self.column_geometry(&beam);
            if geom.coupling > 0.0 {
                coupled += 1;
            }
            self.fill_column(&geom, q_force, k_disp);
            // Pixels: column level + speckle, floored by noise.
            let col = &self.column;
            let su_u = (su + u) & TABLE_MASK;
            let nu_u = (nu + u) & TABLE_MASK;
            for v in 0..h {
                let spk = self.speckle[((sv + v) & TABLE_MASK) * TABLE + su_u] as f32;
                let nse = self.speckle[((nv + v) & TABLE_MASK) * TABLE + nu_u] as f32;
                let val = (col[v] + base_q + k_q * spk).max(noise_level + k_q * nse);
                out.pixels[v * w + u] = val.clamp(0.0, 255.0) as u8;
            }
        }

        // The truth: the most visible spinous process cut by the image plane within the image.
        for &i in &self.candidates {
            let vt = self.verts[i];
            let tip = Vector3::new(vt.c, vt.s, 0.0);
            let rel = tip - o;
            let x_tip = rel.dot(&ex);
            if x_tip.abs() > 0.5 * g.aperture_m {
                continue;
            }
            let beam = Beam {
                p: o + ex * x_tip,
                d: ez,
            };
            let geom = self.column_geometry(&beam);
            for k in 0..geom.n_hits {
                let hit = geom.hits[k];
                if hit.cap_of == Some(i) && hit.vis > best_vis {
                    best_vis = hit.vis;
                    let depth = self.image_depth(&geom, hit.z);
                    let (u_px, v_px) = g.probe_to_pixel(&Vector3::new(x_tip, 0.0, depth));
                    truth_process = Some(ProcessTruth {
                        level: vt.level,
                        offset_m: x_tip,
                        depth_m: depth,
                        u_px,
                        v_px,
                        visibility: hit.vis,
                        coupling: geom.coupling,
                    });
                }
            }
        }
        FrameTruth {
            process: truth_process,
            nearest_level: self.verts[nearest].level,
            contact_fraction: coupled as f64 / w as f64,
            force_coupling: q_force,
        }
    }

    /// Image depth of a crossing at undeformed beam distance `z` (through the column's compression).
    fn image_depth(&self, geom: &ColumnGeom, z: f64) -> f64 {
        let u = z + geom.delta;
        if geom.delta <= 0.0 {
            z
        } else if u <= geom.bone_depth {
            u * geom.kappa
        } else {
            u - geom.delta
        }
    }

    fn column_geometry(&self, beam: &Beam) -> ColumnGeom {
        let (hgt, hr, hs) = self.surface.height(beam.p.x, beam.p.y);
        let dn = -beam.d.z;
        let delta = (hgt - beam.p.z) / dn.max(0.2);
        // Coupling: full in contact or through up to 1 mm of gel, fading out by 3 mm; the beam's
        // tilt against the skin normal costs cos⁴.
        let contact = if delta >= -GEL_FULL_M {
            1.0
        } else {
            ((delta + GEL_MAX_M) / (GEL_MAX_M - GEL_FULL_M)).clamp(0.0, 1.0)
        };
        let nrm = Vector3::new(-hr, -hs, 1.0).normalize();
        let cos_tilt = (-beam.d.dot(&nrm)).clamp(0.0, 1.0);
        let coupling = contact * cos_tilt.powi(4);
        let mut geom = ColumnGeom {
            delta,
            coupling,
            hits: [Hit {
                z: 0.0,
                db: 0.0,
                vis: 0.0,
                kind: Kind::Soft,
                cap_of: None,
            }; MAX_HITS],
            n_hits: 0,
            kappa: 1.0,
            bone_depth: self.tissue_depth_m + 0.02,
            r: beam.p.x,
        };
        for &i in &self.candidates {
            let vt = &self.verts[i];
            let vb = vt.beam(beam);
            vt.intersect(&vb, i, &mut geom.hits, &mut geom.n_hits);
        }
        // Keep crossings below the skin, sorted by depth.
        let mut n = 0;
        for k in 0..geom.n_hits {
            if geom.hits[k].z + delta > 0.0 {
                geom.hits[n] = geom.hits[k];
                n += 1;
            }
        }
        geom.n_hits = n;
        geom.hits[..n].sort_unstable_by(|a, b| a.z.total_cmp(&b.z));
        // Compression above the first bone that covers most of the beam.
        if let Some(first) = geom.hits[..n]
            .iter()
            .find(|h| h.kind == Kind::Bone && h.vis > 0.5)
        {
            geom.bone_depth = first.z + delta;
        }
        if delta > 0.0 {
            geom.kappa = ((geom.bone_depth - delta) / geom.bone_depth).max(0.15);
        }
        geom
    }

    /// Fills `self.column` with the column's level per row in display units (before speckle).
    fn fill_column(&mut self, geom: &ColumnGeom, q_force: f64, k_disp: f64) {
        let g = self.cfg.geometry;
        let h = g.height_px;
        let dz = g.axial_m_per_px();
        let dr = self.cfg.dynamic_range_db;
        let to_disp = |db: f64| ((db + dr) * k_disp) as f32;
        let coupling = geom.coupling * q_force;
        if coupling <= 1e-4 {
            let dark = to_disp(DB_DARK);
            self.column.iter_mut().for_each(|c| *c = dark);
            return;
        }
        let cpl_db = 20.0 * coupling.log10() + self.cfg.gain_db - SPECKLE_MEAN_DB;
        // Soft-tissue layers by undeformed depth below the skin, u.
        let fat_end = SKIN_M + self.fat_m;
        let fascia = fat_end + 0.0004;
        let delta = geom.delta;
        let kappa = geom.kappa;
        let bone_depth = geom.bone_depth;
        let u_of = |zp: f64| -> f64 {
            if delta <= 0.0 {
                zp + delta
            } else if zp <= (bone_depth - delta).max(0.0) {
                zp / kappa
            } else {
                zp + delta
            }
        };
        // Reverberation clutter of a weak coupling: a haze, strongest near the face, that fills
        // the shadows and flattens the image.
        let haze_db = -33.0 + 50.0 * (1.0 - coupling).max(1e-3).log10();
        for v in 0..h {
            let zp = (v as f64 + 0.5) * dz;
            let u = u_of(zp);
            let tissue = if u < 0.0 {
                DB_GEL
            } else if u < SKIN_M {
                DB_SKIN
            } else if u < fat_end {
                DB_FAT
            } else if u < fascia {
                DB_FASCIA
            } else {
                DB_MUSCLE
            };
            self.column[v] = to_disp(tissue + cpl_db + self.row_att_db[v]);
        }
        // Thin bright lines: the fascia, septa in the fat, striations in the muscle. Their depths
        // wander with the tissue's lateral coordinate.
        let r = geom.r;
        let ts = self.texture_seed as f64;
        let line = |u_line: f64, db: f64, col: &mut [f32]| {
            let zp = if delta <= 0.0 {
                u_line - delta
            } else if u_line <= bone_depth {
                u_line * kappa
            } else {
                u_line - delta
            };
            let vc = zp / dz - 0.5;
            if vc < -2.0 || vc > h as f64 + 2.0 {
                return;
            }
            let v0 = vc.floor() as i64;
            for dv in -1..=2 {
                let v = v0 + dv;
                if v < 0 || v >= h as i64 {
                    continue;
                }
                let x = (v as f64 - vc).abs();
                let lvl = db - 9.0 * x * x + cpl_db + self.row_att_db[v as usize];
                let d = to_disp(lvl);
                if d > col[v as usize] {
                    col[v as usize] = d;
                }
            }
        };
        line(fascia - 0.0002, DB_FASCIA, &mut self.column);
        let mut k = 0.0;
        while k < 8.0 {
            let u_s = SKIN_M + SEPTUM_PERIOD_M * (k + 0.6 + 0.3 * (r * 90.0 + k * 1.7 + ts).sin());
            if u_s < fat_end - 0.0005 && ((r * 300.0 + k * 2.3 + ts).sin() > 0.0) {
                line(u_s, DB_SEPTUM, &mut self.column);
            }
            k += 1.0;
        }
        let mut k = 0.0;
        let u_max = u_of(g.depth_m);
        while fascia + STRIATION_PERIOD_M * k < u_max && k < 40.0 {
            let u_l = fascia
                + STRIATION_PERIOD_M * (k + 0.7 + 0.25 * (r * 250.0 + k * 0.9 + 2.0 * ts).sin());
            if (r * 400.0 + k * 1.3 + ts).sin() + 0.5 * (r * 170.0 + k * 2.9).sin() > 0.3 {
                line(u_l, DB_STRIATION, &mut self.column);
            }
            k += 1.0;
        }
        // Echoes and shadows, shallowest first.
        let mut transmission = 1.0f64;
        for k in 0..geom.n_hits {
            let hit = geom.hits[k];
            let zp = self.image_depth(geom, hit.z);
            let vc = zp / dz - 0.5;
            if vc >= h as f64 || transmission < 1e-3 {
                break;
            }
            let amp_db = hit.db + 20.0 * (hit.vis * transmission).max(1e-6).log10() + cpl_db;
            let v0 = vc.round() as i64;
            const PROFILE: [f64; 10] = [8.0, 0.0, 0.0, 0.0, 3.0, 8.0, 14.0, 20.0, 26.0, 32.0];
            let shadow_from = v0 + 4;
            if hit.kind == Kind::Bone {
                // Shadow below the echo: the tissue's level scaled by what still passes.
                let t_after = (transmission * (1.0 - 0.997 * hit.vis)).max(1e-4);
                let sh = to_disp(20.0 * (t_after / transmission).log10()) - to_disp(0.0);
                for v in shadow_from.max(0)..h as i64 {
                    self.column[v as usize] += sh;
                }
                transmission = t_after;
            }
            for (j, fall) in PROFILE.iter().enumerate() {
                let v = v0 - 1 + j as i64;
                if v < 0 || v >= h as i64 {
                    continue;
                }
                let fall = if hit.kind == Kind::Soft {
                    *fall * 2.0
                } else {
                    *fall
                };
                let d = to_disp(amp_db - fall + self.row_att_db[v as usize]);
                if d > self.column[v as usize] {
                    self.column[v as usize] = d;
                }
            }
        }
        // The haze lies over everything, shadows included.
        for v in 0..h {
            let zp = (v as f64 + 0.5) * dz;
            let d = to_disp(haze_db - zp * HAZE_DECAY_DB_PER_M);
            if d > self.column[v] {
                self.column[v] = d;
            }
        }
    }
}

/// Rayleigh speckle: the magnitude of complex Gaussian noise low-pass filtered (Gaussian kernels of
/// σ = 0.15 mm axially and 0.3 mm laterally, as pixels of the geometry), normalised to unit mean
/// power, as quantised dB.
fn speckle_table(seed: u64, g: &ProbeGeometry) -> Vec<u8> {
    let mut rng = Rng::new(seed ^ 0x5EC1_E5EE_D000_0001);
    let n = TABLE * TABLE;
    let mut re: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    let mut im: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    let sigma_u = (0.0003 / g.lateral_m_per_px()).max(0.5);
    let sigma_v = (0.00015 / g.axial_m_per_px()).max(0.5);
    let kernel = |sigma: f64| -> Vec<f32> {
        let r = (3.0 * sigma).ceil() as i64;
        (-r..=r)
            .map(|i| (-(i as f64).powi(2) / (2.0 * sigma * sigma)).exp() as f32)
            .collect()
    };
    let ku = kernel(sigma_u);
    let kv = kernel(sigma_v);
    let mut tmp = vec![0.0f32; n];
    for buf in [&mut re, &mut im] {
        // Along u (within a row), wrapping.
        let ru = (ku.len() / 2) as i64;
        for v in 0..TABLE {
            let row = &buf[v * TABLE..(v + 1) * TABLE];
            for u in 0..TABLE {
                let mut acc = 0.0;
                for (j, kk) in ku.iter().enumerate() {
                    let uu = (u as i64 + j as i64 - ru).rem_euclid(TABLE as i64) as usize;
                    acc += kk * row[uu];
                }
                tmp[v * TABLE + u] = acc;
            }
        }
        // Along v (down a column), wrapping.
        let rv = (kv.len() / 2) as i64;
        for v in 0..TABLE {
            for u in 0..TABLE {
                let mut acc = 0.0;
                for (j, kk) in kv.iter().enumerate() {
                    let vv = (v as i64 + j as i64 - rv).rem_euclid(TABLE as i64) as usize;
                    acc += kk * tmp[vv * TABLE + u];
                }
                buf[v * TABLE + u] = acc;
            }
        }
    }
    let power: f64 = re
        .iter()
        .zip(&im)
        .map(|(a, b)| (a * a + b * b) as f64)
        .sum::<f64>()
        / n as f64;
    re.iter()
        .zip(&im)
        .map(|(a, b)| {
            let p = (a * a + b * b) as f64 / power;
            let db = 10.0 * p.max(1e-12).log10();
            ((db + Q_OFFSET_DB) * Q_PER_DB).round().clamp(0.0, 255.0) as u8
        })
        .collect()
}
