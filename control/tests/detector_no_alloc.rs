//! After construction, rendering a frame and detecting in it do not touch the heap.

use control::detector::{DetectorConfig, SpinousDetector};
use control::phantom::{Phantom, ProbePlacement};
use control::ultrasound::{Frame, UltrasoundConfig, UltrasoundRenderer};
use std::hint::black_box;

mod common;
use common::alloc::allocations_in;

#[test]
fn the_counter_counts() {
    let n = allocations_in(|| drop(black_box(Vec::<u64>::with_capacity(16))));
    assert_eq!(n, 1);
}

#[test]
fn rendering_and_detecting_do_not_allocate() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/phantoms");
    for p in Phantom::load_dir(dir).expect("phantoms") {
        let cfg = UltrasoundConfig::default();
        let mut r = UltrasoundRenderer::new(&p, cfg).expect("renderer");
        let mut det =
            SpinousDetector::new(&cfg.geometry, DetectorConfig::default()).expect("detector");
        let mut f = Frame::new(&cfg.geometry);
        let poses: Vec<_> = (0..20)
            .map(|k| {
                p.press_to_force(
                    &ProbePlacement {
                        s_m: 0.02 * k as f64,
                        lateral_m: 0.001 * (k as f64 - 10.0),
                        rot_y_rad: 0.01 * (k % 3) as f64,
                        ..Default::default()
                    },
                    5.0 + k as f64 * 0.5,
                )
                .0
            })
            .collect();
        let mut confident = 0;
        let n = allocations_in(|| {
            for (k, pose) in poses.iter().enumerate() {
                let truth = r.render(k as f64 * 0.1, pose, 10.0, &mut f);
                black_box(truth);
                let d = det.detect(&f);
                if d.is_confident(0.5) {
                    confident += 1;
                }
                black_box(det.heatmap().data[0]);
            }
        });
        assert_eq!(n, 0, "{}: {n} allocations in 20 frames", p.name());
        assert!(confident > 0);
    }
}
