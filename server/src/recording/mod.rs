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
//! Channels: message encoding `json`, schema encoding `jsonschema`; log and publish time are the
//! control thread's clock (s since the service started, as `t` of the telemetry), in ns; the
//! `sequence` of a per-tick message is the control tick's number, so a gap shows a lost tick.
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
//! left empty (the `sensor_msgs/JointState` convention for "not measured"), the wrench holds the
//! measured normal contact force only, and the setpoint the force reference only (the sample has
//! no pose reference).
use crate::robot::{LiveFrame, LiveSample, ScanEnded};
use base64::Engine;
use mcap::records::{MessageHeader, Metadata};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::BufWriter;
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

/// What the pump hands the writer.
pub enum Record {
    /// Consecutive telemetry samples (those of a scan only).
    Samples(Vec<LiveSample>),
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
                    if let Some(open) = self.recording(id) {
                        if let Err(e) = open.sample(s) {
                            self.fail(e);
                        }
                    }
                }
            }
            Record::Frame(f) => {
                if let Some(open) = self.recording(f.scan_id) {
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

    /// The open recording of `scan_id`, opening it (and closing another scan's) if needed; `None`
    /// if it cannot be opened (logged) or failed before.
    fn recording(&mut self, scan_id: i64) -> Option<&mut OpenRecording> {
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

/// Channel ids of one file.
struct Channels {
    joints: u16,
    pose: u16,
    wrench: u16,
    setpoint: u16,
    guidance: u16,
    tick: u16,
    image: u16,
    frame: u16,
}

struct OpenRecording {
    scan_id: i64,
    /// `None` once failed (or never opened).
    mcap: Option<mcap::Writer<BufWriter<File>>>,
    ch: Channels,
    buf: Vec<u8>,
    partial: PathBuf,
    dropped_at_open: u64,
    messages: u64,
    /// The scan's end, once reported.
    end: Option<ScanEnded>,
    last_flush: std::time::Instant,
}

impl OpenRecording {
    fn failed(scan_id: i64) -> Self {
        OpenRecording {
            scan_id,
            mcap: None,
            ch: Channels {
                joints: 0,
                pose: 0,
                wrench: 0,
                setpoint: 0,
                guidance: 0,
                tick: 0,
                image: 0,
                frame: 0,
            },
            buf: Vec::new(),
            partial: PathBuf::new(),
            dropped_at_open: 0,
            messages: 0,
            end: None,
            last_flush: std::time::Instant::now(),
        }
    }

    fn create(
        dir: &Path,
        scan_id: i64,
        control_period_s: f64,
        dropped_at_open: u64,
    ) -> Result<Self, RecordingError> {
        std::fs::create_dir_all(dir)?;
        let partial = dir.join(PARTIAL_NAME);
        let file = File::create(&partial)?;
        let opts = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("spinesweep ", env!("CARGO_PKG_VERSION")))
            // Compress on this thread: no zstd worker threads competing with the control thread.
            .compression_threads(0);
        let mut w = opts.create(BufWriter::with_capacity(1 << 16, file))?;
        let mut channel = |topic: &str, name: &str, schema: serde_json::Value| {
            let data = serde_json::to_vec(&schema)?;
            let sid = w.add_schema(name, "jsonschema", &data)?;
            Ok::<u16, RecordingError>(w.add_channel(sid, topic, "json", &BTreeMap::new())?)
        };
        let ch = Channels {
            joints: channel(
                "/joint_states",
                "spinesweep.JointState",
                schemas::joint_state(),
            )?,
            pose: channel(
                "/probe/pose",
                "foxglove.PoseInFrame",
                schemas::pose_in_frame(),
            )?,
            wrench: channel(
                "/probe/wrench",
                "spinesweep.ContactWrench",
                schemas::contact_wrench(),
            )?,
            setpoint: channel("/setpoint", "spinesweep.Setpoint", schemas::setpoint())?,
            guidance: channel(
                "/guidance",
                "spinesweep.GuidanceState",
                schemas::guidance_state(),
            )?,
            tick: channel(
                "/control/tick",
                "spinesweep.ControlTick",
                schemas::control_tick(),
            )?,
            image: channel(
                "/ultrasound/image",
                "foxglove.CompressedImage",
                schemas::compressed_image(),
            )?,
            frame: channel(
                "/ultrasound/frame",
                "spinesweep.UltrasoundFrame",
                schemas::ultrasound_frame(),
            )?,
        };
        let meta = BTreeMap::from([
            ("scan_id".to_string(), scan_id.to_string()),
            (
                "clock".to_string(),
                "control-thread time: seconds since the control service started".to_string(),
            ),
            ("control_period_s".to_string(), control_period_s.to_string()),
            ("joint_names".to_string(), JOINT_NAMES.join(",")),
            ("base_frame".to_string(), "base".to_string()),
        ]);
        w.write_metadata(&Metadata {
            name: "spinesweep.scan".into(),
            metadata: meta,
        })?;
        Ok(OpenRecording {
            scan_id,
            mcap: Some(w),
            ch,
            buf: Vec::with_capacity(1 << 16),
            partial,
            dropped_at_open,
            messages: 0,
            end: None,
            last_flush: std::time::Instant::now(),
        })
    }

    /// Ends the current chunk and hands it to the OS once a second, so that a killed process
    /// leaves all but the last second readable (zstd chunks are only readable whole).
    fn flush_if_due(&mut self) -> Result<(), RecordingError> {
        if let Some(w) = &mut self.mcap {
            if self.last_flush.elapsed() >= FLUSH_EVERY {
                w.flush()?;
                self.last_flush = std::time::Instant::now();
            }
        }
        Ok(())
    }

    fn write<T: Serialize>(
        &mut self,
        channel_id: u16,
        sequence: u32,
        t: f64,
        msg: &T,
    ) -> Result<(), RecordingError> {
        let Some(w) = &mut self.mcap else {
            return Ok(());
        };
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, msg)?;
        let ns = nanos(t);
        w.write_to_known_channel(
            &MessageHeader {
                channel_id,
                sequence,
                log_time: ns,
                publish_time: ns,
            },
            &self.buf,
        )?;
        self.messages += 1;
        Ok(())
    }

    fn sample(&mut self, s: &LiveSample) -> Result<(), RecordingError> {
        let ts = Time::of(s.t);
        let seq = s.seq as u32; // wraps after 200 days of 250 Hz ticks
        let empty: [f64; 0] = [];
        self.write(
            self.ch.joints,
            seq,
            s.t,
            &JointState {
                timestamp: ts,
                name: &JOINT_NAMES,
                position: &s.q,
                velocity: &empty,
                effort: &empty,
            },
        )?;
        self.write(
            self.ch.pose,
            seq,
            s.t,
            &PoseInFrame {
                timestamp: ts,
                frame_id: "base",
                pose: Pose::of(&s.position, &s.quaternion),
            },
        )?;
        self.write(
            self.ch.wrench,
            seq,
            s.t,
            &ContactWrench {
                timestamp: ts,
                frame_id: "probe",
                force_normal_n: s.force_measured_n,
            },
        )?;
        self.write(
            self.ch.setpoint,
            seq,
            s.t,
            &Setpoint {
                timestamp: ts,
                force_ref_n: s.force_ref_n,
            },
        )?;
        self.write(
            self.ch.guidance,
            seq,
            s.t,
            &GuidanceState {
                timestamp: ts,
                activity: &s.activity,
                lateral_offset_m: s.lateral_offset_m,
                progress: s.progress,
                eta_s: s.eta_s,
                fault_code: s.fault_code,
            },
        )?;
        self.write(
            self.ch.tick,
            seq,
            s.t,
            &ControlTick {
                timestamp: ts,
                seq: s.seq,
                update_us: s.update_us,
                dropped: s.dropped,
            },
        )
    }

    fn frame(&mut self, f: &LiveFrame) -> Result<(), RecordingError> {
        let ts = Time::of(f.t);
        self.write(
            self.ch.image,
            f.index,
            f.t,
            &CompressedImage {
                timestamp: ts,
                frame_id: "ultrasound",
                data: base64::engine::general_purpose::STANDARD.encode(&f.png),
                format: "png",
            },
        )?;
        self.write(
            self.ch.frame,
            f.index,
            f.t,
            &UltrasoundFrame {
                timestamp: ts,
                frame_id: "base",
                index: f.index,
                pose: Pose::of(&f.position, &f.quaternion),
                offset_m: f.offset_m,
                confident: f.confident,
            },
        )
    }

    /// Writes the end's metadata and the summary, then renames the file to its finished name.
    fn finish(&mut self, dropped: u64) -> Result<(), RecordingError> {
        let Some(mut w) = self.mcap.take() else {
            return Ok(());
        };
        let mut meta = BTreeMap::from([
            ("scan_id".to_string(), self.scan_id.to_string()),
            ("recording_dropped".to_string(), dropped.to_string()),
        ]);
        match &self.end {
            Some(e) => {
                meta.insert(
                    "outcome".into(),
                    serde_json::to_value(e.outcome)?
                        .as_str()
                        .unwrap_or("")
                        .to_string(),
                );
                meta.insert("reason".into(), e.reason.clone());
                meta.insert("figures".into(), e.figures.to_string());
            }
            None => {
                meta.insert("outcome".into(), "unfinished".into());
                meta.insert(
                    "reason".into(),
                    "the recording stopped before the scan ended".into(),
                );
            }
        }
        w.write_metadata(&Metadata {
            name: "spinesweep.scan_end".into(),
            metadata: meta,
        })?;
        w.finish()?;
        let file = w.into_inner().into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        let done = self.partial.with_file_name(FILE_NAME);
        std::fs::rename(&self.partial, &done)?;
        Ok(())
    }
}

fn nanos(t: f64) -> u64 {
    if t.is_finite() && t > 0.0 {
        (t * 1e9).round() as u64
    } else {
        0
    }
}

/// `{sec, nsec}` as Foxglove's `time`.
#[derive(Debug, Clone, Copy, Serialize)]
struct Time {
    sec: u64,
    nsec: u32,
}

impl Time {
    fn of(t: f64) -> Self {
        let ns = nanos(t);
        Time {
            sec: ns / 1_000_000_000,
            nsec: (ns % 1_000_000_000) as u32,
        }
    }
}

#[derive(Serialize)]
struct Vector3 {
    x: f64,
    y: f64,
    z: f64,
}

#[derive(Serialize)]
struct Quaternion {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

#[derive(Serialize)]
struct Pose {
    position: Vector3,
    orientation: Quaternion,
}

impl Pose {
    /// From a position and a `[w, x, y, z]` quaternion.
    fn of(p: &[f64; 3], q: &[f64; 4]) -> Self {
        Pose {
            position: Vector3 {
                x: p[0],
                y: p[1],
                z: p[2],
            },
            orientation: Quaternion {
                x: q[1],
                y: q[2],
                z: q[3],
                w: q[0],
            },
        }
    }
}

#[derive(Serialize)]
struct JointState<'a> {
    timestamp: Time,
    name: &'a [&'a str; 6],
    position: &'a [f64; 6],
    velocity: &'a [f64],
    effort: &'a [f64],
}

#[derive(Serialize)]
struct PoseInFrame<'a> {
    timestamp: Time,
    frame_id: &'a str,
    pose: Pose,
}

#[derive(Serialize)]
struct ContactWrench<'a> {
    timestamp: Time,
    frame_id: &'a str,
    force_normal_n: f64,
}

#[derive(Serialize)]
struct Setpoint {
    timestamp: Time,
    force_ref_n: f64,
}

#[derive(Serialize)]
struct GuidanceState<'a> {
    timestamp: Time,
    activity: &'a str,
    lateral_offset_m: f64,
    progress: f64,
    eta_s: f64,
    fault_code: u16,
}

#[derive(Serialize)]
struct ControlTick {
    timestamp: Time,
    seq: u64,
    update_us: f64,
    dropped: u64,
}

#[derive(Serialize)]
struct CompressedImage<'a> {
    timestamp: Time,
    frame_id: &'a str,
    /// Base64 in JSON, as the schema's `contentEncoding` says.
    data: String,
    format: &'a str,
}

#[derive(Serialize)]
struct UltrasoundFrame<'a> {
    timestamp: Time,
    frame_id: &'a str,
    index: u32,
    pose: Pose,
    offset_m: Option<f64>,
    confident: bool,
}

/// What a recording holds, read back.
#[derive(Debug, Clone, Serialize)]
pub struct Contents {
    /// Messages per topic.
    pub channels: BTreeMap<String, u64>,
    pub messages: u64,
    /// From the first to the last message's log time, s.
    pub duration_s: f64,
    /// Whether the whole file read (a `.partial` of a killed process ends early).
    pub complete: bool,
}

/// Reads a recording message by message (chunk CRCs checked). A file that ends early (a killed
/// process) gives what its complete chunks hold, with `complete: false`; `sink` sees each message.
/// Anything but an MCAP file is an error.
pub fn read(
    bytes: &[u8],
    mut sink: impl FnMut(&mcap::Message<'static>) -> Result<(), RecordingError>,
) -> Result<Contents, RecordingError> {
    use mcap::read::Options;
    if !bytes.starts_with(mcap::MAGIC) {
        return Err(RecordingError::NotMcap);
    }
    let stream = mcap::MessageStream::new_with_options(
        bytes,
        Options::IgnoreEndMagic | Options::ValidateChunkCrcs,
    )?;
    let mut channels = BTreeMap::new();
    let (mut first, mut last, mut messages) = (u64::MAX, 0u64, 0u64);
    let mut complete = true;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                tracing::debug!(error = %e, messages, "the recording ends early");
                complete = false;
                break;
            }
        };
        sink(&m)?;
        *channels.entry(m.channel.topic.clone()).or_insert(0) += 1;
        first = first.min(m.log_time);
        last = last.max(m.log_time);
        messages += 1;
    }
    if complete && mcap::read::footer(bytes).is_err() {
        complete = false;
    }
    Ok(Contents {
        channels,
        messages,
        duration_s: if messages > 0 {
            (last - first) as f64 * 1e-9
        } else {
            0.0
        },
        complete,
    })
}

/// Re-encodes the readable messages of `bytes` into a new, whole MCAP file written to `out` (for a
/// `.partial` left by a killed process).
pub fn recover<W: std::io::Write + std::io::Seek>(
    bytes: &[u8],
    out: W,
) -> Result<Contents, RecordingError> {
    let mut w = mcap::WriteOptions::new()
        .library(concat!("spinesweep ", env!("CARGO_PKG_VERSION")))
        .compression_threads(0)
        .create(out)?;
    let contents = read(bytes, |m| Ok(w.write(m)?))?;
    w.write_metadata(&Metadata {
        name: "spinesweep.recovered".into(),
        metadata: BTreeMap::from([(
            "note".to_string(),
            "re-encoded from the complete chunks of a recording that was never finished"
                .to_string(),
        )]),
    })?;
    w.finish()?;
    let mut out = w.into_inner();
    out.flush()?;
    Ok(contents)
}

/// The JSON schemas of the channels (draft 2020-12 style, as Foxglove's own).
mod schemas {
    use serde_json::{json, Value};

    fn time() -> Value {
        json!({"type": "object", "title": "time", "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}})
    }

    fn pose() -> Value {
        json!({"title": "foxglove.Pose", "type": "object", "properties": {
            "position": {"title": "foxglove.Vector3", "type": "object", "properties": {
                "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}},
            "orientation": {"title": "foxglove.Quaternion", "type": "object", "properties": {
                "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"},
                "w": {"type": "number"}}}}})
    }

    fn numbers(description: &str) -> Value {
        json!({"type": "array", "items": {"type": "number"}, "description": description})
    }

    pub fn joint_state() -> Value {
        json!({"title": "spinesweep.JointState", "type": "object",
            "description": "Joint positions of the arm (sensor_msgs/JointState layout); empty velocity or effort: not measured",
            "properties": {
                "timestamp": time(),
                "name": {"type": "array", "items": {"type": "string"}},
                "position": numbers("rad"),
                "velocity": numbers("rad/s"),
                "effort": numbers("N·m")}})
    }

    pub fn pose_in_frame() -> Value {
        json!({"title": "foxglove.PoseInFrame", "type": "object",
            "description": "A timestamped pose for an object or reference frame in 3D space",
            "properties": {
                "timestamp": time(),
                "frame_id": {"type": "string"},
                "pose": pose()}})
    }

    pub fn contact_wrench() -> Value {
        json!({"title": "spinesweep.ContactWrench", "type": "object",
            "description": "Measured contact force of the probe on the skin along the probe's axis (the telemetry carries this component only)",
            "properties": {
                "timestamp": time(),
                "frame_id": {"type": "string"},
                "force_normal_n": {"type": ["number", "null"], "description": "N"}}})
    }

    pub fn setpoint() -> Value {
        json!({"title": "spinesweep.Setpoint", "type": "object",
            "description": "The controller's contact-force reference",
            "properties": {
                "timestamp": time(),
                "force_ref_n": {"type": ["number", "null"], "description": "N"}}})
    }

    pub fn guidance_state() -> Value {
        json!({"title": "spinesweep.GuidanceState", "type": "object",
            "description": "Scan phase and the guidance's filtered lateral offset of the spinous process",
            "properties": {
                "timestamp": time(),
                "activity": {"type": "string", "enum": ["idle", "transit", "zeroing", "approach", "settle", "sweep", "lift", "safe", "demonstrate"]},
                "lateral_offset_m": {"type": ["number", "null"]},
                "progress": {"type": ["number", "null"], "minimum": 0, "maximum": 1},
                "eta_s": {"type": ["number", "null"]},
                "fault_code": {"type": "integer", "description": "0: no fault"}}})
    }

    pub fn control_tick() -> Value {
        json!({"title": "spinesweep.ControlTick", "type": "object",
            "description": "One control tick: its number, the controller update's compute time, and samples the control thread could not publish",
            "properties": {
                "timestamp": time(),
                "seq": {"type": "integer"},
                "update_us": {"type": ["number", "null"]},
                "dropped": {"type": "integer"}}})
    }

    pub fn compressed_image() -> Value {
        json!({"title": "foxglove.CompressedImage", "type": "object",
            "description": "A compressed image",
            "properties": {
                "timestamp": time(),
                "frame_id": {"type": "string", "description": "Frame of reference for the image"},
                "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
                "format": {"type": "string", "description": "Image format"}}})
    }

    pub fn ultrasound_frame() -> Value {
        json!({"title": "spinesweep.UltrasoundFrame", "type": "object",
            "description": "Where an ultrasound frame was taken (probe pose in the base frame) and what the spinous-process detector found",
            "properties": {
                "timestamp": time(),
                "frame_id": {"type": "string"},
                "index": {"type": "integer"},
                "pose": pose(),
                "offset_m": {"type": ["number", "null"]},
                "confident": {"type": "boolean"}}})
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(seq: u64, t: f64, scan_id: Option<i64>) -> LiveSample {
        LiveSample {
            seq,
            t,
            scan_id,
            activity: "sweep".into(),
            fault_code: 0,
            q: [0.1; 6],
            position: [0.3, 0.0, 0.2],
            quaternion: [1.0, 0.0, 0.0, 0.0],
            force_measured_n: 9.5,
            force_ref_n: 10.0,
            lateral_offset_m: 0.001,
            progress: 0.5,
            eta_s: 3.0,
            update_us: 120.0,
            dropped: 0,
        }
    }

    fn temp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("spinesweep-rec-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_scan_is_written_whole_and_reads_back_channel_by_channel() {
        let dir = temp("whole");
        let mut w = Writer {
            data_dir: dir.clone(),
            control_period_s: 0.004,
            dropped: Arc::new(AtomicU64::new(0)),
            open: None,
            closed: BTreeSet::new(),
        };
        let samples: Vec<_> = (0..100)
            .map(|i| sample(i, 1.0 + i as f64 * 0.004, Some(7)))
            .collect();
        w.apply(Record::Samples(samples));
        w.apply(Record::Frame(LiveFrame {
            scan_id: 7,
            index: 0,
            t: 1.2,
            position: [0.3, 0.0, 0.2],
            quaternion: [1.0, 0.0, 0.0, 0.0],
            offset_m: None,
            confident: false,
            png: b"\x89PNG\r\n\x1a\nrest".to_vec(),
            detection: control::detector::Detection::default(),
            width: 0,
            height: 0,
            pixels: Vec::new(),
            sweep: Some(true),
        }));
        assert!(scan_dir(&dir, 7).join(PARTIAL_NAME).exists());
        w.apply(Record::Ended(ScanEnded {
            scan_id: 7,
            outcome: crate::robot::ScanOutcome::Completed,
            reason: "done".into(),
            figures: serde_json::json!({"duration_s": 0.4}),
        }));
        // A last sample of the scan overtaken by its end is still recorded; the next sample of no
        // scan closes the file, and nothing more is written for that scan.
        w.apply(Record::Samples(vec![
            sample(100, 1.4, Some(7)),
            sample(101, 1.404, None),
            sample(102, 1.408, Some(7)),
        ]));
        let path = scan_dir(&dir, 7).join(FILE_NAME);
        assert!(!scan_dir(&dir, 7).join(PARTIAL_NAME).exists());
        let bytes = std::fs::read(&path).expect("finished file");
        let mut image = None;
        let c = read(&bytes, |m| {
            if m.channel.topic == "/ultrasound/image" {
                image = Some(serde_json::from_slice::<serde_json::Value>(&m.data)?);
            }
            Ok(())
        })
        .expect("reads");
        assert!(c.complete);
        for topic in [
            "/joint_states",
            "/probe/pose",
            "/probe/wrench",
            "/setpoint",
            "/guidance",
            "/control/tick",
        ] {
            assert_eq!(c.channels[topic], 101, "{topic}");
        }
        assert_eq!(c.channels["/ultrasound/image"], 1);
        assert_eq!(c.channels["/ultrasound/frame"], 1);
        assert_eq!(c.messages, 101 * 6 + 2);
        assert!((c.duration_s - 0.4).abs() < 1e-9, "{}", c.duration_s);
        let image = image.expect("an image");
        assert_eq!(image["format"], "png");
        assert_eq!(
            image["timestamp"],
            serde_json::json!({"sec": 1, "nsec": 200_000_000})
        );
        let png = base64::engine::general_purpose::STANDARD
            .decode(image["data"].as_str().expect("base64"))
            .expect("decodes");
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_recording_cut_short_is_recovered_from_its_complete_chunks() {
        let dir = temp("cut");
        let mut w = Writer {
            data_dir: dir.clone(),
            control_period_s: 0.004,
            dropped: Arc::new(AtomicU64::new(0)),
            open: None,
            closed: BTreeSet::new(),
        };
        // Enough ticks for several 1 MiB chunks.
        for k in 0..40u64 {
            let batch = (0..500)
                .map(|i| sample(k * 500 + i, (k * 500 + i) as f64 * 0.004, Some(3)))
                .collect();
            w.apply(Record::Samples(batch));
        }
        // A kill: the writer never finishes; what reached the disk is the partial file.
        if let Some(open) = &mut w.open {
            if let Some(m) = &mut open.mcap {
                m.flush().expect("flush");
            }
        }
        let partial = std::fs::read(scan_dir(&dir, 3).join(PARTIAL_NAME)).expect("partial");
        let cut = &partial[..partial.len() * 3 / 4];
        let out = dir.join("recovered.mcap");
        let c = recover(cut, BufWriter::new(File::create(&out).expect("out"))).expect("recovers");
        assert!(!c.complete);
        assert!(
            c.messages > 0 && c.messages < 40 * 500 * 6,
            "{}",
            c.messages
        );
        let again = read(&std::fs::read(&out).expect("out"), |_| Ok(())).expect("reads");
        assert!(again.complete);
        assert_eq!(again.messages, c.messages);
        assert!(matches!(
            read(b"PNG or anything", |_| Ok(())),
            Err(RecordingError::NotMcap)
        ));
        let none = read(&partial[..16], |_| Ok(())).expect("a cut header reads");
        assert_eq!((none.messages, none.complete), (0, false));
        std::mem::forget(w); // as a killed process: no finish
        let _ = std::fs::remove_dir_all(&dir);
    }
}
