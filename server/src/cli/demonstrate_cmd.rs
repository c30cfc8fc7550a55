//! `spinesweep demonstrate`: expert demonstrations on the simulator, the arm in manual mode and a
//! simulated hand pushing the probe up a phantom's spine (`control::experiments::demonstrate`).
//! Writes one CSV per demonstration (`t,x,y,z,rx,ry,rz,fx,fy,fz`, the format `learn` reads) and
//! prints `{"demos", "files", "samples", "duration_s", "force_mean_n", "force_std_n",
//! "lateral_max_mm"}` (per demonstration; force and lateral error from the simulator's truth).

use super::{print_json, CliError};
use control::experiments::demonstrate::{self, HandConfig};
use control::model::RobotModel;
use control::phantom::Phantom;
use serde_json::json;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct DemonstrateArgs {
    /// Phantom file (`config/phantoms/*.toml`).
    #[arg(long)]
    phantom: PathBuf,
    /// How many demonstrations.
    #[arg(long, default_value_t = 5)]
    demos: usize,
    /// Seed of the first demonstration (the others follow).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The expert's mean pace, mm/s.
    #[arg(long, default_value_t = 10.0)]
    speed_mm_s: f64,
    /// Length of the stroke from L5, mm (default: to T1).
    #[arg(long)]
    length_mm: Option<f64>,
    /// Mean pressing force, N (default: the phantom's BMI setpoint).
    #[arg(long)]
    force: Option<f64>,
    /// Directory for the CSVs (demo_01.csv, ...).
    #[arg(long)]
    out: PathBuf,
    /// Robot description.
    #[arg(long, default_value = "config/robots/xarm6.urdf")]
    urdf: PathBuf,
    /// Print one JSON object (the only output format).
    #[arg(long)]
    json: bool,
}

pub fn run(a: DemonstrateArgs) -> Result<(), CliError> {
    if !(1..=50).contains(&a.demos) {
        return Err(CliError::Usage(format!(
            "--demos: {} is outside [1, 50]",
            a.demos
        )));
    }
    let hand = HandConfig {
        speed_m_per_s: a.speed_mm_s / 1000.0,
        length_m: a.length_mm.map_or(0.0, |l| l / 1000.0),
        force_n: a.force.unwrap_or(0.0),
        ..HandConfig::default()
    };
    if a.length_mm.is_some_and(|l| l.is_nan() || l <= 0.0) {
        return Err(CliError::Usage("--length-mm must be positive".into()));
    }
    if a.force.is_some_and(|f| !(3.0..=20.0).contains(&f)) {
        return Err(CliError::Usage("--force must be within [3, 20] N".into()));
    }
    hand.validate()
        .map_err(|e| CliError::Usage(format!("--speed-mm-s/--length-mm: {e}")))?;
    let urdf = crate::cli::resolve_config_path(&a.urdf);
    let model = RobotModel::from_urdf_file(&urdf).map_err(|e| CliError::Usage(e.to_string()))?;
    let phantom_path = crate::cli::resolve_config_path(&a.phantom);
    let phantom = Phantom::from_file(&phantom_path).map_err(|e| CliError::Usage(e.to_string()))?;
    let (demos, summaries) = demonstrate::run(
        &model,
        &phantom,
        &control::sim::SimConfig::default(),
        &hand,
        a.demos,
        a.seed,
    )
    .map_err(CliError::Usage)?;
    control::lfd::demo::write_dir(&a.out, &demos)
        .map_err(|e| CliError::Failed(anyhow::anyhow!("writing {}: {e}", a.out.display())))?;
    // write_dir's names.
    let files: Vec<String> = (1..=demos.len())
        .map(|i| a.out.join(format!("demo_{i:02}.csv")).display().to_string())
        .collect();
    print_json(&json!({
        "phantom": phantom.name(),
        "demos": demos.len(),
        "files": files,
        "samples": summaries.iter().map(|s| s.samples).collect::<Vec<_>>(),
        "duration_s": summaries.iter().map(|s| s.duration_s).collect::<Vec<_>>(),
        "force_mean_n": summaries.iter().map(|s| s.force_mean_n).collect::<Vec<_>>(),
        "force_std_n": summaries.iter().map(|s| s.force_std_n).collect::<Vec<_>>(),
        "lateral_max_mm": summaries.iter().map(|s| s.lateral_max_m * 1e3).collect::<Vec<_>>(),
    }))
}
