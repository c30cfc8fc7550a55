//! Schemathesis (property-based tests generated from the OpenAPI description) against a running
//! `spinesweep serve` on the real control thread at `--speed max`: requests built from
//! `/api/openapi.json`, valid and invalid, on every operation, with authentication, for a bounded
//! time; the check is `not_a_server_error` (no 5xx), and afterwards the server process is still
//! alive and healthy. Two runs: with a read-only API key (what a tablet has), and with the admin's
//! session (everything, starting and aborting scans included; only logging out is left out, so
//! that the session lasts the run).
//!
//! Bounded: at most `SCHEMATHESIS_EXAMPLES` cases per operation and `SCHEMATHESIS_SECONDS` per run
//! (schemathesis' own `--max-time`), each run killed if it outlives that by a minute. The seed is
//! fixed (`SPINESWEEP_SCHEMATHESIS_SEED` overrides it) so that a failure repeats.
//!
//! The Python with schemathesis is `$SPINESWEEP_PYTHON`, or else `target/pyenv/bin/python`;
//! `scripts/test` sets both up. Without it this test fails rather than skips.
use serde_json::json;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[path = "support/server.rs"]
mod support;
use support::*;

const SCHEMATHESIS_EXAMPLES: u32 = 30;
const SCHEMATHESIS_SECONDS: u64 = 40;

fn python_with_schemathesis() -> PathBuf {
    let python = match std::env::var_os("SPINESWEEP_PYTHON") {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => PathBuf::from(ROOT).join("target/pyenv/bin/python"),
    };
    let ok = Command::new(&python)
        .args(["-c", "import schemathesis.cli"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    assert!(
        ok,
        "no Python with schemathesis at {} (from SPINESWEEP_PYTHON or target/pyenv): \
         run scripts/test, which installs it and runs the tests",
        python.display()
    );
    python
}

/// Runs schemathesis against the server with one authentication header; returns whether it passed
/// and its output.
fn schemathesis(
    python: &Path,
    addr: &str,
    header: &str,
    extra: &[&str],
    out: &Path,
) -> (bool, String) {
    let seed = std::env::var("SPINESWEEP_SCHEMATHESIS_SEED").unwrap_or_else(|_| "1".into());
    let mut child = Command::new(python)
        .args(["-m", "schemathesis.cli", "run"])
        .arg(format!("http://{addr}/api/openapi.json"))
        .args(["--url", &format!("http://{addr}")])
        .args(["--checks", "not_a_server_error"])
        .args(["--max-examples", &SCHEMATHESIS_EXAMPLES.to_string()])
        .args(["--max-time", &SCHEMATHESIS_SECONDS.to_string()])
        .args(["--seed", &seed])
        // One worker: with two, hypothesis's lambda-source LRU cache (not thread-safe) raced
        // between the worker threads once in CI (a KeyError inside hypothesis, reported by
        // schemathesis as a runtime error, with every generated case passing).
        .args(["--workers", "1"])
        .args(["--request-timeout", "20"])
        .args([
            "--continue-on-failure",
            "--no-color",
            "--output-truncate",
            "false",
        ])
        .args(["--header", header])
        .args(extra)
        .env("SCHEMATHESIS_HOOKS", "")
        .current_dir(out)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run schemathesis");
    let mut stdout = child.stdout.take().expect("stdout");
    let mut stderr = child.stderr.take().expect("stderr");
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stdout.read_to_string(&mut s);
        let mut e = String::new();
        let _ = stderr.read_to_string(&mut e);
        s + &e
    });
    let deadline = Instant::now() + Duration::from_secs(SCHEMATHESIS_SECONDS + 60);
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break Some(s);
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let text = reader.join().expect("output");
    match status {
        Some(s) => (s.success(), text),
        None => (false, format!("{text}\n(killed: over its time bound)")),
    }
}

/// `N` of the summary's "Test cases: N generated, M passed" (0 if absent).
fn generated_cases(text: &str) -> u64 {
    text.lines()
        .filter_map(|l| l.trim().split_once(" generated"))
        .filter_map(|(n, _)| n.trim().parse().ok())
        .next_back()
        .unwrap_or(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn schemathesis_finds_no_server_error_and_the_server_survives() {
    let python = python_with_schemathesis();
    let dir = tempdir("schemathesis");
    let config = write_config(&dir, "max");
    let mut server = start(&config);
    let addr = server.addr.clone();
    let cookie = setup_admin(&server).await;
    let (s, key) = json_call(
        &addr,
        "POST",
        "/api/v1/api-keys",
        Some(&cookie),
        Some(json!({"name": "schemathesis"})),
    )
    .await;
    assert_eq!(s, 201, "{key}");
    let key = key["key"].as_str().expect("the key").to_string();
    // Something for the generated ids to find: patient 1 and its scan 1 (not started).
    let scan = new_scan(&addr, &cookie, 20.0).await;
    assert_eq!(scan, 1);

    let runs: [(&str, String, Vec<&str>); 2] = [
        ("API key", format!("Authorization: Bearer {key}"), vec![]),
        (
            "admin session",
            format!("Cookie: {cookie}"),
            // Each of these ends the admin's own session, and the rest of the run with it.
            vec![
                "--exclude-operation-id",
                "logout",
                "--exclude-operation-id",
                "revoke_sessions",
                "--exclude-operation-id",
                "set_password",
            ],
        ),
    ];
    let mut failed = Vec::new();
    for (label, header, extra) in &runs {
        let t0 = Instant::now();
        let (ok, text) = schemathesis(&python, &addr, header, extra, &dir);
        eprintln!(
            "--- schemathesis with the {label} ({:.0} s) ---\n{text}",
            t0.elapsed().as_secs_f64()
        );
        // It really ran: "Test cases: N generated, ..." with N in the hundreds at least.
        let generated = generated_cases(&text);
        assert!(
            generated >= 200,
            "schemathesis with the {label} generated {generated} test cases:\n{text}"
        );
        if !ok {
            failed.push(*label);
        }
        let alive = server.child.try_wait().expect("wait").is_none();
        assert!(
            alive,
            "the server died during schemathesis with the {label}"
        );
    }
    let (s, _, body) = http(&addr, "GET", "/healthz", None, None).await;
    assert_eq!(s, 200, "{}", String::from_utf8_lossy(&body));
    let (s, me) = json_call(&addr, "GET", "/api/v1/session", Some(&cookie), None).await;
    assert_eq!(s, 200, "the admin's session still works: {me}");
    assert!(
        failed.is_empty(),
        "schemathesis failed with: {failed:?} (output above)"
    );
}
