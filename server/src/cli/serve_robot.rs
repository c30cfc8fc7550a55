//! The robot `spinesweep serve` drives: the real-time control thread on the configured backend
//! (the embedded simulator and the configured phantom).
use spinesweep_server::config::ServerConfig;
use spinesweep_server::robot::Robot;
use std::path::Path;
use std::sync::Arc;

/// Starts the control thread of the configuration file.
pub fn start(cfg: &ServerConfig, config_path: &Path) -> Result<Arc<dyn Robot>, String> {
    let text = std::fs::read_to_string(config_path)
        .map_err(|e| format!("{}: {e}", config_path.display()))?;
    let svc = spinesweep_server::robot::service::start(cfg, &text)?;
    tracing::info!(
        phantom = %cfg.phantom.display(),
        speed = %cfg.speed,
        actuation = %cfg.actuation,
        "control thread started on the embedded simulator"
    );
    Ok(Arc::new(svc))
}
