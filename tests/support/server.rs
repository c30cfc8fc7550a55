//! What the tests of `spinesweep serve` as a process share: a configuration, the server process
//! (killed on drop), a minimal HTTP/1.1 client, the first account, a patient and a scan.
#![allow(dead_code)] // each test binary uses its own part

use serde_json::{json, Value};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

pub const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

pub struct Server {
    pub child: Child,
    pub addr: String,
    pub setup_token: Option<String>,
    _log: mpsc::Receiver<String>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn write_config(dir: &Path, speed: &str) -> PathBuf {
    write_config_with(dir, speed, "straight.toml")
}

/// A server configuration scanning `config/phantoms/{phantom}`.
pub fn write_config_with(dir: &Path, speed: &str, phantom: &str) -> PathBuf {
    let path = dir.join("spinesweep.toml");
    let text = format!(
        "[server]\nbind = \"127.0.0.1:0\"\ndata_dir = \"{d}/data\"\nweb_dir = \"{ROOT}/web\"\n\
         phantom = \"{ROOT}/config/phantoms/{phantom}\"\nurdf = \"{ROOT}/config/robots/xarm6.urdf\"\n\
         speed = \"{speed}\"\nrt_priority = 0\nheartbeat_timeout_s = 0\n",
        d = dir.display()
    );
    std::fs::write(&path, text).expect("config");
    path
}

pub fn start(config: &Path) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .args(["serve", "--config"])
        .arg(config)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let stderr = child.stderr.take().expect("stderr");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            eprintln!("[serve] {line}");
            if tx.send(line).is_err() {
                // Keep draining so the server never blocks on a full pipe.
            }
        }
    });
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut setup_token = None;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let Ok(line) = rx.recv_timeout(left) else {
            let _ = child.kill();
            let _ = child.wait();
            panic!("the server did not say where it listens");
        };
        if let Some(t) = line.split("setup?token=").nth(1) {
            setup_token = Some(t.trim().to_string());
        }
        let listening = line.strip_prefix("spinesweep: listening on ");
        if let Some(a) =
            listening.and_then(|l| l.strip_prefix("http://").or(l.strip_prefix("https://")))
        {
            return Server {
                child,
                addr: a.trim().to_string(),
                setup_token,
                _log: rx,
            };
        }
    }
}

/// A minimal HTTP/1.1 client (one request per connection).
pub async fn http(
    addr: &str,
    method: &str,
    path: &str,
    cookie: Option<&str>,
    body: Option<Value>,
) -> (u16, Vec<(String, String)>, Vec<u8>) {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let body = body.map(|b| b.to_string()).unwrap_or_default();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if !body.is_empty() {
        req.push_str("Content-Type: application/json\r\n");
    }
    if let Some(c) = cookie {
        if c.starts_with("ssk_") {
            req.push_str(&format!("Authorization: Bearer {c}\r\n"));
        } else {
            req.push_str(&format!("Cookie: {c}\r\n"));
        }
    }
    req.push_str("\r\n");
    req.push_str(&body);
    s.write_all(req.as_bytes()).await.expect("write");
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).await.expect("read");
    let split = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("headers");
    let head = String::from_utf8_lossy(&buf[..split]).to_string();
    let mut lines = head.lines();
    let status: u16 = lines
        .next()
        .and_then(|l| l.split(' ').nth(1))
        .and_then(|c| c.parse().ok())
        .expect("status");
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    let mut body = buf[split + 4..].to_vec();
    if headers
        .iter()
        .any(|(k, v)| k == "transfer-encoding" && v == "chunked")
    {
        body = dechunk(&body);
    }
    (status, headers, body)
}

pub fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(nl) = b.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let n = usize::from_str_radix(String::from_utf8_lossy(&b[..nl]).trim(), 16).unwrap_or(0);
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[nl + 2..nl + 2 + n]);
        b = &b[nl + 2 + n + 2..];
    }
}

pub async fn json_call(
    addr: &str,
    method: &str,
    path: &str,
    cookie: Option<&str>,
    body: Option<Value>,
) -> (u16, Value) {
    let (status, _, body) = http(addr, method, path, cookie, body).await;
    (status, serde_json::from_slice(&body).unwrap_or(Value::Null))
}

pub async fn setup_admin(server: &Server) -> String {
    let token = server
        .setup_token
        .clone()
        .expect("a setup link on first start");
    let (status, headers, _) = http(
        &server.addr,
        "POST",
        "/api/v1/setup",
        None,
        Some(json!({"token": token, "name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_eq!(status, 201);
    let set = headers
        .iter()
        .find(|(k, _)| k == "set-cookie")
        .expect("cookie")
        .1
        .clone();
    set.split(';').next().expect("cookie").to_string()
}

pub async fn new_scan(addr: &str, cookie: &str, length_mm: f64) -> i64 {
    new_scan_of(addr, cookie, Some(length_mm)).await
}

/// A patient (BMI 22.5) and a scan of them at 10 mm/s over `length_mm` (`None`: to T1).
pub async fn new_scan_of(addr: &str, cookie: &str, length_mm: Option<f64>) -> i64 {
    let (s, p) = json_call(
        addr,
        "POST",
        "/api/v1/patients",
        Some(cookie),
        Some(json!({
        "pseudonym": "E2E-1", "name": "Sim Phantom", "date_of_birth": "1990-05-01", "sex": "other",
        "height_cm": 170.0, "weight_kg": 65.0})),
    )
    .await;
    assert_eq!(s, 201, "{p}");
    let (s, scan) = json_call(
        addr,
        "POST",
        "/api/v1/scans",
        Some(cookie),
        Some(json!({
        "patient_id": p["id"], "speed_mm_s": 10.0, "length_mm": length_mm})),
    )
    .await;
    assert_eq!(s, 201, "{scan}");
    assert_eq!(scan["force_setpoint_n"], 10.0, "BMI 22.5 → 10 N");
    scan["id"].as_i64().expect("id")
}

/// Starts a scan (the start must answer 200); the scan as the start returned it.
pub async fn start_scan(addr: &str, cookie: &str, id: i64) -> Value {
    let (s, body) = json_call(
        addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{body}");
    body
}

pub type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// A live stream (`/api/v1/scans/{id}/live`, `/api/v1/robot/live`) opened with a session cookie.
pub async fn live_socket(addr: &str, path: &str, cookie: &str) -> Ws {
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        format!("ws://{addr}{path}"),
    )
    .expect("request");
    req.headers_mut()
        .insert("cookie", cookie.parse().expect("header"));
    tokio_tungstenite::connect_async(req)
        .await
        .expect("websocket")
        .0
}

pub fn tempdir(name: &str) -> PathBuf {
    let d = PathBuf::from(ROOT)
        .join("target")
        .join("test-tmp")
        .join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("dir");
    d
}
