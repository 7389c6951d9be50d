"""DICOMDIR discs and mixed folders (addon/readers/dicomdir.py, dicom.py discovery), issue 19 part B.

The disc is a pydicom FileSet copy (DICOMDIR at the root, nested 8-character names without extension) of the
classic CT series and its highdicom Legacy Converted Enhanced CT, plus non-image objects of the same study: an SR,
an RT plan, a presentation state and a key object note (tests/gen/dicom_enhanced.py)."""
import json
import os
import shutil

import numpy as np
import pytest

from helpers import bad_input
from test_dicom_enhanced import C, Err, R, same_volume  # noqa: F401  (C, Err, R: fixtures)


def _check_disc_imports(R, disc, C):
    classic = R.read_volume(C / "classic")
    enh = R.read_volume(C / "enhanced.dcm")
    series = R.list_dicom_series(disc)
    assert [s["description"] for s in series] == ["classic CT", "enhanced CT"], series
    got = [R.read_volume(disc, series_uid=s["uid"]) for s in series]
    for vol, ref in zip(got, (classic, enh)):
        np.testing.assert_array_equal(vol.array, ref.array)
        np.testing.assert_allclose(vol.affine, ref.affine, atol=1e-9)
        assert vol.meta["series_uid"] == ref.meta["series_uid"]
        assert any("non-image objects, which were ignored" in w and "sr document" in w and "rt plan" in w
                   and "presentation" in w and "key object" in w for w in vol.warnings), vol.warnings
    return series


def test_disc_imports_through_dicomdir(R, C):
    disc = C / "disc"
    names = [p for p in (C / "disc").rglob("*") if p.is_file()]
    assert (disc / "DICOMDIR").is_file() and len(names) == 13
    assert all(len(p.name) <= 8 and "." not in p.name for p in names)
    assert all(len(p.relative_to(disc).parts) == 4 for p in names if p.name != "DICOMDIR")  # nested folders
    _check_disc_imports(R, disc, C)
    assert R.detect_format(disc) == "dicom"
    # choosing the DICOMDIR file itself opens the disc
    vol = R.read_volume(disc / "DICOMDIR", series_uid=R.list_dicom_series(disc)[0]["uid"])
    np.testing.assert_array_equal(vol.array, R.read_volume(C / "classic").array)


def test_disc_in_lower_case(R, C, tmp_path):
    """A disc copied from Windows / mounted on Linux may show every name in lower case."""
    disc = tmp_path / "disc"
    shutil.copytree(C / "disc", disc)
    for root, dirs, files in os.walk(disc, topdown=False):
        for n in dirs + files:
            os.rename(os.path.join(root, n), os.path.join(root, n.lower()))
    assert (disc / "dicomdir").is_file()
    _check_disc_imports(R, disc, C)


def test_dicomdir_is_the_index(R, C, tmp_path):
    """Files the DICOMDIR does not list are not read (a disc's index is authoritative)."""
    disc = tmp_path / "disc"
    shutil.copytree(C / "disc", disc)
    shutil.copy(C / "variants" / "stacks.dcm", disc / "EXTRA")
    assert len(R.list_dicom_series(disc)) == 2


def test_disc_with_a_missing_file(R, Err, C, tmp_path):
    disc = tmp_path / "disc"
    shutil.copytree(C / "disc", disc)
    classic_uid = R.list_dicom_series(disc)[0]["uid"]
    # the middle slice of the classic series, as listed by the index
    files = sorted((disc / "PT000000" / "ST000000" / "SE000000").iterdir())
    import pydicom  # the bundled reader
    mid = next(f for f in files if pydicom.dcmread(f, stop_before_pixels=True).InstanceNumber == 4)
    mid.unlink()
    with bad_input(Err, disc, r"incomplete: 1 slice missing"):
        R.read_volume(disc, series_uid=classic_uid)
    enh = R.read_volume(disc, series_uid=R.list_dicom_series(disc)[1]["uid"])
    assert any("1 image file that is not on the disc" in w and mid.name in w for w in enh.warnings), enh.warnings


def test_damaged_dicomdir_falls_back_to_the_files(R, C, tmp_path):
    disc = tmp_path / "disc"
    shutil.copytree(C / "disc", disc)
    (disc / "DICOMDIR").write_bytes(b"\0" * 128 + b"DICM" + b"\x02\x00\x10\x00UI\xff\x7f")
    series = R.list_dicom_series(disc)
    assert [s["description"] for s in series] == ["classic CT", "enhanced CT"]
    vol = R.read_volume(disc, series_uid=series[0]["uid"])
    assert any("could not be read" in w and "searched file by file" in w for w in vol.warnings), vol.warnings
    assert any("non-image DICOM objects were ignored" in w for w in vol.warnings), vol.warnings


def test_folder_with_non_image_objects(R, Err, C, tmp_path):
    """Without a DICOMDIR: SR, RT plan, presentation state and key object files beside the series are skipped with
    a note; a folder of only such objects is refused saying what it holds."""
    d = tmp_path / "mixed"
    shutil.copytree(C / "classic", d / "ct")
    others = [p for p in (C / "disc").rglob("*") if p.name[:2] in ("SR", "RP", "PR", "KY")]
    assert len(others) == 4
    (d / "other").mkdir()
    for p in others:
        shutil.copy(p, d / "other" / p.name)
    series = R.list_dicom_series(d)
    assert len(series) == 1 and series[0]["description"] == "classic CT"
    vol = R.read_volume(d)
    np.testing.assert_array_equal(vol.array, R.read_volume(C / "classic").array)
    note = next(w for w in vol.warnings if "non-image" in w)
    assert "4 non-image DICOM objects were ignored" in note and "presentation state" in note \
        and "RT plan" in note and "structured report" in note, note
    with bad_input(Err, d / "other", r"holds no DICOM image files \(.*4 non-image DICOM objects"):
        R.read_volume(d / "other")


@pytest.mark.parametrize("variant", ["DICOMDIR", "DICOMDIR-bigEnd", "DICOMDIR-implicit", "DICOMDIR-reordered",
                                     "DICOMDIR-nooffset"])
def test_pydicom_disc_lists_what_fileset_lists(R, C, tmp_path, variant):
    """pydicom's real test disc (CT, MR, CR of three patients, nested 8-digit folders): every variant of its index
    (big endian, implicit VR, records reordered, no offsets) lists the series pydicom's FileSet lists, with the
    same image counts; its regular CT volume imports as SimpleITK reads it."""
    disc = tmp_path / "disc"
    shutil.copytree(C / "pydicom_disc", disc)
    if variant != "DICOMDIR":
        shutil.copy(disc / variant, disc / "DICOMDIR")
    expected = json.loads((C / "pydicom_disc" / "fileset.json").read_text())[variant]
    assert len(expected) == 13
    got = {s["uid"]: s["n_slices"] for s in R.list_dicom_series(disc)}
    assert got == expected
    uid = "1.3.6.1.4.1.5962.1.1.0.0.0.1194734704.16302.0.6"
    vol = R.read_volume(disc, series_uid=uid)
    z = np.load(C / "oracle" / "smartscore.npz")
    same_volume(vol, z["array"], z["affine"])
    assert vol.array.shape == (5, 16, 16)


def test_operator_imports_from_the_disc(fab, C):
    """File > Import on the DICOMDIR file: the chooser lists the disc's series; the chosen one imports and the
    ignored objects are reported as a warning, not an error."""
    import bpy
    disc = C / "disc"
    op = fab.operators.import_volume
    series = fab.addon.readers.list_dicom_series(disc)
    enh = next(s for s in series if s.get("multiframe"))
    r = bpy.ops.fabrica.import_volume(filepath=str(disc / "DICOMDIR"), series=enh["uid"])
    assert r == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    arr = fab.addon.readback.volume_arrays(obj)[0]
    np.testing.assert_allclose(arr, fab.addon.readers.read_volume(C / "enhanced.dcm").array, atol=1e-3)
    assert "enhanced" in op._series_label(enh)


def test_empty_dicomdir_falls_back_to_the_files(R, C, tmp_path):
    """pydicom's DICOMDIR-empty.dcm (a valid index without records) over the disc: the files are searched."""
    disc = tmp_path / "disc"
    shutil.copytree(C / "disc", disc)
    shutil.copy(C / "pydicom_disc" / "DICOMDIR-empty.dcm", disc / "DICOMDIR")
    series = R.list_dicom_series(disc)
    assert [s["description"] for s in series] == ["classic CT", "enhanced CT"]
    vol = R.read_volume(disc, series_uid=series[1]["uid"])
    assert any("lists no images" in w for w in vol.warnings), vol.warnings
