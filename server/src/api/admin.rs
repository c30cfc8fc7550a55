//! Accounts, API keys and the audit trail (admin only).
use super::{Json, Page, Paging, Path, Query};
use crate::audit::{self, AuditEntry};
use crate::auth::{self, Admin, Role};
use crate::error::{ApiError, ApiResult};
use crate::AppState;
use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::{delete, get};
use axum::Router;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/users", get(list_users).post(create_user))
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

#[derive(Debug, Serialize, sqlx::FromRow, ToSchema)]
pub struct UserRow {
    pub id: i64,
    pub name: String,
    pub role: String,
    pub created_at: String,
}

#[derive(Debug, Deserialize, ToSchema)]
pub struct NewApiKey {
    pub name: String,
}

/// A new key: `key` is shown this once and stored only hashed.
#[derive(Debug, Serialize, ToSchema)]
pub struct CreatedApiKey {
    pub id: i64,
    pub name: String,
    pub key: String,
}

#[derive(Debug, Serialize, sqlx::FromRow, ToSchema)]
pub struct ApiKeyRow {
    pub id: i64,
    pub name: String,
    pub created_at: String,
    pub revoked_at: Option<String>,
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
    let row = sqlx::query_as("SELECT id, name, role, created_at FROM users WHERE id = ?")
        .bind(id)
        .fetch_one(&state.db)
        .await?;
    Ok((StatusCode::CREATED, Json(row)))
}

/// Lists the accounts.
#[utoipa::path(get, path = "/api/v1/users", tag = "admin",
    responses((status = 200, body = Vec<UserRow>), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody)))]
pub async fn list_users(State(state): State<AppState>, _: Admin) -> ApiResult<Json<Vec<UserRow>>> {
    let rows = sqlx::query_as("SELECT id, name, role, created_at FROM users ORDER BY id")
        .fetch_all(&state.db)
        .await?;
    Ok(Json(rows))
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
    let (id, key) = auth::create_api_key(&state.db, &req.name).await?;
    audit::record(
        &state.db,
        &admin.actor(),
        "create",
        "api_key",
        Some(id),
        Some(serde_json::json!({"name": req.name})),
    )
    .await?;
    Ok((
        StatusCode::CREATED,
        Json(CreatedApiKey {
            id,
            name: req.name,
            key,
        }),
    ))
}

/// Lists the API keys (never the keys themselves).
#[utoipa::path(get, path = "/api/v1/api-keys", tag = "admin",
    responses((status = 200, body = Vec<ApiKeyRow>), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody)))]
pub async fn list_keys(State(state): State<AppState>, _: Admin) -> ApiResult<Json<Vec<ApiKeyRow>>> {
    let rows = sqlx::query_as("SELECT id, name, created_at, revoked_at FROM api_keys ORDER BY id")
        .fetch_all(&state.db)
        .await?;
    Ok(Json(rows))
}

/// Revokes an API key.
#[utoipa::path(delete, path = "/api/v1/api-keys/{id}", tag = "admin",
    params(("id" = i64, Path)),
    responses((status = 204), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody)))]
pub async fn revoke_key(
    State(state): State<AppState>,
    admin: Admin,
    Path(id): Path<i64>,
) -> ApiResult<StatusCode> {
    let r = sqlx::query(
        "UPDATE api_keys SET revoked_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')
         WHERE id = ? AND revoked_at IS NULL",
    )
    .bind(id)
    .execute(&state.db)
    .await?;
    if r.rows_affected() == 0 {
        return Err(ApiError::NotFound("API key"));
    }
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
