"""Unsharp masking's numpy reference (the shade hook's ``reference_shade``): its own levels (``hierarchy.level_via_sat``,
rounded to float16 as stored), the exact sliding box mean, the TF classification, Lab in float64 (``colour``)."""
from __future__ import annotations

import numpy as np

from ... import colour
from ...render import derived
from ..dsat import quantized
from . import hierarchy
from .levels import EXACT_BITS, levels_used

L_MIN = 1e-3  # as UNSHARP_L_MIN in the GLSL


def reference_level(item, k):
    """The reference's own level k: block sums from the exact uint32 SAT of the unorm16 density (not the GPU
    path's plane-by-plane sums), normalised in float64 and rounded once to float16 as the R16F texture holds."""

    def build():
        from ...render.shared import quantize_unorm16
        vmin, vmax = float(item.array.min()), float(item.array.max())
        q = quantize_unorm16(item.array, vmin, vmax)
        lv = hierarchy.level_via_sat(q, k).astype(np.float64)  # exact means (float32-rounded)
        return (lv / 65535.0).astype(np.float16)
    return derived.cached(("level_ref", item.key, int(k)), build)


def reference_box_mean(item, k, p):
    """The exact sliding k^3 box mean (hierarchy.sliding_box_mean) of the 16-bit density the GPU's table holds,
    normalised, at index-space points p (N, 3)."""
    q = quantized(item, EXACT_BITS)
    tab = derived.cached(("unsharp_box_ref", item.key, int(k)), lambda: hierarchy.sliding_table(q, k))
    return hierarchy.sliding_box_mean(q, k, p, table=tab) / 65535.0


def _classify(item, v, labels):
    """TF RGBA of normalised densities v as the ray caster classifies them (+ the label colour mix)."""
    from ...render.sampling import classify, tf_of
    tf = tf_of(item)
    return classify(item, v, tf, labels), tf[0]


def to_rgb(lab, space):
    """Lab -> RGB brought into the gamut at constant luminance (towards the grey of the same L in linear RGB)."""
    rgb = colour.lab_to_rgb(lab, space, clamp=False)
    m = rgb.min(axis=-1)
    g = colour.lab_to_rgb(np.stack([lab[:, 0], np.zeros(len(lab)), np.zeros(len(lab))], -1), space, clamp=False)[:, 1]
    out = rgb.copy()
    bad = m < 0
    t = g[bad] / (g[bad] - m[bad])
    out[bad] = g[bad, None] + t[:, None] * (rgb[bad] - g[bad, None])
    return np.maximum(out, 0.0)


def factor(L, Ls, gamma):
    """k of eq. 4.3 with the unsharped luminance kept in [0, max(L, 100)]; exactly 1 where L' = L."""
    Lp = np.clip(L + gamma * (L - Ls), 0.0, np.maximum(L, 100.0))
    return np.where(Lp == L, 1.0, Lp / L)


def reference_shade(item, plain, col, s):
    """numpy shade hook: col (N, 3) Phong colours at samples s (RefSample, with the sample's lighting)."""
    col = np.array(col, np.float64, copy=True)
    if len(col) == 0:
        return col
    space = getattr(s.settings, "working_space", None) or colour.DEFAULT_SPACE
    lab = colour.rgb_to_lab(col, space)
    L = lab[:, 0]
    ok = L > L_MIN
    if not ok.any():
        return col
    A, B = s.light if s.light is not None else (np.ones(len(col)), np.zeros(len(col)))
    idx = np.nonzero(ok)[0]
    lab, L, p = lab[idx], L[idx], s.p[idx]
    shape = item.array.shape
    if plain.get("exact", False):
        reads = {k: reference_box_mean(item, k, p) for k in levels_used(plain)}
    else:
        reads = {k: hierarchy.level_trilinear(reference_level(item, k).astype(np.float64), k, p, shape)
                 for k in levels_used(plain)}
    n = len(idx)
    kl = np.ones(n)
    kd = np.ones(n)
    w = np.zeros(n)
    if plain.get("lighten", True):
        vk = reads[int(plain["lighten_level"])]
        c, tfs = _classify(item, vk, s.label[idx])
        phong = c[:, :3] * A[idx, None] + B[idx, None]
        Lk = np.where(c[:, 3] > 0, colour.rgb_to_lab(phong, space)[:, 0], plain["air"] * L)
        kl = factor(L, Lk, plain["lighten_strength"])
        if plain.get("harmonize", False):
            thr = max(plain["harmonize_threshold"], 1e-6)
            x = np.clip(((s.v[idx] - vk) * tfs - thr) / thr, 0.0, 1.0)
            w = x * x * (3.0 - 2.0 * x)
    if plain.get("darken", True):
        vd = reads[int(plain["darken_level"])]
        c, _ = _classify(item, vd, s.label[idx])
        Ld = np.where(c[:, 3] > 0, colour.rgb_to_lab(c[:, :3], space)[:, 0], L)
        kd = factor(L, Ld, plain["darken_strength"])
    hl = lab.copy()
    hl[:, 1:] *= (1.0 - 2.0 * w)[:, None]
    base = col[idx]
    u = np.where(((kl == 1.0) & (w == 0.0))[:, None], base, to_rgb(kl[:, None] * hl, space))
    d = np.where(((kd == 1.0) & (w == 0.0))[:, None], base, to_rgb(kd[:, None] * hl, space))
    if plain.get("lighten", True) and plain.get("darken", True):
        out = 0.5 * (u + d)
    elif plain.get("lighten", True):
        out = u
    else:
        out = d
    col[idx] = out
    return col


