//! The pump: it drains the control thread's telemetry and events, keeps the records (telemetry
//! at the live rate, frames, scan and demonstration ends, the MCAP recording) and sends the live
//! messages to the hub ([`crate::live::LiveHub`]).
use crate::api::scans::{self, ScanState};
use crate::audit::{self, Actor};
use crate::error::ApiResult;
use crate::live::LiveMsg;
use crate::recording::{Record, Recorder};
use crate::robot::{LiveFrame, RobotEvent, Sample, ScanEnded};
use crate::AppState;
use std::time::{Duration, Instant};

/// Starts the pump: every 5 ms it drains the telemetry cursor (downsampled to the live rate) and
/// the events, writes telemetry rows every 200 ms, and records scan ends.
pub fn spawn_pump(state: AppState) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move { pump(state).await })
}

async fn pump(state: AppState) {
    let mut cursor = state.robot.subscribe();
    let recorder = start_recorder(&state);
    let period_s = 1.0 / state.cfg.live_rate_hz;
    let frame_period_s = 1.0 / state.cfg.live_frames_per_s;
    let mut last_emit_t = f64::NEG_INFINITY;
    let mut last_frame_t = f64::NEG_INFINITY;
    let mut rows: Vec<Sample> = Vec::with_capacity(64);
    let mut last_flush = Instant::now();
    let mut tick = tokio::time::interval(Duration::from_millis(5));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tick.tick().await;
        // Every tick's sample goes to the metrics and the MCAP recorder, before the live rate's
        // decimation.
        let mut recorded = Vec::new();
        while let Some(s) = cursor.next() {
            state.results.on_sample(&s);
            state.metrics.observe_sample(&s);
            if recorder.is_some() {
                recorded.push(s);
            }
            if s.t < last_emit_t {
                last_emit_t = f64::NEG_INFINITY; // a new clock (a restarted simulation)
            }
            if s.t - last_emit_t + 1e-9 < period_s {
                continue;
            }
            last_emit_t = s.t;
            if let Ok(json) = sample_json(&s) {
                state.live.send(LiveMsg::Text {
                    scan_id: s.scan_id,
                    json: json.into(),
                });
            }
            if s.scan_id.is_some() {
                rows.push(s);
            }
        }
        if let (Some(r), false) = (&recorder, recorded.is_empty()) {
            r.send(Record::Samples(recorded)).await;
        }
        let mut ends = Vec::new();
        // Frames are PNG-encoded as they are taken, and handed to the reconstruction (which may
        // block while it catches up): off the async workers.
        let robot = state.robot.clone();
        let results = state.results.clone();
        let events = tokio::task::spawn_blocking(move || {
            let mut v = Vec::new();
            while v.len() < 64 {
                match robot.next_event() {
                    Some(mut e) => {
                        match &mut e {
                            RobotEvent::Frame(f) => results.on_frame(f),
                            RobotEvent::Ended(end) => results.on_end(end),
                            RobotEvent::DemoEnded(_) => {}
                        }
                        v.push(e)
                    }
                    None => break,
                }
            }
            v
        })
        .await
        .unwrap_or_default();
        for ev in events {
            match ev {
                RobotEvent::Frame(f) => {
                    if let Some(r) = &recorder {
                        r.send(Record::Frame(f.clone())).await;
                    }
                    let broadcast =
                        f.t - last_frame_t + 1e-9 >= frame_period_s || f.t < last_frame_t;
                    if broadcast {
                        last_frame_t = f.t;
                    }
                    if let Err(e) = store_frame(&state, f, broadcast).await {
                        tracing::error!(error = %e, "storing a frame");
                    }
                }
                RobotEvent::Ended(e) => ends.push(e),
                RobotEvent::DemoEnded(d) => {
                    let demo_id = d.demo_id;
                    if let Err(err) = crate::api::demonstrations::record_end(&state, d).await {
                        tracing::error!(error = %err, "recording a demonstration's end");
                    }
                    state.activity.demonstration_ended(demo_id);
                }
            }
        }
        if !rows.is_empty()
            && (last_flush.elapsed() >= Duration::from_millis(200) || !ends.is_empty())
        {
            if let Err(e) = store_rows(&state, &rows).await {
                tracing::error!(error = %e, "storing telemetry");
            }
            rows.clear();
            last_flush = Instant::now();
        }
        for e in ends {
            if let Some(r) = &recorder {
                r.send(Record::Ended(e.clone())).await;
            }
            let scan_id = e.scan_id;
            if let Err(err) = record_end(&state, e).await {
                tracing::error!(error = %err, "recording a scan's end");
            }
            state.activity.scan_ended(scan_id);
        }
    }
}

/// The MCAP writer of every scan (`None` if its thread cannot start: logged, scans still run).
fn start_recorder(state: &AppState) -> Option<Recorder> {
    match Recorder::start(
        state.cfg.data_dir.clone(),
        state.cfg.control_period_s(),
        state.cfg.speed == control::rt::Speed::Max,
        state.metrics.recording_dropped.clone(),
    ) {
        Ok(r) => Some(r),
        Err(e) => {
            tracing::error!(error = %e, "cannot start the MCAP recorder: scans are not recorded");
            None
        }
    }
}

fn sample_json(s: &Sample) -> Result<String, serde_json::Error> {
    // `{"type":"sample",` + the sample's own fields.
    let body = serde_json::to_string(s)?;
    Ok(format!("{{\"type\":\"sample\",{}", &body[1..]))
}

async fn store_rows(state: &AppState, rows: &[Sample]) -> Result<(), sqlx::Error> {
    let mut tx = state.db.begin().await?;
    for s in rows {
        let Some(scan_id) = s.scan_id else { continue };
        sqlx::query(
            "INSERT OR IGNORE INTO telemetry (scan_id, seq, t, activity, q, position, quaternion,
             force_measured_n, force_ref_n, lateral_offset_m, progress)
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
        )
        .bind(scan_id)
        .bind(s.seq as i64)
        .bind(s.t)
        .bind(s.activity.name())
        .bind(json_array(&s.q))
        .bind(json_array(&s.position))
        .bind(json_array(&s.quaternion))
        .bind(s.force_measured_n)
        .bind(s.force_ref_n)
        .bind(s.lateral_offset_m)
        .bind(s.progress)
        .execute(&mut *tx)
        .await?;
    }
    tx.commit().await
}

fn json_array(v: &[f64]) -> String {
    serde_json::to_string(v).unwrap_or_else(|_| "[]".into())
}

async fn store_frame(state: &AppState, f: LiveFrame, broadcast: bool) -> Result<(), String> {
    let rel = format!("scans/{}/frames/{:06}.png", f.scan_id, f.index);
    let path = state.cfg.data_dir.join(&rel);
    if let Some(dir) = path.parent() {
        tokio::fs::create_dir_all(dir)
            .await
            .map_err(|e| e.to_string())?;
    }
    tokio::fs::write(&path, &f.png)
        .await
        .map_err(|e| e.to_string())?;
    sqlx::query(
        "INSERT OR REPLACE INTO frames (scan_id, idx, t, position, quaternion, offset_m, confident, file)
         VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(f.scan_id)
    .bind(f.index as i64)
    .bind(f.t)
    .bind(json_array(&f.position))
    .bind(json_array(&f.quaternion))
    .bind(f.offset_m)
    .bind(f.confident)
    .bind(&rel)
    .execute(&state.db)
    .await
    .map_err(|e| e.to_string())?;
    if broadcast {
        let meta = serde_json::json!({
            "type": "frame", "scan_id": f.scan_id, "index": f.index, "t": f.t,
            "position": f.position, "quaternion": f.quaternion, "offset_m": f.offset_m,
            "confident": f.confident,
        });
        state.live.send(LiveMsg::Text {
            scan_id: Some(f.scan_id),
            json: meta.to_string().into(),
        });
        state.live.send(LiveMsg::Binary {
            scan_id: f.scan_id,
            bytes: f.png.into(),
        });
    }
    Ok(())
}

/// Records a scan's end as the control thread reported it: the transition (unless an abort already
/// closed the scan, before or while this runs: aborts take no lock) and the figures.
pub async fn record_end(state: &AppState, e: ScanEnded) -> ApiResult<()> {
    let _guard = state.scan_control.lock().await;
    let scan = scans::load(&state.db, e.scan_id).await?;
    let to = match e.outcome {
        crate::robot::ScanOutcome::Completed => ScanState::Completed,
        crate::robot::ScanOutcome::Aborted => ScanState::Aborted,
        crate::robot::ScanOutcome::Faulted => ScanState::Faulted,
    };
    let mut tx = state.db.begin().await?;
    if scan.state == ScanState::Running {
        match scans::transition(
            &mut tx,
            e.scan_id,
            ScanState::Running,
            to,
            "system",
            &e.reason,
        )
        .await
        {
            // An abort recorded it meanwhile.
            Ok(()) | Err(crate::error::ApiError::Conflict(_)) => {}
            Err(err) => return Err(err),
        }
    }
    sqlx::query("UPDATE scans SET result = ? WHERE id = ?")
        .bind(e.figures.to_string())
        .bind(e.scan_id)
        .execute(&mut *tx)
        .await?;
    audit::record(
        &mut *tx,
        &Actor::system(),
        "finish",
        "scan",
        Some(e.scan_id),
        Some(serde_json::json!({"outcome": e.outcome, "reason": e.reason})),
    )
    .await?;
    tx.commit().await?;
    let msg = serde_json::json!({
        "type": "ended", "scan_id": e.scan_id, "outcome": e.outcome, "reason": e.reason,
        "figures": e.figures,
    });
    state.live.send(LiveMsg::Text {
        scan_id: Some(e.scan_id),
        json: msg.to_string().into(),
    });
    Ok(())
}
