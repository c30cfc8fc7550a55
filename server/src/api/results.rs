//! A scan's results (see [`crate::results`] for how they are made): their status and curves, the
//! coronal images, the volume, and the coronal image as DICOM. Any authenticated caller may read
//! them (API keys included); every file download is recorded in the audit trail as an export.
use super::{Json, Path};
use crate::audit;
use crate::auth::Caller;
use crate::dicom;
use crate::error::{ApiError, ApiResult};
use crate::AppState;
use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use serde::{Deserialize, Serialize};
use sqlx::SqlitePool;
use utoipa::ToSchema;

pub fn router() -> Router<AppState> {
    Router::new()
        .route("/scans/{id}/results", get(results))
        .route("/scans/{id}/coronal.png", get(coronal_png))
        .route(
            "/scans/{id}/coronal_annotated.png",
            get(coronal_annotated_png),
        )
        .route("/scans/{id}/volume.mha", get(volume_mha))
        .route("/scans/{id}/coronal.dcm", get(coronal_dcm))
}

/// Where a scan's results are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ResultStatus {
    /// The scan has not ended yet, or its reconstruction is being finished.
    Pending,
    Ready,
    /// No results will come; `reason` says why.
    Failed,
}

/// One measured curve, by the phantom's ground-truth definition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Curve {
    /// `thoracic`, `thoracolumbar` or `lumbar`.
    pub kind: String,
    /// Apex vertebra, e.g. `T8`.
    pub apex: String,
    pub angle_deg: f64,
    /// `right` or `left` (the convex side).
    pub side: String,
    pub lower_end: CurveEnd,
    pub upper_end: CurveEnd,
}

/// An end vertebra of a curve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CurveEnd {
    pub level: String,
    /// Height along the sweep from the volume's origin, mm.
    pub s_mm: f64,
    /// The spinous-process line's tilt there, degrees.
    pub tilt_deg: f64,
}

/// A scan's results.
#[derive(Debug, Serialize, ToSchema)]
pub struct ScanResults {
    pub scan_id: i64,
    pub status: ResultStatus,
    /// Why the results failed (or what they wait for).
    pub reason: Option<String>,
    /// Measured curves (ready only; empty: no curve of 5° or more).
    pub curves: Option<Vec<Curve>>,
    /// Volume size `[nx, ny, nz]` (ready only).
    pub voxels: Option<Vec<usize>>,
    pub voxel_mm: Option<f64>,
    /// Sweep frames compounded into the volume.
    pub frames: i64,
    /// Sweep frames that never reached the reconstruction (gaps in the frame numbers).
    pub frames_missing: i64,
    /// Pixels of the frames that fell outside the planned grid.
    pub pixels_outside: i64,
    pub vertebrae_found: Option<i64>,
    /// Wall time of the compounding (spread over the sweep), s.
    pub compound_s: Option<f64>,
    /// Wall time of the end step (hole filling, projection, measurement), s.
    pub finish_s: Option<f64>,
    /// From the scan's end reaching the server to the results written, s.
    pub ready_after_end_s: Option<f64>,
    pub updated_at: Option<String>,
}

#[derive(Debug, sqlx::FromRow)]
pub(crate) struct ResultRow {
    pub status: String,
    pub reason: Option<String>,
    pub curves: Option<String>,
    pub voxels: Option<String>,
    pub voxel_mm: Option<f64>,
    pub frames: i64,
    pub frames_missing: i64,
    pub pixels_outside: i64,
    pub vertebrae_found: Option<i64>,
    pub coronal_png: Option<String>,
    pub annotated_png: Option<String>,
    pub volume_mha: Option<String>,
    pub compound_s: Option<f64>,
    pub finish_s: Option<f64>,
    pub ready_after_end_s: Option<f64>,
    pub study_uid: Option<String>,
    pub series_uid: Option<String>,
    pub sop_uid: Option<String>,
    pub updated_at: String,
}

/// The results row of a scan; 404 for an unknown scan, `None` when no reconstruction began.
pub(crate) async fn load_row(db: &SqlitePool, id: i64) -> ApiResult<Option<ResultRow>> {
    super::scans::load(db, id).await?;
    Ok(sqlx::query_as(
        "SELECT status, reason, curves, voxels, voxel_mm, frames, frames_missing, pixels_outside,
             vertebrae_found, coronal_png, annotated_png, volume_mha, compound_s, finish_s,
             ready_after_end_s, study_uid, series_uid, sop_uid, updated_at
         FROM scan_results WHERE scan_id = ?",
    )
    .bind(id)
    .fetch_optional(db)
    .await?)
}

/// The results row of a scan whose results are ready; 404 / 409 (pending or failed) otherwise.
pub(crate) async fn ready_row(db: &SqlitePool, id: i64) -> ApiResult<ResultRow> {
    let view = view(db, id).await?;
    match view.0.status {
        ResultStatus::Ready => view
            .1
            .ok_or_else(|| ApiError::internal("ready results without a row")),
        ResultStatus::Pending => Err(ApiError::Conflict(format!(
            "the results of scan {id} are not ready yet{}",
            view.0.reason.map(|r| format!(" ({r})")).unwrap_or_default()
        ))),
        ResultStatus::Failed => Err(ApiError::Conflict(format!(
            "scan {id} has no results: {}",
            view.0.reason.unwrap_or_default()
        ))),
    }
}

async fn view(db: &SqlitePool, id: i64) -> ApiResult<(ScanResults, Option<ResultRow>)> {
    let scan = super::scans::load(db, id).await?;
    let row = load_row(db, id).await?;
    let mut out = ScanResults {
        scan_id: id,
        status: ResultStatus::Pending,
        reason: None,
        curves: None,
        voxels: None,
        voxel_mm: None,
        frames: 0,
        frames_missing: 0,
        pixels_outside: 0,
        vertebrae_found: None,
        compound_s: None,
        finish_s: None,
        ready_after_end_s: None,
        updated_at: None,
    };
    let Some(r) = row else {
        use super::scans::ScanState::*;
        match scan.state {
            Created => out.reason = Some("the scan has not started".into()),
            Running => out.reason = Some("the scan has not reached its sweep".into()),
            Completed | Aborted | Faulted | Interrupted => {
                out.status = ResultStatus::Failed;
                out.reason = Some(format!(
                    "the scan {} before any sweep frame reached the reconstruction",
                    match scan.state {
                        Completed => "completed",
                        Aborted => "was aborted",
                        Faulted => "faulted",
                        _ => "was interrupted",
                    }
                ));
            }
        }
        return Ok((out, None));
    };
    out.status = match r.status.as_str() {
        "ready" => ResultStatus::Ready,
        "failed" => ResultStatus::Failed,
        _ => ResultStatus::Pending,
    };
    if out.status == ResultStatus::Pending {
        out.reason = Some("the sweep is being reconstructed".into());
    } else {
        out.reason = r.reason.clone();
    }
    if out.status == ResultStatus::Ready {
        out.curves = Some(
            serde_json::from_str(r.curves.as_deref().unwrap_or("[]"))
                .map_err(ApiError::internal)?,
        );
        out.voxels = r
            .voxels
            .as_deref()
            .map(serde_json::from_str)
            .transpose()
            .map_err(ApiError::internal)?;
        out.voxel_mm = r.voxel_mm;
        out.vertebrae_found = r.vertebrae_found;
        out.compound_s = r.compound_s;
        out.finish_s = r.finish_s;
        out.ready_after_end_s = r.ready_after_end_s;
    }
    out.frames = r.frames;
    out.frames_missing = r.frames_missing;
    out.pixels_outside = r.pixels_outside;
    out.updated_at = Some(r.updated_at.clone());
    Ok((out, Some(r)))
}

/// The scan's results: status (`pending`, `ready`, `failed` with the reason), the measured curves,
/// the volume's size and the figures of the reconstruction.
#[utoipa::path(get, path = "/api/v1/scans/{id}/results", tag = "results", params(("id" = i64, Path)),
    responses((status = 200, body = ScanResults), (status = 401, body = crate::error::ErrorBody),
        (status = 404, body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn results(
    State(state): State<AppState>,
    _: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Json<ScanResults>> {
    Ok(Json(view(&state.db, id).await?.0))
}

async fn file_download(
    state: &AppState,
    caller: &Caller,
    id: i64,
    what: &'static str,
    pick: fn(&ResultRow) -> Option<&String>,
    content_type: &'static str,
) -> ApiResult<Response> {
    let row = ready_row(&state.db, id).await?;
    let rel = pick(&row).ok_or_else(|| ApiError::internal(format!("no {what} recorded")))?;
    let bytes = tokio::fs::read(state.cfg.data_dir.join(rel))
        .await
        .map_err(|e| ApiError::internal(format!("{rel}: {e}")))?;
    audit::record(
        &state.db,
        &caller.actor(),
        "export",
        "scan",
        Some(id),
        Some(serde_json::json!({"what": what})),
    )
    .await?;
    Ok(([(header::CONTENT_TYPE, content_type)], bytes).into_response())
}

/// The coronal image (volume projection in the laminae's slab; seen from behind, head up) as PNG.
#[utoipa::path(get, path = "/api/v1/scans/{id}/coronal.png", tag = "results", params(("id" = i64, Path)),
    responses((status = 200, content_type = "image/png", body = Vec<u8>),
        (status = 401, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, description = "results pending or failed", body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn coronal_png(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Response> {
    file_download(
        &state,
        &caller,
        id,
        "coronal.png",
        |r| r.coronal_png.as_ref(),
        "image/png",
    )
    .await
}

/// The coronal image with the spinous-process line, the end vertebrae's tangents and the angles.
#[utoipa::path(get, path = "/api/v1/scans/{id}/coronal_annotated.png", tag = "results", params(("id" = i64, Path)),
    responses((status = 200, content_type = "image/png", body = Vec<u8>),
        (status = 401, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, description = "results pending or failed", body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn coronal_annotated_png(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Response> {
    file_download(
        &state,
        &caller,
        id,
        "coronal_annotated.png",
        |r| r.annotated_png.as_ref(),
        "image/png",
    )
    .await
}

/// The reconstructed volume as MetaImage (`.mha`, 8-bit, world coordinates in mm; 3D Slicer opens
/// it).
#[utoipa::path(get, path = "/api/v1/scans/{id}/volume.mha", tag = "results", params(("id" = i64, Path)),
    responses((status = 200, content_type = "application/octet-stream", body = Vec<u8>),
        (status = 401, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, description = "results pending or failed", body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn volume_mha(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Response> {
    file_download(
        &state,
        &caller,
        id,
        "volume.mha",
        |r| r.volume_mha.as_ref(),
        "application/octet-stream",
    )
    .await
}

/// The coronal image as a DICOM Secondary Capture object (8-bit MONOCHROME2, modality US) with the
/// patient, study and series of the records (see [`crate::dicom`]).
#[utoipa::path(get, path = "/api/v1/scans/{id}/coronal.dcm", tag = "results", params(("id" = i64, Path)),
    responses((status = 200, content_type = "application/dicom", body = Vec<u8>),
        (status = 401, body = crate::error::ErrorBody), (status = 404, body = crate::error::ErrorBody),
        (status = 409, description = "results pending or failed", body = crate::error::ErrorBody)),
    security(("session" = []), ("api_key" = [])))]
pub async fn coronal_dcm(
    State(state): State<AppState>,
    caller: Caller,
    Path(id): Path<i64>,
) -> ApiResult<Response> {
    let mut dcm = coronal_for_scan(&state.db, &state.cfg.data_dir, id).await?;
    // A read-only key sees the pseudonym, not the name and birth date, unless it was made for
    // health data (`spinesweep apikey create --phi`); accounts see the record as it is.
    let pseudonymised = match &caller {
        Caller::ApiKey { id: key_id, .. } => {
            let phi: bool = sqlx::query_scalar("SELECT phi FROM api_keys WHERE id = ?")
                .bind(key_id)
                .fetch_optional(&state.db)
                .await?
                .unwrap_or(false);
            !phi
        }
        Caller::User(_) => false,
    };
    if pseudonymised {
        let scan = super::scans::load(&state.db, id).await?;
        let patient = super::patients::load(&state.db, scan.patient_id).await?;
        dcm.bytes = crate::dicom::pseudonymised(&dcm.bytes, &patient.pseudonym)
            .map_err(ApiError::internal)?;
    }
    audit::record(
        &state.db,
        &caller.actor(),
        "export",
        "scan",
        Some(id),
        Some(
            serde_json::json!({"what": "coronal.dcm", "sop_instance_uid": dcm.sop_uid,
            "pseudonymised": pseudonymised}),
        ),
    )
    .await?;
    Ok((
        [
            (header::CONTENT_TYPE, "application/dicom".to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{}\"", dcm.file_name),
            ),
        ],
        dcm.bytes,
    )
        .into_response())
}

/// A scan's coronal image as DICOM, ready to send or write.
#[derive(Debug)]
pub struct ExportedDicom {
    /// `scan-{id}-coronal.dcm`.
    pub file_name: String,
    pub sop_uid: String,
    pub bytes: Vec<u8>,
}

/// Builds the coronal DICOM object of a scan from the records and `coronal.png`: 404 for an
/// unknown scan, 409 while its results are not ready.
pub async fn coronal_for_scan(
    db: &SqlitePool,
    data_dir: &std::path::Path,
    scan_id: i64,
) -> ApiResult<ExportedDicom> {
    let row = ready_row(db, scan_id).await?;
    let scan = super::scans::load(db, scan_id).await?;
    let patient = super::patients::load(db, scan.patient_id).await?;
    let (study_uid, series_uid, sop_uid) = match (row.study_uid, row.series_uid, row.sop_uid) {
        (Some(a), Some(b), Some(c)) => (a, b, c),
        _ => {
            let fresh = || dicom::new_uid().map_err(ApiError::internal);
            // Only the first export draws them; a concurrent one keeps the winner's.
            sqlx::query(
                "UPDATE scan_results SET study_uid = ?, series_uid = ?, sop_uid = ?
                 WHERE scan_id = ? AND study_uid IS NULL",
            )
            .bind(fresh()?)
            .bind(fresh()?)
            .bind(fresh()?)
            .bind(scan_id)
            .execute(db)
            .await?;
            sqlx::query_as::<_, (String, String, String)>(
                "SELECT study_uid, series_uid, sop_uid FROM scan_results WHERE scan_id = ?",
            )
            .bind(scan_id)
            .fetch_one(db)
            .await?
        }
    };
    let png_rel = row
        .coronal_png
        .ok_or_else(|| ApiError::internal("no coronal.png recorded"))?;
    let png = tokio::fs::read(data_dir.join(&png_rel))
        .await
        .map_err(|e| ApiError::internal(format!("{png_rel}: {e}")))?;
    let mut pixels = Vec::new();
    let (width, height) = control::recon::image::decode_grey_png(&png, &mut pixels)
        .map_err(|e| ApiError::internal(format!("{png_rel}: {e}")))?;
    let study_datetime = scan.started_at.as_deref().unwrap_or(&scan.created_at);
    let bytes = dicom::coronal_secondary_capture(&dicom::CoronalDicom {
        patient_name: &patient.name,
        patient_id: &patient.pseudonym,
        birth_date: Some(&patient.date_of_birth),
        sex: Some(&patient.sex),
        study_datetime,
        scan_id,
        study_uid: &study_uid,
        series_uid: &series_uid,
        sop_uid: &sop_uid,
        width,
        height,
        pixels: &pixels,
        pixel_spacing_mm: row.voxel_mm.unwrap_or(0.0),
    })
    .map_err(ApiError::internal)?;
    Ok(ExportedDicom {
        file_name: format!("scan-{scan_id}-coronal.dcm"),
        sop_uid,
        bytes,
    })
}
