//! The driver's own I/O threads: the command connection (servo targets paced at the servo rate,
//! the lifecycle requests) and the report connection (the arm's state into the seqlock slot). They
//! may block; the real-time thread never waits on them.

use super::*;

/// Keeps the servo targets at most at `max_servo_rate_hz` on average without delaying a target
/// that comes on time: a token bucket (one token per period, at most two saved) and a floor of half
/// a period between two sends.
///
/// A plain "at least one period since the last send" delays every target by the largest lateness
/// the loop has had so far: the loop writes every period with jitter, each late write pushes the
/// next allowed send later, and an early one cannot pull it back. Measured through the virtual
/// arm, targets then left 0–4 ms (uniformly, mean 1.9 ms) after the loop wrote them, and 3 % of
/// them were merged into the next one.
#[derive(Debug, Clone, Copy)]
pub(super) struct Pacer {
    period: Duration,
    tokens: f64,
    last: Instant,
}

impl Pacer {
    const DEPTH: f64 = 2.0;

    pub(super) fn new(period_s: f64, now: Instant) -> Self {
        Self {
            period: Duration::from_secs_f64(period_s),
            tokens: Self::DEPTH,
            last: now.checked_sub(Duration::from_secs(1)).unwrap_or(now),
        }
    }

    pub(super) fn tokens_at(&self, now: Instant) -> f64 {
        let earned =
            now.saturating_duration_since(self.last).as_secs_f64() / self.period.as_secs_f64();
        (self.tokens + earned).min(Self::DEPTH)
    }

    /// How long to wait before the next send may go, if at all.
    pub(super) fn wait(&self, now: Instant) -> Option<Duration> {
        let since = now.saturating_duration_since(self.last);
        let floor = (self.period / 2).saturating_sub(since);
        let missing = (1.0 - self.tokens_at(now)).max(0.0);
        let wait = floor.max(self.period.mul_f64(missing));
        (!wait.is_zero()).then_some(wait)
    }

    /// A send went at `now`.
    pub(super) fn sent(&mut self, now: Instant) {
        self.tokens = (self.tokens_at(now) - 1.0).max(0.0);
        self.last = now;
    }
}

/// The command thread: sends the latest target at most at `max_servo_rate_hz`, until told to stop;
/// hands the socket back when it ends.
pub(super) fn command_loop(
    mut client: CommandClient,
    shared: Arc<Shared>,
    cfg: XArmConfig,
    mut sent_generation: u64,
) -> CommandClient {
    let mut pacer = Pacer::new(1.0 / cfg.max_servo_rate_hz, Instant::now());
    let timeout =
        Duration::from_secs_f64(cfg.reply_timeout_s.min(4.0 * cfg.report_period_s).max(0.02));
    let mut missed = 0u32;
    let mut params = [0u8; 40];
    while !shared.stop.load(Ordering::Acquire) {
        let generation = shared.target.generation();
        if generation == sent_generation {
            std::thread::park_timeout(Duration::from_millis(2));
            continue;
        }
        if let Some(wait) = pacer.wait(Instant::now()) {
            std::thread::sleep(wait);
        }
        let Some((target, g)) = shared.target.try_read::<Target>() else {
            continue;
        };
        sent_generation = g;
        let q: [f32; 7] = std::array::from_fn(|i| target.q[i] as f32);
        proto::encode_servoj(&mut params, &q);
        pacer.sent(Instant::now());
        shared.sent.fetch_add(1, Ordering::Relaxed);
        match client.call(reg::MOVE_SERVOJ, &params, timeout) {
            Ok(info) => {
                missed = 0;
                shared.replies.fetch_add(1, Ordering::Relaxed);
                if info.status & proto::status::ERROR != 0 {
                    let code = match client.call(reg::GET_ERROR, &[], timeout) {
                        Ok(e) if e.data_len >= 2 => {
                            let d = client.data(&e);
                            u32::from(d[0]) | (u32::from(d[1]) << 8)
                        }
                        _ => 0xFF,
                    };
                    shared.device_error.store(code.max(1), Ordering::Release);
                }
            }
            Err(CommandError::Timeout(_)) => {
                missed += 1;
                if missed > cfg.max_missed_replies {
                    shared.command_down.store(true, Ordering::Release);
                }
            }
            Err(_) => {
                shared.command_down.store(true, Ordering::Release);
                // Keep the thread alive (the loop will see the fault) but stop hammering a dead socket.
                std::thread::sleep(Duration::from_millis(20));
            }
        }
    }
    client
}

/// The report thread: reads frames until told to stop or the socket fails.
pub(super) fn report_loop(
    mut conn: Conn,
    shared: Arc<Shared>,
    cfg: XArmConfig,
    epoch: Instant,
    n: usize,
) {
    let mut asm = FrameAssembler::new(FrameKind::Report);
    let mut frame = vec![0u8; proto::MAX_REPORT_LEN];
    let period = cfg.report_period_s;
    let alpha = {
        let tau = 1.0 / (2.0 * std::f64::consts::PI * cfg.velocity_filter_hz);
        period / (period + tau)
    };
    let mut prev: Option<Snapshot> = None;
    let _ = conn.set_read_timeout(Some(Duration::from_millis(50)));
    while !shared.stop.load(Ordering::Acquire) {
        match conn.read(asm.spare()) {
            Ok(0) => break,
            Ok(k) => asm.filled(k),
            Err(e) if net::is_timeout(&e) => continue,
            Err(_) => break,
        }
        loop {
            let len = match asm.next_frame(&mut frame) {
                Ok(Some(len)) => len,
                Ok(None) => break,
                Err(_) => {
                    shared.report_down.store(true, Ordering::Release);
                    return;
                }
            };
            let Ok(r) = proto::decode_report(&frame[..len]) else {
                continue;
            };
            let recv_s = epoch.elapsed().as_secs_f64();
            let mut s = Snapshot {
                recv_s,
                state: r.state,
                mode: r.mode,
                q: [0.0; MAX_JOINTS],
                qd: [0.0; MAX_JOINTS],
                tau: [0.0; MAX_JOINTS],
            };
            for i in 0..n {
                s.q[i] = f64::from(r.angles[i]);
                s.tau[i] = f64::from(r.torques[i]);
            }
            // The arm samples at its own fixed period; arrival times only jitter. Differentiate on
            // the nominal period, restart the filter after a gap.
            if let Some(p) = prev {
                if recv_s - p.recv_s < 2.5 * period {
                    for i in 0..n {
                        let raw = (s.q[i] - p.q[i]) / period;
                        s.qd[i] = p.qd[i] + alpha * (raw - p.qd[i]);
                    }
                }
            }
            shared.state.write(&s);
            prev = Some(s);
        }
    }
    shared.report_down.store(true, Ordering::Release);
}
