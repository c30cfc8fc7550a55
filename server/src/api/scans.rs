//! Scans: created for a patient with a setpoint, speed, range and profile; started and aborted by
//! an operator; ended by the control thread. The state machine is persisted, each transition with
//! who, when and why:
//!
//! ```text
//! created ──start──▶ running ──▶ completed | aborted | faulted | interrupted
//!    └─────abort────▶ aborted
//! ```
//! Anything else is a 409.
use super::{Json, Page, Paging, Path, Query};
use crate::abort::{Stopped, Task};
use crate::audit::{self, Actor};
use crate::auth::{Caller, Operator, SessionOperator};
use crate::error::{ApiError, ApiResult, Fields};
use crate::robot::{RobotError, ScanCommand};
use crate::AppState;
use axum::body::Bytes;
use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::{get, post};
use axum::Router;
use serde::{Deserialize, Serialize};
use sqlx::{Sqlite, Transaction};
use std::time::Duration;
use utoipa::{IntoParams, ToSchema};

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/scans", get(list).post(create))
        .route("/scans/{id}", get(fetch))
        .route("/scans/{id}/pacs/resend", post(pacs_resend))
        .route("/scans/{id}/start", post(start))
        .route("/scans/{id}/abort", post(abort))
        .route("/scans/{id}/transitions", get(transitions))
}

/// A scan's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ScanState {
    Created,
    Running,
    Completed,
    Aborted,
    Faulted,
    Interrupted,
}

impl ScanState {
    pub fn as_str(self) -> &'static str {
        match self {
            ScanState::Created => "created",
            ScanState::Running => "running",
            ScanState::Completed => "completed",
            ScanState::Aborted => "aborted",
            ScanState::Faulted => "faulted",
            ScanState::Interrupted => "interrupted",
        }
    }

    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "created" => ScanState::Created,
            "running" => ScanState::Running,
            "completed" => ScanState::Completed,
            "aborted" => ScanState::Aborted,
            "faulted" => ScanState::Faulted,
            "interrupted" => ScanState::Interrupted,
            _ => return None,
        })
    }

    /// Whether the state machine has the edge `self → to`.
    pub fn allows(self, to: ScanState) -> bool {
        use ScanState::*;
        matches!(
            (self, to),
            (Created, Running)
                | (Created, Aborted)
                | (Running, Completed)
                | (Running, Aborted)
                | (Running, Faulted)
                | (Running, Interrupted)
        )
    }
}

/// Moves a scan from `from` to `to` inside a transaction and stores the transition; 409 when the
/// edge does not exist or the scan is no longer in `from`.
pub async fn transition(
    tx: &mut Transaction<'_, Sqlite>,
    scan_id: i64,
    from: ScanState,
    to: ScanState,
    actor: &str,
    reason: &str,
) -> ApiResult<()> {
    if !from.allows(to) {
        return Err(ApiError::Conflict(format!(
            "a {} scan cannot become {}",
            from.as_str(),
            to.as_str()
        )));
    }
    let stamp = match to {
        ScanState::Running => "started_at",
        _ => "ended_at",
    };
    let r = sqlx::query(&format!(
        "UPDATE scans SET state = ?, {stamp} = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')
         WHERE id = ? AND state = ?"
    ))
    .bind(to.as_str())
    .bind(scan_id)
    .bind(from.as_str())
    .execute(&mut **tx)
    .await?;
    if r.rows_affected() == 0 {
        return Err(ApiError::Conflict(format!(
            "the scan is no longer {}",
            from.as_str()
        )));
    }
    sqlx::query(
        "INSERT INTO scan_transitions (scan_id, from_state, to_state, actor, reason)
         VALUES (?, ?, ?, ?, ?)",
    )
    .bind(scan_id)
    .bind(from.as_str())
    .bind(to.as_str())
    .bind(actor)
    .bind(reason)
    .execute(&mut **tx)
    .await?;
    Ok(())
}

/// What a client sends to create a scan.
#[derive(Debug, Deserialize, ToSchema)]
pub struct NewScan {
    pub patient_id: i64,
    /// An operator's override of the policy's setpoint, N (inside the clamp); needs
    /// `override_reason`.
    pub force_n: Option<f64>,
    /// Why the setpoint differs from the policy's (at most 500 characters).
    #[schema(max_length = 500)]
    pub override_reason: Option<String>,
    /// Speed up the spine, mm/s (default 3, at most 10).
    pub speed_mm_s: Option<f64>,
    /// Start height above L5 along the spine, mm (default 0).
    pub start_mm: Option<f64>,
    /// Sweep length, mm (default: to T1).
    pub length_mm: Option<f64>,
    /// A learned impedance profile.
    pub profile_id: Option<i64>,
}

#[derive(Debug, Default, Deserialize, ToSchema)]
pub struct AbortRequest {
    /// At most 500 characters.
    #[schema(max_length = 500)]
    pub reason: Option<String>,
}

#[derive(Debug, sqlx::FromRow)]
struct ScanRow {
    id: i64,
    patient_id: i64,
    state: String,
    force_setpoint_n: f64,
    force_policy_n: f64,
    force_override: bool,
    override_reason: Option<String>,
    bmi: f64,
    speed_mm_s: f64,
    start_mm: f64,
    length_mm: Option<f64>,
    profile_id: Option<i64>,
    created_by: String,
    created_at: String,
    started_at: Option<String>,
    ended_at: Option<String>,
    result: Option<String>,
}

/// A scan as the API shows it.
#[derive(Debug, Serialize, ToSchema)]
pub struct Scan {
    pub id: i64,
    pub patient_id: i64,
    pub state: ScanState,
    /// The setpoint used, N.
    pub force_setpoint_n: f64,
    /// What the BMI policy proposed, N.
    pub force_policy_n: f64,
    /// Whether an operator overrode the policy (then `override_reason` says why).
    pub force_override: bool,
    pub override_reason: Option<String>,
    pub bmi: f64,
    pub speed_mm_s: f64,
    pub start_mm: f64,
    pub length_mm: Option<f64>,
    pub profile_id: Option<i64>,
    pub created_by: String,
    pub created_at: String,
    pub started_at: Option<String>,
    pub ended_at: Option<String>,
    /// Figures reported by the control thread when the scan ended.
    #[schema(value_type = Option<Object>)]
    pub result: Option<serde_json::Value>,
}

/// One scan with where its results stand with the PACS.
#[derive(Debug, Serialize, ToSchema)]
pub struct ScanDetail {
    #[serde(flatten)]
    pub scan: Scan,
    /// The PACS send of the scan's results: `disabled` when no PACS is configured, `null` while
    /// there is nothing to send (the results are not ready).
    pub pacs: Option<crate::pacs::queue::PacsStatus>,
}

/// One state change.
#[derive(Debug, Serialize, sqlx::FromRow, ToSchema)]
pub struct Transition {
    pub from_state: Option<String>,
    pub to_state: String,
    /// `user:NAME`, `api_key:NAME` or `system`.
    pub actor: String,
    pub reason: String,
    pub at: String,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ScanFilter {
    pub patient_id: Option<i64>,
    pub state: Option<ScanState>,
    #[param(minimum = 1)]
    pub page: Option<i64>,
    #[param(minimum = 1, maximum = 200)]
    pub per_page: Option<i64>,
}

/// The longest abort or override reason, characters.
pub const REASON_MAX_CHARS: usize = 500;

const COLUMNS: &str = "id, patient_id, state, force_setpoint_n, force_policy_n, force_override,
    override_reason, bmi, speed_mm_s, start_mm, length_mm, profile_id, created_by, created_at,
    started_at, ended_at, result";

impl TryFrom<ScanRow> for Scan {
    type Error = ApiError;
    fn try_from(r: ScanRow) -> ApiResult<Scan> {
        Ok(Scan {
            id: r.id,
            patient_id: r.patient_id,
            state: ScanState::parse(&r.state)
                .ok_or_else(|| ApiError::internal("bad scan state"))?,
            force_setpoint_n: r.force_setpoint_n,
            force_policy_n: r.force_policy_n,
            force_override: r.force_override,
            override_reason: r.override_reason,
            bmi: r.bmi,
            speed_mm_s: r.speed_mm_s,
            start_mm: r.start_mm,
            length_mm: r.length_mm,
            profile_id: r.profile_id,
            created_by: r.created_by,
            created_at: r.created_at,
            started_at: r.started_at,
            ended_at: r.ended_at,
            result: r.result.and_then(|t| serde_json::from_str(&t).ok()),
        })
    }
}

pub async fn load(db: &sqlx::SqlitePool, id: i64) -> ApiResult<Scan> {
    sqlx::query_as::<_, ScanRow>(&format!("SELECT {COLUMNS} FROM scans WHERE id = ?"))
        .bind(id)
        .fetch_optional(db)
        .await?
        .ok_or(ApiError::NotFound("scan"))?
        .try_into()
}

/// Creates a scan for a patient (nothing moves until it is started).
#[utoipa::path(post, path = "/api/v1/scans", tag = "scans", operation_id = "create_scan", request_body = NewScan,
    responses((status = 201, body = Scan), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 422, body = crate::error::ErrorBody)))]
pub async fn create(
    State(state): State<AppState>,
    op: Operator,
    Json(req): Json<NewScan>,
) -> ApiResult<(StatusCode, Json<Scan>)> {
    let speed = req.speed_mm_s.unwrap_or(3.0);
    let start_mm = req.start_mm.unwrap_or(0.0);
    let mut f = Fields::default();
    f.check(
        speed.is_finite() && speed > 0.0 && speed <= 10.0,
        "speed_mm_s",
        "must be in (0, 10] mm/s",
    );
    f.check(
        (0.0..=400.0).contains(&start_mm),
        "start_mm",
        "must be in [0, 400] mm",
    );
    if let Some(l) = req.length_mm {
        f.check(
            l.is_finite() && l > 0.0 && l <= 400.0,
            "length_mm",
            "must be in (0, 400] mm",
        );
    }
    let policy = &state.cfg.force_policy;
    if let Some(force) = req.force_n {
        f.check(
            force.is_finite() && (policy.min_n..=policy.max_n).contains(&force),
            "force_n",
            &format!("must be in [{}, {}] N", policy.min_n, policy.max_n),
        );
    }
    let patient = super::patients::load(&state.db, req.patient_id).await;
    f.check(patient.is_ok(), "patient_id", "no such patient");
    if let Some(pid) = req.profile_id {
        let exists: Option<i64> =
            sqlx::query_scalar("SELECT id FROM impedance_profiles WHERE id = ?")
                .bind(pid)
                .fetch_optional(&state.db)
                .await?;
        f.check(exists.is_some(), "profile_id", "no such impedance profile");
    }
    let bmi = patient
        .as_ref()
        .map(|p| super::patients::bmi(p.height_cm, p.weight_kg))
        .unwrap_or(0.0);
    let policy_n = policy.force_for_bmi(bmi);
    let overridden = req.force_n.is_some_and(|x| x != policy_n);
    let reason = req
        .override_reason
        .as_deref()
        .map(str::trim)
        .filter(|s| !s.is_empty());
    f.check(
        !overridden || reason.is_some(),
        "override_reason",
        "required when force_n differs from the policy's setpoint",
    );
    f.check(
        reason.is_none_or(|r| r.chars().count() <= REASON_MAX_CHARS),
        "override_reason",
        &format!("at most {REASON_MAX_CHARS} characters"),
    );
    f.finish()?;
    let setpoint = req.force_n.unwrap_or(policy_n);
    let actor = op.actor();
    let mut tx = state.db.begin().await?;
    let id = sqlx::query(
        "INSERT INTO scans (patient_id, state, force_setpoint_n, force_policy_n, force_override,
            override_reason, bmi, speed_mm_s, start_mm, length_mm, profile_id, created_by)
         VALUES (?, 'created', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(req.patient_id)
    .bind(setpoint)
    .bind(policy_n)
    .bind(overridden)
    .bind(if overridden { reason } else { None })
    .bind(bmi)
    .bind(speed)
    .bind(start_mm)
    .bind(req.length_mm)
    .bind(req.profile_id)
    .bind(actor.label())
    .execute(&mut *tx)
    .await?
    .last_insert_rowid();
    sqlx::query(
        "INSERT INTO scan_transitions (scan_id, from_state, to_state, actor, reason)
         VALUES (?, NULL, 'created', ?, 'created')",
    )
    .bind(id)
    .bind(actor.label())
    .execute(&mut *tx)
    .await?;
    audit::record(
        &mut *tx,
        &actor,
        "create",
        "scan",
        Some(id),
        Some(serde_json::json!({
            "patient_id": req.patient_id, "force_setpoint_n": setpoint, "force_policy_n": policy_n,
            "override": overridden,
        })),
    )
    .await?;
    tx.commit().await?;
    Ok((StatusCode::CREATED, Json(load(&state.db, id).await?)))
}

/// Lists scans, newest first.
#[utoipa::path(get, path = "/api/v1/scans", tag = "scans", operation_id = "list_scans", params(ScanFilter),
    responses((status = 200, body = Page<Scan>), (status = 401, body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn list(
    State(state): State<AppState>,
    _: Caller,
    Query(q): Query<ScanFilter>,
) -> ApiResult<Json<Page<Scan>>> {
    let (limit, offset, page, per_page) = Paging {
        page: q.page,
        per_page: q.per_page,
    }
    .resolve()?;
    let st = q.state.map(ScanState::as_str);
    let filter = "WHERE (?1 IS NULL OR patient_id = ?1) AND (?2 IS NULL OR state = ?2)";
    let total: i64 = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM scans {filter}"))
        .bind(q.patient_id)
        .bind(st)
        .fetch_one(&state.db)
        .await?;
    let rows: Vec<ScanRow> = sqlx::query_as(&format!(
        "SELECT {COLUMNS} FROM scans {filter} ORDER BY id DESC LIMIT ?3 OFFSET ?4"
    ))
    .bind(q.patient_id)
    .bind(st)
    .bind(limit)
    .bind(offset)
    .fetch_all(&state.db)
    .await?;
    let items = rows
        .into_iter()
        .map(Scan::try_from)
        .collect::<ApiResult<_>>()?;
    Ok(Json(Page {
        items,
        total,
        page,
        per_page,
    }))
}

/// One scan (its status, and its results' PACS send).
#[utoipa::path(get, path = "/api/v1/scans/{id}", tag = "scans", operation_id = "fetch_scan", params(("id" = i64, Path)),
    responses((status = 200, body = ScanDetail), (status = 401, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn fetch(
    State(state): State<AppState>,
    _: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Json<ScanDetail>> {
    let scan = load(&state.db, id).await?;
    let pacs = state.pacs.status(&state.db, id).await?;
    Ok(Json(ScanDetail { scan, pacs }))
}

/// Sends the scan's results to the PACS again (queued from attempt 0): after a `failed` send, or
/// to store them again. 409 when no PACS is configured or the results are not ready.
#[utoipa::path(post, path = "/api/v1/scans/{id}/pacs/resend", tag = "scans", params(("id" = i64, Path)),
    responses((status = 202, body = crate::pacs::queue::PacsStatus),
        (status = 401, body = crate::error::ErrorBody), (status = 403, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody), (status = 409, body = crate::error::ErrorBody)))]
pub async fn pacs_resend(
    State(state): State<AppState>,
    op: Operator,
    Path(id): Path<i64>,
) -> ApiResult<(StatusCode, Json<crate::pacs::queue::PacsStatus>)> {
    use crate::pacs::queue::ResendError;
    load(&state.db, id).await?;
    let status = state
        .pacs
        .resend(&state.db, id)
        .await
        .map_err(|e| match e {
            ResendError::Db(e) => ApiError::from(e),
            other => ApiError::Conflict(other.to_string()),
        })?;
    audit::record(
        &state.db,
        &op.actor(),
        "pacs_resend",
        "scan",
        Some(id),
        None,
    )
    .await?;
    Ok((StatusCode::ACCEPTED, Json(status)))
}

/// The scan's state transitions, oldest first.
#[utoipa::path(get, path = "/api/v1/scans/{id}/transitions", tag = "scans", params(("id" = i64, Path)),
    responses((status = 200, body = Vec<Transition>), (status = 401, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn transitions(
    State(state): State<AppState>,
    _: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Json<Vec<Transition>>> {
    load(&state.db, id).await?;
    let rows = sqlx::query_as(
        "SELECT from_state, to_state, actor, reason, at FROM scan_transitions
         WHERE scan_id = ? ORDER BY id",
    )
    .bind(id)
    .fetch_all(&state.db)
    .await?;
    Ok(Json(rows))
}

fn robot_error(e: RobotError) -> ApiError {
    match e {
        RobotError::Refused(why) => ApiError::Conflict(format!("the robot refused: {why}")),
        other => ApiError::Unavailable(other.to_string()),
    }
}

/// Starts a created scan on the robot. If its record cannot be written once the robot took it, the
/// robot is aborted (no scan runs that the records do not know).
#[utoipa::path(post, path = "/api/v1/scans/{id}/start", tag = "scans", params(("id" = i64, Path)),
    responses((status = 200, body = Scan), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, body = crate::error::ErrorBody), (status = 503, body = crate::error::ErrorBody)))]
pub async fn start(
    State(state): State<AppState>,
    op: Operator,
    Path(id): Path<i64>,
) -> ApiResult<Json<Scan>> {
    let _guard = state.scan_control.lock().await;
    if state.activity.is_closing() {
        return Err(ApiError::Unavailable(
            "the server is shutting down: no scan starts".into(),
        ));
    }
    let scan = load(&state.db, id).await?;
    if !scan.state.allows(ScanState::Running) {
        return Err(ApiError::Conflict(format!(
            "a {} scan cannot be started",
            scan.state.as_str()
        )));
    }
    let running: Option<i64> =
        sqlx::query_scalar("SELECT id FROM scans WHERE state = 'running' LIMIT 1")
            .fetch_optional(&state.db)
            .await?;
    if let Some(other) = running {
        return Err(ApiError::Conflict(format!("scan {other} is running")));
    }
    let recording: Option<i64> =
        sqlx::query_scalar("SELECT id FROM demonstrations WHERE state = 'recording' LIMIT 1")
            .fetch_optional(&state.db)
            .await?;
    if let Some(demo) = recording {
        return Err(ApiError::Conflict(format!(
            "demonstration {demo} is being recorded"
        )));
    }
    let profile_json: Option<String> = match scan.profile_id {
        Some(pid) => {
            sqlx::query_scalar("SELECT schedule FROM impedance_profiles WHERE id = ?")
                .bind(pid)
                .fetch_optional(&state.db)
                .await?
        }
        None => None,
    };
    let cmd = ScanCommand {
        scan_id: id,
        force_n: scan.force_setpoint_n,
        speed_m_per_s: scan.speed_mm_s / 1000.0,
        start_s_m: scan.start_mm / 1000.0,
        length_m: scan.length_mm.map(|l| l / 1000.0),
        profile_json,
        // A simulated clock has no operator to watch it.
        heartbeat: state.cfg.heartbeat_timeout_s > 0.0 && state.cfg.speed != "max",
    };
    let robot = state.robot.clone();
    let timeout = Duration::from_millis(state.cfg.command_timeout_ms);
    let actor = op.actor();
    let sent = tokio::task::spawn_blocking(move || robot.start_scan(&cmd, timeout))
        .await
        .map_err(ApiError::internal)?;
    if let Err(e) = sent {
        audit::record(
            &state.db,
            &actor,
            "start_refused",
            "scan",
            Some(id),
            Some(serde_json::json!({"why": e.to_string()})),
        )
        .await?;
        return Err(robot_error(e));
    }
    state.activity.started(Task::Scan {
        scan_id: id,
        operator_id: op.0.id,
    });
    if let Err(e) = record_start(&state, id, &actor).await {
        let why = "the start could not be recorded";
        let stopped = state.abort_lane.abort(why).await;
        tracing::error!(scan = id, error = %e, robot = ?stopped, "{why}: the robot was aborted");
        return Err(e);
    }
    Ok(Json(load(&state.db, id).await?))
}

async fn record_start(state: &AppState, id: i64, actor: &Actor) -> ApiResult<()> {
    let mut tx = state.db.begin().await?;
    transition(
        &mut tx,
        id,
        ScanState::Created,
        ScanState::Running,
        &actor.label(),
        "started by the operator",
    )
    .await?;
    sqlx::query("UPDATE scans SET files_dir = ? WHERE id = ?")
        .bind(format!("scans/{id}"))
        .bind(id)
        .execute(&mut *tx)
        .await?;
    audit::record(&mut *tx, actor, "start", "scan", Some(id), None).await?;
    tx.commit().await?;
    Ok(())
}

/// Aborts: first whatever runs on the robot (the scan, or a demonstration being recorded) is
/// stopped — the probe backs off — whatever the records say; then the scan's record follows. A
/// created scan is closed. A scan that has ended cannot be aborted (409), unless the robot was
/// running: the abort stands and is audited, and the record is left as it is.
///
/// Authenticated from the in-memory session cache alone; no lock is taken.
#[utoipa::path(post, path = "/api/v1/scans/{id}/abort", tag = "scans", params(("id" = i64, Path)),
    request_body(content = Option<AbortRequest>),
    responses((status = 200, body = Scan), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, body = crate::error::ErrorBody), (status = 422, body = crate::error::ErrorBody),
        (status = 503, body = crate::error::ErrorBody)))]
pub async fn abort(
    State(state): State<AppState>,
    op: SessionOperator,
    Path(id): Path<i64>,
    body: Bytes,
) -> ApiResult<Json<Scan>> {
    let req: AbortRequest = if body.iter().all(u8::is_ascii_whitespace) {
        AbortRequest::default()
    } else {
        serde_json::from_slice(&body).map_err(|e| ApiError::field("reason", e.to_string()))?
    };
    let reason = req
        .reason
        .as_deref()
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .unwrap_or("aborted by the operator")
        .to_string();
    // The robot first, whatever the reason's length: a reason over the limit is cut for the
    // record when something was stopped, and refused (422) only when nothing ran.
    let too_long = reason.chars().count() > REASON_MAX_CHARS;
    let reason = if too_long {
        reason.chars().take(REASON_MAX_CHARS).collect()
    } else {
        reason
    };
    let robot = state.abort_lane.abort(&reason).await;
    let actor = op.actor();
    let scan = load(&state.db, id).await?;
    let stopped = match robot {
        Ok(s) => Some(s),
        // Nothing ran.
        Err(RobotError::Refused(why)) if scan.state == ScanState::Running => {
            return Err(robot_error(RobotError::Refused(why)))
        }
        Err(RobotError::Refused(_)) if too_long => {
            return Err(ApiError::field(
                "reason",
                format!("at most {REASON_MAX_CHARS} characters"),
            ))
        }
        Err(RobotError::Refused(_)) => None,
        Err(e) if scan.state == ScanState::Running => return Err(robot_error(e)),
        Err(e) => {
            // A created scan is closed all the same.
            tracing::warn!(scan = id, error = %e, "the abort did not reach the control thread");
            None
        }
    };
    record_abort(&state.db, id, scan.state, &actor, &reason, stopped).await?;
    Ok(Json(load(&state.db, id).await?))
}

/// Records an abort once the robot has been stopped (`stopped`: what it stopped): the scan's
/// transition from `from` when it has one and is still there, and the audit row. A scan that had
/// already ended is 409 unless the robot was running (then only the audit row is written).
pub async fn record_abort(
    db: &sqlx::SqlitePool,
    id: i64,
    from: ScanState,
    actor: &Actor,
    reason: &str,
    stopped: Option<Stopped>,
) -> ApiResult<()> {
    let mut tx = db.begin().await?;
    let moved = if from.allows(ScanState::Aborted) {
        match transition(
            &mut tx,
            id,
            from,
            ScanState::Aborted,
            &actor.label(),
            reason,
        )
        .await
        {
            Ok(()) => true,
            // It ended meanwhile (its end was recorded): the robot's abort still stands.
            Err(ApiError::Conflict(_)) if stopped.is_some() => false,
            Err(e) => return Err(e),
        }
    } else if stopped.is_some() {
        false
    } else {
        return Err(ApiError::Conflict(format!(
            "a {} scan cannot be aborted",
            from.as_str()
        )));
    };
    let mut detail = serde_json::json!({"reason": reason, "robot": stopped});
    if !moved {
        // The robot ran while the record said otherwise.
        detail["recorded_state"] = serde_json::json!(from.as_str());
    }
    audit::record(&mut *tx, actor, "abort", "scan", Some(id), Some(detail)).await?;
    tx.commit().await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::ScanState::*;

    #[test]
    fn only_the_edges_of_the_state_machine_are_allowed() {
        let all = [Created, Running, Completed, Aborted, Faulted, Interrupted];
        let allowed: Vec<_> = all
            .iter()
            .flat_map(|&a| all.iter().map(move |&b| (a, b)))
            .filter(|(a, b)| a.allows(*b))
            .collect();
        assert_eq!(
            allowed,
            vec![
                (Created, Running),
                (Created, Aborted),
                (Running, Completed),
                (Running, Aborted),
                (Running, Faulted),
                (Running, Interrupted)
            ]
        );
    }
}
