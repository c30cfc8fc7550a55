//! Random bytes as a phantom file (`config/phantoms/*.toml`, seeded with the shipped ones): loading
//! never panics, it returns a phantom or a clean error. A phantom that loads (its spec validated)
//! round-trips through TOML to the same spec and the same phantom, and evaluates everywhere a scan
//! would ask it without panicking and with finite answers: the back surface over and around the
//! spine, the probe's placements along the path, the spinous-process line and its angles.
#![no_main]
use control::phantom::{Phantom, ProbePlacement};
use control::sim::Surface;
use libfuzzer_sys::fuzz_target;
use nalgebra::Vector3;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(p) = Phantom::from_toml_str(text, "fuzz.toml") else {
        return;
    };
    // Round trip of the validated spec.
    let again = toml::to_string(p.spec()).expect("a loaded spec serialises");
    let q = Phantom::from_toml_str(&again, "again.toml").expect("a serialised spec loads again");
    assert_eq!(q.spec(), p.spec());

    let l = p.spine_length_m();
    let f = p.frame();
    for i in 0..=8 {
        let s = l * (i as f64 / 8.0) * 1.2 - 0.1 * l;
        assert!(p.lateral_offset_m(s).is_finite(), "c({s})");
        assert!(p.axial_rotation(s).is_finite(), "axial({s})");
        let _ = p.nearest_level(s);
        for r in [-0.12, -0.02, 0.0, 0.02, 0.12] {
            let (h, hr, hs) = p.surface().height(r, s);
            assert!(
                h.is_finite() && hr.is_finite() && hs.is_finite(),
                "h({r}, {s})"
            );
            let (skin, n) = p.surface().skin_point(r, s);
            assert!(skin.iter().chain(n.iter()).all(|v| v.is_finite()));
            for press in [-0.05, 0.0, 0.01] {
                let world = f.to_world(r, s, press);
                let sq = p.surface().query(&world);
                assert!(sq.signed_distance_m.is_finite(), "distance at {world:?}");
                assert!(
                    (sq.normal.norm() - 1.0).abs() < 1e-6,
                    "normal {:?}",
                    sq.normal
                );
            }
        }
        let pose = p.probe_pose(&ProbePlacement {
            s_m: s.clamp(0.0, l),
            ..Default::default()
        });
        assert!(pose.translation.vector.iter().all(|v| v.is_finite()));
    }
    assert!(p
        .surface()
        .query(&Vector3::zeros())
        .signed_distance_m
        .is_finite());
    let line = p.spinous_line(0.01);
    assert!(line.iter().all(|pt| pt.world.iter().all(|v| v.is_finite())));
    let pairs: Vec<(f64, f64)> = line.iter().map(|pt| (pt.s_m, pt.lateral_m)).collect();
    let _ = p.measure_angles(&pairs);
    assert_eq!(p.vertebrae().len(), 17);
    let _ = p.scan_path(0.05);
});
