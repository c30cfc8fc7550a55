//! Accounts, API keys and the audit trail (admin only); the rules are [`crate::accounts`]'s.
use super::{Json, Page, Paging, Path, Query};
use crate::accounts::{self, ApiKeyRow, UserRow};
use crate::audit::{self, AuditEntry};
use crate::auth::{self, Admin, Role};
use crate::error::{ApiError, ApiResult};
use crate::AppState;
use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::{delete, get, post, put};
use axum::Router;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/users", get(list_users).post(create_user))
        .route("/users/{id}/disable", post(disable_user))
        .route("/users/{id}/enable", post(enable_user))
        .route("/users/{id}/password", put(set_password))
        .route("/users/{id}/sessions", delete(revoke_sessions))
        .route("/api-keys", get(list_keys).post(create_key))
        .route("/api-keys/{id}", delete(revoke_key))
        .route("/audit", get(list_audit))
}

#[derive(Debug, Deserialize, ToSchema)]
pub struct NewUser {
    pub name: String,
    pub role: Role,
    pub password: String,
}

#[derive(Debug, Deserialize, ToSchema)]
pub struct NewPassword {
    /// At least 10 characters.
    pub password: String,
}

#[derive(Debug, Deserialize, ToSchema)]
pub struct NewApiKey {
    pub name: String,
    /// The key may read health data: its DICOM carries the patient's name and birth date.
    #[serde(default)]
    pub phi: bool,
}

/// A new key: `key` is shown this once and stored only hashed.
#[derive(Debug, Serialize, ToSchema)]
pub struct CreatedApiKey {
    pub id: i64,
    pub name: String,
    pub key: String,
    pub phi: bool,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct AuditFilter {
    /// `scan`, `patient`, `user`, `api_key`.
    pub target_kind: Option<String>,
    pub target_id: Option<i64>,
    #[param(minimum = 1)]
    pub page: Option<i64>,
    #[param(minimum = 1, maximum = 200)]
    pub per_page: Option<i64>,
}

/// Creates an account.
#[utoipa::path(post, path = "/api/v1/users", tag = "admin", request_body = NewUser,
    responses((status = 201, body = UserRow), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 409, body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody)))]
pub async fn create_user(
    State(state): State<AppState>,
    admin: Admin,
    Json(req): Json<NewUser>,
) -> ApiResult<(StatusCode, Json<UserRow>)> {
    let id = auth::create_user(
        &state.db,
        &state.passwords,
        &req.name,
        req.role,
        &req.password,
    )
    .await?;
    audit::record(
        &state.db,
        &admin.actor(),
        "create",
        "user",
        Some(id),
        Some(serde_json::json!({"name": req.name, "role": req.role.as_str()})),
    )
    .await?;
    Ok((
        StatusCode::CREATED,
        Json(accounts::user(&state.db, id).await?),
    ))
}

/// Lists the accounts, with whether each is disabled and how many live sessions it has.
#[utoipa::path(get, path = "/api/v1/users", tag = "admin",
    responses((status = 200, body = Vec<UserRow>), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody)))]
pub async fn list_users(State(state): State<AppState>, _: Admin) -> ApiResult<Json<Vec<UserRow>>> {
    Ok(Json(accounts::list_users(&state.db).await?))
}

/// Disables an account: it cannot sign in, and its sessions and live sockets end at once. Not
/// one's own, nor the last enabled admin (409).
#[utoipa::path(post, path = "/api/v1/users/{id}/disable", tag = "admin", params(("id" = i64, Path)),
    responses((status = 200, body = UserRow), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, body = crate::error::ErrorBody)))]
pub async fn disable_user(
    State(state): State<AppState>,
    admin: Admin,
    Path(id): Path<i64>,
) -> ApiResult<Json<UserRow>> {
    if id == admin.0.id {
        return Err(ApiError::Conflict(
            "you cannot disable your own account".into(),
        ));
    }
    let (row, ended) = accounts::set_disabled(&state.db, id, true).await?;
    state.sessions.end_user(id);
    audit::record(
        &state.db,
        &admin.actor(),
        "disable",
        "user",
        Some(id),
        Some(serde_json::json!({"name": row.name, "sessions_ended": ended})),
    )
    .await?;
    Ok(Json(row))
}

/// Enables a disabled account again.
#[utoipa::path(post, path = "/api/v1/users/{id}/enable", tag = "admin", params(("id" = i64, Path)),
    responses((status = 200, body = UserRow), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, body = crate::error::ErrorBody)))]
pub async fn enable_user(
    State(state): State<AppState>,
    admin: Admin,
    Path(id): Path<i64>,
) -> ApiResult<Json<UserRow>> {
    let (row, _) = accounts::set_disabled(&state.db, id, false).await?;
    audit::record(
        &state.db,
        &admin.actor(),
        "enable",
        "user",
        Some(id),
        Some(serde_json::json!({"name": row.name})),
    )
    .await?;
    Ok(Json(row))
}

/// Sets an account's password; every session of the account ends (its sockets close).
#[utoipa::path(put, path = "/api/v1/users/{id}/password", tag = "admin", params(("id" = i64, Path)),
    request_body = NewPassword,
    responses((status = 204), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody)))]
pub async fn set_password(
    State(state): State<AppState>,
    admin: Admin,
    Path(id): Path<i64>,
    Json(req): Json<NewPassword>,
) -> ApiResult<StatusCode> {
    let ended = accounts::set_password(&state.db, &state.passwords, id, &req.password).await?;
    state.sessions.end_user(id);
    audit::record(
        &state.db,
        &admin.actor(),
        "set_password",
        "user",
        Some(id),
        Some(serde_json::json!({"sessions_ended": ended})),
    )
    .await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Ends every session of an account (its sockets close); it may sign in again.
#[utoipa::path(delete, path = "/api/v1/users/{id}/sessions", tag = "admin", params(("id" = i64, Path)),
    responses((status = 204), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody)))]
pub async fn revoke_sessions(
    State(state): State<AppState>,
    admin: Admin,
    Path(id): Path<i64>,
) -> ApiResult<StatusCode> {
    let ended = accounts::revoke_sessions(&state.db, id).await?;
    state.sessions.end_user(id);
    audit::record(
        &state.db,
        &admin.actor(),
        "revoke_sessions",
        "user",
        Some(id),
        Some(serde_json::json!({"sessions_ended": ended})),
    )
    .await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Creates an API key for a tablet (read-only access to scans, frames, results, demonstrations and
/// profiles).
#[utoipa::path(post, path = "/api/v1/api-keys", tag = "admin", request_body = NewApiKey,
    responses((status = 201, body = CreatedApiKey), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 409, body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody)))]
pub async fn create_key(
    State(state): State<AppState>,
    admin: Admin,
    Json(req): Json<NewApiKey>,
) -> ApiResult<(StatusCode, Json<CreatedApiKey>)> {
    let (id, key) = accounts::create_key(&state.db, &req.name, req.phi).await?;
    audit::record(
        &state.db,
        &admin.actor(),
        "create",
        "api_key",
        Some(id),
        Some(serde_json::json!({"name": req.name, "phi": req.phi})),
    )
    .await?;
    Ok((
        StatusCode::CREATED,
        Json(CreatedApiKey {
            id,
            name: req.name,
            key,
            phi: req.phi,
        }),
    ))
}

/// Lists the API keys (never the keys themselves).
#[utoipa::path(get, path = "/api/v1/api-keys", tag = "admin",
    responses((status = 200, body = Vec<ApiKeyRow>), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody)))]
pub async fn list_keys(State(state): State<AppState>, _: Admin) -> ApiResult<Json<Vec<ApiKeyRow>>> {
    Ok(Json(accounts::list_keys(&state.db).await?))
}

/// Revokes an API key: it stops working at once, and its live sockets close.
#[utoipa::path(delete, path = "/api/v1/api-keys/{id}", tag = "admin",
    params(("id" = i64, Path)),
    responses((status = 204), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody)))]
pub async fn revoke_key(
    State(state): State<AppState>,
    admin: Admin,
    Path(id): Path<i64>,
) -> ApiResult<StatusCode> {
    accounts::revoke_key(&state.db, id).await?;
    state.sessions.end_key(id);
    audit::record(
        &state.db,
        &admin.actor(),
        "revoke",
        "api_key",
        Some(id),
        None,
    )
    .await?;
    Ok(StatusCode::NO_CONTENT)
}

/// The audit trail, newest first.
#[utoipa::path(get, path = "/api/v1/audit", tag = "admin", params(AuditFilter),
    responses((status = 200, body = Page<AuditEntry>), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 422, body = crate::error::ErrorBody)))]
pub async fn list_audit(
    State(state): State<AppState>,
    _: Admin,
    Query(q): Query<AuditFilter>,
) -> ApiResult<Json<Page<AuditEntry>>> {
    let (limit, offset, page, per_page) = Paging {
        page: q.page,
        per_page: q.per_page,
    }
    .resolve()?;
    let filter = "WHERE (?1 IS NULL OR target_kind = ?1) AND (?2 IS NULL OR target_id = ?2)";
    let total: i64 = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM audit {filter}"))
        .bind(&q.target_kind)
        .bind(q.target_id)
        .fetch_one(&state.db)
        .await?;
    let items = sqlx::query_as(&format!(
        "SELECT id, at, actor_kind, actor_id, actor_name, action, target_kind, target_id, detail,
             prev_hash, hash
         FROM audit {filter} ORDER BY id DESC LIMIT ?3 OFFSET ?4"
    ))
    .bind(&q.target_kind)
    .bind(q.target_id)
    .bind(limit)
    .bind(offset)
    .fetch_all(&state.db)
    .await?;
    Ok(Json(Page {
        items,
        total,
        page,
        per_page,
    }))
}
