//! A scan's telemetry at the live rate, as CSV (its frames are in `frames`).
use super::scans::load;
use super::Path;
use crate::audit;
use crate::auth::Caller;
use crate::error::ApiResult;
use crate::AppState;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

pub fn router() -> Router<AppState> {
    Router::new().route("/scans/{id}/telemetry.csv", get(telemetry_csv))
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
