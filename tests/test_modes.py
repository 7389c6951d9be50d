"""Render modes MIP, MinIP, LMIP, MIDA, DeMIP (+ colour sphere): GPU == numpy reference, and analytic phantoms."""
import numpy as np
import pytest

import bpy

from helpers import (add_camera, add_volume, compare_covered, desc_from_scene, render, set_ramp, setup_render,
                     two_blobs)

GREY = [(0.0, (0, 0, 0, 0)), (1.0, (1, 1, 1, 1))]
COLOUR = [(0.0, (0.0, 0.0, 0.2, 0.0)), (0.5, (0.9, 0.3, 0.1, 0.3)), (1.0, (1.0, 1.0, 0.6, 0.9))]


def phantom(n=32):
    """Tissue-like background with bright blobs at different depths and a dark tube (for MinIP)."""
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    arr = 30 + 12 * np.sin(x / 5.0) * np.cos(y / 7.0) + 6 * np.sin(z / 4.0)
    for (bx, by, bz, r, val) in ((10, 12, 22, 5, 100), (20, 18, 9, 6, 85), (16, 22, 16, 4, 70)):
        d = np.sqrt((x - bx) ** 2 + (y - by) ** 2 + (z - bz) ** 2)
        arr = np.maximum(arr, val * np.clip(1.3 - d / r, 0, 1))
    tube = np.sqrt((x - c) ** 2 + (z - c - 3) ** 2) < 2.5
    arr[tube & (y > 4) & (y < n - 5)] = 3
    return arr.astype(np.float32)


def _mode(obj, mode, **params):
    fs = obj.data.fabrica
    fs.mode = mode
    for k, v in params.items():
        setattr(fs, k, v)
    obj.data.update_tag()  # property-group edits do not tag the depsgraph by themselves (desc_from_scene)
    bpy.context.view_layer.update()


# measured over the cases (covered pixels): mean <= 8e-8, max <= 1.8e-6
MEAN, MAX = 1e-6, 2e-5


def _compare(fab, name, tmp_out, min_cover=0.2):
    rgba, depth = render(str(tmp_out / f"{name}.png"))
    desc = desc_from_scene(fab)
    ref_depth = fab.addon.render.reference.render(desc)[1]
    ref, e, cov = compare_covered(fab, rgba, desc, min_cover=min_cover, mean=MEAN, mx=MAX, label=name)
    from helpers import save_png
    save_png(ref, str(tmp_out / f"{name}_ref.png"))
    return rgba, depth, ref, ref_depth, e


CASES = [
    ("MIP", {}),
    ("MIP", {"mip_colormap": True}),
    ("MINIP", {}),
    ("LMIP", {"lmip_threshold": 0.6}),
    ("MIDA", {"mida_gamma": 0.0}),
    ("MIDA", {"mida_gamma": -0.5}),
    ("MIDA", {"mida_gamma": 0.5}),
    ("MIDA", {"mida_gamma": -1.0}),
    ("DEMIP", {}),
    ("DEMIP", {"demip_weight": 0.4, "mip_colormap": True}),
    ("DEMIP_SPHERE", {}),
    ("DEMIP_SPHERE", {"sphere_preset": "CB_SAFE", "sphere_weight": 0.6}),
]


@pytest.mark.parametrize("mode,params", CASES, ids=[f"{m}-{i}" for i, (m, _) in enumerate(CASES)])
def test_mode_matches_reference(fab, tmp_out, mode, params):
    """Each mode against the reference, on an anisotropic grid (1 x 1 x 1.6 mm); MIDA composites with opacity per
    length, so it runs at a non-unit sampling rate."""
    aff = np.diag([1.0, 1.0, 1.6, 1.0])
    obj = add_volume(fab, phantom(), aff, tmp_out)
    set_ramp(obj, COLOUR if params.get("mip_colormap") or mode == "MIDA" else GREY, (0, 100))
    _mode(obj, mode, **params)
    add_camera((45, -55, 50), (15.5, 15.5, 24.8))
    setup_render(64, 64, spv=1.6 if mode == "MIDA" else 1.0, transparent=True)
    rgba, depth, ref, ref_depth, err = _compare(fab, f"{mode}", tmp_out)
    assert rgba[..., :3].max() > 0.2, "image is (nearly) black"
    # depth pass: the same selected samples (a discrete choice may flip at a few pixels)
    both = (ref_depth < 1e9) & (depth < 1e9)
    assert np.array_equal(ref_depth < 1e9, depth < 1e9) or np.mean((ref_depth < 1e9) != (depth < 1e9)) < 0.01
    assert np.mean(np.abs(depth[both] - ref_depth[both]) > 1.0) < 0.02


def test_demip_zero_weight_is_mip(fab, tmp_out):
    obj = add_volume(fab, phantom(), np.eye(4), tmp_out)
    set_ramp(obj, GREY, (0, 100))
    add_camera((45, -55, 40), (15.5, 15.5, 15.5))
    setup_render(64, 64, spv=1.0)
    _mode(obj, "MIP")
    mip, _ = render(str(tmp_out / "mip.png"))
    _mode(obj, "DEMIP", demip_weight=0.0)
    demip, _ = render(str(tmp_out / "demip0.png"))
    assert mip[..., :3].max() > 0.5
    assert np.array_equal(mip, demip)
    desc = desc_from_scene(fab)
    ref, _ = fab.addon.render.reference.render(desc)
    desc.volumes[0].mode = "MIP"
    ref_mip, _ = fab.addon.render.reference.render(desc)
    assert np.array_equal(ref, ref_mip)
    _mode(obj, "DEMIP", demip_weight=0.15)
    demip15, _ = render(str(tmp_out / "demip15.png"))
    assert np.abs(demip15 - mip).max() > 0.05


def _two_bars(front_val, back_val, n=32):
    arr = np.zeros((n, n, n), np.float32)
    arr[20:25, 8:13, 4:28] = front_val   # front bar (near the camera above): along x, z 20..24
    arr[6:11, 4:28, 8:13] = back_val     # back bar: along y, z 6..10
    return arr


@pytest.mark.parametrize("front_val,expect_face", [(100, "front"), (50, "back")])
def test_demip_depth_two_bars(fab, tmp_out, front_val, expect_face):
    """Ortho camera looking down -z. Where the bars overlap on screen, the stored depth is the front bar's top
    face (same material as the maximum) or, when the front bar is a different material (lower value), the back
    bar's top face. Face = the plane of the bar's top voxel centres (z = 24 / 10), which samples hit exactly."""
    n = 32
    obj = add_volume(fab, _two_bars(front_val, 100), np.eye(4), tmp_out)
    set_ramp(obj, GREY, (0, 125))  # plateau intensity 0.8: eq. 6.1 stays below the clamp at 1
    dw = 0.15
    _mode(obj, "DEMIP", demip_weight=dw, demip_material_threshold=0.1)
    setup_render(64, 64, spv=2.0)
    # camera above the volume centre, looking down; world position of the centre from the object matrix
    bpy.context.view_layer.update()
    dg = bpy.context.evaluated_depsgraph_get()
    items = fab.addon.render.snapshot.volume_items(dg)
    M = items[0].index_to_world
    cw = M[:3, :3] @ np.full(3, (n - 1) / 2) + M[:3, 3]
    cam_h = 100.0
    add_camera(tuple(cw + [0, 0, cam_h]), tuple(cw), ortho_scale=40.0)
    rgba, depth = render(str(tmp_out / f"bars_{front_val}.png"))
    desc0 = desc_from_scene(fab)
    ref_depth = fab.addon.render.reference.render(desc0)[1]
    compare_covered(fab, rgba, desc0, min_cover=0.1, mean=MEAN, mx=MAX, label="bars")

    # pixel of index-space (x, y): ortho_scale 40 over 64 px, centred on the volume centre
    def px(ix, iy):
        w = M[:3, :3] @ np.array([ix, iy, 0.0]) + M[:3, 3] - cw
        return int(np.floor(w[1] / 40.0 * 64 + 32)), int(np.floor(w[0] / 40.0 * 64 + 32))

    R = 16 * np.sqrt(3.0)  # bounding sphere of the 32^3 box (1 BU per voxel)
    near = cam_h - R

    def analytic(z_face):
        zw = (M[:3, :3] @ np.array([0, 0, z_face]) + M[:3, 3])[2]
        dist = cw[2] + cam_h - zw
        dn = (dist - near) / (2 * R)
        return dist, 0.8 * (1 - dw) + 2 * dw * (1 - dn)

    overlap = px(10.0, 10.0)       # x in 8..12 and y in 8..12: both bars
    back_only = px(10.0, 20.0)     # only the back bar (y 20)
    front_only = px(20.0, 10.0)    # only the front bar
    z_overlap = 24 if expect_face == "front" else 10
    for (r, c), zf in ((overlap, z_overlap), (back_only, 10)):
        dist, val = analytic(zf)
        print("pixel", (r, c), "depth", depth[r, c], "expected", dist, "value", rgba[r, c, 0], "expected", val)
        assert abs(depth[r, c] - dist) < 1e-3
        assert abs(ref_depth[r, c] - dist) < 1e-6
        assert abs(rgba[r, c, 0] - val) < 1 / 255
    if front_val == 100:
        assert rgba[overlap[0], overlap[1], 0] > rgba[back_only[0], back_only[1], 0] + 0.05
        assert abs(depth[front_only] - analytic(24)[0]) < 1e-3
    else:
        # the lower front bar: its own maximum; depth = its face
        assert abs(depth[front_only] - analytic(24)[0]) < 1e-3


def _blobs(n=32):
    return two_blobs(n)


def test_color_sphere_front_back(fab, tmp_out):
    n = 32
    obj = add_volume(fab, _blobs(n), np.eye(4), tmp_out)
    set_ramp(obj, GREY, (0, 100))
    _mode(obj, "DEMIP_SPHERE", sphere_weight=1.0, sphere_preset="RED_BLUE")
    fs = obj.data.fabrica
    front, back = np.array(fs.sphere_front), np.array(fs.sphere_back)
    bpy.context.view_layer.update()
    M = fab.addon.render.snapshot.volume_items(bpy.context.evaluated_depsgraph_get())[0].index_to_world
    cw = M[:3, :3] @ np.full(3, (n - 1) / 2) + M[:3, 3]
    add_camera(tuple(cw + [0, 0, 100.0]), tuple(cw), ortho_scale=40.0)
    setup_render(64, 64, spv=2.0)
    rgba, _ = render(str(tmp_out / "sphere_default.png"))
    compare_covered(fab, rgba, min_cover=0.05, mean=MEAN, mx=MAX, label="sphere")

    def px(ix):
        w = M[:3, :3] @ np.array([ix, (n - 1) / 2, 0.0]) + M[:3, 3] - cw
        return int(np.floor(w[1] / 40.0 * 64 + 32)), int(np.floor(w[0] / 40.0 * 64 + 32))
    pf, pb = px((n - 1) / 2 - 7), px((n - 1) / 2 + 7)
    cf, cb = rgba[pf[0], pf[1], :3], rgba[pb[0], pb[1], :3]
    print("front blob", cf, "back blob", cb, "front", front, "back", back)
    # stored samples: the blobs' top surfaces, at ~(-7, +11.5) and (+7, -6.5) from the centre (x, z)
    assert np.abs(cf - front).max() < 0.15 and np.abs(cb - back).max() < 0.35
    assert cf[0] > 0.8 and cf[2] < 0.2 and cb[2] > 0.6 and cb[0] < 0.3

    # the legend sphere: aligned to the camera it changes nothing; turned 180 degrees it swaps the colours
    r = bpy.ops.fabrica.add_color_sphere()
    assert r == {"FINISHED"} and fs.sphere_object is not None
    sph = fs.sphere_object
    assert "Fabrica Sphere" in sph.data.color_attributes
    rgba2, _ = render(str(tmp_out / "sphere_object.png"))
    assert np.abs(rgba2 - rgba).max() < 2 / 255
    from mathutils import Quaternion
    sph.rotation_quaternion = sph.rotation_quaternion @ Quaternion((1, 0, 0), np.pi)
    rgba3, _ = render(str(tmp_out / "sphere_flipped.png"))
    cf3, cb3 = rgba3[pf[0], pf[1], :3], rgba3[pb[0], pb[1], :3]
    print("flipped: front blob", cf3, "back blob", cb3)
    assert cf3[2] > 0.6 and cf3[0] < 0.3 and cb3[0] > 0.6 and cb3[2] < 0.3
    compare_covered(fab, rgba3, min_cover=0.05, mean=MEAN, mx=MAX, label="sphere flipped")


def test_lmip_shows_lower_front_peak(fab, tmp_out):
    """A lower peak (60) lies in front of a higher one (100): LMIP above 0.4 of the window stops at the lower
    peak; MIP (and LMIP with a threshold above 0.6) shows the higher one."""
    n = 32
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    arr = np.zeros((n, n, n))
    for bz, val in ((c + 8, 60.0), (c - 8, 100.0)):
        d = np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - bz) ** 2)
        arr = np.maximum(arr, val * np.clip(1.5 - d / 4.0, 0, 1))
    obj = add_volume(fab, arr.astype(np.float32), np.eye(4), tmp_out)
    set_ramp(obj, GREY, (0, 100))
    bpy.context.view_layer.update()
    M = fab.addon.render.snapshot.volume_items(bpy.context.evaluated_depsgraph_get())[0].index_to_world
    cw = M[:3, :3] @ np.full(3, c) + M[:3, 3]
    add_camera(tuple(cw + [0, 0, 100.0]), tuple(cw), ortho_scale=40.0)
    setup_render(64, 64, spv=2.0)
    out = {}
    for name, mode, thr in (("lmip", "LMIP", 0.4), ("lmip_high", "LMIP", 0.7), ("mip", "MIP", 0.5)):
        _mode(obj, mode, lmip_threshold=thr)
        rgba, depth = render(str(tmp_out / f"{name}.png"))
        compare_covered(fab, rgba, min_cover=0.05, mean=MEAN, mx=MAX, label=name)
        out[name] = (rgba, depth)
    centre = slice(31, 33)
    assert np.allclose(out["lmip"][0][centre, centre, 0], 0.6, atol=0.02)
    assert np.allclose(out["mip"][0][centre, centre, 0], 1.0, atol=0.02)
    assert np.allclose(out["lmip_high"][0][centre, centre, 0], 1.0, atol=0.02)
    # and it is the front peak: nearer in the depth pass
    assert (out["lmip"][1][centre, centre] < out["mip"][1][centre, centre] - 10).all()


def test_demip_lut_skip_is_exact_for_a_constant_lut(fab, tmp_out):
    """DeMIP skips LUT lookups when the material cannot have changed (Lipschitz bound); a constant LUT has
    bound 0, and the first sample must still set the stored depth (GPU equals the numpy reference)."""
    n = 24
    z, y, x = np.mgrid[:n, :n, :n]
    arr = (np.clip(1 - np.sqrt((x - 11.5) ** 2 + (y - 11.5) ** 2 + (z - 11.5) ** 2) / 10, 0, 1) * 1000)
    obj = add_volume(fab, arr.astype(np.float32), np.eye(4), tmp_out, scale=0.1)
    set_ramp(obj, [(0.0, (0.5, 0.5, 0.5, 0.5)), (1.0, (0.5, 0.5, 0.5, 0.5))], (0, 1000))
    obj.data.fabrica.mode = "DEMIP"
    obj.data.fabrica.demip_weight = 0.4
    add_camera((1.15, -4.0, 1.15), (1.15, 1.15, 1.15))
    setup_render(32, 32)
    rgba, depth = render(str(tmp_out / "demip_const.png"))
    compare_covered(fab, rgba, min_cover=0.2, mean=MEAN, mx=MAX, label="demip const LUT")
    assert fab.addon.render.modes.material_lipschitz(desc_from_scene(fab).volumes[0]) < 1e-9
