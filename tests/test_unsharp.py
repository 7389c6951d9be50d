"""Volumetric unsharp masking (thesis ch. 4): GPU vs numpy reference, the hierarchy cache, variants, the extreme
cases (each fails when its guard is removed), working colour spaces, DSAT + VOM together, the MNI T1."""
import numpy as np
import pytest
import bpy

from helpers import (CT_RAMP, CT_WINDOW, add_camera, add_volume, compare_covered, desc_from_scene, gpu_frame,
                     in_gpu_context, render, save_png, set_ramp, setup_render)

MODES = {"lighten": dict(lighten=True, darken=False), "darken": dict(lighten=False, darken=True),
         "both": dict(lighten=True, darken=True), "harmonized": dict(lighten=True, darken=False, harmonize=True),
         "both_same": dict(lighten=True, darken=True, lighten_level=2, darken_level=2),
         "exact": dict(lighten=True, darken=True, exact=True),
         "exact_same": dict(lighten=True, darken=True, lighten_level=4, darken_level=4, exact=True)}


def unsharp(fab, **kw):
    return dict(fab.addon.effects.unsharp.DEFAULTS, **kw)


def torso_scene(fab, tmp_out, n=40, w=64, h=64, spv=1.0, labels=False):
    from samples import phantoms
    hu, lab, aff, meta = phantoms.torso(n)
    obj = add_volume(fab, hu.astype(np.float32), aff, tmp_out, name="torso", scale=0.01, modality="CT",
                     labels=lab.astype(np.int32) if labels else None)
    set_ramp(obj, CT_RAMP, CT_WINDOW)
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(hu.shape[::-1]) / 2 - 0.5), 1.0])
    add_camera(tuple(c[:3] + np.array([1.6, -4.0, 1.3])), tuple(c[:3]))
    setup_render(w, h, spv=spv)
    return obj


def with_unsharp(fab, desc, **kw):
    for it in desc.volumes:
        it.effects = {**it.effects, "unsharp": unsharp(fab, **kw)}
    return desc


@pytest.mark.parametrize("mode,spv", [("lighten", 1.0), ("darken", 1.0), ("both", 1.0), ("harmonized", 1.0),
                                      ("both", 2.0), ("both_same", 1.7), ("harmonized", 1.7), ("exact", 1.0),
                                      ("exact_same", 1.7)])
def test_matches_reference(fab, tmp_out, mode, spv):
    torso_scene(fab, tmp_out, spv=spv)
    desc = with_unsharp(fab, desc_from_scene(fab), **MODES[mode])
    rgba, _ = gpu_frame(fab, desc)
    save_png(rgba, tmp_out / f"{mode}_{spv}.png")
    ref, e, cov = compare_covered(fab, rgba, desc, min_cover=0.3, label=f"{mode} spv {spv}")
    plain = with_unsharp(fab, desc_from_scene(fab))
    plain.volumes[0].effects = {}
    off, _ = gpu_frame(fab, plain)
    print("effect size", np.abs(off - rgba)[..., :3].max(), np.abs(off - rgba)[..., :3].mean())
    # measured (9 cases): mean <= 1.8e-6, max <= 7.6e-5 (float32 Lab and classification vs float64)
    assert e.mean() <= 2e-5 and e.max() <= 1e-3, (e.mean(), e.max())
    assert np.abs(off - rgba)[..., :3].max() > 0.1  # the effect is really there


def test_label_colours_are_compared_with_themselves(fab, tmp_out):
    """A structure drawn in its own colour (labels): the neighbourhood's average gets the same colour mixed in,
    on both paths."""
    obj = torso_scene(fab, tmp_out, labels=True)
    labs = obj.data.fabrica.labels
    for lab in labs:
        if lab.label_id in (2, 5):  # ribs and aorta in their own colours
            lab.use_color, lab.color, lab.color_weight = True, (0.2, 0.5, 0.9), 0.8
    desc = with_unsharp(fab, desc_from_scene(fab))
    assert desc.volumes[0].label_style["color"]
    rgba, _ = gpu_frame(fab, desc)
    save_png(rgba, tmp_out / "labels.png")
    _ref, e, _ = compare_covered(fab, rgba, desc, min_cover=0.3, label="label colours")
    assert e.mean() <= 2e-5 and e.max() <= 1e-3


# ----------------------------------------------------------------------------------------------- analytic
def _item(fab, arr, lut, window=None, shading=True):
    D = fab.addon.render.desc
    arr = np.asarray(arr, np.float32)
    return D.VolumeItem(key=("analytic", arr.tobytes().__hash__()), array=arr, index_to_world=np.eye(4),
                        lut=np.asarray(lut, np.float64),
                        window=window or (float(arr.min()), float(arr.max())), shading=shading)


def _L(Y):  # CIE L* of a relative luminance above (6/29)^3, from the definition
    return 116.0 * np.cbrt(Y) - 16.0


def _Y(L):
    return ((L + 16.0) / 116.0) ** 3


def test_reference_formula_is_the_thesis_equations(fab):
    """Eqs. 4.4, 4.5, 4.6, the zero-opacity substitution and the harmonic colour by hand, on greys (a = b = 0, so
    L alone decides; CIE L* from its definition) at a sample on a level-2 texel centre whose block mean is 0.25
    exactly (2 of 8 voxels at the maximum), with a grey ramp TF (colour = density)."""
    U = fab.addon.effects.unsharp
    RC = fab.addon.render.reference_core
    RS = fab.addon.render.desc.RenderSettings
    arr = np.zeros((4, 4, 4))
    arr[0, 0, 0] = arr[0, 0, 1] = arr[3, 3, 3] = 65535.0
    ramp = np.linspace(0, 1, 256)
    item = _item(fab, arr, np.stack([ramp, ramp, ramp, np.ones(256)], -1))

    def shade(col, plain, v=1.0, A=1.0, B=0.0, it=item):
        s = RC.RefSample(np.array([[0.5, 0.5, 0.5]]), np.zeros(1), 0, np.array([v]), np.array([[v, v, v, 1.0]]),
                         np.zeros((1, 3)), np.zeros(1, np.int64), (np.zeros(1, int), np.zeros(1, int)),
                         (np.array([A]), np.array([B])), RS())
        return U.reference_shade(it, dict(U.DEFAULTS, **plain), np.array([col], float), s)[0]

    L, Lk = _L(0.5), _L(0.25)  # the sample's Phong colour 0.5 grey; the average's TF colour 0.25 grey
    light = shade([0.5] * 3, dict(lighten=True, darken=False, lighten_strength=0.5, lighten_level=2))
    assert np.allclose(light, _Y(L + 0.5 * (L - Lk)), rtol=1e-9)                              # (4.4)
    lit = shade([0.5] * 3, dict(lighten=True, darken=False, lighten_strength=0.5, lighten_level=2), A=1.5, B=0.1)
    assert np.allclose(lit, _Y(L + 0.5 * (L - _L(0.25 * 1.5 + 0.1))), rtol=1e-9)            # Phong of the average
    dark = shade([0.5] * 3, dict(lighten=False, darken=True, darken_strength=0.7, darken_level=2), A=1.5, B=0.1)
    assert np.allclose(dark, _Y(L + 0.7 * (L - Lk)), rtol=1e-9)                               # (4.5): unshaded
    both = shade([0.5] * 3, dict(lighten=True, darken=True, lighten_strength=0.5, darken_strength=0.7,
                                 lighten_level=2, darken_level=2))
    assert np.allclose(both, 0.5 * (_Y(L + 0.5 * (L - Lk)) + _Y(L + 0.7 * (L - Lk))), rtol=1e-9)  # (4.6)
    # the average's TF opacity is 0: lightening against air * L, darkening not at all
    clear = _item(fab, arr, np.stack([ramp, ramp, ramp, (ramp > 0.3).astype(float)], -1))
    air = shade([0.5] * 3, dict(lighten=True, darken=False, lighten_strength=0.5, air=0.4, lighten_level=2), it=clear)
    assert np.allclose(air, _Y(L + 0.5 * (L - 0.4 * L)), rtol=1e-9)
    assert np.allclose(shade([0.5] * 3, dict(lighten=False, darken=True, darken_level=2), it=clear), 0.5, rtol=0)
    # harmonic colour: v - v_k = 0.75 of the window > 2 * threshold -> (L, -a, -b), then 4.4
    C = fab.addon.colour
    col = np.array([0.6, 0.3, 0.2])
    lab = C.rgb_to_lab(col)
    h = shade(col, dict(lighten=True, darken=False, harmonize=True, harmonize_threshold=0.1, lighten_strength=0.5,
                        lighten_level=2))
    k = (lab[0] + 0.5 * (lab[0] - Lk)) / lab[0]
    assert np.allclose(C.rgb_to_lab(h), k * lab * np.array([1, -1, -1]), atol=1e-9)
    assert np.array_equal(shade(col, dict(lighten=True, darken=False, lighten_strength=0.0, lighten_level=2)), col)


# ----------------------------------------------------------------------------------------------- extreme cases
def _ortho_scene(fab, tmp_out, arr, aff, ramp, window, w=48, h=48, spv=1.0, name="vol", scale=0.05):
    obj = add_volume(fab, np.asarray(arr, np.float32), aff, tmp_out, name=name, scale=scale)
    set_ramp(obj, ramp, window)
    nz, ny, nx = arr.shape
    M = np.array(obj.matrix_world) @ np.asarray(aff, float)
    c = (M @ np.array([(nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 2, 1.0]))[:3]
    ext = np.abs(M[:3, :3] @ np.array([nx, ny, nz], float))
    add_camera(tuple(c + np.array([0.0, 0.0, 2.0 * ext.max()])), tuple(c), ortho_scale=1.2 * max(ext[0], ext[1]),
               clip=(0.01, 10.0 * ext.max()))
    setup_render(w, h, spv=spv, transparent=True)  # alpha = coverage
    return obj


def _ball(n=(24, 32, 32), r=9.0, value=1000.0, soft=2.0):
    z, y, x = np.mgrid[:n[0], :n[1], :n[2]].astype(float)
    c = (np.array(n) - 1) / 2
    d = np.sqrt((x - c[2]) ** 2 + (y - c[1]) ** 2 + (z - c[0]) ** 2)
    return value * np.clip((r - d) / soft + 0.5, 0, 1)


def _render_modes(fab, desc, modes, tmp_out=None):
    out = {}
    for name, kw in modes.items():
        d = with_unsharp(fab, desc, **kw) if kw is not None else desc
        if kw is None:
            for it in d.volumes:
                it.effects = {k: v for k, v in it.effects.items() if k != "unsharp"}
        out[name] = gpu_frame(fab, d)[0]
        if tmp_out is not None:
            save_png(out[name], tmp_out / f"{name}.png")
    return out


def test_black_colours_leave_the_sample_alone(fab, tmp_out):
    """L -> 0: a black TF (no specular) has L = 0 exactly, where eq. 4.4 would divide 0 by 0: the sample is left
    as it is (the picture is plain Phong, black); near-black colours (1e-6) stay finite and match the reference."""
    black = [(0.0, (0, 0, 0, 0)), (0.3, (0, 0, 0, 0.0)), (0.5, (0, 0, 0, 0.6)), (1.0, (0, 0, 0, 1.0))]
    _ortho_scene(fab, tmp_out, _ball(), np.eye(4), black, (0.0, 1000.0))
    bpy.context.scene.fabrica.specular = 0.0
    desc = desc_from_scene(fab)
    imgs = _render_modes(fab, desc, {"phong": None, "both": dict(lighten_strength=5.0, darken_strength=5.0)}, tmp_out)
    assert np.isfinite(imgs["both"]).all()
    assert np.array_equal(imgs["both"], imgs["phong"])
    compare_covered(fab, imgs["both"], desc, min_cover=0.15, mean=1e-6, mx=1e-5, label="black")
    tiny = [(0.0, (0, 0, 0, 0)), (0.3, (1e-6, 2e-6, 1e-6, 0.0)), (0.5, (2e-6, 1e-6, 3e-6, 0.6)),
            (1.0, (3e-6, 3e-6, 1e-6, 1.0))]
    set_ramp(bpy.data.objects["vol"], tiny, (0.0, 1000.0))
    desc = with_unsharp(fab, desc_from_scene(fab), lighten_strength=5.0, darken_strength=5.0)
    rgba, _ = gpu_frame(fab, desc)
    assert np.isfinite(rgba).all()
    compare_covered(fab, rgba, desc, min_cover=0.15, mean=1e-6, mx=1e-5, label="near black")


def _lum(rgb, fab, space="Linear Rec.709"):
    return fab.addon.colour.rgb_to_lab(np.asarray(rgb, np.float64)[..., :3], space)[..., 0]


OPAQUE_WHITE = [(0.0, (1, 1, 1, 0)), (0.3, (1, 1, 1, 0.0)), (0.31, (1, 1, 1, 1.0)), (1.0, (1, 1, 1, 1.0))]


def test_white_is_never_lightened_beyond_white(fab, tmp_out):
    """L = 100: an opaque white TF (each pixel is its first sample), strong lightening: an unsharped L never passes
    100 unless the Phong colour itself does (specular highlights reach L 108 and are never brightened), and the
    darkening still acts."""
    _ortho_scene(fab, tmp_out, _ball(), np.eye(4), OPAQUE_WHITE, (0.0, 1000.0))
    desc = desc_from_scene(fab)
    imgs = _render_modes(fab, desc, {"phong": None, "lighten": dict(lighten=True, darken=False, lighten_strength=4.0,
                                                                     air=0.0)}, tmp_out)
    cov = imgs["phong"][..., 3] > 0.999
    assert cov.mean() > 0.15
    Lp, Lu = _lum(imgs["phong"], fab)[cov], _lum(imgs["lighten"], fab)[cov]
    print(f"Phong L {Lp.min():.1f}..{Lp.max():.1f}, lightened {Lu.min():.1f}..{Lu.max():.1f}")
    assert Lp.max() > 100.5 and (Lu > Lp + 1).any()  # highlights above white exist; lightening happened
    assert (Lu <= np.maximum(Lp, 100.0) + 1e-3).all(), (Lu - np.maximum(Lp, 100.0)).max()
    compare_covered(fab, imgs["lighten"], with_unsharp(fab, desc_from_scene(fab), lighten=True, darken=False,
                                                       lighten_strength=4.0, air=0.0),
                    min_cover=0.15, mean=2e-5, mx=1e-3, label="white")


def test_large_strengths_keep_luminance_in_gamut(fab, tmp_out):
    """Large strengths (50) on a dark saturated red ramp (Phong L 4..30): lightening drives L' to 100, where k = 9 puts
    the colour far outside the gamut; it is brought back at constant L (without the guard, clamping the negative
    component would give L 127: brighter than white); darkening drives L' to 0 (black). No NaN; GPU = reference."""
    red = [(0.0, (0, 0, 0, 0)), (0.3, (0.05, 0.002, 0.001, 0.0)), (0.31, (0.05, 0.002, 0.001, 1.0)),
           (1.0, (0.2, 0.008, 0.004, 1.0))]
    _ortho_scene(fab, tmp_out, _ball(soft=6.0), np.eye(4), red, (0.0, 1000.0))
    bpy.context.scene.fabrica.specular = 0.0
    base = desc_from_scene(fab)
    imgs = _render_modes(fab, base, {"phong": None, "lighten": dict(lighten=True, darken=False,
                                                                     lighten_strength=50.0),
                                     "darken": dict(lighten=False, darken=True, darken_strength=50.0)}, tmp_out)
    cov = imgs["phong"][..., 3] > 0.999
    Lp, Lu, Ld = (_lum(imgs[k], fab)[cov] for k in ("phong", "lighten", "darken"))
    print(f"L Phong {Lp.min():.1f}..{Lp.max():.1f}, lightened ..{Lu.max():.2f}, darkened {Ld.min():.2f}..")
    assert Lu.max() > 99.0 and Lu.max() <= 100.0 + 1e-3
    assert Ld.min() < 0.5 and all(np.isfinite(imgs[k]).all() for k in imgs)
    for k, kw in (("lighten", dict(lighten=True, darken=False, lighten_strength=50.0)),
                  ("darken", dict(lighten=False, darken=True, darken_strength=50.0))):
        compare_covered(fab, imgs[k], with_unsharp(fab, desc_from_scene(fab), **kw), min_cover=0.15, mean=5e-5,
                        mx=2e-3, label=f"strength 50 {k}")


def test_constant_volume_is_plain_phong_exactly(fab, tmp_out):
    """L = L_k everywhere (a constant volume: every level equals the density): the picture is plain Phong bit for
    bit, in every mode (the Phong colour is kept, not taken through Lab and back)."""
    arr = np.full((12, 16, 20), 300.0)
    ramp = [(0.0, (0.8, 0.4, 0.3, 0.3)), (1.0, (0.8, 0.4, 0.3, 0.3))]
    _ortho_scene(fab, tmp_out, arr, np.diag([1.0, 1.0, 1.5, 1.0]), ramp, (0.0, 1000.0))
    desc = desc_from_scene(fab)
    imgs = _render_modes(fab, desc, {"phong": None, **{m: MODES[m] for m in ("lighten", "darken", "both",
                                                                            "harmonized")}}, tmp_out)
    assert imgs["phong"][..., 3].max() > 0.9
    for m in ("lighten", "darken", "both", "harmonized"):
        assert np.array_equal(imgs[m], imgs["phong"]), (m, np.abs(imgs[m] - imgs["phong"]).max())


def test_level_larger_than_an_axis(fab, tmp_out):
    """A 3-slice volume: level 4 has one voxel along z, level 32 one voxel along every axis (the global mean);
    both read correctly (clamp to the single texel) on the GPU and in the reference."""
    U = fab.addon.effects.unsharp
    # (the slices differ so that normals are never exactly in-plane: the core lights a zero gradient fully and a
    # tiny one by its direction, which float32 and float64 decide differently at the disc's symmetric centre)
    arr = _ball(n=(3, 40, 36), r=14.0, soft=6.0) * np.array([0.7, 0.85, 1.0])[:, None, None]
    _ortho_scene(fab, tmp_out, arr, np.eye(4), OPAQUE_WHITE[:1] + [(0.3, (0.9, 0.6, 0.4, 0.0)),
                                                                   (1.0, (0.9, 0.8, 0.7, 1.0))], (0.0, 1000.0))
    item = desc_from_scene(fab).volumes[0]
    assert fab.addon.hierarchy.level_shape(item.array.shape, 4) == (1, 10, 9)
    assert fab.addon.hierarchy.level_shape(item.array.shape, 32) == (1, 2, 2)
    for kl, kd in ((4, 32), (32, 4)):
        desc = with_unsharp(fab, desc_from_scene(fab), lighten_level=kl, darken_level=kd)
        rgba, _ = gpu_frame(fab, desc)
        compare_covered(fab, rgba, desc, min_cover=0.2, mean=2e-5, mx=1e-3, label=f"levels {kl}, {kd}")
        assert U.level_scale(item, 32) == (1 / 64, 1 / 64, 1 / 32)


def test_one_voxel_thick_structures_are_lightened(fab, tmp_out):
    """A 1-voxel plate and rod in air whose TF colour is white but transparent: the level average around them is
    mostly air (opacity 0), so the lightening compares with a darker colour (thesis 4.2.1) and lightens them; the
    transparent white would darken them instead. GPU = reference at 1 and 1.6 samples per voxel."""
    arr = np.zeros((20, 32, 32))
    arr[10, 4:28, 4:28] = 1000.0  # plate, 1 voxel thick
    arr[4:16, 16, 16] = 1000.0    # rod through it, 1 voxel wide
    ramp = [(0.0, (1, 1, 1, 0)), (0.45, (1, 1, 1, 0.0)), (0.5, (0.5, 0.6, 0.7, 0.8)), (1.0, (0.5, 0.6, 0.7, 1.0))]
    for spv in (1.0, 1.6):
        bpy.ops.wm.read_homefile(use_empty=True)
        obj = _ortho_scene(fab, tmp_out, arr, np.eye(4), ramp, (0.0, 1000.0), spv=spv)
        obj.rotation_euler = (0.5, 0.3, 0.0)  # oblique: the rays cross the plate between voxel centres
        bpy.context.view_layer.update()
        desc = desc_from_scene(fab)
        imgs = _render_modes(fab, desc, {"phong": None, "lighten": dict(lighten=True, darken=False)}, tmp_out)
        save_png(imgs["lighten"], tmp_out / f"thin_{spv}.png")
        cov = imgs["phong"][..., 3] > 0.05
        gain = (_lum(imgs["lighten"], fab) - _lum(imgs["phong"], fab))[cov]
        print(f"spv {spv}: L gain on the thin structures mean {gain.mean():.2f}, min {gain.min():.2f}")
        assert gain.mean() > 3.0 and gain.min() > -0.5
        compare_covered(fab, imgs["lighten"], with_unsharp(fab, desc_from_scene(fab), lighten=True, darken=False),
                        min_cover=0.1, mean=2e-5, mx=1e-3, label=f"thin spv {spv}")


def test_anisotropic_spacing(fab, tmp_out):
    """0.6 x 0.6 x 3 mm voxels on a non-cubic grid: levels are block means in index space with their own uv scale
    per axis (a single scale would misplace them along the shorter axes); GPU = reference from an oblique view."""
    U = fab.addon.effects.unsharp
    arr = _ball(n=(14, 40, 48), r=12.0, soft=3.0) + 400.0 * (np.indices((14, 40, 48))[2] > 30)
    ramp = [(0.0, (0, 0, 0, 0)), (0.3, (0.9, 0.5, 0.3, 0.0)), (0.5, (0.9, 0.7, 0.5, 0.5)), (1.0, (1, 1, 1, 1.0))]
    obj = _ortho_scene(fab, tmp_out, arr, np.diag([0.6, 0.6, 3.0, 1.0]), ramp, (0.0, 1400.0), w=56, h=56, spv=1.3)
    obj.rotation_euler = (0.6, -0.4, 0.2)
    bpy.context.view_layer.update()
    item = desc_from_scene(fab).volumes[0]
    sx, sy, sz = U.level_scale(item, 3)
    assert (sx, sy, sz) == (1 / 48, 1 / 42, 1 / 15)
    desc = with_unsharp(fab, desc_from_scene(fab))
    rgba, _ = gpu_frame(fab, desc)
    save_png(rgba, tmp_out / "aniso.png")
    compare_covered(fab, rgba, desc, min_cover=0.2, mean=2e-5, mx=1e-3, label="anisotropic")


# ----------------------------------------------------------------------------------------------- caching, variants
def render_desc(fab):
    """The SceneDesc as F12 sees it (a render depsgraph: the view layer's evaluated copy can miss a changed nested
    effect setting)."""
    snap = fab.addon.render.snapshot
    return in_gpu_context(lambda dg: snap.snapshot(None, dg, views=[snap.camera_view(None, dg)]))


def _set(obj, **kw):
    u = obj.data.fabrica.unsharp
    for k, v in kw.items():
        setattr(u, k, str(v) if k.endswith("_level") else v)
    bpy.context.view_layer.update()


def test_levels_are_cached_per_volume_and_k(fab, tmp_out):
    """Only the levels the settings read are built and uploaded, keyed by (volume, k): a TF edit or a camera move
    rebuilds and uploads none; a level change between frames builds the new one (and the picture follows it:
    GPU = reference each frame); going back reuses the old one."""
    R = fab.addon.render
    obj = torso_scene(fab, tmp_out)
    R.derived.clear()
    _set(obj, enabled=True, lighten_level=3, darken_level=3)
    a, _ = render(str(tmp_out / "k3.png"))
    assert R.derived.stats["level"] == 1 and R.derived.stats["level_ref"] == 0
    vkey = render_desc(fab).volumes[0].key
    keys = [k for k in R.gpu_util.cached_keys() if k[0] == "level" and k[1] == vkey]
    assert len(keys) == 1 and keys[0][2] == 3, keys
    compare_covered(fab, a, render_desc(fab), min_cover=0.3, mean=2e-5, mx=1e-3, label="k 3")
    uploads = R.gpu_util.tex_uploads
    set_ramp(obj, [(p, (c[0], c[1] * 0.6, c[2], min(1.0, c[3] * 1.4))) for p, c in CT_RAMP], (-900.0, 1400.0))
    bpy.context.scene.camera.location.x += 0.4
    b, _ = render()
    assert np.abs(a - b).max() > 0.01
    assert R.derived.stats["level"] == 1  # not rebuilt ...
    assert R.gpu_util.tex_uploads - uploads <= 2  # ... nor uploaded again (only the new LUT and occupancy)
    _set(obj, lighten_level=5)  # frame 2: another lightening level
    c, _ = render()
    assert R.derived.stats["level"] == 2 and np.abs(c - b).max() > 0.005
    compare_covered(fab, c, render_desc(fab), min_cover=0.3, mean=2e-5, mx=1e-3, label="k 5 after k 3")
    _set(obj, lighten_level=3)  # and back: nothing new
    uploads = R.gpu_util.tex_uploads
    d, _ = render()
    assert R.derived.stats["level"] == 2 and R.gpu_util.tex_uploads == uploads
    assert np.array_equal(d, b)


def test_off_builds_and_compiles_nothing(fab, tmp_out):
    """Disabled (or with both effects off): no level is built, the variant has no unsharp code; the same level
    for both effects is one texture and one fetch; darkening alone reads its own level only."""
    R = fab.addon.render
    U = fab.addon.effects.unsharp
    obj = torso_scene(fab, tmp_out)
    R.derived.clear()
    render()
    _set(obj, enabled=True, lighten=False, darken=False)
    render()
    assert R.derived.stats["level"] == 0
    desc = render_desc(fab)
    d = R.gpu_raycast.variant_defines(desc.volumes[0], desc.settings)
    assert "unsharp" not in desc.volumes[0].effects and not any("UNSHARP" in k or "FAB_LAB" in k for k in d)
    assert "unsharp" not in R.gpu_raycast.fragment_source(d)
    _set(obj, lighten=True, darken=True, lighten_level=2, darken_level=2)
    desc = render_desc(fab)
    d = R.gpu_raycast.variant_defines(desc.volumes[0], desc.settings)
    assert "UNSHARP_TWO_LEVELS" not in d and R.gpu_raycast.effect_resources(U.EFFECT, "SAMPLERS", d) == [
        ("FLOAT_3D", "u_unsharp_lv0")]
    render()
    assert R.derived.stats["level"] == 1
    _set(obj, lighten=False, darken_level=6)
    assert U.levels_used(render_desc(fab).volumes[0].effects["unsharp"]) == [6]
    render()
    assert R.derived.stats["level"] == 2
    # only DVR compiles it
    item = render_desc(fab).volumes[0]
    item.mode = "MIP"
    assert "USE_UNSHARP" not in R.gpu_raycast.variant_defines(item, desc.settings)


def test_with_dsat_and_vom(fab, tmp_out):
    """Unsharp masking, DSAT and VOM together (unsharp first in the shade chain: DSAT subtracts its occlusion from
    the enhanced Phong colour): GPU = reference; the chain order is unsharp, dsat."""
    E = fab.addon.effects
    assert E.ALL.index(E.unsharp.EFFECT) < E.ALL.index(E.dsat.EFFECT)
    torso_scene(fab, tmp_out, w=56, h=56, spv=1.3)
    desc = with_unsharp(fab, desc_from_scene(fab))
    vom = dict(E.vom.DEFAULTS, halo_external=True)
    desc.effects = {"vom": vom}
    desc.volumes[0].effects.update({"dsat": dict(E.dsat.DEFAULTS, size=8), "vom": vom})
    rgba, _ = gpu_frame(fab, desc)
    save_png(rgba, tmp_out / "unsharp_dsat_vom.png")
    compare_covered(fab, rgba, desc, min_cover=0.3, mean=3e-5, mx=2e-2, label="unsharp + dsat + vom")
    only = with_unsharp(fab, desc_from_scene(fab))
    assert np.abs(gpu_frame(fab, only)[0] - rgba).max() > 0.02


@pytest.mark.skipif(bpy.app.version < (5, 0, 0), reason="working colour spaces arrived in Blender 5.0")
@pytest.mark.parametrize("space", ["Linear Rec.2020", "ACEScg"])
def test_working_colour_space(fab, tmp_out, space):
    """CIELab follows the file's working space (bpy.data.colorspace.working_space): the snapshot carries it, the
    variant is compiled for it, GPU = reference (which converts in that space), and the picture differs from
    the one computed with Rec.709's matrices."""
    R = fab.addon.render
    torso_scene(fab, tmp_out)
    r = bpy.ops.wm.set_working_color_space(working_space=space, convert_colors=False)
    assert r == {"FINISHED"}
    desc = with_unsharp(fab, desc_from_scene(fab))
    assert desc.settings.working_space == space
    d = R.gpu_raycast.variant_defines(desc.volumes[0], desc.settings)
    assert d["FAB_LAB_RGB_TO_XYZN"] == fab.addon.colour.glsl_defines(space)["FAB_LAB_RGB_TO_XYZN"]
    rgba, _ = gpu_frame(fab, desc)
    compare_covered(fab, rgba, desc, min_cover=0.3, mean=2e-5, mx=1e-3, label=space)
    desc.settings.working_space = "Linear Rec.709"
    d709 = R.gpu_raycast.variant_defines(desc.volumes[0], desc.settings)
    assert R.gpu_raycast.variant_key(d709) != R.gpu_raycast.variant_key(d)
    other, _ = gpu_frame(fab, desc)
    assert np.abs(other - rgba).max() > 1e-3


def test_mni_t1(fab, tmp_out, tmp_path):
    """The real MRI: the MNI ICBM152 T1 template (197 x 233 x 189, 1 mm) imported like a user would, the MRI T1
    preset over its 0..255 range, lightening 3 + darkening 2: GPU = reference, and the sulci get darker."""
    import mni
    obj, _ = fab.addon.importer.import_volume(bpy.context, mni.mni_paths()["t1"], modality="MR",
                                              preset="MRI_T1_HEAD", name="mni", directory=str(tmp_path))
    bpy.context.view_layer.update()
    fs = obj.data.fabrica
    fs.window_center, fs.window_width = 127.5, 255.0
    rb = fab.addon.readback
    M = np.array(obj.matrix_world) @ np.array(rb.read_cached(rb.vdb_path(obj.data)).grid_affine)
    c = M @ np.array([*(np.array([197, 233, 189]) / 2 - 0.5), 1.0])
    add_camera(tuple(c[:3] + np.array([0.0, 0.0, 4.0])), tuple(c[:3]), ortho_scale=1.5, clip=(1.0, 8.0))
    setup_render(56, 56, spv=1.0)
    base = desc_from_scene(fab)
    imgs = _render_modes(fab, base, {"phong": None, "both": dict()}, tmp_out)
    save_png(imgs["both"], tmp_out / "mni_both.png")
    compare_covered(fab, imgs["both"], with_unsharp(fab, desc_from_scene(fab)), min_cover=0.3, mean=2e-5, mx=1e-3,
                    label="MNI T1")
    # more local contrast: the high-pass of L (L minus its 3x3 mean) on the pixels inside the brain
    cov = _lum(imgs["phong"], fab) > 5.0
    inner = np.ones_like(cov)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            inner &= np.roll(np.roll(cov, dy, 0), dx, 1)

    def highpass(rgba):
        L = _lum(rgba, fab)
        box = sum(np.roll(np.roll(L, dy, 0), dx, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 9.0
        return (L - box)[inner]
    hp, hb = np.std(highpass(imgs["phong"])), np.std(highpass(imgs["both"]))
    print(f"MNI local contrast (std of the L high-pass): Phong {hp:.2f}, unsharp {hb:.2f}")
    assert inner.mean() > 0.3 and hb > 1.2 * hp


def test_exact_box_mean_is_close_to_the_levels(fab, tmp_out):
    """The exact sliding box mean (64 table fetches per level) and the block-aligned level read give nearly the
    same picture (the level's error is a fraction of the effect); the exact path builds no level."""
    R = fab.addon.render
    torso_scene(fab, tmp_out, w=96, h=96)
    R.derived.clear()
    base = desc_from_scene(fab)
    imgs = _render_modes(fab, base, {"phong": None, "level": dict(), "exact": dict(exact=True)}, tmp_out)
    assert R.derived.stats["level"] == 1 + 1  # the level run's two levels ...
    d = np.abs(imgs["level"] - imgs["exact"])[..., :3]
    effect = np.abs(imgs["level"] - imgs["phong"])[..., :3]
    print(f"level vs exact: mean {d.mean() * 255:.2f}/255, p99 {np.percentile(d, 99) * 255:.1f}/255; "
          f"the effect: mean {effect.mean() * 255:.2f}/255")
    assert d.mean() < 0.5 * effect.mean()  # measured 0.34 (torso 40, level 3 + 2, 96^2)


@pytest.mark.parametrize("ks,cap", [((2, 3), None), ((3, 2, 5), None), ((2, 3), 1)])
def test_levels_built_together_equal_each_alone(fab, ks, cap):
    """derived.hierarchy_levels builds the missing levels in one pass (slabs of lcm(ks) slices, each quantised
    once, on worker threads): bit-equal to each level built alone, partial blocks on every axis; with slabs over
    the size cap it builds them one by one; a level already built is reused, not rebuilt."""
    R = fab.addon.render
    rng = np.random.default_rng(len(ks))
    a = (rng.normal(size=(17, 7, 11)) * 300.0 + 40.0).astype(np.float32)
    item = R.desc.VolumeItem(key=("joint", ks), array=a, index_to_world=np.eye(4), lut=np.zeros((2, 4)),
                             window=(0.0, 1.0))
    R.derived.clear()
    alone = {k: R.derived.hierarchy_level(item, k).copy() for k in ks}
    R.derived.clear()
    old, old_par = R.derived.LEVEL_SLAB_VOXELS, R.derived.PARALLEL_MIN_VOXELS
    try:
        if cap is not None:
            R.derived.LEVEL_SLAB_VOXELS = cap
        R.derived.PARALLEL_MIN_VOXELS = 0  # the slabs on worker threads, as for a large scan
        got = R.derived.hierarchy_levels(item, ks)
    finally:
        R.derived.LEVEL_SLAB_VOXELS, R.derived.PARALLEL_MIN_VOXELS = old, old_par
    assert sorted(got) == sorted(ks) and R.derived.stats["level"] == len(ks)
    for k in ks:
        assert np.array_equal(got[k], alone[k]), k
    R.derived.hierarchy_levels(item, ks)
    assert R.derived.stats["level"] == len(ks)


@pytest.mark.parametrize("k", [2, 3, 5])
def test_levels_from_slabs_equal_the_whole_volume_level(fab, k):
    """derived.hierarchy_level quantises k slices at a time (no unorm16 copy of the volume): bit-equal to the level
    of the whole quantised volume, with partial blocks on every axis (shape not a multiple of k), and equal to it
    when the reference's unorm16 copy is already cached."""
    R = fab.addon.render
    H = fab.addon.hierarchy
    rng = np.random.default_rng(k)
    a = (rng.normal(size=(13, 7, 11)) * 300.0 + 40.0).astype(np.float32)
    a[0, 0, 0], a[-1, -1, -1] = -1000.0, 3000.0
    item = R.desc.VolumeItem(key=("slabs", k), array=a, index_to_world=np.eye(4), lut=np.zeros((2, 4)),
                             window=(0.0, 1.0))
    R.derived.clear()
    got = R.derived.hierarchy_level(item, k)
    whole = H.level(R.desc.quantize_unorm16(a, -1000.0, 3000.0), k) / np.float32(65535.0)
    assert got.shape == H.level_shape(a.shape, k) and got.dtype == np.float16
    assert np.array_equal(got, whole.astype(np.float16))
    R.derived.clear()
    R.derived.density_unorm16(item)
    assert np.array_equal(R.derived.hierarchy_level(item, k), got)
