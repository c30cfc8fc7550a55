//! A virtual xArm 6: answers the controller's private protocol on the command channel and streams
//! the real-time (87-byte, 100 Hz) and rich (245-byte, 5 Hz) report channels, over TCP and/or the
//! Unix sockets `DIR/xarmcontroller_uds_<port>` that the vendor SDK prefers, and moves the
//! embedded simulator's arm ([`Simulator`], servo actuation, with contact) in wall-clock time.
//!
//! What it does, as the real arm does (vendor SDK 1.18.4, `xarm/x3/base.py`, `xarm/x3/xarm.py`,
//! `xarm/core/wrapper/uxbus_cmd.py`; UFACTORY's servo-mode guide):
//! - `motion_enable` (11), `set_mode` (19, applied at the next `set_state(0)`), `set_state` (12:
//!   0 start, 3 pause, 4 stop), `get_state` (13), `get_err_warn_code` (15), `clean_error` /
//!   `clean_warn` (16, 17), version (1), serial numbers (2), command count (14), TCP pose (41),
//!   joint positions / velocities / efforts (42), joint torques (55);
//! - servo mode (1): `move_servoj` (29) hands the target to the servo as it arrives, which acts on
//!   it one servo period (`servo_latency_s`, 4 ms) later, as the embedded simulator's servo does
//!   for a target the loop writes;
//!   joint velocity mode (4): `vc_set_joint_velocity` (81) with its optional duration;
//! - refusals with the arm's codes: a target outside the joint limits raises error 23 ("Joints
//!   Angle Exceed Limit"), a servo target whose TCP is more than 10 mm from the previous target's
//!   raises error 60 ("Linear speed exceeded limit in servo_j mode"), a joint speed above the
//!   URDF limit error 24; the arm then stops (state 4) until the error is cleaned, motion enabled
//!   and the state set to 0; motion requests while the arm cannot move carry status bit 0x10;
//!   unknown registers are answered with the invalid bit 0x08 and warning 13;
//! - the arm's own protections (`set_collision_sensitivity`, `set_reduced_max_tcp_speed`,
//!   `set_reduced_tcp_boundary`, `set_fence_mode`, `set_reduced_mode`, `get_reduced_states`),
//!   stored and enforced whether a host is connected or not (see `safety`): C35 at the boundary,
//!   C60 above the reduced TCP speed, C31 on a large external force.
//!
//! Faults can be injected: delayed or dropped replies, reports that stop, report jitter.
//!
//! The emulator is not real-time code: its threads share the arm through a `Mutex`.

use super::net::{self, Conn};
use super::xarm_proto::{
    self as proto, error_code, mode, reg, state, warn_code, FrameAssembler, FrameKind, Report,
    RichInfo, MAX_FRAME, REAL_REPORT_LEN, RICH_REPORT_LEN,
};
use crate::hardware::{Actuation, ArmCommand, ArmState, Hardware, Truth, MAX_JOINTS};
use crate::model::{FrameId, ModelData, RobotModel};
use crate::rng::Rng;
use crate::sim::Simulator;
use std::io::{self, Read, Write};
use std::net::{IpAddr, SocketAddr, TcpListener};
use std::os::unix::net::UnixListener;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

mod config;
mod safety;
mod serve;

pub use config::{
    board_start, ArmStatus, EmulatorError, Endpoints, XArmEmulatorConfig, XArmFaults,
};

pub use safety::{Protection, COLLISION_FORCE_N};

use serve::{bind_unix, lock, serve_commands, serve_reports, Channel, Listener};

/// The version text the virtual arm reports (under 40 bytes: the SDK cuts it at the first NUL and
/// drops the last character when there is none): 6 axes, type 6 (xArm 6), a 1300-series serial, and
/// firmware 2.3.0 (so the SDK sends `set_mode`'s detection parameter and `vc_set_joint_velocity`'s
/// duration, and switches to protocol 3).
pub const VERSION: &str = "6,6,XI1300EMU0001,AC1300EMU0001,v2.3.0";
/// Largest TCP step between two servo targets (UFACTORY: "no more than 10 mm").
pub const MAX_SERVO_STEP_M: f64 = 0.010;

/// The arm and its controller's state machine.
pub struct ArmCore {
    sim: Simulator,
    model: RobotModel,
    data: ModelData,
    tcp: FrameId,
    n: usize,
    lower: [f64; MAX_JOINTS],
    upper: [f64; MAX_JOINTS],
    vmax: [f64; MAX_JOINTS],
    t: f64,
    enabled: bool,
    state: u8,
    mode: u8,
    pending_mode: u8,
    error: u8,
    warn: u8,
    last_target: [f64; MAX_JOINTS],
    last_target_t: f64,
    velocity: [f64; MAX_JOINTS],
    velocity_until: f64,
    velocity_q: [f64; MAX_JOINTS],
    arm: ArmState,
    servo_targets: u64,
    requests: u64,
    /// The wall clock the arm's time is counted on (set by [`XArmEmulator::start`]); without it,
    /// the time of the last step.
    clock: Option<Instant>,
    /// The servo's cycle, s, and the cycle of the last target handed to it.
    servo_period: f64,
    last_slot: f64,
    /// Notified when the simulated FT300 has taken a new sample (waited on with the core's lock).
    sensor_signal: Arc<Condvar>,
    /// The protections the host set.
    protection: Protection,
}

/// The outcome of one request.
enum Answer {
    Reply { status: u8, len: usize },
}

fn f32s(q: &[f64]) -> [f32; 7] {
    std::array::from_fn(|i| q.get(i).copied().unwrap_or(0.0) as f32)
}

impl ArmCore {
    /// `model` is the controller's model (its kinematics: joint limits, the TCP frame).
    pub fn new(
        mut sim: Simulator,
        model: &RobotModel,
        tcp_frame: &str,
    ) -> Result<Self, EmulatorError> {
        let n = model.nv();
        if n == 0 || n > 7 {
            return Err(EmulatorError::Joints(n));
        }
        let tcp = model
            .frame_id(tcp_frame)
            .ok_or_else(|| EmulatorError::NoFrame(tcp_frame.to_string()))?;
        let mut lower = [0.0; MAX_JOINTS];
        let mut upper = [0.0; MAX_JOINTS];
        let mut vmax = [0.0; MAX_JOINTS];
        for (i, j) in model.joints().iter().enumerate().take(n) {
            lower[i] = j.lower;
            upper[i] = j.upper;
            vmax[i] = if j.velocity > 0.0 {
                j.velocity
            } else {
                f64::INFINITY
            };
        }
        sim.arm().activate(Actuation::Servo)?;
        let mut arm = ArmState::new(n);
        let _ = sim.arm().read(0.0, &mut arm);
        let mut q = [0.0; MAX_JOINTS];
        q[..n].copy_from_slice(arm.q());
        Ok(Self {
            sim,
            data: ModelData::new(model),
            model: model.clone(),
            tcp,
            n,
            lower,
            upper,
            vmax,
            t: 0.0,
            enabled: false,
            state: state::STOPPED,
            mode: mode::POSITION,
            pending_mode: mode::POSITION,
            error: 0,
            warn: 0,
            last_target: q,
            last_target_t: f64::NEG_INFINITY,
            velocity: [0.0; MAX_JOINTS],
            velocity_until: 0.0,
            velocity_q: q,
            arm,
            servo_targets: 0,
            requests: 0,
            clock: None,
            servo_period: 0.004,
            last_slot: f64::NEG_INFINITY,
            sensor_signal: Arc::new(Condvar::new()),
            protection: Protection::default(),
        })
    }

    fn q(&self) -> [f64; MAX_JOINTS] {
        let mut q = [0.0; MAX_JOINTS];
        q[..self.n].copy_from_slice(self.arm.q());
        q
    }

    fn movable(&self) -> bool {
        self.enabled && self.error == 0 && matches!(self.state, state::MOVING | state::SLEEPING)
    }

    fn status_byte(&self) -> u8 {
        let mut s = 0;
        if self.error != 0 {
            s |= proto::status::ERROR;
        }
        if self.warn != 0 {
            s |= proto::status::WARNING;
        }
        if !self.movable() {
            s |= proto::status::CANNOT_MOVE;
        }
        s
    }

    /// The arm's time now: the wall clock since start, never before the last step.
    fn now(&self) -> f64 {
        self.clock
            .map_or(self.t, |c| c.elapsed().as_secs_f64())
            .max(self.t)
    }

    /// The servo cycle a target arriving at `arrival` is taken in: the nearest cycle, or the one
    /// after the last target's when that one is taken already (the servo takes one target a
    /// cycle, in order, and falls behind by at most one cycle). Stamped on the servo's own grid,
    /// successive targets are whole cycles apart, as the arm's servo sees them, whatever the jitter
    /// of their arrival (stamped with the arrival itself, a target 3.9 ms after the last one and
    /// the next 4.1 ms after it would make the plant's velocity feedforward lapse for 0.2 ms, a
    /// jerk the FT300 reads as newtons). A target is acted on `servo_latency_s` ± half a cycle
    /// after it arrives, depending on the phase of the loop against the arm's cycle:
    /// `servo_latency_s` on average over phases, as the simulator's servo acts on the loop's.
    fn servo_slot(&mut self, arrival: f64) -> f64 {
        let p = self.servo_period;
        let nearest = (arrival / p).round() * p;
        // Both are on the servo's grid: the same cycle as the last target's, or another.
        let slot = if (nearest - self.last_slot).abs() < 0.5 * p {
            self.last_slot + p
        } else {
            nearest.max(self.last_slot)
        };
        self.last_slot = slot;
        slot
    }

    fn hold_here(&mut self) {
        let q = self.q();
        self.last_target = q;
        self.velocity = [0.0; MAX_JOINTS];
        self.velocity_q = q;
        let cmd = ArmCommand::Servo { n: self.n, q };
        let t = self.now();
        let _ = self.sim.arm().write(t, &cmd);
    }

    fn raise(&mut self, code: u8) {
        self.error = code;
        self.state = state::STOPPED;
        self.hold_here();
    }

    fn within_limits(&self, q: &[f64; MAX_JOINTS]) -> bool {
        (0..self.n).all(|i| {
            q[i].is_finite() && q[i] >= self.lower[i] - 1e-6 && q[i] <= self.upper[i] + 1e-6
        })
    }

    fn tcp_position(&mut self, q: &[f64; MAX_JOINTS]) -> nalgebra::Vector3<f64> {
        self.model.forward_kinematics(&mut self.data, &q[..self.n]);
        self.model
            .frame_pose(&self.data, self.tcp)
            .translation
            .vector
    }

    /// Advances the arm to wall time `t`.
    pub fn step(&mut self, t: f64) {
        let dt = (t - self.t).max(0.0);
        self.t = t;
        if self.movable() {
            // Servo targets went to the servo when they arrived (`MOVE_SERVOJ`).
            if self.mode == mode::JOINT_VELOCITY {
                let active = t < self.velocity_until;
                if active {
                    let mut q = self.velocity_q;
                    for i in 0..self.n {
                        q[i] += self.velocity[i] * dt;
                    }
                    if let Some(code) = self.velocity_step_refusal(&q, dt) {
                        self.raise(code);
                    } else {
                        self.velocity_q = q;
                        let _ = self.sim.arm().write(t, &ArmCommand::Servo { n: self.n, q });
                        self.last_target_t = t;
                    }
                }
            }
        }
        let mut arm = self.arm;
        let samples = self.ft300_sample_number();
        let _ = self.sim.arm().read(t, &mut arm);
        self.arm = arm;
        if self.ft300_sample_number() != samples {
            self.sensor_signal.notify_all();
        }
        self.detect_collision();
        if self.movable() {
            self.state = if t - self.last_target_t < 0.1 {
                state::MOVING
            } else {
                state::SLEEPING
            };
        }
    }

    /// The common part of a report frame.
    pub fn report(&self) -> Report {
        let pose = self
            .sim
            .truth()
            .map(|tr| {
                let p = tr.probe_pose.translation.vector * 1000.0;
                let (r, pi, y) = tr.probe_pose.rotation.euler_angles();
                [
                    p.x as f32, p.y as f32, p.z as f32, r as f32, pi as f32, y as f32,
                ]
            })
            .unwrap_or([0.0; 6]);
        Report {
            state: self.state,
            mode: self.mode,
            cmd_num: 0,
            angles: f32s(self.arm.q()),
            pose,
            torques: f32s(&self.arm.tau[..self.n]),
        }
    }

    fn rich_info(&self) -> RichInfo {
        let bits = if self.enabled { (1u8 << self.n) - 1 } else { 0 };
        RichInfo {
            mtbrake: bits,
            mtable: bits,
            error_code: self.error,
            warn_code: self.warn,
            axis: self.n as u8,
            arm_type: 6,
            collision_sensitivity: self.protection.collision_sensitivity,
            teach_sensitivity: 3,
        }
    }

    /// Snapshot for tests and the command line.
    pub fn status(&self) -> ArmStatus {
        ArmStatus {
            t: self.t,
            q: self.q(),
            state: self.state,
            mode: self.mode,
            enabled: self.enabled,
            error_code: self.error,
            warn_code: self.warn,
            servo_targets: self.servo_targets,
            requests: self.requests,
            truth: self.sim.truth(),
            protection: self.protection,
        }
    }

    /// The number of the simulated FT300's latest sample (0: none yet).
    pub fn ft300_sample_number(&self) -> u64 {
        self.sim.ft300().latest().seq
    }

    /// When the simulated FT300's next sample exists, s on the arm's clock: its instant plus the
    /// one integration substep that takes it.
    pub fn next_ft300_sample_s(&self) -> f64 {
        let ft = self.sim.ft300();
        let p = ft.period_s();
        let l = ft.latest();
        let next = if l.seq == 0 {
            0.0
        } else {
            ((l.t / p).round() + 1.0) * p
        };
        next + self.sim.plant().substep_s()
    }

    /// Notified (with the core's lock) whenever the simulated FT300 takes a sample.
    pub fn sensor_signal(&self) -> Arc<Condvar> {
        Arc::clone(&self.sensor_signal)
    }

    /// The simulated FT300's latest sample (sensor frame, with the device's bias, noise and
    /// quantisation), `[N; N·m]`.
    pub fn ft300_wrench(&self) -> [f64; 6] {
        let w = self.sim.ft300().latest().wrench;
        std::array::from_fn(|i| w[i])
    }

    /// The simulator, for tests (e.g. to push the probe by hand).
    pub fn simulator_mut(&mut self) -> &mut Simulator {
        &mut self.sim
    }

    fn invalid(&mut self) -> Answer {
        self.warn = warn_code::PARAMETER_ERROR;
        Answer::Reply {
            status: self.status_byte() | proto::status::INVALID,
            len: 0,
        }
    }

    /// Answers one request; reply data goes to `out`.
    fn handle(&mut self, register: u8, p: &[u8], out: &mut [u8]) -> Answer {
        self.requests += 1;
        let mut len = 0;
        match register {
            reg::GET_VERSION | reg::GET_ROBOT_SN => {
                out[..40].fill(0);
                let text: &[u8] = if register == reg::GET_VERSION {
                    VERSION.as_bytes()
                } else {
                    b"XI1300EMU0001\0AC1300EMU0001"
                };
                out[..text.len()].copy_from_slice(text);
                len = 40;
            }
            reg::MOTION_EN => {
                if p.len() != 2 {
                    return self.invalid();
                }
                self.enabled = p[1] != 0;
                if !self.enabled {
                    self.state = state::STOPPED;
                    self.hold_here();
                }
            }
            reg::SET_STATE => {
                let Some(&s) = p.first() else {
                    return self.invalid();
                };
                match s {
                    state::START => {
                        if self.enabled && self.error == 0 {
                            if self.pending_mode != self.mode || self.state == state::STOPPED {
                                let actuation = if self.pending_mode == mode::MANUAL {
                                    Actuation::Manual
                                } else {
                                    Actuation::Servo
                                };
                                let _ = self.sim.arm().activate(actuation);
                                self.mode = self.pending_mode;
                                self.hold_here();
                            }
                            self.state = state::SLEEPING;
                        }
                    }
                    state::PAUSED => {
                        if self.movable() {
                            self.state = state::PAUSED;
                        }
                    }
                    state::STOPPED => {
                        self.state = state::STOPPED;
                        self.hold_here();
                    }
                    _ => return self.invalid(),
                }
            }
            reg::GET_STATE => {
                out[0] = self.state;
                len = 1;
            }
            reg::GET_CMDNUM => {
                out[..2].fill(0);
                len = 2;
            }
            reg::GET_ERROR => {
                out[0] = self.error;
                out[1] = self.warn;
                len = 2;
            }
            reg::CLEAN_ERR => {
                self.error = 0;
            }
            reg::CLEAN_WAR => {
                self.warn = 0;
            }
            reg::SET_MODE => match p.first() {
                Some(&m)
                    if matches!(
                        m,
                        mode::POSITION | mode::SERVO | mode::MANUAL | mode::JOINT_VELOCITY
                    ) =>
                {
                    self.pending_mode = m;
                }
                _ => return self.invalid(),
            },
            reg::MOVE_SERVOJ => {
                let Ok(q32) = proto::decode_servoj(p) else {
                    return self.invalid();
                };
                if self.movable() && self.mode == mode::SERVO {
                    let mut q = [0.0; MAX_JOINTS];
                    for i in 0..self.n {
                        q[i] = f64::from(q32[i]);
                    }
                    self.servo_target(q);
                }
            }
            reg::VC_SET_JOINTV => {
                let Ok(v) = proto::decode_joint_velocity(p) else {
                    return self.invalid();
                };
                if self.movable() && self.mode == mode::JOINT_VELOCITY {
                    let mut fast = false;
                    for i in 0..self.n {
                        let s = f64::from(v.speeds[i]);
                        fast |= !s.is_finite() || s.abs() > self.vmax[i];
                        self.velocity[i] = s;
                    }
                    if fast {
                        self.raise(error_code::SPEED_LIMIT);
                    } else {
                        // Duration: > 0 stops after that time; 0 or absent (or negative) runs on.
                        self.velocity_until = match v.duration_s {
                            Some(d) if d > 0.0 => self.t + f64::from(d),
                            _ => f64::INFINITY,
                        };
                        if self.last_target_t < self.t - 0.1 {
                            self.velocity_q = self.q();
                        }
                    }
                }
            }
            reg::GET_TCP_POSE => {
                let r = self.report();
                len = proto::put_f32s(out, &r.pose).unwrap_or(0);
            }
            reg::GET_JOINT_POS => {
                let num = p.first().map_or(1, |&b| (b & 0x0F).clamp(1, 3)) as usize;
                let mut k = proto::put_f32s(out, &f32s(self.arm.q())).unwrap_or(0);
                if num >= 2 {
                    k += proto::put_f32s(&mut out[k..], &f32s(self.arm.qd())).unwrap_or(0);
                }
                if num >= 3 {
                    k +=
                        proto::put_f32s(&mut out[k..], &f32s(&self.arm.tau[..self.n])).unwrap_or(0);
                }
                len = k;
            }
            reg::GET_JOINT_TAU => {
                len = proto::put_f32s(out, &f32s(&self.arm.tau[..self.n])).unwrap_or(0);
            }
            r => match self.protection.handle(r, p, out) {
                Some(Some(n)) => len = n,
                Some(None) => return self.invalid(),
                None => {
                    self.warn = warn_code::UNKNOWN_COMMAND;
                    return Answer::Reply {
                        status: self.status_byte() | proto::status::INVALID,
                        len: 0,
                    };
                }
            },
        }
        Answer::Reply {
            status: self.status_byte(),
            len,
        }
    }
}

/// The running virtual arm. Dropping it (or [`XArmEmulator::shutdown`]) stops every thread and
/// removes its Unix sockets.
pub struct XArmEmulator {
    core: Arc<Mutex<ArmCore>>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    conns: Arc<Mutex<Vec<JoinHandle<()>>>>,
    endpoints: Endpoints,
}

impl XArmEmulator {
    /// Starts the virtual arm around `sim` (built in servo actuation at its start configuration;
    /// `model` is the controller's model, for the joint limits and the TCP frame).
    pub fn start(sim: Simulator, model: &RobotModel, cfg: XArmEmulatorConfig) -> io::Result<Self> {
        if let Some(ip) = cfg.bind {
            if !ip.is_loopback() {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidInput,
                    format!(
                        "{ip} is not a loopback address: the virtual arm serves this machine only"
                    ),
                ));
            }
        }
        if !(cfg.tick_s > 0.0 && cfg.tick_s <= 0.1) {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "tick_s must be in (0, 0.1]",
            ));
        }
        let core = ArmCore::new(sim, model, &cfg.tcp_frame)
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e))?;
        let mut listeners: Vec<(Listener, Channel)> = Vec::new();
        let mut endpoints = Endpoints::default();
        let ports = [
            (cfg.command_port, Channel::Command),
            (cfg.report_port, Channel::Real),
            (cfg.rich_port, Channel::Rich),
        ];
        if let Some(ip) = cfg.bind {
            for (port, ch) in ports {
                let l = TcpListener::bind(SocketAddr::new(ip, port))?;
                l.set_nonblocking(true)?;
                let addr = l.local_addr()?;
                match ch {
                    Channel::Command => endpoints.command = Some(addr),
                    Channel::Real => endpoints.report = Some(addr),
                    Channel::Rich => endpoints.rich = Some(addr),
                }
                listeners.push((Listener::Tcp(l), ch));
            }
        }
        if let Some(dir) = &cfg.uds_dir {
            for (port, ch) in ports {
                if port == 0 {
                    return Err(io::Error::new(
                        io::ErrorKind::InvalidInput,
                        "Unix sockets are named by port: give nonzero ports with uds_dir",
                    ));
                }
                let path = net::uds_path(dir, port);
                let l = bind_unix(&path)?;
                l.set_nonblocking(true)?;
                endpoints.uds.push(path.clone());
                listeners.push((Listener::Unix(l, path), ch));
            }
        }
        if listeners.is_empty() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "neither TCP nor Unix sockets",
            ));
        }
        let core = Arc::new(Mutex::new(core));
        let stop = Arc::new(AtomicBool::new(false));
        let conns: Arc<Mutex<Vec<JoinHandle<()>>>> = Arc::new(Mutex::new(Vec::new()));
        let start = Instant::now();
        {
            let mut c = lock(&core);
            c.clock = Some(start);
            c.servo_period = cfg.tick_s;
        }
        let mut threads = Vec::new();
        {
            let core = Arc::clone(&core);
            let stop = Arc::clone(&stop);
            let tick = Duration::from_secs_f64(cfg.tick_s);
            threads.push(
                std::thread::Builder::new()
                    .name("xarm-emu-physics".into())
                    .spawn(move || {
                        let mut deadline = Instant::now();
                        while !stop.load(Ordering::Acquire) {
                            let next_sample = {
                                let mut c = lock(&core);
                                c.step(start.elapsed().as_secs_f64());
                                c.next_ft300_sample_s()
                            };
                            let now = Instant::now();
                            if now >= deadline {
                                deadline += tick;
                                if deadline < now {
                                    deadline = now;
                                }
                            }
                            // The FT300 measures at its own instants, not at the servo's ticks:
                            // the plant is also advanced to each of them, so that a sample is
                            // taken (and streamed) when it is due rather than up to a tick late.
                            // (The plant integrates on a fixed grid, so the extra stops change
                            // nothing else.)
                            let wake =
                                deadline.min(start + Duration::from_secs_f64(next_sample.max(0.0)));
                            // Even when behind, leave the lock free for a while so that replies
                            // and reports are never starved (the plant catches up next step).
                            let pause = wake
                                .checked_duration_since(now)
                                .unwrap_or_default()
                                .max(Duration::from_micros(500));
                            std::thread::sleep(pause);
                        }
                    })?,
            );
        }
        let drops = Arc::new(AtomicU64::new(0));
        for (k, (listener, ch)) in listeners.into_iter().enumerate() {
            let core = Arc::clone(&core);
            let stop = Arc::clone(&stop);
            let conns = Arc::clone(&conns);
            let faults = cfg.faults.clone();
            let drops = Arc::clone(&drops);
            let seed = cfg.seed.wrapping_add(k as u64);
            threads.push(
                std::thread::Builder::new()
                    .name("xarm-emu-accept".into())
                    .spawn(move || {
                        let mut count = 0u64;
                        while !stop.load(Ordering::Acquire) {
                            match listener.accept() {
                                Ok(conn) => {
                                    count += 1;
                                    let core = Arc::clone(&core);
                                    let stop = Arc::clone(&stop);
                                    let faults = faults.clone();
                                    let drops = Arc::clone(&drops);
                                    let rng = Rng::new(seed ^ (count << 32));
                                    let spawned = std::thread::Builder::new()
                                        .name("xarm-emu-conn".into())
                                        .spawn(move || match ch {
                                            Channel::Command => {
                                                serve_commands(conn, &core, &stop, &faults, &drops)
                                            }
                                            Channel::Real | Channel::Rich => serve_reports(
                                                conn, &core, &stop, &faults, ch, start, rng,
                                            ),
                                        });
                                    if let Ok(h) = spawned {
                                        let mut v = conns.lock().unwrap_or_else(|e| e.into_inner());
                                        v.retain(|h| !h.is_finished());
                                        v.push(h);
                                    }
                                }
                                Err(e) if net::is_timeout(&e) => {
                                    std::thread::sleep(Duration::from_millis(5));
                                }
                                Err(_) => std::thread::sleep(Duration::from_millis(20)),
                            }
                        }
                        if let Listener::Unix(_, path) = &listener {
                            let _ = std::fs::remove_file(path);
                        }
                    })?,
            );
        }
        Ok(Self {
            core,
            stop,
            threads,
            conns,
            endpoints,
        })
    }

    pub fn endpoints(&self) -> &Endpoints {
        &self.endpoints
    }

    /// The arm, shared with the emulator's threads (and a virtual FT300 that reads its wrench).
    pub fn core(&self) -> Arc<Mutex<ArmCore>> {
        Arc::clone(&self.core)
    }

    pub fn status(&self) -> ArmStatus {
        lock(&self.core).status()
    }

    /// Stops every thread and removes the Unix sockets.
    pub fn shutdown(mut self) {
        self.stop_all();
    }

    fn stop_all(&mut self) {
        self.stop.store(true, Ordering::Release);
        for h in self.threads.drain(..) {
            let _ = h.join();
        }
        let conns: Vec<_> = self
            .conns
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .drain(..)
            .collect();
        for h in conns {
            let _ = h.join();
        }
    }
}

impl Drop for XArmEmulator {
    fn drop(&mut self) {
        self.stop_all();
    }
}
