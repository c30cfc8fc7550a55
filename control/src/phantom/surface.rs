//! The skin of the back as a height field over the phantom's `(r, s)` plane, for the contact model
//! and the ultrasound renderer.
//!
//! With `Δ = r − c(s)` the lateral distance from the spinous-process line, the skin is at
//! `n = h(r, s)`:
//! ```text
//! h = d + P(Δ) − P(0) + b (B(s) − 1) exp(−Δ²/2σ_b²) + Σ_curves H_i e_i(s) g(σ_i Δ)
//! P(Δ) = m (exp(−(Δ − r_m)²/2σ_m²) + exp(−(Δ + r_m)²/2σ_m²)) − g exp(−Δ²/2σ_g²) − Δ²/2R
//! ```
//! `d` is the skin-to-tip depth; `P` the paraspinal muscles (height `m` at `±r_m`), the spinal
//! groove (depth `g`) and the torso's curvature (radius `R`); `B(s)` is a sum of Gaussians at the
//! tips (1 over a tip), so the skin rises by `b` over each spinous process; `e_i` is a raised cosine
//! around curve `i`'s apex and `g` a smooth step, rising on the convex side (the rib hump, height
//! `H_i`) and dipping by 0.3 `H_i` on the concave side. The signed distance is the first-order
//! `(n − h)/√(1 + |∇h|²)`, exact on the surface; the gradient is analytic.

use super::{CoronalCurve, Phantom, PhantomFrame, RaisedCosine, StiffnessProfile, LEVELS};
use crate::sim::{ContactMaterial, Surface, SurfaceQuery};
use nalgebra::Vector3;

#[derive(Debug, Clone, PartialEq)]
struct Hump {
    envelope: RaisedCosine,
    height_m: f64,
    sign: f64,
}

/// Start and width of the rib hump's smooth step, m from the spinous-process line.
const HUMP_START_M: f64 = 0.008;
const HUMP_WIDTH_M: f64 = 0.040;
const CONCAVE_DIP: f64 = 0.3;

/// The skin of a [`Phantom`]'s back. Implements [`Surface`]; `query` does not allocate.
#[derive(Debug, Clone, PartialEq)]
pub struct BackSurface {
    frame: PhantomFrame,
    material: ContactMaterial,
    /// The stiffness along the spine: a query's material has the one at its height `s`.
    stiffness: StiffnessProfile,
    depth_m: f64,
    muscle_m: f64,
    muscle_r_m: f64,
    muscle_sigma_m: f64,
    groove_m: f64,
    groove_sigma_m: f64,
    torso_radius_m: f64,
    bump_m: f64,
    bump_lateral_sigma_m: f64,
    /// Tip heights in increasing `s` (L5 first) and the bumps' widths along the spine.
    tips_s: [f64; LEVELS],
    tips_sigma: [f64; LEVELS],
    coronal: CoronalCurve,
    humps: Vec<Hump>,
    p0: f64,
}

/// Smooth step `3x² − 2x³` of `(x − x0)/w` clamped to [0, 1], and its derivative in `x`.
#[inline]
fn smoothstep(x: f64, x0: f64, w: f64) -> (f64, f64) {
    let t = (x - x0) / w;
    if t <= 0.0 {
        (0.0, 0.0)
    } else if t >= 1.0 {
        (1.0, 0.0)
    } else {
        (t * t * (3.0 - 2.0 * t), 6.0 * t * (1.0 - t) / w)
    }
}

impl BackSurface {
    pub(super) fn placeholder() -> Self {
        Self {
            frame: PhantomFrame {
                origin: Vector3::zeros(),
                right: Vector3::x(),
                up: Vector3::y(),
                out: Vector3::z(),
            },
            material: ContactMaterial::soft_tissue(),
            stiffness: StiffnessProfile::uniform(ContactMaterial::soft_tissue().stiffness_n_per_m),
            depth_m: 0.0,
            muscle_m: 0.0,
            muscle_r_m: 0.03,
            muscle_sigma_m: 0.01,
            groove_m: 0.0,
            groove_sigma_m: 0.01,
            torso_radius_m: 1.0,
            bump_m: 0.0,
            bump_lateral_sigma_m: 0.01,
            tips_s: [0.0; LEVELS],
            tips_sigma: [0.01; LEVELS],
            coronal: CoronalCurve::new(Vec::new()),
            humps: Vec::new(),
            p0: 0.0,
        }
    }

    pub(super) fn new(ph: &Phantom) -> Self {
        // 0 at BMI 22, 1 at BMI 35.
        let t = ((ph.bmi() - 22.0) / 13.0).clamp(-0.5, 1.5);
        let lean = ((30.0 - ph.bmi()) / 8.0).clamp(0.15, 1.0);
        let mut tips_s = [0.0; LEVELS];
        let mut tips_sigma = [0.0; LEVELS];
        for (k, v) in ph.vertebrae().iter().rev().enumerate() {
            tips_s[k] = v.s_m;
            tips_sigma[k] = 0.25 * v.spacing_m;
        }
        let humps = ph
            .spec()
            .curve
            .iter()
            .zip(ph.curves())
            .map(|(c, truth)| Hump {
                envelope: RaisedCosine {
                    centre: ph.vertebra(truth.apex).s_m,
                    half_width: 0.9 * (truth.upper_end.s_m - truth.lower_end.s_m).abs().max(0.05),
                    amplitude: 1.0,
                },
                height_m: c
                    .rib_hump_m
                    .unwrap_or(c.kind.hump_per_degree_m() * c.cobb_deg),
                sign: c.side.sign(),
            })
            .collect();
        let mut s = Self {
            frame: *ph.frame(),
            material: ph.material(),
            stiffness: *ph.stiffness_profile(),
            depth_m: ph.tissue_depth_m(),
            muscle_m: 0.0010 + 0.0015 * t,
            muscle_r_m: 0.030 + 0.010 * t,
            muscle_sigma_m: 0.015 + 0.005 * t,
            groove_m: 0.0015 + 0.0020 * t,
            groove_sigma_m: 0.010 + 0.005 * t,
            torso_radius_m: 0.30 + 0.10 * t,
            bump_m: 0.0010 * lean,
            bump_lateral_sigma_m: 0.006,
            tips_s,
            tips_sigma,
            coronal: ph.coronal().clone(),
            humps,
            p0: 0.0,
        };
        s.p0 = s.profile(0.0).0;
        s
    }

    /// `P(Δ)` and `P'(Δ)`.
    #[inline]
    fn profile(&self, d: f64) -> (f64, f64) {
        let sm2 = self.muscle_sigma_m * self.muscle_sigma_m;
        let sg2 = self.groove_sigma_m * self.groove_sigma_m;
        let (xp, xm) = (d - self.muscle_r_m, d + self.muscle_r_m);
        let (ep, em) = (
            (-xp * xp / (2.0 * sm2)).exp(),
            (-xm * xm / (2.0 * sm2)).exp(),
        );
        let eg = (-d * d / (2.0 * sg2)).exp();
        let v =
            self.muscle_m * (ep + em) - self.groove_m * eg - d * d / (2.0 * self.torso_radius_m);
        let dv = self.muscle_m * (-xp / sm2 * ep - xm / sm2 * em) + self.groove_m * d / sg2 * eg
            - d / self.torso_radius_m;
        (v, dv)
    }

    /// `B(s)` and `B'(s)`: the four nearest tips' Gaussians (the others are below 1e-13).
    #[inline]
    fn bumps(&self, s: f64) -> (f64, f64) {
        let k = self.tips_s.partition_point(|&x| x < s);
        let (mut b, mut db) = (0.0, 0.0);
        for j in [k.wrapping_sub(2), k.wrapping_sub(1), k, k + 1] {
            if j < LEVELS {
                let x = s - self.tips_s[j];
                let sg2 = self.tips_sigma[j] * self.tips_sigma[j];
                let e = (-x * x / (2.0 * sg2)).exp();
                b += e;
                db += -x / sg2 * e;
            }
        }
        (b, db)
    }

    /// Skin height `h(r, s)` above the tips' plane and its gradient `(∂h/∂r, ∂h/∂s)`, m.
    #[inline]
    pub fn height(&self, r: f64, s: f64) -> (f64, f64, f64) {
        let (c, dc, _) = self.coronal.eval(s);
        let d = r - c;
        let (p, dp) = self.profile(d);
        let (b, db) = self.bumps(s);
        let sb2 = self.bump_lateral_sigma_m * self.bump_lateral_sigma_m;
        let el = (-d * d / (2.0 * sb2)).exp();
        let del = -d / sb2 * el;
        let mut h = self.depth_m + p - self.p0 + self.bump_m * (b - 1.0) * el;
        let mut h_d = dp + self.bump_m * (b - 1.0) * del;
        let mut h_s_direct = self.bump_m * db * el;
        for hp in &self.humps {
            let (e, de, _) = hp.envelope.eval(s);
            if e == 0.0 && de == 0.0 {
                continue;
            }
            let x = hp.sign * d;
            let (g, dg) = if x >= 0.0 {
                smoothstep(x, HUMP_START_M, HUMP_WIDTH_M)
            } else {
                let (g, dg) = smoothstep(-x, HUMP_START_M, HUMP_WIDTH_M);
                (-CONCAVE_DIP * g, CONCAVE_DIP * dg)
            };
            h += hp.height_m * e * g;
            h_d += hp.height_m * e * dg * hp.sign;
            h_s_direct += hp.height_m * de * g;
        }
        (h, h_d, h_s_direct - dc * h_d)
    }

    /// Skin point and outward unit normal (base frame) above local `(r, s)`.
    pub fn skin_point(&self, r: f64, s: f64) -> (Vector3<f64>, Vector3<f64>) {
        let (h, hr, hs) = self.height(r, s);
        let n_local = Vector3::new(-hr, -hs, 1.0).normalize();
        (
            self.frame.to_world(r, s, h),
            self.frame.dir_to_world(&n_local),
        )
    }

    pub fn frame(&self) -> &PhantomFrame {
        &self.frame
    }

    /// The material but for its stiffness, which varies along the spine (see `query`).
    pub fn material(&self) -> &ContactMaterial {
        &self.material
    }
}

impl Surface for BackSurface {
    fn query(&self, p: &Vector3<f64>) -> SurfaceQuery {
        let l = self.frame.to_local(p);
        let (h, hr, hs) = self.height(l.x, l.y);
        let norm = (1.0 + hr * hr + hs * hs).sqrt();
        let n_local = Vector3::new(-hr, -hs, 1.0) / norm;
        SurfaceQuery {
            signed_distance_m: (l.z - h) / norm,
            normal: self.frame.dir_to_world(&n_local),
            material: ContactMaterial {
                stiffness_n_per_m: self.stiffness.at(l.y),
                ..self.material
            },
        }
    }
}
