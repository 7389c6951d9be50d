"""DSAT's numpy reference (the shade hook's ``reference_shade``): its own float64 summed-area table of the same
quantised densities, eq. 5.13 at the voxels a sample interpolates (occlusion volume, float16 as stored) or at its
split corner (per sample). No array is shared with the GPU path."""
from __future__ import annotations

import numpy as np

from ...render.desc import use_gradient_texture
from .build import bits_for, boxes, grid_dims, grid_step, half_size, own_grid, quantized, voxel_boxes


def opacity_of(item, vn):
    """TF opacity (post-classification, as the ray caster) of normalised densities vn in [0, 1]."""
    from ...render import derived
    from ...render.shared import tf_mapping
    vmin, vmax = derived.value_range(item)
    tfs, tfo = tf_mapping(vmin, vmax, item.window)
    lut_a = np.asarray(item.lut, np.float64)[:, 3]
    n = len(lut_a)
    u = np.clip(np.asarray(vn, np.float64) * tfs + tfo, 0.0, 1.0) * (n - 1)
    return np.clip(np.interp(u, np.arange(n, dtype=np.float64), lut_a) * item.opacity_scale, 0.0, 1.0)


def reference_table(item, bits):
    """The reference's own float64 SAT of the quantised densities (exact: integers < 2^53), (n+1)^3."""
    from ...render import derived

    def build():
        q = quantized(item, bits).astype(np.float64)
        S = np.zeros(tuple(n + 1 for n in q.shape))
        S[1:, 1:, 1:] = q.cumsum(0).cumsum(1).cumsum(2)
        return S
    return derived.cached(("dsat_ref", item.key, int(bits)), build)


def _box_means(S, lo, hi):
    """Mean of the quantised densities over half-open boxes (clamped to the volume) from a float64 SAT;
    count 0 -> mean 0 (and the count is returned)."""
    n = np.array(S.shape) - 1
    lo = np.clip(lo, 0, n)
    hi = np.clip(hi, lo, n)
    tot = np.zeros(lo.shape[:-1])
    for corner in range(8):
        idx, sign = [], 1.0
        for ax in range(3):
            if corner >> ax & 1:
                idx.append(hi[..., ax])
            else:
                idx.append(lo[..., ax])
                sign = -sign
        tot += sign * S[tuple(idx)]
    cnt = np.prod(hi - lo, axis=-1)
    return np.where(cnt > 0, tot / np.maximum(cnt, 1), 0.0), cnt


def occlusion(item, plain, v_zyx, centred):
    """occ (eq. 5.13, or the 1-box variant) at integer points (N, 3; z, y, x): voxel centres with voxel_boxes
    (``centred``) or split corners with boxes. Reference arithmetic (float64 SAT)."""
    bits = bits_for(dict(plain, volume=centred))
    S = reference_table(item, bits)
    s = half_size(plain["size"])
    lo, hi = (voxel_boxes if centred else boxes)(v_zyx, s, plain.get("octants", True))
    mean, cnt = _box_means(S, lo, hi)
    a = np.where(cnt > 0, opacity_of(item, mean / float((1 << bits) - 1)), 0.0)
    return np.sqrt(a.mean(axis=-1))


def split_corner(p_xyz):
    """Split corner (z, y, x) of index-space points p (..., (x, y, z)): floor(p) + 1, as the GLSL."""
    c = np.floor(np.asarray(p_xyz, np.float64)).astype(np.int64) + 1
    return c[..., ::-1]


def half(x):
    """float16 as a texture stores it (round to nearest), back in float64."""
    return np.asarray(x).astype(np.float16).astype(np.float64)


def smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def trilinear_corners(p_xyz, dims_xyz):
    """The 8 voxels (z, y, x) and weights a clamp-to-edge trilinear read at p uses: (idx (N, 8, 3), w (N, 8))."""
    p = np.asarray(p_xyz, np.float64)
    n = np.asarray(dims_xyz)
    f = np.clip(p, 0.0, n - 1.0)
    i0 = np.minimum(np.floor(f).astype(np.int64), np.maximum(n - 2, 0))
    w1 = np.where(n > 1, f - i0, 0.0)
    i0 = np.where(n > 1, i0, 0)
    idx, wts = [], []
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                d = np.array([dx, dy, dz])
                q = np.minimum(i0 + d, n - 1)
                w = np.prod(np.where(d == 1, w1, 1.0 - w1), axis=-1)
                idx.append(q[:, ::-1])
                wts.append(w)
    return np.stack(idx, axis=1), np.stack(wts, axis=1)


def reference_shade(item, plain, col, s):
    """numpy shade hook: col (N, 3) shaded colours at samples s (RefSample)."""
    col = np.array(col, np.float64, copy=True)
    if len(col) == 0:
        return col
    alpha = s.tf[:, 3]
    mask = np.ones(len(col), bool) if plain.get("all_samples") else (alpha > plain["min_opacity"])
    if not mask.any():
        return col
    if plain.get("volume"):  # the occlusion grid: exact occ at the 8 points read, float16 as stored, trilinear
        r = grid_step(item, plain)
        p = s.p[mask]
        if r > 1 and item.shading and use_gradient_texture(item, s.settings) and not own_grid(item, plain):
            # the grid upsampled into the gradient's w first
            nz, ny, nx = item.array.shape
            vidx, vw = trilinear_corners(p, (nx, ny, nz))  # the voxels (z, y, x) the sample reads w from
            vox, inv = np.unique(vidx.reshape(-1, 3), axis=0, return_inverse=True)
            gidx, gwt = trilinear_corners(vox[:, ::-1] / r, grid_dims(item, r))
            occ_g = occlusion(item, plain, r * gidx.reshape(-1, 3), centred=True).reshape(gidx.shape[:2])
            occ_vox = half(np.sum(gwt * half(occ_g), axis=1))  # the w the upsampling pass stores
            occ = np.sum(vw * occ_vox[inv.reshape(-1)].reshape(vw.shape), axis=1)
        else:
            idx, w = trilinear_corners(p / r, grid_dims(item, r))  # grid indices (z, y, x)
            occ_v = occlusion(item, plain, r * idx.reshape(-1, 3), centred=True).reshape(idx.shape[:2])
            occ = np.sum(w * half(occ_v), axis=1)
    else:
        occ = occlusion(item, plain, split_corner(s.p[mask]), centred=False)
    dark = smoothstep(plain["min_dark"], 0.99, occ)
    col[mask] = np.maximum(col[mask] - dark[:, None] * np.asarray(plain["color"], np.float64)[None], 0.0)
    return col


