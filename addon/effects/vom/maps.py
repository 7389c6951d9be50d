"""What VOM's GPU pass and its numpy reference share: the constants, the vicinity (half-size, the exactness check),
which volumes take VOM, and the view's depth range (the GPU path's; the reference has its own in reference.py)."""
from __future__ import annotations

import numpy as np

from ...lib import sat

NAME = "vom"
MODES = ("DVR",)
MAX_LABEL = 65535
MAX_VOLUMES = 8
DEPTH_BITS = 16
LEVELS = (1 << DEPTH_BITS) - 1
BACKGROUND_DEPTH = 1.0e10  # = render.desc.BACKGROUND_DEPTH (not imported: keeps this module bpy-free)


def label_of(plain) -> int:
    """The structure whose halo is drawn alone (0 = all structures: the plain VOM halos)."""
    return int(plain.get("label", 0) or 0)


def active(plain):
    """Whether these settings draw anything (AO or a halo)."""
    return bool(plain.get("ao") or plain.get("halo_external") or plain.get("halo_internal"))


def half_size(size):
    """(sx, sy) half-sizes of a vicinity (x, y) in pixels: size // 2 (at least 0)."""
    sx, sy = (int(v) for v in size)
    return max(0, sx // 2), max(0, sy // 2)


def check_vicinity(plain, width, height):
    """FabricaError if the largest box queried (the vicinity, clamped to the image) could overflow uint32."""
    sx, sy = half_size(plain["size"])
    sat.check_box((min(2 * sy + 1, height), min(2 * sx + 1, width)), DEPTH_BITS)


def vom_indices(volumes):
    return [i for i, it in enumerate(volumes) if NAME in (it.effects or {}) and it.mode in MODES]


def clip_range(view):
    """(near, far) camera depths of the view's clip planes (from its projection matrix)."""
    P = np.asarray(view.proj_matrix, np.float64)
    Pi = np.linalg.inv(P)
    z = [Pi @ np.array([0.0, 0.0, s, 1.0]) for s in (-1.0, 1.0)]
    return -z[0][2] / z[0][3], -z[1][2] / z[1][3]


def depth_range(items, view):
    """(near, far): camera depths of the nearest / farthest bounding-box corner over ``items`` in ``view``,
    clamped to the camera's clip range (the GPU path's: corners through view @ index_to_world)."""
    V = np.asarray(view.view_matrix, np.float64)
    zs = []
    for it in items:
        nz, ny, nx = it.array.shape
        c = np.array([[x, y, z, 1.0] for x in (-0.5, nx - 0.5) for y in (-0.5, ny - 0.5) for z in (-0.5, nz - 0.5)])
        zs.append(-(V @ np.asarray(it.index_to_world, np.float64) @ c.T)[2])
    if not zs:
        return 0.0, 1.0
    cn, cf = clip_range(view)
    near = max(float(np.min(zs)), cn)
    far = min(float(np.max(zs)), cf)
    if not far > near:
        far = near + 1e-6
    return near, far


def post_runs(frame, plain) -> bool:
    """Whether the post pass draws anything on this frame (AO or a halo); FabricaError if its vicinity could
    overflow the frame's tables (both paths check it first)."""
    if not active(plain):
        return False
    W, H = frame.size
    check_vicinity(plain, W, H)
    return True
