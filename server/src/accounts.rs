//! Managing accounts and API keys (issue 23): list, disable and enable an account, set its
//! password, end its sessions; list and revoke API keys. The admin API and `spinesweep user` /
//! `spinesweep apikey` share these, so both keep the same rules: an account is disabled, never
//! deleted (its scans, sign-offs and audit rows name it); the last enabled admin cannot be
//! disabled; disabling an account or changing its password deletes every session it has.
//!
//! These change the database only. In the server the caller then ends the sessions and the API
//! key's sockets held in memory at once ([`crate::sessions::SessionCache`]); a change made by
//! another process (the command line) reaches a running server through
//! [`crate::sessions::SessionCache::drop_revoked`], which `serve` runs every
//! [`crate::sessions::REVOCATION_POLL`].
use crate::auth::{self, Role};
use crate::error::ApiError;
use crate::passwords::PasswordPool;
use serde::Serialize;
use sqlx::SqlitePool;
use utoipa::ToSchema;

/// An account as an admin sees it.
#[derive(Debug, Clone, Serialize, sqlx::FromRow, ToSchema)]
pub struct UserRow {
    pub id: i64,
    pub name: String,
    pub role: String,
    pub created_at: String,
    /// When it was disabled (`null`: it may sign in).
    pub disabled_at: Option<String>,
    /// Its live (unexpired) sessions.
    pub sessions: i64,
}

/// An API key (never the key itself).
#[derive(Debug, Clone, Serialize, sqlx::FromRow, ToSchema)]
pub struct ApiKeyRow {
    pub id: i64,
    pub name: String,
    pub created_at: String,
    pub revoked_at: Option<String>,
    /// Whether its DICOM carries the patient's name and birth date (`--phi`).
    pub phi: bool,
}

const USER_COLUMNS: &str = "SELECT u.id, u.name, u.role, u.created_at, u.disabled_at,
    (SELECT COUNT(*) FROM sessions s WHERE s.user_id = u.id AND s.expires_at > ?) AS sessions
    FROM users u";

pub async fn list_users(db: &SqlitePool) -> Result<Vec<UserRow>, ApiError> {
    Ok(sqlx::query_as(&format!("{USER_COLUMNS} ORDER BY u.id"))
        .bind(auth::now_unix())
        .fetch_all(db)
        .await?)
}

pub async fn user(db: &SqlitePool, id: i64) -> Result<UserRow, ApiError> {
    sqlx::query_as(&format!("{USER_COLUMNS} WHERE u.id = ?"))
        .bind(auth::now_unix())
        .bind(id)
        .fetch_optional(db)
        .await?
        .ok_or(ApiError::NotFound("user"))
}

/// The account named `name` (the command line names accounts).
pub async fn user_named(db: &SqlitePool, name: &str) -> Result<UserRow, ApiError> {
    sqlx::query_as(&format!("{USER_COLUMNS} WHERE u.name = ?"))
        .bind(auth::now_unix())
        .bind(name)
        .fetch_optional(db)
        .await?
        .ok_or(ApiError::NotFound("user"))
}

/// Disables (`true`) or enables an account; disabling deletes its sessions. Returns the account
/// and the sessions deleted. Refused (409) for the last enabled admin, and when nothing changes.
pub async fn set_disabled(
    db: &SqlitePool,
    id: i64,
    disabled: bool,
) -> Result<(UserRow, u64), ApiError> {
    let mut tx = db.begin().await?;
    let row: Option<(String, Option<String>)> =
        sqlx::query_as("SELECT role, disabled_at FROM users WHERE id = ?")
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
    let (role, disabled_at) = row.ok_or(ApiError::NotFound("user"))?;
    if disabled_at.is_some() == disabled {
        return Err(ApiError::Conflict(format!(
            "the account is already {}",
            if disabled { "disabled" } else { "enabled" }
        )));
    }
    if disabled && Role::parse(&role) == Some(Role::Admin) {
        let admins: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM users WHERE role = 'admin' AND disabled_at IS NULL",
        )
        .fetch_one(&mut *tx)
        .await?;
        if admins <= 1 {
            return Err(ApiError::Conflict(
                "the last enabled admin account cannot be disabled".into(),
            ));
        }
    }
    sqlx::query(
        "UPDATE users SET disabled_at = CASE WHEN ? THEN strftime('%Y-%m-%dT%H:%M:%fZ', 'now') END
         WHERE id = ?",
    )
    .bind(disabled)
    .bind(id)
    .execute(&mut *tx)
    .await?;
    let ended = if disabled {
        delete_sessions(&mut tx, id).await?
    } else {
        0
    };
    tx.commit().await?;
    Ok((user(db, id).await?, ended))
}

/// Sets an account's password (the rules of [`auth::check_password`]) and deletes its sessions;
/// returns how many.
pub async fn set_password(
    db: &SqlitePool,
    passwords: &PasswordPool,
    id: i64,
    password: &str,
) -> Result<u64, ApiError> {
    if auth::check_password(password).is_err() {
        return Err(ApiError::field("password", "at least 10 characters"));
    }
    user(db, id).await?;
    let hash = passwords.hash(password.to_string()).await?;
    let mut tx = db.begin().await?;
    sqlx::query("UPDATE users SET password_hash = ? WHERE id = ?")
        .bind(hash)
        .bind(id)
        .execute(&mut *tx)
        .await?;
    let ended = delete_sessions(&mut tx, id).await?;
    tx.commit().await?;
    Ok(ended)
}

/// Deletes every session of an account; returns how many were live.
pub async fn revoke_sessions(db: &SqlitePool, id: i64) -> Result<u64, ApiError> {
    user(db, id).await?;
    let mut tx = db.begin().await?;
    let ended = delete_sessions(&mut tx, id).await?;
    tx.commit().await?;
    Ok(ended)
}

async fn delete_sessions(
    tx: &mut sqlx::Transaction<'_, sqlx::Sqlite>,
    user_id: i64,
) -> Result<u64, ApiError> {
    let live: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM sessions WHERE user_id = ? AND expires_at > ?")
            .bind(user_id)
            .bind(auth::now_unix())
            .fetch_one(&mut **tx)
            .await?;
    sqlx::query("DELETE FROM sessions WHERE user_id = ?")
        .bind(user_id)
        .execute(&mut **tx)
        .await?;
    Ok(live as u64)
}

/// Creates an API key, allowed to read health data when `phi`; returns its id and the key (shown
/// once, stored hashed).
pub async fn create_key(db: &SqlitePool, name: &str, phi: bool) -> Result<(i64, String), ApiError> {
    let (id, key) = auth::create_api_key(db, name).await?;
    if phi {
        sqlx::query("UPDATE api_keys SET phi = 1 WHERE id = ?")
            .bind(id)
            .execute(db)
            .await?;
    }
    Ok((id, key))
}

pub async fn list_keys(db: &SqlitePool) -> Result<Vec<ApiKeyRow>, ApiError> {
    Ok(sqlx::query_as(
        "SELECT id, name, created_at, revoked_at, phi != 0 AS phi FROM api_keys ORDER BY id",
    )
    .fetch_all(db)
    .await?)
}

/// The API key named `name`, or with the id `name` when it is a number.
pub async fn key_named(db: &SqlitePool, name: &str) -> Result<ApiKeyRow, ApiError> {
    sqlx::query_as(
        "SELECT id, name, created_at, revoked_at, phi != 0 AS phi FROM api_keys
         WHERE name = ?1 OR CAST(id AS TEXT) = ?1",
    )
    .bind(name)
    .fetch_optional(db)
    .await?
    .ok_or(ApiError::NotFound("API key"))
}

/// Revokes an API key (404 if there is none live with this id).
pub async fn revoke_key(db: &SqlitePool, id: i64) -> Result<(), ApiError> {
    let r = sqlx::query(
        "UPDATE api_keys SET revoked_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')
         WHERE id = ? AND revoked_at IS NULL",
    )
    .bind(id)
    .execute(db)
    .await?;
    if r.rows_affected() == 0 {
        return Err(ApiError::NotFound("API key"));
    }
    Ok(())
}
