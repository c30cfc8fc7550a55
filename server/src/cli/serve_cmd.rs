//! `spinesweep serve`: the scanning server (HTTP API, console, live streams, records) in front of
//! the real-time control thread.
use super::CliError;
use anyhow::Context;
use spinesweep_server::config::ServerConfig;
use spinesweep_server::logging::LogFormat;
use spinesweep_server::{app, data_lock, db, pump, shutdown, AppState};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// Configuration file (its `[server]` table; other tables configure the controller).
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Listen here instead of `server.bind` (`host:port`; port 0 picks a free one).
    #[arg(long)]
    bind: Option<String>,
}

pub fn run(a: ServeArgs) -> Result<(), CliError> {
    let path = super::resolve_config_path(&a.config);
    let mut cfg =
        ServerConfig::load(&path).map_err(|e| CliError::Usage(format!("--config {e}")))?;
    if let Some(b) = a.bind {
        cfg.bind = b;
        cfg.validate()
            .map_err(|e| CliError::Usage(format!("--bind: {e}")))?;
    }
    let format = LogFormat::resolve(&cfg.log_format).map_err(CliError::Usage)?;
    // One server per data directory, before anything reads or writes there (the database above
    // all): a second one exits here, naming the first.
    std::fs::create_dir_all(&cfg.data_dir)
        .with_context(|| format!("creating {}", cfg.data_dir.display()))?;
    let lock = data_lock::acquire(&cfg.data_dir).map_err(|e| match e {
        data_lock::LockError::Held { .. } => CliError::Usage(e.to_string()),
        other => CliError::Failed(other.into()),
    })?;
    // The certificate and key are read before anything starts: a wrong path is a usage error.
    let tls = match &cfg.tls {
        Some(files) => Some(std::sync::Arc::new(
            spinesweep_server::tls::server_config(files)
                .map_err(|e| CliError::Usage(format!("--config [server.tls]: {e}")))?,
        )),
        None => None,
    };
    spinesweep_server::logging::init(format);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let served = rt.block_on(serve(cfg, path, format, tls));
    drop(lock);
    served.map_err(CliError::Failed)
}

/// A line for the operator on stderr: plain text, or with JSON logs a log event (so that every
/// stderr line is one JSON object for a log shipper).
fn say(format: LogFormat, msg: &str) {
    match format {
        LogFormat::Human => eprintln!("spinesweep: {msg}"),
        LogFormat::Json => tracing::info!(target: "spinesweep", "{msg}"),
    }
}

async fn serve(
    cfg: ServerConfig,
    config_path: PathBuf,
    format: LogFormat,
    tls: Option<std::sync::Arc<rustls::ServerConfig>>,
) -> anyhow::Result<()> {
    // The data directory holds patient records: never let it be committed by accident.
    let ignore = cfg.data_dir.join(".gitignore");
    if !ignore.exists() {
        std::fs::write(&ignore, "*\n").with_context(|| format!("writing {}", ignore.display()))?;
    }
    let pool = db::open(&cfg.database)
        .await
        .with_context(|| format!("opening {}", cfg.database.display()))?;
    let interrupted = db::interrupt_running_scans(&pool).await?;
    for id in &interrupted {
        tracing::warn!(
            scan = id,
            "scan was running when the server stopped: marked interrupted"
        );
    }
    for id in db::interrupt_recording_demonstrations(&pool).await? {
        tracing::warn!(
            demonstration = id,
            "demonstration was being recorded when the server stopped: marked interrupted"
        );
    }
    // The URDF and the phantom the control thread loads, for the console's 3D view.
    let scene = spinesweep_server::scene::Scene::load(&cfg)
        .map_err(anyhow::Error::msg)
        .context("loading the robot description and the phantom")?;
    let config_text = std::fs::read_to_string(&config_path)
        .with_context(|| format!("reading {}", config_path.display()))?;
    // How long the shutdown waits for a stopped scan's safe state: its duration and a second.
    let (controller, _) = spinesweep_server::robot::service::control_config(&config_text)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{}: [controller]", config_path.display()))?;
    let shutdown_bound =
        shutdown::safe_state_duration(&controller.safe) + std::time::Duration::from_secs(1);
    let robot = super::serve_robot::start(&cfg, &config_path).map_err(anyhow::Error::msg)?;
    let mut state = AppState::new(pool.clone(), cfg.clone(), robot);
    state.scene = Some(std::sync::Arc::new(scene));
    let sessions = state.sessions.load(&pool).await?;
    tracing::debug!(sessions, "live sessions loaded");
    state.learn = std::sync::Arc::new(
        learning_config(&config_text)
            .map_err(anyhow::Error::msg)
            .with_context(|| format!("{}: [learning]", config_path.display()))?,
    );
    state.pacs = start_pacs(&cfg, &config_path, &config_text, &pool)?;
    state.results =
        spinesweep_server::results::Results::start(&cfg, &config_text, pool, state.pacs.clone())
            .await
            .map_err(anyhow::Error::msg)
            .context("starting the reconstruction")?;
    let listener = tokio::net::TcpListener::bind(&cfg.bind)
        .await
        .with_context(|| format!("binding {}", cfg.bind))?;
    let addr = listener.local_addr()?;
    let scheme = if tls.is_some() { "https" } else { "http" };
    if let Some(token) = state
        .issue_setup_token()
        .await
        .map_err(|e| anyhow::anyhow!("{e:?}"))?
    {
        say(
            format,
            &format!(
                "no account exists; create the admin account at {scheme}://{addr}/setup?token={token}"
            ),
        );
        say(format, &format!("(or POST /api/v1/setup with {{\"token\": \"{token}\", \"name\": ..., \"password\": ...}}; the link works once)"));
    }
    let pump = pump::spawn_pump(state.clone());
    let sealer = tokio::spawn(seal_audit(state.db.clone()));
    let revocations = tokio::spawn(watch_revocations(state.clone()));
    let db = state.db.clone();
    tracing::info!(%addr, data = %cfg.data_dir.display(), "listening");
    say(format, &format!("listening on {scheme}://{addr}"));
    let stopping = state.clone();
    // The robot first, while the server still answers (the live streams show the back-off; no
    // scan starts any more); then the server stops taking requests.
    let stop_robot_then_serving = async move {
        let signal = shutdown_signal().await;
        tracing::info!("{signal}: stopping the robot before the server exits");
        let stop = shutdown::safe_stop(&stopping, shutdown_bound).await;
        if stop.ended {
            tracing::info!(stopped = ?stop.stopped, waited_s = stop.waited.as_secs_f64(), "the robot is in its safe state");
        } else {
            tracing::error!(stopped = ?stop.stopped, waited_s = stop.waited.as_secs_f64(),
                "the stopped task's end was not recorded within the safe state's duration and 1 s");
        }
    };
    let service = app(state).into_make_service_with_connect_info::<std::net::SocketAddr>();
    match tls {
        None => axum::serve(listener, service)
            .with_graceful_shutdown(stop_robot_then_serving)
            .await
            .context("serving")?,
        Some(tls) => {
            let handle = axum_server::Handle::new();
            let on_signal = handle.clone();
            tokio::spawn(async move {
                stop_robot_then_serving.await;
                on_signal.graceful_shutdown(Some(std::time::Duration::from_secs(5)));
            });
            let config = axum_server::tls_rustls::RustlsConfig::from_config(tls);
            axum_server::from_tcp_rustls(listener.into_std()?, config)?
                .handle(handle)
                .serve(service)
                .await
                .context("serving over TLS")?
        }
    }
    pump.abort();
    sealer.abort();
    revocations.abort();
    let _ = spinesweep_server::audit::seal(&db).await;
    Ok(())
}

/// Chains new audit rows every 250 ms (`audit::seal`).
async fn seal_audit(db: sqlx::SqlitePool) {
    loop {
        if let Err(e) = spinesweep_server::audit::seal(&db).await {
            tracing::error!(error = %e, "sealing the audit trail");
        }
        tokio::time::sleep(std::time::Duration::from_millis(250)).await;
    }
}

/// Ends the sessions and API keys' sockets that another process (`spinesweep user`, `spinesweep
/// apikey`) revoked, every `sessions::REVOCATION_POLL`.
async fn watch_revocations(state: AppState) {
    use spinesweep_server::sessions::REVOCATION_POLL;
    loop {
        tokio::time::sleep(REVOCATION_POLL).await;
        if let Err(e) = state.sessions.drop_revoked(&state.db).await {
            tracing::warn!(error = %e, "looking for revoked sessions and API keys");
        }
    }
}

/// The PACS queue of the `[pacs]` table and its thread (a disabled queue without the table).
fn start_pacs(
    cfg: &ServerConfig,
    config_path: &std::path::Path,
    config_text: &str,
    pool: &sqlx::SqlitePool,
) -> anyhow::Result<spinesweep_server::pacs::queue::PacsQueue> {
    use spinesweep_server::pacs::{config::PacsConfig, queue::PacsQueue, worker};
    let base = config_path.parent().unwrap_or(std::path::Path::new("."));
    let Some(pacs) = PacsConfig::from_config_file_str(config_text, base)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("{}", config_path.display()))?
    else {
        return Ok(PacsQueue::disabled());
    };
    let (queue, wake) = PacsQueue::new(pacs);
    worker::spawn(&queue, wake, pool.clone(), cfg.data_dir.clone())
        .map_err(anyhow::Error::msg)
        .context("starting the PACS sending")?;
    Ok(queue)
}

/// The `[learning]` table (`min_demos`, `[learning.em]`, `[learning.dtw]`, `[learning.schedule]`,
/// as `spinesweep learn --config` reads them), read strictly; the defaults without one.
fn learning_config(config_text: &str) -> Result<control::lfd::LearnConfig, String> {
    #[derive(serde::Deserialize)]
    struct Tables {
        learning: Option<toml::Value>,
    }
    let t: Tables = toml::from_str(config_text).map_err(|e| e.message().to_string())?;
    match t.learning {
        None => Ok(Default::default()),
        Some(v) => v
            .try_into()
            .map_err(|e: toml::de::Error| e.message().to_string()),
    }
}

/// Waits for SIGINT or SIGTERM; which one came.
async fn shutdown_signal() -> &'static str {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => "SIGINT", _ = term => "SIGTERM" }
}

/// Opens the configured database from a command-line tool (user, apikey).
pub(crate) fn open_db(
    config: &std::path::Path,
) -> Result<(tokio::runtime::Runtime, sqlx::SqlitePool), CliError> {
    let path = super::resolve_config_path(config);
    let cfg = ServerConfig::load(&path).map_err(|e| CliError::Usage(format!("--config {e}")))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    let pool = rt
        .block_on(db::open(&cfg.database))
        .with_context(|| format!("opening {}", cfg.database.display()))?;
    Ok((rt, pool))
}
