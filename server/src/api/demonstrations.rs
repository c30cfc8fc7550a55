//! Demonstrations (issue 8): an operator starts a recording (the arm in manual mode; on the
//! embedded simulator the simulated expert's hand guides it up the spine) and may stop it early;
//! the control thread reports its end with the record, kept in the database as the CSV `spinesweep
//! learn` reads.
//!
//! ```text
//! recording ──▶ recorded | failed (nothing usable recorded) | interrupted (the server stopped)
//! ```
//! One recording at a time, never during a scan (409), and no scan starts during one.
use super::{Json, Page, Paging, Path, Query};
use crate::audit::{self, Actor};
use crate::auth::{Caller, Operator};
use crate::error::{ApiError, ApiResult, Fields};
use crate::live::LiveMsg;
use crate::robot::{DemoCommand, DemoEnded, DemoOutcome, RobotError};
use crate::AppState;
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use serde::{Deserialize, Serialize};
use std::time::Duration;
use utoipa::{IntoParams, ToSchema};

/// Fewest samples a demonstration must have to be kept as `recorded`.
pub const MIN_SAMPLES: i64 = 10;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/demonstrations", get(list).post(record))
        .route("/demonstrations/{id}", get(fetch))
        .route("/demonstrations/{id}/stop", post(stop))
        .route("/demonstrations/{id}/samples.csv", get(samples_csv))
}

/// What a client sends to record a demonstration. On the simulator these are what the simulated
/// expert means to do.
#[derive(Debug, Default, Deserialize, ToSchema)]
pub struct NewDemonstration {
    /// The patient it is recorded on, if any (the force then defaults to their BMI setpoint).
    pub patient_id: Option<i64>,
    /// Length of the stroke from L5 up the spine, mm (default 100, at most 400).
    pub length_mm: Option<f64>,
    /// Mean pace, mm/s (default 10, in [1, 50]).
    pub speed_mm_s: Option<f64>,
    /// Mean pressing force, N (default: the patient's setpoint, or 10 N without a patient).
    pub force_n: Option<f64>,
    /// Seed of what the simulated expert means to do (default: the demonstration's id).
    pub seed: Option<u32>,
}

/// A demonstration as the API shows it (the record itself is `samples.csv`).
#[derive(Debug, Serialize, sqlx::FromRow, ToSchema)]
pub struct Demonstration {
    pub id: i64,
    /// `recording`, `recorded`, `failed` or `interrupted`.
    pub state: String,
    pub patient_id: Option<i64>,
    pub length_mm: f64,
    pub speed_mm_s: f64,
    pub force_n: f64,
    pub seed: i64,
    /// `completed`, `stopped` or `faulted`, once ended.
    pub outcome: Option<String>,
    pub reason: Option<String>,
    /// Rows of the record.
    pub samples: i64,
    /// Time of the last sample from the first, s.
    pub duration_s: Option<f64>,
    /// The simulated expert's figures (true force mean and spread, largest lateral distance from
    /// the spinous-process line, how far up the spine they got).
    #[schema(value_type = Option<Object>)]
    #[sqlx(skip)]
    pub figures: Option<serde_json::Value>,
    #[serde(skip)]
    #[sqlx(rename = "figures")]
    pub figures_text: Option<String>,
    /// `user:NAME`.
    pub recorded_by: String,
    pub created_at: String,
    pub ended_at: Option<String>,
}

const COLUMNS: &str =
    "id, state, patient_id, length_mm, speed_mm_s, force_n, seed, outcome, reason,
    samples, duration_s, figures, recorded_by, created_at, ended_at";

fn shown(mut d: Demonstration) -> Demonstration {
    d.figures = d
        .figures_text
        .take()
        .and_then(|t| serde_json::from_str(&t).ok());
    d
}

pub async fn load(db: &sqlx::SqlitePool, id: i64) -> ApiResult<Demonstration> {
    sqlx::query_as::<_, Demonstration>(&format!(
        "SELECT {COLUMNS} FROM demonstrations WHERE id = ?"
    ))
    .bind(id)
    .fetch_optional(db)
    .await?
    .map(shown)
    .ok_or(ApiError::NotFound("demonstration"))
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct DemonstrationFilter {
    /// Only those in this state.
    pub state: Option<String>,
    pub page: Option<i64>,
    pub per_page: Option<i64>,
}

fn robot_error(e: RobotError) -> ApiError {
    match e {
        RobotError::Refused(why) => ApiError::Conflict(format!("the robot refused: {why}")),
        other => ApiError::Unavailable(other.to_string()),
    }
}

/// Starts recording a demonstration: the arm goes to the start over L5 and into manual mode, and
/// is guided up the spine (on the simulator, by the simulated expert). Answers at once (202); the
/// record is kept when the control thread reports the end.
#[utoipa::path(post, path = "/api/v1/demonstrations", tag = "demonstrations", operation_id = "create_demonstration",
    request_body = NewDemonstration,
    responses((status = 202, body = Demonstration), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody),
        (status = 409, description = "a scan is running, or another demonstration is being recorded", body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody), (status = 503, body = crate::error::ErrorBody)))]
pub async fn record(
    State(state): State<AppState>,
    op: Operator,
    Json(req): Json<NewDemonstration>,
) -> ApiResult<(StatusCode, Json<Demonstration>)> {
    let length_mm = req.length_mm.unwrap_or(100.0);
    let speed = req.speed_mm_s.unwrap_or(10.0);
    let mut f = Fields::default();
    f.check(
        length_mm.is_finite() && length_mm > 0.0 && length_mm <= 400.0,
        "length_mm",
        "must be in (0, 400] mm",
    );
    f.check(
        speed.is_finite() && (1.0..=50.0).contains(&speed),
        "speed_mm_s",
        "must be in [1, 50] mm/s",
    );
    let policy = &state.cfg.force_policy;
    if let Some(force) = req.force_n {
        f.check(
            force.is_finite() && (policy.min_n..=policy.max_n).contains(&force),
            "force_n",
            &format!("must be in [{}, {}] N", policy.min_n, policy.max_n),
        );
    }
    let bmi = match req.patient_id {
        Some(pid) => match super::patients::load(&state.db, pid).await {
            Ok(p) => Some(super::patients::bmi(p.height_cm, p.weight_kg)),
            Err(_) => {
                f.check(false, "patient_id", "no such patient");
                None
            }
        },
        None => None,
    };
    f.finish()?;
    let force_n = req
        .force_n
        .unwrap_or_else(|| bmi.map_or(10.0, |b| policy.force_for_bmi(b)));
    let actor = op.actor();
    let _guard = state.scan_control.lock().await;
    if state.activity.is_closing() {
        return Err(ApiError::Unavailable(
            "the server is shutting down: no demonstration starts".into(),
        ));
    }
    let running: Option<i64> =
        sqlx::query_scalar("SELECT id FROM scans WHERE state = 'running' LIMIT 1")
            .fetch_optional(&state.db)
            .await?;
    if let Some(scan) = running {
        return Err(ApiError::Conflict(format!(
            "scan {scan} is running: no demonstration can be recorded during a scan"
        )));
    }
    let recording: Option<i64> =
        sqlx::query_scalar("SELECT id FROM demonstrations WHERE state = 'recording' LIMIT 1")
            .fetch_optional(&state.db)
            .await?;
    if let Some(other) = recording {
        return Err(ApiError::Conflict(format!(
            "demonstration {other} is being recorded"
        )));
    }
    let id = sqlx::query(
        "INSERT INTO demonstrations (state, patient_id, length_mm, speed_mm_s, force_n, seed,
            recorded_by) VALUES ('recording', ?, ?, ?, ?, 0, ?)",
    )
    .bind(req.patient_id)
    .bind(length_mm)
    .bind(speed)
    .bind(force_n)
    .bind(actor.label())
    .execute(&state.db)
    .await?
    .last_insert_rowid();
    let seed = req.seed.map_or(id, i64::from);
    sqlx::query("UPDATE demonstrations SET seed = ? WHERE id = ?")
        .bind(seed)
        .bind(id)
        .execute(&state.db)
        .await?;
    let cmd = DemoCommand {
        demo_id: id,
        length_m: length_mm / 1000.0,
        speed_m_per_s: speed / 1000.0,
        force_n,
        seed: seed as u64,
        // Three times the mean pace's duration (the pace is uneven), and the approach.
        max_duration_s: (3.0 * length_mm / speed + 30.0).min(600.0),
    };
    let robot = state.robot.clone();
    let timeout = Duration::from_millis(state.cfg.command_timeout_ms);
    let sent = tokio::task::spawn_blocking(move || robot.start_demonstration(&cmd, timeout))
        .await
        .map_err(ApiError::internal)?;
    if let Err(e) = sent {
        // Nothing was recorded: the row goes, the refusal stays in the audit trail.
        sqlx::query("DELETE FROM demonstrations WHERE id = ?")
            .bind(id)
            .execute(&state.db)
            .await?;
        audit::record(
            &state.db,
            &actor,
            "record_refused",
            "demonstration",
            None,
            Some(serde_json::json!({"why": e.to_string()})),
        )
        .await?;
        return Err(robot_error(e));
    }
    state
        .activity
        .started(crate::abort::Task::Demonstration { demo_id: id });
    audit::record(
        &state.db,
        &actor,
        "record",
        "demonstration",
        Some(id),
        Some(serde_json::json!({
            "patient_id": req.patient_id, "length_mm": length_mm, "speed_mm_s": speed,
            "force_n": force_n, "seed": seed,
        })),
    )
    .await?;
    Ok((StatusCode::ACCEPTED, Json(load(&state.db, id).await?)))
}

/// Stops the demonstration being recorded: what was recorded is kept. Waits up to 5 s for the end
/// to be recorded (200 with the ended record), else answers 202 with the record still `recording`.
#[utoipa::path(post, path = "/api/v1/demonstrations/{id}/stop", tag = "demonstrations", operation_id = "stop_demonstration",
    params(("id" = i64, Path)),
    responses((status = 200, body = Demonstration), (status = 202, body = Demonstration),
        (status = 401, body = crate::error::ErrorBody), (status = 403, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody), (status = 409, body = crate::error::ErrorBody),
        (status = 503, body = crate::error::ErrorBody)))]
pub async fn stop(
    State(state): State<AppState>,
    op: Operator,
    Path(id): Path<i64>,
) -> ApiResult<(StatusCode, Json<Demonstration>)> {
    let actor = op.actor();
    {
        let _guard = state.scan_control.lock().await;
        let d = load(&state.db, id).await?;
        if d.state != "recording" {
            return Err(ApiError::Conflict(format!(
                "the demonstration is {}, not recording",
                d.state
            )));
        }
        let robot = state.robot.clone();
        let timeout = Duration::from_millis(state.cfg.command_timeout_ms);
        tokio::task::spawn_blocking(move || robot.stop_demonstration(timeout))
            .await
            .map_err(ApiError::internal)?
            .map_err(robot_error)?;
        audit::record(&state.db, &actor, "stop", "demonstration", Some(id), None).await?;
    }
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    loop {
        let d = load(&state.db, id).await?;
        if d.state != "recording" {
            return Ok((StatusCode::OK, Json(d)));
        }
        if tokio::time::Instant::now() >= deadline {
            return Ok((StatusCode::ACCEPTED, Json(d)));
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Lists demonstrations, newest first.
#[utoipa::path(get, path = "/api/v1/demonstrations", tag = "demonstrations", operation_id = "list_demonstrations",
    params(DemonstrationFilter),
    responses((status = 200, body = Page<Demonstration>), (status = 401, body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn list(
    State(state): State<AppState>,
    _: Caller,
    Query(q): Query<DemonstrationFilter>,
) -> ApiResult<Json<Page<Demonstration>>> {
    let (limit, offset, page, per_page) = Paging {
        page: q.page,
        per_page: q.per_page,
    }
    .resolve()?;
    if let Some(s) = &q.state {
        if !["recording", "recorded", "failed", "interrupted"].contains(&s.as_str()) {
            return Err(ApiError::field(
                "state",
                "one of recording, recorded, failed, interrupted",
            ));
        }
    }
    let total: i64 =
        sqlx::query_scalar("SELECT COUNT(*) FROM demonstrations WHERE (?1 IS NULL OR state = ?1)")
            .bind(&q.state)
            .fetch_one(&state.db)
            .await?;
    let items: Vec<Demonstration> = sqlx::query_as(&format!(
        "SELECT {COLUMNS} FROM demonstrations WHERE (?1 IS NULL OR state = ?1)
         ORDER BY id DESC LIMIT ?2 OFFSET ?3"
    ))
    .bind(&q.state)
    .bind(limit)
    .bind(offset)
    .fetch_all(&state.db)
    .await?;
    Ok(Json(Page {
        items: items.into_iter().map(shown).collect(),
        total,
        page,
        per_page,
    }))
}

/// One demonstration.
#[utoipa::path(get, path = "/api/v1/demonstrations/{id}", tag = "demonstrations", operation_id = "fetch_demonstration",
    params(("id" = i64, Path)),
    responses((status = 200, body = Demonstration), (status = 401, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn fetch(
    State(state): State<AppState>,
    _: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Json<Demonstration>> {
    Ok(Json(load(&state.db, id).await?))
}

/// The record as CSV, `t,x,y,z,rx,ry,rz,fx,fy,fz` (s; probe position in the base frame, m;
/// orientation as a rotation vector, rad; sensed force in the base frame, N), the format
/// `spinesweep learn` reads. 409 while it is being recorded. Recorded in the audit trail as an
/// export.
#[utoipa::path(get, path = "/api/v1/demonstrations/{id}/samples.csv", tag = "demonstrations", operation_id = "demonstration_samples_csv",
    params(("id" = i64, Path)),
    responses((status = 200, content_type = "text/csv", body = String),
        (status = 401, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn samples_csv(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Response> {
    let d = load(&state.db, id).await?;
    if d.state == "recording" {
        return Err(ApiError::Conflict(
            "the demonstration is still being recorded".into(),
        ));
    }
    let csv: Option<String> = sqlx::query_scalar("SELECT csv FROM demonstrations WHERE id = ?")
        .bind(id)
        .fetch_one(&state.db)
        .await?;
    let csv = csv.ok_or(ApiError::NotFound("demonstration record"))?;
    audit::record(
        &state.db,
        &caller.actor(),
        "export",
        "demonstration",
        Some(id),
        Some(serde_json::json!({"what": "samples.csv", "rows": d.samples})),
    )
    .await?;
    Ok((
        [
            (header::CONTENT_TYPE, "text/csv".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"demonstration-{id}.csv\""),
            ),
        ],
        csv,
    )
        .into_response())
}

/// Records a demonstration's end as the control thread reported it: the record, how it ended,
/// and `recorded` (or `failed` with fewer than [`MIN_SAMPLES`] rows).
pub async fn record_end(state: &AppState, e: DemoEnded) -> ApiResult<()> {
    let ok = e.samples as i64 >= MIN_SAMPLES;
    let new_state = if ok { "recorded" } else { "failed" };
    let reason = if ok {
        e.reason.clone()
    } else {
        format!(
            "{}; {} samples recorded, at least {MIN_SAMPLES} are needed",
            e.reason, e.samples
        )
    };
    let outcome = match e.outcome {
        DemoOutcome::Completed => "completed",
        DemoOutcome::Stopped => "stopped",
        DemoOutcome::Faulted => "faulted",
    };
    let mut tx = state.db.begin().await?;
    let r = sqlx::query(
        "UPDATE demonstrations SET state = ?, outcome = ?, reason = ?, samples = ?, duration_s = ?,
            csv = ?, figures = ?, ended_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')
         WHERE id = ? AND state = 'recording'",
    )
    .bind(new_state)
    .bind(outcome)
    .bind(&reason)
    .bind(e.samples as i64)
    .bind(e.duration_s)
    .bind(&e.csv)
    .bind(e.figures.to_string())
    .bind(e.demo_id)
    .execute(&mut *tx)
    .await?;
    if r.rows_affected() == 0 {
        return Err(ApiError::Conflict(format!(
            "demonstration {} is not recording",
            e.demo_id
        )));
    }
    audit::record(
        &mut *tx,
        &Actor::system(),
        "finish",
        "demonstration",
        Some(e.demo_id),
        Some(serde_json::json!({"outcome": outcome, "state": new_state, "samples": e.samples})),
    )
    .await?;
    tx.commit().await?;
    let msg = serde_json::json!({
        "type": "demonstration_ended", "demonstration_id": e.demo_id, "state": new_state,
        "outcome": outcome, "reason": reason, "samples": e.samples, "duration_s": e.duration_s,
    });
    state.live.send(LiveMsg::Text {
        scan_id: None,
        json: msg.to_string().into(),
    });
    Ok(())
}
