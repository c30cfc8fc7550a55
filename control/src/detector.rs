//! Finding the spinous process in a transverse B-mode frame, from the pixels alone.
//!
//! In a transverse image the spinous-process tip is a bright, compact echo (a few millimetres
//! wide, the rounded tip seen from above) with a narrow acoustic shadow straight below it, and soft
//! tissue on both sides at the same depth. The laminae, transverse processes and the vertebral
//! body's wall are bright too, but wide: beside their echo lies more echo, or their own shadow; the
//! fascia and the ligamentum flavum are bright lines without a shadow.
//!
//! The detector is a matched filter for that pattern on a 4 × 4-pixel block grid (0.5 × 0.5 mm with
//! the default probe), evaluated with box sums on a summed-area table:
//! ```text
//! E  = mean of the echo box (2.5 mm wide, 1.5 mm tall) at the cell
//! S  = mean of the shadow box below it (2 to 10 mm below, as wide)
//! Lₑ, Rₑ = beside the echo (3.5 to 6 mm left and right): the largest mean of echo-tall bands
//!          stepped by one block within ±3 mm of the echo's depth
//! Lₛ, Rₛ = means beside the shadow (same columns as Lₑ, Rₑ; the shadow's rows)
//! score = min(E − S, E − max(Lₑ, Rₑ), min(Lₛ, Rₛ) − S)        (grey levels)
//! ```
//! restricted to the plausible depth band of a spinous-process tip (4 to 50 mm). The score map is
//! the heatmap; its peak is the candidate. The lateral position is then refined at full resolution
//! (the intensity-weighted centroid of the echo's columns above the half-way level between the echo
//! and its surroundings), the depth is the echo's upper edge, and the confidence is
//! `score / (score + c½)`: the peak's contrast, 0.5 at `c½` grey levels. A detection counts when the
//! confidence reaches the threshold.
//!
//! It never sees the phantom: only the frame's pixels and the probe geometry. After
//! [`SpinousDetector::new`], [`SpinousDetector::detect`] does not allocate.

use crate::ultrasound::{Frame, ProbeGeometry};

/// The detector's parameters (defaults for the paper's probe).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorConfig {
    /// Confidence at and above which a detection counts, (0, 1).
    pub threshold: f64,
    /// Contrast (grey levels) at which the confidence is 0.5.
    pub contrast_half: f64,
    /// Depth band of the echo's top, m.
    pub min_depth_m: f64,
    pub max_depth_m: f64,
    /// Half-width and height of the echo box, m.
    pub echo_half_width_m: f64,
    pub echo_height_m: f64,
    /// Lateral extent of the side boxes from the echo's centre, m.
    pub side_inner_m: f64,
    pub side_outer_m: f64,
    /// The side boxes are searched for echoes within this depth of the echo's, m.
    pub side_band_m: f64,
    /// Rows of the shadow box below the echo's top, m.
    pub shadow_from_m: f64,
    pub shadow_to_m: f64,
    /// Block size of the working grid, pixels.
    pub block_px: usize,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            threshold: 0.5,
            contrast_half: 25.0,
            min_depth_m: 0.004,
            max_depth_m: 0.050,
            echo_half_width_m: 0.00125,
            echo_height_m: 0.0015,
            side_inner_m: 0.0035,
            side_outer_m: 0.0048,
            side_band_m: 0.003,
            shadow_from_m: 0.002,
            shadow_to_m: 0.010,
            block_px: 4,
        }
    }
}

/// Why a detector configuration (or the geometry it is asked to work on) was refused: the field,
/// its value and the rule.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum DetectorError {
    #[error("threshold: {0} is outside (0, 1)")]
    Threshold(f64),
    #[error("{field}: {value} must be positive")]
    NotPositive { field: &'static str, value: f64 },
    #[error("min_depth_m: {min_depth_m} must be in [0, max_depth_m)")]
    MinDepth { min_depth_m: f64, max_depth_m: f64 },
    #[error("side_inner_m, side_outer_m: need echo_half_width_m < side_inner_m < side_outer_m")]
    SideBoxes {
        echo_half_width_m: f64,
        side_inner_m: f64,
        side_outer_m: f64,
    },
    #[error("shadow_from_m, shadow_to_m: need 0 ≤ shadow_from_m < shadow_to_m")]
    ShadowBox {
        shadow_from_m: f64,
        shadow_to_m: f64,
    },
    #[error("block_px: {0} is outside [1, 16]")]
    BlockSize(usize),
    /// The image is too small for the filter's boxes.
    #[error("geometry: {width_px}×{height_px} pixels is too small for the filter")]
    GeometryTooSmall { width_px: usize, height_px: usize },
}

impl DetectorConfig {
    pub fn validate(&self) -> Result<(), DetectorError> {
        let pos = |field: &'static str, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(DetectorError::NotPositive { field, value })
            }
        };
        if !(self.threshold > 0.0 && self.threshold < 1.0) {
            return Err(DetectorError::Threshold(self.threshold));
        }
        pos("contrast_half", self.contrast_half)?;
        pos("max_depth_m", self.max_depth_m)?;
        pos("echo_half_width_m", self.echo_half_width_m)?;
        pos("echo_height_m", self.echo_height_m)?;
        pos("shadow_to_m", self.shadow_to_m)?;
        if !(self.min_depth_m >= 0.0 && self.min_depth_m < self.max_depth_m) {
            return Err(DetectorError::MinDepth {
                min_depth_m: self.min_depth_m,
                max_depth_m: self.max_depth_m,
            });
        }
        if !(self.side_inner_m > self.echo_half_width_m && self.side_outer_m > self.side_inner_m) {
            return Err(DetectorError::SideBoxes {
                echo_half_width_m: self.echo_half_width_m,
                side_inner_m: self.side_inner_m,
                side_outer_m: self.side_outer_m,
            });
        }
        if !(self.shadow_from_m >= 0.0 && self.shadow_to_m > self.shadow_from_m) {
            return Err(DetectorError::ShadowBox {
                shadow_from_m: self.shadow_from_m,
                shadow_to_m: self.shadow_to_m,
            });
        }
        if !(1..=16).contains(&self.block_px) {
            return Err(DetectorError::BlockSize(self.block_px));
        }
        Ok(())
    }
}

/// The detector's answer for one frame: its best candidate, whatever the confidence.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Detection {
    /// Columns from the image's centre line (`u − width/2`), positive toward the probe's `+x`.
    pub offset_px: f64,
    /// Row of the echo's upper edge.
    pub depth_px: f64,
    /// The peak's contrast mapped to [0, 1).
    pub confidence: f64,
}

impl Detection {
    /// Whether the detection counts at `threshold`.
    pub fn is_confident(&self, threshold: f64) -> bool {
        self.confidence >= threshold
    }
}

/// The score map of the last frame, on the block grid (cell `(i, j)` covers pixels
/// `[i·block, (i+1)·block) × [j·block, (j+1)·block)`); zero outside the search region.
#[derive(Debug, Clone, Copy)]
pub struct Heatmap<'a> {
    pub width: usize,
    pub height: usize,
    pub block_px: usize,
    /// Row-major scores, grey levels (≥ 0).
    pub data: &'a [f32],
}

/// The spinous-process detector. See the module docs.
#[derive(Debug, Clone)]
pub struct SpinousDetector {
    cfg: DetectorConfig,
    geometry: ProbeGeometry,
    /// Block grid size.
    gw: usize,
    gh: usize,
    /// Summed-area table of block sums, `(gw + 1) × (gh + 1)`.
    sat: Vec<u64>,
    heat: Vec<f32>,
    /// Box geometry in blocks.
    echo_hw: usize,
    echo_h: usize,
    side_in: usize,
    side_out: usize,
    shadow_from: usize,
    shadow_to: usize,
    row_lo: usize,
    row_hi: usize,
    /// Block rows searched for side echoes either side of the echo's depth.
    side_bands: usize,
    /// Per-column work buffer for the refinement.
    cols: Vec<f64>,
}

impl SpinousDetector {
    /// A detector for frames of `geometry`; fails (naming the field) on a bad configuration or a
    /// geometry too small for the filter.
    pub fn new(geometry: &ProbeGeometry, cfg: DetectorConfig) -> Result<Self, DetectorError> {
        cfg.validate()?;
        let b = cfg.block_px;
        let gw = geometry.width_px / b;
        let gh = geometry.height_px / b;
        let mx = geometry.lateral_m_per_px() * b as f64;
        let mz = geometry.axial_m_per_px() * b as f64;
        let blocks = |m: f64, per: f64| (m / per).round().max(1.0) as usize;
        let echo_hw = blocks(cfg.echo_half_width_m, mx);
        let echo_h = blocks(cfg.echo_height_m, mz);
        let side_in = blocks(cfg.side_inner_m, mx).max(echo_hw + 1);
        let side_out = blocks(cfg.side_outer_m, mx).max(side_in + 1);
        let shadow_from = blocks(cfg.shadow_from_m, mz).max(echo_h);
        let shadow_to = blocks(cfg.shadow_to_m, mz).max(shadow_from + 1);
        let row_lo = (cfg.min_depth_m / mz).floor() as usize + 2;
        let side_bands = (cfg.side_band_m / mz).ceil() as usize;
        let row_hi = ((cfg.max_depth_m / mz).ceil() as usize)
            .min(gh.saturating_sub(shadow_to.max(side_bands + echo_h) + 1));
        if gw < 2 * side_out + 3 || row_hi <= row_lo {
            return Err(DetectorError::GeometryTooSmall {
                width_px: geometry.width_px,
                height_px: geometry.height_px,
            });
        }
        Ok(Self {
            cfg,
            geometry: *geometry,
            gw,
            gh,
            sat: vec![0; (gw + 1) * (gh + 1)],
            heat: vec![0.0; gw * gh],
            echo_hw,
            echo_h,
            side_in,
            side_out,
            shadow_from,
            shadow_to,
            row_lo,
            row_hi,
            side_bands,
            cols: vec![0.0; 4 * (side_out + 1) * b],
        })
    }

    pub fn config(&self) -> &DetectorConfig {
        &self.cfg
    }

    pub fn threshold(&self) -> f64 {
        self.cfg.threshold
    }

    /// The score map of the last [`Self::detect`].
    pub fn heatmap(&self) -> Heatmap<'_> {
        Heatmap {
            width: self.gw,
            height: self.gh,
            block_px: self.cfg.block_px,
            data: &self.heat,
        }
    }

    /// Lateral offset of a detection in the probe frame, m (positive toward `+x`).
    pub fn offset_m(&self, d: &Detection) -> f64 {
        d.offset_px * self.geometry.lateral_m_per_px()
    }

    /// Depth of a detection below the probe face, m.
    pub fn depth_m(&self, d: &Detection) -> f64 {
        d.depth_px * self.geometry.axial_m_per_px()
    }

    /// Mean grey level of the block box `[x0, x1) × [y0, y1)`.
    #[inline]
    fn mean(&self, x0: usize, x1: usize, y0: usize, y1: usize) -> f32 {
        let w = self.gw + 1;
        let s = self.sat[y1 * w + x1] + self.sat[y0 * w + x0]
            - self.sat[y0 * w + x1]
            - self.sat[y1 * w + x0];
        let b = self.cfg.block_px;
        s as f32 / ((x1 - x0) * (y1 - y0) * b * b) as f32
    }

    /// Finds the best spinous-process candidate in `frame`.
    pub fn detect(&mut self, frame: &Frame) -> Detection {
        let b = self.cfg.block_px;
        let (gw, gh) = (self.gw, self.gh);
        let fw = frame.width;
        if frame.width < gw * b || frame.height < gh * b || frame.pixels.len() < fw * frame.height {
            return Detection::default();
        }
        // Block sums into the summed-area table.
        let sw = gw + 1;
        for x in 0..sw {
            self.sat[x] = 0;
        }
        for j in 0..gh {
            let mut row_acc: u64 = 0;
            self.sat[(j + 1) * sw] = 0;
            for i in 0..gw {
                let mut s: u32 = 0;
                for y in j * b..(j + 1) * b {
                    let row = &frame.pixels[y * fw + i * b..y * fw + (i + 1) * b];
                    for &p in row {
                        s += p as u32;
                    }
                }
                row_acc += s as u64;
                self.sat[(j + 1) * sw + i + 1] = self.sat[j * sw + i + 1] + row_acc;
            }
        }
        // Matched filter.
        self.heat.iter_mut().for_each(|h| *h = 0.0);
        let (ehw, eh) = (self.echo_hw, self.echo_h);
        let (si, so) = (self.side_in, self.side_out);
        let (sf, st) = (self.shadow_from, self.shadow_to);
        let margin_rows = eh.max(2);
        let mut best = (0.0f32, 0usize, 0usize);
        for j in self.row_lo.max(margin_rows)..self.row_hi {
            for i in so..gw - so - 1 {
                let e = self.mean(i - ehw, i + ehw + 1, j, j + eh);
                let s = self.mean(i - ehw, i + ehw + 1, j + sf, j + st);
                let c1 = e - s;
                if c1 <= 0.0 {
                    continue;
                }
                // Beside the echo: the brightest echo-tall band within ±3 mm of its depth (a sloping
                // lamina or a wide bone shows in one of them).
                let (mut le, mut re) = (0.0f32, 0.0f32);
                let y_lo = j.saturating_sub(self.side_bands);
                for y0 in y_lo..=j + self.side_bands {
                    le = le.max(self.mean(i - so, i - si + 1, y0, y0 + eh));
                    re = re.max(self.mean(i + si, i + so + 1, y0, y0 + eh));
                }
                let c2 = e - le.max(re);
                if c2 <= 0.0 {
                    continue;
                }
                let ls = self.mean(i - so, i - si + 1, j + sf, j + st);
                let rs = self.mean(i + si, i + so + 1, j + sf, j + st);
                let c3 = ls.min(rs) - s;
                let score = c1.min(c2).min(c3);
                if score > 0.0 {
                    self.heat[j * gw + i] = score;
                    if score > best.0 {
                        best = (score, i, j);
                    }
                }
            }
        }
        let (score, bi, bj) = best;
        if score <= 0.0 {
            return Detection::default();
        }
        // Refinement at full resolution: column means over the echo's rows, centroid above the
        // half-way level between the echo and its surroundings.
        let u_lo = (bi - so) * b;
        let u_hi = ((bi + so + 1) * b).min(fw);
        let v_lo = bj * b;
        let v_hi = ((bj + eh) * b).min(frame.height);
        let n = u_hi - u_lo;
        let mut peak = 0.0f64;
        for (k, u) in (u_lo..u_hi).enumerate() {
            let mut s = 0u32;
            for v in v_lo..v_hi {
                s += frame.pixels[v * fw + u] as u32;
            }
            let m = s as f64 / (v_hi - v_lo) as f64;
            self.cols[k] = m;
            peak = peak.max(m);
        }
        let surround = {
            let le = self.mean(bi - so, bi - si + 1, bj, bj + eh) as f64;
            let re = self.mean(bi + si, bi + so + 1, bj, bj + eh) as f64;
            le.max(re)
        };
        let level = 0.5 * (peak + surround);
        // The connected run of columns above the level around the peak cell's centre.
        let centre_k = (bi * b + b / 2 - u_lo).min(n - 1);
        let mut k0 = centre_k;
        while k0 > 0 && self.cols[k0 - 1] > level {
            k0 -= 1;
        }
        let mut k1 = centre_k;
        while k1 + 1 < n && self.cols[k1 + 1] > level {
            k1 += 1;
        }
        let (mut sw_, mut su) = (0.0, 0.0);
        for k in k0..=k1 {
            let wgt = (self.cols[k] - level).max(0.0);
            sw_ += wgt;
            su += wgt * (u_lo + k) as f64;
        }
        let u = if sw_ > 0.0 {
            su / sw_ + 0.5
        } else {
            (bi * b) as f64 + 0.5 * b as f64
        };
        // Upper edge: the first row, scanning down the echo's central columns, above the level.
        let uc = (u.floor() as usize).clamp(1, fw - 2);
        let mut depth = bj as f64 * b as f64;
        let top_lo = bj.saturating_sub(2) * b;
        let top_hi = ((bj + eh + 1) * b).min(frame.height);
        let mut vmax = 0.0;
        for v in top_lo..top_hi {
            let m = (frame.pixels[v * fw + uc - 1] as f64
                + frame.pixels[v * fw + uc] as f64
                + frame.pixels[v * fw + uc + 1] as f64)
                / 3.0;
            if m > vmax {
                vmax = m;
            }
        }
        let edge = 0.5 * (vmax + surround);
        for v in top_lo..top_hi {
            let m = (frame.pixels[v * fw + uc - 1] as f64
                + frame.pixels[v * fw + uc] as f64
                + frame.pixels[v * fw + uc + 1] as f64)
                / 3.0;
            if m > edge {
                depth = v as f64;
                break;
            }
        }
        let c = score as f64;
        Detection {
            offset_px: u - self.geometry.centre_u(),
            depth_px: depth,
            confidence: c / (c + self.cfg.contrast_half),
        }
    }
}

/// How the detector does on generated frames with known truth.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EvalReport {
    pub frames: usize,
    /// Frames where a spinous process is fully in the image plane (visibility ≥ 0.99), in a coupled
    /// column, within the image.
    pub visible_frames: usize,
    /// Frames where the image plane cuts no spinous process (an intervertebral gap).
    pub gap_frames: usize,
    /// |detected − true| lateral offset over the visible frames (every frame, whatever the
    /// confidence), mm.
    pub error_mm_p50: f64,
    pub error_mm_p95: f64,
    pub error_mm_max: f64,
    /// Fraction of visible frames with a confident detection.
    pub detection_rate: f64,
    /// p95 of the error over the confident detections on visible frames, mm.
    pub confident_error_mm_p95: f64,
    /// Fraction of gap frames with a confident detection.
    pub false_positive_rate: f64,
    /// Frames the detector processes per second on this thread.
    pub frames_per_s: f64,
    /// Mean time to render a frame, ms.
    pub render_ms: f64,
    pub threshold: f64,
}

/// The random probe placements of [`evaluate`]: lateral offset up to ±15 mm from the
/// spinous-process line, tilts up to ±3° about each probe axis, forces 5–20 N, heights uniform
/// over the spine (so about 40 % of the frames fall in gaps).
pub fn random_placement(
    rng: &mut crate::rng::Rng,
    phantom: &crate::phantom::Phantom,
) -> (crate::phantom::ProbePlacement, f64) {
    let l = phantom.spine_length_m();
    let tilt = 3f64.to_radians();
    let place = crate::phantom::ProbePlacement {
        s_m: rng.range(0.005, l - 0.005),
        lateral_m: rng.range(-0.015, 0.015),
        press_m: 0.0,
        rot_x_rad: rng.range(-tilt, tilt),
        rot_y_rad: rng.range(-tilt, tilt),
        rot_z_rad: rng.range(-tilt, tilt),
    };
    (place, rng.range(5.0, 20.0))
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let k = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[k.min(sorted.len() - 1)]
}

/// Why an evaluation could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EvalError {
    #[error("no phantoms")]
    NoPhantoms,
    #[error(transparent)]
    Ultrasound(#[from] crate::ultrasound::UltrasoundError),
    #[error(transparent)]
    Detector(#[from] DetectorError),
}

/// Renders `frames` frames across `phantoms` (round robin) at [`random_placement`]s drawn from
/// `seed`, each pressed to its force on the phantom's back, runs the detector on each, and scores
/// it against the renderer's truth. Only the detector's time counts toward `frames_per_s`.
pub fn evaluate(
    phantoms: &[crate::phantom::Phantom],
    frames: usize,
    seed: u64,
    us_cfg: &crate::ultrasound::UltrasoundConfig,
    det_cfg: &DetectorConfig,
) -> Result<EvalReport, EvalError> {
    use crate::ultrasound::UltrasoundRenderer;
    if phantoms.is_empty() {
        return Err(EvalError::NoPhantoms);
    }
    let mut rng = crate::rng::Rng::new(seed);
    let mut renderers = phantoms
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let cfg = crate::ultrasound::UltrasoundConfig {
                seed: us_cfg.seed.wrapping_add(seed).wrapping_add(i as u64),
                ..*us_cfg
            };
            UltrasoundRenderer::new(p, cfg)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let mut det = SpinousDetector::new(&us_cfg.geometry, *det_cfg)?;
    let mut frame = Frame::new(&us_cfg.geometry);
    let (mut errors, mut confident_errors) = (Vec::new(), Vec::new());
    let (mut visible, mut gaps, mut detected, mut false_pos) = (0usize, 0usize, 0usize, 0usize);
    let mut detect_s = 0.0;
    let mut render_s = 0.0;
    for k in 0..frames {
        let pi = k % phantoms.len();
        let (place, force) = random_placement(&mut rng, &phantoms[pi]);
        let (pose, _) = phantoms[pi].press_to_force(&place, force);
        let t0 = std::time::Instant::now();
        let truth = renderers[pi].render(k as f64 * 0.1, &pose, force, &mut frame);
        render_s += t0.elapsed().as_secs_f64();
        let t1 = std::time::Instant::now();
        let d = det.detect(&frame);
        detect_s += t1.elapsed().as_secs_f64();
        let confident = d.is_confident(det_cfg.threshold);
        match truth.process {
            Some(p) if p.visibility >= 0.99 && p.coupling > 0.5 && p.offset_m.abs() < 0.035 => {
                visible += 1;
                let err = (det.offset_m(&d) - p.offset_m).abs() * 1000.0;
                errors.push(err);
                if confident {
                    detected += 1;
                    confident_errors.push(err);
                }
            }
            None => {
                gaps += 1;
                if confident {
                    false_pos += 1;
                }
            }
            Some(_) => {}
        }
    }
    errors.sort_by(f64::total_cmp);
    confident_errors.sort_by(f64::total_cmp);
    let ratio = |a: usize, b: usize| if b > 0 { a as f64 / b as f64 } else { f64::NAN };
    Ok(EvalReport {
        frames,
        visible_frames: visible,
        gap_frames: gaps,
        error_mm_p50: percentile(&errors, 50.0),
        error_mm_p95: percentile(&errors, 95.0),
        error_mm_max: errors.last().copied().unwrap_or(f64::NAN),
        detection_rate: ratio(detected, visible),
        confident_error_mm_p95: percentile(&confident_errors, 95.0),
        false_positive_rate: ratio(false_pos, gaps),
        frames_per_s: if detect_s > 0.0 {
            frames as f64 / detect_s
        } else {
            f64::INFINITY
        },
        render_ms: render_s * 1000.0 / frames.max(1) as f64,
        threshold: det_cfg.threshold,
    })
}
