//! argon2id on a small pool of its own: at most [`WORKERS`] hashes at once, [`QUEUE`] more waiting,
//! and beyond that an immediate 503 ([`ApiError::Busy`]). A caller takes its place in the pool
//! ([`PasswordPool::place`]) before anything else, so that one turned away has cost nothing.
//!
//! A hash takes tens of milliseconds of a core and 19 MiB. On tokio's shared blocking pool, a flood
//! of failed logins once started hundreds of them together: the machine's two cores went to argon2
//! and everything else that pool runs waited behind them. Here a flood is turned away at the
//! queue, nothing else runs on these threads, and they run at the lowest priority (nice 19), so
//! that the rest of the server, an abort above all, takes the cores first.
use crate::error::ApiError;
use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::Argon2;
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Mutex, OnceLock};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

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
    jobs: Sender<Job>,
    /// One permit per place: running or queued.
    places: Arc<Semaphore>,
}

/// A place in the pool, taken before the work that needs a hash begins (a login takes it before
/// it reads the account, so that a login turned away costs no query).
pub struct HashPlace {
    jobs: Sender<Job>,
    permit: OwnedSemaphorePermit,
}

impl PasswordPool {
    /// `workers` threads (named `spinesweep-argon2-N`) and room for `queue` waiting jobs.
    pub fn new(workers: usize, queue: usize) -> std::io::Result<Self> {
        let workers = workers.max(1);
        let (jobs, rx) = channel::<Job>();
        let rx = Arc::new(Mutex::new(rx));
        for i in 0..workers {
            let rx = rx.clone();
            std::thread::Builder::new()
                .name(format!("spinesweep-argon2-{i}"))
                .spawn(move || work(&rx))?;
        }
        Ok(PasswordPool {
            jobs,
            places: Arc::new(Semaphore::new(workers + queue)),
        })
    }

    /// The server's pool: [`WORKERS`] and [`QUEUE`].
    pub fn server() -> std::io::Result<Self> {
        Self::new(WORKERS, QUEUE)
    }

    /// A place for one hash, or 503 at once when every place is taken.
    pub fn place(&self) -> Result<HashPlace, ApiError> {
        match self.places.clone().try_acquire_owned() {
            Ok(permit) => Ok(HashPlace {
                jobs: self.jobs.clone(),
                permit,
            }),
            Err(_) => Err(ApiError::Busy {
                message: "too many sign-ins at once: try again in a moment".into(),
                retry_after_s: RETRY_AFTER_S,
            }),
        }
    }

    /// argon2id hash (PHC string) of a new password, with a random salt.
    pub async fn hash(&self, password: String) -> Result<String, ApiError> {
        self.place()?.run(move || hash_password(&password)).await?
    }
}

impl HashPlace {
    /// Whether `password` matches the PHC string `phc`. With `None` (an unknown account) it is
    /// checked against a stand-in hash all the same, so that the answer's timing does not tell
    /// which names exist.
    pub async fn verify(self, password: String, phc: Option<String>) -> Result<bool, ApiError> {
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
        self,
        f: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, ApiError> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        let permit = self.permit;
        let job: Job = Box::new(move || {
            let _ = tx.send(f());
            // The place is free once the hash is done.
            drop(permit);
        });
        self.jobs
            .send(job)
            .map_err(|_| ApiError::internal("the password hashing threads are gone"))?;
        rx.await
            .map_err(|_| ApiError::internal("a password hash was lost"))
    }
}

fn work(rx: &Mutex<Receiver<Job>>) {
    // Everything else on the machine comes first: on two cores two hashes would otherwise take
    // a fair half of each, and every thread of an abort's path would wait its turn behind them.
    if let Err(e) =
        thread_priority::set_current_thread_priority(thread_priority::ThreadPriority::Min)
    {
        tracing::debug!(error = ?e, "the password hashing thread keeps the default priority");
    }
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

    #[tokio::test]
    async fn a_full_queue_is_answered_busy_at_once_and_the_pool_goes_on() {
        let pool = PasswordPool::new(1, 1).expect("pool");
        // Hold the worker and fill the queue's one place.
        let (release, held) = std::sync::mpsc::channel::<()>();
        let held = Arc::new(Mutex::new(held));
        let mut running = Vec::new();
        for _ in 0..2 {
            let place = pool.place().expect("a place");
            let held = held.clone();
            running.push(tokio::spawn(async move {
                place
                    .run(move || {
                        let _ = held.lock().expect("lock").recv();
                    })
                    .await
            }));
        }
        match pool.place() {
            Err(ApiError::Busy { retry_after_s, .. }) => assert!(retry_after_s >= 1),
            Ok(_) => panic!("a third place in a pool of 1 + 1"),
            Err(e) => panic!("{e:?}"),
        }
        release.send(()).expect("release");
        release.send(()).expect("release");
        for r in running {
            r.await.expect("task").expect("ran");
        }
        let phc = pool.hash("a long password".into()).await.expect("hash");
        assert!(phc.starts_with("$argon2id$"), "{phc}");
        let verify = |pw: &str, phc: Option<String>| {
            let place = pool.place().expect("places are free again");
            place.verify(pw.to_string(), phc)
        };
        assert!(verify("a long password", Some(phc.clone()))
            .await
            .expect("verify"));
        assert!(!verify("another one", Some(phc)).await.expect("verify"));
        assert!(!verify("a long password", None).await.expect("verify"));
    }
}
