"""Picking a structure on the cut (thesis 7.1.1; docs/xsection.md): the selection buffer (render/gpu_raycast: first
visible non-transparent sample per pixel, its index-space position and label) of the one clicked pixel, rendered as
a 1 x 1 view whose projection is the pixel's own frustum (so it costs one ray): on the GPU where one is available,
else (background mode: the gpu module may not draw outside a render, so scripts and ``blender -b`` jobs) by
``walk``, the same one ray walked on the host (the product's own code; the numpy reference renderer stays an
independent check of both). The cut-away part is never drawn for a pick (the pale region would hide the cut), jitter
is off and at least 4 samples per voxel are taken. Result: the structure (label of the nearest voxel; 0 = not
segmented there), the voxel, the position, the camera depth and the candidate planes (``pick_planes``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...errors import FabricaError
from .planes import DELTA_MM, half_diagonal_mm, index_planes, reach
from .scene import item_and_plain

PICK_MIN_SPV = 4.0


@dataclass
class Pick:
    volume: str
    structure: int               # label of the nearest voxel (0: not segmented there)
    voxel: tuple                 # (i, j, k)
    position: np.ndarray         # index space (x, y, z)
    depth: float                 # camera depth
    planes: tuple                # candidate plane slots, the default first
    distances: dict = field(default_factory=dict)  # slot -> Pi (mm) at the sample
    on_section: bool = True      # on a cut face or an extruded part (not the volume's uncut outside)


def pixel_view(view, x, y):
    """A 1 x 1 view of pixel (x, y) of ``view`` (x, y: pixel indices, row 0 = bottom): its projection maps the
    pixel's frustum to the whole clip square, so the pixel centre is NDC (0, 0)."""
    from ...render.desc import View
    W, H = view.width, view.height
    nx, ny = (x + 0.5) / W * 2 - 1, (y + 0.5) / H * 2 - 1
    S = np.array([[W, 0, 0, -nx * W], [0, H, 0, -ny * H], [0, 0, 1, 0], [0, 0, 0, 1]], np.float64)
    return View(view.name, np.asarray(view.view_matrix, np.float64), S @ np.asarray(view.proj_matrix, np.float64),
                1, 1)


def pick_settings(settings):
    import copy
    s = copy.copy(settings)
    s.selection, s.jitter = True, False
    s.samples_per_voxel = max(float(settings.samples_per_voxel), PICK_MIN_SPV)
    return s


def pick_item(item):
    """The item as a pick sees it: the cut-away part not drawn."""
    import copy
    it = copy.copy(item)
    it.effects = dict(item.effects)
    if "clip" in it.effects:
        it.effects["clip"] = dict(it.effects["clip"], ghost=False)
    return it


def selection_buffers(item, view, settings):
    """(sel_pos (H, W, 4), sel_label (H, W)) of one volume from the GPU's selection buffer (a GPU context)."""
    from ...render import gpu_raycast, gpu_util
    layer = gpu_raycast.march(pick_item(item), view, pick_settings(settings))
    return gpu_util.read(layer.outputs["out_sel_pos"]), gpu_util.read(layer.outputs["out_sel_label"])


# ------------------------------------------------------------------------------------ the one-ray walk (CPU)
def _density(item, p):
    """The density texture at index points p (N, 3): the unorm16-quantised density, trilinear, clamp to edge."""
    from ...render.desc import quantize_unorm16
    a = item.array
    n = np.array(a.shape[::-1])  # (nx, ny, nz)
    f = np.clip(p, 0.0, n - 1.0)
    i0 = np.minimum(np.floor(f).astype(np.int64), np.maximum(n - 2, 0))
    w = np.where(n > 1, f - i0, 0.0)
    i1 = np.minimum(i0 + 1, n - 1)
    vmin, vmax = float(a.min()), float(a.max())
    out = np.zeros(len(p))
    for c in range(8):
        ix, iy, iz = (np.where(c >> b & 1, i1[:, b], i0[:, b]) for b in range(3))
        wt = np.prod([np.where(c >> b & 1, w[:, b], 1.0 - w[:, b]) for b in range(3)], axis=0)
        out += wt * quantize_unorm16(a[iz, iy, ix], vmin, vmax) / 65535.0
    return out


def _drawn(item, plain, p, label):
    """Whether samples p (N, 3) are drawn: the structure not hidden, and on the kept side or inside an
    extrusion (connected ones: in their component) -- the cut as the GPU's clip_visible has it (index-space
    plane coefficients; the cut-away part is never drawn for a pick)."""
    from ...render import labels as L
    from .connectivity import connectivity_mask
    from .gpu import label_row
    ok = ~np.isin(label, L.style(item)[1]) if item.labels is not None else np.ones(len(p), bool)
    d = np.stack([p @ N + C for _s, _n, N, C in index_planes(item, plain)], -1)
    n_ids = int(max([int(label.max(initial=0))] + [e["structure"] for e in plain["extrusions"]])) + 1
    row = label_row(item, plain, "clip", n_ids)[np.clip(label, 0, n_ids - 1)]
    out = (d <= row[:, :d.shape[1]]) & (d > 0)
    if item.labels is not None and any(e["connected"] for e in plain["extrusions"]):
        from ...render.labels import nearest_label
        bits = nearest_label(connectivity_mask(item, plain), p)
        for j in range(d.shape[1]):
            con = (row[:, 2].astype(np.int64) >> j) & 1
            out[:, j] &= (con == 0) | ((bits >> j) & 1 == 1)
    return ok & ((d <= 0).any(axis=1) | out.any(axis=1))


def walk(item, plain, view, settings):
    """The selection buffer's sample of the pixel of a 1 x 1 ``view`` without a GPU: one ray walked on the host
    with the GPU's sample positions (t_k = t0 + k step after the box, the clip range and the cut's interval),
    density (unorm16, trilinear), TF and cut; the sample each mode selects (DVR: the first drawn one with
    opacity; MIP / LMIP / MINIP / DeMIP / MIDA: as fab_mode_pick). Returns (position + depth (4,), label;
    -1 on the background). The numpy reference (render/reference.py) stays an independent check of it."""
    from ...render import modes as M
    from ...render.desc import index_to_mm, opacity_reference_mm, rays_for, tf_mapping
    st = pick_settings(settings)
    step = 1.0 / float(st.samples_per_voxel)
    r = rays_for(view, item.index_to_world)
    o, d = r.O0, r.D0
    dlen = float(np.linalg.norm(d))
    u = d / dlen
    nz, ny, nx = item.array.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(np.abs(u) < 1e-12, np.where(u < 0, -1e-12, 1e-12), u)
    ta, tb = (-0.5 - o) * inv, (np.array([nx, ny, nz]) - 0.5 - o) * inv
    t0 = max(float(np.minimum(ta, tb).max()), r.near * dlen)
    t1 = min(float(np.maximum(ta, tb).min()), r.far * dlen)
    lo, hi = -np.inf, np.inf  # the wedge where nothing can be drawn (the room's doc, interval hook)
    planes = index_planes(item, plain)
    for (_s, _n, N, C), D in zip(planes, reach(plain, planes)):
        a, b, lim = float(N @ o + C), float(N @ u), D - DELTA_MM
        if abs(b) > 1e-12:
            tc = (lim - a) / b
            lo, hi = (max(lo, tc), hi) if b > 0 else (lo, min(hi, tc))
        elif a <= lim:
            lo, hi = np.inf, -np.inf
    if lo < hi:
        if lo <= t0 and hi >= t1:
            t1 = t0 - 1.0
        elif lo <= t0 < hi:
            t0 = hi
        elif hi >= t1 > lo:
            t1 = lo
    none = (np.array([0.0, 0.0, 0.0, 1.0]), -1)
    if not (np.isfinite(t0) and np.isfinite(t1) and t0 <= t1):
        return none
    t = t0 + np.arange(int(np.floor((t1 - t0) / step)) + 1) * step
    p = o + t[:, None] * u
    lab = (np.asarray(item.labels)[np.clip(np.floor(p[:, 2] + 0.5).astype(np.int64), 0, nz - 1),
                                   np.clip(np.floor(p[:, 1] + 0.5).astype(np.int64), 0, ny - 1),
                                   np.clip(np.floor(p[:, 0] + 0.5).astype(np.int64), 0, nx - 1)].astype(np.int64)
           if item.labels is not None else np.zeros(len(t), np.int64))
    keep = _drawn(item, plain, p, lab)
    t, p, lab = t[keep], p[keep], lab[keep]
    v = _density(item, p)
    vmin, vmax = float(item.array.min()), float(item.array.max())
    tfs, tfo = tf_mapping(vmin, vmax, item.window)
    lut = np.asarray(item.lut, np.float64)
    grid = np.arange(len(lut), dtype=np.float64)

    def tf(x):  # the LUT, linear between entries, at lut positions x
        q = np.clip(x, 0.0, 1.0) * (len(lut) - 1)
        c = np.stack([np.interp(q, grid, lut[:, i]) for i in range(4)], -1)
        c[..., 3] = np.clip(c[..., 3] * item.opacity_scale, 0.0, 1.0)
        return c
    mode, mp = item.mode, M.params(item)
    k = None
    if mode == "DVR":
        hit = np.nonzero(tf(v * tfs + tfo)[:, 3] > 0)[0] if len(v) else []
        k = int(hit[0]) if len(hit) else None
    elif len(v):
        big = mode != "MINIP"
        run = np.maximum.accumulate(v) if big else None
        k = int(np.argmax(v)) if big else int(np.argmin(v))
        if mode == "LMIP":
            T = M.lmip_raw_threshold(item)
            stop = np.nonzero((v[1:] < run[:-1]) & (run[:-1] >= T))[0]
            if len(stop):
                k = int(np.argmax(v[:stop[0] + 1]))
        m = v[k]
        I = float(np.clip(m * tfs + tfo, 0.0, 1.0))
        C = tf(np.array([I]))[0, :3] if mp.get("colormap") else np.full(3, I)
        covered = float(np.clip(C, 0, 1).max()) > 0
        if mode in ("DEMIP", "DEMIP_SPHERE"):
            mat, best, kd = np.full(4, -1e6), -1.0, None
            for i, c in enumerate(tf(v * tfs + tfo)):
                if v[i] > best:
                    if np.max(np.abs(c - mat)) > float(mp["demip_material_threshold"]):
                        mat, kd = c, i
                    best = v[i]
            k, covered = kd, I > 0
        elif mode == "MIDA":
            g = float(mp["mida_gamma"])
            oc = step * float(np.linalg.norm(index_to_mm(item) @ u)) / opacity_reference_mm(item)
            c = tf(v * tfs + tfo)
            A, imax, kd = 0.0, 0.0, None
            for i in range(len(v)):
                a = -np.expm1(oc * np.log1p(-min(float(c[i, 3]), 1.0 - 1e-6)))
                x = float(np.clip(v[i] * tfs + tfo, 0.0, 1.0))
                beta = 1.0 - max(x - imax, 0.0) * (1.0 + min(g, 0.0))
                A = beta * A + (1.0 - beta * A) * a
                imax = max(imax, x)
                if A >= st.depth_opacity:
                    kd = i
                    break
                if g <= -1.0 and A > st.early_termination:  # the ray ends here: its maximum is up to here
                    k = int(np.argmax(v[:i + 1]))
                    break
            if kd is not None:
                k = kd
            covered = (A > 0 and g < 1.0) or (g > 0 and covered)
        if not covered:
            k = None
    if k is None:
        return none
    return np.array([*p[k], t[k] / dlen]), int(lab[k])


def pick_planes(item, plain, p, structure):
    """Candidate planes (slots, the default first), the distances (slot -> mm) and whether p is on a section:
    - p in the cut-away region (every Pi > 0): an extruded sample; the planes whose extrusion of the structure
      reaches it (both: the overlap, Space toggles);
    - p on a cut face: the planes within tol = half a voxel diagonal of p on whose face p lies (the other plane's
      distance >= -tol), nearest first;
    - else (the volume's uncut outside): every plane, the least deep first, and on_section False."""
    planes = index_planes(item, plain)
    # a pick's sample lies within one step of the surface it hit; picks take >= 4 samples per voxel, so a
    # sample of a cut face is within half a voxel diagonal of its plane
    tol = half_diagonal_mm(item)
    d = {s: float(N @ p + C) for s, _n, N, C in planes}
    dist = {e["plane"]: e["distance"] for e in plain.get("extrusions", ()) if e["structure"] == structure}
    if all(v > 0 for v in d.values()):
        cand = [s for s in d if d[s] <= dist.get(s, 0.0) + tol]
        if cand:
            return tuple(sorted(cand, key=lambda s: d[s])), d, True
    else:
        cand = [s for s in d if abs(d[s]) <= tol and all(d[o] >= -tol for o in d if o != s)]
        if cand:
            return tuple(sorted(cand, key=lambda s: abs(d[s]))), d, True
    return tuple(sorted(d, key=lambda s: -d[s])), d, False


def pick_from_buffers(item, plain, sel_pos, sel_label, x, y):
    """The Pick at pixel (x, y) of selection buffers (FabricaError on background)."""
    lab = float(np.asarray(sel_label)[y, x])
    if lab < 0:
        raise FabricaError(f"nothing of '{item.name}' is under the mouse (background): click on the cut "
                           "face or on a structure")
    pos = np.asarray(sel_pos, np.float64)[y, x]
    p = pos[:3]
    s = int(round(lab))
    cand, d, on = pick_planes(item, plain, p, s)
    nz, ny, nx = item.array.shape
    v = np.clip(np.floor(p + 0.5).astype(np.int64), 0, [nx - 1, ny - 1, nz - 1])
    return Pick(item.name, s, tuple(int(c) for c in v), p, float(pos[3]), cand, d, on)


def pick(obj, view, x, y, settings=None, use_gpu=None, depsgraph=None):
    """Pick the structure under pixel (x, y) of ``view`` on volume ``obj`` (module doc). ``use_gpu`` None: the
    GPU unless Blender runs in background mode (then ``walk``: the same sample on the host)."""
    import bpy
    from ...render import snapshot
    item, plain = item_and_plain(obj, depsgraph)
    if settings is None:
        settings = snapshot.render_settings(bpy.context.scene, viewport=True)
    if not (0 <= x < view.width and 0 <= y < view.height):
        raise FabricaError(f"the pick ({x}, {y}) lies outside the view ({view.width} x {view.height})")
    v1 = pixel_view(view, x, y)
    if use_gpu is None:
        use_gpu = not bpy.app.background  # background mode: the gpu module draws only inside a render
    pos = None
    if use_gpu:
        try:
            pos, lab = selection_buffers(item, v1, settings)
        except Exception:  # noqa: BLE001 - the GPU failed here: the walk gives the same sample
            pos = None
    if pos is None:
        q, s = walk(item, plain, v1, settings)
        pos, lab = q[None, None], np.full((1, 1), float(s))
    return pick_from_buffers(item, plain, pos, lab, 0, 0)
