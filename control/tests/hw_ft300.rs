//! The FT300 driver against the virtual FT300 over real pseudo-terminals: a pty pair the emulator
//! makes, and a `socat` pair (socat is installed by scripts/test; without it that test fails).
//! Identification, the 100 Hz stream, host zeroing, the stop sequence, and injected faults (bit
//! flips, dropped bytes, bias drift, saturation, a sensor that goes silent). Every loop is bounded
//! in count and wall time.
#![cfg(feature = "emulators")]
use control::hardware::{CycleStatus, ForceSensor, WrenchSample};
use control::hw::ft300_driver::{Ft300Config, Ft300Driver};
use control::hw::ft300_emulator::{
    ConstantWrench, Ft300Emulator, Ft300EmulatorConfig, Ft300Faults,
};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

const WRENCH: [f64; 6] = [1.0, -2.0, -15.0, 0.01, -0.02, 0.003];

/// The tests of this file run one at a time: each runs device threads against wall-clock
/// bounds (tens of milliseconds) that several at once on a 2-core machine would blur.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("spinesweep-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

fn emulator(path: &Path, faults: Ft300Faults) -> Ft300Emulator {
    let cfg = Ft300EmulatorConfig {
        pty: path.to_path_buf(),
        faults,
        ..Ft300EmulatorConfig::default()
    };
    Ft300Emulator::start(cfg, Box::new(ConstantWrench::new(WRENCH, 0.0, 0.0, 1))).expect("emulator")
}

/// A driver with a lenient freshness bound (200 ms), for the tests of everything but that bound:
/// a machine loaded by other work can hold a thread off the CPU for tens of milliseconds.
fn driver(path: &Path) -> Ft300Driver {
    Ft300Driver::new(Ft300Config {
        serial_port: path.to_path_buf(),
        stale_s: 0.2,
        ..Ft300Config::default()
    })
    .expect("driver")
}

/// Reads at 250 Hz for `secs`; returns every status and the samples of the `Ok` ones.
fn sample_for(drv: &mut Ft300Driver, secs: f64) -> (Vec<CycleStatus>, Vec<WrenchSample>) {
    let mut statuses = Vec::new();
    let mut samples = Vec::new();
    let mut s = WrenchSample::default();
    let t0 = Instant::now();
    let ticks = (secs / 0.004) as usize;
    for k in 0..ticks {
        let st = drv.read(k as f64 * 0.004, &mut s);
        if st == CycleStatus::Ok {
            samples.push(s);
        }
        statuses.push(st);
        let next = t0 + Duration::from_secs_f64((k + 1) as f64 * 0.004);
        if let Some(d) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
    }
    (statuses, samples)
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn identifies_streams_zeroes_and_stops_on_a_pty_pair() {
    let _serial = one_at_a_time();
    let dir = temp_dir("ft300-pty");
    let path = dir.join("ft300");
    let emu = emulator(&path, Ft300Faults::default());
    let mut drv = driver(&path);
    drv.configure().expect("configure");
    assert_eq!(drv.firmware(), "FTS-3.0.2");
    assert_eq!(drv.serial_number(), "FTS-1234");
    assert!(emu.counters().streaming.load(Ordering::Acquire));

    let (statuses, samples) = sample_for(&mut drv, 1.0);
    assert!(
        statuses
            .iter()
            .all(|s| matches!(s, CycleStatus::Ok | CycleStatus::Stale)),
        "{statuses:?}"
    );
    // 100 Hz for 1 s, read at 250 Hz.
    assert!(
        (85..=110).contains(&samples.len()),
        "{} samples in 1 s",
        samples.len()
    );
    for s in &samples {
        for (i, w) in WRENCH.iter().enumerate() {
            assert!(close(s.wrench[i], *w, 1e-9), "axis {i}: {}", s.wrench[i]);
        }
    }
    assert!(samples.windows(2).all(|w| w[1].seq > w[0].seq));

    let offset = drv.zero(20).expect("zero");
    assert!(offset.iter().zip(WRENCH).all(|(o, w)| close(*o, w, 1e-9)));
    let (_, samples) = sample_for(&mut drv, 0.1);
    assert!(samples.iter().all(|s| s.wrench.norm() < 1e-9));

    // The stop sequence: the sensor stops streaming and answers Modbus again.
    drv.deactivate().expect("deactivate");
    assert!(!emu.counters().streaming.load(Ordering::Acquire));
    assert!(emu.counters().stops.load(Ordering::Relaxed) >= 1);
    let frames = emu.counters().frames.load(Ordering::Relaxed);
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(
        emu.counters().frames.load(Ordering::Relaxed),
        frames,
        "the line is quiet"
    );
    drv.configure().expect("configure again after the stop");
    drop(drv);
    emu.shutdown();
    assert!(!path.exists(), "the link is removed");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bit_flips_and_dropped_bytes_never_reach_the_loop() {
    let _serial = one_at_a_time();
    let dir = temp_dir("ft300-noise");
    let path = dir.join("ft300");
    let emu = emulator(
        &path,
        Ft300Faults {
            bit_flip_per_byte: 0.003,
            drop_per_byte: 0.003,
            ..Ft300Faults::default()
        },
    );
    let mut drv = driver(&path);
    drv.configure().expect("configure");
    let (_, samples) = sample_for(&mut drv, 2.0);
    let stats = drv.stream_stats();
    // About 9 % of frames are damaged (16 bytes × 0.6 %); every frame that got through is exact.
    // (Counted at the driver: a loaded machine may make the reading loop miss some.)
    assert!(stats.frames > 150, "{stats:?}");
    assert!(samples.len() > 50, "{} samples, {stats:?}", samples.len());
    for s in &samples {
        for (i, w) in WRENCH.iter().enumerate() {
            assert!(
                close(s.wrench[i], *w, 1e-9),
                "a damaged frame got through: {s:?}"
            );
        }
    }
    assert!(
        stats.crc_errors + stats.skipped > 0,
        "faults were injected: {stats:?}"
    );
    drop(drv);
    emu.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn saturation_is_invalid_data_and_bias_drift_shows() {
    let _serial = one_at_a_time();
    let dir = temp_dir("ft300-sat");
    let path = dir.join("ft300");
    let emu = emulator(
        &path,
        Ft300Faults {
            saturate_above_n: Some(10.0),
            ..Ft300Faults::default()
        },
    );
    let mut drv = driver(&path);
    drv.configure().expect("configure");
    let (statuses, _) = sample_for(&mut drv, 0.2);
    assert!(statuses.contains(&CycleStatus::InvalidData), "{statuses:?}");
    assert!(!statuses.contains(&CycleStatus::Ok));
    drop(drv);
    emu.shutdown();

    let emu = emulator(
        &path,
        Ft300Faults {
            bias_drift_n_per_s: 2.0,
            ..Ft300Faults::default()
        },
    );
    let mut drv = driver(&path);
    drv.configure().expect("configure");
    let (_, a) = sample_for(&mut drv, 0.1);
    std::thread::sleep(Duration::from_millis(500));
    let (_, b) = sample_for(&mut drv, 0.1);
    let (fa, fb) = (
        a.last().expect("samples").wrench[0],
        b.last().expect("samples").wrench[0],
    );
    assert!(close(fb - fa, 2.0 * 0.6, 0.3), "drift {fa} -> {fb}");
    drop(drv);
    emu.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_silent_sensor_is_a_fault_within_30_ms() {
    let _serial = one_at_a_time();
    let dir = temp_dir("ft300-silent");
    let path = dir.join("ft300");
    let emu = emulator(&path, Ft300Faults::default());
    // The default bound: 30 ms.
    let mut drv = Ft300Driver::new(Ft300Config {
        serial_port: path.clone(),
        ..Ft300Config::default()
    })
    .expect("driver");
    drv.configure().expect("configure");
    // Stop the sensor right after a fresh sample.
    let mut s = WrenchSample::default();
    let t_wait = Instant::now();
    while drv.read(0.0, &mut s) != CycleStatus::Ok {
        assert!(t_wait.elapsed() < Duration::from_secs(2), "no fresh sample");
        std::thread::sleep(Duration::from_millis(1));
    }
    let t0 = Instant::now();
    emu.shutdown();
    let stopped = t0.elapsed();
    let mut fault = None;
    while t0.elapsed() < Duration::from_secs(1) {
        if drv.read(0.0, &mut s) == CycleStatus::Disconnected {
            fault = Some(t0.elapsed());
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let fault = fault.expect("a fault");
    // Last frame at most 10 ms before the stop, 30 ms of grace, and slack for the scheduling of
    // this polling thread on a busy machine.
    assert!(
        fault.as_secs_f64() < stopped.as_secs_f64() + 0.030 + 0.050,
        "fault after {fault:?} (emulator stopped after {stopped:?})"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

struct Socat(Child);

impl Drop for Socat {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn works_over_a_socat_pair() {
    let _serial = one_at_a_time();
    let dir = temp_dir("ft300-socat");
    let (a, b) = (dir.join("a"), dir.join("b"));
    let child = Command::new("socat")
        .arg("-d")
        .arg("-d")
        .arg(format!("pty,raw,echo=0,link={}", a.display()))
        .arg(format!("pty,raw,echo=0,link={}", b.display()))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("socat (installed by scripts/test)");
    let _socat = Socat(child);
    let t0 = Instant::now();
    while !(a.exists() && b.exists()) {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "socat made no pty pair"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    let emu = emulator(&a, Ft300Faults::default());
    let mut drv = driver(&b);
    drv.configure().expect("configure over socat");
    let (_, samples) = sample_for(&mut drv, 0.5);
    assert!(samples.len() > 35, "{} samples", samples.len());
    assert!(close(samples[0].wrench[2], WRENCH[2], 1e-9));
    drv.deactivate().expect("stop");
    assert!(!emu.counters().streaming.load(Ordering::Acquire));
    drop(drv);
    emu.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
}
