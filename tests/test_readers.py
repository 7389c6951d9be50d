"""Readers: round trips through each format's standard writer (exact voxels, world positions of marked voxels in
LPS, oblique / flipped / anisotropic geometry) and the failure modes (each a FabricaError with a clear message)."""
import os
import random
from pathlib import Path

import numpy as np
import pytest

from helpers import bad_input

NX, NY, NZ = 9, 7, 5
SP = (0.7, 0.9, 2.5)
# (i, j, k) -> value of three marked voxels
MARKS = {(1, 2, 3): 1001, (8, 0, 4): 1002, (0, 6, 1): 1003}
C, S = 0.6, 0.8  # an exact rotation (3-4-5 triangle): decimal-exact in DICOM strings too


def phantom(dtype=np.int16, nx=NX, ny=NY, nz=NZ, seed=1):
    """(nz, ny, nx) array with random background 0..499 and the MARKS."""
    a = np.random.default_rng(seed).integers(0, 500, size=(nz, ny, nx)).astype(dtype)
    for (i, j, k), v in MARKS.items():
        if i < nx and j < ny and k < nz:
            a[k, j, i] = v
    return a


def rot_z():
    return np.array([[C, -S, 0], [S, C, 0], [0, 0, 1.0]])


def rot_x():
    return np.array([[1.0, 0, 0], [0, C, -S], [0, S, C]])


def oblique_nifti(a, rot, sp, org, sform=True):
    """A NIfTI image of the (z, y, x) array ``a`` with the index -> RAS affine ``rot @ diag(sp)`` + ``org`` as its
    qform and, unless ``sform`` is False, its sform too (else sform code 0)."""
    import nibabel as nib
    A = np.eye(4)
    A[:3, :3] = rot @ np.diag(sp)
    A[:3, 3] = org
    img = nib.Nifti1Image(a.transpose(2, 1, 0), A)
    img.header.set_sform(A if sform else None, code=1 if sform else 0)
    img.header.set_qform(A, code=1)
    return img


def ras_to_lps(p):
    return np.array([-p[0], -p[1], p[2]])


def check_marks(vol, expected_world, marks=MARKS):
    """Each marked value occurs once; the affine maps its index to ``expected_world[(i, j, k)]`` (LPS mm)."""
    for ijk, v in marks.items():
        hits = np.argwhere(vol.array == v)
        assert len(hits) == 1, (v, hits)
        k, j, i = hits[0]
        got = vol.affine @ np.array([i, j, k, 1.0])
        np.testing.assert_allclose(got[:3], expected_world[ijk], atol=1e-3, err_msg=f"mark {ijk}")


@pytest.fixture
def R(fab):
    return fab.addon.readers


@pytest.fixture
def Err(fab):
    return fab.addon.errors.FabricaError


# ------------------------------------------------------------------------------------------------- NIfTI
@pytest.mark.parametrize("ext", [".nii", ".nii.gz"])
def test_nifti_oblique_flipped_anisotropic(R, tmp_path, ext):
    import nibabel as nib
    a = phantom(np.int16)
    rot, sp, org = rot_z(), np.array([0.7, -0.9, 2.5]), np.array([10.0, -20.0, 30.0])  # y flipped
    img = oblique_nifti(a, rot, sp, org)
    img.header["descrip"] = b"CT abdomen phantom"
    p = tmp_path / ("vol" + ext)
    nib.save(img, str(p))
    assert R.detect_format(p) == "nifti"
    vol = R.read_volume(p)
    assert vol.array.shape == (NZ, NY, NX)
    assert vol.array.dtype == np.int16
    np.testing.assert_array_equal(vol.array, a)
    exp = {ijk: ras_to_lps(org + rot @ (sp * np.array(ijk, float))) for ijk in MARKS}
    check_marks(vol, exp)
    np.testing.assert_allclose(vol.spacing, SP, atol=1e-6)
    m = vol.meta
    assert m["format"] == "nifti" and m["source"] == str(p.resolve())
    assert m["modality"] == "CT" and m["units"] == "HU" and "phantom" in m["description"]


def test_nifti_qform_microns_and_scaling(R, tmp_path):
    import nibabel as nib
    a = phantom(np.int16)
    rot, sp_um, org_um = rot_x(), np.array([700.0, 900.0, -2500.0]), np.array([-5000.0, 1000.0, 2000.0])
    img = oblique_nifti(a, rot, sp_um, org_um, sform=False)
    img.header.set_xyzt_units("micron", "sec")
    img.header.set_slope_inter(2.0, -100.0)
    p = tmp_path / "q.nii"
    nib.save(img, str(p))
    vol = R.read_volume(p)
    assert vol.array.dtype.kind == "i"  # integer data, integer slope / intercept: stays integer
    np.testing.assert_array_equal(vol.array, a.astype(np.int32) * 2 - 100)
    exp = {ijk: ras_to_lps((org_um + rot @ (sp_um * np.array(ijk, float))) / 1000.0) for ijk in MARKS}
    marks = {ijk: v * 2 - 100 for ijk, v in MARKS.items()}
    check_marks(vol, exp, marks)
    assert vol.meta["modality"] == "OT" and vol.meta["units"] == ""
    img.header.set_slope_inter(0.25, 1.5)
    nib.save(img, str(p))
    vol = R.read_volume(p)
    assert vol.array.dtype == np.float32
    np.testing.assert_allclose(vol.array, a * 0.25 + 1.5)


def test_nifti_4d_needs_frame(R, Err, tmp_path):
    import nibabel as nib
    a = np.stack([phantom(np.float32, seed=s) + 1000 * s for s in range(3)], axis=-1)  # (nz,ny,nx,3)
    p = tmp_path / "t.nii.gz"
    nib.save(nib.Nifti1Image(np.ascontiguousarray(a.transpose(2, 1, 0, 3)), np.diag([*SP, 1])), str(p))
    with bad_input(Err, p, r"3 frames.*choose"):
        R.read_volume(p)
    vol = R.read_volume(p, frame=1)
    np.testing.assert_array_equal(vol.array, a[..., 1])
    assert vol.meta["frame"] == 1 and vol.meta["n_frames"] == 3
    with bad_input(Err, p, "out of range"):
        R.read_volume(p, frame=3)


@pytest.mark.parametrize("ext", [".nii.gz", ".nii"])
def test_nifti_truncated(R, Err, tmp_path, ext):
    import nibabel as nib
    a = np.random.default_rng(0).normal(size=(20, 20, 20)).astype(np.float32)
    p = tmp_path / ("full" + ext)
    nib.save(nib.Nifti1Image(a, np.eye(4)), str(p))
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    with bad_input(Err, p, "truncated|damaged|cannot read"):
        R.read_volume(p)
    # the header itself cut
    p.write_bytes(data[:100])
    with bad_input(Err, p, "truncated|damaged|cannot read|header"):
        R.read_volume(p)


def test_nifti_nan_inf_replaced(R, tmp_path):
    import nibabel as nib
    a = phantom(np.float32)
    a[0, 0, 0] = np.nan
    a[1, 1, 1] = np.nan
    a[2, 2, 2] = np.inf
    a[3, 3, 3] = -np.inf
    p = tmp_path / "nan.nii"
    nib.save(nib.Nifti1Image(a.transpose(2, 1, 0), np.eye(4)), str(p))
    vol = R.read_volume(p)
    assert np.all(np.isfinite(vol.array))
    fin = a[np.isfinite(a)]
    assert vol.array[0, 0, 0] == fin.min() and vol.array[2, 2, 2] == fin.max()
    assert vol.array[3, 3, 3] == fin.min()
    assert any("4 of" in w and "2 NaN" in w for w in vol.warnings), vol.warnings


def test_nifti_complex_refused(R, Err, tmp_path):
    import nibabel as nib
    a = phantom(np.float32).astype(np.complex64)
    p = tmp_path / "c.nii"
    nib.save(nib.Nifti1Image(a.transpose(2, 1, 0), np.eye(4)), str(p))
    with bad_input(Err, p, "complex"):
        R.read_volume(p)


# ------------------------------------------------------------------------------------------------- NRRD
def _nrrd_dirs(rot, sp):
    return (rot @ np.diag(sp)).T  # one row per axis


def test_nrrd_ras_oblique_flipped(R, tmp_path):
    import nrrd
    a = phantom(np.uint16)
    rot, sp, org = rot_x(), np.array([-0.7, 0.9, 2.5]), np.array([12.0, 34.0, -56.0])  # x flipped
    hdr = {"space": "right-anterior-superior", "space directions": _nrrd_dirs(rot, sp),
           "space origin": org, "kinds": ["domain"] * 3, "content": "MR knee"}
    p = tmp_path / "v.nrrd"
    nrrd.write(str(p), a.transpose(2, 1, 0), hdr)  # index_order 'F': data[i, j, k]
    assert R.detect_format(p) == "nrrd"
    vol = R.read_volume(p)
    np.testing.assert_array_equal(vol.array, a)
    assert vol.array.dtype == np.uint16
    exp = {ijk: ras_to_lps(org + rot @ (sp * np.array(ijk, float))) for ijk in MARKS}
    check_marks(vol, exp)
    np.testing.assert_allclose(vol.spacing, SP, atol=1e-6)
    assert vol.meta["format"] == "nrrd" and vol.meta["modality"] == "MR"


def test_nhdr_detached_lps_c_order(R, tmp_path):
    import nrrd
    a = phantom(np.float32)
    rot, sp, org = rot_z(), np.array([0.7, 0.9, -2.5]), np.array([1.0, 2.0, 3.0])  # z flipped
    hdr = {"space": "LPS", "space directions": _nrrd_dirs(rot, sp), "space origin": org,
           "encoding": "gzip"}
    p = tmp_path / "v.nhdr"
    nrrd.write(str(p), a, hdr, index_order="C")  # data[k, j, i]
    assert any(f.name != "v.nhdr" for f in tmp_path.iterdir())  # detached data file
    vol = R.read_volume(p)
    np.testing.assert_array_equal(vol.array, a)
    exp = {ijk: org + rot @ (sp * np.array(ijk, float)) for ijk in MARKS}
    check_marks(vol, exp)


def test_nrrd_no_space_and_vector_axis(R, Err, tmp_path):
    import nrrd
    a = np.stack([phantom(np.int16, seed=s) for s in range(3)])  # (3, nz, ny, nx) components
    a[1] += 2000
    dirs = np.full((4, 3), np.nan)
    dirs[1:] = np.diag([0.7, 0.9, 2.5])
    hdr = {"space directions": dirs, "kinds": ["vector", "domain", "domain", "domain"],
           "space origin": np.array([5.0, 6.0, 7.0])}
    hdr.pop("space", None)
    p = tmp_path / "vec.nrrd"
    # file order: component fastest, then x, y, z
    nrrd.write(str(p), np.ascontiguousarray(a.transpose(0, 3, 2, 1)), hdr)
    with bad_input(Err, p, r"3 frames \(vector\)"):
        R.read_volume(p)
    vol = R.read_volume(p, frame=1)
    np.testing.assert_array_equal(vol.array, a[1])
    exp = {ijk: np.array([5.0, 6.0, 7.0]) + np.array(SP) * ijk for ijk in MARKS}
    check_marks(vol, exp, {ijk: v + 2000 for ijk, v in MARKS.items()})


def test_nrrd_corrupt_header(R, Err, tmp_path):
    p = tmp_path / "bad.nrrd"
    p.write_bytes(b"NRRD0004\ntype: short\ndimension: 3\nsizes: 4 4\nencoding: raw\n\n" + b"\0" * 32)
    with bad_input(Err, p, "bad.nrrd"):
        R.read_volume(p)


# ------------------------------------------------------------------------------------------------- DICOM
def write_series(folder, stored, *, row=(1.0, 0, 0), col=(0, C, S), ps=(0.9, 0.7), origin=(-10.0, 20.0, 30.0),
                 step=2.5, reverse=True, slope=1.0, intercept=-1024.0, uid=None, desc="phantom CT",
                 positions=None, modality="CT", seed=0, unsigned=False):
    """Write ``stored`` (nz, ny, nx) as one file per slice in a shuffled order. Slice kk (InstanceNumber kk+1)
    sits at origin + (-1 if reverse else 1) * kk * step * normal. Returns the list of slice positions."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    uid = uid or generate_uid()
    study = generate_uid()
    normal = np.cross(row, col)
    nz, ny, nx = stored.shape
    if positions is None:
        sgn = -1.0 if reverse else 1.0
        positions = [np.array(origin) + sgn * kk * step * normal for kk in range(nz)]
    order = list(range(nz))
    random.Random(seed).shuffle(order)
    for n, kk in enumerate(order):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = Dataset()
        ds.file_meta = meta
        ds.SOPClassUID = meta.MediaStorageSOPClassUID
        ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
        ds.StudyInstanceUID, ds.SeriesInstanceUID = study, uid
        ds.Modality, ds.SeriesDescription, ds.SeriesNumber = modality, desc, 1
        ds.InstanceNumber = kk + 1
        ds.Rows, ds.Columns = ny, nx
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, 16, 15
        ds.PixelRepresentation = 0 if unsigned else 1
        ds.ImagePositionPatient = [round(float(v), 4) for v in positions[kk]]
        ds.ImageOrientationPatient = [float(v) for v in (*row, *col)]
        ds.PixelSpacing = [float(ps[0]), float(ps[1])]
        ds.SliceThickness = step
        ds.RescaleSlope, ds.RescaleIntercept = slope, intercept
        ds.PixelData = stored[kk].astype("<u2" if unsigned else "<i2").tobytes()
        ds.save_as(str(folder / f"IM{n:04d}"), enforce_file_format=True)
    return positions


def dicom_expected(positions, row, col, ps):
    """World position (LPS) of writer voxel (i, j, kk): IPP[kk] + i * colspacing * row + j * rowspacing * col."""
    return {(i, j, k): np.array(positions[k]) + i * ps[1] * np.array(row) + j * ps[0] * np.array(col)
            for (i, j, k) in MARKS}


def test_dicom_ct_oblique_reversed_shuffled(R, tmp_path):
    stored = phantom(np.int16) + 1024  # stored values; HU = stored - 1024
    for ijk, v in MARKS.items():
        stored[ijk[2], ijk[1], ijk[0]] = v + 1024
    row, col, ps = (1.0, 0, 0), (0, C, S), (0.9, 0.7)
    pos = write_series(tmp_path / "ct", stored, row=row, col=col, ps=ps)
    assert R.detect_format(tmp_path / "ct") == "dicom"
    vol = R.read_volume(tmp_path / "ct")
    assert vol.array.dtype.kind == "i"
    # slices were written against the normal: the reader stacks along +normal, so k is reversed
    np.testing.assert_array_equal(vol.array, (stored.astype(np.int32) - 1024)[::-1])
    check_marks(vol, dicom_expected(pos, row, col, ps))
    np.testing.assert_allclose(vol.spacing, SP, atol=1e-6)
    normal = np.cross(row, col)
    assert np.dot(vol.affine[:3, 2], normal) > 0
    m = vol.meta
    assert m["format"] == "dicom" and m["modality"] == "CT" and m["units"] == "HU"
    assert m["description"] == "phantom CT"
    # one file of the series also reads the whole series
    one = sorted((tmp_path / "ct").iterdir())[0]
    assert R.detect_format(tmp_path / "ct") == "dicom"
    vol2 = R.read_volume(one, fmt="dicom")
    np.testing.assert_array_equal(vol2.array, vol.array)


def test_dicom_float_rescale_flipped_row(R, tmp_path):
    stored = phantom(np.uint16)
    row, col, ps = (-1.0, 0, 0), (0, 1.0, 0), (0.9, 0.7)
    pos = write_series(tmp_path / "mr", stored, row=row, col=col, ps=ps, reverse=False, slope=0.5,
                       intercept=-10.25, modality="MR", unsigned=True)
    vol = R.read_volume(tmp_path / "mr")
    assert vol.array.dtype == np.float32
    np.testing.assert_allclose(vol.array, stored * 0.5 - 10.25)
    check_marks(vol, dicom_expected(pos, row, col, ps), {ijk: v * 0.5 - 10.25 for ijk, v in MARKS.items()})
    assert vol.meta["modality"] == "MR" and vol.meta["units"] == ""


def test_dicom_two_series(R, Err, tmp_path):
    from pydicom.uid import generate_uid
    d = tmp_path / "two"
    u1, u2 = generate_uid(), generate_uid()
    a1, a2 = phantom(np.int16, seed=1), phantom(np.int16, seed=2, nz=4)
    write_series(d / "s1", a1, uid=u1, desc="first series", intercept=0)
    write_series(d / "s2", a2, uid=u2, desc="second series", intercept=0)
    series = R.list_dicom_series(d)
    assert {s["uid"] for s in series} == {u1, u2}
    by = {s["uid"]: s for s in series}
    assert by[u1]["n_slices"] == 5 and by[u2]["n_slices"] == 4 and by[u2]["modality"] == "CT"
    assert by[u1]["description"] == "first series"
    with pytest.raises(Err) as e:
        R.read_volume(d)
    msg = str(e.value)
    assert "2 DICOM series" in msg and u1 in msg and u2 in msg and "first series" in msg and "second" in msg
    v2 = R.read_volume(d, series_uid=u2)
    np.testing.assert_array_equal(v2.array, a2[::-1])
    assert v2.meta["series_uid"] == u2
    with bad_input(Err, d, "no series"):
        R.read_volume(d, series_uid="1.2.3")


def test_dicom_missing_slice(R, Err, tmp_path):
    a = phantom(np.int16, nz=6)
    normal = np.cross((1.0, 0, 0), (0, C, S))
    pos = [np.array([0.0, 0, 0]) + kk * 2.5 * normal for kk in range(7) if kk != 4]
    write_series(tmp_path / "gap", a, positions=pos)
    with bad_input(Err, tmp_path / "gap", r"1 slice missing between slice 4 and 5 of 6") as e:
        R.read_volume(tmp_path / "gap")
    assert "7.500" in str(e.value) and "12.500" in str(e.value)


def test_dicom_uneven_spacing(R, Err, tmp_path):
    a = phantom(np.int16, nz=5)
    ds = [0.0, 2.5, 5.0, 7.2, 9.7]
    pos = [np.array([0.0, 0.0, d]) for d in ds]
    write_series(tmp_path / "uneven", a, row=(1.0, 0, 0), col=(0, 1.0, 0), positions=pos)
    with bad_input(Err, tmp_path / "uneven", "uneven") as e:
        R.read_volume(tmp_path / "uneven")
    assert "2.200" in str(e.value)


def test_dicom_mixed_sizes_and_orientations(R, Err, tmp_path):
    from pydicom.uid import generate_uid
    uid = generate_uid()
    write_series(tmp_path / "m", phantom(np.int16, nz=3), uid=uid)
    write_series(tmp_path / "m" / "extra", phantom(np.int16, nz=1, nx=5), uid=uid, origin=(0, 0, 200))
    with bad_input(Err, tmp_path / "m", "different image sizes"):
        R.read_volume(tmp_path / "m")
    uid = generate_uid()
    write_series(tmp_path / "o", phantom(np.int16, nz=3), uid=uid, row=(1.0, 0, 0), col=(0, 1.0, 0))
    write_series(tmp_path / "o" / "loc", phantom(np.int16, nz=1), uid=uid, row=(1.0, 0, 0), col=(0, 0, 1.0))
    with bad_input(Err, tmp_path / "o", "different orientations"):
        R.read_volume(tmp_path / "o")


# ------------------------------------------------------------------------------------------------- TIFF
def test_tiff_multipage(R, tmp_path):
    import tifffile
    a = phantom(np.uint16)
    p = tmp_path / "stack.tif"
    tifffile.imwrite(str(p), a)
    assert R.detect_format(p) == "tiff"
    vol = R.read_volume(p, spacing=SP)
    np.testing.assert_array_equal(vol.array, a)
    check_marks(vol, {ijk: np.array(SP) * ijk for ijk in MARKS})
    vol1 = R.read_volume(p)
    np.testing.assert_allclose(vol1.spacing, (1, 1, 1))
    assert any("spacing" in w for w in vol1.warnings)


def test_tiff_folder_natural_order(R, tmp_path):
    import tifffile
    a = phantom(np.int16, nz=11)
    d = tmp_path / "slices"
    d.mkdir()
    for k in random.Random(3).sample(range(11), 11):
        tifffile.imwrite(str(d / f"slice_{k + 1}.tif"), a[k])  # slice_1 .. slice_11: not zero-padded
    assert R.detect_format(d) == "tiff"
    vol = R.read_volume(d, spacing=SP)
    np.testing.assert_array_equal(vol.array, a)
    check_marks(vol, {ijk: np.array(SP) * ijk for ijk in MARKS})
    assert vol.meta["n_files"] == 11


# ------------------------------------------------------------------------------------------------- npy / raw
def test_npy(R, Err, tmp_path):
    a = phantom(np.float32)
    p = tmp_path / "a.npy"
    np.save(p, a)
    assert R.detect_format(p) == "npy"
    vol = R.read_volume(p, spacing=SP)
    np.testing.assert_array_equal(vol.array, a)
    check_marks(vol, {ijk: np.array(SP) * ijk for ijk in MARKS})
    obj = tmp_path / "obj.npy"
    np.save(obj, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with bad_input(Err, obj, "pickle|object"):
        R.read_volume(obj)


def test_npy_bad_dtypes_and_empty(R, Err, tmp_path):
    for name, arr, pat in (("c.npy", np.zeros((3, 4, 5), np.complex64), "complex"),
                           ("b.npy", np.zeros((3, 4, 5), bool), "boolean"),
                           ("e.npy", np.zeros((0, 4, 5), np.float32), "zero-length"),
                           ("s.npy", np.zeros((3, 4), "U3"), "not supported")):
        p = tmp_path / name
        np.save(p, arr)
        with bad_input(Err, p, pat):
            R.read_volume(p)


def test_raw_big_endian_with_header(R, Err, tmp_path):
    a = phantom(np.int16)
    p = tmp_path / "v.raw"
    p.write_bytes(b"H" * 16 + a.astype(">i2").tobytes())
    opts = R.RawOptions(dims=(NX, NY, NZ), dtype="int16", endian="big", spacing=SP, header_bytes=16)
    vol = R.read_volume(p, raw=opts)
    np.testing.assert_array_equal(vol.array, a)
    assert vol.array.dtype == np.int16 and vol.array.dtype.isnative
    check_marks(vol, {ijk: np.array(SP) * ijk for ijk in MARKS})
    bad = R.RawOptions(dims=(NX, NY, NZ + 1), dtype="int16", endian="big", spacing=SP, header_bytes=16)
    expected, actual = 16 + NX * NY * (NZ + 1) * 2, 16 + NX * NY * NZ * 2
    with bad_input(Err, p, "bytes") as e:
        R.read_volume(p, raw=bad)
    assert str(expected) in str(e.value) and str(actual) in str(e.value)
    with bad_input(Err, p, "dimensions"):
        R.read_volume(p, raw=None)
    with bad_input(Err, p, "zero-length"):
        R.read_volume(p, raw=R.RawOptions(dims=(0, NY, NZ), dtype="int16"))
    with bad_input(Err, p, "not supported"):
        R.read_volume(p, raw=R.RawOptions(dims=(NX, NY, NZ), dtype="complex64"))


# ------------------------------------------------------------------------------------------------- VDB
def test_vdb_round_trip(fab, R, tmp_path):
    V = fab.addon.volume
    a = phantom(np.float32)
    A = np.eye(4)
    A[:3, :3] = rot_x() @ np.diag([0.7, -0.9, 2.5])
    A[:3, 3] = (3.0, -4.0, 5.0)
    vol0 = V.finalize(a, A, {"format": "nifti", "source": "/x/scan.nii", "modality": "CT", "units": "HU"})
    labels = (a > 400).astype(np.int32) * 3
    p = tmp_path / "v.vdb"
    fab.addon.vdb_io.write_vdb(str(p), vol0, labels)
    assert R.detect_format(p) == "vdb"
    vol = R.read_volume(p)
    np.testing.assert_array_equal(vol.array, a)
    exp = {ijk: A[:3, 3] + A[:3, :3] @ np.array(ijk, float) for ijk in MARKS}
    check_marks(vol, exp)
    assert vol.meta["format"] == "vdb" and vol.meta["source"] == str(p.resolve())
    assert vol.meta["modality"] == "CT" and vol.meta["original_source"] == "/x/scan.nii"
    vol2, lab = R.read_vdb_with_labels(p)
    np.testing.assert_array_equal(lab, labels)
    np.testing.assert_allclose(vol2.affine, A, atol=1e-9)


# ------------------------------------------------------------------------------------------------- labels
def _nifti(path, arr_zyx, A):
    import nibabel as nib
    nib.save(nib.Nifti1Image(arr_zyx.transpose(2, 1, 0), A), str(path))


def test_read_labels(R, Err, tmp_path):
    A = np.eye(4)
    A[:3, :3] = rot_z() @ np.diag(SP)
    A[:3, 3] = (1, 2, 3)
    _nifti(tmp_path / "ct.nii", phantom(np.int16), A)
    like = R.read_volume(tmp_path / "ct.nii")
    lab = (phantom(np.int16) % 4).astype(np.uint8)
    _nifti(tmp_path / "lab.nii.gz", lab, A)
    got = R.read_labels(tmp_path / "lab.nii.gz", like)
    assert got.dtype == np.int32 and got.shape == like.array.shape
    np.testing.assert_array_equal(got, lab)
    # float file with integer values, as NRRD in LPS
    import nrrd
    L = np.diag([-1.0, -1, 1, 1]) @ A
    nrrd.write(str(tmp_path / "lab.nrrd"), lab.astype(np.float32), {
        "space": "left-posterior-superior", "space directions": L[:3, :3].T, "space origin": L[:3, 3]},
        index_order="C")
    np.testing.assert_array_equal(R.read_labels(tmp_path / "lab.nrrd", like), lab)
    # same grid stored with the x axis flipped: reoriented exactly
    F = A.copy()
    F[:3, 0] = -A[:3, 0]
    F[:3, 3] = A[:3, 3] + (NX - 1) * A[:3, 0]
    _nifti(tmp_path / "flip.nii", lab[:, :, ::-1].copy(), F)
    np.testing.assert_array_equal(R.read_labels(tmp_path / "flip.nii", like), lab)
    # non-integer values
    _nifti(tmp_path / "frac.nii", lab.astype(np.float32) + 0.5, A)
    with bad_input(Err, tmp_path / "frac.nii", "non-integer"):
        R.read_labels(tmp_path / "frac.nii", like)
    # shifted by a millimetre
    B = A.copy()
    B[:3, 3] += (1.0, 0, 0)
    _nifti(tmp_path / "shift.nii", lab, B)
    with bad_input(Err, tmp_path / "shift.nii", r"voxel-to-world matrix differs.*by up to 1 mm"):
        R.read_labels(tmp_path / "shift.nii", like)
    # different dimensions
    _nifti(tmp_path / "small.nii", lab[:, :, :5].copy(), A)
    with bad_input(Err, tmp_path / "small.nii", r"dimensions \(5, 7, 5\) differ"):
        R.read_labels(tmp_path / "small.nii", like)


# ------------------------------------------------------------------------------------------------- paths
def test_unreadable_paths(R, Err, tmp_path):
    with bad_input(Err, tmp_path / "missing.nii.gz", "no such file"):
        R.read_volume(tmp_path / "missing.nii.gz")
    with bad_input(Err, tmp_path / "missing.nrrd", "no such file"):
        R.detect_format(tmp_path / "missing.nrrd")
    empty = tmp_path / "nothing"
    empty.mkdir()
    (empty / "notes.txt").write_text("hello")
    with bad_input(Err, empty, "without DICOM"):
        R.read_volume(empty)
    with bad_input(Err, empty, "no DICOM image files"):
        R.read_volume(empty, fmt="dicom")
    junk = tmp_path / "junk.xyz"
    junk.write_bytes(b"\0" * 10)
    with bad_input(Err, junk, "cannot tell the format"):
        R.read_volume(junk)
    notnii = tmp_path / "fake.nii"
    notnii.write_text("this is not nifti")
    with bad_input(Err, notnii, "fake.nii"):
        R.read_volume(notnii)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root reads everything")
def test_permission_denied(R, Err, tmp_path):
    p = tmp_path / "locked.npy"
    np.save(p, phantom(np.float32))
    p.chmod(0)
    try:
        with bad_input(Err, p, "permission"):
            R.read_volume(p)
    finally:
        p.chmod(0o644)


def test_detect_format_by_extension(R, tmp_path):
    for name, fmt in (("a.nii", "nifti"), ("a.NII.GZ", "nifti"), ("a.nrrd", "nrrd"), ("a.nhdr", "nrrd"),
                      ("a.tif", "tiff"), ("a.TIFF", "tiff"), ("a.npy", "npy"), ("a.vdb", "vdb"),
                      ("a.raw", "raw"), ("a.img", "raw"), ("a.bin", "raw")):
        p = tmp_path / name
        p.write_bytes(b"x")
        assert R.detect_format(p) == fmt, name


def test_readers_do_not_import_bpy(fab):
    d = Path(fab.addon.readers.__file__).parent
    for f in d.glob("*.py"):
        src = f.read_text()
        assert "import bpy" not in src and "from bpy" not in src, f
