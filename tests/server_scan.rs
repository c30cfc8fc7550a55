//! `spinesweep serve` as a process, end to end on the real control thread (embedded simulator):
//! a whole scan driven over HTTP and watched over WebSocket at `--speed max`; and a server killed
//! mid-scan, restarted, finding the scan interrupted with the telemetry it had recorded.
use serde_json::{json, Value};
use std::process::Command;
use std::time::{Duration, Instant};

#[path = "support/server.rs"]
mod support;
use support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_whole_scan_over_http_and_websocket_at_max_speed() {
    use futures_util_lite::next_message;
    let dir = tempdir("e2e-scan");
    let config = write_config(&dir, "max");
    let server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let id = new_scan(&addr, &cookie, 80.0).await;

    // Watch the scan's live stream, then start it.
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        format!("ws://{addr}/api/v1/scans/{id}/live"),
    )
    .expect("request");
    req.headers_mut()
        .insert("cookie", cookie.parse().expect("header"));
    let (mut ws, _) = tokio_tungstenite::connect_async(req)
        .await
        .expect("websocket");
    let (s, started) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{started}");
    assert_eq!(started["state"], "running");
    let (s, again) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 409, "{again}");

    let (mut samples, mut frames, mut pngs, mut max_progress, mut sweep_forces) =
        (0, 0, 0, 0.0f64, Vec::new());
    let mut ended = None;
    let deadline = Instant::now() + Duration::from_secs(240);
    while ended.is_none() {
        assert!(Instant::now() < deadline, "no end after {samples} samples");
        match next_message(&mut ws, Duration::from_secs(60)).await {
            Some(tokio_tungstenite::tungstenite::Message::Text(t)) => {
                let v: Value = serde_json::from_str(&t).expect("json");
                match v["type"].as_str() {
                    Some("sample") => {
                        samples += 1;
                        assert_eq!(v["scan_id"], id);
                        max_progress = max_progress.max(v["progress"].as_f64().unwrap_or(0.0));
                        if v["activity"] == "sweep" {
                            sweep_forces.push(v["force_measured_n"].as_f64().expect("force"));
                        }
                        assert_eq!(v["q"].as_array().expect("q").len(), 6);
                    }
                    Some("frame") => frames += 1,
                    Some("ended") => ended = Some(v),
                    _ => {}
                }
            }
            Some(tokio_tungstenite::tungstenite::Message::Binary(b)) => {
                assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n");
                pngs += 1;
            }
            Some(_) => {}
            None => panic!("the live stream closed before the scan ended"),
        }
    }
    let ended = ended.expect("ended");
    assert_eq!(ended["outcome"], "completed", "{ended}");
    assert!(samples > 100, "{samples} samples");
    assert!(max_progress > 0.95, "progress reached {max_progress}");
    assert!(
        frames > 0 && frames == pngs,
        "{frames} frame messages, {pngs} PNGs"
    );
    let mean = sweep_forces.iter().sum::<f64>() / sweep_forces.len() as f64;
    assert!(
        (mean - 10.0).abs() < 1.5,
        "mean measured force over the sweep {mean} N"
    );

    let (_, scan) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(scan["state"], "completed", "{scan}");
    assert!(
        scan["result"]["duration_s"].as_f64().expect("duration") > 5.0,
        "{scan}"
    );
    let (_, t) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/transitions"),
        Some(&cookie),
        None,
    )
    .await;
    let states: Vec<&str> = t
        .as_array()
        .expect("t")
        .iter()
        .map(|x| x["to_state"].as_str().expect("s"))
        .collect();
    assert_eq!(states, ["created", "running", "completed"]);
    assert_eq!(t[1]["actor"], "user:ada");
    assert_eq!(t[2]["actor"], "system");

    // The tablet's view, with a key made by the command line while the server runs.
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
    let (s, f) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/frames?per_page=5"),
        Some(&key),
        None,
    )
    .await;
    assert_eq!(s, 200);
    assert!(f["total"].as_i64().expect("total") >= frames as i64, "{f}");
    let index = f["items"][0]["index"].as_i64().expect("index");
    let (s, headers, png) = http(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/frames/{index}"),
        Some(&key),
        None,
    )
    .await;
    assert_eq!(s, 200);
    assert!(headers
        .iter()
        .any(|(k, v)| k == "content-type" && v == "image/png"));
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let (s, _, csv) = http(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/telemetry.csv"),
        Some(&key),
        None,
    )
    .await;
    assert_eq!(s, 200);
    let rows = String::from_utf8_lossy(&csv).lines().count() - 1;
    assert!(
        rows >= samples * 9 / 10,
        "{rows} telemetry rows for {samples} live samples"
    );
    let (s, _) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/abort"),
        Some(&key),
        None,
    )
    .await;
    assert_eq!(s, 403, "a key cannot abort");
    let (s, _) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/abort"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 409, "a completed scan cannot be aborted");
    let (_, audit) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/audit?target_kind=scan&target_id={id}"),
        Some(&cookie),
        None,
    )
    .await;
    let actions: Vec<&str> = audit["items"]
        .as_array()
        .expect("items")
        .iter()
        .map(|x| x["action"].as_str().expect("a"))
        .collect();
    assert_eq!(actions, ["export", "finish", "start", "create"], "{audit}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_running_when_the_server_is_killed_is_interrupted_at_restart_with_its_telemetry() {
    use futures_util_lite::next_message;
    let dir = tempdir("e2e-kill");
    let config = write_config(&dir, "realtime");
    let mut server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let id = new_scan(&addr, &cookie, 200.0).await;
    let (s, _) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200);
    // Let it record for a while (it needs 20 s of sweep alone), then kill -9.
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        format!("ws://{addr}/api/v1/robot/live"),
    )
    .expect("request");
    req.headers_mut()
        .insert("cookie", cookie.parse().expect("header"));
    let (mut ws, _) = tokio_tungstenite::connect_async(req)
        .await
        .expect("websocket");
    let mut n = 0;
    while n < 100 {
        if let Some(tokio_tungstenite::tungstenite::Message::Text(_)) =
            next_message(&mut ws, Duration::from_secs(30)).await
        {
            n += 1;
        }
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    server.child.kill().expect("kill");
    server.child.wait().expect("wait");
    drop(server);

    let server = start(&config);
    assert!(
        server.setup_token.is_none(),
        "no second setup link once an account exists"
    );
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
        .expect("cookie")
        .1
        .split(';')
        .next()
        .expect("c")
        .to_string();
    let (_, scan) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(scan["state"], "interrupted", "{scan}");
    let (_, t) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/transitions"),
        Some(&cookie),
        None,
    )
    .await;
    let last = t.as_array().expect("t").last().cloned().expect("one");
    assert_eq!(last["from_state"], "running");
    assert_eq!(last["actor"], "system");
    let (_, _, csv) = http(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/telemetry.csv"),
        Some(&cookie),
        None,
    )
    .await;
    let rows = String::from_utf8_lossy(&csv).lines().count() - 1;
    assert!(rows >= 50, "{rows} telemetry rows kept through the kill");
    // The robot is free again: a new scan can start.
    let (s, again) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 409, "an interrupted scan stays interrupted: {again}");
}

/// Polls a demonstration until it is no longer `recording`.
async fn demonstration_ended(addr: &str, cookie: &str, id: i64) -> Value {
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let (s, d) = json_call(
            addr,
            "GET",
            &format!("/api/v1/demonstrations/{id}"),
            Some(cookie),
            None,
        )
        .await;
        assert_eq!(s, 200, "{d}");
        if d["state"] != "recording" {
            return d;
        }
        assert!(Instant::now() < deadline, "still recording: {d}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Issue 8's demonstrations and profiles on the real control thread at `--speed max`: the
/// simulated expert's stroke recorded in manual mode through the service loop, a second one stopped
/// early, their CSVs, a profile learned from them and a scan that uses it; a recording refused
/// during the scan and a scan refused during a recording.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demonstrations_recorded_in_manual_mode_teach_a_profile_a_scan_uses() {
    use futures_util_lite::next_message;
    let dir = tempdir("e2e-demos");
    let config = write_config(&dir, "max");
    let server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let t0 = Instant::now();

    // A whole stroke of 60 mm at 10 mm/s.
    let (s, d1) = json_call(
        &addr,
        "POST",
        "/api/v1/demonstrations",
        Some(&cookie),
        Some(json!({"length_mm": 60.0, "speed_mm_s": 10.0, "force_n": 8.0})),
    )
    .await;
    assert_eq!(s, 202, "{d1}");
    assert_eq!(d1["state"], "recording");
    let id1 = d1["id"].as_i64().expect("id");
    // One at a time, and no scan meanwhile.
    let (s, again) = json_call(
        &addr,
        "POST",
        "/api/v1/demonstrations",
        Some(&cookie),
        Some(json!({})),
    )
    .await;
    assert_eq!(s, 409, "{again}");
    let scan = new_scan(&addr, &cookie, 40.0).await;
    let (s, refused) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{scan}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 409, "{refused}");
    let d1 = demonstration_ended(&addr, &cookie, id1).await;
    assert_eq!(d1["state"], "recorded", "{d1}");
    assert_eq!(d1["outcome"], "completed", "{d1}");
    let reached = d1["figures"]["reached_mm"].as_f64().expect("reached");
    assert!(reached > 59.0, "{d1}");
    // 6 s of stroke at 10 mm/s give about 120 samples at 0.05 s (the pace is uneven).
    let n1 = d1["samples"].as_i64().expect("samples");
    assert!((80..=200).contains(&n1), "{n1} samples: {d1}");
    let force = d1["figures"]["force_true_mean_n"].as_f64().expect("force");
    assert!((force - 8.0).abs() < 2.0, "true force {force} N: {d1}");
    let recorded_s = t0.elapsed().as_secs_f64();

    // The second is stopped by the operator once 2 s of manual mode have gone by (of a 100 mm
    // stroke that needs 10 s): what was recorded is kept.
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        format!("ws://{addr}/api/v1/robot/live"),
    )
    .expect("request");
    req.headers_mut()
        .insert("cookie", cookie.parse().expect("header"));
    let (mut ws, _) = tokio_tungstenite::connect_async(req)
        .await
        .expect("websocket");
    let (s, d2) = json_call(
        &addr,
        "POST",
        "/api/v1/demonstrations",
        Some(&cookie),
        Some(json!({"length_mm": 100.0, "seed": 7})),
    )
    .await;
    assert_eq!(s, 202, "{d2}");
    let id2 = d2["id"].as_i64().expect("id");
    let mut manual_from = None;
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        assert!(Instant::now() < deadline, "no manual mode seen");
        let Some(tokio_tungstenite::tungstenite::Message::Text(t)) =
            next_message(&mut ws, Duration::from_secs(30)).await
        else {
            continue;
        };
        let v: Value = serde_json::from_str(&t).expect("json");
        if v["type"] != "sample" || v["activity"] != "demonstrate" {
            continue;
        }
        let t = v["t"].as_f64().expect("t");
        let from = *manual_from.get_or_insert(t);
        if t - from >= 4.0 {
            break;
        }
    }
    drop(ws);
    let (s, stopped) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/demonstrations/{id2}/stop"),
        Some(&cookie),
        None,
    )
    .await;
    assert!(s == 200 || s == 202, "{s}: {stopped}");
    let d2 = demonstration_ended(&addr, &cookie, id2).await;
    assert_eq!(d2["state"], "recorded", "{d2}");
    assert_eq!(d2["outcome"], "stopped", "{d2}");
    let n2 = d2["samples"].as_i64().expect("samples");
    // 4 s of manual mode less 1.8 s of zeroing and pressing: about 2.2 s of stroke, 44 samples
    // (the stop lands a few live samples late).
    assert!((30..=80).contains(&n2), "{n2} samples: {d2}");
    let reached = d2["figures"]["reached_mm"].as_f64().expect("reached");
    assert!(reached > 10.0 && reached < 60.0, "{d2}");
    let (s, again) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/demonstrations/{id2}/stop"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 409, "{again}");

    // The list and the CSVs: one row per sample, ten columns.
    let (_, list) = json_call(&addr, "GET", "/api/v1/demonstrations", Some(&cookie), None).await;
    assert_eq!(list["total"], 2, "{list}");
    assert_eq!(list["items"][0]["id"], id2, "newest first");
    for (id, n) in [(id1, n1), (id2, n2)] {
        let (s, headers, csv) = http(
            &addr,
            "GET",
            &format!("/api/v1/demonstrations/{id}/samples.csv"),
            Some(&cookie),
            None,
        )
        .await;
        assert_eq!(s, 200);
        assert!(headers
            .iter()
            .any(|(k, v)| k == "content-type" && v == "text/csv"));
        let text = String::from_utf8(csv).expect("utf-8");
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some("t,x,y,z,rx,ry,rz,fx,fy,fz"));
        let rows: Vec<Vec<f64>> = lines
            .map(|l| l.split(',').map(|x| x.parse().expect("number")).collect())
            .collect();
        assert_eq!(rows.len() as i64, n, "demonstration {id}");
        assert!(rows.iter().all(|r| r.len() == 10));
        // Up the back (base +z for this phantom) by about the stroke, pressing.
        let rise = rows.last().expect("last")[3] - rows[0][3];
        assert!(rise > 0.01, "demonstration {id} rose {rise} m");
        let mean_f: f64 = rows
            .iter()
            .map(|r| (r[7] * r[7] + r[8] * r[8] + r[9] * r[9]).sqrt())
            .sum::<f64>()
            / rows.len() as f64;
        assert!(mean_f > 4.0, "demonstration {id}: sensed {mean_f} N");
    }

    // A profile from both, then a scan with it.
    let (s, p) = json_call(
        &addr,
        "POST",
        "/api/v1/profiles",
        Some(&cookie),
        Some(json!({"name": "two-strokes", "demonstration_ids": [id1, id2], "k": 3})),
    )
    .await;
    assert_eq!(s, 201, "{p}");
    let profile = p["id"].as_i64().expect("id");
    let (_, p) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/profiles/{profile}"),
        Some(&cookie),
        None,
    )
    .await;
    for g in [
        "position_gmm",
        "velocity_gmm",
        "orientation_gmm",
        "angular_velocity_gmm",
    ] {
        assert_eq!(p[g]["priors"].as_array().expect("priors").len(), 3, "{g}");
    }
    assert!(p["schedule"].as_array().expect("schedule").len() > 10);
    let (s, sc) = json_call(
        &addr,
        "POST",
        "/api/v1/scans",
        Some(&cookie),
        Some(
            json!({"patient_id": 1, "speed_mm_s": 10.0, "length_mm": 40.0,
                    "profile_id": profile}),
        ),
    )
    .await;
    assert_eq!(s, 201, "{sc}");
    let with_profile = sc["id"].as_i64().expect("id");
    let (s, started) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{with_profile}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{started}");
    let (s, refused) = json_call(
        &addr,
        "POST",
        "/api/v1/demonstrations",
        Some(&cookie),
        Some(json!({})),
    )
    .await;
    assert_eq!(s, 409, "no recording during a scan: {refused}");
    let deadline = Instant::now() + Duration::from_secs(180);
    let done = loop {
        let (_, sc) = json_call(
            &addr,
            "GET",
            &format!("/api/v1/scans/{with_profile}"),
            Some(&cookie),
            None,
        )
        .await;
        if sc["state"] != "running" {
            break sc;
        }
        assert!(Instant::now() < deadline, "{sc}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(done["state"], "completed", "{done}");
    let f = &done["result"]["force_true_error_n"];
    eprintln!(
        "demonstrations: first recorded in {recorded_s:.1} s wall ({n1} samples), second {n2} \
         samples; scan with the profile: force error {f}, lateral {}",
        done["result"]["lateral_error_mm"]
    );
    assert!(f["rms"].as_f64().expect("rms") < 1.0, "{done}");
    // The refused recordings left nothing behind.
    let (_, list) = json_call(&addr, "GET", "/api/v1/demonstrations", Some(&cookie), None).await;
    assert_eq!(list["total"], 2, "{list}");
    // Who recorded and who learned.
    let (_, audit) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/audit?target_kind=impedance_profile&target_id={profile}"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(audit["items"][0]["action"], "learn", "{audit}");
    assert_eq!(audit["items"][0]["actor_name"], "ada", "{audit}");
    let (_, audit) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/audit?target_kind=demonstration&target_id={id2}"),
        Some(&cookie),
        None,
    )
    .await;
    let actions: Vec<&str> = audit["items"]
        .as_array()
        .expect("items")
        .iter()
        .map(|x| x["action"].as_str().expect("a"))
        .collect();
    assert_eq!(actions, ["export", "finish", "stop", "record"], "{audit}");
}

/// One WebSocket message, or `None` on close, error or timeout.
/// Issue 10, requirement 6: a scan started by an operator needs the console's heartbeat. While a
/// signed-in client sends `{"type":"heartbeat"}` on the scan's live socket the scan runs; once it
/// stops, the scan faults after `heartbeat_timeout_s` (1 s here) and the probe backs off, with the
/// cause in the scan's transitions.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scan_faults_when_the_operators_heartbeat_stops() {
    use futures_util::SinkExt;
    use futures_util_lite::next_message;
    use tokio_tungstenite::tungstenite::Message;
    let dir = tempdir("e2e-heartbeat");
    let config = write_config(&dir, "realtime");
    let text = std::fs::read_to_string(&config).expect("config");
    std::fs::write(
        &config,
        text.replace("heartbeat_timeout_s = 0", "heartbeat_timeout_s = 1"),
    )
    .expect("config");
    let server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let id = new_scan(&addr, &cookie, 200.0).await;
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        format!("ws://{addr}/api/v1/scans/{id}/live"),
    )
    .expect("request");
    req.headers_mut()
        .insert("cookie", cookie.parse().expect("header"));
    let (mut ws, _) = tokio_tungstenite::connect_async(req)
        .await
        .expect("websocket");
    let (s, _) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200);
    // 4 s of heartbeats every 250 ms: four timeouts' worth, and the scan still runs.
    let beat_until = std::time::Instant::now() + Duration::from_secs(4);
    while std::time::Instant::now() < beat_until {
        ws.send(Message::Text(r#"{"type":"heartbeat"}"#.into()))
            .await
            .expect("send");
        let _ = next_message(&mut ws, Duration::from_millis(250)).await;
    }
    let (_, scan) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(scan["state"], "running", "with heartbeats: {scan}");
    // Silence (the socket stays open and is read): faulted within a few seconds.
    let stopped = std::time::Instant::now();
    let state = loop {
        let _ = next_message(&mut ws, Duration::from_millis(100)).await;
        let (_, scan) = json_call(
            &addr,
            "GET",
            &format!("/api/v1/scans/{id}"),
            Some(&cookie),
            None,
        )
        .await;
        if scan["state"] != "running" {
            break scan["state"].clone();
        }
        assert!(
            stopped.elapsed() < Duration::from_secs(15),
            "still running without a heartbeat"
        );
    };
    assert_eq!(state, "faulted");
    let (_, t) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/transitions"),
        Some(&cookie),
        None,
    )
    .await;
    let text = t.to_string();
    assert!(text.contains("heartbeat"), "{text}");
}

mod futures_util_lite {
    use futures_util::StreamExt;
    use std::time::Duration;
    use tokio_tungstenite::tungstenite::Message;

    pub async fn next_message<S>(ws: &mut S, timeout: Duration) -> Option<Message>
    where
        S: futures_util::Stream<Item = Result<Message, tokio_tungstenite::tungstenite::Error>>
            + Unpin,
    {
        match tokio::time::timeout(timeout, ws.next()).await {
            Ok(Some(Ok(m))) => Some(m),
            _ => None,
        }
    }
}
