//! Impedance profiles (issue 8): learned from a set of recorded demonstrations by the pipeline of
//! `spinesweep learn` (DTW, one GMM per quantity by EM, GMR, the gain schedule). The profile's JSON
//! is what a scan created with its `profile_id` runs with; the data of the paper-style figures
//! (aligned demonstrations, GMR mean and band, stiffness along the back) is kept beside it for the
//! console.
use super::{Json, Page, Paging, Path};
use crate::audit;
use crate::auth::{Caller, Operator};
use crate::error::{ApiError, ApiResult, Fields};
use crate::AppState;
use axum::extract::State;
use axum::http::StatusCode;
use axum::routing::get;
use axum::Router;
use control::lfd::{self, LfdError};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/profiles", get(list).post(learn))
        .route("/profiles/{id}", get(fetch))
}

/// What a client sends to learn a profile.
#[derive(Debug, Deserialize, ToSchema)]
pub struct NewProfile {
    /// A unique name, 1–64 characters.
    pub name: String,
    /// The recorded demonstrations to learn from (at least the configured minimum, distinct).
    pub demonstration_ids: Vec<i64>,
    /// Gaussian components per mixture (default: the configuration's, 4), in 1..=10.
    pub k: Option<usize>,
}

/// A profile in a list.
#[derive(Debug, Serialize, ToSchema)]
pub struct ProfileSummary {
    pub id: i64,
    pub name: String,
    pub demonstration_ids: Vec<i64>,
    /// `user:NAME` (absent for profiles stored before learning was offered).
    pub learned_by: Option<String>,
    /// Wall time of the four EM fits, ms.
    pub fit_ms: Option<f64>,
    /// The demonstrated range of the time base `d`, s.
    pub d_range: [f64; 2],
    /// Gaussian components per mixture.
    pub k: usize,
    pub created_at: String,
}

/// One profile: its four mixtures, its gain schedule and the data of its figures.
#[derive(Debug, Serialize, ToSchema)]
pub struct ProfileDetail {
    #[serde(flatten)]
    pub summary: ProfileSummary,
    /// Each mixture `{"priors": [K], "means": [K][4], "covariances": [K][4][4]}`, time first.
    #[schema(value_type = Object)]
    pub position_gmm: serde_json::Value,
    #[schema(value_type = Object)]
    pub velocity_gmm: serde_json::Value,
    #[schema(value_type = Object)]
    pub orientation_gmm: serde_json::Value,
    #[schema(value_type = Object)]
    pub angular_velocity_gmm: serde_json::Value,
    /// Per mixture, the mean log-likelihood per point.
    #[schema(value_type = Object)]
    pub avg_loglik: serde_json::Value,
    /// The gain schedule sampled along `d`: `[{d, ku_p, ku_d, kr_p, kr_d}]`, each gain a 3×3
    /// matrix (base frame, 1/s² and 1/s).
    #[schema(value_type = Vec<Object>)]
    pub schedule: serde_json::Value,
    /// The figures' data: per quantity (`position`, `velocity`, `orientation`,
    /// `angular_velocity`) the aligned demonstrations and the GMR mean and standard deviation;
    /// `stiffness`: the diagonals of `K_u^P` and `K_R^P` against the distance along the back, mm.
    /// `null` for a profile stored without it.
    #[schema(value_type = Option<Object>)]
    pub plots: Option<serde_json::Value>,
}

#[derive(Debug, sqlx::FromRow)]
struct Row {
    id: i64,
    name: String,
    schedule: String,
    learned_by: Option<String>,
    fit_ms: Option<f64>,
    created_at: String,
}

async fn demonstration_ids(db: &sqlx::SqlitePool, id: i64) -> ApiResult<Vec<i64>> {
    Ok(sqlx::query_scalar(
        "SELECT demonstration_id FROM profile_demonstrations WHERE profile_id = ?
         ORDER BY demonstration_id",
    )
    .bind(id)
    .fetch_all(db)
    .await?)
}

fn parse(r: &Row) -> ApiResult<lfd::Profile> {
    serde_json::from_str(&r.schedule)
        .map_err(|e| ApiError::internal(format!("profile {}: {e}", r.id)))
}

async fn summary(db: &sqlx::SqlitePool, r: &Row, p: &lfd::Profile) -> ApiResult<ProfileSummary> {
    Ok(ProfileSummary {
        id: r.id,
        name: r.name.clone(),
        demonstration_ids: demonstration_ids(db, r.id).await?,
        learned_by: r.learned_by.clone(),
        fit_ms: r.fit_ms,
        d_range: p.d_range,
        k: p.position_gmm.priors.len(),
        created_at: r.created_at.clone(),
    })
}

pub async fn load(db: &sqlx::SqlitePool, id: i64) -> ApiResult<ProfileDetail> {
    let r: Row = sqlx::query_as(
        "SELECT id, name, schedule, learned_by, fit_ms, created_at FROM impedance_profiles
         WHERE id = ?",
    )
    .bind(id)
    .fetch_optional(db)
    .await?
    .ok_or(ApiError::NotFound("impedance profile"))?;
    let plots: Option<String> =
        sqlx::query_scalar("SELECT plots FROM impedance_profiles WHERE id = ?")
            .bind(id)
            .fetch_one(db)
            .await?;
    let p = parse(&r)?;
    Ok(ProfileDetail {
        summary: summary(db, &r, &p).await?,
        position_gmm: v(&p.position_gmm),
        velocity_gmm: v(&p.velocity_gmm),
        orientation_gmm: v(&p.orientation_gmm),
        angular_velocity_gmm: v(&p.angular_velocity_gmm),
        avg_loglik: v(&p.avg_loglik),
        schedule: v(&p.schedule),
        plots: plots.and_then(|t| serde_json::from_str(&t).ok()),
    })
}

fn v<T: Serialize>(x: &T) -> serde_json::Value {
    serde_json::to_value(x).unwrap_or(serde_json::Value::Null)
}

fn learn_error(e: LfdError) -> ApiError {
    match e {
        LfdError::Singular => ApiError::field(
            "demonstration_ids",
            "the fit failed (a covariance is not positive definite): the demonstrations may be too \
             alike or too short",
        ),
        other => ApiError::field("demonstration_ids", other.to_string()),
    }
}

/// Learns a profile from recorded demonstrations (DTW, GMM/EM, GMR, gain schedule) and stores it.
#[utoipa::path(post, path = "/api/v1/profiles", tag = "profiles", operation_id = "create_profile", request_body = NewProfile,
    responses((status = 201, body = ProfileDetail), (status = 401, body = crate::error::ErrorBody),
        (status = 403, body = crate::error::ErrorBody),
        (status = 409, description = "a profile of that name exists", body = crate::error::ErrorBody),
        (status = 422, description = "unknown, unrecorded, repeated or too few demonstrations; a bad name or k", body = crate::error::ErrorBody)))]
pub async fn learn(
    State(state): State<AppState>,
    op: Operator,
    Json(req): Json<NewProfile>,
) -> ApiResult<(StatusCode, Json<ProfileDetail>)> {
    let name = req.name.trim().to_string();
    let mut cfg = *state.learn;
    let needed = cfg.min_demos.max(1);
    let mut f = Fields::default();
    f.check(
        (1..=64).contains(&name.chars().count()),
        "name",
        "1–64 characters",
    );
    if let Some(k) = req.k {
        f.check((1..=10).contains(&k), "k", "must be in 1..=10");
        cfg.em.k = k;
    }
    let mut ids = req.demonstration_ids.clone();
    ids.sort_unstable();
    ids.dedup();
    f.check(
        ids.len() == req.demonstration_ids.len(),
        "demonstration_ids",
        "a demonstration is listed twice",
    );
    f.check(
        ids.len() >= needed,
        "demonstration_ids",
        &format!("at least {needed} demonstrations are needed"),
    );
    f.finish()?;
    let mut rows: Vec<(i64, String, Option<String>)> = Vec::with_capacity(ids.len());
    for &id in &ids {
        let r: Option<(i64, String, Option<String>)> =
            sqlx::query_as("SELECT id, state, csv FROM demonstrations WHERE id = ?")
                .bind(id)
                .fetch_optional(&state.db)
                .await?;
        if let Some(r) = r {
            rows.push(r);
        }
    }
    let unknown: Vec<String> = ids
        .iter()
        .filter(|id| !rows.iter().any(|r| r.0 == **id))
        .map(i64::to_string)
        .collect();
    if !unknown.is_empty() {
        return Err(ApiError::field(
            "demonstration_ids",
            format!("no such demonstration: {}", unknown.join(", ")),
        ));
    }
    let unusable: Vec<String> = rows
        .iter()
        .filter(|r| r.1 != "recorded")
        .map(|r| format!("{} ({})", r.0, r.1))
        .collect();
    if !unusable.is_empty() {
        return Err(ApiError::field(
            "demonstration_ids",
            format!("not recorded: {}", unusable.join(", ")),
        ));
    }
    let exists: Option<i64> =
        sqlx::query_scalar("SELECT id FROM impedance_profiles WHERE name = ?")
            .bind(&name)
            .fetch_optional(&state.db)
            .await?;
    if exists.is_some() {
        return Err(ApiError::Conflict(format!(
            "an impedance profile named '{name}' exists"
        )));
    }
    let demos = rows
        .iter()
        .map(|(id, _, csv)| {
            lfd::demo::Demonstration::from_csv(
                &format!("demonstration {id}"),
                csv.as_deref().unwrap_or(""),
            )
        })
        .collect::<Result<Vec<_>, _>>()
        .map_err(learn_error)?;
    let (profile_json, plots, fit_ms) = tokio::task::spawn_blocking(move || {
        let l = lfd::learn(&demos, &cfg)?;
        let plots = lfd::plot::plot_data(&l, 120);
        Ok::<_, LfdError>((
            serde_json::to_string(&l.profile),
            serde_json::to_string(&plots),
            l.fit_seconds * 1e3,
        ))
    })
    .await
    .map_err(ApiError::internal)?
    .map_err(learn_error)?;
    let profile_json = profile_json.map_err(ApiError::internal)?;
    let plots = plots.map_err(ApiError::internal)?;
    let actor = op.actor();
    let mut tx = state.db.begin().await?;
    let res = sqlx::query(
        "INSERT INTO impedance_profiles (name, schedule, learned_by, fit_ms, plots)
         VALUES (?, ?, ?, ?, ?)",
    )
    .bind(&name)
    .bind(&profile_json)
    .bind(actor.label())
    .bind(fit_ms)
    .bind(&plots)
    .execute(&mut *tx)
    .await;
    let id = match res {
        Ok(r) => r.last_insert_rowid(),
        Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
            return Err(ApiError::Conflict(format!(
                "an impedance profile named '{name}' exists"
            )))
        }
        Err(e) => return Err(e.into()),
    };
    for d in &ids {
        sqlx::query(
            "INSERT INTO profile_demonstrations (profile_id, demonstration_id) VALUES (?, ?)",
        )
        .bind(id)
        .bind(d)
        .execute(&mut *tx)
        .await?;
    }
    audit::record(
        &mut *tx,
        &actor,
        "learn",
        "impedance_profile",
        Some(id),
        Some(serde_json::json!({
            "name": name, "demonstration_ids": ids, "k": cfg.em.k, "fit_ms": fit_ms,
        })),
    )
    .await?;
    tx.commit().await?;
    Ok((StatusCode::CREATED, Json(load(&state.db, id).await?)))
}

/// Lists impedance profiles, newest first.
#[utoipa::path(get, path = "/api/v1/profiles", tag = "profiles", operation_id = "list_profiles", params(Paging),
    responses((status = 200, body = Page<ProfileSummary>), (status = 401, body = crate::error::ErrorBody),
        (status = 422, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn list(
    State(state): State<AppState>,
    _: Caller,
    super::Query(p): super::Query<Paging>,
) -> ApiResult<Json<Page<ProfileSummary>>> {
    let (limit, offset, page, per_page) = p.resolve()?;
    let total: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM impedance_profiles")
        .fetch_one(&state.db)
        .await?;
    let rows: Vec<Row> = sqlx::query_as(
        "SELECT id, name, schedule, learned_by, fit_ms, created_at FROM impedance_profiles
         ORDER BY id DESC LIMIT ? OFFSET ?",
    )
    .bind(limit)
    .bind(offset)
    .fetch_all(&state.db)
    .await?;
    let mut items = Vec::with_capacity(rows.len());
    for r in &rows {
        items.push(summary(&state.db, r, &parse(r)?).await?);
    }
    Ok(Json(Page {
        items,
        total,
        page,
        per_page,
    }))
}

/// One profile: its four GMMs, its gain schedule and its figures' data.
#[utoipa::path(get, path = "/api/v1/profiles/{id}", tag = "profiles", operation_id = "fetch_profile", params(("id" = i64, Path)),
    responses((status = 200, body = ProfileDetail), (status = 401, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn fetch(
    State(state): State<AppState>,
    _: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Json<ProfileDetail>> {
    Ok(Json(load(&state.db, id).await?))
}
