"""Reads a DICOM Structured Report with pydicom (independently of spinesweep's DICOM code) and
prints one JSON object: the SOP class, the patient and study identifiers, the document's title and
every NUM content item of the tree with its concept, value and units, grouped by measurement group.

    read_sr.py FILE.dcm

Exits 1 with the reason on stderr when the file is not a well-formed SR content tree (a content
item without its value type or concept name, a NUM without units).
"""
import json
import sys

import pydicom


def code(seq):
    if seq is None or len(seq) != 1:
        fail(f"a code sequence must hold one item, got {seq!r}")
    c = seq[0]
    return {"value": str(c.CodeValue), "scheme": str(c.CodingSchemeDesignator),
            "meaning": str(c.CodeMeaning)}


def item_of(node):
    if "ValueType" not in node or "ConceptNameCodeSequence" not in node:
        fail("a content item without ValueType or ConceptNameCodeSequence")
    out = {"type": str(node.ValueType), "concept": code(node.ConceptNameCodeSequence)}
    if node.ValueType == "NUM":
        mv = node.MeasuredValueSequence
        if len(mv) != 1 or "MeasurementUnitsCodeSequence" not in mv[0]:
            fail("a NUM without a measured value and its units")
        out["value"] = float(mv[0].NumericValue)
        out["units"] = code(mv[0].MeasurementUnitsCodeSequence)
    elif node.ValueType == "TEXT":
        out["text"] = str(node.TextValue)
    elif node.ValueType == "CODE":
        out["code"] = code(node.ConceptCodeSequence)
    if "ContentSequence" in node:
        out["children"] = [item_of(c) for c in node.ContentSequence]
        for c in node.ContentSequence:
            if "RelationshipType" not in c:
                fail("a child content item without RelationshipType")
    return out


def main():
    ds = pydicom.dcmread(sys.argv[1])
    root = item_of(ds)
    if root["type"] != "CONTAINER":
        fail("the root content item is not a CONTAINER")
    groups = []
    for child in root.get("children", []):
        if child["type"] == "CONTAINER":
            groups.append(child.get("children", []))
    print(json.dumps({
        "sop_class_uid": str(ds.SOPClassUID),
        "sop_instance_uid": str(ds.SOPInstanceUID),
        "modality": str(ds.Modality),
        "patient_id": str(ds.PatientID),
        "study_instance_uid": str(ds.StudyInstanceUID),
        "title": root["concept"],
        "groups": groups,
    }))


def fail(msg):
    print(msg, file=sys.stderr)
    sys.exit(1)


if __name__ == "__main__":
    main()
