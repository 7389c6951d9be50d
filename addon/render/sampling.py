"""The numpy reference's sampling primitives (float64): trilinear interpolation with clamp-to-edge, central
differences, LUT lookup, the classification (``classify``: the one TF of the reference), opacity correction, the
ray/box slab test and the per-ray sample count. Pure numpy; ``classify`` reads the label table (render/labels.py)
and the TF mapping (render/shared.py), neither of which imports the effects: the reference and the effects' numpy
hooks build on it.
"""
from __future__ import annotations

import numpy as np


def trilinear(vol, p):
    """Trilinear interpolation of vol[z, y, x] at index-space points p[..., (x, y, z)], clamp to edge
    (texture() with CLAMP_TO_EDGE: coordinates outside [0, n-1] take the border value)."""
    nz, ny, nx = vol.shape
    out_shape = p.shape[:-1]
    p = p.reshape(-1, 3)
    res = np.zeros(p.shape[0])
    idx = []
    for c, n in enumerate((nx, ny, nz)):
        f = np.clip(p[:, c], 0.0, n - 1.0)
        i0 = np.minimum(np.floor(f).astype(np.int64), max(n - 2, 0))
        w = f - i0
        if n == 1:
            i0 = np.zeros_like(i0)
            w = np.zeros_like(w)
        idx.append((i0, np.minimum(i0 + 1, n - 1), w))
    (x0, x1, wx), (y0, y1, wy), (z0, z1, wz) = idx
    for zi, wzv in ((z0, 1 - wz), (z1, wz)):
        for yi, wyv in ((y0, 1 - wy), (y1, wy)):
            for xi, wxv in ((x0, 1 - wx), (x1, wx)):
                res += wzv * wyv * wxv * vol[zi, yi, xi]
    return res.reshape(out_shape)


def gradient_volume(vol, component):
    """Edge-clamped central difference of vol[z, y, x] at voxel centres along x (0), y (1) or z (2)."""
    ax = 2 - component
    n = vol.shape[ax]
    idx = np.arange(n)
    return 0.5 * (np.take(vol, np.minimum(idx + 1, n - 1), axis=ax) - np.take(vol, np.maximum(idx - 1, 0), axis=ax))


def lut_lookup(lut, x):
    """Linear interpolation between LUT entries at positions x in [0, 1] (clamped)."""
    n = lut.shape[0]
    u = np.clip(x, 0.0, 1.0) * (n - 1)
    grid = np.arange(n, dtype=np.float64)
    return np.stack([np.interp(u, grid, lut[:, c]) for c in range(4)], axis=-1)


def tf_of(item):
    """(tf_scale, tf_offset): LUT position = normalised density * scale + offset (shared.tf_mapping of the item's
    window over its value range)."""
    from .shared import tf_mapping
    return tf_mapping(float(item.array.min()), float(item.array.max()), item.window)


def classify(item, v, tf, labels=None, table=None):
    """The TF at normalised densities v (any shape): the LUT's RGBA (linear between entries) at v * tf[0] + tf[1],
    opacity x the item's opacity scale clamped to [0, 1]; given the samples' labels (DVR), the label colours are
    mixed in, rgb = mix(tf, colour, weight), from ``table`` (the item's label table; None: its core rows). The
    one classification of the reference: DVR, the modes and the effects' numpy hooks call it."""
    from . import labels as L
    c = lut_lookup(np.asarray(item.lut, np.float64), np.asarray(v, np.float64) * tf[0] + tf[1])
    c[..., 3] = np.clip(c[..., 3] * item.opacity_scale, 0.0, 1.0)
    if labels is not None and L.uses_color(item):
        T = table if table is not None else L.table(item, [])
        lc = L.reference_table_lookup(T, labels, L.ROW_COLOR)
        c[..., :3] = c[..., :3] * (1.0 - lc[..., 3:4]) + lc[..., :3] * lc[..., 3:4]
    return c


def opacity_correct(a, e):
    """a' = 1 - (1 - a)^e for a step of e reference lengths (stable form)."""
    a = np.clip(a, 0.0, 1.0 - 1e-6)
    return -np.expm1(e * np.log1p(-a))


def box_intersect(o, d, lo, hi):
    safe = np.where(np.abs(d) < 1e-12, np.where(d < 0, -1e-12, 1e-12), d)  # as the GLSL: no 0 * inf
    inv = 1.0 / safe
    ta = (lo - o) * inv
    tb = (hi - o) * inv
    tmin = np.minimum(ta, tb).max(axis=-1)
    tmax = np.maximum(ta, tb).min(axis=-1)
    return tmin, tmax


def ray_steps(t0, t1, step):
    """Samples per ray, t_k = t0 + k*step <= t1 (the GLSL's nsteps); 0 for rays that miss the box."""
    hit = np.isfinite(t0) & np.isfinite(t1) & (t0 <= t1)
    span = np.where(hit, t1, 0.0) - np.where(hit, t0, 0.0)
    return np.where(hit, np.floor(span / step) + 1, 0).astype(np.int64)


def segment_fraction(t1, t, step):
    """The length, in steps, of the stretch the samples at t stand for (jitter off: t = t0 + k * step): up to the
    next sample, the last one up to the ray's exit t1 -- so the lengths of a ray's samples add up to t1 - t0, and
    a uniform slab lets exp(-sigma d) through at any step (issue 20)."""
    return np.clip((np.asarray(t1, np.float64) - t) / step, 0.0, 1.0)
