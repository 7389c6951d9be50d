"""On-demand region growing for adaptive cross-sections (thesis ch. 7.1 Props. 1-3, 7.2.2, 7.2.5, 7.3).

Pure numpy (no bpy). See ``docs/numerics.md`` (region growing) for the measured timings.

What grows
----------
From a seed voxel, face-connected (6 neighbours) over voxels whose density lies in ``[lo, hi]`` (closed, same
units as the density array), whose label is 0 and whose centre lies in the editing region within distance
``d`` of the clipping plane: ``0 < Pi(voxel centre) <= d`` (Props. 1 and 3). Voxels on the kept side
(``Pi <= 0``) are never part of the region **and never connect it**: Prop. 3 asks for a path whose every voxel
satisfies ``0 < Pi <= dist``, so two parts of a structure that meet only on the kept side (or beyond ``d``) are
different regions until a path inside the range joins them. The one exception is the seed itself: it is the
voxel the user clicked on the cut face, and its centre may lie up to one voxel diagonal on the kept side; such a
seed starts the growth (its face neighbours inside the range join) but is not labelled.

Distances are in **millimetres**: the plane is given in voxel index space (x, y, z) = (i, j, k), voxel centres at
integers, as a point and a normal, and ``index_to_mm`` (3x3, mm = M @ (i, j, k)) gives the voxel spacing,
anisotropic or sheared. The signed distance of an index point p is ``n . (p - p0) / |M^-T n|`` (n the unit
normal in index space): the true perpendicular distance in mm of the mapped point from the mapped plane.
Millimetres because the extrusion distance the user drags is a length in the scene, and a slab ("the plane moved
by two voxel diagonals", 7.2.2) should be the same physical thickness whichever way the plane is turned. The
voxel diagonal is the longest diagonal of the (possibly sheared) voxel: ``max |M (+-1, +-1, 1)|``.

Slabs and the active front
--------------------------
``RegionGrower.grow_to(d)`` grows slab by slab: the distance limit steps through the multiples of the slab
thickness (default 2 voxel diagonals) up to ``d``. Between steps and between calls only the *active front* is
kept: the voxels that passed every test except the distance (``Pi`` > the current limit). Growing from d1 to
d2 > d1 starts from those voxels and touches only new voxels; the result equals one growth to d2 (the BFS at a
larger limit may also walk back towards the plane into voxels that only a longer path reaches). ``grow_to(d)``
with d below the current limit does nothing (labels are never removed; the renderer's Prop. 1 hides what lies
beyond the drawn distance). The limit is exactly ``d`` (not rounded up to a slab): a caller that wants to
segment ahead of the user (as the thesis does) asks for ``d + slab``.

Labels
------
``labels`` (any integer dtype, same shape as the density, C-contiguous) is written in place with
``structure_id``; only voxels with label 0 join, existing labels are never overwritten. A seed that already
carries a label is refused (FabricaError naming the id): the structure is already segmented there and the caller
should extrude that id. ``first_free_id(labels)`` gives the smallest unused positive id (the thesis's "first free
structure id").

Budget
------
``budget`` caps the voxels one ``grow_to`` call may add. A call that would exceed it stops, resets every voxel it
labelled to 0, restores the front and the limit to what they were before the call, and raises FabricaError.
Earlier calls' voxels stay.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ...errors import FabricaError

#: Default per-call voxel budget (the thesis's worst case, air in 4 slices of 512^2, is 958K voxels).
DEFAULT_BUDGET = 4_000_000


# ----------------------------------------------------------------------------------------------- TF range
def tf_density_range(lut_alpha, window, vmin, vmax, seed_value):
    """The data-value range ``(lo, hi)`` of the seed's material under the transfer function.

    The TF as the renderer evaluates it (``render.desc.tf_mapping`` + ``render.reference.lut_lookup``): a data
    value x maps to the LUT position ``u = clip((x - w0) / (w1 - w0), 0, 1) * (N - 1)`` and the opacity is the
    linear interpolation of ``lut_alpha`` (N entries) at u; beyond the window the end entries hold. A window of
    width ``|w1 - w0| < 1e-12`` (or non-finite) is treated as ``1e-12``, as ``tf_mapping`` does.

    The material is the maximal interval of data values around ``seed_value`` on which the opacity stays > 0.
    The opacity is piecewise linear and >= 0, so it is 0 only at LUT entries <= 0 (and between two such entries):
    the interval is open, ``(x_a, x_b)``, with x_a / x_b the data values of the nearest zero entries below /
    above the seed (or unbounded when there is none). It is returned clipped to the volume's ``[vmin, vmax]`` as a
    closed interval for ``v in [lo, hi]`` tests: a finite end at a zero entry becomes the next float64 inside
    (``nextafter``), an unbounded end becomes vmin / vmax. A seed where the opacity is 0 raises FabricaError
    ("seed in air"). Opacity is tested on ``lut_alpha`` itself (a positive opacity scale does not change it).
    """
    a = np.asarray(lut_alpha, np.float64).ravel()
    if a.size == 0 or not np.all(np.isfinite(a)):
        raise ValueError("lut_alpha must be a non-empty finite array")
    w0, w1 = (float(v) for v in window)
    vmin, vmax, s = float(vmin), float(vmax), float(seed_value)
    if not all(math.isfinite(v) for v in (w0, vmin, vmax, s)) or vmin > vmax:
        raise ValueError(f"invalid range: window start {w0}, vmin {vmin}, vmax {vmax}, seed {s}")
    if not vmin <= s <= vmax:
        raise ValueError(f"seed value {s} outside the volume's range [{vmin}, {vmax}]")
    w = w1 - w0
    if not math.isfinite(w) or abs(w) < 1e-12:
        w = 1e-12
    n = a.size
    if n == 1:
        if a[0] <= 0.0:
            raise FabricaError(_AIR.format(s=s))
        return vmin, vmax
    u = (s - w0) / w * (n - 1)
    uc = min(max(u, 0.0), n - 1.0)
    grid = np.arange(n, dtype=np.float64)
    if float(np.interp(uc, grid, a)) <= 0.0:
        raise FabricaError(_AIR.format(s=s))
    zero = np.flatnonzero(a <= 0.0)
    below = zero[zero < uc]
    above = zero[zero > uc]
    u_lo = float(below.max()) if below.size else -math.inf
    u_hi = float(above.min()) if above.size else math.inf

    def x_of(uu):
        return w0 + uu / (n - 1) * w if math.isfinite(uu) else (-math.inf if (uu < 0) == (w > 0) else math.inf)

    xa, xb = sorted((x_of(u_lo), x_of(u_hi)))
    lo = vmin if xa < vmin else float(np.nextafter(xa, math.inf))
    hi = vmax if xb > vmax else float(np.nextafter(xb, -math.inf))
    return max(lo, vmin), min(hi, vmax)


_AIR = ("The picked voxel (value {s:g}) is in air: the transfer function makes it fully transparent there, so "
        "it belongs to no visible material. Click on a visible structure of the cross-section.")


# ----------------------------------------------------------------------------------------------- helpers
def first_free_id(labels) -> int:
    """The smallest positive id not used in ``labels`` (FabricaError when the dtype has no free id left)."""
    lab = np.asarray(labels)
    if lab.dtype.kind not in "ui":
        raise TypeError(f"labels must be integers, got {lab.dtype}")
    top = int(np.iinfo(lab.dtype).max)
    pos = lab[lab > 0].astype(np.int64) if lab.size else np.zeros(0, np.int64)
    if pos.size and int(pos.max()) >= 1 << 24:  # large ids: sort instead of a huge bincount
        u = np.unique(pos)
        gaps = np.flatnonzero(u != np.arange(1, u.size + 1))
        cand = int(gaps[0]) + 1 if gaps.size else u.size + 1
    else:
        used = np.bincount(pos, minlength=2)
        free = np.flatnonzero(used[1:] == 0)
        cand = int(free[0]) + 1 if free.size else used.size
    if cand > top:
        raise FabricaError(f"No free structure id left in the {lab.dtype} label volume (all 1..{top} are used)")
    return cand


def voxel_diagonal_mm(index_to_mm=None) -> float:
    """Longest diagonal of a voxel in mm: ``max |M (+-1, +-1, 1)|``."""
    M = _check_matrix(index_to_mm)
    return float(max(np.linalg.norm(M @ np.array([sx, sy, 1.0])) for sx in (-1, 1) for sy in (-1, 1)))


def _check_matrix(index_to_mm):
    M = np.eye(3) if index_to_mm is None else np.asarray(index_to_mm, np.float64)
    if M.shape == (4, 4):
        M = M[:3, :3]
    if M.shape != (3, 3) or not np.all(np.isfinite(M)):
        raise FabricaError(f"index_to_mm must be a finite 3x3 matrix, got {M.tolist()}")
    sv = np.linalg.svd(M, compute_uv=False)
    if not sv[-1] > 1e-12 * max(sv[0], 1e-300):
        raise FabricaError("index_to_mm is singular: the voxel spacing has a zero or degenerate axis")
    return M


def _native_bounds(dtype, lo, hi):
    """Bounds in the density's own dtype such that ``lo_n <= v <= hi_n`` iff ``lo <= v <= hi`` (exact), or None
    if no value of the dtype lies in [lo, hi]."""
    if dtype.kind in "ui":
        info = np.iinfo(dtype)
        lo_i = max(math.ceil(lo), int(info.min)) if math.isfinite(lo) else int(info.min)
        hi_i = min(math.floor(hi), int(info.max)) if math.isfinite(hi) else int(info.max)
        if lo == math.inf or hi == -math.inf or lo_i > hi_i:
            return None
        return dtype.type(lo_i), dtype.type(hi_i)
    if dtype.kind == "f":
        ft = dtype.type
        lo_f, hi_f = ft(lo), ft(hi)
        if float(lo_f) < lo:
            lo_f = np.nextafter(lo_f, ft(np.inf))
        if float(hi_f) > hi:
            hi_f = np.nextafter(hi_f, ft(-np.inf))
        if not lo_f <= hi_f:
            return None
        return lo_f, hi_f
    raise TypeError(f"density must be numeric, got {dtype}")


@dataclass
class GrowResult:
    """What one ``grow_to`` call changed.

    indices: int64 flat indices (C order, ``labels.reshape(-1)``) of the voxels labelled by this call, in growth
        order (not sorted); bbox: ``((z0, y0, x0), (z1, y1, x1))`` half-open box of those voxels, None if none;
    limit: the distance (mm) grown to; slabs: slab steps taken; added / total: voxels of this call / of the
    grower so far; done: limit reached the target; exhausted: no active front left (the whole connected region
    is labelled, so any larger d adds nothing)."""
    indices: np.ndarray
    bbox: tuple | None
    limit: float
    slabs: int
    added: int
    total: int
    done: bool
    exhausted: bool


# ----------------------------------------------------------------------------------------------- grower
#: Distances are exact integers in units of 2^-DIST_BITS mm (see RegionGrower).
DIST_BITS = 32
_Q = float(1 << DIST_BITS)
_FAR = 1 << 62  # "unbounded" in those units (int64 arithmetic stays far from overflow)


class RegionGrower:
    """Incremental face-connected region growing from one seed on the editing side of a clipping plane.

    density: (nz, ny, nx) numeric array (not modified); labels: integer array of the same shape, C-contiguous,
    written in place; seed_xyz: index-space point (x, y, z) of the picked sample, the seed voxel is the nearest
    voxel centre; density_range: (lo, hi) closed, in the density's units (e.g. from ``tf_density_range``);
    plane_point / plane_normal: in index space (x, y, z); the editing side is where ``n . (p - p0) > 0``;
    structure_id: the id to write (> 0, fits the label dtype); index_to_mm: 3x3 (or 4x4 affine) voxel index ->
    mm, default identity; slab_mm: slab thickness, default 2 voxel diagonals; budget: max voxels per call.

    Exact distances: the plane's coefficients (mm per index step along i, j, k, and the offset) are rounded to
    multiples of 2^-32 mm, so every voxel's signed distance ``a*i + b*j + c*k + e`` is an exact int64 multiple
    of 2^-32 mm: no rounding, no dependence on the path or the order of evaluation, and the comparisons with 0
    and d are exact; ``plane_distance`` gives the same numbers. The rounded plane differs from the given one by at
    most ``(nx + ny + nz + 1) * 2^-33`` mm (2e-7 mm at 512^3).
    """

    def __init__(self, density, labels, seed_xyz, density_range, plane_point, plane_normal, structure_id,
                 index_to_mm=None, slab_mm=None, budget=DEFAULT_BUDGET, rim_mm=0.0):
        dens = np.asarray(density)
        if dens.ndim != 3 or dens.size == 0:
            raise ValueError(f"density must be a non-empty 3D array, got shape {dens.shape}")
        if not isinstance(labels, np.ndarray) or labels.shape != dens.shape:
            raise ValueError("labels must be a numpy array of the density's shape")
        if labels.dtype.kind not in "ui" or not labels.flags.c_contiguous or not labels.flags.writeable:
            raise ValueError("labels must be a writeable C-contiguous integer array (it is written in place)")
        sid = int(structure_id)
        if not 0 < sid <= int(np.iinfo(labels.dtype).max):
            raise FabricaError(f"Structure id {sid} does not fit the {labels.dtype} label volume")
        self.shape = dens.shape
        nz, ny, nx = self.shape
        self._nx, self._ny, self._nz, self._nxy, self._n = nx, ny, nz, nx * ny, dens.size
        self._dens = np.ascontiguousarray(dens).reshape(-1)
        self._lab = labels.reshape(-1)
        self.labels = labels
        self.structure_id = sid
        self._sid = labels.dtype.type(sid)
        self.budget = int(budget) if budget is not None else None
        lo, hi = (float(v) for v in density_range)
        if math.isnan(lo) or math.isnan(hi) or lo > hi:
            raise FabricaError(f"Empty density range [{lo}, {hi}] for region growing")
        self.density_range = (lo, hi)
        nb = _native_bounds(self._dens.dtype, lo, hi)
        self._lo, self._hi = (nb if nb is not None else (None, None))
        self._unsigned = self._dens.dtype.kind == "u"

        # ---- plane: P(i, j, k) = a*i + b*j + c*k + e, exact int64 in units of 2^-32 mm
        M = _check_matrix(index_to_mm)
        n = np.asarray(plane_normal, np.float64).reshape(3)
        p0 = np.asarray(plane_point, np.float64).reshape(3)
        if not (np.all(np.isfinite(n)) and np.all(np.isfinite(p0))) or not np.linalg.norm(n) > 0:
            raise FabricaError("The clipping plane needs a finite point and a non-zero normal")
        n = n / np.linalg.norm(n)
        scale = float(np.linalg.norm(np.linalg.solve(M.T, n)))  # |M^-T n|
        coef = n / scale  # mm of signed distance per index step along x, y, z
        off = -float(n @ p0) / scale
        reach = float(np.abs(coef) @ np.array([nx, ny, nz], np.float64)) + abs(off)
        if not reach < 2.0 ** 29:
            raise FabricaError("The clipping plane is too far from the volume (more than 5e8 mm)")
        self._coef = np.array([int(round(c * _Q)) for c in coef], np.int64)
        self._off = np.int64(int(round(off * _Q)))
        self.index_to_mm = M
        self.plane_point, self.plane_normal = p0, n
        self.voxel_diagonal = voxel_diagonal_mm(M)
        self.slab = float(slab_mm) if slab_mm is not None else 2.0 * self.voxel_diagonal
        if not (math.isfinite(self.slab) and self.slab > 0):
            raise FabricaError(f"Slab thickness must be a positive length, got {slab_mm}")
        rim = float(rim_mm)
        if not (math.isfinite(rim) and rim >= 0):
            raise ValueError(f"rim_mm must be a length >= 0, got {rim_mm}")
        self.rim = rim
        self._rimP = int(math.floor(rim * _Q))  # (exact units; P > -rimP <=> P * 2^-32 > -rim up to 2^-32 mm)
        # per-direction flat offset and distance step, in the BFS's order (-x, +x, -y, +y, -z, +z)
        cx, cy, cz = (int(v) for v in self._coef)
        self._dirs = ((-1, -cx), (1, cx), (-nx, -cy), (nx, cy), (-self._nxy, -cz), (self._nxy, cz))

        # ---- seed
        sp = np.asarray(seed_xyz, np.float64).reshape(3)
        if not np.all(np.isfinite(sp)):
            raise FabricaError(f"The seed {sp.tolist()} is not a finite point")
        si = np.rint(sp).astype(np.int64)
        if np.any(si < 0) or np.any(si >= np.array([nx, ny, nz])):
            raise FabricaError(f"The seed {sp.tolist()} lies outside the volume")
        self.seed_ijk = tuple(int(v) for v in si)
        seed = int(si[2] * self._nxy + si[1] * nx + si[0])
        self.seed_flat = seed
        lab0 = int(self._lab[seed])
        if lab0 != 0:
            raise FabricaError(f"The picked voxel already belongs to structure {lab0}: extrude that structure "
                               "instead of growing a new one")
        v = self._dens[seed]
        if self._lo is None or not (self._lo <= v <= self._hi):
            raise FabricaError(f"The picked voxel's density {v} is outside the material's range [{lo:g}, {hi:g}]")
        self._mark = np.zeros(self._n, np.uint8)  # 1 = in the active front (calloc: only touched pages cost)
        seed_arr = np.array([seed], np.int64)
        sP = self._flat_P(seed_arr)
        self.seed_distance = float(sP[0]) / _Q
        if sP[0] > 0:
            start, startP = seed_arr, sP
        else:
            if self.seed_distance <= -self.voxel_diagonal:
                raise FabricaError(f"The picked voxel is {-self.seed_distance:.3g} mm on the kept side of the "
                                   "clipping plane: pick a structure on the cut")
            start = self._passable_neighbours(seed_arr)
            startP = self._flat_P(start)
        keep = startP > 0
        self._pend, self._pendP = start[keep], startP[keep]
        # the seed, or reached from a kept-side seed, not from the path: in the far rim only next to a path voxel
        self._seed_nb = self._pend.copy()
        self._mark[self._pend] = 1
        self._limitP = 0  # grown to (exact units)
        self.limit = 0.0
        self.total = 0
        self._new_pend = None

    # ------------------------------------------------------------------------------------------- geometry
    def _coords(self, f):
        t = f // self._nx
        i = f - t * self._nx
        k = t // self._ny
        j = t - k * self._ny
        return i, j, k

    def _flat_P(self, f):
        i, j, k = self._coords(np.asarray(f, np.int64))
        a, b, c = self._coef
        return a * i + b * j + c * k + self._off

    def plane_distance(self, points_ijk):
        """Signed distance in mm of integer index points (..., 3) given as (i, j, k): the grower's own exact
        numbers (multiples of 2^-32 mm), float64."""
        p = np.asarray(points_ijk, np.int64)
        a, b, c = self._coef
        return (a * p[..., 0] + b * p[..., 1] + c * p[..., 2] + self._off) / _Q

    def _to_units(self, d: float) -> int:
        """Largest integer distance <= d (so ``P <= units`` iff ``P * 2^-32 <= d``)."""
        if d >= _FAR / _Q:
            return _FAR
        if d <= -_FAR / _Q:
            return -_FAR
        return int(math.floor(d * _Q))

    def _in_range(self, v):
        if self._unsigned:  # one wrapping subtraction: v - lo <= hi - lo  <=>  lo <= v <= hi
            return (v - self._lo) <= (self._hi - self._lo)
        return (v >= self._lo) & (v <= self._hi)

    def _bounds(self, f):
        """For each direction of ``_dirs`` the mask of voxels of f that have a neighbour that way."""
        i, j, k = self._coords(f)
        return (i > 0, i < self._nx - 1, j > 0, j < self._ny - 1, k > 0, k < self._nz - 1)

    def _passable_neighbours(self, f):
        """Face neighbours of f with label 0 and density in range (no distance test); unique."""
        out = []
        for sel, (delta, _) in zip(self._bounds(f), self._dirs):
            nb = f[sel] + delta
            ok = (self._lab[nb] == 0) & self._in_range(self._dens[nb])
            out.append(nb[ok])
        return np.unique(np.concatenate(out))

    # ------------------------------------------------------------------------------------------- growth
    def _bfs(self, front, limitP, changed, added):
        """Breadth-first growth from ``front`` (labelled already, all in (0, limit]) up to ``limitP``.

        Per wave: the front's coordinates (two integer divisions) give the bounds masks and the exact distances
        P. Per direction: neighbour = voxel + delta (``take`` with mode='clip' keeps out-of-volume indices
        harmless; the bounds mask drops them), label 0 and density in range, and the neighbour's distance
        ``P + step`` decides: in (0, limit] -> labelled, next wave; > limit -> active front (once, by the mark);
        <= 0 -> dropped (kept side). As the front lies in (0, limit], a positive step can only leave through
        the limit and a negative one only through the plane: one comparison on the front-sized array, before
        compressing. Each direction labels before the next looks, so no voxel enters a wave twice. Also keeps
        the bounding box of everything labelled (every labelled voxel passes through one front)."""
        lab, dens, sid, mark = self._lab, self._dens, self._sid, self._mark
        budget = self.budget
        nx, ny, nxy = self._nx, self._ny, self._nxy
        n_hi = self._n - nxy
        ca, cb, cc = (int(v) for v in self._coef)
        off = int(self._off)
        bb = self._bb
        while front.size:
            t = front // nx
            i = front - t * nx
            k = t // ny
            j = t - k * ny
            P = i * ca
            P += j * cb
            P += k * cc
            P += off
            f0, f1 = int(front.min()), int(front.max())
            i0, i1, j0, j1 = int(i.min()), int(i.max()), int(j.min()), int(j.max())
            bb[0], bb[1] = min(bb[0], f0 // nxy), max(bb[1], f1 // nxy)
            bb[2], bb[3] = min(bb[2], j0), max(bb[3], j1)
            bb[4], bb[5] = min(bb[4], i0), max(bb[5], i1)
            # bounds masks only where the front touches that side of the volume
            bounds = (i > 0 if i0 == 0 else None, i < nx - 1 if i1 == nx - 1 else None,
                      j > 0 if j0 == 0 else None, j < ny - 1 if j1 == ny - 1 else None,
                      front >= nxy if f0 < nxy else None, front < n_hi if f1 >= n_hi else None)
            nxt = []
            for sel, (delta, step) in zip(bounds, self._dirs):
                nb = front + delta
                ok = lab.take(nb, mode="clip") == 0
                ok &= self._in_range(dens.take(nb, mode="clip"))
                if sel is not None:
                    ok &= sel
                if step > 0:
                    beyond = P > (limitP - step)
                    if beyond.any():
                        far = np.flatnonzero(ok & beyond)
                        if far.size:
                            fv = nb.take(far)
                            fresh = np.flatnonzero(mark.take(fv) == 0)
                            fv = fv.take(fresh)
                            mark[fv] = 1
                            self._marked.append(fv)
                            self._new_pend.append(fv)
                            self._new_pendP.append(P.take(far).take(fresh) + step)
                        ok &= ~beyond
                elif step < 0:
                    ok &= P > -step
                new = nb.take(np.flatnonzero(ok))
                if new.size:
                    lab[new] = sid
                    nxt.append(new)
                    changed.append(new)
            if not nxt:
                break
            front = np.concatenate(nxt)
            added += front.size
            if budget is not None and added > budget:
                break
        return added

    def grow_to(self, d, max_slabs=None) -> GrowResult:
        """Grow up to distance ``d`` (mm) from the plane, slab by slab; see the module doc.

        ``max_slabs``: stop after that many slab steps (the caller continues with another call, e.g. at the
        next redraw); ``inf`` grows the whole connected region. Raises FabricaError when the call would add more
        than ``budget`` voxels (labels, front and limit are then as before the call)."""
        target = float(d)
        if math.isnan(target):
            raise ValueError("distance must not be NaN")
        empty = np.zeros(0, np.int64)
        targetP = self._to_units(target)
        if targetP <= self._limitP or not self._pend.size:
            ex = not self._pend.size
            if ex and targetP > self._limitP:
                self._limitP, self.limit = targetP, target
            return GrowResult(empty, None, self.limit, 0, 0, self.total, True, ex)
        saved = (self._pend, self._pendP, self._limitP, self.limit)
        slabP = max(1, int(round(self.slab * _Q)))
        changed = []
        revived = []  # an earlier call's far rim, now on the path
        added = 0
        slabs = 0
        big = 1 << 62
        self._bb = [big, -1, big, -1, big, -1]  # z0, z1, y0, y1, x0, x1 (inclusive) of this call's voxels
        self._new_pend, self._new_pendP = [], []
        self._marked = []  # every voxel this call marks as front (to unmark on a rollback)
        try:
            while self._limitP < targetP and self._pend.size:
                if max_slabs is not None and slabs >= max_slabs:
                    break
                # next slab boundary past the current limit; skip empty slabs up to the nearest front voxel
                x = int(self._pendP.min())
                kslab = max(-(-x // slabP), self._limitP // slabP + 1, 1)
                L = min(targetP, kslab * slabP)
                take = self._pendP <= L
                t_idx = np.flatnonzero(take)
                k_idx = np.flatnonzero(~take)
                start = self._pend.take(t_idx)
                self._new_pend, self._new_pendP = [self._pend.take(k_idx)], [self._pendP.take(k_idx)]
                cur = self._lab.take(start)
                free = start.take(np.flatnonzero(cur == 0))  # another structure may have taken some
                self._lab[free] = self._sid
                changed.append(free)
                # the rim of an earlier call (labelled already, module doc) continues the growth from here
                revived.append(start.take(np.flatnonzero(cur == self._sid)))
                start = start.take(np.flatnonzero((cur == 0) | (cur == self._sid)))
                added = self._bfs(start, L, changed, added + free.size)
                if self.budget is not None and added > self.budget:
                    raise _BudgetExceeded
                self._pend = np.concatenate(self._new_pend)
                self._pendP = np.concatenate(self._new_pendP)
                self._limitP = L
                self.limit = target if L == targetP else L / _Q
                slabs += 1
        except _BudgetExceeded:
            self._lab[np.concatenate(changed)] = 0
            if self._marked:
                self._mark[np.concatenate(self._marked)] = 0
            self._pend, self._pendP, self._limitP, self.limit = saved
            self._mark[self._pend] = 1
            raise FabricaError(
                f"Region growing stopped: this step would add more than {self.budget} voxels (the budget), so "
                f"nothing was changed. The material's density range [{self.density_range[0]:g}, "
                f"{self.density_range[1]:g}] probably leaks into a large region; narrow the transfer function "
                "around the structure or drag in smaller steps") from None
        finally:
            self._new_pend = self._new_pendP = self._marked = None
        if self._rimP > 0:
            changed.extend(self._rim_layers(np.concatenate(changed + revived) if changed or revived else empty))
        if not self._pend.size and self._limitP < targetP:
            self._limitP, self.limit = targetP, target  # nothing left to reach: complete for any larger d
        idx = np.concatenate(changed) if changed else empty
        self.total += int(idx.size)
        bb = self._bb
        bbox = ((bb[0], bb[2], bb[4]), (bb[1] + 1, bb[3] + 1, bb[5] + 1)) if idx.size else None
        return GrowResult(idx, bbox, self.limit, slabs, int(idx.size), self.total,
                          self._limitP >= targetP, not self._pend.size)

    def _rim_layers(self, grown):
        """The rim (``rim_mm`` > 0): passable voxels face-adjacent to the path whose centres lie within rim_mm
        beyond its ends, -rim < P <= 0 (kept side) and limit < P <= limit + rim. Labelled, bounding box kept, but
        they connect nothing: kept-side ones are never entered by the BFS, far ones only once the limit passes
        them (they wait in the front). Returns the arrays of voxels labelled."""
        lab, sid, bb = self._lab, self._sid, self._bb
        out = []
        if grown.size:  # the kept side's layer next to this call's voxels (only those within one step of the plane)
            grown = grown[self._flat_P(grown) <= int(np.abs(self._coef).max())]
        if grown.size:
            near = []
            for sel, (delta, step) in zip(self._bounds(grown), self._dirs):
                if step >= 0:
                    continue  # a step away from the kept side stays positive
                nb = grown[sel] + delta
                P = self._flat_P(nb)
                ok = (P <= 0) & (P > -self._rimP) & (lab[nb] == 0) & self._in_range(self._dens[nb])
                near.append(nb[ok])
            near = np.unique(np.concatenate(near))
            if near.size:
                out.append(near)
        if self._pend.size:  # the layer past the limit: front voxels within rim of it
            far = self._pend[(self._pendP <= self._limitP + self._rimP) & (lab[self._pend] == 0)]
            if far.size and self._seed_nb.size:  # (at most the seed's 6 neighbours: a Python loop is fine)
                first = np.flatnonzero(np.isin(far, self._seed_nb))
                drop = [q for q in first.tolist() if not self._next_to_path(int(far[q]))]
                far = np.delete(far, drop)
            if far.size:
                out.append(far)
        for f in out:
            lab[f] = sid
            i, j, k = self._coords(f)
            bb[0], bb[1] = min(bb[0], int(k.min())), max(bb[1], int(k.max()))
            bb[2], bb[3] = min(bb[2], int(j.min())), max(bb[3], int(j.max()))
            bb[4], bb[5] = min(bb[4], int(i.min())), max(bb[5], int(i.max()))
        return out

    def _next_to_path(self, v):
        """Voxel v (flat) has a face neighbour on the path (labelled, 0 < P <= limit)."""
        f = np.array([v], np.int64)
        for sel, (delta, _) in zip(self._bounds(f), self._dirs):
            if sel[0]:
                nb = v + delta
                P = int(self._flat_P(np.array([nb]))[0])
                if self._lab[nb] == self._sid and 0 < P <= self._limitP:
                    return True
        return False

    @property
    def front_size(self) -> int:
        """Voxels in the active front (reached, passable, beyond the current limit)."""
        return int(self._pend.size)


class _BudgetExceeded(Exception):
    pass
