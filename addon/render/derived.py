"""Derived data, built lazily and cached by what it depends on (never by the camera or the TF unless it must).

    density_unorm16(item)   -> uint16 (nz, ny, nx)      depends on the voxels only
    brick_minmax(item, B)   -> (min, max) per brick     depends on the voxels only (1-voxel apron)
    occupancy(item, B)      -> uint8 per brick          depends on the voxels, the LUT, window and opacity
    hierarchy_level(item, k) -> float16 level k          depends on the voxels and k only (unsharp masking)

Every builder is keyed by ``item.key`` plus its own parameters; ``stats`` counts builds so tests can check that
nothing is rebuilt when only the camera moves.
"""
from __future__ import annotations

import time
from collections import Counter, OrderedDict

import numpy as np

from .desc import quantize_unorm16, tf_mapping

ESS_BRICK = 8  # occupancy brick edge (voxels): empty-space skipping and the DSAT occlusion pass's work groups
_cache: "OrderedDict[tuple, object]" = OrderedDict()
BUDGET = 8 << 30  # bytes of derived arrays kept before the least recently used go (several volumes fit)
stats = Counter()    # builds per kind (key[0])
seconds = Counter()  # seconds spent building, per kind


def _nbytes(v):
    if isinstance(v, np.ndarray):
        return v.nbytes
    if isinstance(v, (tuple, list)):
        return sum(_nbytes(x) for x in v)
    return 64


def cached(key, build):
    hit = _cache.get(key)
    if hit is not None:
        _cache.move_to_end(key)
        return hit
    t0 = time.perf_counter()
    val = build()
    seconds[key[0]] += time.perf_counter() - t0
    stats[key[0]] += 1
    _cache[key] = val
    total = sum(_nbytes(v) for v in _cache.values())
    while total > BUDGET and len(_cache) > 1:
        _k, old = _cache.popitem(last=False)
        total -= _nbytes(old)
    return val


def forget(key):
    """Drop one cached entry (e.g. to time a rebuild)."""
    _cache.pop(key, None)


def drop(predicate):
    """Drop every cached entry whose key satisfies ``predicate(key)`` (a newer build supersedes them)."""
    for k in [k for k in _cache if predicate(k)]:
        del _cache[k]


def clear():
    _cache.clear()
    stats.clear()
    seconds.clear()


def value_range(item):
    return cached(("range", item.key), lambda: (float(item.array.min()), float(item.array.max())))


def density_unorm16(item):
    vmin, vmax = value_range(item)
    return cached(("unorm16", item.key), lambda: quantize_unorm16(item.array, vmin, vmax))


def hierarchy_level(item, k):
    """Level k of the multi-scale hierarchy (thesis 4.1.2; addon/hierarchy.py: each voxel the exact mean of its
    k^3 block of the unorm16 density, partial blocks at the far edges) normalised to [0, 1] and rounded once to
    float16: the values the R16F level texture holds. Shape ``hierarchy.level_shape(shape, k)``. Keyed by the
    volume and k only: a TF, window or camera change never rebuilds it."""
    from .. import hierarchy

    def build():
        lv = hierarchy.level(density_unorm16(item), k)  # float32 in unorm16 units (exact mean, rounded once)
        np.divide(lv, np.float32(65535.0), out=lv)
        return lv.astype(np.float16)
    return cached(("level", item.key, int(k)), build)


def gradient_half(item):
    """Central differences (edge-clamped) of the unorm16 density at voxel centres, as float16 RGBA
    (nz, ny, nx, 4), in normalised-density units per voxel; w = 0. Depends on the voxels only."""
    def build():
        q = density_unorm16(item).astype(np.float32) / np.float32(65535.0)
        g = np.zeros(q.shape + (4,), np.float16)
        for c, ax in enumerate((2, 1, 0)):  # x, y, z components
            n = q.shape[ax]
            hi = np.take(q, np.minimum(np.arange(n) + 1, n - 1), axis=ax)
            lo = np.take(q, np.maximum(np.arange(n) - 1, 0), axis=ax)
            g[..., c] = (np.float32(0.5) * (hi - lo)).astype(np.float16)
        return g
    return cached(("gradient", item.key), build)


def brick_minmax(item, brick):
    def build():
        q = density_unorm16(item)
        nz, ny, nx = q.shape
        # Apron: a sample in brick b interpolates voxels b*B-1 .. (b+1)*B, so pad by one with edge values.
        p = np.pad(q, 1, mode="edge")
        bz, by, bx = (-(-n // brick) for n in (nz, ny, nx))
        lo = np.empty((bz, by, bx), np.uint16)
        hi = np.empty((bz, by, bx), np.uint16)
        # Max/min over overlapping windows [b*B, b*B + B + 2) of the padded array, separably per axis.
        def win(a, axis, op):
            n_b = -(-(a.shape[axis] - 2) // brick)
            out = []
            for b in range(n_b):
                sl = [slice(None)] * 3
                sl[axis] = slice(b * brick, min(b * brick + brick + 2, a.shape[axis]))
                out.append(op(a[tuple(sl)], axis=axis, keepdims=True))
            return np.concatenate(out, axis=axis)
        for op, dst in ((np.min, lo), (np.max, hi)):
            t = win(win(win(p, 0, op), 1, op), 2, op)
            dst[...] = t
        return lo, hi
    return cached(("bricks", item.key, brick), build)


def occupancy(item, brick):
    """1 where some sample inside the brick may get a non-zero TF opacity (conservative), else 0."""
    lut_a = np.asarray(item.lut[:, 3], dtype=np.float64) * item.opacity_scale
    key = ("occupancy", item.key, brick, hash(lut_a.tobytes()), tuple(item.window))

    def build():
        lo, hi = brick_minmax(item, brick)
        vmin, vmax = value_range(item)
        s, o = tf_mapping(vmin, vmax, item.window)
        n = len(lut_a)
        # LUT position of a normalised density v is v*s + o, clamped; covers entries floor..ceil of x*(n-1).
        xa = np.clip((lo / 65535.0) * s + o, 0, 1) * (n - 1)
        xb = np.clip((hi / 65535.0) * s + o, 0, 1) * (n - 1)
        i0 = np.floor(np.minimum(xa, xb)).astype(np.int64) - 1
        i1 = np.ceil(np.maximum(xa, xb)).astype(np.int64) + 1
        i0 = np.clip(i0, 0, n - 1)
        i1 = np.clip(i1, 0, n - 1)
        nz_count = np.concatenate([[0], np.cumsum(lut_a > 0)])
        return ((nz_count[i1 + 1] - nz_count[i0]) > 0).astype(np.uint8)
    return cached(key, build)
