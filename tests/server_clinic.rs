//! The server on a hospital LAN and the clinic's needs beyond one scan (issue 23), through
//! `spinesweep serve` as a process:
//! - security headers (CSP with `frame-ancestors 'none'`, `nosniff`), only the console's own
//!   static files, cross-origin state-changing requests and WebSocket upgrades refused (403),
//!   login bodies over 4 KiB refused (413), reasons over 500 characters refused (422);
//! - the frame list's poses as JSON arrays; the PACS status `disabled` without a `[pacs]` table;
//!   the configured patient position;
//! - follow-up: the patient's curves across visits, matched by region and side, progression at
//!   5° (the earlier visits are records written into the database beside the real scan);
//! - the printable report, signed by the admin, printed to PDF by headless Chromium
//!   (`--print-to-pdf`), its pages counted (`pdfinfo`) and its text read (`pdftotext`);
//! - HTTPS with a certificate the test makes (openssl): HSTS and `Secure` cookies;
//! - accounts: disabled and enabled, passwords changed, sessions and API keys revoked, by the
//!   admin API and by `spinesweep user` / `spinesweep apikey` beside the running server; each
//!   ends the requests and the live sockets it should, and each is in the audit trail.
//!
//! Needs chromium, poppler-utils and openssl (scripts/test installs them); without them it fails.
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

#[path = "support/server.rs"]
mod support;
use support::*;

fn header<'a>(headers: &'a [(String, String)], name: &str) -> Option<&'a str> {
    headers
        .iter()
        .find(|(k, _)| k == name)
        .map(|(_, v)| v.as_str())
}

/// One request with extra headers and a raw body: `(status, headers, body)`.
async fn raw(addr: &str, head: &str, body: &[u8]) -> (u16, Vec<(String, String)>, Vec<u8>) {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let req = format!(
        "{head}\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all(req.as_bytes()).await.expect("write");
    s.write_all(body).await.expect("write");
    // Up to the end of the headers; then the body to the end, unless the connection was upgraded
    // (a WebSocket stays open).
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    let split = loop {
        let n = s.read(&mut chunk).await.expect("read");
        assert!(n > 0, "closed before the headers");
        buf.extend_from_slice(&chunk[..n]);
        if let Some(p) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break p;
        }
    };
    if !buf.starts_with(b"HTTP/1.1 101") {
        s.read_to_end(&mut buf).await.expect("read");
    }
    let text = String::from_utf8_lossy(&buf[..split]).to_string();
    let mut lines = text.lines();
    let status = lines
        .next()
        .and_then(|l| l.split(' ').nth(1))
        .and_then(|c| c.parse().ok())
        .expect("status");
    let headers = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    (status, headers, buf[split + 4..].to_vec())
}

async fn wait_results(addr: &str, cookie: &str, id: i64) -> Value {
    let deadline = Instant::now() + Duration::from_secs(600);
    loop {
        let (s, r) = json_call(
            addr,
            "GET",
            &format!("/api/v1/scans/{id}/results"),
            Some(cookie),
            None,
        )
        .await;
        assert_eq!(s, 200, "{r}");
        match r["status"].as_str() {
            Some("ready") => return r,
            Some("pending") => {}
            _ => panic!("results failed: {r}"),
        }
        assert!(Instant::now() < deadline, "no results within 600 s");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

fn tool(name: &str) -> PathBuf {
    let p = if name == "chromium" {
        std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into())
    } else {
        format!("/usr/bin/{name}")
    };
    assert!(
        Path::new(&p).exists(),
        "no {p}: run scripts/test, which installs chromium and poppler-utils"
    );
    PathBuf::from(p)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lan_headers_origins_limits_follow_up_and_a_signed_report_printed_to_pdf() {
    let dir = tempdir("clinic");
    let config = write_config_with(&dir, "max", "right-thoracic-25.toml");
    let server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;

    // --- headers and static files ---
    let (s, h, _) = http(&addr, "GET", "/", None, None).await;
    assert_eq!(s, 200);
    let csp = header(&h, "content-security-policy").expect("a CSP");
    assert!(
        csp.contains("frame-ancestors 'none'") && csp.contains("script-src 'self'"),
        "{csp}"
    );
    assert!(!csp.contains("unsafe-inline"), "{csp}");
    assert_eq!(header(&h, "x-content-type-options"), Some("nosniff"));
    assert_eq!(header(&h, "x-frame-options"), Some("DENY"));
    assert_eq!(
        header(&h, "strict-transport-security"),
        None,
        "no HSTS over plain HTTP"
    );
    let (_, h, _) = http(&addr, "GET", "/api/v1/clinic", Some(&cookie), None).await;
    assert_eq!(
        header(&h, "x-content-type-options"),
        Some("nosniff"),
        "the API too"
    );
    for (path, want) in [
        ("/js/app.js", 200),
        ("/css/console.css", 200),
        ("/vendor/three/three.module.js", 200),
        ("/tests/e2e.mjs", 404),
        ("/tools/vendor.mjs", 404),
        ("/package.json", 404),
        ("/README.md", 404),
        ("/package-lock.json", 404),
    ] {
        let (s, _, _) = http(&addr, "GET", path, None, None).await;
        assert_eq!(s, want, "{path}");
    }
    let (s, clinic) = json_call(&addr, "GET", "/api/v1/clinic", Some(&cookie), None).await;
    assert_eq!(s, 200, "{clinic}");
    assert_eq!(
        clinic["patient_position"], "standing",
        "the shipped backs stand: {clinic}"
    );

    // --- a scan, and the origin checks on it ---
    let id = new_scan_of(&addr, &cookie, None).await;
    let long = "x".repeat(501);
    let (s, e) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/abort"),
        Some(&cookie),
        Some(json!({"reason": long})),
    )
    .await;
    assert_eq!(s, 422, "{e}");
    assert!(e["error"]["fields"]["reason"].is_string(), "{e}");
    let (s, e) = json_call(
        &addr,
        "POST",
        "/api/v1/scans",
        Some(&cookie),
        Some(json!({
        "patient_id": 1, "force_n": 12.0, "override_reason": long})),
    )
    .await;
    assert_eq!(s, 422, "{e}");
    assert!(e["error"]["fields"]["override_reason"].is_string(), "{e}");
    // A form posted from another site carries the session cookie; the browser says where it came from.
    let form = format!("POST /api/v1/scans/{id}/abort HTTP/1.1\r\nCookie: {cookie}\r\nOrigin: http://evil.example\r\nContent-Type: application/x-www-form-urlencoded");
    let (s, _, b) = raw(&addr, &form, b"reason=x").await;
    assert_eq!(s, 403, "{}", String::from_utf8_lossy(&b));
    let fetch_site = format!(
        "POST /api/v1/scans/{id}/start HTTP/1.1\r\nCookie: {cookie}\r\nSec-Fetch-Site: cross-site"
    );
    let (s, _, _) = raw(&addr, &fetch_site, b"").await;
    assert_eq!(s, 403);
    let ws = format!("GET /api/v1/scans/{id}/live HTTP/1.1\r\nCookie: {cookie}\r\nOrigin: http://evil.example\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==");
    let (s, _, _) = raw(&addr, &ws, b"").await;
    assert_eq!(s, 403, "a WebSocket from another site");
    let ws_own = ws.replace("http://evil.example", &format!("http://{addr}"));
    let (s, _, _) = raw(&addr, &ws_own, b"").await;
    assert_eq!(s, 101, "the console's own WebSocket");
    let big = vec![b' '; 5000];
    let (s, _, _) = raw(
        &addr,
        "POST /api/v1/session HTTP/1.1\r\nContent-Type: application/json",
        &big,
    )
    .await;
    assert_eq!(s, 413, "a login body over 4 KiB");
    let (s, scan) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200);
    assert_eq!(
        scan["state"], "created",
        "nothing cross-origin acted: {scan}"
    );
    assert_eq!(
        scan["pacs"],
        json!({"state": "disabled", "attempts": 0, "last_error": null}),
        "{scan}"
    );

    // The same-origin start (the console's) works.
    let start_req = format!(
        "POST /api/v1/scans/{id}/start HTTP/1.1\r\nCookie: {cookie}\r\nOrigin: http://{addr}"
    );
    let (s, _, b) = raw(&addr, &start_req, b"").await;
    assert_eq!(s, 200, "{}", String::from_utf8_lossy(&b));
    let results = wait_results(&addr, &cookie, id).await;
    let curve = results["curves"][0].clone();
    assert_eq!(
        (curve["kind"].as_str(), curve["side"].as_str()),
        (Some("thoracic"), Some("right")),
        "{results}"
    );
    let angle = curve["angle_deg"].as_f64().expect("angle");

    // --- DICOM for read-only keys: pseudonymised unless the key was made with --phi ---
    let key_of = |name: &str, phi: bool| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_spinesweep"));
        cmd.args(["apikey", "create", "--json", "--name", name, "--config"])
            .arg(&config);
        if phi {
            cmd.arg("--phi");
        }
        let out = cmd.output().expect("apikey create");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).expect("json");
        v["key"].as_str().expect("key").to_string()
    };
    let patient_of = |bytes: &[u8]| {
        let obj = dicom_object::from_reader(&bytes[128..])
            .expect("DICOM")
            .into_inner();
        let text = |t| {
            obj.element(t)
                .ok()
                .and_then(|e| {
                    e.to_str()
                        .ok()
                        .map(|s| s.trim_end_matches(['\0', ' ']).to_string())
                })
                .unwrap_or_default()
        };
        use dicom_dictionary_std::tags;
        (
            text(tags::PATIENT_NAME),
            text(tags::PATIENT_BIRTH_DATE),
            text(tags::PATIENT_IDENTITY_REMOVED),
        )
    };
    let dcm_path = format!("/api/v1/scans/{id}/coronal.dcm");
    let tablet = key_of("tablet-1", false);
    let (s, _, plain) = http(&addr, "GET", &dcm_path, Some(&tablet), None).await;
    assert_eq!(s, 200);
    assert_eq!(
        patient_of(&plain),
        ("E2E-1".into(), String::new(), "YES".into()),
        "a read-only key"
    );
    let ward = key_of("ward-pc", true);
    let (s, _, full) = http(&addr, "GET", &dcm_path, Some(&ward), None).await;
    assert_eq!(s, 200);
    assert_eq!(
        patient_of(&full),
        ("Sim Phantom".into(), "19900501".into(), String::new()),
        "a --phi key"
    );
    let (s, _, mine) = http(&addr, "GET", &dcm_path, Some(&cookie), None).await;
    assert_eq!(s, 200);
    assert_eq!(patient_of(&mine).0, "Sim Phantom", "an account");

    // --- the live stream refuses a client message over 4 KiB ---
    {
        use futures_util::{SinkExt, StreamExt};
        use tokio_tungstenite::tungstenite::{client::IntoClientRequest, Message};
        let mut req = format!("ws://{addr}/api/v1/robot/live")
            .into_client_request()
            .expect("request");
        req.headers_mut()
            .insert("cookie", cookie.parse().expect("cookie"));
        let (mut socket, _) = tokio_tungstenite::connect_async(req)
            .await
            .expect("upgrade");
        socket
            .send(Message::text("x".repeat(5000)))
            .await
            .expect("send");
        let closed = tokio::time::timeout(Duration::from_secs(5), async {
            loop {
                match socket.next().await {
                    None | Some(Err(_)) => return true,
                    Some(Ok(Message::Close(_))) => return true,
                    Some(Ok(_)) => {}
                }
            }
        })
        .await
        .unwrap_or(false);
        assert!(closed, "a 5000-byte message closes the socket");
    }

    // --- frames: poses as arrays ---
    let (s, frames) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/frames?per_page=2"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{frames}");
    let f = &frames["items"][0];
    assert_eq!(f["position"].as_array().map(Vec::len), Some(3), "{f}");
    assert_eq!(f["quaternion"].as_array().map(Vec::len), Some(4), "{f}");
    let q: f64 = f["quaternion"]
        .as_array()
        .expect("q")
        .iter()
        .map(|v| v.as_f64().expect("n").powi(2))
        .sum();
    assert!((q - 1.0).abs() < 1e-6, "a unit quaternion: {f}");
    let (_, doc) = json_call(&addr, "GET", "/api/openapi.json", None, None).await;
    let schema = &doc["components"]["schemas"]["FrameInfo"]["properties"];
    assert_eq!(schema["position"]["type"], "array", "{schema}");
    assert_eq!(schema["quaternion"]["type"], "array", "{schema}");

    // --- follow-up: two earlier visits written beside the real one ---
    let db = sqlx::SqlitePool::connect(&format!(
        "sqlite://{}",
        dir.join("data/spinesweep.db").display()
    ))
    .await
    .expect("the server's database");
    let patient_id: i64 = sqlx::query_scalar("SELECT patient_id FROM scans WHERE id = ?")
        .bind(id)
        .fetch_one(&db)
        .await
        .expect("patient");
    for (date, thoracic, lumbar) in [
        ("2020-01-10T09:00:00Z", angle - 6.0, 18.0),
        ("2020-07-10T09:00:00Z", angle - 2.0, 21.0),
    ] {
        let sid = sqlx::query(
            "INSERT INTO scans (patient_id, state, force_setpoint_n, force_policy_n, bmi, speed_mm_s, start_mm, created_by, created_at, started_at)
             VALUES (?, 'completed', 10, 10, 22.5, 3, 0, 'test', ?, ?)")
            .bind(patient_id).bind(date).bind(date).execute(&db).await.expect("visit").last_insert_rowid();
        let curves = json!([
            {"kind": "thoracic", "apex": "T8", "angle_deg": thoracic, "side": "right"},
            {"kind": "lumbar", "apex": "L2", "angle_deg": lumbar, "side": "left"}]);
        sqlx::query("INSERT INTO scan_results (scan_id, status, curves) VALUES (?, 'ready', ?)")
            .bind(sid)
            .bind(curves.to_string())
            .execute(&db)
            .await
            .expect("results");
    }
    db.close().await;
    let (s, p) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/patients/{patient_id}/progression"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{p}");
    let curves = p["curves"].as_array().expect("curves");
    let find = |kind: &str, side: &str| {
        curves
            .iter()
            .find(|c| c["kind"] == kind && c["side"] == side)
            .cloned()
            .expect(kind)
    };
    let th = find("thoracic", "right");
    let points: Vec<f64> = th["points"]
        .as_array()
        .expect("points")
        .iter()
        .map(|q| q["angle_deg"].as_f64().expect("a"))
        .collect();
    assert_eq!(points.len(), 3, "{th}");
    assert!(
        (points[0] - (angle - 6.0)).abs() < 1e-9 && (points[2] - angle).abs() < 1e-9,
        "oldest first: {th}"
    );
    assert_eq!(th["points"][2]["scan_id"], id);
    assert!(
        (th["change_deg"].as_f64().expect("change") - 6.0).abs() < 1e-9,
        "{th}"
    );
    assert_eq!(th["progressed"], true, "6° ≥ 5°: {th}");
    let lu = find("lumbar", "left");
    assert_eq!(lu["points"].as_array().map(Vec::len), Some(2), "{lu}");
    assert_eq!(lu["change_deg"], 3.0);
    assert_eq!(lu["progressed"], false, "3° < 5°: {lu}");

    // --- the report: signed, printed to PDF, read back ---
    let (s, none) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/report/signoff"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!((s, none), (200, Value::Null));
    let (s, signed) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/report/signoff"),
        Some(&cookie),
        Some(json!({"statement": "Reviewed with the images; follow up in six months."})),
    )
    .await;
    assert_eq!(s, 201, "{signed}");
    assert_eq!(signed["user_name"], "ada");
    let (s, _) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/report/signoff"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 409, "signed once");
    let (s, h, html) = http(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/report.html"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200);
    assert!(header(&h, "content-security-policy")
        .expect("csp")
        .starts_with("default-src 'none'"));
    let html_path = dir.join("report.html");
    std::fs::write(&html_path, &html).expect("html");
    let pdf = dir.join("report.pdf");
    let out = Command::new(tool("chromium"))
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-pdf-header-footer",
            "--disable-dev-shm-usage",
        ])
        .arg(format!(
            "--user-data-dir={}",
            dir.join("chromium").display()
        ))
        .arg(format!("--print-to-pdf={}", pdf.display()))
        .arg(format!("file://{}", html_path.display()))
        .output()
        .expect("chromium");
    assert!(
        pdf.exists(),
        "no PDF: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let info = Command::new(tool("pdfinfo"))
        .arg(&pdf)
        .output()
        .expect("pdfinfo");
    let info = String::from_utf8_lossy(&info.stdout).to_string();
    let pages: u32 = info
        .lines()
        .find_map(|l| l.strip_prefix("Pages:"))
        .and_then(|v| v.trim().parse().ok())
        .expect("pages");
    assert_eq!(
        pages, 2,
        "the summary and sign-off, then the image and the events: {info}"
    );
    let text = Command::new(tool("pdftotext"))
        .args(["-layout"])
        .arg(&pdf)
        .arg("-")
        .output()
        .expect("pdftotext");
    let text = String::from_utf8_lossy(&text.stdout).to_string();
    for want in [
        "Spine ultrasound scan report",
        "Sim Phantom",
        "E2E-1",
        "1990-05-01",
        &format!("{angle:.1}°"),
        "Signed by ada",
        "follow up in six months",
        "BMI policy",
        "Force error (sweep)",
        "Events",
    ] {
        assert!(text.contains(want), "{want:?} not in the PDF:\n{text}");
    }
    let (s, audit) = json_call(
        &addr,
        "GET",
        &format!("/api/v1/audit?target_kind=scan&target_id={id}&per_page=200"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200);
    let actions: Vec<&str> = audit["items"]
        .as_array()
        .expect("items")
        .iter()
        .filter_map(|a| a["action"].as_str())
        .collect();
    assert!(
        actions.contains(&"sign"),
        "the sign-off is audited: {actions:?}"
    );

    // The audit trail is sealed by the running server and verifies from the command line.
    let deadline = Instant::now() + Duration::from_secs(20);
    let report = loop {
        let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
            .args(["audit", "verify", "--json", "--config"])
            .arg(&config)
            .output()
            .expect("audit verify");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
        if v["unsealed_rows"] == 0 || Instant::now() > deadline {
            break v;
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
    };
    assert_eq!(report["ok"], true, "{report}");
    assert_eq!(report["unsealed_rows"], 0, "{report}");
    assert!(report["rows"].as_i64().unwrap_or(0) >= 5, "{report}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn https_with_a_certificate_the_test_makes_sends_hsts_and_secure_cookies() {
    let dir = tempdir("clinic-tls");
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    let ok = Command::new("openssl")
        .args([
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "1",
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=IP:127.0.0.1,DNS:localhost",
            "-keyout",
        ])
        .arg(&key)
        .arg("-out")
        .arg(&cert)
        .output()
        .expect("openssl");
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    let config = write_config(&dir, "max");
    let mut text = std::fs::read_to_string(&config).expect("config");
    text.push_str(&format!(
        "[server.tls]\ncert = \"{}\"\nkey = \"{}\"\n",
        cert.display(),
        key.display()
    ));
    std::fs::write(&config, text).expect("config");
    let server = start(&config);
    let token = server.setup_token.clone().expect("setup link");
    let curl = |args: &[&str]| {
        let out = Command::new("curl")
            .args(["-sS", "-D", "-", "-o", "/dev/null", "--cacert"])
            .arg(&cert)
            .args(args)
            .output()
            .expect("curl");
        assert!(
            out.status.success(),
            "curl {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).to_ascii_lowercase()
    };
    let url = format!("https://{}", server.addr);
    let head = curl(&[&format!("{url}/healthz")]);
    assert!(head.starts_with("http/"), "{head}");
    assert!(
        head.contains("strict-transport-security: max-age=31536000"),
        "{head}"
    );
    let body =
        json!({"token": token, "name": "ada", "password": "correct horse battery"}).to_string();
    let head = curl(&[
        "-X",
        "POST",
        "-H",
        "Content-Type: application/json",
        "-d",
        &body,
        &format!("{url}/api/v1/setup"),
    ]);
    let cookie = head
        .lines()
        .find(|l| l.starts_with("set-cookie:"))
        .expect(&head)
        .to_string();
    assert!(cookie.contains("; secure"), "{cookie}");
    assert!(cookie.contains("httponly"), "{cookie}");
    // Plain HTTP on the TLS port is not served.
    let plain = Command::new("curl")
        .args(["-sS", "-m", "5", &format!("http://{}/healthz", server.addr)])
        .output()
        .expect("curl");
    assert!(
        !String::from_utf8_lossy(&plain.stdout).contains("\"ok\""),
        "plain HTTP answered"
    );
}

/// Signs `name` in; the session cookie (`None`: refused, with the status).
async fn login(addr: &str, name: &str, password: &str) -> Result<String, u16> {
    let (s, h, _) = http(
        addr,
        "POST",
        "/api/v1/session",
        None,
        Some(json!({"name": name, "password": password})),
    )
    .await;
    if s != 200 {
        return Err(s);
    }
    let set = header(&h, "set-cookie").expect("a cookie");
    Ok(set.split(';').next().expect("cookie").to_string())
}

/// The robot's live stream, opened with a session cookie or (`ssk_…`) an API key.
async fn robot_socket(addr: &str, credential: &str) -> Ws {
    if !credential.starts_with("ssk_") {
        return live_socket(addr, "/api/v1/robot/live", credential).await;
    }
    use tokio_tungstenite::tungstenite::client::IntoClientRequest;
    let mut req = format!("ws://{addr}/api/v1/robot/live")
        .into_client_request()
        .expect("request");
    req.headers_mut().insert(
        "authorization",
        format!("Bearer {credential}").parse().expect("header"),
    );
    tokio_tungstenite::connect_async(req)
        .await
        .expect("websocket")
        .0
}

/// Reads the socket until the server closes it; the close code. Panics if it is still open after
/// `within` (a revocation that did not reach the socket).
async fn closed_by_server(ws: &mut Ws, within: Duration) -> u16 {
    use futures_util::StreamExt;
    use tokio_tungstenite::tungstenite::Message;
    let read = async {
        while let Some(m) = ws.next().await {
            match m {
                Ok(Message::Close(f)) => return f.map_or(1005, |f| u16::from(f.code)),
                Ok(_) => continue,
                Err(_) => return 1006,
            }
        }
        1006
    };
    tokio::time::timeout(within, read)
        .await
        .expect("the socket was not closed")
}

/// Runs `spinesweep ARGS --config CONFIG --json` with `stdin`; its JSON output.
fn cli(config: &Path, args: &[&str], stdin: &str) -> Value {
    use std::io::Write;
    let mut child = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .args(args)
        .arg("--config")
        .arg(config)
        .arg("--json")
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(stdin.as_bytes())
        .expect("write");
    let out = child.wait_with_output().expect("run");
    assert!(
        out.status.success(),
        "spinesweep {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn accounts_disabled_passwords_changed_and_keys_revoked_end_their_sessions_and_sockets() {
    let dir = tempdir("accounts");
    let config = write_config(&dir, "max");
    let server = start(&config);
    let addr = server.addr.clone();
    let admin = setup_admin(&server).await;
    let (s, bob) = json_call(
        &addr,
        "POST",
        "/api/v1/users",
        Some(&admin),
        Some(json!({"name": "bob", "role": "operator", "password": "bob's first password"})),
    )
    .await;
    assert_eq!(s, 201, "{bob}");
    let bob_id = bob["id"].as_i64().expect("id");
    assert_eq!(bob["disabled_at"], Value::Null);
    let me = |cookie: String| {
        let addr = addr.clone();
        async move {
            http(&addr, "GET", "/api/v1/session", Some(&cookie), None)
                .await
                .0
        }
    };

    // --- the admin disables bob: his session and socket end at once, he cannot sign in ---
    let session = login(&addr, "bob", "bob's first password")
        .await
        .expect("login");
    let mut socket = robot_socket(&addr, &session).await;
    assert_eq!(me(session.clone()).await, 200);
    let (s, b) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/users/{bob_id}/disable"),
        Some(&session),
        None,
    )
    .await;
    assert_eq!(s, 403, "an operator may not: {b}");
    let (s, b) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/users/{bob_id}/disable"),
        Some(&admin),
        None,
    )
    .await;
    assert_eq!(s, 200, "{b}");
    assert!(b["disabled_at"].is_string() && b["sessions"] == 0, "{b}");
    assert_eq!(me(session.clone()).await, 401, "the next request");
    assert_eq!(
        closed_by_server(&mut socket, Duration::from_secs(5)).await,
        1008
    );
    assert_eq!(login(&addr, "bob", "bob's first password").await, Err(403));
    let (s, b) = json_call(&addr, "POST", "/api/v1/users/1/disable", Some(&admin), None).await;
    assert_eq!(s, 409, "not one's own account: {b}");

    // --- enabled again; the admin sets his password: old sessions end, the old password fails ---
    let (s, b) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/users/{bob_id}/enable"),
        Some(&admin),
        None,
    )
    .await;
    assert_eq!(s, 200, "{b}");
    let session = login(&addr, "bob", "bob's first password")
        .await
        .expect("enabled");
    let mut socket = robot_socket(&addr, &session).await;
    let (s, _, _) = http(
        &addr,
        "PUT",
        &format!("/api/v1/users/{bob_id}/password"),
        Some(&admin),
        Some(json!({"password": "bob's second password"})),
    )
    .await;
    assert_eq!(s, 204);
    assert_eq!(me(session.clone()).await, 401);
    assert_eq!(
        closed_by_server(&mut socket, Duration::from_secs(5)).await,
        1008
    );
    assert_eq!(login(&addr, "bob", "bob's first password").await, Err(401));

    // --- bob changes his own: his other sessions end, the new cookie works ---
    let first = login(&addr, "bob", "bob's second password")
        .await
        .expect("login");
    let second = login(&addr, "bob", "bob's second password")
        .await
        .expect("login");
    let (s, h, _) = http(
        &addr,
        "PUT",
        "/api/v1/session/password",
        Some(&first),
        Some(json!({"current_password": "bob's second password", "password": "bob's third password"})),
    )
    .await;
    assert_eq!(s, 200);
    let renewed = header(&h, "set-cookie").expect("a new cookie");
    let renewed = renewed.split(';').next().expect("cookie").to_string();
    assert_eq!(me(first).await, 401);
    assert_eq!(me(second.clone()).await, 401);
    assert_eq!(me(renewed.clone()).await, 200);

    // --- the admin ends all his sessions ---
    let mut socket = robot_socket(&addr, &renewed).await;
    let (s, _, _) = http(
        &addr,
        "DELETE",
        &format!("/api/v1/users/{bob_id}/sessions"),
        Some(&admin),
        None,
    )
    .await;
    assert_eq!(s, 204);
    assert_eq!(me(renewed).await, 401);
    assert_eq!(
        closed_by_server(&mut socket, Duration::from_secs(5)).await,
        1008
    );

    // --- the command line beside the running server: disable, and a running server sees it ---
    let session = login(&addr, "bob", "bob's third password")
        .await
        .expect("login");
    let mut socket = robot_socket(&addr, &session).await;
    let out = cli(&config, &["user", "disable", "bob"], "");
    assert_eq!(out["disabled"], true, "{out}");
    assert_eq!(out["sessions_ended"], 1, "{out}");
    assert_eq!(
        closed_by_server(&mut socket, Duration::from_secs(10)).await,
        1008
    );
    assert_eq!(me(session).await, 401);
    let listed = cli(&config, &["user", "list"], "");
    let row = listed["users"]
        .as_array()
        .expect("users")
        .iter()
        .find(|u| u["name"] == "bob")
        .expect("bob")
        .clone();
    assert!(row["disabled_at"].is_string(), "{row}");
    cli(&config, &["user", "enable", "bob"], "");
    cli(
        &config,
        &["user", "passwd", "bob"],
        "bob's fourth password\n",
    );
    assert_eq!(login(&addr, "bob", "bob's third password").await, Err(401));
    let session = login(&addr, "bob", "bob's fourth password")
        .await
        .expect("login");
    let mut socket = robot_socket(&addr, &session).await;
    let out = cli(&config, &["user", "revoke-sessions", "bob"], "");
    assert_eq!(out["sessions_ended"], 1, "{out}");
    assert_eq!(
        closed_by_server(&mut socket, Duration::from_secs(10)).await,
        1008
    );
    assert_eq!(me(session).await, 401);

    // --- API keys: listed, revoked by the API and by the command line ---
    let tablet = cli(&config, &["apikey", "create", "--name", "tablet-1"], "");
    let tablet_key = tablet["key"].as_str().expect("key").to_string();
    let (s, k) = json_call(
        &addr,
        "POST",
        "/api/v1/api-keys",
        Some(&admin),
        Some(json!({"name": "tablet-2", "phi": true})),
    )
    .await;
    assert_eq!(s, 201, "{k}");
    let second_key = k["key"].as_str().expect("key").to_string();
    let (s, keys) = json_call(&addr, "GET", "/api/v1/api-keys", Some(&admin), None).await;
    assert_eq!(s, 200);
    let phi: Vec<(String, bool)> = keys
        .as_array()
        .expect("keys")
        .iter()
        .map(|k| {
            (
                k["name"].as_str().unwrap_or("").to_string(),
                k["phi"] == true,
            )
        })
        .collect();
    assert_eq!(
        phi,
        [
            ("tablet-1".to_string(), false),
            ("tablet-2".to_string(), true)
        ]
    );
    assert_eq!(me(tablet_key.clone()).await, 200);
    let mut socket = robot_socket(&addr, &tablet_key).await;
    let (s, _, _) = http(
        &addr,
        "DELETE",
        &format!("/api/v1/api-keys/{}", tablet["id"]),
        Some(&admin),
        None,
    )
    .await;
    assert_eq!(s, 204);
    assert_eq!(me(tablet_key).await, 401, "a revoked key stops at once");
    assert_eq!(
        closed_by_server(&mut socket, Duration::from_secs(5)).await,
        1008
    );
    let mut socket = robot_socket(&addr, &second_key).await;
    let out = cli(&config, &["apikey", "revoke", "tablet-2"], "");
    assert_eq!(out["revoked"], true, "{out}");
    assert_eq!(
        me(second_key).await,
        401,
        "revoked by the command line: at once"
    );
    assert_eq!(
        closed_by_server(&mut socket, Duration::from_secs(10)).await,
        1008
    );
    let listed = cli(&config, &["apikey", "list"], "");
    assert!(
        listed["api_keys"]
            .as_array()
            .expect("keys")
            .iter()
            .all(|k| k["revoked_at"].is_string()),
        "{listed}"
    );

    // --- every action is in the audit trail, by whom ---
    tokio::time::sleep(Duration::from_millis(400)).await; // the sealer's period
    let (s, audit) = json_call(
        &addr,
        "GET",
        "/api/v1/audit?per_page=200",
        Some(&admin),
        None,
    )
    .await;
    assert_eq!(s, 200);
    let rows: Vec<(String, String, String)> = audit["items"]
        .as_array()
        .expect("items")
        .iter()
        .map(|r| {
            (
                r["actor_kind"].as_str().unwrap_or("").to_string(),
                r["action"].as_str().unwrap_or("").to_string(),
                r["target_kind"].as_str().unwrap_or("").to_string(),
            )
        })
        .collect();
    for (actor, action, target) in [
        ("user", "disable", "user"),
        ("user", "login_refused", "user"),
        ("user", "enable", "user"),
        ("user", "set_password", "user"),
        ("user", "change_password", "user"),
        ("user", "revoke_sessions", "user"),
        ("cli", "disable", "user"),
        ("cli", "enable", "user"),
        ("cli", "set_password", "user"),
        ("cli", "revoke_sessions", "user"),
        ("user", "revoke", "api_key"),
        ("cli", "revoke", "api_key"),
    ] {
        assert!(
            rows.iter()
                .any(|r| r == &(actor.to_string(), action.to_string(), target.to_string())),
            "no audit row {actor} {action} {target} in {rows:?}"
        );
    }
    drop(server);
    let _ = std::fs::remove_dir_all(&dir);
}
