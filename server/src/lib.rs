//! The spinesweep scanning server: the HTTP API, the records and the live streams in front of the
//! real-time control thread.
//!
//! [`app`] builds the whole router from an [`AppState`]; `spinesweep serve` binds it, and the tests
//! call it with `oneshot` on a fresh database.
pub mod abort;
pub mod accounts;
pub mod api;
pub mod audit;
pub mod auth;
pub mod clock;
pub mod config;
pub mod data_lock;
pub mod db;
pub mod dicom;
pub mod error;
pub mod identity;
pub mod live;
pub mod logging;
pub mod login_limit;
pub mod metrics;
pub mod openapi;
pub mod pacs;
pub mod passwords;
pub mod progression;
pub mod pump;
pub mod recording;
pub mod report;
pub mod results;
pub mod robot;
pub mod scene;
pub mod security;
pub mod sessions;
pub mod shutdown;
pub mod tls;

use axum::routing::get;
use axum::Router;
use config::ServerConfig;
use robot::Robot;
use sqlx::SqlitePool;
use std::sync::{Arc, Mutex};

/// How long the first-run setup link works after the server printed it.
pub const SETUP_TOKEN_LIFETIME: std::time::Duration = std::time::Duration::from_secs(24 * 3600);

/// What every handler shares.
#[derive(Clone)]
pub struct AppState {
    pub db: SqlitePool,
    pub cfg: Arc<ServerConfig>,
    pub robot: Arc<dyn Robot>,
    pub live: live::LiveHub,
    pub metrics: Arc<metrics::Metrics>,
    /// SHA-256 of the one-time setup token and when it was issued, while no account exists.
    setup_token_hash: Arc<Mutex<Option<(String, std::time::Instant)>>>,
    /// How long the setup link works ([`SETUP_TOKEN_LIFETIME`]).
    pub setup_token_lifetime: std::time::Duration,
    /// Held while a scan or a demonstration is started and while an end reported by the control
    /// thread is recorded, so that the two never interleave. An abort never takes it.
    pub scan_control: Arc<tokio::sync::Mutex<()>>,
    /// Hands aborts to the control thread first, on a thread of its own.
    pub abort_lane: abort::AbortLane,
    /// What runs on the control thread as this process started it.
    pub activity: Arc<abort::Activity>,
    /// The live sessions, in memory.
    pub sessions: Arc<sessions::SessionCache>,
    /// argon2 on its own bounded pool.
    pub passwords: passwords::PasswordPool,
    /// Failed logins per account and per client address.
    pub login_limits: Arc<login_limit::LoginLimits>,
    /// The scans' reconstruction (disabled unless `serve` starts it).
    pub results: results::Results,
    /// How impedance profiles are learned (the `[learning]` table of the configuration file).
    pub learn: Arc<control::lfd::LearnConfig>,
    /// The robot description and the phantom the console's 3D view draws (`serve` loads them at
    /// start; `None`: those routes answer 503).
    pub scene: Option<Arc<scene::Scene>>,
    /// The PACS send queue (disabled unless `serve` finds a `[pacs]` table).
    pub pacs: pacs::queue::PacsQueue,
    /// The Content-Security-Policy of every response ([`security::content_security_policy`]).
    pub csp: Arc<str>,
}

impl AppState {
    /// The state of a server on `robot`. It starts the abort lane's and the password pool's
    /// threads: a machine that cannot start three threads cannot serve, and this panics.
    pub fn new(db: SqlitePool, cfg: ServerConfig, robot: Arc<dyn Robot>) -> Self {
        let timeout = std::time::Duration::from_millis(cfg.command_timeout_ms);
        #[allow(clippy::expect_used)]
        let (abort_lane, passwords) = (
            abort::AbortLane::start(
                robot.clone(),
                timeout,
                (cfg.rt_priority > 0).then_some(cfg.rt_priority),
            )
            .expect("starting the abort thread"),
            passwords::PasswordPool::server().expect("starting the password hashing threads"),
        );
        AppState {
            csp: security::content_security_policy(&cfg.web_dir).into(),
            metrics: Arc::new(metrics::Metrics::new(cfg.control_period_s())),
            db,
            cfg: Arc::new(cfg),
            robot,
            live: live::LiveHub::new(256),
            setup_token_hash: Arc::new(Mutex::new(None)),
            setup_token_lifetime: SETUP_TOKEN_LIFETIME,
            scan_control: Arc::new(tokio::sync::Mutex::new(())),
            abort_lane,
            activity: Arc::new(abort::Activity::default()),
            sessions: Arc::new(sessions::SessionCache::new()),
            passwords,
            login_limits: Arc::new(login_limit::LoginLimits::default()),
            results: results::Results::disabled(),
            learn: Arc::new(control::lfd::LearnConfig::default()),
            scene: None,
            pacs: pacs::queue::PacsQueue::disabled(),
        }
    }

    /// When no account exists, makes a new one-time setup token and returns it (only its hash is
    /// kept); `None` once an account exists.
    pub async fn issue_setup_token(&self) -> Result<Option<String>, error::ApiError> {
        let users: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM users")
            .fetch_one(&self.db)
            .await?;
        if users > 0 {
            return Ok(None);
        }
        let token = auth::random_token()?;
        let mut slot = self
            .setup_token_hash
            .lock()
            .map_err(|_| error::ApiError::internal("setup token lock poisoned"))?;
        *slot = Some((auth::token_hash(&token), std::time::Instant::now()));
        Ok(Some(token))
    }

    /// Whether the setup link still works: issued less than [`AppState::setup_token_lifetime`]
    /// ago, and no admin exists (one made with `spinesweep user add` by another process
    /// included). A dead token is forgotten.
    async fn setup_token_alive(&self) -> Result<bool, error::ApiError> {
        let issued = match self.setup_token_hash.lock() {
            Ok(slot) => slot.as_ref().map(|(_, at)| *at),
            Err(_) => return Err(error::ApiError::internal("setup token lock poisoned")),
        };
        let Some(issued) = issued else {
            return Ok(false);
        };
        let admins: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM users WHERE role = 'admin'")
            .fetch_one(&self.db)
            .await?;
        let alive = admins == 0 && issued.elapsed() < self.setup_token_lifetime;
        if !alive {
            if let Ok(mut slot) = self.setup_token_hash.lock() {
                *slot = None;
            }
        }
        Ok(alive)
    }

    /// Takes the setup token if `token` is it and it is alive (it can be used once).
    async fn take_setup_token(&self, token: &str) -> Result<bool, error::ApiError> {
        if !self.setup_token_alive().await? {
            return Ok(false);
        }
        let mut slot = self
            .setup_token_hash
            .lock()
            .map_err(|_| error::ApiError::internal("setup token lock poisoned"))?;
        let matches =
            slot.as_ref().map(|(h, _)| h.as_str()) == Some(auth::token_hash(token).as_str());
        if matches {
            *slot = None;
        }
        Ok(matches)
    }

    async fn setup_pending(&self) -> bool {
        self.setup_token_alive().await.unwrap_or(false)
    }
}

/// The whole HTTP surface: `/healthz`, `/metrics`, `/api/openapi.json`, `/api/v1/...` and the
/// console's own static files at `/` ([`security::is_console_asset`]); every request timed by
/// route ([`metrics::track_http`]), checked and given the security headers ([`security::layer`])
/// and logged with its request id ([`logging::layer`]).
pub fn app(state: AppState) -> Router {
    let web = tower_http::services::ServeDir::new(&state.cfg.web_dir)
        .append_index_html_on_directories(true);
    let console = tower::service_fn(move |req: axum::extract::Request| {
        let web = web.clone();
        async move {
            use axum::response::IntoResponse;
            use tower::ServiceExt;
            if !security::is_console_asset(req.uri().path()) {
                return Ok::<_, std::convert::Infallible>(
                    (axum::http::StatusCode::NOT_FOUND, "not found").into_response(),
                );
            }
            Ok(web.oneshot(req).await.map_or_else(
                |e| (axum::http::StatusCode::INTERNAL_SERVER_ERROR, e.to_string()).into_response(),
                |r| r.into_response(),
            ))
        }
    });
    let routes = Router::new()
        .route("/healthz", get(healthz))
        .route("/metrics", get(metrics::metrics))
        .route("/api/openapi.json", get(openapi::openapi_json))
        .nest("/api/v1", api::router())
        .fallback_service(console)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            security::layer,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.metrics.clone(),
            metrics::track_http,
        ));
    logging::layer(routes).with_state(state)
}

/// Liveness: the process answers and the database responds.
#[utoipa::path(get, path = "/healthz", tag = "meta",
    responses((status = 200, description = "alive", body = serde_json::Value)))]
pub async fn healthz(
    axum::extract::State(state): axum::extract::State<AppState>,
) -> Result<axum::Json<serde_json::Value>, error::ApiError> {
    let one: i64 = sqlx::query_scalar("SELECT 1").fetch_one(&state.db).await?;
    Ok(axum::Json(
        serde_json::json!({"status": "ok", "db": one == 1}),
    ))
}
