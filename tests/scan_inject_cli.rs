//! Issue 10's injection interface: `spinesweep scan ... --inject KIND@T_S[:VALUE]` (repeatable)
//! adds `peak_force_n` and `events: [{kind, t_s, reaction_ms, outcome, ...}]` to the JSON; bad
//! injections exit 2 with one line. The behaviour of each kind is tested in
//! control/tests/safety_inject.rs; here the command line and its fields.
use std::path::PathBuf;
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace")
        .to_path_buf()
}

fn scan(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .current_dir(root())
        .args([
            "scan",
            "--phantom",
            "config/phantoms/straight.toml",
            "--length-mm",
            "20",
            "--rt-priority",
            "0",
            "--json",
        ])
        .args(args)
        .output()
        .expect("run scan")
}

#[test]
fn injected_faults_are_reported_with_reaction_peak_and_outcome() {
    let out = scan(&["--inject", "ft-silent@1.5:100", "--inject", "abort@5"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    eprintln!("{}", v["events"]);
    let peak = v["peak_force_n"].as_f64().expect("peak_force_n");
    assert!(peak > 5.0 && peak < 20.0, "peak {peak} N");
    assert_eq!(v["end"], "faulted");
    assert_eq!(v["completed"], false);
    let events = v["events"].as_array().expect("events");
    assert_eq!(events.len(), 2);
    let silent = &events[0];
    assert_eq!(silent["kind"], "ft-silent");
    assert_eq!(silent["t_s"], 1.5);
    assert_eq!(silent["outcome"], "faulted");
    let r = silent["reaction_ms"].as_f64().expect("reaction");
    assert!((20.0..=45.0).contains(&r), "reaction {r} ms");
    assert_eq!(silent["fault"]["kind"], "sensor_silent");
    // The abort came after the scan had stopped.
    assert_eq!(events[1]["kind"], "abort");
    assert_eq!(events[1]["outcome"], "not reached");
    // The reconstruction of a scan that stopped 1.5 s into its sweep is not an error.
    assert!(v["curves"].is_null() || v["curves"].is_array());
}

#[test]
fn bad_injections_exit_2_with_one_line() {
    for bad in [
        "nope@1",
        "abort",
        "abort@1:5",
        "ft-silent@1:0",
        "surface-jump@-1",
    ] {
        let out = scan(&["--inject", bad]);
        assert_eq!(out.status.code(), Some(2), "{bad}");
        assert!(out.stdout.is_empty(), "{bad}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(err.trim().lines().count(), 1, "{bad}: {err}");
    }
}
