//! The Robotiq FT300's serial protocol: Modbus RTU requests and replies, CRC-16/Modbus, and the
//! 100 Hz data stream with a parser that resynchronises after corrupt or lost bytes. Pure codecs,
//! shared by the driver ([`super::ft300_driver`]) and the virtual sensor
//! (`super::ft300_emulator`); nothing here does I/O or allocates.
//!
//! Checked against Robotiq's own Linux driver (`robotiq_ft_sensor/src/rq_sensor_com.cpp` of the ROS
//! `robotiq` package): slave 9 at 19200 baud 8N1; FC03 reads of the firmware version (500, the first
//! byte `'F'`), serial number (510), production year (514) and the wrench (180–185, int16, N/100
//! and N·m/1000); the stream selected by FC16 writing `0x0200` to register 410; stream frames of
//! 16 bytes, `0x20 0x4E`, six int16 little-endian, CRC-16/Modbus little-endian over bytes 0–13; the
//! stream stopped by a "jam signal" of `0xFF` bytes, repeated until the line is quiet.
//!
//! Unlike that driver, the stream parser here never trusts a header match alone: a candidate
//! frame is taken only if its CRC matches, and otherwise the search moves on by one byte (not by a
//! frame), so a stream that lost or flipped bytes is back in step within two frames.

/// The FT300's Modbus slave address.
pub const SLAVE: u8 = 9;
pub const BAUD: u32 = 19_200;

pub const FC_READ_HOLDING: u8 = 0x03;
pub const FC_WRITE_MULTIPLE: u8 = 0x10;

/// Registers.
pub mod reg {
    /// Fx, Fy, Fz (N/100), Mx, My, Mz (N·m/1000), int16.
    pub const WRENCH: u16 = 180;
    /// Writing `STREAM_START` here starts the data stream.
    pub const OUTPUT_SELECT: u16 = 410;
    /// Three registers: `"FT"`, `'S'` + major, minor + patch (`rq_sensor_com_read_info_high_lvl`).
    pub const FIRMWARE: u16 = 500;
    /// Four registers: three characters, then a 32-bit number (low word first).
    pub const SERIAL: u16 = 510;
    pub const PRODUCTION_YEAR: u16 = 514;
}

/// The value written to [`reg::OUTPUT_SELECT`] to start streaming.
pub const STREAM_START: u16 = 0x0200;
/// The jam byte that stops the stream.
pub const JAM_BYTE: u8 = 0xFF;
/// Bytes in one jam burst (as Robotiq's driver sends).
pub const JAM_LEN: usize = 50;

/// Stream frame: header, six int16, CRC.
pub const STREAM_FRAME_LEN: usize = 16;
pub const STREAM_HEADER: [u8; 2] = [0x20, 0x4E];
/// One count of a force axis, N.
pub const FORCE_N_PER_COUNT: f64 = 0.01;
/// One count of a torque axis, N·m.
pub const TORQUE_N_M_PER_COUNT: f64 = 0.001;
/// The counts a saturated axis reports.
pub const SATURATED_COUNTS: i16 = i16::MAX;

/// Modbus exception codes.
pub mod exception {
    pub const ILLEGAL_FUNCTION: u8 = 0x01;
    pub const ILLEGAL_ADDRESS: u8 = 0x02;
    pub const ILLEGAL_VALUE: u8 = 0x03;
}

/// The largest RTU frame (256 bytes by the Modbus spec).
pub const MAX_RTU: usize = 256;
/// Registers one FC03 may read (so that the reply fits [`MAX_RTU`]).
pub const MAX_READ_REGS: u16 = 125;

/// Why bytes are not a valid frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RtuError {
    #[error("the output buffer is too small")]
    BufferTooSmall,
    #[error("bad CRC")]
    Crc,
    #[error("not a frame for this slave and function")]
    Mismatch,
    #[error("the frame is truncated")]
    Truncated,
    #[error("the sensor answered with Modbus exception {0}")]
    Exception(u8),
    #[error("too many registers")]
    TooMany,
}

/// CRC-16/Modbus (reflected polynomial 0xA001, initial 0xFFFF), sent low byte first.
pub fn crc16(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in bytes {
        crc ^= u16::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xA001
            } else {
                crc >> 1
            };
        }
    }
    crc
}

fn append_crc(out: &mut [u8], n: usize) -> Result<usize, RtuError> {
    if out.len() < n + 2 {
        return Err(RtuError::BufferTooSmall);
    }
    let c = crc16(&out[..n]);
    out[n..n + 2].copy_from_slice(&c.to_le_bytes());
    Ok(n + 2)
}

/// Whether the last two bytes of `frame` are the CRC of the rest.
pub fn crc_ok(frame: &[u8]) -> bool {
    if frame.len() < 3 {
        return false;
    }
    let n = frame.len() - 2;
    crc16(&frame[..n]) == u16::from_le_bytes([frame[n], frame[n + 1]])
}

/// FC03 request: read `count` holding registers from `addr`. 8 bytes.
pub fn encode_read_request(
    out: &mut [u8],
    slave: u8,
    addr: u16,
    count: u16,
) -> Result<usize, RtuError> {
    if out.len() < 8 {
        return Err(RtuError::BufferTooSmall);
    }
    out[0] = slave;
    out[1] = FC_READ_HOLDING;
    out[2..4].copy_from_slice(&addr.to_be_bytes());
    out[4..6].copy_from_slice(&count.to_be_bytes());
    append_crc(out, 6)
}

/// FC16 request: write `values` from `addr`.
pub fn encode_write_request(
    out: &mut [u8],
    slave: u8,
    addr: u16,
    values: &[u16],
) -> Result<usize, RtuError> {
    let n = 7 + 2 * values.len();
    if values.len() > 123 {
        return Err(RtuError::TooMany);
    }
    if out.len() < n + 2 {
        return Err(RtuError::BufferTooSmall);
    }
    out[0] = slave;
    out[1] = FC_WRITE_MULTIPLE;
    out[2..4].copy_from_slice(&addr.to_be_bytes());
    out[4..6].copy_from_slice(&(values.len() as u16).to_be_bytes());
    out[6] = (2 * values.len()) as u8;
    for (i, v) in values.iter().enumerate() {
        out[7 + 2 * i..9 + 2 * i].copy_from_slice(&v.to_be_bytes());
    }
    append_crc(out, n)
}

/// FC03 reply with the register values.
pub fn encode_read_reply(out: &mut [u8], slave: u8, values: &[u16]) -> Result<usize, RtuError> {
    if values.len() > MAX_READ_REGS as usize {
        return Err(RtuError::TooMany);
    }
    let n = 3 + 2 * values.len();
    if out.len() < n + 2 {
        return Err(RtuError::BufferTooSmall);
    }
    out[0] = slave;
    out[1] = FC_READ_HOLDING;
    out[2] = (2 * values.len()) as u8;
    for (i, v) in values.iter().enumerate() {
        out[3 + 2 * i..5 + 2 * i].copy_from_slice(&v.to_be_bytes());
    }
    append_crc(out, n)
}

/// FC16 reply: the echo of address and count. 8 bytes.
pub fn encode_write_reply(
    out: &mut [u8],
    slave: u8,
    addr: u16,
    count: u16,
) -> Result<usize, RtuError> {
    if out.len() < 8 {
        return Err(RtuError::BufferTooSmall);
    }
    out[0] = slave;
    out[1] = FC_WRITE_MULTIPLE;
    out[2..4].copy_from_slice(&addr.to_be_bytes());
    out[4..6].copy_from_slice(&count.to_be_bytes());
    append_crc(out, 6)
}

/// Exception reply. 5 bytes.
pub fn encode_exception(
    out: &mut [u8],
    slave: u8,
    function: u8,
    code: u8,
) -> Result<usize, RtuError> {
    if out.len() < 5 {
        return Err(RtuError::BufferTooSmall);
    }
    out[0] = slave;
    out[1] = function | 0x80;
    out[2] = code;
    append_crc(out, 3)
}

/// A request as the sensor sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtuRequest<'a> {
    Read {
        slave: u8,
        addr: u16,
        count: u16,
    },
    /// `data`: the register values, big-endian pairs.
    Write {
        slave: u8,
        addr: u16,
        count: u16,
        data: &'a [u8],
    },
    /// A well-formed frame (valid CRC) of a function the sensor does not implement.
    Other {
        slave: u8,
        function: u8,
    },
}

/// Finds the request at the start of `buf`: `Ok(Some((request, consumed)))`, `Ok(None)` if more
/// bytes are needed, or `Err` if `buf[0]` cannot start a valid request (the caller drops one byte
/// and tries again).
pub fn parse_request(buf: &[u8]) -> Result<Option<(RtuRequest<'_>, usize)>, RtuError> {
    if buf.len() < 2 {
        return Ok(None);
    }
    let slave = buf[0];
    let function = buf[1];
    let n = match function {
        FC_READ_HOLDING => 8,
        FC_WRITE_MULTIPLE => {
            if buf.len() < 7 {
                return Ok(None);
            }
            9 + buf[6] as usize
        }
        _ => 4,
    };
    if buf.len() < n {
        return Ok(None);
    }
    let frame = &buf[..n];
    if !crc_ok(frame) {
        return Err(RtuError::Crc);
    }
    let addr = u16::from_be_bytes([frame[2], frame[3]]);
    let count = if n >= 6 {
        u16::from_be_bytes([frame[4], frame[5]])
    } else {
        0
    };
    let req = match function {
        FC_READ_HOLDING => RtuRequest::Read { slave, addr, count },
        FC_WRITE_MULTIPLE => {
            let data = &frame[7..n - 2];
            if data.len() != 2 * count as usize {
                return Err(RtuError::Mismatch);
            }
            RtuRequest::Write {
                slave,
                addr,
                count,
                data,
            }
        }
        _ => RtuRequest::Other { slave, function },
    };
    Ok(Some((req, n)))
}

/// Looks in `buf` for the reply to a FC03 read of `count` registers (stray bytes before it, e.g. the
/// tail of a stream, are skipped). Returns `(end, values)` where `end` is the index after the reply,
/// writing the values into `values[..count]`.
pub fn find_read_reply(
    buf: &[u8],
    slave: u8,
    count: u16,
    values: &mut [u16],
) -> Result<Option<usize>, RtuError> {
    let n = 5 + 2 * count as usize;
    if values.len() < count as usize {
        return Err(RtuError::BufferTooSmall);
    }
    for i in 0..buf.len() {
        let rest = &buf[i..];
        if rest.len() >= 5
            && rest[0] == slave
            && rest[1] == FC_READ_HOLDING | 0x80
            && crc_ok(&rest[..5])
        {
            return Err(RtuError::Exception(rest[2]));
        }
        if rest.len() < n {
            break;
        }
        if rest[0] == slave
            && rest[1] == FC_READ_HOLDING
            && rest[2] as usize == 2 * count as usize
            && crc_ok(&rest[..n])
        {
            for k in 0..count as usize {
                values[k] = u16::from_be_bytes([rest[3 + 2 * k], rest[4 + 2 * k]]);
            }
            return Ok(Some(i + n));
        }
    }
    Ok(None)
}

/// Looks in `buf` for the reply to a FC16 write at `addr` of `count` registers.
pub fn find_write_reply(
    buf: &[u8],
    slave: u8,
    addr: u16,
    count: u16,
) -> Result<Option<usize>, RtuError> {
    let mut expected = [0u8; 8];
    encode_write_reply(&mut expected, slave, addr, count)?;
    for i in 0..buf.len() {
        let rest = &buf[i..];
        if rest.len() >= 5
            && rest[0] == slave
            && rest[1] == FC_WRITE_MULTIPLE | 0x80
            && crc_ok(&rest[..5])
        {
            return Err(RtuError::Exception(rest[2]));
        }
        if rest.len() >= 8 && rest[..8] == expected {
            return Ok(Some(i + 8));
        }
    }
    Ok(None)
}

/// Writes one stream frame of six counts.
pub fn encode_stream_frame(out: &mut [u8; STREAM_FRAME_LEN], counts: &[i16; 6]) {
    out[0..2].copy_from_slice(&STREAM_HEADER);
    for (i, c) in counts.iter().enumerate() {
        out[2 + 2 * i..4 + 2 * i].copy_from_slice(&c.to_le_bytes());
    }
    let crc = crc16(&out[..14]);
    out[14..16].copy_from_slice(&crc.to_le_bytes());
}

/// Counts to `[N; N·m]`.
pub fn counts_to_wrench(counts: &[i16; 6]) -> [f64; 6] {
    let mut w = [0.0; 6];
    for i in 0..6 {
        let scale = if i < 3 {
            FORCE_N_PER_COUNT
        } else {
            TORQUE_N_M_PER_COUNT
        };
        w[i] = f64::from(counts[i]) * scale;
    }
    w
}

/// `[N; N·m]` to counts, rounded and clamped to the int16 range.
pub fn wrench_to_counts(w: &[f64; 6]) -> [i16; 6] {
    let mut c = [0i16; 6];
    for i in 0..6 {
        let scale = if i < 3 {
            FORCE_N_PER_COUNT
        } else {
            TORQUE_N_M_PER_COUNT
        };
        let x = (w[i] / scale).round();
        c[i] = if x.is_nan() {
            0
        } else {
            x.clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
        };
    }
    c
}

/// Decodes the stream: push bytes in, get frames out. A frame is accepted only with a valid CRC;
/// after a mismatch the search resumes one byte later. Fixed buffer, no allocation.
#[derive(Debug, Clone)]
pub struct StreamParser {
    buf: [u8; 2 * STREAM_FRAME_LEN],
    len: usize,
    /// Frames accepted.
    pub frames: u64,
    /// Bytes skipped while looking for a frame (noise, corrupt frames, Modbus replies).
    pub skipped: u64,
    /// Header matches whose CRC failed.
    pub crc_errors: u64,
}

impl Default for StreamParser {
    fn default() -> Self {
        Self::new()
    }
}

impl StreamParser {
    pub fn new() -> Self {
        Self {
            buf: [0; 2 * STREAM_FRAME_LEN],
            len: 0,
            frames: 0,
            skipped: 0,
            crc_errors: 0,
        }
    }

    fn drop_front(&mut self, n: usize) {
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
    }

    /// Feeds one byte; returns the counts of a frame that this byte completed.
    pub fn push(&mut self, byte: u8) -> Option<[i16; 6]> {
        if self.len == self.buf.len() {
            // Cannot happen (a full buffer is always scanned below), but never index past the end.
            self.drop_front(1);
            self.skipped += 1;
        }
        self.buf[self.len] = byte;
        self.len += 1;
        loop {
            // Align on a header candidate.
            let mut skip = 0;
            while skip < self.len {
                let at_header = self.buf[skip] == STREAM_HEADER[0]
                    && (skip + 1 == self.len || self.buf[skip + 1] == STREAM_HEADER[1]);
                if at_header {
                    break;
                }
                skip += 1;
            }
            if skip > 0 {
                self.drop_front(skip);
                self.skipped += skip as u64;
            }
            if self.len < STREAM_FRAME_LEN {
                return None;
            }
            let frame = &self.buf[..STREAM_FRAME_LEN];
            if crc_ok(frame) {
                let mut counts = [0i16; 6];
                for (i, c) in counts.iter_mut().enumerate() {
                    *c = i16::from_le_bytes([frame[2 + 2 * i], frame[3 + 2 * i]]);
                }
                self.drop_front(STREAM_FRAME_LEN);
                self.frames += 1;
                return Some(counts);
            }
            // A header match alone is not trusted: move on by one byte.
            self.crc_errors += 1;
            self.skipped += 1;
            self.drop_front(1);
        }
    }

    /// Forgets any partial frame.
    pub fn reset(&mut self) {
        self.len = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn crc_matches_the_modbus_check_value_and_known_frames() {
        // CRC-16/MODBUS check value over "123456789".
        assert_eq!(crc16(b"123456789"), 0x4B37);
        // Robotiq's start-stream request: 09 10 01 9A 00 01 02 02 00, then the CRC (CD CA).
        let mut out = [0u8; 16];
        let n =
            encode_write_request(&mut out, SLAVE, reg::OUTPUT_SELECT, &[STREAM_START]).expect("ok");
        assert_eq!(
            &out[..n - 2],
            &[0x09, 0x10, 0x01, 0x9A, 0x00, 0x01, 0x02, 0x02, 0x00]
        );
        assert_eq!(&out[n - 2..n], &[0xCD, 0xCA]);
        // Read of the firmware version: 09 03 01 F4 00 03, then the CRC.
        let n = encode_read_request(&mut out, SLAVE, reg::FIRMWARE, 3).expect("ok");
        assert_eq!(&out[..6], &[0x09, 0x03, 0x01, 0xF4, 0x00, 0x03]);
        assert!(crc_ok(&out[..n]));
    }

    #[test]
    fn requests_round_trip_through_the_sensor_side_parser() {
        let mut out = [0u8; 32];
        let n = encode_read_request(&mut out, SLAVE, reg::WRENCH, 6).expect("ok");
        assert_eq!(
            parse_request(&out[..n]).expect("valid"),
            Some((
                RtuRequest::Read {
                    slave: 9,
                    addr: 180,
                    count: 6
                },
                8
            ))
        );
        let n =
            encode_write_request(&mut out, SLAVE, reg::OUTPUT_SELECT, &[STREAM_START]).expect("ok");
        match parse_request(&out[..n]).expect("valid") {
            Some((
                RtuRequest::Write {
                    addr, count, data, ..
                },
                used,
            )) => {
                assert_eq!((addr, count, data, used), (410, 1, &[2u8, 0][..], n));
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(parse_request(&out[..n - 1]), Ok(None));
        out[3] ^= 1;
        assert_eq!(parse_request(&out[..n]), Err(RtuError::Crc));
    }

    #[test]
    fn replies_are_found_after_stray_bytes() {
        let mut buf = vec![0x20, 0x4E, 0x01, 0xFF];
        let mut out = [0u8; 32];
        let n = encode_read_reply(&mut out, SLAVE, &[0x4654, 0x5303, 0x0002]).expect("ok");
        buf.extend_from_slice(&out[..n]);
        let mut v = [0u16; 3];
        assert_eq!(find_read_reply(&buf, SLAVE, 3, &mut v), Ok(Some(buf.len())));
        assert_eq!(v, [0x4654, 0x5303, 0x0002]);
        assert_eq!((v[0] >> 8) as u8, b'F');
        let n = encode_exception(&mut out, SLAVE, FC_READ_HOLDING, exception::ILLEGAL_ADDRESS)
            .expect("ok");
        assert_eq!(
            find_read_reply(&out[..n], SLAVE, 3, &mut v),
            Err(RtuError::Exception(2))
        );
        let n = encode_write_reply(&mut out, SLAVE, 410, 1).expect("ok");
        assert_eq!(find_write_reply(&out[..n], SLAVE, 410, 1), Ok(Some(8)));
    }

    #[test]
    fn stream_frames_round_trip() {
        let counts = [100, -200, -1500, 5, -6, 7];
        let mut f = [0u8; STREAM_FRAME_LEN];
        encode_stream_frame(&mut f, &counts);
        assert_eq!(&f[..4], &[0x20, 0x4E, 100, 0]);
        let mut p = StreamParser::new();
        let mut got = None;
        for b in f {
            if let Some(c) = p.push(b) {
                got = Some(c);
            }
        }
        assert_eq!(got, Some(counts));
        let w = counts_to_wrench(&counts);
        assert!((w[2] + 15.0).abs() < 1e-12 && (w[3] - 0.005).abs() < 1e-12);
        assert_eq!(wrench_to_counts(&w), counts);
        assert_eq!(
            wrench_to_counts(&[1e9, -1e9, f64::NAN, 0.0, 0.0, 0.0])[..3],
            [i16::MAX, i16::MIN, 0]
        );
    }

    fn random_frame(rng: &mut Rng) -> [i16; 6] {
        std::array::from_fn(|_| rng.next_u64() as i16)
    }

    /// Property: whatever garbage comes first, the parser is back in step within two frames, and it
    /// never reports a frame that was not sent (bar a 2⁻¹⁶ CRC coincidence, which the fixed seed
    /// rules out here).
    #[test]
    fn resyncs_within_two_frames_after_garbage() {
        let mut rng = Rng::new(3);
        let mut f = [0u8; STREAM_FRAME_LEN];
        for _ in 0..2000 {
            let mut p = StreamParser::new();
            let garbage = rng.below(64);
            for _ in 0..garbage {
                // Bias the garbage toward header bytes, the hard case.
                let b = match rng.below(4) {
                    0 => 0x20,
                    1 => 0x4E,
                    _ => rng.next_u64() as u8,
                };
                let _ = p.push(b);
            }
            let sent: Vec<[i16; 6]> = (0..6).map(|_| random_frame(&mut rng)).collect();
            let mut got = Vec::new();
            for c in &sent {
                encode_stream_frame(&mut f, c);
                for b in f {
                    if let Some(x) = p.push(b) {
                        got.push(x);
                    }
                }
            }
            // Everything from the second frame on arrives, in order.
            let tail = &sent[1..];
            assert!(
                got.len() >= tail.len(),
                "lost frames: {} of {}",
                got.len(),
                sent.len()
            );
            assert_eq!(&got[got.len() - tail.len()..], tail);
            if got.len() > tail.len() {
                assert_eq!(got[0], sent[0]);
            }
        }
    }

    /// Property: bit flips and dropped bytes lose only the frames they touch (plus at most one more).
    #[test]
    fn corrupt_frames_cost_at_most_one_neighbour() {
        let mut rng = Rng::new(9);
        let mut f = [0u8; STREAM_FRAME_LEN];
        for _ in 0..500 {
            let mut p = StreamParser::new();
            let mut damaged = 0usize;
            let mut intact = Vec::new();
            let mut got = Vec::new();
            for _ in 0..40 {
                let c = random_frame(&mut rng);
                encode_stream_frame(&mut f, &c);
                let mut bytes: Vec<u8> = f.to_vec();
                match rng.below(10) {
                    0 => {
                        let i = rng.below(16);
                        bytes[i] ^= 1 << rng.below(8);
                        damaged += 1;
                    }
                    1 => {
                        bytes.remove(rng.below(16));
                        damaged += 1;
                    }
                    _ => intact.push(c),
                }
                for b in bytes {
                    if let Some(x) = p.push(b) {
                        got.push(x);
                    }
                }
            }
            for g in &got {
                assert!(intact.contains(g), "a damaged frame got through");
            }
            assert!(
                got.len() + damaged >= intact.len(),
                "lost {} intact frames with {damaged} damaged",
                intact.len() - got.len()
            );
        }
    }

    /// Property: random bytes never panic any decoder.
    #[test]
    fn random_bytes_never_panic() {
        let mut rng = Rng::new(17);
        let mut vals = [0u16; 130];
        let mut p = StreamParser::new();
        for _ in 0..20_000 {
            let len = rng.below(80);
            let bytes: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
            let _ = parse_request(&bytes);
            let count = rng.below(130) as u16;
            let _ = find_read_reply(&bytes, SLAVE, count, &mut vals);
            let _ = find_write_reply(&bytes, SLAVE, 410, 1);
            for b in &bytes {
                let _ = p.push(*b);
            }
        }
    }
}
