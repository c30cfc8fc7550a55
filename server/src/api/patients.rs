//! Patients (pseudonymous records) and the force setpoint the policy proposes for each.
use super::{like_pattern, Json, Page, Paging, Path, Query};
use crate::audit;
use crate::auth::Operator;
use crate::config::ForcePolicy;
use crate::error::{ApiError, ApiResult, Fields};
use crate::AppState;
use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::get;
use axum::Router;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/patients", get(list).post(create))
        .route("/patients/{id}", get(fetch).put(update))
        .route("/patients/{id}/force-preview", get(force_preview))
        .route("/patients/{id}/progression", get(progression))
        .route("/force-policy", get(policy))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Sex {
    Female,
    Male,
    Other,
    Unknown,
}

/// What a client sends to create or replace a patient.
#[derive(Debug, Deserialize, ToSchema)]
pub struct PatientInput {
    /// The study's pseudonymous id, unique.
    pub pseudonym: String,
    pub name: String,
    /// `YYYY-MM-DD`.
    pub date_of_birth: String,
    pub sex: Sex,
    /// 50–250.
    pub height_cm: f64,
    /// 10–300.
    pub weight_kg: f64,
}

#[derive(Debug, Clone, Serialize, sqlx::FromRow, ToSchema)]
pub struct Patient {
    pub id: i64,
    pub pseudonym: String,
    pub name: String,
    pub date_of_birth: String,
    pub sex: String,
    pub height_cm: f64,
    pub weight_kg: f64,
    /// Computed: weight / height².
    #[sqlx(skip)]
    pub bmi: f64,
    pub created_at: String,
    pub updated_at: String,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PatientSearch {
    /// Part of the pseudonym or the name.
    pub q: Option<String>,
    #[param(minimum = 1)]
    pub page: Option<i64>,
    #[param(minimum = 1, maximum = 200)]
    pub per_page: Option<i64>,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PreviewQuery {
    /// An operator's proposed setpoint, N (checked against the clamp).
    pub override_n: Option<f64>,
}

/// The setpoint for one patient.
#[derive(Debug, Serialize, ToSchema)]
pub struct ForcePreview {
    pub patient_id: i64,
    pub bmi: f64,
    /// What the policy proposes, N.
    pub policy_n: f64,
    /// What a scan created now would use, N (the override if one was given and allowed).
    pub setpoint_n: f64,
    pub min_n: f64,
    pub max_n: f64,
}

/// The BMI → force table in force.
#[derive(Debug, Serialize, ToSchema)]
pub struct PolicyView {
    pub bmi_below: Vec<f64>,
    pub force_n: Vec<f64>,
    pub min_n: f64,
    pub max_n: f64,
}

pub fn bmi(height_cm: f64, weight_kg: f64) -> f64 {
    let h = height_cm / 100.0;
    weight_kg / (h * h)
}

const COLUMNS: &str =
    "id, pseudonym, name, date_of_birth, sex, height_cm, weight_kg, created_at, updated_at";

fn with_bmi(mut p: Patient) -> Patient {
    p.bmi = (bmi(p.height_cm, p.weight_kg) * 10.0).round() / 10.0;
    p
}

fn validate(p: &PatientInput) -> ApiResult<()> {
    let mut f = Fields::default();
    let pseudonym = p.pseudonym.trim();
    f.check(
        (1..=64).contains(&pseudonym.len()),
        "pseudonym",
        "1–64 characters",
    );
    f.check(
        (1..=200).contains(&p.name.trim().len()),
        "name",
        "1–200 characters",
    );
    f.check(
        valid_date(&p.date_of_birth),
        "date_of_birth",
        "a date YYYY-MM-DD between 1900 and 2100",
    );
    f.check(
        (50.0..=250.0).contains(&p.height_cm),
        "height_cm",
        "must be in 50–250",
    );
    f.check(
        (10.0..=300.0).contains(&p.weight_kg),
        "weight_kg",
        "must be in 10–300",
    );
    f.finish()
}

fn valid_date(s: &str) -> bool {
    let parts: Vec<&str> = s.split('-').collect();
    let [y, m, d] = parts.as_slice() else {
        return false;
    };
    if y.len() != 4 || m.len() != 2 || d.len() != 2 {
        return false;
    }
    let (Ok(y), Ok(m), Ok(d)) = (y.parse::<u32>(), m.parse::<u32>(), d.parse::<u32>()) else {
        return false;
    };
    let leap = (y % 4 == 0 && y % 100 != 0) || y % 400 == 0;
    let days = match m {
        1 | 3 | 5 | 7 | 8 | 10 | 12 => 31,
        4 | 6 | 9 | 11 => 30,
        2 if leap => 29,
        2 => 28,
        _ => return false,
    };
    (1900..=2100).contains(&y) && (1..=days).contains(&d)
}

pub async fn load(db: &sqlx::SqlitePool, id: i64) -> ApiResult<Patient> {
    sqlx::query_as::<_, Patient>(&format!("SELECT {COLUMNS} FROM patients WHERE id = ?"))
        .bind(id)
        .fetch_optional(db)
        .await?
        .map(with_bmi)
        .ok_or(ApiError::NotFound("patient"))
}

fn unique_violation(e: sqlx::Error, pseudonym: &str) -> ApiError {
    match e {
        sqlx::Error::Database(d) if d.is_unique_violation() => {
            ApiError::Conflict(format!("a patient with pseudonym '{pseudonym}' exists"))
        }
        other => other.into(),
    }
}

/// Registers a patient.
#[utoipa::path(post, path = "/api/v1/patients", tag = "patients", operation_id = "create_patient", request_body = PatientInput,
    responses((status = 201, body = Patient), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 409, body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody)))]
pub async fn create(
    State(state): State<AppState>,
    op: Operator,
    Json(p): Json<PatientInput>,
) -> ApiResult<(StatusCode, Json<Patient>)> {
    validate(&p)?;
    let pseudonym = p.pseudonym.trim();
    let mut tx = state.db.begin().await?;
    let id = sqlx::query(
        "INSERT INTO patients (pseudonym, name, date_of_birth, sex, height_cm, weight_kg)
         VALUES (?, ?, ?, ?, ?, ?)",
    )
    .bind(pseudonym)
    .bind(p.name.trim())
    .bind(&p.date_of_birth)
    .bind(sex_str(p.sex))
    .bind(p.height_cm)
    .bind(p.weight_kg)
    .execute(&mut *tx)
    .await
    .map_err(|e| unique_violation(e, pseudonym))?
    .last_insert_rowid();
    audit::record(&mut *tx, &op.actor(), "create", "patient", Some(id), None).await?;
    tx.commit().await?;
    Ok((StatusCode::CREATED, Json(load(&state.db, id).await?)))
}

fn sex_str(s: Sex) -> &'static str {
    match s {
        Sex::Female => "female",
        Sex::Male => "male",
        Sex::Other => "other",
        Sex::Unknown => "unknown",
    }
}

/// Lists patients, newest first, optionally matching `q` in the pseudonym or the name.
#[utoipa::path(get, path = "/api/v1/patients", tag = "patients", operation_id = "list_patients", params(PatientSearch),
    responses((status = 200, body = Page<Patient>), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 422, body = crate::error::ErrorBody)))]
pub async fn list(
    State(state): State<AppState>,
    op: Operator,
    Query(q): Query<PatientSearch>,
) -> ApiResult<Json<Page<Patient>>> {
    let (limit, offset, page, per_page) = Paging {
        page: q.page,
        per_page: q.per_page,
    }
    .resolve()?;
    let pattern =
        q.q.as_deref()
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(like_pattern);
    let filter = "WHERE ?1 IS NULL OR pseudonym LIKE ?1 ESCAPE '\\' OR name LIKE ?1 ESCAPE '\\'";
    let total: i64 = sqlx::query_scalar(&format!("SELECT COUNT(*) FROM patients {filter}"))
        .bind(&pattern)
        .fetch_one(&state.db)
        .await?;
    let items: Vec<Patient> = sqlx::query_as(&format!(
        "SELECT {COLUMNS} FROM patients {filter} ORDER BY id DESC LIMIT ?2 OFFSET ?3"
    ))
    .bind(&pattern)
    .bind(limit)
    .bind(offset)
    .fetch_all(&state.db)
    .await?;
    let items: Vec<Patient> = items.into_iter().map(with_bmi).collect();
    // A list shows names: which records were read is audited (not the search text, which may
    // itself be a name).
    audit::record(
        &state.db,
        &op.actor(),
        "read",
        "patient",
        None,
        Some(serde_json::json!({"what": "list", "ids": items.iter().map(|p| p.id).collect::<Vec<_>>()})),
    )
    .await?;
    Ok(Json(Page {
        items,
        total,
        page,
        per_page,
    }))
}

/// One patient.
#[utoipa::path(get, path = "/api/v1/patients/{id}", tag = "patients", operation_id = "fetch_patient", params(("id" = i64, Path)),
    responses((status = 200, body = Patient), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody)))]
pub async fn fetch(
    State(state): State<AppState>,
    op: Operator,
    Path(id): Path<i64>,
) -> ApiResult<Json<Patient>> {
    let p = load(&state.db, id).await?;
    // Reading a patient's record (name, date of birth) is health data access: audited.
    audit::record(&state.db, &op.actor(), "read", "patient", Some(id), None).await?;
    Ok(Json(p))
}

/// Replaces a patient's record.
#[utoipa::path(put, path = "/api/v1/patients/{id}", tag = "patients", params(("id" = i64, Path)),
    request_body = PatientInput,
    responses((status = 200, body = Patient), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, body = crate::error::ErrorBody), (status = 422, body = crate::error::ErrorBody)))]
pub async fn update(
    State(state): State<AppState>,
    op: Operator,
    Path(id): Path<i64>,
    Json(p): Json<PatientInput>,
) -> ApiResult<Json<Patient>> {
    validate(&p)?;
    let pseudonym = p.pseudonym.trim();
    let mut tx = state.db.begin().await?;
    let r = sqlx::query(
        "UPDATE patients SET pseudonym = ?, name = ?, date_of_birth = ?, sex = ?, height_cm = ?,
         weight_kg = ?, updated_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?",
    )
    .bind(pseudonym)
    .bind(p.name.trim())
    .bind(&p.date_of_birth)
    .bind(sex_str(p.sex))
    .bind(p.height_cm)
    .bind(p.weight_kg)
    .bind(id)
    .execute(&mut *tx)
    .await
    .map_err(|e| unique_violation(e, pseudonym))?;
    if r.rows_affected() == 0 {
        return Err(ApiError::NotFound("patient"));
    }
    audit::record(&mut *tx, &op.actor(), "update", "patient", Some(id), None).await?;
    tx.commit().await?;
    Ok(Json(load(&state.db, id).await?))
}

/// Checks an operator's override against the clamp: `Ok(setpoint)`.
pub fn setpoint(
    policy: &ForcePolicy,
    bmi: f64,
    override_n: Option<f64>,
    field: &str,
) -> ApiResult<f64> {
    match override_n {
        None => Ok(policy.force_for_bmi(bmi)),
        Some(f) if f.is_finite() && (policy.min_n..=policy.max_n).contains(&f) => Ok(f),
        Some(_) => Err(ApiError::field(
            field,
            format!("must be in [{}, {}] N", policy.min_n, policy.max_n),
        )),
    }
}

/// The force setpoint the policy proposes for a patient (and whether an override is allowed).
#[utoipa::path(get, path = "/api/v1/patients/{id}/force-preview", tag = "patients",
    params(("id" = i64, Path), PreviewQuery),
    responses((status = 200, body = ForcePreview), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody)))]
pub async fn force_preview(
    State(state): State<AppState>,
    _: Operator,
    Path(id): Path<i64>,
    Query(q): Query<PreviewQuery>,
) -> ApiResult<Json<ForcePreview>> {
    let p = load(&state.db, id).await?;
    let policy = &state.cfg.force_policy;
    let b = bmi(p.height_cm, p.weight_kg);
    let setpoint_n = setpoint(policy, b, q.override_n, "override_n")?;
    Ok(Json(ForcePreview {
        patient_id: id,
        bmi: p.bmi,
        policy_n: policy.force_for_bmi(b),
        setpoint_n,
        min_n: policy.min_n,
        max_n: policy.max_n,
    }))
}

/// The BMI → force table.
#[utoipa::path(get, path = "/api/v1/force-policy", tag = "patients",
    responses((status = 200, body = PolicyView), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody)))]
pub async fn policy(State(state): State<AppState>, _: Operator) -> Json<PolicyView> {
    let p = &state.cfg.force_policy;
    Json(PolicyView {
        bmi_below: p.bmi_below.clone(),
        force_n: p.force_n.clone(),
        min_n: p.min_n,
        max_n: p.max_n,
    })
}

/// The patient's curves across visits: each curve of the completed scans with results, matched by
/// region and side, its angle over the visits and whether it progressed (an increase of at least
/// 5°). See [`crate::progression`].
#[utoipa::path(get, path = "/api/v1/patients/{id}/progression", tag = "patients", params(("id" = i64, Path)),
    responses((status = 200, body = crate::progression::Progression),
        (status = 401, body = crate::error::ErrorBody), (status = 403, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody)))]
pub async fn progression(
    State(state): State<AppState>,
    op: Operator,
    Path(id): Path<i64>,
) -> ApiResult<Json<crate::progression::Progression>> {
    use crate::progression::{follow, MeasuredCurve, Visit};
    load(&state.db, id).await?;
    let rows: Vec<(i64, String, Option<String>)> = sqlx::query_as(
        "SELECT s.id, COALESCE(s.started_at, s.created_at), r.curves
         FROM scans s JOIN scan_results r ON r.scan_id = s.id
         WHERE s.patient_id = ? AND s.state = 'completed' AND r.status = 'ready'",
    )
    .bind(id)
    .fetch_all(&state.db)
    .await?;
    let visits = rows
        .into_iter()
        .map(|(scan_id, date, curves)| {
            let curves: Vec<MeasuredCurve> =
                serde_json::from_str(curves.as_deref().unwrap_or("[]"))
                    .map_err(|e| ApiError::internal(format!("scan {scan_id}'s curves: {e}")))?;
            Ok(Visit {
                scan_id,
                date,
                curves,
            })
        })
        .collect::<ApiResult<Vec<_>>>()?;
    audit::record(
        &state.db,
        &op.actor(),
        "read",
        "patient",
        Some(id),
        Some(serde_json::json!({"what": "progression"})),
    )
    .await?;
    Ok(Json(follow(visits)))
}
