//! SVG figures of a learned profile, like the paper's: per quantity, the aligned demonstrations,
//! the GMM's 2σ ellipses in each `(d, ξ_j)` plane and the GMR mean with its ±2σ band; and the
//! stiffness along the back (the diagonal of `K_u^P` and `K_R^P` against the distance travelled by
//! the GMR mean position).

use super::{Channel, Learned};
use nalgebra::{Matrix2, SymmetricEigen};
use std::fmt::Write as _;

const W: f64 = 760.0;
const PANEL_H: f64 = 190.0;
const LEFT: f64 = 80.0;
const RIGHT: f64 = 40.0;
const TOP: f64 = 40.0;
const GAP: f64 = 45.0;
const COLOURS: [&str; 3] = ["#1f77b4", "#d62728", "#2ca02c"];

struct Panel {
    top: f64,
    x: (f64, f64),
    y: (f64, f64),
}

impl Panel {
    fn new(top: f64, x: (f64, f64), y: (f64, f64)) -> Self {
        let pad = 0.05 * (y.1 - y.0).max(1e-12);
        let y = if y.1 - y.0 > 0.0 {
            (y.0 - pad, y.1 + pad)
        } else {
            (y.0 - 1.0, y.1 + 1.0)
        };
        let x = if x.1 > x.0 { x } else { (x.0, x.0 + 1.0) };
        Self { top, x, y }
    }

    fn px(&self, x: f64) -> f64 {
        LEFT + (x - self.x.0) / (self.x.1 - self.x.0) * (W - LEFT - RIGHT)
    }

    fn py(&self, y: f64) -> f64 {
        self.top + PANEL_H - (y - self.y.0) / (self.y.1 - self.y.0) * PANEL_H
    }

    fn points(&self, pts: impl Iterator<Item = (f64, f64)>) -> String {
        let mut s = String::new();
        for (x, y) in pts {
            let _ = write!(s, "{:.2},{:.2} ", self.px(x), self.py(y));
        }
        s
    }

    fn frame(&self, s: &mut String, label: &str, xlabel: &str) {
        let _ = writeln!(
            s,
            r##"<rect x="{LEFT}" y="{:.1}" width="{:.1}" height="{PANEL_H}" fill="none" stroke="#444"/>"##,
            self.top,
            W - LEFT - RIGHT
        );
        for i in 0..=4 {
            let fx = self.x.0 + (self.x.1 - self.x.0) * i as f64 / 4.0;
            let fy = self.y.0 + (self.y.1 - self.y.0) * i as f64 / 4.0;
            let _ = writeln!(
                s,
                r##"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"##,
                self.px(fx),
                self.top + PANEL_H + 14.0,
                fmt_tick(fx)
            );
            let _ = writeln!(
                s,
                r##"<text x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"##,
                LEFT - 4.0,
                self.py(fy) + 4.0,
                fmt_tick(fy)
            );
        }
        let _ = writeln!(
            s,
            r##"<text x="{LEFT}" y="{:.1}">{label}</text><text x="{:.1}" y="{:.1}" text-anchor="end">{xlabel}</text>"##,
            self.top - 6.0,
            W - RIGHT,
            self.top + PANEL_H + 28.0
        );
    }
}

fn fmt_tick(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-2..1e4).contains(&a) {
        format!("{v:.2e}")
    } else {
        format!("{v:.3}")
    }
}

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    vals.filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        })
}

fn header(h: f64, title: &str) -> String {
    format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{h:.0}\" \
         font-family=\"sans-serif\" font-size=\"11\">\n<rect width=\"100%\" height=\"100%\" \
         fill=\"white\"/>\n<text x=\"{LEFT}\" y=\"18\" font-size=\"14\">{title}</text>\n"
    )
}

/// The figure of one quantity: three panels, one per component of `ξ`.
pub fn channel_svg(l: &Learned, c: Channel) -> String {
    let p = &l.prepared;
    let gmm = l.gmms.get(c);
    let gmr = match c {
        Channel::Position => &l.schedule.position,
        Channel::Velocity => &l.schedule.velocity,
        Channel::Orientation => &l.schedule.orientation,
        Channel::AngularVelocity => &l.schedule.angular_velocity,
    };
    let xr = p.d_range();
    let grid = super::schedule::grid(xr, 200);
    let reg: Vec<_> = grid.iter().map(|&d| gmr.at(d)).collect();
    let h = TOP + 3.0 * (PANEL_H + GAP);
    let title = match c {
        Channel::Orientation => format!(
            "{}: ωθ = Log(R R_refᵀ) ({}), demonstrations, GMM (2σ), GMR mean ± 2σ",
            c.name(),
            c.unit()
        ),
        _ => format!(
            "{} ({}): demonstrations, GMM (2σ), GMR mean ± 2σ",
            c.name(),
            c.unit()
        ),
    };
    let mut s = header(h, &title);
    for j in 0..3 {
        let sd = |k: usize| reg[k].cov[(j, j)].max(0.0).sqrt();
        let yr = range(
            p.aligned
                .iter()
                .flat_map(|f| f.channel(c).iter().map(move |x| x[j]))
                .chain(
                    (0..reg.len())
                        .flat_map(|k| [reg[k].mean[j] - 2.0 * sd(k), reg[k].mean[j] + 2.0 * sd(k)]),
                ),
        );
        let panel = Panel::new(TOP + j as f64 * (PANEL_H + GAP), xr, yr);
        let _ = writeln!(
            s,
            r##"<clipPath id="clip{j}"><rect x="{LEFT}" y="{:.1}" width="{:.1}" height="{PANEL_H}"/></clipPath><g clip-path="url(#clip{j})">"##,
            panel.top,
            W - LEFT - RIGHT
        );
        // Band.
        let upper = (0..reg.len()).map(|k| (grid[k], reg[k].mean[j] + 2.0 * sd(k)));
        let lower = (0..reg.len())
            .rev()
            .map(|k| (grid[k], reg[k].mean[j] - 2.0 * sd(k)));
        let _ = writeln!(
            s,
            r##"<polygon points="{}" fill="#ff7f0e" fill-opacity="0.25" stroke="none"/>"##,
            panel.points(upper.chain(lower))
        );
        // Demonstrations.
        for f in &p.aligned {
            let _ = writeln!(
                s,
                r##"<polyline points="{}" fill="none" stroke="#777" stroke-width="0.8"/>"##,
                panel.points(p.d.iter().zip(f.channel(c)).map(|(d, x)| (*d, x[j])))
            );
        }
        // Ellipses.
        for comp in &gmm.components {
            let m2 = Matrix2::new(
                comp.cov[(0, 0)],
                comp.cov[(0, j + 1)],
                comp.cov[(j + 1, 0)],
                comp.cov[(j + 1, j + 1)],
            );
            let e = SymmetricEigen::new(m2);
            let pts = (0..=48).map(|i| {
                let a = i as f64 / 48.0 * std::f64::consts::TAU;
                let u = e.eigenvectors.column(0)
                    * (2.0 * e.eigenvalues[0].max(0.0).sqrt() * a.cos())
                    + e.eigenvectors.column(1) * (2.0 * e.eigenvalues[1].max(0.0).sqrt() * a.sin());
                (comp.mean[0] + u[0], comp.mean[j + 1] + u[1])
            });
            let _ = writeln!(
                s,
                r##"<polygon points="{}" fill="#2ca02c" fill-opacity="0.15" stroke="#2ca02c"/>"##,
                panel.points(pts)
            );
        }
        // Mean.
        let _ = writeln!(
            s,
            r##"<polyline points="{}" fill="none" stroke="#d62728" stroke-width="2"/></g>"##,
            panel.points((0..reg.len()).map(|k| (grid[k], reg[k].mean[j])))
        );
        let axis = ["x", "y", "z"][j];
        panel.frame(
            &mut s,
            &format!("{} {axis} ({})", c.name(), c.unit()),
            "d (s)",
        );
    }
    s.push_str("</svg>\n");
    s
}

/// Stiffness along the back: the diagonal of `K_u^P` and `K_R^P` (base frame) against the distance
/// travelled by the GMR mean position, mm.
pub fn stiffness_svg(l: &Learned) -> String {
    let sch = &l.schedule;
    let grid = super::schedule::grid(sch.d_range, 200);
    let mut dist = Vec::with_capacity(grid.len());
    let mut acc = 0.0;
    let mut last = sch.position.at(grid[0]).mean;
    for &d in &grid {
        let m = sch.position.at(d).mean;
        acc += (m - last).norm();
        last = m;
        dist.push(acc * 1e3);
    }
    let gains: Vec<_> = grid.iter().map(|&d| sch.gains_at(d)).collect();
    let h = TOP + 2.0 * (PANEL_H + GAP);
    let mut s = header(
        h,
        "stiffness along the back (diagonal, base frame x/y/z): low where demonstrations spread",
    );
    let xr = (0.0, dist.last().copied().unwrap_or(1.0));
    for (row, (name, get)) in [
        (
            "K_u^P (1/s²)",
            (|g: &crate::controller::TaskGains, j: usize| g.ku_p[(j, j)])
                as fn(&crate::controller::TaskGains, usize) -> f64,
        ),
        ("K_R^P (1/s²)", |g, j| g.kr_p[(j, j)]),
    ]
    .into_iter()
    .enumerate()
    {
        let yr = range(gains.iter().flat_map(|g| (0..3).map(move |j| get(g, j))));
        let panel = Panel::new(TOP + row as f64 * (PANEL_H + GAP), xr, yr);
        for (j, colour) in COLOURS.iter().enumerate() {
            let _ = writeln!(
                s,
                r##"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="1.8"/>"##,
                panel.points(dist.iter().zip(&gains).map(|(x, g)| (*x, get(g, j))))
            );
            let _ = writeln!(
                s,
                r##"<text x="{:.1}" y="{:.1}" fill="{colour}">{}</text>"##,
                W - RIGHT - 60.0 + 20.0 * j as f64,
                panel.top - 6.0,
                ["x", "y", "z"][j]
            );
        }
        panel.frame(&mut s, name, "distance along the back (mm)");
    }
    s.push_str("</svg>\n");
    s
}

/// One quantity's figure as data, for a client that draws it (the console): the aligned
/// demonstrations and the GMR mean with its standard deviation, per component of `ξ`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ChannelData {
    pub unit: &'static str,
    /// Times of the aligned demonstrations (the common time base), s; at most `points` of them.
    pub d: Vec<f64>,
    /// Per demonstration, per component (x, y, z), its values at `d`.
    pub demos: Vec<[Vec<f64>; 3]>,
    /// The GMR's grid, s, and its mean and standard deviation per component there.
    pub gmr_d: Vec<f64>,
    pub gmr_mean: [Vec<f64>; 3],
    pub gmr_sd: [Vec<f64>; 3],
}

/// The stiffness along the back as data: the diagonals of `K_u^P` and `K_R^P` (base frame,
/// 1/s²) against the distance travelled by the GMR mean position, mm.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StiffnessData {
    pub distance_mm: Vec<f64>,
    pub ku_p: [Vec<f64>; 3],
    pub kr_p: [Vec<f64>; 3],
}

/// What [`channel_svg`] and [`stiffness_svg`] draw, as data: the four quantities (keyed by
/// [`Channel::name`]) and the stiffness, each curve at most `points` long.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct PlotData {
    pub position: ChannelData,
    pub velocity: ChannelData,
    pub orientation: ChannelData,
    pub angular_velocity: ChannelData,
    pub stiffness: StiffnessData,
}

/// The figures' data of a learned profile.
pub fn plot_data(l: &Learned, points: usize) -> PlotData {
    let points = points.max(2);
    let p = &l.prepared;
    let n = p.d.len();
    let step = n.div_ceil(points).max(1);
    let picks: Vec<usize> = (0..n).step_by(step).collect();
    let channel = |c: Channel| {
        let gmr = match c {
            Channel::Position => &l.schedule.position,
            Channel::Velocity => &l.schedule.velocity,
            Channel::Orientation => &l.schedule.orientation,
            Channel::AngularVelocity => &l.schedule.angular_velocity,
        };
        let grid = super::schedule::grid(p.d_range(), points);
        let reg: Vec<_> = grid.iter().map(|&d| gmr.at(d)).collect();
        ChannelData {
            unit: c.unit(),
            d: picks.iter().map(|&i| p.d[i]).collect(),
            demos: p
                .aligned
                .iter()
                .map(|f| {
                    let x = f.channel(c);
                    std::array::from_fn(|j| picks.iter().map(|&i| x[i][j]).collect())
                })
                .collect(),
            gmr_mean: std::array::from_fn(|j| reg.iter().map(|r| r.mean[j]).collect()),
            gmr_sd: std::array::from_fn(|j| {
                reg.iter().map(|r| r.cov[(j, j)].max(0.0).sqrt()).collect()
            }),
            gmr_d: grid,
        }
    };
    let sch = &l.schedule;
    let grid = super::schedule::grid(sch.d_range, points);
    let mut distance_mm = Vec::with_capacity(grid.len());
    let mut acc = 0.0;
    let mut last = sch.position.at(grid[0]).mean;
    for &d in &grid {
        let m = sch.position.at(d).mean;
        acc += (m - last).norm();
        last = m;
        distance_mm.push(acc * 1e3);
    }
    let gains: Vec<_> = grid.iter().map(|&d| sch.gains_at(d)).collect();
    PlotData {
        position: channel(Channel::Position),
        velocity: channel(Channel::Velocity),
        orientation: channel(Channel::Orientation),
        angular_velocity: channel(Channel::AngularVelocity),
        stiffness: StiffnessData {
            distance_mm,
            ku_p: std::array::from_fn(|j| gains.iter().map(|g| g.ku_p[(j, j)]).collect()),
            kr_p: std::array::from_fn(|j| gains.iter().map(|g| g.kr_p[(j, j)]).collect()),
        },
    }
}
