//! [`Injecting`]: the hardware as the loop sees it while faults are injected. Its cycle methods run
//! on the loop's thread and keep to its rules: no allocation, no blocking (the record is copied out
//! with `try_lock`), no panic.

use super::{InjectKind, Injection, SURFACE_JUMP_S};
use crate::hardware::{
    Arm, ArmCommand, ArmState, CycleStatus, Disturbance, ForceSensor, Hand, Hardware, Truth,
    WrenchSample,
};
use crate::hw::ft300_proto;
use crate::service::{Activity, Operator, TelemetryCursor};
use nalgebra::Vector3;
use std::sync::{Arc, Mutex};

use super::stuck::StuckDetector;

/// One injection's life in a run, as the decorator saw it.
#[derive(Debug, Clone, Copy)]
pub(super) struct Armed {
    pub inj: Injection,
    /// Loop time it began.
    pub began: Option<f64>,
    /// Whether the loop was already in its safe state then.
    pub safe_before: bool,
    /// Whether this backend could make it (a surface jump needs the simulator).
    pub supported: bool,
    /// Loop time of the first tick in the safe state after it began.
    pub detected: Option<f64>,
    /// The largest pressing force from the onset on, N.
    pub peak_n: f64,
    /// Loop time from the onset on with the pressing force above the force cap `f_cap`, s.
    pub above_cap_s: f64,
    /// Readings left to spoil (ft-nan).
    left: u32,
    /// The last heartbeat the decorator sent for the console (heartbeat-loss), loop time.
    pub last_heartbeat_t: f64,
}

impl Armed {
    pub(super) fn new(inj: Injection) -> Self {
        Self {
            inj,
            began: None,
            safe_before: false,
            supported: true,
            detected: None,
            peak_n: 0.0,
            above_cap_s: 0.0,
            left: inj.value as u32,
            last_heartbeat_t: f64::NAN,
        }
    }

    /// Whether the fault is under way at `t` (an instant kind: only at its first tick).
    fn active(&self, t: f64) -> bool {
        self.began
            .is_some_and(|b| t == b || t - b < self.inj.duration_s() - 1e-9)
    }
}

/// A backend with faults injected into what it delivers: `read_arm` and `read_sensor` return
/// corrupted readings while a fault is under way, a surface jump moves the simulated back, and an
/// abort, a solver failure, a lost heartbeat and the loop's panic go through the operator's
/// command path. The
/// injections' clock (seconds after the sweep began) and what the loop did are read from its
/// telemetry, as a console would.
pub struct Injecting<H> {
    inner: H,
    armed: Vec<Armed>,
    log: Arc<Mutex<Vec<Armed>>>,
    operator: Operator,
    telemetry: TelemetryCursor,
    stuck: Option<Arc<StuckDetector>>,
    /// Loop time the sweep began, from telemetry.
    sweep_t0: Option<f64>,
    /// The loop was in its safe state at the last sample.
    in_safe: bool,
    /// The controller's force cap `f_cap`, N, and the loop time of the last sample observed.
    force_cap_n: f64,
    last_sample_t: Option<f64>,
    /// A scan has been seen running, and has finished (the decorator passes everything through
    /// then).
    scan_seen: bool,
    scan_over: bool,
    /// The FT300 stream decoder the sensor's samples pass through when CRC errors are injected.
    ft_stream: Option<Box<ft300_proto::StreamParser>>,
    /// What the loop was given last: a stale reading repeats it.
    last_arm: ArmState,
    last_ft: WrenchSample,
}

impl<H: Hardware> Injecting<H> {
    /// Prepare (the caller's thread): `log` receives the record of each injection.
    pub(super) fn new(
        inner: H,
        injections: &[Injection],
        operator: Operator,
        log: Arc<Mutex<Vec<Armed>>>,
        stuck: Option<Arc<StuckDetector>>,
        force_cap_n: f64,
    ) -> Self {
        let telemetry = operator.subscribe();
        Self {
            armed: injections.iter().map(|&i| Armed::new(i)).collect(),
            ft_stream: injections
                .iter()
                .any(|i| i.kind == InjectKind::FtCrcBurst)
                .then(|| Box::new(ft300_proto::StreamParser::new())),
            last_arm: ArmState::new(0),
            inner,
            log,
            operator,
            telemetry,
            stuck,
            sweep_t0: None,
            in_safe: false,
            force_cap_n,
            last_sample_t: None,
            scan_seen: false,
            scan_over: false,
            last_ft: WrenchSample::default(),
        }
    }

    /// What the loop published last (the tick before this one): the sweep's start, the safe
    /// state, the force, and the scan's end.
    fn observe(&mut self) {
        let Some(s) = self.telemetry.latest() else {
            return;
        };
        match s.scan_id {
            Some(_) => self.scan_seen = true,
            None if self.scan_seen => self.scan_over = true,
            None => {}
        }
        if self.scan_over {
            return;
        }
        if s.activity == Activity::Sweep && self.sweep_t0.is_none() {
            self.sweep_t0 = Some(s.t);
        }
        self.in_safe = s.activity == Activity::Safe;
        let force_n = if s.force_true_n.is_finite() {
            s.force_true_n
        } else {
            s.force_measured_n
        };
        // The time since the last sample counts as above the cap when this one is (a sample seen
        // twice adds nothing).
        let dt = self.last_sample_t.map_or(0.0, |t0| (s.t - t0).max(0.0));
        self.last_sample_t = Some(s.t);
        let above = force_n.is_finite() && force_n > self.force_cap_n;
        for a in self.armed.iter_mut() {
            if a.began.is_none_or(|b| s.t < b) {
                continue;
            }
            if force_n.is_finite() {
                a.peak_n = a.peak_n.max(force_n);
            }
            if above && a.began.is_some_and(|b| s.t - dt >= b - 1e-9) {
                a.above_cap_s += dt;
            }
            if self.in_safe && a.detected.is_none() {
                a.detected = Some(s.t);
            }
        }
    }

    /// Starts the injections due at `t` (after the arm's read: the simulated world is at `t`),
    /// and stands in for the console's heartbeat until a heartbeat loss begins.
    fn start_due(&mut self, t: f64) {
        let ts = self.sweep_t0.map(|t0| t - t0);
        for a in self.armed.iter_mut() {
            if a.began.is_none() && ts.is_some_and(|ts| ts + 1e-9 >= a.inj.t_s) {
                a.began = Some(t);
                a.safe_before = self.in_safe;
                match a.inj.kind {
                    InjectKind::SurfaceJump => {
                        // Toward the probe: against its axis, which points into the back. The
                        // simulator moves its surface along the whole jump itself, with the
                        // surface's velocity in the contact.
                        let toward = self.inner.truth().map_or(Vector3::zeros(), |tr| {
                            -(tr.probe_pose.rotation * Vector3::z())
                        });
                        a.supported = self.inner.disturb(&Disturbance::SurfaceMove {
                            shift: toward * (a.inj.value / 1000.0),
                            duration_s: SURFACE_JUMP_S,
                        });
                    }
                    InjectKind::Abort => {
                        self.operator.abort();
                    }
                    InjectKind::QpInfeasible => {
                        self.operator.fail_next_qp();
                    }
                    InjectKind::LoopPanic => {
                        self.operator.panic_loop();
                    }
                    InjectKind::DetectorStuck => {
                        if let Some(s) = &self.stuck {
                            s.begin(t);
                        }
                    }
                    _ => {}
                }
            }
            if a.inj.kind == InjectKind::HeartbeatLoss && a.began.is_none() {
                self.operator.heartbeat();
                a.last_heartbeat_t = t;
            }
        }
    }

    /// The arm's reading as the active injections spoil it.
    fn spoil_arm(&self, t: f64, state: &mut ArmState, mut status: CycleStatus) -> CycleStatus {
        for a in &self.armed {
            match a.inj.kind {
                InjectKind::ArmReportStale if a.active(t) => {
                    *state = self.last_arm;
                    status = CycleStatus::Stale;
                }
                // A real arm stays in error until it is cleared.
                InjectKind::ArmError if a.began.is_some() => {
                    status = CycleStatus::DeviceError(a.inj.value as u16);
                }
                _ => {}
            }
        }
        status
    }

    /// The sensor's sample as the active injections spoil it.
    fn spoil_sensor(&mut self, t: f64, sample: &mut WrenchSample) {
        let fresh = sample.seq != self.last_ft.seq;
        let mut crc_burst = false;
        for a in self.armed.iter_mut() {
            let active = a.active(t);
            match a.inj.kind {
                InjectKind::FtSilent if active => *sample = self.last_ft,
                InjectKind::FtCrcBurst if active => crc_burst = true,
                InjectKind::FtSaturate if active => {
                    for v in sample.wrench.iter_mut().take(3) {
                        *v = ft300_proto::SATURATED_COUNTS as f64
                            * ft300_proto::FORCE_N_PER_COUNT
                            * v.signum();
                    }
                }
                InjectKind::FtNan if fresh && a.began.is_some() && a.left > 0 => {
                    a.left -= 1;
                    sample.wrench.fill(f64::NAN);
                }
                _ => {}
            }
        }
        if let (Some(parser), true) = (self.ft_stream.as_mut(), fresh) {
            // The sample travels as an FT300 stream frame through the driver's decoder; in a
            // burst its CRC is broken, and the decoder (which resyncs on its own) drops it.
            let mut w = [0.0; 6];
            w.copy_from_slice(sample.wrench.as_slice());
            let counts = ft300_proto::wrench_to_counts(&w);
            let mut frame = [0u8; ft300_proto::STREAM_FRAME_LEN];
            ft300_proto::encode_stream_frame(&mut frame, &counts);
            if crc_burst {
                frame[ft300_proto::STREAM_FRAME_LEN - 1] ^= 0xA5;
            }
            let mut decoded = None;
            for b in frame {
                if let Some(c) = parser.push(b) {
                    decoded = Some(c);
                }
            }
            match decoded {
                Some(c) => {
                    let w = ft300_proto::counts_to_wrench(&c);
                    for (dst, src) in sample.wrench.iter_mut().zip(w) {
                        *dst = src;
                    }
                }
                None => *sample = self.last_ft,
            }
        }
    }

    /// Copies the record out for the caller, unless it is reading it just now.
    fn publish(&self) {
        if let Ok(mut log) = self.log.try_lock() {
            if log.len() == self.armed.len() {
                log.copy_from_slice(&self.armed);
            }
        }
    }
}

impl<H: Hardware> Hardware for Injecting<H> {
    fn arm(&mut self) -> &mut dyn Arm {
        self.inner.arm()
    }
    fn sensor(&mut self) -> &mut dyn ForceSensor {
        self.inner.sensor()
    }

    fn read_arm(&mut self, t: f64, state: &mut ArmState) -> CycleStatus {
        let status = self.inner.read_arm(t, state);
        self.observe();
        if self.scan_over {
            return status;
        }
        self.start_due(t);
        let status = self.spoil_arm(t, state, status);
        self.last_arm = *state;
        self.publish();
        status
    }

    fn read_sensor(&mut self, t: f64, sample: &mut WrenchSample) -> CycleStatus {
        let status = self.inner.read_sensor(t, sample);
        if !self.scan_over {
            self.spoil_sensor(t, sample);
            self.last_ft = *sample;
        }
        status
    }

    fn write_arm(&mut self, t: f64, command: &ArmCommand) -> CycleStatus {
        self.inner.write_arm(t, command)
    }
    fn truth(&self) -> Option<Truth> {
        self.inner.truth()
    }
    fn disturb(&mut self, d: &Disturbance) -> bool {
        self.inner.disturb(d)
    }
    fn hand(&mut self) -> Option<&mut dyn Hand> {
        self.inner.hand()
    }
}
