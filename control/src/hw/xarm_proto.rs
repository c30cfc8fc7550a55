//! The xArm controller's private TCP protocol: pure codecs for its command frames and its report
//! frames, shared by the driver ([`super::xarm_driver`]) and the virtual arm
//! (`super::xarm_emulator`). Nothing here does I/O or allocates.
//!
//! Checked against UFACTORY's Python SDK 1.18.4 (`xarm/core/wrapper/uxbus_cmd_tcp.py`:
//! `send_modbus_request`, `recv_modbus_response`, `check_private_protocol`;
//! `xarm/core/comm/base.py`: `recv_proc`, `recv_report_proc`; `xarm/x3/base.py`:
//! `_handle_report_data`; `xarm/core/config/x_config.py`: `UxbusReg`, `SocketConf`).
//!
//! # Command channel (TCP 502)
//! ```text
//! request  [trans_id u16][prot_id u16][len u16 = 1 + n][register u8][params: n bytes]
//! reply    [trans_id u16][prot_id u16][len u16 = 2 + n][register u8][status u8][data: n bytes]
//! ```
//! Header fields are big-endian; `f32` and `i32` values in params and data are little-endian.
//! A frame is delimited by its `len` field alone (the SDK reads `len + 6` bytes). Protocol id 2
//! at first; the SDK switches to 3 once the firmware is 1.8.6 or newer. The SDK's optional
//! heartbeat is the 8-byte frame `00 00 00 01 00 02 00 00` (protocol id 1).
//!
//! # Report channels (30003 real-time 100 Hz, 30002 rich 5 Hz)
//! Each frame starts with its own length as a big-endian `u32`. Byte 4 holds the state (low nibble)
//! and the mode (high nibble), bytes 5–6 the command count (`u16` BE), 7–34 seven joint angles (rad),
//! 35–58 the TCP pose (mm, rad), 59–86 seven joint torques (N·m), all `f32` LE. The real-time frame
//! ends there (87 bytes); the normal/rich frame goes on with the motor brake and enable bits, the
//! error and warning codes and more (see [`encode_rich_report`]).

/// Registers (the SDK's `XCONF.UxbusReg`).
pub mod reg {
    pub const GET_VERSION: u8 = 1;
    pub const GET_ROBOT_SN: u8 = 2;
    pub const MOTION_EN: u8 = 11;
    pub const SET_STATE: u8 = 12;
    pub const GET_STATE: u8 = 13;
    pub const GET_CMDNUM: u8 = 14;
    pub const GET_ERROR: u8 = 15;
    pub const CLEAN_ERR: u8 = 16;
    pub const CLEAN_WAR: u8 = 17;
    pub const SET_MODE: u8 = 19;
    pub const MOVE_SERVOJ: u8 = 29;
    pub const GET_TCP_POSE: u8 = 41;
    pub const GET_JOINT_POS: u8 = 42;
    pub const GET_JOINT_TAU: u8 = 55;
    pub const VC_SET_JOINTV: u8 = 81;
}

/// Bits of the reply's status byte (`check_private_protocol`).
pub mod status {
    /// The arm cannot move now (not enabled, stopped, in error).
    pub const CANNOT_MOVE: u8 = 0x10;
    /// A warning is active.
    pub const WARNING: u8 = 0x20;
    /// An error is active.
    pub const ERROR: u8 = 0x40;
    /// The request was invalid (unknown register, wrong parameters).
    pub const INVALID: u8 = 0x08;
}

/// Controller error codes (the SDK's `ControllerErrorCodeMap`) that the virtual arm raises.
pub mod error_code {
    /// "Collision Caused Abnormal Current" (collision detection, `set_collision_sensitivity`).
    pub const COLLISION: u8 = 31;
    /// "Joints Angle Exceed Limit".
    pub const JOINT_LIMIT: u8 = 23;
    /// "Speed Exceeds Limit".
    pub const SPEED_LIMIT: u8 = 24;
    /// "Safety Boundary Limit": the TCP reached the boundary (`set_fence_mode`).
    pub const SAFETY_BOUNDARY: u8 = 35;
    /// "Linear speed exceeded limit in servo_j mode": a servo target too far from the last one.
    pub const SERVOJ_LINEAR_SPEED: u8 = 60;
}

/// Controller warning codes (the SDK's `ControllerWarnCodeMap`).
pub mod warn_code {
    /// "User instruction parameter error".
    pub const PARAMETER_ERROR: u8 = 12;
    /// "User command control code does not exist".
    pub const UNKNOWN_COMMAND: u8 = 13;
}

/// States (`set_state` / `get_state`).
pub mod state {
    pub const MOVING: u8 = 1;
    pub const SLEEPING: u8 = 2;
    pub const PAUSED: u8 = 3;
    pub const STOPPED: u8 = 4;
    /// What `set_state` is asked for: 0 start, 3 pause, 4 stop.
    pub const START: u8 = 0;
}

/// Modes (`set_mode`).
pub mod mode {
    pub const POSITION: u8 = 0;
    pub const SERVO: u8 = 1;
    pub const MANUAL: u8 = 2;
    pub const JOINT_VELOCITY: u8 = 4;
}

/// Protocol identifiers.
pub const PROTOCOL_PRIVATE: u16 = 2;
pub const PROTOCOL_PRIVATE_V3: u16 = 3;
pub const PROTOCOL_HEARTBEAT: u16 = 1;

/// Bytes before the register: trans id, protocol id, length.
pub const HEADER_LEN: usize = 6;
/// The largest payload (`len` field) either side accepts; the SDK's own buffers are 1024 bytes and
/// its longest request (a 320-byte reply read aside) is far below this.
pub const MAX_PAYLOAD: usize = 1024;
/// The largest whole frame.
pub const MAX_FRAME: usize = HEADER_LEN + MAX_PAYLOAD;

/// Length of a real-time report frame (port 30003).
pub const REAL_REPORT_LEN: usize = 87;
/// Length of the normal report frame (port 30001), the first part of a rich frame.
pub const NORMAL_REPORT_LEN: usize = 133;
/// Length of the rich report frame this crate writes (port 30002): the normal frame, the arm's
/// type and motion limits, the servo codes (up to byte 245).
pub const RICH_REPORT_LEN: usize = 245;
/// The longest report frame a reader accepts.
pub const MAX_REPORT_LEN: usize = 1024;

/// Why a byte sequence is not a valid frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("the frame's length field {0} is outside what the protocol allows")]
    BadLength(usize),
    #[error("the output buffer is too small")]
    BufferTooSmall,
    #[error("the frame is truncated")]
    Truncated,
    #[error("the payload has {got} bytes where {expected} were expected")]
    PayloadSize { expected: usize, got: usize },
}

/// A command frame's header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub trans_id: u16,
    pub prot_id: u16,
    /// The `len` field: bytes after the header.
    pub len: usize,
}

/// A decoded request (host → arm).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Request<'a> {
    pub trans_id: u16,
    pub prot_id: u16,
    pub register: u8,
    pub params: &'a [u8],
}

/// A decoded reply (arm → host).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reply<'a> {
    pub trans_id: u16,
    pub prot_id: u16,
    pub register: u8,
    pub status: u8,
    pub data: &'a [u8],
}

impl Reply<'_> {
    /// Whether the arm reports an error or refuses to move.
    pub fn is_error(&self) -> bool {
        self.status & status::ERROR != 0
    }
    pub fn is_invalid(&self) -> bool {
        self.status & status::INVALID != 0
    }
    pub fn can_move(&self) -> bool {
        self.status & status::CANNOT_MOVE == 0
    }
}

fn u16_be(b: &[u8]) -> u16 {
    u16::from_be_bytes([b[0], b[1]])
}

/// Reads the header at the start of `buf`: `Ok(None)` until 6 bytes are there, an error if the
/// length field is zero or above [`MAX_PAYLOAD`] (the stream cannot be trusted any more).
pub fn peek_header(buf: &[u8]) -> Result<Option<Header>, FrameError> {
    if buf.len() < HEADER_LEN {
        return Ok(None);
    }
    let len = u16_be(&buf[4..6]) as usize;
    if len == 0 || len > MAX_PAYLOAD {
        return Err(FrameError::BadLength(len));
    }
    Ok(Some(Header {
        trans_id: u16_be(&buf[0..2]),
        prot_id: u16_be(&buf[2..4]),
        len,
    }))
}

/// The length of the complete frame at the start of `buf`, or `None` if more bytes are needed.
pub fn frame_len(buf: &[u8]) -> Result<Option<usize>, FrameError> {
    Ok(match peek_header(buf)? {
        Some(h) if buf.len() >= HEADER_LEN + h.len => Some(HEADER_LEN + h.len),
        _ => None,
    })
}

/// Writes a request; returns its length.
pub fn encode_request(
    out: &mut [u8],
    trans_id: u16,
    prot_id: u16,
    register: u8,
    params: &[u8],
) -> Result<usize, FrameError> {
    let len = 1 + params.len();
    if len > MAX_PAYLOAD {
        return Err(FrameError::BadLength(len));
    }
    let total = HEADER_LEN + len;
    if out.len() < total {
        return Err(FrameError::BufferTooSmall);
    }
    out[0..2].copy_from_slice(&trans_id.to_be_bytes());
    out[2..4].copy_from_slice(&prot_id.to_be_bytes());
    out[4..6].copy_from_slice(&(len as u16).to_be_bytes());
    out[6] = register;
    out[7..total].copy_from_slice(params);
    Ok(total)
}

/// Writes a reply; returns its length.
pub fn encode_reply(
    out: &mut [u8],
    trans_id: u16,
    prot_id: u16,
    register: u8,
    status: u8,
    data: &[u8],
) -> Result<usize, FrameError> {
    let len = 2 + data.len();
    if len > MAX_PAYLOAD {
        return Err(FrameError::BadLength(len));
    }
    let total = HEADER_LEN + len;
    if out.len() < total {
        return Err(FrameError::BufferTooSmall);
    }
    out[0..2].copy_from_slice(&trans_id.to_be_bytes());
    out[2..4].copy_from_slice(&prot_id.to_be_bytes());
    out[4..6].copy_from_slice(&(len as u16).to_be_bytes());
    out[6] = register;
    out[7] = status;
    out[8..total].copy_from_slice(data);
    Ok(total)
}

/// Decodes one whole request frame (as delimited by [`frame_len`]).
pub fn parse_request(frame: &[u8]) -> Result<Request<'_>, FrameError> {
    let h = peek_header(frame)?.ok_or(FrameError::Truncated)?;
    if frame.len() != HEADER_LEN + h.len {
        return Err(FrameError::Truncated);
    }
    Ok(Request {
        trans_id: h.trans_id,
        prot_id: h.prot_id,
        register: frame[6],
        params: &frame[7..],
    })
}

/// Decodes one whole reply frame. A reply needs at least the register and the status byte.
pub fn parse_reply(frame: &[u8]) -> Result<Reply<'_>, FrameError> {
    let h = peek_header(frame)?.ok_or(FrameError::Truncated)?;
    if frame.len() != HEADER_LEN + h.len {
        return Err(FrameError::Truncated);
    }
    if h.len < 2 {
        return Err(FrameError::BadLength(h.len));
    }
    Ok(Reply {
        trans_id: h.trans_id,
        prot_id: h.prot_id,
        register: frame[6],
        status: frame[7],
        data: &frame[8..],
    })
}

/// Writes `values` as little-endian `f32`s; returns the bytes written.
pub fn put_f32s(out: &mut [u8], values: &[f32]) -> Result<usize, FrameError> {
    let n = values.len() * 4;
    if out.len() < n {
        return Err(FrameError::BufferTooSmall);
    }
    for (chunk, v) in out.chunks_exact_mut(4).zip(values) {
        chunk.copy_from_slice(&v.to_le_bytes());
    }
    Ok(n)
}

/// Reads little-endian `f32`s into `out` (exactly `out.len()` of them from the start of `data`).
pub fn get_f32s(data: &[u8], out: &mut [f32]) -> Result<(), FrameError> {
    let n = out.len() * 4;
    if data.len() < n {
        return Err(FrameError::PayloadSize {
            expected: n,
            got: data.len(),
        });
    }
    for (o, chunk) in out.iter_mut().zip(data.chunks_exact(4)) {
        *o = f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
    }
    Ok(())
}

/// Params of `move_servoj` (register 29): seven joint targets (rad), then speed, acceleration and
/// time, which the arm ignores.
pub fn encode_servoj(out: &mut [u8; 40], q: &[f32; 7]) {
    let mut v = [0f32; 10];
    v[..7].copy_from_slice(q);
    // Never fails: 40 bytes for 10 values.
    let _ = put_f32s(out, &v);
}

/// Decodes `move_servoj`'s params into the seven joint targets.
pub fn decode_servoj(params: &[u8]) -> Result<[f32; 7], FrameError> {
    if params.len() != 40 {
        return Err(FrameError::PayloadSize {
            expected: 40,
            got: params.len(),
        });
    }
    let mut q = [0f32; 7];
    get_f32s(params, &mut q)?;
    Ok(q)
}

/// `vc_set_jointv` (register 81): seven joint speeds (rad/s), a sync byte and, from firmware 1.8.0,
/// a duration (s; the SDK sends it whenever it is `>= 0`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointVelocity {
    pub speeds: [f32; 7],
    pub sync: bool,
    pub duration_s: Option<f32>,
}

pub fn encode_joint_velocity(out: &mut [u8; 33], v: &JointVelocity) -> usize {
    let _ = put_f32s(&mut out[..28], &v.speeds);
    out[28] = u8::from(v.sync);
    match v.duration_s {
        Some(d) => {
            out[29..33].copy_from_slice(&d.to_le_bytes());
            33
        }
        None => 29,
    }
}

pub fn decode_joint_velocity(params: &[u8]) -> Result<JointVelocity, FrameError> {
    if params.len() != 29 && params.len() != 33 {
        return Err(FrameError::PayloadSize {
            expected: 33,
            got: params.len(),
        });
    }
    let mut speeds = [0f32; 7];
    get_f32s(params, &mut speeds)?;
    let duration_s = if params.len() == 33 {
        Some(f32::from_le_bytes([
            params[29], params[30], params[31], params[32],
        ]))
    } else {
        None
    };
    Ok(JointVelocity {
        speeds,
        sync: params[28] != 0,
        duration_s,
    })
}

/// The part of a report frame that the real-time, normal and rich frames share.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Report {
    pub state: u8,
    pub mode: u8,
    pub cmd_num: u16,
    /// Joint angles, rad.
    pub angles: [f32; 7],
    /// TCP pose `[x, y, z]` mm, `[roll, pitch, yaw]` rad.
    pub pose: [f32; 6],
    /// Joint torques, N·m.
    pub torques: [f32; 7],
}

impl Default for Report {
    fn default() -> Self {
        Self {
            state: state::SLEEPING,
            mode: mode::POSITION,
            cmd_num: 0,
            angles: [0.0; 7],
            pose: [0.0; 6],
            torques: [0.0; 7],
        }
    }
}

/// What the normal and rich frames add.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RichInfo {
    /// One bit per motor: brake released.
    pub mtbrake: u8,
    /// One bit per motor: enabled.
    pub mtable: u8,
    pub error_code: u8,
    pub warn_code: u8,
    pub axis: u8,
    pub arm_type: u8,
    /// Collision and teaching sensitivity, 0–5 (the SDK drops a frame outside that range).
    pub collision_sensitivity: u8,
    pub teach_sensitivity: u8,
}

fn put_common(out: &mut [u8], len: usize, r: &Report) {
    out[0..4].copy_from_slice(&(len as u32).to_be_bytes());
    out[4] = (r.state & 0x0F) | (r.mode << 4);
    out[5..7].copy_from_slice(&r.cmd_num.to_be_bytes());
    let _ = put_f32s(&mut out[7..35], &r.angles);
    let _ = put_f32s(&mut out[35..59], &r.pose);
    let _ = put_f32s(&mut out[59..87], &r.torques);
}

/// Writes the 87-byte real-time frame.
pub fn encode_real_report(out: &mut [u8; REAL_REPORT_LEN], r: &Report) {
    put_common(out, REAL_REPORT_LEN, r);
}

/// Writes the 245-byte rich frame (`__handle_report_normal` + `__handle_report_rich`): bytes
/// 87–90 brake bits, enable bits, error, warning; 91–114 TCP offset; 115–130 TCP load; 131–132
/// collision and teaching sensitivity; 133–144 gravity direction; 145–150 arm type, axis and ids;
/// 151–180 version text; 181–228 TCP / joint / rotation motion limits; 229–244 servo codes.
pub fn encode_rich_report(out: &mut [u8; RICH_REPORT_LEN], r: &Report, info: &RichInfo) {
    out.fill(0);
    put_common(out, RICH_REPORT_LEN, r);
    out[87] = info.mtbrake;
    out[88] = info.mtable;
    out[89] = info.error_code;
    out[90] = info.warn_code;
    // TCP load: mass 0, centre of mass at the origin.
    out[131] = info.collision_sensitivity.min(5);
    out[132] = info.teach_sensitivity.min(5);
    let _ = put_f32s(&mut out[133..145], &[0.0, 0.0, -1.0]);
    out[145] = info.arm_type;
    out[146] = info.axis;
    // TCP jerk, min/max acceleration, min/max speed; then the same for joints; rotation jerk and
    // acceleration (the SDK's defaults).
    let _ = put_f32s(&mut out[181..201], &[1000.0, 1.0, 50_000.0, 0.1, 1000.0]);
    let _ = put_f32s(&mut out[201..221], &[20.0, 0.01, 20.0, 0.0001, 4.0]);
    let _ = put_f32s(&mut out[221..229], &[2.3, 2.7]);
}

/// Decodes the common part of any report frame (real-time, normal, rich), checking its length field
/// against the bytes given.
pub fn decode_report(frame: &[u8]) -> Result<Report, FrameError> {
    if frame.len() < REAL_REPORT_LEN {
        return Err(FrameError::Truncated);
    }
    let len = u32::from_be_bytes([frame[0], frame[1], frame[2], frame[3]]) as usize;
    if len != frame.len() {
        return Err(FrameError::BadLength(len));
    }
    let mut r = Report {
        state: frame[4] & 0x0F,
        mode: frame[4] >> 4,
        cmd_num: u16_be(&frame[5..7]),
        ..Report::default()
    };
    get_f32s(&frame[7..35], &mut r.angles)?;
    get_f32s(&frame[35..59], &mut r.pose)?;
    get_f32s(&frame[59..87], &mut r.torques)?;
    Ok(r)
}

/// Decodes the error and warning codes of a normal or rich frame.
pub fn decode_rich_codes(frame: &[u8]) -> Result<(u8, u8), FrameError> {
    if frame.len() < NORMAL_REPORT_LEN {
        return Err(FrameError::Truncated);
    }
    Ok((frame[89], frame[90]))
}

/// Reads the length prefix of a report frame: `Ok(None)` until 4 bytes are there, an error if it is
/// outside `[REAL_REPORT_LEN, MAX_REPORT_LEN]`.
pub fn report_len(buf: &[u8]) -> Result<Option<usize>, FrameError> {
    if buf.len() < 4 {
        return Ok(None);
    }
    let len = u32::from_be_bytes([buf[0], buf[1], buf[2], buf[3]]) as usize;
    if !(REAL_REPORT_LEN..=MAX_REPORT_LEN).contains(&len) {
        return Err(FrameError::BadLength(len));
    }
    Ok(Some(len))
}

/// Reassembles frames from a byte stream into a fixed buffer, for either channel: feed it what the
/// socket gave, then take whole frames until it has none. No allocation after construction.
#[derive(Debug)]
pub struct FrameAssembler {
    buf: Box<[u8]>,
    len: usize,
    kind: FrameKind,
}

/// How frames on a stream are delimited.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameKind {
    /// Command frames: `len` field at bytes 4–5.
    Command,
    /// Report frames: `u32` length prefix.
    Report,
}

impl FrameAssembler {
    pub fn new(kind: FrameKind) -> Self {
        let cap = match kind {
            FrameKind::Command => MAX_FRAME * 4,
            FrameKind::Report => MAX_REPORT_LEN * 4,
        };
        Self {
            buf: vec![0u8; cap].into_boxed_slice(),
            len: 0,
            kind,
        }
    }

    /// Free space to read into.
    pub fn spare(&mut self) -> &mut [u8] {
        &mut self.buf[self.len..]
    }

    /// Records that `n` bytes were read into [`Self::spare`].
    pub fn filled(&mut self, n: usize) {
        self.len = (self.len + n).min(self.buf.len());
    }

    /// Appends bytes (for tests and fuzzing); returns how many fit.
    pub fn push(&mut self, bytes: &[u8]) -> usize {
        let n = bytes.len().min(self.buf.len() - self.len);
        self.buf[self.len..self.len + n].copy_from_slice(&bytes[..n]);
        self.len += n;
        n
    }

    /// Copies the next whole frame into `out` and returns its length, `Ok(None)` if it is not
    /// complete yet, or an error if the stream is corrupt (the caller must drop the connection:
    /// a byte stream with a broken length field has no way back to a frame boundary).
    pub fn next_frame(&mut self, out: &mut [u8]) -> Result<Option<usize>, FrameError> {
        let have = &self.buf[..self.len];
        let n = match self.kind {
            FrameKind::Command => frame_len(have)?,
            FrameKind::Report => match report_len(have)? {
                Some(l) if have.len() >= l => Some(l),
                _ => None,
            },
        };
        let Some(n) = n else {
            return Ok(None);
        };
        if out.len() < n {
            return Err(FrameError::BufferTooSmall);
        }
        out[..n].copy_from_slice(&self.buf[..n]);
        self.buf.copy_within(n..self.len, 0);
        self.len -= n;
        Ok(Some(n))
    }

    pub fn clear(&mut self) {
        self.len = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn request_and_reply_round_trip_with_sdk_bytes() {
        // The SDK's `get_state()` with transaction id 1, protocol 2: register 13, no params.
        let mut out = [0u8; 16];
        let n = encode_request(&mut out, 1, 2, reg::GET_STATE, &[]).expect("fits");
        assert_eq!(&out[..n], &[0, 1, 0, 2, 0, 1, 13]);
        let r = parse_request(&out[..n]).expect("parses");
        assert_eq!((r.trans_id, r.prot_id, r.register), (1, 2, 13));
        assert!(r.params.is_empty());
        let n = encode_reply(&mut out, 1, 2, reg::GET_STATE, 0, &[2]).expect("fits");
        assert_eq!(&out[..n], &[0, 1, 0, 2, 0, 3, 13, 0, 2]);
        let r = parse_reply(&out[..n]).expect("parses");
        assert_eq!((r.register, r.status, r.data), (13, 0, &[2u8][..]));
    }

    #[test]
    fn status_bits_as_the_sdk_reads_them() {
        let reply = |status| Reply {
            trans_id: 0,
            prot_id: 2,
            register: 0,
            status,
            data: &[],
        };
        assert!(reply(0x40).is_error());
        assert!(!reply(0x10).can_move());
        assert!(reply(0x08).is_invalid());
        assert!(reply(0x20).can_move() && !reply(0x20).is_error());
    }

    #[test]
    fn servoj_params_are_ten_little_endian_floats() {
        let mut p = [0u8; 40];
        encode_servoj(&mut p, &[0.5, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(&p[0..4], &0.5f32.to_le_bytes());
        assert_eq!(&p[4..8], &(-1.0f32).to_le_bytes());
        assert_eq!(decode_servoj(&p).expect("ok")[1], -1.0);
        assert!(decode_servoj(&p[..36]).is_err());
    }

    #[test]
    fn joint_velocity_with_and_without_duration() {
        let v = JointVelocity {
            speeds: [0.1, 0.0, 0.0, 0.0, 0.0, -0.2, 0.0],
            sync: true,
            duration_s: Some(0.5),
        };
        let mut p = [0u8; 33];
        let n = encode_joint_velocity(&mut p, &v);
        assert_eq!(n, 33);
        assert_eq!(decode_joint_velocity(&p[..n]).expect("ok"), v);
        let v2 = JointVelocity {
            duration_s: None,
            ..v
        };
        let n = encode_joint_velocity(&mut p, &v2);
        assert_eq!(decode_joint_velocity(&p[..n]).expect("ok"), v2);
    }

    #[test]
    fn report_frames_round_trip_at_the_sdk_offsets() {
        let r = Report {
            state: 1,
            mode: 4,
            cmd_num: 3,
            angles: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.0],
            pose: [300.0, 0.0, 200.0, 3.0, 0.0, 0.0],
            torques: [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.0],
        };
        let mut f = [0u8; REAL_REPORT_LEN];
        encode_real_report(&mut f, &r);
        assert_eq!(&f[0..4], &87u32.to_be_bytes());
        assert_eq!(f[4], 0x41);
        assert_eq!(&f[7..11], &0.1f32.to_le_bytes());
        assert_eq!(&f[35..39], &300.0f32.to_le_bytes());
        assert_eq!(&f[59..63], &1.0f32.to_le_bytes());
        assert_eq!(decode_report(&f).expect("ok"), r);
        let info = RichInfo {
            mtbrake: 0x3F,
            mtable: 0x3F,
            error_code: 23,
            warn_code: 0,
            axis: 6,
            arm_type: 6,
            collision_sensitivity: 3,
            teach_sensitivity: 3,
        };
        let mut g = [0u8; RICH_REPORT_LEN];
        encode_rich_report(&mut g, &r, &info);
        assert_eq!(decode_report(&g).expect("ok"), r);
        assert_eq!(decode_rich_codes(&g).expect("ok"), (23, 0));
        assert_eq!((g[145], g[146]), (6, 6));
    }

    #[test]
    fn assembler_splits_a_stream_into_frames() {
        let mut a = FrameAssembler::new(FrameKind::Command);
        let mut frame = [0u8; 64];
        let n1 = encode_request(&mut frame, 7, 2, reg::GET_ERROR, &[]).expect("ok");
        let mut stream = frame[..n1].to_vec();
        let n2 = encode_request(&mut frame, 8, 2, reg::SET_MODE, &[1, 0]).expect("ok");
        stream.extend_from_slice(&frame[..n2]);
        let mut out = [0u8; MAX_FRAME];
        // Byte by byte: frames come out whole, in order.
        let mut got = Vec::new();
        for b in &stream {
            a.push(&[*b]);
            while let Some(n) = a.next_frame(&mut out).expect("valid") {
                got.push(parse_request(&out[..n]).expect("ok").trans_id);
            }
        }
        assert_eq!(got, vec![7, 8]);
        a.push(&[0, 0, 0, 2, 0, 0]);
        assert_eq!(a.next_frame(&mut out), Err(FrameError::BadLength(0)));
    }

    /// Property: random bytes never panic any decoder, and whatever a decoder accepts re-encodes to
    /// the same bytes.
    #[test]
    fn random_bytes_never_panic_and_accepted_frames_round_trip() {
        let mut rng = Rng::new(11);
        let mut out = [0u8; MAX_FRAME];
        for _ in 0..20_000 {
            let len = rng.below(120);
            let mut bytes: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
            if len >= 6 && rng.uniform() < 0.5 {
                // Make the length field consistent half of the time, to reach the deeper paths.
                let l = (len - 6) as u16;
                bytes[4..6].copy_from_slice(&l.to_be_bytes());
            }
            if let Ok(r) = parse_request(&bytes) {
                let n = encode_request(&mut out, r.trans_id, r.prot_id, r.register, r.params)
                    .expect("re-encodes");
                assert_eq!(&out[..n], &bytes[..]);
            }
            if let Ok(r) = parse_reply(&bytes) {
                let n = encode_reply(
                    &mut out, r.trans_id, r.prot_id, r.register, r.status, r.data,
                )
                .expect("re-encodes");
                assert_eq!(&out[..n], &bytes[..]);
            }
            let _ = decode_report(&bytes);
            let _ = decode_servoj(&bytes);
            let _ = decode_joint_velocity(&bytes);
            let mut a = FrameAssembler::new(FrameKind::Report);
            a.push(&bytes);
            let _ = a.next_frame(&mut out);
            let mut a = FrameAssembler::new(FrameKind::Command);
            a.push(&bytes);
            while let Ok(Some(_)) = a.next_frame(&mut out) {}
        }
    }

    /// Property: a stream of random valid requests, cut into random chunks, comes out of the
    /// assembler frame for frame.
    #[test]
    fn random_chunking_preserves_frames() {
        let mut rng = Rng::new(5);
        let mut out = [0u8; MAX_FRAME];
        for _ in 0..300 {
            let mut stream = Vec::new();
            let mut sent = Vec::new();
            for k in 0..20u16 {
                let n_params = rng.below(60);
                let params: Vec<u8> = (0..n_params).map(|_| rng.next_u64() as u8).collect();
                let register = rng.next_u64() as u8;
                let n = encode_request(&mut out, k, 2, register, &params).expect("ok");
                stream.extend_from_slice(&out[..n]);
                sent.push((k, register, params));
            }
            let mut a = FrameAssembler::new(FrameKind::Command);
            let mut got = Vec::new();
            let mut i = 0;
            while i < stream.len() {
                let c = (1 + rng.below(50)).min(stream.len() - i);
                a.push(&stream[i..i + c]);
                i += c;
                while let Some(n) = a.next_frame(&mut out).expect("valid") {
                    let r = parse_request(&out[..n]).expect("ok");
                    got.push((r.trans_id, r.register, r.params.to_vec()));
                }
            }
            assert_eq!(got, sent);
        }
    }
}
