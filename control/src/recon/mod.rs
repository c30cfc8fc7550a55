//! Freehand 3D reconstruction of a tracked scan, the coronal image, and the automatic curvature
//! measurement.
//!
//! # Reconstruction ([`Reconstructor`])
//! Each frame's pixels are placed in a voxel grid (0.5 mm by default) by pixel-nearest-neighbour
//! compounding, as PLUS toolkit's volume reconstructor does: every pixel centre goes through the
//! probe calibration ([`ProbeCalibration`], image pixel → probe frame) and the frame's probe pose to
//! a world point, and lands in the voxel whose centre is nearest; a voxel keeps the mean or the
//! maximum of what landed in it ([`Compounding`]). Frames are added one at a time as they arrive
//! ([`Reconstructor::add_frame`]); [`Reconstructor::finish`] then fills holes (an empty voxel whose
//! `k × k × k` neighbourhood holds at least a given share of filled voxels takes their mean, PLUS's
//! hole filling with one averaging kernel) and returns the [`Volume`].
//!
//! The grid ([`Grid`]) is aligned with the probe: its axes are the mean probe orientation's
//! `x` (across the image, toward the patient's left when the probe is held as the scan holds it),
//! `y` (the sweep, up the spine) and `z` (depth into the body). [`Grid::enclosing`] sizes it to hold
//! every frame of a set of poses. The volume is written as MetaImage (`.mha`, 8-bit, world
//! coordinates in mm, the grid's axes as its direction matrix) for 3D Slicer.
//!
//! # Coronal image ([`coronal`])
//! A volume projection image: for each lateral × height column of the grid, the mean or maximum
//! of the voxels in a depth slab that follows the spinous-process tips' depth, as the detections
//! found it along the spine (from `slab_above_m` above the tips to `slab_below_m` below them, the
//! laminae included with the defaults). Shown as seen from behind: head up, the patient's right on
//! the right.
//!
//! # Curvature ([`curvature`])
//! The spinous-process line is found from the detections (each confident detection's echo top,
//! through the calibration and pose, into the grid) and the reconstruction: the detections fall in
//! runs, one per spinous process, separated by the intervertebral gaps; each run gives one point
//! per vertebra, labelled from the bottom up (the scan starts at L5): its height is the vertex of a
//! parabola fitted to the echo's depth along the run (the tip is the process's shallowest point),
//! its lateral position the median of the detections within 3 mm of that height (the run's mean
//! would be moved off the tip by a slanted or axially rotated process). The line is the
//! not-a-knot cubic spline through those points; its tilt `φ(s) = atan(dc/ds)` is sampled every
//! 0.5 mm. The apices are the line's lateral extrema standing out by 1 mm on both sides (a
//! zig-zag with that hysteresis, away from the line's ends); a maximum toward the patient's right is
//! a right curve. Each curve's angle is then taken exactly as the phantom's ground truth is
//! ([`crate::phantom::measure_curve_angles`], a spinous-process angle): between the apex and the
//! previous apex (or the line's start) and between it and the next (or the line's end), the end
//! vertebrae are the most tilted points, at the inflection points, and the angle is the difference
//! of the two tilts; under `min_curve_deg` (5°) it is no curve. The apex level is the vertebra
//! nearest the apex, the kind follows from it (T2..T11 thoracic, T12..L1 thoracolumbar, L2..
//! lumbar).

mod annotate;
pub mod coronal;
pub mod curvature;
pub mod frames;
pub mod image;
pub mod tips;
mod volume;

pub use curvature::{measure, MeasuredCurveReport, Measurement, VertebraPoint};
pub use frames::{read_frames, write_frames, FrameSet, FramesError, FRAMES_FORMAT_VERSION};
pub use volume::{Grid, ReconError, Reconstructor, Volume};

use crate::bounds::OutOfRange;
use crate::ultrasound::ProbeGeometry;

/// How values meeting in one voxel (or one projection ray) are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compounding {
    Mean,
    Max,
}

/// Reconstruction and measurement settings (the `[reconstruction]` table).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReconConfig {
    /// Voxel edge, m.
    pub voxel_m: f64,
    /// Pixel-nearest-neighbour compounding: mean or max of the pixels landing in a voxel.
    pub compounding: Compounding,
    /// Whether holes (empty voxels among filled ones) are filled.
    pub hole_fill: bool,
    /// Edge of the hole-filling kernel, voxels (odd, 3..=7).
    pub hole_kernel_voxels: usize,
    /// Share of the kernel's other voxels that must be filled for a hole to be filled, (0, 1].
    pub hole_min_ratio: f64,
    /// Coronal projection in the slab: mean or max.
    pub projection: Compounding,
    /// The slab reaches this far above (toward the skin) the spinous-process tips' depth, m.
    pub slab_above_m: f64,
    /// ... and this far below it, m.
    pub slab_below_m: f64,
    /// Room left around the frames when the grid is sized from poses, m.
    pub margin_m: f64,
    /// Detections at or above this confidence make the spinous-process line.
    pub detection_threshold: f64,
    /// Curves under this angle are no curve, degrees.
    pub min_curve_deg: f64,
}

impl Default for ReconConfig {
    fn default() -> Self {
        Self {
            voxel_m: 0.0005,
            compounding: Compounding::Mean,
            hole_fill: true,
            hole_kernel_voxels: 3,
            hole_min_ratio: 0.25,
            projection: Compounding::Max,
            slab_above_m: 0.002,
            slab_below_m: 0.004,
            margin_m: 0.002,
            detection_threshold: 0.5,
            min_curve_deg: 5.0,
        }
    }
}

/// Why a `[reconstruction]` or `[probe_calibration]` table was refused: the field, its value and
/// the rule.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ReconConfigError {
    #[error(transparent)]
    Range(#[from] OutOfRange),
    #[error("reconstruction.hole_kernel_voxels: {0} must be 3, 5 or 7")]
    HoleKernel(usize),
    #[error("reconstruction.hole_min_ratio: {0} is outside (0, 1]")]
    HoleMinRatio(f64),
    #[error("probe_calibration: every value must be finite")]
    CalibrationNotFinite,
    /// A pixel's step along `axis` (`u_axis_m_per_px` or `v_axis_m_per_px`) is `m_per_px` long.
    #[error("probe_calibration.{axis}: a pixel must be 1 µm to 10 mm")]
    CalibrationPixel { axis: &'static str, m_per_px: f64 },
    #[error("probe_calibration: u and v axes must not be (nearly) parallel")]
    CalibrationParallel,
}

/// Why the reconstruction's tables of a configuration file could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReconFileError {
    /// The file is not TOML, or a table has an unknown field (the parser's message names it).
    #[error("{0}")]
    Syntax(String),
    /// A field of `[probe_calibration]` is unknown or of the wrong type.
    #[error("[probe_calibration]: {0}")]
    Calibration(String),
    /// The table could not be turned back into TOML to be read (not expected).
    #[error("{0}")]
    Serialize(String),
    /// The tables read but break a rule.
    #[error(transparent)]
    Invalid(#[from] ReconConfigError),
}

/// Why [`Reconstruction::write_outputs`] failed: the file concerned and the reason.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("creating {}: {source}", .dir.display())]
    CreateDir {
        dir: std::path::PathBuf,
        source: std::io::Error,
    },
    #[error("writing {file}: {source}")]
    Image {
        file: &'static str,
        source: image::ImageError,
    },
    #[error("writing {file}: {source}")]
    Volume {
        file: &'static str,
        source: std::io::Error,
    },
}

impl ReconConfig {
    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), ReconConfigError> {
        let range =
            |field, value, lo, hi| OutOfRange::check("reconstruction", field, value, lo, hi);
        range("voxel_m", self.voxel_m, 0.0001, 0.01)?;
        if !(3..=7).contains(&self.hole_kernel_voxels) || self.hole_kernel_voxels % 2 == 0 {
            return Err(ReconConfigError::HoleKernel(self.hole_kernel_voxels));
        }
        if !(self.hole_min_ratio > 0.0 && self.hole_min_ratio <= 1.0) {
            return Err(ReconConfigError::HoleMinRatio(self.hole_min_ratio));
        }
        range("slab_above_m", self.slab_above_m, 0.0, 0.05)?;
        range("slab_below_m", self.slab_below_m, 0.0, 0.05)?;
        range("margin_m", self.margin_m, 0.0, 0.05)?;
        range("detection_threshold", self.detection_threshold, 0.01, 0.99)?;
        range("min_curve_deg", self.min_curve_deg, 0.0, 45.0)?;
        Ok(())
    }
}

/// The probe calibration (the `[probe_calibration]` table): image pixel → probe frame, an affine
/// map of continuous pixel coordinates `(u, v)` (pixel `(i, j)` covers `[i, i+1) × [j, j+1)`):
/// `p = origin_m + u · u_axis_m_per_px + v · v_axis_m_per_px`. The default is the simulated
/// probe's ([`ProbeGeometry::pixel_to_probe`]).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProbeCalibration {
    /// Probe-frame point at `(u, v) = (0, 0)`, the outer corner of the first pixel, m.
    pub origin_m: [f64; 3],
    /// Probe-frame step of one pixel along the image's columns (`u`), m.
    pub u_axis_m_per_px: [f64; 3],
    /// Probe-frame step of one pixel down the image's rows (`v`), m.
    pub v_axis_m_per_px: [f64; 3],
}

impl Default for ProbeCalibration {
    fn default() -> Self {
        Self::from_geometry(&ProbeGeometry::default())
    }
}

impl ProbeCalibration {
    /// The calibration of an ideal probe of a given image geometry.
    pub fn from_geometry(g: &ProbeGeometry) -> Self {
        let o = g.pixel_to_probe(0.0, 0.0);
        let u = g.pixel_to_probe(1.0, 0.0) - o;
        let v = g.pixel_to_probe(0.0, 1.0) - o;
        Self {
            origin_m: [o.x, o.y, o.z],
            u_axis_m_per_px: [u.x, u.y, u.z],
            v_axis_m_per_px: [v.x, v.y, v.z],
        }
    }

    /// The probe-frame point at continuous pixel coordinates `(u, v)`.
    pub fn pixel_to_probe(&self, u: f64, v: f64) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::from(self.origin_m)
            + nalgebra::Vector3::from(self.u_axis_m_per_px) * u
            + nalgebra::Vector3::from(self.v_axis_m_per_px) * v
    }

    pub fn validate(&self) -> Result<(), ReconConfigError> {
        let all = self
            .origin_m
            .iter()
            .chain(&self.u_axis_m_per_px)
            .chain(&self.v_axis_m_per_px);
        if all.clone().any(|x| !x.is_finite()) {
            return Err(ReconConfigError::CalibrationNotFinite);
        }
        let u = nalgebra::Vector3::from(self.u_axis_m_per_px);
        let v = nalgebra::Vector3::from(self.v_axis_m_per_px);
        for (axis, m_per_px) in [("u_axis_m_per_px", u.norm()), ("v_axis_m_per_px", v.norm())] {
            if !(m_per_px > 1e-6 && m_per_px < 0.01) {
                return Err(ReconConfigError::CalibrationPixel { axis, m_per_px });
            }
        }
        if u.cross(&v).norm() < 0.5 * u.norm() * v.norm() {
            return Err(ReconConfigError::CalibrationParallel);
        }
        Ok(())
    }

    /// The `[probe_calibration]` table of a configuration file's text, read strictly and
    /// validated; `None` when the file has none (other tables are left to their owners).
    pub fn table_in(config_text: &str) -> Result<Option<Self>, ReconFileError> {
        #[derive(serde::Deserialize)]
        struct Tables {
            probe_calibration: Option<toml::Value>,
        }
        let t: Tables = toml::from_str(config_text)
            .map_err(|e| ReconFileError::Syntax(e.message().to_string()))?;
        let Some(v) = t.probe_calibration else {
            return Ok(None);
        };
        let text = toml::to_string(&v).map_err(|e| ReconFileError::Serialize(e.to_string()))?;
        let c: Self = toml::from_str(&text)
            .map_err(|e| ReconFileError::Calibration(e.message().to_string()))?;
        c.validate()?;
        Ok(Some(c))
    }

    /// The calibration a rig has loaded: its configuration's `[probe_calibration]` table; without
    /// one, the simulated probe's own (of `geometry`) on the simulator, and none on the hardware (a
    /// real probe needs its measured calibration, and a scan refuses to start without it).
    pub fn of_rig(table: Option<Self>, simulated: bool, geometry: &ProbeGeometry) -> Option<Self> {
        table.or_else(|| simulated.then(|| Self::from_geometry(geometry)))
    }
}

/// The reconstruction's part of a configuration file: `[reconstruction]` and
/// `[probe_calibration]` (both optional; unknown fields in them, and unknown tables, are refused,
/// naming them). The other tables of the project's configuration (`config/default.toml`) are
/// allowed and left to their owners, which read them strictly.
#[derive(Debug, Clone, PartialEq, Default, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReconFile {
    pub reconstruction: ReconConfig,
    pub probe_calibration: ProbeCalibration,
    #[serde(rename = "controller")]
    _controller: Option<toml::Value>,
    #[serde(rename = "sim")]
    _sim: Option<toml::Value>,
    #[serde(rename = "server")]
    _server: Option<toml::Value>,
    #[serde(rename = "hardware")]
    _hardware: Option<toml::Value>,
    #[serde(rename = "tool")]
    _tool: Option<toml::Value>,
}

impl ReconFile {
    /// Parses and checks a TOML document.
    pub fn from_toml_str(text: &str) -> Result<Self, ReconFileError> {
        let f: ReconFile =
            toml::from_str(text).map_err(|e| ReconFileError::Syntax(e.message().to_string()))?;
        f.reconstruction.validate()?;
        f.probe_calibration.validate()?;
        Ok(f)
    }
}

/// What a reconstruction gives: the volume, the coronal image, the measurement, and timings.
pub struct Reconstruction {
    pub volume: Volume,
    pub coronal: coronal::Coronal,
    pub measurement: Measurement,
    /// Wall time of the compounding (all frames), of hole filling, and of the whole, s.
    pub compound_s: f64,
    pub finish_s: f64,
    pub total_s: f64,
}

/// Reconstructs and measures a set of frames (`frames[k]`'s pixels at `pixels[k·w·h ..]`) on the
/// grid that encloses them.
pub fn reconstruct(
    frames: &[(nalgebra::Isometry3<f64>, crate::detector::Detection)],
    pixels: &[u8],
    frame_size: (usize, usize),
    calib: &ProbeCalibration,
    cfg: &ReconConfig,
) -> Result<Reconstruction, ReconError> {
    let t0 = std::time::Instant::now();
    cfg.validate().map_err(ReconError::Config)?;
    let n = frame_size.0 * frame_size.1;
    if pixels.len() != n * frames.len() {
        return Err(ReconError::FrameSize {
            got: pixels.len(),
            expected: n * frames.len(),
        });
    }
    let poses: Vec<_> = frames.iter().map(|f| f.0).collect();
    let grid = Grid::enclosing(&poses, calib, frame_size, cfg.voxel_m, cfg.margin_m)?;
    let mut rec = Reconstructor::new(grid, *cfg, *calib, frame_size)?;
    rec.add_frames(&poses, pixels)?;
    let compound_s = t0.elapsed().as_secs_f64();
    let mut r = Reconstruction::from_reconstructor(rec, frames, cfg);
    r.compound_s = compound_s;
    r.total_s = t0.elapsed().as_secs_f64();
    Ok(r)
}

impl Reconstruction {
    /// The end of a reconstruction whose frames have all been added (in one go, or one at a time
    /// as a scan ran): hole filling, the coronal image and the measurement. `frames` are the added
    /// frames' poses and detections, in the order they were added. `compound_s` is left at 0 and
    /// `total_s` covers this step only: the caller knows how long its compounding took.
    pub fn from_reconstructor(
        rec: Reconstructor,
        frames: &[(nalgebra::Isometry3<f64>, crate::detector::Detection)],
        cfg: &ReconConfig,
    ) -> Reconstruction {
        let t0 = std::time::Instant::now();
        let calib = *rec.calibration();
        let frame_width = rec.frame_size().0;
        let volume = rec.finish();
        let t1 = std::time::Instant::now();
        let tips = curvature::detected_tips(
            &volume.grid,
            &calib,
            frame_width,
            frames,
            cfg.detection_threshold,
        );
        let coronal = coronal::project(&volume, &tips, cfg);
        let measurement = measure(&tips, Some(&coronal), cfg);
        Reconstruction {
            volume,
            coronal,
            measurement,
            compound_s: 0.0,
            finish_s: (t1 - t0).as_secs_f64(),
            total_s: t0.elapsed().as_secs_f64(),
        }
    }

    /// The measured curves in the shape every output uses (`spinesweep scan`/`reconstruct --json`,
    /// the server's results).
    pub fn curve_summaries(&self) -> Vec<CurveSummary> {
        self.measurement
            .curves
            .iter()
            .map(|c| CurveSummary {
                kind: c.kind.name().to_string(),
                apex: c.apex.label().to_string(),
                angle_deg: c.angle_deg,
                side: c.side.name().to_string(),
                lower_end: CurveEnd {
                    level: c.lower_level.label().to_string(),
                    s_mm: c.lower.0 * 1e3,
                    tilt_deg: c.lower.2,
                },
                upper_end: CurveEnd {
                    level: c.upper_level.label().to_string(),
                    s_mm: c.upper.0 * 1e3,
                    tilt_deg: c.upper.2,
                },
            })
            .collect()
    }

    /// Writes `coronal.png`, `coronal_annotated.png` and `volume.mha` into `dir` (created if
    /// missing); the error names the file.
    pub fn write_outputs(&self, dir: &std::path::Path) -> Result<(), OutputError> {
        std::fs::create_dir_all(dir).map_err(|source| OutputError::CreateDir {
            dir: dir.to_path_buf(),
            source,
        })?;
        let png_err = |file: &'static str| {
            move |source: image::ImageError| OutputError::Image { file, source }
        };
        self.coronal
            .write_png(&dir.join(CORONAL_PNG))
            .map_err(png_err(CORONAL_PNG))?;
        self.coronal
            .write_annotated_png(&dir.join(CORONAL_ANNOTATED_PNG), &self.measurement)
            .map_err(png_err(CORONAL_ANNOTATED_PNG))?;
        self.volume
            .write_mha(&dir.join(VOLUME_MHA))
            .map_err(|source| OutputError::Volume {
                file: VOLUME_MHA,
                source,
            })?;
        Ok(())
    }
}

/// File names [`Reconstruction::write_outputs`] uses.
pub const CORONAL_PNG: &str = "coronal.png";
pub const CORONAL_ANNOTATED_PNG: &str = "coronal_annotated.png";
pub const VOLUME_MHA: &str = "volume.mha";

/// One measured curve: `{kind, apex, angle_deg, side}` as the phantom's ground truth states it,
/// with its end vertebrae (level, height along the sweep, tilt).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CurveSummary {
    pub kind: String,
    pub apex: String,
    pub angle_deg: f64,
    pub side: String,
    pub lower_end: CurveEnd,
    pub upper_end: CurveEnd,
}

/// An end vertebra of a curve.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CurveEnd {
    pub level: String,
    pub s_mm: f64,
    pub tilt_deg: f64,
}

/// Reconstruction while a scan runs: each frame is compounded as it arrives into a grid planned
/// before the scan (the sweep's path with room for where the guidance may take the probe), so the
/// volume is ready soon after the last frame. [`Incremental::finish`] trims the grid to the frames,
/// fills holes and measures, exactly as [`reconstruct`] does.
pub struct Incremental {
    rec: Reconstructor,
    frames: Vec<(nalgebra::Isometry3<f64>, crate::detector::Detection)>,
    cfg: ReconConfig,
    compound_s: f64,
    /// The first frame that could not be compounded: the reconstruction stops there and
    /// [`Incremental::finish`] reports it.
    failed: Option<ReconError>,
}

impl Incremental {
    /// A reconstruction on the grid enclosing the probe at every pose of `plan` (the sweep's planned
    /// path, each pose shifted as far across the back as the probe may stray).
    pub fn new(
        plan: &[nalgebra::Isometry3<f64>],
        frame_size: (usize, usize),
        calib: &ProbeCalibration,
        cfg: &ReconConfig,
    ) -> Result<Self, ReconError> {
        cfg.validate().map_err(ReconError::Config)?;
        let grid = Grid::enclosing(plan, calib, frame_size, cfg.voxel_m, cfg.margin_m)?;
        Ok(Self {
            rec: Reconstructor::new(grid, *cfg, *calib, frame_size)?,
            frames: Vec::with_capacity(2048),
            cfg: *cfg,
            compound_s: 0.0,
            failed: None,
        })
    }

    /// Compounds one frame. After a frame that cannot be (wrong size, bad pose), later frames are
    /// ignored and [`Incremental::finish`] returns that frame's error.
    pub fn add(
        &mut self,
        pose: &nalgebra::Isometry3<f64>,
        detection: crate::detector::Detection,
        pixels: &[u8],
    ) {
        if self.failed.is_some() {
            return;
        }
        let t0 = std::time::Instant::now();
        match self.rec.add_frame(pose, pixels) {
            Ok(()) => self.frames.push((*pose, detection)),
            Err(e) => self.failed = Some(e),
        }
        self.compound_s += t0.elapsed().as_secs_f64();
    }

    /// Frames compounded so far.
    pub fn frames(&self) -> usize {
        self.frames.len()
    }

    /// Pixels of the frames so far that fell outside the planned grid (the probe strayed further
    /// than planned).
    pub fn pixels_outside(&self) -> u64 {
        self.rec.pixels_outside()
    }

    /// The volume, the coronal image and the measurement. `compound_s` is the compounding time
    /// spent while the scan ran; `finish_s` and `total_s` are what is left after the last frame.
    pub fn finish(self) -> Result<Reconstruction, ReconError> {
        if let Some(e) = self.failed {
            return Err(e);
        }
        if self.frames.is_empty() {
            return Err(ReconError::NoFrames);
        }
        let t0 = std::time::Instant::now();
        // The same room around the frames as a grid sized from their poses gets.
        let margin = (self.cfg.margin_m / self.cfg.voxel_m).ceil() as usize;
        let rec = self.rec.cropped(margin);
        let mut r = Reconstruction::from_reconstructor(rec, &self.frames, &self.cfg);
        r.compound_s = self.compound_s;
        r.total_s = t0.elapsed().as_secs_f64();
        Ok(r)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_shipped_default_config_holds_the_defaults() {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/default.toml"
        ))
        .expect("config/default.toml");
        let f = super::ReconFile::from_toml_str(&text).expect("loads");
        assert_eq!(f.reconstruction, super::ReconConfig::default());
        let c = f.probe_calibration;
        let d = super::ProbeCalibration::default();
        for (a, b) in [
            (c.origin_m, d.origin_m),
            (c.u_axis_m_per_px, d.u_axis_m_per_px),
            (c.v_axis_m_per_px, d.v_axis_m_per_px),
        ] {
            assert!(
                (0..3).all(|i| (a[i] - b[i]).abs() < 1e-12),
                "{a:?} vs {b:?}"
            );
        }
    }

    #[test]
    fn an_unknown_table_or_field_is_refused_by_name() {
        let e = super::ReconFile::from_toml_str("[reconstuction]\nvoxel_m = 0.001\n")
            .expect_err("refused");
        assert!(e.to_string().contains("reconstuction"), "{e}");
        let e = super::ReconFile::from_toml_str("[reconstruction]\nvoxel = 0.001\n")
            .expect_err("refused");
        assert!(e.to_string().contains("voxel"), "{e}");
    }
}
