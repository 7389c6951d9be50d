"""DSAT volumetric ambient occlusion (thesis 5.3): GPU vs numpy reference, caching, variants, box sums."""
import numpy as np
import pytest
import bpy

from helpers import add_camera, add_volume, desc_from_scene, render, set_ramp, setup_render

# CT-like ramp over [-1000, 1500] HU: soft tissue faint, bone opaque
RAMP = [(0.0, (0, 0, 0, 0)), (0.44, (0.9, 0.3, 0.25, 0.0)), (0.5, (0.9, 0.35, 0.3, 0.4)),
        (0.56, (1.0, 0.9, 0.8, 0.7)), (0.7, (1.0, 0.95, 0.85, 1.0)), (1.0, (1, 1, 1, 1.0))]
WINDOW = (-1000.0, 1500.0)


def torso_scene(fab, tmp_out, n=40, size=16, vicinity="OCTANTS", all_samples=False, enabled=True, w=64, h=64,
                evaluation="VOLUME"):
    from samples import phantoms
    hu, labels, aff, meta = phantoms.torso(n)
    obj = add_volume(fab, hu.astype(np.float32), aff, tmp_out, name="torso", scale=0.01, modality="CT")
    set_ramp(obj, RAMP, WINDOW)
    d = obj.data.fabrica.dsat
    d.enabled = enabled
    d.size = size
    d.vicinity = vicinity
    d.all_samples = all_samples
    d.evaluation = evaluation
    d.color = (0.7, 0.7, 0.7)
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(hu.shape[::-1]) / 2 - 0.5), 1.0])
    add_camera(tuple(c[:3] + np.array([2.4, -6.0, 2.0])), tuple(c[:3]))
    setup_render(w, h, spv=1.0)
    return obj


def compare(fab, rgba, mean=1 / 255, mx=4 / 255):
    ref, _ = fab.addon.render.reference.render(desc_from_scene(fab))
    err = np.abs(rgba - ref)
    assert np.isfinite(rgba).all()
    assert err.mean() <= mean and err.max() <= mx, (err.mean() * 255, err.max() * 255)
    print(f"DSAT vs reference: mean {err.mean() * 255:.4f}/255, max {err.max() * 255:.3f}/255")
    return ref, err


@pytest.mark.parametrize("vicinity,all_samples,size,evaluation", [
    ("OCTANTS", False, 8, "VOLUME"), ("OCTANTS", False, 8, "PER_SAMPLE"), ("OCTANTS", True, 6, "VOLUME"),
    ("OCTANTS", True, 6, "PER_SAMPLE"), ("BOX", False, 4, "VOLUME"), ("BOX", False, 4, "PER_SAMPLE"),
    ("OCTANTS", False, 40, "PER_SAMPLE")])
def test_dsat_matches_reference(fab, tmp_out, vicinity, all_samples, size, evaluation):
    obj = torso_scene(fab, tmp_out, size=size, vicinity=vicinity, all_samples=all_samples, evaluation=evaluation)
    rgba, _ = render(str(tmp_out / f"dsat_{vicinity}_{int(all_samples)}_{size}_{evaluation}.png"))
    assert rgba[..., 3].max() > 0.5, "nothing visible"
    compare(fab, rgba)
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
    builds = R.derived.stats["dsat"]
    occ_builds = R.derived.stats["dsat_occ"]
    set_ramp(obj, [(p, (c[0], c[1], c[2], min(1.0, c[3] * 1.3))) for p, c in RAMP], WINDOW)
    render()
    assert R.derived.stats["dsat"] == builds and R.derived.stats["dsat_occ"] == occ_builds + 1


def test_occlusion_voxels_cover_every_voxel_a_shaded_sample_reads(fab, tmp_out):
    """Every voxel that a shaded sample's trilinear read of the occlusion volume touches holds its exact value
    (brute force with voxel_boxes), so the mask never drops a value the GPU interpolates."""
    D = fab.addon.effects.dsat
    R = fab.addon.render
    torso_scene(fab, tmp_out, size=8)
    item = desc_from_scene(fab).volumes[0]
    plain = item.effects["dsat"]
    _key, occ = D.occlusion_voxels(item, plain)
    rng = np.random.default_rng(9)
    nz, ny, nx = item.array.shape
    p = rng.uniform(-0.5, np.array([nx, ny, nz]) - 0.5, (100000, 3))
    vmin, vmax = float(item.array.min()), float(item.array.max())
    vol = R.desc.quantize_unorm16(item.array, vmin, vmax) / 65535.0
    shaded = D.opacity_of(item, R.reference.trilinear(vol, p)) > plain["min_opacity"]
    ps = p[shaded][:2000]
    f = np.floor(np.clip(ps, 0, np.array([nx, ny, nz]) - 1)).astype(int)
    corners = np.concatenate([f + np.array([dx, dy, dz]) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)])
    corners = np.minimum(corners, np.array([nx, ny, nz]) - 1)[:, ::-1]  # (z, y, x)
    want = D.occlusion_at_voxels(item, plain, corners, centred=True).astype(np.float16).astype(np.float32)
    assert np.array_equal(occ[tuple(corners.T)], want)


def test_candidate_corners_cover_every_shaded_sample(fab, tmp_out):
    """The occlusion volume's mask is conservative: every sample with TF opacity above the threshold has its
    split corner in it (random samples, brute force through the reference's classification)."""
    R = fab.addon.render
    D = fab.addon.effects.dsat
    torso_scene(fab, tmp_out)
    item = desc_from_scene(fab).volumes[0]
    plain = item.effects["dsat"]
    mask = D._candidate_corners(item, plain)
    rng = np.random.default_rng(5)
    nz, ny, nx = item.array.shape
    p = rng.uniform(-0.5, np.array([nx, ny, nz]) - 0.5, (200000, 3))
    vmin, vmax = float(item.array.min()), float(item.array.max())
    vol = R.desc.quantize_unorm16(item.array, vmin, vmax) / 65535.0
    a = D.opacity_of(item, R.reference.trilinear(vol, p))
    shaded = a > plain["min_opacity"]
    assert shaded.sum() > 1000
    c = D.split_corner(p[shaded])
    assert mask[tuple(c.T)].all()
    assert mask.mean() < 0.6  # and it is a real restriction, not everything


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
    assert R.gpu_util.tex_uploads - uploads <= 1  # only the new LUT, never the table again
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
    assert tuple(sorted(d.items())) in R.shaders._cache  # the variant this render compiled/used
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
    S_ = fab.addon.effects.sat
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
        bs, bc = S_.box_sum_bruteforce(q, lo, hi)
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
