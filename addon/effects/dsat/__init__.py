"""DSAT: volumetric ambient occlusion from a Density Summed Area Table (thesis ch. 5.3, techniques.md item 3).

A 3D SAT of the quantised *densities* (not opacities) is built once per volume and cached (derived data keyed by
the volume key and the bit depth only: a TF, window or opacity change never rebuilds it). At a shaded sample ``p``
(index space) with split corner ``c = floor(p) + 1`` (the lattice corner at the middle of the voxel cell that
holds p) and half-size ``s``:

    octant i (bits bx, by, bz):  per axis [c - s, c) if bit = 0, [c, c + s) if bit = 1          (s^3 voxels)
    avg_i = mean density of octant i (the part inside the volume; an empty box counts as opacity 0)
    occ   = sqrt( sum_i Opacity(avg_i) / 8 )                                            (5.13)
    dark  = smoothstep(min_dark, 0.99, occ)                                              (5.14)
    C     = max(Phong - dark * Color_vic, 0)                                             (5.15)

``Opacity()`` is the TF alpha of the mean density through the same window mapping and LUT as the ray caster
(post-classification, times the volume's opacity scale, clamped to [0, 1]; not opacity-corrected: it is a
per-voxel-length opacity). The '1 box' variant uses the single vicinity box ``[c - s, c + s)``:
``occ = sqrt(Opacity(avg))``. The effect is applied at samples whose TF opacity exceeds ``min_opacity`` (the
thesis's "opaque structures"), or at every sample.

Exactness: box sums are exact uint32 (docs/sat.md). The bit depth is chosen from the largest box actually queried
(octants: ``s^3``, 1 box: ``(2s)^3``) with ``sat.choose_bits``; ``quantization(item, plain)`` reports the
resulting step in data units. GPU: the numpy table is uploaded bit-exactly as R32UI (``usampler3D u_dsat``).

Two evaluations (setting ``evaluation``):
- **Occlusion volume** (default): occ at every voxel centre ``v`` with voxel-centred octants ``[v - s, v + 1)`` /
  ``[v, v + s + 1)`` per axis (``voxel_boxes``: (s+1)^3 voxels, overlapping at v), computed **on the GPU** by a
  compute pass (``gpu_shaders/effects/dsat_occ.comp.glsl``) from the table, only in bricks a shaded sample can
  read (the occupancy bricks dilated by one brick), written into the gradient texture's w in place (or its own
  R16F volume without precomputed gradients); shaded samples read it trilinearly (no fetch of its own with the
  gradient texture). A TF edit re-runs the pass; nothing is uploaded.
- **Per sample**: the 27-fetch octant lookup at the sample's split corner.

Reference (numpy, ``reference_shade``): its own float64 summed-area table of the same quantised densities
(exact for these integers), the boxes clamped to the volume, eq. 5.13 at the voxels the sample interpolates
(occlusion volume, rounded to float16 as stored) or at the split corner (per sample). No array is shared with
the GPU path.

The vicinity size parameter is the edge of the whole vicinity in voxels (the thesis's "40 x 40 x 40"):
``s = size // 2``, so size 16 -> s = 8, octants 8^3, whole box 16^3.

Cost: the 8 octants touch without overlapping, so their corners are one 3x3x3 lattice around c: 27 table fetches
per shaded sample instead of 64 (the earlier octants overlapped at the centre voxel and needed 4 corners per
axis), and the split sits within half a voxel of the sample in every direction.

The room (docs/dsat.md):
    __init__.py   this front door: the settings (PARAMS -> Settings, plain, DEFAULTS), the panel, the effect DSAT
    build.py      the density table, its bit depth, the boxes, the occlusion grid (step, size, bricks, cache key)
    gpu.py        the variant's resources, the table upload, the occlusion compute pass + upsampling, prepare / bind
    reference.py  the numpy reference of the shade hook (its own float64 table)
    gpu_shaders/effects/dsat/  dsat.glsl (the shade hook), dsat_occ.comp.glsl, dsat_upsample.comp.glsl
The SAT library is addon/lib/sat.py; the ground truth and the error report tools/ao_truth.py.
"""
from __future__ import annotations

from ...render.effect import Effect
from ...render.params import Bool, Color, Enum, Float, Int, Params
from ...render.panel import section
from . import gpu, reference
from .build import (bits_for, boxes, grid_dims, grid_map, grid_step, half_size, largest_box,  # noqa: F401
                    needed_bricks, occlusion_key, own_grid, quantization, quantized, table, voxel_boxes)
from .gpu import (OCC_DEFINE, PUSH, SAMPLERS, fill_occlusion, gradient_w, occlusion_texture,  # noqa: F401
                  table_texture, upsample_into_gradient_w, variant_resources)
from .reference import half, occlusion, opacity_of, reference_shade, smoothstep, trilinear_corners  # noqa: F401

NAME = "dsat"
DEFINE = "USE_DSAT"

PARAMS = Params(
    enabled=Bool("Volumetric Ambient Occlusion (DSAT)", False,
                 description="Darken samples by the opacity of their vicinity, from a summed-area "
                             "table of the densities (built once per volume)"),
    size=Int("Vicinity", 16, min=2, max=200,
             description="Edge of the vicinity box in voxels (thesis: up to 40); the 8 octant "
                         "boxes have size/2 + 1 voxels per edge"),
    vicinity=Enum("Boxes", "OCTANTS", plain=("octants", lambda v: v == "OCTANTS"),
                  items=[("OCTANTS", "8 Octants", "Mean opacity of 8 octant sub-boxes (thesis eq. 5.13)"),
                         ("BOX", "1 Box", "Opacity of the mean density of the whole vicinity (cheaper, coarser)")]),
    all_samples=Bool("Every Sample", False, description="Apply at every sample instead of only opaque ones"),
    min_opacity=Float("Opaque Above", 0.1, min=0.0, max=1.0,
                      description="Apply only at samples whose TF opacity exceeds this"),
    min_dark=Float("Min Dark", 0.1, min=0.0, max=0.98,
                   description="Occlusion below this gives no darkening (smoothstep edge, eq. 5.14)"),
    color=Color("Color", (0.6, 0.6, 0.6), description="Colour subtracted where fully occluded"),
    evaluation=Enum(
        "Evaluate", "VOLUME", plain=("volume", lambda v: v == "VOLUME"),
        items=[("VOLUME", "Occlusion Volume",
                "Occlusion at every voxel corner near an opaque structure, rebuilt when the transfer "
                "function changes: one fetch per shaded sample (fast frames, best for final renders)"),
               ("PER_SAMPLE", "Per Sample",
                "27 table fetches per shaded sample, nothing rebuilt on a TF change (best while editing "
                "the transfer function)")],
        description="The same occlusion either way; where it is computed"),
    grid=Enum(
        "Occlusion Grid", "AUTO",
        items=[("AUTO", "Auto", "Every voxel for small scans; every 2nd, 3rd or 4th voxel (interpolated) for "
                                "large ones, so a transfer-function edit never waits long"),
               ("1", "Every Voxel", "Occlusion at every voxel (exact, slowest to rebuild)"),
               ("2", "Every 2nd Voxel", "8x fewer points, interpolated"),
               ("3", "Every 3rd Voxel", "27x fewer points, interpolated"),
               ("4", "Every 4th Voxel", "64x fewer points, interpolated")],
        description="Spacing of the occlusion volume's points (Occlusion Volume evaluation)"),
)
plain = PARAMS.plain


@section
def draw(box, settings):
    col = box.column(align=True)
    col.prop(settings, "size")
    col.prop(settings, "vicinity")
    col = box.column(align=True)
    col.prop(settings, "all_samples")
    sub = col.row()
    sub.active = not settings.all_samples
    sub.prop(settings, "min_opacity")
    box.prop(settings, "min_dark")
    box.prop(settings, "color")
    box.prop(settings, "evaluation")
    if settings.evaluation == "VOLUME":
        box.prop(settings, "grid")
    s = half_size(settings.size)
    try:
        vol, octs = settings.evaluation == "VOLUME", settings.vicinity == "OCTANTS"
        bits = bits_for({"size": settings.size, "octants": octs, "volume": vol})
        box.label(text=f"Exact {bits}-bit density table (largest box {largest_box(settings.size, octs, vol)}^3, "
                       f"s = {s})")
    except Exception as e:  # noqa: BLE001 - shown to the user
        box.label(text=str(e), icon="ERROR")


class Dsat(Effect):
    """Volumetric ambient occlusion from a density summed-area table (thesis ch. 5.3; docs/dsat.md)."""
    NAME, DEFINE, PARAMS = NAME, DEFINE, PARAMS  # (Settings, DEFAULTS, plain: from PARAMS)
    HOOKS = {"shade": "dsat_shade"}
    SAMPLERS, PUSH = SAMPLERS, PUSH
    draw = staticmethod(draw)

    def defines(self, plain, settings=None):
        d = {DEFINE: "1"}
        if not plain.get("octants", True):
            d["DSAT_ONE_BOX"] = "1"
        if plain.get("all_samples", False):
            d["DSAT_ALL_SAMPLES"] = "1"
        if plain.get("volume", False):
            d[OCC_DEFINE] = "1"
        return d

    def item_defines(self, item, plain):
        """A coarse occlusion grid (step > 1), and whether it stays in its own texture beside the gradient texture
        (build.own_grid: volumes above 256^3)."""
        if plain.get("volume", False) and grid_step(item, plain) > 1:
            return {"DSAT_OCC_GRID": "1", **({gpu.OWN_GRID_DEFINE: "1"} if own_grid(item, plain) else {})}
        return {}

    def resources(self, kind, defines):
        return list(variant_resources(kind, defines))

    def reference_shade(self, item, plain, col, s):
        return reference.reference_shade(item, plain, col, s)

    def gradient_w(self, item, plain):
        return gpu.gradient_w(item, plain)

    def prepare(self, item, plain, view, defines):
        gpu.prepare(item, plain, view, defines)

    def bind(self, shader, item, plain, view):
        gpu.bind(shader, item, plain, view)


EFFECT = Dsat()
Settings, DEFAULTS = Dsat.Settings, Dsat.DEFAULTS  # (Settings: None outside Blender)
