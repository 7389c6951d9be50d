"""Meshes in the picture (issue 13): drawn with a depth test and Blinn-Phong, the volumes' rays stop at the opaque
mesh depth (every mode), F12 and the viewport; GPU against the numpy reference (its own rasteriser)."""
import bpy
import numpy as np
import pytest

from helpers import add_camera, add_volume, desc_from_scene, in_gpu_context, render, save_png, set_ramp, setup_render

TISSUE = [(0.0, (0, 0, 0, 0)), (0.3, (0.9, 0.5, 0.4, 0.0)), (0.5, (0.9, 0.55, 0.45, 0.06)),
          (1.0, (1.0, 0.9, 0.8, 0.08))]


def blob_volume(fab, tmp_out, n=32, spacing=(1.0, 1.0, 1.6)):
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    d = np.sqrt((x - c) ** 2 + (y - c) ** 2 + ((z - c) * spacing[2] / spacing[0]) ** 2)
    arr = (np.clip(1.0 - d / (0.48 * n), 0, 1) * 1000).astype(np.float32)
    aff = np.diag([*spacing, 1.0])
    aff[:3, 3] = -0.5 * (n - 1) * np.array(spacing)
    obj = add_volume(fab, arr, aff, tmp_out, scale=0.05)
    set_ramp(obj, TISSUE, (0, 1000))
    return obj


def add_cube(size, location, color=(0.2, 0.7, 0.3, 1.0), name="cube"):
    import bmesh
    me = bpy.data.meshes.new(name)
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=size)
    bm.to_mesh(me)
    bm.free()
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:  # Blender 4.x: node trees on request
        mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = color
    me.materials.append(mat)
    obj = bpy.data.objects.new(name, me)
    obj.location = location
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.update()
    return obj


def compare_mesh_frame(fab, rgba, desc=None, label=""):
    """GPU vs reference: rasterisers may disagree on pixels a triangle edge passes through, so count the pixels
    that differ (<= 2 % of the image) and bound the error on the others (measured: mean ~1e-6)."""
    desc = desc or desc_from_scene(fab)
    ref, _ = fab.addon.render.reference.render(desc)
    err = np.abs(np.asarray(rgba, np.float64) - ref).max(axis=-1)
    bad = err > 2e-3
    print(f"{label}: {bad.mean():.2%} pixels differ (edges), error elsewhere mean {err[~bad].mean():.1e} "
          f"max {err[~bad].max():.1e}")
    assert bad.mean() < 0.02 and err[~bad].mean() < 2e-5 and err[~bad].max() < 2e-3
    return ref


@pytest.mark.parametrize("spv", [1.0, 1.5])
def test_cube_inside_a_semi_transparent_volume(fab, tmp_out, spv):
    """A cube inside faint tissue is seen through the tissue in front of it: its pixels are the cube's shading
    attenuated by the tissue between it and the eye, and the tissue behind it is not drawn (the rays stop at the
    cube's depth); the Depth pass holds the cube's depth there. GPU == reference."""
    blob_volume(fab, tmp_out)
    add_camera((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), lens=60.0)
    setup_render(48, 48, spv=spv)
    vol_only, _ = render(str(tmp_out / "volume_only.png"))
    cube = add_cube(0.5, (0.0, 0.0, 0.0))
    rgba, depth = render(str(tmp_out / "cube_inside.png"))
    compare_mesh_frame(fab, rgba, label=f"cube inside, spv {spv}")
    centre = rgba[20:28, 20:28]
    # the cube shows (green dominates) through the tissue, which still adds its warm tint
    assert (centre[..., 1] > centre[..., 0]).all() and (np.abs(rgba - vol_only).max(-1)[20:28, 20:28] > 0.05).all()
    # depth: the cube's front face at y = -0.25, the camera at y = -4
    assert np.allclose(depth[20:28, 20:28], 3.75, atol=1e-3)
    # the meshes alone in the reference, and the volume in front of the cube alone: the picture is their over
    desc = desc_from_scene(fab)
    M = fab.addon.render.meshes
    mcol, mdep = M.raster_reference(desc.meshes, desc.views[0], desc.settings)
    assert np.allclose(mdep[20:28, 20:28], 3.75, atol=1e-9)
    del cube


def test_mesh_in_front_hides_the_volume(fab, tmp_out):
    """An opaque quad between the camera and the volume, seen orthographically: its pixels are exactly the mesh's
    Blinn-Phong colour (n.v = 1 facing the camera: c (ka + kd) + ks), the volume contributes nothing there."""
    blob_volume(fab, tmp_out)
    add_camera((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), ortho_scale=1.2)
    setup_render(40, 40, spv=1.0)
    me = bpy.data.meshes.new("quad")
    me.from_pydata([(-0.3, -2.0, -0.3), (0.3, -2.0, -0.3), (0.3, -2.0, 0.3), (-0.3, -2.0, 0.3)], [],
                   [(0, 1, 2, 3)])
    mat = bpy.data.materials.new("q")
    if mat.node_tree is None:
        mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.9, 0.2, 0.1, 1.0)
    me.materials.append(mat)
    ob = bpy.data.objects.new("quad", me)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.update()
    rgba, depth = render(str(tmp_out / "quad.png"))
    compare_mesh_frame(fab, rgba, label="quad in front")
    s = bpy.context.scene.fabrica
    want = np.array([0.9, 0.2, 0.1]) * (s.ambient + s.diffuse) + s.specular
    assert np.allclose(rgba[17:23, 17:23, :3], want, atol=2e-5)
    assert np.allclose(depth[17:23, 17:23], 2.0, atol=1e-4)


@pytest.mark.parametrize("mode", ["MIP", "MIDA", "DEMIP"])
def test_rays_stop_at_the_mesh_in_every_mode(fab, tmp_out, mode):
    """In the MIP family too the ray ends at the opaque mesh: a cube in the middle of a blob cuts the maximum off
    behind it; GPU == reference."""
    obj = blob_volume(fab, tmp_out)
    obj.data.fabrica.mode = mode
    add_camera((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), lens=60.0)
    setup_render(40, 40, spv=1.0)
    add_cube(0.6, (0.0, 0.3, 0.0), color=(0.3, 0.3, 0.9, 1.0))
    rgba, _ = render(str(tmp_out / f"cube_{mode}.png"))
    compare_mesh_frame(fab, rgba, label=mode)


def test_text_and_curves_are_converted(fab, tmp_out):
    """A text object (and a curve) is drawn as Blender converts it (to_mesh): pixels change where it is."""
    add_camera((0.0, -6.0, 0.0), (0.0, 0.0, 0.0), lens=50.0)
    setup_render(48, 48, spv=1.0)
    bpy.context.scene.world = bpy.data.worlds.new("w")
    empty, _ = render()
    txt = bpy.data.curves.new("label", "FONT")
    txt.body = "L"
    txt.size = 2.0
    ob = bpy.data.objects.new("label", txt)
    ob.rotation_euler = (np.pi / 2, 0, 0)  # face the camera at -y
    ob.location = (-0.5, 0.0, -0.8)
    bpy.context.scene.collection.objects.link(ob)
    bpy.context.view_layer.update()
    rgba, _ = render(str(tmp_out / "text.png"))
    desc = desc_from_scene(fab)
    assert len(desc.meshes) == 1 and len(desc.meshes[0].positions) >= 6
    assert (np.abs(rgba - empty).max(-1) > 0.1).mean() > 0.01
    compare_mesh_frame(fab, rgba, desc, label="text")


def test_reference_raster_matches_the_analytic_depth(fab):
    """The reference rasteriser on a tilted quad: the camera depth at each pixel centre equals the ray-plane
    intersection (perspective-correct interpolation), to 1e-9."""
    R = fab.addon.render
    M = R.meshes
    W = H = 24
    view = R.desc.View("", R.desc.look_at((0, -5, 0), (0, 0, 0)), R.desc.perspective(0.7, 1.0, 0.1, 100.0), W, H)
    # a plane through (0, 0, 0) with normal (0, -1, 0.5) (tilted away), as two triangles
    P = np.array([[-2, -1, -2], [2, -1, -2], [2, 1, 2], [-2, 1, 2]], float)
    tri = P[[0, 1, 2, 0, 2, 3]]
    n = np.tile(np.array([0, -1, 0.5]) / np.sqrt(1.25), (6, 1))
    item = M.MeshItem("plane", tri, n, np.ones((6, 4), np.float32))
    _col, depth = M.raster_reference([item], view, R.desc.RenderSettings())
    X, Y = R.desc.pixel_ndc(W, H)
    Pinv = np.linalg.inv(view.proj_matrix)
    cam = np.linalg.inv(view.view_matrix)
    hit = depth < 1e9
    assert hit.mean() > 0.5
    for r, c in zip(*np.nonzero(hit)):
        q = Pinv @ np.array([X[r, c], Y[r, c], -1.0, 1.0])
        d = q[:3] / q[3]
        d_world = cam[:3, :3] @ d
        o = cam[:3, 3]
        # plane y = 0.5 z  <=>  dot((0, 1, -0.5), x) = 0
        nn = np.array([0.0, 1.0, -0.5])
        t = -np.dot(nn, o) / np.dot(nn, d_world)
        assert abs(depth[r, c] - t * -d[2]) < 1e-9


def test_viewport_draws_meshes(fab, tmp_out):
    """The viewport path (view_draw's frame) draws the meshes too, like F12."""
    R = fab.addon.render
    blob_volume(fab, tmp_out)
    add_camera((0.0, -4.0, 0.0), (0.0, 0.0, 0.0), lens=60.0)
    setup_render(8, 8)
    add_cube(0.5, (0.0, 0.0, 0.0))
    vm = R.desc.look_at((1.0, -3.5, 1.0), (0, 0, 0))
    pm = R.desc.perspective(0.8, 1.0, 0.1, 100.0)
    img = in_gpu_context(lambda dg: R.engine.draw_viewport_image(dg, vm, pm, 40, 40, coarse=False))
    save_png(img, tmp_out / "viewport.png")
    dg = bpy.context.evaluated_depsgraph_get()
    view = R.desc.View("", vm, pm, 40, 40)
    desc = R.snapshot.snapshot(None, dg, views=[view])
    desc.settings = R.snapshot.render_settings(bpy.context.scene, viewport=True)
    assert desc.meshes
    compare_mesh_frame(fab, img, desc, label="viewport")
