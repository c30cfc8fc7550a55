//! Issue 20, the server's requirements: an abort that nothing can delay (4), a second server that
//! refuses (5), a heartbeat that belongs to the scan (6).
//!
//! `serve` as a process for the data directory's lock, the heartbeat and the sockets; the app in
//! this process (`app(state).oneshot`, each request from the client address the test chooses) on
//! the real control thread for the abort under a login flood, the hash queue, the login limits and
//! a start whose record fails.
use axum::body::Body;
use axum::http::{header, Method, Request, StatusCode};
use futures_util::SinkExt;
use http_body_util::BodyExt;
use serde_json::{json, Value};
use spinesweep_server::config::ServerConfig;
use spinesweep_server::{app, AppState};
use std::net::SocketAddr;
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_tungstenite::tungstenite::Message;
use tower::ServiceExt;

#[path = "support/server.rs"]
mod support;
use support::*;

// ---------------------------------------------------------------------------------------------
// `serve` as a process.

/// Requirement 5: a second `serve` on the same data directory exits with code 2 and one line naming
/// the holder, before it touches the database: the first server's running scan stays `running`
/// (today's second server marked it `interrupted`), and the first server still aborts it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_server_on_the_same_data_refuses_and_leaves_the_running_scan_running() {
    let dir = tempdir("second-serve");
    let config = write_config(&dir, "realtime");
    let server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let id = new_scan(&addr, &cookie, 300.0).await;
    start_scan(&addr, &cookie, id).await;

    let mut second = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .args(["serve", "--config"])
        .arg(&config)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = second.try_wait().expect("wait") {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(20) {
            let _ = second.kill();
            let _ = second.wait();
            panic!("the second server did not refuse the data directory");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(&mut second.stderr.take().expect("stderr"), &mut stderr)
        .expect("stderr");
    assert_eq!(status.code(), Some(2), "{stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line: {stderr}");
    let pid = server.child.id();
    assert!(lines[0].contains(&format!("pid {pid}")), "{stderr}");
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").expect("hostname");
    assert!(lines[0].contains(host.trim()), "{stderr}");
    assert!(
        lines[0].contains("since 20"),
        "the holder's start time: {stderr}"
    );

    let (_, scan) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(scan["state"], "running", "{scan}");
    let (_, t) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/transitions"),
        Some(&cookie),
        None,
    )
    .await;
    assert!(!t.to_string().contains("interrupted"), "{t}");
    let (s, aborted) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/abort"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{aborted}");
    assert_eq!(aborted["state"], "aborted");
}

/// Reads what has arrived for up to `d` (the server's sends never pile up); `false` once the socket
/// is closed.
async fn drain(ws: &mut Ws, d: Duration) -> bool {
    use futures_util::StreamExt;
    let end = tokio::time::Instant::now() + d;
    loop {
        match tokio::time::timeout_at(end, ws.next()).await {
            Err(_) => return true,
            Ok(Some(Ok(Message::Close(_)))) | Ok(None) | Ok(Some(Err(_))) => return false,
            Ok(Some(Ok(_))) => {}
        }
    }
}

async fn beat(ws: &mut Ws) {
    ws.send(Message::Text(r#"{"type":"heartbeat"}"#.into()))
        .await
        .expect("send");
}

/// A second account (operator `olga`), signed in; returns her cookie.
async fn second_operator(addr: &str, admin: &str) -> String {
    let (s, body) = json_call(
        addr,
        "POST",
        "/api/v1/users",
        Some(admin),
        Some(json!({"name": "olga", "role": "operator", "password": "operator password"})),
    )
    .await;
    assert_eq!(s, 201, "{body}");
    let (s, headers, _) = http(
        addr,
        "POST",
        "/api/v1/session",
        None,
        Some(json!({"name": "olga", "password": "operator password"})),
    )
    .await;
    assert_eq!(s, 200);
    headers
        .iter()
        .find(|(k, _)| k == "set-cookie")
        .expect("cookie")
        .1
        .split(';')
        .next()
        .expect("name=value")
        .to_string()
}

async fn scan_state(addr: &str, cookie: &str, id: i64) -> Value {
    json_call(
        addr,
        "GET",
        &format!("/api/v1/scans/{id}"),
        Some(cookie),
        None,
    )
    .await
    .1["state"]
        .clone()
}

/// Requirement 6: only the socket of the operator who started the scan, on that scan's own live
/// stream, keeps it alive. Her heartbeats there keep it running; once she stops, another operator's
/// heartbeats on the scan's stream and her own on the robot's stream do not: the scan faults for
/// the missing heartbeat.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn only_the_starting_operators_scan_socket_keeps_a_scan_alive() {
    let dir = tempdir("heartbeat-owner");
    let config = write_config(&dir, "realtime");
    let text = std::fs::read_to_string(&config).expect("config");
    std::fs::write(
        &config,
        text.replace("heartbeat_timeout_s = 0", "heartbeat_timeout_s = 1"),
    )
    .expect("config");
    let server = start(&config);
    let addr = server.addr.clone();
    let ada = setup_admin(&server).await;
    let olga = second_operator(&addr, &ada).await;
    let id = new_scan(&addr, &ada, 300.0).await;
    let scan_path = format!("/api/v1/scans/{id}/live");
    let mut ada_scan = live_socket(&addr, &scan_path, &ada).await;
    let mut ada_robot = live_socket(&addr, "/api/v1/robot/live", &ada).await;
    let mut olga_scan = live_socket(&addr, &scan_path, &olga).await;
    start_scan(&addr, &ada, id).await;
    let until = Instant::now() + Duration::from_secs(3);
    while Instant::now() < until {
        beat(&mut ada_scan).await;
        for ws in [&mut ada_scan, &mut ada_robot, &mut olga_scan] {
            drain(ws, Duration::from_millis(80)).await;
        }
    }
    assert_eq!(
        scan_state(&addr, &ada, id).await,
        "running",
        "with the starting operator's heartbeats"
    );
    let stopped = Instant::now();
    let state = loop {
        beat(&mut olga_scan).await;
        beat(&mut ada_robot).await;
        for ws in [&mut ada_scan, &mut ada_robot, &mut olga_scan] {
            drain(ws, Duration::from_millis(80)).await;
        }
        let state = scan_state(&addr, &ada, id).await;
        if state != "running" {
            break state;
        }
        assert!(
            stopped.elapsed() < Duration::from_secs(15),
            "another user's heartbeats kept the scan alive"
        );
    };
    assert_eq!(state, "faulted");
    let (_, t) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/transitions"),
        Some(&ada),
        None,
    )
    .await;
    assert!(t.to_string().contains("heartbeat"), "{t}");
}

/// Requirement 6: a live socket closes when its session ends: at logout (only that session's
/// sockets), and when the session expires.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn live_sockets_close_at_logout_and_when_the_session_expires() {
    let dir = tempdir("socket-session");
    let config = write_config(&dir, "realtime");
    let text = std::fs::read_to_string(&config).expect("config");
    // Sessions of 9 s.
    std::fs::write(&config, format!("{text}session_hours = 0.0025\n")).expect("config");
    let server = start(&config);
    let addr = server.addr.clone();
    let ada = setup_admin(&server).await;
    let olga = second_operator(&addr, &ada).await;
    let olga_since = Instant::now();
    let id = new_scan(&addr, &ada, 100.0).await;
    let mut ada_robot = live_socket(&addr, "/api/v1/robot/live", &ada).await;
    let mut ada_scan = live_socket(&addr, &format!("/api/v1/scans/{id}/live"), &ada).await;
    let mut olga_robot = live_socket(&addr, "/api/v1/robot/live", &olga).await;
    assert!(drain(&mut ada_robot, Duration::from_millis(300)).await);
    let (s, _, _) = http(&addr, "DELETE", "/api/v1/session", Some(&ada), None).await;
    assert_eq!(s, 204);
    let logged_out = Instant::now();
    assert!(
        !drain(&mut ada_robot, Duration::from_secs(3)).await,
        "the robot stream of a logged-out session stays open"
    );
    assert!(
        !drain(&mut ada_scan, Duration::from_secs(1)).await,
        "the scan stream of a logged-out session stays open"
    );
    assert!(logged_out.elapsed() < Duration::from_secs(4));
    // Olga's session is still on: her stream keeps flowing until it expires.
    assert!(drain(&mut olga_robot, Duration::from_millis(500)).await);
    let closed = loop {
        if !drain(&mut olga_robot, Duration::from_millis(200)).await {
            break olga_since.elapsed();
        }
        assert!(
            olga_since.elapsed() < Duration::from_secs(20),
            "the stream outlived its session"
        );
    };
    assert!(
        closed > Duration::from_secs(8),
        "closed {closed:?} after login, before the session's 9 s"
    );
}

// ---------------------------------------------------------------------------------------------
// The app in this process.

const ROOT_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

/// A server configuration on the embedded simulator in real time, the data in `dir`.
fn config_in(dir: &std::path::Path) -> ServerConfig {
    ServerConfig {
        data_dir: dir.to_path_buf(),
        database: dir.join("spinesweep.db"),
        web_dir: format!("{ROOT_DIR}/web").into(),
        phantom: format!("{ROOT_DIR}/config/phantoms/straight.toml").into(),
        urdf: format!("{ROOT_DIR}/config/robots/xarm6.urdf").into(),
        speed: "realtime".into(),
        rt_priority: 0,
        heartbeat_timeout_s: 0.0,
        ..ServerConfig::default()
    }
}

/// The app on the real control thread, with its pump, and the admin's cookie.
async fn robot_state(dir: &std::path::Path) -> (AppState, String) {
    let cfg = config_in(dir);
    let pool = spinesweep_server::db::open(&cfg.database)
        .await
        .expect("database");
    let robot = spinesweep_server::robot::service::start(&cfg, "").expect("control thread");
    let state = AppState::new(pool, cfg, Arc::new(robot));
    spinesweep_server::pump::spawn_pump(state.clone());
    let admin = admin_of(&state).await;
    (state, admin)
}

async fn admin_of(state: &AppState) -> String {
    let token = state
        .issue_setup_token()
        .await
        .expect("token")
        .expect("no account yet");
    let r = call(
        state,
        [127, 0, 0, 1],
        Method::POST,
        "/api/v1/setup",
        None,
        Some(json!({"token": token, "name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.body);
    r.cookie.expect("a session")
}

struct Reply {
    status: StatusCode,
    body: Value,
    cookie: Option<String>,
    retry_after: Option<String>,
}

/// One request to the app from `client` (the peer address `serve` would see).
async fn call(
    state: &AppState,
    client: [u8; 4],
    method: Method,
    uri: &str,
    cookie: Option<&str>,
    body: Option<Value>,
) -> Reply {
    let mut req = Request::builder().method(method).uri(uri);
    if let Some(c) = cookie {
        req = req.header(header::COOKIE, c);
    }
    let mut req = match body {
        Some(b) => req
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(b.to_string())),
        None => req.body(Body::empty()),
    }
    .expect("request");
    req.extensions_mut()
        .insert(axum::extract::ConnectInfo(SocketAddr::from((
            client, 50000,
        ))));
    let resp = app(state.clone()).oneshot(req).await.expect("response");
    let (parts, body) = resp.into_parts();
    let text_of = |name| {
        parts
            .headers
            .get(name)
            .map(|v: &header::HeaderValue| v.to_str().expect("ascii").to_string())
    };
    let cookie = text_of(header::SET_COOKIE).map(|c| c.split(';').next().expect("c").to_string());
    let retry_after = text_of(header::RETRY_AFTER);
    let status = parts.status;
    let bytes = body.collect().await.expect("body").to_bytes();
    Reply {
        status,
        body: serde_json::from_slice(&bytes).unwrap_or(Value::Null),
        cookie,
        retry_after,
    }
}

async fn login(state: &AppState, client: [u8; 4], name: &str, password: &str) -> Reply {
    call(
        state,
        client,
        Method::POST,
        "/api/v1/session",
        None,
        Some(json!({"name": name, "password": password})),
    )
    .await
}

fn assert_retry_after(r: &Reply) {
    let s: u64 = r
        .retry_after
        .as_deref()
        .expect("a Retry-After")
        .parse()
        .expect("seconds");
    assert!((1..=3600).contains(&s), "Retry-After: {s}");
}

/// Requirement 4: failed logins are limited per account and per client address: 429 with
/// `Retry-After`, before any hash is computed. A blocked account is blocked from every address and
/// even with its right password; another account from another address is not affected.
#[sqlx::test(migrations = "../migrations")]
async fn failed_logins_get_429_with_retry_after_per_account_and_per_address(
    pool: sqlx::SqlitePool,
) {
    let dir = tempdir("login-limits");
    let state = AppState::new(
        pool,
        config_in(&dir),
        Arc::new(spinesweep_server::robot::Offline),
    );
    let _admin = admin_of(&state).await;
    let mut statuses = Vec::new();
    for i in 0..6u8 {
        let r = login(&state, [10, 0, 1, i], "ada", "wrong password").await;
        statuses.push(r.status.as_u16());
        if r.status == StatusCode::TOO_MANY_REQUESTS {
            assert_retry_after(&r);
            assert_eq!(r.body["error"]["code"], "too_many_requests", "{}", r.body);
        }
    }
    assert_eq!(statuses, [401, 401, 401, 401, 401, 429], "per account");
    let r = login(&state, [10, 0, 1, 9], "ada", "correct horse battery").await;
    assert_eq!(r.status, StatusCode::TOO_MANY_REQUESTS, "a blocked account");
    assert_retry_after(&r);

    // One address trying many names.
    let mut statuses = Vec::new();
    for i in 0..21 {
        let r = login(
            &state,
            [10, 0, 2, 1],
            &format!("guess-{i}"),
            "wrong password",
        )
        .await;
        statuses.push(r.status.as_u16());
        if r.status == StatusCode::TOO_MANY_REQUESTS {
            assert_retry_after(&r);
        }
    }
    assert!(statuses[..20].iter().all(|&s| s == 401), "{statuses:?}");
    assert_eq!(statuses[20], 429, "per address: {statuses:?}");
    let r = login(&state, [10, 0, 3, 1], "guess-0", "wrong password").await;
    assert_eq!(r.status, StatusCode::UNAUTHORIZED, "another address");
}

/// Requirement 4: argon2 runs on its own pool, at most 2 hashes at once and a bounded queue: a burst
/// of logins beyond it is answered 503 with `Retry-After` at once instead of piling up.
#[sqlx::test(migrations = "../migrations")]
async fn the_hash_queue_answers_503_when_full(pool: sqlx::SqlitePool) {
    let dir = tempdir("hash-queue");
    let state = AppState::new(
        pool,
        config_in(&dir),
        Arc::new(spinesweep_server::robot::Offline),
    );
    let _admin = admin_of(&state).await;
    let logins: Vec<_> = (0..64u8)
        .map(|i| {
            let state = state.clone();
            tokio::spawn(async move {
                login(
                    &state,
                    [10, 1, 0, i],
                    &format!("nobody-{i}"),
                    "wrong password",
                )
                .await
            })
        })
        .collect();
    let (mut unauthorized, mut busy) = (0, 0);
    for l in logins {
        let r = l.await.expect("login");
        match r.status {
            StatusCode::UNAUTHORIZED => unauthorized += 1,
            StatusCode::SERVICE_UNAVAILABLE => {
                assert_retry_after(&r);
                busy += 1;
            }
            other => panic!("{other}: {}", r.body),
        }
    }
    assert!(busy > 0, "{unauthorized} hashed, none refused");
    assert!(unauthorized >= 2, "{unauthorized} hashed");
}

/// A patient and a scan of them (10 mm/s over `length_mm`); its id.
async fn scan_for(state: &AppState, cookie: &str, length_mm: f64) -> i64 {
    let p = call(
        state,
        [127, 0, 0, 1],
        Method::POST,
        "/api/v1/patients",
        Some(cookie),
        Some(
            json!({"pseudonym": "S-1", "name": "Sim Phantom", "date_of_birth": "1990-05-01",
                    "sex": "other", "height_cm": 170.0, "weight_kg": 65.0}),
        ),
    )
    .await;
    assert_eq!(p.status, StatusCode::CREATED, "{}", p.body);
    let s = call(
        state,
        [127, 0, 0, 1],
        Method::POST,
        "/api/v1/scans",
        Some(cookie),
        Some(json!({"patient_id": p.body["id"], "speed_mm_s": 10.0, "length_mm": length_mm})),
    )
    .await;
    assert_eq!(s.status, StatusCode::CREATED, "{}", s.body);
    s.body["id"].as_i64().expect("id")
}

/// `POST /api/v1/scans/{id}/start` in this process.
async fn start_in(state: &AppState, cookie: &str, id: i64) -> Reply {
    let uri = format!("/api/v1/scans/{id}/start");
    call(
        state,
        [127, 0, 0, 1],
        Method::POST,
        &uri,
        Some(cookie),
        None,
    )
    .await
}

/// Waits for the live stream's `ended` message of a scan; its outcome.
async fn ended(
    rx: &mut tokio::sync::broadcast::Receiver<Arc<spinesweep_server::live::LiveMsg>>,
    id: i64,
    within: Duration,
) -> Option<String> {
    let end = tokio::time::Instant::now() + within;
    loop {
        let m = match tokio::time::timeout_at(end, rx.recv()).await {
            Err(_) => return None,
            Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(_))) => continue,
            Ok(Err(_)) => return None,
            Ok(Ok(m)) => m,
        };
        if let spinesweep_server::live::LiveMsg::Text { json, .. } = &*m {
            let v: Value = serde_json::from_str(json.as_str()).expect("json");
            if v["type"] == "ended" && v["scan_id"] == id {
                return v["outcome"].as_str().map(str::to_string);
            }
        }
    }
}

/// Requirement 4: an abort is carried out while failed logins are being hashed. The runtime's
/// shared blocking pool has 2 threads here, as a flood leaves it: the abort must not queue behind
/// the hashes (today it waits in that pool, behind every hash submitted before it). The abort is
/// answered while hashes of the burst are still running, and the scan ends aborted.
#[test]
fn an_abort_is_carried_out_while_failed_logins_are_hashed() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .max_blocking_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        let dir = tempdir("abort-flood");
        let (state, admin) = robot_state(&dir).await;
        let id = scan_for(&state, &admin, 200.0).await;
        let mut live = state.live.subscribe();
        let r = start_in(&state, &admin, id).await;
        assert_eq!(r.status, StatusCode::OK, "{}", r.body);
        // A first failed login: what any later one does (the hash of an unknown name's stand-in
        // exists from then on).
        let r = login(&state, [10, 2, 1, 1], "warm-up", "nope").await;
        assert_eq!(r.status, StatusCode::UNAUTHORIZED);
        tokio::time::sleep(Duration::from_millis(300)).await;

        // The order in which requests finish. Every request runs on the runtime's workers, as
        // `serve`'s do.
        let order = Arc::new(AtomicU64::new(0));
        let flood: Vec<_> = (0..40u8)
            .map(|i| {
                let (state, order) = (state.clone(), order.clone());
                tokio::spawn(async move {
                    let r = login(&state, [10, 2, 0, i], &format!("intruder-{i}"), "nope").await;
                    (r.status, order.fetch_add(1, Ordering::SeqCst))
                })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(20)).await;
        let abort = {
            let (state, order, admin) = (state.clone(), order.clone(), admin.clone());
            tokio::spawn(async move {
                let r = call(
                    &state,
                    [127, 0, 0, 1],
                    Method::POST,
                    &format!("/api/v1/scans/{id}/abort"),
                    Some(&admin),
                    Some(json!({"reason": "abort under a login flood"})),
                )
                .await;
                (r, order.fetch_add(1, Ordering::SeqCst))
            })
        };
        let (r, abort_at) = abort.await.expect("abort");
        assert_eq!(r.status, StatusCode::OK, "{}", r.body);
        assert_eq!(r.body["state"], "aborted");
        let (mut hashed, mut hashed_after) = (0, 0);
        for f in flood {
            let (status, at) = f.await.expect("login");
            if status == StatusCode::UNAUTHORIZED {
                hashed += 1;
                if at > abort_at {
                    hashed_after += 1;
                }
            }
        }
        assert!(
            hashed > 0 && 2 * hashed_after >= hashed,
            "{hashed_after} of the burst's {hashed} hashed logins ended after the abort was \
             answered: it waited for the others"
        );
        assert_eq!(
            ended(&mut live, id, Duration::from_secs(10))
                .await
                .as_deref(),
            Some("aborted")
        );
    });
}

/// Requirement 4: when the start's record cannot be written after the robot took the scan, the robot
/// is aborted (it must not scan a patient the records do not know about).
#[test]
fn a_start_whose_record_fails_aborts_the_robot() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        let dir = tempdir("start-record-fails");
        let (state, admin) = robot_state(&dir).await;
        let id = scan_for(&state, &admin, 200.0).await;
        sqlx::query(
            "CREATE TRIGGER refuse_running BEFORE UPDATE OF state ON scans
             WHEN NEW.state = 'running' BEGIN SELECT RAISE(ABORT, 'the disk is full'); END",
        )
        .execute(&state.db)
        .await
        .expect("trigger");
        let mut live = state.live.subscribe();
        let r = start_in(&state, &admin, id).await;
        assert_eq!(r.status, StatusCode::INTERNAL_SERVER_ERROR, "{}", r.body);
        assert_eq!(
            ended(&mut live, id, Duration::from_secs(10))
                .await
                .as_deref(),
            Some("aborted"),
            "the robot went on scanning"
        );
    });
}
