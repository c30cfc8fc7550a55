//! Issue #6's targets on every shipped phantom: a whole servo scan, reconstructed while it runs,
//! measures each curve within 2° of the phantom's ground truth, its apex within one vertebra and
//! on the right side, and no curve on the straight spine. Nothing is compounded that the scan did
//! not see, and every sweep frame reaches the reconstruction.

use control::experiments::scan::{self, ScanSetup};
use control::hardware::Actuation;
use control::model::RobotModel;
use control::phantom::Phantom;
use control::recon::{ProbeCalibration, ReconConfig};

fn model() -> RobotModel {
    RobotModel::from_urdf_file(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/robots/xarm6.urdf"
    ))
    .expect("urdf")
}

fn check(name: &str) {
    let phantom = Phantom::from_file(format!(
        "{}/../config/phantoms/{name}.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .expect("phantom");
    let mut setup = ScanSetup::new(Actuation::Servo);
    setup.reconstruction = Some((
        ReconConfig {
            detection_threshold: setup.detector.threshold,
            ..ReconConfig::default()
        },
        ProbeCalibration::from_geometry(&setup.ultrasound.geometry),
    ));
    let mut out = scan::run(&model(), &phantom, setup).expect("scan runs");
    assert!(
        out.completed && out.faults.is_empty(),
        "{name}: {:?}",
        out.faults
    );
    assert_eq!(out.frames_dropped, 0, "{name}");
    let recon = out
        .reconstruction
        .take()
        .expect("asked for")
        .expect("reconstructed");
    assert_eq!(recon.volume.frames, out.frames.len(), "{name}");
    assert_eq!(
        recon.volume.pixels_outside, 0,
        "{name}: the planned grid missed pixels"
    );
    let measured = &recon.measurement.curves;
    let truth = phantom.curves();
    eprintln!(
        "{name}: measured {:?}, truth {:?}, volume ready {:.2} s after the last frame",
        measured
            .iter()
            .map(|c| (c.apex.label(), c.angle_deg, c.side.name()))
            .collect::<Vec<_>>(),
        truth
            .iter()
            .map(|c| (c.apex.label(), c.angle_deg, c.side.name()))
            .collect::<Vec<_>>(),
        out.volume_ready_s.unwrap_or(f64::NAN)
    );
    assert_eq!(measured.len(), truth.len(), "{name}: curves found");
    for t in truth {
        let m = measured
            .iter()
            .min_by_key(|m| m.apex.index().abs_diff(t.apex.index()))
            .expect("a curve");
        assert!(
            m.apex.index().abs_diff(t.apex.index()) <= 1,
            "{name}: apex {} vs {}",
            m.apex.label(),
            t.apex.label()
        );
        assert_eq!(m.side, t.side, "{name}: side at {}", t.apex.label());
        assert!(
            (m.angle_deg - t.angle_deg).abs() <= 2.0,
            "{name}: {} measured {:.2}° vs {:.2}°",
            t.apex.label(),
            m.angle_deg,
            t.angle_deg
        );
    }
}

#[test]
fn straight_spine_has_no_curve() {
    check("straight");
}

#[test]
fn right_thoracic_25_is_measured_within_2_degrees() {
    check("right-thoracic-25");
}

#[test]
fn double_curve_is_measured_within_2_degrees() {
    check("double-rt35-ll30");
}

#[test]
fn high_bmi_back_is_measured_within_2_degrees() {
    check("high-bmi-35");
}
