"""Test-only oracle of the SAT library (addon/lib/sat.py): box sums by direct summation, with their own clamping
(numpy only; imported by the tests as ``from oracles import sat as sat_oracle``, never shipped in the zip)."""
import numpy as np


def box_sum_bruteforce(array, lo, hi):
    """int64 sums and voxel counts of the boxes ``lo <= index < hi`` (each clamped to the array, empty when
    hi <= lo), by direct summation: what ``sat.box_sum2d`` / ``box_sum3d`` must return."""
    a = np.asarray(array)
    lo, hi = np.broadcast_arrays(np.asarray(lo, np.int64), np.asarray(hi, np.int64))
    n = np.asarray(a.shape, np.int64)
    lo_c = np.clip(lo, 0, n)
    hi_c = np.maximum(np.clip(hi, 0, n), lo_c)
    flat_lo = lo_c.reshape(-1, a.ndim)
    flat_hi = hi_c.reshape(-1, a.ndim)
    sums = np.empty(len(flat_lo), np.int64)
    for b in range(len(flat_lo)):
        sl = tuple(slice(int(l), int(h)) for l, h in zip(flat_lo[b], flat_hi[b]))
        sums[b] = a[sl].sum(dtype=np.int64)
    return sums.reshape(lo_c.shape[:-1]), np.prod(hi_c - lo_c, axis=-1)
