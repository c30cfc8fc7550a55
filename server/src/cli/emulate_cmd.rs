//! `spinesweep emulate xarm|ft300`: virtual devices that speak the real wire protocols, so that the
//! drivers (and the vendor's own SDK) can be tested without hardware.
//!
//! Each prints one JSON object on stdout once it is listening (its endpoints), then serves until
//! `--duration` has passed or it is killed. `emulate xarm --ft300-pty PATH` also serves a virtual
//! FT300 that streams the simulated arm's own sensor, so that arm and sensor see one contact.
use super::{print_json, CliError};
use control::hardware::Actuation;
use control::hw::ft300_emulator::{
    ConstantWrench, Ft300Emulator, Ft300EmulatorConfig, Ft300Faults, SimulatedWrench, WrenchSource,
};
use control::hw::xarm_emulator::{board_start, XArmEmulator, XArmEmulatorConfig, XArmFaults};
use control::model::RobotModel;
use control::sim::{NoSurface, SimConfig, Simulator, Surface};
use serde_json::json;
use std::net::IpAddr;
use std::path::PathBuf;
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct EmulateArgs {
    #[command(subcommand)]
    device: Device,
}

#[derive(Debug, clap::Subcommand)]
enum Device {
    /// A virtual xArm 6 (command channel, real-time and rich reports) around the simulator.
    Xarm(XArmArgs),
    /// A virtual Robotiq FT300 (Modbus RTU and its 100 Hz stream) on a pseudo-terminal.
    Ft300(Ft300Args),
}

/// Fault flags of the virtual FT300.
#[derive(Debug, Clone, clap::Args)]
pub struct Ft300FaultArgs {
    /// Fault: probability that a streamed byte has a bit flipped.
    #[arg(long, default_value_t = 0.0)]
    bit_flip_rate: f64,
    /// Fault: probability that a streamed byte is dropped.
    #[arg(long, default_value_t = 0.0)]
    drop_rate: f64,
    /// Fault: force bias growing at this rate, N/s.
    #[arg(long, default_value_t = 0.0)]
    bias_drift: f64,
    /// Fault: force axes above this magnitude read as saturated, N.
    #[arg(long)]
    saturate_above: Option<f64>,
}

#[derive(Debug, clap::Args)]
pub struct Ft300Args {
    /// The line: an existing tty (e.g. one end of a socat pair) or a path at which to link a new
    /// pseudo-terminal for the driver to open.
    #[arg(long)]
    pty: PathBuf,
    /// Constant wrench streamed, fx,fy,fz,mx,my,mz in N and N·m.
    #[arg(long, default_value = "0,0,0,0,0,0")]
    wrench: String,
    /// White noise on each force axis, N.
    #[arg(long, default_value_t = 0.0)]
    force_noise: f64,
    /// White noise on each torque axis, N·m.
    #[arg(long, default_value_t = 0.0)]
    torque_noise: f64,
    #[command(flatten)]
    faults: Ft300FaultArgs,
    /// Seed of the noise and the faults.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Stop after this many seconds (default: serve until killed).
    #[arg(long)]
    duration: Option<f64>,
    /// Print one JSON object (the only output format).
    #[arg(long)]
    json: bool,
}

#[derive(Debug, clap::Args)]
pub struct XArmArgs {
    /// Loopback address for the TCP channels.
    #[arg(long, default_value = "127.0.0.1")]
    bind: IpAddr,
    /// Command channel port (0: any free port).
    #[arg(long, default_value_t = 502)]
    command_port: u16,
    /// Real-time report port (100 Hz, 87-byte frames).
    #[arg(long, default_value_t = 30003)]
    report_port: u16,
    /// Rich report port (5 Hz; the vendor SDK's default report type).
    #[arg(long, default_value_t = 30002)]
    rich_port: u16,
    /// Also serve DIR/xarmcontroller_uds_<port> for each port (the SDK's Unix sockets in /tmp).
    #[arg(long)]
    uds_dir: Option<PathBuf>,
    /// Serve the Unix sockets only (no TCP).
    #[arg(long, requires = "uds_dir")]
    no_tcp: bool,
    /// Put the board of `spinesweep sim board` in front of the probe.
    #[arg(long, conflicts_with = "phantom")]
    board: bool,
    /// Put the back of a phantom (config/phantoms/*.toml) in front of the probe.
    #[arg(long)]
    phantom: Option<PathBuf>,
    /// Robot description.
    #[arg(long, default_value = "config/robots/xarm6.urdf")]
    urdf: PathBuf,
    /// Seed of the plant's model error and the sensor's noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Stop after this many seconds (default: serve until killed).
    #[arg(long)]
    duration: Option<f64>,
    /// Fault: every command reply this late, ms.
    #[arg(long, default_value_t = 0.0)]
    reply_delay_ms: f64,
    /// Fault: drop every N-th command reply.
    #[arg(long, default_value_t = 0)]
    drop_reply_every: u32,
    /// Fault: the report channels go silent after this many seconds.
    #[arg(long)]
    reports_stop_after: Option<f64>,
    /// Fault: delay each report by up to this many ms (uniform).
    #[arg(long, default_value_t = 0.0)]
    report_jitter_ms: f64,
    /// Also serve a virtual FT300 on this line, streaming the simulated sensor of this arm.
    #[arg(long)]
    ft300_pty: Option<PathBuf>,
    #[command(flatten)]
    ft300_faults: Ft300FaultArgs,
    /// Print one JSON object (the only output format).
    #[arg(long)]
    json: bool,
}

pub fn run(a: EmulateArgs) -> Result<(), CliError> {
    match a.device {
        Device::Xarm(x) => run_xarm(x),
        Device::Ft300(f) => run_ft300(f),
    }
}

fn ft300_faults(a: &Ft300FaultArgs) -> Result<Ft300Faults, CliError> {
    for (option, p) in [
        ("--bit-flip-rate", a.bit_flip_rate),
        ("--drop-rate", a.drop_rate),
    ] {
        if !(0.0..=1.0).contains(&p) {
            return Err(CliError::Usage(format!("{option}: {p} is outside [0, 1]")));
        }
    }
    if !a.bias_drift.is_finite() {
        return Err(CliError::Usage("--bias-drift: not a finite number".into()));
    }
    if let Some(s) = a.saturate_above {
        non_negative("--saturate-above", s)?;
    }
    Ok(Ft300Faults {
        bit_flip_per_byte: a.bit_flip_rate,
        drop_per_byte: a.drop_rate,
        bias_drift_n_per_s: a.bias_drift,
        saturate_above_n: a.saturate_above,
    })
}

fn start_ft300(
    pty: &std::path::Path,
    faults: Ft300Faults,
    seed: u64,
    source: Box<dyn WrenchSource>,
) -> Result<Ft300Emulator, CliError> {
    if let Some(parent) = pty.parent().filter(|p| !p.as_os_str().is_empty()) {
        if !parent.is_dir() {
            return Err(CliError::Usage(format!(
                "--pty: {} is not a directory",
                parent.display()
            )));
        }
    }
    let cfg = Ft300EmulatorConfig {
        pty: pty.to_path_buf(),
        faults,
        seed,
        ..Ft300EmulatorConfig::default()
    };
    Ft300Emulator::start(cfg, source)
        .map_err(|e| CliError::Failed(anyhow::anyhow!("cannot serve {}: {e}", pty.display())))
}

fn wait_for(duration: Option<f64>) {
    let start = Instant::now();
    loop {
        if duration.is_some_and(|d| start.elapsed().as_secs_f64() >= d) {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn check_duration(duration: Option<f64>) -> Result<(), CliError> {
    match duration {
        Some(d) if !(d > 0.0 && d.is_finite()) => {
            Err(CliError::Usage(format!("--duration: {d} must be > 0")))
        }
        _ => Ok(()),
    }
}

fn run_ft300(a: Ft300Args) -> Result<(), CliError> {
    check_duration(a.duration)?;
    let w = crate::cli::parse_list("--wrench", &a.wrench)?;
    let wrench: [f64; 6] = w
        .try_into()
        .map_err(|_| CliError::Usage("--wrench: give six numbers fx,fy,fz,mx,my,mz".into()))?;
    let force_noise = non_negative("--force-noise", a.force_noise)?;
    let torque_noise = non_negative("--torque-noise", a.torque_noise)?;
    let faults = ft300_faults(&a.faults)?;
    let source = ConstantWrench::new(wrench, force_noise, torque_noise, a.seed);
    let emu = start_ft300(&a.pty, faults, a.seed, Box::new(source))?;
    print_json(&json!({
        "device": "ft300",
        "pty": emu.path().display().to_string(),
        "slave": control::hw::ft300_proto::SLAVE,
        "baud": control::hw::ft300_proto::BAUD,
    }))?;
    wait_for(a.duration);
    emu.shutdown();
    Ok(())
}

fn non_negative(option: &str, v: f64) -> Result<f64, CliError> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(CliError::Usage(format!(
            "{option}: {v} must be a finite number >= 0"
        )))
    }
}

fn run_xarm(a: XArmArgs) -> Result<(), CliError> {
    if !a.bind.is_loopback() {
        return Err(CliError::Usage(format!(
            "--bind: {} is not a loopback address (the virtual arm serves this machine only)",
            a.bind
        )));
    }
    let reply_delay_s = non_negative("--reply-delay-ms", a.reply_delay_ms)? / 1000.0;
    let report_jitter_s = non_negative("--report-jitter-ms", a.report_jitter_ms)? / 1000.0;
    if let Some(s) = a.reports_stop_after {
        non_negative("--reports-stop-after", s)?;
    }
    check_duration(a.duration)?;
    let ft_faults = ft300_faults(&a.ft300_faults)?;
    if let Some(dir) = &a.uds_dir {
        if !dir.is_dir() {
            return Err(CliError::Usage(format!(
                "--uds-dir: {} is not a directory",
                dir.display()
            )));
        }
    }
    let urdf = crate::cli::resolve_config_path(&a.urdf);
    let model = RobotModel::from_urdf_file(&urdf).map_err(|e| CliError::Usage(e.to_string()))?;
    let (q0, board) = board_start(&model).map_err(|e| CliError::Failed(anyhow::anyhow!("{e}")))?;
    let surface: Box<dyn Surface> = if a.board {
        Box::new(board)
    } else if let Some(p) = &a.phantom {
        let path = crate::cli::resolve_config_path(p);
        let phantom = control::phantom::Phantom::from_file(&path)
            .map_err(|e| CliError::Usage(format!("--phantom {}: {e}", path.display())))?;
        Box::new(phantom.surface().clone())
    } else {
        Box::new(NoSurface)
    };
    let sim = Simulator::new(
        &model,
        &SimConfig::default(),
        surface,
        &q0,
        Actuation::Servo,
        a.seed,
    )
    .map_err(|e| CliError::Failed(anyhow::anyhow!("{e}")))?;
    let cfg = XArmEmulatorConfig {
        bind: (!a.no_tcp).then_some(a.bind),
        command_port: a.command_port,
        report_port: a.report_port,
        rich_port: a.rich_port,
        uds_dir: a.uds_dir.clone(),
        faults: XArmFaults {
            reply_delay_s,
            drop_reply_every: a.drop_reply_every,
            reports_stop_after_s: a.reports_stop_after,
            report_jitter_s,
            refuse_registers: Vec::new(),
        },
        seed: a.seed,
        ..XArmEmulatorConfig::default()
    };
    let emu = XArmEmulator::start(sim, &model, cfg).map_err(|e| {
        if e.kind() == std::io::ErrorKind::InvalidInput {
            CliError::Usage(e.to_string())
        } else {
            CliError::Failed(anyhow::anyhow!("cannot listen: {e}"))
        }
    })?;
    let ft300 = match &a.ft300_pty {
        Some(p) => Some(start_ft300(
            p,
            ft_faults,
            a.seed,
            Box::new(SimulatedWrench(emu.core())),
        )?),
        None => None,
    };
    let e = emu.endpoints();
    print_json(&json!({
        "device": "xarm",
        "version": control::hw::xarm_emulator::VERSION,
        "command": e.command.map(|s| s.to_string()),
        "report": e.report.map(|s| s.to_string()),
        "rich": e.rich.map(|s| s.to_string()),
        "command_port": e.command.map(|s| s.port()),
        "report_port": e.report.map(|s| s.port()),
        "rich_port": e.rich.map(|s| s.port()),
        "uds": e.uds.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "q0": q0,
        "ft300_pty": ft300.as_ref().map(|f| f.path().display().to_string()),
    }))?;
    wait_for(a.duration);
    if let Some(f) = ft300 {
        f.shutdown();
    }
    emu.shutdown();
    Ok(())
}
