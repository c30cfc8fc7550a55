//! The recorded-frames format: a round trip, and missing or corrupted frames reported.
use control::detector::Detection;
use control::recon::frames::FrameMeta;
use control::recon::{read_frames, write_frames, ProbeCalibration};
use nalgebra::Isometry3;

fn sample(n: usize, w: usize, h: usize) -> (Vec<FrameMeta>, Vec<u8>) {
    let metas = (0..n)
        .map(|k| FrameMeta {
            t: 0.1 * k as f64,
            pose: Isometry3::translation(0.5, 0.0, 0.05 + 0.0003 * k as f64),
            detection: Detection {
                offset_px: k as f64,
                depth_px: 100.0,
                confidence: 0.8,
            },
        })
        .collect();
    let px = (0..n * w * h).map(|i| (i * 7 % 251) as u8).collect();
    (metas, px)
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("recon_frames_{name}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn frames_round_trip() {
    let dir = tmp("round");
    let (m, px) = sample(6, 64, 48);
    write_frames(&dir, 64, 48, &ProbeCalibration::default(), 0.5, &m, &px).expect("write");
    let set = read_frames(&dir).expect("read");
    assert!(set.problems.is_empty(), "{:?}", set.problems);
    assert_eq!(set.frames.len(), 6);
    assert_eq!(set.pixels, px);
    assert!((set.frames[3].t - 0.3).abs() < 1e-9);
    assert!((set.frames[5].pose.translation.z - 0.0515).abs() < 1e-7);
    assert_eq!(set.frames[2].detection.offset_px, 2.0);
    assert_eq!(set.calibration, ProbeCalibration::default());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_and_corrupted_frames_are_reported() {
    let dir = tmp("bad");
    let (m, px) = sample(8, 64, 48);
    let fdir =
        write_frames(&dir, 64, 48, &ProbeCalibration::default(), 0.5, &m, &px).expect("write");
    // Frame 2's image is missing, frame 4's is truncated, frame 5's pixels are changed (a valid
    // PNG that does not match the index's CRC), frame 6's index row is damaged, frame 7's row gone.
    std::fs::remove_file(fdir.join("000002.png")).expect("rm");
    let b4 = std::fs::read(fdir.join("000004.png")).expect("read");
    std::fs::write(fdir.join("000004.png"), &b4[..b4.len() / 2]).expect("write");
    std::fs::copy(fdir.join("000000.png"), fdir.join("000005.png")).expect("copy");
    let csv = std::fs::read_to_string(fdir.join("index.csv")).expect("csv");
    let lines: Vec<String> = csv
        .lines()
        .filter(|l| !l.starts_with("7,"))
        .map(|l| {
            if l.starts_with("6,") {
                l.replacen("6,0.6000", "6,zz", 1)
            } else {
                l.to_string()
            }
        })
        .collect();
    std::fs::write(fdir.join("index.csv"), lines.join("\n") + "\n").expect("csv");
    let set = read_frames(&dir).expect("the set still reads");
    let bad: Vec<usize> = set.problems.iter().map(|p| p.frame).collect();
    assert_eq!(bad, vec![2, 4, 5, 6, 7], "{:?}", set.problems);
    assert!(set.problems[0].reason.contains("000002.png"));
    assert!(set.problems[2].reason.contains("CRC"));
    assert!(
        set.problems[3].reason.contains("index.csv line 8"),
        "{}",
        set.problems[3].reason
    );
    assert!(set.problems[4].reason.contains("missing"));
    assert_eq!(set.frames.len(), 3);
    assert_eq!(&set.pixels[..64 * 48], &px[..64 * 48]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_header_of_another_version_or_with_unknown_fields_is_refused() {
    let dir = tmp("hdr");
    let (m, px) = sample(2, 64, 48);
    let fdir =
        write_frames(&dir, 64, 48, &ProbeCalibration::default(), 0.5, &m, &px).expect("write");
    let hp = fdir.join("index.toml");
    let text = std::fs::read_to_string(&hp).expect("hdr");
    std::fs::write(&hp, text.replace("version = 1", "version = 2")).expect("w");
    let e = read_frames(&dir).expect_err("version 2");
    assert!(e.to_string().contains("version 2"), "{e}");
    std::fs::write(&hp, format!("colour = true\n{text}")).expect("w");
    let e = read_frames(&dir).expect_err("unknown field");
    assert!(e.to_string().contains("colour"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
