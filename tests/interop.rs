//! Interoperability of `spinesweep serve` (issue 11), end to end on the real control thread at
//! `--speed max`:
//! - a scan's MCAP recording, downloaded and read back by the Python `mcap` package
//!   (`tests/python/check_mcap.py`): channels, schemas, counts and rates; `spinesweep export mcap`
//!   gives the same file;
//! - `/metrics` after the scan and some requests: every family, plausible values, route templates
//!   as labels, authentication;
//! - JSON logs whose lines carry the request id that the response echoes.
//!
//! The Python with `mcap` is `$SPINESWEEP_PYTHON`, or else `target/pyenv/bin/python`;
//! `scripts/test` sets both up. Without it the MCAP test fails rather than skips.
mod support;

use serde_json::Value;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};
use support::server::{http, new_scan, setup_admin, start, tempdir, write_config, ROOT};

fn python_with_mcap() -> PathBuf {
    let python = match std::env::var_os("SPINESWEEP_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => PathBuf::from(ROOT).join("target/pyenv/bin/python"),
    };
    let ok = Command::new(&python)
        .args(["-c", "import mcap.reader"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    assert!(
        ok,
        "no Python with the mcap package at {} (from SPINESWEEP_PYTHON or target/pyenv): \
         run scripts/test, which installs it and runs the tests",
        python.display()
    );
    python
}

/// `name{labels} value` lines of a text exposition, keyed by `name{labels}`.
fn samples(text: &str) -> BTreeMap<String, f64> {
    text.lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let (k, v) = l.rsplit_once(' ').expect("name value");
            (k.to_string(), v.parse().expect("a number"))
        })
        .collect()
}

fn get(m: &BTreeMap<String, f64>, key: &str) -> f64 {
    *m.get(key)
        .unwrap_or_else(|| panic!("no {key} in the metrics"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_is_recorded_as_mcap_that_python_reads_and_shows_in_the_metrics() {
    let python = python_with_mcap();
    let dir = tempdir("interop-mcap");
    let config = write_config(&dir, "max", "");
    let server = start(&config, &[]);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;

    assert_eq!(
        http(&addr, "GET", "/metrics", None, &[], None).await.status,
        401,
        "/metrics needs authentication by default"
    );
    let id = new_scan(&addr, &cookie, 40.0).await;
    let mcap_path = format!("/api/v1/scans/{id}/recording.mcap");
    let r = http(&addr, "GET", &mcap_path, Some(&cookie), &[], None).await;
    assert_eq!(r.status, 404, "no recording before the scan runs");

    // A live client while the scan runs: the gauge must count it.
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        format!("ws://{addr}/api/v1/robot/live"),
    )
    .expect("request");
    req.headers_mut()
        .insert("cookie", cookie.parse().expect("header"));
    let (ws, _) = tokio_tungstenite::connect_async(req)
        .await
        .expect("websocket");

    let r = http(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        &[],
        None,
    )
    .await;
    assert_eq!(r.status, 200, "{}", r.json());
    let early = http(&addr, "GET", &mcap_path, Some(&cookie), &[], None).await;
    let state_then = http(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}"),
        Some(&cookie),
        &[],
        None,
    )
    .await
    .json()["state"]
        .clone();
    assert!(
        early.status == 409 || (early.status == 200 && state_then != "running"),
        "while running: {} {}",
        early.status,
        early.json()
    );

    // Wait for the end, polling the scan (each poll is a request the metrics must count).
    let deadline = Instant::now() + Duration::from_secs(240);
    let mut polls = 0;
    let scan = loop {
        assert!(Instant::now() < deadline, "the scan did not end");
        let s = http(
            &addr,
            "GET",
            &format!("/api/v1/scans/{id}"),
            Some(&cookie),
            &[],
            None,
        )
        .await
        .json();
        polls += 1;
        if s["state"] != "running" {
            break s;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(scan["state"], "completed", "{scan}");
    let sweep_s = scan["result"]["duration_s"].as_f64().expect("duration");

    // The file is finished at the first control tick after the scan: moments after its end.
    let deadline = Instant::now() + Duration::from_secs(30);
    let mcap = loop {
        let r = http(&addr, "GET", &mcap_path, Some(&cookie), &[], None).await;
        if r.status == 200 {
            break r;
        }
        assert!(Instant::now() < deadline, "no recording: {}", r.status);
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(mcap.header("x-spinesweep-recording"), Some("recorded"));
    assert_eq!(&mcap.body[..8], b"\x89MCAP0\r\n", "MCAP magic");
    assert_eq!(
        http(&addr, "GET", &mcap_path, None, &[], None).await.status,
        401,
        "the recording is health data: authentication required"
    );
    let file = dir.join("download.mcap");
    std::fs::write(&file, &mcap.body).expect("write");

    // Read back by Python's mcap.
    let out = Command::new(&python)
        .arg(PathBuf::from(ROOT).join("tests/python/check_mcap.py"))
        .arg(&file)
        .output()
        .expect("run check_mcap.py");
    assert!(
        out.status.success(),
        "check_mcap.py: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let py: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    println!("python mcap: {py}");
    let topics = &py["topics"];
    let ticks = topics["/joint_states"]["count"].as_u64().expect("count");
    for t in [
        "/probe/pose",
        "/probe/wrench",
        "/setpoint",
        "/guidance",
        "/control/tick",
    ] {
        assert_eq!(topics[t]["count"].as_u64(), Some(ticks), "{t}");
    }
    // Every control tick of the scan, at the servo period of 4 ms.
    let rate = topics["/joint_states"]["rate_hz"].as_f64().expect("rate");
    assert!((rate - 250.0).abs() < 2.5, "joint states at {rate} Hz");
    assert_eq!(
        py["sequence_gaps"], 0,
        "no tick lost at the simulated clock"
    );
    assert!(
        ticks as f64 >= sweep_s * 250.0,
        "{ticks} ticks for a {sweep_s} s sweep"
    );
    let sweep = &py["sweep"];
    let recorded_sweep_s = sweep["duration_s"].as_f64().expect("sweep");
    assert!(
        (recorded_sweep_s - sweep_s).abs() < 0.5,
        "sweep of {recorded_sweep_s} s in the recording, {sweep_s} s reported"
    );
    let fps = sweep["frame_rate_hz"].as_f64().expect("fps");
    assert!((8.0..=12.0).contains(&fps), "{fps} frames/s in the sweep");
    let frames = http(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/frames?per_page=1"),
        Some(&cookie),
        &[],
        None,
    )
    .await
    .json()["total"]
        .as_u64()
        .expect("total");
    assert_eq!(topics["/ultrasound/image"]["count"].as_u64(), Some(frames));
    assert_eq!(topics["/ultrasound/frame"]["count"].as_u64(), Some(frames));
    let meta = &py["metadata"];
    assert_eq!(meta["spinesweep.scan"]["scan_id"], id.to_string());
    assert_eq!(meta["spinesweep.scan_end"]["outcome"], "completed");
    assert_eq!(meta["spinesweep.scan_end"]["recording_dropped"], "0");
    println!(
        "recording: {} bytes, {} messages, {:.1} s of scan ({:.2} MB per minute)",
        mcap.body.len(),
        py["messages"],
        topics["/joint_states"]["span_s"].as_f64().unwrap_or(0.0),
        mcap.body.len() as f64 / 1e6 / topics["/joint_states"]["span_s"].as_f64().unwrap_or(1.0)
            * 60.0
    );

    // The command line's export: the same file, and its figures.
    let exported = dir.join("export.mcap");
    let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .args([
            "export",
            "mcap",
            "--scan",
            &id.to_string(),
            "--json",
            "--out",
        ])
        .arg(&exported)
        .arg("--config")
        .arg(&config)
        .output()
        .expect("export");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        stdout.lines().count(),
        1,
        "exactly one JSON object: {stdout}"
    );
    let ex: Value = serde_json::from_str(&stdout).expect("JSON");
    assert_eq!(ex["source"], "recorded");
    assert_eq!(ex["messages"], py["messages"]);
    assert_eq!(ex["channels"]["/joint_states"].as_u64(), Some(ticks));
    assert_eq!(
        std::fs::read(&exported).expect("exported"),
        mcap.body,
        "the export is the recorded file"
    );
    for (args, why) in [
        (vec!["--scan", "99999", "--out", "x.mcap"], "no such scan"),
        (
            vec![
                "--scan",
                &id.to_string(),
                "--out",
                "/nonexistent-dir/x.mcap",
            ],
            "no directory",
        ),
        (vec!["--scan", "abc", "--out", "x.mcap"], "invalid value"),
        (vec!["--scan", &id.to_string()], "required"),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
            .args(["export", "mcap"])
            .args(&args)
            .arg("--config")
            .arg(&config)
            .output()
            .expect("export");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
        assert!(err.contains(why), "{args:?}: {err}");
    }

    // The metrics after all that.
    let r = http(&addr, "GET", "/metrics", Some(&cookie), &[], None).await;
    assert_eq!(r.status, 200);
    assert!(r
        .header("content-type")
        .is_some_and(|c| c.starts_with("text/plain; version=0.0.4")));
    let text = String::from_utf8_lossy(&r.body).to_string();
    let m = samples(&text);
    for family in [
        "spinesweep_control_tick_seconds histogram",
        "spinesweep_control_ticks_total counter",
        "spinesweep_control_overruns_total counter",
        "spinesweep_control_qp_failures_total counter",
        "spinesweep_force_error_newtons histogram",
        "spinesweep_websocket_clients gauge",
        "spinesweep_http_request_duration_seconds histogram",
        "spinesweep_recording_dropped_total counter",
    ] {
        assert!(
            text.contains(&format!("# TYPE {family}\n")),
            "no {family}:\n{text}"
        );
    }
    let seen_ticks = get(&m, "spinesweep_control_ticks_total");
    assert!(
        seen_ticks >= ticks as f64,
        "{seen_ticks} ticks seen, {ticks} recorded"
    );
    assert_eq!(get(&m, "spinesweep_control_tick_seconds_count"), seen_ticks);
    let mean_tick_s = get(&m, "spinesweep_control_tick_seconds_sum") / seen_ticks;
    assert!(
        mean_tick_s > 1e-6 && mean_tick_s < 4e-3,
        "mean control update {mean_tick_s} s"
    );
    assert!(get(&m, "spinesweep_control_overruns_total") < seen_ticks * 0.05);
    assert_eq!(get(&m, "spinesweep_control_qp_failures_total"), 0.0);
    let sweep_ticks = get(&m, "spinesweep_force_error_newtons_count");
    assert!(
        sweep_ticks >= recorded_sweep_s * 250.0 * 0.95,
        "{sweep_ticks}"
    );
    let mean_error = get(&m, "spinesweep_force_error_newtons_sum") / sweep_ticks;
    assert!(
        mean_error < 2.0,
        "mean force error {mean_error} N over the sweep"
    );
    assert_eq!(get(&m, "spinesweep_websocket_clients"), 1.0);
    assert_eq!(get(&m, "spinesweep_recording_dropped_total"), 0.0);
    let polled = get(
        &m,
        "spinesweep_http_request_duration_seconds_count{method=\"GET\",route=\"/api/v1/scans/{id}\",status=\"200\"}",
    );
    assert!(polled >= polls as f64, "{polled} of {polls} polls counted");
    assert!(m.contains_key(
        "spinesweep_http_request_duration_seconds_count{method=\"GET\",route=\"/api/v1/scans/{id}/recording.mcap\",status=\"401\"}"
    ));
    assert!(m.contains_key(
        "spinesweep_http_request_duration_seconds_count{method=\"GET\",route=\"/api/v1/scans/{id}/recording.mcap\",status=\"404\"}"
    ));
    assert!(
        !text.contains(&format!("/scans/{id}\"")) && !text.contains("Sim Phantom"),
        "a raw path or a patient datum in a label:\n{text}"
    );
    drop(ws);

    // A tablet's API key reads the metrics too (Prometheus' bearer credentials).
    let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .args([
            "apikey",
            "create",
            "--name",
            "prometheus",
            "--json",
            "--config",
        ])
        .arg(&config)
        .output()
        .expect("apikey");
    let key: Value = serde_json::from_slice(&out.stdout).expect("key");
    let key = key["key"].as_str().expect("key");
    assert_eq!(
        http(&addr, "GET", "/metrics", Some(key), &[], None)
            .await
            .status,
        200
    );
    assert_eq!(
        http(&addr, "GET", &mcap_path, Some(key), &[], None)
            .await
            .status,
        200,
        "a tablet reads recordings like frames"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_logs_carry_the_request_id_that_the_response_echoes() {
    let dir = tempdir("interop-logs");
    let config = write_config(&dir, "max", "metrics_public = true");
    let server = start(&config, &[("SPINESWEEP_LOG_FORMAT", "json")]);
    let addr = server.addr.clone();

    let given = "req-3f9c-interop";
    let r = http(
        &addr,
        "GET",
        "/healthz",
        None,
        &[("x-request-id", given)],
        None,
    )
    .await;
    assert_eq!(r.status, 200);
    assert_eq!(r.header("x-request-id"), Some(given), "echoed");
    let r = http(&addr, "GET", "/api/v1/patients?q=Secret", None, &[], None).await;
    assert_eq!(r.status, 401);
    let made = r
        .header("x-request-id")
        .expect("made when absent")
        .to_string();
    assert_eq!(made.len(), 36, "a UUID: {made}");
    assert_eq!(made.matches('-').count(), 4, "a UUID: {made}");
    assert_ne!(made, given);
    // Public here by configuration.
    assert_eq!(
        http(&addr, "GET", "/metrics", None, &[], None).await.status,
        200
    );

    // The answered lines arrive right after the responses.
    let deadline = Instant::now() + Duration::from_secs(10);
    let lines = loop {
        let lines = server.log_lines();
        let answered = lines.iter().filter(|l| l.contains("\"answered\"")).count();
        if answered >= 3 || Instant::now() > deadline {
            break lines;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let objects: Vec<Value> = lines
        .iter()
        .map(|l| {
            serde_json::from_str::<Value>(l)
                .unwrap_or_else(|e| panic!("a stderr line that is not JSON ({e}): {l}"))
        })
        .collect();
    for o in &objects {
        assert!(
            o.is_object() && o["level"].is_string() && o["timestamp"].is_string(),
            "{o}"
        );
    }
    let answered = |id: &str| {
        objects
            .iter()
            .find(|o| o["fields"]["message"] == "answered" && o["span"]["request_id"] == id)
            .cloned()
    };
    let first = answered(given).unwrap_or_else(|| panic!("no line with {given}: {lines:#?}"));
    assert_eq!(first["span"]["path"], "/healthz");
    assert_eq!(first["fields"]["status"], 200);
    let second = answered(&made).unwrap_or_else(|| panic!("no line with {made}: {lines:#?}"));
    assert_eq!(second["fields"]["status"], 401);
    assert!(
        !lines.iter().any(|l| l.contains("Secret")),
        "a query string (a patient search) was logged"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_recording_of_a_scan_whose_server_was_killed_is_recovered_up_to_the_kill() {
    let python = python_with_mcap();
    let dir = tempdir("interop-kill");
    let config = write_config(&dir, "realtime", "");
    let mut server = start(&config, &[]);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let id = new_scan(&addr, &cookie, 200.0).await;
    let r = http(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        &[],
        None,
    )
    .await;
    assert_eq!(r.status, 200, "{}", r.json());
    // At the wall clock: 3 s of scan, then kill -9.
    let recorded_s = 3.0;
    tokio::time::sleep(Duration::from_secs_f64(recorded_s)).await;
    server.child.kill().expect("kill");
    server.child.wait().expect("wait");
    drop(server);
    let partial = dir.join(format!("data/scans/{id}/recording.mcap.partial"));
    assert!(partial.exists(), "the kill left {}", partial.display());

    let server = start(&config, &[]);
    let addr = server.addr.clone();
    let r = http(
        &addr,
        "POST",
        "/api/v1/session",
        None,
        &[],
        Some(serde_json::json!({"name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_eq!(r.status, 200);
    let cookie = r
        .header("set-cookie")
        .expect("cookie")
        .split(';')
        .next()
        .expect("c")
        .to_string();
    let r = http(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/recording.mcap"),
        Some(&cookie),
        &[],
        None,
    )
    .await;
    assert_eq!(r.status, 200);
    assert_eq!(r.header("x-spinesweep-recording"), Some("recovered"));
    let file = dir.join("recovered.mcap");
    std::fs::write(&file, &r.body).expect("write");
    let out = Command::new(&python)
        .arg(PathBuf::from(ROOT).join("tests/python/check_mcap.py"))
        .arg("--partial")
        .arg(&file)
        .output()
        .expect("run check_mcap.py");
    assert!(
        out.status.success(),
        "check_mcap.py: {}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let py: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    println!("python mcap (recovered): {py}");
    let joints = &py["topics"]["/joint_states"];
    // The writer hands a chunk to the OS every second: all but about the last second survives.
    let kept_s = joints["span_s"].as_f64().expect("span");
    assert!(
        kept_s >= recorded_s - 2.0 && kept_s <= recorded_s + 0.5,
        "{kept_s} s of {recorded_s} s kept"
    );
    let rate = joints["rate_hz"].as_f64().expect("rate");
    assert!((rate - 250.0).abs() < 5.0, "joint states at {rate} Hz");

    // The command line rebuilds the same.
    let exported = dir.join("export.mcap");
    let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .args([
            "export",
            "mcap",
            "--scan",
            &id.to_string(),
            "--json",
            "--out",
        ])
        .arg(&exported)
        .arg("--config")
        .arg(&config)
        .output()
        .expect("export");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ex: Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert_eq!(ex["source"], "recovered");
    assert_eq!(ex["messages"], py["messages"]);
}
