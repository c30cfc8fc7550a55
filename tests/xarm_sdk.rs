//! The vendor's Python SDK (xarm-python-sdk 1.18.4, unmodified) drives `spinesweep emulate xarm`:
//! runs `tests/python/drive_virtual_xarm.py` on the built binary and asserts it exits 0. The script
//! checks that the arm moves under `set_servo_angle_j` and `vc_set_joint_velocity`, that
//! `get_servo_angle`, `get_joint_states` and the rich reports agree, that the arm refuses a servo
//! target more than 10 mm away (error 60) and one beyond a joint limit (error 23), that the arm's
//! own protections are set and read back by the SDK's setters and getters
//! (`set_reduced_max_tcp_speed`, `set_reduced_tcp_boundary`, `set_fence_mode`, `set_reduced_mode`,
//! `get_reduced_mode`, `get_reduced_states`, `set_collision_sensitivity` and, over the rich
//! report, `collision_sensitivity`) and a target beyond the boundary is refused (error 35), and
//! that `emergency_stop` stops it; once over the SDK's Unix sockets with every default, once over TCP.
//!
//! The Python with the SDK is `$SPINESWEEP_PYTHON`, or else `target/pyenv/bin/python` of the
//! workspace; `scripts/test` sets both up. Without it this test fails rather than skips.
use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the server crate lives inside the workspace")
        .to_path_buf()
}

fn python_with_sdk(root: &Path) -> PathBuf {
    let python = match std::env::var_os("SPINESWEEP_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => root.join("target/pyenv/bin/python"),
    };
    let ok = Command::new(&python)
        .args(["-c", "import xarm.wrapper"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    assert!(
        ok,
        "no Python with xarm-python-sdk at {} (from SPINESWEEP_PYTHON or target/pyenv): \
         run scripts/test, which installs it and runs the tests",
        python.display()
    );
    python
}

#[test]
fn vendor_sdk_drives_the_virtual_xarm() {
    let root = workspace_root();
    let python = python_with_sdk(&root);
    let script = root.join("tests/python/drive_virtual_xarm.py");
    // The SDK paces itself by wall-clock sleeps and reads the mode back from the arm; on a 2-core
    // machine saturated by other work one run has been seen to read the previous mode and fail
    // (passing on its own). One retry, with the first failure printed, keeps that from failing the
    // suite; two failures in a row fail it.
    let run = || {
        Command::new(&python)
            .arg(&script)
            .arg("--bin")
            .arg(env!("CARGO_BIN_EXE_spinesweep"))
            .arg("--urdf")
            .arg(root.join("config/robots/xarm6.urdf"))
            .output()
            .expect("run the SDK script")
    };
    let mut out = run();
    if !out.status.success() {
        eprintln!(
            "first run failed ({}), retrying once:\n{}{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        out = run();
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    print!("{stdout}");
    assert!(
        out.status.success(),
        "{} exited with {}:\n{stdout}{stderr}",
        script.display(),
        out.status
    );
    // The SDK prints its own banner lines on stdout; the script's figures are the last line.
    let last = stdout
        .lines()
        .rev()
        .find(|l| !l.trim().is_empty())
        .unwrap_or("");
    let figures: serde_json::Value = serde_json::from_str(last).expect("a JSON object last");
    for pass in ["uds", "tcp"] {
        let moved = figures[pass]["servo_moved_rad"].as_f64().expect("figure");
        assert!((moved - 0.1).abs() < 0.01, "{pass}: moved {moved}");
        assert_eq!(figures[pass]["boundary_error"], 35, "{pass}: {figures}");
    }
}
