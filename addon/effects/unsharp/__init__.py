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

The room (docs/unsharp.md):
    __init__.py   this front door: the settings (PARAMS -> Settings, plain, DEFAULTS), the panel, defines, the
                  effect Unsharp
    hierarchy.py  the multi-scale hierarchy (pure numpy: levels, their texel mapping, the exact sliding box mean)
    levels.py     the levels a setting reads (built in the core's derived-data cache), their textures, bind
    reference.py  the numpy reference of the shade hook
    gpu_shaders/effects/unsharp/unsharp.glsl  the shade hook (with lib/cielab.glsl and lib/sat.glsl)
CIELab (colour.py, lib/cielab.glsl) is shared with the finish and the importer; the SAT library is addon/lib/sat.py.
"""
from __future__ import annotations

from ... import colour
from ...render.effect import Effect
from ...render.panel import section, toggled
from ...render.params import Bool, Enum, Float, Params
from . import hierarchy, levels, reference
from .levels import (EXACT_BITS, PUSH, hierarchy_level, hierarchy_levels, level_bytes, level_scale,  # noqa: F401
                     level_texture, levels_used, sat_texture, variant_resources)
from .reference import L_MIN, factor, reference_box_mean, reference_level, reference_shade, to_rgb  # noqa: F401

NAME = "unsharp"
DEFINE = "USE_UNSHARP"
LEVELS = hierarchy.LEVELS  # the thesis's set: 2, 3, 4, 5, 6, 8, 16, 32
_LEVEL_ITEMS = [(str(k), f"Level {k}", f"Mean of {k}x{k}x{k} voxel blocks ({k}x smaller per axis)") for k in LEVELS]


def _pass(name, label, level, about, level_about, strength_about):
    """The toggle, hierarchy level (an int in plain) and strength (the gamma of eq. 4.4 / 4.5) of one of the two
    passes, lighten and darken: {name, name_level, name_strength}."""
    return {name: Bool(label, True, description=about),
            f"{name}_level": Enum("Level", level, items=_LEVEL_ITEMS, plain=(f"{name}_level", int),
                                  description=level_about),
            f"{name}_strength": Float("Strength", 1.0, min=0.0, soft_max=4.0, max=100.0, description=strength_about)}


PARAMS = Params(
    enabled=Bool("Unsharp Masking", False,
                 description="Enhance local contrast: lighten salient features and darken shadowed "
                             "regions against a coarser level of the volume (thesis ch. 4)"),
    **_pass("lighten", "Lighten", "3",
            "Lighten samples brighter than the Phong colour of their neighbourhood's average density (eq. 4.4)",
            "Hierarchy level of the neighbourhood: small levels enhance small details, large ones broad features "
            "(thesis: 2 to 5)",
            "Gamma of eq. 4.4: how strongly the luminance difference is added"),
    **_pass("darken", "Darken", "2",
            "Darken samples whose shaded colour is darker than the unshaded colour of their neighbourhood's "
            "average density (eq. 4.5)",
            "Hierarchy level for darkening (thesis: 2 or 3; larger levels give extra, unpleasant shadowed regions)",
            "Gamma of eq. 4.5"),
    harmonize=Bool("Harmonized Colour", False, plain=None,  # in plain only with lighten (below)
                   description="Where a sample is much denser than its neighbourhood, turn its hue to "
                               "the complementary one and emphasise it (thesis 4.2.3; uses the "
                               "lightening level and strength)"),
    harmonize_threshold=Float("Threshold", 0.1, min=0.0, max=1.0, subtype="FACTOR",
                              description="Density above the neighbourhood average, as a fraction of "
                                          "the TF window, where the hue starts to turn (fully at "
                                          "twice this)"),
    evaluation=Enum(
        "Neighbourhood", "LEVEL", plain=("exact", lambda v: v == "EXACT"),
        items=[("LEVEL", "Hierarchy Level",
                "The level-k block means read trilinearly (thesis 4.1.2): 1 texture fetch per level, levels "
                "take 1/8 (k = 2) to 1/32768 of the volume's memory"),
               ("EXACT", "Exact Box Mean",
                "The exact sliding k^3 box mean around every sample from a summed-area table: 64 fetches per "
                "level and 4 bytes per voxel (for comparison; docs/unsharp.md)")],
        description="How the average density of a sample's neighbourhood is computed"),
    air=Float("Empty Neighbourhood", 0.5, min=0.0, max=1.0, subtype="FACTOR",
              description="Where the average density is transparent in the TF, the lightening "
                          "compares with this fraction of the sample's luminance (thesis 4.2.1: a "
                          "darker colour)"),
)
DEFAULTS = PARAMS.defaults(harmonize=False)


def plain(settings) -> dict:
    return PARAMS.plain(settings, harmonize=bool(settings.harmonize) and bool(settings.lighten))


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


class Unsharp(Effect):
    """Unsharp masking of the shaded colour (thesis ch. 4; docs/unsharp.md)."""
    NAME, DEFINE, PARAMS, DEFAULTS = NAME, DEFINE, PARAMS, DEFAULTS  # (Settings: from PARAMS)
    HOOKS = {"shade": "unsharp_shade"}
    PUSH = PUSH
    plain, draw = staticmethod(plain), staticmethod(draw)  # (plain: harmonize only with lighten)

    def enabled(self, settings):
        return bool(settings.enabled) and (bool(settings.lighten) or bool(settings.darken))

    def defines(self, plain, settings=None):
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

    def resources(self, kind, defines):
        return list(variant_resources(kind, defines))

    def bind(self, shader, item, plain, view):
        levels.bind(shader, item, plain, view)

    def reference_shade(self, item, plain, col, s):
        return reference.reference_shade(item, plain, col, s)


EFFECT = Unsharp()
Settings = Unsharp.Settings  # None outside Blender
