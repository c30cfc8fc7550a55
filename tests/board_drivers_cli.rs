//! Backend by configuration alone, across processes: `spinesweep emulate xarm --board
//! --command-port P --report-port R --ft300-pty DIR/ft300` serves a virtual arm (loopback TCP) and a
//! virtual FT300 (a pty) around one simulated plant; `spinesweep sim board --config FILE` with a `[hardware]` table
//! pointing at them runs the paper's experiment through the real drivers on the wall clock. There is
//! no ground truth across processes, so true force is null; the pose figures and the measured force
//! are checked. Bad combinations (drivers at `--speed max`, or torque on an xArm) exit 2. The same
//! run goes over the vendor SDK's Unix sockets too (`arm_address = "unix:DIR"`).
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace")
        .to_path_buf()
}

/// The two runs take turns: each is an emulator and a wall-clock loop, on two shared cores.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

struct Emulator(Child);

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A loopback port free right now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn config(dir: &Path, command: u16, report: u16) -> PathBuf {
    // Freshness bounds relaxed as in control/tests/hw_loop.rs: three processes on two shared cores.
    let text = format!(
        "[hardware]\narm = \"xarm\"\narm_address = \"127.0.0.1:{command}\"\nforce_sensor = \"ft300\"\nserial_port = \"{d}/ft300\"\n[hardware.xarm]\nreport_port = {report}\nstale_periods = 10.0\n[hardware.ft300]\nstale_s = 0.2\n",
        d = dir.display()
    );
    let path = dir.join("hardware.toml");
    std::fs::write(&path, text).expect("write config");
    path
}

#[test]
fn sim_board_runs_through_the_drivers_by_configuration() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let bin = env!("CARGO_BIN_EXE_spinesweep");
    let root = root();
    let dir = std::env::temp_dir().join(format!("spinesweep-board-drivers-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let (command, report, rich) = (free_port(), free_port(), free_port());
    let cfg = config(&dir, command, report);

    // Bad combinations are refused before anything connects.
    for extra in [
        &["--actuation", "servo", "--speed", "max"][..],
        &["--actuation", "torque", "--speed", "realtime"][..],
    ] {
        let out = Command::new(bin)
            .current_dir(&root)
            .args(["sim", "board", "--json", "--config"])
            .arg(&cfg)
            .args(extra)
            .output()
            .expect("run");
        assert_eq!(out.status.code(), Some(2), "{extra:?}");
        assert!(out.stdout.is_empty());
        assert_eq!(String::from_utf8_lossy(&out.stderr).lines().count(), 1);
    }

    let emulator = Emulator(
        Command::new(bin)
            .current_dir(&root)
            .args(["emulate", "xarm", "--board", "--duration", "120"])
            .args(["--command-port", &command.to_string()])
            .args(["--report-port", &report.to_string()])
            .args(["--rich-port", &rich.to_string()])
            .arg("--ft300-pty")
            .arg(dir.join("ft300"))
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start the emulator"),
    );
    let t0 = Instant::now();
    while !(dir.join("ft300").exists()
        && std::net::TcpStream::connect(("127.0.0.1", report)).is_ok())
    {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the emulator did not come up"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = Command::new(bin)
        .current_dir(&root)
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
        .arg(&cfg)
        .output()
        .expect("run sim board");
    drop(emulator);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "sim board failed: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    eprintln!("through the drivers, across processes: {v}");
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
    let bin = env!("CARGO_BIN_EXE_spinesweep");
    let root = root();
    let dir = std::env::temp_dir().join(format!("spinesweep-board-uds-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    let cfg = dir.join("hardware.toml");
    std::fs::write(
        &cfg,
        format!(
            "[hardware]\narm = \"xarm\"\narm_address = \"unix:{d}\"\nforce_sensor = \"ft300\"\nserial_port = \"{d}/ft300\"\n[hardware.xarm]\nstale_periods = 10.0\n[hardware.ft300]\nstale_s = 0.2\n",
            d = dir.display()
        ),
    )
    .expect("config");
    let emulator = Emulator(
        Command::new(bin)
            .current_dir(&root)
            .args([
                "emulate",
                "xarm",
                "--board",
                "--duration",
                "120",
                "--no-tcp",
            ])
            .arg("--uds-dir")
            .arg(&dir)
            .arg("--ft300-pty")
            .arg(dir.join("ft300"))
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start the emulator"),
    );
    let t0 = Instant::now();
    while !(dir.join("ft300").exists() && dir.join("xarmcontroller_uds_30003").exists()) {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the emulator did not come up"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let out = Command::new(bin)
        .current_dir(&root)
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
        .arg(&cfg)
        .output()
        .expect("run sim board");
    drop(emulator);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "sim board failed: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    eprintln!("through the drivers over Unix sockets: {v}");
    assert_eq!(v["backend"], "drivers");
    assert_eq!(v["completed"], true, "{v}");
    assert_eq!(v["faults"].as_array().map(Vec::len), Some(0), "{v}");
    let fm = v["force_measured"]["rms_n"].as_f64().expect("measured rms");
    assert!(fm < 1.5, "measured force rms {fm} N");
    assert!(
        v["position"]["rms_mm"].as_f64().expect("position") <= 1.0,
        "{v}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
