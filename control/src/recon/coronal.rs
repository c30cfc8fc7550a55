//! The coronal image: a volume projection in a depth slab that follows the spinous processes.

use super::image::{write_png, ImageError};
use super::tips::DetectedTip;
use super::{Compounding, ReconConfig, Volume};
use std::path::Path;

/// A coronal projection on the grid's `i × j` raster (`data[j · nx + i]`, 0 where no voxel of the
/// slab is filled), with the slab's centre depth per row.
#[derive(Debug, Clone)]
pub struct Coronal {
    pub nx: usize,
    pub ny: usize,
    pub spacing: f64,
    pub data: Vec<u8>,
    /// Voxel depth `k` of the tips per row `j`.
    pub tip_k: Vec<f64>,
}

/// The tips' depth (voxel `k`) per grid row `j`: the median of the detections within 10 mm along
/// the sweep, carried to the rows beyond the first and last detection.
pub fn tip_depth(volume: &Volume, tips: &[DetectedTip]) -> Vec<f64> {
    let g = &volume.grid;
    let ny = g.dims[1];
    let mut sorted: Vec<(f64, f64)> = tips.iter().map(|t| (t.j, t.k)).collect();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    let fallback = g.dims[2] as f64 * 0.25;
    if sorted.is_empty() {
        return vec![fallback; ny];
    }
    let half = 0.010 / g.spacing;
    let mut out = vec![f64::NAN; ny];
    let mut ks: Vec<f64> = Vec::new();
    let (mut lo, mut hi) = (0usize, 0usize);
    for (j, o) in out.iter_mut().enumerate() {
        let jf = j as f64;
        while lo < sorted.len() && sorted[lo].0 < jf - half {
            lo += 1;
        }
        while hi < sorted.len() && sorted[hi].0 <= jf + half {
            hi += 1;
        }
        if hi > lo {
            ks.clear();
            ks.extend(sorted[lo..hi].iter().map(|p| p.1));
            ks.sort_by(|a, b| a.total_cmp(b));
            *o = ks[ks.len() / 2];
        }
    }
    // Carry the nearest value into rows without detections.
    let mut last = f64::NAN;
    for o in out.iter_mut() {
        if o.is_nan() {
            *o = last;
        } else {
            last = *o;
        }
    }
    let mut next = f64::NAN;
    for o in out.iter_mut().rev() {
        if o.is_nan() {
            *o = next;
        } else {
            next = *o;
        }
    }
    for o in out.iter_mut() {
        if o.is_nan() {
            *o = fallback;
        }
    }
    out
}

/// Projects the volume in the slab `[tip − slab_above, tip + slab_below]` (mean or max of the
/// filled voxels).
pub fn project(volume: &Volume, tips: &[DetectedTip], cfg: &ReconConfig) -> Coronal {
    let g = &volume.grid;
    let [nx, ny, nz] = g.dims;
    let tip_k = tip_depth(volume, tips);
    let above = cfg.slab_above_m / g.spacing;
    let below = cfg.slab_below_m / g.spacing;
    let mut data = vec![0u8; nx * ny];
    let max = cfg.projection == Compounding::Max;
    let mut acc = vec![0u32; nx];
    let mut cnt = vec![0u32; nx];
    for j in 0..ny {
        let k0 = (tip_k[j] - above).round().max(0.0) as usize;
        let k1 = ((tip_k[j] + below).round().max(0.0) as usize).min(nz.saturating_sub(1));
        acc.iter_mut().for_each(|a| *a = 0);
        cnt.iter_mut().for_each(|c| *c = 0);
        for k in k0..=k1.max(k0) {
            if k >= nz {
                break;
            }
            let base = g.index(0, j, k);
            for i in 0..nx {
                if volume.filled[base + i] {
                    let v = volume.data[base + i] as u32;
                    cnt[i] += 1;
                    if max {
                        acc[i] = acc[i].max(v);
                    } else {
                        acc[i] += v;
                    }
                }
            }
        }
        for i in 0..nx {
            if max {
                if cnt[i] > 0 {
                    data[j * nx + i] = acc[i] as u8;
                }
            } else if let Some(m) = (acc[i] + cnt[i] / 2).checked_div(cnt[i]) {
                data[j * nx + i] = m as u8;
            }
        }
    }
    Coronal {
        nx,
        ny,
        spacing: g.spacing,
        data,
        tip_k,
    }
}

impl Coronal {
    /// The projection at grid column `i`, row `j`.
    #[inline]
    pub fn at(&self, i: usize, j: usize) -> u8 {
        self.data[j * self.nx + i]
    }

    /// The image as displayed (seen from behind: head up, the patient's right on the right):
    /// `(width, height, pixels)`.
    pub fn display(&self) -> (usize, usize, Vec<u8>) {
        let (w, h) = (self.nx, self.ny);
        let mut out = vec![0u8; w * h];
        for j in 0..h {
            for i in 0..w {
                out[(h - 1 - j) * w + (w - 1 - i)] = self.data[j * w + i];
            }
        }
        (w, h, out)
    }

    /// Display pixel coordinates of a point at height `s` and lateral `r` (m, grid frame; `r`
    /// toward the patient's right, `r = −x`).
    pub fn display_xy(&self, s: f64, r: f64) -> (f64, f64) {
        (
            self.nx as f64 - 1.0 + r / self.spacing,
            self.ny as f64 - 1.0 - s / self.spacing,
        )
    }

    pub fn write_png(&self, path: &Path) -> Result<(), ImageError> {
        let (w, h, px) = self.display();
        write_png(path, w, h, 1, &px)
    }
}
