"""The box filter's exact sums, the one definition the unsharp hierarchy's levels (effects/unsharp/hierarchy.py)
and the large-scan downsampling while reading (readers/slabs.py) share: consecutive groups of k voxels along an
axis (the last group may be shorter) summed in an accumulator dtype in which the sums are exact. numpy only."""
from __future__ import annotations

import numpy as np

_U32_MAX = 0xFFFFFFFF


def acc_dtype(a, nvox: int):
    """Accumulator dtype in which sums of ``nvox`` values of ``a`` are exact (floats: float64)."""
    dt = a.dtype
    if dt.kind == "f":
        return np.dtype(np.float64)
    info = np.iinfo(dt)
    if dt.itemsize <= 4:
        if dt.kind == "u":
            return np.dtype(np.uint32 if int(info.max) * nvox <= _U32_MAX else np.uint64)
        m = max(-int(info.min), int(info.max))
        return np.dtype(np.int32 if m * nvox <= 2 ** 31 - 1 else np.int64)
    # 64-bit integers: exact in int64/uint64 only if the actual values allow it
    if dt.kind == "u":
        if int(a.max()) * nvox <= 2 ** 64 - 1:
            return np.dtype(np.uint64)
    elif max(-int(a.min()), int(a.max())) * nvox <= 2 ** 63 - 1:
        return np.dtype(np.int64)
    raise OverflowError(f"block sums of {nvox} {dt} values may overflow 64 bits")


def reduce_axis(s, k: int, axis: int, acc):
    """Sum consecutive groups of k along ``axis`` (the last group may be shorter) into dtype ``acc``.

    Strided slices ``r::k`` (r = 0..k-1) are added into the output: each input element is read once; along the
    slow axes (z, y) the slices are whole planes/rows, so the reads stay contiguous."""
    n = s.shape[axis]
    idx = [slice(None)] * s.ndim
    idx[axis] = slice(0, None, k)
    out = np.array(s[tuple(idx)], dtype=acc, copy=True)  # r = 0: length ceil(n/k)
    for r in range(1, min(k, n)):
        idx[axis] = slice(r, None, k)
        part = s[tuple(idx)]
        t_idx = [slice(None)] * s.ndim
        t_idx[axis] = slice(0, part.shape[axis])
        t = out[tuple(t_idx)]
        np.add(t, part, out=t)
    return out
