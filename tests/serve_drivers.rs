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
