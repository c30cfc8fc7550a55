//! Command-line contract of the reconstruction outputs: `scan --out DIR --json` writes the coronal
//! images, the volume and the recorded frames; `reconstruct --frames DIR --json` prints
//! `{"curves", "voxels", "seconds"}` from them; a corrupted frame is reported (exit 1, the frame
//! named), not skipped; bad arguments exit 2 with one line on stderr.
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the server crate lives inside the workspace")
        .to_path_buf()
}

fn spinesweep(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_spinesweep"))
        .current_dir(root())
        .args(args)
        .output()
        .expect("run spinesweep")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!(
        "spinesweep-recon-cli-{}-{name}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn json(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "exit {:?}, stderr: {}",
        out.status.code(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object on stdout")
}

fn assert_usage_error(out: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "stderr: {stderr}");
    assert!(
        out.stdout.is_empty(),
        "stdout: {}",
        String::from_utf8_lossy(&out.stdout)
    );
    assert_eq!(stderr.trim_end().lines().count(), 1, "stderr: {stderr}");
    assert!(stderr.contains(needle), "stderr: {stderr}");
}

#[test]
fn scan_out_writes_the_images_volume_and_frames_and_reconstruct_redoes_them() {
    let dir = tmp("scan");
    let d = dir.to_str().expect("UTF-8 path");
    // A shortened scan (60 mm: L5 to L3) keeps the test quick.
    let out = spinesweep(&[
        "scan",
        "--phantom",
        "config/phantoms/straight.toml",
        "--length-mm",
        "60",
        "--rt-priority",
        "0",
        "--out",
        d,
        "--json",
    ]);
    let v = json(&out);
    assert!(v["curves"].is_array(), "{v}");
    assert!(v["truth"].is_array(), "{v}");
    for f in ["coronal.png", "coronal_annotated.png", "volume.mha"] {
        let meta = std::fs::metadata(dir.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(meta.len() > 100, "{f} is {} bytes", meta.len());
    }
    let png = std::fs::read(dir.join("coronal.png")).expect("coronal.png");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let mha = std::fs::read(dir.join("volume.mha")).expect("volume.mha");
    let header = String::from_utf8_lossy(&mha[..mha.len().min(600)]).to_string();
    assert!(header.contains("ObjectType = Image") && header.contains("ElementType = MET_UCHAR"));
    let frames = v["frames"].as_u64().expect("frames");
    assert!(frames > 50, "{frames} frames");
    assert!(dir.join("frames/index.toml").exists());
    assert!(dir.join("frames/000000.png").exists());

    let re_out = tmp("re");
    let r = spinesweep(&[
        "reconstruct",
        "--frames",
        d,
        "--out",
        re_out.to_str().expect("UTF-8 path"),
        "--json",
    ]);
    let rv = json(&r);
    assert!(rv["curves"].is_array(), "{rv}");
    assert_eq!(rv["curves"], v["curves"], "same frames, same curves");
    let voxels: Vec<u64> = rv["voxels"]
        .as_array()
        .expect("voxels")
        .iter()
        .map(|x| x.as_u64().expect("voxel count"))
        .collect();
    assert_eq!(voxels.len(), 3);
    assert!(voxels.iter().all(|&n| n > 10), "{voxels:?}");
    // The scan compounds into a grid planned before it (nominal orientation, trimmed to the
    // frames); offline, the grid follows the frames' mean orientation: nearly the same size.
    let scan_voxels: Vec<u64> = v["reconstruction"]["voxels"]
        .as_array()
        .expect("scan voxels")
        .iter()
        .map(|x| x.as_u64().expect("voxel count"))
        .collect();
    for (a, b) in voxels.iter().zip(&scan_voxels) {
        assert!(
            a.abs_diff(*b) * 10 <= *b,
            "offline {voxels:?} vs during the scan {scan_voxels:?}"
        );
    }
    assert!(rv["seconds"].as_f64().is_some_and(|s| s > 0.0), "{rv}");
    assert_eq!(rv["frames"].as_u64(), Some(frames));
    assert!(re_out.join("coronal_annotated.png").exists());

    // A corrupted frame is reported, by number, and the reconstruction refused.
    let f3 = dir.join("frames/000003.png");
    let bytes = std::fs::read(&f3).expect("frame 3");
    std::fs::write(&f3, &bytes[..bytes.len() / 2]).expect("truncate frame 3");
    let bad = spinesweep(&["reconstruct", "--frames", d, "--json"]);
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(1), "stderr: {stderr}");
    assert!(bad.stdout.is_empty());
    assert!(stderr.contains("bad frame 3"), "stderr: {stderr}");
    // ... and with --skip-bad-frames it is listed among the problems.
    let skipped = json(&spinesweep(&[
        "reconstruct",
        "--frames",
        d,
        "--skip-bad-frames",
        "--json",
    ]));
    assert_eq!(
        skipped["frame_problems"][0]["frame"].as_u64(),
        Some(3),
        "{skipped}"
    );
    assert_eq!(skipped["frames"].as_u64(), Some(frames - 1));
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&re_out);
}

#[test]
fn bad_arguments_exit_2_with_one_line() {
    let missing = tmp("missing");
    assert_usage_error(
        &spinesweep(&[
            "reconstruct",
            "--frames",
            missing.to_str().expect("UTF-8 path"),
            "--json",
        ]),
        "--frames",
    );
    let cfg = tmp("cfg.toml");
    std::fs::write(&cfg, "[reconstruction]\nvoxel_m = 0.5\n").expect("write config");
    assert_usage_error(
        &spinesweep(&[
            "reconstruct",
            "--frames",
            ".",
            "--config",
            cfg.to_str().expect("UTF-8 path"),
            "--json",
        ]),
        "voxel_m",
    );
    std::fs::write(&cfg, "[reconstruction]\nvoxels = 1\n").expect("write config");
    assert_usage_error(
        &spinesweep(&[
            "scan",
            "--phantom",
            "config/phantoms/straight.toml",
            "--recon-config",
            cfg.to_str().expect("UTF-8 path"),
            "--json",
        ]),
        "voxels",
    );
    assert_usage_error(&spinesweep(&["reconstruct", "--json"]), "required");
    let _ = std::fs::remove_file(&cfg);
}
