//! argon2id on a small pool of its own: at most [`WORKERS`] hashes at once, [`QUEUE`] more waiting,
//! and beyond that an immediate 503 ([`ApiError::Busy`]).
//!
//! A hash takes tens of milliseconds of a core and 19 MiB. On tokio's shared blocking pool, a flood
//! of failed logins once started hundreds of them together: the machine's two cores went to argon2
//! and everything else that pool runs waited behind them. Here a flood costs two cores' share at
//! most and is turned away at the queue; nothing else runs on these threads.
use crate::error::ApiError;
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, Mutex, OnceLock};

/// Hashes computed at once.
pub const WORKERS: usize = 2;
/// Hashes waiting for a worker; one more is answered 503.
pub const QUEUE: usize = 16;
/// What a 503 asks the client to wait, s.
const RETRY_AFTER_S: u64 = 1;

type Job = Box<dyn FnOnce() + Send>;

/// The pool's handle (cheap to clone). Its threads end when the last handle is dropped.
#[derive(Clone)]
pub struct PasswordPool {
    jobs: SyncSender<Job>,
}

impl PasswordPool {
    /// `workers` threads (named `spinesweep-argon2-N`) and room for `queue` waiting jobs.
    pub fn new(workers: usize, queue: usize) -> std::io::Result<Self> {
        let (jobs, rx) = sync_channel::<Job>(queue);
        let rx = Arc::new(Mutex::new(rx));
        for i in 0..workers.max(1) {
            let rx = rx.clone();
            std::thread::Builder::new()
                .name(format!("spinesweep-argon2-{i}"))
                .spawn(move || work(&rx))?;
        }
        Ok(PasswordPool { jobs })
    }

    /// The server's pool: [`WORKERS`] and [`QUEUE`].
    pub fn server() -> std::io::Result<Self> {
        Self::new(WORKERS, QUEUE)
    }

    /// argon2id hash (PHC string) of a new password, with a random salt.
    pub async fn hash(&self, password: String) -> Result<String, ApiError> {
        self.run(move || hash_password(&password)).await?
    }

    /// Whether `password` matches the PHC string `phc`. With `None` (an unknown account) it is
    /// checked against a stand-in hash all the same, so that the answer's timing does not tell
    /// which names exist.
    pub async fn verify(&self, password: String, phc: Option<String>) -> Result<bool, ApiError> {
        self.run(move || match phc {
            Some(phc) => verify_password(&password, &phc),
            None => {
                let _ = verify_password(&password, stand_in());
                false
            }
        })
        .await
    }

    async fn run<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, ApiError> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let job: Job = Box::new(move || {
            let _ = tx.send(f());
        });
        match self.jobs.try_send(job) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                return Err(ApiError::Busy {
                    message: "too many sign-ins at once: try again in a moment".into(),
                    retry_after_s: RETRY_AFTER_S,
                })
            }
            Err(TrySendError::Disconnected(_)) => {
                return Err(ApiError::internal("the password hashing threads are gone"))
            }
        }
        rx.await
            .map_err(|_| ApiError::internal("a password hash was lost"))
    }
}

fn work(rx: &Mutex<Receiver<Job>>) {
    loop {
        // The lock is held while waiting only: one idle worker waits on the channel, the other on
        // the lock, and a job runs with the lock released.
        let job = match rx.lock() {
            Ok(r) => r.recv(),
            Err(_) => return,
        };
        match job {
            Ok(job) => job(),
            Err(_) => return,
        }
    }
}

/// argon2id hash (PHC string) with a random salt, on the caller's thread (the command line's
/// `user add`; the server goes through [`PasswordPool::hash`]).
pub fn hash_password(password: &str) -> Result<String, ApiError> {
    let mut salt = [0u8; 16];
    getrandom::fill(&mut salt).map_err(ApiError::internal)?;
    let salt = SaltString::encode_b64(&salt).map_err(ApiError::internal)?;
    Argon2::default()
        .hash_password(password.as_bytes(), &salt)
        .map(|h| h.to_string())
        .map_err(ApiError::internal)
}

pub fn verify_password(password: &str, phc: &str) -> bool {
    PasswordHash::new(phc)
        .map(|h| {
            Argon2::default()
                .verify_password(password.as_bytes(), &h)
                .is_ok()
        })
        .unwrap_or(false)
}

/// The hash of a random secret that unknown names are checked against (made once, on a worker).
fn stand_in() -> &'static str {
    static STAND_IN: OnceLock<String> = OnceLock::new();
    STAND_IN.get_or_init(|| {
        let mut secret = [0u8; 32];
        // Without randomness the stand-in is still a valid hash that no password matches in
        // practice; the login fails either way.
        let _ = getrandom::fill(&mut secret);
        hash_password(&format!("{secret:?}")).unwrap_or_default()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[tokio::test]
    async fn a_full_queue_is_answered_busy_at_once_and_the_pool_goes_on() {
        let pool = PasswordPool::new(1, 1).expect("pool");
        // Hold the worker and fill the queue's one place.
        let (release, held) = std::sync::mpsc::channel::<()>();
        let held = Arc::new(Mutex::new(held));
        let mut running = Vec::new();
        for _ in 0..2 {
            let pool = pool.clone();
            let held = held.clone();
            running.push(tokio::spawn(async move {
                pool.run(move || {
                    let _ = held.lock().expect("lock").recv();
                })
                .await
            }));
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        match pool.run(|| ()).await {
            Err(ApiError::Busy { retry_after_s, .. }) => assert!(retry_after_s >= 1),
            other => panic!("not busy: {other:?}"),
        }
        release.send(()).expect("release");
        release.send(()).expect("release");
        for r in running {
            r.await.expect("task").expect("ran");
        }
        let phc = pool.hash("a long password".into()).await.expect("hash");
        assert!(phc.starts_with("$argon2id$"), "{phc}");
        assert!(pool
            .verify("a long password".into(), Some(phc.clone()))
            .await
            .expect("verify"));
        assert!(!pool
            .verify("another one".into(), Some(phc))
            .await
            .expect("verify"));
        assert!(!pool
            .verify("a long password".into(), None)
            .await
            .expect("verify"));
    }
}
