"""Volumes Fabrica did not import (smoke caches, other tools' VDBs), packed and image-sequence volumes, and one
bad volume among good ones (issue 13, part 3)."""
import os
import shutil

import bpy
import numpy as np
import pytest

from helpers import add_camera, add_volume, compare_covered, desc_from_scene, render, set_ramp, setup_render


def smoke_blob(n=20):
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    d = np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2)
    return np.clip(1.0 - d / (0.45 * n), 0, 1).astype(np.float32)  # smoke density 0..1


def write_foreign(fab, path, arr_xyz, matrix, ijk=(0, 0, 0), name="density", extra=()):
    """A VDB as another tool writes it: (i, j, k) index order, no Fabrica metadata, a grid transform of its own."""
    vdb = fab.addon.vdb_io.openvdb()
    g = vdb.FloatGrid(background=0.0)
    g.copyFromArray(np.ascontiguousarray(arr_xyz, np.float32), ijk=ijk)
    g.transform = vdb.createLinearTransform(np.asarray(matrix, float).T.tolist())
    g.name = name
    vdb.write(str(path), grids=[g, *extra])
    return str(path)


def add_foreign(path, name="Smoke", material=True):
    """A Volume object pointing at a VDB, as Blender's own Add > Volume > Import OpenVDB makes it."""
    vd = bpy.data.volumes.new(name)
    vd.filepath = str(path)
    if material:
        vd.materials.append(bpy.data.materials.new(name + " Shader"))
    obj = bpy.data.objects.new(name, vd)
    bpy.context.scene.collection.objects.link(obj)
    if bpy.context.scene.camera is None:  # the snapshot needs one (tests that render set their own)
        add_camera((0.0, -6.0, 0.0), (0.0, 0.0, 0.0))
    bpy.context.view_layer.update()
    return obj


SHEAR = np.array([[0.05, 0.01, 0.0, 0.3], [0.0, 0.04, 0.0, -0.2], [0.0, 0.0, 0.06, 0.1], [0, 0, 0, 1.0]])


def test_foreign_volume_is_not_drawn_until_turned_on_then_placed_like_blender(fab, tmp_path, tmp_out):
    """A smoke-like VDB (sheared grid transform, active voxels away from index 0) is foreign: Fabrica does not draw
    it, and its panel says so. Turned on (the panel's button), it is read with Blender's own placement (the
    object's matrix times the grid's matrix_object, voxel for voxel), keeps its own material first and adds a
    Fabrica TF after it; F12 matches the numpy reference."""
    UI = fab.addon.render.ui
    arr = smoke_blob(20)
    arr[15, 3, 4] = 1.0  # a marker voxel, index (15, 3, 4) + ijk offset in Blender's grid
    p = write_foreign(fab, tmp_path / "smoke.vdb", arr, SHEAR, ijk=(7, -4, 2))
    obj = add_foreign(p)
    obj.location = (0.2, 0.1, -0.3)
    obj.rotation_euler = (0.3, 0.0, 0.5)
    bpy.context.view_layer.update()
    assert not fab.addon.readback.is_fabrica(obj.data)
    assert UI.volume_status(obj.data)[0] == "FOREIGN_OFF"
    centre = np.array(obj.matrix_world) @ SHEAR @ np.array([16.5, 5.5, 11.5, 1.0])
    add_camera(tuple(centre[:3] + np.array([0.6, -2.0, 0.7])), tuple(centre[:3]))
    setup_render(48, 48, transparent=True)
    assert desc_from_scene(fab).volumes == []  # not drawn
    rgba, _ = render()
    assert rgba[..., 3].max() == 0.0

    assert bpy.ops.fabrica.use_foreign_volume(volume=obj.data.name) == {"FINISHED"}
    vd = obj.data
    assert vd.fabrica.use_foreign and UI.volume_status(vd)[0] == "FOREIGN_ON"
    assert vd.materials[0].name == "Smoke Shader" and fab.addon.tf.find_material(vd) is vd.materials[1]
    desc = desc_from_scene(fab)
    assert len(desc.volumes) == 1
    item = desc.volumes[0]
    k, j, i = np.unravel_index(np.argmax(item.array == 1.0), item.array.shape)  # first voxel of value 1
    assert vd.grids.load()
    blender = np.array(obj.matrix_world) @ np.array(vd.grids[0].matrix_object)
    # our array starts at the active bounding box: its offset from the marker voxel of known value
    off = np.array([7, -4, 2]) + np.array([15, 3, 4]) - np.array([i, j, k])  # Blender index of our (0, 0, 0)
    assert item.array[k, j, i] == 1.0
    for ijk in ((i, j, k), (0, 0, 0), (3, 5, 7)):
        ours = item.index_to_world @ np.array([*ijk, 1.0])
        theirs = blender @ np.array([*(np.array(ijk) + off), 1.0])
        assert np.allclose(ours, theirs, atol=1e-9), (ijk, ours, theirs)
    rgba, _ = render(str(tmp_out / "foreign.png"))
    assert rgba[..., 3].max() > 0.3
    compare_covered(fab, rgba, mean=1.5e-5, mx=7e-3, min_cover=0.05, label="foreign smoke")
    vd.fabrica.use_foreign = False  # and off again: nothing drawn
    assert desc_from_scene(fab).volumes == []


def test_foreign_grid_choice_and_no_float_grid(fab, tmp_path):
    """A fire cache with 'density' and 'flame': the Grid setting picks which one is drawn (an unknown name gets a
    message listing the float grids). A VDB with only a vector grid cannot be turned on: the operator says why
    (naming the volume) and leaves it off."""
    vdb = fab.addon.vdb_io.openvdb()
    flame = vdb.FloatGrid(background=0.0)
    a = np.zeros((6, 6, 6), np.float32)
    a[2:4, 2:4, 2:4] = 5.0
    flame.copyFromArray(a)
    flame.name = "flame"
    p = write_foreign(fab, tmp_path / "fire.vdb", smoke_blob(6), np.eye(4), extra=[flame])
    obj = add_foreign(p, "Fire")
    assert bpy.ops.fabrica.use_foreign_volume(volume="Fire") == {"FINISHED"}
    assert desc_from_scene(fab).volumes[0].array.max() == pytest.approx(smoke_blob(6).max())
    obj.data.fabrica.grid = "flame"
    assert desc_from_scene(fab).volumes[0].array.max() == 5.0
    obj.data.fabrica.grid = "heat"
    desc = desc_from_scene(fab)
    assert desc.volumes == [] and "no float grid named 'heat'" in desc.problems[0] and "flame" in desc.problems[0]

    v = vdb.Vec3SGrid()
    v.copyFromArray(np.ones((4, 4, 4, 3), np.float32))
    v.name = "velocity"
    pv = tmp_path / "velocity.vdb"
    vdb.write(str(pv), grids=[v])
    add_foreign(pv, "Wind")
    with pytest.raises(RuntimeError) as e:
        bpy.ops.fabrica.use_foreign_volume(volume="Wind")
    assert "'Wind'" in str(e.value) and "no float grid" in str(e.value), str(e.value)
    assert not bpy.data.volumes["Wind"].fabrica.use_foreign


def test_a_fabrica_vdb_loaded_by_blenders_importer_becomes_a_fabrica_volume(fab, tmp_path):
    """Blender's own Import OpenVDB of a Fabrica-written .vdb: turning it on restores the importer's metadata
    (modality preset, value range, dims), so it renders like an import."""
    from samples import phantoms
    hu, aff, meta = phantoms.shepp_logan_3d(16)
    vol = fab.addon.volume.finalize(hu, aff, {"modality": "CT"})
    p = tmp_path / "head.vdb"
    fab.addon.vdb_io.write_vdb(str(p), vol)
    obj = add_foreign(p, "Head", material=False)
    assert bpy.ops.fabrica.use_foreign_volume(volume="Head") == {"FINISHED"}
    vd = obj.data
    assert fab.addon.readback.is_fabrica(vd) and tuple(vd["fabrica_dims"]) == (16, 16, 16)
    assert vd.fabrica.preset == "CT_SKIN_BONE" and vd["fabrica_modality"] == "CT"
    assert np.array_equal(desc_from_scene(fab).volumes[0].array, hu.astype(np.float32))


@pytest.mark.parametrize("damage", ["missing", "corrupt"])
def test_one_bad_volume_is_skipped_and_the_rest_renders(fab, tmp_path, tmp_out, capfd, damage):
    """Two scans, one of whose .vdb is deleted or overwritten with garbage: F12 finishes (the file is written),
    says which volume was skipped and why, and the good one is drawn exactly as the reference draws it alone."""
    from test_render import RAMP, blob
    good = add_volume(fab, blob(), np.eye(4), tmp_path, name="good", scale=0.1)
    bad = add_volume(fab, blob(), np.eye(4), tmp_path, name="bad", scale=0.1, wait_for_cache=True)
    for o in (good, bad):
        set_ramp(o, RAMP, (0, 1000))
    bad.location = (3.0, 0.0, 0.0)
    add_camera((2.6, -7.0, 1.2), (2.6, 1.2, 1.2))
    setup_render(48, 32)
    both, _ = render()
    path = fab.addon.readback.vdb_path(bad.data)
    if damage == "missing":
        os.unlink(path)
    else:
        with open(path, "r+b") as f:
            f.seek(0)
            f.write(b"not an OpenVDB file" * 8)
    fab.addon.readback.clear_cache()
    capfd.readouterr()
    out_png = tmp_out / f"bad_{damage}.png"
    rgba, _ = render(str(out_png))
    out = capfd.readouterr().out
    assert os.path.exists(str(out_png)[:-4] + ".exr")
    assert "'bad' not drawn" in out and os.path.basename(path) in out, out
    assert ("missing" if damage == "missing" else "as OpenVDB") in out, out
    desc = desc_from_scene(fab)
    assert [v.name for v in desc.volumes] == ["good"]
    compare_covered(fab, rgba, desc=desc, mean=1.5e-5, mx=7e-3, min_cover=0.05, label=f"good beside {damage}")
    assert np.abs(rgba - both).max() > 0.05  # the bad one was in the picture before


def test_packed_volume_renders_without_its_file(fab, tmp_path):
    """Pack the .blend's resources (File > External Data > Pack Resources), remove the cache folder: F12 reads
    the packed data and gives the same picture."""
    from test_render import RAMP, blob
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "scene.blend"))
    obj = add_volume(fab, blob(), np.eye(4), tmp_path, name="v", scale=0.1, wait_for_cache=True)
    set_ramp(obj, RAMP, (0, 1000))
    add_camera((1.2, -4.0, 1.4), (1.2, 1.2, 1.2))
    setup_render(32, 32)
    before, _ = render()
    assert bpy.ops.file.pack_all() == {"FINISHED"}
    assert obj.data.packed_file is not None
    os.unlink(fab.addon.readback.vdb_path(obj.data))
    fab.addon.readback.clear_cache()
    after, _ = render()
    assert np.abs(after - before).max() < 1e-6
    bpy.ops.wm.save_mainfile()
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "scene.blend"))
    again, _ = render()
    assert np.abs(again - before).max() < 1e-6


def _sequence(fab, d, n=4):
    for f in range(1, n + 1):
        a = np.zeros((5, 5, 5), np.float32)
        a[2, 2, 2] = 10.0 * f
        a[0, 0, 0] = 0.5  # the active box is the same for every frame
        write_foreign(fab, d / f"fire_{f:04d}.vdb", a, np.eye(4) * 0.1 + np.diag([0, 0, 0, 0.9]))


@pytest.mark.parametrize("mode", ["CLIP", "EXTEND", "REPEAT", "PING_PONG"])
def test_image_sequence_volume_follows_the_frame(fab, tmp_path, mode):
    """An image-sequence volume (fire_0001.vdb ...): each frame draws its own file, the file Blender itself loads
    (grids.frame_filepath), in every sequence mode, with the start and offset applied; a Clip sequence outside
    its range draws nothing; with the grids unloaded the same file follows from the sequence settings."""
    RB = fab.addon.readback
    _sequence(fab, tmp_path, 4)
    obj = add_foreign(tmp_path / "fire_0001.vdb", "Fire")
    vd = obj.data
    vd.is_sequence = True
    vd.frame_duration, vd.frame_start, vd.frame_offset, vd.sequence_mode = 3, 5, 1, mode
    vd.fabrica.use_foreign = True
    scene = bpy.context.scene
    for frame in range(2, 14):
        scene.frame_set(frame)
        dg = bpy.context.evaluated_depsgraph_get()
        ev = obj.evaluated_get(dg).data
        theirs = ev.grids.frame_filepath
        n = RB.sequence_frame(vd, frame)
        mine = RB._sequence_path(RB.vdb_path(vd), n) if n is not None else ""
        if theirs:
            assert os.path.abspath(theirs) == mine, (mode, frame, theirs, mine)
        else:
            assert n is None, (mode, frame, mine)
        assert RB.data_file(vd, frame) == (mine or None)  # the fallback when the grids are not loaded
        desc = desc_from_scene(fab)
        if theirs:
            f = int(os.path.basename(theirs)[5:9])
            assert len(desc.volumes) == 1 and desc.volumes[0].array.max() == 10.0 * f, (mode, frame, theirs)
        else:
            assert desc.volumes == [], (mode, frame)


def test_packed_image_sequence_gets_a_message(fab, tmp_path):
    _sequence(fab, tmp_path, 2)
    obj = add_foreign(tmp_path / "fire_0001.vdb", "Fire")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "seq.blend"))
    obj.data.is_sequence = True
    obj.data.frame_duration = 2
    bpy.ops.file.pack_all()
    if obj.data.packed_file is None:
        pytest.skip("this Blender does not pack image-sequence volumes")
    obj.data.fabrica.use_foreign = True
    desc = desc_from_scene(fab)
    assert desc.volumes == [] and "packed image-sequence" in desc.problems[0] and "Unpack" in desc.problems[0]
