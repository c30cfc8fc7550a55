//! `spinesweep scan`: a whole autonomous scan of a phantom on the embedded simulator, or — with a
//! `--config` whose `[hardware]` names an arm and a sensor — through the drivers (the real devices,
//! or `spinesweep emulate xarm --phantom ... --ft300-pty ...`).
use super::{print_json, CliError};
use anyhow::Context;
use control::experiments::scan::{self, ScanOutcome, ScanSetup};
use control::guidance;
use control::hardware::Actuation;
use control::model::RobotModel;
use control::phantom::Phantom;
use control::recon::{self, frames::FrameMeta, ProbeCalibration, ReconConfig};
use control::rt::Speed;
use serde_json::json;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct ScanArgs {
    /// Phantom file (config/phantoms/*.toml).
    #[arg(long)]
    phantom: PathBuf,
    /// servo (joint targets at 250 Hz, the xArm's mode 1) or torque (1 kHz).
    #[arg(long, default_value = "servo", value_parser = super::sim_cmd::parse_actuation)]
    actuation: Actuation,
    /// realtime (wall clock) or max (simulated clock, as fast as possible).
    #[arg(long, default_value = "max")]
    speed: Speed,
    /// Seed of the plant's model error, the sensor's noise and the speckle.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Contact-force setpoint, N (default: from the phantom's BMI by the `[server.force_policy]`
    /// table of `--config`, else the built-in policy, which `config/default.toml` lists).
    #[arg(long)]
    force: Option<f64>,
    /// Speed up the spine, mm/s (default 3, at most 10).
    #[arg(long = "speed-mm-s", default_value_t = 3.0)]
    speed_mm_s: f64,
    /// Length of the sweep, mm (default: from L5 to T1).
    #[arg(long = "length-mm")]
    length_mm: Option<f64>,
    /// Lateral error of the start from the spinous-process line, mm (toward the patient's right).
    #[arg(
        long = "start-offset-mm",
        default_value_t = 5.0,
        allow_hyphen_values = true
    )]
    start_offset_mm: f64,
    /// A learned impedance profile (from `spinesweep learn`).
    #[arg(long)]
    profile: Option<PathBuf>,
    /// Directory for telemetry.csv, frames.csv, path.svg, the recorded frames (frames/), the
    /// reconstruction (volume.mha) and the coronal images (coronal.png, coronal_annotated.png).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Configuration file whose `[reconstruction]` and `[probe_calibration]` tables are used
    /// (unknown fields are refused).
    #[arg(long = "recon-config", default_value = "config/default.toml")]
    recon_config: Option<PathBuf>,
    /// Configuration file: its `[controller]` and `[sim]` tables, and `[hardware]`: with an arm
    /// and a sensor there the scan runs through the drivers (real time and servo only; the
    /// ultrasound images are still the synthetic ones, at the model's probe pose).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Robot description.
    #[arg(long, default_value = "config/robots/xarm6.urdf")]
    urdf: PathBuf,
    /// SCHED_FIFO priority of the real-time thread (1–99; 0: the default scheduling policy).
    #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(u8).range(0..=99))]
    rt_priority: u8,
    /// Inject a fault, KIND@T_S[:VALUE] with T_S in seconds after the sweep began (repeatable):
    /// surface-jump (mm, default 10), ft-silent (ms, 50), ft-crc-burst (frames, 5), ft-saturate
    /// (ms, 20), ft-nan (samples, 1), arm-report-stale (ms, 50), arm-error (code, 22),
    /// qp-infeasible, abort, heartbeat-loss, detector-stuck (mm, 15), loop-panic. The JSON then
    /// has `peak_force_n` and `events`.
    #[arg(long = "inject", value_parser = parse_injection)]
    inject: Vec<control::inject::Injection>,
    /// The phantom's back, times as stiff as its file makes it (0.1–10; the profile along the
    /// spine is kept). The controller is not told: it estimates the stiffness online.
    #[arg(long = "stiffness-scale", default_value_t = 1.0)]
    stiffness_scale: f64,
    /// Hand the controller the phantom's true stiffness at the sweep's start instead (the old
    /// behaviour, for comparison with the estimate; fixed for the whole scan).
    #[arg(long = "tell-stiffness")]
    tell_stiffness: bool,
    /// Print one JSON object (the only output format).
    #[arg(long)]
    json: bool,
}

fn parse_injection(
    s: &str,
) -> Result<control::inject::Injection, control::inject::InjectionParseError> {
    s.parse()
}

pub fn run(a: ScanArgs) -> Result<(), CliError> {
    if !guidance::sweep_speed_ok(a.speed_mm_s / 1000.0) {
        let (lo, hi) = guidance::SWEEP_SPEED_M_PER_S;
        return Err(CliError::Usage(format!(
            "--speed-mm-s: {} is outside [{}, {}]",
            a.speed_mm_s,
            lo * 1e3,
            hi * 1e3
        )));
    }
    if let Some(f) = a.force {
        if !guidance::force_setpoint_ok(f) {
            let (lo, hi) = guidance::FORCE_SETPOINT_N;
            return Err(CliError::Usage(format!(
                "--force: {f} N is outside [{lo}, {hi}] N"
            )));
        }
    }
    if let Some(l) = a.length_mm {
        if !(l > 0.0 && l.is_finite()) {
            return Err(CliError::Usage(format!(
                "--length-mm: {l} must be positive"
            )));
        }
    }
    if !(-20.0..=20.0).contains(&a.start_offset_mm) {
        return Err(CliError::Usage(format!(
            "--start-offset-mm: {} is outside [-20, 20]",
            a.start_offset_mm
        )));
    }
    let urdf = crate::cli::resolve_config_path(&a.urdf);
    let model = RobotModel::from_urdf_file(&urdf).map_err(|e| CliError::Usage(e.to_string()))?;
    let phantom_path = crate::cli::resolve_config_path(&a.phantom);
    let mut phantom =
        Phantom::from_file(&phantom_path).map_err(|e| CliError::Usage(e.to_string()))?;
    if !(0.1..=10.0).contains(&a.stiffness_scale) {
        return Err(CliError::Usage(format!(
            "--stiffness-scale: {} is outside [0.1, 10]",
            a.stiffness_scale
        )));
    }
    phantom.scale_stiffness(a.stiffness_scale);
    let mut setup = ScanSetup::new(a.actuation);
    let mut hardware = control::hw::config::HardwareConfig::default();
    let mut calibration = None;
    if let Some(path) = &a.config {
        let (controller, sim, hw) = super::sim_cmd::read_config(path)?;
        setup.controller = controller;
        setup.sim = sim;
        hardware = hw;
        let text = std::fs::read_to_string(path)
            .map_err(|e| CliError::Usage(format!("{}: {e}", path.display())))?;
        calibration = ProbeCalibration::table_in(&text)
            .map_err(|e| CliError::Usage(format!("{}: {e}", path.display())))?;
        // The force from the phantom's BMI by the same policy the server reads from this file.
        let base = path.parent().unwrap_or(Path::new("."));
        setup.force_policy =
            spinesweep_server::config::ServerConfig::from_config_file_str(&text, base)
                .map_err(|e| CliError::Usage(format!("{}: {e}", path.display())))?
                .force_policy;
    }
    let on_drivers = !hardware.is_simulated();
    // A real probe's frames are placed by its measured calibration, never the simulated one.
    setup.probe_calibration =
        ProbeCalibration::of_rig(calibration, !on_drivers, &setup.ultrasound.geometry);
    if setup.probe_calibration.is_none() {
        return Err(CliError::Usage(
            "--config: no [probe_calibration] table; a scan on the hardware needs the probe's measured calibration".into(),
        ));
    }
    if let Some(i) = a
        .inject
        .iter()
        .find(|i| on_drivers && i.kind.needs_simulator())
    {
        return Err(CliError::Usage(format!(
            "--inject {}: only the simulator can move the back",
            i.kind
        )));
    }
    if on_drivers {
        setup.watchdog = hardware
            .loop_watchdog(setup.watchdog)
            .map_err(|e| CliError::Usage(format!("[hardware]: {e}")))?;
    }
    setup.injections = a.inject.clone();
    super::sim_cmd::check_drivers(on_drivers, a.speed, a.actuation)?;
    setup.speed = a.speed;
    setup.seed = a.seed;
    setup.force_n = a.force;
    setup.length_m = a.length_mm.map(|l| l / 1000.0);
    setup.start_lateral_m = a.start_offset_mm / 1000.0;
    setup.guidance.speed_m_per_s = a.speed_mm_s / 1000.0;
    setup.rt_priority = (a.rt_priority > 0).then_some(a.rt_priority);
    if a.tell_stiffness {
        setup.controller.admittance.stiffness_estimate_n_per_m =
            phantom.stiffness_at_n_per_m(setup.start_s_m);
    }
    if let Some(p) = &a.profile {
        let profile = crate::cli::learn_cmd::read_profile(p)?;
        setup.profile = Some(
            profile
                .schedule()
                .map_err(|e| CliError::Usage(format!("{}: {e}", p.display())))?,
        );
    }
    let recon_file =
        super::reconstruct_cmd::read_config("--recon-config", a.recon_config.as_deref())?;
    let (recon_cfg, calib) = match recon_file {
        Some(f) => (f.reconstruction, f.probe_calibration),
        None => (
            ReconConfig {
                detection_threshold: setup.detector.threshold,
                ..ReconConfig::default()
            },
            ProbeCalibration::from_geometry(&setup.ultrasound.geometry),
        ),
    };
    // On the drivers, the rig's own calibration (the scan refuses to start without one).
    let calib = match (on_drivers, setup.probe_calibration) {
        (true, Some(c)) => c,
        _ => calib,
    };
    setup.reconstruction = Some((recon_cfg, calib));
    let mut out = if on_drivers {
        let hw = hardware
            .open(&setup.controller.limits)
            .map_err(|e| CliError::Failed(anyhow::anyhow!("opening the [hardware] backend: {e}")))?
            .ok_or_else(|| CliError::Failed(anyhow::anyhow!("[hardware] is the simulator")))?;
        scan::run_on(&model, &phantom, setup, Box::new(hw))
            .map_err(|e| CliError::Failed(anyhow::anyhow!("{e}")))?
    } else {
        scan::run(&model, &phantom, setup).map_err(|e| CliError::Usage(e.to_string()))?
    };
    // A scan that stopped early (a fault, an abort) may have too few frames for a volume: that
    // is reported, not an error of the command.
    let recon = match out.reconstruction.take() {
        Some(Ok(r)) => Some(r),
        Some(Err(e)) if !out.completed => {
            eprintln!("no reconstruction: the scan ended {} ({e})", out.end);
            None
        }
        None if !out.completed => None,
        Some(Err(e)) => return Err(CliError::Failed(e.into())),
        None => {
            return Err(CliError::Failed(anyhow::anyhow!(
                "the scan made no reconstruction"
            )))
        }
    };
    let volume_ready_s = out.volume_ready_s.unwrap_or(f64::NAN);
    if let Some(recon) = &recon {
        eprintln!(
            "reconstructed {} frames into {:?} voxels while scanning; ready {:.2} s after the last frame",
            recon.volume.frames, recon.volume.grid.dims, volume_ready_s
        );
    }
    if let Some(dir) = &a.out {
        write_outputs(dir, &out).map_err(CliError::Failed)?;
        let metas: Vec<FrameMeta> = out
            .frames
            .iter()
            .map(|f| FrameMeta {
                t: f.t,
                pose: f.pose,
                detection: f.detection,
            })
            .collect();
        recon::write_frames(
            dir,
            out.frame_size.0,
            out.frame_size.1,
            &calib,
            recon_cfg.detection_threshold,
            &metas,
            &out.pixels,
        )
        .map_err(|e| CliError::Failed(e.into()))?;
        if let Some(recon) = &recon {
            super::reconstruct_cmd::write_recon_outputs(dir, recon).map_err(CliError::Failed)?;
        }
    }
    let s = &out.stats;
    let faults: Vec<serde_json::Value> = out
        .faults
        .iter()
        .map(|f| serde_json::to_value(f).unwrap_or_default())
        .collect();
    print_json(&json!({
        "phantom": phantom.name(),
        "duration_s": out.duration_s,
        "frames": out.frames.len(),
        "force_setpoint_n": out.force_setpoint_n,
        "force": {"rms_n": out.force.rms, "max_abs_n": out.force.max_abs},
        "force_source": if out.force_is_true { "true" } else { "measured" },
        "backend": if on_drivers { "drivers" } else { "sim" },
        "lateral": {"rms_mm": out.lateral_mm.rms, "max_mm": out.lateral_mm.max_abs},
        "detector": {
            "error_mm": {"p50": out.detector_error_p50_mm, "p95": out.detector_error_p95_mm},
            "hit_rate": out.detector_hit_rate,
            "false_positive_rate": out.detector_false_positive_rate,
        },
        "tick": {
            "p50_us": s.update_time.percentile_us(50.0),
            "p99_us": s.update_time.percentile_us(99.0),
            "p999_us": s.update_time.percentile_us(99.9),
            "max_us": s.update_time.max_us(),
            "overruns": s.overruns,
            "realtime_policy": s.realtime_policy,
        },
        "faults": faults,
        // The world the controller was not told about. `stiffness_n_per_mm` is truth (the
        // phantom's local material stiffness under the probe at the sweep's end), the estimate is
        // the controller's there; `stiffness` adds the sweep's start, the plant's contact
        // stiffness along the probe axis (truth) and the estimate's error against it.
        "world": {
            "stiffness_n_per_mm": out.stiffness.material_end_n_per_m / 1000.0,
            "stiffness_estimate_n_per_mm": out.stiffness.estimate_end_n_per_m / 1000.0,
            "stiffness_sweep_start_n_per_mm": out.stiffness.material_start_n_per_m / 1000.0,
            "stiffness_estimate_sweep_start_n_per_mm": out.stiffness.estimate_start_n_per_m / 1000.0,
            "stiffness_scale": a.stiffness_scale,
            "stiffness_told": a.tell_stiffness,
        },
        "stiffness": super::sim_cmd::stiffness_json(&out.stiffness),
        "curves": recon.as_ref().map(super::reconstruct_cmd::curves_json),
        "truth": super::reconstruct_cmd::truth_json(&phantom),
        "reconstruction": recon.as_ref().map(super::reconstruct_cmd::recon_json),
        "volume_ready_s": volume_ready_s,
        "frames_dropped": out.frames_dropped,
        "completed": out.completed,
        "end": out.end,
        "peak_force_n": out.peak_force_n,
        // Where the scan left the patient: {force_true_n (truth, null on the drivers), retract_mm
        // (the probe face's distance off the skin along its axis), retract_source}.
        "final": serde_json::to_value(out.final_state).unwrap_or_default(),
        // One per injected fault: {kind, t_s, value, reaction_ms, peak_force_n, outcome, fault}.
        "events": serde_json::to_value(&out.injections).unwrap_or_default(),
        "wall_s": s.wall_s,
    }))
}

fn write_outputs(dir: &Path, out: &ScanOutcome) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut csv = String::from(
        "t,force_true_n,force_measured_n,force_ref_n,x,y,z,x_ref,y_ref,z_ref,s_m,lateral_error_mm,line_r_mm,probe_r_mm,offset_filtered_mm,locked\n",
    );
    for r in &out.rows {
        let _ = writeln!(
            csv,
            "{:.3},{:.4},{:.4},{:.3},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.5},{:.3},{:.3},{:.3},{:.3},{}",
            r.t,
            r.force_true_n,
            r.force_measured_n,
            r.force_ref_n,
            r.position.x,
            r.position.y,
            r.position.z,
            r.position_ref.x,
            r.position_ref.y,
            r.position_ref.z,
            r.s_m,
            r.lateral_error_m * 1e3,
            r.line_r_m * 1e3,
            r.probe_r_m * 1e3,
            r.offset_filtered_m * 1e3,
            u8::from(r.locked)
        );
    }
    std::fs::write(dir.join("telemetry.csv"), csv).context("writing telemetry.csv")?;
    let mut frames = String::from("t,x,y,z,qw,qx,qy,qz,offset_px,depth_px,confidence\n");
    for f in &out.frames {
        let p = f.pose.translation.vector;
        let q = f.pose.rotation;
        let d = f.detection;
        let _ = writeln!(
            frames,
            "{:.3},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.2},{:.2},{:.3}",
            f.t, p.x, p.y, p.z, q.w, q.i, q.j, q.k, d.offset_px, d.depth_px, d.confidence
        );
    }
    std::fs::write(dir.join("frames.csv"), frames).context("writing frames.csv")?;
    std::fs::write(dir.join("path.svg"), path_svg(out)).context("writing path.svg")?;
    Ok(())
}

/// Coronal view: the true spinous-process line and the probe's path, lateral (mm, exaggerated)
/// against height along the spine.
fn path_svg(out: &ScanOutcome) -> String {
    let (w, h, m) = (420.0, 800.0, 50.0);
    let s_min = out.rows.iter().map(|r| r.s_m).fold(f64::INFINITY, f64::min);
    let s_max = out
        .rows
        .iter()
        .map(|r| r.s_m)
        .fold(f64::NEG_INFINITY, f64::max);
    let (s_min, s_max) = if s_min.is_finite() && s_max > s_min {
        (s_min, s_max)
    } else {
        (0.0, 1.0)
    };
    let r_ext = out
        .rows
        .iter()
        .map(|r| r.line_r_m.abs().max(r.probe_r_m.abs()))
        .fold(0.01, f64::max)
        * 1.2;
    let x = |r: f64| w / 2.0 + (w / 2.0 - m) * r / r_ext;
    let y = |s: f64| h - m - (h - 2.0 * m) * (s - s_min) / (s_max - s_min);
    let path = |sel: &dyn Fn(&scan::ScanRow) -> f64| {
        let mut p = String::new();
        for (i, r) in out.rows.iter().enumerate() {
            let _ = write!(
                p,
                "{}{:.1},{:.1} ",
                if i == 0 { "M" } else { "L" },
                x(sel(r)),
                y(r.s_m)
            );
        }
        p
    };
    let mut s = format!(
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = write!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    let _ = write!(
        s,
        r##"<line x1="{}" y1="{m}" x2="{}" y2="{}" stroke="#dddddd"/>"##,
        w / 2.0,
        w / 2.0,
        h - m
    );
    let _ = write!(
        s,
        r##"<path d="{}" fill="none" stroke="#d62728" stroke-width="2"/>"##,
        path(&|r| r.line_r_m)
    );
    let _ = write!(
        s,
        r##"<path d="{}" fill="none" stroke="#1f77b4" stroke-width="1.5"/>"##,
        path(&|r| r.probe_r_m)
    );
    let _ = write!(
        s,
        r#"<text x="10" y="20">coronal view: true spinous-process line (red), probe path (blue)</text><text x="10" y="36">lateral ±{:.0} mm across, height {:.0}–{:.0} mm; lateral rms {:.2} mm, max {:.2} mm</text>"#,
        r_ext * 1e3,
        s_min * 1e3,
        s_max * 1e3,
        out.lateral_mm.rms,
        out.lateral_mm.max_abs
    );
    s.push_str("</svg>\n");
    s
}
