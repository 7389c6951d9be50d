"""Numpy reference of Fabrica's optical model, independent of the GLSL: float64, vectorised over pixels.

Same description, same sample positions (t_k = t0 + k * step, jitter off), same trilinear interpolation with
clamp-to-edge on the unorm16-quantised density, same TF lookup (linear between LUT entries), opacity per
reference length corrected by the physical length each sample stands for (a full step, the last one cut at the ray's
exit: sampling.segment_fraction), Blinn-Phong headlight with central differences,
front-to-back compositing, early ray termination, the hook chains (render/hooks.py) walked with the effects'
numpy implementors, the composite of several volumes and the background, and the post passes. Empty-space
skipping is not emulated: it must not change the result, and the tests check that.

Written apart from the GPU path on purpose: the compositing of several volumes (transmittance products here,
the 'over' recurrence on the GPU), the volume order (eye position and viewing direction here, camera-space z
there) and the effects' maps are computed differently, so a mistake on either side shows up as a difference.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import effect as effects
from . import maps, modes
from .desc import BACKGROUND_DEPTH, use_gradient_texture
from .reference_core import (RefRays, RefSample, label_table, make_rays, normal_at, ray_geometry,  # noqa: F401
                             sample_labels, visible)
from .shared import quantize_unorm16, tf_mapping
from .sampling import (box_intersect, classify, gradient_volume, lut_lookup, opacity_correct, ray_steps,  # noqa: F401
                       segment_fraction, tf_of, trilinear)


def _selection_init(shape):
    return np.zeros(shape + (4,)), np.full(shape, -1.0)


def render_item(item, view, settings, spv=None, extras=None):
    """Returns (premultiplied RGBA (H, W, 4) float64, depth (H, W)); non-DVR modes go to modes.py.

    Extra outputs (the selection buffer, the effects' reference_end results) go into ``extras``."""
    if item.mode != "DVR":
        return modes.reference_item(item, view, settings, spv=spv, extras=extras)
    spv = settings.samples_per_voxel if spv is None else spv
    step = 1.0 / spv
    vmin, vmax = float(item.array.min()), float(item.array.max())
    vol = quantize_unorm16(item.array, vmin, vmax).astype(np.float64) / 65535.0
    tf = tf_mapping(vmin, vmax, item.window)
    gvol = None
    if item.shading and use_gradient_texture(item, settings):
        gvol = [gradient_volume(vol, c).astype(np.float16).astype(np.float64) for c in range(3)]
    rays = make_rays(item, view, step)
    H, W = rays.t0.shape
    nmat = np.linalg.inv(np.asarray(item.index_to_world, dtype=np.float64)[:3, :3]).T
    acc = np.zeros((H, W, 4))
    depth = np.full((H, W), BACKGROUND_DEPTH)
    sel_pos, sel_label = _selection_init((H, W))
    sel_pos[..., 3] = BACKGROUND_DEPTH
    need = maps.core_needs(item, settings)
    nacc = np.full((H, W, 2), -1.0) if "normals" in need else None  # the normal map (render/maps.py)
    if nacc is not None:
        nwmax = np.zeros((H, W))
        npos = np.zeros((H, W, 3))
    nsteps = ray_steps(rays.t0, rays.t1, step)
    active = nsteps > 0
    ka, kd, ks, sh = settings.ambient, settings.diffuse, settings.specular, settings.shininess
    parts = effects.active(item)
    shade_hooks = classify_hooks = parts  # (an effect without a hook keeps the interface's identity)
    table = rays.table
    trackers = [(e, e.reference_begin(item, st, settings, rays)) for e, st in parts]
    k = 0
    while active.any():
        ii = np.nonzero(active)
        t = rays.t0[ii] + k * step
        p = rays.o[ii] + t[:, None] * rays.dirn[ii]
        lab = sample_labels(item, p)
        vis = visible(item, rays, ii, p, t, lab, table)
        v = trilinear(vol, p)
        c = classify(item, v, tf, lab, table)
        for eff, st in classify_hooks:  # the classify chain (effects restyle a sample's TF colour / opacity)
            c = eff.reference_classify(item, st, rays, ii, p, t, lab, c)
        hit = vis & (c[:, 3] > 0)
        if hit.any():
            hz, hy = ii[0][hit], ii[1][hit]
            a = opacity_correct(c[hit, 3], rays.oc[hz, hy] * segment_fraction(rays.t1[hz, hy], t[hit], step))
            col = c[hit, :3]
            ph = p[hit]
            grad = np.zeros_like(ph)
            if item.shading:
                for ax in range(3):
                    if gvol is not None:  # the precomputed field, stored as float16 like the GPU's
                        grad[:, ax] = trilinear(gvol[ax], ph)
                    else:
                        e = np.zeros(3)
                        e[ax] = 1.0
                        grad[:, ax] = 0.5 * (trilinear(vol, ph + e) - trilinear(vol, ph - e))
                n = grad @ nmat.T
                l2 = np.sum(n * n, axis=-1)
                ok = l2 > 1e-20
                n[ok] /= np.sqrt(l2[ok])[:, None]
                vw = rays.view_world[hz, hy]
                ndl = np.where(ok, np.abs(np.sum(n * vw, axis=-1)), 1.0)
                spec = np.where(ok, ndl ** sh, 0.0)
                light = (ka + kd * ndl, ks * spec)
                col = col * light[0][:, None] + light[1][:, None]
            else:
                light = (np.ones(len(ph)), np.zeros(len(ph)))
            s = RefSample(ph, t[hit], k, v[hit], c[hit], grad, lab[hit], (hz, hy), light, settings)
            for eff, st in shade_hooks:  # the shade chain
                col = eff.reference_shade(item, st, col, s)
            A = acc[hz, hy, 3]
            if nacc is not None:  # the normal map's sample: the largest compositing weight (first of equals)
                wfull = (1 - A) * a
                top = wfull > nwmax[hz, hy]
                nwmax[hz[top], hy[top]] = wfull[top]
                npos[hz[top], hy[top]] = ph[top]
            acc[hz, hy, :3] += ((1 - A) * a)[:, None] * col
            A_new = A + (1 - A) * a
            acc[hz, hy, 3] = A_new
            first = (depth[hz, hy] == BACKGROUND_DEPTH) & (A_new >= settings.depth_opacity)
            depth[hz[first], hy[first]] = t[hit][first] / rays.dlen[hz[first], hy[first]]
            new_sel = sel_label[hz, hy] < 0
            sel_pos[hz[new_sel], hy[new_sel], :3] = ph[new_sel]
            sel_pos[hz[new_sel], hy[new_sel], 3] = t[hit][new_sel] / rays.dlen[hz[new_sel], hy[new_sel]]
            sel_label[hz[new_sel], hy[new_sel]] = lab[hit][new_sel]
            for eff, state in trackers:  # the composited chain
                eff.reference_composited(state, s, a, acc[hz, hy])
            done = A_new > settings.early_termination
            active[hz[done], hy[done]] = False
        k += 1
        active &= nsteps > k
    out = {}
    for eff, state in trackers:  # the end chain
        out.update(eff.reference_end(state, rays, acc, depth) or {})
    if "selection" in need:
        out["out_sel_pos"] = sel_pos.astype(np.float32)
        out["out_sel_label"] = sel_label.astype(np.float32)
    if nacc is not None:
        got = nwmax > 0
        nacc[got] = normal_at(item, vol, gvol, npos[got], rays.view_world[got])
        out["out_normal"] = nacc.astype(np.float32)
    if extras is not None:
        extras.update(out)
    return acc, depth


# ----------------------------------------------------------------------------------------------- the frame
@dataclass
class RefLayer:
    item: object
    color: np.ndarray
    depth: np.ndarray
    outputs: dict = field(default_factory=dict)


@dataclass
class RefFrame:
    """The reference's frame, handed along the post passes' post_reference (each may replace ``color``)."""
    desc: object
    view: object
    layers: list
    order: list
    color: np.ndarray = None
    depth: np.ndarray = None
    extra: dict = field(default_factory=dict)

    @property
    def size(self):
        return self.view.width, self.view.height


def volume_order(items, view):
    """Front-to-back order by the distance of each box centre along the viewing direction (eye and forward
    axis from the camera's world matrix)."""
    cam = np.linalg.inv(np.asarray(view.view_matrix, np.float64))
    eye, forward = cam[:3, 3], -cam[:3, 2] / np.linalg.norm(cam[:3, 2])
    keys = []
    for it in items:
        nz, ny, nx = it.array.shape
        M = np.asarray(it.index_to_world, np.float64)
        centre = M[:3, :3] @ (0.5 * (np.array([nx, ny, nz], np.float64) - 1.0)) + M[:3, 3]
        keys.append(float(np.dot(centre - eye, forward)))
    return sorted(range(len(items)), key=lambda i: (keys[i], i))


def composite(layers, order, shape):
    """Front-to-back composite of premultiplied layers as transmittance products:
    C = sum_i T_i c_i with T_i = prod_{j < i} (1 - a_j); alpha = 1 - prod (1 - a_i); depth = min."""
    H, W = shape
    C = np.zeros((H, W, 4))
    T = np.ones((H, W))
    z = np.full((H, W), BACKGROUND_DEPTH)
    for i in order:
        c = np.asarray(layers[i].color, np.float64)
        C[..., :3] += T[..., None] * c[..., :3]
        T = T * (1.0 - c[..., 3])
        z = np.minimum(z, layers[i].depth)
    C[..., 3] = 1.0 - T
    return C, z, T


def background(desc, view, shape):
    """The background under the picture: the world colour (opaque) or nothing, then the background chain."""
    H, W = shape
    bg = np.zeros((H, W, 4))
    if not desc.film_transparent:
        bg[..., :3] = np.asarray(desc.background[:3], np.float64)
        bg[..., 3] = 1.0
    for eff, st in effects.background_parts(desc):
        bg = eff.reference_background(st, bg, view)
    return bg


def render_frame(desc, view=None, spv=None):
    view = view or desc.views[0]
    layers = []
    items, mesh = desc.volumes, None
    if desc.meshes:  # the meshes' own raster (numpy), their depth ends the volumes' rays
        from . import meshes
        mesh = meshes.raster_reference(desc.meshes, view, desc.settings)
        items = meshes.with_mesh_depth(desc.volumes, {"depth": mesh[1]})
    for it in items:
        ex = {}
        c, d = render_item(it, view, desc.settings, spv=spv, extras=ex)
        layers.append(RefLayer(it, np.asarray(c, np.float32).astype(np.float64), np.asarray(d, np.float32), ex))
    order = volume_order(desc.volumes, view)
    if mesh is not None:  # opaque, behind every volume
        layers.append(RefLayer(None, mesh[0], mesh[1]))
        order = order + [len(layers) - 1]
    C, z, T = composite(layers, order, (view.height, view.width))
    front = C.copy()  # the volumes alone, before the background (finish: frame.extra["front"])
    bg = background(desc, view, (view.height, view.width))
    C = C + T[..., None] * bg  # what the layers let through
    fr = RefFrame(desc, view, layers, order, C, z)
    fr.extra["front"] = front
    if maps.wanted(desc):  # the normal / structure maps of the finish (render/maps.py)
        maps.merge_reference(fr)
    for eff, st in effects.post_passes(desc):  # the same post passes as frame.render_frame, in numpy
        eff.post_reference(fr, st)
    for it in desc.volumes:
        for _gpu, ref_fn in modes.post_passes(it):
            ref_fn(fr, it)
    return fr


def render(desc, view=None, spv=None):
    """Reference of a whole SceneDesc view: (premultiplied RGBA (H, W, 4), depth (H, W)), like frame.render_view."""
    fr = render_frame(desc, view, spv)
    return fr.color, fr.depth
