import numpy as np
import bpy

from helpers import add_camera, add_volume, compare_covered, desc_from_scene, render, set_ramp, setup_render


def test_engine_registered(fab):
    assert "FABRICA" in {getattr(e, "bl_idname", None) for e in bpy.types.RenderEngine.__subclasses__()}


def test_sphere_matches_reference(fab, tmp_out):
    n = 24
    z, y, x = np.mgrid[:n, :n, :n]
    r = np.sqrt((x - 11.5) ** 2 + (y - 11.5) ** 2 + (z - 11.5) ** 2)
    arr = np.clip(1.0 - r / 10.0, 0, 1).astype(np.float32) * 100
    arr[2:6, 2:6, 16:22] = 100  # marker
    aff = np.diag([1.0, 1.0, 1.0, 1.0])
    obj = add_volume(fab, arr, aff, tmp_out)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.3, (1.0, 0.5, 0.2, 0.0)), (1.0, (1.0, 0.9, 0.8, 0.8))], (0, 100))
    add_camera((40, -60, 30), (11.5, 11.5, 11.5))
    setup_render(64, 64, spv=1.0)
    rgba, depth = render(str(tmp_out / "sphere.png"))
    assert rgba[..., :3].max() > 0.2
    # measured: mean ~1e-7, max ~1e-6 on the covered pixels
    compare_covered(fab, rgba, min_cover=0.05, mean=2e-6, mx=2e-5, label="sphere")
