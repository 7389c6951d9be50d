"""VOM screen-space ambient occlusion and halos (thesis 5.2): GPU vs numpy reference, variants, SAT exactness."""
import time

import bpy
import numpy as np
import pytest

from helpers import add_camera, add_volume, desc_from_scene, in_gpu_context, render, set_ramp, setup_render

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


def compare(fab, rgba, mean=1 / 255, mx=4 / 255, label=""):
    ref, _ = fab.addon.render.reference.render(desc_from_scene(fab))
    err = np.abs(rgba - ref)
    assert np.isfinite(rgba).all()
    print(f"VOM {label} vs reference: mean {err.mean() * 255:.4f}/255, max {err.max() * 255:.3f}/255")
    assert err.mean() <= mean and err.max() <= mx, (err.mean() * 255, err.max() * 255)
    return ref, err


CONFIGS = {
    "ao": dict(ao=True, factor_vic=2.0),
    "halo": dict(ao=False, halo_external=True, factor_halo=2.0),
    # internal halos need covered vicinities: the thin torso bones reach 0.95 rarely, so a lower threshold
    "internal": dict(ao=False, halo_internal=True, factor_halo=3.0, halo_threshold=0.02, size=(5, 5),
                     opacity=0.5),
    "all_gpu": dict(ao=True, halo_external=True, halo_internal=True, sat_build="GPU", size=(15, 25)),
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


def _maps(fab):
    desc = desc_from_scene(fab)
    ex = [{} for _ in desc.volumes]
    for it, e in zip(desc.volumes, ex):
        fab.addon.render.reference.render_item(it, desc.views[0], desc.settings, extras=e)
    return fab.addon.effects.vom.vom_maps(desc, desc.views[0], ex)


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
    fab.addon.effects.vom.last_timing.clear()
    render()
    assert fab.addon.effects.vom.last_timing == {}  # no post pass ran
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    assert "vom" not in item.effects and "vom" not in desc.effects
    assert fab.addon.effects.post_passes(desc) == []
    d = R.gpu_raycast.variant_defines(item, desc.settings)
    assert not any("VOM" in k for k in d)
    src = R.gpu_raycast.fragment_source(d)
    assert "vom_composited" not in src and "out_vom" not in src and "u_vom" not in src
    assert R.gpu_raycast._effect_outputs(d) == []  # no third fragment output / colour target
    assert tuple(sorted(d.items())) in R.shaders._cache
    ex = {}
    _call_in_gpu_context(lambda: R.gpu_raycast.render_item(item, desc.views[0], desc.settings, extras=ex))
    assert ex == {}
    # enabled: the variant has USE_VOM and the extra output
    set_vom(ao=True)
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    d = R.gpu_raycast.variant_defines(item, desc.settings)
    assert d.get("USE_VOM") == "1" and "vom_composited" in R.gpu_raycast.fragment_source(d)
    assert [o[1] for o in R.gpu_raycast._effect_outputs(d)] == ["out_vom"]
    item.mode = "MIP"  # DVR only
    assert "USE_VOM" not in R.gpu_raycast.variant_defines(item, desc.settings)


def _call_in_gpu_context(fn):
    return in_gpu_context(lambda depsgraph: fn())


def test_gpu_vom_build_equals_numpy(fab):
    """The compute-shader VOM build and the numpy build + upload give the same table, bit for bit."""
    F = fab.addon.effects.vom
    rng = np.random.default_rng(5)
    H, W = 61, 97
    dq = rng.integers(0, 65536, (H, W)).astype(np.uint32)
    cov = (rng.random((H, W)) < 0.6).astype(np.uint32)
    dq *= cov
    ref = F.tables(dq, cov)

    def run():
        a = F.read_vom_texture_gpu(F.vom_texture_gpu(dq, cov, "GPU"), H, W)
        b = F.read_vom_texture_gpu(F.vom_texture_gpu(dq, cov, "NUMPY"), H, W)
        return a, b
    a, b = _call_in_gpu_context(run)
    assert np.array_equal(a, ref) and np.array_equal(b, ref)


@pytest.mark.parametrize("shape", [(64, 64), (512, 512)])
def test_box_means_exact_vs_bruteforce(fab, shape):
    """VOM box sums (depth 16 bit, coverage) equal brute force at the image size, clamped borders included."""
    F = fab.addon.effects.vom
    S_ = fab.addon.effects.sat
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
        bd, bn = S_.box_sum_bruteforce(dq, lo, hi)
        bc, _ = S_.box_sum_bruteforce(cov, lo, hi)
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


def test_vom_cost(fab, tmp_out):
    """Frame time (frame.render_view: ray march + read-back + compositing + post passes, inside a GPU context) at
    512^2 on a 128^3 torso without VOM / with VOM (AO + both halos) built in numpy / on the GPU. Median of 5,
    rounds interleaved, one run (printed)."""
    import statistics
    R = fab.addon.render
    F = fab.addon.effects.vom
    torso_scene(fab, tmp_out, n=128, w=512, h=512)
    descs = {}
    set_vom(enabled=False)
    descs["off"] = desc_from_scene(fab)
    for mode in ("NUMPY", "GPU"):
        set_vom(ao=True, halo_external=True, halo_internal=True, sat_build=mode)
        descs[mode] = desc_from_scene(fab)

    def run():
        ts = {k: [] for k in descs}
        parts = {k: [] for k in descs}
        for k, d in descs.items():  # warm up: compile, upload
            R.frame.render_view(d, d.views[0])
        for _ in range(5):
            for k, d in descs.items():
                F.last_timing.clear()
                t = time.perf_counter()
                R.frame.render_view(d, d.views[0])
                ts[k].append(time.perf_counter() - t)
                parts[k].append(dict(F.last_timing))
        return ts, parts
    ts, parts = _call_in_gpu_context(run)
    off = statistics.median(ts["off"])
    for mode in ("NUMPY", "GPU"):
        t = statistics.median(ts[mode])
        med = {k: statistics.median(p[k] for p in parts[mode]) for k in ("maps", "table", "shade", "total")}
        print(f"VOM 512^2 torso(128) [{mode}]: frame {t * 1e3:.0f} ms vs {off * 1e3:.0f} ms without "
              f"(+{(t / off - 1) * 100:.0f} %); post pass {med['total'] * 1e3:.1f} ms = maps {med['maps'] * 1e3:.1f}"
              f" + table {med['table'] * 1e3:.1f} + shade {med['shade'] * 1e3:.1f}")
    assert statistics.median(ts["NUMPY"]) < 2.0 * off + 0.2
