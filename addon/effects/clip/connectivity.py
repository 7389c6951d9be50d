"""Prop. 3, connected extrusions (the room's doc): the component M_i of a structure grown from its seed through
the extruded band (region growing, ``grow.RegionGrower``), and the R8 bit mask of every connected extrusion's
component, cached by the labels, the planes and the extrusions."""
from __future__ import annotations

import numpy as np

from .planes import half_diagonal_mm, index_planes, mm3


def connectivity_key(item, plain):
    from ...render import labels as L
    planes = index_planes(item, plain)
    con = tuple((e["structure"], e["plane"], e["distance"], e["seed"]) for e in plain.get("extrusions", ())
                if e["connected"])
    geo = tuple((s, tuple(np.round(N, 12)), round(C, 9)) for s, _n, N, C in planes)
    return ("clip_mask", tuple(item.key), tuple(L.labels_key(item)), geo, con)


def connectivity_mask(item, plain):
    """uint8 (nz, ny, nx): bit j set where the voxel belongs to a connected extrusion's component on active
    plane j (module doc, Prop. 3). Cached by the labels, the planes and the connected extrusions."""
    from ...render import derived
    key = connectivity_key(item, plain)
    # a drag changes the key at every step: the item's older masks go (one volume-sized array each)
    derived.drop(lambda k: k[0] == "clip_mask" and k[1] == key[1] and k != key)
    return derived.cached(key, lambda: _build_mask(item, plain))


def component(labels, structure, seed_xyz, N, C, dist, h, index_to_mm):
    """Prop. 3's M_i: bool (nz, ny, nx). The voxels of ``structure`` face-connected to the seed voxel through
    voxels of that label whose centres have 0 < Pi <= dist (Pi = N . p + C, mm; the seed itself may lie on the
    kept side, Pi > -h), plus the rim: voxels of the label face-adjacent to that path with centres in
    -h < Pi <= 0 or dist < Pi <= dist + h (the cells a drawn sample's nearest voxel can be; they connect
    nothing). Empty when the seed is not such a voxel or nothing of it is on the cut-away side."""
    from .grow import RegionGrower
    lab = np.asarray(labels)
    nz, ny, nx = lab.shape
    si = np.rint(np.asarray(seed_xyz, np.float64)).astype(np.int64)
    out = np.zeros(lab.shape, np.uint8)
    if np.any(si < 0) or np.any(si >= (nx, ny, nz)) or int(lab[si[2], si[1], si[0]]) != int(structure):
        return out.astype(bool)
    if not float(N @ si + C) > -h:
        return out.astype(bool)  # the seed itself is outside the band: no path starts there
    # the grower's editing side is n.(p - p0) > 0: the plane Pi = 0
    Nn = np.asarray(N, np.float64)
    p0 = -C * Nn / float(Nn @ Nn)
    g = RegionGrower(lab, out, si.astype(np.float64), (structure, structure), p0, Nn, 1, index_to_mm=index_to_mm,
                     budget=None, rim_mm=h)
    g.grow_to(dist)
    return out.astype(bool)


def _build_mask(item, plain):
    lab = item.labels
    mask = np.zeros(item.array.shape, np.uint8)
    if lab is None:
        return mask
    planes = index_planes(item, plain)
    order = [s for s, *_ in planes]
    h = half_diagonal_mm(item)
    A = mm3(item)
    for e in plain.get("extrusions", ()):
        if not e["connected"] or e["plane"] not in order:
            continue
        j = order.index(e["plane"])
        _s, _n, N, C = planes[j]
        comp = component(lab, e["structure"], e["seed"], N, C, e["distance"], h, A)
        mask[comp] |= np.uint8(1 << j)
    return mask


