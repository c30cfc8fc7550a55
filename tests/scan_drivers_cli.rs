//! Issue 7: `spinesweep scan` through the real drivers, by configuration alone. `spinesweep emulate
//! xarm --phantom config/phantoms/straight.toml --ft300-pty DIR/ft300` serves a virtual arm and
//! FT300 around one simulated plant facing that back; `spinesweep scan --config FILE` with a
//! `[hardware]` table pointing at them runs the whole scan (transit from wherever the arm is,
//! zeroing, approach, force ramp, guided sweep, lift) on the wall clock through the xArm TCP driver
//! and the FT300 Modbus/stream driver. Without ground truth across processes the force figures are
//! the measured force's, and the lateral error is at the model's probe pose at the measured joints.
#[path = "support/emulator.rs"]
mod emulator;

use emulator::{config, root, scratch, Emulator, Transport};
use std::process::Command;

#[test]
fn scan_runs_through_the_drivers_by_configuration() {
    let dir = scratch("scan-drivers");
    let transport = Transport::tcp();
    let cfg = config(&dir, &transport);
    let phantom = root().join("config/phantoms/straight.toml");

    // What the drivers cannot do is refused before anything connects, with one line and code 2.
    for extra in [
        &["--speed", "max"][..],
        &["--speed", "realtime", "--actuation", "torque"][..],
        &["--speed", "realtime", "--inject", "surface-jump@1:10"][..],
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
            .current_dir(root())
            .args(["scan", "--json", "--phantom"])
            .arg(&phantom)
            .arg("--config")
            .arg(&cfg)
            .args(extra)
            .output()
            .expect("run");
        assert_eq!(out.status.code(), Some(2), "{extra:?}");
        assert!(out.stdout.is_empty());
        assert_eq!(String::from_utf8_lossy(&out.stderr).lines().count(), 1);
    }
    // Pre-scan check: no probe calibration for the real probe, no scan.
    let uncalibrated = dir.join("uncalibrated.toml");
    let text = std::fs::read_to_string(&cfg).expect("config");
    std::fs::write(
        &uncalibrated,
        text.replace(&emulator::probe_calibration_table(), ""),
    )
    .expect("write");
    let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .current_dir(root())
        .args(["scan", "--json", "--speed", "realtime", "--phantom"])
        .arg(&phantom)
        .arg("--config")
        .arg(&uncalibrated)
        .output()
        .expect("run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(out.stdout.is_empty());
    assert!(err.contains("[probe_calibration]"), "{err}");

    let phantom_arg = phantom.to_string_lossy().to_string();
    let emulator = Emulator::start_facing(&dir, &transport, 180, &["--phantom", &phantom_arg]);
    let out = Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .current_dir(root())
        .args([
            "scan",
            "--speed",
            "realtime",
            "--rt-priority",
            "0",
            "--length-mm",
            "15",
            "--json",
            "--phantom",
        ])
        .arg(&phantom)
        .arg("--config")
        .arg(&cfg)
        .output()
        .expect("run scan");
    drop(emulator);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "scan failed: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    eprintln!("scan through the drivers: {v}");
    assert_eq!(v["backend"], "drivers");
    assert_eq!(v["force_source"], "measured");
    assert_eq!(v["completed"], true, "{v}");
    assert_eq!(v["faults"].as_array().map(Vec::len), Some(0), "{v}");
    let f = &v["force"];
    let (rms, max) = (
        f["rms_n"].as_f64().expect("rms"),
        f["max_abs_n"].as_f64().expect("max"),
    );
    // Through the drivers the measured error's maximum varies run to run (0.8–2.6 N on a quiet
    // machine; 6.6 N once in a CI run, on a transient of the link): the bound guards against a
    // scan that loses force control, not the figure itself, which is printed above.
    assert!(rms < 1.5 && max < 10.0, "measured force error {f}");
    let lat = v["lateral"]["rms_mm"].as_f64().expect("lateral");
    assert!(lat < 3.0, "lateral rms {lat} mm");
    assert!(v["frames"].as_u64().expect("frames") > 30, "{v}");
    let _ = std::fs::remove_dir_all(&dir);
}
