//! `spinesweep serve` as a child process for the end-to-end tests, and a minimal HTTP/1.1 client.
//! (The same harness as `tests/server_scan.rs`, with the server's stderr kept for the log tests
//! and request headers of the caller's choice.)
#![allow(dead_code)]
use serde_json::{json, Value};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

pub const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

pub struct Server {
    pub child: Child,
    pub addr: String,
    pub setup_token: Option<String>,
    /// Every stderr line so far.
    pub log: Arc<Mutex<Vec<String>>>,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Server {
    pub fn log_lines(&self) -> Vec<String> {
        self.log.lock().map(|l| l.clone()).unwrap_or_default()
    }
}

/// A configuration for a fresh data directory in `dir`; `extra` lines go into `[server]`.
pub fn write_config(dir: &Path, speed: &str, extra: &str) -> PathBuf {
    let path = dir.join("spinesweep.toml");
    let text = format!(
        "[server]\nbind = \"127.0.0.1:0\"\ndata_dir = \"{d}/data\"\nweb_dir = \"{ROOT}/web\"\n\
         phantom = \"{ROOT}/config/phantoms/straight.toml\"\nurdf = \"{ROOT}/config/robots/xarm6.urdf\"\n\
         speed = \"{speed}\"\nrt_priority = 0\nheartbeat_timeout_s = 0\n{extra}\n",
        d = dir.display()
    );
    std::fs::write(&path, text).expect("config");
    path
}

/// The text of a stderr line: itself, or a JSON log line's message.
fn message_of(line: &str) -> String {
    match serde_json::from_str::<Value>(line) {
        Ok(v) => v["fields"]["message"].as_str().unwrap_or("").to_string(),
        Err(_) => line
            .strip_prefix("spinesweep: ")
            .unwrap_or(line)
            .to_string(),
    }
}

/// Starts the server and waits until it says where it listens.
pub fn start(config: &Path, envs: &[(&str, &str)]) -> Server {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_spinesweep"));
    cmd.args(["serve", "--config"])
        .arg(config)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("spawn");
    let stderr = child.stderr.take().expect("stderr");
    let log = Arc::new(Mutex::new(Vec::new()));
    let (tx, rx) = std::sync::mpsc::channel();
    let kept = log.clone();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            eprintln!("[serve] {line}");
            if let Ok(mut l) = kept.lock() {
                l.push(line.clone());
            }
            // Keep draining after the test stops listening, so the server never blocks.
            let _ = tx.send(line);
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
        let msg = message_of(&line);
        if let Some(t) = msg.split("setup?token=").nth(1) {
            setup_token = Some(t.trim().to_string());
        }
        if let Some(a) = msg.strip_prefix("listening on http://") {
            return Server {
                child,
                addr: a.trim().to_string(),
                setup_token,
                log,
            };
        }
    }
}

pub struct Reply {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Reply {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }

    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or(Value::Null)
    }
}

/// One request on its own connection. `auth`: a session cookie, or an API key (`ssk_...`) sent
/// as a bearer token.
pub async fn http(
    addr: &str,
    method: &str,
    path: &str,
    auth: Option<&str>,
    headers: &[(&str, &str)],
    body: Option<Value>,
) -> Reply {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect");
    let body = body.map(|b| b.to_string()).unwrap_or_default();
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if !body.is_empty() {
        req.push_str("Content-Type: application/json\r\n");
    }
    if let Some(c) = auth {
        if c.starts_with("ssk_") {
            req.push_str(&format!("Authorization: Bearer {c}\r\n"));
        } else {
            req.push_str(&format!("Cookie: {c}\r\n"));
        }
    }
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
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
    Reply {
        status,
        headers,
        body,
    }
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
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

/// Creates the admin account with the setup token; returns the session cookie.
pub async fn setup_admin(server: &Server) -> String {
    let token = server
        .setup_token
        .clone()
        .expect("a setup link on first start");
    let r = http(
        &server.addr,
        "POST",
        "/api/v1/setup",
        None,
        &[],
        Some(json!({"token": token, "name": "ada", "password": "correct horse battery"})),
    )
    .await;
    assert_eq!(r.status, 201);
    r.header("set-cookie")
        .expect("cookie")
        .split(';')
        .next()
        .expect("cookie")
        .to_string()
}

/// A patient (BMI 22.5: 10 N) and a created scan of `length_mm` at 10 mm/s; the scan's id.
pub async fn new_scan(addr: &str, cookie: &str, length_mm: f64) -> i64 {
    let p = http(
        addr,
        "POST",
        "/api/v1/patients",
        Some(cookie),
        &[],
        Some(json!({
        "pseudonym": "E2E-1", "name": "Sim Phantom", "date_of_birth": "1990-05-01", "sex": "other",
        "height_cm": 170.0, "weight_kg": 65.0})),
    )
    .await;
    assert_eq!(p.status, 201, "{}", p.json());
    let s = http(
        addr,
        "POST",
        "/api/v1/scans",
        Some(cookie),
        &[],
        Some(json!({"patient_id": p.json()["id"], "speed_mm_s": 10.0, "length_mm": length_mm})),
    )
    .await;
    assert_eq!(s.status, 201, "{}", s.json());
    s.json()["id"].as_i64().expect("id")
}

/// A fresh directory under `target/test-tmp`.
pub fn tempdir(name: &str) -> PathBuf {
    let d = PathBuf::from(ROOT)
        .join("target")
        .join("test-tmp")
        .join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("dir");
    d
}
