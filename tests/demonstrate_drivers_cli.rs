//! A demonstration through the real drivers, by configuration alone: `spinesweep emulate xarm --board
//! --ft300-pty` serves a virtual arm and FT300 around one simulated plant, and `spinesweep
//! demonstrate --config FILE --duration-s 2` switches the arm to manual mode (xArm mode 2) over the
//! wire protocol and records. Nobody moves the virtual arm, so the record must show it still, with
//! the zeroed sensor near zero; the file must be one `learn` reads.
#[path = "support/emulator.rs"]
mod emulator;

use emulator::{config, root, scratch, Emulator, Transport};
use std::process::Command;

#[test]
fn a_demonstration_is_recorded_through_the_drivers() {
    let bin = env!("CARGO_BIN_EXE_spinesweep");
    let root = root();
    let dir = scratch("demo-drivers");
    let transport = Transport::tcp();
    let cfg = config(&dir, &transport);
    let emulator = Emulator::start(&dir, &transport, 60);
    // Without --duration-s on hardware: a usage error.
    let out = Command::new(bin)
        .current_dir(&root)
        .args(["demonstrate", "--json", "--out"])
        .arg(dir.join("demos"))
        .arg("--config")
        .arg(&cfg)
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(2));
    let out = Command::new(bin)
        .current_dir(&root)
        .args(["demonstrate", "--json", "--duration-s", "2", "--out"])
        .arg(dir.join("demos"))
        .arg("--config")
        .arg(&cfg)
        .output()
        .expect("run demonstrate");
    drop(emulator);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "demonstrate failed: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON object");
    eprintln!("demonstration through the drivers: {v}");
    assert_eq!(v["backend"], "drivers");
    let n = v["samples"][0].as_u64().expect("samples");
    assert!((30..=42).contains(&n), "{n} samples in 2 s at 0.05 s");
    let text = std::fs::read_to_string(dir.join("demos/demo_01.csv")).expect("the CSV");
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t,x,y,z,rx,ry,rz,fx,fy,fz"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|x| x.parse().expect("a number")).collect())
        .collect();
    assert_eq!(rows.len() as u64, n);
    let first = rows[0].clone();
    for r in &rows {
        let moved =
            ((r[1] - first[1]).powi(2) + (r[2] - first[2]).powi(2) + (r[3] - first[3]).powi(2))
                .sqrt();
        assert!(
            moved < 0.002,
            "the untouched arm moved {moved} m in manual mode"
        );
        let f = (r[7].powi(2) + r[8].powi(2) + r[9].powi(2)).sqrt();
        assert!(f < 1.5, "zeroed sensor reads {f} N in the air");
    }
    // The board's start pose (probe 5 mm off the board at x = 0.45 m): the pose is the arm's.
    assert!((first[1] - 0.445).abs() < 0.01, "x {}", first[1]);
    let _ = std::fs::remove_dir_all(&dir);
}
