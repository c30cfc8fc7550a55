//! `spinesweep sim board`: the paper's board experiment on the embedded simulator.
use super::{print_json, CliError};
use anyhow::Context;
use control::experiments::board::{self, BoardOutcome, BoardSetup, ForceProfile};
use control::hardware::Actuation;
use control::model::RobotModel;
use control::rt::Speed;
use serde_json::json;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    #[command(subcommand)]
    experiment: SimExperiment,
}

#[derive(Debug, clap::Subcommand)]
enum SimExperiment {
    /// Probe perpendicular to a rigid board: 0.3 m stroke at 0.05 m/s under force control.
    Board(BoardArgs),
}

#[derive(Debug, clap::Args)]
pub struct BoardArgs {
    /// Force reference: sine (5 sin(πt/3) + 10 N) or step (15 N).
    #[arg(long, default_value = "sine")]
    reference: ForceProfile,
    /// torque (1 kHz) or servo (joint targets at 250 Hz).
    #[arg(long, default_value = "torque", value_parser = parse_actuation)]
    actuation: Actuation,
    /// Stroke duration, s.
    #[arg(long, default_value_t = 6.0)]
    duration: f64,
    /// Seed of the plant's model error and the sensor's noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// realtime (wall clock) or max (simulated clock, as fast as possible).
    #[arg(long, default_value = "max")]
    speed: Speed,
    /// Directory for telemetry.csv and force.svg.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Robot description.
    #[arg(long, default_value = "config/robots/xarm6.urdf")]
    urdf: PathBuf,
    /// SCHED_FIFO priority of the real-time thread (1–99; 0: the default scheduling policy).
    #[arg(long, default_value_t = 80, value_parser = clap::value_parser!(u8).range(0..=99))]
    rt_priority: u8,
    /// TOML file with `[controller]` and `[sim]` tables overriding the defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The plant's board stiffness, times the rigid board's 20 N/mm (0.1–10). The controller is
    /// not told it: it estimates it online.
    #[arg(long = "stiffness-scale", default_value_t = 1.0)]
    stiffness_scale: f64,
    /// Hand the controller the plant's true board stiffness instead (the old behaviour, for
    /// comparison with the estimate).
    #[arg(long = "tell-stiffness")]
    tell_stiffness: bool,
    /// Print one JSON object (the only output format).
    #[arg(long)]
    json: bool,
}

/// The JSON of a stiffness estimate against its truth (`"true_*"`: the plant's contact stiffness
/// along the probe axis, `"material_*"`: the surface material's; both truth, null when unknown).
pub(crate) fn stiffness_json(
    f: &control::experiments::tissue::StiffnessFigures,
) -> serde_json::Value {
    let mm = |x: f64| x / 1000.0;
    json!({
        "estimate_start_n_per_mm": mm(f.estimate_start_n_per_m),
        "estimate_end_n_per_mm": mm(f.estimate_end_n_per_m),
        "true_start_n_per_mm": mm(f.true_start_n_per_m),
        "true_end_n_per_mm": mm(f.true_end_n_per_m),
        "material_start_n_per_mm": mm(f.material_start_n_per_m),
        "material_end_n_per_mm": mm(f.material_end_n_per_m),
        "error_median_pct": f.error_median_pct,
        "error_max_pct": f.error_max_pct,
    })
}

/// An experiment's `--config FILE`: its `[controller]` and `[sim]` tables (validated) and its
/// `[hardware]`; unknown tables and fields are refused.
pub(crate) fn read_config(
    path: &Path,
) -> Result<
    (
        control::controller::ControllerConfig,
        control::sim::SimConfig,
        control::hw::config::HardwareConfig,
    ),
    CliError,
> {
    let usage =
        |e: &dyn std::fmt::Display| CliError::Usage(format!("--config {}: {e}", path.display()));
    let text = std::fs::read_to_string(path).map_err(|e| usage(&e))?;
    let mut file: SimFile = toml::from_str(&text).map_err(|e| usage(&e.message()))?;
    file.tool.validate().map_err(|e| usage(&e))?;
    // One table, two readers: the plant's spring and the controller's face offset.
    file.sim.holder = file.tool.holder;
    file.controller.holder = file.tool.holder;
    file.sim.validate().map_err(|e| usage(&e))?;
    file.controller
        .validate()
        .map_err(|e| usage(&format!("[controller]: {e}")))?;
    let hardware =
        control::hw::config::HardwareConfig::from_config_file_str(&text).map_err(|e| usage(&e))?;
    Ok((file.controller, file.sim, hardware))
}

/// What the drivers cannot do: a simulated clock, or torque on an xArm.
pub(crate) fn check_drivers(
    on_drivers: bool,
    speed: Speed,
    actuation: Actuation,
) -> Result<(), CliError> {
    if on_drivers && speed != Speed::Realtime {
        return Err(CliError::Usage(
            "--speed max: a [hardware] arm and sensor run on the wall clock; use --speed realtime"
                .into(),
        ));
    }
    if on_drivers && actuation != Actuation::Servo {
        return Err(CliError::Usage(
            "--actuation torque: the xArm has no torque interface; use --actuation servo".into(),
        ));
    }
    Ok(())
}

/// The parts of a configuration file a simulated experiment reads.
#[derive(Debug, Default, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub(crate) struct SimFile {
    pub(crate) controller: control::controller::ControllerConfig,
    pub(crate) sim: control::sim::SimConfig,
    /// `spinesweep serve`'s table, read (strictly) by `spinesweep_server::config`.
    #[serde(rename = "server")]
    _server: Option<toml::Value>,
    /// Read (strictly) by `control::hw::config::HardwareConfig`.
    #[serde(rename = "hardware")]
    _hardware: Option<toml::Value>,
    /// Read (strictly) by `control::recon`'s configuration.
    #[serde(rename = "reconstruction")]
    _reconstruction: Option<toml::Value>,
    #[serde(rename = "probe_calibration")]
    _probe_calibration: Option<toml::Value>,
    /// `[tool.holder]`: the compliant probe holder, for the plant and the controller alike.
    pub(crate) tool: control::tool::ToolConfig,
}

pub(crate) fn parse_actuation(s: &str) -> Result<Actuation, String> {
    match s {
        "torque" => Ok(Actuation::Torque),
        "servo" => Ok(Actuation::Servo),
        other => Err(format!("unknown actuation '{other}' (torque or servo)")),
    }
}

pub fn run(a: SimArgs) -> Result<(), CliError> {
    match a.experiment {
        SimExperiment::Board(b) => run_board(b),
    }
}

fn run_board(a: BoardArgs) -> Result<(), CliError> {
    if !(a.duration > 0.0 && a.duration <= 60.0) {
        return Err(CliError::Usage(format!(
            "--duration: {} s is outside (0, 60]",
            a.duration
        )));
    }
    if !(0.1..=10.0).contains(&a.stiffness_scale) {
        return Err(CliError::Usage(format!(
            "--stiffness-scale: {} is outside [0.1, 10]",
            a.stiffness_scale
        )));
    }
    let urdf = crate::cli::resolve_config_path(&a.urdf);
    let model = RobotModel::from_urdf_file(&urdf).map_err(|e| CliError::Usage(e.to_string()))?;
    let mut setup = BoardSetup::new(a.reference, a.actuation);
    let mut hardware = control::hw::config::HardwareConfig::default();
    if let Some(path) = &a.config {
        let (controller, sim, hw) = read_config(path)?;
        // The board run's priors span boards, not backs, unless the file says otherwise.
        let priors = &setup.controller.admittance;
        let (lo, hi) = (
            priors.stiffness_prior_min_n_per_m,
            priors.stiffness_prior_max_n_per_m,
        );
        setup.controller = controller;
        let defaults = control::controller::AdmittanceConfig::default();
        let a = &mut setup.controller.admittance;
        if a.stiffness_prior_min_n_per_m == defaults.stiffness_prior_min_n_per_m
            && a.stiffness_prior_max_n_per_m == defaults.stiffness_prior_max_n_per_m
        {
            (a.stiffness_prior_min_n_per_m, a.stiffness_prior_max_n_per_m) = (lo, hi);
        }
        setup.sim = sim;
        hardware = hw;
    }
    setup.board_stiffness_n_per_m *= a.stiffness_scale;
    if a.tell_stiffness {
        setup.controller.admittance.stiffness_estimate_n_per_m = setup.board_stiffness_n_per_m;
    }
    let on_drivers = !hardware.is_simulated();
    check_drivers(on_drivers, a.speed, a.actuation)?;
    setup.duration_s = a.duration;
    setup.seed = a.seed;
    setup.speed = a.speed;
    setup.rt_priority = (a.rt_priority > 0).then_some(a.rt_priority);
    let out = if on_drivers {
        // The arm and the sensor of `[hardware]`: real, or the emulators (`spinesweep emulate xarm
        // --board --ft300-pty PATH`). There is no ground truth then: true force is null.
        let hw = hardware
            .open(&setup.controller.limits)
            .map_err(|e| CliError::Failed(anyhow::anyhow!("opening the [hardware] backend: {e}")))?
            .ok_or_else(|| CliError::Failed(anyhow::anyhow!("[hardware] is the simulator")))?;
        board::run_with_hardware(&model, setup, hw)
    } else {
        board::run(&model, setup)
    }
    .map_err(|e| CliError::Failed(anyhow::anyhow!("{e}")))?;
    if let Some(dir) = &a.out {
        write_outputs(dir, &out, a.actuation).map_err(CliError::Failed)?;
    }
    let s = &out.stats;
    let faults: Vec<serde_json::Value> = out
        .faults
        .iter()
        .map(|f| serde_json::to_value(f).unwrap_or_default())
        .collect();
    print_json(&json!({
        "force_true": {"rms_n": out.force_true.rms, "max_abs_n": out.force_true.max_abs},
        "force_measured": {"rms_n": out.force_measured.rms, "max_abs_n": out.force_measured.max_abs},
        "position": {"rms_mm": out.position_mm.rms, "max_mm": out.position_mm.max_abs},
        "orientation": {"max_deg": out.orientation_max_deg},
        "stiffness": stiffness_json(&out.stiffness),
        "tick": {
            "p50_us": s.update_time.percentile_us(50.0),
            "p99_us": s.update_time.percentile_us(99.0),
            "p999_us": s.update_time.percentile_us(99.9),
            "max_us": s.update_time.max_us(),
            "overruns": s.overruns,
            "realtime_policy": s.realtime_policy,
        },
        "qp_failures": out.qp_failures,
        "completed": out.completed,
        "backend": if on_drivers { "drivers" } else { "sim" },
        "faults": faults,
        "ticks": s.ticks,
        "wall_s": s.wall_s,
    }))
}

fn write_outputs(dir: &Path, out: &BoardOutcome, actuation: Actuation) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let cmd = if actuation == Actuation::Servo {
        "q_target"
    } else {
        "tau"
    };
    let mut csv = String::new();
    let _ = write!(
        csv,
        "t,force_true_n,force_measured_n,force_ref_n,x,y,z,x_ref,y_ref,z_ref,rotation_error_deg"
    );
    for i in 1..=6 {
        let _ = write!(csv, ",{cmd}{i}");
    }
    csv.push('\n');
    for r in &out.rows {
        let _ = write!(
            csv,
            "{:.4},{:.5},{:.5},{:.5},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.5}",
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
            r.rotation_error_deg
        );
        for c in r.command {
            let _ = write!(csv, ",{c:.6}");
        }
        csv.push('\n');
    }
    std::fs::write(dir.join("telemetry.csv"), csv).context("writing telemetry.csv")?;
    std::fs::write(dir.join("force.svg"), force_svg(out)).context("writing force.svg")?;
    Ok(())
}

/// Force against reference over the stroke, as a self-contained SVG.
fn force_svg(out: &BoardOutcome) -> String {
    let (w, h, m) = (800.0, 400.0, 50.0);
    let t_max = out.rows.last().map_or(1.0, |r| r.t.max(1e-3));
    let f_max = out
        .rows
        .iter()
        .map(|r| r.force_true_n.max(r.force_ref_n).max(r.force_measured_n))
        .fold(1.0, f64::max)
        * 1.1;
    let x = |t: f64| m + (w - 2.0 * m) * t / t_max;
    let y = |f: f64| h - m - (h - 2.0 * m) * f / f_max;
    let path = |sel: &dyn Fn(&board::BoardRow) -> f64| {
        let mut p = String::new();
        for (i, r) in out.rows.iter().enumerate() {
            let _ = write!(
                p,
                "{}{:.1},{:.1} ",
                if i == 0 { "M" } else { "L" },
                x(r.t),
                y(sel(r))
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
        r#"<line x1="{m}" y1="{}" x2="{}" y2="{}" stroke="black"/>"#,
        h - m,
        w - m,
        h - m
    );
    let _ = write!(
        s,
        r#"<line x1="{m}" y1="{m}" x2="{m}" y2="{}" stroke="black"/>"#,
        h - m
    );
    for k in 0..=6 {
        let t = t_max * k as f64 / 6.0;
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{}" text-anchor="middle">{t:.1}</text>"#,
            x(t),
            h - m + 16.0
        );
    }
    for k in 0..=5 {
        let f = f_max * k as f64 / 5.0;
        let _ = write!(
            s,
            r#"<text x="{}" y="{:.1}" text-anchor="end">{f:.1}</text>"#,
            m - 6.0,
            y(f) + 4.0
        );
    }
    let _ = write!(
        s,
        r##"<path d="{}" fill="none" stroke="#bbbbbb" stroke-width="1"/>"##,
        path(&|r| r.force_measured_n)
    );
    let _ = write!(
        s,
        r##"<path d="{}" fill="none" stroke="#d62728" stroke-width="1.5" stroke-dasharray="6 4"/>"##,
        path(&|r| r.force_ref_n)
    );
    let _ = write!(
        s,
        r##"<path d="{}" fill="none" stroke="#1f77b4" stroke-width="1.5"/>"##,
        path(&|r| r.force_true_n)
    );
    let _ = write!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">time in stroke (s)</text>"#,
        w / 2.0,
        h - 10.0
    );
    let _ = write!(
        s,
        r#"<text x="14" y="{}" transform="rotate(-90 14 {})" text-anchor="middle">contact force (N)</text>"#,
        h / 2.0,
        h / 2.0
    );
    let _ = write!(
        s,
        r##"<text x="{}" y="30">true force (blue), reference (red, dashed), sensor (grey); true rms {:.3} N, max {:.3} N</text>"##,
        m, out.force_true.rms, out.force_true.max_abs
    );
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::SimFile;

    #[test]
    fn the_shipped_default_config_loads_and_holds_the_defaults() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/default.toml");
        let text = std::fs::read_to_string(path).expect("config/default.toml");
        let file: SimFile = toml::from_str(&text).expect("parses");
        file.sim.validate().expect("valid");
        let defaults = control::sim::SimConfig::default();
        assert_eq!(file.sim, defaults);
        let c = control::controller::ControllerConfig::default();
        assert_eq!(
            toml::to_string(&file.controller).ok(),
            toml::to_string(&c).ok()
        );
    }

    #[test]
    fn an_unknown_field_is_refused_by_name() {
        let err =
            toml::from_str::<SimFile>("[controller]\nforce_max = 3.0\n").expect_err("refused");
        assert!(err.message().contains("force_max"), "{}", err.message());
    }
}
