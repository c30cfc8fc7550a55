//! The Robotiq FT300 driver: a [`ForceSensor`] over the sensor's serial line (Modbus RTU at 19200
//! baud 8N1, slave 9, then its 100 Hz data stream). Codecs in [`super::ft300_proto`].
//!
//! `configure` stops a stream left running (the jam signal, `0xFF` bytes, repeated until the line
//! is quiet), reads the firmware version (the first byte must be `'F'`) and the serial number,
//! starts the stream (FC16 writing `0x0200` to register 410) and starts the reader thread, which
//! parses frames and publishes each sample with its arrival time into a [`SeqSlot`]. `read`
//! only copies that slot: no valid frame for 30 ms is [`CycleStatus::Disconnected`], a saturated
//! axis [`CycleStatus::InvalidData`], the same sample as last cycle [`CycleStatus::Stale`].
//!
//! Zeroing happens on the host ([`Ft300Driver::zero`]): the average of a number of samples is
//! subtracted from every later one, as Robotiq's own driver does (`rq_com_do_zero_force_flag`, but
//! averaged rather than one sample).

use super::ft300_proto::{self as proto, StreamParser};
use super::slot::{word_to_f64, SeqSlot, Words};
use crate::bounds::OutOfRange;
use crate::hardware::{CycleStatus, ForceSensor, HardwareError, WrenchSample};
use nalgebra::Vector6;
use serialport::SerialPort;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The sensor's serial line and the driver's timing (the `[hardware]` table's FT300 part).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Ft300Config {
    pub serial_port: PathBuf,
    pub baud: u32,
    pub slave: u8,
    /// No valid frame for this long is a fault, s.
    pub stale_s: f64,
    /// How long a Modbus request waits for its reply, s.
    pub reply_timeout_s: f64,
    /// The line is "quiet" (the stream stopped) after this long without a byte, s (Robotiq: 80 ms).
    pub quiet_s: f64,
    /// Samples averaged by `configure` to zero the sensor (0: no zeroing at configure).
    pub zero_samples: usize,
}

impl Default for Ft300Config {
    fn default() -> Self {
        Self {
            serial_port: PathBuf::from("/dev/ttyUSB0"),
            baud: proto::BAUD,
            slave: proto::SLAVE,
            stale_s: 0.030,
            reply_timeout_s: 0.5,
            quiet_s: 0.080,
            zero_samples: 0,
        }
    }
}

impl Ft300Config {
    pub fn validate(&self) -> Result<(), Ft300ConfigError> {
        if self.serial_port.as_os_str().is_empty() {
            return Err(Ft300ConfigError::NoSerialPort);
        }
        for (name, v, lo, hi) in [
            ("stale_s", self.stale_s, 0.011, 10.0),
            ("reply_timeout_s", self.reply_timeout_s, 0.01, 10.0),
            ("quiet_s", self.quiet_s, 0.005, 10.0),
        ] {
            OutOfRange::check("", name, v, lo, hi)?;
        }
        if self.zero_samples > 10_000 {
            return Err(Ft300ConfigError::ZeroSamples(self.zero_samples));
        }
        Ok(())
    }
}

/// Why an [`Ft300Config`] is not usable (fields named as in the `[hardware.ft300]` table).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Ft300ConfigError {
    #[error("serial_port: must name a serial device")]
    NoSerialPort,
    #[error(transparent)]
    Range(#[from] OutOfRange),
    #[error("zero_samples: {0} is above 10000")]
    ZeroSamples(usize),
}

/// One decoded frame with its arrival time.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sample {
    recv_s: f64,
    seq: u64,
    counts: [i16; 6],
}

impl Words<3> for Sample {
    fn to_words(&self, out: &mut [u64; 3]) {
        out[0] = self.recv_s.to_bits();
        // Word 1: the sequence (below 2^32: 497 days at 100 Hz) and counts 4, 5; word 2: counts 0–3.
        out[1] = (self.seq & 0xFFFF_FFFF)
            | (u64::from(self.counts[4] as u16) << 32)
            | (u64::from(self.counts[5] as u16) << 48);
        let mut packed = 0u64;
        for (i, c) in self.counts[..4].iter().enumerate() {
            packed |= u64::from(*c as u16) << (16 * i);
        }
        out[2] = packed;
    }
    fn from_words(w: &[u64; 3]) -> Self {
        let mut counts = [0i16; 6];
        for (i, c) in counts[..4].iter_mut().enumerate() {
            *c = ((w[2] >> (16 * i)) & 0xFFFF) as u16 as i16;
        }
        counts[4] = ((w[1] >> 32) & 0xFFFF) as u16 as i16;
        counts[5] = ((w[1] >> 48) & 0xFFFF) as u16 as i16;
        Sample {
            recv_s: word_to_f64(w[0]),
            seq: w[1] & 0xFFFF_FFFF,
            counts,
        }
    }
}

#[derive(Debug, Default)]
struct Shared {
    sample: SeqSlot<3>,
    stop: AtomicBool,
    down: AtomicBool,
    frames: AtomicU64,
    crc_errors: AtomicU64,
    skipped: AtomicU64,
}

/// Stream statistics: frames accepted, header matches with a bad CRC, bytes skipped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamStats {
    pub frames: u64,
    pub crc_errors: u64,
    pub skipped: u64,
}

fn connect_err(reason: impl std::fmt::Display) -> HardwareError {
    HardwareError::Connect {
        device: "FT300".into(),
        reason: reason.to_string(),
    }
}

fn refused(reason: impl std::fmt::Display) -> HardwareError {
    HardwareError::Refused {
        device: "FT300".into(),
        reason: reason.to_string(),
    }
}

fn other(reason: impl std::fmt::Display) -> HardwareError {
    HardwareError::Other {
        device: "FT300".into(),
        reason: reason.to_string(),
    }
}

/// The FT300 as a [`ForceSensor`].
pub struct Ft300Driver {
    cfg: Ft300Config,
    epoch: Instant,
    shared: Arc<Shared>,
    port: Option<Box<dyn SerialPort>>,
    reader: Option<JoinHandle<Box<dyn SerialPort>>>,
    offset: [f64; 6],
    last_seq: u64,
    firmware: String,
    serial_number: String,
}

impl std::fmt::Debug for Ft300Driver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ft300Driver")
            .field("serial_port", &self.cfg.serial_port)
            .field("firmware", &self.firmware)
            .field("serial_number", &self.serial_number)
            .finish_non_exhaustive()
    }
}

impl Ft300Driver {
    pub fn new(cfg: Ft300Config) -> Result<Self, HardwareError> {
        cfg.validate().map_err(refused)?;
        Ok(Self {
            cfg,
            epoch: Instant::now(),
            shared: Arc::new(Shared::default()),
            port: None,
            reader: None,
            offset: [0.0; 6],
            last_seq: 0,
            firmware: String::new(),
            serial_number: String::new(),
        })
    }

    /// Firmware version as Robotiq's driver formats it (`"FTS-3.0.2"`), read at `configure`.
    pub fn firmware(&self) -> &str {
        &self.firmware
    }

    /// Serial number as Robotiq's driver formats it (`"FTS-1234"`), read at `configure`.
    pub fn serial_number(&self) -> &str {
        &self.serial_number
    }

    /// The offset that [`Self::zero`] measured, `[N; N·m]`.
    pub fn offset(&self) -> [f64; 6] {
        self.offset
    }

    pub fn stream_stats(&self) -> StreamStats {
        StreamStats {
            frames: self.shared.frames.load(Ordering::Relaxed),
            crc_errors: self.shared.crc_errors.load(Ordering::Relaxed),
            skipped: self.shared.skipped.load(Ordering::Relaxed),
        }
    }

    fn port(&mut self) -> Result<&mut Box<dyn SerialPort>, HardwareError> {
        self.stop_reader();
        self.port
            .as_mut()
            .ok_or_else(|| other("not configured: call configure first"))
    }

    fn stop_reader(&mut self) {
        if let Some(h) = self.reader.take() {
            self.shared.stop.store(true, Ordering::Release);
            if let Ok(p) = h.join() {
                self.port = Some(p);
            }
            self.shared.stop.store(false, Ordering::Release);
        }
    }

    /// Sends the jam signal until the line stays quiet for `quiet_s` (at most 20 tries).
    fn stop_stream(&mut self) -> Result<(), HardwareError> {
        let quiet = Duration::from_secs_f64(self.cfg.quiet_s);
        let port = self.port()?;
        let jam = [proto::JAM_BYTE; proto::JAM_LEN];
        let mut buf = [0u8; 256];
        for _ in 0..20 {
            port.write_all(&jam).map_err(other)?;
            let _ = port.flush();
            // Listen: quiet means no byte for `quiet`; give up on this try after 0.5 s.
            let t0 = Instant::now();
            let mut last_byte = Instant::now();
            loop {
                match port.read(&mut buf) {
                    Ok(n) if n > 0 => last_byte = Instant::now(),
                    Ok(_) => {}
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                    Err(e) => return Err(other(e)),
                }
                if last_byte.elapsed() >= quiet {
                    let _ = port.clear(serialport::ClearBuffer::Input);
                    return Ok(());
                }
                if t0.elapsed() > Duration::from_millis(500) {
                    break;
                }
            }
        }
        Err(refused("the stream does not stop: is this an FT300?"))
    }

    /// A FC03 read of `count` registers.
    fn read_registers(&mut self, addr: u16, count: u16) -> Result<Vec<u16>, HardwareError> {
        let slave = self.cfg.slave;
        let timeout = Duration::from_secs_f64(self.cfg.reply_timeout_s);
        let port = self.port()?;
        let mut req = [0u8; 8];
        proto::encode_read_request(&mut req, slave, addr, count).map_err(other)?;
        port.write_all(&req).map_err(other)?;
        let mut buf = Vec::with_capacity(proto::MAX_RTU);
        let mut chunk = [0u8; 256];
        let mut values = vec![0u16; count as usize];
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            match port.read(&mut chunk) {
                Ok(n) => buf.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => return Err(other(e)),
            }
            match proto::find_read_reply(&buf, slave, count, &mut values) {
                Ok(Some(_)) => return Ok(values),
                Ok(None) => {}
                Err(e) => return Err(refused(format!("read of register {addr}: {e}"))),
            }
        }
        Err(other(format!("no reply to the read of register {addr}")))
    }

    /// Starts the stream; returns the bytes that followed the reply (the stream's first bytes).
    fn start_stream(&mut self) -> Result<Vec<u8>, HardwareError> {
        let slave = self.cfg.slave;
        let timeout = Duration::from_secs_f64(self.cfg.reply_timeout_s);
        let port = self.port()?;
        let mut req = [0u8; 16];
        let n = proto::encode_write_request(
            &mut req,
            slave,
            proto::reg::OUTPUT_SELECT,
            &[proto::STREAM_START],
        )
        .map_err(other)?;
        port.write_all(&req[..n]).map_err(other)?;
        let mut buf = Vec::new();
        let mut chunk = [0u8; 256];
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            match port.read(&mut chunk) {
                Ok(n) => buf.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) => return Err(other(e)),
            }
            match proto::find_write_reply(&buf, slave, proto::reg::OUTPUT_SELECT, 1) {
                Ok(Some(end)) => return Ok(buf[end..].to_vec()),
                Ok(None) => {}
                Err(e) => return Err(refused(format!("start of the stream: {e}"))),
            }
        }
        Err(other("no reply to the start of the stream"))
    }

    /// Zeroes the sensor on the host: waits for `samples` new samples (at most `samples × 30 ms`
    /// plus a second), averages them and subtracts the average from every later reading.
    pub fn zero(&mut self, samples: usize) -> Result<[f64; 6], HardwareError> {
        if samples == 0 {
            self.offset = [0.0; 6];
            return Ok(self.offset);
        }
        let mut sum = [0.0; 6];
        let mut got = 0usize;
        let mut seen = 0u64;
        let deadline = Instant::now() + Duration::from_secs_f64(1.0 + 0.03 * samples as f64);
        while got < samples {
            if Instant::now() > deadline || self.shared.down.load(Ordering::Acquire) {
                return Err(other(format!(
                    "only {got} of {samples} samples to zero with"
                )));
            }
            if let Some((s, g)) = self.shared.sample.try_read::<Sample>() {
                if g != seen {
                    seen = g;
                    let w = proto::counts_to_wrench(&s.counts);
                    for i in 0..6 {
                        sum[i] += w[i];
                    }
                    got += 1;
                    continue;
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        self.offset = sum.map(|x| x / samples as f64);
        Ok(self.offset)
    }
}

impl Drop for Ft300Driver {
    fn drop(&mut self) {
        self.stop_reader();
    }
}

/// The reader thread: bytes in, samples out, until told to stop or the port fails.
fn reader_loop(
    mut port: Box<dyn SerialPort>,
    shared: Arc<Shared>,
    epoch: Instant,
    first: Vec<u8>,
) -> Box<dyn SerialPort> {
    let mut parser = StreamParser::new();
    let mut seq = 0u64;
    let mut buf = [0u8; 256];
    let feed = |bytes: &[u8], parser: &mut StreamParser, seq: &mut u64| {
        for &b in bytes {
            if let Some(counts) = parser.push(b) {
                *seq += 1;
                shared.sample.write(&Sample {
                    recv_s: epoch.elapsed().as_secs_f64(),
                    seq: *seq,
                    counts,
                });
            }
        }
        shared.frames.store(parser.frames, Ordering::Relaxed);
        shared
            .crc_errors
            .store(parser.crc_errors, Ordering::Relaxed);
        shared.skipped.store(parser.skipped, Ordering::Relaxed);
    };
    feed(&first, &mut parser, &mut seq);
    while !shared.stop.load(Ordering::Acquire) {
        match port.read(&mut buf) {
            Ok(n) => feed(&buf[..n], &mut parser, &mut seq),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
            Err(_) => {
                shared.down.store(true, Ordering::Release);
                std::thread::sleep(Duration::from_millis(20));
            }
        }
    }
    port
}

impl ForceSensor for Ft300Driver {
    fn configure(&mut self) -> Result<(), HardwareError> {
        self.stop_reader();
        self.port = None;
        self.shared = Arc::new(Shared::default());
        self.last_seq = 0;
        let path = self.cfg.serial_port.to_string_lossy().into_owned();
        let port = serialport::new(&path, self.cfg.baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::from_millis(10))
            .open()
            .map_err(|e| connect_err(format!("{path}: {e}")))?;
        self.port = Some(port);
        self.stop_stream()?;
        let fw = self.read_registers(proto::reg::FIRMWARE, 3)?;
        if (fw[0] >> 8) as u8 != b'F' {
            return Err(refused(format!(
                "{path} answers, but its firmware register reads {:#06x}: not an FT300",
                fw[0]
            )));
        }
        let byte = |r: u16, hi: bool| if hi { (r >> 8) as u8 } else { (r & 0xFF) as u8 };
        self.firmware = format!(
            "{}{}{}-{}.{}.{}",
            byte(fw[0], true) as char,
            byte(fw[0], false) as char,
            byte(fw[1], true) as char,
            byte(fw[1], false),
            byte(fw[2], true),
            byte(fw[2], false)
        );
        let sn = self.read_registers(proto::reg::SERIAL, 4)?;
        let number = (u32::from(sn[3]) << 16) | u32::from(sn[2]);
        self.serial_number = format!(
            "{}{}{}-{number:04}",
            byte(sn[0], true) as char,
            byte(sn[0], false) as char,
            byte(sn[1], true) as char
        );
        let first = self.start_stream()?;
        let port = self.port.take().ok_or_else(|| other("port lost"))?;
        let shared = Arc::clone(&self.shared);
        let epoch = self.epoch;
        self.reader = Some(
            std::thread::Builder::new()
                .name("ft300-reader".into())
                .spawn(move || reader_loop(port, shared, epoch, first))
                .map_err(other)?,
        );
        let t0 = Instant::now();
        while self.shared.sample.generation() == 0 {
            if t0.elapsed() > Duration::from_millis(500) {
                return Err(connect_err("the stream started but no valid frame arrived"));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        if self.cfg.zero_samples > 0 {
            self.zero(self.cfg.zero_samples)?;
        }
        Ok(())
    }

    /// Stops the stream (the sensor answers Modbus again) and closes the port.
    fn deactivate(&mut self) -> Result<(), HardwareError> {
        self.stop_reader();
        if self.port.is_some() {
            let r = self.stop_stream();
            self.port = None;
            r?;
        }
        Ok(())
    }

    fn read(&mut self, t: f64, sample: &mut WrenchSample) -> CycleStatus {
        if self.shared.down.load(Ordering::Acquire) {
            return CycleStatus::Disconnected;
        }
        let Some((s, _)) = self.shared.sample.try_read::<Sample>() else {
            return if self.last_seq == 0 {
                CycleStatus::Disconnected
            } else {
                CycleStatus::Stale
            };
        };
        let age = self.epoch.elapsed().as_secs_f64() - s.recv_s;
        if age > self.cfg.stale_s {
            return CycleStatus::Disconnected;
        }
        let w = proto::counts_to_wrench(&s.counts);
        sample.t = t - age;
        sample.seq = s.seq;
        sample.wrench = Vector6::from_fn(|i, _| w[i] - self.offset[i]);
        if s.counts
            .iter()
            .any(|&c| c == proto::SATURATED_COUNTS || c == -proto::SATURATED_COUNTS)
        {
            return CycleStatus::InvalidData;
        }
        if s.seq == self.last_seq {
            return CycleStatus::Stale;
        }
        self.last_seq = s.seq;
        CycleStatus::Ok
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_survive_the_slot() {
        let s = Sample {
            recv_s: 2.25,
            seq: 77,
            counts: [1, -2, i16::MAX, i16::MIN, 300, -30000],
        };
        let slot = SeqSlot::<3>::new();
        slot.write(&s);
        assert_eq!(slot.try_read::<Sample>().map(|x| x.0), Some(s));
    }

    #[test]
    fn config_checks() {
        assert!(Ft300Config::default().validate().is_ok());
        let c = Ft300Config {
            stale_s: 0.001,
            ..Ft300Config::default()
        };
        assert!(c.validate().is_err());
    }
}
