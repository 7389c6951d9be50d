"""The cross-sections in the ray march (gpu_shaders/effects/clip/clip.glsl): the variant's defines, hooks and
resources, the per-label row CLIP, the sharpened empty-space skipping and the draw's uniforms and samplers."""
from __future__ import annotations

import numpy as np

from ...render import gpu_util
from .connectivity import connectivity_key, connectivity_mask
from .planes import DELTA_MM, check_planes, index_planes, reach

DEFINE = "USE_CLIP"


def has_extrusions(plain) -> bool:
    return bool(plain.get("extrusions"))


def defines(plain) -> dict:
    d = {DEFINE: "1", "CLIP_DELTA": f"{DELTA_MM:.6f}"}
    slots = [p["slot"] for p in plain.get("planes", ())]
    if len(slots) == 2:
        d["CLIP_TWO"] = "1"
    if has_extrusions(plain):
        d["CLIP_EXTRUDE"] = "1"
        if any(e["connected"] for e in plain["extrusions"]):
            d["CLIP_CONNECTED"] = "1"
        if len(slots) == 2 and plain.get("overlap") and len({e["plane"] for e in plain["extrusions"]}) == 2:
            d["CLIP_OVERLAP"] = "1"
    if plain.get("ghost"):
        d["CLIP_GHOST"] = "1"
    return d


def needs(plain):
    # the label volume and table, but no per-sample label fetch: clip_visible reads a label only on the cut-away
    # side (kept samples are drawn whatever their label)
    return {"label_table"} if has_extrusions(plain) else set()


def hooks(defines):
    h = {"visible": "clip_visible"}
    if "CLIP_GHOST" not in defines:  # the cut-away part is drawn: nothing to shorten
        h["interval"] = "clip_interval"
    if "CLIP_GHOST" in defines or "CLIP_OVERLAP" in defines:
        h["classify"] = "clip_classify"
    return h


HOOKS = hooks({})


def variant_resources(attr, defines):
    if attr == "SAMPLERS":
        return [("FLOAT_3D", "u_clip_mask")] if "CLIP_CONNECTED" in defines else []
    if attr == "PUSH":
        p = [("VEC4", "u_clip_p1"), ("VEC4", "u_clip_reach")]
        if "CLIP_TWO" in defines:
            p.append(("VEC4", "u_clip_p2"))
        if "CLIP_OVERLAP" in defines:
            p.append(("VEC4", "u_clip_overlap"))
        if "CLIP_GHOST" in defines:
            p.append(("VEC4", "u_clip_ghost"))
        return p
    return []


def label_row(item, plain, name, n_ids):
    """Row CLIP of the per-label table: (dist on plane A, dist on plane B, connectivity bits, 0) in mm, A/B = the
    active planes in slot order."""
    T = np.zeros((n_ids, 4), np.float32)
    order = [p["slot"] for p in plain.get("planes", ())]
    for e in plain.get("extrusions", ()):
        s = int(e["structure"])
        if not 0 < s < n_ids or e["plane"] not in order:
            continue
        j = order.index(e["plane"])
        T[s, j] = e["distance"]
        if e["connected"]:
            T[s, 2] = float(int(T[s, 2]) | (1 << j))
    return T


def mask_texture(item, plain):
    key = connectivity_key(item, plain)
    m = connectivity_mask(item, plain)
    return gpu_util.texture(key, lambda: gpu_util.texture_3d(m.astype(np.float32) / 255.0, "R8"),
                            depth=m.shape[0], replaces=lambda k: k[0] == "clip_mask" and k[1] == key[1] and k != key)


OCC_MARGIN_MM = 1e-3  # bricks within this of a boundary stay (the GPU measures Pi in float32)


def brick_has_label(item, structure, brick):
    """bool (bz, by, bx): some voxel of the brick has label ``structure`` (cached by the labels)."""
    from ...render import derived, labels as L

    def build():
        lab = item.labels
        nz, ny, nx = lab.shape
        bz, by, bx = (-(-n // brick) for n in (nz, ny, nx))
        m = np.zeros((bz * brick, by * brick, bx * brick), bool)
        m[:nz, :ny, :nx] = lab == structure
        return m.reshape(bz, brick, by, brick, bx, brick).any(axis=(1, 3, 5))
    return derived.cached(("clip_brick_label", tuple(L.labels_key(item)), int(structure), brick), build)


def refine_occupancy(item, plain, occ, brick):
    """Empty-space skipping, sharpened (gpu_raycast.occupancy_texture): a brick lying wholly in the cut-away
    region (every plane's distance > 0 at all its corners) draws nothing unless a structure extruded from some
    plane i is in it and the brick comes within that extrusion's distance of plane i (its nearest corner). Such
    bricks are cleared; the rest stay. A brick's samples read only its own voxels' labels, so this is exact."""
    if plain.get("ghost"):
        return occ
    planes = index_planes(item, plain)
    bz, by, bx = occ.shape
    z, y, x = np.meshgrid(np.arange(bz), np.arange(by), np.arange(bx), indexing="ij")
    lo = [c * brick - 0.5 for c in (x, y, z)]
    mins = []
    for _s, _n, N, C in planes:  # Pi is linear: its minimum over the brick's box is at the corner N points from
        m = C + sum(N[a] * (lo[a] + (0.0 if N[a] >= 0 else brick)) for a in range(3))
        mins.append(m)
    in_e = np.ones(occ.shape, bool)
    for m in mins:
        in_e &= m > OCC_MARGIN_MM
    if not in_e.any():
        return occ
    drawn = np.zeros(occ.shape, bool)
    order = [p[0] for p in planes]
    if item.labels is not None:
        for e in plain.get("extrusions", ()):
            if e["plane"] not in order:
                continue
            j = order.index(e["plane"])
            near = mins[j] <= e["distance"] + OCC_MARGIN_MM
            if near.any():
                drawn |= near & brick_has_label(item, e["structure"], brick)
    return np.where(in_e & ~drawn, 0, occ).astype(occ.dtype)


def bind(shader, item, plain, view):
    planes = check_planes(item, plain)
    D = reach(plain, planes)
    _s, _n, N, C = planes[0]
    gpu_util.set_uniform(shader, "u_clip_p1", (*map(float, N), float(C)))
    gpu_util.set_uniform(shader, "u_clip_reach", (float(D[0]), float(D[1]) if len(D) > 1 else 0.0, 0.0, 0.0))
    if len(planes) > 1:
        _s, _n, N, C = planes[1]
        gpu_util.set_uniform(shader, "u_clip_p2", (*map(float, N), float(C)))
    gpu_util.set_uniform(shader, "u_clip_overlap", tuple(float(v) for v in plain["overlap_color"]))
    gpu_util.set_uniform(shader, "u_clip_ghost", (float(plain["ghost_pale"]), float(plain["ghost_opacity"]), 0.0,
                                                  0.0))
    if any(e["connected"] for e in plain.get("extrusions", ())) and item.labels is not None:
        try:
            shader.uniform_from_name("u_clip_mask")
        except ValueError:
            return
        shader.uniform_sampler("u_clip_mask", mask_texture(item, plain))

