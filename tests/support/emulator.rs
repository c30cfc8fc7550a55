//! What the across-processes driver tests share: `spinesweep emulate xarm --board|--phantom P --ft300-pty`
//! started as a child process (killed on drop) once its sockets and pty are up, and the
//! `[hardware]` configuration pointing the drivers at it over loopback TCP or Unix sockets.
#![allow(dead_code)] // each test binary uses its own part
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("workspace")
        .to_path_buf()
}

/// A fresh scratch directory for one test.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("spinesweep-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("dir");
    dir
}

/// A loopback port free right now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

/// Where the drivers find the emulator.
pub enum Transport {
    /// Loopback TCP on these command, report and rich-report ports.
    Tcp {
        command: u16,
        report: u16,
        rich: u16,
    },
    /// The vendor SDK's Unix sockets in the test's directory (no TCP).
    Unix,
}

impl Transport {
    pub fn tcp() -> Self {
        Transport::Tcp {
            command: free_port(),
            report: free_port(),
            rich: free_port(),
        }
    }
}

/// The emulated probe's calibration table (the simulated probe's own geometry): a scan on the
/// drivers refuses to start without one.
pub fn probe_calibration_table() -> String {
    let c = control::recon::ProbeCalibration::default();
    format!(
        "[probe_calibration]\n{}",
        toml::to_string(&c).expect("calibration as TOML")
    )
}

/// Writes `dir/hardware.toml`: the xArm and FT300 drivers at the emulator, and the probe's
/// calibration. Freshness bounds relaxed
/// as in control/tests/hw_loop.rs: three processes on two shared cores.
pub fn config(dir: &Path, transport: &Transport) -> PathBuf {
    let d = dir.display();
    let (address, report) = match transport {
        Transport::Tcp {
            command, report, ..
        } => (
            format!("127.0.0.1:{command}"),
            format!("report_port = {report}\n"),
        ),
        Transport::Unix => (format!("unix:{d}"), String::new()),
    };
    let text = format!(
        "[hardware]\narm = \"xarm\"\narm_address = \"{address}\"\nforce_sensor = \"ft300\"\nserial_port = \"{d}/ft300\"\n[hardware.xarm]\n{report}stale_periods = 10.0\n[hardware.ft300]\nstale_s = 0.2\n{}",
        probe_calibration_table()
    );
    let path = dir.join("hardware.toml");
    std::fs::write(&path, text).expect("write config");
    path
}

pub struct Emulator(Child);

impl Emulator {
    /// Starts the board emulator (`duration_s` of life) and waits until its report channel and
    /// its FT300 pty are there.
    pub fn start(dir: &Path, transport: &Transport, duration_s: u32) -> Self {
        Self::start_facing(dir, transport, duration_s, &["--board"])
    }

    /// As [`Emulator::start`], with the probe facing `scene` (`--board`, or `--phantom PATH`).
    pub fn start_facing(
        dir: &Path,
        transport: &Transport,
        duration_s: u32,
        scene: &[&str],
    ) -> Self {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_spinesweep"));
        cmd.current_dir(root())
            .args(["emulate", "xarm"])
            .args(scene)
            .arg("--duration")
            .arg(duration_s.to_string());
        match transport {
            Transport::Tcp {
                command,
                report,
                rich,
            } => {
                cmd.args(["--command-port", &command.to_string()])
                    .args(["--report-port", &report.to_string()])
                    .args(["--rich-port", &rich.to_string()]);
            }
            Transport::Unix => {
                cmd.arg("--no-tcp").arg("--uds-dir").arg(dir);
            }
        }
        let child = cmd
            .arg("--ft300-pty")
            .arg(dir.join("ft300"))
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start the emulator");
        let emulator = Emulator(child);
        let reports_up = || match transport {
            Transport::Tcp { report, .. } => {
                std::net::TcpStream::connect(("127.0.0.1", *report)).is_ok()
            }
            Transport::Unix => dir.join("xarmcontroller_uds_30003").exists(),
        };
        let t0 = Instant::now();
        while !(dir.join("ft300").exists() && reports_up()) {
            assert!(
                t0.elapsed() < Duration::from_secs(20),
                "the emulator did not come up"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        emulator
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
