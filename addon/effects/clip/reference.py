"""The numpy reference of the cross-sections' hooks (interval, visible, classify): float64, the plane distances
through the scan's mm space (``reference_planes``), not the index-space coefficients the GPU gets."""
from __future__ import annotations

import numpy as np

from .connectivity import connectivity_mask
from .gpu import defines, label_row
from .planes import DELTA_MM, reach


def reference_planes(item, plain):
    """[(unit mm-space normal m, offset e)] with Pi = m . (A p + a) + e: the distances through the scan's mm
    space (the object's matrix maps mm to world), computed apart from ``index_planes``."""
    G = np.asarray(item.index_to_world, np.float64)
    Amm = np.eye(4)
    Amm[:3, :] = np.asarray(item.index_to_mm if item.index_to_mm is not None else item.index_to_world,
                            np.float64)[:3, :]
    obj = G @ np.linalg.inv(Amm)  # mm -> world
    out = []
    for pl in plain.get("planes", ()):
        M = np.asarray(pl["matrix"], np.float64)
        z_w = np.linalg.inv(M).T @ np.array([0.0, 0.0, 1.0, 0.0])  # the plane's normal as a covector (world)
        n_mm = obj.T @ z_w                                           # pulled back to mm space
        p0_mm = np.linalg.solve(obj, np.append(M[:3, 3], 1.0))[:3]   # the plane's point in mm
        m = n_mm[:3] / np.linalg.norm(n_mm[:3])
        out.append((m, -float(m @ p0_mm)))
    return out


def _ref_distances(item, plain, p):
    A = np.asarray(item.index_to_mm if item.index_to_mm is not None else item.index_to_world, np.float64)
    y = np.asarray(p, np.float64) @ A[:3, :3].T + A[:3, 3]
    return [y @ m + e for m, e in reference_planes(item, plain)]


def reference_interval(item, plain, rays, t0, t1):
    if plain.get("ghost"):
        return t0, t1
    planes = reference_planes(item, plain)
    D = reach(plain, [(p["slot"], "", None, None) for p in plain["planes"]])
    A = np.asarray(item.index_to_mm if item.index_to_mm is not None else item.index_to_world, np.float64)
    lo = np.full(t0.shape, -np.inf)
    hi = np.full(t0.shape, np.inf)
    for (m, e), Dj in zip(planes, D):
        # Pi(t) = a + b t along the ray (exactly linear: the mm map is affine)
        a = (rays.o @ A[:3, :3].T + A[:3, 3]) @ m + e
        b = (rays.dirn @ A[:3, :3].T) @ m
        lim = Dj - DELTA_MM
        big = np.abs(b) > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (lim - a) / np.where(big, b, 1.0)
        jlo = np.where(big, np.where(b > 0, tc, -np.inf), np.where(a > lim, -np.inf, np.inf))
        jhi = np.where(big, np.where(b > 0, np.inf, tc), np.where(a > lim, np.inf, -np.inf))
        lo, hi = np.maximum(lo, jlo), np.minimum(hi, jhi)
    w = lo < hi
    t0, t1 = t0.copy(), t1.copy()
    all_in = w & (lo <= t0) & (hi >= t1)
    head = w & ~all_in & (lo <= t0) & (hi > t0)
    tail = w & ~all_in & ~head & (hi >= t1) & (lo < t1)
    t1 = np.where(all_in, t0 - 1.0, t1)
    t0 = np.where(head, hi, t0)
    t1 = np.where(tail, lo, t1)
    return t0, t1


def region(item, plain, p, label):
    """Per sample: 0 kept, 1/2/3 extruded by plane A / B / both, 4 cut away (not drawn unless ghost)."""
    dist = _ref_distances(item, plain, p)
    kept = np.zeros(len(p), bool)
    for d in dist:
        kept |= d <= 0
    n_ids = int(max(label.max() if len(label) else 0, max([e["structure"] for e in plain["extrusions"]] + [0]))) + 1
    T = label_row(item, plain, "clip", n_ids).astype(np.float64)
    row = T[np.clip(label, 0, n_ids - 1)]
    state = np.full(len(p), 4)
    ext = np.zeros(len(p), int)
    mask = None
    if any(e["connected"] for e in plain["extrusions"]) and item.labels is not None:
        from ...render.labels import nearest_label
        mask = nearest_label(connectivity_mask(item, plain), p)
    for j, d in enumerate(dist):
        e = (d <= row[:, j])
        if mask is not None:
            con = (row[:, 2].astype(int) >> j) & 1
            e &= (con == 0) | (((mask >> j) & 1) == 1)
        ext |= e.astype(int) << j
    state = np.where(ext > 0, ext, state)
    return np.where(kept, 0, state)


def reference_visible(item, plain, rays, ii, p, t, label):
    st = region(item, plain, p, np.asarray(label, np.int64))
    ok = st < 4
    if plain.get("ghost") and item.mode == "DVR":
        ok |= st == 4
    return ok


def reference_classify(item, plain, rays, ii, p, t, label, c):
    ghost = plain.get("ghost") and item.mode == "DVR"
    d = defines(plain)
    if not (ghost or "CLIP_OVERLAP" in d) or not len(c):
        return c
    st = region(item, plain, p, np.asarray(label, np.int64))
    c = np.array(c, np.float64, copy=True)
    if "CLIP_OVERLAP" in d:
        o = np.asarray(plain["overlap_color"], np.float64)
        sel = st == 3
        c[sel, :3] = c[sel, :3] * (1 - o[3]) + o[:3] * o[3]
    if ghost:
        sel = st == 4
        c[sel, :3] = c[sel, :3] * (1 - plain["ghost_pale"]) + plain["ghost_pale"]
        c[sel, 3] *= plain["ghost_opacity"]
    return c


