//! The live WebSockets: a scan's stream and the robot's, forwarding what the hub
//! ([`crate::live::LiveHub`]) carries, and taking the operator's heartbeats.
use super::scans;
use super::Path;
use crate::auth::Caller;
use crate::error::ApiResult;
use crate::live::LiveMsg;
use crate::AppState;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::response::Response;
use axum::routing::get;
use axum::Router;
use std::sync::Arc;
use tokio::sync::broadcast;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/scans/{id}/live", get(scan_live))
        .route("/robot/live", get(robot_live))
}

/// Live telemetry (JSON at 50 Hz) and frames (binary PNG at 10 fps) of one scan.
#[utoipa::path(get, path = "/api/v1/scans/{id}/live", tag = "live", params(("id" = i64, Path)),
    responses((status = 101, description = "WebSocket: JSON text messages of type `sample`, `frame` (followed by a binary PNG), `ended`, `lagged`. An operator's console sends `{\"type\":\"heartbeat\"}` at least every `heartbeat_timeout_s` while a scan runs, or the scan faults (API keys' heartbeats are ignored)"),
        (status = 401, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn scan_live(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<i64>,
    ws: WebSocketUpgrade,
) -> ApiResult<Response> {
    scans::load(&state.db, id).await?;
    let rx = state.live.subscribe();
    let beats = heartbeats_of(&state, &caller);
    Ok(limited(ws).on_upgrade(move |socket| forward(socket, rx, Some(id), beats)))
}

/// The largest message a client may send (a heartbeat is a few bytes), bytes: a larger one
/// closes the socket (1009) before it is buffered.
pub const CLIENT_MESSAGE_MAX: usize = 4096;

fn limited(ws: WebSocketUpgrade) -> WebSocketUpgrade {
    ws.max_message_size(CLIENT_MESSAGE_MAX)
        .max_frame_size(CLIENT_MESSAGE_MAX)
}

/// Whose heartbeats count: a signed-in user's (the operator at the console), not a tablet's.
fn heartbeats_of(state: &AppState, caller: &Caller) -> Option<Arc<dyn crate::robot::Robot>> {
    matches!(caller, Caller::User(_)).then(|| state.robot.clone())
}

/// Whether a client's text message is a heartbeat.
fn is_heartbeat(text: &str) -> bool {
    serde_json::from_str::<serde_json::Value>(text)
        .is_ok_and(|v| v.get("type").and_then(|t| t.as_str()) == Some("heartbeat"))
}

/// Live telemetry of the robot whatever it does (idle included).
#[utoipa::path(get, path = "/api/v1/robot/live", tag = "live",
    responses((status = 101, description = "WebSocket: as the scan stream, for every sample"),
        (status = 401, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn robot_live(
    State(state): State<AppState>,
    caller: Caller,
    ws: WebSocketUpgrade,
) -> Response {
    let rx = state.live.subscribe();
    let beats = heartbeats_of(&state, &caller);
    limited(ws).on_upgrade(move |socket| forward(socket, rx, None, beats))
}

async fn forward(
    mut socket: WebSocket,
    mut rx: broadcast::Receiver<Arc<LiveMsg>>,
    scan: Option<i64>,
    beats: Option<Arc<dyn crate::robot::Robot>>,
) {
    loop {
        tokio::select! {
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                Some(Ok(Message::Text(t))) => {
                    if let (Some(robot), true) = (&beats, is_heartbeat(&t)) {
                        robot.heartbeat();
                    }
                }
                Some(Ok(_)) => {}
            },
            msg = rx.recv() => {
                let out = match msg {
                    Ok(m) => match (&*m, scan) {
                        (LiveMsg::Text { scan_id, json }, want) if want.is_none() || *scan_id == want => {
                            Message::Text(json.clone())
                        }
                        (LiveMsg::Binary { scan_id, bytes }, want) if want.is_none() || Some(*scan_id) == want => {
                            Message::Binary(bytes.clone())
                        }
                        _ => continue,
                    },
                    Err(broadcast::error::RecvError::Lagged(n)) => {
                        Message::Text(format!(r#"{{"type":"lagged","lost":{n}}}"#).into())
                    }
                    Err(broadcast::error::RecvError::Closed) => return,
                };
                if socket.send(out).await.is_err() {
                    return;
                }
            }
        }
    }
}
