//! The `[server]` table of a configuration file: where the server listens, where it keeps its
//! records, and the BMI → force setpoint policy (`[server.force_policy]`).
//!
//! Like the other tables it is strict: an unknown field is refused, naming it. Other tables of the
//! same file (`[controller]`, `[sim]`, `[hardware]`, ...) are left to their owners, but a top-level
//! table nobody owns ([`KNOWN_TABLES`]) is refused, naming it: a misspelt or misplaced `[pacs]`
//! would otherwise be ignored without a word. Relative paths are taken from the directory of the
//! configuration file.
use control::hardware::Actuation;
use control::rt::Speed;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The BMI → force policy and the range every setpoint is held to are control's, shared with the
/// command line and the service.
pub use control::guidance::{ForcePolicy, FORCE_SETPOINT_N};

/// The top-level tables a configuration file may have, each read by its owner: `[controller]`
/// (control), `[sim]`, `[hardware]`, `[server]` (here), `[reconstruction]` and
/// `[probe_calibration]` (results), `[learning]` (profiles), `[pacs]` (the PACS queue) and
/// `[ultrasound]` (the simulated probe), `[tool]` (the compliant probe holder: plant and controller).
pub const KNOWN_TABLES: [&str; 10] = [
    "controller",
    "sim",
    "hardware",
    "tool",
    "server",
    "reconstruction",
    "probe_calibration",
    "learning",
    "pacs",
    "ultrasound",
];

/// How the patient lies for a scan, as the console's checklist tells the operator.
pub const PATIENT_POSITIONS: [&str; 2] = ["standing", "prone"];

/// The `[server]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// `host:port` to listen on.
    pub bind: String,
    /// Directory of the database, the full-rate telemetry and the frames.
    pub data_dir: PathBuf,
    /// SQLite database file (relative: inside `data_dir`).
    pub database: PathBuf,
    /// Static files served at `/` (the operator console).
    pub web_dir: PathBuf,
    /// How long a login session lasts, hours.
    pub session_hours: f64,
    /// The phantom the embedded simulator scans.
    pub phantom: PathBuf,
    /// Robot description.
    pub urdf: PathBuf,
    /// `realtime` (wall clock) or `max` (simulated clock, as fast as possible; tests, benchmarks).
    pub speed: Speed,
    /// `servo` or `torque`.
    pub actuation: Actuation,
    /// SCHED_FIFO priority of the real-time thread (0: the default policy).
    pub rt_priority: u8,
    /// How long a command to the control thread may wait for its acknowledgement, ms.
    pub command_timeout_ms: u64,
    /// Telemetry rows kept in the database and sent on the live streams, per second.
    pub live_rate_hz: f64,
    /// Ultrasound frames sent on the live streams, per second.
    pub live_frames_per_s: f64,
    /// `human` or `json` (one object per line); `SPINESWEEP_LOG_FORMAT` overrides it.
    pub log_format: String,
    /// Serve `/metrics` without authentication (for a scraper on a closed internal network; the
    /// metrics hold no patient data). By default it needs a session or an API key.
    pub metrics_public: bool,
    /// A scan faults (and the probe backs off) when the operator's console has sent no heartbeat
    /// for this long, s; 0 turns the check off (only for test set-ups without a console). At
    /// `speed = "max"` (a simulated clock) it is never applied.
    pub heartbeat_timeout_s: f64,
    /// How the patient is placed before the robot: `standing` (the back vertical, as the shipped
    /// phantoms stand) or `prone`; the console's pre-scan checklist says it.
    pub patient_position: String,
    pub force_policy: ForcePolicy,
    /// HTTPS instead of HTTP (`[server.tls]`): session cookies then carry `Secure` and responses
    /// `Strict-Transport-Security`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tls: Option<TlsFiles>,
}

/// `[server.tls]`: PEM files of the server's certificate chain and private key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsFiles {
    /// The certificate chain, leaf first (PEM).
    pub cert: PathBuf,
    /// The private key (PEM: PKCS#8, PKCS#1 or SEC1).
    pub key: PathBuf,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            bind: "127.0.0.1:8080".into(),
            data_dir: PathBuf::from("../data"),
            database: PathBuf::from("spinesweep.db"),
            web_dir: PathBuf::from("../web"),
            session_hours: 12.0,
            phantom: PathBuf::from("phantoms/straight.toml"),
            urdf: PathBuf::from("robots/xarm6.urdf"),
            speed: Speed::Realtime,
            actuation: Actuation::Servo,
            rt_priority: 80,
            command_timeout_ms: 2000,
            live_rate_hz: 50.0,
            live_frames_per_s: 10.0,
            log_format: "human".into(),
            metrics_public: false,
            heartbeat_timeout_s: 2.0,
            patient_position: "standing".into(),
            force_policy: ForcePolicy::default(),
            tls: None,
        }
    }
}

/// Why a `[server]` table is not usable.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {reason}")]
    Read { path: String, reason: String },
    #[error("{0}")]
    Parse(String),
    #[error("server.{field}: {reason}")]
    Invalid { field: String, reason: String },
}

fn invalid(field: &str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field: field.into(),
        reason: reason.into(),
    }
}

/// Only the `[server]` table of a whole configuration file.
#[derive(Debug, Default, Deserialize)]
struct FileWithServer {
    #[serde(default)]
    server: Option<toml::Value>,
}

/// Refuses a top-level key of a whole configuration file that no part of spinesweep reads.
pub fn check_top_level_tables(text: &str) -> Result<(), ConfigError> {
    let doc: toml::Table =
        toml::from_str(text).map_err(|e| ConfigError::Parse(e.message().to_string()))?;
    match doc.keys().find(|k| !KNOWN_TABLES.contains(&k.as_str())) {
        Some(k) => Err(ConfigError::Parse(format!(
            "unknown table [{k}] (known: {})",
            KNOWN_TABLES.join(", ")
        ))),
        None => Ok(()),
    }
}

impl ServerConfig {
    /// Reads the `[server]` table of a whole configuration file (defaults when it has none) and
    /// makes its relative paths relative to `base_dir` (the file's directory).
    pub fn from_config_file_str(text: &str, base_dir: &Path) -> Result<Self, ConfigError> {
        check_top_level_tables(text)?;
        let file: FileWithServer =
            toml::from_str(text).map_err(|e| ConfigError::Parse(e.message().to_string()))?;
        let mut cfg = match file.server {
            Some(v) => {
                let t = toml::to_string(&v).map_err(|e| ConfigError::Parse(e.to_string()))?;
                toml::from_str::<Self>(&t)
                    .map_err(|e| ConfigError::Parse(format!("[server]: {}", e.message())))?
            }
            None => Self::default(),
        };
        cfg.validate()?;
        let tls_paths = cfg.tls.iter_mut().flat_map(|t| [&mut t.cert, &mut t.key]);
        for p in [
            &mut cfg.data_dir,
            &mut cfg.web_dir,
            &mut cfg.phantom,
            &mut cfg.urdf,
        ]
        .into_iter()
        .chain(tls_paths)
        {
            if p.is_relative() {
                *p = base_dir.join(&*p);
            }
        }
        if cfg.database.is_relative() {
            cfg.database = cfg.data_dir.join(&cfg.database);
        }
        Ok(cfg)
    }

    /// Reads a configuration file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        let base = path.parent().unwrap_or(Path::new("."));
        Self::from_config_file_str(&text, base).map_err(|e| ConfigError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })
    }

    /// The control loop's period for the configured actuation, s.
    pub fn control_period_s(&self) -> f64 {
        self.actuation.period_s()
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.bind.parse::<std::net::SocketAddr>().is_err() && !self.bind.contains(':') {
            return Err(invalid("bind", "expected host:port"));
        }
        if !(self.session_hours > 0.0 && self.session_hours <= 24.0 * 30.0) {
            return Err(invalid("session_hours", "must be in (0, 720]"));
        }
        // A scanning server drives the arm; manual mode is a demonstration's, entered by it.
        if self.actuation == Actuation::Manual {
            return Err(invalid("actuation", "servo or torque"));
        }
        if self.rt_priority > 99 {
            return Err(invalid("rt_priority", "0..=99"));
        }
        if !(self.heartbeat_timeout_s == 0.0 || (0.5..=60.0).contains(&self.heartbeat_timeout_s)) {
            return Err(invalid("heartbeat_timeout_s", "0 (off) or in [0.5, 60] s"));
        }
        if !(self.live_rate_hz > 0.0 && self.live_rate_hz <= 1000.0) {
            return Err(invalid("live_rate_hz", "must be in (0, 1000]"));
        }
        if !(self.live_frames_per_s > 0.0 && self.live_frames_per_s <= 100.0) {
            return Err(invalid("live_frames_per_s", "must be in (0, 100]"));
        }
        if crate::logging::LogFormat::parse(&self.log_format).is_none() {
            return Err(invalid("log_format", "human or json"));
        }
        if !PATIENT_POSITIONS.contains(&self.patient_position.as_str()) {
            return Err(invalid("patient_position", "standing or prone"));
        }
        if self.command_timeout_ms == 0 {
            return Err(invalid("command_timeout_ms", "must be positive"));
        }
        self.force_policy
            .validate()
            .map_err(|e| invalid(e.field, e.reason))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_default_config_holds_the_defaults() {
        let dir = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../config"));
        let text = std::fs::read_to_string(dir.join("default.toml")).expect("default.toml");
        let file: FileWithServer = toml::from_str(&text).expect("parses");
        let v = file.server.expect("a [server] table");
        let cfg: ServerConfig = toml::from_str(&toml::to_string(&v).expect("text")).expect("ok");
        assert_eq!(cfg, ServerConfig::default());
        let loaded = ServerConfig::load(&dir.join("default.toml")).expect("loads");
        assert!(loaded.phantom.exists(), "{}", loaded.phantom.display());
        assert!(loaded.urdf.exists(), "{}", loaded.urdf.display());
    }

    #[test]
    fn an_unknown_field_is_refused_by_name() {
        let e = ServerConfig::from_config_file_str("[server]\nbind_addr = \"x\"\n", Path::new("."))
            .expect_err("refused");
        assert!(e.to_string().contains("bind_addr"), "{e}");
        let e = ServerConfig::from_config_file_str(
            "[server.force_policy]\nmax = 3.0\n",
            Path::new("."),
        )
        .expect_err("refused");
        assert!(e.to_string().contains("max"), "{e}");
    }

    #[test]
    fn other_tables_are_left_to_their_owners() {
        let c = ServerConfig::from_config_file_str(
            "[controller]\nforce_max_n = 30.0\n",
            Path::new("/x"),
        )
        .expect("ok");
        assert_eq!(c.data_dir, PathBuf::from("/x/../data"));
        assert_eq!(c.database, PathBuf::from("/x/../data/spinesweep.db"));
    }

    #[test]
    fn an_unknown_top_level_table_is_refused_by_name() {
        let e = ServerConfig::from_config_file_str(
            "[server]\nbind = \"127.0.0.1:0\"\n[pacss]\nhost = \"pacs\"\n",
            Path::new("."),
        )
        .expect_err("refused");
        assert!(e.to_string().contains("[pacss]"), "{e}");
        let e = ServerConfig::from_config_file_str("log_format = \"json\"\n", Path::new("."))
            .expect_err("a stray top-level key");
        assert!(e.to_string().contains("[log_format]"), "{e}");
        for known in KNOWN_TABLES {
            ServerConfig::from_config_file_str(&format!("[{known}]\n"), Path::new("."))
                .unwrap_or_else(|e| panic!("[{known}]: {e}"));
        }
    }

    #[test]
    fn tls_paths_are_relative_to_the_file_and_the_position_is_checked() {
        let c = ServerConfig::from_config_file_str(
            "[server]\npatient_position = \"prone\"\n[server.tls]\ncert = \"c.pem\"\nkey = \"/k.pem\"\n",
            Path::new("/etc/ss"),
        )
        .expect("ok");
        let tls = c.tls.expect("tls");
        assert_eq!(tls.cert, PathBuf::from("/etc/ss/c.pem"));
        assert_eq!(tls.key, PathBuf::from("/k.pem"));
        assert_eq!(c.patient_position, "prone");
        let e = ServerConfig::from_config_file_str(
            "[server]\npatient_position = \"supine\"\n",
            Path::new("."),
        )
        .expect_err("refused");
        assert!(e.to_string().contains("patient_position"), "{e}");
    }

    #[test]
    fn the_default_policy_follows_the_bmi_bands_and_clamps() {
        let p = ForcePolicy::default();
        assert_eq!(p.force_for_bmi(17.0), 7.0);
        assert_eq!(p.force_for_bmi(18.5), 10.0);
        assert_eq!(p.force_for_bmi(24.99), 10.0);
        assert_eq!(p.force_for_bmi(25.0), 12.0);
        assert_eq!(p.force_for_bmi(29.9), 12.0);
        assert_eq!(p.force_for_bmi(30.0), 15.0);
        assert_eq!(p.force_for_bmi(45.0), 15.0);
        let wide = ForcePolicy {
            force_n: vec![1.0, 10.0, 12.0, 30.0],
            ..ForcePolicy::default()
        };
        assert_eq!(wide.force_for_bmi(10.0), 3.0);
        assert_eq!(wide.force_for_bmi(40.0), 20.0);
    }

    #[test]
    fn a_policy_outside_the_clamp_or_misshapen_is_refused() {
        for text in [
            "[server.force_policy]\nmax_n = 25.0\n",
            "[server.force_policy]\nforce_n = [7.0, 10.0]\n",
            "[server.force_policy]\nbmi_below = [25.0, 18.5, 30.0]\n",
        ] {
            assert!(
                ServerConfig::from_config_file_str(text, Path::new(".")).is_err(),
                "{text}"
            );
        }
    }
}
