//! `spinesweep reconstruct`: 3D reconstruction, coronal image and curve angles from recorded frames
//! (`scan --out DIR` writes them under `DIR/frames/`).
use super::{print_json, CliError};
use control::phantom::Phantom;
use control::recon::{self, ReconConfig, ReconFile, Reconstruction};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct ReconstructArgs {
    /// Directory holding `frames/` (as `scan --out` writes it), or the frames directory itself.
    #[arg(long)]
    frames: PathBuf,
    /// Directory for coronal.png, coronal_annotated.png and volume.mha.
    #[arg(long)]
    out: Option<PathBuf>,
    /// TOML file with `[reconstruction]` and `[probe_calibration]` tables (unknown fields are
    /// refused); the calibration defaults to the one recorded with the frames.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Go on without the frames that are missing or corrupted (they are still listed).
    #[arg(long)]
    skip_bad_frames: bool,
    /// Print one JSON object (the only output format).
    #[arg(long)]
    json: bool,
}

/// Reads a reconstruction config file; `None` gives the defaults.
/// `flag` names the option in errors.
pub(crate) fn read_config(flag: &str, path: Option<&Path>) -> Result<Option<ReconFile>, CliError> {
    let Some(path) = path else {
        return Ok(None);
    };
    let path = crate::cli::resolve_config_path(path);
    let text = std::fs::read_to_string(&path)
        .map_err(|e| CliError::Usage(format!("{flag} {}: {e}", path.display())))?;
    ReconFile::from_toml_str(&text)
        .map(Some)
        .map_err(|e| CliError::Usage(format!("{flag} {}: {e}", path.display())))
}

/// The measured curves as JSON (the shape the server's results use too).
pub(crate) fn curves_json(r: &Reconstruction) -> Vec<Value> {
    r.curve_summaries()
        .iter()
        .map(|c| serde_json::to_value(c).unwrap_or(Value::Null))
        .collect()
}

/// A phantom's ground-truth curves as JSON.
pub(crate) fn truth_json(p: &Phantom) -> Vec<Value> {
    p.curves()
        .iter()
        .map(|c| {
            json!({
                "kind": c.kind.name(),
                "apex": c.apex.label(),
                "angle_deg": c.angle_deg,
                "side": c.side.name(),
                "lower_end": {"level": c.lower_end.level.label(), "s_mm": c.lower_end.s_m * 1e3, "tilt_deg": c.lower_end.tilt_deg},
                "upper_end": {"level": c.upper_end.level.label(), "s_mm": c.upper_end.s_m * 1e3, "tilt_deg": c.upper_end.tilt_deg},
            })
        })
        .collect()
}

/// Writes coronal.png, coronal_annotated.png and volume.mha into `dir`.
pub(crate) fn write_recon_outputs(dir: &Path, r: &Reconstruction) -> anyhow::Result<()> {
    r.write_outputs(dir).map_err(anyhow::Error::msg)
}

/// Figures of a reconstruction shared by `scan` and `reconstruct`.
pub(crate) fn recon_json(r: &Reconstruction) -> Value {
    json!({
        "voxels": r.volume.grid.dims,
        "voxel_mm": r.volume.grid.spacing * 1e3,
        "frames": r.volume.frames,
        "holes_filled": r.volume.holes_filled,
        "pixels_outside": r.volume.pixels_outside,
        "vertebrae_found": r.measurement.vertebrae.len(),
        "compound_s": r.compound_s,
        "finish_s": r.finish_s,
        "seconds": r.total_s,
    })
}

pub fn run(a: ReconstructArgs) -> Result<(), CliError> {
    let file = read_config("--config", a.config.as_deref())?;
    if !a.frames.exists() {
        return Err(CliError::Usage(format!(
            "--frames: {} does not exist",
            a.frames.display()
        )));
    }
    let t0 = std::time::Instant::now();
    let set = recon::read_frames(&a.frames).map_err(|e| CliError::Usage(e.to_string()))?;
    let read_s = t0.elapsed().as_secs_f64();
    let problems: Vec<Value> = set
        .problems
        .iter()
        .map(|p| json!({"frame": p.frame, "reason": p.reason}))
        .collect();
    for p in &set.problems {
        eprintln!("bad frame {}: {}", p.frame, p.reason);
    }
    if !set.problems.is_empty() && !a.skip_bad_frames {
        return Err(CliError::Failed(anyhow::anyhow!(
            "{} of the recorded frames are missing or corrupted (first: frame {}: {}); \
             --skip-bad-frames reconstructs without them",
            set.problems.len(),
            set.problems[0].frame,
            set.problems[0].reason
        )));
    }
    let (cfg, calib) = match file {
        Some(f) => (f.reconstruction, f.probe_calibration),
        None => (
            ReconConfig {
                detection_threshold: set.detection_threshold,
                ..ReconConfig::default()
            },
            set.calibration,
        ),
    };
    let frames: Vec<_> = set.frames.iter().map(|f| (f.pose, f.detection)).collect();
    eprintln!(
        "reconstructing {} frames of {}×{} (read in {read_s:.2} s)",
        frames.len(),
        set.width,
        set.height
    );
    let r = recon::reconstruct(&frames, &set.pixels, (set.width, set.height), &calib, &cfg)
        .map_err(|e| CliError::Failed(e.into()))?;
    if let Some(dir) = &a.out {
        write_recon_outputs(dir, &r).map_err(CliError::Failed)?;
    }
    print_json(&json!({
        "curves": curves_json(&r),
        "voxels": r.volume.grid.dims,
        "seconds": r.total_s,
        "read_seconds": read_s,
        "frames": frames.len(),
        "frame_problems": problems,
        "reconstruction": recon_json(&r),
    }))
}
