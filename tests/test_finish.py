"""Illustrative finish (thesis 7.2.4, eq. 7.1; issue 11): the normal / structure maps of the core, contours on
CIELab L, lit spheres per structure, the canvas. GPU (real shaders in a real render) against the numpy reference,
analytic cases, extreme cases, bad files, render passes, viewport and batch."""

import bpy
import numpy as np
import pytest

from helpers import (CT_RAMP, CT_WINDOW, add_camera, add_volume, batch_render, compare_covered, desc_from_scene,
                     gpu_frame, in_gpu_context, render, save_png, set_output, set_ramp, setup_render)

# one sphere per structure: ribs + spine (bone), heart + aorta (vessels), kidneys; the rest the default
SPHERES = {2: "matcap:pearl", 3: "matcap:pearl", 4: "matcap:resin", 5: "matcap:resin",
           6: "matcap:clay_brown"}


def fin(fab):
    return fab.addon.effects.finish


def plain(fab, **kw):
    p = dict(fin(fab).DEFAULTS, canvas=True, label_spheres=dict(SPHERES), space="Linear Rec.709")  # all three
    p.update(kw)
    return p


def with_finish(desc, p):
    """The finish's plain settings where the snapshot puts a scene-scope effect: the scene and every volume."""
    desc.effects = {k: v for k, v in (desc.effects or {}).items() if k != "finish"}
    for it in desc.volumes:
        it.effects = {k: v for k, v in (it.effects or {}).items() if k != "finish"}
    if p is not None:
        desc.effects["finish"] = p
        for it in desc.volumes:
            it.effects["finish"] = p
    return desc


def torso_scene(fab, tmp_out, n=32, w=48, h=48, mode="DVR", transparent=False, direction=(2.2, -5.5, 1.8)):
    from samples import phantoms
    hu, labels, aff, _ = phantoms.torso(n)  # slices 1.25x the pixel spacing: an anisotropic grid
    obj = add_volume(fab, hu.astype(np.float32), aff, tmp_out, name="torso", scale=0.01, modality="CT",
                     labels=labels.astype(np.int32))
    set_ramp(obj, CT_RAMP, CT_WINDOW)
    obj.data.fabrica.mode = mode
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(hu.shape[::-1]) / 2 - 0.5), 1.0])
    add_camera(tuple(c[:3] + np.array(direction)), tuple(c[:3]))
    setup_render(w, h, spv=1.3, transparent=transparent, world=(0.55, 0.6, 0.65))
    bpy.context.view_layer.update()
    return obj


def torso_with_spheres(fab, tmp_out):
    """``torso_scene`` with the finish on and the lit spheres of SPHERES per structure; its finish settings."""
    torso_scene(fab, tmp_out)
    f = bpy.context.scene.fabrica.finish
    f.enabled = True
    f.canvas = True  # (off by default: the tests run all three finishes)
    for lid, src in SPHERES.items():
        it = f.spheres.add()
        it.label_id, it.matcap = lid, src.split(":")[1]
    return f


def gpu_frames(fab, descs):
    """frame.render_frame of several descriptions in one GPU context: [(rgba, depth, {map name: array})]."""
    R = fab.addon.render

    def run(dg):
        out = []
        for d in descs:
            fr = R.frame.render_frame(d, d.views[0])
            maps = {k: R.gpu_util.read(t) for k, t in fr.extra.items() if k in ("normal", "front")}
            if "normal" in maps:
                maps["structure"] = maps["normal"][..., 0]
            out.append((R.gpu_util.read(fr.color), R.gpu_util.read(fr.depth), maps))
        return out
    return in_gpu_context(run)


# ------------------------------------------------------------------------------------------------ GPU vs numpy
CONFIGS = {
    "all": {},
    "spheres": dict(contours=False, canvas=False),
    "contours": dict(lit_spheres=False, canvas=False),
    "canvas": dict(lit_spheres=False, contours=False),
    "depth_contours_weight": dict(depth_contours=True, weight=0.2, width=3.0, threshold=6.0, contour_color=(0.3, 0.1, 0.05)),
}


def test_finish_matches_reference_on_the_anisotropic_torso(fab, tmp_out):
    """Every finish alone and together (and depth contours, another weight, width, colour) on the labelled torso
    (1.25x anisotropic), each structure with its own sphere: GPU = reference on the covered pixels; the maps agree;
    each finish changes the picture; nothing outside the covered pixels moves."""
    torso_scene(fab, tmp_out)
    base = desc_from_scene(fab)
    descs = {k: with_finish(desc_from_scene(fab), plain(fab, **v)) for k, v in CONFIGS.items()}
    res = gpu_frames(fab, [base] + list(descs.values()))
    bare = res[0][0]
    R = fab.addon.render
    for (name, desc), (rgba, depth, maps) in zip(descs.items(), res[1:]):
        save_png(rgba, tmp_out / f"finish_{name}.png")
        # measured (all five, and the modes, VOM + DSAT, two volumes, viewport): mean <= 2.7e-6, max <= 5e-4 (float32
        # vs float64 at TF edges; an octahedral normal one 12-bit step apart moves a sphere lookup)
        ref, e, cov = compare_covered(fab, rgba, desc, min_cover=0.25, mean=3e-5, mx=5e-3, label=name)
        assert np.abs(rgba - bare).max() > 0.05, name  # the finish acts
        if name in ("all", "spheres"):
            fr = R.reference.render_frame(desc)
            n_ref, s_ref = fr.extra["normal"], fr.extra["normal"][..., 0]
            hit = (s_ref >= 0) & (maps["structure"] >= 0)
            assert hit.mean() > 0.25 and np.mean((s_ref >= 0) != (maps["structure"] >= 0)) < 0.01
            # the structure id of the largest compositing weight: a near-tie may pick another sample
            assert np.mean(maps["structure"][hit] != s_ref[hit]) < 0.02
            assert set(np.unique(s_ref[hit]).astype(int)) >= {2, 3}  # ribs and spine show
            both = hit & R.maps.has_normal(maps["normal"]) & R.maps.has_normal(n_ref)
            cos = np.sum(R.maps.unpack_normals(maps["normal"][both, 1]) * R.maps.unpack_normals(n_ref[both, 1]), -1)
            assert np.percentile(cos, 1) > 0.999, np.percentile(cos, 1)


@pytest.mark.parametrize("mode", ["MIP", "MINIP", "LMIP", "MIDA", "DEMIP", "DEMIP_SPHERE"])
def test_finish_in_every_render_mode(fab, tmp_out, mode):
    """Contours, lit spheres (the selected sample's normal and label) and the canvas in every mode: GPU = reference."""
    torso_scene(fab, tmp_out, mode=mode, w=40, h=40)
    desc = with_finish(desc_from_scene(fab), plain(fab))
    (rgba, _d, maps), = gpu_frames(fab, [desc])
    ref, e, cov = compare_covered(fab, rgba, desc, min_cover=0.005 if mode == "MINIP" else 0.25, mean=3e-5, mx=5e-3,
                                  label=mode)
    assert (maps["structure"] >= 0).mean() > (0.005 if mode == "MINIP" else 0.25)
    save_png(rgba, tmp_out / f"finish_{mode}.png")


def test_finish_after_vom_and_dsat(fab, tmp_out):
    """The finish on top of DSAT (volume) and VOM AO + halos (scene): the post pass comes after VOM's; GPU = ref."""
    torso_scene(fab, tmp_out)
    desc = desc_from_scene(fab)
    vom = dict(fab.addon.effects.vom.DEFAULTS, halo_external=True)
    desc.effects["vom"] = vom
    desc.volumes[0].effects = {"dsat": dict(fab.addon.effects.dsat.DEFAULTS, size=8), "vom": vom}
    desc = with_finish(desc, plain(fab))
    (rgba, _d, _m), = gpu_frames(fab, [desc])
    save_png(rgba, tmp_out / "finish_vom_dsat.png")
    compare_covered(fab, rgba, desc, min_cover=0.25, mean=3e-5, mx=5e-3, label="vom+dsat+finish")


# ------------------------------------------------------------------------------------------------ variants
def test_each_finish_compiles_only_what_it_needs(fab, tmp_out):
    """Without the finish, with contours only or the canvas only, the ray march is today's variant (no normal map,
    no selection buffer); the lit spheres add exactly USE_NORMALS + USE_SELECTION (+ labels). The composite pass
    has the canvas only with the canvas, the volumes-only output only with the lit spheres; no post pass runs for
    the canvas alone."""
    R = fab.addon.render
    torso_scene(fab, tmp_out)
    base = desc_from_scene(fab)
    assert "finish" not in base.effects  # the finish is off by default
    it = base.volumes[0]
    bare = R.gpu_raycast.variant_defines(it, base.settings)
    assert not {"USE_NORMALS", "USE_SELECTION", "USE_LABELS", "USE_LABEL_TEXTURE"} & set(bare)
    for kw in (dict(lit_spheres=False, canvas=False), dict(lit_spheres=False, contours=False)):
        d = with_finish(desc_from_scene(fab), plain(fab, **kw))
        assert R.gpu_raycast.variant_defines(d.volumes[0], d.settings) == bare, kw
        assert R.gpu_raycast.variant_key(R.gpu_raycast.variant_defines(d.volumes[0], d.settings)) == \
            R.gpu_raycast.variant_key(bare)
        assert not R.maps.wanted(d) and not fab.addon.effects.wants_front(d)
    d = with_finish(desc_from_scene(fab), plain(fab, contours=False, canvas=False))
    sph = R.gpu_raycast.variant_defines(d.volumes[0], d.settings)
    assert set(sph) - set(bare) == {"USE_NORMALS", "USE_LABEL_TEXTURE"}  # one label fetch per ray, not per sample
    assert [o[1] for o in R.gpu_raycast.outputs(sph)] == ["out_normal"]
    assert R.maps.wanted(d) and fab.addon.effects.wants_front(d)
    E = fab.addon.effects
    assert E.background_parts(with_finish(desc_from_scene(fab), plain(fab, canvas=False))) == []
    assert [e.NAME for e, _ in E.background_parts(with_finish(desc_from_scene(fab), plain(fab)))] == ["finish"]

    def run(dg):  # the canvas alone: the composite's texture is the frame (no post pass replaced it)
        d = with_finish(desc_from_scene(fab), plain(fab, lit_spheres=False, contours=False))
        fr = R.frame.render_frame(d, d.views[0])
        col, _dep = R.frame.composite(d, d.views[0], fr.layers, fr.order)
        return set(fr.extra), float(np.abs(R.gpu_util.read(fr.color) - R.gpu_util.read(col)).max())
    extra, diff = in_gpu_context(run)
    assert extra == set() and diff == 0.0


# ------------------------------------------------------------------------------------------------ render passes
def _compositor_output(pass_name, path):
    """The scene's compositor: Render Layers' ``pass_name`` into the output (Blender 5: the node group's output;
    4.x: the scene's node tree and a Composite node); F12 writes it as a float EXR."""
    sc = bpy.context.scene
    if hasattr(sc, "compositing_node_group"):
        ng = bpy.data.node_groups.new("fabrica_test_comp", "CompositorNodeTree")
        sc.compositing_node_group = ng
        ng.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
        out = ng.nodes.new("NodeGroupOutput")
    else:
        sc.use_nodes = True
        ng = sc.node_tree
        ng.nodes.clear()
        out = ng.nodes.new("CompositorNodeComposite")
    rl = ng.nodes.new("CompositorNodeRLayers")
    rl.scene = sc
    ng.links.new(rl.outputs[pass_name], out.inputs[0])
    s = sc.render.image_settings
    set_output(s, "OPEN_EXR")
    s.color_depth = "32"
    sc.render.filepath = str(path)
    return rl, out


def _read_exr(path):
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(path))
    sp = inp.spec()
    px = np.asarray(inp.read_image(0, 0, 0, sp.nchannels, "float")).reshape(sp.height, sp.width, sp.nchannels)
    inp.close()
    return px[::-1]


def test_normal_and_structure_passes_reach_the_compositor(fab, tmp_out):
    """The view layer's Normal pass toggle registers "Normal" and "Structure" passes; Blender's compositor reads
    them (Render Layers -> output -> EXR): the unit world normals and the structure ids of the reference's merged
    map. Toggle off: no such pass; the toggle alone turns both on without the finish."""
    R = fab.addon.render
    f = torso_with_spheres(fab, tmp_out)
    sc = bpy.context.scene
    sc.view_layers[0].use_pass_normal = True  # the toggle the finish's panel shows
    bpy.context.view_layer.update()
    rl, out = _compositor_output("Normal", tmp_out / "normal.exr")
    assert {"Normal", "Structure"} <= {o.name for o in rl.outputs if o.enabled}
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    got = _read_exr(tmp_out / "normal.exr")[..., :3]
    desc = desc_from_scene(fab)
    fr = R.reference.render_frame(desc)
    want = R.maps.passes_from_map(fr.extra["normal"])
    has = R.maps.has_normal(fr.extra["normal"])
    assert has.mean() > 0.25
    assert np.allclose(np.linalg.norm(got[has], axis=-1), 1.0, atol=1e-4)
    cos = np.sum(got[has] * want["Normal"][has], -1)
    assert np.percentile(cos, 1) > 0.999, np.percentile(cos, 1)
    assert np.abs(got[~has]).max() == 0.0
    assert np.array_equal(fab.api.last_render()["Normal"], got.astype(np.float32))
    rl.id_data.links.new(rl.outputs["Structure"], out.inputs[0])
    sc.render.filepath = str(tmp_out / "structure.exr")
    assert bpy.ops.render.render(write_still=True) == {"FINISHED"}
    st = _read_exr(tmp_out / "structure.exr")[..., 0]
    assert np.mean(st != want["Structure"]) < 0.02 and set(np.unique(st).astype(int)) >= {-1, 2, 3}
    # toggle off: no pass (the finish still renders); the toggle alone, without the finish: both passes
    sc.view_layers[0].use_pass_normal = False
    bpy.context.view_layer.update()
    render()
    assert "Normal" not in fab.api.last_render()
    f.enabled = False
    sc.view_layers[0].use_pass_normal = True
    bpy.context.view_layer.update()
    render()
    last = fab.api.last_render()
    assert last["Normal"].shape == (48, 48, 3) and (last["Structure"] >= 0).mean() > 0.25
    cos = np.sum(last["Normal"][has] * want["Normal"][has], -1)
    assert np.percentile(cos, 1) > 0.999


# ------------------------------------------------------------------------------------------------ analytic cases
def _ball(n=32, radius=11.0):
    """A ball whose density falls linearly from 1 to 0 across two voxels at ``radius`` (index space, centred)."""
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    d = np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2)
    return (1000.0 * np.clip((radius - d) / 2.0 + 0.5, 0, 1)).astype(np.float32)


def _ramp_sphere(path, size=512):
    """A lit-sphere image whose colour is its own texture coordinate: R = u, G = v (B = 0.25), as a float EXR
    (rows top first): bilinear reads of it return uv exactly, so a rendered colour tells where the lookup went."""
    import OpenImageIO as oiio
    t = (np.arange(size) + 0.5) / size
    img = np.zeros((size, size, 3), np.float32)
    img[..., 0] = t[None, :]
    img[..., 1] = t[::-1, None]  # top row first: v = 1 at the top
    img[..., 2] = 0.25
    o = oiio.ImageOutput.create(str(path))
    o.open(str(path), oiio.ImageSpec(size, size, 3, "float"))
    o.write_image(img)
    o.close()
    return str(path)


def ball_scene(fab, tmp_out, w=48, h=48, ortho=True, n=32, radius=11.0, **cam):
    obj = add_volume(fab, _ball(n, radius), np.eye(4), tmp_out, name="ball", scale=0.1)
    set_ramp(obj, [(0.0, (0.6, 0.6, 0.6, 0.0)), (0.49, (0.6, 0.6, 0.6, 0.0)), (0.5, (0.6, 0.6, 0.6, 1.0)),
                   (1.0, (0.6, 0.6, 0.6, 1.0))], (0.0, 1000.0))
    c = (n - 1) / 2 * 0.1
    add_camera((c, c - 8.0, c + 0.0), (c, c, c), ortho_scale=4.0 if ortho else None, clip=(0.1, 30.0), **cam)
    setup_render(w, h, spv=2.0, transparent=True)
    return obj, np.array([c, c, c])


def test_lit_sphere_lookup_and_normal_map_on_an_analytic_ball(fab, tmp_out):
    """An opaque ball seen orthographically with w = 0 (pure lit sphere) and a sphere image whose colour is its uv:
    the picture tells the lookup's uv, hence the normal used, N.xy = (uv - 0.5) / 0.496 (Blender's matcap mapping,
    x right, y up). That normal and the normal map agree with the ball's exact radial normal at the first visible
    sample to the bound measured for central differences on a 2-voxel ramp, and with each other to float16."""
    R = fab.addon.render
    _obj, _c = ball_scene(fab, tmp_out)
    src = _ramp_sphere(tmp_out / "uv_sphere.exr")
    desc = with_finish(desc_from_scene(fab), plain(fab, contours=False, canvas=False, weight=0.0,
                                                  default_sphere=src, label_spheres={}))
    desc.settings.selection = True  # the first visible sample's position, for the exact normal

    def run(dg):
        fr = R.frame.render_frame(desc, desc.views[0])
        layer = fr.layers[0]
        return (R.gpu_util.read(fr.color), R.gpu_util.read(fr.extra["normal"]),
                R.gpu_util.read(layer.outputs["out_sel_pos"]))
    rgba, nmap, sel = in_gpu_context(run)
    save_png(rgba, tmp_out / "uv_ball.png")
    inner = (rgba[..., 3] > 0.99) & (sel[..., 3] < 1e9)
    assert inner.mean() > 0.2
    V3 = np.asarray(desc.views[0].view_matrix)[:3, :3]
    # the exact normal: radial at the first visible sample (index space = world up to the uniform scale)
    cidx = np.full(3, (32 - 1) / 2)
    radial = sel[..., :3] - cidx
    radial /= np.maximum(np.linalg.norm(radial, axis=-1, keepdims=True), 1e-30)
    exact = radial @ V3.T  # view space
    uv = rgba[..., :2] / np.maximum(rgba[..., 3:4], 1e-30)
    used = np.zeros_like(exact)
    used[..., :2] = (uv - 0.5) / 0.496
    used[..., 2] = np.sqrt(np.clip(1 - used[..., 0] ** 2 - used[..., 1] ** 2, 0, 1))
    mapped = R.maps.unpack_normals(nmap[..., 1]) @ V3.T
    ang = lambda a, b: np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1, 1)))  # noqa: E731
    e_used, e_map, e_lookup = ang(used, exact)[inner], ang(mapped, exact)[inner], ang(used, mapped)[inner]
    print(f"ball normals: map vs exact mean {e_map.mean():.3f} max {e_map.max():.3f} deg; lookup vs map max "
          f"{e_lookup.max():.4f} deg; lookup vs exact max {e_used.max():.3f} deg")
    # measured: map vs exact mean 1.8, max 5.9 deg (central differences of the 16-bit density on a radius-11 ball
    # with a 2-voxel ramp, precomputed at voxel centres as float16 and interpolated); lookup vs map max 1e-4 deg
    # (float32 texture coordinates into a linear image: bilinear reads are exact but for float16 rounding)
    assert e_map.mean() < 2.5 and e_map.max() < 8.0
    assert e_lookup.max() < 0.05
    # orientation: the right half of the ball looks up the right half of the sphere, the top half the top
    X = np.arange(48)[None, :].repeat(48, 0)
    Y = np.arange(48)[:, None].repeat(48, 1)
    assert np.all(uv[inner & (X > 30), 0] > 0.5) and np.all(uv[inner & (X < 17), 0] < 0.5)
    assert np.all(uv[inner & (Y > 30), 1] > 0.5) and np.all(uv[inner & (Y < 17), 1] < 0.5)


def _canvas_image(path, rgb_left, rgb_right, w=40, h=20, split=20):
    """A float EXR (linear) of two flat halves, the step between columns split - 1 and split."""
    import OpenImageIO as oiio
    img = np.empty((h, w, 3), np.float32)
    img[:, :split] = rgb_left
    img[:, split:] = rgb_right
    o = oiio.ImageOutput.create(str(path))
    o.open(str(path), oiio.ImageSpec(w, h, 3, "float"))
    o.write_image(img)
    o.close()
    return str(path)


def _empty_desc(fab, w, h):
    """A scene with no volume (the camera sees only the background)."""
    add_camera((0, -5, 0), (0, 0, 0))
    setup_render(w, h)
    return desc_from_scene(fab)


def test_contours_on_an_analytic_luminance_step(fab, tmp_out):
    """A canvas image of two flat halves (the frame samples it texel for texel): the contour is exactly the
    bilinear-tap Sobel of the step, column by column, for several widths; everything else is untouched (a flat
    image has no contour anywhere, also with threshold 0); a chroma step of equal CIELab L has no contour."""
    C = fab.addon.colour

    dark, light = np.array([0.05, 0.05, 0.05]), np.array([0.6, 0.55, 0.5])
    step = _canvas_image(tmp_out / "step.exr", dark, light)
    flat = _canvas_image(tmp_out / "flat.exr", light, light)
    iso_a, iso_b = C.lab_to_rgb([60.0, 30.0, -10.0]), C.lab_to_rgb([60.0, -30.0, 10.0])  # same L, other hue
    assert np.abs(iso_a - iso_b).max() > 0.2 and min(iso_a.min(), iso_b.min()) > 0  # a strong RGB step
    iso = _canvas_image(tmp_out / "iso.exr", iso_a, iso_b)
    desc = _empty_desc(fab, 40, 20)
    cases = [("step", step, w, 10.0) for w in (1.0, 2.0, 3.0, 4.0, 4.5)] + [("flat", flat, 2.0, 10.0),
                                                                       ("flat", flat, 2.0, 0.0), ("iso", iso, 2.0, 0.5)]
    descs = []
    for _n, path, width, thr in cases:
        descs.append(with_finish(desc_from_scene(fab), plain(fab, lit_spheres=False, canvas_kind="IMAGE",
                                                             canvas_path=path, width=width, threshold=thr)))
    descs.append(with_finish(desc_from_scene(fab), plain(fab, lit_spheres=False, contours=False,
                                                         canvas_kind="IMAGE", canvas_path=step)))
    res = gpu_frames(fab, descs)
    canvas = res[-1][0]
    assert np.abs(canvas[:, :20, :3] - dark).max() < 1e-6 and np.abs(canvas[:, 20:, :3] - light).max() < 1e-6
    for (name, _p, width, thr), (rgba, _d, _m) in zip(cases, res):
        if name != "step":
            base = gpu_frames(fab, [with_finish(desc_from_scene(fab), plain(
                fab, lit_spheres=False, contours=False, canvas_kind="IMAGE", canvas_path=_p))])[0][0]
            assert np.array_equal(rgba, base), (name, thr)  # no contour anywhere
            continue
        s = width / 2.0
        x = np.arange(40, dtype=np.float64)

        L0, L1 = (float(C.rgb_to_lab(np.asarray(c, np.float64))[0]) for c in (dark, light))

        def L_at(t):  # the bilinear read of the L image (texel centres at integers, clamp to edge)
            return L0 + (L1 - L0) * np.clip(t - 19.0, 0.0, 1.0)
        g = np.abs(L_at(x + s) - L_at(x - s)) / 100.0  # (1 + 2 + 1) (right - left) / 4
        edge = np.clip((g - thr / 100.0) / (thr / 100.0), 0.0, 1.0)
        want = (1 - edge)[None, :, None] * canvas[..., :3] + edge[None, :, None] * np.array(plain(fab)["contour_color"])
        err = np.abs(rgba[..., :3] - want).max()
        assert err < 2e-5, (width, err)
        assert np.array_equal(rgba[:, edge == 0], canvas[:, edge == 0])  # untouched where no edge
        # a line as wide as asked: 2 px for width 1 and 2, 4 for 3 (two partial), 6 for 4.5 (two partial)
        assert (edge > 0).sum() == {1.0: 2, 2.0: 2, 3.0: 4, 4.0: 4, 4.5: 6}[width], (width, edge)


# ------------------------------------------------------------------------------------------------ extreme cases
def test_all_background_frame_is_the_canvas(fab, tmp_out):
    """A camera that sees no volume, every finish on: the frame is exactly the canvas (the paper has no contour:
    its luminance varies by < 4 L across any Sobel kernel, the threshold is 10), equal to the numpy paper; with
    film transparency as well (the canvas covers the background)."""
    torso_scene(fab, tmp_out, direction=(2.2, -5.5, 1.8))
    cam = bpy.context.scene.camera
    cam.rotation_euler.z += np.pi  # look away from the torso
    bpy.context.view_layer.update()
    descs = [with_finish(desc_from_scene(fab), plain(fab)),
             with_finish(desc_from_scene(fab), plain(fab, contours=False, lit_spheres=False))]
    descs[0].film_transparent = True
    (a, _d, _m), (b, _d2, _m2) = gpu_frames(fab, descs)
    assert np.array_equal(a, b)  # no contour, no lit sphere anywhere
    ref = fab.addon.render.reference.render(descs[0])[0]
    assert np.abs(a - ref).max() < 2e-5 and np.all(a[..., 3] == 1.0)
    paper = fin(fab).paper.canvas_paper(48, 48, plain(fab))
    assert np.abs(a[..., :3] - paper).max() < 2e-5
    edge = fin(fab).reference.contour_edges(paper, np.full((48, 48), 1e10), plain(fab), "Linear Rec.709")
    assert edge.max() == 0.0


def test_pixels_without_a_normal_keep_the_ray_cast_colour(fab, tmp_out):
    """A constant volume (zero gradient everywhere) filling the view, shaded or not: every pixel has a structure
    but no normal, so the lit spheres change nothing (bit for bit the frame without them); the Normal pass is 0."""
    R = fab.addon.render
    arr = np.full((12, 12, 12), 700.0, np.float32)
    obj = add_volume(fab, arr, np.eye(4), tmp_out, name="const", scale=0.1)
    set_ramp(obj, [(0.0, (0.8, 0.5, 0.3, 0.02)), (1.0, (0.8, 0.5, 0.3, 0.02))], (0.0, 1000.0))
    add_camera((0.55, -3.0, 0.55), (0.55, 0.55, 0.55), ortho_scale=0.8, clip=(0.1, 10.0))
    setup_render(16, 16)
    out = []
    for shading in (True, False):
        obj.data.fabrica.shading = shading
        bpy.context.view_layer.update()
        d1 = with_finish(desc_from_scene(fab), plain(fab))
        d0 = with_finish(desc_from_scene(fab), plain(fab, lit_spheres=False))
        (a, _d, m), (b, _d2, _m2) = gpu_frames(fab, [d1, d0])
        assert np.array_equal(a, b), shading
        assert np.all(m["structure"] == 0) and not R.maps.has_normal(m["normal"]).any()
        assert np.all(R.maps.passes_from_map(m["normal"])["Normal"] == 0)
        out.append(a)
    assert out[0][8, 8, 3] > 0.3  # the volume is drawn


def test_enabling_the_finish_turns_on_eq_7_1_and_leaves_the_world_colour(fab, tmp_out):
    """Turning the finish on gives what eq. 7.1 is -- contours and lit spheres (clay_studio, w = 0.5, threshold 10 L)
    -- and no canvas: the background stays the world colour; the plain defaults equal the panel's."""
    torso_scene(fab, tmp_out)
    f = bpy.context.scene.fabrica.finish
    assert not f.enabled
    f.enabled = True
    bpy.context.view_layer.update()
    assert (f.contours, f.lit_spheres, f.canvas) == (True, True, False)
    p = desc_from_scene(fab).effects["finish"]
    D = fin(fab).DEFAULTS
    for k in ("contours", "threshold", "width", "strength", "lit_spheres", "weight", "canvas", "canvas_opacity",
              "paper_strength"):
        assert p[k] == pytest.approx(D[k]), k
    assert p["default_sphere"] == "matcap:clay_studio" and p["weight"] == 0.5 and p["warnings"] == []
    rgba, _ = render(str(tmp_out / "enabled.png"))
    desc = desc_from_scene(fab)
    _ref, _e, cov = compare_covered(fab, rgba, desc, min_cover=0.2, mean=3e-5, mx=5e-3, label="defaults")
    # away from the volume and its contour the picture is the world colour, exactly
    far = np.zeros(rgba.shape[:2], bool)
    far[:4, :4] = far[:4, -4:] = far[-4:, :4] = far[-4:, -4:] = True
    assert not cov[far].any()
    assert np.abs(rgba[far, :3] - np.array([0.55, 0.6, 0.65])).max() < 1e-6


def test_one_pixel_frame(fab, tmp_out):
    """A 1 x 1 frame with every finish (and the widest contour, whose taps all clamp to the one pixel): finite,
    no contour, = the reference; a wide-angle lens (the matcap basis divides by 1 + I.z) as well."""
    ball_scene(fab, tmp_out, w=4, h=4, ortho=False, lens=8.0)
    bpy.context.scene.render.resolution_percentage = 25  # Blender's smallest resolution is 4: 25 % of it is 1
    bpy.context.view_layer.update()
    descs = [with_finish(desc_from_scene(fab), plain(fab, width=16.0, depth_contours=True)),
             with_finish(desc_from_scene(fab), plain(fab, contours=False))]
    assert (descs[0].views[0].width, descs[0].views[0].height) == (1, 1)
    (a, _d, m), (b, _d2, _m2) = gpu_frames(fab, descs)
    assert a.shape == (1, 1, 4) and np.isfinite(a).all() and np.array_equal(a, b)
    ref = fab.addon.render.reference.render(descs[0])[0]
    assert np.abs(a - ref).max() < 2e-5
    assert m["structure"][0, 0] == 0 and R_has(fab, m)  # the ray through the centre hits the ball


def test_4k_frame(fab, tmp_out):
    """One 3840 x 2160 frame of a small ball with every finish: finite; the paper at sampled pixels = numpy at
    the same 4K coordinates; inside the ball the lit-sphere blend = numpy from the frame's own maps; contours
    around the ball and none on the paper."""
    R = fab.addon.render
    F = fin(fab)
    ball_scene(fab, tmp_out, w=3840, h=2160, n=16, radius=5.0)
    p = plain(fab, label_spheres={}, default_sphere="matcap:resin")
    desc = with_finish(desc_from_scene(fab), p)

    def run(dg):
        fr = R.frame.render_frame(desc, desc.views[0])
        return {k: R.gpu_util.read(t) for k, t in (("color", fr.color), ("normal", fr.extra["normal"]),
                                                   ("front", fr.extra["front"]))}
    g = in_gpu_context(run)
    rgba = g["color"]
    assert rgba.shape == (2160, 3840, 4) and np.isfinite(rgba).all()
    save_png(rgba[::4, ::4], tmp_out / "frame_4k_quarter.png")
    ball = g["normal"][..., 0] >= 0
    assert 0.02 < ball.mean() < 0.3
    rng = np.random.default_rng(1)
    far = np.ones_like(ball)  # paper: 8 px away from anything drawn
    yy, xx = np.nonzero(ball)
    far[max(0, yy.min() - 8):yy.max() + 9, max(0, xx.min() - 8):xx.max() + 9] = False
    py, px = np.nonzero(far)
    k = rng.choice(len(py), 4000, replace=False)
    paper = F.paper.canvas_paper(3840, 2160, p, px=px[k] + 0.5, py=py[k] + 0.5)
    assert np.abs(rgba[py[k], px[k], :3] - paper).max() < 3e-5
    # the lit spheres at interior pixels (no contour there) from the frame's own maps and front colour
    inner = ball.copy()
    for sh in (-6, 6):
        inner &= np.roll(ball, sh, 0) & np.roll(ball, sh, 1)
    iy, ix = np.nonzero(inner)
    k = rng.choice(len(iy), 2000, replace=False)
    sl = (iy[k], ix[k])
    sph = F.spheres.sphere_set(p, "Linear Rec.709")
    S = F.reference.lit_spheres_numpy(g["front"][sl], g["normal"][sl], desc.views[0], p, sph, pixels=sl)
    Fr = g["front"][sl].astype(np.float64)
    paper_here = F.paper.canvas_paper(3840, 2160, p, px=ix[k] + 0.5, py=iy[k] + 0.5)
    want = S + (1.0 - Fr[:, 3:4]) * paper_here  # eq. 7.1's blend over what the ball lets through of the canvas
    err = np.abs(rgba[sl][:, :3] - want).max()
    print(f"4K lit-sphere pixels vs numpy: max {err:.2e}")
    assert err < 2e-4
    rim = ball & ~inner
    assert (np.abs(rgba[rim, :3] - np.array(p["contour_color"])).max(axis=-1) < 0.05).mean() > 0.1


def R_has(fab, m):
    return bool(fab.addon.render.maps.has_normal(m["normal"]).all())


# ------------------------------------------------------------------------------------------------ several volumes
def test_two_volumes_merge_the_nearest_map(fab, tmp_out):
    """Two volumes overlapping in the image, one labelled (the torso) and one not (a ball in front of it): the frame
    merges their maps by the Depth pass (the ball's structure 0 where it is nearer, the torso's labels elsewhere),
    the lit spheres shade the composite of both; GPU = reference (maps and picture)."""
    R = fab.addon.render
    from samples import phantoms
    hu, labels, aff, _ = phantoms.torso(32)
    torso = add_volume(fab, hu.astype(np.float32), aff, tmp_out, name="torso", scale=0.01, modality="CT",
                       labels=labels.astype(np.int32))
    set_ramp(torso, CT_RAMP, CT_WINDOW)
    ball = add_volume(fab, _ball(16, 5.0), np.eye(4) * 8.0 + np.diag([0, 0, 0, -7.0]), tmp_out, name="ball",
                      scale=0.01)
    set_ramp(ball, [(0.0, (0.3, 0.5, 0.9, 0.0)), (0.45, (0.3, 0.5, 0.9, 0.0)), (0.55, (0.3, 0.5, 0.9, 0.9)),
                    (1.0, (0.3, 0.5, 0.9, 0.9))], (0.0, 1000.0))
    bpy.context.view_layer.update()
    c = np.array(torso.matrix_world) @ aff @ np.array([*(np.array(hu.shape[::-1]) / 2 - 0.5), 1.0])
    ball.location = tuple(c[:3] - np.array([0.6, 0.6, 0.6]) + np.array([0.35, -1.4, 0.3]))
    add_camera(tuple(c[:3] + np.array([2.2, -5.5, 1.8])), tuple(c[:3]))
    setup_render(48, 48, spv=1.3, world=(0.55, 0.6, 0.65))
    bpy.context.view_layer.update()
    desc = with_finish(desc_from_scene(fab), plain(fab))
    assert len(desc.volumes) == 2
    (rgba, _d, m), = gpu_frames(fab, [desc])
    save_png(rgba, tmp_out / "two_volumes.png")
    compare_covered(fab, rgba, desc, min_cover=0.3, mean=3e-5, mx=5e-3, label="two volumes")
    fr = R.reference.render_frame(desc)
    s_ref, s_gpu = fr.extra["normal"][..., 0], m["structure"]
    assert np.mean(s_ref != s_gpu) < 0.02
    ids = set(np.unique(s_gpu).astype(int))
    assert 0 in ids and len(ids & {2, 3, 4, 5, 6}) >= 2  # the ball (no labels) and torso structures
    # the ball's pixels: nearer than the torso wherever both draw
    zb, zt = (R.reference.render_item(it, desc.views[0], desc.settings)[1] for it in desc.volumes[::-1])
    both = (zb < 1e9) & (zt < 1e9)
    assert both.any() and np.all(s_ref[both & (zb < zt)] == 0)


# ------------------------------------------------------------------------------------------------ bad files
def test_bad_sphere_and_canvas_files_report_and_fall_back(fab, tmp_out, capfd):
    """Lit-sphere files that are missing or not images and a missing canvas image: F12 finishes, Blender's report
    system says which file and why, and the picture is the fall-back's: those structures take the default
    sphere, a bad default takes Blender's clay_studio, the canvas the paper."""
    torso_scene(fab, tmp_out)
    junk = tmp_out / "not_an_image.png"
    junk.write_text("this is text, not a PNG")
    f = bpy.context.scene.fabrica.finish
    f.enabled, f.canvas = True, True
    F = fin(fab)
    for lid, matcap, path in ((6, "FILE", str(tmp_out / "missing.exr")), (4, "FILE", str(junk)),
                              (2, "pearl", "")):
        it = f.spheres.add()
        it.label_id, it.matcap, it.image = lid, matcap, F.images.image_for(path)  # an Image whose file is missing / junk
    f.default_matcap, f.default_image = "FILE", F.images.image_for(str(tmp_out / "no_default.exr"))
    f.canvas_kind, f.canvas_image = "IMAGE", F.images.image_for(str(tmp_out / "no_canvas.png"))
    bpy.context.view_layer.update()
    capfd.readouterr()
    bad, _ = render(str(tmp_out / "bad_files.png"))
    out = capfd.readouterr().out
    for name, why in (("missing.exr", "does not exist"), ("not_an_image.png", "not an image"),
                      ("no_default.exr", "does not exist"), ("no_canvas.png", "does not exist")):
        line = next((ln for ln in out.splitlines() if name in ln), "")
        assert line.startswith("Warning") and why in line, (name, out[-2000:])
    assert "clay_studio" in out and "falls back to the procedural paper" in out
    desc = desc_from_scene(fab)
    assert len(desc.effects["finish"]["warnings"]) == 4
    # the fall-back picture, asked for directly
    for i in (1, 0):  # drop the bad structures' rows: they take the default sphere
        f.spheres.remove(i)
    f.default_matcap, f.canvas_kind = "clay_studio", "PAPER"
    bpy.context.view_layer.update()
    good, _ = render()
    assert desc_from_scene(fab).effects["finish"]["warnings"] == []
    assert np.abs(bad - good).max() < 1e-6


def test_sphere_sources_read_like_blender(fab, tmp_out):
    """A bundled multilayer matcap is its diffuse + specular layers (read here with OpenImageIO independently),
    rows bottom first, resampled to SPHERE_RES, float16; an 8-bit non-square image is sRGB-decoded and its centred
    square taken; a single-channel image is grey; in Rec.2020 the grey stays grey; the GPU texture array holds the
    stack exactly."""
    import OpenImageIO as oiio
    F = fin(fab)
    R = fab.addon.render
    path = F.spheres.source_path("matcap:resin")
    inp = oiio.ImageInput.open(path)
    sp = inp.spec()
    px = np.asarray(inp.read_image(0, 0, 0, sp.nchannels, "float")).reshape(sp.height, sp.width, sp.nchannels)
    names = list(sp.channelnames)
    inp.close()
    if "diffuse.R" in names:  # Blender 5's matcaps are multilayer (diffuse + specular)
        want = px[..., [names.index(f"diffuse.{c}") for c in "RGB"]]
        if "specular.R" in names:
            want = want + px[..., [names.index(f"specular.{c}") for c in "RGB"]]
    else:  # Blender 4.5's are plain RGB(A)
        want = px[..., [names.index(c) for c in "RGB"]]
    want = want[::-1]
    got = F.spheres.load_sphere("matcap:resin")
    assert got.shape == (F.spheres.SPHERE_RES, F.spheres.SPHERE_RES, 3)
    k = 512 // F.spheres.SPHERE_RES  # the resampling to SPHERE_RES is a k x k box at the new centres (bilinear there)
    box = want.reshape(F.spheres.SPHERE_RES, k, F.spheres.SPHERE_RES, k, 3).mean(axis=(1, 3)) if k == 2 else want
    assert np.abs(got - box).max() < 2e-3 * max(1.0, float(box.max()))
    assert np.array_equal(got, got.astype(np.float16).astype(np.float32))
    # an 8-bit non-square sRGB PNG: 30 x 20, left half black, right half mid grey (sRGB 0.5)
    img = np.zeros((20, 30, 3), np.float32)
    img[:, 15:] = 0.5
    p8 = tmp_out / "wide.png"
    o = oiio.ImageOutput.create(str(p8))
    o.open(str(p8), oiio.ImageSpec(30, 20, 3, "uint8"))
    o.write_image(img)
    o.close()
    s8 = F.spheres.load_sphere(str(p8))
    lin = ((128 / 255 + 0.055) / 1.055) ** 2.4  # the 8-bit 0.5 decoded from sRGB
    assert abs(float(s8[F.spheres.SPHERE_RES // 2, -1, 0]) - lin) < 2e-3 and float(s8[F.spheres.SPHERE_RES // 2, 0, 0]) == 0.0
    # the centred 20 x 20 square of columns 5..24: the step (column 15) sits at its middle
    assert abs(int(np.argmax(s8[F.spheres.SPHERE_RES // 2, :, 0] > lin / 2)) - F.spheres.SPHERE_RES // 2) <= 1
    g = np.full((8, 8, 1), 0.25, np.float32)  # (h, w, 1): Blender 4.5's OpenImageIO writes a 2D array wrongly
    p1 = tmp_out / "grey.exr"
    o = oiio.ImageOutput.create(str(p1))
    o.open(str(p1), oiio.ImageSpec(8, 8, 1, "float"))
    o.write_image(g)
    o.close()
    assert np.allclose(F.spheres.load_sphere(str(p1)), 0.25)
    grey2020 = F.spheres.load_sphere(str(p1), "Linear Rec.2020")
    assert np.allclose(grey2020, 0.25, atol=1e-3)
    T = F.images.space_matrix("Linear Rec.2020")
    assert np.allclose(T @ np.ones(3), 1.0) and not np.allclose(T, np.eye(3), atol=1e-2)
    # the RGBA16F texture array on the GPU = the stack
    sph = F.spheres.sphere_set(plain(fab), "Linear Rec.709")
    assert sph.ok and sph.stack.shape[0] == 4 and sph.layer_of == {2: 1, 3: 1, 4: 2, 5: 2, 6: 3}

    def run(dg):
        arr, _tab, _mx = F.gpu.sphere_textures(sph)
        import gpu
        out = []
        sh = R.gpu_util.pass_shader("test_read_array", "void main(){ out_color = texelFetch(u_a, ivec3(ivec2("
                                    "gl_FragCoord.xy), u_layer), 0); }", [("FLOAT_2D_ARRAY", "u_a")],
                                    [("VEC4", "out_color")], push=[("INT", "u_layer")])
        for layer in range(sph.stack.shape[0]):
            t = R.gpu_util.new_target(F.spheres.SPHERE_RES, F.spheres.SPHERE_RES, "RGBA32F")
            R.gpu_util.draw_pass(sh, (t,), samplers={"u_a": arr}, bind=lambda s, L=layer: s.uniform_int("u_layer", L))
            out.append(R.gpu_util.read(t)[..., :3])
        return np.stack(out)
    assert np.array_equal(in_gpu_context(run), sph.stack)


def test_octahedral_normals_error_bound(fab):
    """The normal map's 12 + 12-bit octahedral packing: every unit normal (random, the axes, the folds' edges)
    comes back within QUANT_MAX_DEG; the packed value is an integer < 2^24 (exact in float32)."""
    M = fab.addon.render.maps
    rng = np.random.default_rng(3)
    n = rng.normal(size=(200000, 3))
    n = np.concatenate([n, np.eye(3), -np.eye(3), [[1, 1, 0], [1, -1, 0], [-1, 1, 0], [0, 1, -1], [1, 0, -1]]])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    p = M.pack_normals(n)
    assert np.all(p == np.floor(p)) and p.min() >= 0 and p.max() < 2 ** 24
    assert np.array_equal(p.astype(np.float32).astype(np.float64), p)
    back = M.unpack_normals(p)
    ang = np.degrees(np.arccos(np.clip(np.sum(back * n, -1), -1, 1)))
    print(f"octahedral 12-bit: max {ang.max():.4f} deg, mean {ang.mean():.4f} deg")
    assert ang.max() < M.QUANT_MAX_DEG
    assert np.all(M.unpack_normals(np.array([-1.0])) == 0.0)


# ------------------------------------------------------------------------------------------------ canvas
def test_paper_is_seeded_resolution_independent_and_seamless(fab, tmp_out):
    """The procedural paper on the GPU (baked pass) = the numpy model at 64 x 48 and 300 x 200; the same seed gives
    the same sheet, another seed another; 600 x 400 box-filtered to 300 x 200 is the 300 x 200 sheet up to the
    octaves the smaller one leaves out; no column or row of the sheet is a seam (mean |difference| across each
    line within 1.6x of the median)."""
    R = fab.addon.render
    F = fin(fab)
    descs = {}
    for (w, h, seed) in ((64, 48, 0), (300, 200, 0), (300, 200, 7), (600, 400, 0)):
        bpy.ops.wm.read_homefile(use_empty=True)
        d = _empty_desc(fab, w, h)
        descs[(w, h, seed)] = with_finish(d, plain(fab, paper_seed=seed, lit_spheres=False, contours=False))
    res = gpu_frames(fab, list(descs.values()))
    got = {k: r[0][..., :3] for k, r in zip(descs, res)}
    for (w, h, seed), img in got.items():
        want = F.paper.canvas_paper(w, h, plain(fab, paper_seed=seed))
        assert np.abs(img - want).max() < 2e-5, (w, h, seed)
        save_png(img, tmp_out / f"paper_{w}x{h}_seed{seed}.png")
    a, b = got[(300, 200, 0)], got[(300, 200, 7)]
    assert np.abs(a - b).mean() > 0.01
    big = got[(600, 400, 0)].reshape(200, 2, 300, 2, 3).mean(axis=(1, 3))
    n_small = F.paper.paper_value(*np.meshgrid(np.arange(300) + 0.5, np.arange(200) + 0.5), 300, 200, plain(fab))
    spread = np.std(n_small) * plain(fab)["paper_strength"] * 0.86
    diff = np.abs(big - a).mean()
    print(f"paper 600 -> 300 vs 300: mean {diff:.2e} (the sheet's spread {spread:.2e})")
    assert diff < 0.3 * spread  # the same sheet; the rest is the fine octaves the 300 px one fades out
    lum = got[(600, 400, 0)].mean(axis=-1)
    for axis in (0, 1):
        line = np.abs(np.diff(lum, axis=axis)).mean(axis=1 - axis)
        assert line.max() < 1.6 * np.median(line), (axis, line.max() / np.median(line))


def test_image_canvas_covers_the_frame(fab, tmp_out):
    """An image canvas (8-bit sRGB, not the frame's aspect) scaled to cover, centred, bilinear: GPU = numpy; with
    opacity 0.5 over the world colour; under a volume, alpha-composited."""
    import OpenImageIO as oiio
    rng = np.random.default_rng(5)
    img = np.clip(rng.random((30, 50, 3)) * 0.8 + 0.1, 0, 1).astype(np.float32)
    path = tmp_out / "canvas.png"
    o = oiio.ImageOutput.create(str(path))
    o.open(str(path), oiio.ImageSpec(50, 30, 3, "uint8"))
    o.write_image(img)
    o.close()
    torso_scene(fab, tmp_out, w=40, h=48)
    descs = [with_finish(desc_from_scene(fab), plain(fab, lit_spheres=False, contours=False, canvas_kind="IMAGE",
                                                     canvas_path=str(path), canvas_opacity=op)) for op in (1.0, 0.5)]
    res = gpu_frames(fab, descs)
    for d, (rgba, _d, _m) in zip(descs, res):
        ref, e, cov = compare_covered(fab, rgba, d, min_cover=0.2, mean=3e-5, mx=5e-3, label="image canvas")
    F = fin(fab)
    lin = F.images.load_canvas(str(path))
    assert np.abs(lin - F.images.srgb_to_linear(np.round(img[::-1] * 255) / 255)).max() < 1e-6
    want = F.reference.canvas_image_numpy(lin, 40, 48)
    bgpx = ~cov
    assert np.abs(res[0][0][bgpx, :3] - want[bgpx]).max() < 2e-5
    world = np.array([0.55, 0.6, 0.65])
    assert np.abs(res[1][0][bgpx, :3] - (0.5 * want[bgpx] + 0.5 * world)).max() < 2e-5
    save_png(res[0][0], tmp_out / "image_canvas.png")


def test_finish_in_the_viewport(fab, tmp_out):
    """The viewport path (view_draw's frame) with every finish, including the paper at the viewport's size and
    the coarse navigation image: = the reference for the viewport's view; the warnings reach the report too."""
    R = fab.addon.render
    torso_with_spheres(fab, tmp_out)
    bpy.context.view_layer.update()
    cam = bpy.context.scene.camera
    vm = np.linalg.inv(np.array(cam.matrix_world))
    pm = R.desc.perspective(0.7, 64 / 48, 0.1, 100.0)
    got = in_gpu_context(lambda dg: {
        "full": R.engine.draw_viewport_image(dg, vm, pm, 64, 48, coarse=False),
        "coarse": R.engine.draw_viewport_image(dg, vm, pm, 64, 48, coarse=True)})
    save_png(got["full"], tmp_out / "viewport_finish.png")
    dg = bpy.context.evaluated_depsgraph_get()
    view = R.desc.View("", vm, pm, 64, 48)
    desc = R.snapshot.snapshot(None, dg, views=[view])
    desc.settings = R.snapshot.render_settings(bpy.context.scene, viewport=True)
    assert "finish" in desc.effects and "finish" in desc.volumes[0].effects
    compare_covered(fab, got["full"], desc, min_cover=0.25, mean=3e-5, mx=5e-3, label="viewport finish", view=view)
    assert got["coarse"].shape == (24, 32, 4) and np.isfinite(got["coarse"]).all()
    paper = fin(fab).paper.canvas_paper(32, 24, desc.effects["finish"])
    corner = got["coarse"][:3, :3, :3]  # the corner sees only the paper, at the coarse image's own size
    assert np.abs(corner - paper[:3, :3]).max() < 2e-5


BATCH = """
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    assert scene.render.engine == "FABRICA" and scene.fabrica.finish.enabled
    bpy.ops.render.render(write_still=True)
"""


def test_finish_in_a_batch_render(fab, tmp_out):
    """A saved file with the finish rendered by a separate headless process (`blender -b file.blend -f 1` path),
    one structure's sphere file missing: the process reports it, exits cleanly (a cached error once kept the
    render's GPU textures alive past Blender's exit: SIGSEGV) and its frame equals the reference's fall-back."""
    f = torso_with_spheres(fab, tmp_out)
    it = f.spheres.add()
    it.label_id, it.matcap, it.image = 7, "FILE", fin(fab).images.image_for(str(tmp_out / "gone.exr"))
    bpy.context.view_layer.update()
    blend = tmp_out / "finish.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    out = tmp_out / "batch_finish.exr"
    r = batch_render(blend, out, BATCH, tmp_out / "batch_finish.py")
    assert r.returncode == 0 and out.exists(), (r.returncode, r.stderr[-2000:])
    assert "Warning: Lit sphere 'gone.exr'" in r.stdout, r.stdout[-2000:]
    img = _read_exr(out)
    desc = desc_from_scene(fab)
    ref, _ = fab.addon.render.reference.render(desc)
    assert np.abs(img[..., :3] - ref[..., :3]).max() < 2e-4, np.abs(img[..., :3] - ref[..., :3]).max()
    assert np.abs(img - ref).mean() < 1e-5


# ------------------------------------------------------------------------------------------------ UI
def test_panel_lists_previews_and_operators(fab, tmp_out):
    """The sphere choosers: Blender's bundled matcaps (the default clay_studio) plus 'Image File', each with a
    preview icon; the per-structure list's operators add rows for the scene's structures, add and remove one;
    the panel, drawn into a recording layout, shows only properties that exist on their owners, registered
    operators and lists, and the file fields exactly when a source is a file."""
    F = fin(fab)
    items = F.previews.matcap_items(None, bpy.context)
    ids = [i[0] for i in items]
    assert "clay_studio" in ids and "resin" in ids and ids[-1] == "FILE" and len(ids) >= 20
    assert all(isinstance(i[3], (int, str)) for i in items)
    st = bpy.context.scene.fabrica.finish
    assert st.default_matcap == "clay_studio"
    assert isinstance(F.previews.sphere_preview("matcap:resin"), int)
    assert F.previews.sphere_preview(str(tmp_out / "nothing.exr")) == 0  # a bad file: no icon, no error
    obj = torso_scene(fab, tmp_out)
    assert bpy.ops.fabrica.finish_spheres_from_labels() == {"FINISHED"}
    assert sorted(s.label_id for s in st.spheres) == [1, 2, 3, 4, 5, 6, 7]
    assert F.ui.structure_name(bpy.context, 4) == next(lb.name for lb in obj.data.fabrica.labels if lb.label_id == 4)
    assert bpy.ops.fabrica.finish_sphere_add() == {"FINISHED"} and st.spheres[-1].label_id == 8
    st.spheres_index = 0
    assert bpy.ops.fabrica.finish_sphere_remove() == {"FINISHED"} and len(st.spheres) == 7
    # the panel drawn into a recording stand-in of UILayout (no UI headless): every property it shows is read from
    # its real owner and exists there, every operator and list it shows is registered, and the file choosers appear
    # exactly when a source is 'Image File'

    class Rec:
        def __init__(self, log):
            self.log, self.active, self.enabled = log, True, True

        def _sub(self, *a, **k):
            return Rec(self.log)
        box = row = column = split = _sub

        def prop(self, owner, name, **k):
            self.log.append(("prop", owner, name))

        def template_icon_view(self, owner, name, **k):
            self.log.append(("prop", owner, name))

        def template_ID(self, owner, name, **k):  # the image chooser (an Image datablock pointer + Open)
            self.log.append(("prop", owner, name))
            if "open" in k:
                self.log.append(("op", k["open"]))

        def template_list(self, list_id, _lid, owner, coll, owner2, index, **k):
            self.log += [("list", list_id), ("prop", owner, coll), ("prop", owner2, index)]

        def operator(self, idname, **k):
            self.log.append(("op", idname))

        def label(self, **k):
            self.log.append(("label", k.get("text", "")))

        def template_icon(self, **k):
            self.log.append(("icon", k.get("icon_value")))

    def drawn(**settings):
        for k, v in settings.items():
            setattr(st, k, v)
        log = []
        F.EFFECT.draw(Rec(log), st)
        props = [(o, n) for kind, *rest in log if kind == "prop" for o, n in [rest]]
        for o, n in props:
            assert n in o.bl_rna.properties, f"the finish panel shows {type(o).__name__}.{n}, which does not exist"
        for kind, *rest in log:
            if kind == "op":
                mod, name = rest[0].split(".")
                assert hasattr(getattr(bpy.ops, mod), name) and getattr(getattr(bpy.ops, mod), name).idname(), rest
            if kind == "list":
                assert hasattr(bpy.types, rest[0]), rest
        return {n for _o, n in props}, log

    names, log = drawn(enabled=True, lit_spheres=True, canvas=True, contours=True, default_matcap="clay_studio",
                       canvas_kind="PAPER")
    assert {"contour_threshold", "sphere_weight", "default_matcap", "spheres", "paper_seed", "canvas_opacity",
            "use_pass_normal", "matcap"} <= names, names
    assert ("prop", bpy.context.view_layer, "use_pass_normal") in log  # the active view layer's Normal pass
    assert not {"default_path", "canvas_path", "path", "default_image", "canvas_image", "image"} & names
    assert {("op", "fabrica.finish_sphere_add"), ("op", "fabrica.finish_sphere_remove"),
            ("op", "fabrica.finish_spheres_from_labels"), ("list", "FABRICA_UL_finish_spheres")} <= set(log)
    st.spheres[st.spheres_index].matcap = "FILE"
    names, log = drawn(default_matcap="FILE", canvas_kind="IMAGE")
    assert {"default_image", "canvas_image", "image"} <= names and "paper_seed" not in names
    assert ("op", "image.open") in log
    names, log = drawn(enabled=False)
    assert names == {"enabled"}  # off: the section's toggle only
    row = []
    F.ui.FABRICA_UL_finish_spheres.draw_item(None, bpy.context, Rec(row), st, st.spheres[0], 0, st, "spheres_index", 0)
    assert ("prop", st.spheres[0], "label_id") in row and "label_id" in st.spheres[0].bl_rna.properties
    assert ("label", F.ui.structure_name(bpy.context, st.spheres[0].label_id)) in row


# ------------------------------------------------------------------------------------------------ real MRI
MNI_RAMP = [(0.00, (0.0, 0.0, 0.0, 0.0)), (0.45, (0.80, 0.55, 0.50, 0.0)), (0.55, (0.85, 0.55, 0.50, 0.15)),
            (0.76, (0.85, 0.60, 0.55, 0.15)), (0.83, (0.95, 0.93, 0.88, 1.0)), (1.00, (1.0, 0.98, 0.94, 1.0))]


def test_finish_on_the_mni_brain_with_grey_and_white_matter(fab, tmp_out):
    """The MNI ICBM152 T1 with its grey / white matter labels (tests/mni.py), grey matter a translucent shell over
    opaque white matter, each with its own sphere: GPU = reference; both structures own pixels of the map (the
    largest-weight sample's label), and each gets its own sphere."""
    import nibabel as nib
    import mni
    paths = mni.mni_paths()
    lab, laff = mni.mni_labels()
    lp = tmp_out / "mni_labels.nii.gz"
    nib.save(nib.Nifti1Image(lab, laff), str(lp))
    obj, _ = fab.addon.importer.import_volume(bpy.context, paths["t1"], labels_path=str(lp), modality="MR",
                                              directory=str(tmp_out))
    bpy.context.view_layer.update()
    set_ramp(obj, MNI_RAMP, (0.0, 255.0))
    M = np.array(obj.matrix_world) @ fab.addon.readback.read_cached(fab.addon.readback.vdb_path(obj.data)).grid_affine
    c = M @ np.array([98.0, 116.0, 94.0, 1.0])
    add_camera(tuple(c[:3] + np.array([-2.6, -0.9, 1.2])), tuple(c[:3]))
    setup_render(40, 40, spv=1.0, world=(0.8, 0.79, 0.76))
    bpy.context.view_layer.update()
    p = plain(fab, label_spheres={1: "matcap:clay_brown", 2: "matcap:pearl"})
    desc = with_finish(desc_from_scene(fab), p)
    (rgba, _d, m), = gpu_frames(fab, [desc])
    save_png(rgba, tmp_out / "mni_finish.png")
    compare_covered(fab, rgba, desc, min_cover=0.2, mean=3e-5, mx=5e-3, label="MNI")
    ids, counts = np.unique(m["structure"][m["structure"] >= 0], return_counts=True)
    share = dict(zip(ids.astype(int), counts / counts.sum()))
    assert share.get(1, 0) > 0.1 and share.get(2, 0) > 0.1, share
    # each structure's sphere acts: white matter with grey matter's sphere would differ
    alt = with_finish(desc_from_scene(fab), plain(fab, label_spheres={1: "matcap:clay_brown", 2: "matcap:clay_brown"}))
    (rgba2, _d2, _m2), = gpu_frames(fab, [alt])
    wm = m["structure"] == 2
    assert np.abs(rgba[wm] - rgba2[wm]).max() > 0.05 and np.abs(rgba[~wm] - rgba2[~wm]).max() < 1e-6
