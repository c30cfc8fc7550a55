//! Reconstruction of synthetic frames with known content: a bright line lands where it belongs.
use control::recon::{Compounding, Grid, ProbeCalibration, ReconConfig, Reconstructor};
use control::ultrasound::ProbeGeometry;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// A world line `P(y) = (0.3 + 0.05 y, y, 0.2 − 0.02 y)`.
fn line(y: f64) -> Vector3<f64> {
    Vector3::new(0.3 + 0.05 * y, y, 0.2 - 0.02 * y)
}

#[test]
fn a_bright_line_lands_within_one_voxel() {
    let geo = ProbeGeometry {
        width_px: 160,
        height_px: 120,
        aperture_m: 0.04,
        depth_m: 0.03,
    };
    let calib = ProbeCalibration::from_geometry(&geo);
    // Probe frames every 0.3 mm along y, tilted 4° about x and 3° about z; the probe's origin
    // 15 mm above the line, so the line is seen at mid depth.
    let rot = UnitQuaternion::from_euler_angles(0.07, 0.0, 0.05);
    let (w, h) = (geo.width_px, geo.height_px);
    let mut poses = Vec::new();
    let mut stack = Vec::new();
    for f in 0..200 {
        let y0 = 0.0003 * f as f64;
        let origin = line(y0) - rot * Vector3::new(0.002, 0.0, 0.015);
        let pose = Isometry3::from_parts(Translation3::from(origin), rot);
        // Where the line crosses this image plane (probe y = 0): solve along the line.
        let inv = pose.inverse();
        let (mut a, mut b) = (y0 - 0.01, y0 + 0.01);
        for _ in 0..60 {
            let m = 0.5 * (a + b);
            let ya = (inv * nalgebra::Point3::from(line(a))).y;
            let ym = (inv * nalgebra::Point3::from(line(m))).y;
            if ya.signum() == ym.signum() {
                a = m;
            } else {
                b = m;
            }
        }
        let p = inv * nalgebra::Point3::from(line(0.5 * (a + b)));
        let (u, v) = geo.probe_to_pixel(&p.coords);
        let mut px = vec![20u8; w * h];
        let (ui, vi) = (u.floor() as i64, v.floor() as i64);
        for dv in -1..=1 {
            for du in -1..=1 {
                let (x, y) = (ui + du, vi + dv);
                if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                    px[y as usize * w + x as usize] = 250;
                }
            }
        }
        poses.push(pose);
        stack.push(px);
    }
    let cfg = ReconConfig {
        compounding: Compounding::Max,
        ..ReconConfig::default()
    };
    let grid = Grid::enclosing(&poses, &calib, (w, h), cfg.voxel_m, 0.001).expect("grid");
    let mut rec = Reconstructor::new(grid, cfg, calib, (w, h)).expect("reconstructor");
    for (pose, px) in poses.iter().zip(&stack) {
        rec.add_frame(pose, px).expect("frame");
    }
    assert_eq!(rec.frames(), 200);
    let vol = rec.finish();
    let g = vol.grid;
    let [nx, ny, nz] = g.dims;
    let mut checked = 0;
    for j in 10..ny - 10 {
        // The centroid of the slice's bright voxels.
        let (mut n, mut si, mut sk) = (0.0, 0.0, 0.0);
        for k in 0..nz {
            for i in 0..nx {
                if vol.get(i, j, k).is_some_and(|v| v >= 200) {
                    n += 1.0;
                    si += i as f64;
                    sk += k as f64;
                }
            }
        }
        if n == 0.0 {
            continue;
        }
        let best = (n, si / n, sk / n);
        // Where the line crosses this slice's plane, in voxel coordinates.
        let (mut a, mut b) = (-0.05, 0.15);
        for _ in 0..60 {
            let m = 0.5 * (a + b);
            if g.to_voxel(&line(m)).y < j as f64 {
                a = m;
            } else {
                b = m;
            }
        }
        let want = g.to_voxel(&line(0.5 * (a + b)));
        assert!(
            (best.1 - want.x).abs() <= 1.0 && (best.2 - want.z).abs() <= 1.0,
            "slice {j}: bright voxels at ({:.2}, {:.2}) but the line is at ({:.2}, {:.2})",
            best.1,
            best.2,
            want.x,
            want.z
        );
        checked += 1;
    }
    assert!(checked > 80, "only {checked} slices held the line");
}

#[test]
fn frames_of_the_wrong_size_are_refused() {
    let calib = ProbeCalibration::default();
    let pose = Isometry3::identity();
    let grid = Grid::enclosing(&[pose], &calib, (640, 480), 0.0005, 0.001).expect("grid");
    let mut rec =
        Reconstructor::new(grid, ReconConfig::default(), calib, (640, 480)).expect("recon");
    assert!(rec.add_frame(&pose, &[0u8; 100]).is_err());
}

#[test]
fn holes_between_sparse_frames_are_filled() {
    // Frames 1 mm apart on a 0.5 mm grid leave every other slice empty; hole filling fills them.
    let geo = ProbeGeometry {
        width_px: 80,
        height_px: 60,
        aperture_m: 0.02,
        depth_m: 0.015,
    };
    let calib = ProbeCalibration::from_geometry(&geo);
    let poses: Vec<_> = (0..20)
        .map(|f| Isometry3::translation(0.0, 0.001 * f as f64, 0.0))
        .collect();
    let px = vec![100u8; 80 * 60];
    for fill in [false, true] {
        let cfg = ReconConfig {
            hole_fill: fill,
            ..ReconConfig::default()
        };
        let grid = Grid::enclosing(&poses, &calib, (80, 60), cfg.voxel_m, 0.0).expect("grid");
        let mut rec = Reconstructor::new(grid, cfg, calib, (80, 60)).expect("recon");
        for p in &poses {
            rec.add_frame(p, &px).expect("frame");
        }
        let vol = rec.finish();
        let [nx, ny, nz] = vol.grid.dims;
        let (i, k) = (nx / 2, nz / 2);
        let empty = (1..ny - 1).filter(|&j| vol.get(i, j, k).is_none()).count();
        if fill {
            assert_eq!(empty, 0, "holes left after filling");
            assert_eq!(vol.get(i, ny / 2, k), Some(100));
        } else {
            assert!(
                empty >= ny / 3,
                "expected gaps without filling, {empty} of {ny}"
            );
        }
    }
}
