//! `spinesweep audit verify`: recomputes the audit trail's hash chain (see `audit::verify`).
use super::{print_json, CliError};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct AuditArgs {
    #[command(subcommand)]
    what: AuditWhat,
}

#[derive(Debug, clap::Subcommand)]
enum AuditWhat {
    /// Check that no audit row was changed, removed or inserted out of order: exit 1 if one was.
    Verify(VerifyArgs),
}

#[derive(Debug, clap::Args)]
pub struct VerifyArgs {
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Print one JSON object: `rows`, `unsealed_rows`, `ok`, `first_bad_id`, `reason`, `last_hash`.
    #[arg(long)]
    json: bool,
}

pub fn run(a: AuditArgs) -> Result<(), CliError> {
    let AuditWhat::Verify(a) = a.what;
    let (rt, pool) = super::serve_cmd::open_db(&a.config)?;
    let report = rt
        .block_on(spinesweep_server::audit::verify(&pool))
        .map_err(|e| CliError::Failed(e.into()))?;
    if a.json {
        print_json(&serde_json::to_value(&report).map_err(|e| CliError::Failed(e.into()))?)?;
    } else if report.ok {
        println!(
            "audit trail intact: {} rows ({} not sealed yet), last hash {}",
            report.rows,
            report.unsealed_rows,
            report.last_hash.as_deref().unwrap_or("-")
        );
    }
    if report.ok {
        Ok(())
    } else {
        Err(CliError::Failed(anyhow::anyhow!(
            "the audit trail is broken at row {}: {}",
            report.first_bad_id.unwrap_or(0),
            report.reason.as_deref().unwrap_or("")
        )))
    }
}
