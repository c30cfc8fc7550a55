//! Simulated B-mode ultrasound: transverse images of a [`Phantom`](crate::phantom::Phantom)'s
//! spine from the probe's pose.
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
//!
//! # Layout
//! - this module: the probe geometry (the calibration), the configuration, the frame and what the
//!   renderer reports of it ([`FrameTruth`], for evaluation only);
//! - `anatomy`: the vertebrae in the renderer's terms, a beam's crossings with their posterior
//!   elements, the tissues' echo levels and a column's geometry;
//! - `speckle`: the precomputed Rayleigh speckle table;
//! - `render`: [`UltrasoundRenderer`], which fills a column at a time.

mod anatomy;
mod render;
mod speckle;

pub use render::UltrasoundRenderer;

use crate::bounds::OutOfRange;
use crate::phantom::Level;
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

    fn check(&self) -> Result<(), UltrasoundError> {
        let ok = (16..=4096).contains(&self.width_px)
            && (16..=4096).contains(&self.height_px)
            && self.aperture_m.is_finite()
            && (0.005..=0.5).contains(&self.aperture_m)
            && self.depth_m.is_finite()
            && (0.005..=0.5).contains(&self.depth_m);
        if ok {
            Ok(())
        } else {
            Err(UltrasoundError::Geometry(*self))
        }
    }
}

/// Why an ultrasound configuration was refused: the field, its value and its range.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum UltrasoundError {
    /// The image geometry is out of range: 16 to 4096 pixels each way, an aperture and a depth
    /// of 5 to 500 mm.
    #[error("geometry: {0:?} is out of range")]
    Geometry(ProbeGeometry),
    #[error(transparent)]
    Field(#[from] OutOfRange),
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
    pub fn validate(&self) -> Result<(), UltrasoundError> {
        self.geometry.check()?;
        let range = |field, value, lo, hi| OutOfRange::check("", field, value, lo, hi);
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
