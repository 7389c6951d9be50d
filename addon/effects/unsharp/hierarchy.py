"""Multi-scale volume hierarchy for volumetric unsharp masking (thesis ch. 4.1.2, 4.3, Table 4.1).

Pure numpy (no bpy); see ``docs/numerics.md`` for the measured errors and timings.

Levels
------
Level ``k`` (``LEVELS`` = 2, 3, 4, 5, 6, 8, 16, 32, the thesis's set; any integer k >= 1 works) of a volume of
shape ``(nz, ny, nx)`` has shape ``(ceil(nz/k), ceil(ny/k), ceil(nx/k))``. Its voxel ``b`` is the mean of the
block of original voxels ``[b*k, min((b+1)*k, n))`` per axis: a full ``k^3`` block inside the volume, and at the
far edges (when ``k`` does not divide ``n``) the mean of **the voxels present** in the partial block (fewer than
``k`` per axis there; nothing is padded or replicated). A ``k`` larger than an axis gives a 1-voxel level along it
(the mean of the whole axis).

Values are float32 in the input's units (uint16 unorm densities stay 0..65535). Integer input is summed exactly
in integers (uint32 while ``dtype max * k^3 < 2^32``, e.g. uint16 up to k = 40; else 64-bit) and divided once in
float64, so every level voxel is the exact mean rounded once to float32 (relative error <= 2^-24). Float input is
summed in float64. NaN/inf in float input propagate into the blocks that contain them.

Where a level voxel sits (the mapping the GPU read needs)
-------------------------------------------------------
Original index space has voxel centres at integers (voxel ``i`` covers ``[i - 0.5, i + 0.5]``). Level voxel ``b``
of a full block covers original voxels ``b*k .. b*k + k - 1`` so its centre is at ``b*k + level_centre_offset(k)``
with ``level_centre_offset(k) = (k - 1) / 2`` (a half-integer for even k). A GPU ``texture()`` read with LINEAR
filtering and clamp-to-edge places texel ``b`` of an ``L``-texel axis at ``uv = (b + 0.5) / L``; so an original
point ``p`` maps to

    uv = (p + 0.5) / (k * L)          per axis, L = the level's size along that axis

(``level_uv``; in GLSL ``texture(u_level, (p + 0.5) * scale)`` with ``scale = 1 / (k * dims_level)``). This is
exact for every full block. It does **not** move the last texel of an axis whose last block is partial: that
block holds ``c = n - (L-1)*k < k`` voxels, its true centre is ``(L-1)*k + (c-1)/2``, but the mapping puts its
value ``(k - c)/2`` voxels further out. Only the stretch between the last two texel centres is affected; there the
read differs from an interpolation with the true centre by at most ``(k - c)/(2k) * |v[L-1] - v[L-2]|`` per axis
(< half the difference of the last two texels; the maximum is at the true centre of the partial block). With
partial blocks on several axes the bounds add. ``level_trilinear(..., true_edge_centres=True)`` gives the
corrected read for comparison, ``edge_shift_bound`` the bound.

Ground truth for error reports
------------------------------
``sliding_box_mean(array, k, points)``: the exact sliding ``k^3`` box mean. For a box whose lowest voxel is ``a``
(per axis; the box is ``a .. a+k-1``) the box mean ``B(a)`` is the mean of the box's voxels that lie inside the
volume (the box is clamped to the volume, exactly like the level's partial blocks). The box is centred at
``a + (k-1)/2``: at voxel centres for odd k, at voxel corners (half-integers) for even k, where a box of whole
voxels is centred -- the same lattice as the level's texel centres, so the level is exact at its own texel
centres. ``sliding_box_mean`` interpolates ``B`` trilinearly on that lattice at arbitrary index-space points
(points are first clamped to ``[0, n-1]`` per axis, as clamp-to-edge does). Box sums come from an exact integer
summed-area table (the project's uint32 wrap-around SAT, ``addon/lib/sat.py``, when the box sums fit in 32
bits; else int64); float input uses a float64 SAT (rounding bounded in docs/numerics.md).

``level_trilinear(level_array, k, points)``: what the GPU read returns (clamp-to-edge trilinear at
``level_uv``), in float64 with exact weights. Real GPUs quantise the filter weights (8 fractional bits is the
usual minimum), which adds at most ``3 * 2^-9`` times the largest neighbour difference.
"""
from __future__ import annotations

import math

import numpy as np

from ...boxfilter import acc_dtype, reduce_axis

LEVELS = (2, 3, 4, 5, 6, 8, 16, 32)



# ----------------------------------------------------------------------------------------------- checks
def _check_k(k) -> int:
    if isinstance(k, (bool, np.bool_)) or not float(k).is_integer() or int(k) < 1:
        raise ValueError(f"level factor k must be an integer >= 1, got {k!r}")
    return int(k)


def _as_volume(array):
    a = np.asarray(array)
    if a.ndim != 3:
        raise ValueError(f"expected a 3D array (nz, ny, nx), got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"empty volume {a.shape}")
    if a.dtype == np.bool_:
        a = a.view(np.uint8)
    if a.dtype.kind not in "uif":
        raise TypeError(f"volume must be numeric, got {a.dtype}")
    return a


def level_shape(shape, k) -> tuple:
    """Shape of level k: ``ceil(n / k)`` per axis."""
    k = _check_k(k)
    return tuple(-(-int(n) // k) for n in shape)


def level_centre_offset(k) -> float:
    """Original index-space coordinate of the centre of level voxel 0 (and of every full block relative to its
    first voxel): ``(k - 1) / 2``. Level voxel ``b`` of a full block is centred at ``b*k + (k-1)/2``."""
    return (_check_k(k) - 1) / 2.0


def block_counts(n: int, k: int):
    """Voxels per block along one axis of length n: ``min(k, n - b*k)`` for b = 0 .. ceil(n/k) - 1."""
    k = _check_k(k)
    L = -(-int(n) // k)
    return np.minimum(k, int(n) - k * np.arange(L, dtype=np.int64))


# ----------------------------------------------------------------------------------------------- block sums
def block_sums(array, k, acc=None):
    """Exact sums of the level-k blocks (see the module doc) and their voxel counts.

    Returns ``(sums, counts)``: ``sums`` in an exact accumulator dtype (uint32/uint64/int32/int64 for integer
    input, float64 for floats), ``counts`` int64 of the same shape (``k^3`` for full blocks). Works one output
    plane at a time: the k input planes of a block are added into a plane-sized accumulator, which is then
    reduced along y and x while it is still in cache, so the volume is read once and nothing volume-sized is
    written."""
    a = _as_volume(array)
    k = _check_k(k)
    acc = acc_dtype(a, k ** 3) if acc is None else np.dtype(acc)
    if k == 1:
        return a.astype(acc), _counts(a.shape, k)
    nz, ny, nx = a.shape
    Lz, Ly, Lx = level_shape(a.shape, k)
    out = np.empty((Lz, Ly, Lx), acc)
    plane = np.empty((ny, nx), acc)
    for b in range(Lz):
        z0, z1 = b * k, min((b + 1) * k, nz)
        plane[...] = a[z0]
        for z in range(z0 + 1, z1):
            np.add(plane, a[z], out=plane)
        rows = reduce_axis(plane[None], k, 1, acc)
        out[b] = reduce_axis(rows, k, 2, acc)[0]
    return out, _counts(a.shape, k)


def _counts(shape, k):
    cz, cy, cx = (block_counts(n, k) for n in shape)
    return cz[:, None, None] * cy[None, :, None] * cx[None, None, :]


def _means(sums, counts):
    out = np.empty(sums.shape, np.float32)
    np.divide(sums, counts, out=out, dtype=np.float64, casting="unsafe")  # one float64 division, then float32
    return out


def level(array, k):
    """Level k of the hierarchy: float32 ``(ceil(nz/k), ceil(ny/k), ceil(nx/k))``, each voxel the mean of its
    k^3 block (partial blocks at the far edges: the mean of the voxels present). In the input's units."""
    if _check_k(k) == 1:
        return _as_volume(array).astype(np.float32)
    return _means(*block_sums(array, k))


def levels(array, ks=LEVELS):
    """Several levels at once: ``{k: level(array, k)}``, identical values, less work.

    Block sums are exact integers (floats: float64), and a level whose factor is a multiple of an already built
    one is summed from that level's block sums (blocks nest exactly, partial edge blocks included: the block
    ``[b*k, min((b+1)*k, n))`` is the union of the finer blocks it contains). For ``LEVELS`` only 2, 3 and 5 read
    the volume; 4, 8, 16, 32 come from 2, 4, 8, 16 and 6 from 3."""
    a = _as_volume(array)
    ks = sorted({_check_k(k) for k in ks})
    acc = acc_dtype(a, max(ks) ** 3)
    sums = {}
    out = {}
    for k in ks:
        base = max((j for j in sums if k % j == 0), default=None)
        if base is None:
            s = block_sums(a, k, acc)[0] if k > 1 else a.astype(acc)
        else:
            s = sums[base]
            for axis in (0, 1, 2):
                s = reduce_axis(s, k // base, axis, acc)
        sums[k] = s
        out[k] = _means(s, _counts(a.shape, k))
    return out


# ----------------------------------------------------------------------------------------------- SAT-based build
def level_from_sat(table, shape, k):
    """Level k from an exact uint32 wrap-around SAT (``lib.sat.sat3d_uint32`` of the volume): 8 lookups per
    level voxel at the block corners. Exact while every block's true sum is < 2^32 (16-bit data: k^3 <= 65537,
    i.e. k <= 40; checked by the caller through ``lib.sat.max_box_voxels``). Same values as ``level``."""
    k = _check_k(k)
    S = np.asarray(table)
    if S.dtype != np.uint32 or S.shape != tuple(int(n) + 1 for n in shape):
        raise ValueError(f"expected a uint32 table of shape {tuple(int(n) + 1 for n in shape)}, got {S.dtype} {S.shape}")
    lo = [np.arange(0, int(n), k, dtype=np.int64) for n in shape]
    hi = [np.minimum(x + k, int(n)) for x, n in zip(lo, shape)]
    from ...lib import sat as _sat  # lazy: the library imports the GPU helpers
    acc = _sat.corner_sum(S, lo, hi, np.zeros(tuple(len(x) for x in lo), np.uint32), lambda ix: np.ix_(*ix))
    return _means(acc, _counts(shape, k))


def level_via_sat(array, k):
    """``level`` computed through the project's exact uint32 SAT (for the timing comparison; unsigned integer
    input only). Raises ValueError when a block could overflow 32 bits."""
    from ...lib import sat as _sat  # lazy: the library imports the GPU helpers

    a = _as_volume(array)
    if a.dtype.kind != "u" or a.dtype.itemsize > 4:
        raise TypeError(f"the uint32 SAT path needs unsigned integer input, got {a.dtype}")
    bits = max(1, int(np.iinfo(a.dtype).max).bit_length())
    if _check_k(k) ** 3 > _sat.max_box_voxels(bits):
        raise ValueError(f"k={k} blocks of {bits}-bit data may exceed 2^32")
    return level_from_sat(_sat.sat3d_uint32(a), a.shape, k)


# ----------------------------------------------------------------------------------------------- GPU mapping
def level_uv(points_xyz, k, level_shape_zyx):
    """Texture coordinates (x, y, z order, like the points) of original index-space points for a ``texture()``
    read of level k: ``uv = (p + 0.5) / (k * L)`` per axis, L = level size along that axis."""
    k = _check_k(k)
    p = np.asarray(points_xyz, np.float64)
    L = np.array(level_shape_zyx[::-1], np.float64)  # (Lx, Ly, Lz)
    return (p + 0.5) / (k * L)


def uv_scale(k, level_shape_zyx):
    """``(scale_xyz, offset_xyz)`` with ``uv = p * scale + offset`` (what a shader's uniform needs)."""
    k = _check_k(k)
    L = np.array(level_shape_zyx[::-1], np.float64)
    return 1.0 / (k * L), 0.5 / (k * L)


def _axis_coords(q, n, true_centre_last=None):
    """Per-axis clamp-to-edge linear weights at continuous texel coordinates q (texel centres at integers)."""
    f = np.clip(q, 0.0, n - 1.0)
    if true_centre_last is not None and n >= 2:
        # remap the last interval [n-2, n-1] so that the last texel sits at its true centre
        lo, span = n - 2.0, true_centre_last
        f = np.where(q > lo, lo + np.clip((q - lo) / span, 0.0, 1.0), f)
    i0 = np.minimum(np.floor(f).astype(np.int64), max(n - 2, 0))
    w = f - i0
    if n == 1:
        i0 = np.zeros_like(i0)
        w = np.zeros_like(w)
    return i0, np.minimum(i0 + 1, n - 1), w


def _trilinear(vol, coords):
    (x0, x1, wx), (y0, y1, wy), (z0, z1, wz) = coords
    res = np.zeros(x0.shape, np.float64)
    for zi, wzv in ((z0, 1 - wz), (z1, wz)):
        for yi, wyv in ((y0, 1 - wy), (y1, wy)):
            for xi, wxv in ((x0, 1 - wx), (x1, wx)):
                res += wzv * wyv * wxv * vol[zi, yi, xi]
    return res


def level_trilinear(level_array, k, points_xyz, original_shape=None, true_edge_centres=False):
    """What ``texture(u_level, level_uv(p))`` returns (LINEAR, clamp-to-edge), in float64 with exact weights.

    ``points_xyz``: (..., 3) original index-space points. Texel coordinate per axis ``q = (p + 0.5)/k - 0.5``,
    clamped to ``[0, L-1]``. With ``true_edge_centres=True`` (needs ``original_shape``) the last interval of an
    axis with a partial last block is stretched so the last texel sits at its true centre (the reference for
    the edge-shift bound; not what the GPU does)."""
    k = _check_k(k)
    lv = np.asarray(level_array)
    p = np.asarray(points_xyz, np.float64)
    shp = p.shape[:-1]
    p = p.reshape(-1, 3)
    coords = []
    for c, L in enumerate(lv.shape[::-1]):  # x, y, z
        q = (p[:, c] + 0.5) / k - 0.5
        span = None
        if true_edge_centres:
            if original_shape is None:
                raise ValueError("true_edge_centres needs original_shape")
            n = int(original_shape[2 - c])
            cnt = n - (L - 1) * k
            span = (k + cnt) / (2.0 * k)  # distance of the last two true centres, in texels
        coords.append(_axis_coords(q, L, span))
    return _trilinear(lv, coords).reshape(shp)


def edge_shift_bound(shape, k):
    """Per axis (x, y, z) the factor ``(k - c) / (2k)`` of the far-edge bound (0 where k divides n or the level
    has one texel): ``|read - read_true_centres| <= sum_axis factor * max |v[L-1] - v[L-2]|`` along that axis."""
    k = _check_k(k)
    out = []
    for n in shape[::-1]:
        L = -(-int(n) // k)
        c = int(n) - (L - 1) * k
        out.append(0.0 if L < 2 else (k - c) / (2.0 * k))
    return tuple(out)


# ----------------------------------------------------------------------------------------------- sliding mean
def _sat_exact(a, k):
    """A summed-area table in which every k^3 box sum is exact (or, for floats, float64).

    Returns ``(S, kind)``; kind 'u32' (wrap-around, exact while box sums < 2^32), 'i64' or 'f64'. Exclusive with
    a zero pad, ``S[z, y, x] = sum(a[:z, :y, :x])`` (the convention of lib/sat.py)."""
    nvox = min(k ** 3, a.size)
    if a.dtype.kind == "u" and a.dtype.itemsize <= 4:
        from ...lib import sat as _sat

        bits = max(1, int(np.iinfo(a.dtype).max).bit_length())
        if nvox <= _sat.max_box_voxels(bits):
            return _sat.sat3d_uint32(a), "u32"
    if a.dtype.kind in "ui":
        lo, hi = int(a.min()), int(a.max())
        if max(abs(lo), abs(hi)) * a.size > 2 ** 63 - 1:
            raise OverflowError("volume too large for an exact int64 summed-area table")
        kind, dt = "i64", np.int64
    else:
        kind, dt = "f64", np.float64
    S = np.zeros(tuple(n + 1 for n in a.shape), dt)
    v = S[1:, 1:, 1:]
    v[...] = a
    for ax in range(3):
        np.cumsum(v, axis=ax, out=v)
    return S, kind


def _box_sums(S, kind, lo, hi):
    """Sums of half-open boxes lo <= (z, y, x) < hi (already clamped), 8 signed lookups; float64 result."""
    from ...lib import sat as _sat
    acc = _sat.corner_sum(S, lo, hi, np.zeros(lo[0].shape, np.uint32 if kind == "u32" else S.dtype))
    return acc.astype(np.float64)


def sliding_box_mean(array, k, points_xyz, table=None):
    """Exact sliding k^3 box mean at index-space points (x, y, z), trilinear on the box-centre lattice.

    See the module doc for the definition (box clamped to the volume; centres at ``a + (k-1)/2``: voxel centres
    for odd k, voxel corners for even k; points clamped to ``[0, n-1]``). ``table``: a ``(S, kind)`` from an
    earlier call's ``sliding_table(array, k)`` to reuse. Returns float64 of the points' leading shape."""
    a = _as_volume(array)
    k = _check_k(k)
    S, kind = sliding_table(a, k) if table is None else table
    p = np.asarray(points_xyz, np.float64)
    shp = p.shape[:-1]
    p = p.reshape(-1, 3)
    off = (k - 1) / 2.0
    per_axis = []  # z, y, x: [(lo, hi, count, weight) for the two lattice neighbours]
    for ax, n in enumerate(a.shape):
        t = np.clip(p[:, 2 - ax], 0.0, n - 1.0) - off
        a0 = np.floor(t)
        w = t - a0
        a0 = a0.astype(np.int64)
        pair = []
        for corner, wc in ((a0, 1.0 - w), (np.minimum(a0 + 1, n - 1), w)):
            lo = np.clip(corner, 0, n)
            hi = np.clip(corner + k, 0, n)
            pair.append((lo, hi, hi - lo, wc))
        per_axis.append(pair)
    def mean(cz, cy, cx):
        cnt = cz[2] * cy[2] * cx[2]  # >= 1: every lattice box overlaps the volume
        return _box_sums(S, kind, (cz[0], cy[0], cx[0]), (cz[1], cy[1], cx[1])) / cnt

    def lerp(m0, m1, w):  # m0 + w (m1 - m0): exact when m0 == m1 (a constant volume stays exact)
        return m0 + w * (m1 - m0)

    (z0, z1), (y0, y1), (x0, x1) = per_axis
    wx, wy, wz = x1[3], y1[3], z1[3]
    planes = []
    for cz in (z0, z1):
        rows = [lerp(mean(cz, cy, x0), mean(cz, cy, x1), wx) for cy in (y0, y1)]
        planes.append(lerp(rows[0], rows[1], wy))
    return lerp(planes[0], planes[1], wz).reshape(shp)


def sliding_table(array, k):
    """The summed-area table ``sliding_box_mean`` uses (build once, pass as ``table=`` for many point sets)."""
    return _sat_exact(_as_volume(array), _check_k(k))


# ----------------------------------------------------------------------------------------------- memory
def level_bytes(shape, k, itemsize=4) -> int:
    """Bytes of level k stored with ``itemsize`` bytes per voxel (4: the float32 arrays returned here; 2: a
    16-bit GPU texture such as R16 unorm or R16F)."""
    return int(math.prod(level_shape(shape, k))) * int(itemsize)


def memory_fraction(shape, ks, itemsize=4, volume_itemsize=2) -> float:
    """Memory of the levels ``ks`` together as a fraction of the volume stored with ``volume_itemsize`` bytes
    per voxel (2 = uint16). Thesis (4.3): levels 2 + 3 cost less than 1/6 of the volume (true at equal bytes per
    voxel: 1/8 + 1/27 = 0.162 plus the ceil() at the edges)."""
    vol = int(math.prod(int(n) for n in shape)) * int(volume_itemsize)
    return sum(level_bytes(shape, k, itemsize) for k in ks) / vol
