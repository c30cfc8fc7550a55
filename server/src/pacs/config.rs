//! The `[pacs]` table: where the hospital's PACS listens for C-STORE, the AE titles of both ends,
//! how sends are retried, and optional DICOM TLS (`[pacs.tls]`). Strict like the other tables.
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The `[pacs]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PacsConfig {
    /// Host name or address of the PACS's DICOM port.
    pub host: String,
    pub port: u16,
    /// The PACS's AE title (the called AE).
    pub called_ae_title: String,
    /// This server's AE title (the calling AE), as the PACS knows it.
    #[serde(default = "default_calling_ae_title")]
    pub calling_ae_title: String,
    /// Connection, read and write timeout of one association, s.
    #[serde(default = "default_timeout_s")]
    pub timeout_s: f64,
    /// The wait before the first retry, s; each further retry waits twice as long as the last ...
    #[serde(default = "default_retry_initial_s")]
    pub retry_initial_s: f64,
    /// ... up to this, s.
    #[serde(default = "default_retry_max_s")]
    pub retry_max_s: f64,
    /// Attempts before a send is `failed` (an operator can then resend it).
    #[serde(default = "default_max_attempts")]
    pub max_attempts: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tls: Option<PacsTls>,
}

/// `[pacs.tls]`: DICOM over TLS (PS3.15 B.1). The PACS's certificate is checked against `ca`;
/// `cert` and `key` identify this server when the PACS asks for a client certificate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PacsTls {
    /// PEM file of the certificate authorities trusted for the PACS.
    pub ca: PathBuf,
    /// The name the PACS's certificate must carry (default: `host`).
    #[serde(default)]
    pub server_name: Option<String>,
    #[serde(default)]
    pub cert: Option<PathBuf>,
    #[serde(default)]
    pub key: Option<PathBuf>,
}

fn default_calling_ae_title() -> String {
    "SPINESWEEP".into()
}
fn default_timeout_s() -> f64 {
    30.0
}
fn default_retry_initial_s() -> f64 {
    10.0
}
fn default_retry_max_s() -> f64 {
    900.0
}
fn default_max_attempts() -> u32 {
    20
}

impl PacsConfig {
    /// The `[pacs]` table of a whole configuration file (`None` without one), checked, its TLS
    /// paths made relative to `base_dir` (the file's directory).
    pub fn from_config_file_str(text: &str, base_dir: &Path) -> Result<Option<Self>, String> {
        #[derive(Deserialize)]
        struct Tables {
            #[serde(default)]
            pacs: Option<toml::Value>,
        }
        let t: Tables = toml::from_str(text).map_err(|e| e.message().to_string())?;
        let Some(v) = t.pacs else { return Ok(None) };
        let mut cfg: PacsConfig = v
            .try_into()
            .map_err(|e: toml::de::Error| format!("[pacs]: {}", e.message()))?;
        cfg.validate()?;
        if let Some(tls) = cfg.tls.as_mut() {
            let paths = std::iter::once(&mut tls.ca)
                .chain(tls.cert.as_mut())
                .chain(tls.key.as_mut());
            for p in paths {
                if p.is_relative() {
                    *p = base_dir.join(&*p);
                }
            }
        }
        Ok(Some(cfg))
    }

    pub fn validate(&self) -> Result<(), String> {
        let bad = |field: &str, why: &str| Err(format!("pacs.{field}: {why}"));
        if self.host.trim().is_empty() {
            return bad("host", "must not be empty");
        }
        if self.port == 0 {
            return bad("port", "must be in 1..=65535");
        }
        for (field, ae) in [
            ("called_ae_title", &self.called_ae_title),
            ("calling_ae_title", &self.calling_ae_title),
        ] {
            if let Err(why) = check_ae_title(ae) {
                return bad(field, &why);
            }
        }
        if !(self.timeout_s > 0.0 && self.timeout_s <= 600.0) {
            return bad("timeout_s", "must be in (0, 600] s");
        }
        if !(self.retry_initial_s > 0.0 && self.retry_initial_s <= self.retry_max_s) {
            return bad(
                "retry_initial_s",
                "must be positive and at most retry_max_s",
            );
        }
        if self.retry_max_s > 86_400.0 {
            return bad("retry_max_s", "must be at most a day (86400 s)");
        }
        if self.max_attempts == 0 {
            return bad("max_attempts", "must be at least 1");
        }
        if let Some(t) = &self.tls {
            if t.cert.is_some() != t.key.is_some() {
                return bad("tls", "cert and key go together");
            }
        }
        Ok(())
    }

    /// How long to wait after the `attempts`-th failed attempt (1, 2, ...), s.
    pub fn retry_delay_s(&self, attempts: u32) -> f64 {
        let doublings = attempts.saturating_sub(1).min(30) as i32;
        (self.retry_initial_s * 2f64.powi(doublings)).min(self.retry_max_s)
    }

    /// `AE@host:port`, as the records name the destination.
    pub fn destination(&self) -> String {
        format!("{}@{}:{}", self.called_ae_title, self.host, self.port)
    }
}

/// An AE title (PS3.5 6.2, VR AE): 1 to 16 characters of the default repertoire without
/// backslash or control characters, not only spaces.
pub fn check_ae_title(ae: &str) -> Result<(), String> {
    if ae.trim().is_empty() || ae.len() > 16 {
        return Err("an AE title has 1 to 16 characters, not only spaces".into());
    }
    if !ae.bytes().all(|b| (0x20..0x7f).contains(&b) && b != b'\\') {
        return Err("an AE title has printable ASCII characters other than \\ only".into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str =
        "[pacs]\nhost = \"pacs.local\"\nport = 104\ncalled_ae_title = \"ORTHANC\"\n";

    #[test]
    fn the_table_is_optional_strict_and_checked() {
        assert_eq!(
            PacsConfig::from_config_file_str("[server]\n", Path::new(".")).expect("none"),
            None
        );
        let c = PacsConfig::from_config_file_str(MINIMAL, Path::new("."))
            .expect("ok")
            .expect("some");
        assert_eq!(c.calling_ae_title, "SPINESWEEP");
        assert_eq!(c.destination(), "ORTHANC@pacs.local:104");
        let e = PacsConfig::from_config_file_str(
            &format!("{MINIMAL}called_ae = \"X\"\n"),
            Path::new("."),
        )
        .expect_err("unknown field");
        assert!(e.contains("called_ae"), "{e}");
        let e = PacsConfig::from_config_file_str(
            &MINIMAL.replace("ORTHANC", "A-TITLE-OF-17-CHR"),
            Path::new("."),
        )
        .expect_err("too long");
        assert!(e.contains("pacs.called_ae_title"), "{e}");
        let e = PacsConfig::from_config_file_str(&MINIMAL.replace("104", "0"), Path::new("."))
            .expect_err("port 0");
        assert!(e.contains("pacs.port"), "{e}");
    }

    #[test]
    fn tls_paths_are_taken_from_the_file_and_cert_needs_key() {
        let text =
            format!("{MINIMAL}[pacs.tls]\nca = \"ca.pem\"\ncert = \"/c.pem\"\nkey = \"k.pem\"\n");
        let c = PacsConfig::from_config_file_str(&text, Path::new("/etc/ss"))
            .expect("ok")
            .expect("some");
        let tls = c.tls.expect("tls");
        assert_eq!(tls.ca, PathBuf::from("/etc/ss/ca.pem"));
        assert_eq!(tls.cert, Some(PathBuf::from("/c.pem")));
        assert_eq!(tls.key, Some(PathBuf::from("/etc/ss/k.pem")));
        let e = PacsConfig::from_config_file_str(
            &format!("{MINIMAL}[pacs.tls]\nca = \"ca.pem\"\ncert = \"c.pem\"\n"),
            Path::new("."),
        )
        .expect_err("cert without key");
        assert!(e.contains("pacs.tls"), "{e}");
    }

    #[test]
    fn retries_back_off_doubling_up_to_the_cap() {
        let c = PacsConfig {
            retry_initial_s: 10.0,
            retry_max_s: 100.0,
            ..PacsConfig::from_config_file_str(MINIMAL, Path::new("."))
                .expect("ok")
                .expect("some")
        };
        let waits: Vec<f64> = (1..=6).map(|a| c.retry_delay_s(a)).collect();
        assert_eq!(waits, vec![10.0, 20.0, 40.0, 80.0, 100.0, 100.0]);
        assert_eq!(c.retry_delay_s(1000), 100.0);
    }
}
