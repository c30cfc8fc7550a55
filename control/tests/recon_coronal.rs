//! The coronal projection of a synthetic spine with a known curve gives that curve's angle.
//!
//! Frames every 0.3 mm along a straight 400 mm sweep, each showing the "spinous process" (a bright
//! echo with a shadow under it) at the lateral position of a known line `c(s)` (one raised cosine,
//! a right C curve) inside each vertebra's run, and nothing but speckle in the gaps between runs.
//! The reconstruction's coronal image must show the echoes where the line puts them, so that the
//! angle measured on the image's points, and the full measurement, match the line's own angle.
use control::detector::Detection;
use control::phantom::{measure_curve_angles, Level, Side};
use control::recon::curvature::{measure_points, VertebraPoint};
use control::recon::{self, Compounding, ProbeCalibration, ReconConfig};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

const W: usize = 160;
const H: usize = 120;
/// 0.5 mm pixels: an 80 mm × 60 mm image.
const PX_M: f64 = 0.0005;
const LENGTH_M: f64 = 0.40;
const SEGMENT_M: f64 = 0.025;
/// The raised cosine: amplitude, half-width and centre, m.
const AMP_M: f64 = 0.020;
const HALF_M: f64 = 0.15;
const CENTRE_M: f64 = 0.20;

/// The known line: lateral offset toward the patient's right at height `s`.
fn c(s: f64) -> f64 {
    let x = s - CENTRE_M;
    if x.abs() >= HALF_M {
        0.0
    } else {
        0.5 * AMP_M * (1.0 + (std::f64::consts::PI * x / HALF_M).cos())
    }
}

fn calibration() -> ProbeCalibration {
    // Probe frame: x across the image, y the sweep (the image plane is y = 0), z depth.
    ProbeCalibration {
        origin_m: [-(W as f64) * PX_M / 2.0, 0.0, 0.0],
        u_axis_m_per_px: [PX_M, 0.0, 0.0],
        v_axis_m_per_px: [0.0, 0.0, PX_M],
    }
}

/// Poses with their detections, the pixels (frame-major), and the vertebrae's tip heights.
type Scan = (Vec<(Isometry3<f64>, Detection)>, Vec<u8>, Vec<f64>);

/// The frames, their detections and pixels, and the vertebrae's tip heights.
fn scan(c: fn(f64) -> f64) -> Scan {
    let frames_n = (LENGTH_M / 0.0003) as usize;
    let mut frames = Vec::with_capacity(frames_n);
    let mut pixels = Vec::with_capacity(frames_n * W * H);
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let tips: Vec<f64> = (0..)
        .map(|n| 0.006 + SEGMENT_M * n as f64)
        .take_while(|&s| s < LENGTH_M - 0.006)
        .collect();
    for f in 0..frames_n {
        let s = 0.0003 * f as f64;
        let pose =
            Isometry3::from_parts(Translation3::new(0.0, s, 0.0), UnitQuaternion::identity());
        let mut px: Vec<u8> = (0..W * H).map(|_| 20 + (next() >> 59) as u8).collect();
        // In a vertebra's run (±6 mm of its tip) the process shows: shallowest at the tip.
        let tip = tips.iter().find(|&&t| (s - t).abs() <= 0.006);
        let detection = match tip {
            Some(&t) => {
                // The patient's right is the grid's −x: the echo sits at x = −c(s).
                let u = (-c(s) + W as f64 * PX_M / 2.0) / PX_M;
                let depth = 40.0 + 0.1 * ((s - t) * 1e3).powi(2);
                // Columns ui−2 ..= ui+2, centred on u (pixel k covers [k, k+1)).
                let (ui, vi) = ((u - 0.5).round() as usize, depth.floor() as usize);
                for v in vi..H {
                    for uu in ui.saturating_sub(2)..=(ui + 2).min(W - 1) {
                        px[v * W + uu] = if v < vi + 3 { 230 } else { 0 };
                    }
                }
                Detection {
                    offset_px: u - W as f64 / 2.0,
                    depth_px: depth,
                    confidence: 0.9,
                }
            }
            None => Detection {
                offset_px: 0.0,
                depth_px: 0.0,
                confidence: 0.05,
            },
        };
        frames.push((pose, detection));
        pixels.extend_from_slice(&px);
    }
    (frames, pixels, tips)
}

/// The line's own angle by the ground-truth definition (apex at the bump's centre, right).
fn true_angle() -> f64 {
    let line: Vec<(f64, f64)> = (0..=800)
        .map(|k| {
            let s = LENGTH_M * k as f64 / 800.0;
            (s, c(s))
        })
        .collect();
    let m = measure_curve_angles(&line, &[(CENTRE_M, Side::Right)]).expect("line");
    m[0].angle_deg
}

#[test]
fn the_coronal_image_of_a_known_curve_gives_its_angle() {
    let (frames, pixels, tips) = scan(c);
    let calib = calibration();
    let cfg = ReconConfig {
        compounding: Compounding::Mean,
        ..ReconConfig::default()
    };
    let r = recon::reconstruct(&frames, &pixels, (W, H), &calib, &cfg).expect("reconstruction");
    let truth = true_angle();
    assert!((truth - 23.6).abs() < 0.5, "truth {truth}");

    // The coronal image alone: per vertebra, the centroid of the bright echo over the rows of
    // its run, at the run's centre height.
    let img = &r.coronal;
    let grid = &r.volume.grid;
    let mut points = Vec::new();
    for (n, &t) in tips.iter().enumerate() {
        // Grid row of height s: the frames start at s = 0, the grid a margin below.
        let row = |s: f64| grid.to_voxel(&Vector3::new(0.0, s, 0.02)).y;
        let (ja, jb) = (
            row(t - 0.004).round() as usize,
            row(t + 0.004).round() as usize,
        );
        let (mut sw, mut swx) = (0.0, 0.0);
        for j in ja..=jb.min(img.ny - 1) {
            for i in 0..img.nx {
                let v = img.at(i, j) as f64;
                if v > 150.0 {
                    sw += v;
                    swx += v * i as f64;
                }
            }
        }
        assert!(
            sw > 0.0,
            "no echo on the coronal image at vertebra {n} (s = {t})"
        );
        let i_c = swx / sw;
        // Lateral toward the right is −x; within about a voxel (nearest-neighbour placement).
        let lateral = -(grid.to_world(&Vector3::new(i_c, 0.0, 0.0)).x);
        let err = lateral - c(t);
        assert!(
            err.abs() <= 0.0006,
            "vertebra {n}: image lateral {lateral} vs line {}",
            c(t)
        );
        points.push(VertebraPoint {
            level: Level::from_index(16 - n).unwrap_or(Level::T1),
            s_m: t,
            lateral_m: lateral,
            lateral_detected_m: lateral,
            lateral_image_m: Some(lateral),
            detections: 40,
        });
    }
    let from_image = measure_points(points, &cfg);
    assert_eq!(from_image.curves.len(), 1, "{:?}", from_image.curves);
    let ci = &from_image.curves[0];
    assert_eq!(ci.side, Side::Right);
    assert!(
        (ci.angle_deg - truth).abs() <= 1.0,
        "angle on the coronal image {} vs {truth}",
        ci.angle_deg
    );

    // The full measurement (detections and reconstruction).
    let m = &r.measurement;
    assert_eq!(m.vertebrae.len(), tips.len());
    assert_eq!(m.curves.len(), 1, "{:?}", m.curves);
    let cm = &m.curves[0];
    assert_eq!(cm.side, Side::Right);
    assert!(
        (cm.angle_deg - truth).abs() <= 1.0,
        "measured {} vs {truth}",
        cm.angle_deg
    );
    // The apex is the vertebra nearest the bump's centre.
    let apex_n = tips
        .iter()
        .enumerate()
        .min_by(|a, b| (a.1 - CENTRE_M).abs().total_cmp(&(b.1 - CENTRE_M).abs()))
        .map(|(n, _)| n)
        .unwrap_or(0);
    assert!(
        (cm.apex.index() as i64 - (16 - apex_n as i64)).abs() <= 1,
        "apex {} (vertebra {apex_n} from the bottom)",
        cm.apex
    );
}

#[test]
fn a_straight_line_gives_no_curve() {
    let (frames, pixels, tips) = scan(|_| 0.0);
    let r = recon::reconstruct(
        &frames,
        &pixels,
        (W, H),
        &calibration(),
        &ReconConfig::default(),
    )
    .expect("reconstruction");
    assert!(
        r.measurement.curves.is_empty(),
        "{:?}",
        r.measurement.curves
    );
    assert_eq!(r.measurement.vertebrae.len(), tips.len());
}

#[test]
fn compounding_a_whole_set_and_filling_holes_on_two_threads_equals_one_by_one_on_one() {
    let (frames, pixels, _) = scan(c);
    let calib = calibration();
    let poses: Vec<_> = frames.iter().map(|f| f.0).collect();
    for compounding in [Compounding::Mean, Compounding::Max] {
        let cfg = ReconConfig {
            compounding,
            ..ReconConfig::default()
        };
        let grid = recon::Grid::enclosing(&poses, &calib, (W, H), cfg.voxel_m, cfg.margin_m)
            .expect("grid");
        let mut one = recon::Reconstructor::new(grid, cfg, calib, (W, H))
            .expect("recon")
            .single_threaded();
        for (k, p) in poses.iter().enumerate() {
            one.add_frame(p, &pixels[k * W * H..(k + 1) * W * H])
                .expect("frame");
        }
        let mut set = recon::Reconstructor::new(grid, cfg, calib, (W, H)).expect("recon");
        set.add_frames(&poses, &pixels).expect("frames");
        assert_eq!(one.pixels_outside(), set.pixels_outside());
        assert_eq!(one.frames(), set.frames());
        let (a, b) = (one.finish(), set.finish());
        assert_eq!(a.holes_filled, b.holes_filled);
        assert!(a.data == b.data && a.filled == b.filled, "{compounding:?}");
    }
}
