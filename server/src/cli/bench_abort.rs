//! `spinesweep bench server --login-flood N`: the abort's round trip (request to response, over
//! loopback HTTP) without and with N clients sending failed logins back to back, in the same run.
//!
//! Each flood client has its own loopback address (127.1.x.y) and account name, as N attackers
//! would, so that the per-address and per-account limits do not turn them away after a few tries;
//! they run on a runtime of their own (2 threads), sharing the machine's cores with the server as
//! an attacker on the same host would. They do not wait when told to (429, 503).
//!
//! An abort sample aborts a scan just created: the abort goes to the control thread (which answers
//! in its next cycle that nothing runs; then the lane asks about a demonstration, a second cycle)
//! and the scan is recorded aborted, the route's whole path. Each phase ends with one abort of a
//! running scan (`running_ms`), the same path with the scan's safe state begun.
use super::bench_cmd::{percentile, Client};
use serde_json::{json, Value};
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Abort samples per second in a phase.
const ABORTS_PER_S: f64 = 10.0;

/// The two phases' figures, and the flood's answers.
pub(super) async fn abort_round_trips(
    addr: &str,
    cookie: &str,
    flood_clients: usize,
    phase: Duration,
) -> anyhow::Result<Value> {
    let reference = abort_phase(addr, cookie, phase).await?;
    let flood = Flood::start(addr.parse()?, flood_clients)?;
    // Every client connected and sending.
    tokio::time::sleep(Duration::from_secs(1)).await;
    let flood_start = flood.answers();
    let with_flood = abort_phase(addr, cookie, phase).await?;
    let answers = flood.answers().since(&flood_start);
    flood.stop();
    let ratio = with_flood.p99_ms / reference.p99_ms;
    Ok(json!({
        "no_flood": reference.json(),
        "login_flood": with_flood.json(),
        "flood_clients": flood_clients,
        "flood_answers": answers.json(phase),
        "p99_ratio": ratio,
    }))
}

struct AbortPhase {
    samples: usize,
    p50_ms: f64,
    p99_ms: f64,
    max_ms: f64,
    running_ms: f64,
}

impl AbortPhase {
    fn json(&self) -> Value {
        json!({"samples": self.samples, "p50_ms": self.p50_ms, "p99_ms": self.p99_ms,
               "max_ms": self.max_ms, "running_ms": self.running_ms})
    }
}

async fn abort_phase(addr: &str, cookie: &str, phase: Duration) -> anyhow::Result<AbortPhase> {
    let mut cl = Client::connect(addr).await?;
    let period = Duration::from_secs_f64(1.0 / ABORTS_PER_S);
    let start = Instant::now();
    let mut next = start;
    let mut lat = Vec::new();
    while start.elapsed() < phase {
        tokio::time::sleep_until(next.into()).await;
        next += period;
        let id = new_scan(&mut cl, cookie).await?;
        lat.push(timed_abort(&mut cl, cookie, id).await?);
    }
    // One running scan, aborted during its transit.
    let id = new_scan(&mut cl, cookie).await?;
    let (s, started) = cl
        .call(
            "POST",
            &format!("/api/v1/scans/{id}/start"),
            Some(cookie),
            None,
        )
        .await?;
    anyhow::ensure!(s == 200, "start: {started}");
    tokio::time::sleep(Duration::from_secs(1)).await;
    let running_ms = timed_abort(&mut cl, cookie, id).await?;
    // Its safe state runs to the end before the next phase starts another.
    let t0 = Instant::now();
    loop {
        let (_, scan) = cl
            .call("GET", &format!("/api/v1/scans/{id}"), Some(cookie), None)
            .await?;
        if !scan["result"].is_null() {
            break;
        }
        anyhow::ensure!(
            t0.elapsed() < Duration::from_secs(20),
            "the aborted scan's end was not recorded"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Ok(AbortPhase {
        samples: lat.len(),
        p50_ms: percentile(&mut lat, 50.0),
        p99_ms: percentile(&mut lat, 99.0),
        max_ms: percentile(&mut lat, 100.0),
        running_ms,
    })
}

async fn new_scan(cl: &mut Client, cookie: &str) -> anyhow::Result<i64> {
    let (s, scan) = cl
        .call(
            "POST",
            "/api/v1/scans",
            Some(cookie),
            Some(json!({"patient_id": 1, "speed_mm_s": 3.0, "length_mm": 300.0})),
        )
        .await?;
    anyhow::ensure!(s == 201, "a new scan: {scan}");
    scan["id"]
        .as_i64()
        .ok_or_else(|| anyhow::anyhow!("no scan id"))
}

/// One abort's round trip, ms.
async fn timed_abort(cl: &mut Client, cookie: &str, id: i64) -> anyhow::Result<f64> {
    let t = Instant::now();
    let (s, body) = cl
        .call(
            "POST",
            &format!("/api/v1/scans/{id}/abort"),
            Some(cookie),
            None,
        )
        .await?;
    let ms = t.elapsed().as_secs_f64() * 1e3;
    anyhow::ensure!(s == 200 && body["state"] == "aborted", "abort: {s} {body}");
    Ok(ms)
}

/// What the flood's logins were answered.
#[derive(Default)]
struct Counts {
    unauthorized: AtomicU64,
    too_many: AtomicU64,
    busy: AtomicU64,
    other: AtomicU64,
}

#[derive(Clone, Copy)]
struct Snapshot([u64; 4]);

impl Counts {
    fn add(&self, status: u16) {
        let c = match status {
            401 => &self.unauthorized,
            429 => &self.too_many,
            503 => &self.busy,
            _ => &self.other,
        };
        c.fetch_add(1, Ordering::Relaxed);
    }

    fn snapshot(&self) -> Snapshot {
        Snapshot(
            [&self.unauthorized, &self.too_many, &self.busy, &self.other]
                .map(|c| c.load(Ordering::Relaxed)),
        )
    }
}

impl Snapshot {
    fn since(&self, before: &Snapshot) -> Snapshot {
        Snapshot(std::array::from_fn(|i| self.0[i] - before.0[i]))
    }

    fn json(&self, phase: Duration) -> Value {
        let [unauthorized, too_many, busy, other] = self.0;
        let total = unauthorized + too_many + busy + other;
        json!({"hashed_401": unauthorized, "limited_429": too_many, "queue_full_503": busy,
               "other": other, "logins_per_s": total as f64 / phase.as_secs_f64()})
    }
}

/// N clients sending failed logins on a runtime of their own.
struct Flood {
    stop: Arc<AtomicBool>,
    counts: Arc<Counts>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Flood {
    fn start(server: SocketAddr, clients: usize) -> anyhow::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let counts = Arc::new(Counts::default());
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()?;
        let (s, c) = (stop.clone(), counts.clone());
        let thread = std::thread::Builder::new()
            .name("bench-login-flood".into())
            .spawn(move || {
                rt.block_on(async move {
                    let tasks: Vec<_> = (0..clients)
                        .map(|i| tokio::spawn(flood_client(server, i, s.clone(), c.clone())))
                        .collect();
                    for t in tasks {
                        let _ = t.await;
                    }
                })
            })?;
        Ok(Flood {
            stop,
            counts,
            thread: Some(thread),
        })
    }

    fn answers(&self) -> Snapshot {
        self.counts.snapshot()
    }

    fn stop(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Client `i`: from 127.1.(i / 250).(i % 250 + 1), as account `flood-i`, until told to stop.
async fn flood_client(server: SocketAddr, i: usize, stop: Arc<AtomicBool>, counts: Arc<Counts>) {
    let from = IpAddr::V4(Ipv4Addr::new(127, 1, (i / 250) as u8, (i % 250 + 1) as u8));
    let body = json!({"name": format!("flood-{i}"), "password": "not the password"});
    while !stop.load(Ordering::Relaxed) {
        let Ok(mut cl) = Client::connect_from(server, from).await else {
            tokio::time::sleep(Duration::from_millis(50)).await;
            continue;
        };
        while !stop.load(Ordering::Relaxed) {
            match cl
                .call("POST", "/api/v1/session", None, Some(body.clone()))
                .await
            {
                Ok((status, _)) => counts.add(status),
                Err(_) => break,
            }
        }
    }
}
