//! `spinesweep bench server`: the server's speed during a real-time scan on the embedded
//! simulator — the control tick's update time with no WebSocket client and with N clients on the
//! live stream, and REST latency on the list endpoints at a fixed request rate; with
//! `--login-flood N`, the abort's round trip without and with N clients sending failed logins
//! (`bench_abort`).
//!
//! Everything runs in this process on loopback: the server (the same `app` as `serve`), the control
//! thread, the WebSocket clients and the HTTP load.
use super::bench_client::{percentile, Client};
use super::{print_json, CliError};
use anyhow::Context;
use futures_util::StreamExt;
use serde_json::{json, Value};
use spinesweep_server::config::ServerConfig;
use spinesweep_server::{app, db, live, pump, AppState};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct BenchArgs {
    #[command(subcommand)]
    what: BenchWhat,
}

#[derive(Debug, clap::Subcommand)]
enum BenchWhat {
    /// Tick p99 without and with WebSocket clients, and REST p99 under load, during a scan.
    Server(ServerBenchArgs),
    /// The servo compliance's A/B bench: a learned profile against stiff fixed gains on a
    /// breathing, swaying back.
    Admittance(super::bench_admittance::AdmittanceBenchArgs),
}

#[derive(Debug, clap::Args)]
pub struct ServerBenchArgs {
    /// Seconds of each measured phase.
    #[arg(long, default_value_t = 12.0)]
    phase_s: f64,
    /// WebSocket clients on the scan's live stream in the second phase.
    #[arg(long, default_value_t = 20)]
    clients: usize,
    /// REST requests per second in the third phase (list endpoints).
    #[arg(long, default_value_t = 200.0)]
    rate: f64,
    /// After the other phases: the abort's round trip without and then with this many clients
    /// sending failed logins (0: not measured).
    #[arg(long, default_value_t = 0)]
    login_flood: usize,
    /// SCHED_FIFO priority of the control thread (0: the default policy).
    #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(u8).range(0..=99))]
    rt_priority: u8,
    /// Configuration file (its [controller] and [sim] tables; the [server] paths).
    #[arg(long, default_value = "config/default.toml")]
    config: PathBuf,
    /// Print one JSON object (the only output format).
    #[arg(long)]
    json: bool,
}

pub fn run(a: BenchArgs) -> Result<(), CliError> {
    let a = match a.what {
        BenchWhat::Server(a) => a,
        BenchWhat::Admittance(a) => return super::bench_admittance::run_admittance(a),
    };
    if !(a.phase_s >= 2.0 && a.phase_s <= 120.0) {
        return Err(CliError::Usage(format!(
            "--phase-s: {} is outside [2, 120]",
            a.phase_s
        )));
    }
    if !(1.0..=5000.0).contains(&a.rate) {
        return Err(CliError::Usage(format!(
            "--rate: {} is outside [1, 5000]",
            a.rate
        )));
    }
    if a.login_flood > 2000 {
        return Err(CliError::Usage(format!(
            "--login-flood: {} is above 2000",
            a.login_flood
        )));
    }
    if a.clients > 500 {
        return Err(CliError::Usage(format!(
            "--clients: {} is above 500",
            a.clients
        )));
    }
    let path = super::resolve_config_path(&a.config);
    let text = std::fs::read_to_string(&path)
        .map_err(|e| CliError::Usage(format!("--config {}: {e}", path.display())))?;
    let mut cfg =
        ServerConfig::load(&path).map_err(|e| CliError::Usage(format!("--config {e}")))?;
    let dir = std::env::temp_dir().join(format!("spinesweep-bench-{}", std::process::id()));
    cfg.data_dir = dir.clone();
    cfg.database = dir.join("bench.db");
    cfg.bind = "127.0.0.1:0".into();
    cfg.speed = control::rt::Speed::Realtime;
    // The benchmark's WebSocket clients are not an operator's console.
    cfg.heartbeat_timeout_s = 0.0;
    cfg.rt_priority = a.rt_priority;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("runtime")?;
    let out = rt.block_on(bench(cfg, text, a));
    let _ = std::fs::remove_dir_all(&dir);
    print_json(&out.map_err(CliError::Failed)?)
}

async fn bench(
    cfg: ServerConfig,
    config_text: String,
    a: ServerBenchArgs,
) -> anyhow::Result<Value> {
    let pool = db::open(&cfg.database).await?;
    let svc =
        spinesweep_server::robot::service::start(&cfg, &config_text).map_err(anyhow::Error::msg)?;
    let state = AppState::new(pool.clone(), cfg.clone(), Arc::new(svc));
    let token = state
        .issue_setup_token()
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?
        .context("token")?;
    let listener = tokio::net::TcpListener::bind(&cfg.bind).await?;
    let addr = listener.local_addr()?.to_string();
    let _pump = pump::spawn_pump(state.clone());
    let mut probe = state.live.subscribe();
    let service = app(state).into_make_service_with_connect_info::<std::net::SocketAddr>();
    tokio::spawn(async move { axum::serve(listener, service).await });

    let mut client = Client::connect(&addr).await?;
    let (_, setup) = client
        .call_full(
            "POST",
            "/api/v1/setup",
            None,
            Some(json!({"token": token, "name": "bench", "password": "bench password 1"})),
        )
        .await?;
    let cookie = setup.context("setup cookie")?;
    for i in 0..200 {
        client.call("POST", "/api/v1/patients", Some(&cookie), Some(json!({
            "pseudonym": format!("B-{i:03}"), "name": "Bench Patient", "date_of_birth": "1980-01-01",
            "sex": "unknown", "height_cm": 170.0, "weight_kg": 70.0}))).await?;
    }
    let (_, scan) = client
        .call(
            "POST",
            "/api/v1/scans",
            Some(&cookie),
            Some(json!({"patient_id": 1, "speed_mm_s": 3.0, "length_mm": 300.0})),
        )
        .await?;
    let id = scan["id"].as_i64().context("scan id")?;
    let (s, started) = client
        .call(
            "POST",
            &format!("/api/v1/scans/{id}/start"),
            Some(&cookie),
            None,
        )
        .await?;
    anyhow::ensure!(s == 200, "start: {started}");

    // Wait for the sweep: tick times differ between transit and sweep.
    let t0 = Instant::now();
    loop {
        anyhow::ensure!(
            t0.elapsed() < Duration::from_secs(120),
            "the sweep did not begin"
        );
        if let Ok(m) = probe.recv().await {
            if let live::LiveMsg::Text { json, .. } = &*m {
                if json.as_str().contains("\"activity\":\"sweep\"") {
                    break;
                }
            }
        }
    }
    let phase = Duration::from_secs_f64(a.phase_s);
    let idle = tick_times(&mut probe, phase).await;

    let mut clients = Vec::new();
    let received = Arc::new(std::sync::atomic::AtomicU64::new(0));
    for _ in 0..a.clients {
        let mut req =
            tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
                format!("ws://{addr}/api/v1/scans/{id}/live"),
            )?;
        req.headers_mut().insert("cookie", cookie.parse()?);
        let (mut ws, _) = tokio_tungstenite::connect_async(req).await?;
        let n = received.clone();
        clients.push(tokio::spawn(async move {
            while let Some(Ok(_)) = ws.next().await {
                n.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        }));
    }
    let with_clients = tick_times(&mut probe, phase).await;
    let ws_messages = received.load(std::sync::atomic::Ordering::Relaxed);

    // REST at a fixed rate on the list endpoints, 4 keep-alive connections, clients still on.
    let conns = 4usize;
    let per_conn = Duration::from_secs_f64(conns as f64 / a.rate);
    let mut loaders = Vec::new();
    for c in 0..conns {
        let addr = addr.clone();
        let cookie = cookie.clone();
        loaders.push(tokio::spawn(async move {
            let mut cl = Client::connect(&addr).await?;
            let mut lat = Vec::new();
            let mut errors = 0usize;
            let start = Instant::now();
            let mut next = start + per_conn.mul_f64(c as f64 / conns as f64);
            while start.elapsed() < phase {
                tokio::time::sleep_until(next.into()).await;
                let uri = match lat.len() % 3 {
                    0 => "/api/v1/patients?per_page=50",
                    1 => "/api/v1/patients?q=B-1&per_page=20",
                    _ => "/api/v1/scans?per_page=50",
                };
                let t = Instant::now();
                match cl.call("GET", uri, Some(&cookie), None).await {
                    Ok((200, _)) => {}
                    _ => errors += 1,
                }
                lat.push(t.elapsed().as_secs_f64() * 1e3);
                next += per_conn;
            }
            Ok::<_, anyhow::Error>((lat, errors))
        }));
    }
    let rest_ticks = tick_times(&mut probe, phase).await;
    let (mut lat, mut errors) = (Vec::new(), 0);
    for l in loaders {
        let (v, e) = l.await??;
        lat.extend(v);
        errors += e;
    }
    for c in clients {
        c.abort();
    }
    // The first phase again, to show how much the machine itself moved meanwhile.
    let idle_after = tick_times(&mut probe, phase).await;
    let _ = client
        .call(
            "POST",
            &format!("/api/v1/scans/{id}/abort"),
            Some(&cookie),
            None,
        )
        .await;
    let abort = if a.login_flood > 0 {
        // The scan's safe state ends before the abort phases begin.
        let t0 = Instant::now();
        while client
            .call("GET", &format!("/api/v1/scans/{id}"), Some(&cookie), None)
            .await?
            .1["result"]
            .is_null()
        {
            anyhow::ensure!(
                t0.elapsed() < Duration::from_secs(20),
                "the scan did not end"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        super::bench_abort::abort_round_trips(&addr, &cookie, a.login_flood, phase).await?
    } else {
        Value::Null
    };
    let requests = lat.len();
    let ratio = |w: &Summary| {
        if idle.p99_us > 0.0 {
            w.p99_us / idle.p99_us
        } else {
            f64::NAN
        }
    };
    Ok(json!({
        "tick_update_us": {
            "no_clients": idle.json(),
            "no_clients_after": idle_after.json(),
            "with_clients": with_clients.json(),
            "with_clients_and_rest": rest_ticks.json(),
            "p99_ratio_clients": ratio(&with_clients),
            "p99_ratio_clients_and_rest": ratio(&rest_ticks),
        },
        "ws": {"clients": a.clients, "messages_received": ws_messages,
               "messages_per_client_per_s": ws_messages as f64 / (a.clients.max(1) as f64 * a.phase_s)},
        "rest": {
            "target_rate_per_s": a.rate,
            "achieved_rate_per_s": requests as f64 / a.phase_s,
            "requests": requests,
            "errors": errors,
            "p50_ms": percentile(&mut lat, 50.0),
            "p99_ms": percentile(&mut lat, 99.0),
            "max_ms": percentile(&mut lat, 100.0),
        },
        "abort": abort,
        "phase_s": a.phase_s,
    }))
}

struct Summary {
    n: usize,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
    lost: u64,
}

impl Summary {
    fn json(&self) -> Value {
        json!({"samples": self.n, "p50": self.p50_us, "p99": self.p99_us, "max": self.max_us, "lagged": self.lost})
    }
}

/// Control update times of the samples on the live stream (50 Hz) during `d`.
async fn tick_times(
    rx: &mut tokio::sync::broadcast::Receiver<Arc<live::LiveMsg>>,
    d: Duration,
) -> Summary {
    let end = Instant::now() + d;
    let mut v = Vec::new();
    let mut lost = 0;
    while Instant::now() < end {
        match tokio::time::timeout_at(end.into(), rx.recv()).await {
            Ok(Ok(m)) => {
                if let live::LiveMsg::Text { json, .. } = &*m {
                    if let Ok(s) = serde_json::from_str::<Value>(json.as_str()) {
                        if let Some(u) = s["update_us"].as_f64() {
                            v.push(u);
                        }
                    }
                }
            }
            Ok(Err(tokio::sync::broadcast::error::RecvError::Lagged(n))) => lost += n,
            Ok(Err(_)) | Err(_) => break,
        }
    }
    Summary {
        n: v.len(),
        p50_us: percentile(&mut v, 50.0),
        p99_us: percentile(&mut v, 99.0),
        max_us: percentile(&mut v, 100.0),
        lost,
    }
}
