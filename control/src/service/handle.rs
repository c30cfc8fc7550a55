//! The caller's side of the service ([`RobotService`]): it prepares everything the loop will run
//! (the backend, the controller, the channels, each scan and demonstration with its memory
//! reserved), hands it over, and takes it back to free it. Code here may allocate and block, but
//! only with timeouts: it runs on the server's or the command line's threads, never on the loop's.

use super::cycle::{Ending, ServiceCycle};
use super::demo::DemoTask;
use super::fallback::Fallback;
use super::imaging::{self, Imager};
use super::io::HardwareIo;
use super::scan::PARK_HEIGHT_M;
use super::supervisor::Supervisor;
use super::task::ScanTask;
use super::telemetry::{TelemetryCursor, TelemetryRing};
use super::{
    calibration_loaded, Ack, Backend, Command, CommandError, DemoRequest, Internal, ScanRequest,
    ServiceConfig, ServiceError, ServiceEvent,
};
use crate::controller::Controller;
use crate::hardware::{Actuation, Hardware};
use crate::phantom::ProbePlacement;
use crate::rt::{self, LoopStats, Speed};
use crate::sim::Simulator;
use crate::ultrasound::{Frame, UltrasoundRenderer};
use nalgebra::Isometry3;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The handle: thread-safe, cheap to share behind an `Arc`.
pub struct RobotService {
    cfg: ServiceConfig,
    commands: SyncSender<Command>,
    acks: Mutex<Receiver<Ack>>,
    events: Mutex<Receiver<Internal>>,
    frames_free: SyncSender<Frame>,
    ring: Arc<TelemetryRing>,
    recorder_progress: Arc<AtomicU64>,
    running: Arc<AtomicBool>,
    heartbeats: Arc<AtomicU64>,
    thread: Mutex<Option<std::thread::JoinHandle<(LoopStats, Backend, ServiceCycle)>>>,
    imager: Mutex<Option<std::thread::JoinHandle<()>>>,
}

/// What the operator's console does, as something that is not the console may do it from any
/// thread, the loop's included: never blocks, never allocates. A hardware decorator given one
/// ([`RobotService::start_with_scan_through`]) acts by the same command path as the operator
/// ([`crate::inject::Injecting`]: an injected abort, a heartbeat that stops).
#[derive(Clone)]
pub struct Operator {
    commands: SyncSender<Command>,
    heartbeats: Arc<AtomicU64>,
    ring: Arc<TelemetryRing>,
}

impl Operator {
    /// Asks the loop to abort the running scan (as [`RobotService::abort`], without waiting for the
    /// acknowledgement); `false` if the command slot was full.
    pub fn abort(&self) -> bool {
        self.commands
            .try_send(Command::Abort(Instant::now()))
            .is_ok()
    }

    /// The console is alive (as [`RobotService::heartbeat`]).
    pub fn heartbeat(&self) {
        self.heartbeats.fetch_add(1, Ordering::AcqRel);
    }

    /// Asks the loop to hand its next QP crossing force bounds (fault injection: the solver's
    /// failure path); `false` if the command slot was full.
    pub fn fail_next_qp(&self) -> bool {
        self.commands.try_send(Command::FailNextQp).is_ok()
    }

    /// Asks the loop's update to panic (fault injection: `loop-panic`, the path a bug in the
    /// update would take); `false` if the command slot was full.
    pub fn panic_loop(&self) -> bool {
        self.commands.try_send(Command::Panic).is_ok()
    }

    /// A reader of the telemetry, starting at the newest sample.
    pub fn subscribe(&self) -> TelemetryCursor {
        self.ring.cursor(None)
    }
}

/// The channels between the handle and the loop, made before either exists.
struct Links {
    commands: (SyncSender<Command>, Receiver<Command>),
    acks: (SyncSender<Ack>, Receiver<Ack>),
    ring: Arc<TelemetryRing>,
    heartbeats: Arc<AtomicU64>,
}

impl RobotService {
    /// Starts the loop on the embedded simulator, the probe parked 8 cm above L5.
    pub fn start(cfg: ServiceConfig) -> Result<Self, ServiceError> {
        Self::launch(cfg, None, None, |hw, _| hw)
    }

    /// Starts the loop on the given arm and sensor (the drivers of `[hardware]`: the real devices
    /// or their emulators), holding the probe wherever the arm is. Only in real time and servo
    /// actuation: the xArm has no torque interface and runs on the wall clock. There is no ground
    /// truth then: frames are rendered, and errors measured, at the probe pose of the model at the
    /// measured joints, and force figures come from the measured force.
    pub fn start_on(cfg: ServiceConfig, hardware: Backend) -> Result<Self, ServiceError> {
        Self::launch(cfg, None, Some(hardware), |hw, _| hw)
    }

    /// Starts the loop with a scan that begins at its first cycle: a batch run whose every tick,
    /// at [`Speed::Max`], is the same from run to run (with [`RobotService::start_scan`] the scan
    /// begins whenever the command arrives, after some ticks of holding).
    pub fn start_with_scan(cfg: ServiceConfig, req: ScanRequest) -> Result<Self, ServiceError> {
        Self::start_with_scan_through(cfg, req, None, |hw, _| hw)
    }

    /// [`RobotService::start_with_scan`] on the given arm and sensor (see
    /// [`RobotService::start_on`]).
    pub fn start_with_scan_on(
        cfg: ServiceConfig,
        req: ScanRequest,
        hardware: Backend,
    ) -> Result<Self, ServiceError> {
        Self::start_with_scan_through(cfg, req, Some(hardware), |hw, _| hw)
    }

    /// [`RobotService::start_with_scan`] on `hardware` (`None`: the embedded simulator) seen
    /// through `wrap`, which is given the backend and the operator's command path before the loop
    /// starts and returns what the loop is to drive (a decorator such as
    /// [`crate::inject::Injecting`], or the backend itself).
    pub fn start_with_scan_through(
        cfg: ServiceConfig,
        req: ScanRequest,
        hardware: Option<Backend>,
        wrap: impl FnOnce(Backend, Operator) -> Backend,
    ) -> Result<Self, ServiceError> {
        calibration_loaded(&cfg)?;
        let task = ScanTask::new(&cfg, req).map_err(CommandError::Invalid)?;
        Self::launch(cfg, Some(Box::new(task)), hardware, wrap)
    }

    fn launch(
        cfg: ServiceConfig,
        task: Option<Box<ScanTask>>,
        hardware: Option<Backend>,
        wrap: impl FnOnce(Backend, Operator) -> Backend,
    ) -> Result<Self, ServiceError> {
        cfg.guidance.validate()?;
        cfg.ultrasound
            .validate()
            .map_err(ServiceError::Ultrasound)?;
        let (q0, hold, hw) = prepare_backend(&cfg, hardware)?;
        let controller = prepare_controller(&cfg, &q0)?;
        let fallback = Box::new(Fallback::new(&cfg.model, &cfg.controller, cfg.actuation)?);
        let links = Links {
            commands: sync_channel(1),
            acks: sync_channel(1),
            ring: Arc::new(TelemetryRing::new(cfg.telemetry_capacity)),
            heartbeats: Arc::new(AtomicU64::new(0)),
        };
        let hw = wrap(
            hw,
            Operator {
                commands: links.commands.0.clone(),
                heartbeats: links.heartbeats.clone(),
                ring: links.ring.clone(),
            },
        );
        let (ev_tx, ev_rx) = sync_channel(cfg.frame_pool + 8);
        let (free_tx, free_rx) = sync_channel(cfg.frame_pool);
        let geometry = *UltrasoundRenderer::new(&cfg.phantom, cfg.ultrasound)
            .map_err(ServiceError::Ultrasound)?
            .geometry();
        for _ in 0..cfg.frame_pool {
            free_tx
                .try_send(Frame::new(&geometry))
                .map_err(|_| ServiceError::FramePool)?;
        }
        let Imager {
            to: imager_tx,
            from: imaged_rx,
            thread: imager_thread,
        } = imaging::spawn(free_rx, cfg.speed == Speed::Max).map_err(|source| {
            ServiceError::Thread {
                thread: "ultrasound",
                source,
            }
        })?;
        let recorder_progress = Arc::new(AtomicU64::new(u64::MAX));
        let Links {
            commands: (cmd_tx, cmd_rx),
            acks: (ack_tx, ack_rx),
            ring,
            heartbeats,
        } = links;
        let cycle = ServiceCycle {
            controller,
            io: HardwareIo::new(cfg.model.nv()).with_watchdog(cfg.watchdog),
            supervisor: Supervisor::new(
                cfg.max_consecutive_overruns,
                heartbeats.clone(),
                cfg.heartbeat_timeout_s,
            ),
            hold,
            task,
            demo: None,
            pending_demo: None,
            commands: cmd_rx,
            acks: ack_tx,
            events: ev_tx,
            pending_result: None,
            imager: imager_tx,
            imaged: imaged_rx,
            frames_back: free_tx.clone(),
            ring: ring.clone(),
            recorder_progress: recorder_progress.clone(),
            speed: cfg.speed,
            seq: 0,
            dropped: 0,
            last_fault: 0,
            last_update_us: 0.0,
            last_tick: None,
            fallback,
            ending: Ending::default(),
        };
        let period = cfg.actuation.period_s();
        let handle = rt::spawn(period, cfg.speed, u64::MAX, cfg.rt_priority, hw, cycle).map_err(
            |source| ServiceError::Thread {
                thread: "real-time",
                source,
            },
        )?;
        Ok(Self {
            cfg,
            commands: cmd_tx,
            acks: Mutex::new(ack_rx),
            events: Mutex::new(ev_rx),
            frames_free: free_tx,
            ring,
            recorder_progress,
            running: Arc::new(AtomicBool::new(true)),
            heartbeats,
            thread: Mutex::new(Some(handle)),
            imager: Mutex::new(Some(imager_thread)),
        })
    }

    pub fn config(&self) -> &ServiceConfig {
        &self.cfg
    }

    /// The force the controller may command at most, N.
    pub fn force_max_n(&self) -> f64 {
        self.cfg.controller.force_max_n
    }

    fn send(&self, cmd: Command, timeout: Duration) -> Result<(), CommandError> {
        if !self.running.load(Ordering::Acquire) {
            return Err(CommandError::Stopped);
        }
        // One command in flight at a time, so that an ack answers the command just sent.
        let acks = self.acks.lock().map_err(|_| CommandError::Stopped)?;
        while acks.try_recv().is_ok() {}
        send_within(&self.commands, cmd, timeout)?;
        match acks.recv_timeout(timeout) {
            Ok(Ok(())) => Ok(()),
            Ok(Err(why)) => Err(CommandError::Refused(why)),
            Err(RecvTimeoutError::Timeout) => Err(CommandError::Timeout(timeout)),
            Err(RecvTimeoutError::Disconnected) => Err(CommandError::Stopped),
        }
    }

    /// Builds a scan (on the caller's thread) and hands it to the loop, which starts it at its next
    /// cycle if no scan is running.
    pub fn start_scan(&self, req: ScanRequest, timeout: Duration) -> Result<(), CommandError> {
        calibration_loaded(&self.cfg)?;
        let task = ScanTask::new(&self.cfg, req).map_err(CommandError::Invalid)?;
        self.send(Command::StartScan(Box::new(task)), timeout)
    }

    /// Builds a demonstration (on the caller's thread) and hands it to the loop, which starts it at
    /// its next cycle if neither a scan nor another demonstration is running.
    pub fn start_demonstration(
        &self,
        req: DemoRequest,
        timeout: Duration,
    ) -> Result<(), CommandError> {
        let task = DemoTask::new(&self.cfg, req).map_err(CommandError::Invalid)?;
        self.send(Command::StartDemo(Box::new(task)), timeout)
    }

    /// Stops the demonstration being recorded: what was recorded is kept, the hand lifts the
    /// probe off, and a [`ServiceEvent::DemoFinished`] follows. Without one it is refused.
    pub fn stop_demonstration(&self, timeout: Duration) -> Result<(), CommandError> {
        self.send(Command::StopDemo, timeout)
    }

    /// Aborts the running scan: the controller enters its safe state (force ramped to zero, probe
    /// backed off along its axis). Acknowledged once the loop has applied it. Without a scan it is
    /// refused.
    pub fn abort(&self, timeout: Duration) -> Result<(), CommandError> {
        self.send(Command::Abort(Instant::now()), timeout)
    }

    /// The operator's console is alive: a scan that needs the heartbeat faults when none has come
    /// for `heartbeat_timeout_s`. Never blocks.
    pub fn heartbeat(&self) {
        self.heartbeats.fetch_add(1, Ordering::AcqRel);
    }

    /// A new reader of the telemetry, starting at the newest sample.
    pub fn subscribe(&self) -> TelemetryCursor {
        self.ring.cursor(None)
    }

    /// The reader that records: at [`Speed::Max`] the loop waits for it rather than overwrite what
    /// it has not read. Only one should exist; it starts at the newest sample.
    pub fn recorder(&self) -> TelemetryCursor {
        self.ring.cursor(Some(self.recorder_progress.clone()))
    }

    /// The next event, if any; never blocks.
    pub fn next_event(&self) -> Option<ServiceEvent> {
        let rx = self.events.lock().ok()?;
        loop {
            if let Some(ev) = Self::event_of(rx.try_recv().ok()?) {
                return Some(ev);
            }
        }
    }

    /// Waits up to `timeout` for the next event.
    pub fn wait_event(&self, timeout: Duration) -> Option<ServiceEvent> {
        let rx = self.events.lock().ok()?;
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if let Some(ev) = Self::event_of(rx.recv_timeout(left).ok()?) {
                return Some(ev);
            }
        }
    }

    /// What the loop sent, as the caller sees it: a finished task becomes its result here, on the
    /// caller's thread; a refused one is freed here.
    fn event_of(internal: Internal) -> Option<ServiceEvent> {
        match internal {
            Internal::Frame(f) => Some(ServiceEvent::Frame(f)),
            Internal::Finished(task) => Some(ServiceEvent::ScanFinished(task.into_result())),
            Internal::DemoFinished(task) => Some(ServiceEvent::DemoFinished(task.into_result())),
            Internal::Refused(task) => {
                drop(task);
                None
            }
            Internal::DemoRefused(task) => {
                drop(task);
                None
            }
        }
    }

    /// Gives a frame's buffer back to the pool.
    pub fn recycle(&self, frame: Frame) {
        let _ = self.frames_free.try_send(frame);
    }

    /// The longest [`Self::shutdown`] waits for the loop: the safe state's duration (the force
    /// ramp and the back-off) and a second.
    pub fn shutdown_bound(&self) -> Duration {
        Duration::from_secs_f64(self.cfg.controller.safe.back_off_s()) + Duration::from_secs(1)
    }

    /// Stops the loop and returns its statistics. The loop ends in the safe state: a running scan
    /// is aborted ([`crate::controller::Fault::Shutdown`]) and the loop goes on until the force is
    /// ramped to zero and the probe backed off (between scans it stops at once, unless the probe
    /// presses on something); after a panic, once the fallback's back-off is over. Waits at most
    /// [`Self::shutdown_bound`]: `None` if the loop had not ended by then (it goes on, detached,
    /// to its end) or if it could not be joined.
    pub fn shutdown(&self) -> Option<LoopStats> {
        let bound = self.shutdown_bound();
        if self.running.swap(false, Ordering::AcqRel) {
            let _ = send_within(&self.commands, Command::Shutdown, bound);
        }
        let handle = self.thread.lock().ok()?.take()?;
        let deadline = Instant::now() + bound;
        while !handle.is_finished() {
            if Instant::now() >= deadline {
                if let Ok(mut slot) = self.thread.lock() {
                    *slot = Some(handle);
                }
                return None;
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let stats = handle.join().ok().map(|(stats, _, _)| stats);
        // The loop's end of the imager's channel went with the loop: the imager ends too.
        if let Some(imager) = self.imager.lock().ok().and_then(|mut g| g.take()) {
            let _ = imager.join();
        }
        stats
    }
}

impl Drop for RobotService {
    fn drop(&mut self) {
        let _ = self.shutdown();
    }
}

/// The backend and where the probe starts: on the simulator, parked 8 cm above L5 (its joints by
/// inverse kinematics); on the drivers, wherever the arm is (activated in the service's actuation).
fn prepare_backend(
    cfg: &ServiceConfig,
    hardware: Option<Backend>,
) -> Result<(Vec<f64>, Isometry3<f64>, Backend), ServiceError> {
    let model = &cfg.model;
    let probe = model
        .frame_id(&cfg.controller.probe_frame)
        .ok_or_else(|| ServiceError::NoProbeFrame(cfg.controller.probe_frame.clone()))?;
    let reach = cfg
        .phantom
        .reach_report(model, probe)
        .map_err(ServiceError::Unreachable)?;
    let park = cfg.phantom.probe_pose(&ProbePlacement {
        press_m: -PARK_HEIGHT_M,
        ..Default::default()
    });
    match hardware {
        None => {
            let seed_q = reach
                .q
                .first()
                .cloned()
                .unwrap_or_else(|| vec![0.0; model.nv()]);
            let q0 = crate::ik::solve(model, probe, &park, &seed_q)
                .map_err(ServiceError::ParkUnreachable)?;
            let sim = Simulator::new(
                model,
                &cfg.sim,
                Box::new(cfg.phantom.surface().clone()),
                &q0,
                cfg.actuation,
                cfg.seed,
            )?;
            Ok((q0, park, Box::new(sim)))
        }
        Some(mut hw) => {
            if cfg.speed != Speed::Realtime {
                return Err(ServiceError::DriversNeedRealtime);
            }
            if cfg.actuation != Actuation::Servo {
                return Err(ServiceError::DriversNeedServo(cfg.actuation));
            }
            hw.arm().activate(cfg.actuation)?;
            let q0 = first_state(hw.as_mut(), model.nv())?;
            let mut data = crate::model::ModelData::new(model);
            model.forward_kinematics(&mut data, &q0);
            let here = model.frame_pose(&data, probe);
            Ok((q0, here, hw))
        }
    }
}

/// The controller, holding its posture at `q0`. The contact stiffness it assumes is the
/// configuration's, or (0) its own online estimate: never the phantom's.
fn prepare_controller(cfg: &ServiceConfig, q0: &[f64]) -> Result<Controller, ServiceError> {
    let controller_cfg = cfg.controller.clone();
    let mut controller = Controller::new(cfg.model.clone(), controller_cfg, cfg.actuation, q0)
        .map_err(ServiceError::Controller)?;
    controller.set_posture(q0);
    Ok(controller)
}

/// The arm's first state on the drivers: its report thread may need a few periods after activation.
fn first_state(hw: &mut dyn Hardware, joints: usize) -> Result<Vec<f64>, ServiceError> {
    let mut state = crate::hardware::ArmState::new(joints);
    let mut last = crate::hardware::CycleStatus::Stale;
    for _ in 0..100 {
        last = hw.arm().read(0.0, &mut state);
        if !last.is_fault() {
            return Ok(state.q().to_vec());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Err(ServiceError::NoArmState(last))
}

/// `SyncSender::send` with a deadline (std has none): retries `try_send` until it fits. The slot is
/// empty in practice (one command in flight, the loop takes it at its next cycle); it is full only
/// when the loop has stopped taking commands.
fn send_within<T>(tx: &SyncSender<T>, mut value: T, timeout: Duration) -> Result<(), CommandError> {
    let start = Instant::now();
    loop {
        match tx.try_send(value) {
            Ok(()) => return Ok(()),
            Err(TrySendError::Disconnected(_)) => return Err(CommandError::Stopped),
            Err(TrySendError::Full(v)) => {
                if start.elapsed() >= timeout {
                    return Err(CommandError::Timeout(timeout));
                }
                value = v;
                std::thread::sleep(Duration::from_micros(200));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::controller::Fault;
    use crate::model::RobotModel;
    use crate::phantom::Phantom;
    use crate::service::telemetry::Activity;
    use crate::service::ScanEnd;

    const ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/..");

    /// Recycles frames (keeping a finished scan) until `until` says so, or panics after 60 s.
    fn pump(
        svc: &RobotService,
        finished: &mut Option<Box<crate::service::ScanResult>>,
        mut until: impl FnMut(&Option<Box<crate::service::ScanResult>>) -> bool,
    ) {
        let start = Instant::now();
        while !until(finished) {
            assert!(start.elapsed() < Duration::from_secs(60), "timed out");
            match svc.wait_event(Duration::from_millis(2)) {
                Some(ServiceEvent::Frame(f)) => svc.recycle(f.frame),
                Some(ServiceEvent::ScanFinished(r)) => *finished = Some(r),
                _ => {}
            }
        }
    }

    /// The command channel disconnecting (its only sender gone, no shutdown sent) is a stop like
    /// a shutdown: the scan is aborted through the safe state and the loop ends by itself.
    #[test]
    fn a_disconnected_command_channel_ends_the_scan_in_the_safe_state() {
        let model =
            RobotModel::from_urdf_file(format!("{ROOT}/config/robots/xarm6.urdf")).expect("urdf");
        let phantom =
            Phantom::from_file(format!("{ROOT}/config/phantoms/straight.toml")).expect("phantom");
        let mut cfg = ServiceConfig::new(model, phantom, Actuation::Servo);
        cfg.speed = Speed::Max;
        let mut req = ScanRequest::new(7, 8.0);
        req.length_m = Some(0.03);
        let mut svc = RobotService::start_with_scan(cfg, req).expect("starts");
        let mut telemetry = svc.subscribe();
        let mut finished = None;
        let mut sweep_t0 = None;
        pump(&svc, &mut finished, |_| {
            telemetry.by_ref().any(|s| {
                if s.activity == Activity::Sweep {
                    sweep_t0.get_or_insert(s.t);
                }
                sweep_t0.is_some_and(|t0| s.t > t0 + 0.5)
            })
        });
        let (stand_in, _rx) = sync_channel(1);
        drop(std::mem::replace(&mut svc.commands, stand_in));
        let handle = svc.thread.lock().expect("lock").take().expect("running");
        pump(&svc, &mut finished, |_| handle.is_finished());
        let (_, hw, _) = handle.join().expect("the loop ended without a panic");
        let truth = hw.truth().expect("the simulator's truth");
        assert!(
            truth.contact_normal_force < 1.0,
            "the loop ended with the probe pressing {} N",
            truth.contact_normal_force
        );
        pump(&svc, &mut finished, |f| f.is_some());
        let r = finished.expect("handed back");
        assert_eq!(r.end, ScanEnd::Aborted);
        assert!(r.faults.contains(&Fault::Shutdown), "{:?}", r.faults);
        let retract_mm = r.final_state.retract_mm.expect("a pose");
        assert!(retract_mm > 12.0, "{retract_mm} mm off the skin");
    }
}
