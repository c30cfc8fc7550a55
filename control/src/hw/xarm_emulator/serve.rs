//! The virtual arm's connections: the listeners, the command channel (one request, one reply, as
//! the vendor's SDK and the driver speak it) and the report channels (the arm's state at its report
//! rate), each served on a thread of its own around the shared [`ArmCore`].

use super::*;

pub(super) fn lock(core: &Mutex<ArmCore>) -> MutexGuard<'_, ArmCore> {
    core.lock().unwrap_or_else(|e| e.into_inner())
}

pub(super) enum Listener {
    Tcp(TcpListener),
    Unix(UnixListener, PathBuf),
}

impl Listener {
    pub(super) fn accept(&self) -> io::Result<Conn> {
        match self {
            Listener::Tcp(l) => {
                let (s, _) = l.accept()?;
                s.set_nonblocking(false)?;
                s.set_nodelay(true)?;
                Ok(Conn::Tcp(s))
            }
            Listener::Unix(l, _) => {
                let (s, _) = l.accept()?;
                s.set_nonblocking(false)?;
                Ok(Conn::Unix(s))
            }
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Channel {
    Command,
    Real,
    Rich,
}

/// Binds a Unix socket, replacing a stale file but never one a live server answers on.
pub(super) fn bind_unix(path: &PathBuf) -> io::Result<UnixListener> {
    if path.exists() {
        if std::os::unix::net::UnixStream::connect(path).is_ok() {
            return Err(io::Error::new(
                io::ErrorKind::AddrInUse,
                format!("{} is served by another process", path.display()),
            ));
        }
        std::fs::remove_file(path)?;
    }
    UnixListener::bind(path)
}

pub(super) fn serve_commands(
    mut conn: Conn,
    core: &Mutex<ArmCore>,
    stop: &AtomicBool,
    faults: &XArmFaults,
    drops: &AtomicU64,
) {
    let mut asm = FrameAssembler::new(FrameKind::Command);
    let mut frame = vec![0u8; MAX_FRAME];
    let mut data = vec![0u8; 512];
    let mut out = vec![0u8; MAX_FRAME];
    if conn
        .set_read_timeout(Some(Duration::from_millis(50)))
        .is_err()
    {
        return;
    }
    while !stop.load(Ordering::Acquire) {
        match conn.read(asm.spare()) {
            Ok(0) => return,
            Ok(k) => asm.filled(k),
            Err(e) if net::is_timeout(&e) => continue,
            Err(_) => return,
        }
        loop {
            let n = match asm.next_frame(&mut frame) {
                Ok(Some(n)) => n,
                Ok(None) => break,
                // A corrupt stream cannot be resynchronised: drop the client, as the arm would.
                Err(_) => return,
            };
            let Ok(req) = proto::parse_request(&frame[..n]) else {
                return;
            };
            let len = if req.prot_id == proto::PROTOCOL_HEARTBEAT {
                out[..n].copy_from_slice(&frame[..n]);
                n
            } else {
                let (status, len) = if faults.refuse_registers.contains(&req.register) {
                    (proto::status::INVALID | proto::status::WARNING, 0)
                } else {
                    let Answer::Reply { status, len } =
                        lock(core).handle(req.register, req.params, &mut data);
                    (status, len)
                };
                match proto::encode_reply(
                    &mut out,
                    req.trans_id,
                    req.prot_id,
                    req.register,
                    status,
                    &data[..len],
                ) {
                    Ok(l) => l,
                    Err(_) => return,
                }
            };
            if faults.drop_reply_every > 0 {
                let k = drops.fetch_add(1, Ordering::Relaxed) + 1;
                if k % u64::from(faults.drop_reply_every) == 0 {
                    continue;
                }
            }
            if faults.reply_delay_s > 0.0 {
                std::thread::sleep(Duration::from_secs_f64(faults.reply_delay_s));
            }
            if conn.write_all(&out[..len]).is_err() {
                return;
            }
        }
    }
}

pub(super) fn serve_reports(
    mut conn: Conn,
    core: &Mutex<ArmCore>,
    stop: &AtomicBool,
    faults: &XArmFaults,
    ch: Channel,
    start: Instant,
    mut rng: Rng,
) {
    let period = Duration::from_secs_f64(if ch == Channel::Real { 0.01 } else { 0.2 });
    let mut real = [0u8; REAL_REPORT_LEN];
    let mut rich = [0u8; RICH_REPORT_LEN];
    let _ = conn.set_write_timeout(Some(Duration::from_millis(500)));
    let mut deadline = Instant::now();
    while !stop.load(Ordering::Acquire) {
        let silent = faults
            .reports_stop_after_s
            .is_some_and(|s| start.elapsed().as_secs_f64() > s);
        if !silent {
            let bytes: &[u8] = {
                let c = lock(core);
                let r = c.report();
                if ch == Channel::Real {
                    proto::encode_real_report(&mut real, &r);
                    &real
                } else {
                    proto::encode_rich_report(&mut rich, &r, &c.rich_info());
                    &rich
                }
            };
            if faults.report_jitter_s > 0.0 {
                std::thread::sleep(Duration::from_secs_f64(
                    rng.uniform() * faults.report_jitter_s,
                ));
            }
            if conn.write_all(bytes).is_err() {
                return;
            }
        }
        deadline += period;
        let now = Instant::now();
        if deadline > now {
            std::thread::sleep(deadline - now);
        } else {
            deadline = now;
        }
    }
}
