//! The renderer: per column, the beam's geometry through the phantom ([`super::anatomy`]), the
//! tissue layers and the bones' echoes and shadows, then speckle ([`super::speckle`]) and log
//! compression into the frame.

use super::anatomy::{
    hash64, Beam, ColumnGeom, Hit, Kind, Vert, DB_DARK, DB_FASCIA, DB_FAT, DB_GEL, DB_MUSCLE,
    DB_SEPTUM, DB_SKIN, DB_STRIATION, GEL_FULL_M, GEL_MAX_M, HAZE_DECAY_DB_PER_M, MAX_HITS,
    SEPTUM_PERIOD_M, SKIN_M, SPECKLE_MEAN_DB, STRIATION_PERIOD_M,
};
use super::speckle::{speckle_table, Q_OFFSET_DB, Q_PER_DB, TABLE, TABLE_MASK};
use super::{Frame, FrameTruth, ProbeGeometry, ProcessTruth, UltrasoundConfig, UltrasoundError};
use crate::phantom::{BackSurface, Phantom, PhantomFrame};
use nalgebra::{Isometry3, Vector3};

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

impl UltrasoundRenderer {
    /// A renderer for `phantom`. Fails (naming the field) if the configuration is out of range.
    pub fn new(phantom: &Phantom, cfg: UltrasoundConfig) -> Result<Self, UltrasoundError> {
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
