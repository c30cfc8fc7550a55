//! A virtual Robotiq FT300 on a pseudo-terminal: answers Modbus RTU reads of the wrench (180–185),
//! firmware (500–502), serial number (510–513) and production year (514), starts its 100 Hz
//! stream when 0x0200 is written to register 410, and stops it on the jam signal (a run of `0xFF`
//! bytes), as `robotiq_ft_sensor/src/rq_sensor_com.cpp` expects of the real sensor.
//!
//! The line is either a pty pair the emulator creates (`serialport::TTYPort::pair`, whose slave is
//! linked at the path given, so a driver opens that path), or an existing tty such as one end of
//! `socat -d -d pty,raw,echo=0 pty,raw,echo=0`.
//!
//! The wrench comes from a [`WrenchSource`]: a constant one with noise, or the virtual xArm's
//! simulated FT300 ([`SimulatedWrench`]), so that the virtual arm and sensor see the same contact.
//! Faults: bit flips and dropped bytes in the stream, a bias that drifts, axes that saturate.

use super::ft300_proto::{self as proto, RtuRequest};
use super::xarm_emulator::ArmCore;
use crate::rng::Rng;
use serialport::{SerialPort, TTYPort};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Where the wrench comes from, `[N; N·m]` in the sensor frame.
pub trait WrenchSource: Send {
    fn wrench(&mut self, t: f64) -> [f64; 6];

    /// Whether the source takes its samples on a clock of its own (the virtual arm's simulated
    /// FT300): the stream then sends each of them once, as soon as it exists, instead of sampling
    /// the source at `rate_hz`. A real FT300 sends a sample when it measures it; sampling a source
    /// that is itself sampled at 100 Hz on a second 100 Hz clock would add up to a period of delay
    /// and, as the two clocks slip, send some samples twice and skip others.
    fn clocked(&self) -> bool {
        false
    }

    /// A clocked source's first sample after number `after`, with its number, waiting up to
    /// `timeout` for it; `None` if there is none yet (or the source is not clocked).
    fn next_sample(&mut self, _after: u64, _timeout: Duration) -> Option<(u64, [f64; 6])> {
        None
    }
}

/// A constant wrench plus white noise.
#[derive(Debug, Clone)]
pub struct ConstantWrench {
    pub wrench: [f64; 6],
    pub force_noise_n: f64,
    pub torque_noise_n_m: f64,
    rng: Rng,
}

impl ConstantWrench {
    pub fn new(wrench: [f64; 6], force_noise_n: f64, torque_noise_n_m: f64, seed: u64) -> Self {
        Self {
            wrench,
            force_noise_n,
            torque_noise_n_m,
            rng: Rng::new(seed),
        }
    }
}

impl WrenchSource for ConstantWrench {
    fn wrench(&mut self, _t: f64) -> [f64; 6] {
        let mut w = self.wrench;
        for (i, x) in w.iter_mut().enumerate() {
            let s = if i < 3 {
                self.force_noise_n
            } else {
                self.torque_noise_n_m
            };
            if s > 0.0 {
                *x += s * self.rng.normal();
            }
        }
        w
    }
}

/// The virtual xArm's simulated FT300 (its bias, noise and quantisation included).
#[derive(Debug, Clone)]
pub struct SimulatedWrench(pub Arc<Mutex<ArmCore>>);

impl WrenchSource for SimulatedWrench {
    fn wrench(&mut self, _t: f64) -> [f64; 6] {
        self.0
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .ft300_wrench()
    }

    fn clocked(&self) -> bool {
        true
    }

    fn next_sample(&mut self, after: u64, timeout: Duration) -> Option<(u64, [f64; 6])> {
        let mut c = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if c.ft300_sample_number() <= after {
            let signal = c.sensor_signal();
            c = signal
                .wait_timeout(c, timeout)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        let k = c.ft300_sample_number();
        (k > after).then(|| (k, c.ft300_wrench()))
    }
}

/// Faults to inject into the stream.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Ft300Faults {
    /// Probability that a streamed byte has one bit flipped.
    pub bit_flip_per_byte: f64,
    /// Probability that a streamed byte is not sent.
    pub drop_per_byte: f64,
    /// Bias added to every force axis, growing at this rate, N/s.
    pub bias_drift_n_per_s: f64,
    /// Force axes whose magnitude exceeds this read as saturated (±32767 counts), N.
    pub saturate_above_n: Option<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Ft300EmulatorConfig {
    /// Where the line is: an existing tty to open, or a path at which to link a new pty's slave.
    pub pty: PathBuf,
    pub slave: u8,
    /// Stream rate of a source without a clock of its own; a clocked source ([`SimulatedWrench`])
    /// is streamed at its own sample rate (the simulated FT300's `sample_rate_hz`, 100 Hz).
    pub rate_hz: f64,
    /// `major.minor.patch` of the firmware text `"FTS-x.y.z"`.
    pub firmware: (u8, u8, u8),
    pub serial_number: u32,
    pub production_year: u16,
    pub faults: Ft300Faults,
    pub seed: u64,
}

impl Default for Ft300EmulatorConfig {
    fn default() -> Self {
        Self {
            pty: PathBuf::from("/tmp/ft300"),
            slave: proto::SLAVE,
            rate_hz: 100.0,
            firmware: (3, 0, 2),
            serial_number: 1234,
            production_year: 2026,
            faults: Ft300Faults::default(),
            seed: 1,
        }
    }
}

/// Counters of the virtual sensor.
#[derive(Debug, Default)]
pub struct Ft300Counters {
    pub requests: AtomicU64,
    pub frames: AtomicU64,
    pub streaming: AtomicBool,
    pub stops: AtomicU64,
}

/// The running virtual sensor; dropping it stops it and removes the link it made.
pub struct Ft300Emulator {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    link: Option<PathBuf>,
    path: PathBuf,
    counters: Arc<Ft300Counters>,
}

impl std::fmt::Debug for Ft300Emulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ft300Emulator")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

/// Jam bytes in a row that stop the stream.
const JAM_RUN: usize = 8;

struct Device {
    cfg: Ft300EmulatorConfig,
    source: Box<dyn WrenchSource>,
    rng: Rng,
    counters: Arc<Ft300Counters>,
    start: Instant,
    streaming: bool,
    jam_run: usize,
    rx: Vec<u8>,
    /// The number of the clocked source's last sample streamed.
    sent_sample: u64,
}

impl Device {
    fn wrench_counts(&mut self) -> [i16; 6] {
        let t = self.start.elapsed().as_secs_f64();
        let w = self.source.wrench(t);
        self.counts_of(t, w)
    }

    /// The device's counts of wrench `w` at time `t` (the bias drift and saturation applied).
    fn counts_of(&mut self, t: f64, mut w: [f64; 6]) -> [i16; 6] {
        for x in w.iter_mut().take(3) {
            *x += self.cfg.faults.bias_drift_n_per_s * t;
        }
        let mut c = proto::wrench_to_counts(&w);
        if let Some(limit) = self.cfg.faults.saturate_above_n {
            for i in 0..3 {
                if w[i].abs() > limit {
                    c[i] = proto::SATURATED_COUNTS * if w[i] < 0.0 { -1 } else { 1 };
                }
            }
        }
        c
    }

    fn register(&mut self, addr: u16) -> Option<u16> {
        let (maj, min, pat) = self.cfg.firmware;
        let sn = self.cfg.serial_number;
        Some(match addr {
            180..=185 => {
                let c = self.wrench_counts();
                c[(addr - 180) as usize] as u16
            }
            500 => u16::from_be_bytes([b'F', b'T']),
            501 => u16::from_be_bytes([b'S', maj]),
            502 => u16::from_be_bytes([min, pat]),
            510 => u16::from_be_bytes([b'F', b'T']),
            511 => u16::from_be_bytes([b'S', 0]),
            512 => (sn & 0xFFFF) as u16,
            513 => (sn >> 16) as u16,
            514 => self.cfg.production_year,
            _ => return None,
        })
    }

    /// Answers the requests in `rx`; returns the replies to send.
    fn answer(&mut self, out: &mut Vec<u8>) {
        let mut buf = [0u8; proto::MAX_RTU];
        loop {
            let parsed = match proto::parse_request(&self.rx) {
                Ok(Some((req, used))) => Some((req_owned(&req), used)),
                Ok(None) => None,
                Err(_) => {
                    self.rx.remove(0);
                    continue;
                }
            };
            let Some((req, used)) = parsed else {
                break;
            };
            self.rx.drain(..used);
            self.counters.requests.fetch_add(1, Ordering::Relaxed);
            let n = match req {
                Req::Read { slave, addr, count } if slave == self.cfg.slave => {
                    if count == 0 || count > proto::MAX_READ_REGS {
                        proto::encode_exception(
                            &mut buf,
                            slave,
                            proto::FC_READ_HOLDING,
                            proto::exception::ILLEGAL_VALUE,
                        )
                    } else {
                        let mut vals = Vec::with_capacity(count as usize);
                        for a in addr..addr.saturating_add(count) {
                            match self.register(a) {
                                Some(v) => vals.push(v),
                                None => break,
                            }
                        }
                        if vals.len() == count as usize {
                            proto::encode_read_reply(&mut buf, slave, &vals)
                        } else {
                            proto::encode_exception(
                                &mut buf,
                                slave,
                                proto::FC_READ_HOLDING,
                                proto::exception::ILLEGAL_ADDRESS,
                            )
                        }
                    }
                }
                Req::Write {
                    slave,
                    addr,
                    count,
                    value,
                } if slave == self.cfg.slave => {
                    if addr == proto::reg::OUTPUT_SELECT
                        && count == 1
                        && value == Some(proto::STREAM_START)
                    {
                        self.streaming = true;
                        self.counters.streaming.store(true, Ordering::Release);
                        self.jam_run = 0;
                        proto::encode_write_reply(&mut buf, slave, addr, count)
                    } else {
                        proto::encode_exception(
                            &mut buf,
                            slave,
                            proto::FC_WRITE_MULTIPLE,
                            proto::exception::ILLEGAL_ADDRESS,
                        )
                    }
                }
                Req::Other { slave, function } if slave == self.cfg.slave => {
                    proto::encode_exception(
                        &mut buf,
                        slave,
                        function,
                        proto::exception::ILLEGAL_FUNCTION,
                    )
                }
                // Another slave's request: not ours to answer.
                _ => continue,
            };
            if let Ok(n) = n {
                out.extend_from_slice(&buf[..n]);
            }
        }
    }

    /// Bytes received while streaming: only a run of jam bytes matters.
    fn listen_for_jam(&mut self, bytes: &[u8]) {
        for &b in bytes {
            if b == proto::JAM_BYTE {
                self.jam_run += 1;
                if self.jam_run >= JAM_RUN && self.streaming {
                    self.streaming = false;
                    self.counters.streaming.store(false, Ordering::Release);
                    self.counters.stops.fetch_add(1, Ordering::Relaxed);
                }
            } else {
                self.jam_run = 0;
            }
        }
    }

    /// One stream frame of the source sampled now, with the byte faults applied.
    fn frame(&mut self, out: &mut Vec<u8>) {
        let counts = self.wrench_counts();
        self.frame_of(counts, out);
    }

    /// One stream frame of `counts`, with the byte faults applied.
    fn frame_of(&mut self, counts: [i16; 6], out: &mut Vec<u8>) {
        let mut f = [0u8; proto::STREAM_FRAME_LEN];
        proto::encode_stream_frame(&mut f, &counts);
        let faults = self.cfg.faults.clone();
        for mut b in f {
            if faults.drop_per_byte > 0.0 && self.rng.uniform() < faults.drop_per_byte {
                continue;
            }
            if faults.bit_flip_per_byte > 0.0 && self.rng.uniform() < faults.bit_flip_per_byte {
                b ^= 1 << self.rng.below(8);
            }
            out.push(b);
        }
        self.counters.frames.fetch_add(1, Ordering::Relaxed);
    }
}

#[derive(Debug, Clone, Copy)]
enum Req {
    Read {
        slave: u8,
        addr: u16,
        count: u16,
    },
    Write {
        slave: u8,
        addr: u16,
        count: u16,
        value: Option<u16>,
    },
    Other {
        slave: u8,
        function: u8,
    },
}

fn req_owned(r: &RtuRequest<'_>) -> Req {
    match *r {
        RtuRequest::Read { slave, addr, count } => Req::Read { slave, addr, count },
        RtuRequest::Write {
            slave,
            addr,
            count,
            data,
        } => Req::Write {
            slave,
            addr,
            count,
            value: (data.len() == 2).then(|| u16::from_be_bytes([data[0], data[1]])),
        },
        RtuRequest::Other { slave, function } => Req::Other { slave, function },
    }
}

fn is_timeout(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted
    )
}

impl Ft300Emulator {
    /// Starts the virtual sensor on `cfg.pty`.
    pub fn start(cfg: Ft300EmulatorConfig, source: Box<dyn WrenchSource>) -> io::Result<Self> {
        if !(cfg.rate_hz > 0.0 && cfg.rate_hz <= 1000.0) {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "rate_hz must be in (0, 1000]",
            ));
        }
        let (port, keep, link, path): (
            Box<dyn SerialPort>,
            Option<TTYPort>,
            Option<PathBuf>,
            PathBuf,
        ) = if is_tty(&cfg.pty) {
            let p = serialport::new(cfg.pty.to_string_lossy(), proto::BAUD)
                .timeout(Duration::from_millis(2))
                .open()
                .map_err(io::Error::other)?;
            (p, None, None, cfg.pty.clone())
        } else {
            let (mut master, slave) = TTYPort::pair().map_err(io::Error::other)?;
            master
                .set_timeout(Duration::from_millis(2))
                .map_err(io::Error::other)?;
            let slave_name = slave
                .name()
                .ok_or_else(|| io::Error::other("the pty has no name"))?;
            if cfg.pty.symlink_metadata().is_ok() {
                std::fs::remove_file(&cfg.pty)?;
            }
            std::os::unix::fs::symlink(&slave_name, &cfg.pty)?;
            // The slave stays open here so that the master never reads a hang-up while no
            // driver has the line open.
            (
                Box::new(master),
                Some(slave),
                Some(cfg.pty.clone()),
                cfg.pty.clone(),
            )
        };
        let counters = Arc::new(Ft300Counters::default());
        let stop = Arc::new(AtomicBool::new(false));
        let mut dev = Device {
            rng: Rng::new(cfg.seed),
            cfg,
            source,
            counters: Arc::clone(&counters),
            start: Instant::now(),
            streaming: false,
            jam_run: 0,
            rx: Vec::with_capacity(512),
            sent_sample: 0,
        };
        let stop2 = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("ft300-emu".into())
            .spawn(move || serve(port, keep, &mut dev, &stop2))?;
        Ok(Self {
            stop,
            thread: Some(thread),
            link,
            path,
            counters,
        })
    }

    /// The path a driver opens.
    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn counters(&self) -> &Ft300Counters {
        &self.counters
    }

    pub fn shutdown(mut self) {
        self.stop_now();
    }

    fn stop_now(&mut self) {
        self.stop.store(true, Ordering::Release);
        if let Some(h) = self.thread.take() {
            let _ = h.join();
        }
        if let Some(l) = self.link.take() {
            let _ = std::fs::remove_file(l);
        }
    }
}

impl Drop for Ft300Emulator {
    fn drop(&mut self) {
        self.stop_now();
    }
}

fn is_tty(p: &Path) -> bool {
    use std::os::unix::fs::FileTypeExt;
    std::fs::metadata(p).is_ok_and(|m| m.file_type().is_char_device())
}

fn serve(
    mut port: Box<dyn SerialPort>,
    _keep: Option<TTYPort>,
    dev: &mut Device,
    stop: &AtomicBool,
) {
    let period = Duration::from_secs_f64(1.0 / dev.cfg.rate_hz);
    let clocked = dev.source.clocked();
    let line_wait = Duration::from_millis(2);
    let mut next = Instant::now();
    let mut buf = [0u8; 512];
    let mut out = Vec::with_capacity(512);
    // Whether the port's reads return at once (streaming a clocked source: the wait is on the
    // source's next sample instead).
    let mut polling = false;
    while !stop.load(Ordering::Acquire) {
        let stream_samples = clocked && dev.streaming;
        if stream_samples != polling {
            let wait = if stream_samples {
                Duration::ZERO
            } else {
                line_wait
            };
            if port.set_timeout(wait).is_ok() {
                polling = stream_samples;
            }
        }
        if stream_samples {
            if dev.sent_sample == 0 {
                // Streaming starts with the sample the source has now.
                dev.sent_sample = dev
                    .source
                    .next_sample(0, Duration::ZERO)
                    .map_or(0, |(k, _)| k.saturating_sub(1));
            }
            if let Some((k, w)) = dev.source.next_sample(dev.sent_sample, line_wait) {
                dev.sent_sample = k;
                let t = dev.start.elapsed().as_secs_f64();
                let counts = dev.counts_of(t, w);
                out.clear();
                dev.frame_of(counts, &mut out);
                // A reader that does not read fills the pty: drop frames rather than block.
                let _ = port.write_all(&out);
            }
        }
        match port.read(&mut buf) {
            Ok(n) if n > 0 => {
                if dev.streaming {
                    dev.listen_for_jam(&buf[..n]);
                } else {
                    // Jam bytes sent while the stream is already off are line noise to Modbus.
                    for &b in &buf[..n] {
                        if b != proto::JAM_BYTE || !dev.rx.is_empty() {
                            dev.rx.push(b);
                        }
                    }
                    if dev.rx.len() > 4096 {
                        dev.rx.clear();
                    }
                    out.clear();
                    dev.answer(&mut out);
                    if !out.is_empty() && port.write_all(&out).is_err() {
                        std::thread::sleep(Duration::from_millis(5));
                    }
                }
            }
            Ok(_) => {}
            Err(e) if is_timeout(&e) => {}
            // EIO on a master whose slave is closed, or a socat end that went away: wait.
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
        if !dev.streaming {
            dev.sent_sample = 0;
            next = Instant::now();
        } else if stream_samples {
            next = Instant::now();
        } else if Instant::now() >= next {
            out.clear();
            dev.frame(&mut out);
            // A reader that does not read fills the pty: drop frames rather than block.
            let _ = port.write_all(&out);
            next += period;
            if next < Instant::now() {
                next = Instant::now() + period;
            }
        }
    }
}
