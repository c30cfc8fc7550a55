//! The voxel grid, incremental pixel-nearest-neighbour compounding, hole filling, MetaImage output.

use super::{Compounding, ProbeCalibration, ReconConfig};
use nalgebra::{Isometry3, Matrix3, UnitQuaternion, Vector3};
use std::io::Write;
use std::path::Path;

/// Why a reconstruction could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReconError {
    #[error("{0}")]
    Config(String),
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
        })
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Frames added so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Pixels that fell outside the grid so far.
    pub fn pixels_outside(&self) -> u64 {
        self.pixels_outside
    }

    /// Compounds one frame (row-major `width × height` pixels) taken at probe pose `pose`.
    /// Does not allocate.
    pub fn add_frame(&mut self, pose: &Isometry3<f64>, pixels: &[u8]) -> Result<(), ReconError> {
        let (w, h) = self.frame_size;
        if pixels.len() != w * h {
            return Err(ReconError::FrameSize {
                got: pixels.len(),
                expected: w * h,
            });
        }
        let g = &self.grid;
        let rot = g.axes.transpose() * pose.rotation.to_rotation_matrix().into_inner() / g.spacing;
        let t = g.axes.transpose() * (pose.translation.vector - g.origin) / g.spacing;
        if !rot.iter().chain(t.iter()).all(|x| x.is_finite()) {
            return Err(ReconError::BadPose);
        }
        let c = &self.calib;
        // Voxel coordinates of pixel (u, v)'s centre: p0 + u·du + v·dv.
        let du = rot * Vector3::from(c.u_axis_m_per_px);
        let dv = rot * Vector3::from(c.v_axis_m_per_px);
        let p0 = rot * c.pixel_to_probe(0.5, 0.5) + t;
        let (nx, ny, nz) = (g.dims[0], g.dims[1], g.dims[2]);
        let (fx, fy, fz) = (nx as f64 - 0.5, ny as f64 - 0.5, nz as f64 - 0.5);
        let max = self.cfg.compounding == Compounding::Max;
        let mut outside = 0u64;
        for v in 0..h {
            let row = p0 + dv * v as f64;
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
            // Integer bounds, shrunk by one pixel for rounding at the ends (checked below).
            let u0 = ua.ceil().max(0.0) as usize;
            let u1 = if ub < 0.0 {
                0
            } else {
                (ub.floor() as usize + 1).min(w)
            };
            if u1 <= u0 {
                outside += w as u64;
                continue;
            }
            outside += (w - (u1 - u0)) as u64;
            let line = &pixels[v * w + u0..v * w + u1];
            for (n, &px) in line.iter().enumerate() {
                let uf = (u0 + n) as f64;
                let x = row.x + du.x * uf;
                let y = row.y + du.y * uf;
                let z = row.z + du.z * uf;
                let (i, j, k) = (
                    ((x + 0.5) as usize).min(nx - 1),
                    ((y + 0.5) as usize).min(ny - 1),
                    ((z + 0.5) as usize).min(nz - 1),
                );
                let idx = (k * ny + j) * nx + i;
                let cnt = &mut self.count[idx];
                *cnt = cnt.saturating_add(1);
                let a = &mut self.acc[idx];
                if max {
                    *a = (*a).max(px as u32);
                } else {
                    *a += px as u32;
                }
            }
        }
        self.pixels_outside += outside;
        self.frames += 1;
        Ok(())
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

/// Fills each empty voxel whose `k³` neighbourhood has at least `ratio · (k³ − 1)` filled voxels
/// with their mean (read from the compounded volume, not from voxels filled in the same pass).
fn fill_holes(grid: &Grid, data: &mut [u8], filled: &mut [bool], k: usize, ratio: f64) -> usize {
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
    let mut fills: Vec<(usize, u8)> = Vec::new();
    for z in 0..nz {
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
