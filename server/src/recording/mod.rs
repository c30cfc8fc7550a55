//! MCAP recordings of scans (issue 11): every telemetry sample of a scan (one per control tick) and
//! every ultrasound frame, as JSON channels that Foxglove and the `mcap` tools open.
//!
//! A scan's recording is `<data_dir>/scans/<id>/recording.mcap`. It is written as
//! `recording.mcap.partial` and renamed when the scan ends (or the server stops), so the finished
//! name always means a whole file with its summary and indexes. A killed process leaves the
//! `.partial`, whose complete chunks [`read`] still reads (and `spinesweep export mcap` recovers).
//!
//! Threads: the live pump hands batches of samples and frames to a bounded channel; one writer
//! thread (`spinesweep-mcap`) encodes and writes them. Neither the control thread nor an async
//! worker touches the disk here. When the channel is full a batch is dropped and counted
//! ([`Recorder::dropped`], the `spinesweep_recording_dropped_total` metric and the file's
//! `spinesweep.scan_end` metadata) — except at `speed = "max"`, a simulated clock, where the pump
//! waits for room instead (and the control thread waits for the pump), so nothing is lost.
//!
//! Channels: message encoding `json`, schema encoding `jsonschema`; log and publish time are ns
//! since the Unix epoch, as MCAP tools expect: the wall clock when the recording opened at its
//! first record, then the control thread's clock from there (metadata `epoch_ns_at_control_t0`
//! maps them back to the telemetry's `t`); the `sequence` of a per-tick message is the control
//! tick's number, so a gap shows a lost tick.
//!
//! | topic               | schema                      | rate                              |
//! |---------------------|-----------------------------|-----------------------------------|
//! | `/joint_states`     | `spinesweep.JointState`     | every control tick                |
//! | `/probe/pose`       | `foxglove.PoseInFrame`      | every control tick                |
//! | `/probe/wrench`     | `spinesweep.ContactWrench`  | every control tick                |
//! | `/setpoint`         | `spinesweep.Setpoint`       | every control tick                |
//! | `/guidance`         | `spinesweep.GuidanceState`  | every control tick                |
//! | `/control/tick`     | `spinesweep.ControlTick`    | every control tick                |
//! | `/ultrasound/image` | `foxglove.CompressedImage`  | every frame (PNG)                 |
//! | `/ultrasound/frame` | `spinesweep.UltrasoundFrame`| every frame (pose and detection)  |
//!
//! What the telemetry sample does not carry is not invented: joint velocities and torques are
//! left empty (the `sensor_msgs/JointState` convention for "not measured"), and the setpoint holds
//! the force reference only (the sample has no pose reference). The wrench is the FT300's whole
//! reading (force and torque, `foxglove.Vector3`-style, sensor frame `ft300`) beside the
//! controller's estimate of the contact force along the probe's axis.
//!
//! Files: this one has the pump's side ([`Recorder`]) and the writer thread's state; `file` one
//! scan's open MCAP file and its messages, `schemas` the channels' JSON schemas, `reader` reading
//! a recording back ([`read`], [`recover`]).
mod file;
mod reader;
mod schemas;
#[cfg(test)]
mod tests;

pub use reader::{read, recover, Contents};

use crate::robot::{LiveFrame, Sample, ScanEnded};
use file::OpenRecording;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use tokio::sync::mpsc;

/// The file name of a finished recording inside the scan's directory.
pub const FILE_NAME: &str = "recording.mcap";
/// The file name while it is being written (and after a kill).
pub const PARTIAL_NAME: &str = "recording.mcap.partial";

/// Joint names of the xArm 6 URDF, in telemetry order.
pub const JOINT_NAMES: [&str; 6] = ["joint1", "joint2", "joint3", "joint4", "joint5", "joint6"];

/// Batches waiting for the writer: at the realtime 250 Hz the pump sends one batch of 1–2 samples
/// every 5 ms, so this is about 5 s of slack for a stalled disk.
const QUEUE: usize = 1024;

/// At most this much wall time between chunks written out: what a killed process can lose.
const FLUSH_EVERY: std::time::Duration = std::time::Duration::from_secs(1);

/// The scan directory of a scan, relative to the data directory (as `scans.files_dir`).
pub fn scan_dir(data_dir: &Path, scan_id: i64) -> PathBuf {
    data_dir.join("scans").join(scan_id.to_string())
}

/// When this process's first recording writer started: a `.partial` written since is (or was) this
/// process's own, one written before it was left by a process that is gone.
pub static WRITING_SINCE: std::sync::OnceLock<std::time::SystemTime> = std::sync::OnceLock::new();

/// What the pump hands the writer.
pub enum Record {
    /// Consecutive telemetry samples (those of a scan only).
    Samples(Vec<Sample>),
    Frame(LiveFrame),
    /// The scan ended: its file is finished and renamed.
    Ended(ScanEnded),
}

/// The sending side, owned by the live pump. Dropping it finishes every open recording and joins
/// the writer thread.
pub struct Recorder {
    tx: Option<mpsc::Sender<Record>>,
    wait_when_full: bool,
    dropped: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Recorder {
    /// Starts the writer thread. `wait_when_full`: wait for room rather than drop (the simulated
    /// clock). `dropped` counts the samples and frames lost to a full queue (shared with the
    /// metrics).
    pub fn start(
        data_dir: PathBuf,
        control_period_s: f64,
        wait_when_full: bool,
        dropped: Arc<AtomicU64>,
    ) -> std::io::Result<Self> {
        WRITING_SINCE.get_or_init(std::time::SystemTime::now);
        let (tx, rx) = mpsc::channel(QUEUE);
        let counter = dropped.clone();
        let thread = std::thread::Builder::new()
            .name("spinesweep-mcap".into())
            .spawn(move || {
                Writer {
                    data_dir,
                    control_period_s,
                    dropped: counter,
                    open: None,
                    closed: BTreeSet::new(),
                }
                .run(rx)
            })?;
        Ok(Recorder {
            tx: Some(tx),
            wait_when_full,
            dropped,
            thread: Some(thread),
        })
    }

    /// Hands a record to the writer: waits for room at the simulated clock, else drops it when
    /// the queue is full (counted).
    pub async fn send(&self, record: Record) {
        let Some(tx) = &self.tx else { return };
        if self.wait_when_full {
            // An error means the writer is gone (it logged why): nothing more to do.
            let _ = tx.send(record).await;
            return;
        }
        if let Err(mpsc::error::TrySendError::Full(r)) = tx.try_send(record) {
            let n = match &r {
                Record::Samples(s) => s.len() as u64,
                Record::Frame(_) => 1,
                Record::Ended(e) => {
                    // The end must not be lost (the file would stay partial): wait for it.
                    let id = e.scan_id;
                    if tx.send(r).await.is_err() {
                        tracing::error!(scan = id, "the recording writer is gone");
                    }
                    return;
                }
            };
            self.dropped.fetch_add(n, Ordering::Relaxed);
        }
    }

    /// Samples and frames dropped so far because the writer was behind.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        // Closing the channel makes the writer finish its files and return.
        self.tx.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Why a recording could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("MCAP: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("JSON: {0}")]
    Json(#[from] serde_json::Error),
    #[error("not an MCAP file")]
    NotMcap,
}

/// The writer thread's state: at most one open recording (one scan runs at a time).
struct Writer {
    data_dir: PathBuf,
    control_period_s: f64,
    dropped: Arc<AtomicU64>,
    open: Option<OpenRecording>,
    /// Scans whose file is finished: what still comes for them is ignored (never a second file).
    closed: BTreeSet<i64>,
}

impl Writer {
    fn run(mut self, mut rx: mpsc::Receiver<Record>) {
        while let Some(record) = rx.blocking_recv() {
            self.apply(record);
        }
        if let Some(open) = self.open.take() {
            if open.end.is_none() {
                tracing::info!(
                    scan = open.scan_id,
                    "the server stopped during the scan: its recording is finished as it stands"
                );
            }
            self.close(open);
        }
    }

    fn apply(&mut self, record: Record) {
        match record {
            Record::Samples(samples) => {
                for s in &samples {
                    let Some(id) = s.scan_id else {
                        // The loop has moved on from the scan: an end that came before its last
                        // samples can now close the file.
                        if self.open.as_ref().is_some_and(|o| o.end.is_some()) {
                            if let Some(open) = self.open.take() {
                                self.close(open);
                            }
                        }
                        continue;
                    };
                    if let Some(open) = self.recording(id, s.t) {
                        if let Err(e) = open.sample(s) {
                            self.fail(e);
                        }
                    }
                }
            }
            Record::Frame(f) => {
                if let Some(open) = self.recording(f.scan_id, f.t) {
                    if let Err(e) = open.frame(&f) {
                        self.fail(e);
                    }
                }
            }
            Record::Ended(e) => {
                // Closed at the first sample after the scan (the end may overtake its last
                // samples on the way here), or when the server stops.
                if let Some(open) = self.open.as_mut().filter(|o| o.scan_id == e.scan_id) {
                    open.end = Some(e);
                }
            }
        }
        if let Some(Err(e)) = self.open.as_mut().map(OpenRecording::flush_if_due) {
            self.fail(e);
        }
    }

    /// The open recording of `scan_id`, opening it (and closing another scan's) if needed at a
    /// record of control-thread time `t`; `None` if it cannot be opened (logged) or failed before.
    fn recording(&mut self, scan_id: i64, t: f64) -> Option<&mut OpenRecording> {
        if self.closed.contains(&scan_id) {
            return None;
        }
        if self.open.as_ref().is_some_and(|o| o.scan_id != scan_id) {
            if let Some(other) = self.open.take() {
                // The previous scan's end never came (it cannot happen in order, but a file must
                // not stay open for ever).
                self.close(other);
            }
        }
        if self.open.is_none() {
            let dir = scan_dir(&self.data_dir, scan_id);
            match OpenRecording::create(
                &dir,
                scan_id,
                self.control_period_s,
                self.dropped.load(Ordering::Relaxed),
                t,
            ) {
                Ok(o) => self.open = Some(o),
                Err(e) => {
                    tracing::error!(scan = scan_id, error = %e, "cannot start the scan's recording");
                    // A placeholder that swallows this scan's records, so the error is logged once.
                    self.open = Some(OpenRecording::failed(scan_id));
                }
            }
        }
        self.open.as_mut().filter(|o| o.mcap.is_some())
    }

    fn fail(&mut self, e: RecordingError) {
        if let Some(open) = &mut self.open {
            tracing::error!(scan = open.scan_id, error = %e, "writing the scan's recording; it stops here");
            // Keep what was written: finish the file as it stands.
            let id = open.scan_id;
            let o = std::mem::replace(open, OpenRecording::failed(id));
            self.finish_file(o);
        }
    }

    fn close(&mut self, open: OpenRecording) {
        self.closed.insert(open.scan_id);
        if open.mcap.is_some() {
            self.finish_file(open);
        }
    }

    fn finish_file(&self, mut open: OpenRecording) {
        let id = open.scan_id;
        let dropped = self
            .dropped
            .load(Ordering::Relaxed)
            .saturating_sub(open.dropped_at_open);
        match open.finish(dropped) {
            Ok(()) => tracing::info!(
                scan = id,
                messages = open.messages,
                dropped,
                "scan recording written"
            ),
            Err(e) => tracing::error!(scan = id, error = %e, "finishing the scan's recording"),
        }
    }
}
