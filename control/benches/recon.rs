//! Reconstruction speed on a full scan's worth of frames (1333 frames of 640 × 480, poses every
//! 0.3 mm along the right-thoracic-25 phantom's spinous-process line, 0.5 mm voxels):
//! - `add_frame`: compounding one frame (the incremental step, once per frame as it arrives);
//! - `finish`: hole filling and the volume after the last frame (the volume-ready latency of an
//!   incremental reconstruction is one `add_frame` plus this);
//! - `offline_full_scan`: grid, all frames, hole filling, coronal image and measurement.
use control::detector::Detection;
use control::phantom::{Phantom, ProbePlacement};
use control::recon::{self, Grid, ProbeCalibration, ReconConfig, Reconstructor};
use criterion::{criterion_group, criterion_main, BatchSize, Criterion};

const FRAMES: usize = 1333;

fn scan_like() -> (Vec<(nalgebra::Isometry3<f64>, Detection)>, Vec<u8>) {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/phantoms/right-thoracic-25.toml"
    );
    let phantom = Phantom::from_file(path).expect("phantom");
    let mut frames = Vec::with_capacity(FRAMES);
    for f in 0..FRAMES {
        let s = 0.0003 * f as f64;
        let pose = phantom.probe_pose(&ProbePlacement {
            s_m: s,
            lateral_m: 0.001 * (s * 40.0).sin(),
            press_m: 0.004,
            ..Default::default()
        });
        frames.push((
            pose,
            Detection {
                offset_px: 0.0,
                depth_px: 120.0,
                confidence: 0.9,
            },
        ));
    }
    // Speckle-like pseudo-random pixels.
    let mut x = 0x2545_f491_4f6c_dd1du64;
    let pixels = (0..FRAMES * 640 * 480)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 56) as u8
        })
        .collect();
    (frames, pixels)
}

fn bench(c: &mut Criterion) {
    let (frames, pixels) = scan_like();
    let n = 640 * 480;
    let cfg = ReconConfig::default();
    let calib = ProbeCalibration::default();
    let poses: Vec<_> = frames.iter().map(|f| f.0).collect();
    let grid =
        Grid::enclosing(&poses, &calib, (640, 480), cfg.voxel_m, cfg.margin_m).expect("grid");
    let mut g = c.benchmark_group("recon");
    g.sample_size(10);
    let mut rec = Reconstructor::new(grid, cfg, calib, (640, 480)).expect("recon");
    let mut k = 0usize;
    g.bench_function("add_frame", |b| {
        b.iter(|| {
            let f = k % FRAMES;
            k += 1;
            rec.add_frame(&frames[f].0, &pixels[f * n..(f + 1) * n])
                .expect("frame");
        })
    });
    let mut full = Reconstructor::new(grid, cfg, calib, (640, 480)).expect("recon");
    for (f, (pose, _)) in frames.iter().enumerate() {
        full.add_frame(pose, &pixels[f * n..(f + 1) * n])
            .expect("frame");
    }
    g.bench_function("finish", |b| {
        b.iter_batched(|| full.clone(), |r| r.finish(), BatchSize::PerIteration)
    });
    g.bench_function("offline_full_scan", |b| {
        b.iter(|| recon::reconstruct(&frames, &pixels, (640, 480), &calib, &cfg).expect("recon"))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
