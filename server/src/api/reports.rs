//! A scan's printable report ([`crate::report`]) and its sign-off by a clinician: a person's
//! account (an API key cannot sign), once per scan, recorded in the audit trail.
use super::{Json, Path};
use crate::audit;
use crate::auth::Operator;
use crate::error::{ApiError, ApiResult};
use crate::report::{self, ReportCurve, ReportData, Signoff};
use crate::AppState;
use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use serde::Deserialize;
use utoipa::ToSchema;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/scans/{id}/report.html", get(report_html))
        .route("/scans/{id}/report/signoff", get(signoff).post(sign))
}

/// The longest sign-off statement, characters.
pub const STATEMENT_MAX_CHARS: usize = 500;

/// What a clinician attests.
#[derive(Debug, Default, Deserialize, ToSchema)]
pub struct SignRequest {
    /// Default: "I have reviewed this report and the images." At most 500 characters.
    #[schema(max_length = 500)]
    pub statement: Option<String>,
}

async fn load_signoff(db: &sqlx::SqlitePool, id: i64) -> ApiResult<Option<Signoff>> {
    Ok(sqlx::query_as(
        "SELECT user_name, user_role, statement, signed_at FROM report_signoffs WHERE scan_id = ?",
    )
    .bind(id)
    .fetch_optional(db)
    .await?)
}

/// The scan report's sign-off (`null`: not signed).
#[utoipa::path(get, path = "/api/v1/scans/{id}/report/signoff", tag = "scans", params(("id" = i64, Path)),
    responses((status = 200, body = Option<Signoff>), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody)))]
pub async fn signoff(
    State(state): State<AppState>,
    _: Operator,
    Path(id): Path<i64>,
) -> ApiResult<Json<Option<Signoff>>> {
    super::scans::load(&state.db, id).await?;
    Ok(Json(load_signoff(&state.db, id).await?))
}

/// Signs the scan's report (a completed scan with ready results; once).
#[utoipa::path(post, path = "/api/v1/scans/{id}/report/signoff", tag = "scans", params(("id" = i64, Path)),
    request_body(content = Option<SignRequest>),
    responses((status = 201, body = Signoff), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, body = crate::error::ErrorBody), (status = 422, body = crate::error::ErrorBody)))]
pub async fn sign(
    State(state): State<AppState>,
    Operator(user): Operator,
    Path(id): Path<i64>,
    body: axum::body::Bytes,
) -> ApiResult<(StatusCode, Json<Signoff>)> {
    let req: SignRequest = if body.iter().all(u8::is_ascii_whitespace) {
        SignRequest::default()
    } else {
        serde_json::from_slice(&body).map_err(|e| ApiError::field("statement", e.to_string()))?
    };
    let statement = req
        .statement
        .as_deref()
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .unwrap_or("I have reviewed this report and the images.")
        .to_string();
    if statement.chars().count() > STATEMENT_MAX_CHARS {
        return Err(ApiError::field(
            "statement",
            format!("at most {STATEMENT_MAX_CHARS} characters"),
        ));
    }
    let scan = super::scans::load(&state.db, id).await?;
    if scan.state != super::scans::ScanState::Completed {
        return Err(ApiError::Conflict(format!(
            "a {} scan has no report to sign",
            scan.state.as_str()
        )));
    }
    super::results::ready_row(&state.db, id).await?;
    let mut tx = state.db.begin().await?;
    let inserted = sqlx::query(
        "INSERT INTO report_signoffs (scan_id, user_id, user_name, user_role, statement)
         VALUES (?, ?, ?, ?, ?) ON CONFLICT (scan_id) DO NOTHING",
    )
    .bind(id)
    .bind(user.id)
    .bind(&user.name)
    .bind(user.role.as_str())
    .bind(&statement)
    .execute(&mut *tx)
    .await?;
    if inserted.rows_affected() == 0 {
        return Err(ApiError::Conflict("the report is already signed".into()));
    }
    let op = Operator(user);
    audit::record(
        &mut *tx,
        &op.actor(),
        "sign",
        "scan",
        Some(id),
        Some(serde_json::json!({"statement": statement})),
    )
    .await?;
    tx.commit().await?;
    let s = load_signoff(&state.db, id)
        .await?
        .ok_or_else(|| ApiError::internal("the sign-off vanished"))?;
    Ok((StatusCode::CREATED, Json(s)))
}

/// The printable report: one self-contained HTML page (print it from the browser). Recorded in
/// the audit trail as an export.
#[utoipa::path(get, path = "/api/v1/scans/{id}/report.html", tag = "scans", params(("id" = i64, Path)),
    responses((status = 200, content_type = "text/html", body = String),
        (status = 401, body = crate::error::ErrorBody), (status = 403, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody)))]
pub async fn report_html(
    State(state): State<AppState>,
    op: Operator,
    Path(id): Path<i64>,
) -> ApiResult<Response> {
    let data = gather(&state, id).await?;
    audit::record(
        &state.db,
        &op.actor(),
        "export",
        "scan",
        Some(id),
        Some(serde_json::json!({"what": "report.html"})),
    )
    .await?;
    Ok((
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (header::CONTENT_SECURITY_POLICY, report::REPORT_CSP),
            (header::CACHE_CONTROL, "no-store"),
        ],
        report::render(&data),
    )
        .into_response())
}

async fn gather(state: &AppState, id: i64) -> ApiResult<ReportData> {
    let scan = super::scans::load(&state.db, id).await?;
    let patient = super::patients::load(&state.db, scan.patient_id).await?;
    let transitions: Vec<(Option<String>, String, String, String, String)> = sqlx::query_as(
        "SELECT from_state, to_state, actor, reason, at FROM scan_transitions
         WHERE scan_id = ? ORDER BY id",
    )
    .bind(id)
    .fetch_all(&state.db)
    .await?;
    let operator = transitions
        .iter()
        .find(|t| t.1 == "running")
        .map_or_else(|| scan.created_by.clone(), |t| t.2.clone());
    let row = super::results::load_row(&state.db, id).await?;
    let ready = row.as_ref().filter(|r| r.status == "ready");
    let curves: Vec<ReportCurve> = match ready.and_then(|r| r.curves.as_deref()) {
        Some(text) => serde_json::from_str(text).map_err(ApiError::internal)?,
        None => Vec::new(),
    };
    let annotated_png = match ready.and_then(|r| r.annotated_png.as_deref()) {
        Some(rel) => Some(
            tokio::fs::read(state.cfg.data_dir.join(rel))
                .await
                .map_err(|e| ApiError::internal(format!("{rel}: {e}")))?,
        ),
        None => None,
    };
    let policy = &state.cfg.force_policy;
    let setpoint_why = if scan.force_override {
        format!(
            "the operator's override of the policy's {:.1} N: {}",
            scan.force_policy_n,
            scan.override_reason.as_deref().unwrap_or("")
        )
    } else {
        let i = policy
            .bmi_below
            .iter()
            .take_while(|&&t| scan.bmi >= t)
            .count();
        let band = match (
            i.checked_sub(1).map(|j| policy.bmi_below[j]),
            policy.bmi_below.get(i),
        ) {
            (None, Some(hi)) => format!("BMI below {hi}"),
            (Some(lo), Some(hi)) => format!("BMI {lo} to {hi}"),
            (Some(lo), None) => format!("BMI {lo} and above"),
            (None, None) => "any BMI".into(),
        };
        format!("the BMI policy ({band}: {:.1} N)", scan.force_policy_n)
    };
    let figures = scan.result.as_ref().map(figures_of).unwrap_or_default();
    let events = transitions
        .iter()
        .map(|(from, to, actor, reason, at)| {
            [
                at.clone(),
                format!("{} → {to}", from.as_deref().unwrap_or("—")),
                actor.clone(),
                reason.clone(),
            ]
        })
        .collect();
    Ok(ReportData {
        scan_id: id,
        patient_name: patient.name,
        pseudonym: patient.pseudonym,
        date_of_birth: patient.date_of_birth,
        sex: patient.sex,
        height_cm: patient.height_cm,
        weight_kg: patient.weight_kg,
        bmi: patient.bmi,
        date: scan.started_at.clone().unwrap_or(scan.created_at.clone()),
        operator,
        state: scan.state.as_str().into(),
        force_setpoint_n: scan.force_setpoint_n,
        setpoint_why,
        speed_mm_s: scan.speed_mm_s,
        range: format!(
            "from {:.0} mm above L5, {}",
            scan.start_mm,
            scan.length_mm
                .map_or("to T1".to_string(), |l| format!("{l:.0} mm"))
        ),
        curves,
        figures,
        events,
        annotated_png,
        signoff: load_signoff(&state.db, id).await?,
        printed_at: sqlx::query_scalar("SELECT strftime('%Y-%m-%dT%H:%M:%SZ', 'now')")
            .fetch_one(&state.db)
            .await?,
    })
}

/// The control thread's figures as report rows.
fn figures_of(r: &serde_json::Value) -> Vec<(String, String)> {
    let pair = |k: &str, unit: &str| -> Option<String> {
        let v = r.get(k)?;
        Some(format!(
            "rms {:.2} {unit}, max {:.2} {unit}",
            v.get("rms")?.as_f64()?,
            v.get("max_abs")?.as_f64()?
        ))
    };
    let mut out = Vec::new();
    if let Some(s) = pair("force_true_error_n", "N") {
        out.push(("Force error (sweep)".into(), s));
    }
    if let Some(s) = pair("lateral_error_mm", "mm") {
        out.push(("Lateral error (sweep)".into(), s));
    }
    if let Some(d) = r.get("duration_s").and_then(|v| v.as_f64()) {
        out.push(("Sweep duration".into(), format!("{d:.1} s")));
    }
    if let Some(n) = r.get("frames").and_then(|v| v.as_u64()) {
        out.push(("Ultrasound frames".into(), n.to_string()));
    }
    out
}
