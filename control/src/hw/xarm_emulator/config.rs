//! The virtual arm's configuration, its faults, where it listens, the status it reports, and the
//! board experiment's start configuration.

use super::*;

/// Faults to inject.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct XArmFaults {
    /// Every command reply is sent this late, s.
    pub reply_delay_s: f64,
    /// Every `n`-th command reply is not sent at all (0: none).
    pub drop_reply_every: u32,
    /// The report channels go silent this long after start, s.
    pub reports_stop_after_s: Option<f64>,
    /// Each report is delayed by a uniform random time in `[0, jitter]`, s.
    pub report_jitter_s: f64,
    /// Registers answered with the invalid bit and nothing done, as by a firmware without them.
    pub refuse_registers: Vec<u8>,
}

/// Where and how the virtual arm listens.
#[derive(Debug, Clone, PartialEq)]
pub struct XArmEmulatorConfig {
    /// Loopback address for TCP (`None`: no TCP, Unix sockets only).
    pub bind: Option<IpAddr>,
    /// TCP ports (0: any free port; see [`XArmEmulator::endpoints`]).
    pub command_port: u16,
    pub report_port: u16,
    /// The rich report channel (the SDK's default `report_type`).
    pub rich_port: u16,
    /// Serve `DIR/xarmcontroller_uds_<port>` for each of the three ports (which must then be
    /// nonzero: they name the sockets).
    pub uds_dir: Option<PathBuf>,
    /// Physics tick, s (the servo executes at 250 Hz).
    pub tick_s: f64,
    pub faults: XArmFaults,
    /// The frame reported as the TCP.
    pub tcp_frame: String,
    pub seed: u64,
}

impl Default for XArmEmulatorConfig {
    fn default() -> Self {
        Self {
            bind: Some(IpAddr::from([127, 0, 0, 1])),
            command_port: 502,
            report_port: 30003,
            rich_port: 30002,
            uds_dir: None,
            tick_s: 0.004,
            faults: XArmFaults::default(),
            tcp_frame: "probe".into(),
            seed: 1,
        }
    }
}

impl XArmEmulatorConfig {
    /// Loopback TCP on ports the OS picks (read them back from [`XArmEmulator::endpoints`]): what
    /// tests run beside each other need.
    pub fn loopback_any_ports() -> Self {
        Self {
            bind: Some(IpAddr::from([127, 0, 0, 1])),
            command_port: 0,
            report_port: 0,
            rich_port: 0,
            ..Self::default()
        }
    }
}

/// What the virtual arm listens on.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct Endpoints {
    pub command: Option<SocketAddr>,
    pub report: Option<SocketAddr>,
    pub rich: Option<SocketAddr>,
    pub uds: Vec<PathBuf>,
}

/// A snapshot of the virtual arm, for tests and the command line.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmStatus {
    pub t: f64,
    pub q: [f64; MAX_JOINTS],
    pub state: u8,
    pub mode: u8,
    pub enabled: bool,
    pub error_code: u8,
    pub warn_code: u8,
    pub servo_targets: u64,
    pub requests: u64,
    pub truth: Option<Truth>,
    /// The protections the host set (and the arm enforces).
    pub protection: Protection,
}

/// The board experiment's start configuration (as `experiments::board` computes it with its
/// defaults: probe square to the board `x = 0.45 m`, 5 mm in front of it, at `z = 0.15 m` less one
/// pre-roll distance), and the board, so that a virtual arm can start where the experiment expects
/// the arm to be.
pub fn board_start(model: &RobotModel) -> Result<(Vec<f64>, crate::sim::FlatBoard), EmulatorError> {
    use crate::experiments::board::paper_rotation;
    use crate::sim::{ContactMaterial, FlatBoard};
    use nalgebra::{Isometry3, Rotation3, Translation3, UnitQuaternion, Vector3};
    let board_x = 0.45;
    // The board experiment's pre-roll: 0.3 s accelerating to 0.05 m/s covers 7.5 mm.
    let preroll_m = 0.5 * 0.05 * 0.3;
    let start = Vector3::new(board_x - 0.005, 0.0, 0.15 - preroll_m);
    let pose = Isometry3::from_parts(
        Translation3::from(start),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(paper_rotation())),
    );
    let probe = model
        .frame_id("probe")
        .ok_or_else(|| EmulatorError::NoFrame("probe".into()))?;
    let seed = [0.0, -0.3, -1.2, 0.0, 1.5, 0.0];
    let n = model.nv().min(seed.len());
    let q0 = crate::ik::solve(model, probe, &pose, &seed[..n])?;
    let board = FlatBoard::new(
        Vector3::new(board_x, 0.0, 0.0),
        -Vector3::x(),
        ContactMaterial::rigid_board(),
    )
    .ok_or(EmulatorError::Board)?;
    Ok((q0, board))
}

/// Why a virtual arm, or the board experiment's start for it, could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum EmulatorError {
    #[error("the model has {0} joints")]
    Joints(usize),
    #[error("the model has no frame '{0}'")]
    NoFrame(String),
    #[error(transparent)]
    Activate(#[from] crate::hardware::HardwareError),
    #[error("the board start is unreachable: {0}")]
    Unreachable(#[from] crate::ik::IkError),
    #[error("the board's normal is not a direction")]
    Board,
}

impl std::fmt::Debug for ArmCore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ArmCore")
            .field("t", &self.t)
            .field("state", &self.state)
            .field("mode", &self.mode)
            .field("error", &self.error)
            .finish_non_exhaustive()
    }
}

impl std::fmt::Debug for XArmEmulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("XArmEmulator")
            .field("endpoints", &self.endpoints)
            .finish_non_exhaustive()
    }
}
