//! Backend by configuration alone, across processes: `spinesweep emulate xarm --board
//! --command-port P --report-port R --ft300-pty DIR/ft300` serves a virtual arm (loopback TCP) and a
//! virtual FT300 (a pty) around one simulated plant; `spinesweep sim board --config FILE` with a `[hardware]` table
//! pointing at them runs the paper's experiment through the real drivers on the wall clock. There is
//! no ground truth across processes, so true force is null; the pose figures and the measured force
//! are checked. Bad combinations (drivers at `--speed max`, or torque on an xArm) exit 2. The same
//! run goes over the vendor SDK's Unix sockets too (`arm_address = "unix:DIR"`).
#[path = "support/emulator.rs"]
mod emulator;

use emulator::{config, root, scratch, Emulator, Transport};
use std::process::Command;

/// The two runs take turns: each is an emulator and a wall-clock loop, on two shared cores.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// `sim board` (step, servo, real time) through the drivers of `cfg`, checked: completed, no QP
/// failure, no truth across processes, measured force, pose figures. Returns its JSON.
fn board_through(cfg: &std::path::Path, what: &str) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .current_dir(root())
        .args([
            "sim",
            "board",
            "--reference",
            "step",
            "--actuation",
            "servo",
            "--speed",
            "realtime",
            "--rt-priority",
            "0",
            "--json",
            "--config",
        ])
        .arg(cfg)
        .output()
        .expect("run sim board");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "sim board failed: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    eprintln!("through the drivers, {what}: {v}");
    assert_eq!(v["backend"], "drivers");
    assert_eq!(v["completed"], true, "{v}");
    assert_eq!(v["qp_failures"], 0);
    assert!(
        v["force_true"]["rms_n"].is_null(),
        "no truth across processes"
    );
    let fm = v["force_measured"]["rms_n"].as_f64().expect("measured rms");
    assert!(fm < 1.5, "measured force rms {fm} N");
    assert!(
        v["position"]["rms_mm"].as_f64().expect("position") <= 1.0,
        "{v}"
    );
    v
}

#[test]
fn sim_board_runs_through_the_drivers_by_configuration() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("board-drivers");
    let transport = Transport::tcp();
    let cfg = config(&dir, &transport);

    // Bad combinations are refused before anything connects.
    for extra in [
        &["--actuation", "servo", "--speed", "max"][..],
        &["--actuation", "torque", "--speed", "realtime"][..],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
            .current_dir(root())
            .args(["sim", "board", "--json", "--config"])
            .arg(&cfg)
            .args(extra)
            .output()
            .expect("run");
        assert_eq!(out.status.code(), Some(2), "{extra:?}");
        assert!(out.stdout.is_empty());
        assert_eq!(String::from_utf8_lossy(&out.stderr).lines().count(), 1);
    }

    let emulator = Emulator::start(&dir, &transport, 120);
    let v = board_through(&cfg, "across processes");
    drop(emulator);
    assert!(
        v["orientation"]["max_deg"].as_f64().expect("orientation") <= 1.0,
        "{v}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The same run over the vendor SDK's Unix sockets (`arm_address = "unix:DIR"`, the emulator with
/// `--no-tcp --uds-dir DIR`): the transport is configuration too.
#[test]
fn sim_board_runs_through_the_drivers_over_unix_sockets() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = scratch("board-uds");
    let cfg = config(&dir, &Transport::Unix);
    let emulator = Emulator::start(&dir, &Transport::Unix, 120);
    let v = board_through(&cfg, "over Unix sockets");
    drop(emulator);
    assert_eq!(v["faults"].as_array().map(Vec::len), Some(0), "{v}");
    let _ = std::fs::remove_dir_all(&dir);
}
