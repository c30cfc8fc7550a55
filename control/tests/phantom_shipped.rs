//! Every shipped phantom (`config/phantoms/*.toml`) loads, is reachable by the xArm 6 with its
//! probe, and has ground-truth angles that match the file's `cobb_deg` when measured on the sampled
//! spinous-process line.

use control::model::RobotModel;
use control::phantom::{measure_curve_angles, Level, Phantom, ProbePlacement, ReachError};
use control::sim::Surface;

fn phantoms() -> Vec<Phantom> {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/phantoms");
    Phantom::load_dir(dir).expect("every shipped phantom loads")
}

fn model() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("config/robots/xarm6.urdf loads")
}

#[test]
fn the_shipped_set_covers_the_issue() {
    let ps = phantoms();
    assert!(ps.len() >= 4, "{} phantoms", ps.len());
    assert!(ps.iter().any(|p| p.curves().is_empty()), "a straight spine");
    assert!(
        ps.iter().any(|p| p.curves().len() == 1
            && p.curves()[0].kind == control::phantom::CurveKind::Thoracic
            && p.curves()[0].side == control::phantom::Side::Right),
        "a right thoracic C curve"
    );
    assert!(
        ps.iter()
            .any(|p| p.curves().len() == 2 && p.curves()[0].side != p.curves()[1].side),
        "a double (S) curve"
    );
    assert!(ps.iter().any(|p| p.bmi() >= 30.0), "a high-BMI back");
}

#[test]
fn every_shipped_phantom_is_reachable() {
    let model = model();
    let probe = model.frame_id("probe").expect("probe frame");
    for p in phantoms() {
        let r = p
            .reach_report(&model, probe)
            .unwrap_or_else(|e| panic!("{e}"));
        eprintln!(
            "{}: {} poses, min joint margin {:.3} rad, max step {:.3} rad, q(L5) = {:.3?}, q(T1) = {:.3?}",
            p.name(),
            r.q.len(),
            r.min_joint_margin_rad,
            r.max_joint_step_rad,
            r.q.first().expect("poses"),
            r.q.last().expect("poses")
        );
        assert_eq!(r.q.len(), 41, "{}: one pose per cm over 0.40 m", p.name());
        assert!(r.min_joint_margin_rad > 0.3, "{}", p.name());
        // Away from the wrist singularity (joint 5 at 0) all along the sweep.
        let q5 = r.q.iter().map(|q| q[4].abs()).fold(f64::INFINITY, f64::min);
        assert!(q5 > 0.2, "{}: joint 5 down to {q5:.3} rad", p.name());
        assert!(p.check_reachable(&model, probe).is_ok());
    }
}

#[test]
fn ground_truth_angles_match_cobb_deg_on_the_sampled_line() {
    for p in phantoms() {
        let line: Vec<(f64, f64)> = p
            .spinous_line(0.001)
            .iter()
            .map(|q| (q.s_m, q.lateral_m))
            .collect();
        let measured = p.measure_angles(&line).expect("a valid line");
        assert_eq!(measured.len(), p.curves().len());
        for (m, c) in measured.iter().zip(p.curves()) {
            eprintln!(
                "{} {:?} apex {} : asked {:.2}°, truth {:.3}°, sampled {:.3}° (ends {} / {}, amplitude {:.1} mm)",
                p.name(),
                c.kind,
                c.apex,
                c.cobb_deg,
                c.angle_deg,
                m.angle_deg,
                c.lower_end.level,
                c.upper_end.level,
                c.amplitude_m * 1e3
            );
            assert!((m.angle_deg - c.cobb_deg).abs() < 0.5, "{}", p.name());
            assert!((c.angle_deg - c.cobb_deg).abs() < 0.01, "{}", p.name());
            // The end vertebrae bracket the apex.
            assert!(c.lower_end.s_m < p.vertebra(c.apex).s_m);
            assert!(c.upper_end.s_m > p.vertebra(c.apex).s_m);
        }
        // L5's tip is the origin; the line is continuous and within a plausible range.
        assert!(p.lateral_offset_m(0.0).abs() < 1e-12);
        assert!(line.iter().all(|(_, c)| c.abs() < 0.08));
    }
}

#[test]
fn the_straight_spine_is_straight_and_the_vertebrae_are_ordered() {
    for p in phantoms() {
        let v = p.vertebrae();
        assert_eq!(v.len(), 17);
        assert_eq!(v[0].level, Level::T1);
        assert_eq!(v[16].level, Level::L5);
        assert!((v[0].s_m - p.spine_length_m()).abs() < 1e-12);
        assert!(v[16].s_m.abs() < 1e-12);
        for w in v.windows(2) {
            assert!(w[0].s_m > w[1].s_m, "T1 on top");
        }
        // Lumbar segments are taller than thoracic ones.
        assert!(v[15].spacing_m > 1.5 * v[1].spacing_m);
        // Gaps between processes: the spans of neighbouring processes do not meet.
        for w in v.windows(2) {
            let top_of_lower = w[1].s_m + w[1].shape.process_s_m[1];
            let bottom_of_upper = w[0].s_m + w[0].shape.process_s_m[0];
            assert!(bottom_of_upper - top_of_lower > 0.005, "{}", w[0].level);
        }
        // The tips lie on the spinous-process line; laminae are deeper than tips.
        let f = p.frame();
        for vt in v {
            let l = f.to_local(&vt.tip);
            assert!((l.x - p.lateral_offset_m(vt.s_m)).abs() < 1e-12);
            for lam in &vt.laminae {
                assert!(f.to_local(lam).z < -0.008);
            }
            for tp in &vt.transverse_processes {
                assert!(
                    f.to_local(tp).z
                        < f.to_local(&vt.laminae[0])
                            .z
                            .max(f.to_local(&vt.laminae[1]).z)
                );
            }
        }
        if p.curves().is_empty() {
            assert!(p
                .spinous_line(0.01)
                .iter()
                .all(|q| q.lateral_m.abs() < 1e-12));
        }
    }
}

#[test]
fn the_back_surface_is_consistent() {
    for p in phantoms() {
        let s = p.surface();
        let f = p.frame();
        for k in 0..40 {
            let sv = 0.01 * k as f64;
            let c = p.lateral_offset_m(sv);
            // Over the tip line the skin is tissue_depth_m (plus the bump profile) above the tips.
            let (h, _, _) = s.height(c, sv);
            assert!(
                (h - p.tissue_depth_m()).abs() < 0.0025,
                "{} s = {sv}: h = {h}",
                p.name()
            );
            for lat in [-0.05, -0.02, 0.0, 0.013, 0.04] {
                let (skin, normal) = s.skin_point(c + lat, sv);
                let q = s.query(&skin);
                assert!(q.signed_distance_m.abs() < 1e-12);
                assert!((q.normal - normal).norm() < 1e-12);
                // Analytic gradient against central differences.
                let eps = 1e-6;
                let (_, hr, hs) = s.height(c + lat, sv);
                let fr =
                    (s.height(c + lat + eps, sv).0 - s.height(c + lat - eps, sv).0) / (2.0 * eps);
                let fs =
                    (s.height(c + lat, sv + eps).0 - s.height(c + lat, sv - eps).0) / (2.0 * eps);
                assert!((hr - fr).abs() < 1e-6, "{} dh/dr {hr} vs {fr}", p.name());
                assert!((hs - fs).abs() < 1e-6, "{} dh/ds {hs} vs {fs}", p.name());
                // Inside is negative, outside positive, about 1:1 along the normal.
                let d_in = s.query(&(skin - normal * 0.003)).signed_distance_m;
                let d_out = s.query(&(skin + normal * 0.003)).signed_distance_m;
                assert!((d_in + 0.003).abs() < 3e-4 && (d_out - 0.003).abs() < 3e-4);
            }
        }
        // The back faces `out`.
        let (_, n) = s.skin_point(0.0, 0.2);
        assert!(n.dot(&f.out) > 0.95);
        assert!(s.material().is_valid());
        assert!((s.material().friction_mu - 0.15).abs() < 1e-12);
    }
}

#[test]
fn the_rib_hump_is_on_the_convex_side() {
    for p in phantoms() {
        for c in p.curves() {
            let s = p.vertebra(c.apex).s_m;
            let mid = p.lateral_offset_m(s);
            let side = c.side.sign();
            let (convex, _, _) = p.surface().height(mid + side * 0.06, s);
            let (concave, _, _) = p.surface().height(mid - side * 0.06, s);
            assert!(
                convex > concave + 0.002,
                "{}: {convex} vs {concave}",
                p.name()
            );
        }
    }
}

#[test]
fn pressing_to_a_force_finds_a_consistent_pose() {
    let p = &phantoms()[0];
    let place = ProbePlacement {
        s_m: 0.2,
        ..Default::default()
    };
    for f in [2.0, 5.0, 15.0, 20.0] {
        let (pose, press) = p.press_to_force(&place, f);
        assert!((p.static_force_n(&pose) - f).abs() < 0.01);
        eprintln!("{f} N: press {:.2} mm", press * 1e3);
        assert!(press > -0.004 && press < 0.02, "{press}");
    }
    // The nominal orientation: z into the back, y up the spine.
    let r = p.nominal_rotation();
    assert!((r.column(2) + p.frame().out).norm() < 1e-12);
    assert!((r.column(1) - p.frame().up).norm() < 1e-12);
    assert!((r.determinant() - 1.0).abs() < 1e-12);
    let line: Vec<(f64, f64)> = vec![(0.0, 0.0), (0.1, 0.0)];
    assert!(measure_curve_angles(&line, &[]).is_none(), "too short");
}

#[test]
fn an_unreachable_phantom_is_refused_naming_the_level() {
    let model = model();
    let probe = model.frame_id("probe").expect("probe frame");
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/phantoms/straight.toml"
    ))
    .expect("straight.toml");
    // Out of reach altogether: 1.2 m in front of the robot.
    let far = text.replace(
        "origin_m = [0.565, 0.0, 0.05]",
        "origin_m = [1.2, 0.0, 0.05]",
    );
    let p = Phantom::from_toml_str(&far, "far").expect("loads");
    let err = p.check_reachable(&model, probe).expect_err("unreachable");
    assert!(
        matches!(err, ReachError::Unreachable { level, .. } if level == Level::L5),
        "{err:?}"
    );
    let e = err.to_string();
    eprintln!("{e}");
    assert!(e.contains("L5") && e.contains("position error"), "{e}");
    // Reachable low down, out of reach higher up: the error names the first level that fails.
    let tall = text.replace(
        "origin_m = [0.565, 0.0, 0.05]",
        "origin_m = [0.665, 0.0, 0.35]",
    );
    let p = Phantom::from_toml_str(&tall, "tall").expect("loads");
    let e = p
        .check_reachable(&model, probe)
        .expect_err("unreachable")
        .to_string();
    eprintln!("{e}");
    assert!(!e.contains("L5 "), "{e}");
    assert!(
        e.contains("unreachable") || e.contains("configuration"),
        "{e}"
    );
}

#[test]
fn the_back_is_a_surface_the_simulator_takes() {
    for p in phantoms() {
        let s: Box<dyn Surface> = Box::new(p.surface().clone());
        // Over the L5 tip, outside the skin by 1 cm along `out`.
        let q = s.query(&(p.frame().origin + p.frame().out * (p.tissue_depth_m() + 0.01)));
        assert!(
            (q.signed_distance_m - 0.01).abs() < 2e-3,
            "{}",
            q.signed_distance_m
        );
        // The material, with the local stiffness (L5's, the lumbar one).
        let local = control::sim::ContactMaterial {
            stiffness_n_per_m: p.stiffness_at_n_per_m(0.0),
            ..p.material()
        };
        assert_eq!(q.material, local);
    }
}
