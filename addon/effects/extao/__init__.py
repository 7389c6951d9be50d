"""Extinction-SAT ambient occlusion and directional soft shadows (issue 21; Schlegel, Makhinya & Pajarola, IEEE TVCG
2011, "Extinction-based shading and illumination in GPU volume ray-casting"). docs/extao.md.

DSAT (dsat.py) takes the TF opacity of a box's *mean density*: with a bone TF the mean density of a large box is
soft tissue, opacity 0, so large vicinities report no occlusion although rays hit bone. Here the summed quantity
is the TF-classified **extinction coefficient**, so a box sum is the box's optical depth exactly (up to the
quantisation of the coefficient):

    tau_v = min(-ln(1 - alpha_TF(v)), TAU_MAX)         optical depth of one opacity reference length of voxel v
    sigma_v = tau_v / ref_mm                            extinction per mm (docs/architecture.md, opacity per mm)
    q_v   = round(tau_v / TAU_MAX * (2^B - 1))          B-bit integer; exclusive uint32 SAT of q (sat.py)
    mean tau of a box [lo, hi) = sum(q) / count * TAU_MAX / (2^B - 1)

``alpha_TF`` is the post-classified LUT alpha times the opacity scale (the ray caster's classification of the
unorm16 density at the voxel centre). ALPHA_MAX = 1 - 1e-4 caps the coefficient (TAU_MAX = ln 1e4 = 9.21 per
reference length: an opaque voxel lets 1e-4 through per reference length, invisible after one voxel); alpha = 0
gives q = 0 exactly.

Ambient occlusion at voxel v (half-size s = size // 2, the thesis's 8 sub-boxes, voxel-centred like DSAT's
occlusion volume: per axis [v - s, v + 1) or [v, v + s + 1)):

    occ   = mean_i (1 - exp(-tau_i)),   tau_i = sum_k mean_tau(shell_k of octant i) * (r_k - r_(k-1)) * g / ref_mm

with the nested radii r_k = s/4, s/2, s (``ao_radii``; g: geometric mean voxel spacing in mm): each octant's rays
cross the shells in turn, each through its mean extinction (exact for a uniform box; the shells restore the rays'
weighting of near material that one box's volume mean misses). Directional soft shadow toward a light (unit index-space direction l,
``m`` = mm per index unit along l): a cone of boxes along the ray p + t l, box k covering [e_k, e_k + 2 h_k] with
e_0 = e_near, h_k = max(1, e_k tan(theta) / (1 - tan(theta))) (so the box's half-width is tan(theta) times its
centre distance: a cone of half-angle theta), capped at H_MAX, until e reaches the shadow length. Before e_near the
cone is narrower than a voxel: there the central ray samples the density texture like the ray caster does
(trilinear density, then the TF: post-classified), every NEAR_STEP from 0.5 voxel out (midpoints), e_near =
0.5 + NEAR_STEP x n_near, n_near = floor((min(1 / tan(theta), NEAR_MAX) - 0.5) / NEAR_STEP):

    T = exp(-(sum_s tau(TF(density(p + t_s l))) NEAR_STEP + sum_k mean_tau_k 2 h_k) * m / ref_mm)
    box k = per axis [round(c - h), round(c + h)), c = p + (e + h) l

Both go into one shading factor F = (1 - k occ) (1 - ks (1 - T)) (k = strength, ks = shadow strength), computed
on the GPU by a compute pass (extao_occ.comp.glsl) at the points of a grid of step r (voxel centres; the needed
bricks only, as DSAT's occlusion volume), rebuilt with the table when the TF changes. With precomputed gradients
F rides in the gradient texture's w (r = 1: written in place; r > 1: an R16F grid upsampled into w by DSAT's
upsampling shader), so a shaded sample fetches nothing extra; without them (or when DSAT's occlusion volume holds
w) its own R16F grid is read trilinearly. The table is built on the GPU from the density texture
(extao_sigma.comp.glsl: classification + quantisation of the occupied bricks only into the cleared, zero-padded
R32UI image, then sat.scan_sat3d_gpu's three scans): nothing is uploaded on a TF edit but the LUT and the brick
list.

Shading (shade hook ``extao_shade``): ``col * F``; with a sun (not the head light) the head light's diffuse term is
first replaced by the sun's, ``col + tf.rgb (ka + kd |n.L| - A)`` (A = the core's ambient + diffuse; the
highlight stays).

Reference (numpy, ``reference_shade``): float64 tau from the unorm16 densities, its own float64 SAT and box
walk; the grid points' values rounded to float16 as stored, interpolated trilinearly. Analytic cases
(tests/test_extao.py): a uniform box's optical depth (box sum = sigma x volume in mm^3 exactly), a cube's
shadow on a plane against the cone model's analytic penumbra (box / cube overlap volumes).

The room: ``__init__.py`` (this file: the settings declared once, the panel, the Effect), ``consts.py`` (its name and
ray-march resources), ``shared.py`` (the geometry and keys both paths use), ``gpu.py`` (the GPU table, the factor
pass, prepare / bind), ``reference.py`` (numpy); GLSL in gpu_shaders/effects/extao/; tests/test_extao.py;
the Monte-Carlo truth in tools/extao_truth.py; docs/extao.md.
"""
from __future__ import annotations

from ...render import params as P
from ...render.effect import Effect
from ...render.panel import section
from . import gpu, reference, shared
from .consts import DEFINE, HOOKS, MODES, NAME, PUSH, SAMPLERS, SCOPE  # noqa: F401
from .gpu import (bind, defines, extinction_table, fill_factor, gradient_w, occlusion_texture,  # noqa: F401
                  prepare, release, table_box, table_key, variant_resources, volume_key)
from .reference import (RefTable, reference_factor, reference_grid, reference_levels, reference_occ,  # noqa: F401
                        reference_shade, reference_table, reference_tau, reference_transmittance)
from .shared import (ALPHA_MAX, GRID_BUDGET, H_MAX, H_MIN, MAX_BOXES, NEAR_MAX, NEAR_STEP, TAU_MAX,  # noqa: F401
                     adjust_item, ao_radii, bits_for, factor, grid_step, half_size, largest_box, light_index,
                     light_world, near_end, near_samples, ref_mm, shadow_boxes, spacing, voxel_length)

PARAMS = P.Params(
    enabled=P.Bool("Extinction Ambient Occlusion", False,
                   description="Ambient occlusion from a summed-area table of the TF's extinction coefficient (the "
                               "optical depth of a box exactly; rebuilt on a TF edit)"),
    size=P.Int("Vicinity", 16, min=2, max=80,
               description="Edge of the vicinity box in voxels; 8 octant boxes of size/2 + 1 voxels"),
    strength=P.Float("Strength", 0.8, min=0.0, max=1.0, description="How much of the light full occlusion takes away"),
    shadows=P.Bool("Soft Shadows", False,
                   description="Directional soft shadows toward the scene's sun (or a head light) from the same "
                               "table: a cone of boxes toward the light"),
    shadow_strength=P.Float("Shadow Strength", 0.7, min=0.0, max=1.0,
                            description="How much of the light a full shadow takes away (the rest: the ambient "
                                        "share)"),
    softness=P.Float("Softness", 8.0, min=0.5, max=30.0, subtype="NONE",
                     description="Half-angle of the shadow cone in degrees (larger: softer)"),
    length=P.Int("Shadow Length", 96, min=2, max=1024,
                 description="How far (voxels) the shadow cone reaches toward the light"),
    light=P.Enum("Light", "AUTO", items=[
        ("AUTO", "Scene Sun", "The scene's first visible sun light (by name); a head light without one"),
        ("HEAD", "Head Light", "Toward the scene camera (the shadow volume is recomputed when the camera moves)")]),
    grid=P.Enum("Grid", "AUTO", items=[
        ("AUTO", "Auto", "Every voxel for small scans, coarser (interpolated) for large ones"),
        ("1", "Every Voxel", ""), ("2", "Every 2nd Voxel", ""), ("3", "Every 3rd Voxel", ""),
        ("4", "Every 4th Voxel", "")],
        description="Spacing of the points where occlusion and shadow are computed"),
)
Settings = PARAMS.property_group("Settings", __name__)
_LIGHT = {"light_dir": None, "head": True}  # set per item by adjust_item (the light's world direction)
DEFAULTS = PARAMS.defaults(**_LIGHT)


def enabled(settings) -> bool:
    return bool(settings.enabled)


def plain(settings) -> dict:
    return PARAMS.plain(settings, **_LIGHT)


@section
def draw(box, settings):
    col = box.column(align=True)
    for name in ("size", "strength"):
        col.prop(settings, name)
    col = box.column(align=True)
    col.prop(settings, "shadows")
    sub = col.column(align=True)
    sub.active = settings.shadows
    for name in ("light", "shadow_strength", "softness", "length"):
        sub.prop(settings, name)
    box.prop(settings, "grid")
    try:
        box.label(text=f"Exact {bits_for(plain(settings))}-bit extinction table")
    except Exception as e:  # noqa: BLE001 - shown to the user
        box.label(text=str(e), icon="ERROR")


class ExtAO(Effect):
    """Extinction-SAT ambient occlusion and soft shadows (docs/extao.md)."""
    NAME, SCOPE, DEFINE, MODES, HOOKS, SAMPLERS, PUSH = NAME, SCOPE, DEFINE, MODES, HOOKS, SAMPLERS, PUSH
    DEFAULTS = DEFAULTS
    Settings = Settings

    def plain(self, settings):
        return plain(settings)

    def draw(self, layout, settings):
        draw(layout, settings)

    def defines(self, plain, settings=None):
        return gpu.defines(plain)

    def resources(self, kind, defines):
        return list(gpu.variant_resources(kind, defines))

    # the rest is the room's own functions (no per-method wrappers)
    adjust_item = staticmethod(shared.adjust_item)
    gradient_w = staticmethod(gpu.gradient_w)
    prepare = staticmethod(gpu.prepare)
    bind = staticmethod(gpu.bind)
    reference_shade = staticmethod(reference.reference_shade)


EFFECT = ExtAO()
