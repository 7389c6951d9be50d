"""A background batch render (`blender -b file.blend -a` equivalent) of a 3-frame camera orbit."""
import math
import os

import bpy
import numpy as np

from helpers import add_camera, add_volume, batch_render, desc_from_scene, set_ramp, setup_render, srgb

SCRIPT = """
    scene.render.image_settings.file_format = "PNG"
    scene.frame_start, scene.frame_end = 1, 3
    assert scene.render.engine == "FABRICA", scene.render.engine
    bpy.ops.render.render(animation=True)
"""


def test_batch_orbit_three_frames(fab, tmp_out):
    import OpenImageIO as oiio
    n = 24
    z, y, x = np.mgrid[:n, :n, :n]
    arr = np.zeros((n, n, n), np.float32)
    arr[4:20, 4:20, 4:20] = 300
    arr[14:22, 2:8, 16:22] = 1000  # an off-centre block so the orbit changes the picture
    obj = add_volume(fab, arr, np.eye(4), tmp_out, scale=0.1)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.25, (0.3, 0.5, 0.9, 0.05)), (1.0, (1, 0.8, 0.5, 0.9))], (0, 1000))
    c = np.array([1.15, 1.15, 1.15])
    cam = add_camera((1.15, -5, 2), tuple(c))
    setup_render(48, 48)
    scene = bpy.context.scene
    for f in (1, 2, 3):
        a = (f - 1) * 2 * math.pi / 3
        cam.location = (c[0] + 5 * math.sin(a), c[1] - 5 * math.cos(a), 2.0)
        d = cam.location.copy()
        from mathutils import Vector
        cam.rotation_euler = (Vector(tuple(c)) - d).to_track_quat("-Z", "Y").to_euler()
        cam.keyframe_insert("location", frame=f)
        cam.keyframe_insert("rotation_euler", frame=f)
    for fc in cam.animation_data.action.fcurves if hasattr(cam.animation_data.action, "fcurves") else []:
        for k in fc.keyframe_points:
            k.interpolation = "CONSTANT"
    blend = tmp_out / "orbit.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    out = tmp_out / "frame_"
    r = batch_render(blend, out, SCRIPT, tmp_out / "batch.py")
    assert r.returncode == 0, r.stderr[-2000:]
    imgs = []
    for f in (1, 2, 3):
        p = f"{out}{f:04d}.png"
        assert os.path.exists(p), (p, r.stdout[-1500:], r.stderr[-1500:])
        inp = oiio.ImageInput.open(p)
        px = np.asarray(inp.read_image(0, 0, 0, 3, "float")).reshape(48, 48, 3)[::-1]
        inp.close()
        scene.frame_set(f)
        bpy.context.view_layer.update()
        ref, _ = fab.addon.render.reference.render(desc_from_scene(fab))
        want = srgb(ref[..., :3])
        assert np.abs(px - want).mean() < 1.5 / 255 and np.abs(px - want).max() < 6 / 255, f
        imgs.append(px)
    assert np.abs(imgs[0] - imgs[1]).mean() > 0.01 and np.abs(imgs[1] - imgs[2]).mean() > 0.01
