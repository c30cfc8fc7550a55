//! A scan's MCAP recording (see [`crate::recording`]) for download: the finished file as written
//! during the scan, or, for a scan whose server was killed, the complete chunks of what it left
//! re-encoded as a whole file (`x-spinesweep-recording: recovered`).
use super::Path;
use crate::audit;
use crate::auth::Caller;
use crate::error::{ApiError, ApiResult};
use crate::recording;
use crate::AppState;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;

pub fn router() -> Router<AppState> {
    Router::new().route("/scans/{id}/recording.mcap", get(recording_mcap))
}

/// The scan's MCAP recording (every control tick and frame; Foxglove opens it). Recorded in the
/// audit trail as an export.
#[utoipa::path(get, path = "/api/v1/scans/{id}/recording.mcap", tag = "scans", params(("id" = i64, Path)),
    responses((status = 200, content_type = "application/octet-stream", body = Vec<u8>,
            description = "MCAP file; `x-spinesweep-recording: recovered` when rebuilt from a recording cut short"),
        (status = 401, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, body = crate::error::ErrorBody, description = "the scan is still running")),
    security(("session" = []), ("api_key" = [])))]
pub async fn recording_mcap(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Response> {
    let scan = super::scans::load(&state.db, id).await?;
    let dir = recording::scan_dir(&state.cfg.data_dir, id);
    if scan.state != super::scans::ScanState::Running {
        wait_for_the_writer(&dir).await;
    }
    let (bytes, how) = match tokio::fs::read(dir.join(recording::FILE_NAME)).await {
        Ok(b) => (b, "recorded"),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if scan.state == super::scans::ScanState::Running {
                return Err(ApiError::Conflict(
                    "the scan is running: its recording is complete once it ends".into(),
                ));
            }
            let partial = match tokio::fs::read(dir.join(recording::PARTIAL_NAME)).await {
                Ok(b) => b,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                    return Err(ApiError::NotFound("recording"))
                }
                Err(e) => return Err(ApiError::internal(e)),
            };
            let rebuilt = tokio::task::spawn_blocking(move || {
                let mut out = std::io::Cursor::new(Vec::new());
                recording::recover(&partial, &mut out).map(|_| out.into_inner())
            })
            .await
            .map_err(ApiError::internal)?
            .map_err(ApiError::internal)?;
            (rebuilt, "recovered")
        }
        Err(e) => return Err(ApiError::internal(e)),
    };
    audit::record(
        &state.db,
        &caller.actor(),
        "export",
        "scan",
        Some(id),
        Some(serde_json::json!({"what": "recording.mcap", "bytes": bytes.len(), "source": how})),
    )
    .await?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/octet-stream".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"scan-{id}.mcap\""),
            ),
            (
                header::HeaderName::from_static("x-spinesweep-recording"),
                how.to_string(),
            ),
        ],
        bytes,
    )
        .into_response())
}

/// A scan that has just ended may still have its recording open: the writer thread finishes and
/// renames it moments after the end reaches the database. While the `.partial` is this process's
/// own (written since [`recording::WRITING_SINCE`]) and fresh (written in the last
/// [`WRITER_FRESH`]) and the finished file is not there yet, wait for it, up to [`WRITER_WAIT`],
/// instead of rebuilding what the writer is about to finish. A partial left by a killed process is
/// recovered at once.
async fn wait_for_the_writer(dir: &std::path::Path) {
    let (done, partial) = (
        dir.join(recording::FILE_NAME),
        dir.join(recording::PARTIAL_NAME),
    );
    let deadline = tokio::time::Instant::now() + WRITER_WAIT;
    while tokio::time::Instant::now() < deadline {
        if tokio::fs::try_exists(&done).await.unwrap_or(false) {
            return;
        }
        let Some(since) = recording::WRITING_SINCE.get() else {
            return;
        };
        let fresh = match tokio::fs::metadata(&partial)
            .await
            .and_then(|m| m.modified())
        {
            Ok(t) => t >= *since && t.elapsed().is_ok_and(|age| age < WRITER_FRESH),
            Err(_) => false,
        };
        if !fresh {
            return;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}

/// How recently a `.partial` must have been written to count as still open.
const WRITER_FRESH: std::time::Duration = std::time::Duration::from_secs(5);
/// The longest a request waits for the writer to finish a recording.
const WRITER_WAIT: std::time::Duration = std::time::Duration::from_secs(5);
