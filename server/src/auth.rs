//! Who is calling: session cookies for people, Bearer API keys for tablets, and the role checks.
//!
//! Passwords are argon2id hashes (computed on their own pool, see [`crate::passwords`]). Session
//! tokens, API keys and the setup token are 256-bit random secrets, so the database keeps only their
//! SHA-256 (a slow hash adds nothing to a secret with that much entropy, and lookups stay one
//! indexed query). A session is found in memory first ([`crate::sessions`]); the abort route's
//! [`SessionOperator`] finds it nowhere else.
use crate::audit::Actor;
use crate::error::ApiError;
use crate::identity::hex;
pub use crate::identity::{now_unix, token_hash, Role, User};
use crate::passwords::PasswordPool;
use crate::sessions::Lookup;
use crate::AppState;
use axum::extract::FromRequestParts;
use axum::http::header::{AUTHORIZATION, COOKIE};
use axum::http::request::Parts;

/// Name of the session cookie.
pub const SESSION_COOKIE: &str = "spinesweep_session";

/// An authenticated caller.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Caller {
    User(User),
    ApiKey { id: i64, name: String },
}

impl Caller {
    pub fn actor(&self) -> Actor {
        match self {
            Caller::User(u) => Actor {
                kind: "user",
                id: Some(u.id),
                name: u.name.clone(),
            },
            Caller::ApiKey { id, name } => Actor {
                kind: "api_key",
                id: Some(*id),
                name: name.clone(),
            },
        }
    }
}

/// 32 random bytes as 64 hex digits.
pub fn random_token() -> Result<String, ApiError> {
    let mut b = [0u8; 32];
    getrandom::fill(&mut b).map_err(ApiError::internal)?;
    Ok(hex(&b))
}

pub use crate::passwords::{hash_password, verify_password};

/// Rules for account names and passwords (the same for the API and the command line).
pub fn check_name(name: &str) -> Result<(), &'static str> {
    let ok = (1..=64).contains(&name.len())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
    ok.then_some(())
        .ok_or("1–64 characters: letters, digits, '.', '_' or '-'")
}

pub fn check_password(password: &str) -> Result<(), &'static str> {
    (password.chars().count() >= 10 && password.len() <= 1024)
        .then_some(())
        .ok_or("at least 10 characters")
}

fn bearer(parts: &Parts) -> Option<&str> {
    let v = parts.headers.get(AUTHORIZATION)?.to_str().ok()?;
    v.strip_prefix("Bearer ").map(str::trim)
}

/// The session cookie's value, if any.
pub fn session_cookie(headers: &axum::http::HeaderMap) -> Option<String> {
    headers
        .get_all(COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == SESSION_COOKIE)
        .map(|(_, v)| v.to_string())
}

async fn caller_of(parts: &Parts, state: &AppState) -> Result<Caller, ApiError> {
    if let Some(key) = bearer(parts) {
        let row: Option<(i64, String)> = sqlx::query_as(
            "SELECT id, name FROM api_keys WHERE key_hash = ? AND revoked_at IS NULL",
        )
        .bind(token_hash(key))
        .fetch_optional(&state.db)
        .await?;
        return row
            .map(|(id, name)| Caller::ApiKey { id, name })
            .ok_or(ApiError::Unauthorized);
    }
    let token = session_cookie(&parts.headers).ok_or(ApiError::Unauthorized)?;
    let hash = token_hash(&token);
    let now = now_unix();
    if let Lookup::Fresh(user) = state.sessions.lookup(&hash, now) {
        return Ok(Caller::User(user));
    }
    let row: Option<(i64, String, String, i64)> = sqlx::query_as(
        "SELECT u.id, u.name, u.role, s.expires_at FROM sessions s JOIN users u ON u.id = s.user_id
         WHERE s.token_hash = ? AND s.expires_at > ? AND u.disabled_at IS NULL",
    )
    .bind(&hash)
    .bind(now)
    .fetch_optional(&state.db)
    .await?;
    let Some((id, name, role, expires_at)) = row else {
        // Revoked (or expired) behind the cache's back: its sockets close too.
        state.sessions.end(&hash);
        return Err(ApiError::Unauthorized);
    };
    let role = Role::parse(&role).ok_or_else(|| ApiError::internal("bad role in users"))?;
    let user = User { id, name, role };
    state.sessions.insert(&hash, user.clone(), expires_at);
    Ok(Caller::User(user))
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        caller_of(parts, state).await
    }
}

/// The client's address as `serve` accepted the connection (`None` when the app is called
/// without one, as tests do).
#[derive(Debug, Clone, Copy)]
pub struct ClientAddr(pub Option<std::net::IpAddr>);

impl<S: Send + Sync> FromRequestParts<S> for ClientAddr {
    type Rejection = std::convert::Infallible;
    async fn from_request_parts(parts: &mut Parts, _: &S) -> Result<Self, Self::Rejection> {
        Ok(ClientAddr(
            parts
                .extensions
                .get::<axum::extract::ConnectInfo<std::net::SocketAddr>>()
                .map(|c| c.0.ip()),
        ))
    }
}

/// A person with the operator role or above (API keys: 403).
#[derive(Debug, Clone)]
pub struct Operator(pub User);

impl FromRequestParts<AppState> for Operator {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        match caller_of(parts, state).await? {
            Caller::User(u) => Ok(Operator(u)),
            Caller::ApiKey { .. } => {
                Err(ApiError::Forbidden("API keys have read-only access".into()))
            }
        }
    }
}

/// A person with the operator role or above, from the in-memory session cache alone: no database
/// query, no lock, so that nothing delays the route that takes it (the abort). A session the
/// cache does not hold is refused (401): `serve` loads every live session at start and each login
/// adds its own. API keys: 403.
#[derive(Debug, Clone)]
pub struct SessionOperator(pub User);

impl FromRequestParts<AppState> for SessionOperator {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        if bearer(parts).is_some() {
            // Never an abort: a key is told 401 or 403 as everywhere, at a query's cost.
            let Operator(user) = Operator::from_request_parts(parts, state).await?;
            return Ok(SessionOperator(user));
        }
        let token = session_cookie(&parts.headers).ok_or(ApiError::Unauthorized)?;
        match state.sessions.lookup(&token_hash(&token), now_unix()) {
            Lookup::Fresh(user) | Lookup::Due(user) => Ok(SessionOperator(user)),
            Lookup::Missing => Err(ApiError::Unauthorized),
        }
    }
}

impl SessionOperator {
    pub fn actor(&self) -> Actor {
        Caller::User(self.0.clone()).actor()
    }
}

/// A person with the admin role.
#[derive(Debug, Clone)]
pub struct Admin(pub User);

impl FromRequestParts<AppState> for Admin {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let Operator(u) = Operator::from_request_parts(parts, state).await?;
        if u.role == Role::Admin {
            Ok(Admin(u))
        } else {
            Err(ApiError::Forbidden("this needs the admin role".into()))
        }
    }
}

impl Operator {
    pub fn actor(&self) -> Actor {
        Caller::User(self.0.clone()).actor()
    }
}

impl Admin {
    pub fn actor(&self) -> Actor {
        Caller::User(self.0.clone()).actor()
    }
}

/// Creates an account (API, setup and command line share this).
pub async fn create_user(
    db: &sqlx::SqlitePool,
    passwords: &PasswordPool,
    name: &str,
    role: Role,
    password: &str,
) -> Result<i64, ApiError> {
    let mut f = crate::error::Fields::default();
    f.check(
        check_name(name).is_ok(),
        "name",
        "1–64 characters: letters, digits, '.', '_' or '-'",
    );
    f.check(
        check_password(password).is_ok(),
        "password",
        "at least 10 characters",
    );
    f.finish()?;
    let hash = passwords.hash(password.to_string()).await?;
    let res = sqlx::query("INSERT INTO users (name, role, password_hash) VALUES (?, ?, ?)")
        .bind(name)
        .bind(role.as_str())
        .bind(hash)
        .execute(db)
        .await;
    match res {
        Ok(r) => Ok(r.last_insert_rowid()),
        Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
            Err(ApiError::Conflict(format!("a user named '{name}' exists")))
        }
        Err(e) => Err(e.into()),
    }
}

/// Creates an API key; returns its id and the key (shown once, stored hashed).
pub async fn create_api_key(db: &sqlx::SqlitePool, name: &str) -> Result<(i64, String), ApiError> {
    if check_name(name).is_err() {
        return Err(ApiError::field(
            "name",
            "1–64 characters: letters, digits, '.', '_' or '-'",
        ));
    }
    let key = format!("ssk_{}", random_token()?);
    let res = sqlx::query("INSERT INTO api_keys (name, key_hash) VALUES (?, ?)")
        .bind(name)
        .bind(token_hash(&key))
        .execute(db)
        .await;
    match res {
        Ok(r) => Ok((r.last_insert_rowid(), key)),
        Err(sqlx::Error::Database(e)) if e.is_unique_violation() => Err(ApiError::Conflict(
            format!("an API key named '{name}' exists"),
        )),
        Err(e) => Err(e.into()),
    }
}
