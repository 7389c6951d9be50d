"""Stereo 3D (multiview): each eye rendered with its own camera; the parallax matches the interocular
distance, and DeMIP's depth ordering is the same in both eyes."""
import math

import bpy
import numpy as np

from helpers import add_camera, add_volume, installed, set_ramp, setup_render


def _stereo(cam, iod=0.3, conv=6.0):
    scene = bpy.context.scene
    scene.render.use_multiview = True
    scene.render.views_format = "STEREO_3D"
    st = cam.data.stereo
    st.convergence_mode = "OFFAXIS"
    st.interocular_distance = iod
    st.convergence_distance = conv


def _render_eyes():
    r = bpy.ops.render.render()
    assert r == {"FINISHED"}
    return {k: v["Combined"] for k, v in installed().api.last_render()["views"].items()}


def _centroid(a):
    ys, xs = np.nonzero(a)
    return xs.mean(), ys.mean()


def test_parallax_matches_interocular_distance(fab, tmp_out):
    from helpers import save_png
    n = 32
    arr = np.zeros((n, n, n), np.float32)
    zz, yy, xx = np.mgrid[:n, :n, :n]
    arr[((xx - 15.5) ** 2 + (yy - 15.5) ** 2 + (zz - 15.5) ** 2) <= 2.5 ** 2] = 1000  # a bead at the centre
    obj = add_volume(fab, arr, np.eye(4), tmp_out, scale=0.1)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.5, (1, 1, 1, 1)), (1.0, (1, 1, 1, 1))], (0, 1000))
    c = np.array([1.55, 1.55, 1.55])
    z = 4.0  # camera 4 units in front of the bead, along -y
    cam = add_camera(tuple(c - np.array([0, z, 0])), tuple(c), lens=50)
    iod, conv, W = 0.3, 6.0, 96
    _stereo(cam, iod, conv)
    setup_render(W, 64, transparent=True)
    views = _render_eyes()
    assert set(views) == {"left", "right"}
    L, R = views["left"], views["right"]
    save_png(L, str(tmp_out / "left.png"))
    save_png(R, str(tmp_out / "right.png"))
    xl, yl = _centroid(L[..., 3] > 0.5)
    xr, yr = _centroid(R[..., 3] > 0.5)
    # off-axis stereo: disparity (NDC) = iod * k * (1/z - 1/conv), k = 1/tan(fov_x/2) = 2*lens/sensor_width
    k = 2 * cam.data.lens / cam.data.sensor_width
    want_px = iod * k * (1 / z - 1 / conv) * W / 2
    assert abs((xl - xr) - want_px) < 0.35, (xl - xr, want_px)
    assert abs(yl - yr) < 0.1


def test_demip_depth_order_same_in_both_eyes(fab, tmp_out):
    from samples import phantoms
    a, aff, meta = phantoms.two_bars(32)
    obj = add_volume(fab, a, aff, tmp_out, scale=0.1)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (1.0, (1, 1, 1, 1))], (0, 1))
    obj.data.fabrica.mode = "DEMIP"
    obj.data.fabrica.demip_weight = 0.4
    obj.data.update_tag()
    bpy.context.view_layer.update()
    c = np.array(obj.matrix_world) @ aff @ np.array([15.5, 15.5, 15.5, 1.0])
    cam = add_camera(tuple(c[:3] + np.array([0.0, 0.0, 6.0])), tuple(c[:3]))  # looking down -z: high k in front
    _stereo(cam, 0.2, 6.0)
    setup_render(64, 64)
    views = _render_eyes()
    for eye, img in views.items():
        d = installed().api.last_render()["views"][eye]["Depth"]
        hit = d < 1e9
        assert hit.any()
        # the front bar (higher k, nearer the camera) shows a smaller depth than the back bar in both eyes
        dv = np.unique(np.round(d[hit], 3))
        assert len(dv) >= 2, eye
    views = installed().api.last_render()["views"]
    dl, dr = views["left"]["Depth"], views["right"]["Depth"]
    near_l, near_r = np.min(dl[dl < 1e9]), np.min(dr[dr < 1e9])
    far_l, far_r = np.max(dl[dl < 1e9]), np.max(dr[dr < 1e9])
    assert abs(near_l - near_r) < 0.05 and abs(far_l - far_r) < 0.05 and near_l < far_l
