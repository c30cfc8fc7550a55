"""Reads a spinesweep coronal DICOM file back with pydicom and compares it with the scan's records
and its coronal PNG (decoded with pypng, independently of spinesweep's own decoder).

    check_dicom.py FILE.dcm CORONAL.png EXPECTED.json

EXPECTED.json holds patient_id, patient_name, birth_date (YYYYMMDD), sex (DICOM code), scan_id,
pixel_spacing_mm. Prints one JSON object: the attributes read and `pixels_equal`; exits 1 with the
first mismatch on stderr.
"""
import json
import sys

import png
import pydicom


def main():
    dcm_path, png_path, expected_path = sys.argv[1:4]
    with open(expected_path) as f:
        want = json.load(f)
    ds = pydicom.dcmread(dcm_path)  # refuses a file without the DICM preamble
    width, height, rows, info = png.Reader(filename=png_path).read_flat()
    if info["planes"] != 1 or info["bitdepth"] != 8:
        fail(f"coronal PNG is not 8-bit grey: {info}")
    png_pixels = bytes(rows)
    pixel_data = bytes(ds.PixelData)[: width * height]
    got = {
        "transfer_syntax": str(ds.file_meta.TransferSyntaxUID),
        "media_sop_class": str(ds.file_meta.MediaStorageSOPClassUID),
        "sop_class_uid": str(ds.SOPClassUID),
        "sop_instance_uid": str(ds.SOPInstanceUID),
        "study_instance_uid": str(ds.StudyInstanceUID),
        "series_instance_uid": str(ds.SeriesInstanceUID),
        "patient_id": str(ds.PatientID),
        "patient_name": str(ds.PatientName),
        "birth_date": str(ds.PatientBirthDate),
        "sex": str(ds.PatientSex),
        "modality": str(ds.Modality),
        "study_id": str(ds.StudyID),
        "study_date": str(ds.StudyDate),
        "accession_number": str(ds.AccessionNumber),
        "photometric": str(ds.PhotometricInterpretation),
        "rows": int(ds.Rows),
        "columns": int(ds.Columns),
        "bits_allocated": int(ds.BitsAllocated),
        "samples_per_pixel": int(ds.SamplesPerPixel),
        "pixel_spacing_mm": [float(x) for x in ds.PixelSpacing],
        "png_size": [width, height],
        "pixels_equal": pixel_data == png_pixels,
        "pixel_data_len": len(ds.PixelData),
    }
    checks = [
        ("sop_class_uid", got["sop_class_uid"] == "1.2.840.10008.5.1.4.1.1.7"),
        ("media_sop_class", got["media_sop_class"] == got["sop_class_uid"]),
        ("sop_instance_uid", got["sop_instance_uid"].startswith("2.25.")),
        ("study_instance_uid", got["study_instance_uid"].startswith("2.25.")),
        ("series_instance_uid", got["series_instance_uid"].startswith("2.25.")),
        ("patient_id", got["patient_id"] == want["patient_id"]),
        ("patient_name", got["patient_name"] == want["patient_name"]),
        ("birth_date", got["birth_date"] == want["birth_date"]),
        ("sex", got["sex"] == want["sex"]),
        ("modality", got["modality"] == "US"),
        ("study_id", got["study_id"] == str(want["scan_id"])),
        ("study_date", len(got["study_date"]) == 8 and got["study_date"].isdigit()),
        ("accession_number", got["accession_number"] == ""),
        ("photometric", got["photometric"] == "MONOCHROME2"),
        ("rows", got["rows"] == height),
        ("columns", got["columns"] == width),
        ("bits_allocated", got["bits_allocated"] == 8),
        ("samples_per_pixel", got["samples_per_pixel"] == 1),
        (
            "pixel_spacing_mm",
            all(abs(x - want["pixel_spacing_mm"]) < 1e-3 for x in got["pixel_spacing_mm"]),
        ),
        ("pixel_data_len", got["pixel_data_len"] in (width * height, width * height + 1)),
        ("pixels_equal", got["pixels_equal"]),
    ]
    print(json.dumps(got))
    for name, ok in checks:
        if not ok:
            fail(f"{name}: read {got.get(name)!r}, expected {want.get(name)!r}")


def fail(why):
    print(f"check_dicom: {why}", file=sys.stderr)
    sys.exit(1)


if __name__ == "__main__":
    main()
