//! Command-line subcommands.
mod audit_cmd;
mod bench_abort;
mod bench_admittance;
mod bench_client;
mod bench_cmd;
mod demonstrate_cmd;
#[cfg(feature = "emulators")]
mod emulate_cmd;
mod eval_cmd;
mod export_cmd;
mod learn_cmd;
mod model_cmd;
mod reconstruct_cmd;
mod scan_cmd;
mod serve_cmd;
mod serve_robot;
mod sim_cmd;
mod user_cmd;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(
    name = "spinesweep",
    version,
    about = "Robotic ultrasound scanning of the spine with an xArm 6"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Evaluate the rigid-body model of a URDF at one state.
    Model(model_cmd::ModelArgs),
    /// Run an experiment on the embedded simulator.
    Sim(sim_cmd::SimArgs),
    /// Run an autonomous scan of a phantom on the embedded simulator.
    Scan(scan_cmd::ScanArgs),
    /// Record expert demonstrations on the simulator (manual mode, a simulated hand).
    Demonstrate(demonstrate_cmd::DemonstrateArgs),
    /// Learn an impedance profile (GMMs and a gain schedule) from demonstrations.
    Learn(learn_cmd::LearnArgs),
    /// Gaussian mixture regression of a learned profile at given times.
    Gmr(learn_cmd::GmrArgs),
    /// 3D reconstruction, coronal image and curve angles from recorded frames (scan --out).
    Reconstruct(reconstruct_cmd::ReconstructArgs),
    /// Evaluate a component on simulated data with known truth (the spinous-process detector).
    Eval(eval_cmd::EvalArgs),
    /// Virtual devices that speak the real wire protocols (xArm, FT300), for driver tests.
    #[cfg(feature = "emulators")]
    Emulate(emulate_cmd::EmulateArgs),
    /// Run the scanning server: HTTP API, operator console, live streams, records.
    Serve(serve_cmd::ServeArgs),
    /// Manage accounts (`user add --role operator NAME`, `list`, `disable`, `enable`, `passwd`,
    /// `revoke-sessions`; passwords from stdin).
    User(user_cmd::UserArgs),
    /// Manage read-only API keys for tablets (`apikey create --name tablet-1`, `list`, `revoke`).
    Apikey(user_cmd::ApiKeyArgs),
    /// The audit trail's integrity (`audit verify`: the hash chain recomputed).
    Audit(audit_cmd::AuditArgs),
    /// Speed of the server during a scan: control tick with and without WebSocket clients, REST latency.
    Bench(bench_cmd::BenchArgs),
    /// A scan's records in the formats other tools open (`export dicom --scan ID --out DIR`,
    /// `export mcap --scan ID --out FILE`).
    Export(export_cmd::ExportArgs),
}

/// How a subcommand failed: bad input (exit 2) or a failure while running (exit 1).
#[derive(Debug)]
pub enum CliError {
    Usage(String),
    Failed(anyhow::Error),
}

impl From<anyhow::Error> for CliError {
    fn from(e: anyhow::Error) -> Self {
        CliError::Failed(e)
    }
}

pub fn run(cli: Cli) -> Result<(), CliError> {
    match cli.command {
        Command::Model(a) => model_cmd::run(a),
        Command::Sim(a) => sim_cmd::run(a),
        Command::Scan(a) => scan_cmd::run(a),
        Command::Demonstrate(a) => demonstrate_cmd::run(a),
        Command::Learn(a) => learn_cmd::run_learn(a),
        Command::Gmr(a) => learn_cmd::run_gmr(a),
        Command::Reconstruct(a) => reconstruct_cmd::run(a),
        Command::Eval(a) => eval_cmd::run(a),
        #[cfg(feature = "emulators")]
        Command::Emulate(a) => emulate_cmd::run(a),
        Command::Serve(a) => serve_cmd::run(a),
        Command::User(a) => user_cmd::run_user(a),
        Command::Apikey(a) => user_cmd::run_apikey(a),
        Command::Audit(a) => audit_cmd::run(a),
        Command::Bench(a) => bench_cmd::run(a),
        Command::Export(a) => export_cmd::run(a),
    }
}

/// Parses a comma-separated list of numbers, naming the option in the error.
pub fn parse_list(option: &str, text: &str) -> Result<Vec<f64>, CliError> {
    text.split(',')
        .map(|t| {
            let t = t.trim();
            t.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| CliError::Usage(format!("{option}: '{t}' is not a finite number")))
        })
        .collect()
}

/// Prints one JSON object on stdout.
pub fn print_json(value: &serde_json::Value) -> Result<(), CliError> {
    let text = serde_json::to_string(value).map_err(|e| CliError::Failed(e.into()))?;
    println!("{text}");
    Ok(())
}

/// A relative config path is taken from the working directory if it exists there, else from the
/// workspace the binary was built in (so `spinesweep` works from any directory of a checkout).
pub fn resolve_config_path(p: &std::path::Path) -> std::path::PathBuf {
    if p.is_absolute() || p.exists() {
        return p.to_path_buf();
    }
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let candidate = root.join(p);
    if candidate.exists() {
        candidate
    } else {
        p.to_path_buf()
    }
}
