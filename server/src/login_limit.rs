//! Failed logins, limited per account and per client address: after [`PER_ACCOUNT`] failures of an
//! account, or [`PER_ADDRESS`] from one address, within [`WINDOW`], further logins of that account
//! (whatever the password) or from that address are refused with 429 and `Retry-After` until the
//! oldest of those failures is [`WINDOW`] old. The check comes before any hash is computed.
//!
//! A successful login clears its account's failures (not its address's). Only logins that were
//! checked count: one refused (429) or turned away by a full hash queue (503) does not. That also
//! bounds the memory: at most as many failures per window as the hash pool can check.
use crate::error::ApiError;
use std::collections::{HashMap, VecDeque};
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Failures of one account within [`WINDOW`] before its logins are refused.
pub const PER_ACCOUNT: usize = 5;
/// Failures from one client address within [`WINDOW`] before its logins are refused (a ward's
/// consoles may share one address).
pub const PER_ADDRESS: usize = 20;
pub const WINDOW: Duration = Duration::from_secs(60);

/// Recent failures by key, oldest first.
#[derive(Debug)]
struct Failures {
    limit: usize,
    window: Duration,
    by_key: HashMap<String, VecDeque<Instant>>,
}

impl Failures {
    fn new(limit: usize, window: Duration) -> Self {
        Failures {
            limit,
            window,
            by_key: HashMap::new(),
        }
    }

    /// How long `key` is still refused at `now`, if it is.
    fn refused_for(&mut self, key: &str, now: Instant) -> Option<Duration> {
        let window = self.window;
        let times = self.by_key.get_mut(key)?;
        while times
            .front()
            .is_some_and(|&t| now.saturating_duration_since(t) >= window)
        {
            times.pop_front();
        }
        if times.is_empty() {
            self.by_key.remove(key);
            return None;
        }
        (times.len() >= self.limit)
            .then(|| {
                times
                    .front()
                    .map(|&t| (t + window).saturating_duration_since(now))
            })
            .flatten()
    }

    fn record(&mut self, key: &str, now: Instant) {
        if self.by_key.len() >= 4096 {
            let window = self.window;
            self.by_key.retain(|_, times| {
                times
                    .back()
                    .is_some_and(|&t| now.saturating_duration_since(t) < window)
            });
        }
        let times = self.by_key.entry(key.to_string()).or_default();
        times.push_back(now);
        while times.len() > self.limit {
            times.pop_front();
        }
    }

    fn clear(&mut self, key: &str) {
        self.by_key.remove(key);
    }
}

/// The limits of the login route.
#[derive(Debug)]
pub struct LoginLimits {
    inner: Mutex<(Failures, Failures)>,
}

impl Default for LoginLimits {
    fn default() -> Self {
        Self::new(PER_ACCOUNT, PER_ADDRESS, WINDOW)
    }
}

/// The key of a client without a known address (a test calling the app directly).
const NO_ADDRESS: &str = "-";

impl LoginLimits {
    pub fn new(per_account: usize, per_address: usize, window: Duration) -> Self {
        LoginLimits {
            inner: Mutex::new((
                Failures::new(per_account, window),
                Failures::new(per_address, window),
            )),
        }
    }

    /// 429 when the account or the address is refused now.
    pub fn check(&self, account: &str, address: Option<IpAddr>) -> Result<(), ApiError> {
        self.check_at(account, address, Instant::now())
    }

    /// Counts a failed login.
    pub fn failed(&self, account: &str, address: Option<IpAddr>) {
        let now = Instant::now();
        let mut g = self.lock();
        g.0.record(account, now);
        g.1.record(&address_key(address), now);
    }

    /// Clears the account's failures after a successful login.
    pub fn succeeded(&self, account: &str) {
        self.lock().0.clear(account);
    }

    fn check_at(
        &self,
        account: &str,
        address: Option<IpAddr>,
        now: Instant,
    ) -> Result<(), ApiError> {
        let mut g = self.lock();
        let wait = match (
            g.0.refused_for(account, now),
            g.1.refused_for(&address_key(address), now),
        ) {
            (None, None) => return Ok(()),
            (a, b) => a.max(b).unwrap_or_default(),
        };
        Err(ApiError::TooManyRequests {
            message: "too many failed sign-ins: wait before trying again".into(),
            retry_after_s: wait.as_secs_f64().ceil().max(1.0) as u64,
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, (Failures, Failures)> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }
}

fn address_key(address: Option<IpAddr>) -> String {
    address.map_or_else(|| NO_ADDRESS.to_string(), |a| a.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn retry_after(r: Result<(), ApiError>) -> Option<u64> {
        match r {
            Ok(()) => None,
            Err(ApiError::TooManyRequests { retry_after_s, .. }) => Some(retry_after_s),
            Err(e) => panic!("{e:?}"),
        }
    }

    #[test]
    fn failures_refuse_until_the_oldest_leaves_the_window() {
        let l = LoginLimits::new(3, 5, Duration::from_secs(60));
        let a: Option<IpAddr> = Some([10, 0, 0, 1].into());
        let t0 = Instant::now();
        let mut g = l.lock();
        for k in 0..3 {
            assert_eq!(g.0.refused_for("ada", t0 + Duration::from_secs(k)), None);
            g.0.record("ada", t0 + Duration::from_secs(k));
        }
        drop(g);
        // Refused until the first failure (t0) is 60 s old: 50 s after t0 + 10 s.
        assert_eq!(
            retry_after(l.check_at("ada", a, t0 + Duration::from_secs(10))),
            Some(50)
        );
        assert_eq!(
            retry_after(l.check_at("ada", a, t0 + Duration::from_millis(59_500))),
            Some(1)
        );
        assert_eq!(
            retry_after(l.check_at("ada", a, t0 + Duration::from_secs(60))),
            None,
            "two failures left in the window"
        );
        assert_eq!(retry_after(l.check_at("bob", a, t0)), None);
        l.succeeded("ada");
        assert_eq!(
            retry_after(l.check_at("ada", a, t0 + Duration::from_secs(10))),
            None
        );
    }

    #[test]
    fn the_address_limit_counts_every_account() {
        let l = LoginLimits::new(3, 5, Duration::from_secs(60));
        let a: Option<IpAddr> = Some([10, 0, 0, 1].into());
        for i in 0..5 {
            assert_eq!(retry_after(l.check(&format!("n{i}"), a)), None);
            l.failed(&format!("n{i}"), a);
        }
        assert!(retry_after(l.check("n9", a)).is_some_and(|s| (59..=60).contains(&s)));
        assert_eq!(retry_after(l.check("n9", Some([10, 0, 0, 2].into()))), None);
        assert_eq!(retry_after(l.check("n9", None)), None);
    }
}
