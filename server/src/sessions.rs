//! The sessions of signed-in people, in memory: a request's session is found here without a
//! database query, so that the abort route's authentication waits for nothing ([`Lookup`]).
//!
//! The database stays the record: `serve` loads the live sessions at start ([`SessionCache::load`]),
//! each login adds its own, a logout ends its own. An entry is checked against the database again
//! once it is [`RECHECK`] old, on the next request that may query it (every request but the
//! abort), so that a session revoked by another process (the command line) stops working within
//! that time.
//!
//! Each entry also tells the live sockets opened with it when it ends ([`SessionEnd`]): at logout,
//! when it is found revoked, and at its expiry. Sockets opened with an API key are told the same
//! way when the key is revoked ([`SessionCache::watch_key`]).
//!
//! An account disabled, a password changed or a key revoked by this server ends its entries at
//! once; by another process (`spinesweep user`, `spinesweep apikey`), within [`REVOCATION_POLL`]:
//! `serve` compares the cache with the database that often ([`SessionCache::drop_revoked`]).
use crate::identity::{Role, User};
use sqlx::SqlitePool;
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};
use tokio::sync::watch;

/// How old an entry may be before a request that may query the database checks it again.
pub const RECHECK: Duration = Duration::from_secs(10);

/// How often `serve` looks in the database for sessions and API keys revoked by another process.
pub const REVOCATION_POLL: Duration = Duration::from_secs(1);

/// How far off a key's sockets' [`SessionEnd::expires_at`] is: keys do not expire.
const KEY_LIFETIME_S: i64 = 100 * 365 * 86_400;

/// What the cache knows of a session token (by its SHA-256).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Lookup {
    /// Live, checked against the database within [`RECHECK`].
    Fresh(User),
    /// Live by the cache, but due for a check against the database.
    Due(User),
    /// Unknown or expired.
    Missing,
}

/// When a session ends, for a live socket opened with it.
#[derive(Debug, Clone)]
pub struct SessionEnd {
    /// Changes (to `true`) at logout or revocation.
    pub ended: watch::Receiver<bool>,
    /// Unix seconds.
    pub expires_at: i64,
}

impl SessionEnd {
    /// Resolves when the session ends: ended, or expired.
    pub async fn wait(&mut self) {
        let left_s = (self.expires_at - crate::identity::now_unix()).max(0) as u64;
        let expiry = tokio::time::sleep(Duration::from_secs(left_s));
        tokio::select! {
            _ = expiry => {}
            _ = self.ended.wait_for(|&ended| ended) => {}
        }
    }
}

struct Entry {
    user: User,
    expires_at: i64,
    checked: Instant,
    ended: watch::Sender<bool>,
}

/// The live sessions, by token hash. Every operation holds the lock for a map access only.
#[derive(Default)]
pub struct SessionCache {
    entries: Mutex<HashMap<String, Entry>>,
    /// API keys with live sockets, by key id: told when the key is revoked.
    keys: Mutex<HashMap<i64, watch::Sender<bool>>>,
}

impl SessionCache {
    pub fn new() -> Self {
        Self::default()
    }

    /// Loads every live session from the database (at start); returns how many.
    pub async fn load(&self, db: &SqlitePool) -> Result<usize, sqlx::Error> {
        let rows: Vec<(String, i64, String, String, i64)> = sqlx::query_as(
            "SELECT s.token_hash, u.id, u.name, u.role, s.expires_at
             FROM sessions s JOIN users u ON u.id = s.user_id WHERE s.expires_at > ?",
        )
        .bind(crate::identity::now_unix())
        .fetch_all(db)
        .await?;
        let n = rows.len();
        for (hash, id, name, role, expires_at) in rows {
            if let Some(role) = Role::parse(&role) {
                self.insert(&hash, User { id, name, role }, expires_at);
            }
        }
        Ok(n)
    }

    /// A session as the database has it now (a login, or a check): its user and expiry.
    pub fn insert(&self, token_hash: &str, user: User, expires_at: i64) {
        let mut entries = self.lock();
        match entries.get_mut(token_hash) {
            Some(e) => {
                e.user = user;
                e.expires_at = expires_at;
                e.checked = Instant::now();
            }
            None => {
                entries.insert(
                    token_hash.to_string(),
                    Entry {
                        user,
                        expires_at,
                        checked: Instant::now(),
                        ended: watch::Sender::new(false),
                    },
                );
            }
        }
    }

    /// What the cache knows of a session at unix time `now_s`. An expired entry is ended here.
    pub fn lookup(&self, token_hash: &str, now_s: i64) -> Lookup {
        let mut entries = self.lock();
        let Some(e) = entries.get(token_hash) else {
            return Lookup::Missing;
        };
        if e.expires_at <= now_s {
            if let Some(e) = entries.remove(token_hash) {
                e.ended.send_replace(true);
            }
            return Lookup::Missing;
        }
        if e.checked.elapsed() < RECHECK {
            Lookup::Fresh(e.user.clone())
        } else {
            Lookup::Due(e.user.clone())
        }
    }

    /// Ends a session (logout, or found revoked): forgotten, and its sockets close.
    pub fn end(&self, token_hash: &str) {
        if let Some(e) = self.lock().remove(token_hash) {
            e.ended.send_replace(true);
        }
    }

    /// Ends every session of an account (its sessions revoked, or the account disabled).
    pub fn end_user(&self, user_id: i64) {
        self.lock().retain(|_, e| {
            let keep = e.user.id != user_id;
            if !keep {
                e.ended.send_replace(true);
            }
            keep
        });
    }

    /// For a live socket: when this session ends (`None`: not a live session).
    pub fn watch(&self, token_hash: &str) -> Option<SessionEnd> {
        self.lock().get(token_hash).map(|e| SessionEnd {
            ended: e.ended.subscribe(),
            expires_at: e.expires_at,
        })
    }

    /// For a live socket opened with an API key: when the key is revoked.
    pub fn watch_key(&self, key_id: i64) -> SessionEnd {
        let mut keys = self.keys.lock().unwrap_or_else(|e| e.into_inner());
        let ended = keys
            .entry(key_id)
            .or_insert_with(|| watch::Sender::new(false))
            .subscribe();
        SessionEnd {
            ended,
            expires_at: crate::identity::now_unix() + KEY_LIFETIME_S,
        }
    }

    /// A key was revoked: its sockets close.
    pub fn end_key(&self, key_id: i64) {
        let mut keys = self.keys.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(tx) = keys.remove(&key_id) {
            tx.send_replace(true);
        }
    }

    /// Ends what the database no longer holds: sessions deleted (a password changed, an account
    /// disabled, sessions revoked) and API keys revoked, by another process. An entry checked
    /// after the query began (a login meanwhile) is kept.
    pub async fn drop_revoked(&self, db: &SqlitePool) -> Result<(), sqlx::Error> {
        let began = Instant::now();
        let live: Vec<String> = sqlx::query_scalar(
            "SELECT s.token_hash FROM sessions s JOIN users u ON u.id = s.user_id
             WHERE s.expires_at > ? AND u.disabled_at IS NULL",
        )
        .bind(crate::identity::now_unix())
        .fetch_all(db)
        .await?;
        let live: std::collections::HashSet<String> = live.into_iter().collect();
        self.lock().retain(|hash, e| {
            let keep = live.contains(hash) || e.checked >= began;
            if !keep {
                e.ended.send_replace(true);
            }
            keep
        });
        let watched: Vec<i64> = {
            let mut keys = self.keys.lock().unwrap_or_else(|e| e.into_inner());
            // Keys whose every socket has closed are forgotten.
            keys.retain(|_, tx| tx.receiver_count() > 0);
            keys.keys().copied().collect()
        };
        for id in watched {
            let revoked: bool = sqlx::query_scalar(
                "SELECT COUNT(*) = 0 FROM api_keys WHERE id = ? AND revoked_at IS NULL",
            )
            .bind(id)
            .fetch_one(db)
            .await?;
            if revoked {
                self.end_key(id);
            }
        }
        Ok(())
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Entry>> {
        // A panic while holding it cannot leave the map half-updated (single inserts and removes).
        self.entries.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ada() -> User {
        User {
            id: 1,
            name: "ada".into(),
            role: Role::Admin,
        }
    }

    #[test]
    fn a_session_is_found_until_it_expires_or_ends() {
        let c = SessionCache::new();
        c.insert("h1", ada(), 1_000);
        assert_eq!(c.lookup("h1", 999), Lookup::Fresh(ada()));
        assert_eq!(c.lookup("h2", 999), Lookup::Missing);
        let mut end = c.watch("h1").expect("live");
        assert!(!*end.ended.borrow());
        assert_eq!(c.lookup("h1", 1_000), Lookup::Missing, "expired");
        assert!(*end.ended.borrow_and_update(), "its sockets are told");
        c.insert("h3", ada(), 2_000);
        c.insert("h4", User { id: 2, ..ada() }, 2_000);
        let end3 = c.watch("h3").expect("live");
        c.end_user(1);
        assert!(*end3.ended.borrow());
        assert_eq!(c.lookup("h3", 0), Lookup::Missing);
        assert_eq!(c.lookup("h4", 0), Lookup::Fresh(User { id: 2, ..ada() }));
        c.end("h4");
        assert_eq!(c.lookup("h4", 0), Lookup::Missing);
    }

    #[test]
    fn an_api_keys_sockets_end_when_it_is_revoked_and_no_other_keys() {
        let c = SessionCache::new();
        let (a, b, other) = (c.watch_key(7), c.watch_key(7), c.watch_key(8));
        c.end_key(7);
        assert!(*a.ended.borrow() && *b.ended.borrow());
        assert!(!*other.ended.borrow());
        assert!(
            other.expires_at > crate::identity::now_unix() + 86_400,
            "keys do not expire"
        );
    }

    #[tokio::test]
    async fn a_sockets_wait_ends_at_logout_or_expiry() {
        let c = SessionCache::new();
        c.insert("h", ada(), crate::identity::now_unix() + 3600);
        let mut end = c.watch("h").expect("live");
        let waiting = tokio::spawn(async move { end.wait().await });
        tokio::task::yield_now().await;
        assert!(!waiting.is_finished());
        c.end("h");
        tokio::time::timeout(Duration::from_secs(1), waiting)
            .await
            .expect("ended at logout")
            .expect("task");
        c.insert("e", ada(), crate::identity::now_unix() - 1);
        let mut end = c.watch("e").expect("still in the map");
        tokio::time::timeout(Duration::from_secs(1), end.wait())
            .await
            .expect("an expired session's wait ends at once");
    }
}
