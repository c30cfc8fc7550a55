//! The scan's measured curves as a DICOM Comprehensive SR (SOP class 1.2.840.10008.5.1.4.1.1.88.33),
//! so that a PACS and a reading workstation show and index the angles beside the images.
//!
//! The content tree follows the shape of TID 1500's measurement groups without claiming
//! conformance to it (no template identifier is sent):
//!
//! ```text
//! CONTAINER  (126000, DCM, "Imaging Measurement Report")           SEPARATE
//! ├─ CONTAINS TEXT  (121106, DCM, "Comment")                        how the angles were measured
//! ├─ CONTAINS CONTAINER (125007, DCM, "Measurement Group")          one per curve
//! │  ├─ CONTAINS TEXT (112039, DCM, "Tracking Identifier")          "curve 1"
//! │  ├─ CONTAINS CODE (121071, DCM, "Finding") = (298382003, SCT, "Scoliosis deformity of spine")
//! │  ├─ CONTAINS CODE (CURVE-REGION, 99SPSW) = thoracic | thoracolumbar | lumbar
//! │  ├─ CONTAINS CODE (272741003, SCT, "Laterality") = (24028007 Right | 7771000 Left), the convex side
//! │  ├─ CONTAINS TEXT (APEX, 99SPSW, "Apex vertebra"), (UPPER-END ...), (LOWER-END ...)
//! │  ├─ CONTAINS NUM  (COBB-ANGLE, 99SPSW, "Cobb angle") in (deg, UCUM, "degree")
//! │  └─ CONTAINS NUM  (SPINOUS-ANGLE, 99SPSW, "Spinous process line angle") in deg, when measured
//! └─ CONTAINS TEXT  (121071, DCM, "Finding") "No curve of 5° or more", when there is none
//! ```
//! Concepts with no standard code are in the local scheme `99SPSW` (PS3.16 8.2: a private coding
//! scheme designator starts with "99"). The patient and study attributes are copied from the
//! coronal image's object, so the SR files into the same study with the same identifiers.
use dicom_core::value::DataSetSequence;
use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::InMemDicomObject;

/// Comprehensive SR Storage.
pub const SOP_CLASS_COMPREHENSIVE_SR: &str = uids::COMPREHENSIVE_SR_STORAGE;

/// The local coding scheme of spinesweep's concepts.
pub const LOCAL_SCHEME: &str = "99SPSW";

/// A coded concept: (value, scheme, meaning).
pub type Code = (&'static str, &'static str, &'static str);

pub const REPORT: Code = ("126000", "DCM", "Imaging Measurement Report");
pub const MEASUREMENT_GROUP: Code = ("125007", "DCM", "Measurement Group");
pub const COMMENT: Code = ("121106", "DCM", "Comment");
pub const TRACKING_ID: Code = ("112039", "DCM", "Tracking Identifier");
pub const FINDING: Code = ("121071", "DCM", "Finding");
pub const SCOLIOSIS: Code = ("298382003", "SCT", "Scoliosis deformity of spine");
pub const LATERALITY: Code = ("272741003", "SCT", "Laterality");
pub const RIGHT: Code = ("24028007", "SCT", "Right");
pub const LEFT: Code = ("7771000", "SCT", "Left");
pub const CURVE_REGION: Code = ("CURVE-REGION", LOCAL_SCHEME, "Curve region");
pub const APEX: Code = ("APEX", LOCAL_SCHEME, "Apex vertebra");
pub const UPPER_END: Code = ("UPPER-END", LOCAL_SCHEME, "Upper end vertebra");
pub const LOWER_END: Code = ("LOWER-END", LOCAL_SCHEME, "Lower end vertebra");
pub const COBB_ANGLE: Code = ("COBB-ANGLE", LOCAL_SCHEME, "Cobb angle");
pub const SPINOUS_ANGLE: Code = ("SPINOUS-ANGLE", LOCAL_SCHEME, "Spinous process line angle");
/// UCUM's degree of plane angle.
pub const DEGREE: Code = ("deg", "UCUM", "degree");

/// One measured curve, as the results record it (`kind`, `apex`, `angle_deg`, `side`, the end
/// vertebrae; `spinous_angle_deg` where the measurement gives it).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct SrCurve {
    pub kind: String,
    pub apex: String,
    pub angle_deg: f64,
    pub side: String,
    #[serde(default)]
    pub spinous_angle_deg: Option<f64>,
    #[serde(default)]
    pub lower_end: Option<EndLevel>,
    #[serde(default)]
    pub upper_end: Option<EndLevel>,
}

#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct EndLevel {
    pub level: String,
}

/// An instance the report refers to (its evidence).
#[derive(Debug, Clone)]
pub struct Evidence {
    pub series_uid: String,
    pub sop_class_uid: String,
    pub sop_uid: String,
}

/// What the report is made of beside the curves.
#[derive(Debug, Clone)]
pub struct SrHeader<'a> {
    /// The coronal image's object: its patient and study attributes are copied.
    pub study_source: &'a InMemDicomObject,
    pub series_uid: &'a str,
    pub sop_uid: &'a str,
    /// `YYYYMMDD`, `HHMMSS[.ffffff]`: when the measurement was made.
    pub content_date: &'a str,
    pub content_time: &'a str,
    pub evidence: &'a [Evidence],
}

/// The patient and study attributes an SR shares with the images of its study.
const STUDY_TAGS: [dicom_core::Tag; 12] = [
    tags::SPECIFIC_CHARACTER_SET,
    tags::PATIENT_NAME,
    tags::PATIENT_ID,
    tags::PATIENT_BIRTH_DATE,
    tags::PATIENT_SEX,
    tags::STUDY_INSTANCE_UID,
    tags::STUDY_DATE,
    tags::STUDY_TIME,
    tags::STUDY_ID,
    tags::ACCESSION_NUMBER,
    tags::REFERRING_PHYSICIAN_NAME,
    tags::STUDY_DESCRIPTION,
];

/// The structured report's data set (no file meta group).
pub fn curves_report(h: &SrHeader<'_>, curves: &[SrCurve]) -> Result<InMemDicomObject, String> {
    let mut obj = InMemDicomObject::new_empty();
    for tag in STUDY_TAGS {
        let e = h
            .study_source
            .element(tag)
            .map_err(|_| format!("the study's object has no {tag}"))?;
        obj.put(e.clone());
    }
    let s = |tag, vr, v: &str| DataElement::new(tag, vr, PrimitiveValue::from(v));
    for e in [
        s(tags::SOP_CLASS_UID, VR::UI, SOP_CLASS_COMPREHENSIVE_SR),
        s(tags::SOP_INSTANCE_UID, VR::UI, h.sop_uid),
        s(tags::MODALITY, VR::CS, "SR"),
        s(tags::SERIES_INSTANCE_UID, VR::UI, h.series_uid),
        s(tags::SERIES_NUMBER, VR::IS, "3"),
        s(tags::SERIES_DESCRIPTION, VR::LO, "Spinal curves measured"),
        s(tags::INSTANCE_NUMBER, VR::IS, "1"),
        s(tags::MANUFACTURER, VR::LO, "spinesweep"),
        s(tags::CONTENT_DATE, VR::DA, h.content_date),
        s(tags::CONTENT_TIME, VR::TM, h.content_time),
        s(tags::COMPLETION_FLAG, VR::CS, "COMPLETE"),
        // Not verified: a clinician signs the printed report; this document is what the machine
        // measured.
        s(tags::VERIFICATION_FLAG, VR::CS, "UNVERIFIED"),
        empty_sequence(tags::REFERENCED_PERFORMED_PROCEDURE_STEP_SEQUENCE),
        empty_sequence(tags::PERFORMED_PROCEDURE_CODE_SEQUENCE),
        sequence(
            tags::CURRENT_REQUESTED_PROCEDURE_EVIDENCE_SEQUENCE,
            evidence(h)?,
        ),
        s(tags::VALUE_TYPE, VR::CS, "CONTAINER"),
        sequence(tags::CONCEPT_NAME_CODE_SEQUENCE, vec![code_item(REPORT)]),
        s(tags::CONTINUITY_OF_CONTENT, VR::CS, "SEPARATE"),
        sequence(tags::CONTENT_SEQUENCE, content(curves)?),
    ] {
        obj.put(e);
    }
    Ok(obj)
}

fn content(curves: &[SrCurve]) -> Result<Vec<InMemDicomObject>, String> {
    let mut items = vec![text_item(
        COMMENT,
        "Estimated from a robotic freehand ultrasound scan: coronal projection of the \
         reconstructed volume, spinous-process line and vertebral features; not a radiograph.",
    )];
    if curves.is_empty() {
        items.push(text_item(FINDING, "No curve of 5° or more"));
    }
    for (i, c) in curves.iter().enumerate() {
        items.push(measurement_group(i + 1, c)?);
    }
    Ok(items)
}

fn measurement_group(n: usize, c: &SrCurve) -> Result<InMemDicomObject, String> {
    let region: Code = match c.kind.as_str() {
        "thoracic" => ("THORACIC", LOCAL_SCHEME, "Thoracic curve"),
        "thoracolumbar" => ("THORACOLUMBAR", LOCAL_SCHEME, "Thoracolumbar curve"),
        "lumbar" => ("LUMBAR", LOCAL_SCHEME, "Lumbar curve"),
        other => return Err(format!("unknown curve kind {other:?}")),
    };
    let side = match c.side.as_str() {
        "right" => RIGHT,
        "left" => LEFT,
        other => return Err(format!("unknown curve side {other:?}")),
    };
    let mut children = vec![
        text_item(TRACKING_ID, &format!("curve {n}")),
        code_content_item(FINDING, SCOLIOSIS),
        code_content_item(CURVE_REGION, region),
        code_content_item(LATERALITY, side),
        text_item(APEX, &c.apex),
    ];
    if let Some(e) = &c.upper_end {
        children.push(text_item(UPPER_END, &e.level));
    }
    if let Some(e) = &c.lower_end {
        children.push(text_item(LOWER_END, &e.level));
    }
    children.push(num_item(COBB_ANGLE, c.angle_deg, DEGREE)?);
    if let Some(spinous) = c.spinous_angle_deg {
        children.push(num_item(SPINOUS_ANGLE, spinous, DEGREE)?);
    }
    let mut group = content_item("CONTAINER", MEASUREMENT_GROUP);
    group.put(DataElement::new(
        tags::CONTINUITY_OF_CONTENT,
        VR::CS,
        PrimitiveValue::from("SEPARATE"),
    ));
    group.put(sequence(tags::CONTENT_SEQUENCE, children));
    Ok(group)
}

fn evidence(h: &SrHeader<'_>) -> Result<Vec<InMemDicomObject>, String> {
    let study_uid = h
        .study_source
        .element(tags::STUDY_INSTANCE_UID)
        .ok()
        .and_then(|e| e.to_str().ok())
        .ok_or("the study's object has no StudyInstanceUID")?
        .trim_end_matches('\0')
        .to_string();
    let mut series: Vec<(&str, Vec<InMemDicomObject>)> = Vec::new();
    for e in h.evidence {
        let sop = InMemDicomObject::from_element_iter([
            DataElement::new(
                tags::REFERENCED_SOP_CLASS_UID,
                VR::UI,
                PrimitiveValue::from(e.sop_class_uid.as_str()),
            ),
            DataElement::new(
                tags::REFERENCED_SOP_INSTANCE_UID,
                VR::UI,
                PrimitiveValue::from(e.sop_uid.as_str()),
            ),
        ]);
        match series.iter_mut().find(|(uid, _)| *uid == e.series_uid) {
            Some((_, sops)) => sops.push(sop),
            None => series.push((&e.series_uid, vec![sop])),
        }
    }
    let series_items = series
        .into_iter()
        .map(|(uid, sops)| {
            InMemDicomObject::from_element_iter([
                DataElement::new(tags::SERIES_INSTANCE_UID, VR::UI, PrimitiveValue::from(uid)),
                sequence(tags::REFERENCED_SOP_SEQUENCE, sops),
            ])
        })
        .collect();
    Ok(vec![InMemDicomObject::from_element_iter([
        DataElement::new(
            tags::STUDY_INSTANCE_UID,
            VR::UI,
            PrimitiveValue::from(study_uid),
        ),
        sequence(tags::REFERENCED_SERIES_SEQUENCE, series_items),
    ])])
}

fn sequence(tag: dicom_core::Tag, items: Vec<InMemDicomObject>) -> DataElement<InMemDicomObject> {
    DataElement::new(tag, VR::SQ, DataSetSequence::from(items))
}

fn empty_sequence(tag: dicom_core::Tag) -> DataElement<InMemDicomObject> {
    sequence(tag, Vec::new())
}

fn code_item((value, scheme, meaning): Code) -> InMemDicomObject {
    InMemDicomObject::from_element_iter([
        DataElement::new(tags::CODE_VALUE, VR::SH, PrimitiveValue::from(value)),
        DataElement::new(
            tags::CODING_SCHEME_DESIGNATOR,
            VR::SH,
            PrimitiveValue::from(scheme),
        ),
        DataElement::new(tags::CODE_MEANING, VR::LO, PrimitiveValue::from(meaning)),
    ])
}

/// A content item of `value_type` under `concept`, related to its parent by CONTAINS.
fn content_item(value_type: &str, concept: Code) -> InMemDicomObject {
    InMemDicomObject::from_element_iter([
        DataElement::new(
            tags::RELATIONSHIP_TYPE,
            VR::CS,
            PrimitiveValue::from("CONTAINS"),
        ),
        DataElement::new(tags::VALUE_TYPE, VR::CS, PrimitiveValue::from(value_type)),
        sequence(tags::CONCEPT_NAME_CODE_SEQUENCE, vec![code_item(concept)]),
    ])
}

fn text_item(concept: Code, text: &str) -> InMemDicomObject {
    let mut item = content_item("TEXT", concept);
    item.put(DataElement::new(
        tags::TEXT_VALUE,
        VR::UT,
        PrimitiveValue::from(text),
    ));
    item
}

fn code_content_item(concept: Code, value: Code) -> InMemDicomObject {
    let mut item = content_item("CODE", concept);
    item.put(sequence(
        tags::CONCEPT_CODE_SEQUENCE,
        vec![code_item(value)],
    ));
    item
}

fn num_item(concept: Code, value: f64, unit: Code) -> Result<InMemDicomObject, String> {
    if !value.is_finite() {
        return Err(format!("{} is not a number ({value})", concept.2));
    }
    // DS holds at most 16 characters.
    let text = format!("{value:.2}");
    if text.len() > 16 {
        return Err(format!(
            "{} does not fit a decimal string ({value})",
            concept.2
        ));
    }
    let measured = InMemDicomObject::from_element_iter([
        DataElement::new(tags::NUMERIC_VALUE, VR::DS, PrimitiveValue::from(text)),
        sequence(tags::MEASUREMENT_UNITS_CODE_SEQUENCE, vec![code_item(unit)]),
    ]);
    let mut item = content_item("NUM", concept);
    item.put(sequence(tags::MEASURED_VALUE_SEQUENCE, vec![measured]));
    Ok(item)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn study() -> InMemDicomObject {
        let s = |tag, vr, v: &str| DataElement::new(tag, vr, PrimitiveValue::from(v));
        InMemDicomObject::from_element_iter([
            s(tags::SPECIFIC_CHARACTER_SET, VR::CS, "ISO_IR 192"),
            s(tags::PATIENT_NAME, VR::PN, "Doe^Jane"),
            s(tags::PATIENT_ID, VR::LO, "P-1"),
            s(tags::PATIENT_BIRTH_DATE, VR::DA, "19900501"),
            s(tags::PATIENT_SEX, VR::CS, "F"),
            s(tags::STUDY_INSTANCE_UID, VR::UI, "2.25.10"),
            s(tags::STUDY_DATE, VR::DA, "20270101"),
            s(tags::STUDY_TIME, VR::TM, "101010"),
            s(tags::STUDY_ID, VR::SH, "4"),
            s(tags::ACCESSION_NUMBER, VR::SH, ""),
            s(tags::REFERRING_PHYSICIAN_NAME, VR::PN, ""),
            s(tags::STUDY_DESCRIPTION, VR::LO, "x"),
        ])
    }

    fn header<'a>(study: &'a InMemDicomObject, evidence: &'a [Evidence]) -> SrHeader<'a> {
        SrHeader {
            study_source: study,
            series_uid: "2.25.20",
            sop_uid: "2.25.21",
            content_date: "20270101",
            content_time: "101500",
            evidence,
        }
    }

    /// The text of `tag` in `obj`.
    fn text(obj: &InMemDicomObject, tag: dicom_core::Tag) -> String {
        obj.element(tag)
            .expect("element")
            .to_str()
            .expect("text")
            .trim()
            .to_string()
    }

    /// The first item of the sequence `tag` in `obj`.
    fn first(obj: &InMemDicomObject, tag: dicom_core::Tag) -> InMemDicomObject {
        obj.element(tag).expect("sequence").items().expect("items")[0].clone()
    }

    /// Every NUM content item under `obj`: (concept code, value, unit code).
    fn nums(obj: &InMemDicomObject) -> Vec<(String, String, String)> {
        let mut out = Vec::new();
        let items = obj
            .element(tags::CONTENT_SEQUENCE)
            .ok()
            .and_then(|e| e.items())
            .map(|i| i.to_vec())
            .unwrap_or_default();
        for item in &items {
            if text(item, tags::VALUE_TYPE) == "NUM" {
                let name = text(
                    &first(item, tags::CONCEPT_NAME_CODE_SEQUENCE),
                    tags::CODE_VALUE,
                );
                let mv = first(item, tags::MEASURED_VALUE_SEQUENCE);
                let unit = text(
                    &first(&mv, tags::MEASUREMENT_UNITS_CODE_SEQUENCE),
                    tags::CODE_VALUE,
                );
                out.push((name, text(&mv, tags::NUMERIC_VALUE), unit));
            }
            out.extend(nums(item));
        }
        out
    }

    #[test]
    fn each_curve_is_a_group_with_its_angles_in_ucum_degrees() {
        let study = study();
        let curves: Vec<SrCurve> = serde_json::from_value(serde_json::json!([
            {"kind": "thoracic", "apex": "T7", "angle_deg": 34.62, "side": "right",
             "lower_end": {"level": "T11", "s_mm": 1.0, "tilt_deg": 1.0},
             "upper_end": {"level": "T3", "s_mm": 1.0, "tilt_deg": 1.0}},
            {"kind": "lumbar", "apex": "L2", "angle_deg": 31.349, "side": "left",
             "spinous_angle_deg": 27.5}
        ]))
        .expect("curves");
        let sr = curves_report(&header(&study, &[]), &curves).expect("sr");
        assert_eq!(
            nums(&sr),
            vec![
                ("COBB-ANGLE".into(), "34.62".into(), "deg".into()),
                ("COBB-ANGLE".into(), "31.35".into(), "deg".into()),
                ("SPINOUS-ANGLE".into(), "27.50".into(), "deg".into()),
            ]
        );
        for tag in STUDY_TAGS {
            assert_eq!(
                sr.element(tag).expect("copied").to_str().expect("s"),
                study.element(tag).expect("there").to_str().expect("s")
            );
        }
    }

    #[test]
    fn a_spine_without_curves_says_so_and_bad_curves_are_refused() {
        let study = study();
        let sr = curves_report(&header(&study, &[]), &[]).expect("sr");
        let items = sr
            .element(tags::CONTENT_SEQUENCE)
            .expect("content")
            .items()
            .expect("items");
        let texts: Vec<String> = items
            .iter()
            .filter_map(|i| i.element(tags::TEXT_VALUE).ok())
            .map(|e| e.to_str().expect("s").to_string())
            .collect();
        assert!(texts.iter().any(|t| t.contains("No curve")), "{texts:?}");
        let bad = SrCurve {
            kind: "cervical".into(),
            apex: "C5".into(),
            angle_deg: 10.0,
            side: "right".into(),
            spinous_angle_deg: None,
            lower_end: None,
            upper_end: None,
        };
        assert!(curves_report(&header(&study, &[]), std::slice::from_ref(&bad)).is_err());
        let nan = SrCurve {
            kind: "lumbar".into(),
            angle_deg: f64::NAN,
            ..bad
        };
        assert!(curves_report(&header(&study, &[]), &[nan]).is_err());
    }
}
