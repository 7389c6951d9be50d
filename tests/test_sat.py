"""Exact uint32 summed-area tables (addon/lib/sat.py, gpu_shaders/lib/sat*.glsl; the oracle tests/oracles/sat.py):
bounds, exactness, GPU build."""
import importlib
import time

import numpy as np
import pytest

import bpy

from oracles import sat as sat_oracle


@pytest.fixture(scope="module")
def sat(fab):
    # nothing else may import the module yet: import it from the installed package (fab.addon.lib.sat)
    return importlib.import_module(fab.__name__ + ".addon.lib.sat")


def random_boxes(rng, shape, n, max_extent, margin=4):
    """Boxes [lo, hi) of random size, many crossing the borders (clamped) and some empty/inverted."""
    shape = np.asarray(shape)
    lo = rng.integers(-margin, shape + margin, (n, len(shape)))
    hi = lo + rng.integers(-2, np.asarray(max_extent) + 1, (n, len(shape)))
    return lo, hi


# ------------------------------------------------------------------------------------------------ bounds
def test_bounds_numbers(sat):
    assert sat.max_box_voxels(16) == 65537
    assert sat.max_box_voxels(12) == 1048832
    assert sat.max_box_voxels(8) == 16843009
    assert sat.max_box_voxels(1) == 2**32 - 1
    for b in range(1, 33):  # the defining property: the bound's worst sum fits, one more voxel does not
        m = sat.max_box_voxels(b)
        assert m * (2**b - 1) <= 2**32 - 1 < (m + 1) * (2**b - 1)
    assert 40**3 <= sat.max_box_voxels(16) < 41**3
    assert 101**3 <= sat.max_box_voxels(12) < 102**3
    assert sat.choose_bits((40, 40, 40)) == 16
    assert sat.choose_bits((41, 41, 41)) == 15
    assert sat.choose_bits((101, 101, 101)) == 12
    assert sat.choose_bits((51, 51, 51), max_bits=12) == 12
    assert sat.choose_bits(65537) == 16 and sat.choose_bits(65538) == 15


def test_beyond_bound_is_refused(sat, FabricaError):
    sat.check_box((40, 40, 40), 16)
    with pytest.raises(FabricaError, match="too large"):
        sat.check_box((41, 41, 41), 16)
    with pytest.raises(FabricaError, match="at most 16843009 voxels"):
        sat.choose_bits((257, 257, 257))  # beyond even the 8-bit minimum
    # box_sum3d(bits=...) checks the largest (clamped) box it is asked for
    q = np.zeros((50, 50, 50), np.uint32)
    S = sat.sat3d_uint32(q)
    sat.box_sum3d(S, [0, 0, 0], [40, 40, 40], bits=16)
    with pytest.raises(FabricaError):
        sat.box_sum3d(S, [[0, 0, 0], [0, 0, 0]], [[2, 2, 2], [41, 41, 41]], bits=16)
    sat.box_sum3d(S, [-30, -30, -30], [10, 50, 50], bits=16)  # clamped to 10*50*50 = 25000 voxels: fine


def test_quantize(sat, FabricaError):
    rng = np.random.default_rng(3)
    x = rng.normal(500, 900, (20, 30, 40)).astype(np.float32)
    x[0, 0, :3] = [np.nan, -1e9, 1e9]
    lo, hi, bits = -1024.0, 3071.0, 12
    q, scale = sat.quantize_densities(x, lo, hi, bits)
    assert q.dtype == np.uint32 and q.shape == x.shape
    assert q.max() <= 4095 and scale == pytest.approx((hi - lo) / 4095)
    assert q[0, 0, :3].tolist() == [0, 0, 4095]
    xc = np.clip(np.nan_to_num(x.astype(np.float64), nan=lo), lo, hi)
    err = np.abs(lo + q * scale - xc)
    assert err.max() <= scale / 2 * (1 + 1e-9)
    assert sat.quantization_step(lo, hi, bits) == pytest.approx(scale)
    # box means map back within half a step of the clipped data's mean
    S = sat.sat3d_uint32(q)
    s, c = sat.box_sum3d(S, [2, 3, 4], [12, 23, 34])
    assert abs(lo + s / c * scale - xc[2:12, 3:23, 4:34].mean()) <= scale / 2
    m = sat.box_mean3d(S, [2, 3, 4], [12, 23, 34], lo, scale)
    assert m == pytest.approx(lo + s / c * scale)
    with pytest.raises(FabricaError):
        sat.quantize_densities(x, 5.0, 5.0, 8)


@pytest.mark.parametrize("bits", [8, 16, 24])
def test_table_built_plane_by_plane_equals_quantise_then_sat(sat, bits):
    """sat3d_uint32_quantized (the render path's DSAT table, no quantised copy of the volume) equals
    sat3d_uint32(quantize_densities(...)) bit for bit: NaN and out-of-range voxels, a shape of odd sizes, and at
    24 bits sums that wrap around 2^32 (the wrap-around is the same)."""
    rng = np.random.default_rng(bits)
    x = rng.normal(500, 900, (9, 13, 11)).astype(np.float32)
    x[0, 0, :3] = [np.nan, -1e9, 1e9]
    want = sat.sat3d_uint32(sat.quantize_densities(x, -1024.0, 3071.0, bits)[0])
    got = sat.sat3d_uint32_quantized(x, -1024.0, 3071.0, bits)
    assert got.dtype == np.uint32 and got.shape == (10, 14, 12)
    assert np.array_equal(got, want)
    if bits == 24:
        assert int(want.max()) < int(sat.quantize_densities(x, -1024.0, 3071.0, bits)[0].astype(np.int64).sum())


# ------------------------------------------------------------------------------------------------ 3D exactness
def test_random_boxes_3d_exact(sat):
    rng = np.random.default_rng(0)
    shape = (37, 41, 29)
    q = rng.integers(0, 65536, shape).astype(np.uint16)
    S = sat.sat3d_uint32(q)
    assert S.dtype == np.uint32 and S.shape == (38, 42, 30)
    # the table is the int64 prefix sum mod 2^32, with the zero pad
    ref = np.zeros(S.shape, np.int64)
    ref[1:, 1:, 1:] = q.astype(np.int64).cumsum(0).cumsum(1).cumsum(2)
    assert np.array_equal(S, (ref % 2**32).astype(np.uint32))
    lo, hi = random_boxes(rng, shape, 4000, (40, 44, 32))
    s, c = sat.box_sum3d(S, lo, hi)
    bs, bc = sat_oracle.box_sum_bruteforce(q, lo, hi)
    assert s.dtype == np.int64 and np.array_equal(s, bs) and np.array_equal(c, bc)
    assert (c == 0).any() and c.max() > 20000  # empty boxes and big ones were both exercised
    # a whole-volume box (44 563 voxels of 16 bits, below the bound) and single voxels
    s, c = sat.box_sum3d(S, [-100, -100, -100], [100, 100, 100])
    assert s == q.sum(dtype=np.int64) and c == q.size
    idx = rng.integers(0, shape, (500, 3))
    s, c = sat.box_sum3d(S, idx, idx + 1)
    assert np.array_equal(s, q[tuple(idx.T)]) and (c == 1).all()


def test_worst_case_512_constant_65535(sat):
    """512^3 of 65535: the table wraps ~2^31 times, yet every box up to the bound is exact."""
    n, v = 512, 65535
    t = time.perf_counter()
    q = np.full((n, n, n), v, np.uint16)
    S = sat.sat3d_uint32(q)
    build = time.perf_counter() - t
    del q
    print(f"numpy 512^3 uint16 SAT build: {build:.2f} s")
    rng = np.random.default_rng(5)
    # the table itself: 65535 * i * j * k mod 2^32 (analytic)
    p = rng.integers(0, n + 1, (5000, 3))
    p[:8] = [[n, n, n], [0, 0, 0], [n, 0, n], [1, 1, 1], [n, n, 1], [40, 40, 40], [n - 1, n, n], [n, n - 1, n - 1]]
    expect = (v * p[:, 0] * p[:, 1] * p[:, 2]) % 2**32  # < 2^63: 65535 * 513^3 fits in int64
    assert np.array_equal(S[tuple(p.T)].astype(np.int64), expect)
    assert S[n, n, n] != v * n**3  # it did wrap
    # boxes up to the bound, anywhere (most near the far corner, where the table holds the largest sums)
    bound = sat.max_box_voxels(16)
    dims = [(40, 40, 40), (64, 32, 32), (1, 256, 256), (256, 256, 1), (16, 64, 64), (1, 1, 512), (4, 128, 128)]
    rnd = []
    while len(rnd) < 3000:
        d = rng.integers(1, 513, 3)
        if d.prod() <= bound:
            rnd.append(d)
    dims = np.array(dims + rnd)
    assert dims.prod(axis=1).max() <= bound
    lo = rng.integers(0, n + 1 - dims)
    lo[: len(dims) // 2] = n - dims[: len(dims) // 2]  # flush with the far corner
    s, c = sat.box_sum3d(S, lo, lo + dims)
    assert np.array_equal(c, dims.prod(axis=1))
    assert np.array_equal(s, v * c)
    # one voxel beyond the bound in spirit: 64*32*33 voxels of 65535 sum past 2^32 and would wrap
    s, c = sat.box_sum3d(S, [0, 0, 0], [64, 32, 33])
    assert c == 67584 and s == (v * 67584) % 2**32 != v * 67584


# ------------------------------------------------------------------------------------------------ 2D (VOM)
def test_depth_map_4096_exact(sat):
    """A 4096^2 16-bit depth map and its 0/1 coverage mask: random boxes up to 256 x 256 (the bound) exact."""
    rng = np.random.default_rng(7)
    h = w = 4096
    depth = rng.random((h, w))
    depth[rng.random((h, w)) < 0.3] = 0.0  # background = 0 (ch. 5 convention: 1 = nearest)
    qd, scale = sat.quantize_densities(depth, 0.0, 1.0, 16)
    qd[:300, :300] = 65535  # a worst-case corner for the bound check below
    mask = (qd > 0).astype(np.uint8)
    t = time.perf_counter()
    Sd = sat.sat2d_uint32(qd)
    Sm = sat.sat2d_uint32(mask)
    print(f"numpy 4096^2 depth + mask SATs: {time.perf_counter() - t:.2f} s")
    assert Sd.shape == (h + 1, w + 1)
    assert sat.max_box_voxels(16) >= 256 * 256 and 257 * 256 > sat.max_box_voxels(16)
    lo, hi = random_boxes(rng, (h, w), 1500, (256, 256), margin=100)
    hi = np.minimum(hi, lo + 256)
    lo[:40] = rng.integers(-100, 60, (40, 2))  # boxes overlapping the all-65535 corner
    hi[:40] = lo[:40] + 256
    s, c = sat.box_sum2d(Sd, lo, hi, bits=16)
    bs, bc = sat_oracle.box_sum_bruteforce(qd, lo, hi)
    assert np.array_equal(s, bs) and np.array_equal(c, bc)
    s, c = sat.box_sum2d(Sd, [0, 0], [256, 256])
    assert s == 65535 * 65536  # 4 294 901 760 < 2^32: still exact
    # thesis vicinity sizes: (2*25+1)^2 = 2601 pixels, and even 101 x 101 = 10201 is far below 65537
    lo = rng.integers(-50, h + 50, (2000, 2))
    for size in (10, 25, 50):
        s, c = sat.box_sum2d(Sd, lo - size, lo + size + 1, bits=16)
        bs, bc = sat_oracle.box_sum_bruteforce(qd, lo - size, lo + size + 1)
        assert np.array_equal(s, bs) and np.array_equal(c, bc)
        sm, cm = sat.box_sum2d(Sm, lo - size, lo + size + 1, bits=1)
        assert np.array_equal(sm, sat_oracle.box_sum_bruteforce(mask, lo - size, lo + size + 1)[0])
    # the 1-bit mask: even the whole image is one exact box
    s, c = sat.box_sum2d(Sm, [0, 0], [h, w], bits=1)
    assert s == int(mask.sum()) and c == h * w


# ------------------------------------------------------------------------------------------------ GPU
_GLSL_TEST = """
void main()
{
  int b = int(gl_GlobalInvocationID.x);
  if (b >= nboxes) {
    return;
  }
  ivec3 lo = ivec3(imageLoad(boxes, ivec2(b, 0)).r, imageLoad(boxes, ivec2(b, 1)).r, imageLoad(boxes, ivec2(b, 2)).r);
  ivec3 hi = ivec3(imageLoad(boxes, ivec2(b, 3)).r, imageLoad(boxes, ivec2(b, 4)).r, imageLoad(boxes, ivec2(b, 5)).r);
  int count;
  imageStore(result, ivec2(b, 0), uvec4(sat3_box_n(sat_tex, lo, hi, count)));
  imageStore(result, ivec2(b, 2), uvec4(uint(count)));
  ivec2 lo2 = lo.xy, hi2 = hi.xy;
  int count2;
  imageStore(result, ivec2(b, 3), uvec4(sat2_box_n(sat2_tex, lo2, hi2, count2)));
  imageStore(result, ivec2(b, 5), uvec4(uint(count2)));
}
"""


def _gpu_checks(sat, out):
    import gpu

    rng = np.random.default_rng(11)
    shape = (29, 41, 37)  # z, y, x
    q = rng.integers(0, 65536, shape).astype(np.uint32)
    S = sat.sat3d_uint32(q)
    t = time.perf_counter()
    tex = sat.build_sat3d_gpu(q)
    out["gpu_build_s"] = time.perf_counter() - t
    out["build_equal"] = np.array_equal(sat.read_uint32_texture_gpu(tex, S.shape), S)

    # a table that wraps: full-range uint32 bit patterns (NaNs and denormals as floats) survive the R32F route
    big = rng.integers(0, 2**32, (9, 10, 11), dtype=np.uint64).astype(np.uint32)
    Sb = sat.sat3d_uint32(big)
    out["upload_equal"] = np.array_equal(sat.read_uint32_texture_gpu(sat.upload_uint32_texture_gpu(Sb), Sb.shape), Sb)
    qb = rng.integers(0, 2**24, (9, 10, 11)).astype(np.uint32)  # 24-bit data: wraps in the GPU build too
    out["build24_equal"] = np.array_equal(
        sat.read_uint32_texture_gpu(sat.build_sat3d_gpu(qb), (10, 11, 12)), sat.sat3d_uint32(qb))

    # the GLSL query library against box_sum3d / box_sum2d (z, y, x in numpy; x, y, z in GLSL)
    q2 = rng.integers(0, 65536, (53, 47)).astype(np.uint32)
    S2 = sat.sat2d_uint32(q2)
    nb = 1000
    lo, hi = random_boxes(rng, shape[::-1], nb, (40, 44, 32))  # x, y, z
    boxes = np.concatenate([lo.T, hi.T]).astype(np.float32)  # (6, nb), small ints: exact as floats
    btex = gpu.types.GPUTexture((nb, 6), format="R32F", data=gpu.types.Buffer("FLOAT", boxes.size, boxes.ravel()))
    res = gpu.types.GPUTexture((nb, 6), format="R32UI")
    info = gpu.types.GPUShaderCreateInfo()
    info.local_group_size(64, 1, 1)
    info.sampler(0, "UINT_3D", "sat_tex")
    info.sampler(1, "UINT_2D", "sat2_tex")
    info.image(0, "R32F", "FLOAT_2D", "boxes", qualifiers={"READ"})
    info.image(1, "R32UI", "UINT_2D", "result", qualifiers={"WRITE"})
    info.push_constant("INT", "nboxes")
    info.compute_source(sat.glsl_library() + _GLSL_TEST)
    sh = gpu.shader.create_from_info(info)
    S2u = _uint_texture_2d(sat, S2)
    sh.bind()
    sh.uniform_sampler("sat_tex", tex)
    sh.uniform_sampler("sat2_tex", S2u)
    sh.image("boxes", btex)
    sh.image("result", res)
    sh.uniform_int("nboxes", nb)
    gpu.compute.dispatch(sh, (nb + 63) // 64, 1, 1)
    fb = gpu.types.GPUFrameBuffer(color_slots=res)
    with fb.bind():
        buf = fb.read_color(0, 0, nb, 6, 1, 0, "UINT")
    buf.dimensions = nb * 6
    got = np.asarray(buf, dtype=np.uint32).reshape(6, nb).astype(np.int64)
    s3, c3 = sat.box_sum3d(S, lo[:, ::-1], hi[:, ::-1])
    s2, c2 = sat.box_sum2d(S2, lo[:, 1::-1], hi[:, 1::-1])
    out["glsl3_equal"] = np.array_equal(got[0], s3) and np.array_equal(got[2], c3)
    out["glsl2_equal"] = np.array_equal(got[3], s2) and np.array_equal(got[5], c2)
    out["glsl_nonempty"] = int((c3 > 0).sum())


def _uint_texture_2d(sat, arr2d):
    """A 2D R32UI texture from a uint32 array via the R32F bit pattern and a tiny compute copy."""
    import gpu

    h, w = arr2d.shape
    src = gpu.types.GPUTexture((w, h), format="R32F",
                               data=gpu.types.Buffer("FLOAT", arr2d.size, arr2d.view(np.float32).ravel()))
    dst = gpu.types.GPUTexture((w, h), format="R32UI")
    info = gpu.types.GPUShaderCreateInfo()
    info.local_group_size(1, 1, 1)
    info.image(0, "R32F", "FLOAT_2D", "src", qualifiers={"READ"})
    info.image(1, "R32UI", "UINT_2D", "dst", qualifiers={"WRITE"})
    info.compute_source("void main() { ivec2 p = ivec2(gl_GlobalInvocationID.xy);"
                        " imageStore(dst, p, uvec4(floatBitsToUint(imageLoad(src, p).r))); }")
    sh = gpu.shader.create_from_info(info)
    sh.bind()
    sh.image("src", src)
    sh.image("dst", dst)
    gpu.compute.dispatch(sh, w, h, 1)
    return dst


def test_gpu_build_and_glsl_queries_match_numpy(sat):
    from helpers import in_gpu_context
    out = {}
    in_gpu_context(lambda depsgraph: _gpu_checks(sat, out))
    print(f"GPU SAT build 29x41x37: {out['gpu_build_s'] * 1e3:.1f} ms")
    assert out["build_equal"] and out["build24_equal"] and out["upload_equal"]
    assert out["glsl3_equal"] and out["glsl2_equal"] and out["glsl_nonempty"] > 500
