//! `spinesweep export dicom --scan ID --out DIR`: a scan's coronal image as a DICOM file, from the
//! records of the configured server (the same object `GET /api/v1/scans/{id}/coronal.dcm` sends).
use super::{print_json, CliError};
use anyhow::Context;
use spinesweep_server::audit::{self, Actor};
use spinesweep_server::config::ServerConfig;
use spinesweep_server::error::ApiError;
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

pub fn run(a: ExportArgs) -> Result<(), CliError> {
    let ExportWhat::Dicom(a) = a.what;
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
        let dcm = spinesweep_server::dicom::coronal_for_scan(&pool, &cfg.data_dir, a.scan)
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
