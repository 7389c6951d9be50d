"""The normal map's packing (render/maps.py): a unit normal in octahedral coordinates, 12 bits each, as the integer
``4096 u + v < 2^24`` in one float (exact in float32). Pure numpy, imports nothing of Fabrica's (the reference,
the maps and the finish all read it)."""
from __future__ import annotations

import numpy as np

OCT_LEVELS = 4095        # 12 bits per octahedral coordinate
QUANT_MAX_DEG = 0.07     # bound on the angle between a unit normal and its packed value (measured 0.058 deg over
                         # 200 000 random normals: tests/test_finish.py)


def pack_normals(n):
    """Unit normals (..., 3) -> packed floats (...,): octahedral, 12 bits per coordinate, 4096 u + v."""
    n = np.asarray(n, np.float64)
    n = n / np.sum(np.abs(n), axis=-1, keepdims=True)
    sx = np.where(n[..., 0] >= 0, 1.0, -1.0)
    sy = np.where(n[..., 1] >= 0, 1.0, -1.0)
    fold = n[..., 2] < 0
    ex = np.where(fold, (1.0 - np.abs(n[..., 1])) * sx, n[..., 0])
    ey = np.where(fold, (1.0 - np.abs(n[..., 0])) * sy, n[..., 1])
    q = lambda e: np.floor(np.clip(e * 0.5 + 0.5, 0.0, 1.0) * OCT_LEVELS + 0.5)  # noqa: E731
    return q(ex) * 4096.0 + q(ey)


def unpack_normals(p):
    """Packed floats (...,) -> unit normals (..., 3); a negative value (no normal) gives 0."""
    p = np.asarray(p, np.float64)
    ok = p >= 0
    pp = np.where(ok, p, 0.0)
    u, v = np.floor(pp / 4096.0), np.mod(pp, 4096.0)
    ex, ey = u / OCT_LEVELS * 2.0 - 1.0, v / OCT_LEVELS * 2.0 - 1.0
    ez = 1.0 - np.abs(ex) - np.abs(ey)
    t = np.maximum(-ez, 0.0)
    ex = ex + np.where(ex >= 0, -t, t)
    ey = ey + np.where(ey >= 0, -t, t)
    n = np.stack([ex, ey, ez], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return np.where(ok[..., None], n, 0.0)


def has_normal(m):
    """Boolean (H, W): a merged map (H, W, 2) = (structure id, packed normal) has a structure and a normal there."""
    m = np.asarray(m, np.float64)
    return (m[..., 0] >= 0) & (m[..., 1] >= 0)
