//! The one error type of the HTTP API and its JSON shape:
//! `{"error": {"code": "...", "message": "...", "fields": {"name": "why"}?}}`.
//!
//! Internal errors are logged with their cause and shown to the client as a bare
//! `internal` error: no SQL, paths or stack traces leave the server.
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use std::collections::BTreeMap;
use utoipa::ToSchema;

/// Everything a handler can fail with.
#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// No or bad credentials (401).
    #[error("authentication required")]
    Unauthorized,
    /// Authenticated, but not allowed (403).
    #[error("{0}")]
    Forbidden(String),
    /// An unknown id (404).
    #[error("{0} not found")]
    NotFound(&'static str),
    /// The request is well-formed but conflicts with the current state (409).
    #[error("{0}")]
    Conflict(String),
    /// Field-level validation failures (422), each field named.
    #[error("invalid request")]
    Validation(BTreeMap<String, String>),
    /// A body or parameter that cannot be read at all (400).
    #[error("{0}")]
    BadRequest(String),
    /// The control thread did not answer in time (503).
    #[error("{0}")]
    Unavailable(String),
    /// Too much work queued: try again after `retry_after_s` (503 with `Retry-After`).
    #[error("{message}")]
    Busy { message: String, retry_after_s: u64 },
    /// Too many failed attempts: refused until `retry_after_s` have passed (429 with
    /// `Retry-After`).
    #[error("{message}")]
    TooManyRequests { message: String, retry_after_s: u64 },
    /// Anything else: logged, never shown (500).
    #[error("internal error")]
    Internal(String),
}

/// The body of every error response.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Machine-readable: `unauthorized`, `forbidden`, `not_found`, `conflict`, `validation`,
    /// `bad_request`, `unavailable`, `too_many_requests`, `internal`.
    pub code: &'static str,
    pub message: String,
    /// For `validation`: each invalid field and why.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fields: Option<BTreeMap<String, String>>,
}

impl ApiError {
    pub fn status_code(&self) -> StatusCode {
        match self {
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::Validation(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Unavailable(_) | ApiError::Busy { .. } => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::TooManyRequests { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }

    fn code(&self) -> &'static str {
        match self {
            ApiError::Unauthorized => "unauthorized",
            ApiError::Forbidden(_) => "forbidden",
            ApiError::NotFound(_) => "not_found",
            ApiError::Conflict(_) => "conflict",
            ApiError::Validation(_) => "validation",
            ApiError::BadRequest(_) => "bad_request",
            ApiError::Unavailable(_) | ApiError::Busy { .. } => "unavailable",
            ApiError::TooManyRequests { .. } => "too_many_requests",
            ApiError::Internal(_) => "internal",
        }
    }

    /// One invalid field.
    pub fn field(name: &str, why: impl Into<String>) -> Self {
        ApiError::Validation(BTreeMap::from([(name.to_string(), why.into())]))
    }

    pub fn internal(e: impl std::fmt::Display) -> Self {
        ApiError::Internal(e.to_string())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if let ApiError::Internal(cause) = &self {
            tracing::error!(%cause, "internal error");
        }
        let status = self.status_code();
        let fields = match &self {
            ApiError::Validation(f) => Some(f.clone()),
            _ => None,
        };
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code(),
                message: self.to_string(),
                fields,
            },
        };
        let mut resp = (status, axum::Json(body)).into_response();
        if status == StatusCode::UNAUTHORIZED {
            resp.headers_mut().insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer"),
            );
        }
        if let ApiError::Busy { retry_after_s, .. }
        | ApiError::TooManyRequests { retry_after_s, .. } = &self
        {
            resp.headers_mut().insert(
                axum::http::header::RETRY_AFTER,
                axum::http::HeaderValue::from((*retry_after_s).max(1)),
            );
        }
        resp
    }
}

impl From<sqlx::Error> for ApiError {
    fn from(e: sqlx::Error) -> Self {
        match e {
            sqlx::Error::RowNotFound => ApiError::NotFound("record"),
            other => ApiError::Internal(other.to_string()),
        }
    }
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        match r {
            // A body of the right syntax whose fields are missing or of the wrong type.
            JsonRejection::JsonDataError(e) => {
                let text = e.body_text();
                let field = field_of_serde_message(&text).unwrap_or_else(|| "body".into());
                ApiError::field(&field, text)
            }
            other => ApiError::BadRequest(other.body_text()),
        }
    }
}

impl From<PathRejection> for ApiError {
    fn from(r: PathRejection) -> Self {
        ApiError::BadRequest(r.body_text())
    }
}

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        let text = r.body_text();
        let field = field_of_serde_message(&text).unwrap_or_else(|| "query".into());
        ApiError::field(&field, text)
    }
}

/// axum's messages carry serde_path_to_error's path ("...target type: height_cm: invalid type");
/// a missing field is named in backticks ("missing field `name`").
fn field_of_serde_message(text: &str) -> Option<String> {
    let after = text
        .split("target type: ")
        .nth(1)
        .or_else(|| text.split("query string: ").nth(1))
        .unwrap_or(text);
    if let Some((path, _)) = after.split_once(": ") {
        if !path.is_empty() && !path.contains(' ') {
            return Some(path.to_string());
        }
    }
    let start = after.find("field `")? + "field `".len();
    let end = after[start..].find('`')?;
    Some(after[start..start + end].to_string())
}

/// A collector for field errors: push each problem, then `finish()`.
#[derive(Debug, Default)]
pub struct Fields(BTreeMap<String, String>);

impl Fields {
    pub fn check(&mut self, ok: bool, name: &str, why: &str) {
        if !ok {
            self.0
                .entry(name.to_string())
                .or_insert_with(|| why.to_string());
        }
    }

    pub fn finish(self) -> Result<(), ApiError> {
        if self.0.is_empty() {
            Ok(())
        } else {
            Err(ApiError::Validation(self.0))
        }
    }
}

pub type ApiResult<T> = Result<T, ApiError>;
