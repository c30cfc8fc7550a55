//! `spinesweep export`: a scan's records in the formats other tools open.
//!
//! `export dicom --scan ID --out DIR` writes a scan's coronal image as a DICOM file, from the
//! records of the configured server (the same object `GET /api/v1/scans/{id}/coronal.dcm` sends).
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
use spinesweep_server::error::ApiError;
use spinesweep_server::recording;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ExportArgs {
    #[command(subcommand)]
    what: ExportWhat,
}

#[derive(Debug, clap::Subcommand)]
enum ExportWhat {
    /// The coronal image of a scan as a DICOM Secondary Capture object.
    Dicom(DicomArgs),
    /// A scan's MCAP recording (joint states, probe pose, force, setpoint, guidance, frames).
    Mcap(McapArgs),
}

#[derive(Debug, clap::Args)]
pub struct DicomArgs {
    /// The scan's id.
    #[arg(long)]
    scan: i64,
    /// Directory to write `scan-{ID}-coronal.dcm` into (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Configuration file (its `[server]` table says where the database and the data are).
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Print one JSON object `{"files": [...]}`.
    #[arg(long)]
    json: bool,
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
        ExportWhat::Dicom(d) => run_dicom(d),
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

fn run_dicom(a: DicomArgs) -> Result<(), CliError> {
    if a.scan < 1 {
        return Err(CliError::Usage(format!(
            "--scan: {} is not a scan id",
            a.scan
        )));
    }
    let path = super::resolve_config_path(&a.config);
    let cfg = ServerConfig::load(&path).map_err(|e| CliError::Usage(format!("--config {e}")))?;
    if !cfg.database.exists() {
        return Err(CliError::Usage(format!(
            "--config: no database at {}",
            cfg.database.display()
        )));
    }
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let dcm = rt.block_on(async {
        let pool = spinesweep_server::db::open(&cfg.database)
            .await
            .with_context(|| format!("opening {}", cfg.database.display()))?;
        let dcm = spinesweep_server::api::results::coronal_for_scan(&pool, &cfg.data_dir, a.scan)
            .await
            .map_err(|e| match e {
                ApiError::NotFound(what) => {
                    CliError::Usage(format!("--scan {}: {what} not found", a.scan))
                }
                ApiError::Conflict(why) => CliError::Usage(format!("--scan {}: {why}", a.scan)),
                other => CliError::Failed(anyhow::anyhow!("{other:?}")),
            })?;
        audit::record(
            &pool,
            &Actor::cli(),
            "export",
            "scan",
            Some(a.scan),
            Some(serde_json::json!({"what": "coronal.dcm", "sop_instance_uid": dcm.sop_uid})),
        )
        .await
        .map_err(|e| CliError::Failed(anyhow::anyhow!("{e:?}")))?;
        Ok::<_, CliError>(dcm)
    })?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let file = a.out.join(&dcm.file_name);
    std::fs::write(&file, &dcm.bytes).with_context(|| format!("writing {}", file.display()))?;
    if a.json {
        print_json(&serde_json::json!({"files": [file.display().to_string()]}))
    } else {
        println!("{}", file.display());
        Ok(())
    }
}
