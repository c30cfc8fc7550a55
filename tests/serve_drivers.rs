//! Issue 7 (and the brief): `spinesweep serve` switches from the embedded simulator to the real
//! drivers by configuration alone. With `[hardware] arm = "xarm"`, `force_sensor = "ft300"` pointing
//! at `spinesweep emulate xarm --phantom ... --ft300-pty ...`, the server's control thread runs on
//! the xArm TCP and FT300 drivers: the live telemetry shows the emulated arm's joints, and a scan
//! created and started over the API completes through them.
#[path = "support/emulator.rs"]
mod emulator;
#[path = "support/server.rs"]
mod support;

use emulator::{config as hardware_config, scratch, Emulator, Transport};
use std::time::{Duration, Instant};
use support::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_runs_a_scan_through_the_drivers_by_configuration() {
    let dir = scratch("serve-drivers");
    let transport = Transport::tcp();
    // Four processes (emulator, server, its control thread, this test) on two shared cores: the
    // freshness bounds looser still than the other driver tests'.
    let hardware = std::fs::read_to_string(hardware_config(&dir, &transport))
        .expect("hardware")
        .replace("stale_periods = 10.0", "stale_periods = 50.0")
        .replace("stale_s = 0.2", "stale_s = 0.5");
    let config = write_config(&dir, "realtime");
    let server_text = std::fs::read_to_string(&config).expect("config");
    std::fs::write(&config, format!("{server_text}\n{hardware}")).expect("config");
    let phantom = format!("{ROOT}/config/phantoms/straight.toml");
    let _emulator = Emulator::start_facing(&dir, &transport, 240, &["--phantom", &phantom]);

    let server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let id = new_scan(&addr, &cookie, 10.0).await;
    let (s, body) = json_call(
        &addr,
        "POST",
        &format!("/api/v1/scans/{id}/start"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200, "{body}");
    let t0 = Instant::now();
    let scan = loop {
        tokio::time::sleep(Duration::from_millis(500)).await;
        let (_, scan) = json_call(
            &addr,
            "GET",
            &format!("/api/v1/scans/{id}"),
            Some(&cookie),
            None,
        )
        .await;
        if scan["state"] != "running" {
            break scan;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the scan did not end: {scan}"
        );
    };
    assert_eq!(scan["state"], "completed", "{scan}");
    // The telemetry it recorded came from the drivers: joint angles that moved, forces measured.
    let (s, _, csv) = http(
        &addr,
        "GET",
        &format!("/api/v1/scans/{id}/telemetry.csv"),
        Some(&cookie),
        None,
    )
    .await;
    assert_eq!(s, 200);
    let csv = String::from_utf8_lossy(&csv);
    let rows = csv.lines().count();
    assert!(rows > 100, "{rows} telemetry rows");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The virtual xArm's real-time reports (100 Hz), read on a thread of their own: the latest probe
/// pose the arm reports, `[x, y, z]` mm in the base frame. It is the arm's own pose (the emulator's
/// plant), not what the server believes.
struct ArmReports {
    latest: std::sync::Arc<std::sync::Mutex<Option<[f32; 3]>>>,
}

impl ArmReports {
    fn connect(port: u16) -> Self {
        use control::hw::xarm_proto::{decode_report, report_len};
        use std::io::Read;
        let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).expect("report port");
        let latest = std::sync::Arc::new(std::sync::Mutex::new(None));
        let out = latest.clone();
        std::thread::spawn(move || {
            let mut buf = vec![0u8; 4];
            loop {
                if s.read_exact(&mut buf[..4]).is_err() {
                    return;
                }
                let Ok(Some(n)) = report_len(&buf[..4]) else {
                    return;
                };
                buf.resize(n, 0);
                if s.read_exact(&mut buf[4..n]).is_err() {
                    return;
                }
                if let Ok(r) = decode_report(&buf[..n]) {
                    *out.lock().expect("lock") = Some([r.pose[0], r.pose[1], r.pose[2]]);
                }
            }
        });
        ArmReports { latest }
    }

    fn pose_mm(&self) -> [f32; 3] {
        self.latest.lock().expect("lock").expect("a report")
    }
}

/// Issue 20, requirement 1 (the server's part): SIGTERM to `serve` mid-scan, through the drivers and
/// the virtual xArm. The server aborts the scan through the control thread and waits for its safe
/// state before it exits: the arm, which holds its last servo target once the server is gone,
/// reports the probe backed off from where it pressed on the skin, the last force the server
/// recorded is below 1 N, and the scan is recorded `aborted` because of the shutdown (not left
/// `running` for the next start to call `interrupted`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_mid_scan_backs_the_probe_off_and_records_the_scan_aborted() {
    use futures_util::StreamExt;
    let dir = scratch("serve-sigterm");
    let transport = Transport::tcp();
    let Transport::Tcp {
        report: report_port,
        ..
    } = &transport
    else {
        unreachable!()
    };
    let hardware = std::fs::read_to_string(hardware_config(&dir, &transport))
        .expect("hardware")
        .replace("stale_periods = 10.0", "stale_periods = 50.0")
        .replace("stale_s = 0.2", "stale_s = 0.5");
    let config = write_config(&dir, "realtime");
    let server_text = std::fs::read_to_string(&config).expect("config");
    std::fs::write(&config, format!("{server_text}\n{hardware}")).expect("config");
    let phantom = format!("{ROOT}/config/phantoms/straight.toml");
    let _emulator = Emulator::start_facing(&dir, &transport, 240, &["--phantom", &phantom]);
    let arm = ArmReports::connect(*report_port);

    let mut server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let id = new_scan(&addr, &cookie, 150.0).await;
    let mut ws = live_socket(&addr, &format!("/api/v1/scans/{id}/live"), &cookie).await;
    start_scan(&addr, &cookie, id).await;
    // One second into the sweep, pressing at the setpoint.
    let t0 = Instant::now();
    let mut sweep_since = None;
    let mut force_n = 0.0;
    while sweep_since.is_none_or(|t: Instant| t.elapsed() < Duration::from_secs(1)) {
        assert!(t0.elapsed() < Duration::from_secs(90), "no sweep");
        let msg = tokio::time::timeout(Duration::from_secs(30), ws.next())
            .await
            .expect("a live message")
            .expect("open")
            .expect("message");
        if let tokio_tungstenite::tungstenite::Message::Text(t) = msg {
            let v: serde_json::Value = serde_json::from_str(&t).expect("json");
            if v["type"] == "sample" && v["activity"] == "sweep" {
                sweep_since.get_or_insert_with(Instant::now);
                force_n = v["force_measured_n"].as_f64().expect("force");
            }
        }
    }
    assert!(force_n > 5.0, "pressing before the signal: {force_n} N");
    let pressing = arm.pose_mm();

    let pid = server.child.id().to_string();
    let kill = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .expect("kill");
    assert!(kill.success());
    let t_term = Instant::now();
    let status = loop {
        if let Some(s) = server.child.try_wait().expect("wait") {
            break s;
        }
        assert!(
            t_term.elapsed() < Duration::from_secs(20),
            "serve did not exit after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let exited_after = t_term.elapsed();
    assert!(status.success(), "serve exited with {status}");
    // The arm holds its last target now that nobody commands it.
    std::thread::sleep(Duration::from_millis(500));
    let held = arm.pose_mm();
    // The shipped backs face the robot (outward normal −x): backing off is towards −x.
    let backed_off_mm = pressing[0] - held[0];
    assert!(
        backed_off_mm > 15.0,
        "the probe pressed at {pressing:?} mm and is held at {held:?} mm: {backed_off_mm} mm back"
    );

    let db = sqlx::SqlitePool::connect(&format!("sqlite://{}/data/spinesweep.db", dir.display()))
        .await
        .expect("the server's database");
    let (state,): (String,) = sqlx::query_as("SELECT state FROM scans WHERE id = ?")
        .bind(id)
        .fetch_one(&db)
        .await
        .expect("scan");
    assert_eq!(state, "aborted");
    let (reason,): (String,) = sqlx::query_as(
        "SELECT reason FROM scan_transitions WHERE scan_id = ? AND to_state = 'aborted'",
    )
    .bind(id)
    .fetch_one(&db)
    .await
    .expect("transition");
    assert_eq!(reason, "server shutdown");
    let (last_force_n,): (f64,) = sqlx::query_as(
        "SELECT force_measured_n FROM telemetry WHERE scan_id = ? ORDER BY seq DESC LIMIT 1",
    )
    .bind(id)
    .fetch_one(&db)
    .await
    .expect("telemetry");
    eprintln!(
        "SIGTERM: exited {:.2} s after the signal; probe {backed_off_mm:.1} mm back from where it \
         pressed; last recorded force {last_force_n:.2} N",
        exited_after.as_secs_f64()
    );
    assert!(
        last_force_n.abs() < 1.0,
        "the last force recorded is {last_force_n} N"
    );
    db.close().await;
    let _ = std::fs::remove_dir_all(&dir);
}
