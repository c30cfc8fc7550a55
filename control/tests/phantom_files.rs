//! Bad phantom files are refused, and the error names the field.

use control::phantom::{Phantom, PhantomError};

const GOOD: &str = r#"
name = "test"
bmi = 22.0
spine_length_m = 0.40
origin_m = [0.565, 0.0, 0.05]
up = [0.0, 0.0, 1.0]
out = [-1.0, 0.0, 0.0]

[[curve]]
kind = "thoracic"
apex = "T8"
cobb_deg = 25.0
side = "right"
"#;

fn load(text: &str) -> Result<Phantom, PhantomError> {
    Phantom::from_toml_str(text, "test.toml")
}

/// Loading fails and the message mentions `needle` (the field).
fn refused(text: &str, needle: &str) -> String {
    let e = load(text).expect_err("must be refused");
    let msg = e.to_string();
    assert!(msg.contains(needle), "'{msg}' does not name {needle}");
    assert!(!msg.contains('\n'), "one line: '{msg}'");
    assert!(msg.starts_with("test.toml: "), "'{msg}'");
    msg
}

#[test]
fn the_reference_file_loads() {
    let p = load(GOOD).expect("loads");
    assert_eq!(p.name(), "test");
    assert_eq!(p.curves().len(), 1);
    assert!(
        (p.tissue_depth_m() - 0.015).abs() < 1e-9,
        "default from BMI"
    );
    // BMI 22's 4 N/mm times the patient's factor (seed 1), 0.8× over L5, 1.25× over T1.
    let k = 4000.0 * control::phantom::stiffness::patient_factor(1);
    assert!((p.stiffness_at_n_per_m(0.0) - 0.8 * k).abs() < 1e-6);
    assert!((p.stiffness_at_n_per_m(p.spine_length_m()) - 1.25 * k).abs() < 1e-6);
    assert!((p.material().stiffness_n_per_m - 0.5 * (0.8 + 1.25) * k).abs() < 1e-6);
}

#[test]
fn unknown_apex_label_is_refused() {
    let m = refused(&GOOD.replace("\"T8\"", "\"T13\""), "curve[0].apex");
    assert!(m.contains("T13"));
    refused(&GOOD.replace("\"T8\"", "\"t8\""), "curve[0].apex");
    // A real label outside the kind's range.
    refused(&GOOD.replace("\"T8\"", "\"L3\""), "curve[0].apex");
}

#[test]
fn negative_or_zero_or_huge_angle_is_refused() {
    refused(
        &GOOD.replace("cobb_deg = 25.0", "cobb_deg = -25.0"),
        "curve[0].cobb_deg",
    );
    refused(
        &GOOD.replace("cobb_deg = 25.0", "cobb_deg = 0.0"),
        "curve[0].cobb_deg",
    );
    refused(
        &GOOD.replace("cobb_deg = 25.0", "cobb_deg = 120.0"),
        "curve[0].cobb_deg",
    );
    refused(
        &GOOD.replace("cobb_deg = 25.0", "cobb_deg = nan"),
        "curve[0].cobb_deg",
    );
}

#[test]
fn up_not_orthogonal_to_out_is_refused() {
    let m = refused(
        &GOOD.replace("up = [0.0, 0.0, 1.0]", "up = [-0.2, 0.0, 1.0]"),
        "up",
    );
    assert!(m.contains("orthogonal"), "{m}");
    refused(
        &GOOD.replace("up = [0.0, 0.0, 1.0]", "up = [0.0, 0.0, 0.0]"),
        "up",
    );
    refused(
        &GOOD.replace("out = [-1.0, 0.0, 0.0]", "out = [-1.0, 0.0]"),
        "out",
    );
    // Not unit length is fine (normalised), orthogonal within the tolerance too.
    load(&GOOD.replace("up = [0.0, 0.0, 1.0]", "up = [0.0, 0.0, 2.0]")).expect("loads");
}

#[test]
fn unknown_fields_are_refused() {
    refused(
        &GOOD.replace("bmi = 22.0", "bmi = 22.0\ncolour = \"blue\""),
        "colour",
    );
    refused(
        &GOOD.replace("side = \"right\"", "side = \"right\"\napex_deg = 3.0"),
        "apex_deg",
    );
    // A misspelt optional field is not silently ignored.
    refused(
        &GOOD.replace("bmi = 22.0", "bmi = 22.0\ntissue_depth = 0.02"),
        "tissue_depth",
    );
}

#[test]
fn missing_and_mistyped_fields_are_named() {
    refused(&GOOD.replace("bmi = 22.0\n", ""), "bmi");
    refused(
        &GOOD.replace("kind = \"thoracic\"", "kind = \"cervical\""),
        "cervical",
    );
    refused(&GOOD.replace("side = \"right\"", "side = \"up\""), "up");
    refused(&GOOD.replace("bmi = 22.0", "bmi = \"normal\""), "bmi");
}

#[test]
fn out_of_range_values_name_their_field() {
    refused(&GOOD.replace("bmi = 22.0", "bmi = 5.0"), "bmi");
    refused(
        &GOOD.replace("spine_length_m = 0.40", "spine_length_m = 4.0"),
        "spine_length_m",
    );
    refused(
        &GOOD.replace(
            "origin_m = [0.565, 0.0, 0.05]",
            "origin_m = [0.565, inf, 0.05]",
        ),
        "origin_m[1]",
    );
    refused(
        &GOOD.replace("bmi = 22.0", "bmi = 22.0\ntissue_depth_m = -0.01"),
        "tissue_depth_m",
    );
    refused(
        &GOOD.replace("bmi = 22.0", "bmi = 22.0\ntissue_stiffness_n_per_mm = 0.0"),
        "tissue_stiffness_n_per_mm",
    );
    refused(
        &GOOD.replace("side = \"right\"", "side = \"right\"\nrib_hump_m = 0.5"),
        "curve[0].rib_hump_m",
    );
    refused(&GOOD.replace("name = \"test\"", "name = \"a b\""), "name");
}

#[test]
fn inconsistent_curves_are_refused() {
    let second =
        "\n[[curve]]\nkind = \"thoracic\"\napex = \"T10\"\ncobb_deg = 20.0\nside = \"left\"\n";
    refused(&format!("{GOOD}{second}"), "curve[1].apex");
    let same_side =
        "\n[[curve]]\nkind = \"lumbar\"\napex = \"L2\"\ncobb_deg = 20.0\nside = \"right\"\n";
    refused(&format!("{GOOD}{same_side}"), "curve[1].side");
    let ok = "\n[[curve]]\nkind = \"lumbar\"\napex = \"L2\"\ncobb_deg = 20.0\nside = \"left\"\n";
    load(&format!("{GOOD}{ok}")).expect("an S curve loads");
}

#[test]
fn a_missing_file_is_a_read_error() {
    let e = Phantom::from_file("/nonexistent/phantom.toml").expect_err("no file");
    assert!(matches!(e, PhantomError::Read { .. }));
}

#[test]
fn optional_fields_override_the_bmi_defaults() {
    let text = GOOD.replace(
        "bmi = 22.0",
        "bmi = 22.0\ntissue_depth_m = 0.025\ntissue_stiffness_n_per_mm = 2.5\nseed = 9",
    );
    let p = load(&text).expect("loads");
    assert!((p.tissue_depth_m() - 0.025).abs() < 1e-12);
    assert!((p.material().stiffness_n_per_m - 2500.0).abs() < 1e-9);
    // The override is uniform along the spine.
    assert!((p.stiffness_at_n_per_m(0.0) - 2500.0).abs() < 1e-9);
    assert!((p.stiffness_at_n_per_m(0.3) - 2500.0).abs() < 1e-9);
    assert_eq!(p.seed(), 9);
    let hump = GOOD.replace("side = \"right\"", "side = \"right\"\nrib_hump_m = 0.0");
    let flat = load(&hump).expect("loads");
    let s = flat.vertebra(flat.curves()[0].apex).s_m;
    let c = flat.lateral_offset_m(s);
    let (a, _, _) = flat.surface().height(c + 0.06, s);
    let (b, _, _) = flat.surface().height(c - 0.06, s);
    assert!((a - b).abs() < 1e-4, "no hump: {a} vs {b}");
}
