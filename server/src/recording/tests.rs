//! The writer and the reader together: a whole scan, and a file cut short.
use super::*;
use crate::robot::Activity;
use base64::Engine;
use std::fs::File;
use std::io::BufWriter;

fn sample(seq: u64, t: f64, scan_id: Option<i64>) -> Sample {
    Sample {
        seq,
        t,
        scan_id,
        activity: Activity::Sweep,
        fault_code: 0,
        q: [0.1; 6],
        position: [0.3, 0.0, 0.2],
        quaternion: [1.0, 0.0, 0.0, 0.0],
        force_measured_n: 9.5,
        force_ref_n: 10.0,
        force_true_n: f64::NAN,
        lateral_offset_m: 0.001,
        progress: 0.5,
        eta_s: 3.0,
        update_us: 120.0,
        dropped: 0,
        ft_wrench: [0.5, -0.25, 9.5, 0.01, -0.02, 0.003],
        stiffness_estimate_n_per_m: 0.0,
    }
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("spinesweep-rec-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn a_scan_is_written_whole_and_reads_back_channel_by_channel() {
    let dir = temp("whole");
    let mut w = Writer {
        data_dir: dir.clone(),
        control_period_s: 0.004,
        dropped: Arc::new(AtomicU64::new(0)),
        open: None,
        closed: BTreeSet::new(),
    };
    let samples: Vec<_> = (0..100)
        .map(|i| sample(i, 1.0 + i as f64 * 0.004, Some(7)))
        .collect();
    let unix_ns = || {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .expect("after 1970")
            .as_nanos() as u64
    };
    let opened_after_ns = unix_ns();
    w.apply(Record::Samples(samples));
    let opened_before_ns = unix_ns();
    w.apply(Record::Frame(LiveFrame {
        scan_id: 7,
        index: 0,
        t: 1.2,
        position: [0.3, 0.0, 0.2],
        quaternion: [1.0, 0.0, 0.0, 0.0],
        offset_m: None,
        confident: false,
        png: b"\x89PNG\r\n\x1a\nrest".to_vec(),
        detection: control::detector::Detection::default(),
        width: 0,
        height: 0,
        pixels: Vec::new(),
        sweep: Some(true),
    }));
    assert!(scan_dir(&dir, 7).join(PARTIAL_NAME).exists());
    w.apply(Record::Ended(ScanEnded {
        scan_id: 7,
        outcome: crate::robot::ScanOutcome::Completed,
        reason: "done".into(),
        figures: serde_json::json!({"duration_s": 0.4}),
    }));
    // A last sample of the scan overtaken by its end is still recorded; the next sample of no
    // scan closes the file, and nothing more is written for that scan.
    w.apply(Record::Samples(vec![
        sample(100, 1.4, Some(7)),
        sample(101, 1.404, None),
        sample(102, 1.408, Some(7)),
    ]));
    let path = scan_dir(&dir, 7).join(FILE_NAME);
    assert!(!scan_dir(&dir, 7).join(PARTIAL_NAME).exists());
    let bytes = std::fs::read(&path).expect("finished file");
    let mut image = None;
    let mut wrench = None;
    let mut first_log_ns = None;
    let c = read(&bytes, |m| {
        first_log_ns.get_or_insert(m.log_time);
        if m.channel.topic == "/ultrasound/image" {
            image = Some((
                m.log_time,
                serde_json::from_slice::<serde_json::Value>(&m.data)?,
            ));
        }
        if m.channel.topic == "/probe/wrench" && wrench.is_none() {
            wrench = Some(serde_json::from_slice::<serde_json::Value>(&m.data)?);
        }
        Ok(())
    })
    .expect("reads");
    assert!(c.complete);
    for topic in [
        "/joint_states",
        "/probe/pose",
        "/probe/wrench",
        "/setpoint",
        "/guidance",
        "/control/tick",
    ] {
        assert_eq!(c.channels[topic], 101, "{topic}");
    }
    assert_eq!(c.channels["/ultrasound/image"], 1);
    assert_eq!(c.channels["/ultrasound/frame"], 1);
    assert_eq!(c.messages, 101 * 6 + 2);
    assert!((c.duration_s - 0.4).abs() < 1e-9, "{}", c.duration_s);
    // Log times are ns since the Unix epoch: the first record's is the wall clock when the file
    // was opened, and the rest keep the control thread's spacing (the frame at t = 1.2 s is
    // 0.2 s after the first sample at t = 1.0 s).
    let first_log_ns = first_log_ns.expect("messages");
    assert!(
        (opened_after_ns..=opened_before_ns).contains(&first_log_ns),
        "first log time {first_log_ns} ns, opened between {opened_after_ns} and {opened_before_ns}"
    );
    let (image_log_ns, image) = image.expect("an image");
    assert_eq!(image_log_ns - first_log_ns, 200_000_000);
    assert_eq!(image["format"], "png");
    assert_eq!(
        image["timestamp"],
        serde_json::json!({"sec": image_log_ns / 1_000_000_000,
            "nsec": image_log_ns % 1_000_000_000})
    );
    // The FT300's whole reading in its frame, beside the estimated contact force.
    let wrench = wrench.expect("a wrench");
    assert_eq!(wrench["frame_id"], "ft300");
    assert_eq!(
        wrench["force"],
        serde_json::json!({"x": 0.5, "y": -0.25, "z": 9.5})
    );
    assert_eq!(
        wrench["torque"],
        serde_json::json!({"x": 0.01, "y": -0.02, "z": 0.003})
    );
    assert_eq!(wrench["force_normal_n"], 9.5);
    let png = base64::engine::general_purpose::STANDARD
        .decode(image["data"].as_str().expect("base64"))
        .expect("decodes");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_recording_cut_short_is_recovered_from_its_complete_chunks() {
    let dir = temp("cut");
    let mut w = Writer {
        data_dir: dir.clone(),
        control_period_s: 0.004,
        dropped: Arc::new(AtomicU64::new(0)),
        open: None,
        closed: BTreeSet::new(),
    };
    // Enough ticks for several 1 MiB chunks.
    for k in 0..40u64 {
        let batch = (0..500)
            .map(|i| sample(k * 500 + i, (k * 500 + i) as f64 * 0.004, Some(3)))
            .collect();
        w.apply(Record::Samples(batch));
    }
    // A kill: the writer never finishes; what reached the disk is the partial file.
    if let Some(open) = &mut w.open {
        if let Some(m) = &mut open.mcap {
            m.flush().expect("flush");
        }
    }
    let partial = std::fs::read(scan_dir(&dir, 3).join(PARTIAL_NAME)).expect("partial");
    let cut = &partial[..partial.len() * 3 / 4];
    let out = dir.join("recovered.mcap");
    let c = recover(cut, BufWriter::new(File::create(&out).expect("out"))).expect("recovers");
    assert!(!c.complete);
    assert!(
        c.messages > 0 && c.messages < 40 * 500 * 6,
        "{}",
        c.messages
    );
    let again = read(&std::fs::read(&out).expect("out"), |_| Ok(())).expect("reads");
    assert!(again.complete);
    assert_eq!(again.messages, c.messages);
    assert!(matches!(
        read(b"PNG or anything", |_| Ok(())),
        Err(RecordingError::NotMcap)
    ));
    let none = read(&partial[..16], |_| Ok(())).expect("a cut header reads");
    assert_eq!((none.messages, none.complete), (0, false));
    std::mem::forget(w); // as a killed process: no finish
    let _ = std::fs::remove_dir_all(&dir);
}
