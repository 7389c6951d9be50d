"""An import that never waits for its cache (issue 21, item 4; docs/import.md): the volume renders from the
arrays the import seeded while a child process writes the .vdb; the datablock gets its path only once the file is
complete and checked. A killed writer, a crash of Blender mid-write, a cancel and a failed write leave no file at
the cache's name and no datablock pointing at a half file; saving waits; a reopened file uses the cache; a
``blender -b`` script's pending writes finish at exit."""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import bpy
import numpy as np
import pytest

from helpers import add_camera, compare_covered, render, set_ramp, setup_render

RAMP = [(0.0, (0, 0, 0, 0)), (0.3, (0.9, 0.5, 0.3, 0.0)), (1.0, (1, 1, 0.9, 0.8))]
SPACING = (0.8, 0.9, 2.5)  # anisotropic, like a real CT


def _scan(path, shape=(14, 20, 24), seed=0, noise=False):
    """An int16 NIfTI: a ball (+ noise, which makes a large file slow to compress: a write that lasts)."""
    import nibabel as nib
    nz, ny, nx = shape
    z, y, x = np.mgrid[:nz, :ny, :nx].astype(np.float32)
    r = np.sqrt(((x - nx / 2) / nx) ** 2 + ((y - ny / 2) / ny) ** 2 + ((z - nz / 2) / nz) ** 2)
    a = np.clip(1.0 - r / 0.45, 0, 1) * 1000 + seed
    if noise:
        a += np.random.default_rng(seed).random(a.shape, dtype=np.float32) * 200
    aff = np.diag([-SPACING[0], -SPACING[1], SPACING[2], 1.0])  # RAS, centred on the origin
    aff[:3, 3] = [SPACING[0] * (nx - 1) / 2, SPACING[1] * (ny - 1) / 2, -SPACING[2] * (nz - 1) / 2]
    nib.save(nib.Nifti1Image(a.astype(np.int16).transpose(2, 1, 0), aff), str(path))
    return str(path)


BIG = (160, 256, 256)  # 10 M voxels of noise: the child's write takes about a second here
BIG_SCALE = 0.006  # Blender units per mm: the box is about 1.3 x 1.4 x 2.4 units


def _files(d):
    return sorted(os.listdir(d)) if os.path.isdir(d) else []


def _view(obj, size=32, far=1.0):
    set_ramp(obj, RAMP, (0, 1000))
    add_camera((0.5 * far, -1.6 * far, 0.4 * far), (0.0, 0.0, 0.0))
    setup_render(size, size)


def _check_picture(fab, rgba, label):
    compare_covered(fab, rgba, mean=1.5e-5, mx=7e-3, min_cover=0.05, label=label)


def _pending(fab, obj):
    return fab.addon.readback.pending_path(obj.data)


def _writing_job(fab, path, timeout=600):
    """The job of ``path`` once its child process is writing the .vdb's temporary file."""
    j = fab.addon.cache_writer.job(path)
    assert j is not None and j.state == "writing"
    t = time.monotonic() + timeout
    tmp = fab.addon.cache_writer.temp_name(path, "vdb")
    while not os.path.exists(tmp):
        assert j.state == "writing", (j.state, j.error)
        assert time.monotonic() < t, "the writer never started writing the .vdb"
        time.sleep(0.005)
    return j


def test_import_renders_from_memory_then_from_the_cache(fab, tmp_path):
    """Right after the import the datablock has no path (it waits for its cache) and F12 renders from the seeded
    arrays, matching the numpy reference; once the write lands the datablock points at the complete file, which
    holds exactly those arrays, the read-back entry is the same object (nothing re-read or rebuilt) and F12 gives
    the same picture bit for bit."""
    RB, CW = fab.addon.readback, fab.addon.cache_writer
    obj, _ = fab.addon.importer.import_volume(bpy.context, _scan(tmp_path / "s.nii.gz"),
                                              directory=str(tmp_path / "c"), scale=0.08)
    path = _pending(fab, obj)
    assert obj.data.filepath == "" and path and os.path.dirname(path) == str(tmp_path / "c")
    assert fab.addon.render.ui.volume_status(obj.data)[0] == "WRITING"
    seeded = RB.read_cached(path)
    assert not any(k[0] == path and k != seeded.key for k in RB._CACHE)  # nothing read from a file
    _view(obj)
    before, _ = render(str(tmp_path / "memory.png"))
    compare_covered(fab, before, mean=1.5e-5, mx=7e-3, min_cover=0.1, label="from memory")
    assert CW.wait() == []
    assert obj.data.filepath == path and _pending(fab, obj) is None and fab.addon.readback.PENDING_PROP not in obj.data
    assert obj.data.grids.is_loaded and fab.addon.render.ui.volume_status(obj.data)[0] == "OK"
    assert _files(tmp_path / "c") == [os.path.basename(path)]  # no temporary file left
    assert RB.read_cached(path) is seeded
    disk, labels = fab.addon.vdb_io.read_vdb(path)
    assert np.array_equal(disk.array, seeded.array) and labels is None
    assert np.allclose(disk.affine, seeded.grid_affine, rtol=0, atol=1e-12)
    after, _ = render()
    assert np.array_equal(after, before)


def test_killed_writer_leaves_no_file_and_no_path(fab, tmp_path):
    """Kill the writer process mid-write: the write fails with the reason, no file at the cache's name and no
    temporary file stay, the datablock never gets a path; the volume still renders from memory and the panel says
    it has no cache; a saved file then names the missing cache and Re-import from Source writes it: the same
    picture."""
    CW, UI = fab.addon.cache_writer, fab.addon.render.ui
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "k.blend"))
    obj, _ = fab.addon.importer.import_volume(bpy.context, _scan(tmp_path / "big.nii", BIG, noise=True),
                                              scale=BIG_SCALE)
    path = _pending(fab, obj)
    d = os.path.dirname(path)
    j = _writing_job(fab, path)
    os.kill(j._proc.pid, signal.SIGKILL)
    assert j.join(60) and j.state == "failed" and "signal 9" in j.error, (j.state, j.error)
    assert not os.path.exists(path) and _files(d) == []
    CW.land()
    assert obj.data.filepath == "" and _pending(fab, obj) == path
    state, lines = UI.volume_status(obj.data)
    assert state == "NO_CACHE" and "failed" in lines[0] and "signal 9" in lines[0]
    _view(obj, 24, far=2.5)
    ref, _ = render()
    _check_picture(fab, ref, "killed writer: from memory")
    bpy.ops.wm.save_mainfile()  # saving with a failed write: no path is saved
    assert obj.data.filepath == "" and not os.path.exists(path)
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "k.blend"))
    vol = bpy.data.volumes[0]
    assert vol.filepath == "" and UI.volume_status(vol)[0] == "MISSING"
    with pytest.raises(fab.addon.errors.FabricaError, match="never completed"):
        fab.addon.readback.read_volume(vol)
    assert bpy.ops.fabrica.reimport_volume(volume=vol.name) == {"FINISHED"}
    assert vol.filepath.startswith("//fabrica_cache/") and UI.volume_status(vol)[0] == "OK"
    assert os.path.isfile(path) and _files(d) == [os.path.basename(path)]
    assert np.array_equal(render()[0], ref)


def test_cancel_mid_write_leaves_no_file(fab, tmp_path):
    """Cancel Cache Write while the child writes: no file at the cache's name, no temporary file; the datablock
    has no path and keeps rendering from memory; a second cancel says there is nothing to cancel."""
    CW, UI = fab.addon.cache_writer, fab.addon.render.ui
    obj, _ = fab.addon.importer.import_volume(bpy.context, _scan(tmp_path / "big.nii", BIG, noise=True),
                                              directory=str(tmp_path / "c"), scale=BIG_SCALE)
    path = _pending(fab, obj)
    j = _writing_job(fab, path)
    assert bpy.ops.fabrica.cancel_cache_write(volume=obj.data.name) == {"FINISHED"}
    assert j.state == "cancelled" and not j._thread.is_alive()
    assert j._proc.poll() is not None  # the child is gone too
    assert _files(tmp_path / "c") == []
    CW.land()
    assert obj.data.filepath == "" and UI.volume_status(obj.data)[0] == "NO_CACHE"
    assert "cancelled" in UI.volume_status(obj.data)[1][0]
    _view(obj, 24, far=2.5)
    _check_picture(fab, render()[0], "cancelled: from memory")
    assert bpy.ops.fabrica.cancel_cache_write(volume=obj.data.name) == {"CANCELLED"}


def test_failed_write_names_the_reason_and_keeps_rendering(fab, tmp_path):
    """A cache folder that cannot be made (a file is in the way): the write fails naming it, nothing is written,
    the volume renders from memory."""
    (tmp_path / "blocked").write_text("not a folder")
    obj, _ = fab.addon.importer.import_volume(bpy.context, _scan(tmp_path / "s.nii.gz"),
                                              directory=str(tmp_path / "blocked" / "c"), scale=0.08)
    path = _pending(fab, obj)
    fab.addon.cache_writer.wait()
    j = fab.addon.cache_writer.job(path)
    assert j.state == "failed" and "blocked" in j.error, j.error
    state, lines = fab.addon.render.ui.volume_status(obj.data)
    assert state == "NO_CACHE" and "blocked" in lines[0]
    _view(obj)
    _check_picture(fab, render()[0], "failed write: from memory")


def test_api_import_waits_for_its_cache_when_asked(fab, tmp_path):
    """``api.import_volume(..., wait_for_cache=True)`` (a farm script that copies or packs the file right after the
    import) returns with the datablock pointing at the complete, loaded cache and no temporary file; a copy made at
    once is a valid .vdb with the volume's voxels. Without it the same call returns while the write runs (no path
    yet). A write that fails raises FabricaError naming the cache and the reason, and leaves no object, datablock,
    material or file."""
    import shutil
    RB, CW, UI = fab.addon.readback, fab.addon.cache_writer, fab.addon.render.ui
    later = fab.api.import_volume(_scan(tmp_path / "t.nii.gz", seed=5), directory=str(tmp_path / "c"),
                                  scale=0.08, setup_scene=False)
    assert later.data.filepath == "" and CW.busy(_pending(fab, later))
    obj = fab.api.import_volume(_scan(tmp_path / "s.nii.gz"), directory=str(tmp_path / "c"), scale=0.08,
                                setup_scene=False, wait_for_cache=True)
    path = RB.vdb_path(obj.data)
    assert os.path.dirname(path) == str(tmp_path / "c") and os.path.isfile(path)
    assert obj.data.filepath == path and _pending(fab, obj) is None and RB.PENDING_PROP not in obj.data
    assert obj.data.grids.is_loaded and UI.volume_status(obj.data)[0] == "OK"
    copy = shutil.copyfile(path, tmp_path / "copy.vdb")
    disk, labels = fab.addon.vdb_io.read_vdb(str(copy))
    assert np.array_equal(disk.array, RB.volume_arrays(obj)[0]) and labels is None
    assert float(disk.array.max()) > 0
    assert CW.wait() == [] and sorted(_files(tmp_path / "c")) == sorted([os.path.basename(path),
                                                                         os.path.basename(RB.vdb_path(later.data))])
    bpy.ops.wm.read_homefile(use_empty=True)
    (tmp_path / "blocked").write_text("not a folder")
    with pytest.raises(fab.addon.errors.FabricaError, match="blocked") as e:
        fab.api.import_volume(_scan(tmp_path / "u.nii.gz", seed=9), directory=str(tmp_path / "blocked" / "c"),
                              scale=0.08, setup_scene=False, wait_for_cache=True)
    assert str(tmp_path / "blocked" / "c") in str(e.value) and "could not be written" in str(e.value)
    assert len(bpy.data.objects) == 0 and len(bpy.data.volumes) == 0 and len(bpy.data.materials) == 0
    assert not (tmp_path / "blocked" / "c").exists()


def test_save_waits_and_a_fresh_process_renders_the_same(fab, tmp_path):
    """Import into a saved file and save at once: saving waits for the write (a line per cache), the saved file
    points at the complete cache; a fresh Blender process opening it renders bit for bit what this one rendered
    from memory."""
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "s.blend"))
    obj, _ = fab.addon.importer.import_volume(bpy.context, _scan(tmp_path / "big.nii", BIG, noise=True),
                                              scale=BIG_SCALE)
    assert obj.data.filepath == "" and fab.addon.cache_writer.busy(_pending(fab, obj))
    _view(obj, 24, far=2.5)
    ref, _ = render()
    _check_picture(fab, ref, "before saving: from memory")
    bpy.ops.wm.save_mainfile()
    assert obj.data.filepath.startswith("//fabrica_cache/") and _pending(fab, obj) is None
    path = fab.addon.readback.vdb_path(obj.data)
    assert os.path.isfile(path) and _files(os.path.dirname(path)) == [os.path.basename(path)]
    s = _script(tmp_path, """
        import numpy as np
        bpy.utils.expose_bundled_modules()
        sys.path.insert(0, sys.argv[3])
        from helpers import render
        bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
        rgba, _ = render()
        np.save(sys.argv[2], rgba)
        print("FILEPATH", bpy.data.volumes[0].filepath)
    """)
    out = tmp_path / "fresh.npy"
    p = subprocess.run([sys.executable, str(s), str(tmp_path / "s.blend"), str(out),
                        os.path.dirname(os.path.abspath(__file__))], env=dict(os.environ), capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "FILEPATH //fabrica_cache/" in p.stdout
    assert np.array_equal(np.load(out), ref)


def _script(tmp_path, body):
    head = textwrap.dedent("""
        import os, sys, time, bpy
        bpy.ops.preferences.addon_enable(module="bl_ext.user_default.fabrica")
        from bl_ext.user_default.fabrica import api
    """)
    s = tmp_path / "child.py"
    s.write_text(head + textwrap.dedent(body))
    return s


def test_batch_script_exit_finishes_the_write(fab, tmp_path):
    """A `blender -b`-like script imports and renders at once (from memory) and ends: its pending write finishes
    before the process exits: the cache is complete and holds the scan, no temporary file is left."""
    src = _scan(tmp_path / "big.nii", BIG, noise=True)
    s = _script(tmp_path, """
        obj = api.import_volume(sys.argv[1], directory=sys.argv[2])
        from bl_ext.user_default.fabrica.addon import readback
        print("PENDING", readback.pending_path(obj.data), repr(obj.data.filepath))
        bpy.context.scene.render.resolution_x = bpy.context.scene.render.resolution_y = 16
        bpy.context.scene.render.filepath = os.path.join(sys.argv[2], "..", "f.png")
        assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    """)
    c = tmp_path / "c"
    p = subprocess.run([sys.executable, str(s), src, str(c)], env=dict(os.environ), capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("PENDING "))
    path = line.split()[1]
    assert line.endswith("''") and os.path.dirname(path) == str(c)  # rendered before the cache was there
    assert "finishing the cache" in p.stdout or os.path.isfile(path)
    assert _files(c) == [os.path.basename(path)]
    vol, _ = fab.addon.vdb_io.read_vdb(path)
    assert vol.array.shape == BIG and np.array_equal(vol.array, fab.addon.readers.read_volume(src).array)


def test_crash_mid_write_leaves_only_temporary_files_the_next_start_removes(fab, tmp_path):
    """Blender dies (SIGKILL) while its cache is written, after a file was written without the save handlers (as
    an autosave does): no file at the cache's name; what remains are temporary files of a dead process, which the
    next start removes. The file that was written has no path on its volume: it says the cache was never
    completed, and Re-import from Source brings the picture back."""
    C, CW = fab.addon.caches, fab.addon.cache_writer
    src = _scan(tmp_path / "big.nii", BIG, noise=True)
    s = _script(tmp_path, """
        obj = api.import_volume(sys.argv[1], name="crash", scale=0.006)
        from bl_ext.user_default.fabrica.addon import readback, cache_writer
        bpy.data.libraries.write(sys.argv[2], {bpy.context.scene}, fake_user=True)
        print("READY", readback.pending_path(obj.data), flush=True)
        time.sleep(600)
    """)
    blend = tmp_path / "autosave.blend"
    p = subprocess.Popen([sys.executable, str(s), src, str(blend)], env=dict(os.environ), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        line = ""
        while not line.startswith("READY"):
            line = p.stdout.readline()
            assert line, p.stderr.read()[-3000:]
        path = line.split()[1]
        d = os.path.dirname(path)
        t = time.monotonic() + 600  # the writer runs at the lowest priority: slow on a busy machine
        while not any(n.startswith(os.path.basename(path) + ".vdb-") for n in _files(d)):
            assert time.monotonic() < t and p.poll() is None
            time.sleep(0.005)
        os.kill(p.pid, signal.SIGKILL)
        p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
    time.sleep(0.5)  # the orphaned writer notices the end of its stdin and leaves
    left = [n for n in _files(d) if n.startswith(os.path.basename(path))]
    assert not os.path.exists(path) and left and all(n.endswith(".tmp") for n in left), left
    assert all(CW.stale_temp(os.path.join(d, n)) for n in left)
    C.register()  # what the next start does (the add-on registers): the dead writer's files go
    assert not any(n.startswith(os.path.basename(path)) for n in _files(d))
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    vol = bpy.data.volumes["crash"]
    assert vol.filepath == "" and fab.addon.render.ui.volume_status(vol)[0] == "MISSING"
    assert bpy.ops.fabrica.reimport_volume(volume=vol.name) == {"FINISHED"}
    assert os.path.isfile(fab.addon.readback.vdb_path(vol)) and vol.filepath.startswith("//fabrica_cache/")
    obj = next(o for o in bpy.data.objects if o.data == vol)
    _view(obj, 24, far=2.5)
    _check_picture(fab, render()[0], "re-imported after a crash")


def test_second_import_shares_the_running_write_and_clean_stops_unwanted_ones(fab, tmp_path):
    """The same source imported again while its cache is written waits for the same write (one file, both
    datablocks land on it). A write no datablock waits for any more (the volume deleted) is stopped by Clean
    Unused Caches: no file appears later. A temporary file of a dead writer is listed and removed by clean."""
    C, CW, I = fab.addon.caches, fab.addon.cache_writer, fab.addon.importer
    src = _scan(tmp_path / "big.nii", BIG, noise=True)
    a, _ = I.import_volume(bpy.context, src, directory=str(tmp_path / "c"))
    b, _ = I.import_volume(bpy.context, src, directory=str(tmp_path / "c"))
    path = _pending(fab, a)
    assert _pending(fab, b) == path and len(CW.writing()) == 1
    assert CW.wait() == [] and a.data.filepath == b.data.filepath == path
    assert _files(tmp_path / "c") == [os.path.basename(path)]
    gone, _ = I.import_volume(bpy.context, _scan(tmp_path / "g.nii", BIG, seed=5, noise=True),
                              directory=str(tmp_path / "c"))
    g = _pending(fab, gone)
    j = CW.job(g)
    bpy.data.objects.remove(gone)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = Path(I.user_cache_dir()) / f"x-0123456789ab.vdb.vdb-{int(dead.stdout)}@{CW.HOST}.tmp"
    stale.write_bytes(b"half")
    assert j.state == "writing"
    assert os.path.realpath(stale) in {p for p, _ in C.unused()}
    C.clean()
    assert j.state == "cancelled" and not os.path.exists(g) and not stale.exists()
    assert _files(tmp_path / "c") == [os.path.basename(path)]
