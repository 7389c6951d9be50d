"""Enhanced / legacy-converted multi-frame DICOM (addon/readers/dicom_multiframe.py), issue 19 part B.

The corpus is made by tests/gen/dicom_enhanced.py in .venv-gen: a classic oblique, anisotropic CT series, its
Legacy Converted Enhanced CT made by highdicom, pydicom-edited variants of that file (per-frame groups and
rescale, time points, two stacks, bad frames), pydicom's own enhanced test files, and what SimpleITK (GDCM) and
dcm2niix read from them. Every import is compared voxel for voxel and in geometry."""
import json
import os
import shutil

import bpy
import numpy as np
import pytest

import helpers as H

from helpers import bad_input, run_gen
from test_readers import Err, R  # noqa: F401  (fixtures: the readers, their error class)

GEN = os.path.join(os.path.dirname(os.path.abspath(__file__)), "gen", "dicom_enhanced.py")
_CORPUS = {}


def corpus(tmp_path_factory):
    """The generated corpus folder (made once per session)."""
    if "root" not in _CORPUS:
        root = tmp_path_factory.mktemp("enhanced_corpus")
        run_gen(GEN, "corpus", root)
        _CORPUS["root"] = root
        _CORPUS["manifest"] = json.loads((root / "manifest.json").read_text())
    return _CORPUS["root"]


@pytest.fixture(scope="session")
def C(tmp_path_factory):
    return corpus(tmp_path_factory)


def on_grid(arr, aff, ref_aff, ref_shape):
    """``arr`` (k, j, i) with index->mm ``aff`` re-indexed onto the grid ``ref_aff`` / ``ref_shape``: the two grids
    must be the same voxels up to a permutation / flip of the axes (asserted, 1e-3 mm)."""
    m = np.linalg.inv(ref_aff) @ aff  # our index -> reference index
    r, t = np.round(m[:3, :3]), np.round(m[:3, 3])
    assert np.max(np.abs(m[:3, :3] - r)) < 1e-4 and np.max(np.abs(m[:3, 3] - t)) < 1e-4, \
        f"not the same voxel grid:\n{np.round(m, 4)}"
    assert np.all(np.abs(r).sum(axis=0) == 1) and np.all(np.abs(r).sum(axis=1) == 1), r
    a = arr.transpose(2, 1, 0)  # (i, j, k)
    out = np.zeros(tuple(ref_shape[::-1]), dtype=np.float64)
    idx = np.indices(a.shape).reshape(3, -1)
    ref_idx = (r @ idx + t[:, None]).astype(int)
    for c in range(3):
        assert ref_idx[c].min() == 0 and ref_idx[c].max() == ref_shape[::-1][c] - 1, "a shifted box"
    out[tuple(ref_idx)] = a.reshape(-1)
    return out.transpose(2, 1, 0)


def same_volume(vol, ref_arr, ref_aff, atol=0.0):
    got = on_grid(np.asarray(vol.array, np.float64), vol.affine, ref_aff, ref_arr.shape)
    assert got.shape == ref_arr.shape
    np.testing.assert_allclose(got, np.asarray(ref_arr, np.float64), rtol=0, atol=atol)


def oracle(C, kind, name):
    z = np.load(C / kind / f"{name}.npz")
    return z["array"], z["affine"]


# ------------------------------------------------------------------------------------------------ the corpus
def test_legacy_converted_equals_classic_and_oracles(R, C):
    classic = R.read_volume(C / "classic")
    enh = R.read_volume(C / "enhanced.dcm")
    assert enh.array.shape == classic.array.shape == (7, 12, 16)
    np.testing.assert_array_equal(enh.array, classic.array)
    np.testing.assert_allclose(enh.affine, classic.affine, atol=1e-6)
    sp = enh.spacing
    assert np.allclose(sp, (0.55, 0.8, 2.5)), sp  # anisotropic: column spacing, row spacing, slice step
    assert enh.array.dtype == classic.array.dtype == np.int16 and enh.array.min() == -1024
    for tool in ("oracle", "dcm2niix"):
        a, aff = oracle(C, tool, "enhanced")
        same_volume(enh, a, aff)
        a, aff = oracle(C, tool, "classic")
        same_volume(classic, a, aff)
    m = enh.meta
    assert m["modality"] == "CT" and m["units"] == "HU" and m["multiframe"]
    assert m["frame_of_reference_uid"] == _CORPUS["manifest"]["frame_of_reference"]
    assert len(m["sop_instance_uids"]) == 1 and m["series_uid"]
    assert sorted(m["frame_numbers"]) == list(range(1, 8))


def test_pydicom_enhanced_ct_against_simpleitk_and_dcm2niix(R, C):
    vol = R.read_volume(C / "pydicom" / "eCT_Supplemental.dcm")
    assert vol.array.shape == (2, 512, 512)
    assert np.allclose(vol.spacing, (0.388672, 0.388672, 10.0))
    assert vol.array.min() == -1024  # the shared Pixel Value Transformation (intercept -1024) is applied
    for tool in ("oracle", "dcm2niix"):
        a, aff = oracle(C, tool, "eCT_Supplemental")
        same_volume(vol, a, aff)
    assert vol.meta["frame_numbers"] == [2, 1]  # frame 2 is the lower slice along the normal (0, 0, -1)


def test_pydicom_enhanced_mr_without_geometry(R, C):
    """emri_small.dcm carries no functional groups at all: stacked in file order, 1 mm pixels, its
    SpacingBetweenSlices (1.2 mm) as the step, with a warning. SimpleITK agrees on the values, the pixel grid and
    the origin; it takes 1 mm for the step (it ignores SpacingBetweenSlices)."""
    vol = R.read_volume(C / "pydicom" / "emri_small.dcm")
    assert any("no position" in w and "1.2 mm" in w for w in vol.warnings), vol.warnings
    a, aff = oracle(C, "oracle", "emri_small")
    np.testing.assert_array_equal(vol.array, a)
    np.testing.assert_allclose(vol.affine[:, [0, 1, 3]], aff[:, [0, 1, 3]], atol=1e-9)
    np.testing.assert_allclose(vol.affine[:3, 2], [0, 0, 1.2])
    np.testing.assert_allclose(aff[:3, 2], [0, 0, 1])
    big = R.read_volume(C / "pydicom" / "emri_small_big_endian.dcm")
    np.testing.assert_array_equal(big.array, vol.array)
    assert big.array.dtype.isnative


def test_per_frame_groups_and_rescale(R, C):
    """Every functional group per frame (none shared) and a different rescale intercept on each frame."""
    classic = R.read_volume(C / "classic")
    vol = R.read_volume(C / "variants" / "perframe.dcm")
    assert vol.meta["rescale_intercept"] is None  # per-frame rescale
    np.testing.assert_array_equal(vol.array.astype(np.float64), classic.array.astype(np.float64))
    np.testing.assert_allclose(vol.affine, classic.affine, atol=1e-6)


def test_time_points_are_frames(R, Err, C, tmp_path):
    d = tmp_path / "temporal"
    d.mkdir()
    shutil.copy(C / "variants" / "temporal.dcm", d / "IM0001")
    series = R.list_dicom_series(d)
    assert len(series) == 1 and series[0]["n_frames"] == 2 and series[0]["n_slices"] == 7
    assert series[0]["frame_axis"] == "temporal positions"
    classic = R.read_volume(C / "classic")
    with bad_input(Err, d / "IM0001", r"2 frames \(temporal positions\); choose one \(frame 0 \.\. 1\)"):
        R.read_volume(d)
    for t in (0, 1):
        vol = R.read_volume(d, frame=t)
        np.testing.assert_array_equal(vol.array, classic.array + 250 * t)
        np.testing.assert_allclose(vol.affine, classic.affine, atol=1e-6)
        assert vol.meta["frame"] == t and vol.meta["n_frames"] == 2
    with bad_input(Err, d / "IM0001", r"frame 2 is out of range"):
        R.read_volume(d, frame=2)
    with pytest.raises(Err, match="no frames"):
        R.read_volume(C / "classic", frame=1)
    moved = C / "variants" / "moved.dcm"  # time point 1 lies 1 mm further along the normal: not one 4D grid
    with bad_input(Err, moved, r"time point \d .* at other positions than time point 0 .* do not share one grid"):
        R.read_volume(moved, frame=0)


def test_single_frame_enhanced_file(R, C):
    """One frame: the slice step comes from the Pixel Measures' SpacingBetweenSlices (2.5 mm)."""
    f = sorted((C / "singles").iterdir())[0]
    vol = R.read_volume(f)
    assert vol.array.shape == (1, 12, 16)
    assert np.allclose(vol.spacing, (0.55, 0.8, 2.5))
    classic = R.read_volume(C / "classic")
    k = int(np.argmin([np.linalg.norm(classic.affine @ [0, 0, kk, 1] - vol.affine[:, 3]) for kk in range(7)]))
    np.testing.assert_allclose(vol.affine[:, 3], classic.affine @ [0, 0, k, 1], atol=1e-6)
    np.testing.assert_array_equal(vol.array[0], classic.array[k])


def test_stacks_are_offered_like_series(R, Err, C):
    f = C / "variants" / "stacks.dcm"
    with bad_input(Err, f, r"2 stacks; choose one"):
        R.read_volume(f)
    classic = R.read_volume(C / "classic")
    row = np.array(_CORPUS["manifest"]["row"])
    uid = R.read_volume(C / "enhanced.dcm").meta["series_uid"]  # the variants keep the series
    vols = [R.read_volume(f, series_uid=f"{uid}/stack {s}") for s in ("1", "2")]
    np.testing.assert_array_equal(vols[0].array, classic.array)
    np.testing.assert_array_equal(vols[1].array, classic.array + 250)
    np.testing.assert_allclose(vols[0].affine, classic.affine, atol=1e-6)
    shifted = classic.affine.copy()
    shifted[:3, 3] += 40 * row
    np.testing.assert_allclose(vols[1].affine, shifted, atol=1e-3)
    assert vols[1].meta["stack"] == "2"


def test_mixed_folder_offers_both(R, Err, C, tmp_path):
    d = tmp_path / "mixed"
    shutil.copytree(C / "classic", d / "classic")
    shutil.copy(C / "enhanced.dcm", d / "ENH00001")
    series = R.list_dicom_series(d)
    assert [s["description"] for s in series] == ["classic CT", "enhanced CT"]
    assert [s.get("multiframe", False) for s in series] == [False, True]
    with bad_input(Err, d, r"holds 2 DICOM series; choose one: classic CT .*enhanced CT"):
        R.read_volume(d)
    a, b = (R.read_volume(d, series_uid=s["uid"]) for s in series)
    np.testing.assert_array_equal(a.array, b.array)


# ------------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize("kind, reason", [
    ("spacing", r"frame 3 has the pixel spacing \(0\.90, 0\.55\) mm, frame \d \(0\.80, 0\.55\) mm: the frames .* "
                r"disagree in spacing"),
    ("missing", r"incomplete: 1 slice missing between slice 3 and 4 of 6"),
    ("uneven", r"slice spacing is uneven"),
    ("truncated", r"pixel data|truncated"),
    ("orientation", r"frame 5 has the orientation \(0\.96, 0\.28, 0\.00, 0\.00, 0\.05, -1\.00\), frame 1 .* "
                    r"disagree in orientation"),
    ("nframes", r"NumberOfFrames says 8 frames but the Per-Frame Functional Groups Sequence describes 7"),
])
def test_bad_enhanced_refused(R, Err, C, kind, reason):
    f = C / "variants" / f"{kind}.dcm"
    with bad_input(Err, f, reason):
        R.read_volume(f)


def _datablocks():
    return {k: len(getattr(bpy.data, k)) for k in ("objects", "volumes", "materials", "node_groups")}


def _cache_files(fab):
    return H.cache_files(fab)


@pytest.mark.parametrize("kind", ["spacing", "missing"])
def test_bad_enhanced_operator_leaves_nothing(fab, C, kind):
    before, files = _datablocks(), _cache_files(fab)
    with pytest.raises(RuntimeError) as e:
        bpy.ops.fabrica.import_volume(filepath=str(C / "variants" / f"{kind}.dcm"))
    assert f"{kind}.dcm" in str(e.value) and "Error" in str(e.value)
    assert _datablocks() == before and _cache_files(fab) == files


def test_operator_lists_stacks_and_imports_a_time_point(fab, C, tmp_path):
    d = tmp_path / "op"
    d.mkdir()
    shutil.copy(C / "variants" / "temporal.dcm", d / "IM0001")
    shutil.copytree(C / "classic", d / "classic")
    op = fab.operators.import_volume
    series = fab.addon.readers.list_dicom_series(d)
    labels = [op._series_label(s) for s in series]
    assert any("7 slices x 2 temporal positions: set Frame" in x and "enhanced" in x for x in labels), labels
    enh = next(s for s in series if s.get("multiframe"))
    r = bpy.ops.fabrica.import_volume(filepath=str(d) + os.sep, directory=str(d) + os.sep, series=enh["uid"],
                                      frame=1)
    assert r == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    arr = fab.addon.readback.volume_arrays(obj)[0]
    classic = fab.addon.readers.read_volume(C / "classic")
    assert arr.shape == classic.array.shape
    np.testing.assert_allclose(arr, classic.array + 250.0, atol=1e-3)


@pytest.mark.parametrize("mod", ["MR", "PT"])
def test_legacy_converted_mr_and_pet_equal_classic(R, C, mod):
    """MR: a float rescale (0.5, +10); PET: a rescale slope of its own on every slice, which the converted file
    keeps per frame (Pixel Value Transformation per frame)."""
    classic = R.read_volume(C / f"classic_{mod}")
    enh = R.read_volume(C / f"enhanced_{mod}.dcm")
    assert enh.array.dtype == classic.array.dtype == np.float32
    np.testing.assert_array_equal(enh.array, classic.array)
    np.testing.assert_allclose(enh.affine, classic.affine, atol=1e-6)
    assert enh.meta["modality"] == mod and enh.meta["units"] == classic.meta["units"] == \
        {"MR": "", "PT": "BQML"}[mod]
    for tool in ("oracle", "dcm2niix"):  # the classic series, as the field's readers see it
        a, aff = oracle(C, tool, f"classic_{mod}")
        same_volume(classic, a, aff, atol=1e-3)
    if mod == "PT":
        assert enh.meta["rescale_slope"] is None  # per frame
        # SimpleITK 2.5.7 (GDCM) and dcm2niix apply one slope to every frame of the enhanced file: they disagree
        # with their own reading of the classic series (docs/dicom-enhanced.md), which is why this file is checked
        # against the classic series
        a, aff = oracle(C, "oracle", "enhanced_PT")
        assert not np.allclose(on_grid(enh.array.astype(np.float64), enh.affine, aff, a.shape), a, atol=1e-3)
    else:
        for tool in ("oracle", "dcm2niix"):
            a, aff = oracle(C, tool, "enhanced_MR")
            same_volume(enh, a, aff, atol=1e-3)


def test_one_series_in_two_multiframe_files(R, Err, C):
    """A volume split over two multi-frame files of one series (frames 1-3 and 4-7) is pooled; files whose
    frames differ in size are refused, naming both files."""
    classic = R.read_volume(C / "classic")
    series = R.list_dicom_series(C / "split")
    assert len(series) == 1 and series[0]["n_slices"] == 7
    vol = R.read_volume(C / "split")
    np.testing.assert_array_equal(vol.array, classic.array)
    np.testing.assert_allclose(vol.affine, classic.affine, atol=1e-6)
    assert len(set(vol.meta["sop_instance_uids"])) == 2 and len(vol.meta["sop_instance_uids"]) == 7
    singles = R.read_volume(C / "singles")  # one single-frame enhanced file per slice
    assert R.list_dicom_series(C / "singles")[0]["n_slices"] == 7 and len(os.listdir(C / "singles")) == 7
    np.testing.assert_array_equal(singles.array, classic.array)
    np.testing.assert_allclose(singles.affine, classic.affine, atol=1e-6)
    assert len(set(singles.meta["sop_instance_uids"])) == 7 and singles.meta["frame_numbers"] == [1] * 7
    with bad_input(Err, C / "size" / "part_b.dcm", r"different image sizes \(1 file of 16x12 .*part\.dcm.*15x12"):
        R.read_volume(C / "size")


def test_inconsistent_file_listed_with_its_reason(R, Err, C, tmp_path):
    """A broken enhanced file beside a good series: both listed, the broken one says why; the good one imports."""
    d = tmp_path / "folder"
    shutil.copytree(C / "classic", d / "ct")
    shutil.copy(C / "variants" / "nframes.dcm", d / "BROKEN")
    series = R.list_dicom_series(d)
    assert len(series) == 2
    bad = next(s for s in series if s.get("error"))
    assert "NumberOfFrames says 8 frames" in bad["error"] and "BROKEN" in bad["error"]
    with bad_input(Err, d / "BROKEN", r"NumberOfFrames says 8 frames but the Per-Frame Functional Groups Sequence "
                                      r"describes 7"):
        R.read_volume(d, series_uid=bad["uid"])
    good = next(s for s in series if not s.get("error"))
    np.testing.assert_array_equal(R.read_volume(d, series_uid=good["uid"]).array, R.read_volume(C / "classic").array)


def test_classic_multiframe_rt_dose(R, C):
    """pydicom's rtdose.dcm: a multi-frame file without functional groups, frames placed by the Grid Frame Offset
    Vector; SimpleITK gives the same grid and stored values; the dose is stored x Dose Grid Scaling, in the file's
    Dose Units (RELATIVE in this file; GY in most)."""
    vol = R.read_volume(C / "pydicom" / "rtdose.dcm")
    a, aff = oracle(C, "oracle", "rtdose")
    assert vol.meta["modality"] == "RTDOSE" and vol.meta["units"] == "RELATIVE"
    assert vol.meta["rescale_slope"] == 1e-6
    same_volume(vol, a * 1e-6, aff, atol=1e-7)  # float32 rounding: half an ulp at 1.25 is 6e-8
    assert np.allclose(vol.spacing, (10, 10, 5))
