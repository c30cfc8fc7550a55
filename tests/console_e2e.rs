//! The operator console end to end in headless Chromium: runs `node web/tests/e2e.mjs` (playwright-core
//! driving Debian's /usr/bin/chromium) against `spinesweep serve` with the simulator at max speed,
//! and fails if it fails. With issue 23's console items (web/tests/clinic.mjs): the length field, the
//! checklist's patient position, the audit table's width, the PACS panel and its resend, the signed
//! report and its print CSS, the accounts page, and the follow-up over two visits (the server
//! restarted on the same data directory with another back). It installs the console's npm dev dependencies from web/package-lock.json
//! when web/node_modules lacks them. Screenshots and the server's log land in target/console-e2e/.
//!
//! Needs node, npm and chromium (`scripts/test` installs chromium). Set SPINESWEEP_SKIP_CONSOLE_E2E=1
//! to skip it on a machine without a browser; it is never skipped silently.
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace root")
        .to_path_buf()
}

fn have(cmd: &str, arg: &str) -> bool {
    Command::new(cmd)
        .arg(arg)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false)
}

/// Runs `cmd`, killing it after `limit`; returns whether it succeeded.
fn run_with_limit(mut cmd: Command, limit: Duration) -> bool {
    let mut child = cmd.spawn().expect("spawning");
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().expect("waiting") {
            return status.success();
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            eprintln!("console_e2e: killed after {limit:?}");
            return false;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn the_console_logs_in_registers_a_patient_runs_and_aborts_a_scan() {
    if std::env::var_os("SPINESWEEP_SKIP_CONSOLE_E2E").is_some() {
        eprintln!("console_e2e: skipped (SPINESWEEP_SKIP_CONSOLE_E2E is set)");
        return;
    }
    let root = repo();
    let web = root.join("web");
    let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    assert!(
        Path::new(&chromium).exists(),
        "no Chromium at {chromium}: install Debian's chromium (scripts/test does it as root) or set CHROMIUM"
    );
    assert!(
        have("node", "--version"),
        "node is needed to drive the browser"
    );
    if !web
        .join("node_modules/playwright-core/package.json")
        .exists()
    {
        assert!(
            have("npm", "--version"),
            "npm is needed to install playwright-core"
        );
        let ok = Command::new("npm")
            .args(["ci", "--no-audit", "--no-fund"])
            .current_dir(&web)
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        assert!(ok, "npm ci in web/ failed");
    }
    let out = root.join("target/console-e2e");
    let attempt = |n: u32| {
        let mut cmd = Command::new("node");
        cmd.arg(web.join("tests/e2e.mjs"))
            .current_dir(&root)
            .env("SPINESWEEP_BIN", env!("CARGO_BIN_EXE_spinesweep"))
            .env("SPINESWEEP_E2E_OUT", &out)
            .env("CHROMIUM", &chromium);
        eprintln!("console_e2e: attempt {n}");
        run_with_limit(cmd, Duration::from_secs(600))
    };
    // One retry: a saturated 2-core machine (a release build beside it) can hold the browser off the
    // CPU long enough for a wait to time out. The first failure is printed above either way.
    let ok = attempt(1) || attempt(2);
    assert!(
        ok,
        "the console's end-to-end test failed (screenshots and server.log in {})",
        out.display()
    );
}
