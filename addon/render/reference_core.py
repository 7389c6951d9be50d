"""The reference's rays and hook chains (numpy): the rays of a view through a volume with the interval chain
applied, the visibility chain, labels. Shared by the DVR reference (render/reference.py) and the modes'
(render/modes.py); the effects' numpy hooks receive its RefRays / RefSample.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import effect as effects
from . import labels as labels_mod
from . import normals
from .desc import pixel_ndc
from .sampling import box_intersect, trilinear
from .shared import index_to_mm, opacity_reference_mm


@dataclass
class RefRays:
    """The rays of one view through one volume (arrays (H, W[, 3])), after the interval chain."""
    o: np.ndarray
    dirn: np.ndarray
    dlen: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    oc: np.ndarray          # opacity-correction exponent of one step (physical step length / reference length)
    step: float
    view_world: np.ndarray  # unit vector towards the eye, world
    view: object = None
    item: object = None
    table: np.ndarray | None = None  # the item's per-label table (render/labels.py) when it has labels

    def visible(self, ii, p, t, label):
        """The visibility chain at samples (N,) of pixels ii (effects' numpy hooks call it, e.g. VOM's label
        march after early termination)."""
        return visible(self.item, self, ii, p, t, label, self.table)


@dataclass
class RefSample:
    """Samples of a batch (N of them) handed to the shade / composited implementors."""
    p: np.ndarray       # (N, 3) index space
    t: np.ndarray       # (N,)
    k: int              # step index
    v: np.ndarray       # normalised density
    tf: np.ndarray      # (N, 4) TF colour + opacity (uncorrected)
    grad: np.ndarray    # (N, 3)
    label: np.ndarray   # (N,) label ids (0 without labels)
    pixel: tuple        # (rows, cols) of the samples' pixels
    light: tuple = None      # (A (N,), B (N,)): the sample's lighting, Phong(rgb) = rgb * A + B (unshaded: 1, 0)
    settings: object = None  # the render's RenderSettings (e.g. the working colour space)


def ray_geometry(item, view):
    """(o, dirn, dlen, t0, t1) of the box and the camera clip range, before the interval hooks.

    The reference's own ray set-up, apart from the GPU's (shared.rays_for: linear functions of NDC): each pixel
    centre is unprojected onto the near and the far clip plane through the inverse of P V G (G = index -> world),
    the camera depth of a point is -(V G p)_z, and the origin is the ray's point at camera depth 0 (the eye of a
    perspective camera, the camera plane of an orthographic one), so t / dlen is the camera depth."""
    VG = np.asarray(view.view_matrix, np.float64) @ np.asarray(item.index_to_world, np.float64)
    Minv = np.linalg.inv(np.asarray(view.proj_matrix, np.float64) @ VG)
    X, Y = pixel_ndc(view.width, view.height)

    def unproject(z):
        h = np.stack([X, Y, np.full_like(X, z), np.ones_like(X)], axis=-1) @ Minv.T
        return h[..., :3] / h[..., 3:4]

    a, b = unproject(-1.0), unproject(1.0)
    near, far = -(a @ VG[2, :3] + VG[2, 3]), -(b @ VG[2, :3] + VG[2, 3])
    seg = b - a
    length = np.linalg.norm(seg, axis=-1)
    dirn = seg / length[..., None]
    dlen = length / (far - near)  # index-space length per unit of camera depth
    o = a - (near * dlen)[..., None] * dirn
    nz, ny, nx = item.array.shape
    t0, t1 = box_intersect(o, dirn, np.full(3, -0.5), np.array([nx, ny, nz], float) - 0.5)
    t0 = np.maximum(t0, near * dlen)
    t1 = np.minimum(t1, far * dlen)
    return o, dirn, dlen, t0, t1


def make_rays(item, view, step):
    """RefRays with the interval chain applied (every active effect's reference_interval, registry order)."""
    o, dirn, dlen, t0, t1 = ray_geometry(item, view)
    A = index_to_mm(item)
    oc = step * np.linalg.norm(dirn @ A.T, axis=-1) / opacity_reference_mm(item)
    G = np.asarray(item.index_to_world, np.float64)[:3, :3]
    vw = -(dirn @ G.T)
    vw /= np.linalg.norm(vw, axis=-1, keepdims=True)
    r = RefRays(o, dirn, dlen, t0, t1, oc, step, vw, view, item,
                label_table(item) if item.labels is not None else None)
    for eff, st in effects.active(item):
        r.t0, r.t1 = eff.reference_interval(item, st, r, r.t0, r.t1)
    return r


def sample_labels(item, p):
    return labels_mod.nearest_label(item.labels, p) if item.labels is not None else np.zeros(len(p), np.int64)


def label_table(item):
    return labels_mod.table(item, effects.active(item))


def visible(item, rays, ii, p, t, label, table=None):
    """The visibility of samples (N,) at pixels ii: label visibility, then every effect's reference_visible."""
    ok = np.ones(len(t), bool)
    if labels_mod.uses_hide(item):
        ok &= labels_mod.reference_table_lookup(table, label, labels_mod.ROW_VISIBLE)[:, 0] >= 0.5
    for eff, st in effects.active(item):
        if ok.any():
            ok &= np.asarray(eff.reference_visible(item, st, rays, ii, p, t, label), bool)
    return ok


def normal_at(item, vol, gvol, p, view_world):
    """The normal map at index-space points p (N, 3): (the label there, 0 without labels; the packed unit world
    normal of the gradient -- the precomputed field when ``gvol`` is given, else central differences -- turned
    towards the eye, -1 for a zero gradient) (N, 2) (render/maps.py)."""
    if gvol is not None:
        g = np.stack([trilinear(gvol[ax], p) for ax in range(3)], -1)
    else:
        g = np.stack([0.5 * (trilinear(vol, p + e) - trilinear(vol, p - e)) for e in np.eye(3)], -1)
    n = g @ np.linalg.inv(np.asarray(item.index_to_world, np.float64)[:3, :3])
    l2 = np.sum(n * n, axis=-1)
    ok = l2 > 1e-20
    n = np.where(ok[:, None], n / np.sqrt(np.where(ok, l2, 1.0))[:, None], 1.0)
    n *= np.where(np.sum(n * view_world, axis=-1) < 0, -1.0, 1.0)[:, None]
    packed = np.where(ok, normals.pack_normals(n), -1.0)
    lab = labels_mod.nearest_label(item.labels, p) if item.labels is not None else np.zeros(len(p))
    return np.stack([np.asarray(lab, np.float64), packed], axis=-1)
