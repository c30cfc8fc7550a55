//! The server's view of the robot: a narrow trait over the real-time control thread
//! (`control::service::RobotService`), so that handlers and the live fan-out do not depend on how
//! the thread is built.
//!
//! Every method returns quickly or within its timeout; none may be called on an async worker when it
//! can block (`start_scan`, `abort`: use `spawn_blocking`).
use serde::Serialize;
use std::time::Duration;

/// What a scan should do, in the control thread's units.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanCommand {
    pub scan_id: i64,
    pub force_n: f64,
    pub speed_m_per_s: f64,
    /// Start height above L5 along the spine, m.
    pub start_s_m: f64,
    /// Sweep length, m (`None`: to T1).
    pub length_m: Option<f64>,
    /// A learned gain schedule (the JSON of `spinesweep learn`).
    pub profile_json: Option<String>,
    /// Whether the scan needs the operator's heartbeat ([`Robot::heartbeat`]).
    pub heartbeat: bool,
}

/// What a demonstration should do: on the simulator, the simulated expert's stroke from L5 up the
/// spine (what they mean to do drawn from `seed`).
#[derive(Debug, Clone, PartialEq)]
pub struct DemoCommand {
    pub demo_id: i64,
    /// Length of the stroke, m.
    pub length_m: f64,
    /// Mean pace, m/s.
    pub speed_m_per_s: f64,
    /// Mean pressing force, N.
    pub force_n: f64,
    pub seed: u64,
    /// The longest recording, s.
    pub max_duration_s: f64,
}

/// How a demonstration ended on the control thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DemoOutcome {
    /// The stroke was completed (or the longest recording reached).
    Completed,
    /// The operator stopped it; what was recorded is kept.
    Stopped,
    Faulted,
}

/// A demonstration's end, with its record.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoEnded {
    pub demo_id: i64,
    pub outcome: DemoOutcome,
    pub reason: String,
    /// The record as CSV (`t,x,y,z,rx,ry,rz,fx,fy,fz`, the format `spinesweep learn` reads).
    pub csv: String,
    pub samples: usize,
    pub duration_s: f64,
    /// Figures of the simulated expert (true force, lateral distance from the line), JSON.
    pub figures: serde_json::Value,
}

/// Why a command was not carried out.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RobotError {
    /// The control thread (or the request's own check) said no, and why.
    #[error("{0}")]
    Refused(String),
    /// No acknowledgement within the timeout.
    #[error("the control thread did not acknowledge within {0} ms")]
    Timeout(u64),
    /// There is no control thread.
    #[error("the control thread is not running")]
    Stopped,
}

/// One telemetry sample, as the control thread publishes it and the live streams, the telemetry
/// table, the recordings and the metrics take it (control's type: its serialised form is the wire
/// format and the API's `LiveSample` schema; the true force stays off the wire).
pub use control::service::{Activity, Sample};

/// How a scan ended on the control thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ScanOutcome {
    Completed,
    Aborted,
    Faulted,
}

/// A scan's end, with its figures.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanEnded {
    pub scan_id: i64,
    pub outcome: ScanOutcome,
    pub reason: String,
    /// Figures of the whole scan (force error, lateral error, duration, faults), JSON.
    pub figures: serde_json::Value,
}

/// One ultrasound frame, pose-stamped, as an encoded PNG.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveFrame {
    pub scan_id: i64,
    pub index: u32,
    pub t: f64,
    pub position: [f64; 3],
    /// `[w, x, y, z]`.
    pub quaternion: [f64; 4],
    pub offset_m: Option<f64>,
    pub confident: bool,
    pub png: Vec<u8>,
    /// The detector's finding, in pixels (for the reconstruction's spinous-process line).
    pub detection: control::detector::Detection,
    /// The raw 8-bit image, row-major `width × height`, for the reconstruction (which takes it;
    /// empty afterwards).
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
    /// Whether the frame was taken during the sweep, when the control thread says so (`None`: the
    /// results tell it from the telemetry, see [`crate::results`]).
    pub sweep: Option<bool>,
}

/// What the control thread reports besides telemetry.
#[derive(Debug, Clone, PartialEq)]
pub enum RobotEvent {
    Ended(ScanEnded),
    Frame(LiveFrame),
    DemoEnded(DemoEnded),
}

/// A reader of the telemetry stream; `next` never blocks.
pub trait SampleCursor: Send {
    fn next(&mut self) -> Option<Sample>;
}

/// The control thread, seen from the server.
pub trait Robot: Send + Sync + 'static {
    /// Starts a scan; blocks at most `timeout` for the acknowledgement.
    fn start_scan(&self, cmd: &ScanCommand, timeout: Duration) -> Result<(), RobotError>;
    /// Aborts the running scan (the probe backs off); blocks at most `timeout`.
    fn abort(&self, reason: &str, timeout: Duration) -> Result<(), RobotError>;
    /// Starts recording a demonstration (the arm in manual mode); blocks at most `timeout`.
    fn start_demonstration(&self, cmd: &DemoCommand, timeout: Duration) -> Result<(), RobotError>;
    /// Stops the demonstration being recorded (what was recorded is kept); blocks at most
    /// `timeout`.
    fn stop_demonstration(&self, timeout: Duration) -> Result<(), RobotError>;
    /// A new reader of the telemetry, from now on.
    fn subscribe(&self) -> Box<dyn SampleCursor>;
    /// The next event, if any; never blocks.
    fn next_event(&self) -> Option<RobotEvent>;
    /// The operator's console is alive (a scan that needs it faults without it). Never blocks.
    fn heartbeat(&self) {}
}

/// No control thread at all: every command is refused. For `serve --no-robot`-like uses and for
/// tests of the paths that must never reach a robot.
#[derive(Debug, Default)]
pub struct Offline;

struct NoSamples;

impl SampleCursor for NoSamples {
    fn next(&mut self) -> Option<Sample> {
        None
    }
}

impl Robot for Offline {
    fn start_scan(&self, _: &ScanCommand, _: Duration) -> Result<(), RobotError> {
        Err(RobotError::Stopped)
    }
    fn abort(&self, _: &str, _: Duration) -> Result<(), RobotError> {
        Err(RobotError::Stopped)
    }
    fn start_demonstration(&self, _: &DemoCommand, _: Duration) -> Result<(), RobotError> {
        Err(RobotError::Stopped)
    }
    fn stop_demonstration(&self, _: Duration) -> Result<(), RobotError> {
        Err(RobotError::Stopped)
    }
    fn subscribe(&self) -> Box<dyn SampleCursor> {
        Box::new(NoSamples)
    }
    fn next_event(&self) -> Option<RobotEvent> {
        None
    }
}

/// The real control thread: `control::service::RobotService` on the embedded simulator.
pub mod service {
    use super::*;
    use control::service::{
        CommandError, DemoEnd, DemoRequest, RobotService, ScanEnd, ScanRequest, ServiceConfig,
        ServiceEvent, TelemetryCursor,
    };

    /// The `[sim]` table of the configuration file; other tables are left to their owners.
    #[derive(Debug, Default, serde::Deserialize)]
    struct SimTable {
        #[serde(default)]
        sim: Option<toml::Value>,
    }

    /// The `[controller]` and `[sim]` tables of a configuration file's text, each read strictly by
    /// its own type and validated (defaults for a missing table).
    pub fn control_config(
        config_text: &str,
    ) -> Result<
        (
            control::controller::ControllerConfig,
            control::sim::SimConfig,
        ),
        String,
    > {
        let mut controller =
            control::controller::ControllerConfig::from_config_file_str(config_text)
                .map_err(|e| e.to_string())?;
        let tool = control::tool::ToolConfig::from_config_file_str(config_text)
            .map_err(|e| e.to_string())?;
        controller.holder = tool.holder;
        let t: SimTable = toml::from_str(config_text).map_err(|e| e.message().to_string())?;
        let mut sim = match t.sim {
            None => control::sim::SimConfig::default(),
            Some(v) => {
                let text = toml::to_string(&v).map_err(|e| e.to_string())?;
                toml::from_str(&text).map_err(|e| format!("[sim]: {}", e.message()))?
            }
        };
        // One table, two readers: the plant's spring and the controller's face offset.
        sim.holder = tool.holder;
        sim.validate().map_err(|e| format!("[sim]: {e}"))?;
        Ok((controller, sim))
    }

    /// Builds the service configuration from the `[server]` table (URDF, phantom, actuation,
    /// speed, priority) and the file's `[controller]` and `[sim]` tables.
    pub fn service_config(
        cfg: &crate::config::ServerConfig,
        config_text: &str,
    ) -> Result<ServiceConfig, String> {
        let (controller, sim) = control_config(config_text)?;
        let model = control::model::RobotModel::from_urdf_file(&cfg.urdf)
            .map_err(|e| format!("{}: {e}", cfg.urdf.display()))?;
        let phantom = control::phantom::Phantom::from_file(&cfg.phantom)
            .map_err(|e| format!("{}: {e}", cfg.phantom.display()))?;
        let mut sc = ServiceConfig::new(model, phantom, cfg.actuation);
        sc.controller = controller;
        sc.sim = sim;
        sc.speed = cfg.speed;
        sc.rt_priority = (cfg.rt_priority > 0).then_some(cfg.rt_priority);
        if cfg.heartbeat_timeout_s > 0.0 {
            sc.heartbeat_timeout_s = cfg.heartbeat_timeout_s;
        }
        Ok(sc)
    }

    /// Starts the control thread described by a configuration file's text: on the embedded
    /// simulator, or — when `[hardware]` names an arm and a sensor — on their drivers (the real
    /// xArm and FT300, or their emulators), which needs `speed = "realtime"` and servo actuation.
    pub fn start(
        cfg: &crate::config::ServerConfig,
        config_text: &str,
    ) -> Result<RobotService, String> {
        let mut sc = service_config(cfg, config_text)?;
        let hardware = control::hw::config::HardwareConfig::from_config_file_str(config_text)
            .map_err(|e| format!("[hardware]: {e}"))?;
        let table =
            control::recon::ProbeCalibration::table_in(config_text).map_err(|e| e.to_string())?;
        sc.probe_calibration = control::recon::ProbeCalibration::of_rig(
            table,
            hardware.is_simulated(),
            &sc.ultrasound.geometry,
        );
        if sc.probe_calibration.is_none() {
            tracing::warn!(
                "no [probe_calibration] table: scans on the hardware are refused until the probe's calibration is configured"
            );
        }
        if hardware.is_simulated() {
            return RobotService::start(sc).map_err(|e| e.to_string());
        }
        sc.watchdog = hardware
            .loop_watchdog(sc.watchdog)
            .map_err(|e| format!("[hardware]: {e}"))?;
        let hw = hardware
            .open(&sc.controller.limits)
            .map_err(|e| format!("opening the [hardware] backend: {e}"))?
            .ok_or_else(|| "[hardware] is the simulator".to_string())?;
        RobotService::start_on(sc, Box::new(hw)).map_err(|e| e.to_string())
    }

    struct Cursor(TelemetryCursor);

    impl SampleCursor for Cursor {
        fn next(&mut self) -> Option<Sample> {
            self.0.next()
        }
    }

    fn command_error(e: CommandError) -> RobotError {
        match e {
            CommandError::Invalid(why) => RobotError::Refused(why.to_string()),
            CommandError::Refused(why) => RobotError::Refused(why.to_string()),
            CommandError::Timeout(d) => RobotError::Timeout(d.as_millis() as u64),
            CommandError::Stopped => RobotError::Stopped,
        }
    }

    fn encode_png(width: usize, height: usize, pixels: &[u8]) -> Vec<u8> {
        let mut out = Vec::with_capacity(pixels.len() / 2);
        let mut enc = png::Encoder::new(&mut out, width as u32, height as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let ok = enc
            .write_header()
            .and_then(|mut w| w.write_image_data(pixels));
        if let Err(e) = ok {
            tracing::error!(error = %e, "encoding a frame");
            return Vec::new();
        }
        out
    }

    impl Robot for RobotService {
        fn start_scan(&self, cmd: &ScanCommand, timeout: Duration) -> Result<(), RobotError> {
            let profile = match &cmd.profile_json {
                None => None,
                Some(text) => {
                    let p: control::lfd::Profile = serde_json::from_str(text)
                        .map_err(|e| RobotError::Refused(format!("impedance profile: {e}")))?;
                    p.validate()
                        .map_err(|e| RobotError::Refused(format!("impedance profile: {e}")))?;
                    Some(
                        p.schedule()
                            .map_err(|e| RobotError::Refused(format!("impedance profile: {e}")))?,
                    )
                }
            };
            let mut req = ScanRequest::new(cmd.scan_id, cmd.force_n);
            req.speed_m_per_s = cmd.speed_m_per_s;
            req.start_s_m = cmd.start_s_m;
            req.length_m = cmd.length_m;
            req.profile = profile;
            req.heartbeat = cmd.heartbeat;
            RobotService::start_scan(self, req, timeout).map_err(command_error)
        }

        fn heartbeat(&self) {
            RobotService::heartbeat(self);
        }

        fn abort(&self, _reason: &str, timeout: Duration) -> Result<(), RobotError> {
            RobotService::abort(self, timeout).map_err(command_error)
        }

        fn start_demonstration(
            &self,
            cmd: &DemoCommand,
            timeout: Duration,
        ) -> Result<(), RobotError> {
            // The embedded simulator's arm is guided by the simulated expert.
            let hand = control::experiments::demonstrate::HandConfig {
                length_m: cmd.length_m,
                speed_m_per_s: cmd.speed_m_per_s,
                force_n: cmd.force_n,
                ..Default::default()
            };
            let mut req = DemoRequest::new(cmd.demo_id, Some((hand, cmd.seed)));
            req.max_duration_s = cmd.max_duration_s;
            RobotService::start_demonstration(self, req, timeout).map_err(command_error)
        }

        fn stop_demonstration(&self, timeout: Duration) -> Result<(), RobotError> {
            RobotService::stop_demonstration(self, timeout).map_err(command_error)
        }

        fn subscribe(&self) -> Box<dyn SampleCursor> {
            // The recording reader: at a simulated clock the loop waits for it, so nothing is lost.
            Box::new(Cursor(self.recorder()))
        }

        fn next_event(&self) -> Option<RobotEvent> {
            match RobotService::next_event(self)? {
                ServiceEvent::Frame(f) => {
                    let png = encode_png(f.frame.width, f.frame.height, &f.frame.pixels);
                    let p = f.frame.pose.translation.vector;
                    let r = f.frame.pose.rotation;
                    let ev = LiveFrame {
                        scan_id: f.scan_id,
                        index: f.index,
                        t: f.frame.t,
                        position: [p.x, p.y, p.z],
                        quaternion: [r.w, r.i, r.j, r.k],
                        offset_m: f.offset_m.is_finite().then_some(f.offset_m),
                        confident: f.confident,
                        png,
                        detection: f.detection,
                        width: f.frame.width,
                        height: f.frame.height,
                        pixels: f.frame.pixels.clone(),
                        sweep: Some(f.sweep),
                    };
                    self.recycle(f.frame);
                    Some(RobotEvent::Frame(ev))
                }
                ServiceEvent::ScanFinished(r) => {
                    let (outcome, reason) = match r.end {
                        ScanEnd::Completed => {
                            (ScanOutcome::Completed, "the sweep completed".to_string())
                        }
                        ScanEnd::Aborted => (
                            ScanOutcome::Aborted,
                            "aborted on the control thread".to_string(),
                        ),
                        ScanEnd::Faulted { fault } => {
                            (ScanOutcome::Faulted, format!("fault: {fault}"))
                        }
                        ScanEnd::NoContact => (
                            ScanOutcome::Faulted,
                            "no skin within the approach distance".to_string(),
                        ),
                    };
                    let figures = serde_json::json!({
                        "end": r.end,
                        "force_setpoint_n": r.force_setpoint_n,
                        "force_true_error_n": r.force,
                        "lateral_error_mm": r.lateral_mm,
                        "duration_s": r.duration_s,
                        "faults": r.faults,
                        "rows": r.rows.len(),
                        "frames": r.frames.len(),
                        // Where the scan left the patient (true force: the simulator's, null on
                        // the drivers; the probe face's distance off the skin).
                        "final": r.final_state,
                    });
                    Some(RobotEvent::Ended(ScanEnded {
                        scan_id: r.scan_id,
                        outcome,
                        reason,
                        figures,
                    }))
                }
                ServiceEvent::DemoFinished(r) => {
                    let (outcome, reason) = match r.end {
                        DemoEnd::Completed => (
                            DemoOutcome::Completed,
                            "the demonstration completed".to_string(),
                        ),
                        DemoEnd::Stopped => {
                            (DemoOutcome::Stopped, "stopped by the operator".to_string())
                        }
                        DemoEnd::Faulted { why } => (DemoOutcome::Faulted, why.to_string()),
                    };
                    let d = &r.demonstration;
                    let figures = match &r.summary {
                        Some(s) => serde_json::json!({
                            "force_true_mean_n": s.force_mean_n,
                            "force_true_std_n": s.force_std_n,
                            "lateral_max_mm": s.lateral_max_m * 1e3,
                            "reached_mm": r.reached_m.map(|m| m * 1e3),
                        }),
                        None => serde_json::json!({}),
                    };
                    Some(RobotEvent::DemoEnded(DemoEnded {
                        demo_id: r.demo_id,
                        outcome,
                        reason,
                        csv: d.to_csv(),
                        samples: d.len(),
                        duration_s: d.t.last().copied().unwrap_or(0.0),
                        figures,
                    }))
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::service::control_config;

    #[test]
    fn the_control_tables_are_validated_when_the_file_is_read() {
        let text = std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../config/default.toml"
        ))
        .expect("default.toml");
        let (c, _) = control_config(&text).expect("the shipped file loads");
        assert_eq!(c.safe.force_cap_n, 20.0);
        for (bad, field) in [
            ("[controller.safe]\nforce_cap_n = 30.0\n", "force_cap_n"),
            (
                "[controller.limits]\nworkspace_max_m = [0.2, 0.2, 0.55]\n",
                "workspace_min_m[0]",
            ),
            ("[controller.limits]\nmargin = 0.1\n", "margin"),
            ("[sim.ft300]\nforce_noise_n = -0.1\n", "force_noise_n"),
        ] {
            let e = control_config(bad).expect_err(bad);
            assert!(e.contains(field), "{bad}: {e}");
        }
    }
}
