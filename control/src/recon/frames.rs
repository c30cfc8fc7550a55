//! Recorded frames on disk (format version 1), written by `spinesweep scan --out DIR` and read by
//! `spinesweep reconstruct --frames DIR`.
//!
//! ```text
//! DIR/frames/index.toml   format = "spinesweep-frames", version = 1, width, height, count,
//!                         detection_threshold, [probe_calibration] (origin_m, u_axis_m_per_px,
//!                         v_axis_m_per_px: image pixel → probe frame, m)
//! DIR/frames/index.csv    frame,t,x,y,z,qw,qx,qy,qz,offset_px,depth_px,confidence,crc32
//!                         one row per frame: time (s), probe pose in the robot base frame (m,
//!                         unit quaternion), the detection, CRC-32 of the raw pixels (hex)
//! DIR/frames/NNNNNN.png   frame NNNNNN's pixels, 8-bit grey PNG, width × height
//! ```
//! Reading checks everything: the header's fields (unknown ones refused), every index row, that
//! each PNG exists, decodes, has the header's size and the row's CRC, that frame numbers run
//! 0..count without gaps. Each bad frame is reported in [`FrameSet::problems`]; it is never
//! silently dropped.

use super::image::{crc32, decode_grey_png, encode_png, ImageError};
use super::ProbeCalibration;
use crate::detector::Detection;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub const FRAMES_FORMAT_VERSION: u32 = 1;
const FORMAT_NAME: &str = "spinesweep-frames";

/// Why recorded frames could not be read or written at all.
#[derive(Debug, thiserror::Error)]
pub enum FramesError {
    #[error("{path}: {reason}")]
    Io { path: String, reason: String },
    #[error("{path}: {reason}")]
    Format { path: String, reason: String },
}

/// One frame's metadata.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMeta {
    pub t: f64,
    pub pose: Isometry3<f64>,
    pub detection: Detection,
}

/// A frame that could not be used, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameProblem {
    /// Frame number (or index row) concerned.
    pub frame: usize,
    pub reason: String,
}

/// Frames with their pixels (`pixels[k·w·h ..]` for `frames[k]`), and the frames that were bad.
#[derive(Debug, Clone, Default)]
pub struct FrameSet {
    pub width: usize,
    pub height: usize,
    pub calibration: ProbeCalibration,
    pub detection_threshold: f64,
    pub frames: Vec<FrameMeta>,
    pub pixels: Vec<u8>,
    pub problems: Vec<FrameProblem>,
}

impl FrameSet {
    pub fn frame_pixels(&self, k: usize) -> &[u8] {
        let n = self.width * self.height;
        &self.pixels[k * n..(k + 1) * n]
    }
}

#[derive(Debug, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    format: String,
    version: u32,
    width: usize,
    height: usize,
    count: usize,
    detection_threshold: f64,
    probe_calibration: ProbeCalibration,
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> FramesError {
    FramesError::Io {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

fn png_name(k: usize) -> String {
    format!("{k:06}.png")
}

/// Writes frames into `dir/frames/` (created). Pixel encoding runs on two threads.
pub fn write_frames(
    dir: &Path,
    width: usize,
    height: usize,
    calibration: &ProbeCalibration,
    detection_threshold: f64,
    frames: &[FrameMeta],
    pixels: &[u8],
) -> Result<PathBuf, FramesError> {
    let fdir = dir.join("frames");
    std::fs::create_dir_all(&fdir).map_err(|e| io_err(&fdir, e))?;
    let n = width * height;
    if pixels.len() != n * frames.len() {
        return Err(FramesError::Format {
            path: fdir.display().to_string(),
            reason: format!(
                "{} bytes of pixels for {} frames of {width}×{height}",
                pixels.len(),
                frames.len()
            ),
        });
    }
    let header = Header {
        format: FORMAT_NAME.into(),
        version: FRAMES_FORMAT_VERSION,
        width,
        height,
        count: frames.len(),
        detection_threshold,
        probe_calibration: *calibration,
    };
    let text = toml::to_string(&header).map_err(|e| io_err(&fdir, e))?;
    let hp = fdir.join("index.toml");
    std::fs::write(&hp, text).map_err(|e| io_err(&hp, e))?;
    let mut csv = String::from("frame,t,x,y,z,qw,qx,qy,qz,offset_px,depth_px,confidence,crc32\n");
    for (k, f) in frames.iter().enumerate() {
        let p = f.pose.translation.vector;
        let q = f.pose.rotation;
        let d = f.detection;
        let _ = writeln!(
            csv,
            "{k},{:.4},{:.7},{:.7},{:.7},{:.8},{:.8},{:.8},{:.8},{:.3},{:.3},{:.4},{:08x}",
            f.t,
            p.x,
            p.y,
            p.z,
            q.w,
            q.i,
            q.j,
            q.k,
            d.offset_px,
            d.depth_px,
            d.confidence,
            crc32(&pixels[k * n..(k + 1) * n])
        );
    }
    let cp = fdir.join("index.csv");
    std::fs::write(&cp, csv).map_err(|e| io_err(&cp, e))?;
    let count = frames.len();
    let result: Result<(), FramesError> = std::thread::scope(|sc| {
        let handles: Vec<_> = (0..2)
            .map(|part| {
                let fdir = &fdir;
                sc.spawn(move || -> Result<(), FramesError> {
                    for k in (part..count).step_by(2) {
                        let bytes = encode_png(width, height, 1, &pixels[k * n..(k + 1) * n], true)
                            .map_err(|e| io_err(fdir, e))?;
                        let path = fdir.join(png_name(k));
                        std::fs::write(&path, bytes).map_err(|e| io_err(&path, e))?;
                    }
                    Ok(())
                })
            })
            .collect();
        for h in handles {
            h.join()
                .map_err(|_| io_err(&fdir, "a writer thread panicked"))??;
        }
        Ok(())
    });
    result?;
    Ok(fdir)
}

struct Row {
    frame: usize,
    meta: FrameMeta,
    crc: u32,
}

/// Why a line of `index.csv` was refused (the caller adds the line number).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
enum RowError {
    #[error("{0} fields, expected 13")]
    Fields(usize),
    #[error("frame: '{0}' is not a frame number")]
    FrameNumber(String),
    #[error("{field}: '{text}' is not a finite number")]
    NotFinite { field: &'static str, text: String },
    #[error("crc32: '{0}'")]
    Crc(String),
    #[error("quaternion of norm {norm:.4} is not a rotation")]
    NotRotation { norm: f64 },
}

/// Why a frame's image was left out of the set.
#[derive(Debug, thiserror::Error)]
enum PixelsError {
    #[error("{file}: {source}")]
    Read {
        file: String,
        source: std::io::Error,
    },
    #[error("{file}: {source}")]
    Decode { file: String, source: ImageError },
    #[error("{file}: {width}×{height}, expected {expected_width}×{expected_height}")]
    Size {
        file: String,
        width: usize,
        height: usize,
        expected_width: usize,
        expected_height: usize,
    },
    #[error("{file}: pixels do not match the index's CRC-32")]
    Crc { file: String },
    #[error("a reader thread panicked")]
    ReaderPanicked,
}

fn parse_row(line: &str) -> Result<Row, RowError> {
    let f: Vec<&str> = line.split(',').map(str::trim).collect();
    if f.len() != 13 {
        return Err(RowError::Fields(f.len()));
    }
    let frame: usize = f[0]
        .parse()
        .map_err(|_| RowError::FrameNumber(f[0].to_string()))?;
    let mut v = [0.0f64; 11];
    const NAMES: [&str; 11] = [
        "t",
        "x",
        "y",
        "z",
        "qw",
        "qx",
        "qy",
        "qz",
        "offset_px",
        "depth_px",
        "confidence",
    ];
    for (i, x) in v.iter_mut().enumerate() {
        *x = f[i + 1]
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| RowError::NotFinite {
                field: NAMES[i],
                text: f[i + 1].to_string(),
            })?;
    }
    let crc = u32::from_str_radix(f[12], 16).map_err(|_| RowError::Crc(f[12].to_string()))?;
    let q = Quaternion::new(v[4], v[5], v[6], v[7]);
    if (q.norm() - 1.0).abs() > 1e-3 {
        return Err(RowError::NotRotation { norm: q.norm() });
    }
    Ok(Row {
        frame,
        meta: FrameMeta {
            t: v[0],
            pose: Isometry3::from_parts(
                Translation3::new(v[1], v[2], v[3]),
                UnitQuaternion::from_quaternion(q),
            ),
            detection: Detection {
                offset_px: v[8],
                depth_px: v[9],
                confidence: v[10],
            },
        },
        crc,
    })
}

/// Reads `dir/frames/` (or `dir` itself if it holds `index.toml`). Bad frames are left out of the
/// set and listed in its `problems`; an unreadable header or index is an error.
pub fn read_frames(dir: &Path) -> Result<FrameSet, FramesError> {
    let fdir = if dir.join("index.toml").exists() {
        dir.to_path_buf()
    } else {
        dir.join("frames")
    };
    let hp = fdir.join("index.toml");
    let text = std::fs::read_to_string(&hp).map_err(|e| io_err(&hp, e))?;
    let header: Header = toml::from_str(&text).map_err(|e| FramesError::Format {
        path: hp.display().to_string(),
        reason: e.message().to_string(),
    })?;
    let bad = |reason: String| FramesError::Format {
        path: hp.display().to_string(),
        reason,
    };
    if header.format != FORMAT_NAME {
        return Err(bad(format!(
            "format '{}' is not {FORMAT_NAME}",
            header.format
        )));
    }
    if header.version != FRAMES_FORMAT_VERSION {
        return Err(bad(format!(
            "version {} is not supported (this build reads {FRAMES_FORMAT_VERSION})",
            header.version
        )));
    }
    if !(16..=4096).contains(&header.width) || !(16..=4096).contains(&header.height) {
        return Err(bad(format!(
            "width, height: {}×{} is out of range",
            header.width, header.height
        )));
    }
    header
        .probe_calibration
        .validate()
        .map_err(|e| bad(e.to_string()))?;
    let cp = fdir.join("index.csv");
    let csv = std::fs::read_to_string(&cp).map_err(|e| io_err(&cp, e))?;
    let mut problems = Vec::new();
    let mut rows: Vec<Row> = Vec::new();
    for (ln, line) in csv.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        match parse_row(line) {
            Ok(r) => rows.push(r),
            Err(e) => problems.push(FrameProblem {
                frame: line
                    .split(',')
                    .next()
                    .and_then(|x| x.trim().parse().ok())
                    .unwrap_or(ln - 1),
                reason: format!("index.csv line {}: {e}", ln + 1),
            }),
        }
    }
    // Every frame number 0..count must appear exactly once.
    let mut seen = vec![false; header.count];
    rows.retain(|r| {
        if r.frame >= header.count {
            problems.push(FrameProblem {
                frame: r.frame,
                reason: format!(
                    "frame {} is beyond the header's count {}",
                    r.frame, header.count
                ),
            });
            false
        } else if seen[r.frame] {
            problems.push(FrameProblem {
                frame: r.frame,
                reason: format!("frame {} is listed twice", r.frame),
            });
            false
        } else {
            seen[r.frame] = true;
            true
        }
    });
    for (k, s) in seen.iter().enumerate() {
        if !*s && !problems.iter().any(|p| p.frame == k) {
            problems.push(FrameProblem {
                frame: k,
                reason: format!("frame {k} is missing from index.csv"),
            });
        }
    }
    let (w, h) = (header.width, header.height);
    let n = w * h;
    // Decode on two threads; each returns (row position, pixels or the reason).
    let decoded: Vec<Result<Vec<u8>, PixelsError>> = std::thread::scope(|sc| {
        let rows = &rows;
        let fdir = &fdir;
        let handles: Vec<_> = (0..2)
            .map(|part| {
                sc.spawn(move || {
                    let mut out = Vec::new();
                    let mut buf = Vec::new();
                    for (pos, r) in rows.iter().enumerate().skip(part).step_by(2) {
                        let path = fdir.join(png_name(r.frame));
                        let file = || png_name(r.frame);
                        let res = std::fs::read(&path)
                            .map_err(|source| PixelsError::Read {
                                file: file(),
                                source,
                            })
                            .and_then(|bytes| {
                                decode_grey_png(&bytes, &mut buf).map_err(|source| {
                                    PixelsError::Decode {
                                        file: file(),
                                        source,
                                    }
                                })
                            })
                            .and_then(|(pw, ph)| {
                                if (pw, ph) != (w, h) {
                                    Err(PixelsError::Size {
                                        file: file(),
                                        width: pw,
                                        height: ph,
                                        expected_width: w,
                                        expected_height: h,
                                    })
                                } else if crc32(&buf) != r.crc {
                                    Err(PixelsError::Crc { file: file() })
                                } else {
                                    Ok(buf.clone())
                                }
                            });
                        out.push((pos, res));
                    }
                    out
                })
            })
            .collect();
        let mut all: Vec<(usize, Result<Vec<u8>, PixelsError>)> = Vec::new();
        for hdl in handles {
            match hdl.join() {
                Ok(v) => all.extend(v),
                Err(_) => all.push((usize::MAX, Err(PixelsError::ReaderPanicked))),
            }
        }
        all.sort_by_key(|(p, _)| *p);
        all.into_iter().map(|(_, r)| r).collect()
    });
    let mut rows_sorted: Vec<(Row, Result<Vec<u8>, PixelsError>)> =
        rows.into_iter().zip(decoded).collect();
    rows_sorted.sort_by_key(|(r, _)| r.frame);
    let mut set = FrameSet {
        width: w,
        height: h,
        calibration: header.probe_calibration,
        detection_threshold: header.detection_threshold,
        frames: Vec::with_capacity(rows_sorted.len()),
        pixels: Vec::with_capacity(rows_sorted.len() * n),
        problems: Vec::new(),
    };
    for (r, px) in rows_sorted {
        match px {
            Ok(p) => {
                set.frames.push(r.meta);
                set.pixels.extend_from_slice(&p);
            }
            Err(e) => problems.push(FrameProblem {
                frame: r.frame,
                reason: e.to_string(),
            }),
        }
    }
    problems.sort_by_key(|p| p.frame);
    set.problems = problems;
    Ok(set)
}
