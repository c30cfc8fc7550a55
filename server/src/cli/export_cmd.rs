//! `spinesweep export`: a scan's records in the formats other tools open.
//!
//! `export mcap --scan ID --out FILE` writes the scan's MCAP recording. The server records every
//! scan as it runs (`spinesweep_server::recording`), at the full control rate with the frames, so
//! the export takes that file rather than re-encoding the database's 50 Hz telemetry: it reads the
//! whole file back first (every chunk's CRC, every message), so what it writes is known to open,
//! and copies it. A recording a killed server left unfinished is rebuilt from its complete chunks
//! (`"source": "recovered"`).
use super::{print_json, CliError};
use anyhow::Context;
use spinesweep_server::audit::{self, Actor};
use spinesweep_server::config::ServerConfig;
use spinesweep_server::recording;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    #[command(subcommand)]
    what: ExportWhat,
}

#[derive(Debug, clap::Subcommand)]
enum ExportWhat {
    /// A scan's MCAP recording (joint states, probe pose, force, setpoint, guidance, frames).
    Mcap(McapArgs),
}

#[derive(Debug, clap::Args)]
pub struct McapArgs {
    /// The scan's id.
    #[arg(long)]
    scan: i64,
    /// The file to write.
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

pub fn run(a: ExportArgs) -> Result<(), CliError> {
    match a.what {
        ExportWhat::Mcap(m) => run_mcap(m),
    }
}

fn run_mcap(a: McapArgs) -> Result<(), CliError> {
    if a.out.is_dir() {
        return Err(CliError::Usage(format!(
            "--out {}: is a directory, expected a file name",
            a.out.display()
        )));
    }
    if let Some(parent) = a.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        if !parent.is_dir() {
            return Err(CliError::Usage(format!(
                "--out {}: no directory {}",
                a.out.display(),
                parent.display()
            )));
        }
    }
    let path = super::resolve_config_path(&a.config);
    let cfg = ServerConfig::load(&path).map_err(|e| CliError::Usage(format!("--config {e}")))?;
    let (rt, pool) = super::serve_cmd::open_db(&a.config)?;
    let state: Option<String> = rt
        .block_on(
            sqlx::query_scalar("SELECT state FROM scans WHERE id = ?")
                .bind(a.scan)
                .fetch_optional(&pool),
        )
        .context("reading the scan")?;
    let Some(state) = state else {
        return Err(CliError::Usage(format!("--scan {}: no such scan", a.scan)));
    };
    let dir = recording::scan_dir(&cfg.data_dir, a.scan);
    let finished = dir.join(recording::FILE_NAME);
    let partial = dir.join(recording::PARTIAL_NAME);
    let (contents, source) = if finished.exists() {
        let bytes =
            std::fs::read(&finished).with_context(|| format!("reading {}", finished.display()))?;
        let c = recording::read(&bytes, |_| Ok(()))
            .with_context(|| format!("reading {}", finished.display()))?;
        if !c.complete {
            return Err(CliError::Failed(anyhow::anyhow!(
                "{} is damaged: it ends after {} messages",
                finished.display(),
                c.messages
            )));
        }
        std::fs::write(&a.out, &bytes).with_context(|| format!("writing {}", a.out.display()))?;
        (c, "recorded")
    } else if partial.exists() {
        if state == "running" {
            return Err(CliError::Failed(anyhow::anyhow!(
                "scan {} is running: its recording is complete once it ends",
                a.scan
            )));
        }
        let bytes =
            std::fs::read(&partial).with_context(|| format!("reading {}", partial.display()))?;
        let file = std::fs::File::create(&a.out)
            .with_context(|| format!("writing {}", a.out.display()))?;
        let c = recording::recover(&bytes, std::io::BufWriter::new(file))
            .with_context(|| format!("recovering {}", partial.display()))?;
        (c, "recovered")
    } else {
        return Err(CliError::Failed(anyhow::anyhow!(
            "scan {} ({state}) has no recording in {}",
            a.scan,
            dir.display()
        )));
    };
    let bytes = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
    rt.block_on(audit::record(
        &pool,
        &Actor::cli(),
        "export",
        "scan",
        Some(a.scan),
        Some(serde_json::json!({"what": "recording.mcap", "bytes": bytes, "source": source})),
    ))
    .context("recording the export in the audit trail")?;
    if a.json {
        print_json(&serde_json::json!({
            "file": a.out.display().to_string(),
            "scan": a.scan,
            "source": source,
            "channels": contents.channels,
            "messages": contents.messages,
            "duration_s": contents.duration_s,
            "bytes": bytes,
        }))
    } else {
        println!(
            "wrote {} ({source}): {} messages on {} channels over {:.1} s, {} bytes",
            a.out.display(),
            contents.messages,
            contents.channels.len(),
            contents.duration_s,
            bytes
        );
        Ok(())
    }
}
