//! A scan's results through `spinesweep serve` as a process (embedded simulator, `--speed max`):
//! the sweep of a right-thoracic 25° phantom is reconstructed while it runs, the results become
//! ready after the end with the curve measured, the coronal images and the volume download, and the
//! coronal image's DICOM object (from the endpoint and from `spinesweep export dicom`) reads back
//! with pydicom with the records' patient, the Secondary Capture class and the PNG's pixels.
//!
//! The pydicom check needs a Python with pydicom and pypng: `SPINESWEEP_PYTHON`, else
//! `target/pyenv/bin/python`; `scripts/test` installs both. Without it the test fails, it is not
//! skipped.
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

#[path = "support/server.rs"]
mod support;
use support::*;

fn python_with_pydicom() -> PathBuf {
    let python = match std::env::var_os("SPINESWEEP_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => Path::new(ROOT).join("target/pyenv/bin/python"),
    };
    let ok = Command::new(&python)
        .args(["-c", "import pydicom, png"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    assert!(
        ok,
        "no Python with pydicom and pypng at {} (from SPINESWEEP_PYTHON or target/pyenv): \
         run scripts/test, which installs them and runs the tests",
        python.display()
    );
    python
}

fn decode_grey(png: &[u8]) -> (usize, usize, Vec<u8>) {
    let mut px = Vec::new();
    let (w, h) = control::recon::image::decode_grey_png(png, &mut px).expect("an 8-bit grey PNG");
    (w, h, px)
}

async fn get(addr: &str, path: &str, auth: Option<&str>) -> (u16, Vec<(String, String)>, Vec<u8>) {
    http(addr, "GET", path, auth, None).await
}

fn header<'a>(headers: &'a [(String, String)], name: &str) -> Option<&'a str> {
    headers
        .iter()
        .find(|(k, _)| k == name)
        .map(|(_, v)| v.as_str())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_gets_its_results_and_its_coronal_image_exports_as_dicom_read_back_by_pydicom() {
    let python = python_with_pydicom();
    let dir = tempdir("e2e-results");
    let config = write_config_with(&dir, "max", "right-thoracic-25.toml");
    let server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let id = new_scan_of(&addr, &cookie, None).await;

    // Before the scan runs: pending, and the files are a clear 409; an unknown scan is a 404.
    let (s, r) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/results"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{r}");
    assert_eq!(r["status"], "pending", "{r}");
    let (s, e) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/coronal.png"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 409, "{e}");
    assert_eq!(e["error"]["code"], "conflict", "{e}");
    assert!(
        e["error"]["message"]
            .as_str()
            .expect("message")
            .contains("not ready"),
        "{e}"
    );
    let (s, e) = json_call(
        &addr,
        "GET",
        "/api/v1/scans/999999/results",
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 404, "{e}");
    assert_eq!(e["error"]["code"], "not_found", "{e}");
    let (s, _) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/results"),
        None,
        None,
    )
    .await;
    assert_eq!(s, 401, "results are health data: authentication first");
    let (s, _) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/coronal.dcm"),
        None,
        None,
    )
    .await;
    assert_eq!(s, 401);

    let (s, started) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{started}");

    // Wait for the end, then for the results.
    let deadline = Instant::now() + Duration::from_secs(600);
    let mut ended_at = None;
    let results = loop {
        assert!(Instant::now() < deadline, "no results within 600 s");
        let (_, scan) = json_call(
            &addr,
            "GET",
            &format!("/api/v1/scans/{id}"),
            Some(&cookie),
            None,
        )
        .await;
        if ended_at.is_none() && scan["state"] != "running" {
            assert_eq!(scan["state"], "completed", "{scan}");
            ended_at = Some(Instant::now());
        }
        let (s, r) = json_call(
            &addr,
            "GET",
            &format!("/api/v1/scans/{id}/results"),
            Some(&cookie),
            None,
        )
        .await;
        assert_eq!(s, 200, "{r}");
        match r["status"].as_str() {
            Some("pending") => tokio::time::sleep(Duration::from_millis(100)).await,
            Some("ready") => break r,
            _ => panic!("results failed: {r}"),
        }
    };
    let polled_after_end_s = ended_at.map_or(0.0, |t| t.elapsed().as_secs_f64());
    eprintln!("results: {results}");
    eprintln!(
        "results ready {:.3} s after the scan's end reached the server (polled: {polled_after_end_s:.2} s)",
        results["ready_after_end_s"].as_f64().expect("ready_after_end_s")
    );

    // The curves: the phantom's right thoracic 25° curve, apex T8, by the ground truth's
    // definition (issue 6's targets: within 2°, apex within one vertebra).
    let curves = results["curves"].as_array().expect("curves");
    assert_eq!(curves.len(), 1, "{results}");
    let c = &curves[0];
    assert_eq!(c["kind"], "thoracic", "{c}");
    assert_eq!(c["side"], "right", "{c}");
    let angle = c["angle_deg"].as_f64().expect("angle_deg");
    assert!((angle - 25.0).abs() <= 2.0, "measured {angle}° for 25°");
    assert!(
        ["T7", "T8", "T9"].contains(&c["apex"].as_str().expect("apex")),
        "apex {}",
        c["apex"]
    );
    for end in ["lower_end", "upper_end"] {
        assert!(
            c[end]["level"].is_string() && c[end]["tilt_deg"].is_f64(),
            "{c}"
        );
    }
    let voxels: Vec<usize> = results["voxels"]
        .as_array()
        .expect("voxels")
        .iter()
        .map(|v| v.as_u64().expect("n") as usize)
        .collect();
    assert_eq!(voxels.len(), 3);
    let frames = results["frames"].as_i64().expect("frames");
    assert!(
        frames > 300,
        "{frames} sweep frames for a 40 s sweep at 10 fps"
    );
    let missing = results["frames_missing"].as_i64().expect("missing");
    assert!(
        missing * 20 <= frames,
        "{missing} of {frames} sweep frames lost"
    );
    let outside = results["pixels_outside"].as_i64().expect("outside");
    assert!(
        (outside as f64) < 0.01 * frames as f64 * 640.0 * 480.0,
        "{outside} pixels outside the planned grid"
    );

    // The tablet (a read-only key) downloads the images and the volume.
    let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .args([
            "apikey", "create", "--name", "tablet-1", "--json", "--config",
        ])
        .arg(&config)
        .output()
        .expect("apikey");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let key: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let key = key["key"].as_str().expect("key").to_string();
    let (s, h, coronal) = get(
        &addr,
        &format!("/api/v1/scans/{id}/coronal.png"),
        Some(&key),
    )
    .await;
    assert_eq!(s, 200);
    assert_eq!(header(&h, "content-type"), Some("image/png"));
    let (w, hgt, px) = decode_grey(&coronal);
    assert_eq!(
        (w, hgt),
        (voxels[0], voxels[1]),
        "one pixel per voxel column"
    );
    let lit = px.iter().filter(|&&p| p > 0).count();
    assert!(
        lit * 4 > px.len(),
        "{lit} of {} coronal pixels lit",
        px.len()
    );
    let (s, _, annotated) = get(
        &addr,
        &format!("/api/v1/scans/{id}/coronal_annotated.png"),
        Some(&key),
    )
    .await;
    assert_eq!(s, 200);
    assert_eq!(&annotated[..8], b"\x89PNG\r\n\x1a\n");
    let ihdr_w = u32::from_be_bytes(annotated[16..20].try_into().expect("4 bytes")) as usize;
    assert_eq!(
        ihdr_w,
        2 * w,
        "the annotated image is the coronal one scaled ×2"
    );
    let (s, _, mha) = get(&addr, &format!("/api/v1/scans/{id}/volume.mha"), Some(&key)).await;
    assert_eq!(s, 200);
    let head = String::from_utf8_lossy(&mha[..mha.len().min(1024)]).to_string();
    assert!(head.starts_with("ObjectType = Image"), "{head}");
    let dims = format!("DimSize = {} {} {}", voxels[0], voxels[1], voxels[2]);
    assert!(head.contains(&dims), "{head}");
    assert!(
        mha.len() >= voxels.iter().product::<usize>(),
        "the voxels follow the header"
    );

    // DICOM: from the endpoint (with the key) and from the command line; the same instance.
    let (s, h, dcm) = get(
        &addr,
        &format!("/api/v1/scans/{id}/coronal.dcm"),
        Some(&key),
    )
    .await;
    assert_eq!(s, 200);
    assert_eq!(header(&h, "content-type"), Some("application/dicom"));
    assert_eq!(&dcm[128..132], b"DICM");
    let export_dir = dir.join("export");
    let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .args([
            "export",
            "dicom",
            "--scan",
            &id.to_string(),
            "--json",
            "--out",
        ])
        .arg(&export_dir)
        .arg("--config")
        .arg(&config)
        .output()
        .expect("export");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let listed: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    let files = listed["files"].as_array().expect("files");
    assert_eq!(files.len(), 1, "{listed}");
    let file = PathBuf::from(files[0].as_str().expect("path"));
    // The command line (at the server, with the records' access) writes the record as it is;
    // the tablet's key, made without --phi, gets the same instance pseudonymised.
    let exported = std::fs::read(&file).expect("the exported file");
    assert_ne!(
        exported, dcm,
        "a read-only key without --phi gets no name or birth date"
    );
    assert_eq!(
        spinesweep_server::dicom::pseudonymised(&exported, "E2E-1").expect("pseudonymise"),
        dcm,
        "one instance per scan"
    );
    let (s, _, by_operator) = get(
        &addr,
        &format!("/api/v1/scans/{id}/coronal.dcm"),
        Some(&cookie),
    )
    .await;
    assert_eq!(s, 200);
    assert_eq!(by_operator, exported, "an account gets the record as it is");
    for (args, needle) in [
        (vec!["--scan", "999999"], "scan not found"),
        (vec!["--scan", "abc"], "abc"),
        (vec!["--scan", "0"], "--scan"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
            .args(["export", "dicom"])
            .args(&args)
            .arg("--out")
            .arg(&export_dir)
            .arg("--config")
            .arg(&config)
            .output()
            .expect("export");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert_eq!(stderr.trim_end().lines().count(), 1, "{args:?}: {stderr}");
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
    }

    let png_path = dir.join("coronal.png");
    std::fs::write(&png_path, &coronal).expect("png");
    let expected = dir.join("expected.json");
    std::fs::write(
        &expected,
        json!({
            "patient_id": "E2E-1", "patient_name": "Sim Phantom", "birth_date": "19900501",
            "sex": "O", "scan_id": id, "pixel_spacing_mm": results["voxel_mm"],
        })
        .to_string(),
    )
    .expect("expected");
    let out = Command::new(&python)
        .arg(Path::new(ROOT).join("tests/python/check_dicom.py"))
        .arg(&file)
        .arg(&png_path)
        .arg(&expected)
        .output()
        .expect("python");
    assert!(
        out.status.success(),
        "pydicom read-back failed: {}{}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    let read: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    assert_eq!(read["pixels_equal"], true, "{read}");
    assert_eq!(read["rows"], hgt as u64, "{read}");
    assert_eq!(read["columns"], w as u64, "{read}");
    assert_eq!(read["sop_class_uid"], "1.2.840.10008.5.1.4.1.1.7", "{read}");
    assert_eq!(read["patient_id"], "E2E-1", "{read}");

    // Each download is an export in the audit trail, the command line's included.
    let (_, audit) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/audit?target_kind=scan&target_id={id}&per_page=50"),
        Some(&cookie),
        None,
    )
    .await;
    let exports: Vec<&str> = audit["items"]
        .as_array()
        .expect("items")
        .iter()
        .filter(|x| x["action"] == "export")
        .map(|x| x["actor_kind"].as_str().unwrap_or(""))
        .collect();
    assert!(exports.len() >= 5 && exports.contains(&"cli"), "{audit}");
}

async fn results_of(addr: &str, cookie: &str, id: i64) -> Value {
    let (s, r) = json_call(
        addr,
        "GET",
        &format!("/api/v1/scans/{id}/results"),
        Some(cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{r}");
    r
}

/// Polls the results until `done` says so (at most `secs`).
async fn wait_results(
    addr: &str,
    cookie: &str,
    id: i64,
    secs: u64,
    done: impl Fn(&Value) -> bool,
) -> Value {
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        let r = results_of(addr, cookie, id).await;
        if done(&r) {
            return r;
        }
        assert!(
            Instant::now() < deadline,
            "results still {r} after {secs} s"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn reconstructing(r: &Value) -> bool {
    r["status"] == "pending" && r["reason"] == "the sweep is being reconstructed"
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_aborted_scan_and_one_cut_short_by_a_server_kill_get_no_results_and_say_why() {
    let dir = tempdir("e2e-results-fail");
    let config = write_config(&dir, "max");
    let mut server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;

    // Aborted during the sweep: failed, with the reason; the files are a 409 saying so.
    let id = new_scan_of(&addr, &cookie, None).await;
    let (s, _) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200);
    wait_results(&addr, &cookie, id, 120, reconstructing).await;
    let (s, a) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/abort"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{a}");
    let r = wait_results(&addr, &cookie, id, 60, |r| r["status"] != "pending").await;
    assert_eq!(r["status"], "failed", "{r}");
    let reason = r["reason"].as_str().expect("reason");
    assert!(
        reason.contains("aborted") && reason.contains("complete sweeps only"),
        "{r}"
    );
    assert!(r["curves"].is_null(), "{r}");
    let (s, e) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/coronal.dcm"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 409, "{e}");
    assert!(
        e["error"]["message"]
            .as_str()
            .expect("message")
            .contains("has no results"),
        "{e}"
    );

    // Killed while reconstructing: failed at the next start, saying the server stopped.
    let (s, scan) = json_call(
        &addr,
        "POST",
        "/api/v1/scans",
        Some(&cookie),
        Some(json!({"patient_id": 1, "speed_mm_s": 10.0})),
    )
    .await;
    assert_eq!(s, 201, "{scan}");
    let id2 = scan["id"].as_i64().expect("id");
    let (s, _) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id2}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200);
    wait_results(&addr, &cookie, id2, 120, reconstructing).await;
    server.child.kill().expect("kill");
    server.child.wait().expect("wait");
    drop(server);
    let server = start(&config);
    let addr = server.addr.clone();
    let (s, headers, _) = http(
        &addr,
        "POST",
        "/api/v1/session",
        None,
        Some(json!({"name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_eq!(s, 200);
    let cookie = headers
        .iter()
        .find(|(k, _)| k == "set-cookie")
        .and_then(|(_, v)| v.split(';').next())
        .expect("cookie")
        .to_string();
    let r = results_of(&addr, &cookie, id2).await;
    assert_eq!(r["status"], "failed", "{r}");
    assert!(
        r["reason"]
            .as_str()
            .expect("reason")
            .contains("server stopped"),
        "{r}"
    );
    let r = results_of(&addr, &cookie, id).await;
    assert_eq!(
        r["status"], "failed",
        "the aborted scan's record is kept: {r}"
    );
}
