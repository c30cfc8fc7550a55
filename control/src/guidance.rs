//! Guidance: the desired values of the scan (METHOD.md, "Guidance").
//!
//! - Lateral (probe `x`): the detector's offset of the spinous process from the image's centre line,
//!   low-pass filtered and gated by its confidence, drives the probe sideways so the process stays
//!   centred. The detections also build a model of the line ahead: each run of confident detections
//!   (one spinous process) gives one point of the line (its mean height and lateral position across
//!   the back), and the curve through the last three points gives the line's slope, fed forward as
//!   lateral speed (slope × sweep speed), and — through an intervertebral gap, where nothing is
//!   seen — the line's expected position, which the probe is steered to. Until three processes
//!   have been seen, the lateral speed's trend is learnt by an integral of the offset instead.
//! - Along the spine (probe `y`): constant speed.
//! - Orientation: normal to the back, estimated from what the probe senses, never from the phantom:
//!   about probe `y` (the image plane leaning sideways) the contact moment is nulled by an orientation
//!   admittance (a face pressed flat feels no moment); about probe `x` (pitch along the sweep) the
//!   probe's `y` axis is turned toward the tangent of the path it has actually travelled under force
//!   control, which follows the back.
//! - Force: a setpoint from the body mass index ([`ForcePolicy`]) or given, inside
//!   [`FORCE_SETPOINT_N`].

use crate::bounds::OutOfRange;
use nalgebra::{Matrix3, Vector3};

/// The lowest and highest contact-force setpoint a scan may run at, N: every BMI policy's table and
/// any operator override are held to this range (the server's configuration, the API, the command
/// line and the service check against it).
pub const FORCE_SETPOINT_N: (f64, f64) = (3.0, 20.0);

/// The slowest and fastest sweep up the spine, m/s. 10 mm/s is the fastest the guidance follows
/// the line with frames at 10 fps (1 mm between frames, two reconstruction voxels) and the paper's
/// 3 mm/s well inside; the service once allowed 20 mm/s but the guidance it built refused anything
/// over 10, so 10 mm/s was already the limit a scan could run at.
pub const SWEEP_SPEED_M_PER_S: (f64, f64) = (1e-4, 0.010);

/// Whether a sweep speed is one a scan may run at (finite, inside [`SWEEP_SPEED_M_PER_S`]).
pub fn sweep_speed_ok(speed_m_per_s: f64) -> bool {
    let (lo, hi) = SWEEP_SPEED_M_PER_S;
    speed_m_per_s.is_finite() && (lo..=hi).contains(&speed_m_per_s)
}

/// Whether a force setpoint is one a scan may run at (finite, inside [`FORCE_SETPOINT_N`]).
pub fn force_setpoint_ok(force_n: f64) -> bool {
    let (lo, hi) = FORCE_SETPOINT_N;
    force_n.is_finite() && (lo..=hi).contains(&force_n)
}

/// BMI → contact-force setpoint (the `[server.force_policy]` table of a configuration file):
/// `force_n[i]` applies below `bmi_below[i]`, the last entry of `force_n` at and above the last
/// threshold. The result is clamped to `[min_n, max_n]`, itself inside [`FORCE_SETPOINT_N`]. The
/// default: < 18.5 → 7 N, 18.5–25 → 10 N, 25–30 → 12 N, ≥ 30 → 15 N (the paper saw clearer images
/// at higher force; 7 N and 15 N on its phantom, 10 N on a volunteer).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ForcePolicy {
    pub bmi_below: Vec<f64>,
    pub force_n: Vec<f64>,
    pub min_n: f64,
    pub max_n: f64,
}

impl Default for ForcePolicy {
    fn default() -> Self {
        Self {
            bmi_below: vec![18.5, 25.0, 30.0],
            force_n: vec![7.0, 10.0, 12.0, 15.0],
            min_n: FORCE_SETPOINT_N.0,
            max_n: FORCE_SETPOINT_N.1,
        }
    }
}

/// Why a [`ForcePolicy`] is not usable: the field (`force_policy.…`) and the reason.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct PolicyError {
    pub field: &'static str,
    pub reason: String,
}

impl ForcePolicy {
    /// The setpoint for a BMI, clamped.
    pub fn force_for_bmi(&self, bmi: f64) -> f64 {
        let i = self.bmi_below.iter().take_while(|&&t| bmi >= t).count();
        let f = self.force_n.get(i).copied().unwrap_or(self.max_n);
        self.clamp(f)
    }

    pub fn clamp(&self, force_n: f64) -> f64 {
        force_n.clamp(self.min_n, self.max_n)
    }

    pub fn validate(&self) -> Result<(), PolicyError> {
        let invalid = |field, reason: &str| {
            Err(PolicyError {
                field,
                reason: reason.to_string(),
            })
        };
        let (lo, hi) = FORCE_SETPOINT_N;
        if !(self.min_n >= lo && self.max_n <= hi && self.min_n <= self.max_n) {
            return Err(PolicyError {
                field: "force_policy.min_n",
                reason: format!("min_n ≤ max_n inside [{lo}, {hi}] N"),
            });
        }
        if self.force_n.len() != self.bmi_below.len() + 1 {
            return invalid(
                "force_policy.force_n",
                "needs one more entry than bmi_below",
            );
        }
        if !self.bmi_below.windows(2).all(|w| w[0] < w[1])
            || !self.bmi_below.iter().all(|b| b.is_finite())
        {
            return invalid(
                "force_policy.bmi_below",
                "thresholds must be finite and increasing",
            );
        }
        if !self.force_n.iter().all(|f| f.is_finite()) {
            return invalid("force_policy.force_n", "forces must be finite");
        }
        Ok(())
    }
}

/// Guidance parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GuidanceConfig {
    /// Speed up the spine, m/s (the paper: 3 mm/s; at most 10 mm/s).
    pub speed_m_per_s: f64,
    /// Lateral velocity per metre of filtered offset, 1/s.
    pub lateral_gain_per_s: f64,
    /// Integral gain of the lateral loop, 1/s²: the trend it learns is the lateral speed the line
    /// needs (the spine's slope times the sweep speed), kept through gaps.
    pub lateral_integral_gain_per_s2: f64,
    /// Largest lateral speed, m/s.
    pub lateral_max_speed_m_per_s: f64,
    /// Weight of a new detection in the offset filter, (0, 1].
    pub offset_filter_alpha: f64,
    /// Detections below this confidence are ignored (the lateral motion holds).
    pub confidence_threshold: f64,
    /// Orientation admittance about probe `y`: rad/s per N·m of contact moment.
    pub moment_gain_rad_per_s_per_nm: f64,
    /// Pitch correction toward the travelled path's tangent, 1/s.
    pub path_gain_per_s: f64,
    /// Length of travelled path the tangent is taken over, m.
    pub path_window_m: f64,
    /// Largest orientation rate guidance may command, rad/s.
    pub max_rate_rad_per_s: f64,
}

impl Default for GuidanceConfig {
    fn default() -> Self {
        Self {
            speed_m_per_s: 0.003,
            lateral_gain_per_s: 2.5,
            lateral_integral_gain_per_s2: 0.3,
            lateral_max_speed_m_per_s: 0.006,
            offset_filter_alpha: 1.0,
            confidence_threshold: 0.5,
            moment_gain_rad_per_s_per_nm: 1.5,
            path_gain_per_s: 0.5,
            path_window_m: 0.015,
            max_rate_rad_per_s: 0.1,
        }
    }
}

impl GuidanceConfig {
    /// Checks every value; the error names the field.
    pub fn validate(&self) -> Result<(), OutOfRange> {
        let check = |name: &'static str, v: f64, lo: f64, hi: f64| {
            OutOfRange::check("guidance", name, v, lo, hi)
        };
        let (lo, hi) = SWEEP_SPEED_M_PER_S;
        check("speed_m_per_s", self.speed_m_per_s, lo, hi)?;
        check("lateral_gain_per_s", self.lateral_gain_per_s, 0.0, 20.0)?;
        check(
            "lateral_integral_gain_per_s2",
            self.lateral_integral_gain_per_s2,
            0.0,
            20.0,
        )?;
        check(
            "lateral_max_speed_m_per_s",
            self.lateral_max_speed_m_per_s,
            0.0,
            0.02,
        )?;
        check("offset_filter_alpha", self.offset_filter_alpha, 1e-3, 1.0)?;
        check("confidence_threshold", self.confidence_threshold, 0.0, 1.0)?;
        check(
            "moment_gain_rad_per_s_per_nm",
            self.moment_gain_rad_per_s_per_nm,
            0.0,
            100.0,
        )?;
        check("path_gain_per_s", self.path_gain_per_s, 0.0, 10.0)?;
        check("path_window_m", self.path_window_m, 0.002, 0.1)?;
        check("max_rate_rad_per_s", self.max_rate_rad_per_s, 0.0, 1.0)
    }
}

const PATH_SAMPLES: usize = 64;

/// Spinous-process points kept (the model uses the last three).
const LINE_POINTS: usize = 8;
/// Confident detections a run needs to count as a process.
const MIN_RUN: u32 = 3;
/// The model extrapolates at most this far beyond its newest point, m (about one vertebra and a
/// half); further on, the probe keeps the last slope.
const MAX_EXTRAPOLATION_M: f64 = 0.035;
/// The three points must span at least this much height, m.
const MIN_SPAN_M: f64 = 0.012;

/// The spinous-process line ahead, from what the detector saw: one point per process.
#[derive(Debug, Clone)]
struct LineModel {
    /// Height along the sweep and lateral position across the back (m) of each process seen.
    points: [(f64, f64); LINE_POINTS],
    len: usize,
    head: usize,
    /// The open run: sums of heights and positions and how many detections.
    run_s: f64,
    run_c: f64,
    run_n: u32,
}

impl LineModel {
    fn new() -> Self {
        Self {
            points: [(0.0, 0.0); LINE_POINTS],
            len: 0,
            head: 0,
            run_s: 0.0,
            run_c: 0.0,
            run_n: 0,
        }
    }

    fn detection(&mut self, s: f64, c: f64) {
        self.run_s += s;
        self.run_c += c;
        self.run_n += 1;
    }

    /// No process in the image: the open run, if long enough, becomes a point.
    fn gap(&mut self) {
        if self.run_n >= MIN_RUN {
            let n = f64::from(self.run_n);
            self.points[self.head] = (self.run_s / n, self.run_c / n);
            self.head = (self.head + 1) % LINE_POINTS;
            self.len = (self.len + 1).min(LINE_POINTS);
        }
        self.run_s = 0.0;
        self.run_c = 0.0;
        self.run_n = 0;
    }

    /// The line's lateral position and slope at height `s`: the parabola through the last three
    /// points (the open run counting as the newest while it lasts), or `None` without them.
    fn at(&self, s: f64) -> Option<(f64, f64)> {
        let mut p = [(0.0, 0.0); 3];
        let mut k = 3;
        if self.run_n >= MIN_RUN {
            let n = f64::from(self.run_n);
            k -= 1;
            p[k] = (self.run_s / n, self.run_c / n);
        }
        let mut i = 0;
        while k > 0 && i < self.len {
            k -= 1;
            p[k] = self.points[(self.head + LINE_POINTS - 1 - i) % LINE_POINTS];
            i += 1;
        }
        if k > 0 || p[2].0 - p[0].0 < MIN_SPAN_M || p[1].0 <= p[0].0 || p[2].0 <= p[1].0 {
            return None;
        }
        // Beyond the reach of the extrapolation the parabola's ends run away: hold the slope there.
        let sq = s.min(p[2].0 + MAX_EXTRAPOLATION_M);
        let [(s0, c0), (s1, c1), (s2, c2)] = p;
        // Newton's divided differences.
        let d01 = (c1 - c0) / (s1 - s0);
        let d12 = (c2 - c1) / (s2 - s1);
        let d012 = (d12 - d01) / (s2 - s0);
        let c = c0 + d01 * (sq - s0) + d012 * (sq - s0) * (sq - s1);
        let slope = d01 + d012 * ((sq - s0) + (sq - s1));
        let c = c + slope * (s - sq);
        (c.is_finite() && slope.is_finite()).then_some((c, slope.clamp(-1.0, 1.0)))
    }
}

/// The guidance state: filtered offset, travelled path, and the desired pose it integrates.
#[derive(Debug, Clone)]
pub struct Guidance {
    cfg: GuidanceConfig,
    offset_m: f64,
    locked: bool,
    /// The lateral speed trend (integral of the offset), m/s.
    trend_m_per_s: f64,
    last_detection_t: Option<f64>,
    /// Whether the sweep is under way (the trend is learnt only then: at rest it means nothing).
    advancing: bool,
    /// The back's outward normal at the start (the probe's −z there); lateral errors are measured
    /// across it, in the coronal plane, so a probe tilted on the rib hump is still placed over the line.
    start_normal: Vector3<f64>,
    /// Directions across the back and up the sweep at the start, in that coronal plane.
    across: Vector3<f64>,
    along: Vector3<f64>,
    line: LineModel,
    /// Travelled probe positions, spaced by at least `path_window_m / PATH_SAMPLES`.
    path: [Vector3<f64>; PATH_SAMPLES],
    path_len: usize,
    path_head: usize,
    /// The desired probe position and rotation, and their rates this tick (world).
    pub position: Vector3<f64>,
    pub rotation: Matrix3<f64>,
    pub velocity: Vector3<f64>,
    pub angular_velocity: Vector3<f64>,
}

impl Guidance {
    pub fn new(cfg: GuidanceConfig, position: Vector3<f64>, rotation: Matrix3<f64>) -> Self {
        Self {
            cfg,
            offset_m: 0.0,
            locked: false,
            trend_m_per_s: 0.0,
            last_detection_t: None,
            advancing: false,
            start_normal: -rotation.column(2).into_owned(),
            across: rotation.column(0).into_owned(),
            along: rotation.column(1).into_owned(),
            line: LineModel::new(),
            path: [Vector3::zeros(); PATH_SAMPLES],
            path_len: 0,
            path_head: 0,
            position,
            rotation,
            velocity: Vector3::zeros(),
            angular_velocity: Vector3::zeros(),
        }
    }

    pub fn config(&self) -> &GuidanceConfig {
        &self.cfg
    }

    /// Feeds one detection made at time `t` on a frame taken at `probe_pose`: the spinous process's
    /// offset from the image centre (probe `x`, m), its depth below the face (m) and the confidence.
    /// The error fed to the lateral loop is the process's distance from the probe centre across the
    /// back (in the coronal plane of the start), from its 3D position in the image.
    pub fn on_detection(
        &mut self,
        t: f64,
        probe_pose: &nalgebra::Isometry3<f64>,
        offset_m: f64,
        depth_m: f64,
        confidence: f64,
    ) {
        if confidence.is_nan()
            || confidence < self.cfg.confidence_threshold
            || !offset_m.is_finite()
            || !depth_m.is_finite()
        {
            self.locked = false;
            self.line.gap();
            return;
        }
        let r = probe_pose.rotation.to_rotation_matrix().into_inner();
        let x = r.column(0).into_owned();
        let n = self.start_normal;
        let across = (x - n * n.dot(&x)).try_normalize(1e-9).unwrap_or(x);
        let rel = r * Vector3::new(offset_m, 0.0, depth_m);
        let error = rel.dot(&across);
        let tip = probe_pose.translation.vector + rel;
        self.line
            .detection(tip.dot(&self.along), tip.dot(&self.across));
        let a = self.cfg.offset_filter_alpha;
        self.offset_m = if self.locked {
            (1.0 - a) * self.offset_m + a * error
        } else {
            error
        };
        if let (true, true, Some(t0)) = (self.locked, self.advancing, self.last_detection_t) {
            let dt = (t - t0).clamp(0.0, 1.0);
            let lim = self.cfg.lateral_max_speed_m_per_s;
            self.trend_m_per_s = (self.trend_m_per_s
                + self.cfg.lateral_integral_gain_per_s2 * self.offset_m * dt)
                .clamp(-lim, lim);
        }
        self.last_detection_t = Some(t);
        self.locked = true;
    }

    /// Whether the last detection was confident.
    pub fn locked(&self) -> bool {
        self.locked
    }

    /// The filtered lateral offset, m.
    pub fn offset_m(&self) -> f64 {
        self.offset_m
    }

    /// Advances the desired pose by `dt`. `measured_position` is the probe's position (from the
    /// model at the measured joints), `contact_moment` the sensed moment on the probe about its
    /// origin, probe axes. `advance` false holds the position (before the sweep starts).
    pub fn step(
        &mut self,
        dt: f64,
        measured_position: &Vector3<f64>,
        contact_moment: &Vector3<f64>,
        advance: bool,
    ) {
        let c = self.cfg;
        self.advancing = advance;
        if !advance {
            self.trend_m_per_s = 0.0;
        }
        // The line ahead, once three processes have been seen: its slope is fed forward, and
        // through a gap the probe is steered to where the line is expected. Before that, the trend
        // is the integral's, kept through gaps.
        let model = if advance {
            self.line.at(measured_position.dot(&self.along))
        } else {
            None
        };
        let v_x = match (model, self.locked) {
            (Some((_, slope)), true) => {
                c.lateral_gain_per_s * self.offset_m + slope * c.speed_m_per_s
            }
            (Some((line_c, slope)), false) => {
                c.lateral_gain_per_s * (line_c - measured_position.dot(&self.across))
                    + slope * c.speed_m_per_s
            }
            (None, true) => c.lateral_gain_per_s * self.offset_m + self.trend_m_per_s,
            (None, false) => self.trend_m_per_s,
        }
        .clamp(-c.lateral_max_speed_m_per_s, c.lateral_max_speed_m_per_s);
        let v_y = if advance { c.speed_m_per_s } else { 0.0 };
        // Orientation: comply with the contact moment about y; pitch toward the travelled tangent.
        let w_y = (c.moment_gain_rad_per_s_per_nm * contact_moment.y)
            .clamp(-c.max_rate_rad_per_s, c.max_rate_rad_per_s);
        let w_x = if advance { self.pitch_rate() } else { 0.0 };
        let w_body = Vector3::new(w_x, w_y, 0.0);
        self.record_path(measured_position);
        let v_body = Vector3::new(v_x, v_y, 0.0);
        self.velocity = self.rotation * v_body;
        self.angular_velocity = self.rotation * w_body;
        self.position += self.velocity * dt;
        self.rotation *= crate::so3::exp(&(w_body * dt));
        // Keep R orthonormal over long scans.
        self.rotation = nalgebra::Rotation3::from_matrix(&self.rotation).into_inner();
    }

    fn record_path(&mut self, p: &Vector3<f64>) {
        let spacing = self.cfg.path_window_m / (PATH_SAMPLES as f64 - 1.0);
        if self.path_len > 0 {
            let last = self.path[(self.path_head + PATH_SAMPLES - 1) % PATH_SAMPLES];
            if (p - last).norm() < spacing {
                return;
            }
        }
        self.path[self.path_head] = *p;
        self.path_head = (self.path_head + 1) % PATH_SAMPLES;
        self.path_len = (self.path_len + 1).min(PATH_SAMPLES);
    }

    /// Rotation rate about probe `x` that turns the probe's `y` toward the tangent of the travelled
    /// path (its direction in the probe's y–z plane).
    fn pitch_rate(&self) -> f64 {
        if self.path_len < PATH_SAMPLES / 2 {
            return 0.0;
        }
        let newest = self.path[(self.path_head + PATH_SAMPLES - 1) % PATH_SAMPLES];
        let oldest = self.path[(self.path_head + PATH_SAMPLES - self.path_len) % PATH_SAMPLES];
        let d = self.rotation.transpose() * (newest - oldest);
        if d.y.abs() < 0.5 * self.cfg.path_window_m {
            return 0.0;
        }
        // The angle from probe y to the path in the y–z plane; a rotation about +x by θ turns y
        // toward +z.
        let angle = d.z.atan2(d.y);
        (self.cfg.path_gain_per_s * angle)
            .clamp(-self.cfg.max_rate_rad_per_s, self.cfg.max_rate_rad_per_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bmi_policy() {
        let p = ForcePolicy::default();
        assert_eq!(p.force_for_bmi(17.0), 7.0);
        assert_eq!(p.force_for_bmi(22.0), 10.0);
        assert_eq!(p.force_for_bmi(27.0), 12.0);
        assert_eq!(p.force_for_bmi(35.0), 15.0);
    }

    #[test]
    fn lateral_motion_centres_and_holds_through_gaps() {
        let mut g = Guidance::new(
            GuidanceConfig::default(),
            Vector3::zeros(),
            Matrix3::identity(),
        );
        let pose = nalgebra::Isometry3::identity();
        g.step(0.01, &Vector3::zeros(), &Vector3::zeros(), true);
        g.on_detection(0.0, &pose, 0.004, 0.02, 0.9);
        g.step(0.01, &Vector3::zeros(), &Vector3::zeros(), true);
        assert!(g.velocity.x > 0.0, "moves toward the process");
        g.on_detection(0.1, &pose, 0.004, 0.02, 0.9);
        let trend = g.trend_m_per_s;
        assert!(trend > 0.0, "learns a trend");
        g.on_detection(0.2, &pose, 0.0, 0.02, 0.1);
        g.step(0.01, &Vector3::zeros(), &Vector3::zeros(), true);
        assert_eq!(g.velocity.x, trend, "keeps the trend through a gap");
        assert!((g.velocity.y - 0.003).abs() < 1e-12);
    }

    #[test]
    fn the_line_seen_so_far_steers_through_a_gap() {
        // Processes every 24 mm up +y, on the line x = 0.05·y + 0.5·y² (bending to +x).
        let line = |y: f64| 0.05 * y + 0.5 * y * y;
        let mut g = Guidance::new(
            GuidanceConfig::default(),
            Vector3::zeros(),
            Matrix3::identity(),
        );
        let mut t = 0.0;
        for v in 0..4 {
            for k in 0..5 {
                // Five frames 2 mm apart over each process, the probe centred on the line.
                let y = v as f64 * 0.024 + k as f64 * 0.002;
                let pose = nalgebra::Isometry3::translation(line(y), y, 0.0);
                g.on_detection(t, &pose, 0.0, 0.02, 0.9);
                t += 0.1;
            }
            // The gap after it.
            g.on_detection(t, &nalgebra::Isometry3::identity(), 0.0, 0.0, 0.0);
            t += 0.1;
        }
        let (c, slope) = g.line.at(0.085).expect("three processes seen");
        assert!((c - line(0.085)).abs() < 2e-4, "{c} vs {}", line(0.085));
        assert!((slope - (0.05 + 0.085)).abs() < 0.01, "{slope}");
        // In the gap, 2 mm left of where the line is expected: steered right (toward +x) faster
        // than the slope alone would.
        let here = Vector3::new(line(0.085) - 0.002, 0.085, 0.0);
        g.step(0.004, &here, &Vector3::zeros(), true);
        assert!(g.velocity.x > slope * 0.003 + 0.004, "{} m/s", g.velocity.x);
    }

    #[test]
    fn the_contact_moment_turns_the_probe_with_it() {
        let mut g = Guidance::new(
            GuidanceConfig::default(),
            Vector3::zeros(),
            Matrix3::identity(),
        );
        g.step(
            0.01,
            &Vector3::zeros(),
            &Vector3::new(0.0, 0.02, 0.0),
            false,
        );
        assert!(g.angular_velocity.y > 0.0);
    }

    #[test]
    fn the_pitch_follows_the_travelled_path() {
        let mut g = Guidance::new(
            GuidanceConfig::default(),
            Vector3::zeros(),
            Matrix3::identity(),
        );
        // A path climbing +y while sinking 10 % into +z.
        for k in 0..400 {
            let s = k as f64 * 1e-4;
            g.step(
                0.001,
                &Vector3::new(0.0, s, 0.1 * s),
                &Vector3::zeros(),
                true,
            );
        }
        assert!(g.angular_velocity.x > 0.0, "{}", g.angular_velocity.x);
    }
}
