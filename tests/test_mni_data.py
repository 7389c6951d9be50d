"""Real MRI data (tests/mni.py): the MNI ICBM152 2009a T1 template and its GM/WM maps read with the bundled
NIfTI reader, the GM/WM label volume, and the T1 (with the labels) imported like a user would."""
from pathlib import Path

import bpy
import numpy as np
import pytest

import mni

DIMS = [197, 233, 189]  # x, y, z
# NIfTI RAS (index + (-98, -134, -72), 1 mm) as LPS: x and y negated.
LPS = np.array([[-1, 0, 0, 98], [0, -1, 0, 134], [0, 0, 1, -72], [0, 0, 0, 1]], float)


@pytest.fixture(scope="module")
def paths():
    return mni.mni_paths()


@pytest.fixture(scope="module")
def labels():
    return mni.mni_labels()


def test_files_are_the_recorded_ones(paths):
    files = mni.KNOWN[mni.pinned_version()]["files"]
    assert set(paths) == set(files) == {"t1", "gm", "wm"}
    for key, p in paths.items():
        p = Path(p)
        assert p.is_absolute() and p.parent == mni.DATA and p.name == files[key][0]
        assert mni._ok(p, files[key][1], files[key][2])


@pytest.mark.parametrize("key", ["t1", "gm", "wm"])
def test_bundled_reader_loads_them(fab, paths, key):
    vol = fab.addon.readers.read_volume(paths[key])
    assert fab.addon.readers.detect_format(paths[key]) == "nifti"
    assert vol.array.shape == (189, 233, 197) and vol.array.dtype == np.uint8
    assert vol.meta["dims"] == DIMS and vol.meta["spacing"] == [1.0, 1.0, 1.0]
    assert vol.meta["geometry"] == "sform"
    assert np.array_equal(vol.affine, LPS)
    assert (vol.meta["value_min"], vol.meta["value_max"]) == (0.0, 255.0)
    assert vol.warnings == []


def test_labels_have_grey_and_white(paths, labels):
    lab, aff = labels
    import nibabel as nib
    t1 = nib.load(paths["t1"])
    assert lab.shape == t1.shape == (197, 233, 189) and lab.dtype.kind == "u"
    assert np.array_equal(aff, t1.affine)
    counts = np.bincount(lab.ravel(), minlength=3)
    assert len(counts) == 3  # 0 background, 1 grey, 2 white, nothing else
    # about 1.08 M grey and 0.63 M white voxels of 1 mm^3 (1.1 l and 0.6 l: an adult brain)
    assert 0.9e6 < counts[1] < 1.3e6 and 0.5e6 < counts[2] < 0.8e6
    t = np.asarray(t1.dataobj)
    bg, grey, white = (float(t[lab == c].mean()) for c in range(3))
    assert bg < 20 and grey + 30 < white  # T1 contrast: white matter brighter than grey, background dark
    assert np.count_nonzero(mni.mni_labels(threshold=0.9)[0]) < np.count_nonzero(lab)


def test_labels_grid_mismatch_is_refused(paths, monkeypatch, tmp_path):
    import nibabel as nib
    img = nib.load(paths["gm"])
    shifted = tmp_path / "gm_shifted.nii.gz"
    aff = img.affine.copy()
    aff[0, 3] += 1.0
    nib.save(nib.Nifti1Image(np.asarray(img.dataobj), aff, img.header), str(shifted))
    real = mni.mni_paths
    monkeypatch.setattr(mni, "mni_paths", lambda: {**real(), "gm": str(shifted)})
    with pytest.raises(ValueError, match="different affines"):
        mni.mni_labels()


def test_import_t1_with_labels(fab, paths, labels, tmp_path):
    import nibabel as nib
    lab, aff = labels
    lab_path = tmp_path / "mni_labels.nii.gz"
    nib.save(nib.Nifti1Image(lab, aff), str(lab_path))
    obj, warnings = fab.addon.importer.import_volume(bpy.context, paths["t1"], labels_path=str(lab_path),
                                                     modality="MR", directory=str(tmp_path))
    assert warnings == []
    vd = obj.data
    assert list(vd["fabrica_dims"]) == DIMS and list(vd["fabrica_spacing"]) == [1.0, 1.0, 1.0]
    assert (vd["fabrica_value_min"], vd["fabrica_value_max"]) == (0.0, 255.0)
    assert vd["fabrica_modality"] == "MR" and vd.fabrica.preset == "MRI_T1_HEAD" and vd["fabrica_has_labels"]
    bpy.context.view_layer.update()
    arr, m, _meta, got = fab.addon.readback.volume_arrays(obj)
    t1 = np.asarray(nib.load(paths["t1"]).dataobj)
    assert arr.shape == (189, 233, 197) and np.array_equal(arr, t1.transpose(2, 1, 0))
    assert np.array_equal(got, lab.transpose(2, 1, 0))
    assert np.allclose(m, np.diag([0.01, 0.01, 0.01, 1.0]) @ LPS, atol=1e-9)
