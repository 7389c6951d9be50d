"""Multi-scale hierarchy (addon/effects/unsharp/hierarchy.py, thesis ch. 4): levels against brute force, exactness at the dtype
limits, the GPU coordinate mapping (checked against a real texture() read), the sliding box mean ground truth."""
import importlib
import math

import numpy as np
import pytest
import bpy


@pytest.fixture(scope="module")
def H(fab):
    return importlib.import_module(fab.__name__ + ".addon.effects.unsharp.hierarchy")


def brute_level(a, k):
    """Loops: each level voxel = float64 mean of the voxels of its block present in the volume."""
    L = [math.ceil(n / k) for n in a.shape]
    out = np.zeros(L)
    for z in range(L[0]):
        for y in range(L[1]):
            for x in range(L[2]):
                out[z, y, x] = a[z * k:(z + 1) * k, y * k:(y + 1) * k, x * k:(x + 1) * k].astype(np.float64).mean()
    return out


def brute_sliding(a, k, pts):
    """Loops: trilinear interpolation, on the lattice of box centres a + (k-1)/2, of the mean of the voxels of
    each box a .. a+k-1 that lie inside the volume; points clamped to [0, n-1]."""
    res = []
    for p in pts:
        axes = []
        for ax in range(3):
            n = a.shape[ax]
            t = min(max(float(p[2 - ax]), 0.0), n - 1.0) - (k - 1) / 2
            a0 = math.floor(t)
            axes.append(((a0, 1 - (t - a0)), (a0 + 1, t - a0)))
        v = 0.0
        for z, wz in axes[0]:
            for y, wy in axes[1]:
                for x, wx in axes[2]:
                    w = wz * wy * wx
                    if w == 0:
                        continue
                    box = a[max(z, 0):max(z + k, 0), max(y, 0):max(y + k, 0), max(x, 0):max(x + k, 0)]
                    v += w * box.astype(np.float64).mean()
        res.append(v)
    return np.array(res)


SHAPES = [(7, 5, 3), (1, 1, 1), (1, 9, 1), (3, 1, 8), (13, 17, 11)]


# ------------------------------------------------------------------------------------------------ levels
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.int16, np.float32, np.bool_])
def test_levels_match_brute_force(H, dtype):
    rng = np.random.default_rng(0)
    for shape in SHAPES:
        if dtype == np.bool_:
            a = rng.random(shape) < 0.5
        elif dtype == np.float32:
            a = rng.normal(100, 1000, shape).astype(np.float32)
        else:
            info = np.iinfo(dtype)
            a = rng.integers(info.min, int(info.max) + 1, shape).astype(dtype)
        for k in (1, 2, 3, 4, 5, 6, 8, 16, 32):
            lv = H.level(a, k)
            ref = brute_level(a, k)
            assert lv.dtype == np.float32
            assert lv.shape == ref.shape == H.level_shape(shape, k) == tuple(math.ceil(n / k) for n in shape)
            # integer sums are exact, one float64 division, one rounding to float32: |err| <= 2^-24 |mean|
            tol = np.abs(ref) * 2.0 ** -24 + (1e-6 * np.abs(ref) if dtype == np.float32 else 0)
            assert np.all(np.abs(lv - ref) <= tol), (shape, k)


def test_k_larger_than_axes_gives_one_voxel(H):
    rng = np.random.default_rng(1)
    a = rng.integers(0, 65536, (7, 5, 3)).astype(np.uint16)
    lv = H.level(a, 8)
    assert lv.shape == (1, 1, 1)
    assert lv[0, 0, 0] == np.float32(a.astype(np.float64).mean())
    lv = H.level(a, 6)  # 6 > 5 and 3 but < 7: two blocks along z (6 + 1 voxels)
    assert lv.shape == (2, 1, 1)
    assert lv[1, 0, 0] == np.float32(a[6].astype(np.float64).mean())
    assert np.array_equal(H.block_counts(7, 6), [6, 1]) and np.array_equal(H.block_counts(3, 8), [3])


def test_constant_volume_is_exact(H):
    for value, dtype in ((12345, np.uint16), (65535, np.uint16), (-7, np.int16), (0.1, np.float32), (255, np.uint8)):
        for shape in ((7, 5, 3), (13, 17, 11), (33, 2, 65)):
            a = np.full(shape, value, dtype)
            for k in H.LEVELS:
                lv = H.level(a, k)
                assert np.all(lv == np.float32(value)), (value, shape, k)
            for k, lv in H.levels(a).items():
                assert np.all(lv == np.float32(value)), (value, shape, k)


def test_dtype_extremes_do_not_overflow(H):
    # uint16 max in every voxel: block sums of 512 (k=8), 32768 (k=32) and 64000 (k=40) voxels stay exact in
    # uint32 (65535 * 65537 = 2^32 - 1 is the limit); k=41 (68921 voxels) switches to uint64
    a = np.full((41, 40, 64), 65535, np.uint16)
    for k, acc in ((8, np.uint32), (32, np.uint32), (40, np.uint32), (41, np.uint64)):
        s, c = H.block_sums(a, k)
        assert s.dtype == acc, k
        assert np.array_equal(s, 65535 * c.astype(np.uint64)), k
        assert np.all(H.level(a, k) == 65535.0), k
    assert H.block_sums(a, 40)[0].max() == 65535 * 64000  # 4 194 240 000: within 2^32 - 1
    # 512-wide slab (the thesis's 512^2 slices) at the maximum, through both builds
    b = np.full((8, 512, 512), 65535, np.uint16)
    for k in (2, 32):
        assert np.all(H.level(b, k) == 65535.0) and np.all(H.level_via_sat(b, k) == 65535.0)
    assert all(np.all(v == 65535.0) for v in H.levels(b).values())
    # signed minimum, 32-bit maximum, 8-bit maximum
    assert np.all(H.level(np.full((33, 33, 33), -32768, np.int16), 32) == -32768.0)
    assert H.block_sums(np.full((4, 4, 4), 2 ** 32 - 1, np.uint32), 2)[0].dtype == np.uint64
    assert np.all(H.level(np.full((4, 4, 4), 2 ** 32 - 1, np.uint32), 2) == np.float32(2 ** 32 - 1))
    assert np.all(H.level(np.full((64, 64, 64), 255, np.uint8), 32) == 255.0)
    # 64-bit integers: exact while the actual values allow it, refused beyond
    assert np.all(H.level(np.full((4, 4, 4), 2 ** 59, np.int64), 2) == np.float32(2 ** 59))
    with pytest.raises(OverflowError):
        H.level(np.full((4, 4, 4), 2 ** 62, np.int64), 2)


def test_levels_composed_equal_direct(H):
    rng = np.random.default_rng(2)
    for a in (rng.integers(0, 65536, (37, 29, 71)).astype(np.uint16),
              rng.normal(0, 1, (37, 29, 71)).astype(np.float32)):
        got = H.levels(a)
        assert sorted(got) == list(H.LEVELS)
        for k in H.LEVELS:
            direct = H.level(a, k)
            if a.dtype == np.uint16:
                assert np.array_equal(got[k], direct), k  # integer sums: bit-identical
            else:
                assert np.allclose(got[k], direct, rtol=1e-6, atol=1e-7), k


def test_sat_build_equals_direct(H):
    rng = np.random.default_rng(3)
    a = rng.integers(0, 65536, (29, 18, 45)).astype(np.uint16)
    for k in H.LEVELS:
        assert np.array_equal(H.level_via_sat(a, k), H.level(a, k)), k
    with pytest.raises(ValueError, match="exceed"):
        H.level_via_sat(a, 41)
    with pytest.raises(TypeError):
        H.level_via_sat(a.astype(np.float32), 2)


def test_bad_arguments(H):
    a = np.zeros((4, 4, 4), np.uint16)
    for k in (0, -1, 2.5, True, float("nan")):
        with pytest.raises((ValueError, TypeError)):
            H.level(a, k)
    for bad in (np.zeros((4, 4)), np.zeros((0, 4, 4)), np.zeros((2, 2, 2), complex), np.array([["a"]])):
        with pytest.raises((ValueError, TypeError)):
            H.level(bad, 2)
    assert H.level(a, 2.0).shape == (2, 2, 2)  # an integral float is accepted


# ------------------------------------------------------------------------------------------------ GPU mapping
def test_uv_mapping_puts_block_centres_on_texel_centres(H):
    shape = (13, 17, 11)
    for k in (2, 3, 4, 5):
        Ls = H.level_shape(shape, k)
        off = H.level_centre_offset(k)
        assert off == (k - 1) / 2
        b = np.array([[0, 0, 0], [1, 2, 1], [Ls[2] - 1, Ls[1] - 1, Ls[0] - 1]], float)  # x, y, z
        p = b * k + off
        uv = H.level_uv(p, k, Ls)
        L = np.array(Ls[::-1], float)
        assert np.allclose(uv, (b + 0.5) / L, rtol=0, atol=1e-15)
        scale, offset = H.uv_scale(k, Ls)
        assert np.allclose(p * scale + offset, uv, rtol=0, atol=1e-15)


def test_level_trilinear_equals_render_reference(H, fab):
    reference = importlib.import_module(fab.__name__ + ".addon.render.reference")
    rng = np.random.default_rng(4)
    a = rng.integers(0, 65536, (13, 17, 11)).astype(np.uint16)
    for k in (2, 3, 5):
        lv = H.level(a, k)
        p = rng.uniform(-3, np.array(a.shape[::-1]) + 2, (500, 3))
        q = (p + 0.5) / k - 0.5  # texel coordinates of the level: texture() at uv = (p + 0.5) / (k L)
        assert np.allclose(H.level_trilinear(lv, k, p), reference.trilinear(lv.astype(np.float64), q),
                           rtol=0, atol=1e-9)


def test_level_read_is_exact_at_its_own_texel_centres(H):
    rng = np.random.default_rng(5)
    a = rng.integers(0, 65536, (20, 17, 13)).astype(np.uint16)
    for k in (2, 3, 4, 5, 6):
        full = [np.arange(n // k) for n in a.shape]
        zz, yy, xx = np.meshgrid(*full, indexing="ij")
        pts = np.stack([xx * k, yy * k, zz * k], -1).reshape(-1, 3) + (k - 1) / 2
        lv = H.level(a, k)
        read = H.level_trilinear(lv, k, pts)
        assert np.array_equal(read, lv[zz, yy, xx].ravel().astype(np.float64))
        truth = H.sliding_box_mean(a, k, pts)
        assert np.all(np.abs(read - truth) <= truth * 2.0 ** -24), k  # only the float32 rounding of the level


def test_partial_edge_block_shift_bound(H):
    rng = np.random.default_rng(6)
    for shape, k in (((1, 1, 13), 4), ((1, 1, 7), 6), ((11, 13, 7), 3), ((9, 10, 11), 4)):
        a = rng.integers(0, 65536, shape).astype(np.uint16)
        lv = H.level(a, k).astype(np.float64)
        fac = H.edge_shift_bound(shape, k)
        p = rng.uniform(-1, np.array(shape[::-1]), (4000, 3))
        d = np.abs(H.level_trilinear(lv, k, p) - H.level_trilinear(lv, k, p, shape, true_edge_centres=True))
        bound = 0.0
        for c, ax in enumerate((2, 1, 0)):  # x, y, z -> array axis
            if lv.shape[ax] >= 2:
                last = np.take(lv, -1, axis=ax) - np.take(lv, -2, axis=ax)
                bound += fac[c] * np.abs(last).max()
        assert d.max() <= bound + 1e-9, (shape, k)
    # tight in 1D: a step between the last two texels, read at the true centre of the partial block
    n, k = 13, 4  # blocks 4, 4, 4, 1: c = 1, factor (4 - 1) / 8
    a = np.zeros((1, 1, n), np.uint16)
    a[..., 12:] = 1000
    lv = H.level(a, k)
    assert H.edge_shift_bound(a.shape, k)[0] == 3 / 8
    p = np.array([[12.0, 0, 0]])  # true centre of the last block (voxel 12)
    gpu = H.level_trilinear(lv, k, p)[0]
    true = H.level_trilinear(lv, k, p, a.shape, true_edge_centres=True)[0]
    assert true == 1000.0 and abs(gpu - true) == pytest.approx(3 / 8 * 1000.0)
    assert H.edge_shift_bound((12, 12, 12), 4) == (0.0, 0.0, 0.0)  # k divides n: no shift
    assert H.edge_shift_bound((1, 1, 3), 4) == (0.0, 0.0, 0.0)  # one texel: nothing to interpolate


def test_texture_read_on_the_gpu_matches_level_trilinear(fab, H):
    """The mapping uv = (p + 0.5) / (k L) through a real texture() read (R32F 3D, LINEAR, clamp-to-edge), drawn
    with the engine's own pass helpers (render/gpu_util)."""
    from helpers import in_gpu_context
    gu = fab.addon.render.gpu_util
    rng = np.random.default_rng(7)
    a = rng.integers(0, 65536, (13, 11, 9)).astype(np.uint16)
    k = 3
    lv = H.level(a, k)  # (5, 4, 3): partial last blocks on every axis
    W = Hh = 64
    p = rng.uniform(-2, np.array(a.shape[::-1]) + 1, (Hh, W, 3))
    p[0, :27] = np.stack(np.meshgrid(*[np.arange(3) * k + 1.0] * 3, indexing="ij"), -1).reshape(-1, 3)
    scale, offset = H.uv_scale(k, lv.shape)
    src = f"""
    void main() {{
      vec3 p = texelFetch(u_pts, ivec2(gl_FragCoord.xy), 0).xyz;
      vec3 uv = p * vec3({', '.join(repr(float(v)) for v in scale)}) + vec3({', '.join(repr(float(v)) for v in offset)});
      out_color = vec4(texture(u_level, uv).r, 0.0, 0.0, 1.0);
    }}"""

    def draw(_):
        pts = gu.texture_2d(np.concatenate([p, np.zeros((Hh, W, 1))], -1))
        tex = gu.texture_3d(lv, fmt="R32F")
        # (on bpy 5.1+ a pass without push constants put the last-bound texture in the first sampler's unit as
        # well: a 2D texture in a 3D sampler drew nothing; gpu_util.draw_pass binds the first sampler last)
        sh = gu.pass_shader("test_level_read", src, [("FLOAT_3D", "u_level"), ("FLOAT_2D", "u_pts")],
                            [("VEC4", "out_color")])
        out = gu.new_target(W, Hh, "RGBA32F")
        gu.draw_pass(sh, (out,), samplers={"u_pts": pts, "u_level": tex})
        return gu.read(out)

    got = in_gpu_context(draw)[..., 0].astype(np.float64)
    want = H.level_trilinear(lv, k, p.astype(np.float32).astype(np.float64))
    err = np.abs(got - want)
    spread = float(lv.max() - lv.min())
    print(f"GPU texture() vs level_trilinear: max {err.max():.3g} = {err.max() / spread:.2e} of the level's range")
    centres = lv[:3, :3, :3].transpose(2, 1, 0).reshape(-1).astype(np.float64)  # p[0, :27] sit on texel centres
    print(f"  at texel centres: max {np.abs(got[0, :27] - centres).max():.3g}")
    assert np.abs(got[0, :27] - centres).max() <= 1e-6 * spread
    # filter-weight quantisation on GPUs: at most 3 * 2^-9 of the largest neighbour difference (documented)
    assert err.max() <= 3 * 2.0 ** -9 * spread


# ------------------------------------------------------------------------------------------------ sliding mean
@pytest.mark.parametrize("dtype", [np.uint16, np.int16, np.float32])
def test_sliding_box_mean_matches_brute_force(H, dtype):
    rng = np.random.default_rng(8)
    for shape in ((7, 5, 3), (1, 4, 1), (9, 8, 10)):
        lo = 0 if dtype == np.uint16 else -1000
        a = rng.integers(lo, 60000 if dtype == np.uint16 else 1000, shape).astype(dtype)
        for k in (1, 2, 3, 4, 5, 8):
            p = rng.uniform(-2, np.array(shape[::-1]) + 1, (120, 3))
            p[:30] = np.round(p[:30])  # voxel centres
            p[30:45] = np.round(p[30:45]) + 0.5  # voxel corners
            got = H.sliding_box_mean(a, k, p)
            want = brute_sliding(a, k, p)
            assert np.abs(got - want).max() <= 1e-9 * max(1.0, np.abs(want).max()), (shape, k)


def test_sliding_box_mean_tables(H):
    rng = np.random.default_rng(9)
    a16 = rng.integers(0, 65536, (12, 11, 10)).astype(np.uint16)
    assert H.sliding_table(a16, 32)[1] == "u32"  # 32^3 * 65535 < 2^32: the project's exact uint32 SAT
    assert H.sliding_table(a16, 41)[1] == "u32"  # a box cannot hold more than the volume's 1320 voxels
    big16 = np.zeros((42, 42, 42), np.uint16)
    assert H.sliding_table(big16, 40)[1] == "u32"
    assert H.sliding_table(big16, 41)[1] == "i64"  # 41^3 * 65535 > 2^32 - 1: int64 table
    assert H.sliding_table(a16.astype(np.int16), 3)[1] == "i64"
    assert H.sliding_table(a16.astype(np.float32), 3)[1] == "f64"
    # uint16 max everywhere: the mean is exact for every k, also on the uint32 path where the table wraps
    big = np.full((40, 40, 40), 65535, np.uint16)
    p = rng.uniform(0, 39, (200, 3))
    for k in (2, 32, 40, 41):
        assert np.all(H.sliding_box_mean(big, k, p) == 65535.0), k
    # a reused table gives the same numbers
    tab = H.sliding_table(a16, 4)
    assert np.array_equal(H.sliding_box_mean(a16, 4, p, table=tab), H.sliding_box_mean(a16, 4, p))


def test_sliding_float_table_error_bound(H):
    """float64 SAT of float32 data: |error of a box mean| <= 24 n_max N 2^-53 max|x| / count (docs). Data over
    12 decades so that the float64 prefix sums really round (float32 data of one magnitude sums exactly)."""
    rng = np.random.default_rng(10)
    a = (10.0 ** rng.uniform(-6, 6, (30, 31, 32)) * rng.choice([-1, 1], (30, 31, 32))).astype(np.float32)
    for k in (1, 2, 5):
        p = rng.uniform(0, 29, (150, 3))
        err = np.abs(H.sliding_box_mean(a, k, p) - brute_sliding(a, k, p))
        bound = 24 * 32 * a.size * 2.0 ** -53 * float(np.abs(a).max())  # count >= 1
        assert err.max() <= bound, (k, err.max(), bound)
        print(f"float64 SAT, k={k}: max error {err.max():.2e} (bound {bound:.2e})")


# ------------------------------------------------------------------------------------------------ memory
def test_memory_fractions(H):
    shape = (512, 512, 512)
    assert H.level_shape(shape, 3) == (171, 171, 171)
    f16 = H.memory_fraction(shape, (2, 3), itemsize=2)
    f32 = H.memory_fraction(shape, (2, 3), itemsize=4)
    assert f16 == pytest.approx((256 ** 3 + 171 ** 3) / 512 ** 3)  # 0.16225
    assert f16 < 1 / 6  # the thesis's claim (4.3), at 16 bits per level voxel
    assert f32 == pytest.approx(2 * f16) and f32 > 1 / 6  # float32 levels cost twice that
    assert H.level_bytes(shape, 2, 4) == 256 ** 3 * 4
    assert H.memory_fraction((256, 256, 256), (2,), 2) == pytest.approx(1 / 8)
