//! `serve`'s graceful shutdown (SIGTERM, SIGINT): the running scan or demonstration is stopped
//! through the control thread, and the server waits for its safe state to run to the end (force
//! ramped to zero, probe backed off) before it exits: an xArm in servo mode holds its last target,
//! so a loop that simply stopped would leave the probe pressed into the patient.
//!
//! The scan is recorded `aborted` with the reason [`REASON`]. `interrupted` stays what a process
//! that was killed leaves (the next start finds the scan still `running`).
use crate::abort::{Stopped, Task};
use crate::api::scans;
use crate::audit::{self, Actor};
use crate::AppState;
use std::time::{Duration, Instant};

/// The reason recorded for a scan the shutdown aborted.
pub const REASON: &str = "server shutdown";

/// The safe state's duration from the controller's configuration: the force ramp, then the
/// back-off at the retract speed.
pub fn safe_state_duration(safe: &control::controller::SafeConfig) -> Duration {
    Duration::from_secs_f64(safe.back_off_s())
}

/// What the shutdown stopped, and whether the ends were recorded within the bound.
#[derive(Debug, Clone, PartialEq)]
pub struct SafeStop {
    pub stopped: Vec<Stopped>,
    /// Every stopped task's end was recorded (its safe state over) within the bound.
    pub ended: bool,
    pub waited: Duration,
}

/// Stops whatever runs on the control thread, records it, and waits up to `bound` (the safe state's
/// duration plus a margin) for the end to be recorded. From its first line no new scan or
/// demonstration starts.
pub async fn safe_stop(state: &AppState, bound: Duration) -> SafeStop {
    let t0 = Instant::now();
    state.activity.close();
    let mut ends = state.activity.ends();
    let before = *ends.borrow_and_update();
    let task = state.activity.running();
    let mut stopped = Vec::new();
    stopped.extend(state.abort_lane.abort(REASON).await.ok());
    // A start between its robot command and its record holds the control lock: once it is ours no
    // start is in flight, and a scan that one started after the first abort is stopped here.
    let lock_wait = Duration::from_millis(state.cfg.command_timeout_ms) + Duration::from_secs(1);
    let guard = tokio::time::timeout(lock_wait, state.scan_control.lock()).await;
    stopped.extend(state.abort_lane.abort(REASON).await.ok());
    let task = state.activity.running().or(task);
    drop(guard);
    for s in &stopped {
        if let Err(e) = record(state, *s, task).await {
            tracing::error!(error = %e, "recording the shutdown's abort");
        }
    }
    let want = before + stopped.len() as u64;
    let left = bound.saturating_sub(t0.elapsed());
    let ended = tokio::time::timeout(left, ends.wait_for(|&n| n >= want))
        .await
        .is_ok_and(|r| r.is_ok());
    SafeStop {
        stopped,
        ended,
        waited: t0.elapsed(),
    }
}

/// The record of what the shutdown stopped: a scan `aborted` with [`REASON`]; for a
/// demonstration, an audit row (its end is recorded when the control thread reports it).
async fn record(
    state: &AppState,
    stopped: Stopped,
    task: Option<Task>,
) -> Result<(), crate::error::ApiError> {
    match (stopped, task) {
        (Stopped::Scan, Some(Task::Scan { scan_id, .. })) => {
            record_scan(state, Some(scan_id)).await
        }
        (Stopped::Scan, _) => record_scan(state, None).await,
        (Stopped::Demonstration, t) => {
            let demo_id = match t {
                Some(Task::Demonstration { demo_id }) => Some(demo_id),
                _ => None,
            };
            audit::record(
                &state.db,
                &Actor::system(),
                "stop",
                "demonstration",
                demo_id,
                Some(serde_json::json!({"reason": REASON})),
            )
            .await?;
            Ok(())
        }
    }
}

/// `scan_id`, or the scan the records say is running.
async fn record_scan(state: &AppState, scan_id: Option<i64>) -> Result<(), crate::error::ApiError> {
    let id = match scan_id {
        Some(id) => Some(id),
        None => {
            sqlx::query_scalar("SELECT id FROM scans WHERE state = 'running' LIMIT 1")
                .fetch_optional(&state.db)
                .await?
        }
    };
    let Some(id) = id else {
        tracing::warn!("the shutdown stopped a scan the records do not know");
        return Ok(());
    };
    // `created` for a start whose record came after the first abort.
    let scan = scans::load(&state.db, id).await?;
    scans::record_abort(
        &state.db,
        id,
        scan.state,
        &Actor::system(),
        REASON,
        Some(Stopped::Scan),
    )
    .await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_safe_state_lasts_the_ramp_and_the_back_off() {
        let safe = control::controller::SafeConfig::default();
        // 0.5 s ramp, 20 mm at 20 mm/s.
        assert_eq!(safe_state_duration(&safe), Duration::from_millis(1500));
    }
}
