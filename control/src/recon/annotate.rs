//! The annotated coronal image: the measurement drawn over the projection.

use super::coronal::Coronal;
use super::curvature::Measurement;
use super::image::{write_png, ImageError, Rgb};
use std::path::Path;

impl Coronal {
    /// The annotated image: the measured line (red), the end vertebrae's tangents (green), each
    /// curve's angle, side and apex (yellow), the vertebra points (cyan), scaled ×2.
    pub fn write_annotated_png(&self, path: &Path, m: &Measurement) -> Result<(), ImageError> {
        let scale = 2usize;
        let (w, h, px) = self.display();
        let mut img = Rgb::from_grey(w, h, &px, scale);
        let sc = scale as f64;
        let to = |s: f64, r: f64| {
            let (x, y) = self.display_xy(s, r);
            (x * sc + sc / 2.0, y * sc + sc / 2.0)
        };
        for win in m.line.windows(2) {
            let (a, b) = (to(win[0].0, win[0].1), to(win[1].0, win[1].1));
            img.line(a.0, a.1, b.0, b.1, 3, [230, 40, 40]);
        }
        for v in &m.vertebrae {
            let (x, y) = to(v.s_m, v.lateral_m);
            img.line(x - 4.0, y, x + 4.0, y, 1, [40, 220, 230]);
            img.text(
                x as i64 + 8,
                y as i64 - 5,
                v.level.label(),
                2,
                [40, 220, 230],
            );
        }
        let half_len = 0.045;
        for c in &m.curves {
            for &(s, r, tilt) in &[c.lower, c.upper] {
                // The line's tangent there: direction (ds, dr) = (cos φ, sin φ).
                let (sn, cs) = tilt.to_radians().sin_cos();
                let a = to(s - half_len * cs, r - half_len * sn);
                let b = to(s + half_len * cs, r + half_len * sn);
                img.line(a.0, a.1, b.0, b.1, 3, [40, 200, 40]);
            }
            let (x, y) = to(c.apex_s_m, c.apex_lateral_m);
            let label = format!(
                "{:.1} DEG {} {}",
                c.angle_deg,
                if c.side == crate::phantom::Side::Right {
                    "R"
                } else {
                    "L"
                },
                c.apex.label()
            );
            let tx = if x > img.width as f64 / 2.0 {
                x as i64 - 4 * 3 * label.len() as i64 - 20
            } else {
                x as i64 + 20
            };
            img.text(tx.max(2), y as i64 - 7, &label, 3, [250, 220, 40]);
        }
        if m.curves.is_empty() {
            img.text(10, 10, "NO CURVE", 3, [250, 220, 40]);
        }
        write_png(path, img.width, img.height, 3, &img.data)
    }
}
