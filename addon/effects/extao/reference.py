"""The numpy reference of the shade hook: float64 optical depth from the unorm16 densities, its own SAT and
box walk (shares only shared.py's geometry with the GPU path)."""
from __future__ import annotations

import numpy as np

from .. import dsat
from ...lib import sat
from .shared import NEAR_STEP, TAU_MAX, ao_radii, bits_for, factor, grid_step, light_index, light_world, near_samples, ref_mm, shadow_boxes, spacing
from .shared import _dsat_has_w, _tf_key


def reference_tau(item):
    """float64 optical depth per reference length of every voxel: min(-log1p(-alpha), TAU_MAX) of the TF alpha
    at the unorm16 density (the ray caster's classification at the voxel centre)."""
    from ...render import derived
    vn = derived.density_unorm16(item).astype(np.float64) / 65535.0
    a = dsat.opacity_of(item, vn)
    with np.errstate(divide="ignore"):
        return np.minimum(-np.log1p(-a), TAU_MAX)  # a = 1: inf -> the cap


def reference_levels(item, plain):
    """The quantised extinction (float64 integers): round half up of tau / TAU_MAX * (2^B - 1)."""
    levels = float((1 << bits_for(plain)) - 1)
    return np.floor(reference_tau(item) * (levels / TAU_MAX) + 0.5)


class RefTable:
    """The reference's own float64 summed-area table of the levels (integers < 2^53: exact) and its box means."""

    def __init__(self, q, unit):
        self.shape = np.array(q.shape)
        self.S = np.zeros(tuple(n + 1 for n in q.shape))
        self.S[1:, 1:, 1:] = np.cumsum(np.cumsum(np.cumsum(q, 0), 1), 2)
        self.unit = unit  # optical depth per reference length of one level

    def box_sum(self, lo, hi):
        """Sum of the levels over [lo, hi) (z, y, x; clamped to the volume) and the voxel count."""
        lo = np.clip(lo, 0, self.shape)
        hi = np.clip(hi, lo, self.shape)
        S = self.S
        z0, y0, x0 = lo[..., 0], lo[..., 1], lo[..., 2]
        z1, y1, x1 = hi[..., 0], hi[..., 1], hi[..., 2]
        tot = (S[z1, y1, x1] - S[z0, y1, x1] - S[z1, y0, x1] - S[z1, y1, x0]
               + S[z0, y0, x1] + S[z0, y1, x0] + S[z1, y0, x0] - S[z0, y0, x0])
        return tot, np.prod(hi - lo, axis=-1)

    def mean_tau(self, lo, hi):
        tot, cnt = self.box_sum(lo, hi)
        return np.where(cnt > 0, tot / np.maximum(cnt, 1), 0.0) * self.unit


def reference_table(item, plain):
    from ...render import derived
    bits = bits_for(plain)

    def build():
        return RefTable(reference_levels(item, plain), TAU_MAX / float((1 << bits) - 1))
    return derived.cached(("extao_ref", item.key, bits) + _tf_key(item), build)


def reference_occ(item, plain, v_zyx, table=None):
    """Ambient occlusion at voxels v (N, 3; z, y, x): the mean over the 8 voxel-centred octants of
    1 - exp(-tau), tau = sum over the nested shells (ao_radii) of the shell's mean extinction x its depth."""
    T = reference_table(item, plain) if table is None else table
    g = float(np.prod(spacing(item)) ** (1.0 / 3.0)) / ref_mm(item)  # reference lengths per voxel (geometric)
    v = np.asarray(v_zyx, np.int64)
    occ = np.zeros(len(v))
    for o in range(8):
        bit = np.array([(o >> 2) & 1, (o >> 1) & 1, o & 1])  # z, y, x bits (the order does not matter: all 8)
        tau = np.zeros(len(v))
        prev_sum, prev_cnt, prev_r = np.zeros(len(v)), np.zeros(len(v)), 0
        for r in ao_radii(plain):
            tot, cnt = T.box_sum(v - r * (1 - bit), v + 1 + r * bit)
            shell = cnt - prev_cnt
            tau += np.where(shell > 0, (tot - prev_sum) / np.maximum(shell, 1), 0.0) * T.unit * ((r - prev_r) * g)
            prev_sum, prev_cnt, prev_r = tot, cnt, r
        occ += -np.expm1(-tau)
    return occ / 8.0


def reference_transmittance(item, plain, p_xyz, l_idx, m_ref, table=None):
    """Transmittance of the shadow cone from points p (N, 3; x, y, z index space, float) toward l (unit index
    direction); m_ref: reference lengths per index unit along l."""
    from ...render import derived
    from ...render.sampling import trilinear
    T = reference_table(item, plain) if table is None else table
    p = np.asarray(p_xyz, np.float64)
    l = np.asarray(l_idx, np.float64)
    tau = np.zeros(len(p))
    n_near = near_samples(plain)
    if n_near:  # the near part: the central ray through the post-classified density (the ray caster's field)
        vn = derived.density_unorm16(item).astype(np.float64) / 65535.0
        for s in range(n_near):
            a = dsat.opacity_of(item, trilinear(vn, p + (0.5 + (s + 0.5) * NEAR_STEP) * l))
            with np.errstate(divide="ignore"):
                tau += np.minimum(-np.log1p(-a), TAU_MAX) * (NEAR_STEP * m_ref)
    for e, h in shadow_boxes(plain):
        c = p + (e + h) * l
        lo = np.floor(c - h + 0.5).astype(np.int64)[:, ::-1]
        hi = np.floor(c + h + 0.5).astype(np.int64)[:, ::-1]
        tau += T.mean_tau(lo, hi) * (2.0 * h * m_ref)
    return np.exp(-tau)


def reference_grid(item, plain, g_zyx):
    """F = (1 - k occ) (1 - ks (1 - T)) at grid points g (N, 3; z, y, x grid indices of step r), float16 as the pass
    stores it."""
    r = grid_step(item, plain)
    v = np.asarray(g_zyx, np.int64) * r
    occ = reference_occ(item, plain, v)
    k, ks = factor(plain)
    F = 1.0 - k * occ
    if plain.get("shadows"):
        l, m = light_index(item, plain)
        T = reference_transmittance(item, plain, v[:, ::-1].astype(np.float64), l, m)
        F = F * (1.0 - ks * (1.0 - T))
    return dsat.half(F)


def reference_factor(item, plain, p_xyz, settings):
    """F at samples p as the GPU reads it: trilinear on the grid (its own texture, or w at step 1); at r > 1 in
    w, the grid first interpolated at the 8 voxels the sample reads (rounded to half, as the upsampling stores)."""
    from ...render.desc import use_gradient_texture
    r = grid_step(item, plain)
    in_w = item.shading and use_gradient_texture(item, settings) and not _dsat_has_w(item)
    if r > 1 and in_w:
        nz, ny, nx = item.array.shape
        vidx, vw = dsat.trilinear_corners(p_xyz, (nx, ny, nz))
        vox, inv = np.unique(vidx.reshape(-1, 3), axis=0, return_inverse=True)
        gidx, gwt = dsat.trilinear_corners(vox[:, ::-1] / r, dsat.grid_dims(item, r))
        flat, ginv = np.unique(gidx.reshape(-1, 3), axis=0, return_inverse=True)
        Fg = reference_grid(item, plain, flat)[ginv.reshape(-1)].reshape(gidx.shape[:2])
        Fv = dsat.half(np.sum(gwt * Fg, axis=1))
        return np.sum(vw * Fv[inv.reshape(-1)].reshape(vw.shape), axis=1)
    idx, w = dsat.trilinear_corners(p_xyz / r, dsat.grid_dims(item, r))
    flat, inv = np.unique(idx.reshape(-1, 3), axis=0, return_inverse=True)
    Fg = reference_grid(item, plain, flat)[inv.reshape(-1)].reshape(w.shape)
    return np.sum(w * Fg, axis=1)


def reference_shade(item, plain, col, s):
    col = np.array(col, np.float64, copy=True)
    if len(col) == 0:
        return col
    F = reference_factor(item, plain, s.p, s.settings)[:, None]
    if plain.get("shadows") and item.shading and not plain.get("head", True):
        L = light_world(item, light_index(item, plain)[0])
        nmat = np.linalg.inv(np.asarray(item.index_to_world, np.float64)[:3, :3]).T
        n = s.grad @ nmat.T
        l2 = np.sum(n * n, axis=-1)
        ok = l2 > 1e-20
        n[ok] /= np.sqrt(l2[ok])[:, None]
        ndl = np.where(ok, np.abs(n @ L), 1.0)
        ka, kd = s.settings.ambient, s.settings.diffuse
        # the sun's diffuse term instead of the head light's (s.light[0] = ka + kd |n.V|); the highlight stays
        col = col + s.tf[:, :3] * (ka + kd * ndl - s.light[0])[:, None]
    return col * F
