"""Numpy reference of Fabrica's optical model, independent of the GLSL: float64, vectorised over pixels.

Same description, same sample positions (t_k = t_enter + k * step, jitter off), same trilinear interpolation
with clamp-to-edge on the unorm16-quantised density, same TF lookup (linear between LUT entries), the same
opacity correction, Blinn-Phong headlight with central differences, front-to-back compositing and early ray
termination. Empty-space skipping is not emulated: it must not change the result, and the tests check that.
"""
from __future__ import annotations

import numpy as np

from .. import effects
from .desc import BACKGROUND_DEPTH, pixel_ndc, quantize_unorm16, rays_for, tf_mapping, use_gradient_texture


def trilinear(vol, p):
    """Trilinear interpolation of vol[z, y, x] at index-space points p[..., (x, y, z)], clamp to edge
    (texture() with CLAMP_TO_EDGE: coordinates outside [0, n-1] take the border value)."""
    nz, ny, nx = vol.shape
    out_shape = p.shape[:-1]
    p = p.reshape(-1, 3)
    res = np.zeros(p.shape[0])
    idx = []
    for c, n in enumerate((nx, ny, nz)):
        f = np.clip(p[:, c], 0.0, n - 1.0)
        i0 = np.minimum(np.floor(f).astype(np.int64), max(n - 2, 0))
        w = f - i0
        if n == 1:
            i0 = np.zeros_like(i0)
            w = np.zeros_like(w)
        idx.append((i0, np.minimum(i0 + 1, n - 1), w))
    (x0, x1, wx), (y0, y1, wy), (z0, z1, wz) = idx
    for zi, wzv in ((z0, 1 - wz), (z1, wz)):
        for yi, wyv in ((y0, 1 - wy), (y1, wy)):
            for xi, wxv in ((x0, 1 - wx), (x1, wx)):
                res += wzv * wyv * wxv * vol[zi, yi, xi]
    return res.reshape(out_shape)


def gradient_volume(vol, component):
    """Edge-clamped central difference of vol[z, y, x] at voxel centres along x (0), y (1) or z (2)."""
    ax = 2 - component
    n = vol.shape[ax]
    idx = np.arange(n)
    return 0.5 * (np.take(vol, np.minimum(idx + 1, n - 1), axis=ax) - np.take(vol, np.maximum(idx - 1, 0), axis=ax))


def lut_lookup(lut, x):
    """Linear interpolation between LUT entries at positions x in [0, 1] (clamped)."""
    n = lut.shape[0]
    u = np.clip(x, 0.0, 1.0) * (n - 1)
    grid = np.arange(n, dtype=np.float64)
    return np.stack([np.interp(u, grid, lut[:, c]) for c in range(4)], axis=-1)


def opacity_correct(a, step):
    a = np.clip(a, 0.0, 1.0 - 1e-6)
    return -np.expm1(step * np.log1p(-a))


def box_intersect(o, d, lo, hi):
    safe = np.where(np.abs(d) < 1e-12, np.where(d < 0, -1e-12, 1e-12), d)  # as the GLSL: no 0 * inf
    inv = 1.0 / safe
    ta = (lo - o) * inv
    tb = (hi - o) * inv
    tmin = np.minimum(ta, tb).max(axis=-1)
    tmax = np.maximum(ta, tb).min(axis=-1)
    return tmin, tmax


def ray_geometry(item, view):
    rays = rays_for(view, item.index_to_world)
    X, Y = pixel_ndc(view.width, view.height)
    o = rays.O0 + X[..., None] * rays.Ox + Y[..., None] * rays.Oy
    d = rays.D0 + X[..., None] * rays.Dx + Y[..., None] * rays.Dy
    dlen = np.linalg.norm(d, axis=-1)
    dirn = d / dlen[..., None]
    nz, ny, nx = item.array.shape
    t0, t1 = box_intersect(o, dirn, np.full(3, -0.5), np.array([nx, ny, nz], float) - 0.5)
    t0 = np.maximum(t0, rays.near * dlen)
    t1 = np.minimum(t1, rays.far * dlen)
    return o, dirn, dlen, t0, t1


def ray_steps(t0, t1, step):
    """Samples per ray, t_k = t0 + k*step <= t1 (the GLSL's nsteps); 0 for rays that miss the box."""
    hit = np.isfinite(t0) & np.isfinite(t1) & (t0 <= t1)
    span = np.where(hit, t1, 0.0) - np.where(hit, t0, 0.0)
    return np.where(hit, np.floor(span / step) + 1, 0).astype(np.int64)


def render_item(item, view, settings, spv=None, extras=None):
    """Returns (premultiplied RGBA (H, W, 4) float64, depth (H, W)); non-DVR modes go to modes.py.

    Effects with extra ray-march outputs (``reference_begin``/``reference_composited``/``reference_end``, e.g.
    VOM) put them into ``extras`` like the GPU path."""
    if item.mode != "DVR":
        from . import modes
        return modes.reference_item(item, view, settings, spv=spv)
    spv = settings.samples_per_voxel if spv is None else spv
    step = 1.0 / spv
    vmin, vmax = float(item.array.min()), float(item.array.max())
    vol = quantize_unorm16(item.array, vmin, vmax).astype(np.float64) / 65535.0
    tfs, tfo = tf_mapping(vmin, vmax, item.window)
    lut = np.asarray(item.lut, dtype=np.float64)
    gvol = None
    if item.shading and use_gradient_texture(item, settings):
        gvol = [gradient_volume(vol, c).astype(np.float16).astype(np.float64) for c in range(3)]
    o, dirn, dlen, t0, t1 = ray_geometry(item, view)
    H, W = t0.shape
    g3 = np.asarray(item.index_to_world, dtype=np.float64)[:3, :3]
    nmat = np.linalg.inv(g3).T
    view_world = -(dirn @ g3.T)
    view_world /= np.linalg.norm(view_world, axis=-1, keepdims=True)
    acc = np.zeros((H, W, 4))
    depth = np.full((H, W), BACKGROUND_DEPTH)
    nsteps = ray_steps(t0, t1, step)
    active = nsteps > 0
    ka, kd, ks, sh = settings.ambient, settings.diffuse, settings.specular, settings.shininess
    effect_hooks = [(e, st) for e, st in effects.active(item) if hasattr(e, "reference_shade")]
    # what a tracker needs to march on after early termination (VOM's per-label depth)
    geometry = {"o": o, "dirn": dirn, "dlen": dlen, "t0": t0, "nsteps": nsteps, "step": step, "vol": vol,
                "alpha": lambda v: np.clip(lut_lookup(lut, v * tfs + tfo)[..., 3] * item.opacity_scale, 0.0, 1.0)}
    trackers = [(e, e.reference_begin(item, st, settings, (H, W), geometry)) for e, st in effects.active(item)
                if hasattr(e, "reference_begin")]
    k = 0
    while active.any():
        ii = np.nonzero(active)
        t = t0[ii] + k * step
        p = o[ii] + t[:, None] * dirn[ii]
        v = trilinear(vol, p)
        c = lut_lookup(lut, v * tfs + tfo)
        a_raw = np.clip(c[:, 3] * item.opacity_scale, 0.0, 1.0)
        hit = a_raw > 0
        if hit.any():
            a = opacity_correct(a_raw[hit], step)
            col = c[hit, :3]
            if item.shading:
                ph = p[hit]
                grad = np.empty_like(ph)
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
                vw = view_world[ii][hit]
                ndl = np.where(ok, np.abs(np.sum(n * vw, axis=-1)), 1.0)
                spec = np.where(ok, ndl ** sh, 0.0)
                col = col * (ka + kd * ndl)[:, None] + ks * spec[:, None]
            for eff, st in effect_hooks:  # the effects' FAB_HOOK_SHADE
                col = eff.reference_shade(item, st, col, p[hit], a_raw[hit])
            hz, hy = ii[0][hit], ii[1][hit]
            A = acc[hz, hy, 3]
            acc[hz, hy, :3] += ((1 - A) * a)[:, None] * col
            A_new = A + (1 - A) * a
            acc[hz, hy, 3] = A_new
            first = (depth[hz, hy] == BACKGROUND_DEPTH) & (A_new >= settings.depth_opacity)
            depth[hz[first], hy[first]] = t[hit][first] / dlen[hz[first], hy[first]]
            for eff, state in trackers:  # the effects' FAB_HOOK_COMPOSITED
                eff.reference_composited(state, hz, hy, t[hit], A_new, dlen[hz, hy], p[hit], a)
            done = A_new > settings.early_termination
            active[hz[done], hy[done]] = False
        k += 1
        active &= nsteps > k
    for eff, state in trackers:
        if extras is not None:
            extras.update(eff.reference_end(state))
    return acc, depth


def render(desc, view=None):
    """Reference of a whole SceneDesc view: composited over the background like the engine."""
    from .gpu_raycast import composite, volume_order
    view = view or desc.views[0]
    extras = [{} for _ in desc.volumes]
    layers = [tuple(np.asarray(x, np.float32) for x in render_item(it, view, desc.settings, extras=ex))
              for it, ex in zip(desc.volumes, extras)]
    rgba, depth = composite(layers, desc.background, desc.film_transparent, order=volume_order(desc.volumes, view),
                            size=(view.height, view.width))
    for eff, st in effects.post_passes(desc):  # the same post passes as frame.render_view, in numpy
        rgba = eff.post_reference(desc, view, st, rgba, depth, extras)
    from . import modes
    for it in desc.volumes:  # per-volume post passes (frame.render_view), in numpy
        for _gpu, ref_fn in modes.post_passes(it):
            rgba = ref_fn(it, view, rgba)
    return rgba, depth
