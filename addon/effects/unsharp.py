"""Volumetric unsharp masking with a multi-scale hierarchy (thesis ch. 4; docs/unsharp.md).

At every shaded DVR sample (not only at surfaces: thesis 4.5), with C the sample's Phong colour in CIELab
``[L, a, b]`` (the scene's working colour space, ``colour.py``) and ``v_k`` the level-k average density read
trilinearly at the sample (``hierarchy``: block means of the unorm16 density, R16F textures):

    lightening (4.4)   L_k = L of Phong(TF colour of v_k) (the sample's normal and light)
                       U = (L + gamma_l (L - L_k)) / L * [L, a, b]
    darkening  (4.5)   L_tf = L of the unshaded TF colour of v_k
                       D = (L + gamma_d (L - L_tf)) / L * [L, a, b]
    both       (4.6)   colour = 0.5 (RGB(U) + RGB(D));   the opacity is never changed
    harmonized (4.2.3) where (v - v_k) in TF-window units exceeds the threshold (fully at twice it), the colour's
                       (a, b) turn to the complement (-a, -b) before 4.4 emphasises it (and 4.5, with both on)

Lightening and darkening have their own level and strength (the same level costs one fetch, two levels two).
Where the TF opacity of v_k is 0 its colour means nothing (thesis 4.2.1): the lightening takes a colour darker
than the sample's, ``L_k = air * L``; the darkening takes none (an empty neighbourhood casts no shadow:
``L_tf = L``). Guards (each tested, docs/unsharp.md): L <= 1e-3 -> the sample is left as it is (4.4 divides by
L); L' is kept in [0, max(L, 100)] (never beyond white unless the Phong colour already is: specular highlights);
a colour that leaves the gamut is brought back at constant L by mixing with the grey of that L (no hue turn from
clamping); k = 1 exactly -> the Phong colour itself (no Lab round trip: a constant volume renders exactly as
plain Phong).

Evaluation *Exact Box Mean* (``exact``): instead of the level read, the exact sliding k^3 box mean at the sample
(``hierarchy.sliding_box_mean``) from the uint32 SAT of the 16-bit density (DSAT's table): 64 fetches per level,
for the error-against-time comparison (tools/report_unsharp.py). The GLSL computes CIELab in g-space (k * Lab is
k * g, see the shader); the reference below is written in Lab.

Reference (numpy, ``reference_shade``): its own levels (``hierarchy.level_via_sat``: the exact uint32 SAT, 8
lookups per block, a different algorithm from the GPU path's ``hierarchy.level``), rounded to float16 as stored,
read with ``hierarchy.level_trilinear`` (exact weights), the LUT through ``sampling.lut_lookup``, Lab through
``colour`` in float64, the sample's lighting from the core (RefSample.light).
"""
from __future__ import annotations
from ..render.effect import Effect

import numpy as np

from .. import colour, hierarchy
from .common import BoolProperty, EnumProperty, FloatProperty, bpy, section, toggled
from ..render import gpu_util

NAME = "unsharp"
SCOPE = "volume"
DEFINE = "USE_UNSHARP"
MODES = ("DVR",)
HOOKS = {"shade": "unsharp_shade"}
SETTINGS_DEFINES = True  # the CIELab matrices follow settings.working_space
PUSH = [("VEC4", "u_unsharp_l"), ("VEC4", "u_unsharp_d"), ("VEC4", "u_unsharp_p")]
L_MIN = 1e-3  # as UNSHARP_L_MIN in the GLSL

LEVELS = hierarchy.LEVELS  # the thesis's set: 2, 3, 4, 5, 6, 8, 16, 32
_LEVEL_ITEMS = [(str(k), f"Level {k}", f"Mean of {k}x{k}x{k} voxel blocks ({k}x smaller per axis)") for k in LEVELS]

if bpy is not None:
    class Settings(bpy.types.PropertyGroup):
        enabled: BoolProperty(name="Unsharp Masking", default=False,
                              description="Enhance local contrast: lighten salient features and darken shadowed "
                                          "regions against a coarser level of the volume (thesis ch. 4)")
        lighten: BoolProperty(name="Lighten", default=True,
                              description="Lighten samples brighter than the Phong colour of their neighbourhood's "
                                          "average density (eq. 4.4)")
        lighten_level: EnumProperty(name="Level", items=_LEVEL_ITEMS, default="3",
                                    description="Hierarchy level of the neighbourhood: small levels enhance small "
                                                "details, large ones broad features (thesis: 2 to 5)")
        lighten_strength: FloatProperty(name="Strength", default=1.0, min=0.0, soft_max=4.0, max=100.0,
                                        description="Gamma of eq. 4.4: how strongly the luminance difference is added")
        darken: BoolProperty(name="Darken", default=True,
                             description="Darken samples whose shaded colour is darker than the unshaded colour of "
                                         "their neighbourhood's average density (eq. 4.5)")
        darken_level: EnumProperty(name="Level", items=_LEVEL_ITEMS, default="2",
                                   description="Hierarchy level for darkening (thesis: 2 or 3; larger levels give "
                                               "extra, unpleasant shadowed regions)")
        darken_strength: FloatProperty(name="Strength", default=1.0, min=0.0, soft_max=4.0, max=100.0,
                                       description="Gamma of eq. 4.5")
        harmonize: BoolProperty(name="Harmonized Colour", default=False,
                                description="Where a sample is much denser than its neighbourhood, turn its hue to "
                                            "the complementary one and emphasise it (thesis 4.2.3; uses the "
                                            "lightening level and strength)")
        harmonize_threshold: FloatProperty(name="Threshold", default=0.1, min=0.0, max=1.0, subtype="FACTOR",
                                           description="Density above the neighbourhood average, as a fraction of "
                                                       "the TF window, where the hue starts to turn (fully at "
                                                       "twice this)")
        evaluation: EnumProperty(
            name="Neighbourhood", default="LEVEL",
            items=[("LEVEL", "Hierarchy Level",
                    "The level-k block means read trilinearly (thesis 4.1.2): 1 texture fetch per level, levels "
                    "take 1/8 (k = 2) to 1/32768 of the volume's memory"),
                   ("EXACT", "Exact Box Mean",
                    "The exact sliding k^3 box mean around every sample from a summed-area table: 64 fetches per "
                    "level and 4 bytes per voxel (for comparison; docs/unsharp.md)")],
            description="How the average density of a sample's neighbourhood is computed")
        air: FloatProperty(name="Empty Neighbourhood", default=0.5, min=0.0, max=1.0, subtype="FACTOR",
                           description="Where the average density is transparent in the TF, the lightening "
                                       "compares with this fraction of the sample's luminance (thesis 4.2.1: a "
                                       "darker colour)")


def enabled(settings) -> bool:
    return bool(settings.enabled) and (bool(settings.lighten) or bool(settings.darken))


def plain(settings) -> dict:
    return {"lighten": bool(settings.lighten), "lighten_level": int(settings.lighten_level),
            "lighten_strength": float(settings.lighten_strength), "darken": bool(settings.darken),
            "darken_level": int(settings.darken_level), "darken_strength": float(settings.darken_strength),
            "harmonize": bool(settings.harmonize) and bool(settings.lighten),
            "harmonize_threshold": float(settings.harmonize_threshold), "air": float(settings.air),
            "exact": settings.evaluation == "EXACT"}


DEFAULTS = {"lighten": True, "lighten_level": 3, "lighten_strength": 1.0, "darken": True, "darken_level": 2,
            "darken_strength": 1.0, "harmonize": False, "harmonize_threshold": 0.1, "air": 0.5, "exact": False}


@section
def draw(box, settings):
    toggled(box, settings, "lighten", "lighten_level", "lighten_strength", "air")
    toggled(box, settings, "darken", "darken_level", "darken_strength")
    col = box.column(align=True)
    col.active = settings.lighten
    col.prop(settings, "harmonize")
    sub = col.row()
    sub.active = settings.lighten and settings.harmonize
    sub.prop(settings, "harmonize_threshold")
    box.prop(settings, "evaluation")
    if settings.lighten and settings.darken and settings.lighten_level != settings.darken_level:
        box.label(text="Two levels: two texture fetches per sample", icon="INFO")


# ----------------------------------------------------------------------------------------------- variant
def levels_used(plain) -> list:
    """The hierarchy levels a setting reads, in sampler order: [level of lv0 (lightening, else darkening),
    darkening level when it differs]."""
    out = []
    if plain.get("lighten", True):
        out.append(int(plain["lighten_level"]))
    if plain.get("darken", True) and int(plain["darken_level"]) not in out:
        out.append(int(plain["darken_level"]))
    return out


def defines(plain, settings=None) -> dict:
    space = getattr(settings, "working_space", None) or colour.DEFAULT_SPACE
    d = {DEFINE: "1", **colour.glsl_defines(space)}
    if plain.get("lighten", True):
        d["UNSHARP_LIGHTEN"] = "1"
        if plain.get("harmonize", False):
            d["UNSHARP_HARMONIZE"] = "1"
    if plain.get("darken", True):
        d["UNSHARP_DARKEN"] = "1"
    if len(levels_used(plain)) == 2:
        d["UNSHARP_TWO_LEVELS"] = "1"
    if plain.get("exact", False):
        d["UNSHARP_EXACT"] = "1"
    return d


def variant_resources(attr, defines):
    """One level sampler, or two when lightening and darkening read different levels (the exact box mean: the
    summed-area table only)."""
    if attr == "SAMPLERS":
        if "UNSHARP_EXACT" in defines:
            return [("UINT_3D", "u_unsharp_sat")]
        s = [("FLOAT_3D", "u_unsharp_lv0")]
        return s + [("FLOAT_3D", "u_unsharp_lv1")] if "UNSHARP_TWO_LEVELS" in defines else s
    return {"PUSH": PUSH, "OUTPUTS": []}[attr]


# ----------------------------------------------------------------------------------------------- GPU
def level_texture(item, k):
    """The R16F 3D texture of level k (derived.hierarchy_level), cached by (volume key, k)."""
    from ..render import derived
    lv = derived.hierarchy_level(item, k)

    def make():
        gpu_util.check_texture_size(lv.shape, f"level {k} of the hierarchy")
        return gpu_util.texture_3d(lv.astype(np.float32), "R16F")
    return gpu_util.texture(("level", item.key, int(k)), make, depth=lv.shape[0])


EXACT_BITS = 16  # the unorm16 density's own resolution: boxes up to 65537 voxels (k <= 40) are exact in uint32


def sat_texture(item):
    """The R32UI summed-area table of the 16-bit density for the exact box means: DSAT's table (the same cache
    entries, shared when DSAT runs per sample at 16 bits)."""
    from . import dsat, sat
    S = dsat.table(item, EXACT_BITS)

    def make():
        gpu_util.check_texture_size(S.shape, "the summed-area table of the exact box mean (one more voxel per axis)")
        return sat.upload_uint32_texture_gpu(S)
    return gpu_util.texture(("dsat", item.key, EXACT_BITS), make, depth=S.shape[0])


def level_scale(item, k):
    """uv scale (x, y, z) of level k: uv = (p + 0.5) * scale (hierarchy.uv_scale)."""
    scale, _off = hierarchy.uv_scale(k, hierarchy.level_shape(item.array.shape, k))
    return tuple(float(v) for v in scale)


def bind(shader, item, plain, view):
    ks = levels_used(plain)
    kd = int(plain["darken_level"]) if plain.get("darken", True) else ks[0]
    gpu_util.set_uniform(shader, "u_unsharp_l", (*level_scale(item, ks[0]), float(plain["lighten_strength"])))
    gpu_util.set_uniform(shader, "u_unsharp_d", (*level_scale(item, kd), float(plain["darken_strength"])))
    gpu_util.set_uniform(shader, "u_unsharp_p", (float(plain["air"]), float(plain["harmonize_threshold"]),
                                                 float(ks[0]), float(kd)))
    if plain.get("exact", False):
        shader.uniform_sampler("u_unsharp_sat", sat_texture(item))
        return
    from ..render import derived
    derived.hierarchy_levels(item, ks)  # both levels in one pass over the volume when neither is built yet
    shader.uniform_sampler("u_unsharp_lv0", level_texture(item, ks[0]))
    if len(ks) == 2:
        shader.uniform_sampler("u_unsharp_lv1", level_texture(item, ks[1]))


def level_bytes(item, plain) -> int:
    """GPU bytes of the levels a setting uses (R16F: 2 per texel)."""
    return sum(hierarchy.level_bytes(item.array.shape, k, 2) for k in levels_used(plain))


# ----------------------------------------------------------------------------------------------- numpy model
def reference_level(item, k):
    """The reference's own level k: block sums from the exact uint32 SAT of the unorm16 density (not the GPU
    path's plane-by-plane sums), normalised in float64 and rounded once to float16 as the R16F texture holds."""
    from ..render import derived

    def build():
        from ..render.desc import quantize_unorm16
        vmin, vmax = float(item.array.min()), float(item.array.max())
        q = quantize_unorm16(item.array, vmin, vmax)
        lv = hierarchy.level_via_sat(q, k).astype(np.float64)  # exact means (float32-rounded)
        return (lv / 65535.0).astype(np.float16)
    return derived.cached(("level_ref", item.key, int(k)), build)


def reference_box_mean(item, k, p):
    """The exact sliding k^3 box mean (hierarchy.sliding_box_mean) of the 16-bit density the GPU's table holds,
    normalised, at index-space points p (N, 3)."""
    from ..render import derived
    from . import dsat
    q = dsat.quantized(item, EXACT_BITS)
    tab = derived.cached(("unsharp_box_ref", item.key, int(k)), lambda: hierarchy.sliding_table(q, k))
    return hierarchy.sliding_box_mean(q, k, p, table=tab) / 65535.0


def _classify(item, v, labels):
    """TF RGBA of normalised densities v as the ray caster classifies them (+ the label colour mix)."""
    from ..render.sampling import classify, tf_of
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


# ----------------------------------------------------------------------------------------- the effect
class _Unsharp(Effect):
    """Unsharp masking of the shaded colour (thesis ch. 4; docs/unsharp.md)."""
    NAME = NAME
    SCOPE = SCOPE
    DEFINE = DEFINE
    MODES = MODES
    HOOKS = HOOKS
    PUSH = PUSH
    DEFAULTS = DEFAULTS
    Settings = globals().get("Settings")  # None outside Blender
    enabled = staticmethod(enabled)
    plain = staticmethod(plain)
    draw = staticmethod(draw)
    bind = staticmethod(bind)
    reference_shade = staticmethod(reference_shade)

    def defines(self, plain, settings=None):
        return defines(plain, settings)

    def resources(self, kind, defines):
        return list(variant_resources(kind, defines))


EFFECT = _Unsharp()
