"""On-demand region growing for adaptive cross-sections (addon/effects/clip/grow.py, thesis ch. 7.1-7.3): against a
pure-Python BFS, incremental slabs, labels never overwritten, the voxel budget, the TF density range."""
import importlib
import math
import time
from collections import deque

import numpy as np
import pytest


@pytest.fixture(scope="module")
def R(fab):
    return importlib.import_module(fab.__name__ + ".addon.effects.clip.grow")


def mm_distance(M, p0, n):
    """Independent geometry for the brute force: map voxel centres and the plane to mm, perpendicular distance."""
    M = np.asarray(M, float)
    nm = np.linalg.solve(M.T, np.asarray(n, float) / np.linalg.norm(n))
    nm /= np.linalg.norm(nm)
    x0 = M @ np.asarray(p0, float)
    return lambda i, j, k: float(nm @ (M @ np.array([i, j, k], float) - x0))


def passable_neighbours(dens, labels, ijk, lo, hi, skip):
    """The face neighbours (x, y, z) of voxel ``ijk`` inside the grid, not in ``skip``, with label 0 and
    lo <= density <= hi (the growth's passable voxels)."""
    nz, ny, nx = dens.shape
    i, j, k = ijk
    for di, dj, dk in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
        a, b, c = i + di, j + dj, k + dk
        if not (0 <= a < nx and 0 <= b < ny and 0 <= c < nz) or (a, b, c) in skip:
            continue
        if labels[c, b, a] == 0 and lo <= dens[c, b, a] <= hi:
            yield a, b, c


def brute_region(dens, labels, seed_ijk, lo, hi, dist, d):
    """Pure-Python deque BFS of Props. 1-3: face-connected, label 0, lo <= density <= hi, 0 < dist <= d. A seed on
    the kept side (dist <= 0) starts the search but is not part of the region; a seed beyond d gives nothing."""
    i, j, k = seed_ijk
    sd = dist(i, j, k)
    out = set()
    if sd > 0:
        if sd > d:
            return out
        out.add((i, j, k))
    seen = {(i, j, k)}
    q = deque([(i, j, k)])
    while q:
        for a, b, c in passable_neighbours(dens, labels, q.popleft(), lo, hi, seen):
            if not 0 < dist(a, b, c) <= d:
                continue
            seen.add((a, b, c))
            out.add((a, b, c))
            q.append((a, b, c))
    return out


def labelled(lab, sid):
    k, j, i = np.nonzero(lab == sid)
    return set(zip(i.tolist(), j.tolist(), k.tolist()))


def random_case(rng, oblique=True, aniso=True):
    shape = tuple(int(v) for v in rng.integers(4, 15, 3))
    dens = rng.integers(0, 10, shape).astype(np.uint16)
    lab = np.zeros(shape, np.uint8)
    lab[rng.random(shape) < 0.05] = 3
    if oblique:
        n = rng.normal(size=3)
    else:
        n = np.zeros(3)
        n[rng.integers(0, 3)] = rng.choice([-1.0, 1.0])
    p0 = rng.uniform(0, np.array(shape[::-1]) - 1)
    if aniso:
        M = np.diag(rng.uniform(0.4, 2.5, 3))
        if rng.random() < 0.5:
            M[0, 1] = rng.uniform(-0.3, 0.3)  # sheared voxels
    else:
        M = np.eye(3)
    return dens, lab, n, p0, M


def seeded_case(R, rng, oblique, aniso):
    """A random case with a seed voxel the growth may start from (unlabelled, density in 0..6, not deeper than
    a voxel diagonal on the kept side): (dens, lab, lab0, n, p0, M, seed, dist), or None for a seed that is not."""
    dens, lab, n, p0, M = random_case(rng, oblique, aniso)
    nz, ny, nx = dens.shape
    seed = (int(rng.integers(0, nx)), int(rng.integers(0, ny)), int(rng.integers(0, nz)))
    if lab[seed[::-1]] or not dens[seed[::-1]] <= 6:
        return None
    dist = mm_distance(M, p0, n)
    if dist(*seed) <= -R.voxel_diagonal_mm(M):
        return None
    return dens, lab, lab.copy(), n, p0, M, seed, dist


# ------------------------------------------------------------------------------------------------ growth vs BFS
@pytest.mark.parametrize("oblique,aniso", [(False, False), (True, False), (False, True), (True, True)])
def test_growth_matches_brute_force_bfs(R, oblique, aniso):
    rng = np.random.default_rng(100 + 2 * oblique + aniso)
    done = 0
    while done < 12:
        case = seeded_case(R, rng, oblique, aniso)
        if case is None:
            continue
        dens, lab, lab0, n, p0, M, seed, dist = case
        g = R.RegionGrower(dens, lab, seed, (0, 6), p0, n, 5, index_to_mm=M)
        assert g.plane_distance(seed) == pytest.approx(dist(*seed), abs=1e-6)
        for d in sorted(rng.uniform(0.1, 12, 4)) + [1e9]:
            r = g.grow_to(d)
            want = brute_region(dens, lab0, seed, 0, 6, dist, d)
            assert labelled(lab, 5) == want, (done, d)
            assert np.array_equal(lab[lab0 != 0], lab0[lab0 != 0])  # never overwritten
            assert r.total == len(want)
        done += 1


def brute_rim(dens, labels, path, lo, hi, dist, d, h):
    """The rim of a brute-force path: passable voxels (label 0, density in range) face-adjacent to it with
    -h < dist <= 0 or d < dist <= d + h."""
    out = set()
    for v in path:
        for a, b, c in passable_neighbours(dens, labels, v, lo, hi, path):
            x = dist(a, b, c)
            if -h < x <= 0 or d < x <= d + h:
                out.add((a, b, c))
    return out


@pytest.mark.parametrize("oblique,aniso", [(True, False), (True, True)])
def test_rim_growth_matches_brute_force_and_grows_on(R, oblique, aniso):
    """With a rim (the cuts' half voxel diagonal, issue 20): grown voxels = the brute-force path through
    0 < dist <= d plus its rim, after every call of an increasing series (the far rim of one call continues the
    path in the next), and the rim never connects (a path voxel is always one the plain BFS reaches)."""
    rng = np.random.default_rng(300 + 2 * oblique + aniso)
    done = rims = 0
    while done < 12:
        case = seeded_case(R, rng, oblique, aniso)
        if case is None:
            continue
        dens, lab, lab0, n, p0, M, seed, dist = case
        h = 0.5 * R.voxel_diagonal_mm(M)
        g = R.RegionGrower(dens, lab, seed, (0, 6), p0, n, 5, index_to_mm=M, rim_mm=h)
        total = 0
        for d in sorted(rng.uniform(0.1, 9, 4)):
            r = g.grow_to(d)
            path = brute_region(dens, lab0, seed, 0, 6, dist, d)
            want = path | brute_rim(dens, lab0, path, 0, 6, dist, d, h) if path else set()
            assert labelled(lab, 5) == want, (done, d, len(labelled(lab, 5)), len(want))
            total += r.added
            assert r.total == total == len(want)
            rims += len(want) - len(path)
        done += 1
    assert rims > 0


def test_plane_parallel_to_an_axis_grows_whole_slices(R):
    dens = np.full((12, 6, 7), 5, np.int16)
    lab = np.zeros(dens.shape, np.int32)
    g = R.RegionGrower(dens, lab, (3, 2, 5), (5, 5), (0, 0, 4.5), (0, 0, 1), 9)
    r = g.grow_to(3.0)  # slices z = 5, 6, 7 at 0.5, 1.5, 2.5 mm
    assert np.array_equal(np.nonzero((lab == 9).any(axis=(1, 2)))[0], [5, 6, 7])
    assert (lab[5:8] == 9).all() and r.added == 3 * 6 * 7
    assert r.bbox == ((5, 0, 0), (8, 6, 7))
    # anisotropic: 2 mm slices -> 3 mm reaches the slices at 1 mm and 3 mm (exactly at d is included)
    lab2 = np.zeros(dens.shape, np.uint8)
    g2 = R.RegionGrower(dens, lab2, (3, 2, 5), (5, 5), (0, 0, 4.5), (0, 0, 1), 1, index_to_mm=np.diag([1, 1, 2.0]))
    assert g2.plane_distance((0, 0, 5)) == 1.0 and g2.plane_distance((0, 0, 6)) == 3.0
    g2.grow_to(3.0)
    assert np.array_equal(np.nonzero((lab2 == 1).any(axis=(1, 2)))[0], [5, 6])
    assert g2.voxel_diagonal == pytest.approx(math.sqrt(6)) and g2.slab == pytest.approx(2 * math.sqrt(6))


def test_incremental_growth_equals_one_growth(R):
    rng = np.random.default_rng(7)
    dens = (rng.random((40, 36, 44)) < 0.72).astype(np.uint16) * 100
    n = np.array([0.3, -0.2, 1.0])
    M = np.diag([0.8, 0.8, 1.5])
    seed = (22, 18, 12)
    dens[seed[::-1]] = 100
    labs = []
    for steps in ([5.0, 9.0, 23.0], [23.0]):
        lab = np.zeros(dens.shape, np.uint8)
        g = R.RegionGrower(dens, lab, seed, (50, 150), (22, 18, 11.6), n, 1, index_to_mm=M)
        seen = set()
        for d in steps:
            r = g.grow_to(d)
            idx = set(r.indices.tolist())
            assert len(idx) == r.indices.size and not (idx & seen)  # only new voxels, each once
            assert np.all(lab.reshape(-1)[r.indices] == 1)
            seen |= idx
        assert seen == set(np.flatnonzero(lab == 1).tolist())
        labs.append(lab)
    assert np.array_equal(labs[0], labs[1]) and (labs[0] == 1).sum() > 1000
    # one slab per call (what an interactive drag does) reaches the same labels
    lab = np.zeros(dens.shape, np.uint8)
    g = R.RegionGrower(dens, lab, seed, (50, 150), (22, 18, 11.6), n, 1, index_to_mm=M)
    calls = 0
    while True:
        r = g.grow_to(23.0, max_slabs=1)
        calls += 1
        assert r.slabs <= 1
        if r.done:
            break
    assert np.array_equal(lab, labs[0]) and calls >= int(23.0 / g.slab)
    # growing less than what is grown changes nothing
    r = g.grow_to(10.0)
    assert r.added == 0 and r.limit == 23.0 and np.array_equal(lab, labs[0])


def test_labels_are_never_overwritten_and_a_labelled_seed_is_refused(R, FabricaError):
    dens = np.full((10, 10, 10), 7, np.uint16)
    lab = np.zeros(dens.shape, np.uint16)
    lab[:, :, 5] = 2  # a wall of another structure, same density
    before = lab.copy()
    g = R.RegionGrower(dens, lab, (2, 5, 5), (7, 7), (0, 0, -0.5), (0, 0, 1), 3)
    g.grow_to(100)
    assert np.array_equal(lab[before == 2], before[before == 2])
    assert (lab[:, :, :5] == 3).all() and not (lab[:, :, 6:] == 3).any()  # the wall separates
    with pytest.raises(FabricaError, match="already belongs to structure 2"):
        R.RegionGrower(dens, lab, (5, 5, 5), (7, 7), (0, 0, -0.5), (0, 0, 1), 4)
    # voxels another structure takes between two calls are skipped
    lab2 = np.zeros(dens.shape, np.uint8)
    g2 = R.RegionGrower(dens, lab2, (2, 5, 1), (7, 7), (0, 0, 0.5), (0, 0, 1), 1)
    g2.grow_to(2.0)
    lab2[4] = 9
    g2.grow_to(100)
    assert (lab2[4] == 9).all() and (lab2[3] == 1).all() and not (lab2[5:] == 1).any()


def test_budget_exceeded_leaves_labels_as_before(R, FabricaError):
    dens = np.full((30, 30, 30), 1, np.uint8)
    lab = np.zeros(dens.shape, np.uint8)
    lab[0, 0, 0] = 7
    g = R.RegionGrower(dens, lab, (15, 15, 1), (1, 1), (0, 0, 0.5), (0, 0, 1), 2, budget=5000)
    r = g.grow_to(4.0)  # 4 slices of 900
    assert r.added == 3600
    snap = lab.copy()
    front = g.front_size
    with pytest.raises(FabricaError, match="budget") as e:
        g.grow_to(20.0)  # 16 more slices of 900 > 5000 in one call
    assert "nothing was changed" in str(e.value)
    assert np.array_equal(lab, snap) and g.limit == 4.0 and g.front_size == front
    r = g.grow_to(9.0)  # within the budget: continues from the restored front
    assert r.added == 4500 and (lab[5:10] == 2).all()
    g.budget = None
    g.grow_to(1e9)
    fresh = np.zeros(dens.shape, np.uint8)
    fresh[0, 0, 0] = 7
    R.RegionGrower(dens, fresh, (15, 15, 1), (1, 1), (0, 0, 0.5), (0, 0, 1), 2).grow_to(1e9)
    assert np.array_equal(lab, fresh)
    # a budget hit inside the very first call: nothing at all changes
    lab3 = np.zeros(dens.shape, np.uint8)
    g3 = R.RegionGrower(dens, lab3, (15, 15, 1), (1, 1), (0, 0, 0.5), (0, 0, 1), 2, budget=899)
    with pytest.raises(FabricaError):
        g3.grow_to(1.0)  # one slice is 900 voxels
    assert not lab3.any()


def test_kept_side_is_not_a_connection(R):
    # a U: two arms in the editing region joined only by a bar below the plane (z < 3.5)
    dens = np.zeros((12, 5, 12), np.uint16)
    dens[:, :, 1:3] = 10
    dens[:, :, 8:10] = 10
    dens[1:3, :, 1:10] = 10
    lab = np.zeros(dens.shape, np.uint8)
    g = R.RegionGrower(dens, lab, (1, 2, 4), (10, 10), (0, 0, 3.5), (0, 0, 1), 1)
    g.grow_to(1e9)
    assert (lab[4:, :, 1:3] == 1).all() and not lab[:, :, 8:10].any() and not lab[:4].any()
    # ... while a bar inside the editing region does join them
    dens[6, :, 1:10] = 10
    lab[:] = 0
    R.RegionGrower(dens, lab, (1, 2, 4), (10, 10), (0, 0, 3.5), (0, 0, 1), 1).grow_to(1e9)
    assert (lab[4:, :, 8:10] == 1).all()


def test_seed_on_the_kept_side_and_far_seeds(R, FabricaError):
    dens = np.full((10, 10, 10), 1, np.uint16)
    lab = np.zeros(dens.shape, np.uint8)
    g = R.RegionGrower(dens, lab, (5.2, 4.9, 5.1), (1, 1), (0, 0, 5.3), (0, 0, 1), 1)
    assert g.seed_ijk == (5, 5, 5) and g.seed_distance == pytest.approx(-0.3, abs=1e-9)
    r = g.grow_to(1.0)
    assert lab[5, 5, 5] == 0 and (lab[6] == 1).all() and r.added == 100  # starts at the seed's neighbour
    with pytest.raises(FabricaError, match="kept side"):
        R.RegionGrower(dens, np.zeros_like(lab), (5, 5, 2), (1, 1), (0, 0, 5.3), (0, 0, 1), 1)
    with pytest.raises(FabricaError, match="outside the volume"):
        R.RegionGrower(dens, np.zeros_like(lab), (5, 5, 10), (1, 1), (0, 0, 5.3), (0, 0, 1), 1)
    # a seed deep in the editing region waits until the limit reaches it (empty slabs are skipped)
    lab = np.zeros(dens.shape, np.uint8)
    g = R.RegionGrower(dens, lab, (5, 5, 9), (1, 1), (0, 0, 0.5), (0, 0, 1), 1, slab_mm=1.0)
    assert g.grow_to(5.0).added == 0 and not lab.any()
    r = g.grow_to(8.5)
    assert r.slabs == 1 and (lab[9] == 1).all() and (lab[1:9] == 1).all() and not lab[0].any()


def test_seed_in_air_and_out_of_range(R, FabricaError):
    lut = np.zeros(256)
    lut[100:200] = 0.5
    with pytest.raises(FabricaError, match="in air"):
        R.tf_density_range(lut, (0, 1000), 0, 1000, 100.0)
    dens = np.full((4, 4, 4), 3, np.uint16)
    with pytest.raises(FabricaError, match="outside the material's range"):
        R.RegionGrower(dens, np.zeros(dens.shape, np.uint8), (1, 1, 1), (5, 9), (0, 0, 0.5), (0, 0, 1), 1)


def test_result_fields_and_order(R):
    rng = np.random.default_rng(3)
    dens = (rng.random((20, 22, 24)) < 0.8).astype(np.uint16)
    dens[10, 11, 12] = 1
    lab = np.zeros(dens.shape, np.uint8)
    g = R.RegionGrower(dens, lab, (12, 11, 10), (1, 1), (12, 11, 9.7), (0.1, 0.2, 1), 4)
    r = g.grow_to(6.0)
    kk, jj, ii = np.unravel_index(r.indices, dens.shape)
    assert r.bbox == ((kk.min(), jj.min(), ii.min()), (kk.max() + 1, jj.max() + 1, ii.max() + 1))
    assert r.limit == 6.0 and r.done and not r.exhausted and r.slabs == math.ceil(6.0 / g.slab)
    r2 = g.grow_to(1e9)
    assert r2.exhausted and g.front_size == 0 and r2.total == r.added + r2.added
    assert g.grow_to(2e9).added == 0 and g.grow_to(1e300).added == 0 and g.grow_to(math.inf).added == 0
    # an unbounded first call grows the whole connected region
    lab2 = np.zeros(dens.shape, np.uint8)
    r3 = R.RegionGrower(dens, lab2, (12, 11, 10), (1, 1), (12, 11, 9.7), (0.1, 0.2, 1), 4).grow_to(math.inf)
    assert r3.exhausted and np.array_equal(lab2, lab)


def test_density_bounds_are_exact_in_the_data_type(R):
    # float32 data, float64 bounds: 0.1f > 0.1 is in, the float32 below it is out; 0.3f > 0.3 is out, the one
    # below it in. Row 0 is a passable spine so every test voxel (row 1) touches the region.
    f = np.float32
    vals = [f(0.1), np.nextafter(f(0.1), f(0)), np.nextafter(f(0.3), f(0)), f(0.3)]
    dens = np.array([[[f(0.2)] * 4, vals]], f)
    lab = np.zeros(dens.shape, np.uint8)
    R.RegionGrower(dens, lab, (0, 0, 0), (0.1, 0.3), (0, 0, -0.5), (0, 0, 1), 1).grow_to(10)
    want = [int(0.1 <= float(v) <= 0.3) for v in vals]  # float64 comparisons
    assert want == [1, 0, 1, 0] and lab[0, 1].tolist() == want and lab[0, 0].tolist() == [1] * 4
    # integer data: fractional bounds round inwards; a range beyond the dtype finds nothing but the error
    di = np.array([[[-3, -2, -1, 0, 1]]], np.int16)
    lab = np.zeros(di.shape, np.uint8)
    R.RegionGrower(di, lab, (1, 0, 0), (-2.5, 0.5), (0, 0, -0.5), (0, 0, 1), 1).grow_to(10)
    assert lab.ravel().tolist() == [0, 1, 1, 1, 0]


def test_first_free_id(R, FabricaError):
    assert R.first_free_id(np.zeros((2, 2, 2), np.uint8)) == 1
    assert R.first_free_id(np.array([0, 1, 2, 4, 4], np.int32)) == 3
    assert R.first_free_id(np.array([-5, 1, 2], np.int16)) == 3
    assert R.first_free_id(np.array([1, 2 ** 30], np.int64)) == 2
    assert R.first_free_id(np.array([0, 1, 2, 3], np.int64) + np.array([0, 0, 0, 2 ** 40])) == 3
    with pytest.raises(FabricaError, match="No free structure id"):
        R.first_free_id(np.arange(256, dtype=np.uint8))


def test_bad_arguments(R, FabricaError):
    dens = np.ones((4, 4, 4), np.uint16)
    ok = dict(seed_xyz=(1, 1, 1), density_range=(1, 1), plane_point=(0, 0, 0.5), plane_normal=(0, 0, 1),
              structure_id=1)
    for labels in (np.zeros((4, 4, 4), np.float32), np.zeros((4, 4, 5), np.uint8),
                   np.zeros((4, 4, 8), np.uint8)[:, :, ::2]):
        with pytest.raises(ValueError):
            R.RegionGrower(dens, labels, **ok)
    lab = np.zeros((4, 4, 4), np.uint8)
    for bad, match in ((dict(index_to_mm=np.diag([1, 0, 1])), "singular"), (dict(plane_normal=(0, 0, 0)), "normal"),
                       (dict(structure_id=256), "does not fit"), (dict(density_range=(2, 1)), "Empty density"),
                       (dict(slab_mm=0.0), "Slab"), (dict(seed_xyz=(np.nan, 0, 0)), "finite"),
                       (dict(index_to_mm=np.full((3, 3), np.inf)), "finite")):
        with pytest.raises(FabricaError, match=match):
            R.RegionGrower(dens, lab, **{**ok, **bad})
    g = R.RegionGrower(dens, lab, **ok)
    with pytest.raises(ValueError):
        g.grow_to(float("nan"))
    assert g.grow_to(-5).added == 0 and g.grow_to(0).added == 0


# ------------------------------------------------------------------------------------------------ TF range
def render_alpha(fab, lut, window, vmin, vmax, x):
    """Opacity as the renderer classifies data values x (render.desc.tf_mapping + reference.lut_lookup)."""
    desc = importlib.import_module(fab.__name__ + ".addon.render.desc")
    ref = importlib.import_module(fab.__name__ + ".addon.render.reference")
    tfs, tfo = desc.tf_mapping(vmin, vmax, window)
    v = (np.asarray(x, float) - vmin) / (vmax - vmin) if vmax > vmin else np.zeros_like(x, dtype=float)
    rgba = np.zeros((len(lut), 4))
    rgba[:, 3] = lut
    return ref.lut_lookup(rgba, v * tfs + tfo)[..., 3]


def check_maximal(fab, R, lut, window, vmin, vmax, seed):
    lo, hi = R.tf_density_range(lut, window, vmin, vmax, seed)
    assert vmin <= lo <= seed <= hi <= vmax
    span = vmax - vmin
    inside = np.linspace(lo, hi, 2001)[1:-1]
    assert np.all(render_alpha(fab, lut, window, vmin, vmax, inside) > 0)  # opaque throughout
    # the opacity reaches 0 right at each end (a zero LUT entry; beyond it may rise again), or the end is the data's
    for end, out in ((lo, np.nextafter(lo, -np.inf)), (hi, np.nextafter(hi, np.inf))):
        if vmin <= out <= vmax:
            assert render_alpha(fab, lut, window, vmin, vmax, [out])[0] <= 1e-9 * np.max(lut), (end, out)
        else:
            assert end in (vmin, vmax)
    assert render_alpha(fab, lut, window, vmin, vmax, [lo + 1e-6 * span, hi - 1e-6 * span]).min() > 0
    return lo, hi


def test_tf_density_range_is_the_maximal_opaque_interval(fab, R):
    tf = importlib.import_module(fab.__name__ + ".addon.tf")
    stops = [(0.0, (0, 0, 0, 0)), (0.30, (1, 0, 0, 0)), (0.40, (1, 0, 0, 0.6)), (0.55, (1, 1, 1, 0.6)),
             (0.62, (1, 1, 1, 0.0)), (0.75, (1, 1, 1, 0.0)), (0.8, (1, 1, 1, 0.9)), (1.0, (1, 1, 1, 1.0))]
    lut = tf.lut_from_stops(stops)[:, 3]  # 256 entries, as the renderer samples the ramp
    vmin, vmax, window = -1024.0, 3071.0, (-500.0, 2500.0)
    lo, hi = check_maximal(fab, R, lut, window, vmin, vmax, 700.0)  # in the first bump
    x = lambda u: window[0] + u * (window[1] - window[0])  # noqa: E731
    assert x(0.29) < lo < x(0.31) and x(0.61) < hi < x(0.63)
    lo, hi = check_maximal(fab, R, lut, window, vmin, vmax, 2600.0)  # opaque up to the window's end and beyond
    assert hi == vmax and x(0.74) < lo < x(0.76)
    # inverted window (w1 < w0), opaque below the window start
    lo, hi = check_maximal(fab, R, lut[::-1].copy(), (2500.0, -500.0), vmin, vmax, 2600.0)
    assert hi == vmax
    lut2 = np.ones(16)
    lut2[8] = 0
    assert check_maximal(fab, R, lut2, (0, 1500), vmin, vmax, -1000.0)[0] == vmin
    # a zero-width window is a step at w0 (as tf_mapping treats it); a 1-entry LUT is one constant
    step = np.array([0.0, 1.0])
    assert R.tf_density_range(step, (100.0, 100.0), 0.0, 200.0, 150.0) == (pytest.approx(100.0), 200.0)
    assert R.tf_density_range(np.array([0.3]), (0, 1), -5.0, 5.0, 1.0) == (-5.0, 5.0)
    # a seed exactly on a zero entry is in air; right next to it it is not
    lut3 = np.array([1.0, 0.0, 1.0])
    with pytest.raises(Exception, match="in air"):
        R.tf_density_range(lut3, (0, 2), 0, 2, 1.0)
    lo, hi = R.tf_density_range(lut3, (0, 2), 0, 2, 1.5)
    assert lo == np.nextafter(1.0, 2.0) and hi == 2.0


def test_tf_density_range_bad_input(R):
    with pytest.raises(ValueError):
        R.tf_density_range(np.array([np.nan, 1.0]), (0, 1), 0, 1, 0.5)
    with pytest.raises(ValueError):
        R.tf_density_range(np.ones(4), (0, 1), 0, 1, 2.0)  # seed outside the data
    with pytest.raises(ValueError):
        R.tf_density_range(np.ones(4), (0, 1), 1, 0, 0.5)  # vmin > vmax
    with pytest.raises(ValueError):
        R.tf_density_range(np.array([]), (0, 1), 0, 1, 0.5)
    assert R.tf_density_range(np.ones(4), (0, 1), 5.0, 5.0, 5.0) == (5.0, 5.0)  # constant volume


# ------------------------------------------------------------------------------------------------ speed (sanity)
def test_speed_sanity(R):
    """~1M voxels in one call: the count is exact (the time is printed; the measured numbers are in
    docs/numerics.md and the xsection bench, no timed assert)."""
    dens = np.full((8, 512, 512), 100, np.uint16)
    lab = np.zeros(dens.shape, np.uint8)
    lab.fill(0)
    g = R.RegionGrower(dens, lab, (256, 256, 1), (50, 150), (0, 0, 0.5), (0, 0, 1), 1)
    t = time.perf_counter()
    r = g.grow_to(4.0)
    dt = time.perf_counter() - t
    print(f"{r.added} voxels (4 slices of 512^2) in {dt:.3f} s")
    assert r.added == 4 * 512 * 512 and r.total == r.added and r.done
