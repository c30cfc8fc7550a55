//! One `serve` per data directory: an exclusive lock on `<data_dir>/serve.lock`, taken before the
//! database is touched, and held for the life of the process.
//!
//! A second server on the same directory once marked the first one's running scan `interrupted`
//! at its start, and the real server's abort then answered 409 while the arm went on scanning. Now
//! the second one stops at the lock and says who holds it (the file names the holder's pid, host
//! and start time). The lock is the operating system's (`flock`): it goes with the process, so a
//! killed server leaves nothing to clean up.
use serde::{Deserialize, Serialize};
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, Write};
use std::path::Path;

/// The lock's file name inside the data directory.
pub const FILE_NAME: &str = "serve.lock";

/// The held lock: released when dropped (or when the process ends, however it ends).
#[derive(Debug)]
pub struct DataLock {
    _file: File,
}

#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("the data directory {dir} is in use by another spinesweep serve: {holder}")]
    Held { dir: String, holder: String },
    #[error("cannot lock the data directory {dir}: {source}")]
    Io { dir: String, source: std::io::Error },
}

/// Who holds the lock, as its file says.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Holder {
    pub pid: u32,
    pub host: String,
    /// UTC, RFC 3339.
    pub started_at: String,
}

impl std::fmt::Display for Holder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "pid {} on {} since {}",
            self.pid, self.host, self.started_at
        )
    }
}

/// Takes the data directory's lock (the directory must exist) and writes this process into it.
pub fn acquire(data_dir: &Path) -> Result<DataLock, LockError> {
    let dir = data_dir.display().to_string();
    let io = |source| LockError::Io {
        dir: dir.clone(),
        source,
    };
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(data_dir.join(FILE_NAME))
        .map_err(io)?;
    match try_lock(&file) {
        Ok(true) => {}
        Ok(false) => {
            let mut text = String::new();
            let _ = file.read_to_string(&mut text);
            let holder = serde_json::from_str::<Holder>(&text).map_or_else(
                |_| "a process that has not written its name yet".to_string(),
                |h| h.to_string(),
            );
            return Err(LockError::Held { dir, holder });
        }
        Err(e) => return Err(io(e)),
    }
    let me = Holder {
        pid: std::process::id(),
        host: host_name(),
        started_at: utc_now_rfc3339(),
    };
    let text = serde_json::to_string(&me).map_err(|e| io(e.into()))?;
    file.set_len(0).map_err(io)?;
    file.rewind().map_err(io)?;
    file.write_all(format!("{text}\n").as_bytes()).map_err(io)?;
    file.sync_all().map_err(io)?;
    Ok(DataLock { _file: file })
}

/// An exclusive, non-blocking `flock`: `Ok(false)` when another open file description holds it.
#[cfg(unix)]
fn try_lock(file: &File) -> std::io::Result<bool> {
    use nix::fcntl::{flock, FlockArg};
    use std::os::unix::io::AsRawFd;
    match flock(file.as_raw_fd(), FlockArg::LockExclusiveNonblock) {
        Ok(()) => Ok(true),
        Err(nix::errno::Errno::EWOULDBLOCK) => Ok(false),
        Err(e) => Err(e.into()),
    }
}

#[cfg(not(unix))]
fn try_lock(_: &File) -> std::io::Result<bool> {
    Err(std::io::Error::new(
        std::io::ErrorKind::Unsupported,
        "the data directory's lock needs a Unix system",
    ))
}

/// This machine's name.
fn host_name() -> String {
    #[cfg(unix)]
    let name = nix::unistd::gethostname()
        .ok()
        .and_then(|n| n.into_string().ok());
    #[cfg(not(unix))]
    let name = std::env::var("COMPUTERNAME").ok();
    name.filter(|s| !s.is_empty())
        .unwrap_or_else(|| "an unnamed host".into())
}

/// Now, UTC, as `YYYY-MM-DDTHH:MM:SSZ`.
fn utc_now_rfc3339() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    rfc3339(secs)
}

fn rfc3339(unix_s: i64) -> String {
    let (days, s) = (unix_s.div_euclid(86_400), unix_s.rem_euclid(86_400));
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        s / 3600,
        s % 3600 / 60,
        s % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unix_times_read_as_utc_dates() {
        assert_eq!(rfc3339(0), "1970-01-01T00:00:00Z");
        assert_eq!(rfc3339(951_782_400), "2000-02-29T00:00:00Z");
        assert_eq!(rfc3339(1_798_761_599), "2026-12-31T23:59:59Z");
    }

    #[test]
    fn a_second_lock_on_the_directory_is_refused_naming_the_holder() {
        let dir = std::env::temp_dir().join(format!("spinesweep-lock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let held = acquire(&dir).expect("first");
        match acquire(&dir) {
            Err(LockError::Held { holder, .. }) => {
                assert!(
                    holder.starts_with(&format!("pid {} on ", std::process::id())),
                    "{holder}"
                );
                assert!(holder.contains(" since 20"), "{holder}");
            }
            other => panic!("a second lock: {other:?}"),
        }
        drop(held);
        acquire(&dir).expect("free again once dropped");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
