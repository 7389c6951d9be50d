"""Plane geometry of the cross-sections (module doc of the room, ``effects/clip/__init__.py``): a plane object's
world plane, its index-space coefficients Pi(p) = N . p + C in the scan's mm, the identical-planes check, where a
plane lies against the volume's box, the extrusions' reach per plane and the half voxel diagonal."""
from __future__ import annotations

import numpy as np

from ...errors import FabricaError

MAX_PLANES = 2
DELTA_MM = 1e-3          # the interval's inward margin (the room's doc: interval hook)
PARALLEL_EPS = 1e-9      # planes whose unit normals differ by less (and offsets by < 1e-6 mm) are identical


def world_plane(matrix, name="the plane"):
    """(unit normal n_w, point P0) in world space of a plane object's 4x4 world matrix (local +Z = normal)."""
    M = np.asarray(matrix, np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise FabricaError(f"clipping plane '{name}': its matrix is not a finite 4x4 transform")
    M3 = M[:3, :3]
    sv = np.linalg.svd(M3, compute_uv=False)
    if not sv[-1] > 1e-12 * max(sv[0], 1e-300):
        raise FabricaError(f"clipping plane '{name}' has a zero scale: its normal (local +Z) is undefined; "
                           "give it a non-zero scale on every axis")
    n = np.linalg.solve(M3.T, np.array([0.0, 0.0, 1.0]))  # (M3^-T) z
    return n / np.linalg.norm(n), M[:3, 3].copy()




def mm3(item):
    m = item.index_to_mm if item.index_to_mm is not None else item.index_to_world
    return np.asarray(m, np.float64)[:3, :3]


def index_planes(item, plain):
    """[(slot, name, N (3,), C)] of the item's planes in slot order: Pi(p) = N . p + C in mm, p in index space."""
    G = np.asarray(item.index_to_world, np.float64)
    A = mm3(item)
    out = []
    for pl in plain.get("planes", ()):
        n_w, P0 = world_plane(pl["matrix"], pl.get("name", "the plane"))
        n_i = G[:3, :3].T @ n_w
        c_i = float(n_w @ (G[:3, 3] - P0))
        s = float(np.linalg.norm(np.linalg.solve(A.T, n_i)))  # |A^-T n_i|
        if not (np.isfinite(s) and s > 0):
            raise FabricaError(f"clipping plane '{pl.get('name')}' cannot be measured in the scan's millimetres")
        out.append((int(pl["slot"]), pl.get("name", ""), n_i / s, c_i / s))
    return out


def check_planes(item, plain, planes=None):
    """FabricaError for two identical planes (same unit normal and offset: the second cuts nothing more)."""
    planes = index_planes(item, plain) if planes is None else planes
    if len(planes) == 2:
        (s1, a, N1, C1), (s2, b, N2, C2) = planes
        u1, u2 = N1 / np.linalg.norm(N1), N2 / np.linalg.norm(N2)
        if np.linalg.norm(u1 - u2) < PARALLEL_EPS and abs(C1 / np.linalg.norm(N1) - C2 / np.linalg.norm(N2)) \
                * float(np.linalg.norm(N1)) < 1e-6:
            what = f"'{a}' is both Plane 1 and Plane 2" if a == b else f"'{a}' and '{b}' are the same plane"
            raise FabricaError(f"{item.name or 'the volume'}: the clipping planes {what} (same position and "
                               "orientation): a second identical plane cuts nothing more. Clear Plane 2 or "
                               "move / turn it")
    return planes


def box_corners(item):
    """The 8 corners of the volume's box [-0.5, n - 0.5] in index space (8, 3), (x, y, z)."""
    nz, ny, nx = item.array.shape
    return np.array([[x, y, z] for x in (-0.5, nx - 0.5) for y in (-0.5, ny - 0.5) for z in (-0.5, nz - 0.5)])


def plane_cut(item, N, C):
    """'cuts' when the plane passes through the volume's box, 'kept' when the box lies wholly on its kept side
    (nothing is cut), 'removed' when wholly on the cut-away side."""
    d = box_corners(item) @ N + C
    if d.max() <= 0:
        return "kept"
    if d.min() > 0:
        return "removed"
    return "cuts"


def reach(plain, planes):
    """D_j = the largest Extrusion Distance of active plane j (mm; 0 when none), in the planes' order."""
    return [max([e["distance"] for e in plain.get("extrusions", ()) if e["plane"] == slot] + [0.0])
            for slot, _n, _N, _C in planes]


def half_diagonal_mm(item):
    """Half the longest voxel diagonal in mm (the connectivity band's and the growth's cell margin)."""
    from .grow import voxel_diagonal_mm
    return 0.5 * voxel_diagonal_mm(mm3(item))

