"""The only code the GPU path and the numpy reference share (issue 20): host-side numbers both compute from.

A bug here would pass every GPU-vs-reference test, so each function has an analytic test of its own in
tests/test_shared.py (hand-computed cameras, exact quantisation values, hand-placed corners), never a comparison
with the other path. Plain numpy, no bpy, no other Fabrica module.

- millimetres: ``index_to_mm``, ``spacing_mm``, ``opacity_reference_mm`` (the opacity correction's lengths);
- rays: ``rays_for`` (the GPU's ray set-up uniforms; the reference unprojects its pixels itself:
  render/reference_core.ray_geometry);
- data mapping: ``unorm16_scale`` / ``quantize_unorm16`` (the density texture; the GPU's quantisation pass
  computes the same float32 formula), ``tf_mapping`` (density -> LUT position);
- the modes' geometry: ``box_center``, ``depth_range`` (DeMIP's depth normalisation), ``sphere_rotation`` /
  ``sphere_matrix`` (the colour sphere), ``camera_rotation`` / ``legend_matrix`` / ``legend_geometry`` (the legend).

Shared as well, but living with their data (and tested in tests/test_shared.py too): ``labels.table`` (the
per-label table), ``maps.core_needs`` (which core outputs a variant writes), the LUT bake ``tf.lut_from_ramp`` /
``lut_from_stops``, and the effects' ``clip.reach``, ``clip.connectivity_mask``, ``dsat.bits_for``,
``sat.quantize_densities``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


# ----------------------------------------------------------------------------------------------- millimetres
def index_to_mm(item) -> np.ndarray:
    """3x3 voxel index -> scan millimetres (the physical lengths opacity is defined in). Items built without it
    (tests) take their index -> world matrix."""
    m = item.index_to_mm if item.index_to_mm is not None else item.index_to_world
    return np.asarray(m, dtype=np.float64)[:3, :3]


def spacing_mm(item) -> np.ndarray:
    """Voxel spacing (x, y, z) in mm: the lengths of the index axes."""
    return np.linalg.norm(index_to_mm(item), axis=0)


def opacity_reference_mm(item) -> float:
    """The physical length the TF opacity is defined for: the item's setting, or its smallest spacing."""
    ref = float(item.opacity_reference or 0.0)
    if ref > 0 and np.isfinite(ref):
        return ref
    sp = spacing_mm(item)
    sp = sp[np.isfinite(sp) & (sp > 0)]
    return float(sp.min()) if sp.size else 1.0



# ----------------------------------------------------------------------------------------------- rays
@dataclass
class Rays:
    """Rays of one view through one volume, in that volume's voxel index space.

    For the pixel with NDC (x, y): origin o = O0 + x*Ox + y*Oy, direction d = D0 + x*Dx + y*Dy, scaled so that
    the parameter s along o + s*d is the camera-space depth (-z): clip s in [near, far]. Linear in NDC for both
    perspective and orthographic projections.
    """
    O0: np.ndarray
    Ox: np.ndarray
    Oy: np.ndarray
    D0: np.ndarray
    Dx: np.ndarray
    Dy: np.ndarray
    near: float
    far: float
    ortho: bool


def rays_for(view, index_to_world: np.ndarray) -> Rays:
    P = np.asarray(view.proj_matrix, dtype=np.float64)
    Pinv = np.linalg.inv(P)

    def unproj(x, y, z):
        h = Pinv @ np.array([x, y, z, 1.0])
        return h[:3] / h[3]

    ortho = abs(P[3, 3] - 1.0) < 1e-9 and abs(P[3, 2]) < 1e-12
    near = -unproj(0, 0, -1)[2]
    far = -unproj(0, 0, 1)[2]

    def od(x, y):
        q = unproj(x, y, -1)
        if ortho:
            return np.array([q[0], q[1], 0.0]), np.array([0.0, 0.0, -1.0])
        return np.zeros(3), q / -q[2]

    (o0, d0), (o1, d1), (o2, d2) = od(0, 0), od(1, 0), od(0, 1)
    M = np.linalg.inv(np.asarray(index_to_world, dtype=np.float64)) @ np.linalg.inv(view.view_matrix)
    pt = lambda v: M[:3, :3] @ v + M[:3, 3]  # noqa: E731
    dr = lambda v: M[:3, :3] @ v  # noqa: E731
    return Rays(pt(o0), dr(o1 - o0), dr(o2 - o0), dr(d0), dr(d1 - d0), dr(d2 - d0), float(near), float(far), ortho)


# ------------------------------------------------------------------------------------------- data mapping
def unorm16_scale(vmin, vmax):
    """(vmin, k) as float32: the density texture holds q = rint((x - vmin) * k) clipped to 0..65535, every
    operation in float32 (the GPU's quantisation pass computes exactly the same IEEE float32 values)."""
    span = float(vmax) - float(vmin)
    if not np.isfinite(span) or span <= 0:
        return np.float32(vmin if np.isfinite(vmin) else 0.0), np.float32(0.0)
    return np.float32(vmin), np.float32(65535.0 / span)


def quantize_unorm16(array, vmin, vmax):
    """The density texture: values normalised over [vmin, vmax] and quantised to 16 bits in float32 arithmetic
    (``unorm16_scale``; exact for integer data spanning 65535 steps; a step of the quantisation otherwise). A
    constant volume maps to 0. Returns uint16. Works in slabs, so no float64 or float32 copy of the volume."""
    a = np.asarray(array)
    v0, k = unorm16_scale(vmin, vmax)
    if k == 0:
        return np.zeros(a.shape, np.uint16)
    out = np.empty(a.shape, np.uint16)
    flat_in = a.reshape(a.shape[0], -1) if a.ndim > 1 else a.reshape(1, -1)
    flat_out = out.reshape(flat_in.shape)
    step = max(1, (1 << 18) // max(1, flat_in.shape[1]))  # ~256 K values (1 MB, cache-sized) at a time
    buf = np.empty((min(step, flat_in.shape[0]), flat_in.shape[1]), np.float32)
    for s in range(0, flat_in.shape[0], step):
        x = flat_in[s:s + step]
        t = buf[: len(x)]
        np.subtract(x, v0, out=t, dtype=np.float32)
        np.multiply(t, k, out=t)
        np.rint(t, out=t)
        np.fmax(t, 0, out=t)  # also NaN -> 0 (the readers refuse non-finite scans; scripts' arrays may have them)
        np.fmin(t, 65535, out=flat_out[s:s + step], casting="unsafe")  # integers in range: the cast is exact
    return out


def tf_mapping(vmin, vmax, window):
    """(scale, offset) with lut_pos = normalised_density * scale + offset, lut_pos 0..1 across the window (a
    reversed window: 1..0). Always finite (the GPU's float32 uniform buffer): a window narrower than 1e-12 is
    1e-12 wide, both numbers are clipped to +-1e30, and a window with a non-finite edge (or a non-finite value
    range) maps every density to LUT position 0."""
    lo, hi = float(window[0]), float(window[1])
    if not all(np.isfinite(x) for x in (lo, hi, vmin, vmax)):
        return 0.0, 0.0
    w = hi - lo
    if not np.isfinite(w) or abs(w) < 1e-12:
        w = 1e-12
    span = vmax - vmin if vmax > vmin else 0.0
    lim = 1e30  # stays finite in the float32 uniform buffer (0 * inf would be NaN on the GPU)
    return float(np.clip(span / w, -lim, lim)), float(np.clip((vmin - lo) / w, -lim, lim))


# ------------------------------------------------------------------------------------- the modes' geometry
def box_center(shape):
    """Index-space centre of a volume of array shape (nz, ny, nx)."""
    nz, ny, nx = shape
    return np.array([(nx - 1) / 2.0, (ny - 1) / 2.0, (nz - 1) / 2.0])


def depth_range(shape, index_to_world, view):
    """(near, far) world distances of the volume's bounding sphere (the box's circumscribed sphere in world space)
    from the eye; orthographic views: the signed distance of its centre from the camera plane -+ the radius."""
    nz, ny, nx = shape
    M = np.asarray(index_to_world, dtype=np.float64)
    c = box_center(shape)
    corners = np.array([[x, y, z] for x in (-0.5, nx - 0.5) for y in (-0.5, ny - 0.5) for z in (-0.5, nz - 0.5)])
    R = float(np.max(np.linalg.norm((corners - c) @ M[:3, :3].T, axis=1)))
    cw = M[:3, :3] @ c + M[:3, 3]
    cam = np.linalg.inv(np.asarray(view.view_matrix, dtype=np.float64))
    eye = cam[:3, 3]
    if rays_for(view, index_to_world).ortho:
        back = cam[:3, 2] / np.linalg.norm(cam[:3, 2])
        dc = float(np.dot(eye - cw, back))
        return dc - R, dc + R
    dc = float(np.linalg.norm(cw - eye))
    return max(dc - R, 0.0), dc + R


def camera_rotation(view):
    """Camera -> world rotation (columns = the camera's axes in world, scale dropped)."""
    C = np.linalg.inv(np.asarray(view.view_matrix, dtype=np.float64))[:3, :3]
    return C / np.linalg.norm(C, axis=0, keepdims=True)


def sphere_rotation(rotation, view):
    """R: the colour sphere's local frame -> world (columns = local axes in world, scale dropped); ``rotation``
    a 3x3 (nested lists) or None: the camera's."""
    if rotation is None:
        return camera_rotation(view)
    Rm = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    return Rm / np.linalg.norm(Rm, axis=0, keepdims=True)


def sphere_matrix(index_to_world, rotation, view):
    """R^T G: index-space offsets -> the colour sphere's local frame (local +z = front)."""
    G = np.asarray(index_to_world, dtype=np.float64)[:3, :3]
    return sphere_rotation(rotation, view).T @ G


def legend_matrix(rotation, view):
    """R^T C: view-space normals of the legend disc -> the colour sphere's local frame."""
    return sphere_rotation(rotation, view).T @ camera_rotation(view)


def legend_geometry(width, height, size, corner):
    """(cx, cy, r) of the legend disc in pixels (row 0 = bottom): r = size * min(W, H) / 2 (at least 1), margin
    max(2, 0.03 min(W, H)) from the corner's two edges, the centre snapped to a pixel centre."""
    s = float(min(width, height))
    r = max(0.5 * float(size) * s, 1.0)
    m = max(2.0, 0.03 * s)
    corner = str(corner)
    cx = width - m - r if corner.endswith("RIGHT") else m + r
    cy = height - m - r if corner.startswith("TOP") else m + r
    return float(np.floor(cx) + 0.5), float(np.floor(cy) + 0.5), float(r)
