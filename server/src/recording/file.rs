//! One scan's MCAP file while it is written: its channels, the messages of a telemetry sample and
//! of a frame (Foxglove's and spinesweep's JSON shapes), and the end's metadata and summary.
use super::{schemas, RecordingError, FILE_NAME, FLUSH_EVERY, JOINT_NAMES, PARTIAL_NAME};
use crate::robot::{LiveFrame, Sample, ScanEnded};
use base64::Engine;
use mcap::records::{MessageHeader, Metadata};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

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

pub(super) struct OpenRecording {
    pub(super) scan_id: i64,
    /// `None` once failed (or never opened).
    pub(super) mcap: Option<mcap::Writer<BufWriter<File>>>,
    ch: Channels,
    buf: Vec<u8>,
    partial: PathBuf,
    pub(super) dropped_at_open: u64,
    pub(super) messages: u64,
    /// The scan's end, once reported.
    pub(super) end: Option<ScanEnded>,
    last_flush: std::time::Instant,
    /// Unix time (ns) of control-thread time 0: log times are this plus the sample's `t`.
    epoch_ns_at_t0: i128,
}

impl OpenRecording {
    pub(super) fn failed(scan_id: i64) -> Self {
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
            epoch_ns_at_t0: 0,
        }
    }

    /// Opens the file at the scan's first record, of control-thread time `first_t` (s).
    pub(super) fn create(
        dir: &Path,
        scan_id: i64,
        control_period_s: f64,
        dropped_at_open: u64,
        first_t: f64,
    ) -> Result<Self, RecordingError> {
        // MCAP tools (Foxglove's among them) read log times as ns since the Unix epoch. The
        // control thread's clock counts from the service's start, and at `speed = "max"` runs
        // faster than the wall: anchor it to the wall clock once, at the first record, so that
        // the file starts at the time it was recorded and keeps the control thread's spacing.
        let now_ns = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i128);
        let epoch_ns_at_t0 = now_ns - signed_nanos(first_t);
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
                "log times in ns since the Unix epoch: the wall clock at the recording's first \
                 record, then the control thread's time (at speed = max a simulated clock)"
                    .to_string(),
            ),
            (
                "epoch_ns_at_control_t0".to_string(),
                epoch_ns_at_t0.to_string(),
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
            epoch_ns_at_t0,
        })
    }

    /// Ends the current chunk and hands it to the OS once a second, so that a killed process
    /// leaves all but the last second readable (zstd chunks are only readable whole).
    pub(super) fn flush_if_due(&mut self) -> Result<(), RecordingError> {
        if let Some(w) = &mut self.mcap {
            if self.last_flush.elapsed() >= FLUSH_EVERY {
                w.flush()?;
                self.last_flush = std::time::Instant::now();
            }
        }
        Ok(())
    }

    /// Log time of control-thread time `t`, ns since the Unix epoch.
    fn log_time_ns(&self, t: f64) -> u64 {
        (self.epoch_ns_at_t0 + signed_nanos(t)).clamp(0, u64::MAX as i128) as u64
    }

    fn write<T: Serialize>(
        &mut self,
        channel_id: u16,
        sequence: u32,
        ns: u64,
        msg: &T,
    ) -> Result<(), RecordingError> {
        let Some(w) = &mut self.mcap else {
            return Ok(());
        };
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, msg)?;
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

    pub(super) fn sample(&mut self, s: &Sample) -> Result<(), RecordingError> {
        let ns = self.log_time_ns(s.t);
        let ts = Time::of(ns);
        let seq = s.seq as u32; // wraps after 200 days of 250 Hz ticks
        let empty: [f64; 0] = [];
        self.write(
            self.ch.joints,
            seq,
            ns,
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
            ns,
            &PoseInFrame {
                timestamp: ts,
                frame_id: "base",
                pose: Pose::of(&s.position, &s.quaternion),
            },
        )?;
        self.write(
            self.ch.wrench,
            seq,
            ns,
            &ContactWrench {
                timestamp: ts,
                frame_id: "ft300",
                force: Vector3::of(&s.ft_wrench[..3]),
                torque: Vector3::of(&s.ft_wrench[3..]),
                force_normal_n: s.force_measured_n,
            },
        )?;
        self.write(
            self.ch.setpoint,
            seq,
            ns,
            &Setpoint {
                timestamp: ts,
                force_ref_n: s.force_ref_n,
            },
        )?;
        self.write(
            self.ch.guidance,
            seq,
            ns,
            &GuidanceState {
                timestamp: ts,
                activity: s.activity.name(),
                lateral_offset_m: s.lateral_offset_m,
                progress: s.progress,
                eta_s: s.eta_s,
                fault_code: s.fault_code,
            },
        )?;
        self.write(
            self.ch.tick,
            seq,
            ns,
            &ControlTick {
                timestamp: ts,
                seq: s.seq,
                update_us: s.update_us,
                dropped: s.dropped,
            },
        )
    }

    pub(super) fn frame(&mut self, f: &LiveFrame) -> Result<(), RecordingError> {
        let ns = self.log_time_ns(f.t);
        let ts = Time::of(ns);
        self.write(
            self.ch.image,
            f.index,
            ns,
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
            ns,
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
    pub(super) fn finish(&mut self, dropped: u64) -> Result<(), RecordingError> {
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

/// `t` s in ns (0 when not finite).
fn signed_nanos(t: f64) -> i128 {
    if t.is_finite() {
        (t * 1e9).round() as i128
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
    fn of(ns: u64) -> Self {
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

impl Vector3 {
    fn of(v: &[f64]) -> Self {
        Vector3 {
            x: v[0],
            y: v[1],
            z: v[2],
        }
    }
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
    /// The sensor's frame, which `force` and `torque` are in.
    frame_id: &'a str,
    /// The FT300's reading, N and N·m.
    force: Vector3,
    torque: Vector3,
    /// The controller's estimate of the contact force along the probe's axis, N.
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
