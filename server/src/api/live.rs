//! The live WebSockets: a scan's stream and the robot's, forwarding what the hub
//! ([`crate::live::LiveHub`]) carries, taking the heartbeats of the operator who started the scan,
//! and closing when the session they were opened with ends.
use super::scans;
use super::Path;
use crate::abort::Activity;
use crate::auth::{self, Caller};
use crate::error::{ApiError, ApiResult};
use crate::live::LiveMsg;
use crate::robot::Robot;
use crate::sessions::SessionEnd;
use crate::AppState;
use axum::extract::ws::{close_code, CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::State;
use axum::http::HeaderMap;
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
    responses((status = 101, description = "WebSocket: JSON text messages of type `sample`, `frame` (followed by a binary PNG), `ended`, `lagged`. The console of the operator who started the scan sends `{\"type\":\"heartbeat\"}` here at least every `heartbeat_timeout_s` while it runs, or the scan faults (nobody else's heartbeats count, nor hers on another stream). A session's socket closes (1008) when the session ends: logout, revocation, expiry; an API key's when the key is revoked"),
        (status = 401, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn scan_live(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
    Path(id): Path<i64>,
    ws: WebSocketUpgrade,
) -> ApiResult<Response> {
    scans::load(&state.db, id).await?;
    let session = session_of(&state, &caller, &headers)?;
    let rx = state.live.subscribe();
    let beats = match &caller {
        Caller::User(u) => Some(Beats {
            activity: state.activity.clone(),
            robot: state.robot.clone(),
            scan_id: id,
            user_id: u.id,
        }),
        Caller::ApiKey { .. } => None,
    };
    Ok(limited(ws).on_upgrade(move |socket| forward(socket, rx, Some(id), beats, session)))
}

/// The largest message a client may send (a heartbeat is a few bytes), bytes: a larger one
/// closes the socket (1009) before it is buffered.
pub const CLIENT_MESSAGE_MAX: usize = 4096;

fn limited(ws: WebSocketUpgrade) -> WebSocketUpgrade {
    ws.max_message_size(CLIENT_MESSAGE_MAX)
        .max_frame_size(CLIENT_MESSAGE_MAX)
}

/// The heartbeats of a signed-in user's socket on a scan's stream: they reach the control thread
/// while that scan runs and that user started it (not a tablet's API key, not another operator).
struct Beats {
    activity: Arc<Activity>,
    robot: Arc<dyn Robot>,
    scan_id: i64,
    user_id: i64,
}

impl Beats {
    fn beat(&self) {
        if self.activity.keeps_alive(self.scan_id, self.user_id) {
            self.robot.heartbeat();
        }
    }
}

/// When a socket must close: when the person's session ends, or the API key is revoked.
fn session_of(
    state: &AppState,
    caller: &Caller,
    headers: &HeaderMap,
) -> ApiResult<Option<SessionEnd>> {
    match caller {
        Caller::ApiKey { id, .. } => Ok(Some(state.sessions.watch_key(*id))),
        Caller::User(_) => {
            let token = auth::session_cookie(headers).ok_or(ApiError::Unauthorized)?;
            state
                .sessions
                .watch(&auth::token_hash(&token))
                .map(Some)
                .ok_or(ApiError::Unauthorized)
        }
    }
}

/// Whether a client's text message is a heartbeat.
fn is_heartbeat(text: &str) -> bool {
    serde_json::from_str::<serde_json::Value>(text)
        .is_ok_and(|v| v.get("type").and_then(|t| t.as_str()) == Some("heartbeat"))
}

/// Live telemetry of the robot whatever it does (idle included). Heartbeats here keep nothing
/// alive.
#[utoipa::path(get, path = "/api/v1/robot/live", tag = "live",
    responses((status = 101, description = "WebSocket: as the scan stream, for every sample; heartbeats sent here are ignored"),
        (status = 401, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn robot_live(
    State(state): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> ApiResult<Response> {
    let session = session_of(&state, &caller, &headers)?;
    let rx = state.live.subscribe();
    Ok(limited(ws).on_upgrade(move |socket| forward(socket, rx, None, None, session)))
}

async fn forward(
    mut socket: WebSocket,
    mut rx: broadcast::Receiver<Arc<LiveMsg>>,
    scan: Option<i64>,
    beats: Option<Beats>,
    session: Option<SessionEnd>,
) {
    let session_ended = async move {
        match session {
            Some(mut s) => s.wait().await,
            None => std::future::pending().await,
        }
    };
    tokio::pin!(session_ended);
    loop {
        tokio::select! {
            _ = &mut session_ended => {
                let close = CloseFrame {
                    code: close_code::POLICY,
                    reason: "the session ended".into(),
                };
                let _ = socket.send(Message::Close(Some(close))).await;
                return;
            }
            incoming = socket.recv() => match incoming {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => return,
                Some(Ok(Message::Text(t))) => {
                    if let (Some(b), true) = (&beats, is_heartbeat(&t)) {
                        b.beat();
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
