//! The PACS send queue: the `pacs_sends` table, and the handle the server holds to add to it, read
//! a scan's send status and ask for a resend. The table is the queue, so a send that was queued,
//! or waiting for its next retry, when the server stopped goes out after the next start.
//!
//! ```text
//! results ready ──enqueue──▶ queued ──C-STORE ok──▶ sent
//!                              │  ▲ failure: attempts += 1, retry after the back-off
//!                              │  └──────────┘
//!                              └─ max_attempts reached, or a refusal retrying cannot change ──▶ failed
//! resend (operator): any of them ──▶ queued, attempts 0
//! ```
//! This module only touches the records; the sending is [`super::worker`]'s, on its own thread.
use super::config::PacsConfig;
use serde::Serialize;
use sqlx::SqlitePool;
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Mutex};
use utoipa::ToSchema;

/// Where a scan's results stand with the PACS.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum PacsState {
    /// No `[pacs]` table is configured.
    Disabled,
    /// Waiting to be sent, or for the next retry (`last_error` says why the last one failed).
    Queued,
    Sent,
    /// Given up (`last_error`); an operator can resend.
    Failed,
}

/// A scan's PACS send, as `GET /api/v1/scans/{id}` shows it.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct PacsStatus {
    pub state: PacsState,
    /// Attempts made since it was queued (or resent).
    pub attempts: i64,
    pub last_error: Option<String>,
}

impl PacsStatus {
    pub fn disabled() -> Self {
        PacsStatus {
            state: PacsState::Disabled,
            attempts: 0,
            last_error: None,
        }
    }
}

/// Why a resend was refused.
#[derive(Debug, thiserror::Error)]
pub enum ResendError {
    #[error("no PACS is configured ([pacs] table)")]
    Disabled,
    #[error("the scan's results are not ready")]
    NotReady,
    #[error(transparent)]
    Db(#[from] sqlx::Error),
}

/// The server's handle on the queue (cheap to clone). [`PacsQueue::disabled`] queues nothing.
#[derive(Clone, Default)]
pub struct PacsQueue {
    inner: Option<Arc<Inner>>,
}

struct Inner {
    cfg: PacsConfig,
    /// Wakes the worker when something was queued (it also looks by itself at the next due time).
    wake: Mutex<Sender<()>>,
}

/// One due send, as the worker takes it.
#[derive(Debug, Clone, sqlx::FromRow)]
pub struct DueSend {
    pub scan_id: i64,
    pub attempts: i64,
}

/// The UIDs of a send's annotated image and report.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SendUids {
    pub annotated_series: String,
    pub annotated_sop: String,
    pub sr_series: String,
    pub sr_sop: String,
}

/// Keeps `fresh` as the send's UIDs unless it has some already, and returns the kept ones.
pub async fn keep_uids(
    db: &SqlitePool,
    scan_id: i64,
    fresh: SendUids,
) -> Result<SendUids, sqlx::Error> {
    sqlx::query(
        "UPDATE pacs_sends SET annotated_series_uid = ?, annotated_sop_uid = ?,
             sr_series_uid = ?, sr_sop_uid = ?
         WHERE scan_id = ? AND annotated_sop_uid IS NULL",
    )
    .bind(&fresh.annotated_series)
    .bind(&fresh.annotated_sop)
    .bind(&fresh.sr_series)
    .bind(&fresh.sr_sop)
    .bind(scan_id)
    .execute(db)
    .await?;
    let (a, b, c, d): (String, String, String, String) = sqlx::query_as(
        "SELECT annotated_series_uid, annotated_sop_uid, sr_series_uid, sr_sop_uid
         FROM pacs_sends WHERE scan_id = ?",
    )
    .bind(scan_id)
    .fetch_one(db)
    .await?;
    Ok(SendUids {
        annotated_series: a,
        annotated_sop: b,
        sr_series: c,
        sr_sop: d,
    })
}

/// Seconds since the Unix epoch.
pub fn unix_now_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl PacsQueue {
    pub fn disabled() -> Self {
        PacsQueue { inner: None }
    }

    /// A queue for the configured PACS, and the receiving end of its wake-ups (for the worker).
    pub fn new(cfg: PacsConfig) -> (Self, Receiver<()>) {
        let (tx, rx) = channel();
        let inner = Inner {
            cfg,
            wake: Mutex::new(tx),
        };
        (
            PacsQueue {
                inner: Some(Arc::new(inner)),
            },
            rx,
        )
    }

    pub fn config(&self) -> Option<&PacsConfig> {
        self.inner.as_ref().map(|i| &i.cfg)
    }

    fn wake(&self) {
        if let Some(inner) = &self.inner {
            if let Ok(tx) = inner.wake.lock() {
                let _ = tx.send(());
            }
        }
    }

    /// Queues a scan whose results just became ready (nothing when no PACS is configured; a scan
    /// already queued or sent stays as it is).
    pub async fn enqueue(&self, db: &SqlitePool, scan_id: i64) -> Result<(), sqlx::Error> {
        if self.inner.is_none() {
            return Ok(());
        }
        sqlx::query(
            "INSERT INTO pacs_sends (scan_id, state) VALUES (?, 'queued')
             ON CONFLICT (scan_id) DO NOTHING",
        )
        .bind(scan_id)
        .execute(db)
        .await?;
        self.wake();
        Ok(())
    }

    /// A scan's send status: `disabled` without a PACS, `None` while there is nothing to send
    /// (its results are not ready).
    pub async fn status(
        &self,
        db: &SqlitePool,
        scan_id: i64,
    ) -> Result<Option<PacsStatus>, sqlx::Error> {
        let row: Option<(String, i64, Option<String>)> =
            sqlx::query_as("SELECT state, attempts, last_error FROM pacs_sends WHERE scan_id = ?")
                .bind(scan_id)
                .fetch_optional(db)
                .await?;
        Ok(match (row, self.inner.is_some()) {
            (Some((state, attempts, last_error)), enabled) => {
                let state = match state.as_str() {
                    "sent" => PacsState::Sent,
                    "failed" => PacsState::Failed,
                    // Queued, but nothing will send it while no PACS is configured.
                    _ if !enabled => PacsState::Disabled,
                    _ => PacsState::Queued,
                };
                Some(PacsStatus {
                    state,
                    attempts,
                    last_error,
                })
            }
            (None, false) => Some(PacsStatus::disabled()),
            (None, true) => None,
        })
    }

    /// Queues a scan's results again from attempt 0 (an operator's resend).
    pub async fn resend(&self, db: &SqlitePool, scan_id: i64) -> Result<PacsStatus, ResendError> {
        if self.inner.is_none() {
            return Err(ResendError::Disabled);
        }
        let ready: Option<String> =
            sqlx::query_scalar("SELECT status FROM scan_results WHERE scan_id = ?")
                .bind(scan_id)
                .fetch_optional(db)
                .await?;
        if ready.as_deref() != Some("ready") {
            return Err(ResendError::NotReady);
        }
        self.enqueue(db, scan_id).await?;
        sqlx::query(
            "UPDATE pacs_sends SET state = 'queued', attempts = 0, last_error = NULL,
                 next_attempt_at = ?, updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')
             WHERE scan_id = ?",
        )
        .bind(unix_now_s())
        .bind(scan_id)
        .execute(db)
        .await?;
        self.wake();
        Ok(self
            .status(db, scan_id)
            .await?
            .unwrap_or_else(PacsStatus::disabled))
    }
}

/// The oldest send due at `now_s`.
pub async fn next_due(db: &SqlitePool, now_s: f64) -> Result<Option<DueSend>, sqlx::Error> {
    sqlx::query_as(
        "SELECT scan_id, attempts FROM pacs_sends WHERE state = 'queued' AND next_attempt_at <= ?
         ORDER BY next_attempt_at, scan_id LIMIT 1",
    )
    .bind(now_s)
    .fetch_optional(db)
    .await
}

/// When the next queued send is due (unix s), if any is queued.
pub async fn next_due_at(db: &SqlitePool) -> Result<Option<f64>, sqlx::Error> {
    sqlx::query_scalar("SELECT MIN(next_attempt_at) FROM pacs_sends WHERE state = 'queued'")
        .fetch_one(db)
        .await
}

/// Records a send that the PACS confirmed.
pub async fn record_sent(
    db: &SqlitePool,
    scan_id: i64,
    destination: &str,
) -> Result<(), sqlx::Error> {
    let mut tx = db.begin().await?;
    sqlx::query(
        "UPDATE pacs_sends SET state = 'sent', attempts = attempts + 1, last_error = NULL,
             destination = ?, sent_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now'),
             updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')
         WHERE scan_id = ?",
    )
    .bind(destination)
    .bind(scan_id)
    .execute(&mut *tx)
    .await?;
    crate::audit::record(
        &mut *tx,
        &crate::audit::Actor::system(),
        "pacs_send",
        "scan",
        Some(scan_id),
        Some(serde_json::json!({"destination": destination})),
    )
    .await?;
    tx.commit().await
}

/// Records a failed attempt: queued again after the back-off, or `failed` when `final_` (a
/// refusal that a retry would only repeat) or when the attempts are used up. Returns the state.
pub async fn record_failure(
    db: &SqlitePool,
    cfg: &PacsConfig,
    send: &DueSend,
    error: &str,
    final_: bool,
) -> Result<PacsState, sqlx::Error> {
    let attempts = send.attempts + 1;
    let give_up = final_ || attempts >= i64::from(cfg.max_attempts);
    let next = unix_now_s() + cfg.retry_delay_s(u32::try_from(attempts).unwrap_or(u32::MAX));
    let state = if give_up {
        PacsState::Failed
    } else {
        PacsState::Queued
    };
    let mut tx = db.begin().await?;
    sqlx::query(
        "UPDATE pacs_sends SET state = ?, attempts = ?, last_error = ?, next_attempt_at = ?,
             updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')
         WHERE scan_id = ?",
    )
    .bind(if give_up { "failed" } else { "queued" })
    .bind(attempts)
    .bind(error)
    .bind(next)
    .bind(send.scan_id)
    .execute(&mut *tx)
    .await?;
    if give_up {
        crate::audit::record(
            &mut *tx,
            &crate::audit::Actor::system(),
            "pacs_failed",
            "scan",
            Some(send.scan_id),
            Some(serde_json::json!({"attempts": attempts, "error": error})),
        )
        .await?;
    }
    tx.commit().await?;
    Ok(state)
}
