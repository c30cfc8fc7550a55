//! `spinesweep demonstrate`: expert demonstrations, the arm in manual mode
//! (`control::experiments::demonstrate`). On the simulator a simulated hand pushes the probe up a
//! phantom's spine; with `--config FILE` whose `[hardware]` names an arm and a sensor, the real (or
//! emulated) xArm is switched to mode 2 and `--duration-s` of the operator's guiding is recorded.
//! Writes one CSV per demonstration (`t,x,y,z,rx,ry,rz,fx,fy,fz`, the format `learn` reads) and
//! prints `{"backend", "demos", "files", "samples", "duration_s", "force_mean_n", "force_std_n",
//! "lateral_max_mm"}` (per demonstration; on the simulator force and lateral error are the truth's,
//! on hardware the sensed force's and null).

use super::{print_json, CliError};
use control::experiments::demonstrate::{self, HandConfig};
use control::model::RobotModel;
use control::phantom::Phantom;
use serde_json::json;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct DemonstrateArgs {
    /// Phantom file (`config/phantoms/*.toml`), for the simulator.
    #[arg(long, default_value = "config/phantoms/right-thoracic-25.toml")]
    phantom: PathBuf,
    /// Configuration file; with a `[hardware]` arm and sensor the demonstration is recorded on
    /// them (one per run) instead of the simulator.
    #[arg(long)]
    config: Option<PathBuf>,
    /// On hardware: how long to record, s.
    #[arg(long)]
    duration_s: Option<f64>,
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
    if a.force
        .is_some_and(|f| !control::guidance::force_setpoint_ok(f))
    {
        let (lo, hi) = control::guidance::FORCE_SETPOINT_N;
        return Err(CliError::Usage(format!(
            "--force must be within [{lo}, {hi}] N"
        )));
    }
    hand.validate()
        .map_err(|e| CliError::Usage(format!("--speed-mm-s/--length-mm: {e}")))?;
    let urdf = crate::cli::resolve_config_path(&a.urdf);
    let model = RobotModel::from_urdf_file(&urdf).map_err(|e| CliError::Usage(e.to_string()))?;
    if let Some(cfg) = &a.config {
        let path = crate::cli::resolve_config_path(cfg);
        let text = std::fs::read_to_string(&path)
            .map_err(|e| CliError::Usage(format!("--config {}: {e}", path.display())))?;
        let hardware = control::hw::config::HardwareConfig::from_config_file_str(&text)
            .map_err(|e| CliError::Usage(format!("--config {}: {e}", path.display())))?;
        if !hardware.is_simulated() {
            // The arm's safety boundary is the controller's workspace box, from the same file.
            let controller = control::controller::ControllerConfig::from_config_file_str(&text)
                .map_err(|e| {
                    CliError::Usage(format!("--config {}: [controller]: {e}", path.display()))
                })?;
            return on_hardware(&a, &model, &hardware, &controller.limits);
        }
    }
    if a.duration_s.is_some() {
        return Err(CliError::Usage(
            "--duration-s is for hardware: the simulated expert stops at --length-mm".into(),
        ));
    }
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
    .map_err(|e| CliError::Usage(e.to_string()))?;
    control::lfd::demo::write_dir(&a.out, &demos)
        .map_err(|e| CliError::Failed(anyhow::anyhow!("writing {}: {e}", a.out.display())))?;
    // write_dir's names.
    let files: Vec<String> = (1..=demos.len())
        .map(|i| a.out.join(format!("demo_{i:02}.csv")).display().to_string())
        .collect();
    print_json(&json!({
        "backend": "simulator",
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

/// One demonstration on the `[hardware]` arm and sensor, written as the next free `demo_NN.csv`.
fn on_hardware(
    a: &DemonstrateArgs,
    model: &RobotModel,
    hardware: &control::hw::config::HardwareConfig,
    limits: &control::controller::LimitsConfig,
) -> Result<(), CliError> {
    let duration = a.duration_s.ok_or_else(|| {
        CliError::Usage("--duration-s: how long to record on the hardware".into())
    })?;
    if !(duration > 0.0 && duration <= 600.0) {
        return Err(CliError::Usage(format!(
            "--duration-s: {duration} is outside (0, 600]"
        )));
    }
    let hw = hardware
        .open(limits)
        .map_err(|e| CliError::Failed(anyhow::anyhow!("opening the [hardware] backend: {e}")))?
        .ok_or_else(|| CliError::Failed(anyhow::anyhow!("[hardware] is the simulator")))?;
    eprintln!("spinesweep: zeroing the sensor: keep the probe in the air and the arm untouched");
    let demo = demonstrate::record_with_hardware(model, hw, duration, 0.05)
        .map_err(|e| CliError::Failed(anyhow::anyhow!(e)))?;
    std::fs::create_dir_all(&a.out)
        .map_err(|e| CliError::Failed(anyhow::anyhow!("creating {}: {e}", a.out.display())))?;
    let path = (1..1000)
        .map(|i| a.out.join(format!("demo_{i:02}.csv")))
        .find(|p| !p.exists())
        .ok_or_else(|| CliError::Failed(anyhow::anyhow!("{} is full", a.out.display())))?;
    std::fs::write(&path, demo.to_csv())
        .map_err(|e| CliError::Failed(anyhow::anyhow!("writing {}: {e}", path.display())))?;
    let forces: Vec<f64> = demo
        .force
        .as_ref()
        .map(|f| f.iter().map(|v| v.norm()).collect())
        .unwrap_or_default();
    let mean = forces.iter().sum::<f64>() / forces.len().max(1) as f64;
    let std = (forces.iter().map(|f| (f - mean).powi(2)).sum::<f64>() / forces.len().max(1) as f64)
        .sqrt();
    print_json(&json!({
        "backend": "drivers",
        "demos": 1,
        "files": [path.display().to_string()],
        "samples": [demo.len()],
        "duration_s": [demo.t.last().copied().unwrap_or(0.0)],
        "force_mean_n": [mean],
        "force_std_n": [std],
        "lateral_max_mm": [serde_json::Value::Null],
    }))
}
