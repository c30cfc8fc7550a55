//! The speckle table: Rayleigh speckle precomputed once per renderer, looked up per pixel.

use super::ProbeGeometry;
use crate::rng::Rng;

pub(super) const TABLE_BITS: usize = 10;
pub(super) const TABLE: usize = 1 << TABLE_BITS;
pub(super) const TABLE_MASK: usize = TABLE - 1;
/// Speckle table quantisation: `q = (dB + 40) · 4`.
pub(super) const Q_PER_DB: f64 = 4.0;
pub(super) const Q_OFFSET_DB: f64 = 40.0;

/// Rayleigh speckle: the magnitude of complex Gaussian noise low-pass filtered (Gaussian kernels of
/// σ = 0.15 mm axially and 0.3 mm laterally, as pixels of the geometry), normalised to unit mean
/// power, as quantised dB.
pub(super) fn speckle_table(seed: u64, g: &ProbeGeometry) -> Vec<u8> {
    let mut rng = Rng::new(seed ^ 0x5EC1_E5EE_D000_0001);
    let n = TABLE * TABLE;
    let mut re: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    let mut im: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
    let sigma_u = (0.0003 / g.lateral_m_per_px()).max(0.5);
    let sigma_v = (0.00015 / g.axial_m_per_px()).max(0.5);
    let kernel = |sigma: f64| -> Vec<f32> {
        let r = (3.0 * sigma).ceil() as i64;
        (-r..=r)
            .map(|i| (-(i as f64).powi(2) / (2.0 * sigma * sigma)).exp() as f32)
            .collect()
    };
    let ku = kernel(sigma_u);
    let kv = kernel(sigma_v);
    let mut tmp = vec![0.0f32; n];
    for buf in [&mut re, &mut im] {
        // Along u (within a row), wrapping.
        let ru = (ku.len() / 2) as i64;
        for v in 0..TABLE {
            let row = &buf[v * TABLE..(v + 1) * TABLE];
            for u in 0..TABLE {
                let mut acc = 0.0;
                for (j, kk) in ku.iter().enumerate() {
                    let uu = (u as i64 + j as i64 - ru).rem_euclid(TABLE as i64) as usize;
                    acc += kk * row[uu];
                }
                tmp[v * TABLE + u] = acc;
            }
        }
        // Along v (down a column), wrapping.
        let rv = (kv.len() / 2) as i64;
        for v in 0..TABLE {
            for u in 0..TABLE {
                let mut acc = 0.0;
                for (j, kk) in kv.iter().enumerate() {
                    let vv = (v as i64 + j as i64 - rv).rem_euclid(TABLE as i64) as usize;
                    acc += kk * tmp[vv * TABLE + u];
                }
                buf[v * TABLE + u] = acc;
            }
        }
    }
    let power: f64 = re
        .iter()
        .zip(&im)
        .map(|(a, b)| (a * a + b * b) as f64)
        .sum::<f64>()
        / n as f64;
    re.iter()
        .zip(&im)
        .map(|(a, b)| {
            let p = (a * a + b * b) as f64 / power;
            let db = 10.0 * p.max(1e-12).log10();
            ((db + Q_OFFSET_DB) * Q_PER_DB).round().clamp(0.0, 255.0) as u8
        })
        .collect()
}
