"""Extinction-SAT ambient occlusion and soft shadows (issue 21): GPU vs the numpy reference, the table's exact optical
depth of analytic boxes, a cube's shadow on a plane against the cone model's analytic penumbra, TF edits."""
import math

import numpy as np
import pytest
import bpy

from helpers import (add_camera, add_volume, compare_covered, desc_from_scene, empty_node_material, in_gpu_context,
                     render, set_ramp, setup_render, torso_volume)

RAMP = [(0.0, (0, 0, 0, 0)), (0.44, (0.9, 0.3, 0.25, 0.0)), (0.5, (0.9, 0.35, 0.3, 0.4)),
        (0.56, (1.0, 0.9, 0.8, 0.7)), (0.7, (1.0, 0.95, 0.85, 1.0)), (1.0, (1, 1, 1, 1.0))]
WINDOW = (-1000.0, 1500.0)


def torso_scene(fab, tmp_out, n=40, size=10, shadows=False, light="AUTO", w=64, h=64, spv=1.0, aniso=True,
                sun=None):
    obj, _hu, _aff = torso_volume(fab, tmp_out, RAMP, WINDOW, n=n, aniso=aniso)  # thicker slices: a real scan's grid
    e = obj.data.fabrica.extao
    e.enabled = True
    e.size = size
    e.shadows = shadows
    e.light = light
    if sun is not None:
        ld = bpy.data.lights.new("sun", "SUN")
        so = bpy.data.objects.new("sun", ld)
        bpy.context.scene.collection.objects.link(so)
        so.rotation_euler = sun
        bpy.context.view_layer.update()
    setup_render(w, h, spv=spv)
    return obj


@pytest.mark.parametrize("case", ["ao", "ao_head_shadow", "ao_sun_shadow", "grid2_sun", "grid3_ao", "grid4_sun",
                                  "unshaded_sun", "otf_sun", "dsat_too_sun"])
def test_extao_matches_reference(fab, tmp_out, case):
    """GPU vs reference on the covered pixels: F in the gradient texture's w (step 1; steps 2 and 3 upsampled into
    w), in its own grid (gradients on the fly; DSAT's occlusion volume holding w; unshaded)."""
    R = fab.addon.render
    sun = (0.7, 0.2, 0.9) if "sun" in case else None
    obj = torso_scene(fab, tmp_out, shadows="shadow" in case or "sun" in case,
                      light="HEAD" if "head" in case else "AUTO", sun=sun, spv=1.3)
    if case.startswith("grid"):
        obj.data.fabrica.extao.grid = case[4]
    if case.startswith("unshaded"):
        obj.data.fabrica.shading = False
    if case.startswith("otf"):
        bpy.context.scene.fabrica.gradients = "ON_THE_FLY"
    if case.startswith("dsat"):
        obj.data.fabrica.dsat.enabled = True
        obj.data.fabrica.dsat.size = 8
    desc = desc_from_scene(fab)
    defines = R.gpu_raycast.variant_defines(desc.volumes[0], desc.settings)
    own = fab.addon.effects.extao.variant_resources("SAMPLERS", defines)
    assert bool(own) == (case.split("_")[0] in ("unshaded", "otf", "dsat")), (case, own)
    rgba, _ = render(str(tmp_out / f"extao_{case}.png"))
    assert rgba[..., 3].max() > 0.5
    ref, e, cov = compare_covered(fab, rgba, min_cover=0.3, mean=2e-5, mx=1e-3, label=case)
    obj.data.fabrica.extao.enabled = False
    off, _ = render()
    d = np.abs(off - rgba)[..., :3]
    assert d.max() > 0.05 and d.mean() > 3 * e.mean(), (d.max(), d.mean(), e.mean())
    if "sun" not in case:  # it only ever darkens (F <= 1; with a sun the diffuse term changes)
        assert (off[..., :3] - rgba[..., :3]).min() > -1e-5


def test_needed_points_are_what_shaded_samples_read(fab, tmp_out):
    """The pass evaluates only shared.needed_points: brute force, every sample position a shaded sample can have
    (inside an occupied brick b: per axis p in (8b - 1, 8b + 8), on a 1/4-voxel lattice) and every voxel such a
    sample reads (8b - 1 .. 8b + 8, the voxels the upsampling writes into w for it), and the grid points (step r)
    each reads with a non-zero trilinear weight: their union is exactly needed_points, for r = 1..4, on the torso
    (where it is sparser than DSAT's needed bricks: the test is not vacuous)."""
    E = fab.addon.effects.extao
    R = fab.addon.render
    obj = torso_scene(fab, tmp_out, n=40)
    item = desc_from_scene(fab).volumes[0]
    occ = R.derived.occupancy(item, R.derived.ESS_BRICK) > 0
    assert 0 < occ.mean() < 0.9
    B = R.derived.ESS_BRICK
    for r in (1, 2, 3, 4):
        m = fab.addon.effects.dsat.grid_dims(item, r)[::-1]  # z, y, x
        want = np.zeros(m, bool)
        t = np.arange(1, 36) / 4.0 - 1.0  # offsets in (-1, 8) from 8b
        for b in np.argwhere(occ):
            axes = []
            for a in range(3):
                p = B * b[a] + np.concatenate([t, np.arange(-1, 9)])  # positions and the voxels themselves
                g0 = np.floor(p / r).astype(int)
                f = p / r - g0
                g = np.concatenate([g0, (g0 + 1)[f > 0]])
                axes.append(np.unique(g[(g >= 0) & (g < m[a])]))
            want[np.ix_(*axes)] = True
        got = E.shared.needed_points(item, r) > 0
        assert np.array_equal(got, want), (r, got.sum(), want.sum())
        dil = fab.addon.effects.dsat.needed_bricks(item) > 0
        old = np.zeros(m, bool)
        j = np.argwhere(np.ones(m, bool))
        old[tuple(j.T)] = dil[tuple(np.minimum(j * r // B, np.array(dil.shape) - 1).T)]
        assert got.sum() < old.sum() and not (got & ~old).any()


# ----------------------------------------------------------------------------------------------- analytic cases
def block_scene(fab, tmp_out, arr, spacing=(1.0, 1.0, 1.0), ramp=None, window=(0.0, 100.0), shadows=False,
                size=8, light_dir=None):
    """A volume of values 0..100 with a step TF: 0 transparent, 100 at alpha ``a`` (default opaque)."""
    aff = np.diag([*spacing, 1.0])
    obj = add_volume(fab, arr.astype(np.float32), aff, tmp_out, name="blk", scale=0.01)
    set_ramp(obj, ramp or [(0.0, (1, 1, 1, 0)), (0.49, (1, 1, 1, 0)), (0.51, (1, 1, 1, 1)), (1.0, (1, 1, 1, 1))],
             window)
    e = obj.data.fabrica.extao
    e.enabled, e.size, e.shadows = True, size, shadows
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(arr.shape[::-1]) / 2 - 0.5), 1.0])
    add_camera(tuple(c[:3] + np.array([0.3, -1.5, 2.0])), tuple(c[:3]))
    setup_render(32, 32)
    item = desc_from_scene(fab).volumes[0]
    plain = dict(item.effects["extao"])
    if light_dir is not None:
        plain.update(light_dir=tuple(light_dir), head=False)
    return item, plain


def _gpu_table(fab, item, plain):
    """The GPU table read back and expanded to the full-volume SAT ((nz + 1, ny + 1, nx + 1)): it covers only the
    occupied bricks' bounding box; the SAT at any corner is the table's at the corner clamped into the box."""
    E = fab.addon.effects.extao
    nz, ny, nx = item.array.shape
    lo, hi = E.table_box(item)
    shape = tuple(h - l + 1 for l, h in zip(lo[::-1], hi[::-1]))
    def run(dg):
        fab.addon.render.gpu_raycast.density_texture(item)  # what the march builds first
        return fab.addon.lib.sat.read_uint32_texture_gpu(E.extinction_table(item, plain), shape)
    T = in_gpu_context(run)
    idx = [np.clip(np.arange(n + 1), l, h) - l for n, l, h in zip((nz, ny, nx), lo[::-1], hi[::-1])]
    return T[np.ix_(*idx)]


def test_uniform_box_optical_depth_is_exact(fab, tmp_out):
    """A uniform opaque block (alpha 1 -> the cap ALPHA_MAX: sigma = TAU_MAX / ref, q = 2^B - 1 exactly) in a
    transparent volume (q = 0 exactly) on an anisotropic grid: the GPU table's box sums give the optical depth
    integral of every box, sigma x (the box's overlap with the block in mm^3), exactly (integer sums), for 400
    random boxes, partly clamped; the reference's own table agrees."""
    E = fab.addon.effects.extao
    sat = fab.addon.lib.sat
    arr = np.zeros((20, 24, 28), np.float32)
    arr[5:14, 3:20, 7:25] = 100.0
    sp = np.array([0.8, 0.8, 2.0])  # x, y, z mm: thick slices
    item, plain = block_scene(fab, tmp_out, arr, spacing=sp)
    S = _gpu_table(fab, item, plain).astype(np.uint32)
    levels = (1 << E.bits_for(plain)) - 1
    unit = E.TAU_MAX / levels
    ref = E.ref_mm(item)
    assert ref == pytest.approx(0.8)
    sigma = E.TAU_MAX / ref  # per mm: the cap, finite
    assert np.isfinite(sigma) and sigma == pytest.approx(-np.log(1e-4) / 0.8)
    rng = np.random.default_rng(3)
    shape = np.array(arr.shape)
    lo = rng.integers(-4, shape, size=(400, 3))
    hi = lo + rng.integers(0, 16, size=(400, 3))
    sums, counts = sat.box_sum3d(S, lo, hi)
    blk_lo, blk_hi = np.array([5, 3, 7]), np.array([14, 20, 25])
    ov = np.prod(np.clip(np.minimum(hi, blk_hi) - np.maximum(lo, blk_lo), 0, None), axis=-1)  # block voxels inside
    assert np.array_equal(sums.astype(np.int64), ov * levels)  # exact integers: q = levels in, 0 out
    vox_mm3 = float(np.prod(sp))
    depth_integral = sums * unit / ref * vox_mm3  # integral of sigma over the box, mm^2 (sigma per mm x mm^3)
    assert np.allclose(depth_integral, sigma * ov * vox_mm3, rtol=1e-12, atol=0)
    T = E.reference_table(item, plain)
    tot, cnt = T.box_sum(lo[:, :], hi[:, :])
    assert np.array_equal(tot, ov * float(levels)) and np.array_equal(cnt, counts)


def test_extinction_quantisation_and_guards(fab, tmp_out):
    """A ramp of opacities 0 .. 1: the GPU's quantised levels equal the reference's (computed per voxel; the GPU
    looks each voxel's unorm16 density up in the level table), are within half a level of the exact optical
    depth; alpha = 0 gives exactly 0, alpha -> 1 the finite cap."""
    E = fab.addon.effects.extao
    x = np.linspace(0.0, 100.0, 24, dtype=np.float32)
    arr = np.broadcast_to(x[None, None, :], (6, 5, 24)).copy()
    ramp = [(0.0, (1, 1, 1, 0)), (0.2, (1, 1, 1, 0.0)), (1.0, (1, 1, 1, 1.0))]
    item, plain = block_scene(fab, tmp_out, arr, ramp=ramp)
    S = _gpu_table(fab, item, plain).astype(np.int64)
    q_gpu = np.diff(np.diff(np.diff(S, axis=0), axis=1), axis=2)  # back to the per-voxel levels
    q_ref = E.reference_levels(item, plain)
    assert np.array_equal(q_gpu, q_ref)  # the GPU looks each unorm16 density's level up (gpu.level_table)
    levels = (1 << E.bits_for(plain)) - 1
    tau = E.reference_tau(item)
    assert np.abs(q_ref * E.TAU_MAX / levels - tau).max() <= 0.5 * E.TAU_MAX / levels + 1e-12
    a = fab.addon.effects.dsat.opacity_of(item, fab.addon.render.derived.density_unorm16(item) / 65535.0)
    assert (q_gpu[a == 0] == 0).all() and (a == 0).any()
    assert (q_gpu[a >= E.ALPHA_MAX] == levels).all() and (a >= 1.0).any()
    assert np.isfinite(tau).all() and tau.max() == pytest.approx(E.TAU_MAX)


def test_transparent_volume_gives_no_occlusion(fab, tmp_out):
    """Nothing opaque anywhere (every box's optical depth 0): occ = 0 and T = 1 exactly on both paths."""
    E = fab.addon.effects.extao
    arr = np.full((12, 12, 12), 10.0, np.float32)
    arr[6, 6, 6] = 40.0  # still transparent under the step TF
    item, plain = block_scene(fab, tmp_out, arr, shadows=True, light_dir=(0.0, 0.6, 0.8))
    v = np.argwhere(np.ones(arr.shape, bool))
    assert np.all(E.reference_occ(item, plain, v) == 0.0)
    l, m = E.light_index(item, plain)
    assert np.all(E.reference_transmittance(item, plain, v[:, ::-1].astype(float), l, m) == 1.0)


def _cone_analytic(p, l, boxes, m, sigma_ref, lo, hi):
    """The cone model's transmittance with continuous boxes: box k = the cube [c - h, c + h]^3 around
    c = p + (e + h) l; its mean optical depth = sigma x (its overlap volume with the block [lo, hi] (continuous
    voxel extents) / (2h)^3); T = exp(-sum mean x 2h m)."""
    tau = np.zeros(len(p))
    for e, h in boxes:
        c = p + (e + h) * l
        ov = np.prod(np.clip(np.minimum(c + h, hi) - np.maximum(c - h, lo), 0, None), axis=-1)
        tau += sigma_ref * ov / (2 * h) ** 3 * 2 * h * m
    return np.exp(-tau)


def test_cube_shadow_on_plane_matches_analytic_penumbra(fab, tmp_out):
    """A cube occluder above a plane, the light straight above (+z): the GPU pass's transmittance on the plane
    along a line across the shadow's edge against the cone model's analytic penumbra (continuous boxes, exact
    overlap volumes): the umbra under the cube, full light far outside, and a penumbra whose width grows with
    the softness. The GPU's boxes are whole voxels (each face rounded to the voxel grid), hence a tolerance."""
    E = fab.addon.effects.extao
    R = fab.addon.render
    n = 48
    arr = np.zeros((n, n, n), np.float32)
    arr[2:6, :, :] = 100.0                  # the plane (opaque)
    arr[30:40, 16:32, 16:32] = 60.0         # the cube: alpha 0.2 per voxel (a half-transparent occluder)
    ramp = [(0.0, (1, 1, 1, 0)), (0.3, (1, 1, 1, 0)), (0.55, (1, 1, 1, 0.2)), (0.65, (1, 1, 1, 0.2)),
            (0.9, (1, 1, 1, 1)), (1.0, (1, 1, 1, 1))]
    item, plain = block_scene(fab, tmp_out, arr, ramp=ramp, shadows=True, light_dir=(0.0, 0.0, 1.0))
    a_cube = fab.addon.effects.dsat.opacity_of(item, np.array([60.0 / 100.0]))[0]
    assert a_cube == pytest.approx(0.2, abs=1e-7)  # the LUT is float32
    sigma_ref = -np.log1p(-a_cube)
    xs = np.arange(4, 44)
    pts = np.stack([xs, np.full_like(xs, 24), np.full_like(xs, 6)], -1)  # x, y, z: just above the plane
    widths = {}
    for soft in (3.0, 12.0):
        pl = dict(plain, softness=soft, length=60, grid="1", size=4, strength=0.0, shadow_strength=1.0)  # F = T
        boxes = E.shadow_boxes(pl)
        l, m = E.light_index(item, pl)
        assert np.allclose(l, (0, 0, 1)) and m == pytest.approx(1.0)

        def run(dg, pl=pl):
            R.gpu_raycast.density_texture(item)  # what the march builds first
            tex = E.occlusion_texture(item, pl)
            return R.gpu_util.read_3d(tex, item.array.shape)
        grid = in_gpu_context(run)
        T_gpu = grid[6, 24, xs]
        def analytic(dx):
            return _cone_analytic(pts.astype(float) + np.array([dx, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), boxes, m,
                                  sigma_ref, np.array([15.5, 15.5, 29.5]), np.array([31.5, 31.5, 39.5]))
        want = analytic(0.0)
        # each face of a GPU box is the continuous face rounded to the voxel grid (within half a voxel): the
        # analytic penumbra moved by up to half a voxel across the edge bounds it
        env = np.stack([analytic(dx) for dx in (-0.5, -0.25, 0.0, 0.25, 0.5)])
        T_ref = E.reference_transmittance(item, pl, pts.astype(float), l, m)
        err = np.abs(T_gpu - want)
        print(f"softness {soft}: GPU vs analytic penumbra max {err.max():.3f} mean {err.mean():.4f} "
              f"(T {np.round(T_gpu[8:20], 2)} vs {np.round(want[8:20], 2)}); "
              f"GPU vs reference max {np.abs(T_gpu - T_ref).max():.2e}")
        assert np.abs(T_gpu - T_ref).max() < 2e-3  # float16 storage
        assert np.allclose(E.reference_grid(item, pl, np.stack([np.full_like(xs, 6), np.full_like(xs, 24), xs], -1)),
                           T_gpu, atol=2e-3)  # the reference's stored factor is T here
        assert want.min() < 0.2 and want.max() > 0.999  # umbra and full light along the line
        out = np.maximum(env.min(0) - T_gpu, T_gpu - env.max(0))
        print(f"  outside the half-voxel envelope: max {out.max():.3f}")
        # measured 0.031 (softness 3) beyond it: the z faces are rounded too (each box's voxel count along the ray)
        assert out.max() < 0.045 and err.mean() < 0.03
        widths[soft] = int(((want > 0.05 + want.min()) & (want < 0.95)).sum())
        assert abs(int(((T_gpu > 0.05 + want.min()) & (T_gpu < 0.95)).sum()) - widths[soft]) <= 2
    assert widths[12.0] > widths[3.0] + 2, widths  # softer: a wider penumbra


def test_uniform_medium_shadow_is_exact(fab, tmp_out):
    """In a uniform medium both parts of the shadow are exact: the near ray's post-classified samples and every
    box's mean are the medium's own extinction, so T = exp(-tau x (path length in voxels) x m) with the path from
    0.5 voxel out to the last box's end (near samples x 0.5 + sum of 2 h). A 0.8 x 0.8 x 2 mm grid, the light along
    +z (m = 2 / 0.8 reference lengths per voxel: the opacity reference is the smallest spacing), alpha 0.02 per
    reference length; the GPU's T at points of the middle column against that."""
    E = fab.addon.effects.extao
    R = fab.addon.render
    arr = np.full((40, 12, 12), 60.0, np.float32)
    ramp = [(0.0, (1, 1, 1, 0.02)), (1.0, (1, 1, 1, 0.02))]
    item, plain = block_scene(fab, tmp_out, arr, spacing=(0.8, 0.8, 2.0), ramp=ramp, shadows=True,
                              light_dir=(0.0, 0.0, 1.0))
    pl = dict(plain, softness=8.0, length=12, grid="1", size=4, strength=0.0, shadow_strength=1.0)  # F = T
    l, m = E.light_index(item, pl)
    assert np.allclose(l, (0, 0, 1)) and m == pytest.approx(2.0 / 0.8)
    n_near = E.near_samples(pl)
    boxes = E.shadow_boxes(pl)
    assert n_near == 8 and boxes[0][0] == pytest.approx(4.5)
    path = n_near * E.NEAR_STEP + sum(2 * h for _e, h in boxes)
    assert boxes[-1][0] + 2 * boxes[-1][1] == pytest.approx(0.5 + path)
    a = fab.addon.effects.dsat.opacity_of(item, np.array([0.6]))[0]
    assert a == pytest.approx(0.02, abs=1e-6)
    want = math.exp(-(-math.log1p(-a)) * path * m)
    assert 0.3 < want < 0.7

    def run(dg):
        R.gpu_raycast.density_texture(item)
        return R.gpu_util.read_3d(E.occlusion_texture(item, pl), item.array.shape)
    grid = in_gpu_context(run)
    T_gpu = grid[2:20, 6, 6]  # z = 2 .. 19: the whole path inside the volume (the last box ends below z = 36)
    T_ref = E.reference_transmittance(item, pl, np.array([[6.0, 6.0, z] for z in range(2, 20)]), l, m)
    print(f"uniform medium: T want {want:.5f}, GPU {T_gpu.min():.5f} .. {T_gpu.max():.5f}, reference "
          f"{T_ref.min():.5f} .. {T_ref.max():.5f}")
    # float16 storage (5e-4 relative) and the 16-bit levels of the boxes (half a level: 0.35 % of tau)
    assert np.abs(T_ref - want).max() < 2e-3 and np.abs(T_gpu - want).max() < 2.5e-3


def test_tf_edit_rebuilds_table_and_pass_once(fab, tmp_out):
    """An unchanged frame rebuilds nothing; a TF edit rebuilds the extinction table (on the GPU, from the density
    texture, the occupied bricks only: nothing uploaded but the LUT, brick masks and the brick list) and re-runs the pass once; the picture follows."""
    E = fab.addon.effects.extao
    R = fab.addon.render
    obj = torso_scene(fab, tmp_out, n=32, shadows=True, sun=(0.6, 0.1, 0.8))
    a, _ = render()

    def tables():
        return [(k, R.gpu_util.peek(k)) for k in R.gpu_util.cached_keys() if k[0] == "extao_sat"]
    before = tables()
    assert len(before) == 1
    again, _ = render()
    assert fab.api.last_render()["uploads"] == 0 and tables() == before  # nothing made, the same table
    assert np.array_equal(again, a)
    set_ramp(obj, [(p, (c[0], c[1], c[2], min(1.0, c[3] * 0.5))) for p, c in RAMP], WINDOW)
    b, _ = render()
    # LUT, occupancy, brick mask + the GPU-built textures (the table and the needed-brick mask)
    assert 1 <= fab.api.last_render()["uploads"] <= 6
    after = tables()
    assert len(after) == 1 and after[0][0] != before[0][0]  # the old table was replaced, not kept
    # the same box (the occupied bricks did not change here): its texture was rewritten in place, not reallocated
    assert after[0][0][-1] == before[0][0][-1] and after[0][1] is before[0][1]
    compare_covered(fab, b, min_cover=0.2, mean=2e-5, mx=1e-3, label="after the TF edit")  # the pass re-ran
    c, _ = render()
    assert fab.api.last_render()["uploads"] == 0 and tables() == after and np.array_equal(c, b)


@pytest.mark.parametrize("handed", ["right", "left"])
def test_cycles_renders_fabricas_vdb_in_place(fab, tmp_out, handed):
    """Cycles renders a grid with a mirrored (negative-determinant) transform as nothing; Fabrica's axis swap
    (vdb_write.PERM) is a mirror, so a right-handed scan's .vdb rendered empty in Cycles (the gallery's 4th panel).
    The writer now stores the slowest axis negated when needed (det +1). A ball of 6 mm on an anisotropic grid
    (0.8 x 0.7 x 2 mm; left-handed: x negated), imported like a user's: the .vdb reads back exactly, its transform
    is a proper rotation, and Cycles (CPU, an absorbing Principled Volume on a white world, orthographic from +Z)
    draws the ball where it is: the dark pixels are the projected disc (IoU, centroid)."""
    V = fab.addon.vdb_io
    n = (14, 40, 36)  # nz, ny, nx
    sp = np.array([0.8, 0.7, 2.0])
    aff = np.diag([*sp, 1.0])
    aff[:3, 3] = (5.0, -3.0, 1.0)
    if handed == "left":
        aff[0] *= -1.0
    c_idx = np.array([20.0, 17.0, 6.5])  # x, y, z: off-centre
    k, j, i = np.mgrid[:n[0], :n[1], :n[2]]
    c_mm = aff[:3, :3] @ c_idx + aff[:3, 3]
    pos = np.stack([i, j, k], -1) @ aff[:3, :3].T + aff[:3, 3]
    arr = (np.linalg.norm(pos - c_mm, axis=-1) < 6.0).astype(np.float32)
    obj = add_volume(fab, arr, aff, tmp_out, name=f"ball_{handed}", scale=0.01, wait_for_cache=True)  # Cycles reads it
    path = bpy.path.abspath(obj.data.filepath)
    vol, _ = V.read_vdb(path)
    assert np.array_equal(vol.array, arr) and np.allclose(vol.affine, aff, atol=1e-12)
    vdb = V.openvdb()
    grid = vdb.readAll(path)[0][0]
    G = V._affine_of(grid)
    assert np.linalg.det(G[:3, :3]) > 0
    assert bool(grid.metadata.get("fabrica_flip", 0)) == (handed == "right")
    # Cycles: absorption only, white world, orthographic from +Z
    mat, nt, out, at = empty_node_material("absorb")
    mul = nt.nodes.new("ShaderNodeMath")
    mul.operation = "MULTIPLY"
    mul.inputs[1].default_value = 400.0  # per Blender unit: optical depth ~48 through the ball's centre
    pv = nt.nodes.new("ShaderNodeVolumePrincipled")
    pv.inputs["Density Attribute"].default_value = ""  # it would multiply Density by the attribute once more
    pv.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    nt.links.new(at.outputs["Fac"], mul.inputs[0])
    nt.links.new(mul.outputs[0], pv.inputs["Density"])
    nt.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    obj.data.materials.clear()
    obj.data.materials.append(mat)
    M = np.array(obj.matrix_world)
    s = np.cbrt(abs(np.linalg.det(M[:3, :3])))
    assert np.allclose(M[:3, :3] @ M[:3, :3].T, s * s * np.eye(3), atol=1e-9)  # a similarity
    cw = (M @ np.array([*c_mm, 1.0]))[:3]
    W, scale = 48, 0.3
    add_camera(tuple(cw + np.array([0, 0, 1.0])), tuple(cw), ortho_scale=scale)
    sc = bpy.context.scene
    world = bpy.data.worlds.new("white")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (1, 1, 1, 1)
    sc.world = world
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = 16
    sc.cycles.use_denoising = False
    sc.render.resolution_x = sc.render.resolution_y = W
    sc.render.resolution_percentage = 100
    sc.render.film_transparent = False
    sc.view_settings.view_transform = "Standard"
    p = str(tmp_out / f"cycles_{handed}.png")
    sc.render.filepath = p
    sc.render.image_settings.file_format = "PNG"
    bpy.context.view_layer.update()
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(p)
    px = np.array(img.pixels[:], np.float32).reshape(W, W, 4)[..., 0]  # row 0 = bottom
    dark = px < 0.5
    # the projected disc: pixel centres in world x, y (camera right = +x, up = +y), radius 6 mm x s
    u = (np.arange(W) + 0.5 - W / 2) / W * scale
    X, Y = np.meshgrid(u, u)  # Y rows from the bottom
    disc = X ** 2 + Y ** 2 < (6.0 * s) ** 2
    assert disc.sum() > 100
    iou = (dark & disc).sum() / (dark | disc).sum()
    assert iou > 0.85, f"Cycles drew {dark.sum()} dark pixels, the disc has {disc.sum()}: IoU {iou:.2f}"
    cy, cx = np.argwhere(dark).mean(0)
    assert abs(cx - (W / 2 - 0.5)) < 1.0 and abs(cy - (W / 2 - 0.5)) < 1.0
