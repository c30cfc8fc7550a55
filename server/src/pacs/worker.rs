//! The PACS thread: takes the oldest due send from the queue, builds the scan's instances, stores
//! them in one association, and records the outcome (sent, or the error and the next retry). It
//! is a thread of its own with blocking network I/O under timeouts, so a slow or absent PACS holds
//! up neither a scan, nor a request, nor tokio's workers or blocking pool.
use super::config::PacsConfig;
use super::queue::{self, DueSend, PacsQueue, PacsState};
use super::scu::{self, StoreError, StoreTarget};
use sqlx::SqlitePool;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::time::Duration;

/// The longest the thread sleeps without looking at the queue (a send queued by another process
/// on the same database, or a clock step).
const IDLE_LOOK_S: f64 = 30.0;

/// Starts the PACS thread of `queue` (nothing when it is disabled). Call from inside the tokio
/// runtime; the thread ends when the queue's last handle is dropped.
pub fn spawn(
    queue: &PacsQueue,
    wake: Receiver<()>,
    db: SqlitePool,
    data_dir: PathBuf,
) -> Result<(), String> {
    let Some(cfg) = queue.config().cloned() else {
        return Ok(());
    };
    let target = store_target(&cfg)?;
    let worker = Worker {
        cfg,
        target,
        wake,
        db,
        data_dir,
        rt: tokio::runtime::Handle::current(),
    };
    std::thread::Builder::new()
        .name("pacs".into())
        .spawn(move || worker.run())
        .map(|_| ())
        .map_err(|e| format!("starting the PACS thread: {e}"))
}

/// The association's parameters from the `[pacs]` table (the TLS files read here, at start, so a
/// missing certificate stops `serve` instead of failing every send).
pub fn store_target(cfg: &PacsConfig) -> Result<StoreTarget, String> {
    let tls = match &cfg.tls {
        None => None,
        Some(t) => {
            let name = t.server_name.clone().unwrap_or_else(|| cfg.host.clone());
            Some((Arc::new(crate::tls::client_config(t)?), name))
        }
    };
    Ok(StoreTarget {
        address: format!("{}:{}", cfg.host, cfg.port),
        called_ae_title: cfg.called_ae_title.clone(),
        calling_ae_title: cfg.calling_ae_title.clone(),
        timeout: Duration::from_secs_f64(cfg.timeout_s),
        tls,
    })
}

struct Worker {
    cfg: PacsConfig,
    target: StoreTarget,
    wake: Receiver<()>,
    db: SqlitePool,
    data_dir: PathBuf,
    rt: tokio::runtime::Handle,
}

impl Worker {
    fn run(self) {
        tracing::info!(destination = %self.cfg.destination(), "PACS sending on");
        loop {
            let due = self
                .rt
                .block_on(queue::next_due(&self.db, queue::unix_now_s()));
            match due {
                Ok(Some(send)) => self.attempt(&send),
                Ok(None) => {
                    let next = self
                        .rt
                        .block_on(queue::next_due_at(&self.db))
                        .ok()
                        .flatten();
                    let wait_s = next
                        .map_or(IDLE_LOOK_S, |t| t - queue::unix_now_s())
                        .clamp(0.05, IDLE_LOOK_S);
                    match self.wake.recv_timeout(Duration::from_secs_f64(wait_s)) {
                        Ok(()) | Err(RecvTimeoutError::Timeout) => {}
                        Err(RecvTimeoutError::Disconnected) => return,
                    }
                }
                Err(e) => {
                    tracing::error!(error = %e, "reading the PACS queue");
                    std::thread::sleep(Duration::from_secs(1));
                }
            }
        }
    }

    fn attempt(&self, send: &DueSend) {
        let id = send.scan_id;
        let outcome = self
            .build(id)
            .and_then(|items| scu::store_all(&self.target, &items).map(|()| items.len()));
        let recorded = match &outcome {
            Ok(n) => {
                tracing::info!(scan = id, instances = n, destination = %self.cfg.destination(),
                    "results stored in the PACS");
                self.rt
                    .block_on(queue::record_sent(&self.db, id, &self.cfg.destination()))
                    .map(|()| PacsState::Sent)
            }
            Err(e) => {
                let final_ = matches!(e, StoreError::Permanent(_));
                let r = self.rt.block_on(queue::record_failure(
                    &self.db,
                    &self.cfg,
                    send,
                    &e.to_string(),
                    final_,
                ));
                match &r {
                    Ok(PacsState::Failed) => {
                        tracing::error!(scan = id, error = %e, "PACS send failed; not retried")
                    }
                    _ => tracing::warn!(scan = id, error = %e, attempt = send.attempts + 1,
                        "PACS send failed; will retry"),
                }
                r
            }
        };
        if let Err(e) = recorded {
            tracing::error!(scan = id, error = %e, "recording the PACS send");
            std::thread::sleep(Duration::from_secs(1));
        }
    }

    /// The scan's instances. A scan whose results cannot be made into DICOM fails for good: a
    /// retry would build the same.
    fn build(&self, scan_id: i64) -> Result<Vec<scu::StoreItem>, StoreError> {
        self.rt.block_on(async {
            let fresh = super::objects::fresh_uids().map_err(StoreError::Transient)?;
            let uids = queue::keep_uids(&self.db, scan_id, fresh)
                .await
                .map_err(|e| StoreError::Transient(format!("the records: {e}")))?;
            super::objects::for_scan(&self.db, &self.data_dir, scan_id, &uids)
                .await
                .map_err(StoreError::Permanent)
        })
    }
}
