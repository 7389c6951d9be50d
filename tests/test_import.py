"""Import through the operator (File > Import > Medical Volume): objects, metadata, errors, clean-up."""
import os

import bpy
import numpy as np
import pytest

import helpers as H


def _datablocks():
    return (len(bpy.data.objects), len(bpy.data.volumes), len(bpy.data.materials))


def _cache_files(fab):
    return H.cache_files(fab)


def _nifti(path, arr_zyx, affine_ras, dtype=np.int16):
    import nibabel as nib
    img = nib.Nifti1Image(np.asarray(arr_zyx).transpose(2, 1, 0).astype(dtype), affine_ras)
    nib.save(img, str(path))
    return path


def test_operator_imports_nifti(fab, tmp_path):
    arr = np.zeros((6, 7, 8), np.int16) - 1000
    arr[3, 4, 5] = 1500
    aff = np.diag([-0.8, -0.9, 2.5, 1.0])
    aff[:3, 3] = (10, 20, -30)
    p = _nifti(tmp_path / "ct.nii.gz", arr, aff)
    r = bpy.ops.fabrica.import_volume(filepath=str(p), scale=0.01)
    assert r == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    assert obj.type == "VOLUME" and obj.data.fabrica.enabled
    assert tuple(obj.data["fabrica_dims"]) == (8, 7, 6)
    assert obj.data["fabrica_value_max"] == 1500
    bpy.context.view_layer.update()
    arrays, m, meta, labels = fab.addon.readback.volume_arrays(obj)
    assert np.array_equal(arrays, arr.astype(np.float32))
    # voxel (5, 4, 3) in LPS mm: RAS affine with x, y negated, then 0.01 BU per mm
    ras = aff @ np.array([5, 4, 3, 1.0])
    lps = ras * np.array([-1, -1, 1, 1])
    assert np.allclose(m @ np.array([5, 4, 3, 1.0]), np.r_[lps[:3] * 0.01, 1], atol=1e-9)
    # Blender's own volume grid puts that voxel at the same place (its index order is (k, j, i), or (7 - k, j, i)
    # when the swap alone would mirror the transform: vdb_write.PERM_FLIP, which Cycles needs)
    H.landed(fab, obj)
    grid = obj.data.grids[0]
    assert grid.name == "density"
    a = 7 - 3 if fab.addon.vdb_write.flips(np.diag([0.8, 0.9, 2.5, 1.0])) else 3  # the LPS affine's 3 x 3
    assert a == 4  # right-handed: flipped
    assert np.allclose(np.array(obj.matrix_world) @ np.array(grid.matrix_object) @ np.array([a, 4, 5, 1.0]),
                       m @ np.array([5, 4, 3, 1.0]), atol=1e-6)


def test_import_applies_modality_preset(fab, tmp_path):
    arr = np.zeros((4, 4, 4), np.float32)
    p = tmp_path / "mr.npy"
    np.save(p, arr)
    obj, _ = fab.addon.importer.import_volume(bpy.context, str(p), modality="CT")
    assert obj.data.fabrica.preset == "CT_SKIN_BONE"
    lo, hi = fab.addon.tf.preset_window("CT_SKIN_BONE", 0, 1)
    assert obj.data.fabrica.window_center == pytest.approx(lo)
    mr = obj.data.materials[0].node_tree.nodes["Fabrica Window"]
    assert mr.inputs["From Min"].default_value == pytest.approx(lo - hi / 2)


def _bad_inputs(tmp_path):
    import nibabel as nib
    good = _nifti(tmp_path / "ok.nii.gz", np.ones((5, 5, 5)), np.eye(4))
    data = open(good, "rb").read()
    trunc = tmp_path / "trunc.nii.gz"
    trunc.write_bytes(data[: len(data) // 2])
    nan = tmp_path / "nan.npy"
    np.save(nan, np.array([[[np.nan, 1.0], [np.inf, 2.0]]], np.float32))
    zero = tmp_path / "zero.npy"
    np.save(zero, np.zeros((0, 4, 4), np.float32))
    cplx = tmp_path / "c.npy"
    np.save(cplx, np.zeros((3, 3, 3), np.complex64))
    boo = tmp_path / "b.npy"
    np.save(boo, np.zeros((3, 3, 3), bool))
    four = tmp_path / "4d.nii"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4, 3), np.int16), np.eye(4)), str(four))
    return {"truncated": trunc, "zero_axis": zero, "complex": cplx, "bool": boo, "4d": four,
            "missing": tmp_path / "nope.nii", "empty_dir": tmp_path / "emptydir"}, nan


@pytest.mark.parametrize("case", ["truncated", "zero_axis", "complex", "bool", "4d", "missing", "empty_dir"])
def test_bad_input_reports_and_leaves_nothing(fab, tmp_path, case):
    cases, _ = _bad_inputs(tmp_path)
    (tmp_path / "emptydir").mkdir(exist_ok=True)
    before, files = _datablocks(), _cache_files(fab)
    with pytest.raises(RuntimeError) as e:  # operator ERROR reports surface as RuntimeError in background
        bpy.ops.fabrica.import_volume(filepath=str(cases[case]))
    msg = str(e.value)
    assert "Error" in msg and len(msg) > 30, msg
    assert _datablocks() == before
    assert _cache_files(fab) == files


def test_nan_voxels_warn_and_import(fab, tmp_path):
    _, nan = _bad_inputs(tmp_path)
    obj, warnings = fab.addon.importer.import_volume(bpy.context, str(nan))
    assert any("2 of 4 voxels" in w for w in warnings), warnings
    arr = fab.addon.readback.volume_arrays(obj)[0]
    assert np.isfinite(arr).all()


def test_failure_after_vdb_write_cleans_up(fab, tmp_path, monkeypatch):
    """A failure while creating datablocks removes the written VDB and every datablock."""
    p = tmp_path / "v.npy"
    np.save(p, np.ones((3, 3, 3), np.float32))
    before, files = _datablocks(), _cache_files(fab)
    imp = fab.addon.importer

    def boom(*a, **k):
        raise fab.addon.errors.FabricaError("simulated failure")
    monkeypatch.setattr(imp.tf, "ensure_material", boom)
    with pytest.raises(fab.addon.errors.FabricaError):
        imp.import_volume(bpy.context, str(p))
    assert _datablocks() == before and _cache_files(fab) == files  # (it waits: a write the import started lands)


def test_labels_imported_aligned(fab, tmp_path):
    arr = np.zeros((5, 6, 7), np.int16)
    lab = np.zeros((5, 6, 7), np.uint8)
    lab[1:3, 2:4, 3:6] = 4
    aff = np.diag([1.5, 1.5, 3.0, 1.0])
    p = _nifti(tmp_path / "ct.nii", arr, aff)
    pl = _nifti(tmp_path / "lab.nii", lab, aff, dtype=np.uint8)
    obj, _ = fab.addon.importer.import_volume(bpy.context, str(p), labels_path=str(pl))
    labels = fab.addon.readback.volume_arrays(obj)[3]
    assert labels.dtype == np.int32 and np.array_equal(labels, lab)
    assert obj.data["fabrica_has_labels"]


def test_register_unregister_register(fab, tmp_path):
    fab.unregister()
    assert not hasattr(bpy.types.Scene, "fabrica")
    assert not hasattr(bpy.ops.fabrica, "import_volume") or "import_volume" not in dir(bpy.ops.fabrica)
    fab.register()
    assert hasattr(bpy.types.Scene, "fabrica")
    assert bpy.ops.fabrica.import_volume.poll() is True
    # and the engine renders again after the round trip (its GPU objects were released and are rebuilt)
    from helpers import add_camera, add_volume, render, set_ramp, setup_render
    arr = np.zeros((8, 8, 8), np.float32)
    arr[2:6, 2:6, 2:6] = 1000.0
    obj = add_volume(fab, arr, np.eye(4), tmp_path, scale=0.1)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.5, (1, 1, 1, 1)), (1.0, (1, 1, 1, 1))], (0, 1000))
    add_camera((0.35, -3.0, 0.35), (0.35, 0.35, 0.35))
    setup_render(16, 16, transparent=True)
    rgba, _ = render()
    assert rgba[..., 3].max() > 0.9


def test_foreign_vdb_in_ijk_order(fab, tmp_path):
    """A VDB from another tool (plain (i, j, k) index order, no Fabrica metadata) reads back correctly."""
    vdb = fab.addon.vdb_io.openvdb()
    a_xyz = np.zeros((6, 5, 4), np.float32)  # (nx, ny, nz)
    a_xyz[5, 1, 2] = 7.0
    a_xyz[0, 4, 3] = 3.0
    g = vdb.FloatGrid(background=0.0)
    g.copyFromArray(a_xyz)
    M = np.array([[0.5, 0, 0, 10], [0, 0.25, 0, 20], [0, 0, 2.0, 30], [0, 0, 0, 1.0]])
    g.transform = vdb.createLinearTransform(M.T.tolist())
    g.name = "density"
    p = str(tmp_path / "foreign.vdb")
    vdb.write(p, grids=[g])
    vol = fab.addon.readers.read_volume(p)
    # active bounding box of the foreign grid: i 0..5, j 1..4, k 2..3
    assert vol.array.shape == (2, 4, 6)
    assert vol.array[0, 0, 5] == 7.0 and vol.array[1, 3, 0] == 3.0
    assert np.allclose(vol.affine @ np.array([5, 0, 0, 1.0]), M @ np.array([5, 1, 2, 1.0]))


def test_first_time_user_import_then_f12(fab, tmp_path, tmp_out):
    """Import a CT scan into an empty scene with the operator's defaults, press F12: a picture of the scan."""
    from samples import phantoms
    from helpers import render
    a, aff_lps, meta = phantoms.shepp_logan_3d(48, antialias=True)
    p = _nifti(tmp_path / "head.nii.gz", a, np.diag([-1.0, -1.0, 1.0, 1.0]) @ aff_lps)
    assert bpy.context.scene.camera is None
    assert bpy.ops.fabrica.import_volume(filepath=str(p)) == {"FINISHED"}
    scene = bpy.context.scene
    assert scene.render.engine == "FABRICA" and scene.camera is not None
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 96, 96, 100
    rgba, _ = render(str(tmp_out / "first_f12.png"))
    lum = rgba[..., :3].mean(axis=-1)
    covered = np.mean(lum > 0.1)
    assert 0.15 < covered < 0.9, covered  # the head fills a good part of the frame, not all of it


def test_vdb_import_keeps_its_label_grid(fab, tmp_path):
    V = fab.addon.volume
    arr = np.arange(60, dtype=np.float32).reshape(3, 4, 5)
    lab = (np.arange(60).reshape(3, 4, 5) % 3).astype(np.int32)
    vol = V.finalize(arr, np.eye(4), {"modality": "CT"})
    p = str(tmp_path / "with_labels.vdb")
    fab.addon.vdb_io.write_vdb(p, vol, lab)
    obj, _ = fab.addon.importer.import_volume(bpy.context, p, directory=str(tmp_path))
    assert obj.data["fabrica_has_labels"]
    assert np.array_equal(fab.addon.readback.volume_arrays(obj)[3], lab)


def test_failed_import_keeps_users_materials(fab, tmp_path, monkeypatch):
    """A failure after the TF material was made removes that material, never one the user already had under the
    same name (it is not reused either)."""
    p = tmp_path / "v.npy"
    np.save(p, np.ones((3, 3, 3), np.float32))
    mine = bpy.data.materials.new("Fabrica TF v")
    imp = fab.addon.importer

    def boom(*a, **k):
        raise fab.addon.errors.FabricaError("simulated failure after the material")
    monkeypatch.setattr(imp.tf, "apply_preset", boom)
    with pytest.raises(fab.addon.errors.FabricaError):
        imp.import_volume(bpy.context, str(p), name="v")
    assert list(bpy.data.materials) == [mine] and len(bpy.data.volumes) == 0
    monkeypatch.undo()
    obj, _ = imp.import_volume(bpy.context, str(p), name="v")
    assert obj.data.materials[0] != mine and mine.name == "Fabrica TF v"


def test_unknown_preset_is_refused_before_anything_is_written(fab, tmp_path):
    p = tmp_path / "v.npy"
    np.save(p, np.ones((3, 3, 3), np.float32))
    files = _cache_files(fab)
    with pytest.raises(fab.addon.errors.FabricaError, match="unknown transfer-function preset"):
        fab.addon.importer.import_volume(bpy.context, str(p), preset="NOPE")
    assert _cache_files(fab) == files and len(bpy.data.objects) == 0


def test_operator_dicom_folder_with_two_series(fab, tmp_path):
    """File > Import on a folder of two DICOM series: an error report that lists them (nothing created), then the
    operator's series choice imports the chosen one in HU."""
    from pydicom.uid import generate_uid
    from test_readers import phantom, write_series
    d = tmp_path / "two"
    u1, u2 = generate_uid(), generate_uid()
    write_series(d / "s1", phantom(np.int16, seed=1), uid=u1, desc="first series")
    write_series(d / "s2", phantom(np.int16, seed=2, nz=4), uid=u2, desc="second series")
    before = _datablocks()
    with pytest.raises(RuntimeError) as e:
        bpy.ops.fabrica.import_volume(filepath=str(d) + "/", directory=str(d) + "/")
    assert "first series" in str(e.value) and "second series" in str(e.value)
    assert _datablocks() == before
    r = bpy.ops.fabrica.import_volume(filepath=str(d) + "/", directory=str(d) + "/", series=u2)
    assert r == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    assert tuple(obj.data["fabrica_dims"])[2] == 4 and obj.data["fabrica_modality"] == "CT"
    assert obj.data["fabrica_units"] == "HU"


def test_import_seeds_the_readback_cache_with_what_the_file_holds(fab, tmp_path):
    """The importer puts the written arrays into the read-back cache (the first render reads nothing back): the
    seeded entry equals reading the .vdb from disk -- voxels, labels, voxel-to-mm matrix and metadata."""
    import nibabel as nib
    from samples import phantoms
    hu, labels, aff, _ = phantoms.torso(20)
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ aff
    p, pl = tmp_path / "t.nii.gz", tmp_path / "t_labels.nii.gz"
    nib.save(nib.Nifti1Image(np.ascontiguousarray(hu.transpose(2, 1, 0)), ras), str(p))
    nib.save(nib.Nifti1Image(np.ascontiguousarray(labels.transpose(2, 1, 0)), ras), str(pl))
    RB = fab.addon.readback
    obj, _ = fab.addon.importer.import_volume(bpy.context, str(p), labels_path=str(pl), directory=str(tmp_path))
    path = RB.vdb_path(obj.data)
    seeded = RB.read_cached(path)
    fab.addon.cache_writer.wait()  # the background write lands (docs/import.md): what this test checks
    assert RB.read_cached(path) is seeded  # the landed cache keeps the seeded entry (and its key)
    RB.clear_cache()
    disk = RB.read_cached(path)
    assert seeded is not disk
    assert seeded.key[0] == disk.key[0]
    assert np.array_equal(seeded.array, disk.array) and seeded.array.dtype == disk.array.dtype == np.float32
    assert np.array_equal(seeded.labels, disk.labels)
    assert np.allclose(seeded.grid_affine, disk.grid_affine, rtol=0, atol=1e-12)
    assert seeded.meta == disk.meta


@pytest.mark.parametrize("when", ["after reading", "while converting"])
def test_import_job_reports_progress_and_cancels_cleanly(fab, tmp_path, when):
    """The background import (what the operator runs with a window): progress goes up step by step with a text;
    Esc (cancel) after the read or during the conversion leaves no file, no cached arrays and no datablock. (The
    read writes nothing: the cache is written after the volume is made, tests/test_bgwrite.py.)"""
    import nibabel as nib
    I = fab.addon.importer
    arr = (np.random.default_rng(0).random((20, 21, 22)) * 1000).astype(np.int16)
    p = tmp_path / "scan.nii.gz"
    nib.save(nib.Nifti1Image(arr.transpose(2, 1, 0), np.eye(4)), str(p))
    out = tmp_path / "cache"
    out.mkdir()
    job = I.ImportJob(str(p), str(out)).start()
    assert job.wait(60) and job.error is None and job.prepared is not None
    assert job.prepared.pending and job.prepared.write is not None and job.fraction >= 0.95 and job.text
    assert not os.path.exists(job.prepared.vdb_file)
    fab.addon.readback.forget(job.prepared.vdb_file)
    seen = []
    job = I.ImportJob(str(p), str(out))
    real = job._progress

    def progress(f, text):
        seen.append(f)
        real(f, text)
        if (when == "after reading" and f == 0.0) or (when == "while converting" and text.startswith("Converting")):
            job.cancel()
    job._progress = progress
    job.start()
    assert job.wait(60)
    assert isinstance(job.error, I.ImportCancelled) and "nothing was created" in str(job.error)
    assert seen == sorted(seen) and len(seen) >= (1 if when == "after reading" else 2)
    assert os.listdir(out) == []
    assert not any(k[0].startswith(str(out)) for k in fab.addon.readback._CACHE)
    assert len(bpy.data.volumes) == 0 and len(bpy.data.objects) == 0


@pytest.mark.parametrize("dtype", ["int16", "uint8", "float32", "float64_nan", "float64_tiny"])
def test_import_measured_range_is_the_arrays(fab, tmp_path, dtype):
    """The import hands the reader's measured (min, max) to the first frame (readback.seed_pending), so the frame
    does not scan the array for it again: it must be the float32 array's exact min and max -- also where the
    reader replaced NaN/Inf, and for float64 values that float32 rounds (rounding is monotonic)."""
    rng = np.random.default_rng(3)
    a = rng.normal(0.0, 1.0, (6, 7, 8))
    if dtype == "int16":
        a = np.rint(a * 900).astype(np.int16)
    elif dtype == "uint8":
        a = np.clip(np.rint(a * 60 + 128), 0, 255).astype(np.uint8)
    elif dtype == "float32":
        a = a.astype(np.float32)
    elif dtype == "float64_nan":
        a[1, 2, 3], a[4, 5, 6], a[0, 0, 0] = np.nan, np.inf, -np.inf
    else:  # values float32 cannot hold: the extremes differ from their float64 values in the last bits
        a = 1.0 + a * 1e-9
    p = tmp_path / f"r_{dtype}.npy"
    np.save(p, a)
    obj, _ = fab.addon.importer.import_volume(bpy.context, str(p))
    va = fab.addon.readback.read_cached(fab.addon.readback.vdb_path(obj.data))
    arr = va.array
    assert arr.dtype == np.float32 and va.value_range is not None
    assert va.value_range == (float(arr.min()), float(arr.max()))
    snap = fab.addon.render.snapshot
    dg = bpy.context.evaluated_depsgraph_get()
    items = [v for v in snap.snapshot(None, dg, views=[]).volumes if v.name == obj.name]
    assert len(items) == 1 and items[0].known_range == va.value_range  # what the frame uses
    assert fab.addon.render.derived.value_range(items[0]) == (float(arr.min()), float(arr.max()))
