//! Issue #4's demonstrations on the simulator and the closed loop: an expert's hand guides the arm in
//! manual mode up a phantom's back; the five demonstrations spread more over the bony thoracic region
//! than over the soft lumbar one; the profile learnt from them is stiffer where they agree; and a
//! scan with that profile meets the scan's targets.

use control::experiments::demonstrate::{self, HandConfig};
use control::experiments::scan::{self, ScanSetup};
use control::hardware::Actuation;
use control::lfd::{self, LearnConfig};
use control::model::RobotModel;
use control::phantom::Phantom;

#[test]
fn demonstrations_teach_a_profile_a_scan_can_use() {
    let model = RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("urdf");
    let phantom = Phantom::from_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/phantoms/right-thoracic-25.toml"
    ))
    .expect("phantom");
    // L5 to the apex region: the lumbar part is soft tissue, the thoracic part bony.
    let length = 0.22;
    let hand = HandConfig {
        length_m: length,
        ..HandConfig::default()
    };
    let (demos, summaries) = demonstrate::run(
        &model,
        &phantom,
        &control::sim::SimConfig::default(),
        &hand,
        5,
        1,
    )
    .expect("demonstrations");
    assert_eq!(demos.len(), 5);
    for (d, s) in demos.iter().zip(&summaries) {
        // 22 cm at about 10 mm/s, a sample every 0.05 s.
        assert!((380..=520).contains(&d.len()), "{} samples", d.len());
        let f = d.force.as_ref().expect("force recorded");
        // What the sensor recorded is the contact: about what the skin really felt.
        let sensed: f64 = f.iter().map(|v| v.norm()).sum::<f64>() / f.len() as f64;
        assert!(
            (sensed - s.force_mean_n).abs() < 1.5,
            "sensed {sensed:.2} N vs true {:.2} N",
            s.force_mean_n
        );
    }
    // Spread across the back between the demonstrations, low (lumbar) and high (thoracic).
    let frame = *phantom.frame();
    let spread_at = |s_lo: f64, s_hi: f64| {
        let mut per_demo = Vec::new();
        for d in &demos {
            let xs: Vec<f64> = d
                .position
                .iter()
                .map(|p| frame.to_local(p))
                .filter(|l| (s_lo..s_hi).contains(&l.y))
                .map(|l| l.x - phantom.lateral_offset_m(l.y))
                .collect();
            per_demo.push(xs.iter().sum::<f64>() / xs.len().max(1) as f64);
        }
        let m = per_demo.iter().sum::<f64>() / per_demo.len() as f64;
        (per_demo.iter().map(|x| (x - m).powi(2)).sum::<f64>() / per_demo.len() as f64).sqrt()
    };
    let (soft, bony) = (spread_at(0.01, 0.08), spread_at(0.15, 0.21));
    assert!(
        bony > 2.0 * soft,
        "spread {soft:.4} m (lumbar) vs {bony:.4} m (thoracic)"
    );

    let learned = lfd::learn(&demos, &LearnConfig::default()).expect("learns");
    let sched = &learned.schedule;
    let (d0, d1) = sched.d_range;
    // Lateral is the base frame's y for this phantom (up = z, out = −x).
    let k_lateral = |frac: f64| sched.gains_at(d0 + frac * (d1 - d0)).ku_p[(1, 1)];
    let (k_soft, k_bony) = (k_lateral(0.15), k_lateral(0.85));
    assert!(
        k_soft > 1.5 * k_bony,
        "lateral stiffness {k_soft:.0} (lumbar) vs {k_bony:.0} (thoracic)"
    );

    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.length_m = Some(length);
    setup.profile = Some(learned.schedule);
    let out = scan::run(&model, &phantom, setup).expect("scan runs");
    assert!(out.completed && out.faults.is_empty(), "{:?}", out.faults);
    assert!(
        out.force.rms <= 0.3 && out.force.max_abs <= 1.0,
        "force {:?}",
        out.force
    );
    assert!(
        out.lateral_mm.rms <= 1.5 && out.lateral_mm.max_abs <= 4.0,
        "lateral {:?}",
        out.lateral_mm
    );
}
