"""DSAT volumetric ambient occlusion (thesis 5.3): GPU vs numpy reference, caching, variants, box sums."""
import contextlib

import numpy as np
import pytest
import bpy

from helpers import (add_camera, add_volume, compare_covered, desc_from_scene, in_gpu_context, render, set_ramp,
                     setup_render, torso_volume)
from oracles import sat as sat_oracle

# CT-like ramp over [-1000, 1500] HU: soft tissue faint, bone opaque
RAMP = [(0.0, (0, 0, 0, 0)), (0.44, (0.9, 0.3, 0.25, 0.0)), (0.5, (0.9, 0.35, 0.3, 0.4)),
        (0.56, (1.0, 0.9, 0.8, 0.7)), (0.7, (1.0, 0.95, 0.85, 1.0)), (1.0, (1, 1, 1, 1.0))]
WINDOW = (-1000.0, 1500.0)


def torso_scene(fab, tmp_out, n=40, size=16, vicinity="OCTANTS", all_samples=False, enabled=True, w=64, h=64,
                evaluation="VOLUME", spv=1.0):
    obj, _hu, _aff = torso_volume(fab, tmp_out, RAMP, WINDOW, n=n)
    d = obj.data.fabrica.dsat
    d.enabled = enabled
    d.size = size
    d.vicinity = vicinity
    d.all_samples = all_samples
    d.evaluation = evaluation
    d.color = (0.7, 0.7, 0.7)
    setup_render(w, h, spv=spv)
    return obj


def compare(fab, rgba, mean=1.5e-5, mx=5e-4, min_cover=0.3, label=""):
    """GPU vs reference on the covered pixels. Measured, per sample and occlusion volume alike: mean <= 1.1e-6,
    max <= 3e-5 (the GPU pass rounds occ to half precision to nearest, as the reference does)."""
    ref, e, cov = compare_covered(fab, rgba, min_cover=min_cover, mean=mean, mx=mx, label=label)
    return ref, e


@pytest.mark.parametrize("vicinity,all_samples,size,evaluation,spv", [
    ("OCTANTS", False, 8, "VOLUME", 1.0), ("OCTANTS", False, 8, "PER_SAMPLE", 1.0), ("OCTANTS", True, 6, "VOLUME", 1.6),
    ("OCTANTS", True, 6, "PER_SAMPLE", 1.6), ("BOX", False, 4, "VOLUME", 1.3), ("BOX", False, 4, "PER_SAMPLE", 1.3),
    ("OCTANTS", False, 40, "PER_SAMPLE", 1.0), ("OCTANTS", False, 8, "VOLUME", 1.6),
    ("OCTANTS", False, 8, "VOLUME:2", 1.3), ("OCTANTS", False, 8, "VOLUME:4", 1.0), ("OCTANTS", False, 8, "VOLUME:otf", 1.3)])
def test_dsat_matches_reference(fab, tmp_out, vicinity, all_samples, size, evaluation, spv):
    evaluation, _, grid = evaluation.partition(":")
    obj = torso_scene(fab, tmp_out, size=size, vicinity=vicinity, all_samples=all_samples, evaluation=evaluation,
                      spv=spv)
    if grid == "otf":  # gradients on the fly: the step-1 occlusion volume in its own texture
        bpy.context.scene.fabrica.gradients = "ON_THE_FLY"
    elif grid:  # a coarse occlusion grid (every 2nd / 4th voxel), in its own texture
        obj.data.fabrica.dsat.grid = grid
        assert fab.addon.effects.dsat.grid_step(desc_from_scene(fab).volumes[0],
                                                desc_from_scene(fab).volumes[0].effects["dsat"]) == int(grid)
    rgba, _ = render(str(tmp_out / f"dsat_{vicinity}_{int(all_samples)}_{size}_{evaluation}{grid}_{spv}.png"))
    assert rgba[..., 3].max() > 0.5, "nothing visible"
    compare(fab, rgba, label=f"{vicinity} all={all_samples} s={size} {evaluation} spv {spv}")
    if size < 40:  # the effect is really there (at 40^3 the vicinity means are mostly transparent tissue)
        obj.data.fabrica.dsat.enabled = False
        off, _ = render()
        assert np.abs(off - rgba).max() > 0.03, np.abs(off - rgba).max()


def test_dsat_darkens(fab, tmp_out):
    obj = torso_scene(fab, tmp_out, n=64, size=8, w=192, h=192)
    on, _ = render(str(tmp_out / "dsat_on.png"))
    obj.data.fabrica.dsat.enabled = False
    off, _ = render(str(tmp_out / "dsat_off.png"))
    diff = off[..., :3] - on[..., :3]
    assert diff.min() >= -1e-5  # only ever darkens (C = Phong - dark * Color_vic)
    assert diff.mean() > 0.005 and diff.max() > 0.05, (diff.mean(), diff.max())


def test_occlusion_volume_close_to_per_sample(fab, tmp_out):
    """The occlusion volume (voxel-centred octants, read trilinearly) approximates the per-sample evaluation
    (octants split at the sample's cell, constant per cell): bounded difference in the picture; a TF change
    rebuilds the volume but never the density table."""
    R = fab.addon.render
    obj = torso_scene(fab, tmp_out, size=10, evaluation="PER_SAMPLE", w=96, h=96)
    a, _ = render(str(tmp_out / "per_sample.png"))
    obj.data.fabrica.dsat.evaluation = "VOLUME"
    b, _ = render(str(tmp_out / "volume.png"))
    obj.data.fabrica.dsat.enabled = False
    off, _ = render()
    d = np.abs(a - b)[..., :3]
    effect = np.abs(off - a)[..., :3]
    print(f"volume vs per-sample: mean {d.mean() * 255:.3f}/255, p99 {np.percentile(d, 99) * 255:.2f}/255, "
          f"max {d.max() * 255:.1f}/255; the effect itself: mean {effect.mean() * 255:.2f}/255")
    # the two place their boxes differently (octants tiling the sample's cell vs overlapping at the voxel
    # centre), which at a small vicinity (s = 5 on thin ribs) moves a third of the effect around
    assert d.mean() < 0.5 * effect.mean() and d.mean() < 1 / 255
    assert np.percentile(d, 99) < 12 / 255
    obj.data.fabrica.dsat.enabled = True
    render()
    builds, uploads = R.derived.stats["dsat"], R.gpu_util.tex_uploads
    set_ramp(obj, [(p, (c[0], c[1], c[2], min(1.0, c[3] * 1.3))) for p, c in RAMP], WINDOW)
    with _calls(fab.addon.effects.dsat.gpu, "fill_occlusion") as passes:
        render()
    # a TF edit re-runs the GPU occlusion pass once; the table is never rebuilt and nothing big is uploaded
    # (the new LUT, the occupancy bricks and the pass's brick mask: a few KB)
    assert R.derived.stats["dsat"] == builds and len(passes) == 1
    assert R.gpu_util.tex_uploads - uploads <= 3


@contextlib.contextmanager
def _calls(module, name):
    """Count the calls of the room's function ``module.name`` (it still runs) while the block runs: a list, one
    entry per call."""
    fn, calls = getattr(module, name), []

    def counted(*args, **kw):
        calls.append(1)
        return fn(*args, **kw)
    setattr(module, name, counted)
    try:
        yield calls
    finally:
        setattr(module, name, fn)


def _gpu_occlusion(fab, item, plain, gradients=True):
    """The occlusion grid the GPU computed (its compute pass), read back: float32 (mz, my, mx)."""
    R = fab.addon.render
    D = fab.addon.effects.dsat
    nz, ny, nx = item.array.shape

    def run(dg):
        if gradients and D.grid_step(item, plain) == 1:
            tex = R.gpu_raycast.gradient_texture(item, D.gradient_w(item, plain))
            return R.gpu_util.read_3d(tex, (nz, ny, nx), channels=4)[..., 3]
        mx, my, mz = D.grid_dims(item, D.grid_step(item, plain))
        return R.gpu_util.read_3d(D.occlusion_texture(item, plain), (mz, my, mx))
    return in_gpu_context(run)


@pytest.mark.parametrize("grid", ["2", "3"])
def test_gpu_coarse_grid_equals_reference(fab, tmp_out, grid):
    """A coarse occlusion grid (points every r voxels, the last one past the volume's end when (n-1) % r != 0):
    the GPU pass's values equal the reference's exact occlusion at the points' voxels, to float16 rounding."""
    D = fab.addon.effects.dsat
    torso_scene(fab, tmp_out, n=40, size=8)
    bpy.context.scene.objects["torso"].data.fabrica.dsat.grid = grid if grid != "3" else "4"
    item = desc_from_scene(fab).volumes[0]
    plain = dict(item.effects["dsat"], grid=grid)
    r = D.grid_step(item, plain)
    assert r == int(grid)
    occ = _gpu_occlusion(fab, item, plain)
    mx, my, mz = D.grid_dims(item, r)
    assert occ.shape == (mz, my, mx) and (mx - 1) * r >= item.array.shape[2] - 1
    need = D.needed_bricks(item).astype(bool)
    J = np.argwhere(np.ones((mz, my, mx), bool))
    b = np.minimum(J * r // 8, np.array(need.shape) - 1)
    J = J[need[tuple(b.T)]]
    want = D.occlusion(item, plain, J * r, centred=True)
    err = np.abs(occ[tuple(J.T)] - want)
    assert len(J) > 100 and err.max() < 6e-4, err.max()


@pytest.mark.parametrize("grid", ["2", "4"])
def test_coarse_grid_upsampled_into_gradient_w(fab, tmp_out, grid):
    """With precomputed gradients a coarse grid is interpolated at every needed voxel into the gradient texture's
    w (dsat_upsample.comp.glsl), so the frame reads occ with the gradient, fetching nothing of its own: w equals
    the reference's trilinear interpolation of the exact grid values (each rounded to half, as stored) to half
    rounding, the xyz gradients are untouched, and the variant declares no occlusion sampler."""
    R = fab.addon.render
    D = fab.addon.effects.dsat
    obj = torso_scene(fab, tmp_out, n=40, size=8)
    obj.data.fabrica.dsat.grid = grid
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    plain = item.effects["dsat"]
    r = D.grid_step(item, plain)
    assert r == int(grid)
    defines = R.gpu_raycast.variant_defines(item, desc.settings)
    assert "USE_GRADIENT_TEX" in defines and "DSAT_OCC_GRID" in defines
    assert D.variant_resources("SAMPLERS", defines) == []  # no u_dsat_occ: the hook reads s.gw
    nz, ny, nx = item.array.shape

    def run(dg):
        plain_tex = R.gpu_util.read_3d(R.gpu_raycast.gradient_texture(item), (nz, ny, nx), channels=4)
        tex = R.gpu_raycast.gradient_texture(item, D.gradient_w(item, plain))
        return plain_tex, R.gpu_util.read_3d(tex, (nz, ny, nx), channels=4)
    with _calls(D.gpu, "upsample_into_gradient_w") as upsamples:
        before, after = in_gpu_context(run)
    assert len(upsamples) == 1  # the upsampling pass ran once
    assert not [k for k in R.gpu_util.cached_keys() if k[:2] == ("dsat_occ", item.key)]  # w holds it: grid dropped
    need = D.needed_bricks(item).astype(bool)
    B = R.derived.ESS_BRICK
    vox = np.argwhere(np.repeat(np.repeat(np.repeat(need, B, 0), B, 1), B, 2)[:nz, :ny, :nx])
    assert len(vox) / item.array.size > 0.05
    gidx, gwt = D.trilinear_corners(vox[:, ::-1] / r, D.grid_dims(item, r))
    occ_g = D.occlusion(item, plain, r * gidx.reshape(-1, 3), centred=True).reshape(gidx.shape[:2])
    want = np.sum(gwt * D.half(occ_g), axis=1)
    got = after[..., 3][tuple(vox.T)]
    err = np.abs(got - want)
    assert want.max() > 0.3 and err.max() < 6e-4, err.max()  # half rounding of values <= 1: 2^-12
    assert np.array_equal(after[..., :3], before[..., :3])  # the gradients themselves are untouched


@contextlib.contextmanager
def _own_grid_above(fab, voxels):
    """Volumes above ``voxels`` keep a coarse grid in its own texture (build.OWN_GRID_MIN_VOXELS, 256^3 in the
    add-on: the suite's phantoms are far smaller)."""
    B = fab.addon.effects.dsat.build
    old = B.OWN_GRID_MIN_VOXELS
    B.OWN_GRID_MIN_VOXELS = voxels
    try:
        yield
    finally:
        B.OWN_GRID_MIN_VOXELS = old


def test_large_volume_keeps_its_coarse_grid_apart(fab, tmp_out):
    """Above 256^3 (where Auto defers the gradient texture) a coarse grid stays in its own R16F texture beside the
    gradient texture: a TF edit re-runs the occlusion pass only, never the upsampling pass that would rewrite the
    texture's w (1 GiB at 512^3); the frame reads the grid (one trilinear fetch) and equals the reference. Step 1
    and volumes up to the threshold keep w; the threshold is the gradient policy's."""
    R = fab.addon.render
    D = fab.addon.effects.dsat
    assert D.build.OWN_GRID_MIN_VOXELS == R.desc.GRADIENT_TEX_MAX_VOXELS
    obj = torso_scene(fab, tmp_out, n=40, size=8)
    obj.data.fabrica.dsat.grid = "2"
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    plain = item.effects["dsat"]
    with _own_grid_above(fab, item.array.size):  # the boundary: a volume of exactly the threshold keeps w
        assert not D.own_grid(item, plain) and D.gradient_w(item, plain) is not None
    with _own_grid_above(fab, item.array.size - 1):
        assert D.own_grid(item, plain) and D.gradient_w(item, plain) is None
        assert not D.own_grid(item, dict(plain, grid="1"))  # step 1 writes w in place
        assert not D.own_grid(item, dict(plain, volume=False))
        defines = R.gpu_raycast.variant_defines(item, desc.settings)
        assert {"USE_GRADIENT_TEX", "DSAT_OCC_GRID", "DSAT_OWN_GRID"} <= set(defines)
        assert D.variant_resources("SAMPLERS", defines) == D.gpu.OCC_SAMPLERS
        with _calls(D.gpu, "upsample_into_gradient_w") as ups, _calls(D.gpu, "fill_occlusion") as passes:
            rgba, _ = render(str(tmp_out / "dsat_own_grid.png"))
            compare(fab, rgba, label="own grid beside the gradient texture")
            set_ramp(obj, [(p, (c[0], c[1], c[2], min(1.0, c[3] * 1.3))) for p, c in RAMP], WINDOW)
            edited, _ = render()
            compare(fab, edited, label="own grid after a TF edit")
        assert len(passes) == 2 and not ups  # the pass once per TF; w never rewritten
    obj.data.fabrica.dsat.enabled = False
    off, _ = render()
    assert np.abs(off - edited).max() > 0.03


def test_coarse_grid_error_against_step_one_is_bounded(fab, tmp_out):
    """The coarse occlusion grid (Auto picks r = 2-4 on large scans so TF edits stay cheap) against the step-1
    occlusion volume, in the picture: the difference on the covered pixels stays a fraction of the effect itself
    and grows with r (docs/error-vs-time.md measures it at 256^3)."""
    obj = torso_scene(fab, tmp_out, n=64, size=16, w=96, h=96)  # half-size 8: Auto allows r up to 4
    d = obj.data.fabrica.dsat
    imgs = {}
    for g in ("1", "2", "4"):
        d.grid = g
        imgs[g], _ = render(str(tmp_out / f"dsat_grid_{g}.png"))
    d.enabled = False
    off, _ = render()
    cov = imgs["1"][..., 3] > 0.05
    assert cov.mean() > 0.2, cov.mean()
    effect = np.abs(off - imgs["1"])[..., :3].max(-1)[cov]
    err = {g: np.abs(imgs[g] - imgs["1"])[..., :3].max(-1)[cov] for g in ("2", "4")}
    print({g: (float(e.mean()), float(np.percentile(e, 99)), float(e.max())) for g, e in err.items()},
          "effect", float(effect.mean()))
    # measured (torso 64, vicinity 16, 96^2): effect mean 1.5e-3; r = 2 mean 2.0e-4, p99 4.5e-3; r = 4 mean 4.8e-4,
    # p99 1.1e-2 (at vicinity 8, beyond Auto's r <= s/2, r = 4 was 45 % of the effect: why Auto stops there)
    assert effect.mean() > 1e-3
    assert err["2"].mean() < 0.25 * effect.mean() and err["2"].mean() < err["4"].mean() < 0.5 * effect.mean()
    assert np.percentile(err["4"], 99) < 0.03


@pytest.mark.parametrize("octants,gradients", [(True, True), (False, True), (True, False)])
def test_gpu_occlusion_volume_equals_reference_where_read(fab, tmp_out, octants, gradients):
    """The GPU compute pass's occlusion (in the gradient texture's w, or its own R16F volume) equals the reference's
    own float64 evaluation of eq. 5.13 at every voxel a shaded sample can read (the needed bricks), to float16
    rounding; and those bricks hold every voxel that random shaded samples interpolate from."""
    R = fab.addon.render
    D = fab.addon.effects.dsat
    torso_scene(fab, tmp_out, n=40, size=8, vicinity="OCTANTS" if octants else "BOX")
    item = desc_from_scene(fab).volumes[0]
    plain = item.effects["dsat"]
    occ = _gpu_occlusion(fab, item, plain, gradients)
    need = D.needed_bricks(item).astype(bool)
    B = R.derived.ESS_BRICK
    nz, ny, nx = item.array.shape
    vox = np.argwhere(np.repeat(np.repeat(np.repeat(need, B, 0), B, 1), B, 2)[:nz, :ny, :nx])
    assert len(vox) / item.array.size > 0.05  # real work (the torso's bones and vessels fill most bricks)
    want = D.occlusion(item, plain, vox, centred=True)
    got = occ[tuple(vox.T)]
    err = np.abs(got - want)
    print(f"GPU occlusion vs reference at {len(vox)} voxels: max {err.max():.2e}")
    assert err.max() < 6e-4  # float16 storage: half an ulp at 1 is 2.4e-4; classification in float32
    # every voxel a shaded sample interpolates lies in a needed brick
    rng = np.random.default_rng(9)
    p = rng.uniform(-0.5, np.array([nx, ny, nz]) - 0.5, (100000, 3))
    vol = R.desc.quantize_unorm16(item.array, *R.derived.value_range(item)) / 65535.0
    shaded = D.opacity_of(item, R.sampling.trilinear(vol, p)) > plain["min_opacity"]
    assert shaded.sum() > 500
    idx, _w = D.trilinear_corners(p[shaded], (nx, ny, nz))
    b = idx.reshape(-1, 3) // B
    assert need[tuple(b.T)].all()


def test_occlusion_of_a_half_space_is_analytic(fab, tmp_out):
    """An opaque half-space (x >= 40) with a step TF: on the face (x = 39 and 40) half the octants are full and
    half empty, occ = sqrt(1/2); deep inside 1; far outside 0 -- GPU pass and reference alike, away from the
    y/z borders."""
    D = fab.addon.effects.dsat
    arr = np.zeros((24, 24, 64), np.float32)
    arr[:, :, 40:] = 1000.0
    obj = add_volume(fab, arr, np.eye(4), tmp_out, name="half", scale=0.05)
    set_ramp(obj, [(0.0, (1, 1, 1, 0)), (0.499, (1, 1, 1, 0)), (0.501, (1, 1, 1, 1)), (1.0, (1, 1, 1, 1))],
             (0.0, 1000.0))
    d = obj.data.fabrica.dsat
    d.enabled, d.size, d.all_samples = True, 8, True
    add_camera((1.6, -3.0, 0.6), (1.6, 0.6, 0.6))
    setup_render(16, 16)
    item = desc_from_scene(fab).volumes[0]
    plain = item.effects["dsat"]
    occ = _gpu_occlusion(fab, item, plain)
    need = D.needed_bricks(item)
    assert need.mean() < 0.85  # the pass skips the bricks far out in the air (x < 8 here)
    s = D.half_size(plain["size"])
    core = (slice(s + 1, 24 - s - 1), slice(s + 1, 24 - s - 1))
    for x, want in ((39, 0.5 ** 0.5), (40, 0.5 ** 0.5), (40 + s, 1.0), (40 + s + 3, 1.0), (39 - s - 1, 0.0),
                    (26, 0.0)):
        g = occ[core[0], core[1], x]
        v = np.argwhere(np.ones(g.shape, bool)) + [s + 1, s + 1]
        r = D.occlusion(item, plain, np.column_stack([v, np.full(len(v), x)]), centred=True)
        assert np.abs(g - want).max() < 5e-4 and np.abs(r - want).max() < 1e-12, (x, g.min(), g.max(), r[:3])


def test_tf_change_does_not_rebuild_table(fab, tmp_out):
    R = fab.addon.render
    obj = torso_scene(fab, tmp_out, evaluation="PER_SAMPLE")
    R.derived.clear()
    a, _ = render()
    assert R.derived.stats["dsat"] == 1
    uploads = R.gpu_util.tex_uploads
    ramp2 = [(p, (c[0], c[1] * 0.5, c[2], min(1.0, c[3] * 1.5))) for p, c in RAMP]
    set_ramp(obj, ramp2, (-900.0, 1400.0))
    b, _ = render()
    assert np.abs(a - b).max() > 0.01  # the picture (and the occlusion) changed
    assert R.derived.stats["dsat"] == 1  # ... without rebuilding the density table
    assert R.gpu_util.tex_uploads - uploads <= 2  # the new LUT and occupancy bricks, never the table again
    compare(fab, b)
    # a larger vicinity that needs fewer bits builds a new table; the same bits reuse it
    obj.data.fabrica.dsat.size = 20  # octants 10^3, still 16 bits
    render()
    assert R.derived.stats["dsat"] == 1
    obj.data.fabrica.dsat.vicinity = "BOX"
    obj.data.fabrica.dsat.size = 42  # whole box 42^3 > 65537: 15 bits
    render()
    assert R.derived.stats["dsat"] == 2


def test_disabled_compiles_no_dsat(fab, tmp_out):
    R = fab.addon.render
    torso_scene(fab, tmp_out, enabled=False)
    render()
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    assert "dsat" not in item.effects
    d = R.gpu_raycast.variant_defines(item, desc.settings)
    assert not any("DSAT" in k for k in d)
    src = R.gpu_raycast.fragment_source(d)
    assert "dsat" not in src.lower() and "sat3_box" not in src
    assert R.gpu_raycast.variant_key(d) in R.shaders._cache  # the variant this render compiled/used
    bpy.data.volumes[0].fabrica.dsat.enabled = True
    bpy.data.volumes[0].update_tag()
    bpy.context.view_layer.update()
    item = desc_from_scene(fab).volumes[0]
    d = R.gpu_raycast.variant_defines(item, desc.settings)
    assert d.get("USE_DSAT") == "1"
    assert "dsat_shade" in R.gpu_raycast.fragment_source(d)
    # DSAT only exists in DVR: other modes never compile it
    item.mode = "MIP"
    assert "USE_DSAT" not in R.gpu_raycast.variant_defines(item, desc.settings)


def test_reference_box_sums_equal_bruteforce(fab):
    from samples import phantoms
    D = fab.addon.effects.dsat
    S_ = fab.addon.lib.sat
    hu, _, aff, _ = phantoms.torso(24)
    arr = hu.astype(np.float32)
    vmin, vmax = float(arr.min()), float(arr.max())
    rng = np.random.default_rng(3)
    for size, octants in ((10, True), (16, False), (40, True)):
        plain = dict(D.DEFAULTS, size=size, octants=octants)
        bits = D.bits_for(plain)
        q, scale = S_.quantize_densities(arr, vmin, vmax, bits)
        S = S_.sat3d_uint32(q)
        v = np.stack([rng.integers(-1, n + 1, 200) for n in arr.shape], axis=-1)  # some outside the volume
        lo, hi = D.boxes(v, D.half_size(size), octants)
        sums, counts = S_.box_sum3d(S, lo, hi, bits=bits)
        bs, bc = sat_oracle.box_sum_bruteforce(q, lo, hi)
        assert np.array_equal(sums, bs) and np.array_equal(counts, bc)
        # octants tile the vicinity: each has s^3 voxels when inside
        assert lo.shape[1] == (8 if octants else 1)


def test_bits_follow_bound(fab):
    D = fab.addon.effects.dsat
    assert D.bits_for({"size": 16, "octants": True}) == 16
    assert D.bits_for({"size": 80, "octants": True}) == 16  # octants 40^3 = 64000 <= 65537
    assert D.bits_for({"size": 82, "octants": True}) == 15  # octants 41^3 = 68921 > 65537
    assert D.bits_for({"size": 40, "octants": False}) == 16  # 40^3
    assert D.bits_for({"size": 42, "octants": False}) == 15  # 42^3
    assert D.bits_for({"size": 100, "octants": False}) == 12  # 100^3 <= 1048832



def test_toggling_dsat_reuploads_nothing(fab, tmp_out):
    """Switching DSAT off and on again draws from the cached textures (the plain gradients and the ones
    carrying the occlusion both stay): a toggle is a uniform change, not an upload."""
    R = fab.addon.render
    obj = torso_scene(fab, tmp_out)
    d = obj.data.fabrica.dsat
    render()
    d.enabled = False
    render()
    uploads = R.gpu_util.tex_uploads
    for on in (True, False, True, False):
        d.enabled = on
        render()
    assert R.gpu_util.tex_uploads == uploads
