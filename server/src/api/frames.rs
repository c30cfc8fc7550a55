//! A scan's stored ultrasound frames: time, pose and detection of each (paged), and each image
//! as PNG.
use super::scans::load;
use super::{Json, Page, Paging, Path, Query};
use crate::auth::Caller;
use crate::error::{ApiError, ApiResult};
use crate::AppState;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use serde::Serialize;
use utoipa::ToSchema;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/scans/{id}/frames", get(frames))
        .route("/scans/{id}/frames/{index}", get(frame_png))
}

/// One stored frame.
#[derive(Debug, Serialize, ToSchema)]
pub struct FrameInfo {
    pub index: i64,
    pub t: f64,
    /// The probe's position `[x, y, z]` in the base frame, m.
    #[schema(min_items = 3, max_items = 3)]
    pub position: Vec<f64>,
    /// The probe's orientation `[w, x, y, z]` (unit quaternion).
    #[schema(min_items = 4, max_items = 4)]
    pub quaternion: Vec<f64>,
    pub offset_m: Option<f64>,
    pub confident: bool,
}

#[derive(Debug, sqlx::FromRow)]
struct FrameRow {
    idx: i64,
    t: f64,
    position: String,
    quaternion: String,
    offset_m: Option<f64>,
    confident: bool,
}

impl TryFrom<FrameRow> for FrameInfo {
    type Error = ApiError;
    fn try_from(r: FrameRow) -> ApiResult<FrameInfo> {
        let parse = |text: &str, what: &str| {
            serde_json::from_str::<Vec<f64>>(text)
                .map_err(|e| ApiError::internal(format!("frame {} {what}: {e}", r.idx)))
        };
        Ok(FrameInfo {
            index: r.idx,
            t: r.t,
            position: parse(&r.position, "position")?,
            quaternion: parse(&r.quaternion, "quaternion")?,
            offset_m: r.offset_m,
            confident: r.confident,
        })
    }
}

/// The scan's frames with time and pose, paged.
#[utoipa::path(get, path = "/api/v1/scans/{id}/frames", tag = "scans", params(("id" = i64, Path), Paging),
    responses((status = 200, body = Page<FrameInfo>), (status = 401, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody), (status = 422, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn frames(
    State(state): State<AppState>,
    _: Caller,
    Path(id): Path<i64>,
    Query(p): Query<Paging>,
) -> ApiResult<Json<Page<FrameInfo>>> {
    load(&state.db, id).await?;
    let (limit, offset, page, per_page) = p.resolve()?;
    let total: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM frames WHERE scan_id = ?")
        .bind(id)
        .fetch_one(&state.db)
        .await?;
    let rows: Vec<FrameRow> = sqlx::query_as(
        "SELECT idx, t, position, quaternion, offset_m, confident FROM frames
         WHERE scan_id = ? ORDER BY idx LIMIT ? OFFSET ?",
    )
    .bind(id)
    .bind(limit)
    .bind(offset)
    .fetch_all(&state.db)
    .await?;
    let items = rows
        .into_iter()
        .map(FrameInfo::try_from)
        .collect::<ApiResult<_>>()?;
    Ok(Json(Page {
        items,
        total,
        page,
        per_page,
    }))
}

/// One frame as PNG.
#[utoipa::path(get, path = "/api/v1/scans/{id}/frames/{index}", tag = "scans",
    params(("id" = i64, Path), ("index" = i64, Path)),
    responses((status = 200, content_type = "image/png", body = Vec<u8>),
        (status = 401, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn frame_png(
    State(state): State<AppState>,
    _: Caller,
    Path((id, index)): Path<(i64, i64)>,
) -> ApiResult<Response> {
    let file: Option<Option<String>> =
        sqlx::query_scalar("SELECT file FROM frames WHERE scan_id = ? AND idx = ?")
            .bind(id)
            .bind(index)
            .fetch_optional(&state.db)
            .await?;
    let file = file.flatten().ok_or(ApiError::NotFound("frame"))?;
    let bytes = tokio::fs::read(state.cfg.data_dir.join(file))
        .await
        .map_err(ApiError::internal)?;
    Ok(([(header::CONTENT_TYPE, "image/png")], bytes).into_response())
}
