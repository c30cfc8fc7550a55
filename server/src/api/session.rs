//! First-run setup, login and logout, and changing one's own password.
use super::Json;
use crate::accounts;
use crate::audit::{self, Actor};
use crate::auth::{self, Caller, ClientAddr, Operator, Role, User, SESSION_COOKIE};
use crate::error::{ApiError, ApiResult};
use crate::AppState;
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, put};
use axum::Router;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/setup", get(setup_status).post(setup))
        .route("/session", get(me).post(login).delete(logout))
        .route("/session/password", put(change_password))
}

#[derive(Debug, Deserialize, ToSchema)]
pub struct PasswordChange {
    pub current_password: String,
    /// At least 10 characters.
    pub password: String,
}

/// Changes the caller's own password. Every session of the account ends (its sockets close) and
/// this one is replaced by a new session cookie. Audited.
#[utoipa::path(put, path = "/api/v1/session/password", tag = "session", request_body = PasswordChange,
    responses((status = 200, body = User), (status = 401, body = crate::error::ErrorBody),
        (status = 403, description = "the current password is wrong, or an API key", body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody)))]
pub async fn change_password(
    State(state): State<AppState>,
    Operator(user): Operator,
    Json(req): Json<PasswordChange>,
) -> ApiResult<Response> {
    if auth::check_password(&req.password).is_err() {
        return Err(ApiError::field("password", "at least 10 characters"));
    }
    let phc: String = sqlx::query_scalar("SELECT password_hash FROM users WHERE id = ?")
        .bind(user.id)
        .fetch_one(&state.db)
        .await?;
    let ok = state
        .passwords
        .place()?
        .verify(req.current_password.clone(), Some(phc))
        .await?;
    if !ok {
        return Err(ApiError::Forbidden("the current password is wrong".into()));
    }
    let ended = accounts::set_password(&state.db, &state.passwords, user.id, &req.password).await?;
    state.sessions.end_user(user.id);
    audit::record(
        &state.db,
        &Caller::User(user.clone()).actor(),
        "change_password",
        "user",
        Some(user.id),
        Some(serde_json::json!({"sessions_ended": ended})),
    )
    .await?;
    let cookie = new_session(&state, &user).await?;
    Ok((cookie, Json(user)).into_response())
}

/// How long a refused login (429, 503) is held before it is answered.
pub const REFUSAL_HOLD: std::time::Duration = std::time::Duration::from_secs(1);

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
    let id = auth::create_user(
        &state.db,
        &state.passwords,
        &req.name,
        Role::Admin,
        &req.password,
    )
    .await?;
    let user = User {
        id,
        name: req.name,
        role: Role::Admin,
    };
    let actor = Caller::User(user.clone()).actor();
    audit::record(&state.db, &actor, "setup", "user", Some(id), None).await?;
    let cookie = new_session(&state, &user).await?;
    Ok((StatusCode::CREATED, cookie, Json(user)).into_response())
}

/// Logs in; the session is an HttpOnly, SameSite=Strict cookie. Failed logins are limited per
/// account and per client address (429 with `Retry-After`, see [`crate::login_limit`]); a burst
/// beyond the password pool's queue is 503 with `Retry-After`. Both refusals are answered after
/// [`REFUSAL_HOLD`].
#[utoipa::path(post, path = "/api/v1/session", tag = "session", request_body = LoginRequest,
    responses((status = 200, body = User), (status = 401, body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody),
        (status = 429, description = "too many failed logins of this account or from this address", body = crate::error::ErrorBody),
        (status = 503, description = "too many logins at once", body = crate::error::ErrorBody)))]
pub async fn login(
    State(state): State<AppState>,
    ClientAddr(addr): ClientAddr,
    Json(req): Json<LoginRequest>,
) -> ApiResult<Response> {
    // Refused before any query or hash: the limits, then a place in the password pool.
    let place = match state
        .login_limits
        .check(&req.name, addr)
        .and_then(|()| state.passwords.place())
    {
        Ok(place) => place,
        Err(e) => {
            // Held a while: a client that retries at once (as a flood does) is slowed to one try
            // per hold, at the cost of a sleeping task.
            tokio::time::sleep(REFUSAL_HOLD).await;
            return Err(e);
        }
    };
    let row: Option<(i64, String, String, bool)> = sqlx::query_as(
        "SELECT id, role, password_hash, disabled_at IS NOT NULL FROM users WHERE name = ?",
    )
    .bind(&req.name)
    .fetch_optional(&state.db)
    .await?;
    // An unknown name is checked against a stand-in hash, so timing does not tell names.
    let (id, role, phc, disabled) = match row {
        Some((id, role, phc, disabled)) => (id, role, Some(phc), disabled),
        None => (0, String::new(), None, false),
    };
    let ok = place.verify(req.password.clone(), phc).await?;
    let role = Role::parse(&role);
    let (true, Some(role)) = (ok, role) else {
        state.login_limits.failed(&req.name, addr);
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
            addr.map(|a| serde_json::json!({"address": a.to_string()})),
        )
        .await?;
        return Err(ApiError::Unauthorized);
    };
    state.login_limits.succeeded(&req.name);
    if disabled {
        // Told only to whoever knows the password: it says nothing of which names exist.
        audit::record(
            &state.db,
            &Actor {
                kind: "user",
                id: Some(id),
                name: req.name.clone(),
            },
            "login_refused",
            "user",
            Some(id),
            Some(serde_json::json!({"reason": "the account is disabled"})),
        )
        .await?;
        return Err(ApiError::Forbidden(
            "this account is disabled: ask an administrator".into(),
        ));
    }
    let user = User {
        id,
        name: req.name,
        role,
    };
    let cookie = new_session(&state, &user).await?;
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

/// Ends the session.
#[utoipa::path(delete, path = "/api/v1/session", tag = "session",
    responses((status = 204), (status = 401, body = crate::error::ErrorBody)))]
pub async fn logout(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
) -> ApiResult<Response> {
    if let Some(token) = auth::session_cookie(&headers) {
        let hash = auth::token_hash(&token);
        // Its live sockets close now, whatever the database does next.
        state.sessions.end(&hash);
        sqlx::query("DELETE FROM sessions WHERE token_hash = ?")
            .bind(&hash)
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

async fn new_session(state: &AppState, user: &User) -> ApiResult<HeaderMap> {
    let token = auth::random_token()?;
    let hash = auth::token_hash(&token);
    let max_age = (state.cfg.session_hours * 3600.0) as i64;
    let expires_at = auth::now_unix() + max_age;
    // Expired sessions (they no longer authenticate anyone) are purged at every sign-in, so the
    // table holds live sessions only and never grows with old ones.
    sqlx::query("DELETE FROM sessions WHERE expires_at <= ?")
        .bind(auth::now_unix())
        .execute(&state.db)
        .await?;
    sqlx::query("INSERT INTO sessions (token_hash, user_id, expires_at) VALUES (?, ?, ?)")
        .bind(&hash)
        .bind(user.id)
        .bind(expires_at)
        .execute(&state.db)
        .await?;
    state.sessions.insert(&hash, user.clone(), expires_at);
    let cookie =
        format!("{SESSION_COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/; Max-Age={max_age}");
    let mut h = HeaderMap::new();
    h.insert(
        header::SET_COOKIE,
        HeaderValue::from_str(&cookie).map_err(ApiError::internal)?,
    );
    Ok(h)
}
