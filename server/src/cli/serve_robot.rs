//! The robot `spinesweep serve` drives.
use spinesweep_server::config::ServerConfig;
use spinesweep_server::robot::{Offline, Robot};
use std::path::Path;
use std::sync::Arc;

/// Starts the control thread of the configuration.
pub fn start(_cfg: &ServerConfig, _config_path: &Path) -> Result<Arc<dyn Robot>, String> {
    tracing::warn!("no control thread yet: scans cannot start");
    Ok(Arc::new(Offline))
}
