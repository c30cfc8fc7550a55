//! The learned gains reach a ticking controller and change its output: the admittance bench
//! (`experiments::compliance`, servo actuation on the simulator, a breathing and swaying back) run
//! twice with the same seed and motion, once with a profile learned from demonstrations (GMM/GMR,
//! `lfd`) and once with the configured gains. The learned run's joint commands must differ, and
//! differ the way an admittance makes them: its probe leaves its commanded line in the direction
//! of the sensed lateral force, by about that force over the profile's lateral stiffness, where the
//! fixed-gain run's stays on it.

use control::experiments::compliance::{run, BenchOutcome, BenchSetup};
use control::lfd::synth::{synthesize, SynthConfig};
use control::lfd::{learn, LearnConfig};
use control::model::RobotModel;

fn model() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("config/robots/xarm6.urdf loads")
}

fn arm(model: &RobotModel, learned: bool) -> BenchOutcome {
    let schedule = learned.then(|| {
        learn(
            &synthesize(&SynthConfig::default(), 3),
            &LearnConfig::default(),
        )
        .expect("the synthetic demonstrations learn")
        .schedule
    });
    let mut setup = BenchSetup::new(schedule, 7);
    setup.stroke_s = 12.0;
    run(model, setup).expect("the bench runs")
}

/// Pearson correlation.
fn corr(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    sab / (saa * sbb).sqrt()
}

#[test]
fn learned_gains_change_a_ticking_controllers_output() {
    let model = model();
    let fixed = arm(&model, false);
    let learned = arm(&model, true);
    for (name, o) in [("fixed", &fixed), ("learned", &learned)] {
        eprintln!(
            "{name}: completed {}, faults {:?}, rows {}, off-reference rms {:.3} mm, lateral rms {:.3} mm, \
             tangential rms {:.3} N, tilt rms {:.3}°",
            o.completed,
            o.faults,
            o.rows.len(),
            o.off_reference_mm.rms,
            o.lateral_mm.rms,
            o.tangential_force_n.rms,
            o.tilt_deg.rms
        );
        assert!(
            o.completed && o.faults.is_empty(),
            "{name} run did not complete cleanly"
        );
    }
    assert_eq!(fixed.rows.len(), learned.rows.len());
    // The commands differ.
    let diff = fixed
        .rows
        .iter()
        .zip(&learned.rows)
        .flat_map(|(a, b)| a.command.iter().zip(&b.command).map(|(x, y)| (x - y).abs()))
        .fold(0.0, f64::max);
    eprintln!("largest joint command difference {diff:.5} rad");
    assert!(
        diff > 1e-3,
        "the learned gains changed the joint commands by only {diff} rad"
    );
    // The learned run yields to the sensed lateral force (probe x = base y here).
    let off: Vec<f64> = learned.rows.iter().map(|r| r.off_reference_m).collect();
    let force: Vec<f64> = learned.rows.iter().map(|r| r.sensed_lateral_n).collect();
    let c = corr(&off, &force);
    eprintln!("learned: correlation of the departure with the sensed lateral force {c:.3}");
    assert!(
        c > 0.5,
        "the learned run's departure does not follow the lateral force ({c})"
    );
    // The fixed-gain run holds its line far more tightly.
    assert!(
        learned.off_reference_mm.rms > 2.0 * fixed.off_reference_mm.rms,
        "off-reference rms: learned {} mm, fixed {} mm",
        learned.off_reference_mm.rms,
        fixed.off_reference_mm.rms
    );
}
