//! Random bytes as a configuration file (`config/default.toml` and its tables, seeded with the
//! shipped file): every loader of the control crate (`[controller]`, `[sim]`, `[hardware]`,
//! `[reconstruction]` + `[probe_calibration]`) returns its table or a clean error, never a panic.
//! A table that loads and validates serialises and loads again to the same value.
#![no_main]
use control::controller::ControllerConfig;
use control::hw::config::HardwareConfig;
use control::recon::ReconFile;
use control::sim::SimConfig;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(c) = ControllerConfig::from_config_file_str(text) {
        let t = toml::to_string(&c).expect("a loaded [controller] serialises");
        let mut doc = toml::Table::new();
        doc.insert(
            "controller".into(),
            toml::Value::try_from(&c).expect("a loaded [controller] is a TOML value"),
        );
        let file = toml::to_string(&doc).expect("a file");
        let again = ControllerConfig::from_config_file_str(&file)
            .expect("a serialised [controller] loads again");
        assert_eq!(toml::to_string(&again).expect("serialises"), t);
    }
    if let Ok(table) = text.parse::<toml::Table>() {
        if let Some(v) = table.get("sim") {
            if let Ok(t) = toml::to_string(v) {
                if let Ok(c) = SimConfig::from_toml_str(&t) {
                    let t = toml::to_string(&c).expect("a loaded [sim] serialises");
                    let again = SimConfig::from_toml_str(&t).expect("a serialised [sim] loads");
                    assert_eq!(again, c);
                }
            }
        }
    }
    if let Ok(h) = HardwareConfig::from_config_file_str(text) {
        let _ = h.is_simulated();
    }
    if let Ok(r) = ReconFile::from_toml_str(text) {
        r.reconstruction.validate().expect("loaded means valid");
        r.probe_calibration.validate().expect("loaded means valid");
    }
});
