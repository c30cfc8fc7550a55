//! REST under `/api/v1`: one module per resource, each with its own router.
pub mod admin;
pub mod clinic;
pub mod demonstrations;
pub mod frames;
pub mod live;
pub mod patients;
pub mod profiles;
pub mod recordings;
pub mod reports;
pub mod results;
pub mod scan_data;
pub mod scans;
pub mod scene;
pub mod session;

use crate::error::{ApiError, Fields};
use crate::AppState;
use axum::Router;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

pub fn router() -> Router<AppState> {
    Router::new()
        .merge(session::router())
        .merge(admin::router())
        .merge(clinic::router())
        .merge(patients::router())
        .merge(scans::router())
        .merge(scan_data::router())
        .merge(frames::router())
        .merge(scene::router())
        .merge(results::router())
        .merge(recordings::router())
        .merge(reports::router())
        .merge(demonstrations::router())
        .merge(profiles::router())
        .merge(live::router())
        .fallback(|| async { ApiError::NotFound("route") })
}

/// `axum::Json` with rejections in the API's error shape (422 naming the field, 400 for bad
/// syntax).
#[derive(Debug, Clone, Copy, Default, axum::extract::FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct Json<T>(pub T);

impl<T: Serialize> axum::response::IntoResponse for Json<T> {
    fn into_response(self) -> axum::response::Response {
        axum::Json(self.0).into_response()
    }
}

/// `axum::extract::Path` with rejections in the API's error shape.
#[derive(Debug, axum::extract::FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct Path<T>(pub T);

/// `axum::extract::Query` with rejections in the API's error shape.
#[derive(Debug, axum::extract::FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct Query<T>(pub T);

/// Paging of list endpoints: `page` from 1, `per_page` up to 200.
#[derive(Debug, Clone, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct Paging {
    #[param(minimum = 1)]
    pub page: Option<i64>,
    #[param(minimum = 1, maximum = 200)]
    pub per_page: Option<i64>,
}

impl Paging {
    /// `(limit, offset, page, per_page)`, or 422 naming the bad parameter.
    pub fn resolve(&self) -> Result<(i64, i64, i64, i64), ApiError> {
        let page = self.page.unwrap_or(1);
        let per_page = self.per_page.unwrap_or(50);
        let mut f = Fields::default();
        f.check(page >= 1, "page", "must be at least 1");
        f.check(
            (1..=200).contains(&per_page),
            "per_page",
            "must be in 1..=200",
        );
        f.finish()?;
        // A page past the last representable row is past the end, and empty like any other page
        // past the end (the multiplication overflowed: a panic in a debug build, a wrapped and
        // negative offset that SQLite reads as 0, i.e. the first page, in a release build).
        Ok((
            per_page,
            (page - 1).saturating_mul(per_page),
            page,
            per_page,
        ))
    }
}

/// One page of a list.
#[derive(Debug, Serialize, ToSchema)]
pub struct Page<T> {
    pub items: Vec<T>,
    pub total: i64,
    pub page: i64,
    pub per_page: i64,
}

/// `%` and `_` taken literally in a LIKE pattern (with `ESCAPE '\'`).
pub fn like_pattern(text: &str) -> String {
    let mut s = String::with_capacity(text.len() + 2);
    s.push('%');
    for c in text.chars() {
        if matches!(c, '%' | '_' | '\\') {
            s.push('\\');
        }
        s.push(c);
    }
    s.push('%');
    s
}
