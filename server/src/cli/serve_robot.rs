//! The robot `spinesweep serve` drives: the real-time control thread on the configured backend
//! (the embedded simulator and the configured phantom, or the `[hardware]` drivers).
use spinesweep_server::config::ServerConfig;
use spinesweep_server::robot::Robot;
use std::path::Path;
use std::sync::Arc;

/// Starts the control thread of the configuration file.
pub fn start(cfg: &ServerConfig, config_path: &Path) -> Result<Arc<dyn Robot>, String> {
    let text = std::fs::read_to_string(config_path)
        .map_err(|e| format!("{}: {e}", config_path.display()))?;
    let backend = match control::hw::config::HardwareConfig::from_config_file_str(&text) {
        Ok(h) if !h.is_simulated() => "the [hardware] drivers",
        _ => "the embedded simulator",
    };
    let svc = spinesweep_server::robot::service::start(cfg, &text)?;
    tracing::info!(
        phantom = %cfg.phantom.display(),
        speed = %cfg.speed,
        actuation = %cfg.actuation,
        "control thread started on {backend}"
    );
    Ok(Arc::new(svc))
}
