"""VOM screen-space ambient occlusion and halos (thesis 5.2): GPU vs numpy reference, variants, SAT exactness."""
import bpy
import numpy as np
import pytest

from helpers import (add_camera, add_volume, compare_covered, desc_from_scene, in_gpu_context, render, set_ramp,
                     setup_render)
from oracles import sat as sat_oracle

# CT-like ramp over [-1000, 1500] HU: soft tissue transparent, contrast/bone opaque (as test_dsat)
RAMP = [(0.0, (0, 0, 0, 0)), (0.44, (0.9, 0.3, 0.25, 0.0)), (0.5, (0.9, 0.35, 0.3, 0.4)),
        (0.56, (1.0, 0.9, 0.8, 0.7)), (0.7, (1.0, 0.95, 0.85, 1.0)), (1.0, (1, 1, 1, 1.0))]
WINDOW = (-1000.0, 1500.0)
SPHERE_RAMP = [(0.0, (0, 0, 0, 0)), (0.3, (0.9, 0.8, 0.7, 0.0)), (0.5, (0.95, 0.85, 0.75, 1.0)),
               (1.0, (1, 1, 1, 1.0))]


def set_vom(**kw):
    v = bpy.context.scene.fabrica.vom
    v.enabled = True
    for k, val in kw.items():
        setattr(v, k, val)
    return v


def torso_scene(fab, tmp_out, n=40, w=64, h=64, transparent=False):
    from samples import phantoms
    hu, labels, aff, meta = phantoms.torso(n)
    obj = add_volume(fab, hu.astype(np.float32), aff, tmp_out, name="torso", scale=0.01, modality="CT")
    set_ramp(obj, RAMP, WINDOW)
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(hu.shape[::-1]) / 2 - 0.5), 1.0])
    add_camera(tuple(c[:3] + np.array([2.4, -6.0, 2.0])), tuple(c[:3]))
    setup_render(w, h, spv=1.0, transparent=transparent)
    return obj


def spheres_volume(n=48):
    """Three overlapping spheres at different depths along -y (the camera looks along +y)."""
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float64)
    a = np.zeros((n, n, n))
    for (cx, cy, cz, r) in ((0.5, 0.3, 0.5, 0.2), (0.3, 0.65, 0.35, 0.22), (0.7, 0.7, 0.62, 0.18)):
        d = np.sqrt((x - cx * n) ** 2 + (y - cy * n) ** 2 + (z - cz * n) ** 2)
        a = np.maximum(a, np.clip((r * n - d) / 2.0 + 0.5, 0, 1))
    return a.astype(np.float32)


def spheres_scene(fab, tmp_out, w=64, h=64, transparent=False):
    a = spheres_volume()
    aff = np.eye(4)
    aff[:3, 3] = -(np.array(a.shape[::-1]) - 1) / 2
    obj = add_volume(fab, a, aff, tmp_out, name="spheres", scale=0.02)
    set_ramp(obj, SPHERE_RAMP, (0.0, 1.0))
    add_camera((0.0, -1.7, 0.0), (0.0, 0.0, 0.0), lens=50.0)
    setup_render(w, h, spv=1.0, transparent=transparent)
    return obj


def compare(fab, rgba, mean=2e-5, mx=2e-2, label=""):
    """GPU vs reference on the covered pixels (halos count as covered). Measured: mean <= 2e-6, max <= 1e-3 (a
    depth on a 16-bit rounding boundary quantises one level apart: float32 maps on the GPU, float64 in numpy)."""
    ref, e, cov = compare_covered(fab, rgba, min_cover=0.12, mean=mean, mx=mx, label=label)
    return ref, e


CONFIGS = {
    "ao": dict(ao=True, factor_vic=2.0),
    "halo": dict(ao=False, halo_external=True, factor_halo=2.0),
    # internal halos need covered vicinities: the thin torso bones reach 0.95 rarely, so a lower threshold
    "internal": dict(ao=False, halo_internal=True, factor_halo=3.0, halo_threshold=0.02, size=(5, 5),
                     opacity=0.5),
    "all": dict(ao=True, halo_external=True, halo_internal=True, size=(15, 25)),
}


@pytest.mark.parametrize("scene", ["torso", "spheres"])
@pytest.mark.parametrize("cfg", list(CONFIGS))
def test_vom_matches_reference(fab, tmp_out, scene, cfg):
    (torso_scene if scene == "torso" else spheres_scene)(fab, tmp_out)
    set_vom(enabled=False)
    off, _ = render(str(tmp_out / f"vom_{scene}_off.png"))
    set_vom(**CONFIGS[cfg])
    on, _ = render(str(tmp_out / f"vom_{scene}_{cfg}.png"))
    assert on[..., 3].max() > 0.5, "nothing visible"
    compare(fab, on, label=f"{scene}/{cfg}")
    diff = np.abs(on - off)[..., :3].max(-1)
    assert diff.max() > 0.05, diff.max()  # the effect is really there
    if cfg == "ao":  # AO only darkens, only covered pixels
        assert (on[..., :3] <= off[..., :3] + 1e-5).all()
    if cfg == "halo":  # halos only over the background, towards the halo colour (blue > red)
        changed = diff > 1e-3
        assert changed.sum() > 30
        assert (on[..., 2] - off[..., 2])[changed].min() > -1e-5


def _dilate(mask, r):
    out = mask.copy()
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            out |= np.roll(np.roll(mask, dy, 0), dx, 1)
    return out


def _maps(fab, desc=None):
    """The reference's VOM maps of the scene (its own pass 1, normalisation and quantisation)."""
    fr = fab.addon.render.reference.render_frame(desc or desc_from_scene(fab))
    return fab.addon.effects.vom.vom_maps(fr)


def test_halo_around_silhouette_and_ao_in_creases(fab, tmp_out):
    """Where the effects land: the external halo rings the silhouette over background pixels and fades with
    distance; AO darkens covered pixels whose vicinity is nearer (creases), not flat open surfaces."""
    spheres_scene(fab, tmp_out, w=128, h=128)
    set_vom(enabled=False)
    off, _ = render(str(tmp_out / "vom_spheres_128_off.png"))
    set_vom(ao=False, halo_external=True, factor_halo=2.0)
    halo, _ = render(str(tmp_out / "vom_spheres_128_halo.png"))
    set_vom(ao=True, halo_external=False, factor_vic=4.0)
    ao, _ = render(str(tmp_out / "vom_spheres_128_ao.png"))
    m = _maps(fab)
    cov = m["cov"].astype(bool)
    assert 0.1 < cov.mean() < 0.8
    dh = np.abs(halo - off)[..., :3].max(-1)
    ring = _dilate(cov, 3) & ~cov
    far = ~_dilate(cov, 12)
    assert dh[ring].mean() > 0.15, dh[ring].mean()
    assert dh[far].max() < 1e-4 and dh[cov].max() < 1e-4
    assert dh[_dilate(cov, 8) & ~_dilate(cov, 6)].mean() < dh[ring].mean()  # decays outwards
    da = (off - ao)[..., :3].max(-1)
    assert da[~cov].max() < 1e-5
    # creases: covered pixels with a nearer structure within the vicinity (mean depth above their own)
    F = fab.addon.effects.vom
    sd, sc, n = F.box_sums(F.tables(m["dq"], m["cov"]), 10, 10)
    avg = sd / np.maximum(sc, 1) / F.LEVELS
    crease = cov & (avg - m["d"] > 0.08)
    open_ = cov & (avg - m["d"] < 0.005)
    assert crease.sum() > 20 and open_.sum() > 20
    assert da[crease].mean() > 0.1 and da[crease].mean() > 5 * da[open_].mean(), (da[crease].mean(),
                                                                                   da[open_].mean())


def test_film_transparent_halo_adds_alpha(fab, tmp_out):
    spheres_scene(fab, tmp_out, transparent=True)
    set_vom(ao=True, halo_external=True)
    on, _ = render(str(tmp_out / "vom_transparent.png"))
    compare(fab, on, label="transparent")
    m = _maps(fab)
    ring = _dilate(m["cov"].astype(bool), 3) & ~m["cov"].astype(bool)
    assert on[..., 3][ring].mean() > 0.2  # halo pixels over the (transparent) background gain alpha
    assert on[..., 3][~_dilate(m["cov"].astype(bool), 12)].max() < 1e-4
    # premultiplied: over the black world colour it equals the opaque-film render
    bpy.context.scene.render.film_transparent = False
    opaque, _ = render()
    assert np.abs(opaque[..., :3] - on[..., :3]).max() < 1e-4


def test_disabled_vom_compiles_and_costs_nothing(fab, tmp_out):
    R = fab.addon.render
    torso_scene(fab, tmp_out)
    set_vom(enabled=False)
    render()
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    assert "vom" not in item.effects and "vom" not in desc.effects
    assert fab.addon.effects.post_passes(desc) == []
    d = R.gpu_raycast.variant_defines(item, desc.settings)
    assert not any("VOM" in k for k in d)
    src = R.gpu_raycast.fragment_source(d)
    assert "vom_composited" not in src and "out_vom" not in src and "u_vom" not in src
    assert R.gpu_raycast.outputs(d) == []  # no third fragment output / colour target
    assert R.gpu_raycast.variant_key(d) in R.shaders._cache
    ex = {}
    _call_in_gpu_context(lambda: R.gpu_raycast.render_item(item, desc.views[0], desc.settings, extras=ex))
    assert ex == {}
    # enabled: the variant has USE_VOM and the extra output
    set_vom(ao=True)
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    d = R.gpu_raycast.variant_defines(item, desc.settings)
    assert d.get("USE_VOM") == "1" and "vom_composited" in R.gpu_raycast.fragment_source(d)
    assert [o[1] for o in R.gpu_raycast.outputs(d)] == ["out_vom"]
    item.mode = "MIP"  # DVR only
    assert "USE_VOM" not in R.gpu_raycast.variant_defines(item, desc.settings)


def _call_in_gpu_context(fn):
    return in_gpu_context(lambda depsgraph: fn())


def _synthetic(fab, d, cov, W, H):
    """One VOM volume (a 10^3 box) and a camera, with pass-1 outputs (eye distance, coverage) whose normalised
    depth is ``d`` where ``cov``: (desc, view, out_vom array)."""
    R = fab.addon.render
    F = fab.addon.effects.vom
    item = R.desc.VolumeItem(key=("vom-synthetic",), array=np.zeros((10, 10, 10), np.float32),
                             index_to_world=np.diag([0.1, 0.1, 0.1, 1.0]), lut=np.ones((2, 4)), window=(0, 1),
                             effects={"vom": dict(F.DEFAULTS)})
    view = R.desc.View("", R.desc.look_at((0.45, -5.0, 0.45), (0.45, 0.45, 0.45)),
                       R.desc.perspective(0.5, W / H, 0.1, 100.0), W, H)
    near, far = F.depth_range([item], view)
    rn, rf = F.reference_depth_range([item], view)
    assert abs(near - rn) < 1e-9 and abs(far - rf) < 1e-9  # the two paths' depth ranges agree
    z = np.where(cov, far - d * (far - near), F.BACKGROUND_DEPTH)
    desc = R.desc.SceneDesc(views=[view], volumes=[item], settings=R.desc.RenderSettings())
    return desc, view, np.stack([z, cov.astype(np.float64)], -1).astype(np.float32)


def _brute_force_vom(base, dq, cov, plain):
    """The VOM pass by explicit boxes (no summed-area table): AO, then external / internal halos (eq. 5.3-5.10)."""
    F = None  # noqa: F841  (no Fabrica code below)
    H, W = dq.shape
    sx, sy = plain["size"][0] // 2, plain["size"][1] // 2
    C = base.astype(np.float64).copy()
    L = 65535.0
    for y in range(H):
        for x in range(W):
            ys, xs = slice(max(0, y - sy), min(H, y + sy + 1)), slice(max(0, x - sx), min(W, x + sx + 1))
            box_d, box_c = dq[ys, xs].astype(np.float64), cov[ys, xs]
            d = dq[y, x] / L
            if plain["ao"] and cov[y, x]:
                avg = box_d.sum() / (L * box_c.sum())
                t = np.clip((avg - d) * plain["factor_vic"] / 0.99, 0, 1)
                dark = t * t * (3 - 2 * t)
                C[y, x] = (1 - dark) * C[y, x] + dark * np.array([*plain["color_vic"], 1.0])
            avg_all = box_d.sum() / (L * box_d.size)
            w = 0.0
            if plain["halo_external"] and not cov[y, x]:
                w = avg_all * plain["factor_halo"]
            if plain["halo_internal"] and cov[y, x] and avg_all - d > plain["halo_threshold"] + 1e-12:
                w = (avg_all - d) * plain["factor_halo"]
            w = min(max(w, 0.0), 1.0)
            C[y, x] = (1 - w) * C[y, x] + w * np.array([*plain["color_halo"], 1.0])
    return C


@pytest.mark.parametrize("cfg", ["ao", "halo", "internal"])
def test_vom_on_a_synthetic_depth_map_equals_brute_force(fab, cfg):
    """A known depth map (a near block, a far plateau, a slope, background rows) goes through the GPU pipeline
    (maps compute pass, compute scans, shade pass) and the reference (numpy maps, tables, apply_numpy): both equal
    the pass computed box by box without any summed-area table."""
    R = fab.addon.render
    F = fab.addon.effects.vom
    W, H = 48, 32
    Y, X = np.mgrid[0:H, 0:W]
    cov = Y < 24
    d = np.where(X < 20, 0.9, 0.25) + np.where((X > 30) & (Y > 10), 0.01 * (X - 30), 0.0)
    desc, view, out = _synthetic(fab, d, cov, W, H)
    plain = dict(F.DEFAULTS, size=(11, 9), ao=cfg == "ao", halo_external=cfg == "halo",
                 halo_internal=cfg == "internal", factor_vic=3.0, factor_halo=2.0, halo_threshold=0.02,
                 color_vic=(0.1, 0.0, 0.05))
    base = np.zeros((H, W, 4), np.float32)
    base[cov] = (0.4, 0.5, 0.6, 1.0)
    from types import SimpleNamespace as NS

    def run(dg):
        GU = R.gpu_util
        lay = NS(outputs={"out_vom": GU.texture_2d(out, "RG32F")})
        fr = NS(desc=desc, view=view, size=(W, H), layers=[lay], color=GU.texture_2d(base, "RGBA32F"), extra={})
        F.post_gpu(fr, plain)
        return GU.read(fr.color), F.read_vom_texture_gpu(fr.extra["vom_table"], H, W)
    gpu_img, table = in_gpu_context(run)
    rfr = NS(desc=desc, view=view, size=(W, H), layers=[NS(outputs={"out_vom": out})], color=base.astype(np.float64))
    m = F.vom_maps(rfr)
    dq_gpu = np.diff(np.diff(table[1].astype(np.int64), axis=0), axis=1)  # the table's per-pixel values
    assert np.array_equal(np.diff(np.diff(table[2].astype(np.int64), axis=0), axis=1), cov.astype(np.int64))
    assert np.abs(dq_gpu - m["dq"].astype(np.int64)).max() <= 1  # float32 vs float64 normalisation
    want_dq = np.where(cov, np.floor(d * 65535 + 0.5), 0)
    assert np.abs(m["dq"] - want_dq).max() <= 1  # the depth went through float32 (z) and back
    F.post_reference(rfr, plain)
    want = _brute_force_vom(base, m["dq"], m["cov"].astype(bool), plain)
    assert np.abs(want - base).max() > 0.05  # the effect is there
    assert np.abs(rfr.color - want).max() < 1e-9
    assert np.abs(gpu_img - want).max() < 2e-4, np.abs(gpu_img - want).max()


@pytest.mark.parametrize("shape", [(64, 64), (512, 512)])
def test_box_means_exact_vs_bruteforce(fab, shape):
    """VOM box sums (depth 16 bit, coverage) equal brute force at the image size, clamped borders included."""
    F = fab.addon.effects.vom
    H, W = shape
    rng = np.random.default_rng(1)
    cov = (rng.random(shape) < 0.7).astype(np.uint32)
    dq = (rng.integers(0, 65536, shape) * cov).astype(np.uint32)
    dq[: H // 4] = 65535 * cov[: H // 4]  # worst case: nearest everywhere in a band
    S = F.tables(dq, cov)
    for sx, sy in ((10, 10), (12, 7), (127, 127)):
        sd, sc, n = F.box_sums(S, sx, sy)
        pts = np.stack([rng.integers(0, H, 300), rng.integers(0, W, 300)], -1)
        pts = np.concatenate([pts, [[0, 0], [H - 1, W - 1], [0, W - 1], [H - 1, 0]]])
        lo, hi = pts - [sy, sx], pts + [sy + 1, sx + 1]
        bd, bn = sat_oracle.box_sum_bruteforce(dq, lo, hi)
        bc, _ = sat_oracle.box_sum_bruteforce(cov, lo, hi)
        y, x = pts[:, 0], pts[:, 1]
        assert np.array_equal(sd[y, x], bd) and np.array_equal(sc[y, x], bc) and np.array_equal(n[y, x], bn)
        # the means built from them
        assert np.allclose(sd[y, x] / np.maximum(sc[y, x], 1), bd / np.maximum(bc, 1), rtol=0, atol=1e-9)


def test_vicinity_beyond_image_is_clamped(fab, tmp_out):
    """A vicinity larger than the image covers the whole image: every pixel's box is the image itself (count
    H*W, mean = image mean); the GPU follows the same rule. Beyond the 16-bit bound the render is refused."""
    F = fab.addon.effects.vom
    rng = np.random.default_rng(2)
    dq = rng.integers(0, 65536, (40, 50)).astype(np.uint32)
    cov = np.ones_like(dq)
    sd, sc, n = F.box_sums(F.tables(dq, cov), 127, 127)
    assert (n == 2000).all() and (sd == int(dq.sum(dtype=np.int64))).all()
    sd, sc, n = F.box_sums(F.tables(dq, cov), 3, 3)
    assert n[0, 0] == 16 and n[20, 20] == 49 and n[-1, -1] == 16  # corners: only the inside part counts
    spheres_scene(fab, tmp_out)
    set_vom(ao=True, halo_external=True, size=(255, 255))
    on, _ = render(str(tmp_out / "vom_huge_vicinity.png"))
    compare(fab, on, label="255x255 vicinity")
    F.check_vicinity({"size": (255, 255)}, 4096, 4096)  # 65025 px: exact
    with pytest.raises(fab.addon.errors.FabricaError):
        F.check_vicinity({"size": (255, 259)}, 4096, 4096)  # 255 x 259 = 66045 > 65537
