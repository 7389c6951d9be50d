"""VOM: Vicinity Occlusion Maps -- screen-space ambient occlusion and halos (thesis ch. 5.2, techniques.md item 2).

Pipeline per view (docs/vom.md):

1. **Pass 1, in the ray march** (``gpu_shaders/effects/vom.glsl``, only in variants with ``USE_VOM``, DVR only;
   hooks ``composited`` and ``end``): a fragment output ``out_vom`` (RG32F) = (eye distance of the first sample
   where the accumulated opacity reaches ``min(opacity, early termination)`` -- default 0.95, "full opacity" --,
   coverage 1/0). Same units as the Depth pass.
2. **VOM maps**, once per view: per pixel the nearest VOM sample over all volumes; normalised to the thesis
   convention ``d = (far - z) / (far - near)`` (1 = nearest, 0 = farthest and background) with ``near``/``far``
   the camera depths of the nearest and farthest corner of the union of the VOM volumes' bounding boxes in this
   view (clamped to the camera's clip range); quantised to 16 bits ``dq = floor(d * 65535 + 0.5)``; coverage
   ``cov``. GPU: a compute pass (``vom_maps.comp.glsl``) straight from the pass-1 textures into the table's
   layers; reference: numpy (``vom_maps``).
3. **VOM** = two exclusive uint32 2D SATs (``sat.sat2d_uint32`` layout) of ``dq`` and ``cov``, layers 1 and 2 of
   a (3, H+1, W+1) table (layer 0 zero). GPU: the compute scans of ``sat_build.comp.glsl`` on that texture;
   reference: numpy cumsums (``tables``).
4. **Screen-space pass** (``gpu_shaders/effects/vom_post.frag.glsl``; numpy ``apply_numpy``): box of half-size
   ``(sx, sy)`` around each pixel, intersected with the image (mean over the pixels inside):

   - AO (5.3-5.6), covered pixels: ``avg = sum(dq) / sum(cov) / 65535``; ``occ = (avg - d) * factor_vic``;
     ``dark = smoothstep(0, 0.99, occ)``; ``C = (1 - dark) C + dark (Color_vic, 1)``.
   - External halo (5.7-5.9), background pixels: ``avg = sum(dq) / N / 65535`` over all N box pixels;
     ``int = clamp(avg * factor_halo, 0, 1)``; ``C = (1 - int) C + int (Color_halo, 1)``.
   - Internal halo (5.10), covered pixels where ``avg - d > threshold`` (compared exactly in integers):
     ``int = clamp((avg - d) * factor_halo, 0, 1)``, same blend. AO is applied before the halos.

   Blends are premultiplied towards an opaque colour, so with film transparency the halo adds alpha and the
   composited result over any background equals the opaque-film result.

5. **Halo around one label** (setting ``label`` > 0; pass-1 variant ``USE_VOM_LABEL``, reading the core's label
   volume through ``FabSample.label``; post define ``VOM_LABEL``): a second output ``out_vom_label`` = the
   label's VOM sample as if it were rendered alone (its samples composited on their own, depth where that
   opacity reaches the threshold; rays stopped early by nearer structures march on over label samples only,
   respecting the visibility chain). Normalised like ``dq`` into ``dql``/``covl``, SAT layers 3 and 4. Both halo
   kinds are replaced by one halo: ``int = clamp(sum(dql) / N / 65535 * factor_halo)`` on every pixel the label
   does not cover, unless the full VOM says a nearer structure covers it: ``cov and dq * sum(covl) > sum(dql)``
   (exact uint, <= 65535 * 65537). It is drawn over the background and over farther structures alike.

Exactness: 16-bit depth -> any box of <= 65537 pixels (256 x 256) is exact (docs/sat.md); the vicinity is
checked against that bound (``check_vicinity``); the coverage table is exact for any image. The GPU maps are
float32 and the reference's float64, so a depth on a rounding boundary may quantise one level apart.
Up to MAX_VOLUMES volumes with VOM per frame.

The room (docs/vom.md):
    __init__.py   this front door: the settings (PARAMS -> Settings, plain, DEFAULTS), the panel, defines, the
                  effect Vom
    maps.py       what both paths share: constants, the vicinity and its check, the volumes, the view's depth range
    gpu.py        pass 1's resources and uniforms, the maps compute pass + table scans, the screen-space pass
    reference.py  the numpy reference: pass 1's hooks, the maps, the tables, the screen-space pass
    gpu_shaders/effects/vom/  vom.glsl (pass 1's hooks), vom_maps.comp.glsl, vom_post.frag.glsl
The SAT library is addon/lib/sat.py.
"""
from __future__ import annotations

from ...lib import sat
from ...render.effect import Effect
from ...render.panel import section, toggled
from ...render.params import Bool, Color, Float, Int, IntVector, Params
from . import gpu, reference
from .gpu import (LABEL_DEFINE, OUTPUTS, PUSH, post_defines, post_gpu, read_vom_texture_gpu,  # noqa: F401
                  variant_resources, vom_table_gpu)
from .maps import (BACKGROUND_DEPTH, DEPTH_BITS, LEVELS, MAX_LABEL, MAX_VOLUMES, MODES, NAME,  # noqa: F401
                   check_vicinity, depth_range, half_size, label_of, vom_indices)
from .reference import (apply_numpy, box_sums, label_halo_numpy, post_reference, reference_depth_range,  # noqa: F401
                        tables, vom_maps)

DEFINE = "USE_VOM"

PARAMS = Params(
    enabled=Bool("Vicinity Occlusion Maps", False,
                 description="Screen-space ambient occlusion and halos from the depth of the first "
                             "fully opaque sample (thesis 5.2)"),
    opacity=Float("Full Opacity", 0.95, min=0.01, max=1.0,
                  description="Accumulated opacity at which a ray's VOM depth is taken (rays stopped "
                              "by early termination count as reaching it)"),
    size=IntVector("Vicinity", (21, 21), min=1, max=255,
                   description="Vicinity box in pixels (x, y); half-size = size // 2, so the box is "
                               "2*(size//2)+1 (thesis: 10x10 to 25x25)"),
    ao=Bool("Ambient Occlusion", True, description="Darken pixels whose vicinity is nearer (eq. 5.3-5.6)"),
    factor_vic=Float("AO Factor", 2.0, min=0.0, max=50.0, description="factor_vic of eq. 5.4"),
    color_vic=Color("AO Color", (0.0, 0.0, 0.0), max=1.0, description="Color_vic of eq. 5.6"),
    halo_external=Bool("Halos", False,
                       description="Halos over the background around opaque structures (eq. 5.7-5.9)"),
    halo_internal=Bool("Internal Halos", False,
                       description="Halos over farther structures at depth discontinuities (eq. 5.10)"),
    factor_halo=Float("Halo Factor", 2.0, min=0.0, max=50.0, description="factor_halo of eq. 5.8 / 5.10"),
    color_halo=Color("Halo Color", (0.25, 0.45, 1.0), max=1.0, description="Color_halo of eq. 5.9"),
    halo_threshold=Float("Depth Threshold", 0.05, min=0.0, max=1.0,
                         description="Internal halos only where the vicinity's mean depth is nearer "
                                     "than the pixel by more than this (normalised depth)"),
    label=Int("Halo Label", 0, min=0, max=MAX_LABEL,
              description="Halos around this segmented structure only (label id of the imported "
                          "label volume; 0 = all structures): its first-hit depth alone builds the "
                          "halo, nearer structures occlude it (thesis 5.2)"),
)
plain = PARAMS.plain


@section
def draw(box, settings):
    box.prop(settings, "opacity")
    box.prop(settings, "size")
    toggled(box, settings, "ao", "factor_vic", "color_vic")
    col = box.column(align=True)
    col.prop(settings, "halo_external")
    col.prop(settings, "halo_internal")
    sub = col.column(align=True)
    sub.active = settings.halo_external or settings.halo_internal
    sub.prop(settings, "factor_halo")
    sub.prop(settings, "color_halo")
    row = sub.row()
    row.active = settings.halo_internal and settings.label == 0
    row.prop(settings, "halo_threshold")
    sub.prop(settings, "label")
    sx, sy = half_size(settings.size)
    n = (2 * sx + 1) * (2 * sy + 1)
    if n <= sat.max_box_voxels(DEPTH_BITS):
        box.label(text=f"Box {2 * sx + 1} x {2 * sy + 1} px: exact 16-bit depth sums")
    else:
        box.label(text=f"Box of {n} px > {sat.max_box_voxels(DEPTH_BITS)}: too large", icon="ERROR")


class Vom(Effect):
    """Vicinity occlusion maps: AO and halos (thesis ch. 5.2; docs/vom.md)."""
    NAME, SCOPE, DEFINE, MODES, PARAMS = NAME, "scene", DEFINE, MODES, PARAMS  # (Settings, DEFAULTS, plain: PARAMS)
    HOOKS = {"composited": "vom_composited", "end": "vom_end"}
    PUSH, OUTPUTS, POST = PUSH, OUTPUTS, True
    draw = staticmethod(draw)

    def enabled(self, settings):
        return bool(settings.enabled) and bool(settings.ao or settings.halo_external or settings.halo_internal)

    def defines(self, plain, settings=None):
        """Pass-1 variant defines (the ray march only records the VOM depth; the post pass has its own variant)."""
        d = {DEFINE: "1"}
        if label_of(plain) > 0:
            d[LABEL_DEFINE] = "1"
        return d

    def resources(self, kind, defines):
        return list(variant_resources(kind, defines))

    def needs(self, plain):
        return {"labels"} if label_of(plain) > 0 else set()

    def bind(self, shader, item, plain, view):
        gpu.bind(shader, item, plain, view)

    def reference_begin(self, item, plain, settings, rays):
        return reference.reference_begin(item, plain, settings, rays)

    def reference_composited(self, state, s, a, acc):
        reference.reference_composited(state, s, a, acc)

    def reference_end(self, state, rays, acc, depth):
        return reference.reference_end(state, rays, acc, depth)

    def post_gpu(self, frame, plain):
        gpu.post_gpu(frame, plain)

    def post_reference(self, frame, plain):
        reference.post_reference(frame, plain)


EFFECT = Vom()
Settings, DEFAULTS = Vom.Settings, Vom.DEFAULTS  # (Settings: None outside Blender)
