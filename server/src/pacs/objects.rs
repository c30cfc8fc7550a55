//! The three instances a scan sends to the PACS, in one study: the coronal image (the Secondary
//! Capture `coronal.dcm` downloads, the same instance), the annotated coronal image (RGB Secondary
//! Capture, its own series) and the structured report of the curves ([`super::sr`], its own
//! series). The annotated image and the report take the coronal image's patient, study and
//! equipment attributes, so the three can never disagree on who and which study they are.
use super::queue::SendUids;
use super::scu::StoreItem;
use super::sr::{self, Evidence, SrCurve, SrHeader};
use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;
use sqlx::SqlitePool;
use std::io::{BufReader, Cursor};
use std::path::Path;

/// Fresh UIDs for a send that has none yet.
pub fn fresh_uids() -> Result<SendUids, String> {
    let uid = || crate::dicom::new_uid().map_err(|e| e.to_string());
    Ok(SendUids {
        annotated_series: uid()?,
        annotated_sop: uid()?,
        sr_series: uid()?,
        sr_sop: uid()?,
    })
}

/// The scan's three instances.
pub async fn for_scan(
    db: &SqlitePool,
    data_dir: &Path,
    scan_id: i64,
    uids: &SendUids,
) -> Result<Vec<StoreItem>, String> {
    let coronal = crate::api::results::coronal_for_scan(db, data_dir, scan_id)
        .await
        .map_err(|e| format!("the coronal image: {e}"))?;
    let file = coronal
        .bytes
        .get(128..)
        .ok_or("the coronal image's file is truncated")
        .and_then(|b| dicom_object::from_reader(b).map_err(|_| "cannot read it back"))
        .map_err(|e| format!("the coronal image: {e}"))?;
    let coronal_obj = file.into_inner();
    let (annotated_png, curves_json): (Option<String>, Option<String>) =
        sqlx::query_as("SELECT annotated_png, curves FROM scan_results WHERE scan_id = ?")
            .bind(scan_id)
            .fetch_one(db)
            .await
            .map_err(|e| e.to_string())?;
    let annotated_png = annotated_png.ok_or("no annotated coronal image is recorded")?;
    let png = tokio::fs::read(data_dir.join(&annotated_png))
        .await
        .map_err(|e| format!("{annotated_png}: {e}"))?;
    let annotated = annotated_capture(&coronal_obj, &png, uids)?;
    let curves: Vec<SrCurve> = serde_json::from_str(curves_json.as_deref().unwrap_or("[]"))
        .map_err(|e| format!("the recorded curves: {e}"))?;
    let sc_class = crate::dicom::SOP_CLASS_SECONDARY_CAPTURE.to_string();
    let evidence = [
        Evidence {
            series_uid: text(&coronal_obj, tags::SERIES_INSTANCE_UID)?,
            sop_class_uid: sc_class.clone(),
            sop_uid: coronal.sop_uid.clone(),
        },
        Evidence {
            series_uid: uids.annotated_series.clone(),
            sop_class_uid: sc_class.clone(),
            sop_uid: uids.annotated_sop.clone(),
        },
    ];
    let (date, time) = crate::clock::dicom_now();
    let report = sr::curves_report(
        &SrHeader {
            study_source: &coronal_obj,
            series_uid: &uids.sr_series,
            sop_uid: &uids.sr_sop,
            content_date: &date,
            content_time: &time,
            evidence: &evidence,
        },
        &curves,
    )?;
    Ok(vec![
        StoreItem {
            sop_class_uid: sc_class.clone(),
            sop_instance_uid: coronal.sop_uid,
            dataset: coronal_obj,
        },
        StoreItem {
            sop_class_uid: sc_class,
            sop_instance_uid: uids.annotated_sop.clone(),
            dataset: annotated,
        },
        StoreItem {
            sop_class_uid: sr::SOP_CLASS_COMPREHENSIVE_SR.to_string(),
            sop_instance_uid: uids.sr_sop.clone(),
            dataset: report,
        },
    ])
}

fn text(obj: &InMemDicomObject, tag: dicom_core::Tag) -> Result<String, String> {
    obj.element(tag)
        .ok()
        .and_then(|e| e.to_str().ok())
        .map(|s| s.trim_end_matches(['\0', ' ']).to_string())
        .ok_or_else(|| format!("the coronal image has no {tag}"))
}

/// The annotated coronal image (an 8-bit RGB PNG, the coronal image scaled up by a whole factor)
/// as a Secondary Capture in the coronal image's study: its pixel module replaced, its spacing
/// divided by the scale.
pub fn annotated_capture(
    coronal: &InMemDicomObject,
    png: &[u8],
    uids: &SendUids,
) -> Result<InMemDicomObject, String> {
    let (width, height, rgb) = decode_rgb_png(png)?;
    let coronal_cols = coronal
        .element(tags::COLUMNS)
        .ok()
        .and_then(|e| e.to_int::<u16>().ok())
        .ok_or("the coronal image has no Columns")?;
    let spacing_mm = coronal
        .element(tags::PIXEL_SPACING)
        .ok()
        .and_then(|e| e.to_multi_float64().ok())
        .and_then(|v| v.first().copied())
        .ok_or("the coronal image has no PixelSpacing")?;
    let scale = width as f64 / f64::from(coronal_cols.max(1));
    let spacing = spacing_mm / scale;
    let rows = u16::try_from(height).map_err(|_| "the annotated image is too tall")?;
    let cols = u16::try_from(width).map_err(|_| "the annotated image is too wide")?;
    let mut obj = coronal.clone();
    let s = |tag, vr, v: &str| DataElement::new(tag, vr, PrimitiveValue::from(v));
    let us = |tag, v: u16| DataElement::new(tag, VR::US, PrimitiveValue::from(v));
    let mut pixels = rgb;
    if pixels.len() % 2 == 1 {
        pixels.push(0);
    }
    for e in [
        s(tags::SOP_INSTANCE_UID, VR::UI, &uids.annotated_sop),
        s(tags::SERIES_INSTANCE_UID, VR::UI, &uids.annotated_series),
        s(tags::SERIES_NUMBER, VR::IS, "2"),
        s(
            tags::SERIES_DESCRIPTION,
            VR::LO,
            "Coronal projection with the measured curves",
        ),
        s(
            tags::DERIVATION_DESCRIPTION,
            VR::ST,
            "Coronal volume projection with the detected spinous-process line, end vertebrae and angles drawn on it",
        ),
        s(tags::BURNED_IN_ANNOTATION, VR::CS, "YES"),
        us(tags::SAMPLES_PER_PIXEL, 3),
        s(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "RGB"),
        us(tags::PLANAR_CONFIGURATION, 0),
        us(tags::ROWS, rows),
        us(tags::COLUMNS, cols),
        s(
            tags::PIXEL_SPACING,
            VR::DS,
            &format!("{spacing:.4}\\{spacing:.4}"),
        ),
        DataElement::new(tags::PIXEL_DATA, VR::OB, PrimitiveValue::from(pixels)),
    ] {
        obj.put(e);
    }
    Ok(obj)
}

/// Decodes an 8-bit RGB PNG: `(width, height, pixels)`.
fn decode_rgb_png(bytes: &[u8]) -> Result<(usize, usize, Vec<u8>), String> {
    let dec = png::Decoder::new(BufReader::new(Cursor::new(bytes)));
    let mut reader = dec.read_info().map_err(|e| e.to_string())?;
    let info = reader.info();
    if info.color_type != png::ColorType::Rgb || info.bit_depth != png::BitDepth::Eight {
        return Err(format!(
            "the annotated image is not 8-bit RGB ({:?}, {:?})",
            info.color_type, info.bit_depth
        ));
    }
    let (w, h) = (info.width as usize, info.height as usize);
    let size = reader
        .output_buffer_size()
        .ok_or("the annotated image is too large")?;
    let mut buf = vec![0; size];
    reader.next_frame(&mut buf).map_err(|e| e.to_string())?;
    buf.truncate(w * h * 3);
    Ok((w, h, buf))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_annotated_image_keeps_the_study_and_scales_the_spacing() {
        let grey = vec![0u8; 4 * 2];
        let coronal = crate::dicom::coronal_secondary_capture(&crate::dicom::CoronalDicom {
            patient_name: "Doe^Jane",
            patient_id: "P-1",
            birth_date: Some("1990-05-01"),
            sex: Some("female"),
            study_datetime: "2027-01-01T10:00:00Z",
            scan_id: 3,
            study_uid: "2.25.1",
            series_uid: "2.25.2",
            sop_uid: "2.25.3",
            width: 4,
            height: 2,
            pixels: &grey,
            pixel_spacing_mm: 0.5,
        })
        .expect("coronal");
        let coronal = dicom_object::from_reader(&coronal[128..])
            .expect("reads")
            .into_inner();
        let rgb: Vec<u8> = (0..8 * 4 * 3).map(|i| i as u8).collect();
        let png = control::recon::image::encode_png(8, 4, 3, &rgb, true).expect("png");
        let uids = SendUids {
            annotated_series: "2.25.4".into(),
            annotated_sop: "2.25.5".into(),
            sr_series: "2.25.6".into(),
            sr_sop: "2.25.7".into(),
        };
        let a = annotated_capture(&coronal, &png, &uids).expect("annotated");
        let get = |tag| {
            a.element(tag)
                .expect("there")
                .to_str()
                .expect("text")
                .to_string()
        };
        assert_eq!(get(tags::STUDY_INSTANCE_UID), "2.25.1");
        assert_eq!(get(tags::PATIENT_ID), "P-1");
        assert_eq!(get(tags::SOP_INSTANCE_UID), "2.25.5");
        assert_eq!(get(tags::PHOTOMETRIC_INTERPRETATION), "RGB");
        assert_eq!(get(tags::PIXEL_SPACING), "0.2500\\0.2500");
        let px = a
            .element(tags::PIXEL_DATA)
            .expect("pixels")
            .to_bytes()
            .expect("bytes");
        assert_eq!(&px[..], &rgb[..]);
    }
}
