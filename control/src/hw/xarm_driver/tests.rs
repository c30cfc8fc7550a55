use super::io::Pacer;
use super::*;

#[test]
fn firmware_versions_as_the_arm_writes_them() {
    assert_eq!(
        parse_firmware_version("6,6,XI1300,AC1300,v2.3.0"),
        Some((2, 3, 0))
    );
    assert_eq!(parse_firmware_version("v1.8.6"), Some((1, 8, 6)));
    assert_eq!(parse_firmware_version("xarm 1.10.0-beta"), Some((1, 10, 0)));
    assert_eq!(parse_firmware_version("garbage"), None);
}

#[test]
fn snapshot_survives_the_slot() {
    let s = Snapshot {
        recv_s: 1.5,
        state: 2,
        mode: 1,
        q: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.0],
        qd: [1.0; MAX_JOINTS],
        tau: [-2.0; MAX_JOINTS],
    };
    let slot = SeqSlot::<SNAPSHOT_WORDS>::new();
    slot.write(&s);
    assert_eq!(slot.try_read::<Snapshot>().map(|x| x.0), Some(s));
}

/// Targets written every period with jitter go at once; a loop that writes faster than the
/// arm's rate is held to it on average.
#[test]
fn pacer_never_delays_a_target_on_time_and_caps_the_rate() {
    let p = Duration::from_millis(4);
    let t0 = Instant::now();
    let mut pacer = Pacer::new(0.004, t0);
    // Writes at k·4 ms ± 0.4 ms (alternating late and early): none waits.
    for k in 0..1000u32 {
        let jitter = if k % 2 == 0 { 400 } else { 0 };
        let now = t0 + p * k + Duration::from_micros(jitter);
        assert_eq!(pacer.wait(now), None, "write {k}");
        pacer.sent(now);
    }
    // Writes every millisecond: sends are spaced so that the mean rate is 250 Hz.
    let mut pacer = Pacer::new(0.004, t0);
    let mut now = t0;
    let mut sends = 0u32;
    while now < t0 + Duration::from_secs(1) {
        if let Some(w) = pacer.wait(now) {
            now += w;
        }
        pacer.sent(now);
        sends += 1;
        now += Duration::from_millis(1);
    }
    assert!((249..=252).contains(&sends), "{sends} sends in 1 s");
}

#[test]
fn config_checks() {
    assert!(XArmConfig::default().validate().is_ok());
    let c = XArmConfig {
        joints: 9,
        ..XArmConfig::default()
    };
    assert!(c.validate().is_err());
}
