"""Generator + oracle for tests/test_dicom_enhanced.py and tests/test_dicomdir.py (runs in .venv-gen).

    classic OUT [--modality CT|MR] [--frames T]   a classic series (one file per slice, shuffled names; with T > 1
                                                  T temporal positions in one series, for the 4D case)
    enhanced CLASSIC_DIR OUT_FILE                 highdicom's Legacy Converted Enhanced CT/MR of that series
    variant ENH_FILE OUT_FILE KIND                a real enhanced file edited with pydicom: KIND is one of
                                                  spacing (frame 3's Pixel Measures differ), missing (a middle
                                                  frame dropped), uneven, temporal (2 time points), stacks
                                                  (2 stacks: the volume and a second, shifted copy), perframe
                                                  (every group per frame, none shared), truncated, orientation
                                                  (frame 5 tilted), moved (temporal, the second time point 1 mm
                                                  off), nframes (NumberOfFrames one too many), split
                                                  (two files of one series: OUT_FILE and OUT_FILE's _b.dcm), size
                                                  (split, the second file one column narrower), singles (one
                                                  single-frame enhanced file per slice: OUT_FILE's _1 .. _7.dcm)
    pydicom OUT_DIR                               copy pydicom's enhanced test files (pydicom-data) there
    oracle FILE_OR_DIR OUT.npz                    SimpleITK (GDCM) reads it: array (k, j, i), affine LPS
    dcm2niix FILE_OR_DIR OUT.npz                  dcm2niix converts it to NIfTI; nibabel reads that (LPS)
    corpus OUT_DIR                                all of the above for the tests, once: classic/ (CT), enhanced.dcm,
                                                  variants/<kind>.dcm, pydicom/, oracle/<name>.npz (SimpleITK),
                                                  dcm2niix/<name>.npz, disc/ (DICOMDIR copy of classic + enhanced
                                                  + non-image objects), manifest.json
    dicomdir OUT_DIR SRC...                       a CD/DVD-style copy: pydicom FileSet (DICOMDIR, nested 8-char
                                                  names) of the files under SRC..., plus non-image objects
                                                  (SR, presentation state, RT plan, key object note)
"""
import json
import os
import random
import shutil
import sys
import warnings

import numpy as np
import pydicom
from pydicom.dataset import Dataset
from pydicom.uid import generate_uid

from dicom_common import new_instance

warnings.filterwarnings("ignore")

ROW = np.array([0.96, 0.28, 0.0])
COL = np.array([0.0, 0.0, -1.0])  # a tilted coronal-ish slab: oblique, not axis-aligned


def phantom(nz, ny, nx, t=0):
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    a = 37 * i + 101 * j + 1009 * k + 5 * ((i * j + k) % 7) + 300 * t
    return (a % 3000).astype(np.int16)


def base(ds, study, modality):
    ds.PatientName, ds.PatientID, ds.PatientBirthDate, ds.PatientSex = "Phantom^Enhanced", "FAB0019", "19700101", "O"
    ds.StudyInstanceUID, ds.StudyDate, ds.StudyTime, ds.StudyID = study, "20261218", "120000", "19"
    ds.AccessionNumber, ds.ReferringPhysicianName = "A19", ""
    ds.Modality = modality
    ds.Manufacturer = "Fabrica tests"
    ds.SeriesDate, ds.SeriesTime = "20261218", "120100"


def classic(out, modality="CT", frames=1):
    os.makedirs(out, exist_ok=True)
    nz, ny, nx = 7, 12, 16
    ps = (0.8, 0.55)  # row spacing, column spacing: anisotropic in-plane
    step = 2.5
    normal = np.cross(ROW, COL)
    origin = np.array([-40.0, 12.5, 30.0])
    study, series, frame_uid = generate_uid(), generate_uid(), generate_uid()
    sop_class = {"CT": "1.2.840.10008.5.1.4.1.1.2", "MR": "1.2.840.10008.5.1.4.1.1.4",
                 "PT": "1.2.840.10008.5.1.4.1.1.128"}[modality]
    names = []
    for t in range(frames):
        vol = phantom(nz, ny, nx, t)
        for kk in range(nz):
            ds = new_instance(sop_class)
            base(ds, study, modality)
            ds.SeriesInstanceUID, ds.SeriesNumber, ds.SeriesDescription = series, 3, f"classic {modality}"
            ds.FrameOfReferenceUID, ds.PositionReferenceIndicator = frame_uid, ""
            ds.InstanceNumber = t * nz + kk + 1
            ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL"]
            ds.ContentDate, ds.ContentTime = "20261218", f"1202{t:02d}"
            ds.AcquisitionNumber = 1
            if frames > 1:
                ds.TemporalPositionIdentifier, ds.NumberOfTemporalPositions = t + 1, frames
            ds.Rows, ds.Columns = ny, nx
            ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
            ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
            ds.ImagePositionPatient = [round(float(v), 4) for v in origin - kk * step * normal]
            ds.ImageOrientationPatient = [float(v) for v in (*ROW, *COL)]
            ds.PixelSpacing = [ps[0], ps[1]]
            ds.SliceThickness = step
            if modality == "CT":
                ds.KVP = 120
                ds.RescaleSlope, ds.RescaleIntercept, ds.RescaleType = 1, -1024, "HU"
            elif modality == "PT":  # PET: a rescale slope of its own on every slice, as scanners write them
                ds.RescaleSlope, ds.RescaleIntercept = round(0.25 * (1 + kk / 8), 6), 0
                ds.Units, ds.DecayCorrection, ds.CorrectedImage = "BQML", "START", ["ATTN", "DECY"]
                ds.SeriesType, ds.CountsSource = ["STATIC", "IMAGE"], "EMISSION"
                ds.ImageIndex = kk + 1
            else:
                ds.RescaleSlope, ds.RescaleIntercept = 0.5, 10
                ds.ScanningSequence, ds.SequenceVariant, ds.ScanOptions, ds.MRAcquisitionType = "GR", "SP", "", "3D"
                ds.RepetitionTime, ds.EchoTime, ds.EchoTrainLength, ds.MagneticFieldStrength = 8.0, 3.0, 1, 3
            ds.PixelData = vol[kk].astype("<i2").tobytes()
            names.append(ds)
    random.Random(19).shuffle(names)
    for n, ds in enumerate(names):
        ds.save_as(os.path.join(out, f"IM{n:04d}"), enforce_file_format=True)


def enhanced(src, out):
    import highdicom
    dss = [pydicom.dcmread(os.path.join(src, n)) for n in sorted(os.listdir(src))]
    dss.sort(key=lambda d: int(d.InstanceNumber))
    cls = {"CT": highdicom.legacy.LegacyConvertedEnhancedCTImage,
           "MR": highdicom.legacy.LegacyConvertedEnhancedMRImage,
           "PT": highdicom.legacy.LegacyConvertedEnhancedPETImage}[dss[0].Modality]
    enh = cls(dss, series_instance_uid=generate_uid(), series_number=dss[0].SeriesNumber + 100,
              sop_instance_uid=generate_uid(), instance_number=1)
    enh.SeriesDescription = "enhanced " + str(dss[0].Modality)
    enh.save_as(out, enforce_file_format=True)


def _frames(ds):
    return ds.pixel_array.reshape(int(ds.NumberOfFrames), int(ds.Rows), int(ds.Columns))


def _set_frames(ds, arr):
    ds.NumberOfFrames = arr.shape[0]
    ds.PixelData = np.ascontiguousarray(arr).astype(arr.dtype.newbyteorder("<")).tobytes()
    ds._pixel_array, ds._pixel_id = None, {}


def _per_frame(ds, i, name):
    """The frame's own item of the functional group ``name`` (moved out of the shared groups when needed)."""
    import copy
    fg = ds.PerFrameFunctionalGroupsSequence[i]
    if name not in fg:
        sh = ds.SharedFunctionalGroupsSequence[0]
        for f in ds.PerFrameFunctionalGroupsSequence:
            setattr(f, name, copy.deepcopy(getattr(sh, name)))
        delattr(sh, name)
    return getattr(fg, name)[0]


def variant(src, out, kind):
    import copy
    ds = pydicom.dcmread(src)
    pf = ds.PerFrameFunctionalGroupsSequence
    n = len(pf)
    if kind == "spacing":
        _per_frame(ds, 2, "PixelMeasuresSequence").PixelSpacing = [0.9, 0.55]
    elif kind == "missing":
        keep = [i for i in range(n) if i != 3]
        arr = _frames(ds)[keep]
        ds.PerFrameFunctionalGroupsSequence = [pf[i] for i in keep]
        _set_frames(ds, arr)
    elif kind == "uneven":
        p = pf[4].PlanePositionSequence[0]
        normal = np.cross(ROW, COL)
        p.ImagePositionPatient = [round(float(v), 4) for v in np.array(p.ImagePositionPatient, float) - 0.7 * normal]
    elif kind == "perframe":
        for name in list(ds.SharedFunctionalGroupsSequence[0].keys()):
            kw = pydicom.datadict.keyword_for_tag(name)
            _per_frame(ds, 0, kw)
        # frame-wise different rescale: frame i's intercept moves by i, its stored values compensate
        arr = _frames(ds).astype(np.int32)
        for i in range(n):
            pvt = _per_frame(ds, i, "PixelValueTransformationSequence")
            pvt.RescaleIntercept = float(pvt.RescaleIntercept) - 10 * i
            arr[i] += 10 * i
        _set_frames(ds, arr.astype(np.int16))
    elif kind in ("temporal", "stacks", "moved"):  # moved: temporal, the second time point 1 mm along the normal
        arr = _frames(ds)
        arr2 = (arr.astype(np.int32) + 250).astype(arr.dtype)
        pf2 = copy.deepcopy(pf)
        for items, idx in ((pf, 1), (pf2, 2)):
            for k, fg in enumerate(items):
                fc = fg.FrameContentSequence[0] if "FrameContentSequence" in fg else None
                if fc is None:
                    fg.FrameContentSequence = [Dataset()]
                    fc = fg.FrameContentSequence[0]
                if kind in ("temporal", "moved"):
                    fc.TemporalPositionIndex = idx
                else:
                    fc.StackID, fc.InStackPositionNumber = str(idx), k + 1
        if kind == "moved":
            for fg in pf2:
                p = fg.PlanePositionSequence[0]
                moved = np.array(p.ImagePositionPatient, float) + np.cross(ROW, COL)
                p.ImagePositionPatient = [round(float(v), 4) for v in moved]
        if kind == "stacks":  # the second stack: the same slab shifted 40 mm along the row direction
            for fg in pf2:
                p = fg.PlanePositionSequence[0]
                moved = np.array(p.ImagePositionPatient, float) + 40 * ROW
                p.ImagePositionPatient = [round(float(v), 4) for v in moved]
        order = list(range(2 * n))
        random.Random(3).shuffle(order)  # interleave the two in the file
        both_fg = list(pf) + list(pf2)
        both = np.concatenate([arr, arr2])
        ds.PerFrameFunctionalGroupsSequence = [both_fg[o] for o in order]
        _set_frames(ds, both[order])
        dim = Dataset()
        dim.DimensionOrganizationUID = generate_uid()
        dim.DimensionIndexPointer = 0x00209056 if kind == "stacks" else 0x00209128
        dim.FunctionalGroupPointer = 0x00209111
        pos = Dataset()
        pos.DimensionOrganizationUID = dim.DimensionOrganizationUID
        pos.DimensionIndexPointer = 0x00200032
        pos.FunctionalGroupPointer = 0x00209113
        ds.DimensionIndexSequence = [dim, pos]
    elif kind == "orientation":  # frame 5 tilted by ~3 degrees
        _per_frame(ds, 4, "PlaneOrientationSequence").ImageOrientationPatient = [0.96, 0.28, 0.0, 0.0, 0.05, -0.99875]
    elif kind == "nframes":  # NumberOfFrames disagrees with the per-frame groups
        ds.NumberOfFrames = n + 1
        ds.save_as(out, enforce_file_format=True)
        return
    elif kind in ("split", "size"):  # the volume in two multi-frame files of one series (frames 1-3, 4-7)
        arr = _frames(ds)
        b = copy.deepcopy(ds)
        ds.PerFrameFunctionalGroupsSequence = [pf[i] for i in range(3)]
        _set_frames(ds, arr[:3])
        b.PerFrameFunctionalGroupsSequence = [copy.deepcopy(pf[i]) for i in range(3, n)]
        rest = arr[3:]
        if kind == "size":  # the second file's frames are one column narrower
            rest = rest[:, :, :-1]
            b.Columns = rest.shape[2]
        _set_frames(b, rest)
        b.SOPInstanceUID = b.file_meta.MediaStorageSOPInstanceUID = generate_uid()
        b.InstanceNumber = 2
        b.save_as(out[:-4] + "_b.dcm", enforce_file_format=True)
    elif kind == "singles":  # one single-frame enhanced file per slice (NumberOfFrames 1), as some MR scanners write
        arr = _frames(ds)
        for i in range(n):
            one = copy.deepcopy(ds)
            one.PerFrameFunctionalGroupsSequence = [copy.deepcopy(pf[i])]
            _set_frames(one, arr[i:i + 1])
            one.SOPInstanceUID = one.file_meta.MediaStorageSOPInstanceUID = generate_uid()
            one.InstanceNumber = i + 1
            one.save_as(out[:-4] + f"_{i + 1}.dcm", enforce_file_format=True)
        return
    elif kind == "truncated":
        ds.save_as(out, enforce_file_format=True)
        size = os.path.getsize(out)
        with open(out, "r+b") as f:
            f.truncate(size - 700)
        return
    else:
        raise SystemExit(f"unknown variant {kind}")
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.save_as(out, enforce_file_format=True)


def copy_pydicom(out):
    from pydicom.data import get_testdata_file
    os.makedirs(out, exist_ok=True)
    for n in ("eCT_Supplemental.dcm", "emri_small.dcm", "emri_small_big_endian.dcm", "rtdose.dcm"):
        shutil.copy(get_testdata_file(n), os.path.join(out, n))


def _affine(origin, spacing, direction):
    d = np.array(direction, float).reshape(3, 3)
    a = np.eye(4)
    a[:3, :3] = d * np.array(spacing, float)[None, :]
    a[:3, 3] = origin
    return a


def oracle(path, out):
    import SimpleITK as sitk
    if os.path.isdir(path):
        r = sitk.ImageSeriesReader()
        ids = r.GetGDCMSeriesIDs(path)
        r.SetFileNames(r.GetGDCMSeriesFileNames(path, ids[0]))
        im = r.Execute()
    else:
        im = sitk.ReadImage(path)
    arr = sitk.GetArrayFromImage(im)
    np.savez(out, array=arr, affine=_affine(im.GetOrigin(), im.GetSpacing(), im.GetDirection()))


def dcm2niix(path, out):
    import subprocess
    import tempfile
    import nibabel
    with tempfile.TemporaryDirectory() as tmp:
        src = path
        if os.path.isfile(path):
            src = os.path.join(tmp, "in")
            os.makedirs(src)
            shutil.copy(path, src)
        od = os.path.join(tmp, "out")
        os.makedirs(od)
        from dcm2niix import bin as d2n_bin  # noqa: A004 - the wheel ships the binary
        r = subprocess.run([d2n_bin, "-z", "n", "-b", "n", "-f", "v", "-o", od, src], capture_output=True, text=True)
        nii = sorted(f for f in os.listdir(od) if f.endswith(".nii"))
        if not nii:
            raise SystemExit(f"dcm2niix made no NIfTI: {r.stdout}\n{r.stderr}")
        img = nibabel.load(os.path.join(od, nii[0]))
        arr = np.asarray(img.dataobj)  # (i, j, k) as scaled? keep the stored values, apply scl below
        aff = img.affine.copy()
        aff[:2] *= -1  # RAS -> LPS
        slope, inter = img.header.get_slope_inter()
        data = np.asarray(img.get_fdata()) if slope not in (None, 1) or inter not in (None, 0) else arr
        np.savez(out, array=np.ascontiguousarray(data.transpose(2, 1, 0)), affine=aff)


def dicomdir(out, srcs):
    from pydicom.fileset import FileSet
    from pydicom.data import get_testdata_file
    fs = FileSet()
    study = None
    for s in srcs:
        files = [s] if os.path.isfile(s) else [os.path.join(r, f) for r, _, fs_ in os.walk(s) for f in sorted(fs_)]
        for f in files:
            ds = pydicom.dcmread(f)
            study = study or ds
            fs.add(ds)
    # non-image objects of the same patient / study, as a PACS export carries them
    sr = pydicom.dcmread(get_testdata_file("test-SR.dcm"))
    plan = pydicom.dcmread(get_testdata_file("rtplan.dcm"))
    for ds in (sr, plan):
        for k in ("PatientID", "PatientName", "StudyInstanceUID", "StudyDate", "StudyTime", "StudyID"):
            setattr(ds, k, getattr(study, k))
        ds.SeriesInstanceUID = generate_uid()
        ds.SeriesNumber = ds.get("SeriesNumber") or 900
        ds.InstanceNumber = ds.get("InstanceNumber") or 1
        if "ContentDate" not in ds:
            ds.ContentDate, ds.ContentTime = "20261218", "120000"
        fs.add(ds)
    for kind in ("PR", "KO"):
        fs.add(_nonimage(kind, study))
    fs.write(out)


DICOMDIR_VARIANTS = ("DICOMDIR", "DICOMDIR-bigEnd", "DICOMDIR-implicit", "DICOMDIR-reordered", "DICOMDIR-nooffset")


def pydicom_disc(out, oracle_dir):
    """pydicom's real DICOMDIR test disc (3 patients, CT / MR / CR in nested 8-digit folders), the series each
    variant of its index lists according to pydicom's FileSet (series UID -> number of images), and SimpleITK's
    reading of its one regular CT volume ("SmartScore", 5 slices)."""
    import SimpleITK as sitk
    from pydicom.data import get_testdata_file
    from pydicom.fileset import FileSet
    src = os.path.dirname(get_testdata_file("DICOMDIR"))
    shutil.copytree(src, out)
    listing = {}
    for v in DICOMDIR_VARIANTS:
        series = {}
        for inst in FileSet(os.path.join(src, v)):
            if inst.node.record_type == "IMAGE":
                uid = str(inst.SeriesInstanceUID)  # from the SERIES record above it
                series[uid] = series.get(uid, 0) + 1
        listing[v] = series
    with open(os.path.join(out, "fileset.json"), "w") as f:
        json.dump(listing, f)
    uid = "1.3.6.1.4.1.5962.1.1.0.0.0.1194734704.16302.0.6"
    r = sitk.ImageSeriesReader()
    r.SetFileNames(r.GetGDCMSeriesFileNames(out, uid, False, True))
    im = r.Execute()
    np.savez(os.path.join(oracle_dir, "smartscore.npz"), array=sitk.GetArrayFromImage(im),
             affine=_affine(im.GetOrigin(), im.GetSpacing(), im.GetDirection()))


def _nonimage(kind, study):
    """A minimal Grayscale Softcopy Presentation State or Key Object Selection Document."""
    sop = {"PR": "1.2.840.10008.5.1.4.1.1.11.1", "KO": "1.2.840.10008.5.1.4.1.1.88.59"}[kind]
    ds = new_instance(sop)
    for k in ("PatientID", "PatientName", "StudyInstanceUID", "StudyDate", "StudyTime", "StudyID"):
        setattr(ds, k, getattr(study, k))
    ds.Modality, ds.SeriesInstanceUID, ds.SeriesNumber, ds.InstanceNumber = kind, generate_uid(), 950, 1
    ds.ContentDate, ds.ContentTime = "20261218", "120000"
    if kind == "PR":
        ds.PresentationCreationDate, ds.PresentationCreationTime = "20261218", "120000"
        ds.ContentLabel, ds.ContentDescription, ds.ContentCreatorName = "FAB", "window", ""
        ds.InstanceCreationDate = "20261218"
    else:
        ds.ValueType, ds.ContentSequence = "CONTAINER", []
        cn = Dataset()
        cn.CodeValue, cn.CodingSchemeDesignator, cn.CodeMeaning = "113000", "DCM", "Of Interest"
        ds.ConceptNameCodeSequence = [cn]
    return ds


def corpus(out):
    j = os.path.join
    os.makedirs(out, exist_ok=True)
    classic(j(out, "classic"))
    enhanced(j(out, "classic"), j(out, "enhanced.dcm"))
    os.makedirs(j(out, "variants"), exist_ok=True)
    for kind in ("spacing", "missing", "uneven", "perframe", "temporal", "stacks", "truncated", "orientation",
                 "nframes", "moved"):
        variant(j(out, "enhanced.dcm"), j(out, "variants", kind + ".dcm"), kind)
    for kind in ("split", "size", "singles"):  # each in a folder of its own (the files are one series)
        os.makedirs(j(out, kind), exist_ok=True)
        variant(j(out, "enhanced.dcm"), j(out, kind, "part.dcm"), kind)
    for mod in ("MR", "PT"):  # legacy-converted MR (float rescale) and PET (a rescale slope per slice)
        classic(j(out, "classic_" + mod), mod)
        enhanced(j(out, "classic_" + mod), j(out, f"enhanced_{mod}.dcm"))
    copy_pydicom(j(out, "pydicom"))
    os.makedirs(j(out, "oracle"), exist_ok=True)
    os.makedirs(j(out, "dcm2niix"), exist_ok=True)
    for name, src in (("classic", j(out, "classic")), ("enhanced", j(out, "enhanced.dcm")),
                      ("eCT_Supplemental", j(out, "pydicom", "eCT_Supplemental.dcm")),
                      ("emri_small", j(out, "pydicom", "emri_small.dcm")),
                      ("rtdose", j(out, "pydicom", "rtdose.dcm")),
                      ("classic_PT", j(out, "classic_PT")), ("enhanced_PT", j(out, "enhanced_PT.dcm")),
                      ("classic_MR", j(out, "classic_MR")), ("enhanced_MR", j(out, "enhanced_MR.dcm"))):
        oracle(src, j(out, "oracle", name + ".npz"))
        if name not in ("emri_small", "rtdose"):  # no geometry / not an image to dcm2niix
            dcm2niix(src, j(out, "dcm2niix", name + ".npz"))
    dicomdir(j(out, "disc"), [j(out, "classic"), j(out, "enhanced.dcm")])
    pydicom_disc(j(out, "pydicom_disc"), j(out, "oracle"))
    disc = sorted(os.path.relpath(j(r, f), j(out, "disc")) for r, _, fs in os.walk(j(out, "disc")) for f in fs)
    with open(j(out, "manifest.json"), "w") as f:
        json.dump({"disc": disc, "row": ROW.tolist(), "col": COL.tolist(),
                   "frame_of_reference": str(pydicom.dcmread(j(out, "enhanced.dcm"), stop_before_pixels=True)
                                             .FrameOfReferenceUID)}, f)


def main(argv):
    cmd, args = argv[0], argv[1:]
    if cmd == "corpus":
        corpus(args[0])
    elif cmd == "classic":
        mod = args[args.index("--modality") + 1] if "--modality" in args else "CT"
        t = int(args[args.index("--frames") + 1]) if "--frames" in args else 1
        classic(args[0], mod, t)
    elif cmd == "enhanced":
        enhanced(args[0], args[1])
    elif cmd == "variant":
        variant(args[0], args[1], args[2])
    elif cmd == "pydicom":
        copy_pydicom(args[0])
    elif cmd == "oracle":
        oracle(args[0], args[1])
    elif cmd == "dcm2niix":
        dcm2niix(args[0], args[1])
    elif cmd == "dicomdir":
        dicomdir(args[0], args[1:])
    else:
        raise SystemExit(f"unknown command {cmd}: {__doc__}")
    print(json.dumps({"ok": cmd}))


if __name__ == "__main__":
    main(sys.argv[1:])
