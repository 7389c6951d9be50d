"""The .vdb caches (issue 13, part 4): reuse, cleaning (operator, on save, after undo), saving elsewhere,
relocating, a missing cache with its one-click re-import, and what a deleted volume leaves in memory."""
import os
import shutil

import bpy
import numpy as np
import pytest

from helpers import add_camera, landed, render, set_ramp, setup_render

RAMP = [(0.0, (0, 0, 0, 0)), (0.3, (0.9, 0.5, 0.3, 0.0)), (1.0, (1, 1, 0.9, 0.8))]


def _scan(path, n=20, seed=0):
    import nibabel as nib
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    a = np.clip(1.0 - np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2) / (0.45 * n), 0, 1) * 1000 + seed
    nib.save(nib.Nifti1Image(a.astype(np.int16).transpose(2, 1, 0), np.diag([-2.0, -2.0, 2.0, 1.0])), str(path))
    return str(path)


def _files(d):
    return sorted(os.listdir(d)) if os.path.isdir(d) else []


def _import(fab, path, **kw):
    assert bpy.ops.fabrica.import_volume(filepath=str(path), **kw) == {"FINISHED"}
    return bpy.context.view_layer.objects.active


def _view(obj):
    set_ramp(obj, RAMP, (0, 1000))
    add_camera((0.5, -1.6, 0.4), (0.0, 0.0, 0.0))
    setup_render(32, 32)


def test_same_source_same_options_reuses_the_vdb(fab, tmp_path):
    """A second import of the same file with the same options points at the same .vdb, which is not written
    again (its time stays); other options or a changed source make a new one."""
    I = fab.addon.importer
    p = _scan(tmp_path / "head.nii.gz")
    a = fab.api.import_volume(p, directory=str(tmp_path / "c"), setup_scene=False, wait_for_cache=True)
    f = fab.addon.readback.vdb_path(a.data)
    t = os.stat(f).st_mtime_ns
    b, _ = I.import_volume(bpy.context, p, directory=str(tmp_path / "c"))
    assert fab.addon.readback.vdb_path(b.data) == f and os.stat(f).st_mtime_ns == t
    assert np.array_equal(fab.addon.readback.volume_arrays(b)[0], fab.addon.readback.volume_arrays(a)[0])
    sec = b.data["fabrica_import_seconds"]
    assert sec.get("reuse_vdb") is not None and sec["read"] == 0.0 and "write_vdb" not in sec
    # the first import read the scan; its .vdb was written in the background, not during the import
    assert a.data["fabrica_import_seconds"]["read"] > 0 and "write_vdb" not in a.data["fabrica_import_seconds"]
    ct = fab.api.import_volume(p, directory=str(tmp_path / "c"), modality="CT", setup_scene=False, wait_for_cache=True)
    assert fab.addon.readback.vdb_path(ct.data) != f
    _scan(p, seed=7)  # the source changed (content, time)
    os.utime(p, ns=(t + 10 ** 9, t + 10 ** 9))
    d = fab.api.import_volume(p, directory=str(tmp_path / "c"), setup_scene=False, wait_for_cache=True)
    assert fab.addon.readback.vdb_path(d.data) not in (f, fab.addon.readback.vdb_path(ct.data))
    assert len(_files(tmp_path / "c")) == 3


def test_failed_import_never_removes_a_reused_cache(fab, tmp_path, monkeypatch):
    """An import that fails after reusing an existing .vdb leaves it: the first volume still uses it."""
    I = fab.addon.importer
    p = _scan(tmp_path / "head.nii.gz")
    a = fab.api.import_volume(p, directory=str(tmp_path), setup_scene=False, wait_for_cache=True)
    f = fab.addon.readback.vdb_path(a.data)

    def boom(*a, **k):
        raise fab.addon.errors.FabricaError("simulated failure")
    monkeypatch.setattr(I.tf, "ensure_material", boom)
    with pytest.raises(fab.addon.errors.FabricaError):
        I.import_volume(bpy.context, p, directory=str(tmp_path))
    assert os.path.exists(f) and len(bpy.data.volumes) == 1


def test_clean_removes_what_no_volume_uses(fab, tmp_path):
    """Delete one of two imports: Clean Unused Caches removes its .vdb and its label-edit sidecar, keeps the
    other's; a second clean finds nothing."""
    C = fab.addon.caches
    bpy.ops.fabrica.clean_caches()  # what earlier tests of this session left
    a = _import(fab, _scan(tmp_path / "a.nii.gz"))
    b = _import(fab, _scan(tmp_path / "b.nii.gz", seed=3))
    landed(fab, a, b)
    fa, fb = (fab.addon.readback.vdb_path(o.data) for o in (a, b))
    side = fab.addon.effects.clip.edits.sidecar_path(fb, "t0")
    np.save(side, np.arange(3))
    bpy.data.objects.remove(b)  # the volume datablock is an orphan now (0 users): gone at save
    assert {p for p, _ in C.unused()} == {os.path.realpath(fb), os.path.realpath(side)}
    assert bpy.ops.fabrica.clean_caches() == {"FINISHED"}
    assert os.path.exists(fa) and not os.path.exists(fb) and not os.path.exists(side)
    assert C.unused() == []


def test_import_undo_clean_leaves_no_file(fab, tmp_path):
    """Import, undo: the volume is gone and so, after Clean (the session's caches), is its file."""
    d = fab.addon.importer.cache_dir()
    bpy.ops.fabrica.clean_caches()  # what earlier tests of this session left
    before = _files(d)
    bpy.ops.ed.undo_push(message="before import")
    assert bpy.ops.fabrica.import_volume("EXEC_DEFAULT", True, filepath=_scan(tmp_path / "u.nii.gz")) == {"FINISHED"}
    landed(fab, bpy.context.view_layer.objects.active)
    assert len(bpy.data.volumes) == 1 and len(_files(d)) == len(before) + 1
    bpy.ops.ed.undo()
    assert len(bpy.data.volumes) == 0
    assert bpy.ops.fabrica.clean_caches() == {"FINISHED"}
    assert _files(d) == before


def test_clean_on_save_preference(fab, tmp_path):
    """With the preference on, saving removes the session's unused caches (the saved file needs none of them);
    off, saving keeps them."""
    prefs = fab.addon.caches.preferences()
    assert prefs is not None and prefs.clean_caches_on_save is False
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "s.blend"))
    keep = _import(fab, _scan(tmp_path / "k.nii.gz"))
    gone = _import(fab, _scan(tmp_path / "g.nii.gz", seed=2))
    fk, fg = (fab.addon.readback.vdb_path(o.data) for o in (keep, gone))
    assert os.path.dirname(fk) == str(tmp_path / "fabrica_cache")
    bpy.data.objects.remove(gone)
    bpy.ops.wm.save_mainfile()
    assert os.path.exists(fg)
    prefs.clean_caches_on_save = True
    try:
        bpy.ops.wm.save_mainfile()
    finally:
        prefs.clean_caches_on_save = False
    assert os.path.exists(fk) and not os.path.exists(fg)


def test_folder_scope_spares_the_shared_user_folder(fab, tmp_path):
    """'All in //fabrica_cache' removes an unused cache another session left beside this .blend, never a file in
    the user folder that every unsaved file shares."""
    C = fab.addon.caches
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "f.blend"))
    d = tmp_path / "fabrica_cache"
    d.mkdir()
    old = d / "old-0123456789ab.vdb"
    shutil.copy(fab.addon.vdb_io.__file__, old)  # any bytes: only the name matters to the clean-up
    other = os.path.join(fab.addon.importer.user_cache_dir(), "other-0123456789ab.vdb")
    shutil.copy(fab.addon.vdb_io.__file__, other)
    try:
        assert bpy.ops.fabrica.clean_caches(scope="SESSION") == {"FINISHED"}
        assert old.exists()
        assert bpy.ops.fabrica.clean_caches(scope="FOLDER") == {"FINISHED"}
        assert not old.exists() and os.path.exists(other)
    finally:
        if os.path.exists(other):
            os.unlink(other)


def test_save_elsewhere_and_relocate_keep_rendering(fab, tmp_path):
    """Import into a saved .blend (the cache goes to //fabrica_cache, a relative path), Save As into another
    folder (Blender remaps the path), and move the first folder somewhere else entirely and open it there:
    every time the same picture."""
    a = tmp_path / "a"
    a.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(a / "scene.blend"))
    obj = _import(fab, _scan(tmp_path / "scan.nii.gz"))
    landed(fab, obj)
    assert obj.data.filepath.startswith("//fabrica_cache/")
    _view(obj)
    bpy.ops.wm.save_mainfile()
    ref, _ = render()
    b = tmp_path / "b"
    b.mkdir()
    bpy.ops.wm.save_as_mainfile(filepath=str(b / "copy.blend"))
    assert bpy.data.volumes[0].filepath.startswith("//")
    assert np.abs(render()[0] - ref).max() < 1e-6
    moved = tmp_path / "moved"
    shutil.move(str(a), str(moved))
    fab.addon.readback.clear_cache()
    bpy.ops.wm.open_mainfile(filepath=str(moved / "scene.blend"))
    assert os.path.exists(fab.addon.readback.vdb_path(bpy.data.volumes[0]))
    assert np.abs(render()[0] - ref).max() < 1e-6


def test_missing_cache_is_said_and_reimported_in_one_click(fab, tmp_path, capfd):
    """The cache of a saved scene is deleted: the panel shows it missing with the source, F12 warns and names the
    Re-import button; Re-import from Source rebuilds it from the stored source and options and keeps the user's
    TF, window, mode and settings: the same picture as before."""
    UI = fab.addon.render.ui
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    src = _scan(tmp_path / "scan.nii.gz")
    obj = fab.api.import_volume(src, modality="CT", setup_scene=False, wait_for_cache=True)
    _view(obj)
    fs = obj.data.fabrica
    fs.window_center, fs.window_width, fs.opacity_scale, fs.shading = 420.0, 900.0, 1.7, False
    ref, _ = render()
    tf_before = list(fab.addon.tf.lut_from_ramp(fab.addon.tf.find_ramp(obj.data)).ravel())
    f = fab.addon.readback.vdb_path(obj.data)
    os.unlink(f)
    fab.addon.readback.clear_cache()
    state, lines = UI.volume_status(obj.data)
    assert state == "MISSING" and os.path.basename(f) in lines[0] and src in lines[1]
    capfd.readouterr()
    render()
    out = capfd.readouterr().out
    assert "Re-import from Source" in out and os.path.basename(f) in out, out
    assert bpy.ops.fabrica.reimport_volume(volume=obj.data.name) == {"FINISHED"}
    assert UI.volume_status(obj.data)[0] == "OK" and obj.data.filepath.startswith("//")
    assert (fs.window_center, fs.window_width, fs.opacity_scale, fs.shading) == (420.0, 900.0,
                                                                                 pytest.approx(1.7), False)
    assert obj.data["fabrica_modality"] == "CT"
    assert list(fab.addon.tf.lut_from_ramp(fab.addon.tf.find_ramp(obj.data)).ravel()) == tf_before
    assert np.abs(render()[0] - ref).max() < 1e-6


def test_reimport_without_source_says_so_and_changes_nothing(fab, tmp_path):
    src = _scan(tmp_path / "scan.nii.gz")
    obj = _import(fab, src)
    before = obj.data.filepath
    os.unlink(src)
    with pytest.raises(RuntimeError) as e:
        bpy.ops.fabrica.reimport_volume(volume=obj.data.name)
    assert "source" in str(e.value) and "scan.nii.gz" in str(e.value) and obj.data.name in str(e.value)
    assert obj.data.filepath == before


def test_deleted_volume_leaves_nothing_in_memory(fab, tmp_path):
    """Render a volume, delete it, render again: its read-back arrays, derived arrays and textures are gone."""
    R = fab.addon.render
    obj = _import(fab, _scan(tmp_path / "m.nii.gz"))
    landed(fab, obj)
    _view(obj)
    render()
    path = fab.addon.readback.vdb_path(obj.data)
    assert any(k[0] == path for k in fab.addon.readback._CACHE)
    assert any(path in repr(k) for k in R.gpu_util.cached_keys())
    bpy.data.objects.remove(obj)
    render()
    assert not any(k[0] == path for k in fab.addon.readback._CACHE)
    assert not any(path in repr(k) for k in R.gpu_util.cached_keys())
    assert not any(path in repr(k) for k in R.derived._cache)
