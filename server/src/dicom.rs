//! DICOM export (issue 11): a scan's coronal image as a Secondary Capture Image object
//! (SOP class 1.2.840.10008.5.1.4.1.1.7), 8-bit MONOCHROME2, written with dicom-rs as a Part 10
//! file (Explicit VR Little Endian).
//!
//! - Patient: name and ID (the record's pseudonym) from the patient record, birth date, sex
//!   (`female`/`male`/`other` → `F`/`M`/`O`; `unknown` → empty, as type 2 allows).
//! - Study: StudyInstanceUID, StudyDate/StudyTime from the scan's start (UTC, as recorded),
//!   StudyID the scan's id, AccessionNumber and ReferringPhysicianName empty (no order system).
//! - Series: SeriesInstanceUID, Modality `US`. Modality is "the type of equipment that originally
//!   acquired the data used to create the images in this Series": the coronal image is made from
//!   ultrasound frames, so `US` (not `OT`) tells a PACS worklist and a reader what the image is,
//!   while ConversionType `WSD` and ImageType `DERIVED\SECONDARY` say it is a derived capture.
//! - Image: the pixels of `coronal.png` exactly (seen from behind: head up, the patient's right on
//!   the right, hence PatientOrientation `R\F`), PixelSpacing from the reconstruction's voxel
//!   size.
//!
//! UIDs are `2.25.<a random 128-bit UUID as a decimal integer>` (ITU-T X.667 / DICOM PS3.5 B.2:
//! no registered root needed). A scan's three UIDs are drawn at its first export and kept in
//! `scan_results`, so every export of a scan is the same instance.
//!
//! This module only encodes; `api::results::coronal_for_scan` gathers a scan's object
//! from the records.
use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};

/// The SOP class of the coronal image: Secondary Capture Image Storage.
pub const SOP_CLASS_SECONDARY_CAPTURE: &str = uids::SECONDARY_CAPTURE_IMAGE_STORAGE;

/// What goes into the coronal image's object.
#[derive(Debug, Clone)]
pub struct CoronalDicom<'a> {
    pub patient_name: &'a str,
    pub patient_id: &'a str,
    /// `YYYY-MM-DD`, if known.
    pub birth_date: Option<&'a str>,
    /// `female`, `male`, `other` or `unknown`.
    pub sex: Option<&'a str>,
    /// The scan's start, `YYYY-MM-DDTHH:MM:SS[.fff]Z`.
    pub study_datetime: &'a str,
    pub scan_id: i64,
    pub study_uid: &'a str,
    pub series_uid: &'a str,
    pub sop_uid: &'a str,
    pub width: usize,
    pub height: usize,
    /// Row-major, `width × height`.
    pub pixels: &'a [u8],
    pub pixel_spacing_mm: f64,
}

/// A new UID `2.25.<random UUID v4 as an integer>`.
pub fn new_uid() -> Result<String, getrandom::Error> {
    let mut b = [0u8; 16];
    getrandom::fill(&mut b)?;
    // RFC 4122 version 4 (random) and variant bits.
    b[6] = (b[6] & 0x0f) | 0x40;
    b[8] = (b[8] & 0x3f) | 0x80;
    Ok(format!("2.25.{}", u128::from_be_bytes(b)))
}

/// `YYYY-MM-DD...` → `YYYYMMDD`; `None` if it is not a date.
fn dicom_date(iso: &str) -> Option<String> {
    let d = iso.get(..10)?;
    let parts: Vec<&str> = d.split('-').collect();
    let ok = parts.len() == 3
        && parts[0].len() == 4
        && parts[1].len() == 2
        && parts[2].len() == 2
        && parts.iter().all(|p| p.bytes().all(|c| c.is_ascii_digit()));
    ok.then(|| parts.concat())
}

/// `...THH:MM:SS[.fff]...` → `HHMMSS[.fff]`.
fn dicom_time(iso: &str) -> Option<String> {
    let t = iso.split('T').nth(1)?.trim_end_matches('Z');
    let (hms, frac) = t.split_once('.').unwrap_or((t, ""));
    let hms: String = hms.split(':').collect();
    if hms.len() != 6 || !hms.bytes().all(|c| c.is_ascii_digit()) {
        return None;
    }
    let frac: String = frac
        .chars()
        .take_while(char::is_ascii_digit)
        .take(6)
        .collect();
    Some(if frac.is_empty() {
        hms
    } else {
        format!("{hms}.{frac}")
    })
}

fn dicom_sex(sex: Option<&str>) -> &'static str {
    match sex {
        Some("female") => "F",
        Some("male") => "M",
        Some("other") => "O",
        _ => "",
    }
}

/// A Part 10 file of a patient's object with the name replaced by the pseudonym and the birth
/// date removed (PatientIdentityRemoved YES, PS3.15 E): what a read-only API key gets unless it
/// was created with `--phi`.
pub fn pseudonymised(file: &[u8], pseudonym: &str) -> Result<Vec<u8>, String> {
    let body = file.get(128..).ok_or("not a DICOM Part 10 file")?;
    let mut obj = dicom_object::from_reader(body).map_err(|e| e.to_string())?;
    let s = |tag, vr, v: &str| DataElement::new(tag, vr, PrimitiveValue::from(v));
    for e in [
        s(tags::PATIENT_NAME, VR::PN, pseudonym),
        s(tags::PATIENT_BIRTH_DATE, VR::DA, ""),
        s(tags::PATIENT_IDENTITY_REMOVED, VR::CS, "YES"),
        s(
            tags::DEIDENTIFICATION_METHOD,
            VR::LO,
            "spinesweep: name replaced by the pseudonym, birth date removed",
        ),
    ] {
        obj.put(e);
    }
    let mut out = Vec::with_capacity(file.len());
    obj.write_all(&mut out).map_err(|e| e.to_string())?;
    Ok(out)
}

/// The coronal image as a DICOM Part 10 file.
pub fn coronal_secondary_capture(c: &CoronalDicom<'_>) -> Result<Vec<u8>, String> {
    if c.pixels.len() != c.width * c.height || c.width == 0 || c.height == 0 {
        return Err(format!(
            "{} pixels for a {}×{} image",
            c.pixels.len(),
            c.width,
            c.height
        ));
    }
    let rows = u16::try_from(c.height).map_err(|_| "the image is too tall for DICOM")?;
    let cols = u16::try_from(c.width).map_err(|_| "the image is too wide for DICOM")?;
    let date = dicom_date(c.study_datetime).unwrap_or_default();
    let time = dicom_time(c.study_datetime).unwrap_or_default();
    let spacing = format!("{:.4}\\{:.4}", c.pixel_spacing_mm, c.pixel_spacing_mm);
    let s = |tag, vr, v: &str| DataElement::new(tag, vr, PrimitiveValue::from(v));
    let mut pixel_data = c.pixels.to_vec();
    if pixel_data.len() % 2 == 1 {
        pixel_data.push(0); // OB values have even length
    }
    let obj = InMemDicomObject::from_element_iter([
        s(tags::SPECIFIC_CHARACTER_SET, VR::CS, "ISO_IR 192"),
        s(tags::IMAGE_TYPE, VR::CS, "DERIVED\\SECONDARY"),
        s(tags::SOP_CLASS_UID, VR::UI, SOP_CLASS_SECONDARY_CAPTURE),
        s(tags::SOP_INSTANCE_UID, VR::UI, c.sop_uid),
        s(tags::STUDY_DATE, VR::DA, &date),
        s(tags::CONTENT_DATE, VR::DA, &date),
        s(tags::STUDY_TIME, VR::TM, &time),
        s(tags::CONTENT_TIME, VR::TM, &time),
        s(tags::ACCESSION_NUMBER, VR::SH, ""),
        s(tags::MODALITY, VR::CS, "US"),
        s(tags::CONVERSION_TYPE, VR::CS, "WSD"),
        s(tags::MANUFACTURER, VR::LO, "spinesweep"),
        s(tags::REFERRING_PHYSICIAN_NAME, VR::PN, ""),
        s(
            tags::STUDY_DESCRIPTION,
            VR::LO,
            "Robotic ultrasound scan of the spine",
        ),
        s(
            tags::SERIES_DESCRIPTION,
            VR::LO,
            "Coronal volume projection (laminae slab)",
        ),
        s(
            tags::DERIVATION_DESCRIPTION,
            VR::ST,
            "Freehand 3D reconstruction of the tracked sweep frames, projected in a depth slab following the spinous processes",
        ),
        s(tags::PATIENT_NAME, VR::PN, c.patient_name),
        s(tags::PATIENT_ID, VR::LO, c.patient_id),
        s(
            tags::PATIENT_BIRTH_DATE,
            VR::DA,
            &c.birth_date.and_then(dicom_date).unwrap_or_default(),
        ),
        s(tags::PATIENT_SEX, VR::CS, dicom_sex(c.sex)),
        s(tags::BODY_PART_EXAMINED, VR::CS, "SPINE"),
        s(tags::STUDY_INSTANCE_UID, VR::UI, c.study_uid),
        s(tags::SERIES_INSTANCE_UID, VR::UI, c.series_uid),
        s(tags::STUDY_ID, VR::SH, &c.scan_id.to_string()),
        s(tags::SERIES_NUMBER, VR::IS, "1"),
        s(tags::INSTANCE_NUMBER, VR::IS, "1"),
        s(tags::PATIENT_ORIENTATION, VR::CS, "R\\F"),
        DataElement::new(tags::SAMPLES_PER_PIXEL, VR::US, PrimitiveValue::from(1u16)),
        s(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2"),
        DataElement::new(tags::ROWS, VR::US, PrimitiveValue::from(rows)),
        DataElement::new(tags::COLUMNS, VR::US, PrimitiveValue::from(cols)),
        s(tags::PIXEL_SPACING, VR::DS, &spacing),
        DataElement::new(tags::BITS_ALLOCATED, VR::US, PrimitiveValue::from(8u16)),
        DataElement::new(tags::BITS_STORED, VR::US, PrimitiveValue::from(8u16)),
        DataElement::new(tags::HIGH_BIT, VR::US, PrimitiveValue::from(7u16)),
        DataElement::new(
            tags::PIXEL_REPRESENTATION,
            VR::US,
            PrimitiveValue::from(0u16),
        ),
        DataElement::new(tags::PIXEL_DATA, VR::OB, PrimitiveValue::from(pixel_data)),
    ]);
    let file = obj
        .with_meta(FileMetaTableBuilder::new().transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN))
        .map_err(|e| e.to_string())?;
    let mut out = Vec::with_capacity(c.pixels.len() + 4096);
    file.write_all(&mut out).map_err(|e| e.to_string())?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uids_are_2_25_integers_of_at_most_64_characters() {
        let a = new_uid().expect("uid");
        let b = new_uid().expect("uid");
        assert_ne!(a, b);
        for u in [&a, &b] {
            assert!(u.starts_with("2.25."), "{u}");
            assert!(u.len() <= 64, "{u}");
            let n: u128 = u[5..].parse().expect("an integer");
            assert_eq!((n >> 76) & 0xf, 4, "a version-4 UUID: {u}");
        }
    }

    #[test]
    fn dates_and_times_take_the_dicom_forms() {
        assert_eq!(dicom_date("1990-05-01").as_deref(), Some("19900501"));
        assert_eq!(
            dicom_date("2026-12-14T03:40:12.123Z").as_deref(),
            Some("20261214")
        );
        assert_eq!(dicom_date("14/12/2026"), None);
        assert_eq!(
            dicom_time("2026-12-14T03:40:12.123Z").as_deref(),
            Some("034012.123")
        );
        assert_eq!(
            dicom_time("2026-12-14T03:40:12Z").as_deref(),
            Some("034012")
        );
        assert_eq!(dicom_time("2026-12-14"), None);
        assert_eq!(dicom_sex(Some("unknown")), "");
        assert_eq!(dicom_sex(Some("female")), "F");
    }

    #[test]
    fn a_mismatched_pixel_count_is_refused() {
        let c = CoronalDicom {
            patient_name: "A",
            patient_id: "P",
            birth_date: None,
            sex: None,
            study_datetime: "2026-12-14T03:40:12Z",
            scan_id: 1,
            study_uid: "2.25.1",
            series_uid: "2.25.2",
            sop_uid: "2.25.3",
            width: 3,
            height: 2,
            pixels: &[0; 5],
            pixel_spacing_mm: 0.5,
        };
        assert!(coronal_secondary_capture(&c).is_err());
        let ok = CoronalDicom {
            pixels: &[0, 1, 2, 3, 4, 5],
            ..c
        };
        let bytes = coronal_secondary_capture(&ok).expect("dicom");
        assert_eq!(&bytes[128..132], b"DICM");
    }
}
