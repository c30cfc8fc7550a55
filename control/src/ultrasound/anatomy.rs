//! The phantom as the beams meet it: each vertebra's posterior elements in the renderer's terms,
//! a beam's crossings with them (echo level by incidence, coverage of the elevation and lateral
//! beam), the echo levels of the tissues, and a column's geometry.

use crate::phantom::{Level, VertebraShape};
use nalgebra::Vector3;

// Echo levels at normal incidence, dB relative to a perpendicular bone echo at the spinous process.
pub(super) const DB_CAP: f64 = 0.0;
pub(super) const DB_LAMINA: f64 = -3.0;
pub(super) const DB_TRANSVERSE: f64 = -4.0;
pub(super) const DB_RIB: f64 = -5.0;
pub(super) const DB_BODY: f64 = -7.0;
pub(super) const DB_FLAVUM: f64 = -16.0;
pub(super) const DB_SKIN: f64 = -14.0;
pub(super) const DB_FAT: f64 = -38.0;
pub(super) const DB_SEPTUM: f64 = -24.0;
pub(super) const DB_FASCIA: f64 = -13.0;
pub(super) const DB_MUSCLE: f64 = -31.0;
pub(super) const DB_STRIATION: f64 = -22.0;
pub(super) const DB_GEL: f64 = -75.0;
pub(super) const DB_DARK: f64 = -90.0;
/// Mean of the speckle's dB (the Rayleigh log's bias), removed so that the levels above are means.
pub(super) const SPECKLE_MEAN_DB: f64 = -2.5;

pub(super) const SKIN_M: f64 = 0.0015;
/// Decay of the reverberation haze with depth, dB/m.
pub(super) const HAZE_DECAY_DB_PER_M: f64 = 300.0;
pub(super) const ELEVATION_HALF_M: f64 = 0.001;
/// Half-width of the lateral beam profile: bone edges and their shadows are soft over it.
pub(super) const LATERAL_HALF_M: f64 = 0.0004;
pub(super) const GEL_FULL_M: f64 = 0.001;
pub(super) const GEL_MAX_M: f64 = 0.003;
pub(super) const STRIATION_PERIOD_M: f64 = 0.0032;
pub(super) const SEPTUM_PERIOD_M: f64 = 0.0045;

/// What a structure is made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Kind {
    Bone,
    Soft,
}

/// A beam's crossing of a structure.
#[derive(Debug, Clone, Copy)]
pub(super) struct Hit {
    /// Distance from the face along the beam, m.
    pub(super) z: f64,
    /// Echo level, dB (incidence included).
    pub(super) db: f64,
    /// Fraction of the beam's elevation the structure covers, [0, 1].
    pub(super) vis: f64,
    pub(super) kind: Kind,
    /// Whether it is a spinous-process cap (and of which vertebra).
    pub(super) cap_of: Option<usize>,
}

pub(super) const MAX_HITS: usize = 12;

/// A vertebra in the renderer's terms (phantom-local).
#[derive(Debug, Clone, Copy)]
pub(super) struct Vert {
    pub(super) level: Level,
    pub(super) s: f64,
    pub(super) c: f64,
    pub(super) sin: f64,
    pub(super) cos: f64,
    pub(super) spacing: f64,
    pub(super) shape: VertebraShape,
}

/// A beam: face point and direction in phantom-local `(r, s, n)`.
#[derive(Debug, Clone, Copy)]
pub(super) struct Beam {
    pub(super) p: Vector3<f64>,
    pub(super) d: Vector3<f64>,
}

/// Linear `x0 + x1 z` coordinates of a beam in a vertebra's frame.
#[derive(Debug, Clone, Copy)]
pub(super) struct VBeam {
    pub(super) a: (f64, f64),
    pub(super) b: (f64, f64),
    pub(super) s: (f64, f64),
}

#[inline]
pub(super) fn fade(sigma: f64, lo: f64, hi: f64) -> f64 {
    let inside = (sigma - lo).min(hi - sigma);
    ((inside + ELEVATION_HALF_M) / (2.0 * ELEVATION_HALF_M)).clamp(0.0, 1.0)
}

/// Coverage of the lateral beam profile by a structure spanning `[lo, hi]` laterally at `a`.
#[inline]
pub(super) fn lateral_fade(a: f64, lo: f64, hi: f64) -> f64 {
    let inside = (a - lo).min(hi - a);
    ((inside + LATERAL_HALF_M) / (2.0 * LATERAL_HALF_M)).clamp(0.0, 1.0)
}

/// `40 log10(cos θ)` of a beam against a surface gradient, floored.
#[inline]
pub(super) fn incidence_db(grad: (f64, f64, f64), dir: (f64, f64, f64)) -> f64 {
    let g = (grad.0 * grad.0 + grad.1 * grad.1 + grad.2 * grad.2).sqrt();
    let d = (dir.0 * dir.0 + dir.1 * dir.1 + dir.2 * dir.2).sqrt();
    let c = ((grad.0 * dir.0 + grad.1 * dir.1 + grad.2 * dir.2).abs() / (g * d).max(1e-12))
        .clamp(0.03, 1.0);
    40.0 * c.log10()
}

impl Vert {
    pub(super) fn beam(&self, beam: &Beam) -> VBeam {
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
    pub(super) fn intersect(
        &self,
        vb: &VBeam,
        index: usize,
        hits: &mut [Hit; MAX_HITS],
        n: &mut usize,
    ) {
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

/// One column's geometry.
#[derive(Debug, Clone, Copy)]
pub(super) struct ColumnGeom {
    /// Penetration of the face point into the skin along the beam, m (negative: a gap).
    pub(super) delta: f64,
    /// Coupling of the column (contact, tilt), [0, 1].
    pub(super) coupling: f64,
    pub(super) hits: [Hit; MAX_HITS],
    pub(super) n_hits: usize,
    /// Compression of the soft tissue above the first bone, (0, 1].
    pub(super) kappa: f64,
    /// Undeformed depth below the skin of the first full bone (or the compressible default), m.
    pub(super) bone_depth: f64,
    /// Tissue lateral coordinate of the column (for the texture).
    pub(super) r: f64,
}

pub(super) fn hash64(mut x: u64) -> u64 {
    x ^= x >> 33;
    x = x.wrapping_mul(0xff51_afd7_ed55_8ccd);
    x ^= x >> 33;
    x = x.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    x ^ (x >> 33)
}
