//! The voxel grid, incremental pixel-nearest-neighbour compounding, hole filling, MetaImage output.

use super::{Compounding, ProbeCalibration, ReconConfig};
use nalgebra::{Isometry3, Matrix3, UnitQuaternion, Vector3};
use std::io::Write;
use std::path::Path;

/// Why a reconstruction could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReconError {
    #[error(transparent)]
    Config(#[from] super::ReconConfigError),
    #[error("no frames to reconstruct")]
    NoFrames,
    #[error("the grid would hold {0} voxels (more than 400 million): the poses span too much")]
    TooLarge(usize),
    #[error("frame of {got} pixels, expected {expected}")]
    FrameSize { got: usize, expected: usize },
    #[error("non-finite pose")]
    BadPose,
}

/// A voxel grid: voxel `(i, j, k)`'s centre is `origin + spacing · axes · (i, j, k)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Grid {
    /// World position of voxel `(0, 0, 0)`'s centre, m.
    pub origin: Vector3<f64>,
    /// World directions of the `i`, `j`, `k` axes (orthonormal columns): the probe's mean `x`
    /// (across), `y` (along the sweep), `z` (depth).
    pub axes: Matrix3<f64>,
    /// Voxel edge, m.
    pub spacing: f64,
    pub dims: [usize; 3],
}

impl Grid {
    /// The grid aligned with the mean probe orientation of `poses` that holds every pixel of every
    /// frame (`frame_size` = image width, height) with `margin_m` to spare.
    pub fn enclosing(
        poses: &[Isometry3<f64>],
        calib: &ProbeCalibration,
        frame_size: (usize, usize),
        spacing: f64,
        margin_m: f64,
    ) -> Result<Grid, ReconError> {
        let first = poses.first().ok_or(ReconError::NoFrames)?;
        // Mean orientation: quaternions on the first one's hemisphere, summed and normalised.
        let q0 = first.rotation.into_inner();
        let mut acc = nalgebra::Quaternion::new(0.0, 0.0, 0.0, 0.0);
        for p in poses {
            let q = p.rotation.into_inner();
            if !q.coords.iter().all(|x| x.is_finite())
                || !p.translation.vector.iter().all(|x| x.is_finite())
            {
                return Err(ReconError::BadPose);
            }
            acc += if q.coords.dot(&q0.coords) < 0.0 {
                -q
            } else {
                q
            };
        }
        let axes = UnitQuaternion::from_quaternion(acc)
            .to_rotation_matrix()
            .into_inner();
        let (w, h) = (frame_size.0 as f64, frame_size.1 as f64);
        let corners = [
            calib.pixel_to_probe(0.0, 0.0),
            calib.pixel_to_probe(w, 0.0),
            calib.pixel_to_probe(0.0, h),
            calib.pixel_to_probe(w, h),
        ];
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for p in poses {
            for c in &corners {
                let g = axes.transpose() * (p * nalgebra::Point3::from(*c)).coords;
                lo = lo.inf(&g);
                hi = hi.sup(&g);
            }
        }
        lo -= Vector3::repeat(margin_m);
        hi += Vector3::repeat(margin_m);
        let n = |a: f64, b: f64| ((b - a) / spacing).ceil() as usize + 1;
        let dims = [n(lo.x, hi.x), n(lo.y, hi.y), n(lo.z, hi.z)];
        let total = dims[0].saturating_mul(dims[1]).saturating_mul(dims[2]);
        if total > 400_000_000 {
            return Err(ReconError::TooLarge(total));
        }
        Ok(Grid {
            origin: axes * lo,
            axes,
            spacing,
            dims,
        })
    }

    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Linear index of voxel `(i, j, k)` (`i` fastest).
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }

    /// Continuous voxel coordinates of a world point.
    pub fn to_voxel(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.axes.transpose() * (p - self.origin) / self.spacing
    }

    /// World point at continuous voxel coordinates.
    pub fn to_world(&self, g: &Vector3<f64>) -> Vector3<f64> {
        self.origin + self.axes * g * self.spacing
    }
}

/// Incremental freehand reconstruction: frames go in one at a time.
#[derive(Clone)]
pub struct Reconstructor {
    grid: Grid,
    cfg: ReconConfig,
    calib: ProbeCalibration,
    frame_size: (usize, usize),
    /// Sum (mean compounding) or maximum (max compounding) per voxel.
    acc: Vec<u32>,
    count: Vec<u16>,
    frames: usize,
    pixels_outside: u64,
    /// Voxel bounds (inclusive) of every frame added so far, clamped to the grid; `lo > hi` while
    /// empty.
    lo: [usize; 3],
    hi: [usize; 3],
    /// Threads [`Reconstructor::add_frames`] uses (1 or 2).
    threads: usize,
}

impl Reconstructor {
    /// An empty reconstruction on `grid` for frames of `frame_size` (width, height).
    pub fn new(
        grid: Grid,
        cfg: ReconConfig,
        calib: ProbeCalibration,
        frame_size: (usize, usize),
    ) -> Result<Self, ReconError> {
        cfg.validate().map_err(ReconError::Config)?;
        calib.validate().map_err(ReconError::Config)?;
        let n = grid.len();
        if n > 400_000_000 {
            return Err(ReconError::TooLarge(n));
        }
        Ok(Self {
            grid,
            cfg,
            calib,
            frame_size,
            acc: vec![0; n],
            count: vec![0; n],
            frames: 0,
            pixels_outside: 0,
            lo: [usize::MAX; 3],
            hi: [0; 3],
            threads: std::thread::available_parallelism().map_or(1, |n| n.get().min(2)),
        })
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The probe calibration frames are placed with.
    pub fn calibration(&self) -> &ProbeCalibration {
        &self.calib
    }

    /// The frames' size, `(width, height)`.
    pub fn frame_size(&self) -> (usize, usize) {
        self.frame_size
    }

    /// Frames added so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Pixels that fell outside the grid so far.
    pub fn pixels_outside(&self) -> u64 {
        self.pixels_outside
    }

    /// Widens the bounds of what has been added by a frame's corners (the image is a plane: its
    /// corners bound it).
    fn note_bounds(&mut self, m: &FrameMap) {
        let (w, h) = (m.size.0 as f64, m.size.1 as f64);
        for c in [
            m.p0,
            m.p0 + m.du * w,
            m.p0 + m.dv * h,
            m.p0 + m.du * w + m.dv * h,
        ] {
            for a in 0..3 {
                let top = (m.dims[a] - 1) as f64;
                let (l, u) = ((c[a] - 1.0).clamp(0.0, top), (c[a] + 1.0).clamp(0.0, top));
                self.lo[a] = self.lo[a].min(l.floor() as usize);
                self.hi[a] = self.hi[a].max(u.ceil() as usize);
            }
        }
    }

    /// Where a frame taken at `pose` lands in the grid.
    fn frame_map(&self, pose: &Isometry3<f64>) -> Result<FrameMap, ReconError> {
        let g = &self.grid;
        let rot = g.axes.transpose() * pose.rotation.to_rotation_matrix().into_inner() / g.spacing;
        let t = g.axes.transpose() * (pose.translation.vector - g.origin) / g.spacing;
        if !rot.iter().chain(t.iter()).all(|x| x.is_finite()) {
            return Err(ReconError::BadPose);
        }
        let c = &self.calib;
        // Voxel coordinates of pixel (u, v)'s centre: p0 + u·du + v·dv.
        Ok(FrameMap {
            p0: rot * c.pixel_to_probe(0.5, 0.5) + t,
            du: rot * Vector3::from(c.u_axis_m_per_px),
            dv: rot * Vector3::from(c.v_axis_m_per_px),
            dims: g.dims,
            size: self.frame_size,
            max: self.cfg.compounding == Compounding::Max,
        })
    }

    /// Compounds one frame (row-major `width × height` pixels) taken at probe pose `pose`: the
    /// incremental step, on the calling thread. Does not allocate.
    pub fn add_frame(&mut self, pose: &Isometry3<f64>, pixels: &[u8]) -> Result<(), ReconError> {
        let (w, h) = self.frame_size;
        if pixels.len() != w * h {
            return Err(ReconError::FrameSize {
                got: pixels.len(),
                expected: w * h,
            });
        }
        let map = self.frame_map(pose)?;
        self.note_bounds(&map);
        let nz = self.grid.dims[2];
        let inside = compound(&map, pixels, 0, nz, &mut self.acc, &mut self.count);
        self.pixels_outside += (w * h) as u64 - inside;
        self.frames += 1;
        Ok(())
    }

    /// Compounds a whole set of frames (`pixels` frame-major, as [`crate::recon::reconstruct`]
    /// takes them). With two cores, the grid is split at the frames' median middle depth and each
    /// half is compounded from every frame on its own thread (no synchronisation between frames);
    /// the result is the same as adding the frames one by one.
    pub fn add_frames(
        &mut self,
        poses: &[Isometry3<f64>],
        pixels: &[u8],
    ) -> Result<(), ReconError> {
        let (w, h) = self.frame_size;
        let n = w * h;
        if pixels.len() != n * poses.len() {
            return Err(ReconError::FrameSize {
                got: pixels.len(),
                expected: n * poses.len(),
            });
        }
        let maps = poses
            .iter()
            .map(|p| self.frame_map(p))
            .collect::<Result<Vec<_>, _>>()?;
        for m in &maps {
            self.note_bounds(m);
        }
        let [nx, ny, nz] = self.grid.dims;
        let mut mids: Vec<f64> = maps
            .iter()
            .map(|m| (m.p0 + m.du * (w as f64 / 2.0) + m.dv * (h as f64 / 2.0)).z)
            .collect();
        mids.sort_by(|a, b| a.total_cmp(b));
        let k_mid = match mids.get(mids.len() / 2) {
            Some(z) if self.threads > 1 && z.is_finite() => ((z + 0.5).max(0.0) as usize).min(nz),
            _ => nz,
        };
        let all = |lo: usize, hi: usize, acc: &mut [u32], count: &mut [u16]| -> u64 {
            maps.iter()
                .enumerate()
                .map(|(f, m)| compound(m, &pixels[f * n..(f + 1) * n], lo, hi, acc, count))
                .sum()
        };
        let inside = if k_mid == 0 || k_mid == nz {
            all(0, nz, &mut self.acc, &mut self.count)
        } else {
            let (acc_lo, acc_hi) = self.acc.split_at_mut(k_mid * nx * ny);
            let (cnt_lo, cnt_hi) = self.count.split_at_mut(k_mid * nx * ny);
            let all = &all;
            std::thread::scope(|sc| {
                let upper = sc.spawn(move || all(k_mid, nz, acc_hi, cnt_hi));
                let lower = all(0, k_mid, acc_lo, cnt_lo);
                lower
                    + upper
                        .join()
                        .unwrap_or_else(|e| std::panic::resume_unwind(e))
            })
        };
        self.pixels_outside += (n * poses.len()) as u64 - inside;
        self.frames += poses.len();
        Ok(())
    }

    /// [`Reconstructor::add_frames`] and the hole filling of [`Reconstructor::finish`] on one
    /// thread only (the default uses two when the machine has them).
    pub fn single_threaded(mut self) -> Self {
        self.threads = 1;
        self
    }

    /// The same reconstruction on the smallest grid (same axes and spacing) that holds every frame
    /// added so far with `margin` voxels to spare. A grid planned before a scan is sized for
    /// where the probe might go; this trims it to where it went, so that hole filling and
    /// projection work on that only. Nothing compounded is lost.
    pub fn cropped(self, margin: usize) -> Self {
        let (lo, hi) = (self.lo, self.hi);
        if lo[0] > hi[0] {
            return self;
        }
        let dims = self.grid.dims;
        let lo: [usize; 3] = std::array::from_fn(|a| lo[a].saturating_sub(margin));
        let hi: [usize; 3] = std::array::from_fn(|a| (hi[a] + margin).min(dims[a] - 1));
        let new_dims: [usize; 3] = std::array::from_fn(|a| hi[a] - lo[a] + 1);
        if new_dims == dims {
            return self;
        }
        let [mx, my, mz] = new_dims;
        let mut acc = vec![0u32; mx * my * mz];
        let mut count = vec![0u16; mx * my * mz];
        for k in 0..mz {
            for j in 0..my {
                let src = self.grid.index(lo[0], lo[1] + j, lo[2] + k);
                let dst = (k * my + j) * mx;
                acc[dst..dst + mx].copy_from_slice(&self.acc[src..src + mx]);
                count[dst..dst + mx].copy_from_slice(&self.count[src..src + mx]);
            }
        }
        let origin = self.grid.origin
            + self.grid.axes
                * Vector3::new(lo[0] as f64, lo[1] as f64, lo[2] as f64)
                * self.grid.spacing;
        Self {
            grid: Grid {
                origin,
                dims: new_dims,
                ..self.grid
            },
            acc,
            count,
            lo: std::array::from_fn(|a| self.lo[a] - lo[a]),
            hi: std::array::from_fn(|a| self.hi[a] - lo[a]),
            ..self
        }
    }

    /// The volume: compounded values, then hole filling.
    pub fn finish(self) -> Volume {
        let n = self.grid.len();
        let max = self.cfg.compounding == Compounding::Max;
        let mut data = vec![0u8; n];
        let mut filled = vec![false; n];
        for idx in 0..n {
            let c = self.count[idx];
            if c > 0 {
                filled[idx] = true;
                data[idx] = if max {
                    self.acc[idx].min(255) as u8
                } else {
                    ((self.acc[idx] + c as u32 / 2) / c as u32).min(255) as u8
                };
            }
        }
        let mut holes_filled = 0;
        if self.cfg.hole_fill {
            holes_filled = fill_holes(
                &self.grid,
                &mut data,
                &mut filled,
                self.cfg.hole_kernel_voxels,
                self.cfg.hole_min_ratio,
                self.threads,
            );
        }
        Volume {
            grid: self.grid,
            data,
            filled,
            frames: self.frames,
            pixels_outside: self.pixels_outside,
            holes_filled,
        }
    }
}

/// Where a frame's pixels land: pixel `(u, v)`'s centre at voxel coordinates `p0 + u·du + v·dv`.
struct FrameMap {
    p0: Vector3<f64>,
    du: Vector3<f64>,
    dv: Vector3<f64>,
    dims: [usize; 3],
    size: (usize, usize),
    max: bool,
}

/// Compounds the pixels of a frame that land in the voxel planes `k_lo..k_hi` into `acc` and
/// `count` (those planes' voxels, plane `k_lo` first); returns how many landed in the grid's
/// `i`, `j` range there. Consecutive pixels of a row landing in the same voxel (about four at
/// 0.125 mm pixels and 0.5 mm voxels) are summed first and written once.
fn compound(
    map: &FrameMap,
    pixels: &[u8],
    k_lo: usize,
    k_hi: usize,
    acc: &mut [u32],
    count: &mut [u16],
) -> u64 {
    let (w, h) = map.size;
    let [nx, ny, nz] = map.dims;
    let (du, dv) = (map.du, map.dv);
    let (fx, fy, fz) = (nx as f64 - 0.5, ny as f64 - 0.5, nz as f64 - 0.5);
    let base = k_lo * nx * ny;
    let mut inside = 0u64;
    let flush = |acc: &mut [u32], count: &mut [u16], idx: usize, sum: u32, n: u16| {
        let cnt = &mut count[idx];
        *cnt = cnt.saturating_add(n);
        let a = &mut acc[idx];
        if map.max {
            *a = (*a).max(sum);
        } else {
            *a += sum;
        }
    };
    for v in 0..h {
        let row = map.p0 + dv * v as f64;
        // The u range whose voxel coordinates stay inside [-0.5, n - 0.5) on every axis.
        let (mut ua, mut ub) = (0.0f64, w as f64 - 1.0);
        for (c0, dc, hi) in [(row.x, du.x, fx), (row.y, du.y, fy), (row.z, du.z, fz)] {
            if dc.abs() < 1e-12 {
                if !(c0 >= -0.5 && c0 < hi) {
                    ub = -1.0;
                }
            } else {
                let (t0, t1) = ((-0.5 - c0) / dc, (hi - c0) / dc);
                ua = ua.max(t0.min(t1));
                ub = ub.min(t0.max(t1));
            }
        }
        let u0 = ua.ceil().max(0.0) as usize;
        let u1 = if ub < 0.0 {
            0
        } else {
            (ub.floor() as usize + 1).min(w)
        };
        if u1 <= u0 {
            continue;
        }
        // The row's voxel planes (k is linear in u): skip the row if none is ours.
        let (za, zb) = (row.z + du.z * u0 as f64, row.z + du.z * (u1 - 1) as f64);
        let (kmin, kmax) = (
            ((za.min(zb) + 0.5) as usize).min(nz - 1),
            ((za.max(zb) + 0.5) as usize).min(nz - 1),
        );
        if kmax < k_lo || kmin >= k_hi {
            continue;
        }
        let line = &pixels[v * w + u0..v * w + u1];
        let (mut cur, mut sum, mut n) = (usize::MAX, 0u32, 0u16);
        for (m, &px) in line.iter().enumerate() {
            let uf = (u0 + m) as f64;
            let x = row.x + du.x * uf;
            let y = row.y + du.y * uf;
            let z = row.z + du.z * uf;
            let k = ((z + 0.5) as usize).min(nz - 1);
            if k < k_lo || k >= k_hi {
                continue;
            }
            let (i, j) = (
                ((x + 0.5) as usize).min(nx - 1),
                ((y + 0.5) as usize).min(ny - 1),
            );
            inside += 1;
            let idx = (k * ny + j) * nx + i - base;
            if idx != cur {
                if n > 0 {
                    flush(acc, count, cur, sum, n);
                }
                (cur, sum, n) = (idx, 0, 0);
            }
            if map.max {
                sum = sum.max(px as u32);
            } else {
                sum += px as u32;
            }
            n = n.saturating_add(1);
        }
        if n > 0 {
            flush(acc, count, cur, sum, n);
        }
    }
    inside
}

/// Fills each empty voxel whose `k³` neighbourhood has at least `ratio · (k³ − 1)` filled voxels
/// with their mean (read from the compounded volume, not from voxels filled in the same pass).
fn fill_holes(
    grid: &Grid,
    data: &mut [u8],
    filled: &mut [bool],
    k: usize,
    ratio: f64,
    threads: usize,
) -> usize {
    let [nx, ny, nz] = grid.dims;
    let r = (k / 2) as isize;
    let need = (ratio * ((k * k * k - 1) as f64)).ceil().max(1.0) as u32;
    // Each (j, k) row's span of filled voxels [first, last]; an empty voxel is only examined when
    // a neighbouring row's span reaches it (most empty voxels lie outside every frame).
    let mut span = vec![(usize::MAX, 0usize); ny * nz];
    for (row, sp) in span.iter_mut().enumerate() {
        let b = row * nx;
        if let Some(first) = filled[b..b + nx].iter().position(|&f| f) {
            let last = filled[b..b + nx].iter().rposition(|&f| f).unwrap_or(first);
            *sp = (first, last);
        }
    }
    // Every hole is decided on the volume as compounded (fills are applied at the end), so the
    // planes can be split between threads with the same result.
    let (data_r, filled_r, span_r) = (&*data, &*filled, &span);
    let holes_in = |z_lo: usize, z_hi: usize| -> Vec<(usize, u8)> {
        let (data, filled, span) = (data_r, filled_r, span_r);
        let mut fills: Vec<(usize, u8)> = Vec::new();
        for z in z_lo..z_hi {
            for y in 0..ny {
                // The union of the neighbouring rows' spans, widened by the kernel.
                let (mut lo, mut hi) = (usize::MAX, 0usize);
                for dz in -r..=r {
                    let zz = z as isize + dz;
                    if zz < 0 || zz >= nz as isize {
                        continue;
                    }
                    for dy in -r..=r {
                        let yy = y as isize + dy;
                        if yy < 0 || yy >= ny as isize {
                            continue;
                        }
                        let (a, b) = span[zz as usize * ny + yy as usize];
                        if a != usize::MAX {
                            lo = lo.min(a);
                            hi = hi.max(b);
                        }
                    }
                }
                if lo == usize::MAX {
                    continue;
                }
                let (lo, hi) = (lo.saturating_sub(r as usize), (hi + r as usize).min(nx - 1));
                let base = (z * ny + y) * nx;
                for x in lo..=hi {
                    if filled[base + x] {
                        continue;
                    }
                    let (mut n, mut sum) = (0u32, 0u32);
                    for dz in -r..=r {
                        let zz = z as isize + dz;
                        if zz < 0 || zz >= nz as isize {
                            continue;
                        }
                        for dy in -r..=r {
                            let yy = y as isize + dy;
                            if yy < 0 || yy >= ny as isize {
                                continue;
                            }
                            let b = (zz as usize * ny + yy as usize) * nx;
                            let x0 = (x as isize - r).max(0) as usize;
                            let x1 = (x as isize + r).min(nx as isize - 1) as usize;
                            for xx in x0..=x1 {
                                if filled[b + xx] {
                                    n += 1;
                                    sum += data[b + xx] as u32;
                                }
                            }
                        }
                    }
                    if n >= need {
                        fills.push((base + x, ((sum + n / 2) / n) as u8));
                    }
                }
            }
        }
        fills
    };
    let fills = if threads > 1 && nz >= 2 {
        let mid = nz / 2;
        std::thread::scope(|sc| {
            let upper = sc.spawn(|| holes_in(mid, nz));
            let mut lower = holes_in(0, mid);
            lower.extend(
                upper
                    .join()
                    .unwrap_or_else(|e| std::panic::resume_unwind(e)),
            );
            lower
        })
    } else {
        holes_in(0, nz)
    };
    for &(idx, v) in &fills {
        data[idx] = v;
        filled[idx] = true;
    }
    fills.len()
}

/// A reconstructed volume.
#[derive(Debug, Clone)]
pub struct Volume {
    pub grid: Grid,
    /// One byte per voxel, `i` fastest ([`Grid::index`]); 0 where empty.
    pub data: Vec<u8>,
    /// Whether a voxel holds data (compounded or hole-filled).
    pub filled: Vec<bool>,
    pub frames: usize,
    pub pixels_outside: u64,
    pub holes_filled: usize,
}

impl Volume {
    /// The voxel value at `(i, j, k)`, if filled.
    pub fn get(&self, i: usize, j: usize, k: usize) -> Option<u8> {
        let idx = self.grid.index(i, j, k);
        self.filled[idx].then(|| self.data[idx])
    }

    /// Writes the volume as a MetaImage file (`.mha`, header and data in one file, 8-bit, world
    /// coordinates in mm: `Offset` is voxel `(0,0,0)`'s centre, `TransformMatrix` the grid axes).
    pub fn write_mha(&self, path: &Path) -> std::io::Result<()> {
        let g = &self.grid;
        let a = g.axes;
        let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
        write!(
            f,
            "ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n\
             CompressedData = False\nTransformMatrix = {} {} {} {} {} {} {} {} {}\n\
             Offset = {} {} {}\nCenterOfRotation = 0 0 0\nAnatomicalOrientation = ???\n\
             ElementSpacing = {s} {s} {s}\nDimSize = {} {} {}\nElementType = MET_UCHAR\n\
             ElementDataFile = LOCAL\n",
            a[(0, 0)],
            a[(1, 0)],
            a[(2, 0)],
            a[(0, 1)],
            a[(1, 1)],
            a[(2, 1)],
            a[(0, 2)],
            a[(1, 2)],
            a[(2, 2)],
            g.origin.x * 1e3,
            g.origin.y * 1e3,
            g.origin.z * 1e3,
            g.dims[0],
            g.dims[1],
            g.dims[2],
            s = g.spacing * 1e3,
        )?;
        f.write_all(&self.data)?;
        f.flush()
    }
}
