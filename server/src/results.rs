//! A scan's results, made while it runs: the sweep's frames are compounded into a volume as they
//! arrive (`control::recon::Reconstructor`, on a worker thread of its own: neither the control
//! thread nor the async workers do this work), and when the scan ends the volume is finished
//! (hole filling), projected to the coronal image, measured (the curves), written under the scan's
//! data directory (`scans/{id}/results/`: `coronal.png`, `coronal_annotated.png`, `volume.mha`) and
//! recorded in `scan_results`.
//!
//! # Which frames count
//! Only sweep frames are compounded. A frame does not say which phase it was taken in, so the
//! telemetry does: the control thread publishes each tick's sample after its update, and takes a
//! frame in the next tick's read, so a frame at `t` is a sweep frame exactly when the last sample
//! before `t` says `sweep`, i.e. when `t_sweep_first < t ≤ t_after_sweep` (the first sample of the
//! sweep and the first one after it). A frame whose time the telemetry has not reached yet waits.
//! A frame that says it itself ([`LiveFrame::sweep`]) is taken at its word.
//!
//! # The grid
//! The volume grows while the scan runs, so its grid is fixed before the first frame: it encloses
//! the planned sweep on the configured phantom (the same surface model the control thread plans
//! the scan on), from the scan's start height over its length, the probe up to
//! [`PLAN_LATERAL_TOLERANCE_M`] either side of the spinous-process line, from 5 mm above the skin
//! to 20 mm pressed into it, upright and along the skin's normal. Pixels that still fall outside
//! are counted (`pixels_outside`) and reported with the results.
//!
//! Scans that end other than completed get no results (`failed`, with the reason): a partial sweep
//! would give a coronal image and angles of part of the spine that could be mistaken for the whole.
use crate::config::ServerConfig;
use crate::pacs::queue::PacsQueue;
use crate::robot::{Activity, LiveFrame, Sample, ScanEnded, ScanOutcome};
use control::detector::Detection;
use control::phantom::{Phantom, ProbePlacement};
use control::recon::{
    Grid, ProbeCalibration, ReconConfig, ReconFile, Reconstruction, Reconstructor,
};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use sqlx::SqlitePool;
use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// How far either side of the spinous-process line the planned grid reaches, m: the guidance keeps
/// the probe within a few millimetres of the line, and a scan starts at most 30 mm off it (the
/// control thread's limit) only to be pulled onto it within the first centimetres.
pub const PLAN_LATERAL_TOLERANCE_M: f64 = 0.012;

/// Frames waiting for the worker: a bounded hand-off (the pump blocks on it, off the async
/// workers, so nothing is dropped here; at a simulated clock the control thread then waits).
const QUEUE_FRAMES: usize = 32;

/// The results side of the server: a handle the live pump feeds (samples, frames, ends). Cheap to
/// clone; [`Results::disabled`] ignores everything (servers and tests without reconstruction).
#[derive(Clone, Default)]
pub struct Results {
    inner: Option<Arc<Inner>>,
}

struct Inner {
    timelines: Mutex<HashMap<i64, Timeline>>,
    tx: SyncSender<Msg>,
}

/// What the telemetry has told about one scan's sweep.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Timeline {
    /// Time of the latest sample seen.
    clock: f64,
    /// First sample in the sweep; first sample after it.
    sweep_first: Option<f64>,
    after_sweep: Option<f64>,
}

impl Timeline {
    fn observe(&mut self, t: f64, sweeping: bool) {
        self.clock = self.clock.max(t);
        match (sweeping, self.sweep_first, self.after_sweep) {
            (true, None, _) => self.sweep_first = Some(t),
            (false, Some(_), None) => self.after_sweep = Some(t),
            _ => {}
        }
    }

    /// Whether a frame at `t` is a sweep frame; `None` while the telemetry has not told yet.
    fn is_sweep(&self, t: f64) -> Option<bool> {
        if let Some(end) = self.after_sweep {
            if t > end {
                return Some(false);
            }
        }
        if t > self.clock {
            return None;
        }
        Some(match self.sweep_first {
            Some(first) => t > first,
            None => false,
        })
    }
}

enum Msg {
    Frame(Box<FrameIn>),
    End { end: ScanEnded, at: Instant },
}

struct FrameIn {
    scan_id: i64,
    index: u32,
    t: f64,
    pose: Isometry3<f64>,
    detection: Detection,
    size: (usize, usize),
    pixels: Vec<u8>,
    sweep: Option<bool>,
}

impl Results {
    /// Nothing is reconstructed.
    pub fn disabled() -> Self {
        Results { inner: None }
    }

    /// Starts the worker thread for the server of `cfg` (its phantom, and the `[reconstruction]`
    /// and `[probe_calibration]` tables of the configuration file's text), and marks results
    /// left pending by a previous run as failed. Call from inside the tokio runtime.
    pub async fn start(
        cfg: &ServerConfig,
        config_text: &str,
        db: SqlitePool,
        pacs: PacsQueue,
    ) -> Result<Self, String> {
        let (recon, calib) = recon_settings(config_text)?;
        let phantom = Phantom::from_file(&cfg.phantom)
            .map_err(|e| format!("{}: {e}", cfg.phantom.display()))?;
        let stale = sqlx::query(
            "UPDATE scan_results SET status = 'failed',
                 reason = 'the server stopped before the reconstruction was finished',
                 updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')
             WHERE status = 'pending'",
        )
        .execute(&db)
        .await
        .map_err(|e| e.to_string())?;
        if stale.rows_affected() > 0 {
            tracing::warn!(
                scans = stale.rows_affected(),
                "results left pending by the previous run marked failed"
            );
        }
        let (tx, rx) = sync_channel(QUEUE_FRAMES);
        let inner = Arc::new(Inner {
            timelines: Mutex::new(HashMap::new()),
            tx,
        });
        let worker = Worker {
            rx,
            shared: Arc::downgrade(&inner),
            rt: tokio::runtime::Handle::current(),
            db,
            data_dir: cfg.data_dir.clone(),
            phantom,
            recon,
            calib,
            scans: HashMap::new(),
            pacs,
        };
        std::thread::Builder::new()
            .name("results".into())
            .spawn(move || worker.run())
            .map_err(|e| format!("starting the results thread: {e}"))?;
        Ok(Results { inner: Some(inner) })
    }

    /// A telemetry sample (every one, before any downsampling). Never blocks for long: a short
    /// uncontended lock.
    pub fn on_sample(&self, s: &Sample) {
        let (Some(inner), Some(scan_id)) = (&self.inner, s.scan_id) else {
            return;
        };
        if let Ok(mut map) = inner.timelines.lock() {
            map.entry(scan_id)
                .or_default()
                .observe(s.t, s.activity == Activity::Sweep);
        }
    }

    /// A frame: its pixels are taken (the frame keeps its PNG). Blocks while the worker is
    /// [`QUEUE_FRAMES`] frames behind: call it off the async workers.
    pub fn on_frame(&self, f: &mut LiveFrame) {
        let Some(inner) = &self.inner else { return };
        let p = Vector3::from(f.position);
        let [w, x, y, z] = f.quaternion;
        let pose = Isometry3::from_parts(
            Translation3::from(p),
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)),
        );
        let msg = FrameIn {
            scan_id: f.scan_id,
            index: f.index,
            t: f.t,
            pose,
            detection: f.detection,
            size: (f.width, f.height),
            pixels: std::mem::take(&mut f.pixels),
            sweep: f.sweep,
        };
        let _ = inner.tx.send(Msg::Frame(Box::new(msg)));
    }

    /// A scan's end, after its last frame. Blocks like [`Results::on_frame`].
    pub fn on_end(&self, e: &ScanEnded) {
        let Some(inner) = &self.inner else { return };
        let _ = inner.tx.send(Msg::End {
            end: e.clone(),
            at: Instant::now(),
        });
    }
}

/// The `[reconstruction]` and `[probe_calibration]` tables of a configuration file (both optional,
/// each checked strictly); without them the defaults of the simulated probe and detector.
pub fn recon_settings(config_text: &str) -> Result<(ReconConfig, ProbeCalibration), String> {
    #[derive(serde::Deserialize)]
    struct Tables {
        #[serde(default)]
        reconstruction: Option<toml::Value>,
        #[serde(default)]
        probe_calibration: Option<toml::Value>,
    }
    let t: Tables = toml::from_str(config_text).map_err(|e| e.message().to_string())?;
    let mut doc = toml::Table::new();
    let recon_given = t.reconstruction.is_some();
    if let Some(v) = t.reconstruction {
        doc.insert("reconstruction".into(), v);
    }
    if let Some(v) = t.probe_calibration {
        doc.insert("probe_calibration".into(), v);
    }
    let text = toml::to_string(&doc).map_err(|e| e.to_string())?;
    let mut file = ReconFile::from_toml_str(&text).map_err(|e| e.to_string())?;
    if !doc.contains_key("probe_calibration") {
        file.probe_calibration = ProbeCalibration::from_geometry(
            &control::ultrasound::UltrasoundConfig::default().geometry,
        );
    }
    if !recon_given {
        file.reconstruction.detection_threshold =
            control::detector::DetectorConfig::default().threshold;
    }
    Ok((file.reconstruction, file.probe_calibration))
}

/// The grid that encloses a planned sweep on `phantom` from `start_s_m` over `length_m` (see the
/// module docs).
pub fn planned_grid(
    phantom: &Phantom,
    start_s_m: f64,
    length_m: f64,
    calib: &ProbeCalibration,
    frame_size: (usize, usize),
    cfg: &ReconConfig,
) -> Result<Grid, control::recon::ReconError> {
    let end = (start_s_m + length_m).min(phantom.spine_length_m());
    let steps = ((end - start_s_m) / 0.005).ceil().max(1.0) as usize;
    let nominal = phantom.probe_pose(&ProbePlacement::default()).rotation;
    let mut poses = Vec::with_capacity((steps + 1) * 12);
    for k in 0..=steps {
        let s = start_s_m + (end - start_s_m) * k as f64 / steps as f64;
        for lateral in [-PLAN_LATERAL_TOLERANCE_M, 0.0, PLAN_LATERAL_TOLERANCE_M] {
            let (_, normal) = phantom
                .surface()
                .skin_point(phantom.lateral_offset_m(s) + lateral, s);
            let z = nominal * Vector3::z();
            let along_normal =
                UnitQuaternion::rotation_between(&z, &-normal).map_or(nominal, |r| r * nominal);
            for press_m in [-0.005, 0.02] {
                let p = phantom.probe_pose(&ProbePlacement {
                    s_m: s,
                    lateral_m: lateral,
                    press_m,
                    ..Default::default()
                });
                poses.push(p);
                poses.push(Isometry3::from_parts(p.translation, along_normal));
            }
        }
    }
    Grid::enclosing(&poses, calib, frame_size, cfg.voxel_m, cfg.margin_m)
}

/// One scan's reconstruction in progress.
struct ScanRecon {
    rec: Option<Reconstructor>,
    /// Why this scan cannot give results, once known (the frames are then dropped).
    broken: Option<String>,
    frames: Vec<(Isometry3<f64>, Detection)>,
    pending: VecDeque<Box<FrameIn>>,
    first_index: Option<u32>,
    last_index: u32,
    compound: Duration,
}

struct Worker {
    rx: Receiver<Msg>,
    shared: std::sync::Weak<Inner>,
    rt: tokio::runtime::Handle,
    db: SqlitePool,
    data_dir: PathBuf,
    phantom: Phantom,
    recon: ReconConfig,
    calib: ProbeCalibration,
    scans: HashMap<i64, ScanRecon>,
    /// Ready results are queued for the PACS.
    pacs: PacsQueue,
}

impl Worker {
    fn run(mut self) {
        loop {
            match self.rx.recv_timeout(Duration::from_millis(50)) {
                Ok(Msg::Frame(f)) => self.frame(f),
                Ok(Msg::End { end, at }) => self.end(end, at),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => return,
            }
            let ids: Vec<i64> = self.scans.keys().copied().collect();
            for id in ids {
                self.drain(id, false);
            }
        }
    }

    fn timeline(&self, scan_id: i64) -> Timeline {
        self.shared
            .upgrade()
            .and_then(|i| {
                i.timelines
                    .lock()
                    .ok()
                    .and_then(|m| m.get(&scan_id).copied())
            })
            .unwrap_or_default()
    }

    fn frame(&mut self, f: Box<FrameIn>) {
        let id = f.scan_id;
        if !self.scans.contains_key(&id) {
            let (rec, broken) = match self.begin(id, f.size) {
                Ok(r) => (Some(r), None),
                Err(why) => {
                    tracing::error!(scan = id, %why, "cannot reconstruct the scan");
                    (None, Some(why))
                }
            };
            let state = ScanRecon {
                rec,
                broken,
                frames: Vec::new(),
                pending: VecDeque::new(),
                first_index: None,
                last_index: 0,
                compound: Duration::ZERO,
            };
            self.scans.insert(id, state);
            let db = self.db.clone();
            if let Err(e) = self.rt.block_on(mark_pending(&db, id)) {
                tracing::error!(scan = id, error = %e, "recording pending results");
            }
        }
        if let Some(s) = self.scans.get_mut(&id) {
            if s.broken.is_none() {
                s.pending.push_back(f);
            }
        }
        self.drain(id, false);
    }

    /// A reconstruction on the planned grid for a scan.
    fn begin(&self, scan_id: i64, frame_size: (usize, usize)) -> Result<Reconstructor, String> {
        let db = self.db.clone();
        let row: Option<(f64, Option<f64>)> = self
            .rt
            .block_on(
                sqlx::query_as("SELECT start_mm, length_mm FROM scans WHERE id = ?")
                    .bind(scan_id)
                    .fetch_optional(&db),
            )
            .map_err(|e| e.to_string())?;
        let (start_mm, length_mm) = row.ok_or("the scan is not in the records")?;
        let start_s = start_mm / 1000.0;
        let length = length_mm.map_or(self.phantom.spine_length_m() - start_s, |l| l / 1000.0);
        let grid = planned_grid(
            &self.phantom,
            start_s,
            length,
            &self.calib,
            frame_size,
            &self.recon,
        )
        .map_err(|e| e.to_string())?;
        Reconstructor::new(grid, self.recon, self.calib, frame_size).map_err(|e| e.to_string())
    }

    /// Compounds the scan's waiting frames whose phase is known (`closing`: the scan has ended,
    /// so a frame the telemetry never reached is not a sweep frame).
    fn drain(&mut self, scan_id: i64, closing: bool) {
        let tl = self.timeline(scan_id);
        let Some(s) = self.scans.get_mut(&scan_id) else {
            return;
        };
        while let Some(f) = s.pending.front() {
            let sweep = match f.sweep.or_else(|| tl.is_sweep(f.t)) {
                Some(v) => v,
                None if closing => false,
                None => break,
            };
            let Some(f) = s.pending.pop_front() else {
                break;
            };
            if !sweep || s.broken.is_some() {
                continue;
            }
            let Some(rec) = s.rec.as_mut() else { continue };
            let t0 = Instant::now();
            match rec.add_frame(&f.pose, &f.pixels) {
                Ok(()) => {
                    s.frames.push((f.pose, f.detection));
                    s.first_index.get_or_insert(f.index);
                    s.last_index = f.index;
                }
                Err(e) => s.broken = Some(format!("frame {}: {e}", f.index)),
            }
            s.compound += t0.elapsed();
        }
    }

    fn end(&mut self, e: ScanEnded, at: Instant) {
        let id = e.scan_id;
        self.drain(id, true);
        let state = self.scans.remove(&id);
        if let Some(inner) = self.shared.upgrade() {
            if let Ok(mut m) = inner.timelines.lock() {
                m.remove(&id);
            }
        }
        let outcome = self.finish(id, &e, state, at);
        let db = self.db.clone();
        let stored = self.rt.block_on(store(&db, id, &outcome));
        match (&outcome, stored) {
            (_, Err(err)) => tracing::error!(scan = id, error = %err, "recording results"),
            (Finished::Ready(r), Ok(())) => {
                tracing::info!(
                    scan = id,
                    frames = r.frames,
                    curves = r.curves.len(),
                    ready_after_end_s = r.ready_after_end_s,
                    "results ready"
                );
                if let Err(e) = self.rt.block_on(self.pacs.enqueue(&db, id)) {
                    tracing::error!(scan = id, error = %e, "queueing the results for the PACS");
                }
            }
            (Finished::Failed(why), Ok(())) => tracing::warn!(scan = id, %why, "no results"),
        }
    }

    fn finish(&self, id: i64, e: &ScanEnded, state: Option<ScanRecon>, at: Instant) -> Finished {
        if e.outcome != ScanOutcome::Completed {
            let outcome = match e.outcome {
                ScanOutcome::Aborted => "aborted",
                _ => "faulted",
            };
            return Finished::Failed(format!(
                "the scan {outcome} ({}): results are made from complete sweeps only",
                e.reason
            ));
        }
        let Some(s) = state else {
            return Finished::Failed("no frame of the scan reached the reconstruction".into());
        };
        if let Some(why) = s.broken {
            return Finished::Failed(format!("the reconstruction failed: {why}"));
        }
        let Some(rec) = s.rec else {
            return Finished::Failed("the reconstruction failed".into());
        };
        if s.frames.is_empty() {
            return Finished::Failed("no sweep frame reached the reconstruction".into());
        }
        let pixels_outside = rec.pixels_outside();
        let expected = s
            .first_index
            .map_or(0, |first| (s.last_index - first) as usize + 1);
        let frames_missing = expected.saturating_sub(s.frames.len());
        let r = Reconstruction::from_reconstructor(rec, &s.frames, &self.recon);
        let rel = format!("scans/{id}/results");
        if let Err(why) = r.write_outputs(&self.data_dir.join(&rel)) {
            return Finished::Failed(format!("writing the results: {why}"));
        }
        Finished::Ready(Box::new(Ready {
            curves: r.curve_summaries(),
            voxels: r.volume.grid.dims,
            voxel_mm: r.volume.grid.spacing * 1e3,
            frames: s.frames.len(),
            frames_missing,
            pixels_outside,
            vertebrae_found: r.measurement.vertebrae.len(),
            coronal_png: format!("{rel}/{}", control::recon::CORONAL_PNG),
            annotated_png: format!("{rel}/{}", control::recon::CORONAL_ANNOTATED_PNG),
            volume_mha: format!("{rel}/{}", control::recon::VOLUME_MHA),
            compound_s: s.compound.as_secs_f64(),
            finish_s: r.total_s,
            ready_after_end_s: at.elapsed().as_secs_f64(),
        }))
    }
}

enum Finished {
    Ready(Box<Ready>),
    Failed(String),
}

struct Ready {
    curves: Vec<control::recon::CurveSummary>,
    voxels: [usize; 3],
    voxel_mm: f64,
    frames: usize,
    frames_missing: usize,
    pixels_outside: u64,
    vertebrae_found: usize,
    coronal_png: String,
    annotated_png: String,
    volume_mha: String,
    compound_s: f64,
    finish_s: f64,
    ready_after_end_s: f64,
}

async fn mark_pending(db: &SqlitePool, scan_id: i64) -> Result<(), sqlx::Error> {
    sqlx::query(
        "INSERT INTO scan_results (scan_id, status) VALUES (?, 'pending')
         ON CONFLICT (scan_id) DO UPDATE SET status = 'pending', reason = NULL,
             updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')",
    )
    .bind(scan_id)
    .execute(db)
    .await
    .map(|_| ())
}

async fn store(db: &SqlitePool, scan_id: i64, f: &Finished) -> Result<(), sqlx::Error> {
    match f {
        Finished::Failed(why) => {
            sqlx::query(
                "INSERT INTO scan_results (scan_id, status, reason) VALUES (?, 'failed', ?)
                 ON CONFLICT (scan_id) DO UPDATE SET status = 'failed', reason = excluded.reason,
                     updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')",
            )
            .bind(scan_id)
            .bind(why)
            .execute(db)
            .await?;
        }
        Finished::Ready(r) => {
            let curves = serde_json::to_string(&r.curves)
                .map_err(|e| sqlx::Error::Protocol(e.to_string()))?;
            let voxels = serde_json::to_string(&r.voxels)
                .map_err(|e| sqlx::Error::Protocol(e.to_string()))?;
            sqlx::query(
                "INSERT INTO scan_results (scan_id, status, curves, voxels, voxel_mm, frames,
                     frames_missing, pixels_outside, vertebrae_found, coronal_png, annotated_png,
                     volume_mha, compound_s, finish_s, ready_after_end_s)
                 VALUES (?, 'ready', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)
                 ON CONFLICT (scan_id) DO UPDATE SET status = 'ready', reason = NULL,
                     curves = excluded.curves, voxels = excluded.voxels,
                     voxel_mm = excluded.voxel_mm, frames = excluded.frames,
                     frames_missing = excluded.frames_missing,
                     pixels_outside = excluded.pixels_outside,
                     vertebrae_found = excluded.vertebrae_found,
                     coronal_png = excluded.coronal_png, annotated_png = excluded.annotated_png,
                     volume_mha = excluded.volume_mha, compound_s = excluded.compound_s,
                     finish_s = excluded.finish_s, ready_after_end_s = excluded.ready_after_end_s,
                     updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')",
            )
            .bind(scan_id)
            .bind(curves)
            .bind(voxels)
            .bind(r.voxel_mm)
            .bind(r.frames as i64)
            .bind(r.frames_missing as i64)
            .bind(r.pixels_outside as i64)
            .bind(r.vertebrae_found as i64)
            .bind(&r.coronal_png)
            .bind(&r.annotated_png)
            .bind(&r.volume_mha)
            .bind(r.compound_s)
            .bind(r.finish_s)
            .bind(r.ready_after_end_s)
            .execute(db)
            .await?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{recon_settings, Timeline};

    #[test]
    fn the_reconstruction_tables_are_optional_and_strict() {
        let (cfg, calib) = recon_settings("[server]\nbind = \"127.0.0.1:0\"\n").expect("defaults");
        assert_eq!(
            cfg.detection_threshold,
            control::detector::DetectorConfig::default().threshold
        );
        assert_eq!(
            calib,
            control::recon::ProbeCalibration::from_geometry(
                &control::ultrasound::UltrasoundConfig::default().geometry
            )
        );
        let (cfg, _) = recon_settings("[reconstruction]\nvoxel_m = 0.001\n").expect("voxel");
        assert_eq!(cfg.voxel_m, 0.001);
        let e = recon_settings("[reconstruction]\nvoxel_mm = 1.0\n").expect_err("unknown field");
        assert!(e.contains("voxel_mm"), "{e}");
        let e = recon_settings("[reconstruction]\nvoxel_m = 1.0\n").expect_err("out of range");
        assert!(e.contains("reconstruction.voxel_m"), "{e}");
    }

    #[test]
    fn a_frame_counts_when_the_sample_before_it_says_sweep() {
        let mut tl = Timeline::default();
        tl.observe(1.0, false);
        assert_eq!(tl.is_sweep(1.0), Some(false));
        assert_eq!(tl.is_sweep(1.5), None, "the telemetry has not reached it");
        tl.observe(2.0, true); // the first sweep sample: published after tick 2.0's update
        assert_eq!(
            tl.is_sweep(2.0),
            Some(false),
            "taken in tick 2.0's read, before it"
        );
        tl.observe(2.004, true);
        assert_eq!(tl.is_sweep(2.004), Some(true));
        tl.observe(5.0, false); // the first sample after the sweep
        assert_eq!(tl.is_sweep(5.0), Some(true), "read while still sweeping");
        assert_eq!(tl.is_sweep(5.004), Some(false));
        assert_eq!(
            tl.is_sweep(9.0),
            Some(false),
            "after the sweep, known without telemetry"
        );
        tl.observe(6.0, true); // a sweep never starts twice in one scan
        assert_eq!(tl.is_sweep(5.5), Some(false));
    }
}
