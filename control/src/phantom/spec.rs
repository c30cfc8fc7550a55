//! The phantom file (`config/phantoms/*.toml`): its fields, their defaults and their checks.
//!
//! ```toml
//! name = "right-thoracic-25"
//! bmi = 22.0
//! spine_length_m = 0.40          # L5 to T1 along the spine
//! origin_m = [0.565, 0.0, 0.05]   # L5 spinous-process tip, robot base frame
//! up = [0.0, 0.0, 1.0]           # from L5 toward T1
//! out = [-1.0, 0.0, 0.0]         # outward normal of the back at the spine (toward the robot)
//! # optional, defaults from bmi: tissue_depth_m, tissue_stiffness_n_per_mm; seed (texture)
//! [[curve]]
//! kind = "thoracic"              # thoracic | thoracolumbar | lumbar
//! apex = "T8"                    # T1..T12, L1..L5
//! cobb_deg = 25.0
//! side = "right"                 # convex side: right | left
//! # optional: rib_hump_m (height of the rib hump / lumbar prominence on the convex side)
//! ```
//!
//! Every field is checked at load; unknown fields are refused; every error names its field
//! (`curve[1].apex`, `up`, ...).

use super::Level;
use nalgebra::Vector3;

/// Why a phantom could not be loaded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PhantomError {
    /// The file is not valid TOML or does not match the schema (unknown or missing field, wrong
    /// type); the message names the field.
    #[error("{source_name}: {message}")]
    Parse {
        source_name: String,
        message: String,
    },
    /// A field's value is out of range or inconsistent with another.
    #[error("{source_name}: {field}: {reason}")]
    Field {
        source_name: String,
        field: String,
        reason: String,
    },
    #[error("cannot read {path}: {reason}")]
    Read { path: String, reason: String },
}

impl PhantomError {
    /// The offending field, when the error is about one.
    pub fn field(&self) -> Option<&str> {
        match self {
            PhantomError::Field { field, .. } => Some(field),
            _ => None,
        }
    }
}

/// Which region of the spine a curve is in; it sets the curve's span (how many levels lie between
/// its end vertebrae) and where its apex may be.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CurveKind {
    /// Apex T2..T11; end vertebrae about 3.5 levels either side of the apex.
    Thoracic,
    /// Apex T11..L1; end vertebrae about 4 levels either side.
    Thoracolumbar,
    /// Apex L1..L4; end vertebrae about 2.5 levels either side.
    Lumbar,
}

impl CurveKind {
    /// Allowed apex levels (inclusive).
    pub fn apex_range(self) -> (Level, Level) {
        match self {
            CurveKind::Thoracic => (Level::T2, Level::T11),
            CurveKind::Thoracolumbar => (Level::T11, Level::L1),
            CurveKind::Lumbar => (Level::L1, Level::L4),
        }
    }

    /// Levels from the apex to each end vertebra.
    pub fn half_span_levels(self) -> f64 {
        match self {
            CurveKind::Thoracic => 3.5,
            CurveKind::Thoracolumbar => 4.0,
            CurveKind::Lumbar => 2.5,
        }
    }

    /// Default rib-hump (or lumbar prominence) height per degree of curve, m/°.
    pub fn hump_per_degree_m(self) -> f64 {
        match self {
            CurveKind::Thoracic => 0.0004,
            CurveKind::Thoracolumbar => 0.00025,
            CurveKind::Lumbar => 0.00015,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            CurveKind::Thoracic => "thoracic",
            CurveKind::Thoracolumbar => "thoracolumbar",
            CurveKind::Lumbar => "lumbar",
        }
    }
}

/// The convex side of a curve (the side the apex is displaced toward), from the patient's view.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Right,
    Left,
}

impl Side {
    /// +1 for right (the phantom's lateral axis points to the patient's right), −1 for left.
    pub fn sign(self) -> f64 {
        match self {
            Side::Right => 1.0,
            Side::Left => -1.0,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Side::Right => "right",
            Side::Left => "left",
        }
    }
}

/// One `[[curve]]` table.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CurveSpec {
    pub kind: CurveKind,
    /// Apex vertebra label, `T1`..`T12`, `L1`..`L5`.
    pub apex: String,
    /// Angle between the end vertebrae's tangents of the spinous-process line, degrees, in (0, 90].
    pub cobb_deg: f64,
    pub side: Side,
    /// Height of the rib hump (thoracic) or lumbar prominence on the convex side, m, in [0, 0.05].
    /// Default: `cobb_deg` × 0.4 mm (thoracic), 0.25 mm (thoracolumbar), 0.15 mm (lumbar).
    #[serde(default)]
    pub rib_hump_m: Option<f64>,
}

/// A phantom file, as written. [`PhantomSpec::validate`] checks it; [`super::Phantom::from_spec`]
/// builds the phantom.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PhantomSpec {
    /// `[A-Za-z0-9._-]+`.
    pub name: String,
    /// Body mass index, kg/m², in [15, 60]. Sets the defaults of the tissue fields.
    pub bmi: f64,
    /// Distance from the L5 to the T1 spinous-process tip along the spine, m, in [0.25, 0.60].
    pub spine_length_m: f64,
    /// The L5 spinous-process tip in the robot base frame, m.
    pub origin_m: [f64; 3],
    /// Direction from L5 toward T1 (normalised here).
    pub up: [f64; 3],
    /// Outward normal of the back at the spine, toward the probe (normalised here); must be
    /// orthogonal to `up`. The patient's right is `up × out`.
    pub out: [f64; 3],
    /// Skin to spinous-process tip, m, in [0.004, 0.08]. Default from `bmi` (15 mm at 22, 36 mm at
    /// 35).
    #[serde(default)]
    pub tissue_depth_m: Option<f64>,
    /// Normal stiffness of the back under the whole probe face, N/mm, in [0.2, 50], uniform along
    /// the spine. Default: a profile from `bmi` (4 N/mm at 22, 2.7 N/mm at 35), the patient (a
    /// factor 0.8–1.25 drawn from `seed`) and the level (0.8× lumbar, 1.25× thoracic); see
    /// [`super::stiffness`].
    #[serde(default)]
    pub tissue_stiffness_n_per_mm: Option<f64>,
    /// Seed of the phantom's tissue texture (fat septa, muscle striations). Default 1.
    #[serde(default)]
    pub seed: Option<u64>,
    /// The scoliotic curves, at most 3; none for a straight spine.
    #[serde(default)]
    pub curve: Vec<CurveSpec>,
}

/// The 1-based line of byte `pos` and the field written on it (`curve[1].apex` inside the second
/// `[[curve]]` table), if the line is a `key = value` line.
fn locate(text: &str, pos: usize) -> (usize, Option<String>) {
    let pos = pos.min(text.len());
    let line_no = text[..pos].matches('\n').count() + 1;
    let start = text[..pos].rfind('\n').map_or(0, |i| i + 1);
    let end = text[pos..].find('\n').map_or(text.len(), |i| pos + i);
    let line = &text[start..end];
    let key = line
        .split_once('=')
        .map(|(k, _)| k.trim())
        .filter(|k| !k.is_empty() && k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_'));
    let Some(key) = key else {
        return (line_no, None);
    };
    // The table the line is in: the last header before it.
    let mut curves = 0usize;
    let mut in_curve = false;
    for l in text[..start].lines() {
        let l = l.trim();
        if l.starts_with('[') {
            in_curve = l.replace(' ', "") == "[[curve]]";
            if in_curve {
                curves += 1;
            }
        }
    }
    let field = if in_curve {
        format!("curve[{}].{key}", curves - 1)
    } else {
        key.to_string()
    };
    (line_no, Some(field))
}

/// Default skin-to-spinous-process depth for a body mass index, m.
pub fn default_tissue_depth_m(bmi: f64) -> f64 {
    (0.015 + 0.0016 * (bmi - 22.0)).clamp(0.006, 0.06)
}

/// Default stiffness of the back under the probe face for a body mass index, N/mm, before the
/// patient's and the level's factors (see [`super::stiffness`]).
pub fn default_stiffness_n_per_mm(bmi: f64) -> f64 {
    (4.0 - 0.1 * (bmi - 22.0)).clamp(1.5, 6.0)
}

/// Default subcutaneous fat thickness for a body mass index, m.
pub fn default_fat_m(bmi: f64) -> f64 {
    (0.0065 + 0.0012 * (bmi - 22.0)).clamp(0.002, 0.045)
}

impl PhantomSpec {
    /// Parses and validates a TOML document; `source_name` (a path, or "<string>") prefixes errors.
    pub fn from_toml_str(text: &str, source_name: &str) -> Result<Self, PhantomError> {
        let spec: PhantomSpec = toml::from_str(text).map_err(|e| {
            let message = e.message().trim().replace('\n', " ");
            let message = match e.span() {
                Some(span) => {
                    let (line, field) = locate(text, span.start);
                    match field {
                        Some(f) if !message.contains(&format!("`{f}`")) => {
                            format!("line {line}: {f}: {message}")
                        }
                        _ => format!("line {line}: {message}"),
                    }
                }
                None => message,
            };
            PhantomError::Parse {
                source_name: source_name.to_string(),
                message,
            }
        })?;
        spec.validate(source_name)?;
        Ok(spec)
    }

    /// Checks every value; the error names the field.
    pub fn validate(&self, source_name: &str) -> Result<(), PhantomError> {
        let err = |field: &str, reason: String| PhantomError::Field {
            source_name: source_name.to_string(),
            field: field.to_string(),
            reason,
        };
        let range = |field: &str, x: f64, lo: f64, hi: f64| {
            if x.is_finite() && (lo..=hi).contains(&x) {
                Ok(())
            } else {
                Err(err(field, format!("{x} is outside [{lo}, {hi}]")))
            }
        };
        let name_ok = !self.name.is_empty()
            && self
                .name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
        if !name_ok {
            return Err(err(
                "name",
                format!("'{}' must be non-empty [A-Za-z0-9._-]", self.name),
            ));
        }
        range("bmi", self.bmi, 15.0, 60.0)?;
        range("spine_length_m", self.spine_length_m, 0.25, 0.60)?;
        for (i, &x) in self.origin_m.iter().enumerate() {
            range(&format!("origin_m[{i}]"), x, -2.0, 2.0)?;
        }
        let unit = |field: &str, v: [f64; 3]| {
            let v = Vector3::from(v);
            let n = v.norm();
            if v.iter().all(|x| x.is_finite()) && n > 1e-9 {
                Ok(v / n)
            } else {
                Err(err(field, format!("{v:?} is not a finite non-zero vector")))
            }
        };
        let up = unit("up", self.up)?;
        let out = unit("out", self.out)?;
        let cos = up.dot(&out);
        if cos.abs() > 1e-3 {
            return Err(err(
                "up",
                format!(
                    "not orthogonal to out (angle {:.2}°, must be 90° within 0.06°)",
                    cos.clamp(-1.0, 1.0).acos().to_degrees()
                ),
            ));
        }
        if let Some(d) = self.tissue_depth_m {
            range("tissue_depth_m", d, 0.004, 0.08)?;
        }
        if let Some(k) = self.tissue_stiffness_n_per_mm {
            range("tissue_stiffness_n_per_mm", k, 0.2, 50.0)?;
        }
        if self.curve.len() > 3 {
            return Err(err(
                "curve",
                format!("{} curves given, at most 3", self.curve.len()),
            ));
        }
        let mut apices: Vec<(usize, Level, Side)> = Vec::new();
        for (i, c) in self.curve.iter().enumerate() {
            let f = |name: &str| format!("curve[{i}].{name}");
            let Some(apex) = Level::from_label(&c.apex) else {
                return Err(err(
                    &f("apex"),
                    format!("unknown vertebra label '{}' (T1..T12, L1..L5)", c.apex),
                ));
            };
            let (lo, hi) = c.kind.apex_range();
            if apex < lo || apex > hi {
                return Err(err(
                    &f("apex"),
                    format!(
                        "{} is not a {} apex ({}..{})",
                        apex.label(),
                        c.kind.name(),
                        lo.label(),
                        hi.label()
                    ),
                ));
            }
            if !(c.cobb_deg.is_finite() && c.cobb_deg > 0.0 && c.cobb_deg <= 90.0) {
                return Err(err(
                    &f("cobb_deg"),
                    format!("{} must be in (0, 90] degrees", c.cobb_deg),
                ));
            }
            if let Some(h) = c.rib_hump_m {
                range(&f("rib_hump_m"), h, 0.0, 0.05)?;
            }
            apices.push((i, apex, c.side));
        }
        apices.sort_by_key(|a| a.1);
        for w in apices.windows(2) {
            let (i, a, sa) = w[0];
            let (j, b, sb) = w[1];
            if b.index() - a.index() < 4 {
                return Err(err(
                    &format!("curve[{j}].apex"),
                    format!(
                        "{} is within 4 levels of curve[{i}]'s apex {}",
                        b.label(),
                        a.label()
                    ),
                ));
            }
            if sa == sb {
                return Err(err(
                    &format!("curve[{j}].side"),
                    format!(
                        "adjacent curves (apices {} and {}) must bend to opposite sides",
                        a.label(),
                        b.label()
                    ),
                ));
            }
        }
        Ok(())
    }

    pub fn tissue_depth(&self) -> f64 {
        self.tissue_depth_m
            .unwrap_or_else(|| default_tissue_depth_m(self.bmi))
    }

    pub fn stiffness_n_per_mm(&self) -> f64 {
        self.tissue_stiffness_n_per_mm
            .unwrap_or_else(|| default_stiffness_n_per_mm(self.bmi))
    }
}
