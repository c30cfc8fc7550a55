//! What the console needs to know about the clinic's set-up: how the patient is placed, whether
//! results go to a PACS (and where), whether the server is on HTTPS.
use super::Json;
use crate::auth::Caller;
use crate::AppState;
use axum::extract::State;
use axum::routing::get;
use axum::Router;
use serde::Serialize;
use utoipa::ToSchema;

pub fn router() -> Router<AppState> {
    Router::new().route("/clinic", get(clinic))
}

/// The clinic's set-up, from the configuration file.
#[derive(Debug, Serialize, ToSchema)]
pub struct Clinic {
    /// `standing` or `prone` (`[server] patient_position`).
    pub patient_position: String,
    /// `AE@host:port` of the PACS results are sent to; `null`: no PACS configured.
    pub pacs_destination: Option<String>,
    /// Whether the server is on HTTPS (`[server.tls]`).
    pub tls: bool,
}

/// The clinic's set-up.
#[utoipa::path(get, path = "/api/v1/clinic", tag = "meta",
    responses((status = 200, body = Clinic), (status = 401, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn clinic(State(state): State<AppState>, _: Caller) -> Json<Clinic> {
    Json(Clinic {
        patient_position: state.cfg.patient_position.clone(),
        pacs_destination: state.pacs.config().map(|c| c.destination()),
        tls: state.cfg.tls.is_some(),
    })
}
