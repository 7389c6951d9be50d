"""The Fabrica render engine against the independent numpy reference, through bpy.ops.render.render()."""
import numpy as np
import pytest
import bpy
from bpy_extras.object_utils import world_to_camera_view
from mathutils import Vector

from helpers import (add_camera, add_volume, landed, compare_covered, coverage, desc_from_scene, render, set_ramp,
                     setup_render)

RAMP = [(0.0, (0, 0, 0, 0)), (0.25, (0.9, 0.4, 0.2, 0.0)), (0.6, (0.9, 0.8, 0.6, 0.3)), (1.0, (1, 1, 1, 0.9))]


def blob(n=24, c=(11.5, 11.5, 11.5), r=9.0):
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float64)
    d = np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2)
    return (np.clip(1.0 - d / r, 0, 1) * 1000).astype(np.float32)


def compare(fab, rgba, depth=None, mean=1.5e-6, mx=1.2e-5, min_cover=0.1, label="", desc=None):
    """GPU vs the numpy reference on the pixels the scene covers (coverage asserted), tolerances near the
    measured error; the Depth pass agrees where both hit. ``desc``: the description the render saw (default: the
    scene now)."""
    ref, e, cov = compare_covered(fab, rgba, desc=desc, min_cover=min_cover, mean=mean, mx=mx, label=label)
    if depth is not None:
        ref_depth = coverage(fab, desc_from_scene(fab))[2]
        both = (ref_depth < 1e9) & (depth < 1e9)
        assert np.mean((ref_depth < 1e9) != (depth < 1e9)) < 0.01
        if both.any():
            assert np.median(np.abs(depth[both] - ref_depth[both])) < 1e-4 * np.median(ref_depth[both])
    return ref, e


def centroid(img, thr):
    ys, xs = np.nonzero(img > thr)
    return xs.mean(), ys.mean()


@pytest.mark.parametrize("spv", [1.0, 1.6])
@pytest.mark.parametrize("phantom", ["shepp_logan", "torso", "vessels", "mri_head"])
def test_phantom_matches_reference(fab, tmp_out, phantom, spv):
    from samples import phantoms
    gen = {"shepp_logan": lambda: phantoms.shepp_logan_3d(40), "torso": lambda: phantoms.torso(40),
           "vessels": lambda: phantoms.vessel_tree(40), "mri_head": lambda: phantoms.mri_head(40)}
    out = gen[phantom]()
    arr, aff, meta = out[0], out[-2], out[-1]
    preset = fab.addon.tf.preset_for_modality(meta.get("modality"))
    if phantom == "vessels":
        preset = "CT_ANGIO"
    obj = add_volume(fab, arr, aff, tmp_out, preset=preset, scale=0.01, modality=meta.get("modality", "OT"))
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(arr.shape[::-1]) / 2 - 0.5), 1.0])
    near = phantom == "vessels"  # a thin vessel tree: frame it closer
    add_camera(tuple(c[:3] + np.array([1.2, -3.2, 1.0]) * (0.45 if near else 1.0)), tuple(c[:3]))
    setup_render(64, 64, spv=spv, transparent=True)
    rgba, depth = render(str(tmp_out / f"{phantom}_{spv}.png"))
    assert rgba[..., 3].max() > 0.3, "nothing visible"
    # measured: mean <= 1.5e-6, max <= 6.6e-4 (a sample exactly on a TF edge, float32 vs float64)
    compare(fab, rgba, depth, mean=1.5e-5, mx=7e-3, min_cover=0.08 if near else 0.5,
            label=f"{phantom} spv {spv}")


@pytest.mark.parametrize("ortho", [False, True])
def test_marker_where_camera_says(fab, tmp_out, ortho):
    """An asymmetric phantom: the corner marker's image position equals Blender's own projection."""
    n = 32
    arr = np.zeros((n, n, n), np.float32)
    arr[24:30, 2:8, 22:28] = 1000  # marker near (i=25, j=5, k=27): high x, low y, high z
    aff = np.diag([2.0, 1.5, 1.0, 1.0])  # anisotropic spacing, mm
    aff[:3, 3] = (-30, 10, 5)
    obj = add_volume(fab, arr, aff, tmp_out, scale=0.05)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.5, (1, 1, 1, 1)), (1.0, (1, 1, 1, 1))], (0, 1000))
    centre = np.array(obj.matrix_world) @ aff @ np.array([15.5, 15.5, 15.5, 1])
    cam = add_camera(tuple(centre[:3] + np.array([2.5, -4.0, 1.5])), tuple(centre[:3]),
                     ortho_scale=4.0 if ortho else None)
    setup_render(80, 60, spv=1.0, transparent=True)
    rgba, _ = render(str(tmp_out / "marker.png"))
    mk = np.array(obj.matrix_world) @ aff @ np.array([24.5, 4.5, 26.5, 1])
    p = world_to_camera_view(bpy.context.scene, cam, Vector(mk[:3]))
    cx, cy = centroid(rgba[..., 3], 0.5)
    assert abs(cx - (p.x * 80 - 0.5)) < 1.5 and abs(cy - (p.y * 60 - 0.5)) < 1.5, (cx, cy, p)
    compare(fab, rgba, mean=1e-5, mx=7e-3, min_cover=0.02)  # a 6^3 marker: a small share by design


def _scene(fab, tmp_out, arr=None, aff=None, ramp=RAMP, window=(0, 1000), scale=0.1, **rs):
    arr = blob() if arr is None else arr
    aff = np.eye(4) if aff is None else aff
    obj = add_volume(fab, arr, aff, tmp_out, scale=scale)
    set_ramp(obj, ramp, window)
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(arr.shape[::-1]) / 2 - 0.5), 1.0])
    ext = np.linalg.norm(np.array(obj.matrix_world)[:3, :3] @ aff[:3, :3] @ np.array(arr.shape[::-1], float))
    return obj, c[:3], ext


def test_tiny_steps_converge_without_nan(fab, tmp_out):
    obj, c, ext = _scene(fab, tmp_out)
    add_camera(tuple(c + np.array([0.3, -1.0, 0.4]) * ext * 0.8), tuple(c))
    setup_render(32, 32, spv=64.0)
    fine, _ = render(str(tmp_out / "spv64.png"))
    assert np.isfinite(fine).all()
    compare(fab, fine)
    bpy.context.scene.fabrica.samples_per_voxel = 16.0
    mid, _ = render(str(tmp_out / "spv16.png"))
    assert np.abs(fine - mid).max() < 0.02  # converged: 16 vs 64 samples per voxel agree


def test_transparent_tf_gives_background(fab, tmp_out):
    obj, c, ext = _scene(fab, tmp_out, ramp=[(0.0, (1, 1, 1, 0)), (1.0, (1, 1, 1, 0))])
    add_camera(tuple(c + np.array([0, -1.0, 0]) * ext * 0.8), tuple(c))
    setup_render(32, 32, world=(0.2, 0.3, 0.4))
    rgba, depth = render()
    assert np.array_equal(rgba[..., :3], np.broadcast_to(np.float32([0.2, 0.3, 0.4]), rgba[..., :3].shape))
    assert (rgba[..., 3] == 1).all() and (depth >= 1e9).all()


def test_opaque_tf_gives_first_hit(fab, tmp_out):
    arr = np.full((8, 8, 8), 500.0, np.float32)
    arr[0, 0, 0] = 0  # a value range
    obj, c, ext = _scene(fab, tmp_out, arr=arr, ramp=[(0.0, (0.2, 0.6, 0.9, 1.0)), (1.0, (0.2, 0.6, 0.9, 1.0))])
    obj.data.fabrica.shading = False
    add_camera(tuple(c + np.array([0, -1.0, 0]) * ext * 2), tuple(c))
    setup_render(32, 32, transparent=True)
    rgba, depth = render()
    inside = rgba[..., 3] > 0.5
    assert inside.sum() > 50
    assert np.allclose(rgba[inside][:, :3], [0.2, 0.6, 0.9], atol=1e-5)
    # first hit: depth = distance to the front face (y = -0.5 voxel), camera at y = c - 2 ext
    cam_y = c[1] - ext * 2
    front = (np.array(obj.matrix_world) @ np.array([0, -0.5, 0, 1]))[1]
    assert abs(np.median(depth[inside]) - (front - cam_y)) < 1e-4 * ext


def test_constant_volume_no_nan(fab, tmp_out):
    arr = np.full((10, 10, 10), 7.0, np.float32)
    obj, c, ext = _scene(fab, tmp_out, arr=arr, ramp=[(0.0, (1, 0.5, 0.2, 0.3)), (1.0, (1, 0.5, 0.2, 0.3))],
                         window=(0, 10))
    add_camera(tuple(c + np.array([0.4, -1.0, 0.3]) * ext * 0.8), tuple(c))
    setup_render(32, 32)
    rgba, _ = render()
    assert np.isfinite(rgba).all() and rgba[..., 3].max() > 0.5
    compare(fab, rgba)


def test_camera_inside_volume(fab, tmp_out):
    obj, c, ext = _scene(fab, tmp_out)
    add_camera(tuple(c + np.array([0.05, -0.2, 0.05]) * ext), tuple(c))
    setup_render(32, 32)
    rgba, _ = render(str(tmp_out / "inside.png"))
    assert rgba[..., :3].max() > 0.1
    compare(fab, rgba)


def test_ortho_along_axis(fab, tmp_out):
    obj, c, ext = _scene(fab, tmp_out)
    add_camera(tuple(c + np.array([0, 0, 1.0]) * ext), tuple(c), ortho_scale=ext * 0.8)
    setup_render(32, 32)
    rgba, _ = render(str(tmp_out / "ortho_axis.png"))
    compare(fab, rgba)


def test_one_voxel_thick(fab, tmp_out):
    arr = np.zeros((1, 16, 16), np.float32)
    arr[0, 4:12, 4:12] = 1000
    obj, c, ext = _scene(fab, tmp_out, arr=arr, ramp=[(0.0, (0, 0, 0, 0)), (1.0, (1, 1, 1, 0.8))])
    add_camera(tuple(c + np.array([0.2, -0.3, 1.0]) * ext), tuple(c))
    setup_render(32, 32)
    rgba, _ = render(str(tmp_out / "thin.png"))
    assert rgba[..., 3].max() > 0.3
    compare(fab, rgba)


def test_spacing_changes_nothing_but_size(fab, tmp_out):
    """An isotropic scan at 0.2, 1 and 5 mm spacing, the camera distance scaled with it: the same picture (opacity
    is per reference length = the spacing here, so the per-step opacity is the same), each equal to its
    reference."""
    pics = {}
    for spacing in (0.2, 1.0, 5.0):
        bpy.ops.wm.read_homefile(use_empty=True)
        aff = np.diag([spacing, spacing, spacing, 1.0])
        obj, c, ext = _scene(fab, tmp_out, aff=aff)
        add_camera(tuple(c + np.array([0.3, -1.0, 0.4]) * ext * 0.8), tuple(c), clip=(ext * 0.01, ext * 10))
        setup_render(32, 32, spv=1.3)
        pics[spacing], _ = render(str(tmp_out / f"spacing_{spacing}.png"))
        compare(fab, pics[spacing], min_cover=0.15, label=f"spacing {spacing}")
    for spacing in (0.2, 5.0):
        d = np.abs(pics[spacing] - pics[1.0]).max()
        assert d < 2e-5, (spacing, d)


def test_far_from_origin_small_voxels(fab, tmp_out):
    aff = np.diag([0.01, 0.01, 0.01, 1.0])
    aff[:3, 3] = (1e6, -1e6, 1e6)  # mm; with scale 0.01 the volume sits 10^4 units away
    obj, c, ext = _scene(fab, tmp_out, aff=aff, scale=0.01)
    assert np.linalg.norm(c) > 1e4
    add_camera(tuple(c + np.array([0.3, -1.0, 0.4]) * ext * 0.8), tuple(c), clip=(ext * 0.01, ext * 10))
    setup_render(32, 32)
    rgba, _ = render(str(tmp_out / "far.png"))
    assert rgba[..., 3].max() > 0.3
    compare(fab, rgba)


def test_empty_space_skipping_changes_nothing(fab, tmp_out):
    arr = np.zeros((40, 40, 40), np.float32)
    arr[5:15, 5:15, 5:15] = blob(10, c=(4.5, 4.5, 4.5), r=5)
    arr[25:35, 20:30, 22:32] = 800
    obj, c, ext = _scene(fab, tmp_out, arr=arr)
    add_camera(tuple(c + np.array([0.5, -1.0, 0.3]) * ext * 0.8), tuple(c))
    setup_render(48, 48)
    a, _ = render(str(tmp_out / "ess_on.png"))
    bpy.context.scene.fabrica.empty_space_skipping = False
    b, _ = render(str(tmp_out / "ess_off.png"))
    assert np.abs(a - b).max() < 1e-5
    compare(fab, a, min_cover=0.05)  # two small blocks in a 40^3 box


def test_film_transparent(fab, tmp_out):
    obj, c, ext = _scene(fab, tmp_out)
    add_camera(tuple(c + np.array([0, -1.0, 0]) * ext * 0.8), tuple(c))
    setup_render(32, 32, transparent=True, world=(1, 0, 0))
    rgba, _ = render()
    assert rgba[0, 0, 3] == 0 and rgba[0, 0, 0] == 0
    compare(fab, rgba)


def test_camera_move_rebuilds_nothing(fab, tmp_out):
    """What each F12 had to make, as the render reports it (api.last_render): the first frame builds, uploads and
    compiles what it has not yet; after a camera move nothing; after a TF change only what depends on the TF (the occupancy bricks),
    never the density."""
    obj, c, ext = _scene(fab, tmp_out)
    cam = add_camera(tuple(c + np.array([0, -1.0, 0]) * ext * 0.8), tuple(c))
    setup_render(32, 32)
    render()
    first = fab.api.last_render()
    # (variants: maybe cached); the value range is not among them: the import measured it (readback.seed_pending)
    assert first["built"].get("bricks") == 1 and "range" not in first["built"] and first["uploads"] > 0, \
        first["built"]
    cam.location.x += ext * 0.3
    render()
    moved = fab.api.last_render()
    assert (moved["built"], moved["uploads"], moved["compiled"]) == ({}, 0, 0)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (1.0, (1, 0, 0, 0.5))], (0, 1000))
    render()
    assert fab.api.last_render()["built"] == {"occupancy": 1}


def test_precomputed_gradients_equal_on_the_fly(fab, tmp_out):
    """Precomputed (RGBA16F) and on-the-fly gradients are the same central differences: the only difference is
    float16 storage, bounded here; each GPU path also matches its own reference."""
    from samples import phantoms
    arr, aff, meta = phantoms.shepp_logan_3d(40, antialias=True)
    obj = add_volume(fab, arr, aff, tmp_out, preset="CT_SKIN_BONE", scale=0.01, modality="CT")
    add_camera((1.0, -3.5, 1.2), (0, 0, 0))
    setup_render(64, 64, spv=1.0)
    scene = bpy.context.scene
    out = {}
    for mode in ("PRECOMPUTED", "ON_THE_FLY"):
        scene.fabrica.gradients = mode
        out[mode], _ = render(str(tmp_out / f"{mode.lower()}.png"))
        compare(fab, out[mode], mean=1.5e-5, mx=7e-3, min_cover=0.4, label=mode)
    d = np.abs(out["PRECOMPUTED"] - out["ON_THE_FLY"])
    assert d.max() < 2 / 255 and d.mean() < 0.1 / 255, (d.max() * 255, d.mean() * 255)


def test_ortho_rays_exactly_on_face_planes(fab, tmp_out):
    """Orthographic along z with pixel centres exactly on the box's x and y face planes: zero direction
    components must not turn 0 * inf into NaN in the slab test."""
    arr = np.full((16, 16, 16), 800.0, np.float32)
    arr[0, 0, 0] = 0.0
    obj, c, ext = _scene(fab, tmp_out, arr=arr, scale=1.0,
                         ramp=[(0.0, (0, 0, 0, 0)), (1.0, (0.8, 0.7, 0.6, 0.2))])
    add_camera(tuple(c + np.array([0, 0, 40.0])), tuple(c), ortho_scale=17.0)
    setup_render(17, 17, transparent=True)
    rgba, _ = render(str(tmp_out / "faces.png"))
    assert np.isfinite(rgba).all()
    ref, _ = fab.addon.render.reference.render(desc_from_scene(fab))
    assert np.isfinite(ref).all()
    err = np.abs(rgba - ref).max(axis=-1)
    # A ray lying in a face plane grazes the box: hit or miss is decided by the last bit of float32 vs float64,
    # so the first and last rows/columns may differ; every other pixel must agree.
    inner = err[1:-1, 1:-1]
    assert inner.max() <= 4 / 255, inner.max() * 255
    assert np.all(rgba[1:-1, 1:-1, 3] > 0.5)


def test_missing_vdb_reports_error_and_keeps_running(fab, tmp_out, capfd):
    """A volume whose .vdb was deleted: F12 reports a clear warning through Blender naming the file, nothing
    crashes, the frame renders without it (the background), and the next render after restoring the file works."""
    import os
    import shutil
    obj, c, ext = _scene(fab, tmp_out)
    add_camera(tuple(c + np.array([0, -1.0, 0]) * ext * 0.8), tuple(c))
    setup_render(16, 16)
    landed(fab, obj)
    path = fab.addon.readback.vdb_path(obj.data)
    shutil.move(path, path + ".bak")
    fab.addon.readback.clear_cache()
    try:
        capfd.readouterr()
        rgba, _ = render()
        out = capfd.readouterr().out
        assert "cannot be read" in out and os.path.basename(path) in out and "Re-import" in out, out
        assert np.allclose(rgba[..., :3], 0.0)  # the world colour: nothing else could be drawn
    finally:
        shutil.move(path + ".bak", path)
    rgba, _ = render()
    assert rgba[..., :3].max() > 0.05


def test_settings_reach_the_depsgraph_without_manual_tags(fab, tmp_out):
    """A script (or the UI) sets a Fabrica property: the next snapshot sees it, with no update_tag() call;
    animated settings follow the frame (the render depsgraph evaluates them)."""
    obj, c, ext = _scene(fab, tmp_out)
    add_camera(tuple(c + np.array([0, -1.0, 0]) * ext * 0.8), tuple(c))
    setup_render(16, 16)
    fs = obj.data.fabrica
    fs.mode = "MIP"
    bpy.context.scene.fabrica.samples_per_voxel = 3.0
    bpy.context.view_layer.update()
    desc = desc_from_scene(fab)
    assert desc.volumes[0].mode == "MIP" and desc.settings.samples_per_voxel == 3.0
    fs.mode = "DVR"
    fs.window_center = 100.0
    fs.keyframe_insert("window_center", frame=1)
    fs.window_center = 700.0
    fs.keyframe_insert("window_center", frame=3)
    bpy.context.scene.frame_set(3)
    lo, hi = desc_from_scene(fab).volumes[0].window
    assert abs(0.5 * (lo + hi) - 700.0) < 1e-3
    bpy.context.scene.frame_set(1)
    lo, hi = desc_from_scene(fab).volumes[0].window
    assert abs(0.5 * (lo + hi) - 100.0) < 1e-3


def test_shader_compile_error_says_what_is_wrong(fab):
    """A GLSL error surfaces as a FabricaError carrying the compiler's message (Blender itself only says
    'see console')."""
    import gpu
    from helpers import in_gpu_context
    S = fab.addon.render.shaders

    def make_info():
        info = gpu.types.GPUShaderCreateInfo()
        info.vertex_in(0, "VEC2", "pos")
        info.fragment_out(0, "VEC4", "out_color")
        info.vertex_source("void main() { gl_Position = vec4(pos, 0.0, 1.0); }")
        info.fragment_source("void main() { out_color = vec4(undefined_thing, 1.0); }")
        return info

    def run(dg):
        try:
            S.get_shader(("test-broken",), make_info)
        except fab.addon.errors.FabricaError as e:
            return str(e)
        return None
    msg = in_gpu_context(run)
    assert msg is not None and "undefined_thing" in msg, msg


def test_two_volumes_composite_front_to_back(fab, tmp_out):
    """A faint translucent volume in front of an opaque one is drawn in front (its accumulated opacity never
    reaches the Depth pass's threshold, so per-pixel depth would have put it behind); an empty scene renders the
    background."""
    cube = np.full((12, 12, 12), 1000.0, np.float32)
    cube[0, 0, 0] = 0.0
    back = add_volume(fab, cube, np.eye(4), tmp_out, name="back", scale=0.1)
    set_ramp(back, [(0.0, (0, 0, 0, 0)), (0.5, (0.1, 0.9, 0.1, 1.0)), (1.0, (0.1, 0.9, 0.1, 1.0))], (0, 1000))
    front = add_volume(fab, cube, np.eye(4), tmp_out, name="front", scale=0.1)
    set_ramp(front, [(0.0, (0, 0, 0, 0)), (0.5, (0.9, 0.1, 0.1, 0.02)), (1.0, (0.9, 0.1, 0.1, 0.02))], (0, 1000))
    for o in (back, front):
        o.data.fabrica.shading = False
    front.location = (0.0, -3.0, 0.0)  # nearer the camera at -y
    bpy.context.view_layer.update()
    add_camera((0.55, -8.0, 0.55), (0.55, 0.0, 0.55))
    setup_render(24, 24)
    rgba, _ = render(str(tmp_out / "two.png"))
    ref, _ = fab.addon.render.reference.render(desc_from_scene(fab))
    c = rgba[12, 12]
    assert abs(rgba - ref).max() < 4 / 255
    # front (red, ~0.2 opacity in total) over back (green, opaque): red added, green attenuated
    assert c[0] > 0.1 and 0.4 < c[1] < 0.85, c
    for o in (back, front):
        o.data.fabrica.enabled = False
    empty, _ = render()
    assert np.allclose(empty[..., :3], 0.0) and np.allclose(empty[..., 3], 1.0)


def test_jitter_is_deterministic_unbiased_and_keeps_ess_exact(fab, tmp_out):
    """Jitter on: no NaN, the same picture twice (deterministic per frame), empty-space skipping still changes
    nothing, and the picture stays close to the unjittered one while differing from it (it is applied)."""
    obj, c, ext = _scene(fab, tmp_out)
    add_camera(tuple(c + np.array([0.4, -1.0, 0.3]) * ext * 0.8), tuple(c))
    setup_render(48, 48, spv=1.0, jitter=True)
    a, _ = render(str(tmp_out / "jitter.png"))
    b, _ = render()
    assert np.isfinite(a).all() and np.array_equal(a, b)
    bpy.context.scene.fabrica.empty_space_skipping = False
    assert np.abs(render()[0] - a).max() < 1e-5
    bpy.context.scene.fabrica.jitter = False
    plain, _ = render()
    d = np.abs(plain - a)
    assert d.max() > 1e-3 and d.mean() < 4 / 255


def test_zero_scale_object_is_skipped(fab, tmp_out):
    obj, c, ext = _scene(fab, tmp_out)
    add_camera(tuple(c + np.array([0, -1.0, 0]) * ext * 0.8), tuple(c))
    setup_render(16, 16)
    obj.scale = (0.0, 0.0, 0.0)
    bpy.context.view_layer.update()
    rgba, _ = render()
    assert np.allclose(rgba[..., :3], 0.0)


def test_builds_are_reported_while_rendering(fab, tmp_out, capfd):
    """What a first frame builds is said on Blender's render status line (RenderEngine.update_stats), step by step,
    and in a background render on the console (``Fabrica: ...`` lines); a second frame builds nothing and says
    nothing of it."""
    obj, c, ext = _scene(fab, tmp_out)
    obj.data.fabrica.dsat.enabled = True
    add_camera(tuple(c + np.array([0.3, -1.0, 0.4]) * ext * 0.8), tuple(c))
    setup_render(24, 24)

    def notes():
        return [ln[len("Fabrica: "):] for ln in capfd.readouterr().out.splitlines() if ln.startswith("Fabrica: ")]
    notes()
    render()
    first = notes()
    assert any("density" in n or "Uploading" in n for n in first), first
    assert any("ambient occlusion" in n for n in first) and any("gradients" in n for n in first), first
    render()
    again = notes()
    assert not any(n.startswith(("Building", "Uploading", "Computing")) for n in again), again


@pytest.mark.parametrize("threads", [False, True])
def test_brick_minmax_equals_brute_force(fab, threads):
    """The empty-space bricks' min / max (over each brick and its 1-voxel apron, quantised) equal a brute-force
    loop over the bricks, with partial bricks on every axis, on one thread and shared out to worker threads."""
    R = fab.addon.render
    D = R.derived
    rng = np.random.default_rng(7)
    a = (rng.normal(size=(21, 10, 19)) * 400.0).astype(np.float32)
    item = R.desc.VolumeItem(key=("bricks", threads), array=a, index_to_world=np.eye(4), lut=np.zeros((2, 4)),
                             window=(0.0, 1.0))
    D.clear()
    old = D.PARALLEL_MIN_VOXELS
    D.PARALLEL_MIN_VOXELS = 0 if threads else 1 << 62
    try:
        lo, hi = D.brick_minmax(item, 8)
    finally:
        D.PARALLEL_MIN_VOXELS = old
    q = R.desc.quantize_unorm16(a, float(a.min()), float(a.max()))
    assert lo.shape == hi.shape == (3, 2, 3)
    for b in np.ndindex(lo.shape):
        sl = tuple(slice(max(0, i * 8 - 1), min(n, i * 8 + 9)) for i, n in zip(b, a.shape))
        assert lo[b] == q[sl].min() and hi[b] == q[sl].max(), b
