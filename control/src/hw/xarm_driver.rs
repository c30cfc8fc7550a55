//! The UFACTORY xArm driver: an [`Arm`] over the controller's private TCP protocol (or its Unix
//! sockets), in servo mode (mode 1) for [`Actuation::Servo`] and teaching mode (mode 2) for
//! [`Actuation::Manual`]. The xArm has no torque interface; a torque command is refused.
//!
//! # Threads
//! - The **report thread** reads the real-time report channel (30003, 100 Hz, 87-byte frames),
//!   estimates joint velocities (the frame has none) and publishes each state into a
//!   [`SeqSlot`] with its arrival time.
//! - The **command thread** (while servo streaming is active) owns the command socket: it sends the
//!   latest target the loop wrote, at most at 250 Hz, waits for the reply, and publishes the arm's
//!   error code if the reply carries the error bit.
//! - The **real-time thread** only touches the slots and a few atomics: [`Arm::read`] copies the
//!   latest state (a report older than three periods is [`CycleStatus::Disconnected`]), and
//!   [`Arm::write`] stores the target and wakes the command thread with `Thread::unpark`, a
//!   non-blocking futex wake that does not allocate. Neither blocks, allocates or panics.
//!
//! Lifecycle calls (`configure`, `activate`, `deactivate`) talk to the arm directly on the calling
//! thread; `activate` and `deactivate` first take the command socket back from the command thread.
//!
//! # The arm's own protections
//! `configure` sets them before anything can move (see `protect` and [`super::xarm_safety`]):
//! collision sensitivity, reduced mode with its TCP speed limit, and the safety boundary (fence
//! mode) equal to the controller's workspace box, then reads them back with
//! `get_reduced_states`. A refusal or a read-back that differs is a connect error. The arm then
//! keeps to them by itself: a host that dies (`kill -9`, a dropped driver, a cut cable) leaves the
//! arm holding its last target, which the arm accepted only inside the boundary and the speed
//! limit.
//!
//! Checked against the vendor SDK 1.18.4: connection and Unix-socket choice
//! (`xarm/core/comm/socket_port.py`), request framing and status bits
//! (`xarm/core/wrapper/uxbus_cmd_tcp.py`), the register parameters of `motion_en`, `set_mode`,
//! `set_state`, `move_servoj`, `get_err_code` (`xarm/core/wrapper/uxbus_cmd.py`), the switch to
//! protocol 3 from firmware 1.8.6 (`xarm/x3/base.py`, `_report_thread_handle`) and the real-time
//! report layout (`__handle_report_real`).

use super::net::{self, Conn};
use super::slot::{word_to_f64, SeqSlot, Words};
use super::xarm_proto::{self as proto, reg, FrameAssembler, FrameKind, MAX_FRAME};
use super::xarm_safety::{boundary_of_box, ProtectionError, ReducedStates, XArmProtection};
use crate::bounds::OutOfRange;
use crate::controller::{WORKSPACE_MAX_M, WORKSPACE_MIN_M};
use crate::hardware::{
    Actuation, Arm, ArmCommand, ArmState, CycleStatus, HardwareError, MAX_JOINTS,
};
use std::io::{Read, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

mod io;
mod protect;

use io::{command_loop, report_loop};

/// Device code for "the arm reports that it stopped (state 4) while the driver drives it".
pub const ERR_ARM_STOPPED: u16 = 0x100;

/// Where the arm is and how the driver talks to it (the `[hardware]` table's xArm part).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct XArmConfig {
    /// Host name or address of the control box.
    pub address: String,
    pub command_port: u16,
    pub report_port: u16,
    /// Connect to `DIR/xarmcontroller_uds_<port>` instead of TCP (the arm's own `/tmp`, or a
    /// virtual arm's directory).
    pub uds_dir: Option<PathBuf>,
    pub joints: usize,
    pub connect_timeout_s: f64,
    /// How long a lifecycle request waits for its reply.
    pub reply_timeout_s: f64,
    /// The report channel's period (100 Hz on port 30003).
    pub report_period_s: f64,
    /// A report older than this many periods is a fault.
    pub stale_periods: f64,
    /// Cut-off of the low-pass on the differentiated joint angles, Hz.
    pub velocity_filter_hz: f64,
    /// The highest rate servo targets are sent at (the arm executes at most 250 Hz).
    pub max_servo_rate_hz: f64,
    /// Consecutive servo replies that may time out before the link is a fault.
    pub max_missed_replies: u32,
    /// The arm's own protections, set at connect (`[hardware.xarm.protection]`).
    pub protection: XArmProtection,
    /// The safety boundary, `(min, max)` corners in the base frame, m: the controller's workspace
    /// box. Not read from `[hardware.xarm]`: [`super::config::HardwareConfig::open`] sets it from
    /// `[controller.limits]`, the one source (the default is that table's default).
    #[serde(skip)]
    pub workspace_m: ([f64; 3], [f64; 3]),
}

impl Default for XArmConfig {
    fn default() -> Self {
        Self {
            address: "192.168.1.200".into(),
            command_port: 502,
            report_port: 30003,
            uds_dir: None,
            joints: 6,
            connect_timeout_s: 2.0,
            reply_timeout_s: 1.0,
            report_period_s: 0.01,
            stale_periods: 3.0,
            velocity_filter_hz: 25.0,
            max_servo_rate_hz: 250.0,
            max_missed_replies: 3,
            protection: XArmProtection::default(),
            workspace_m: (WORKSPACE_MIN_M, WORKSPACE_MAX_M),
        }
    }
}

impl XArmConfig {
    pub fn validate(&self) -> Result<(), XArmConfigError> {
        if !(1..=MAX_JOINTS).contains(&self.joints) {
            return Err(XArmConfigError::Joints(self.joints));
        }
        for (name, v, lo, hi) in [
            ("connect_timeout_s", self.connect_timeout_s, 1e-3, 60.0),
            ("reply_timeout_s", self.reply_timeout_s, 1e-3, 60.0),
            ("report_period_s", self.report_period_s, 1e-3, 1.0),
            ("stale_periods", self.stale_periods, 1.0, 100.0),
            ("velocity_filter_hz", self.velocity_filter_hz, 0.1, 1000.0),
            ("max_servo_rate_hz", self.max_servo_rate_hz, 1.0, 1000.0),
        ] {
            OutOfRange::check("", name, v, lo, hi)?;
        }
        if self.uds_dir.is_none() && self.address.is_empty() {
            return Err(XArmConfigError::NoAddress);
        }
        self.protection.validate()?;
        boundary_of_box(&self.workspace_m.0, &self.workspace_m.1)?;
        Ok(())
    }
}

/// Why an [`XArmConfig`] is not usable (fields named as in the `[hardware.xarm]` table).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum XArmConfigError {
    #[error("joints: {0} is outside [1, {MAX_JOINTS}]")]
    Joints(usize),
    #[error(transparent)]
    Range(#[from] OutOfRange),
    #[error("address: must name the control box")]
    NoAddress,
    #[error(transparent)]
    Protection(#[from] ProtectionError),
}

/// The state one report gave, as it travels from the report thread to the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Snapshot {
    /// Arrival time, s since the driver's epoch.
    recv_s: f64,
    state: u8,
    mode: u8,
    q: [f64; MAX_JOINTS],
    qd: [f64; MAX_JOINTS],
    tau: [f64; MAX_JOINTS],
}

const SNAPSHOT_WORDS: usize = 2 + 3 * MAX_JOINTS;

impl Words<SNAPSHOT_WORDS> for Snapshot {
    fn to_words(&self, out: &mut [u64; SNAPSHOT_WORDS]) {
        out[0] = self.recv_s.to_bits();
        out[1] = u64::from(self.state) | (u64::from(self.mode) << 8);
        for i in 0..MAX_JOINTS {
            out[2 + i] = self.q[i].to_bits();
            out[2 + MAX_JOINTS + i] = self.qd[i].to_bits();
            out[2 + 2 * MAX_JOINTS + i] = self.tau[i].to_bits();
        }
    }
    fn from_words(w: &[u64; SNAPSHOT_WORDS]) -> Self {
        let mut s = Snapshot {
            recv_s: word_to_f64(w[0]),
            state: (w[1] & 0xFF) as u8,
            mode: ((w[1] >> 8) & 0xFF) as u8,
            q: [0.0; MAX_JOINTS],
            qd: [0.0; MAX_JOINTS],
            tau: [0.0; MAX_JOINTS],
        };
        for i in 0..MAX_JOINTS {
            s.q[i] = word_to_f64(w[2 + i]);
            s.qd[i] = word_to_f64(w[2 + MAX_JOINTS + i]);
            s.tau[i] = word_to_f64(w[2 + 2 * MAX_JOINTS + i]);
        }
        s
    }
}

/// A joint target from the loop to the command thread.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Target {
    q: [f64; MAX_JOINTS],
}

impl Words<MAX_JOINTS> for Target {
    fn to_words(&self, out: &mut [u64; MAX_JOINTS]) {
        for i in 0..MAX_JOINTS {
            out[i] = self.q[i].to_bits();
        }
    }
    fn from_words(w: &[u64; MAX_JOINTS]) -> Self {
        Target {
            q: std::array::from_fn(|i| word_to_f64(w[i])),
        }
    }
}

/// What the threads share.
#[derive(Debug, Default)]
struct Shared {
    state: SeqSlot<SNAPSHOT_WORDS>,
    target: SeqSlot<MAX_JOINTS>,
    stop: AtomicBool,
    /// The report channel broke.
    report_down: AtomicBool,
    /// The command channel broke or missed too many replies.
    command_down: AtomicBool,
    /// The arm's error code (low byte) and warning code (next byte) from the last servo reply that
    /// had the error bit, 0 when clear.
    device_error: AtomicU32,
    /// Servo targets sent and replies received, for tests and figures.
    sent: AtomicU32,
    replies: AtomicU32,
}

/// Why a request to the arm failed.
#[derive(Debug, thiserror::Error)]
pub enum CommandError {
    #[error("the command socket failed: {0}")]
    Io(#[from] std::io::Error),
    #[error("no reply within {0:.3} s")]
    Timeout(f64),
    #[error("bad frame: {0}")]
    Frame(#[from] proto::FrameError),
    #[error("the arm closed the connection")]
    Closed,
}

/// Request/reply over the command socket, with fixed buffers.
struct CommandClient {
    conn: Conn,
    asm: FrameAssembler,
    tx: Box<[u8; MAX_FRAME]>,
    rx: Box<[u8; MAX_FRAME]>,
    trans_id: u16,
    prot_id: u16,
}

/// A reply's status and where its data is in the client's buffer.
#[derive(Debug, Clone, Copy)]
struct ReplyInfo {
    status: u8,
    data_len: usize,
}

impl CommandClient {
    fn new(conn: Conn) -> Self {
        Self {
            conn,
            asm: FrameAssembler::new(FrameKind::Command),
            tx: Box::new([0; MAX_FRAME]),
            rx: Box::new([0; MAX_FRAME]),
            trans_id: 1,
            prot_id: proto::PROTOCOL_PRIVATE,
        }
    }

    /// Sends one request and waits up to `timeout` for the reply with its transaction id (replies
    /// to earlier, timed-out requests are skipped).
    fn call(
        &mut self,
        register: u8,
        params: &[u8],
        timeout: Duration,
    ) -> Result<ReplyInfo, CommandError> {
        let id = self.trans_id;
        self.trans_id = self.trans_id % u16::MAX + 1;
        let n = proto::encode_request(&mut self.tx[..], id, self.prot_id, register, params)?;
        self.conn.write_all(&self.tx[..n])?;
        let deadline = Instant::now() + timeout;
        loop {
            while let Some(len) = self.asm.next_frame(&mut self.rx[..])? {
                let reply = proto::parse_reply(&self.rx[..len])?;
                if reply.trans_id == id && reply.register == register {
                    let info = ReplyInfo {
                        status: reply.status,
                        data_len: reply.data.len(),
                    };
                    self.rx.copy_within(8..8 + info.data_len, 0);
                    return Ok(info);
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(CommandError::Timeout(timeout.as_secs_f64()));
            }
            self.conn
                .set_read_timeout(Some((deadline - now).max(Duration::from_millis(1))))?;
            match self.conn.read(self.asm.spare()) {
                Ok(0) => return Err(CommandError::Closed),
                Ok(k) => self.asm.filled(k),
                Err(e) if net::is_timeout(&e) => {}
                Err(e) => return Err(e.into()),
            }
        }
    }

    fn data(&self, info: &ReplyInfo) -> &[u8] {
        &self.rx[..info.data_len]
    }
}

/// The xArm as an [`Arm`].
pub struct XArmDriver {
    cfg: XArmConfig,
    epoch: Instant,
    shared: Arc<Shared>,
    client: Option<CommandClient>,
    report_thread: Option<JoinHandle<()>>,
    command_thread: Option<JoinHandle<CommandClient>>,
    /// The command thread's handle, to wake it from `write`.
    command_waker: Option<std::thread::Thread>,
    actuation: Option<Actuation>,
    last: Option<Snapshot>,
    last_generation: u64,
    version: String,
    /// The protections as the arm read them back at `configure`.
    protections: Option<ReducedStates>,
}

impl std::fmt::Debug for XArmDriver {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("XArmDriver")
            .field("address", &self.cfg.address)
            .field("uds_dir", &self.cfg.uds_dir)
            .field("version", &self.version)
            .field("actuation", &self.actuation)
            .finish_non_exhaustive()
    }
}

fn connect_err(reason: impl std::fmt::Display) -> HardwareError {
    HardwareError::Connect {
        device: "xArm".into(),
        reason: reason.to_string(),
    }
}

fn refused(reason: impl std::fmt::Display) -> HardwareError {
    HardwareError::Refused {
        device: "xArm".into(),
        reason: reason.to_string(),
    }
}

fn other(reason: impl std::fmt::Display) -> HardwareError {
    HardwareError::Other {
        device: "xArm".into(),
        reason: reason.to_string(),
    }
}

/// The `major.minor.patch` at the end of the version text (`"…,v2.3.0"`).
pub fn parse_firmware_version(text: &str) -> Option<(u32, u32, u32)> {
    let tail = text.rsplit([',', ' ']).next()?;
    let tail = tail.trim_start_matches(['v', 'V']);
    let mut it = tail.split('.');
    let major = it.next()?.trim().parse().ok()?;
    let minor = it.next()?.trim().parse().ok()?;
    let patch_text: String = it
        .next()?
        .chars()
        .take_while(char::is_ascii_digit)
        .collect();
    Some((major, minor, patch_text.parse().ok()?))
}

impl XArmDriver {
    pub fn new(cfg: XArmConfig) -> Result<Self, HardwareError> {
        cfg.validate().map_err(refused)?;
        Ok(Self {
            cfg,
            epoch: Instant::now(),
            shared: Arc::new(Shared::default()),
            client: None,
            report_thread: None,
            command_thread: None,
            command_waker: None,
            actuation: None,
            last: None,
            last_generation: 0,
            version: String::new(),
            protections: None,
        })
    }

    /// The version text the arm reported at `configure`.
    pub fn version(&self) -> &str {
        &self.version
    }

    /// Servo targets sent and replies received so far.
    pub fn servo_counts(&self) -> (u32, u32) {
        (
            self.shared.sent.load(Ordering::Relaxed),
            self.shared.replies.load(Ordering::Relaxed),
        )
    }

    fn open(&self, port: u16) -> Result<Conn, HardwareError> {
        let timeout = Duration::from_secs_f64(self.cfg.connect_timeout_s);
        let conn = match &self.cfg.uds_dir {
            Some(dir) => {
                let path = net::uds_path(dir, port);
                Conn::unix(&path).map_err(|e| connect_err(format!("{}: {e}", path.display())))?
            }
            None => Conn::tcp(&self.cfg.address, port, timeout)
                .map_err(|e| connect_err(format!("{}:{port}: {e}", self.cfg.address)))?,
        };
        conn.set_write_timeout(Some(timeout)).map_err(connect_err)?;
        Ok(conn)
    }

    fn client(&mut self) -> Result<&mut CommandClient, HardwareError> {
        self.stop_command_thread();
        self.client
            .as_mut()
            .ok_or_else(|| other("not configured: call configure first"))
    }

    /// One lifecycle request; an error or invalid status is an error naming the register.
    fn request(&mut self, register: u8, params: &[u8]) -> Result<(u8, Vec<u8>), HardwareError> {
        let timeout = Duration::from_secs_f64(self.cfg.reply_timeout_s);
        let client = self.client()?;
        let info = client
            .call(register, params, timeout)
            .map_err(|e| other(format!("register {register}: {e}")))?;
        if info.status & proto::status::INVALID != 0 {
            return Err(refused(format!(
                "register {register}: the arm says the request is invalid"
            )));
        }
        Ok((info.status, client.data(&info).to_vec()))
    }

    /// The arm's `(error, warning)` codes (register 15).
    pub fn error_codes(&mut self) -> Result<(u8, u8), HardwareError> {
        let (_, d) = self.request(reg::GET_ERROR, &[])?;
        if d.len() < 2 {
            return Err(other("register 15: short reply"));
        }
        Ok((d[0], d[1]))
    }

    /// The arm's state (register 13).
    pub fn arm_state(&mut self) -> Result<u8, HardwareError> {
        let (_, d) = self.request(reg::GET_STATE, &[])?;
        d.first()
            .copied()
            .ok_or_else(|| other("register 13: short reply"))
    }

    /// Clears the arm's error and warning (registers 16, 17). Not done by `activate`: an operator
    /// should see why the arm stopped first.
    pub fn clear_errors(&mut self) -> Result<(), HardwareError> {
        self.request(reg::CLEAN_ERR, &[])?;
        self.request(reg::CLEAN_WAR, &[])?;
        self.shared.device_error.store(0, Ordering::Release);
        Ok(())
    }

    fn set_mode_and_start(&mut self, mode: u8) -> Result<(), HardwareError> {
        let (st, _) = self.request(reg::MOTION_EN, &[8, 1])?;
        if st & proto::status::ERROR != 0 {
            let (e, w) = self.error_codes()?;
            return Err(refused(format!(
                "motion enable: the arm has error {e} (warning {w})"
            )));
        }
        self.request(reg::SET_MODE, &[mode])?;
        let (st, _) = self.request(reg::SET_STATE, &[proto::state::START])?;
        if st & proto::status::ERROR != 0 {
            let (e, w) = self.error_codes()?;
            return Err(refused(format!(
                "set_state(0): the arm has error {e} (warning {w})"
            )));
        }
        // Wait for the reports to show the new mode and a state the arm can move in.
        let t0 = Instant::now();
        loop {
            if let Some((s, _)) = self.shared.state.try_read::<Snapshot>() {
                if s.mode == mode
                    && s.state != proto::state::STOPPED
                    && s.state != proto::state::PAUSED
                {
                    self.last = Some(s);
                    return Ok(());
                }
            }
            if t0.elapsed().as_secs_f64() > self.cfg.connect_timeout_s {
                return Err(refused(format!("the arm did not enter mode {mode}")));
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn stop_command_thread(&mut self) {
        if let Some(h) = self.command_thread.take() {
            self.shared.stop.store(true, Ordering::Release);
            if let Some(w) = &self.command_waker {
                w.unpark();
            }
            if let Ok(c) = h.join() {
                self.client = Some(c);
            }
            self.command_waker = None;
            self.shared.stop.store(false, Ordering::Release);
        }
    }

    fn stop_report_thread(&mut self) {
        if let Some(h) = self.report_thread.take() {
            self.shared.stop.store(true, Ordering::Release);
            let _ = h.join();
            self.shared.stop.store(false, Ordering::Release);
        }
    }

    fn start_command_thread(&mut self) -> Result<(), HardwareError> {
        let client = self.client.take().ok_or_else(|| other("not configured"))?;
        let shared = Arc::clone(&self.shared);
        let cfg = self.cfg.clone();
        // Taken here, not in the thread: a target written before the thread runs must still go.
        let sent = self.shared.target.generation();
        let h = std::thread::Builder::new()
            .name("xarm-command".into())
            .spawn(move || command_loop(client, shared, cfg, sent))
            .map_err(other)?;
        self.command_waker = Some(h.thread().clone());
        self.command_thread = Some(h);
        Ok(())
    }
}

impl Drop for XArmDriver {
    fn drop(&mut self) {
        self.stop_command_thread();
        self.stop_report_thread();
        if let Some(c) = &self.client {
            c.conn.shutdown();
        }
    }
}

impl Arm for XArmDriver {
    /// Connects both channels, reads the firmware version (and switches to protocol 3 from 1.8.6,
    /// as the SDK does), checks the axis count, sets the arm's protections (when enabled) and
    /// waits for the first report.
    fn configure(&mut self) -> Result<(), HardwareError> {
        self.stop_command_thread();
        self.stop_report_thread();
        self.shared = Arc::new(Shared::default());
        self.last = None;
        self.last_generation = 0;
        let conn = self.open(self.cfg.command_port)?;
        self.client = Some(CommandClient::new(conn));
        let (_, data) = self.request(reg::GET_VERSION, &[])?;
        let end = data.iter().position(|&b| b == 0).unwrap_or(data.len());
        self.version = String::from_utf8_lossy(&data[..end]).into_owned();
        let (major, minor, patch) = parse_firmware_version(&self.version)
            .ok_or_else(|| refused(format!("unreadable firmware version '{}'", self.version)))?;
        if (major, minor, patch) >= (1, 8, 6) {
            if let Some(c) = self.client.as_mut() {
                c.prot_id = proto::PROTOCOL_PRIVATE_V3;
            }
        }
        if let Some(axis) = self
            .version
            .split(',')
            .next()
            .and_then(|a| a.trim().parse::<usize>().ok())
        {
            if axis != self.cfg.joints {
                return Err(refused(format!(
                    "the arm has {axis} axes, the configuration {}",
                    self.cfg.joints
                )));
            }
        }
        self.protections = None;
        if self.cfg.protection.enabled {
            if (major, minor, patch) < (1, 2, 11) {
                return Err(refused(format!(
                    "firmware {major}.{minor}.{patch}: the arm's protections need 1.2.11 or later"
                )));
            }
            self.set_protections()?;
        }
        let report = self.open(self.cfg.report_port)?;
        let shared = Arc::clone(&self.shared);
        let cfg = self.cfg.clone();
        let epoch = self.epoch;
        let n = self.cfg.joints;
        self.report_thread = Some(
            std::thread::Builder::new()
                .name("xarm-report".into())
                .spawn(move || report_loop(report, shared, cfg, epoch, n))
                .map_err(other)?,
        );
        let t0 = Instant::now();
        while self.shared.state.generation() == 0 {
            if t0.elapsed().as_secs_f64() > self.cfg.connect_timeout_s {
                return Err(connect_err("no report frame arrived"));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(())
    }

    fn activate(&mut self, actuation: Actuation) -> Result<(), HardwareError> {
        self.stop_command_thread();
        let (e, w) = self.error_codes()?;
        if e != 0 {
            return Err(refused(format!(
                "the arm has error {e} (warning {w}); clear it (clear_errors) once its cause is understood"
            )));
        }
        if w != 0 {
            self.request(reg::CLEAN_WAR, &[])?;
        }
        self.shared.device_error.store(0, Ordering::Release);
        self.shared.command_down.store(false, Ordering::Release);
        match actuation {
            Actuation::Torque => {
                return Err(refused(
                    "the xArm has no torque interface (use servo actuation)",
                ))
            }
            Actuation::Manual => self.set_mode_and_start(proto::mode::MANUAL)?,
            Actuation::Servo => {
                self.set_mode_and_start(proto::mode::SERVO)?;
                // The first target is where the arm is, so a Hold never jumps.
                let q = self.last.map(|s| s.q).unwrap_or([0.0; MAX_JOINTS]);
                self.shared.target.write(&Target { q });
                self.start_command_thread()?;
            }
        }
        self.actuation = Some(actuation);
        Ok(())
    }

    /// Stops streaming and leaves the arm in position mode, holding where it is.
    fn deactivate(&mut self) -> Result<(), HardwareError> {
        self.stop_command_thread();
        self.actuation = None;
        if self.client.is_none() {
            return Ok(());
        }
        self.request(reg::SET_MODE, &[proto::mode::POSITION])?;
        self.request(reg::SET_STATE, &[proto::state::START])?;
        Ok(())
    }

    fn joint_count(&self) -> usize {
        self.cfg.joints
    }

    fn read(&mut self, t: f64, state: &mut ArmState) -> CycleStatus {
        if self.shared.report_down.load(Ordering::Acquire) {
            return CycleStatus::Disconnected;
        }
        let fresh = match self.shared.state.try_read::<Snapshot>() {
            Some((s, g)) => {
                let fresh = g != self.last_generation;
                self.last = Some(s);
                self.last_generation = g;
                fresh
            }
            None => false,
        };
        let Some(s) = self.last else {
            return CycleStatus::Disconnected;
        };
        let age = self.epoch.elapsed().as_secs_f64() - s.recv_s;
        if age > self.cfg.stale_periods * self.cfg.report_period_s {
            return CycleStatus::Disconnected;
        }
        let n = self.cfg.joints;
        state.t = t - age;
        state.n = n;
        state.q[..n].copy_from_slice(&s.q[..n]);
        state.qd[..n].copy_from_slice(&s.qd[..n]);
        state.tau[..n].copy_from_slice(&s.tau[..n]);
        if !s.q[..n].iter().chain(&s.tau[..n]).all(|x| x.is_finite()) {
            return CycleStatus::InvalidData;
        }
        if self.actuation.is_some() && s.state == proto::state::STOPPED {
            let code = (self.shared.device_error.load(Ordering::Acquire) & 0xFF) as u16;
            return CycleStatus::DeviceError(if code != 0 { code } else { ERR_ARM_STOPPED });
        }
        if fresh {
            CycleStatus::Ok
        } else {
            CycleStatus::Stale
        }
    }

    fn write(&mut self, _t: f64, command: &ArmCommand) -> CycleStatus {
        if self.shared.command_down.load(Ordering::Acquire) {
            return CycleStatus::Disconnected;
        }
        let code = self.shared.device_error.load(Ordering::Acquire);
        if code != 0 {
            return CycleStatus::DeviceError((code & 0xFF) as u16);
        }
        match (*command, self.actuation) {
            (ArmCommand::Hold, _) => CycleStatus::Ok,
            (ArmCommand::Servo { n, q }, Some(Actuation::Servo)) => {
                if n != self.cfg.joints || !q[..n].iter().all(|x| x.is_finite()) {
                    return CycleStatus::InvalidData;
                }
                let mut t = Target {
                    q: [0.0; MAX_JOINTS],
                };
                t.q[..n].copy_from_slice(&q[..n]);
                self.shared.target.write(&t);
                if let Some(w) = &self.command_waker {
                    w.unpark();
                }
                CycleStatus::Ok
            }
            _ => CycleStatus::DeviceError(crate::sim::ERR_COMMAND_MISMATCH),
        }
    }
}

#[cfg(test)]
mod tests;
