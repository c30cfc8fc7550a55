//! A scan's records at the live rate: its telemetry as CSV, its frames' poses and their PNGs.
use super::scans::load;
use super::{Json, Page, Paging, Path, Query};
use crate::audit;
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
        .route("/scans/{id}/telemetry.csv", get(telemetry_csv))
        .route("/scans/{id}/frames", get(frames))
        .route("/scans/{id}/frames/{index}", get(frame_png))
}

/// One stored frame.
#[derive(Debug, Serialize, sqlx::FromRow, ToSchema)]
pub struct FrameInfo {
    #[sqlx(rename = "idx")]
    pub index: i64,
    pub t: f64,
    /// JSON `[x, y, z]`, m.
    pub position: String,
    /// JSON `[w, x, y, z]`.
    pub quaternion: String,
    pub offset_m: Option<f64>,
    pub confident: bool,
}

/// The scan's telemetry at the live rate (50 Hz), as CSV. Recorded in the audit trail as an export.
#[utoipa::path(get, path = "/api/v1/scans/{id}/telemetry.csv", tag = "scans", params(("id" = i64, Path)),
    responses((status = 200, content_type = "text/csv", body = String),
        (status = 401, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn telemetry_csv(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Response> {
    load(&state.db, id).await?;
    type Row = (i64, f64, String, String, String, String, f64, f64, f64, f64);
    let rows: Vec<Row> = sqlx::query_as(
        "SELECT seq, t, activity, q, position, quaternion, force_measured_n, force_ref_n,
         lateral_offset_m, progress FROM telemetry WHERE scan_id = ? ORDER BY seq",
    )
    .bind(id)
    .fetch_all(&state.db)
    .await?;
    let mut csv = String::from("seq,t,activity,q1,q2,q3,q4,q5,q6,x,y,z,qx,qy,qz,qw,force_measured_n,force_ref_n,lateral_offset_m,progress\n");
    for (seq, t, activity, q, pos, quat, fm, fr, lat, prog) in &rows {
        let strip = |s: &str| s.trim_matches(|c| c == '[' || c == ']').to_string();
        csv.push_str(&format!(
            "{seq},{t},{activity},{},{},{},{fm},{fr},{lat},{prog}\n",
            strip(q),
            strip(pos),
            strip(quat)
        ));
    }
    audit::record(
        &state.db,
        &caller.actor(),
        "export",
        "scan",
        Some(id),
        Some(serde_json::json!({"what": "telemetry.csv", "rows": rows.len()})),
    )
    .await?;
    Ok(([(header::CONTENT_TYPE, "text/csv")], csv).into_response())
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
    let items = sqlx::query_as(
        "SELECT idx, t, position, quaternion, offset_m, confident FROM frames
         WHERE scan_id = ? ORDER BY idx LIMIT ? OFFSET ?",
    )
    .bind(id)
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
