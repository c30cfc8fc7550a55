//! What the console's 3D view draws from the server's configuration (see [`crate::scene`]): the
//! robot description the control thread uses, the configured phantom's back, and a scan's planned
//! sweep. Sessions and read-only API keys may read them.
use super::{Json, Path};
use crate::auth::Caller;
use crate::error::{ApiError, ApiResult};
use crate::scene::{ScanPlan, Scene, SceneView};
use crate::AppState;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use std::sync::Arc;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/robot/description", get(description))
        .route("/robot/scene", get(scene))
        .route("/scans/{id}/plan", get(plan))
}

fn loaded(state: &AppState) -> ApiResult<Arc<Scene>> {
    state.scene.clone().ok_or_else(|| {
        ApiError::Unavailable("the robot description and the phantom are not loaded".into())
    })
}

/// The robot description (URDF) the control thread uses (`[server] urdf`), read at start.
#[utoipa::path(get, path = "/api/v1/robot/description", tag = "robot",
    responses((status = 200, content_type = "application/xml", body = String),
        (status = 401, body = crate::error::ErrorBody), (status = 503, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn description(State(state): State<AppState>, _: Caller) -> ApiResult<Response> {
    let scene = loaded(&state)?;
    Ok((
        [(header::CONTENT_TYPE, "application/xml")],
        scene.urdf().to_string(),
    )
        .into_response())
}

/// What the probe faces: the configured phantom's back as a height-field mesh in the robot base
/// frame, L5 and T1 on the skin and the straight axis between them (not the spine's real line).
#[utoipa::path(get, path = "/api/v1/robot/scene", tag = "robot",
    responses((status = 200, body = SceneView), (status = 401, body = crate::error::ErrorBody),
        (status = 503, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn scene(State(state): State<AppState>, _: Caller) -> ApiResult<Json<SceneView>> {
    Ok(Json(loaded(&state)?.view().clone()))
}

/// A scan's planned sweep on the configured phantom's skin: its start and end and points between,
/// over the straight L5–T1 axis, with the band's edges. 409 when the scan's range does not fit the
/// phantom's spine.
#[utoipa::path(get, path = "/api/v1/scans/{id}/plan", tag = "scans", params(("id" = i64, Path)),
    responses((status = 200, body = ScanPlan), (status = 401, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody), (status = 409, body = crate::error::ErrorBody),
        (status = 503, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn plan(
    State(state): State<AppState>,
    _: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Json<ScanPlan>> {
    let scan = super::scans::load(&state.db, id).await?;
    let scene = loaded(&state)?;
    Ok(Json(scene.plan(id, scan.start_mm, scan.length_mm)?))
}
