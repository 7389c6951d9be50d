"""The procedural paper in float64 numpy: the model finish_canvas.glsl implements (the GLSL keeps its own copy of the
constants and the hash; this file is the independent check the tests compare the GPU bake against, and the numpy
reference's canvas). Seeded value-noise octaves on an unbounded hashed lattice, in image-height units
(docs/finish.md).
"""
from __future__ import annotations

import numpy as np

PAPER_F = (2.0, 5.0, 11.0, 60.0, 140.0, 300.0, 700.0)   # cycles per image height (times the scale)
PAPER_W = (0.25, 0.2, 0.12, 0.08, 0.12, 0.14, 0.10)     # octave weights (normalised to sum 1)
PAPER_FIBRES_FROM = 3       # octaves from this one on are stretched and ridged (fibres)


_M32 = np.uint64(0xFFFFFFFF)


def _pcg(v):
    v = (v * np.uint64(747796405) + np.uint64(2891336453)) & _M32
    w = (((v >> ((v >> np.uint64(28)) + np.uint64(4))) ^ v) * np.uint64(277803737)) & _M32
    return (w >> np.uint64(22)) ^ w


def _lattice(ix, iy, s):
    """Hash of integer lattice points (int64 arrays) and a seed -> [0, 1): one PCG step of the 32-bit mix
    x * 1664525 + y * 2246822519 + s * 3266489917, the same integers as the GLSL's uint arithmetic (32-bit
    wrap-around, done here in uint64 and masked)."""
    u32 = lambda a: (np.asarray(a, np.int64) & 0xFFFFFFFF).astype(np.uint64)  # noqa: E731 (two's complement)
    v = (u32(ix) * np.uint64(1664525) + u32(iy) * np.uint64(2246822519)
         + np.uint64((int(s) * 3266489917) & 0xFFFFFFFF)) & _M32
    return (_pcg(v) >> np.uint64(8)).astype(np.float64) / 16777216.0


def _vnoise(x, y, s):
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    qx = fx ** 3 * (fx * (fx * 6 - 15) + 10)
    qy = fy ** 3 * (fy * (fy * 6 - 15) + 10)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    a, b = _lattice(ix, iy, s), _lattice(ix + 1, iy, s)
    c, d = _lattice(ix, iy + 1, s), _lattice(ix + 1, iy + 1, s)
    lo = a * (1 - qx) + b * qx
    hi = c * (1 - qx) + d * qx
    return lo * (1 - qy) + hi * qy


def paper_value(px, py, width, height, plain):
    """The paper's relative brightness n (|n| <= 1) at pixel coordinates (px, py) (pixel centres are +0.5) of a
    width x height frame: the model of finish_canvas.glsl in float64."""
    u = (np.asarray(px, np.float64) - 0.5 * width) / height
    v = (np.asarray(py, np.float64) - 0.5 * height) / height
    wsum = float(sum(PAPER_W))
    n = np.zeros(np.broadcast(u, v).shape)
    for k, (f, w) in enumerate(zip(PAPER_F, PAPER_W)):
        F = f * float(plain["paper_scale"])
        band = min(max(2.0 - 4.0 * F / height, 0.0), 1.0)
        if band <= 0.0:
            continue
        ang = 2.4 * k
        ru = (np.cos(ang) * u - np.sin(ang) * v) * F
        rv = (np.sin(ang) * u + np.cos(ang) * v) * F
        s = (int(plain["paper_seed"]) * 16 + k) & 0xFFFFFFFF
        if k >= PAPER_FIBRES_FROM:
            val = 1.0 - 2.0 * np.abs(_vnoise(ru, 0.3 * rv, s) - 0.5)
        else:
            val = _vnoise(ru, rv, s)
        n += w / wsum * band * (2.0 * val - 1.0)
    return n


def canvas_paper(width, height, plain, px=None, py=None):
    """Paper RGB (H, W, 3) (or at given pixel coordinates)."""
    if px is None:
        px, py = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    n = paper_value(px, py, width, height, plain)
    return np.asarray(plain["paper_color"], np.float64) * (1.0 + float(plain["paper_strength"]) * n)[..., None]
