"""Generator (runs in .venv-gen): a classic CT series and DICOM SEG files made by highdicom from known masks.

    python dicom_seg.py FOLDER

FOLDER holds ``spec.json`` and ``masks.npy`` written by the test:
  spec: {"shape": [nz, ny, nx], "row": [3], "col": [3], "ps": [row spacing, column spacing], "step": mm,
         "origin": [3], "segments": [{"label", "lab": [L16, a16, b16] or null, "rgb": [r, g, b] 0..255 (optional)}],
         "segs": [{"name": file name, "type": "BINARY" | "FRACTIONAL" | "LABELMAP", "max": 255, "ts": "RLE" | "J2K",
                   "omit_empty": true, "source_slices": [k, ...] or null (all)}]}
  masks.npy: (nseg, nz, ny, nx) float in 0..1 (BINARY / LABELMAP: > 0 is in; FRACTIONAL: the fraction)
Slice k of the series (file CT####.dcm, InstanceNumber k+1) sits at origin + k * step * (row x col), so the
extension's reader stacks it as index k. Writes FOLDER/ct/ and FOLDER/<name>.dcm per SEG and prints a JSON
summary (UIDs, the CIELab values as written).
"""
import json
import sys
from pathlib import Path

import numpy as np
from pydicom.sr.codedict import codes
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, JPEG2000Lossless, RLELossless, generate_uid

from dicom_common import new_instance


def write_ct(folder, spec):
    folder.mkdir(parents=True, exist_ok=True)
    nz, ny, nx = spec["shape"]
    row, col = np.array(spec["row"], float), np.array(spec["col"], float)
    normal = np.cross(row, col)
    study, series, frame = generate_uid(), generate_uid(), generate_uid()
    out = []
    rng = np.random.default_rng(0)
    for k in range(nz):
        ds = new_instance(CTImageStorage)
        ds.PatientName, ds.PatientID, ds.PatientBirthDate, ds.PatientSex = "Phantom^SEG", "SEG001", "", "O"
        ds.StudyInstanceUID, ds.SeriesInstanceUID, ds.FrameOfReferenceUID = study, series, frame
        ds.StudyDate, ds.StudyTime, ds.StudyID, ds.AccessionNumber = "20261218", "120000", "1", ""
        ds.ReferringPhysicianName = ""
        ds.Modality, ds.SeriesDescription, ds.SeriesNumber, ds.InstanceNumber = "CT", "seg phantom", 1, k + 1
        ds.Manufacturer = "Fabrica tests"
        ds.PositionReferenceIndicator = ""
        ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL"]
        ds.Rows, ds.Columns = ny, nx
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
        ds.ImagePositionPatient = [round(float(v), 6) for v in np.array(spec["origin"]) + k * spec["step"] * normal]
        ds.ImageOrientationPatient = [float(v) for v in (*row, *col)]
        ds.PixelSpacing = [float(spec["ps"][0]), float(spec["ps"][1])]
        ds.SliceThickness = spec["step"]
        ds.RescaleSlope, ds.RescaleIntercept = 1, -1024
        ds.PixelData = rng.integers(0, 2000, (ny, nx)).astype("<i2").tobytes()
        ds.save_as(str(folder / f"CT{k:04d}.dcm"), enforce_file_format=True)
        out.append(ds)
    return out


def main(folder):
    import highdicom as hd
    folder = Path(folder)
    spec = json.loads((folder / "spec.json").read_text())
    masks = np.load(folder / "masks.npy")
    cts = write_ct(folder / "ct", spec)
    summary = {"series_uid": cts[0].SeriesInstanceUID, "frame_of_reference_uid": cts[0].FrameOfReferenceUID,
               "study_uid": cts[0].StudyInstanceUID, "sop_instance_uids": [d.SOPInstanceUID for d in cts],
               "segs": {}}
    descs = []
    for n, s in enumerate(spec["segments"]):
        if s.get("rgb"):     # highdicom's own sRGB -> CIELab encoding (D65, like pixelmed and dcmtk)
            col = hd.color.CIELabColor.from_rgb(*s["rgb"])
        else:
            col = hd.color.CIELabColor.from_dicom_value(tuple(s["lab"])) if s.get("lab") else None
        descs.append(hd.seg.SegmentDescription(
            segment_number=n + 1, segment_label=s["label"],
            segmented_property_category=codes.SCT.Tissue, segmented_property_type=codes.SCT.Tissue,
            algorithm_type=hd.seg.SegmentAlgorithmTypeValues.MANUAL, display_color=col))
    for g in spec["segs"]:
        src = cts if g.get("source_slices") is None else [cts[k] for k in g["source_slices"]]
        m = masks if g.get("source_slices") is None else masks[:, g["source_slices"]]
        if g["type"] == "FRACTIONAL":
            arr = np.moveaxis(m.astype(np.float32), 0, -1)          # (frames, rows, cols, segments)
        elif g["type"] == "LABELMAP":
            arr = np.zeros(m.shape[1:], np.uint8)
            for n in range(m.shape[0]):
                arr[m[n] > 0] = n + 1
        else:
            arr = np.moveaxis(m > 0, 0, -1)
        seg = hd.seg.Segmentation(
            source_images=src, pixel_array=arr, segmentation_type=g["type"], segment_descriptions=descs,
            series_instance_uid=generate_uid(), series_number=100, sop_instance_uid=generate_uid(),
            instance_number=1, manufacturer="Fabrica tests", manufacturer_model_name="gen/dicom_seg.py",
            software_versions="1", device_serial_number="1", max_fractional_value=g.get("max", 255),
            omit_empty_frames=g.get("omit_empty", True),
            transfer_syntax_uid={"RLE": RLELossless, "J2K": JPEG2000Lossless}.get(g.get("ts"), ExplicitVRLittleEndian))
        seg.save_as(str(folder / g["name"]))
        summary["segs"][g["name"]] = {
            "n_frames": int(seg.NumberOfFrames), "sop_class": str(seg.SOPClassUID),
            "lab": [list(map(int, d.RecommendedDisplayCIELabValue)) if "RecommendedDisplayCIELabValue" in d
                    else None for d in seg.SegmentSequence]}
    print(json.dumps(summary))


if __name__ == "__main__":
    main(sys.argv[1])
