//! First-run setup, login and logout.
use super::Json;
use crate::audit::{self, Actor};
use crate::auth::{self, Caller, Role, User, SESSION_COOKIE};
use crate::error::{ApiError, ApiResult};
use crate::AppState;
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/setup", get(setup_status).post(setup))
        .route("/session", get(me).post(login).delete(logout))
}

#[derive(Debug, Serialize, ToSchema)]
pub struct SetupStatus {
    /// True while no account exists and the one-time setup link is valid.
    pub pending: bool,
}

#[derive(Debug, Deserialize, ToSchema)]
pub struct SetupRequest {
    /// The token of the setup link printed at the first start.
    pub token: String,
    pub name: String,
    pub password: String,
}

#[derive(Debug, Deserialize, ToSchema)]
pub struct LoginRequest {
    pub name: String,
    pub password: String,
}

/// Who is calling.
#[derive(Debug, Serialize, ToSchema)]
pub struct Me {
    /// `user` or `api_key`.
    pub kind: String,
    pub id: i64,
    pub name: String,
    pub role: Option<Role>,
}

/// Whether the first-run setup is pending.
#[utoipa::path(get, path = "/api/v1/setup", tag = "session",
    responses((status = 200, body = SetupStatus)))]
pub async fn setup_status(State(state): State<AppState>) -> Json<SetupStatus> {
    Json(SetupStatus {
        pending: state.setup_pending().await,
    })
}

/// Uses the one-time setup token to create the first (admin) account and logs it in.
#[utoipa::path(post, path = "/api/v1/setup", tag = "session", request_body = SetupRequest,
    responses((status = 201, body = User), (status = 403, body = crate::error::ErrorBody),
        (status = 409, body = crate::error::ErrorBody), (status = 422, body = crate::error::ErrorBody)))]
pub async fn setup(
    State(state): State<AppState>,
    Json(req): Json<SetupRequest>,
) -> ApiResult<Response> {
    if !state.setup_pending().await {
        return Err(ApiError::Conflict(
            "the setup link is no longer valid: an admin account exists, or 24 h have passed"
                .into(),
        ));
    }
    // Validate before using up the token.
    let mut f = crate::error::Fields::default();
    f.check(
        auth::check_name(&req.name).is_ok(),
        "name",
        "1–64 characters: letters, digits, '.', '_' or '-'",
    );
    f.check(
        auth::check_password(&req.password).is_ok(),
        "password",
        "at least 10 characters",
    );
    f.finish()?;
    if !state.take_setup_token(&req.token).await? {
        return Err(ApiError::Forbidden("invalid setup token".into()));
    }
    let id = auth::create_user(&state.db, &req.name, Role::Admin, &req.password).await?;
    let user = User {
        id,
        name: req.name,
        role: Role::Admin,
    };
    let actor = Caller::User(user.clone()).actor();
    audit::record(&state.db, &actor, "setup", "user", Some(id), None).await?;
    let cookie = new_session(&state, id).await?;
    Ok((StatusCode::CREATED, cookie, Json(user)).into_response())
}

/// Logs in; the session is an HttpOnly, SameSite=Strict cookie.
#[utoipa::path(post, path = "/api/v1/session", tag = "session", request_body = LoginRequest,
    responses((status = 200, body = User), (status = 401, body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody)))]
pub async fn login(
    State(state): State<AppState>,
    Json(req): Json<LoginRequest>,
) -> ApiResult<Response> {
    let row: Option<(i64, String, String)> =
        sqlx::query_as("SELECT id, role, password_hash FROM users WHERE name = ?")
            .bind(&req.name)
            .fetch_optional(&state.db)
            .await?;
    // Verify against a throwaway hash when the name is unknown, so timing does not tell names.
    let (id, role, phc) = match row {
        Some(r) => r,
        None => (0, String::new(), dummy_hash()?),
    };
    let pw = req.password.clone();
    let ok = tokio::task::spawn_blocking(move || auth::verify_password(&pw, &phc))
        .await
        .map_err(ApiError::internal)?;
    let role = Role::parse(&role);
    let (true, Some(role)) = (ok, role) else {
        audit::record(
            &state.db,
            &Actor {
                kind: "user",
                id: None,
                name: req.name.clone(),
            },
            "login_failed",
            "user",
            None,
            None,
        )
        .await?;
        return Err(ApiError::Unauthorized);
    };
    let cookie = new_session(&state, id).await?;
    let user = User {
        id,
        name: req.name,
        role,
    };
    audit::record(
        &state.db,
        &Caller::User(user.clone()).actor(),
        "login",
        "user",
        Some(id),
        None,
    )
    .await?;
    Ok((cookie, Json(user)).into_response())
}

/// An argon2id hash of a random secret, verified against for unknown names.
fn dummy_hash() -> ApiResult<String> {
    static DUMMY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    if let Some(h) = DUMMY.get() {
        return Ok(h.clone());
    }
    let h = auth::hash_password(&auth::random_token()?)?;
    Ok(DUMMY.get_or_init(|| h).clone())
}

/// Ends the session.
#[utoipa::path(delete, path = "/api/v1/session", tag = "session",
    responses((status = 204), (status = 401, body = crate::error::ErrorBody)))]
pub async fn logout(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
) -> ApiResult<Response> {
    if let Some(token) = auth::session_cookie(&headers) {
        sqlx::query("DELETE FROM sessions WHERE token_hash = ?")
            .bind(auth::token_hash(&token))
            .execute(&state.db)
            .await?;
    }
    audit::record(
        &state.db,
        &caller.actor(),
        "logout",
        "user",
        caller.actor().id,
        None,
    )
    .await?;
    let clear = format!("{SESSION_COOKIE}=; HttpOnly; SameSite=Strict; Path=/; Max-Age=0");
    let mut h = HeaderMap::new();
    h.insert(
        header::SET_COOKIE,
        HeaderValue::from_str(&clear).map_err(ApiError::internal)?,
    );
    Ok((StatusCode::NO_CONTENT, h).into_response())
}

/// The caller (a person's session or an API key).
#[utoipa::path(get, path = "/api/v1/session", tag = "session",
    responses((status = 200, body = Me), (status = 401, body = crate::error::ErrorBody)))]
pub async fn me(caller: Caller) -> Json<Me> {
    Json(match caller {
        Caller::User(u) => Me {
            kind: "user".into(),
            id: u.id,
            name: u.name,
            role: Some(u.role),
        },
        Caller::ApiKey { id, name } => Me {
            kind: "api_key".into(),
            id,
            name,
            role: None,
        },
    })
}

async fn new_session(state: &AppState, user_id: i64) -> ApiResult<HeaderMap> {
    let token = auth::random_token()?;
    let max_age = (state.cfg.session_hours * 3600.0) as i64;
    // Expired sessions (they no longer authenticate anyone) are purged at every sign-in, so the
    // table holds live sessions only and never grows with old ones.
    sqlx::query("DELETE FROM sessions WHERE expires_at <= ?")
        .bind(auth::now_unix())
        .execute(&state.db)
        .await?;
    sqlx::query("INSERT INTO sessions (token_hash, user_id, expires_at) VALUES (?, ?, ?)")
        .bind(auth::token_hash(&token))
        .bind(user_id)
        .bind(auth::now_unix() + max_age)
        .execute(&state.db)
        .await?;
    let cookie =
        format!("{SESSION_COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/; Max-Age={max_age}");
    let mut h = HeaderMap::new();
    h.insert(
        header::SET_COOKIE,
        HeaderValue::from_str(&cookie).map_err(ApiError::internal)?,
    );
    Ok(h)
}
