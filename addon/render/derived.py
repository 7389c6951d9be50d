"""Derived data, built lazily and cached by what it depends on (never by the camera or the TF unless it must).

    density_unorm16(item)   -> uint16 (nz, ny, nx)      depends on the voxels only (gradients are built on the GPU
                                                         from its texture: render/gpu_raycast.build_gradients)
    brick_minmax(item, B)   -> (min, max) per brick     depends on the voxels only (1-voxel apron)
    occupancy(item, B)      -> uint8 per brick          depends on the voxels, the LUT, window and opacity
(effects build theirs through ``cached`` in their rooms: unsharp masking's hierarchy levels in
effects/unsharp/levels.py, DSAT's table in effects/dsat/build.py)

Every builder is keyed by ``item.key`` plus its own parameters; ``stats`` counts builds so tests can check that
nothing is rebuilt when only the camera moves.
"""
from __future__ import annotations

import time
from collections import Counter, OrderedDict

import numpy as np

from . import progress
from .desc import quantize_unorm16, tf_mapping

ESS_BRICK = 8  # occupancy brick edge (voxels): empty-space skipping and the DSAT occlusion pass's work groups
_cache: "OrderedDict[tuple, object]" = OrderedDict()
BUDGET = 8 << 30  # bytes of derived arrays kept before the least recently used go (several volumes fit)
# kinds keyed by the TF (LUT, window, opacity) as well as the voxels: at most this many per volume (key[1]) are
# kept, the least recently used go (the soak's 200 TF edits grew them without bound: tools/benches/soak.py)
KEEP_PER_VOLUME = {"occupancy": 4, "dsat_need_count": 4}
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
    progress.building(key[0])
    t0 = time.perf_counter()
    val = build()
    seconds[key[0]] += time.perf_counter() - t0
    stats[key[0]] += 1
    _cache[key] = val
    keep = KEEP_PER_VOLUME.get(key[0])
    if keep is not None:  # TF-keyed data: every TF edit makes one; keep the volume's few most recent
        same = [k for k in _cache if k[0] == key[0] and k[1] == key[1]]
        for k in same[:-keep]:
            del _cache[k]
    total = sum(_nbytes(v) for v in _cache.values())
    while total > BUDGET and len(_cache) > 1:
        _k, old = _cache.popitem(last=False)
        total -= _nbytes(old)
    return val


def peek(key):
    """The cached entry of ``key`` or None, without building, counting or touching its age (a builder that can
    reuse an entry when it exists: the unsharp levels reuse the reference's unorm16 copy)."""
    return _cache.get(key)


def stats_total() -> int:
    return sum(stats.values())


def forget(key):
    """Drop one cached entry (e.g. to time a rebuild)."""
    _cache.pop(key, None)


def drop_keys(mapping, predicate):
    """Delete every key of ``mapping`` that satisfies ``predicate(key)`` (this cache's and the rooms' own)."""
    for k in [k for k in mapping if predicate(k)]:
        del mapping[k]


def drop(predicate):
    """Drop every cached entry whose key satisfies ``predicate(key)`` (a newer build supersedes them)."""
    drop_keys(_cache, predicate)


def clear():
    _cache.clear()
    stats.clear()
    seconds.clear()


def value_range(item):
    if item.known_range is not None:  # measured by the import on the same array (readback.seed_pending)
        return item.known_range
    return cached(("range", item.key), lambda: (float(item.array.min()), float(item.array.max())))


def density_unorm16(item):
    vmin, vmax = value_range(item)
    return cached(("unorm16", item.key), lambda: quantize_unorm16(item.array, vmin, vmax))


PARALLEL_MIN_VOXELS = 1 << 22  # below ~4 M voxels threads cost more than they give


def parallel_map(fn, args, work=None):
    """fn(a) for every a, on up to os.cpu_count() threads when ``work`` (voxels) is large enough (numpy releases
    the GIL in its loops); in order and on this thread otherwise. fn's results are dropped; an exception in any
    call is raised here."""
    import os
    args = list(args)
    n = min(os.cpu_count() or 1, 4, len(args))
    if n <= 1 or (work is not None and work < PARALLEL_MIN_VOXELS):
        for a in args:
            fn(a)
        return
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(max_workers=n, thread_name_prefix="fabrica-build") as ex:
        for f in [ex.submit(fn, a) for a in args]:
            f.result()


def brick_minmax(item, brick):
    """Per brick of ``brick``^3 voxels the min / max of the quantised density over the brick and a 1-voxel apron
    (a sample in brick b interpolates voxels b*B-1 .. (b+1)*B), as uint16. Computed on the float data (the
    quantisation is monotone, so the quantised extremes are the extremes' quantisation): no unorm16 copy. One
    layer of bricks at a time (its planes read once), the layers shared out to worker threads."""
    def build():
        a = item.array
        nz, ny, nx = a.shape
        bz, by, bx = (-(-n // brick) for n in (nz, ny, nx))

        def win(x, axis, op):  # op over the windows [b*B - 1, b*B + B + 1) along one axis (clamped)
            n = x.shape[axis]
            nb = -(-n // brick)
            out = []
            for b in range(nb):
                sl = [slice(None)] * x.ndim
                sl[axis] = slice(max(0, b * brick - 1), min(n, b * brick + brick + 1))
                out.append(op(x[tuple(sl)], axis=axis, keepdims=True))
            return np.concatenate(out, axis=axis)
        lo_f = np.empty((bz, by, bx), a.dtype)
        hi_f = np.empty((bz, by, bx), a.dtype)

        def layer(b):
            planes = a[max(0, b * brick - 1):min(nz, b * brick + brick + 1)]
            lo_f[b] = win(win(planes.min(axis=0, keepdims=True), 1, np.min), 2, np.min)[0]
            hi_f[b] = win(win(planes.max(axis=0, keepdims=True), 1, np.max), 2, np.max)[0]
        parallel_map(layer, range(bz), work=a.size)
        vmin, vmax = value_range(item)
        lo, hi = quantize_unorm16(lo_f, vmin, vmax), quantize_unorm16(hi_f, vmin, vmax)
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
