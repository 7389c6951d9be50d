"""Generator (runs in .venv-gen): a classic CT series and an RT Structure Set written with pydicom from contours
given in patient millimetres.

    python rtstruct.py FOLDER

FOLDER holds ``spec.json`` written by the test: the series geometry as for dicom_seg.py ("shape", "row", "col",
"ps", "step", "origin"; slice k at origin + k * step * (row x col)) and
  "rois": [{"number", "name", "color": [r, g, b] or null, "contours": [{"type", "points": [[x, y, z], ...],
            "slice": k or null (the Contour Image reference)}]}],
  "refs": "scan" (default) | "other" (a different study / series / frame of reference) | "for-only" (the scan's
          frame of reference, another series), "sop_class": optional override (a wrong class).
Writes FOLDER/ct/ (unless "no_ct") and FOLDER/rtstruct.dcm; prints the UIDs as JSON.
"""
import json
import sys
from pathlib import Path

from pydicom.dataset import Dataset
from pydicom.sequence import Sequence
from pydicom.uid import generate_uid
from pydicom.valuerep import format_number_as_ds

sys.path.insert(0, str(Path(__file__).parent))
from dicom_common import new_instance  # noqa: E402
from dicom_seg import write_ct  # noqa: E402

RTSTRUCT = "1.2.840.10008.5.1.4.1.1.481.3"


def ds_list(vals):
    return [format_number_as_ds(float(v)) for v in vals]


def main(folder):
    folder = Path(folder)
    spec = json.loads((folder / "spec.json").read_text())
    cts = write_ct(folder / "ct", spec)
    ct0 = cts[0]
    refs = spec.get("refs", "scan")
    study, series, frame = ct0.StudyInstanceUID, ct0.SeriesInstanceUID, ct0.FrameOfReferenceUID
    sops = [d.SOPInstanceUID for d in cts]
    if refs == "other":
        study, series, frame = generate_uid(), generate_uid(), generate_uid()
        sops = [generate_uid() for _ in cts]
    elif refs == "for-only":
        series = generate_uid()
        sops = [generate_uid() for _ in cts]

    ds = new_instance(spec.get("sop_class", RTSTRUCT))
    ds.PatientName, ds.PatientID = ct0.PatientName, ct0.PatientID
    ds.StudyInstanceUID, ds.SeriesInstanceUID = study, generate_uid()
    ds.Modality, ds.SeriesNumber, ds.InstanceNumber = "RTSTRUCT", 200, 1
    ds.StructureSetLabel, ds.StructureSetDate, ds.StructureSetTime = "phantom", "20261218", "120000"
    ds.Manufacturer = "Fabrica tests"

    ci_all = []
    for u in sops:
        c = Dataset()
        c.ReferencedSOPClassUID, c.ReferencedSOPInstanceUID = ct0.SOPClassUID, u
        ci_all.append(c)
    se = Dataset()
    se.SeriesInstanceUID = series
    se.ContourImageSequence = Sequence(ci_all)
    st = Dataset()
    st.ReferencedSOPClassUID = "1.2.840.10008.3.1.2.3.1"
    st.ReferencedSOPInstanceUID = study
    st.RTReferencedSeriesSequence = Sequence([se])
    fr = Dataset()
    fr.FrameOfReferenceUID = frame
    fr.RTReferencedStudySequence = Sequence([st])
    ds.ReferencedFrameOfReferenceSequence = Sequence([fr])

    ss, rc, obs = [], [], []
    for r in spec["rois"]:
        s = Dataset()
        s.ROINumber, s.ReferencedFrameOfReferenceUID, s.ROIName = r["number"], frame, r["name"]
        s.ROIGenerationAlgorithm = "MANUAL"
        ss.append(s)
        c = Dataset()
        c.ReferencedROINumber = r["number"]
        if r.get("color") is not None:
            c.ROIDisplayColor = [int(v) for v in r["color"]]
        cs = []
        for n, ct in enumerate(r["contours"]):
            d = Dataset()
            d.ContourNumber = n + 1
            d.ContourGeometricType = ct["type"]
            d.NumberOfContourPoints = len(ct["points"])
            d.ContourData = ds_list([v for pt in ct["points"] for v in pt])
            if ct.get("slice") is not None:
                im = Dataset()
                im.ReferencedSOPClassUID, im.ReferencedSOPInstanceUID = ct0.SOPClassUID, sops[ct["slice"]]
                d.ContourImageSequence = Sequence([im])
            cs.append(d)
        if cs:
            c.ContourSequence = Sequence(cs)
        rc.append(c)
        o = Dataset()
        o.ObservationNumber, o.ReferencedROINumber = r["number"], r["number"]
        o.RTROIInterpretedType, o.ROIInterpreter = "ORGAN", ""
        obs.append(o)
    ds.StructureSetROISequence = Sequence(ss)
    ds.ROIContourSequence = Sequence(rc)
    ds.RTROIObservationsSequence = Sequence(obs)
    ds.save_as(str(folder / "rtstruct.dcm"), enforce_file_format=True)
    print(json.dumps({"series_uid": ct0.SeriesInstanceUID, "frame_of_reference_uid": ct0.FrameOfReferenceUID,
                      "referenced_series_uid": series, "referenced_frame_of_reference_uid": frame}))


if __name__ == "__main__":
    main(sys.argv[1])
