"""The checks several readers share (issue 20: one function each, called by every reader that needs it) refuse
the same bad input with the same reason from each reader: the DICOM geometry tags (dicom_geometry.numbers /
plane_axes) from the classic series, multi-frame and SEG readers; the label values (_common.int_labels) from
read_labels and the label-map segmentation reader; the scan matching (dicom_seg.match_scan) of the SEG reader.
The DICOM files are written here with the bundled pydicom (small, 8 x 6 pixels)."""
import importlib

import numpy as np
import pytest

from helpers import bad_input

NX, NY, NZ = 8, 6, 3
PS = (0.7, 0.9)  # PixelSpacing (row spacing, column spacing) mm
STEP = 2.5
SKEW = (1.0, 0.0, 0.0, 0.1, 0.995, 0.0)  # unit-length rows and columns, 0.1 from orthogonal


@pytest.fixture(scope="module")
def M(fab):
    return {n: importlib.import_module(f"{fab.__name__}.addon.readers.{n}")
            for n in ("dicom_seg", "segmentation")} | {"R": fab.addon.readers}


def _meta(sop_class):
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid
    m = FileMetaDataset()
    m.MediaStorageSOPClassUID = sop_class
    m.MediaStorageSOPInstanceUID = generate_uid()
    m.TransferSyntaxUID = ExplicitVRLittleEndian
    return m


def _image(ds, uids, rows=NY, cols=NX):
    ds.StudyInstanceUID, ds.SeriesInstanceUID = uids["study"], uids["series"]
    ds.FrameOfReferenceUID = uids["for"]
    ds.Modality, ds.SeriesNumber = "CT", 1
    ds.Rows, ds.Columns = rows, cols
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1


def _uids():
    from pydicom.uid import generate_uid
    return {"study": generate_uid(), "series": generate_uid(), "for": generate_uid()}


def write_classic(folder, iop=(1.0, 0, 0, 0, 1.0, 0), ipp=None, uids=None):
    """NZ single-frame CT slices along +z; ``ipp(k)``: slice k's ImagePositionPatient."""
    from pydicom.dataset import Dataset
    folder.mkdir(parents=True)
    uids = uids or _uids()
    for k in range(NZ):
        ds = Dataset()
        ds.file_meta = _meta("1.2.840.10008.5.1.4.1.1.2")
        ds.SOPClassUID, ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPClassUID, \
            ds.file_meta.MediaStorageSOPInstanceUID
        _image(ds, uids)
        ds.InstanceNumber = k + 1
        ds.ImagePositionPatient = list(ipp(k)) if ipp else [0.0, 0.0, k * STEP]
        ds.ImageOrientationPatient = list(iop)
        ds.PixelSpacing = list(PS)
        ds.PixelData = np.full((NY, NX), 100 * k, "<i2").tobytes()
        ds.save_as(str(folder / f"IM{k}.dcm"), enforce_file_format=True)
    return uids


def write_multiframe(path, iop=(1.0, 0, 0, 0, 1.0, 0), ipp=None):
    """One Enhanced CT file of NZ frames: orientation and spacing shared, each frame's position per frame."""
    from pydicom.dataset import Dataset
    ds = Dataset()
    ds.file_meta = _meta("1.2.840.10008.5.1.4.1.1.2.1")
    ds.SOPClassUID, ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPClassUID, ds.file_meta.MediaStorageSOPInstanceUID
    _image(ds, _uids())
    ds.NumberOfFrames = NZ
    sh, pm, po = Dataset(), Dataset(), Dataset()
    pm.PixelSpacing, pm.SliceThickness = list(PS), STEP
    po.ImageOrientationPatient = list(iop)
    sh.PixelMeasuresSequence, sh.PlaneOrientationSequence = [pm], [po]
    ds.SharedFunctionalGroupsSequence = [sh]
    per = []
    for k in range(NZ):
        fg, pp = Dataset(), Dataset()
        pp.ImagePositionPatient = list(ipp(k)) if ipp else [0.0, 0.0, k * STEP]
        fg.PlanePositionSequence = [pp]
        per.append(fg)
    ds.PerFrameFunctionalGroupsSequence = per
    ds.PixelData = np.arange(NZ * NY * NX, dtype="<i2").tobytes()
    ds.save_as(str(path), enforce_file_format=True)


def write_seg(path, scan_uids, iop=(1.0, 0, 0, 0, 1.0, 0), ipp=(0.0, 0.0, STEP), ref_series=None):
    """A BINARY SEG of one frame (one segment: the whole plane) at ``ipp``; it references the series
    ``ref_series`` (default the scan's) in the scan's frame of reference."""
    from pydicom.dataset import Dataset
    from pydicom.uid import generate_uid
    ds = Dataset()
    ds.file_meta = _meta("1.2.840.10008.5.1.4.1.1.66.4")
    ds.SOPClassUID, ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPClassUID, ds.file_meta.MediaStorageSOPInstanceUID
    ds.StudyInstanceUID, ds.SeriesInstanceUID = scan_uids["study"], generate_uid()
    ds.FrameOfReferenceUID = scan_uids["for"]
    ds.Modality, ds.SegmentationType = "SEG", "BINARY"
    ds.Rows, ds.Columns, ds.NumberOfFrames = NY, NX, 1
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 1, 1, 0, 0
    seg = Dataset()
    seg.SegmentNumber, seg.SegmentLabel = 1, "plane"
    ds.SegmentSequence = [seg]
    ref = Dataset()
    ref.SeriesInstanceUID = ref_series or scan_uids["series"]
    ds.ReferencedSeriesSequence = [ref]
    sh, pm, po = Dataset(), Dataset(), Dataset()
    pm.PixelSpacing, pm.SliceThickness = list(PS), STEP
    po.ImageOrientationPatient = list(iop)
    sh.PixelMeasuresSequence, sh.PlaneOrientationSequence = [pm], [po]
    ds.SharedFunctionalGroupsSequence = [sh]
    fg, pp, si = Dataset(), Dataset(), Dataset()
    pp.ImagePositionPatient = list(ipp)
    si.ReferencedSegmentNumber = 1
    fg.PlanePositionSequence, fg.SegmentIdentificationSequence = [pp], [si]
    ds.PerFrameFunctionalGroupsSequence = [fg]
    ds.PixelData = np.packbits(np.ones(NY * NX, np.uint8), bitorder="little").tobytes()
    ds.save_as(str(path), enforce_file_format=True)


def test_the_files_written_here_read(M, tmp_path):
    """The writers above make files the readers take (so the refusals below are for the planted fault only)."""
    R = M["R"]
    uids = write_classic(tmp_path / "ct")
    vol = R.read_volume(tmp_path / "ct")
    assert vol.array.shape == (NZ, NY, NX)
    np.testing.assert_allclose(np.linalg.norm(vol.affine[:3, :3], axis=0), (PS[1], PS[0], STEP))
    write_multiframe(tmp_path / "mf.dcm")
    mf = R.read_volume(tmp_path / "mf.dcm")
    np.testing.assert_allclose(mf.affine, vol.affine)
    write_seg(tmp_path / "seg.dcm", uids)
    s = M["dicom_seg"].read(tmp_path / "seg.dcm", vol)
    assert s.meta["grid"] == "scan" and s.meta["matched_series_uid"] == uids["series"]
    assert s.layers[0].sum() == NY * NX and np.all(s.layers[0][1] == 1)


def test_non_orthogonal_orientation_refused_alike(M, FabricaError, tmp_path):
    """Classic series, multi-frame file and SEG: one check (dicom_geometry.plane_axes), one reason."""
    R = M["R"]
    reason = (r"ImageOrientationPatient \(1\.00, 0\.00, 0\.00, 0\.10, 0\.99, 0\.00\) is not two orthogonal "
              r"unit vectors")
    write_classic(tmp_path / "ct", iop=SKEW)
    with bad_input(FabricaError, tmp_path / "ct", reason):
        R.read_volume(tmp_path / "ct")
    write_multiframe(tmp_path / "mf.dcm", iop=SKEW)
    with bad_input(FabricaError, tmp_path / "mf.dcm", reason):
        R.read_volume(tmp_path / "mf.dcm")
    write_seg(tmp_path / "seg.dcm", _uids(), iop=SKEW)
    with bad_input(FabricaError, tmp_path / "seg.dcm", reason):
        M["dicom_seg"].read(tmp_path / "seg.dcm")


def test_short_position_refused_alike(M, FabricaError, tmp_path):
    """An ImagePositionPatient of two numbers: one check (dicom_geometry.numbers) in the three readers."""
    R = M["R"]
    reason = r"ImagePositionPatient should hold 3 numbers, got \[0\.0, 2\.5\]"
    def ipp(k):  # the second slice / frame has lost its z
        return [0.0, 0.0, k * STEP] if k != 1 else [0.0, STEP]
    write_classic(tmp_path / "ct", ipp=ipp)
    with bad_input(FabricaError, "IM1.dcm", reason):
        R.read_volume(tmp_path / "ct")
    write_multiframe(tmp_path / "mf.dcm", ipp=ipp)
    with bad_input(FabricaError, tmp_path / "mf.dcm", "frame 2: " + reason):
        R.read_volume(tmp_path / "mf.dcm")
    write_seg(tmp_path / "seg.dcm", _uids(), ipp=ipp(1))
    with bad_input(FabricaError, tmp_path / "seg.dcm", reason):
        M["dicom_seg"].read(tmp_path / "seg.dcm")


@pytest.mark.parametrize("bad,reason", [
    ("nan", r"1 voxels are NaN or infinite; labels must be integers"),
    ("half", r"2 voxels have non-integer values \(e\.g\. 1\.5\); a {kind} must hold integer label numbers"),
    ("negative", r"1 voxels have negative labels \(down to -3\); labels are 0 \(none\) or 1 \.\. 65535"),
    ("large", r"label values up to 70000; Fabrica takes label ids 0 \.\. 65535"),
])
def test_label_values_refused_alike(M, fab, FabricaError, tmp_path, bad, reason):
    """A label volume (read_labels, on a scan's grid) and a label-map segmentation (read_segmentation): one check
    (_common.int_labels); the message differs only in what the file is called."""
    import nibabel as nib
    R, S = M["R"], M["segmentation"]
    a = np.zeros((NX, NY, NZ), np.float32)
    a[1, 2, 0] = 2
    if bad == "nan":
        a[3, 3, 1] = np.nan
    elif bad == "half":
        a[3, 3, 1] = a[4, 3, 1] = 1.5
    elif bad == "negative":
        a[3, 3, 1] = -3
    else:
        a[3, 3, 1] = 70000
    p = tmp_path / f"{bad}.nii"
    nib.save(nib.Nifti1Image(a, np.eye(4)), str(p))
    like = fab.addon.volume.finalize(np.zeros((NZ, NY, NX), np.int16), np.diag([-1.0, -1.0, 1.0, 1.0]),
                                     {"format": "nifti", "source": "scan.nii"})
    with bad_input(FabricaError, p, "label volume '.*" + reason.format(kind="label volume")) as e1:
        R.read_labels(p, like)
    with bad_input(FabricaError, p, "label map '.*" + reason.format(kind="label map")) as e2:
        S.read_segmentation(p)
    assert str(e1.value).replace("label volume", "label map") == str(e2.value)


def test_seg_sharing_only_the_frame_of_reference_warns(M, FabricaError, tmp_path):
    """dicom_seg.match_scan (the RTSTRUCT reader's too): a SEG of another series in the scan's frame of reference
    is placed by patient coordinates, with a warning naming both series; with another frame of reference as
    well it belongs to a different scan."""
    from pydicom.uid import generate_uid
    R = M["R"]
    uids = write_classic(tmp_path / "ct")
    vol = R.read_volume(tmp_path / "ct")
    other = generate_uid()
    write_seg(tmp_path / "seg.dcm", uids, ref_series=other)
    s = M["dicom_seg"].read(tmp_path / "seg.dcm", vol)
    assert any(f"the SEG references series {other}, not the scan's series {uids['series']}; both share frame of "
               f"reference {uids['for']}: placed by patient coordinates" in w for w in s.warnings), s.warnings
    assert s.meta["matched_series_uid"] == "" and s.layers[0].sum() == NY * NX
    write_seg(tmp_path / "far.dcm", {**uids, "for": generate_uid()}, ref_series=other)
    with bad_input(FabricaError, tmp_path / "far.dcm", f"belongs to a different scan: it references series {other}"):
        M["dicom_seg"].read(tmp_path / "far.dcm", vol)
