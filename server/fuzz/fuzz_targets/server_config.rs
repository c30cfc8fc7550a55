//! Random bytes as the configuration file of `spinesweep serve` (seeded with
//! `config/default.toml`): what the server reads from it at start (`[server]`, `[controller]`,
//! `[sim]`, `[reconstruction]`, `[probe_calibration]`) is a value or a clean error, never a panic.
//! A `[server]` table that loads round-trips: written back and loaded again, it is the same.
#![no_main]
use libfuzzer_sys::fuzz_target;
use spinesweep_server::config::ServerConfig;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let base = Path::new("/etc/spinesweep");
    if let Ok(cfg) = ServerConfig::from_config_file_str(text, base) {
        // Every relative path is now under `base`, so loading again changes nothing.
        let mut doc = toml::Table::new();
        doc.insert(
            "server".into(),
            toml::Value::try_from(&cfg).expect("a loaded [server] serialises"),
        );
        let again = toml::to_string(&doc).expect("text");
        let cfg2 = ServerConfig::from_config_file_str(&again, base)
            .expect("a serialised [server] loads again");
        assert_eq!(cfg2, cfg);
        let _ = cfg.control_period_s();
        for bmi in [-1.0, 0.0, 18.5, 22.0, 60.0, f64::NAN, f64::INFINITY] {
            let f = cfg.force_policy.force_for_bmi(bmi);
            assert!(
                f >= cfg.force_policy.min_n && f <= cfg.force_policy.max_n,
                "BMI {bmi}: {f} N outside the clamp"
            );
        }
    }
    let _ = spinesweep_server::robot::service::control_config(text);
    let _ = spinesweep_server::results::recon_settings(text);
});
