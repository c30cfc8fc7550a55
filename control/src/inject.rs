//! Faults injected into a scan on purpose, to show that the loop survives each one (issue 10):
//! `spinesweep scan ... --inject KIND@T_S[:VALUE]`.
//!
//! `T_S` is seconds after the sweep began (the probe on the skin at the setpoint). Each kind acts
//! where the real fault would, so the loop's own detection runs as it would for a real one:
//!
//! | kind | value (default) | what happens |
//! |---|---|---|
//! | `surface-jump` | mm (10) | the back moves that far toward the probe within 50 ms (simulator only) |
//! | `ft-silent` | ms (50) | the sensor delivers no new sample |
//! | `ft-crc-burst` | frames (5) | that many FT300 stream frames arrive with a bad CRC; the stream decoder drops them |
//! | `ft-saturate` | ms (20) | the sensor's force axes read at full scale |
//! | `ft-nan` | samples (1) | the sensor's readings are not numbers |
//! | `arm-report-stale` | ms (50) | the arm's state stops being refreshed |
//! | `arm-error` | code (22) | the arm reports that error code |
//! | `qp-infeasible` | — | the next QP is given crossing force bounds |
//! | `abort` | — | the operator aborts |
//! | `heartbeat-loss` | — | the operator's console stops sending heartbeats |
//! | `loop-panic` | — | the loop's update panics (as a bug would): the controller is not used again, a fallback without the QP backs the probe off |
//! | `detector-stuck` | mm (15) | from then on the detector reports the spinous process that far to the probe's side, confidently (locked onto a wrong structure): guidance steers the probe sideways until the loop's back-region check stops it |
//!
//! Nothing of this is inside the loop. [`Injecting`] wraps the hardware, as openrr wraps a client
//! in `JointPositionLimiter<C>`: it corrupts what the arm's and the sensor's reads return (or, for
//! a surface jump, moves the simulated world), and acts through the operator's command path
//! ([`crate::service::Operator`]: the abort, the heartbeat it stops sending, the solver-failure
//! hook, and the loop's panic). A stuck detector is a [`crate::service::DetectionFilter`] on the ultrasound machine's
//! output. The injector learns when the sweep began, and what the loop did, from the telemetry a
//! console reads. [`Plan`] prepares all of it for one scan and reports what each fault did.
use std::fmt;
use std::str::FromStr;

mod injecting;
mod plan;
mod stuck;

pub use injecting::Injecting;
pub use plan::{InjectionReport, Plan};
pub use stuck::StuckDetector;

/// What is injected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum InjectKind {
    SurfaceJump,
    FtSilent,
    FtCrcBurst,
    FtSaturate,
    FtNan,
    ArmReportStale,
    ArmError,
    QpInfeasible,
    Abort,
    HeartbeatLoss,
    DetectorStuck,
    LoopPanic,
}

const KINDS: [InjectKind; 12] = [
    InjectKind::SurfaceJump,
    InjectKind::FtSilent,
    InjectKind::FtCrcBurst,
    InjectKind::FtSaturate,
    InjectKind::FtNan,
    InjectKind::ArmReportStale,
    InjectKind::ArmError,
    InjectKind::QpInfeasible,
    InjectKind::Abort,
    InjectKind::HeartbeatLoss,
    InjectKind::DetectorStuck,
    InjectKind::LoopPanic,
];

impl InjectKind {
    pub fn name(self) -> &'static str {
        match self {
            InjectKind::SurfaceJump => "surface-jump",
            InjectKind::FtSilent => "ft-silent",
            InjectKind::FtCrcBurst => "ft-crc-burst",
            InjectKind::FtSaturate => "ft-saturate",
            InjectKind::FtNan => "ft-nan",
            InjectKind::ArmReportStale => "arm-report-stale",
            InjectKind::ArmError => "arm-error",
            InjectKind::QpInfeasible => "qp-infeasible",
            InjectKind::Abort => "abort",
            InjectKind::HeartbeatLoss => "heartbeat-loss",
            InjectKind::DetectorStuck => "detector-stuck",
            InjectKind::LoopPanic => "loop-panic",
        }
    }

    /// The value's unit, its default, and its allowed range (`None`: the kind takes no value).
    fn value_spec(self) -> Option<(&'static str, f64, f64, f64)> {
        match self {
            InjectKind::SurfaceJump => Some(("mm", 10.0, 0.1, 50.0)),
            InjectKind::FtSilent => Some(("ms", 50.0, 1.0, 10_000.0)),
            InjectKind::FtCrcBurst => Some(("frames", 5.0, 1.0, 1000.0)),
            InjectKind::FtSaturate => Some(("ms", 20.0, 1.0, 10_000.0)),
            InjectKind::FtNan => Some(("samples", 1.0, 1.0, 1000.0)),
            InjectKind::ArmReportStale => Some(("ms", 50.0, 1.0, 10_000.0)),
            InjectKind::ArmError => Some(("code", 22.0, 1.0, 255.0)),
            InjectKind::DetectorStuck => Some(("mm", 15.0, -30.0, 30.0)),
            InjectKind::QpInfeasible
            | InjectKind::Abort
            | InjectKind::HeartbeatLoss
            | InjectKind::LoopPanic => None,
        }
    }

    /// Whether the kind needs the simulator (it moves the simulated world, not a reading).
    pub fn needs_simulator(self) -> bool {
        self == InjectKind::SurfaceJump
    }
}

impl fmt::Display for InjectKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One injected fault: its kind, when (seconds after the sweep began) and its value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Injection {
    pub kind: InjectKind,
    pub t_s: f64,
    /// In the kind's unit (see the module's table); 0 for kinds without a value.
    pub value: f64,
}

impl Injection {
    /// How long the fault lasts once it began, s (0: an instant).
    pub fn duration_s(&self) -> f64 {
        match self.kind {
            InjectKind::SurfaceJump => SURFACE_JUMP_S,
            InjectKind::FtSilent | InjectKind::FtSaturate | InjectKind::ArmReportStale => {
                self.value / 1000.0
            }
            // The FT300 streams at 100 Hz.
            InjectKind::FtCrcBurst => self.value * 0.01,
            // Until the scan ends.
            InjectKind::DetectorStuck => f64::INFINITY,
            _ => 0.0,
        }
    }
}

/// How long a surface jump takes, s.
pub const SURFACE_JUMP_S: f64 = 0.05;

/// Why an injection spec (`KIND@T_S[:VALUE]`) was not understood; each names the spec.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InjectionParseError {
    #[error("'{0}': expected KIND@T_S[:VALUE]")]
    Syntax(String),
    #[error("'{kind}': unknown kind (one of {})", kind_names())]
    UnknownKind { kind: String },
    #[error("'{spec}': time '{time}' is not a number of seconds")]
    Time { spec: String, time: String },
    #[error("'{spec}': time {t_s} s is outside [0, 3600]")]
    TimeRange { spec: String, t_s: f64 },
    #[error("'{spec}': {kind} takes no value")]
    NoValue { spec: String, kind: InjectKind },
    #[error("'{spec}': value '{value}' is not a number of {unit}")]
    Value {
        spec: String,
        value: String,
        unit: &'static str,
    },
    #[error("'{spec}': {value} {unit} is outside [{lo}, {hi}]")]
    ValueRange {
        spec: String,
        value: f64,
        unit: &'static str,
        lo: f64,
        hi: f64,
    },
    #[error("'{spec}': {unit} must be a whole number")]
    NotWhole { spec: String, unit: &'static str },
}

fn kind_names() -> String {
    let names: Vec<&str> = KINDS.iter().map(|k| k.name()).collect();
    names.join(", ")
}

impl FromStr for Injection {
    type Err = InjectionParseError;

    fn from_str(s: &str) -> Result<Self, InjectionParseError> {
        use InjectionParseError as E;
        let spec = || s.to_string();
        let (kind_s, rest) = s.split_once('@').ok_or_else(|| E::Syntax(spec()))?;
        let kind = KINDS
            .iter()
            .copied()
            .find(|k| k.name() == kind_s)
            .ok_or_else(|| E::UnknownKind {
                kind: kind_s.to_string(),
            })?;
        let (t_s, value_s) = match rest.split_once(':') {
            Some((t, v)) => (t, Some(v)),
            None => (rest, None),
        };
        let t_s: f64 = t_s.parse().map_err(|_| E::Time {
            spec: spec(),
            time: t_s.to_string(),
        })?;
        if !(t_s.is_finite() && (0.0..=3600.0).contains(&t_s)) {
            return Err(E::TimeRange { spec: spec(), t_s });
        }
        let value = match (kind.value_spec(), value_s) {
            (None, None) => 0.0,
            (None, Some(_)) => return Err(E::NoValue { spec: spec(), kind }),
            (Some((_, default, _, _)), None) => default,
            (Some((unit, _, lo, hi)), Some(v)) => {
                let x: f64 = v.parse().map_err(|_| E::Value {
                    spec: spec(),
                    value: v.to_string(),
                    unit,
                })?;
                if !(x.is_finite() && (lo..=hi).contains(&x)) {
                    return Err(E::ValueRange {
                        spec: spec(),
                        value: x,
                        unit,
                        lo,
                        hi,
                    });
                }
                if matches!(
                    kind,
                    InjectKind::FtCrcBurst | InjectKind::FtNan | InjectKind::ArmError
                ) && x.fract() != 0.0
                {
                    return Err(E::NotWhole { spec: spec(), unit });
                }
                x
            }
        };
        Ok(Self { kind, t_s, value })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_kind_with_its_default() {
        for k in KINDS {
            let i: Injection = format!("{}@2.5", k.name()).parse().unwrap();
            assert_eq!(i.kind, k);
            assert_eq!(i.t_s, 2.5);
            assert_eq!(i.value, k.value_spec().map_or(0.0, |v| v.1));
        }
        let i: Injection = "surface-jump@3:12.5".parse().unwrap();
        assert_eq!(
            (i.kind, i.t_s, i.value),
            (InjectKind::SurfaceJump, 3.0, 12.5)
        );
        assert_eq!(
            "ft-crc-burst@1:4"
                .parse::<Injection>()
                .unwrap()
                .duration_s(),
            0.04
        );
    }

    #[test]
    fn refuses_bad_input_with_reason() {
        for (s, why) in [
            ("surface-jump", "KIND@T_S"),
            ("jump@1", "unknown kind"),
            ("abort@x", "not a number"),
            ("abort@-1", "outside"),
            ("abort@1:3", "takes no value"),
            ("ft-silent@1:0", "outside"),
            ("ft-crc-burst@1:2.5", "whole number"),
            ("arm-error@1:300", "outside"),
            ("ft-nan@1:NaN", "outside"),
        ] {
            let e = s.parse::<Injection>().unwrap_err();
            assert!(e.to_string().contains(why), "{s}: {e}");
        }
    }
}
