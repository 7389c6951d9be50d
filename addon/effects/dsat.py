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
"""
from __future__ import annotations
from ..render.effect import Effect

import numpy as np

from . import sat
from .common import BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty, bpy, section
from ..render import gpu_util
from ..render.desc import use_gradient_texture

NAME = "dsat"
SCOPE = "volume"
DEFINE = "USE_DSAT"
MODES = ("DVR",)
HOOKS = {"shade": "dsat_shade"}
SAMPLERS = [("UINT_3D", "u_dsat")]
OCC_SAMPLERS = [("FLOAT_3D", "u_dsat_occ")]
OCC_DEFINE = "DSAT_OCC_VOLUME"
GRID_PUSH = [("VEC4", "u_dsat_grid_scale"), ("VEC4", "u_dsat_grid_offset")]  # uv = p * scale + offset
PUSH = [("INT", "u_dsat_half"), ("FLOAT", "u_dsat_inv_levels"), ("FLOAT", "u_dsat_min_opacity"),
        ("FLOAT", "u_dsat_min_dark"), ("VEC3", "u_dsat_color")]

if bpy is not None:
    class Settings(bpy.types.PropertyGroup):
        enabled: BoolProperty(name="Volumetric Ambient Occlusion (DSAT)", default=False,
                              description="Darken samples by the opacity of their vicinity, from a summed-area "
                                          "table of the densities (built once per volume)")
        size: IntProperty(name="Vicinity", default=16, min=2, max=200,
                          description="Edge of the vicinity box in voxels (thesis: up to 40); the 8 octant "
                                      "boxes have size/2 + 1 voxels per edge")
        vicinity: EnumProperty(
            name="Boxes", default="OCTANTS",
            items=[("OCTANTS", "8 Octants", "Mean opacity of 8 octant sub-boxes (thesis eq. 5.13)"),
                   ("BOX", "1 Box", "Opacity of the mean density of the whole vicinity (cheaper, coarser)")])
        all_samples: BoolProperty(name="Every Sample", default=False,
                                  description="Apply at every sample instead of only opaque ones")
        min_opacity: FloatProperty(name="Opaque Above", default=0.1, min=0.0, max=1.0,
                                   description="Apply only at samples whose TF opacity exceeds this")
        min_dark: FloatProperty(name="Min Dark", default=0.1, min=0.0, max=0.98,
                                description="Occlusion below this gives no darkening (smoothstep edge, eq. 5.14)")
        color: FloatVectorProperty(name="Color", subtype="COLOR", size=3, default=(0.6, 0.6, 0.6),
                                   min=0.0, max=2.0, description="Colour subtracted where fully occluded")
        evaluation: EnumProperty(
            name="Evaluate", default="VOLUME",
            items=[("VOLUME", "Occlusion Volume",
                    "Occlusion at every voxel corner near an opaque structure, rebuilt when the transfer "
                    "function changes: one fetch per shaded sample (fast frames, best for final renders)"),
                   ("PER_SAMPLE", "Per Sample",
                    "27 table fetches per shaded sample, nothing rebuilt on a TF change (best while editing "
                    "the transfer function)")],
            description="The same occlusion either way; where it is computed")
        grid: EnumProperty(
            name="Occlusion Grid", default="AUTO",
            items=[("AUTO", "Auto", "Every voxel for small scans; every 2nd, 3rd or 4th voxel (interpolated) for "
                                    "large ones, so a transfer-function edit never waits long"),
                   ("1", "Every Voxel", "Occlusion at every voxel (exact, slowest to rebuild)"),
                   ("2", "Every 2nd Voxel", "8x fewer points, interpolated"),
                   ("3", "Every 3rd Voxel", "27x fewer points, interpolated"),
                   ("4", "Every 4th Voxel", "64x fewer points, interpolated")],
            description="Spacing of the occlusion volume's points (Occlusion Volume evaluation)")


def enabled(settings) -> bool:
    return bool(settings.enabled)


def plain(settings) -> dict:
    return {"size": int(settings.size), "octants": settings.vicinity == "OCTANTS",
            "all_samples": bool(settings.all_samples), "min_opacity": float(settings.min_opacity),
            "min_dark": float(settings.min_dark), "color": tuple(float(c) for c in settings.color),
            "volume": settings.evaluation == "VOLUME", "grid": str(settings.grid)}


DEFAULTS = {"size": 16, "octants": True, "all_samples": False, "min_opacity": 0.1, "min_dark": 0.1,
            "color": (0.6, 0.6, 0.6), "volume": True, "grid": "AUTO"}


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


def defines(plain) -> dict:
    d = {DEFINE: "1"}
    if not plain.get("octants", True):
        d["DSAT_ONE_BOX"] = "1"
    if plain.get("all_samples", False):
        d["DSAT_ALL_SAMPLES"] = "1"
    if plain.get("volume", False):
        d[OCC_DEFINE] = "1"
    return d


def item_defines(item, plain) -> dict:
    """Defines that depend on the volume too: a coarse occlusion grid (step > 1; read from its own texture only
    without precomputed gradients)."""
    if plain.get("volume", False) and grid_step(item, plain) > 1:
        return {"DSAT_OCC_GRID": "1"}
    return {}


def variant_resources(attr, defines):
    """The occlusion-volume variant reads the gradient texture's w (shaded with precomputed gradients, any grid
    step) or its own R16F volume u_dsat_occ, never the table."""
    own = OCC_DEFINE in defines and "USE_GRADIENT_TEX" not in defines
    if attr == "SAMPLERS":
        if OCC_DEFINE in defines:
            return OCC_SAMPLERS if own else []
        return SAMPLERS
    if attr == "PUSH":
        return PUSH + (GRID_PUSH if own else [])
    return []


# ----------------------------------------------------------------------------------------------- table
def half_size(size) -> int:
    return max(1, int(size) // 2)


def largest_box(size, octants=True, volume=False) -> int:
    """Edge of the largest box queried: per sample, octants s / whole box 2s (tiling the sample's cell); in the
    occlusion volume (voxel-centred, octants overlapping at the voxel) s + 1 / 2s + 1."""
    s = half_size(size)
    if volume:
        return s + 1 if octants else 2 * s + 1
    return s if octants else 2 * s


def bits_for(plain) -> int:
    """Bit depth of the density table for these settings (exact sums for the largest box queried)."""
    e = largest_box(plain["size"], plain.get("octants", True), plain.get("volume", False))
    return sat.choose_bits((e, e, e))


def quantization(item, plain) -> dict:
    """What the table guarantees: bits, step in data units, largest box, bound."""
    from ..render import derived
    bits = bits_for(plain)
    vmin, vmax = derived.value_range(item)
    e = largest_box(plain["size"], plain.get("octants", True), plain.get("volume", False))
    return {"bits": bits, "step": sat.quantization_step(vmin, vmax, bits) if vmax > vmin else 0.0,
            "largest_box": e ** 3, "max_box_voxels": sat.max_box_voxels(bits), "half_size": half_size(plain["size"])}


def quantized(item, bits):
    """The densities quantised to ``bits`` bits (uint32; zeros for a constant volume), cached per volume."""
    from ..render import derived
    vmin, vmax = derived.value_range(item)

    def build():
        if not vmax > vmin:
            return np.zeros(item.array.shape, np.uint32)
        return sat.quantize_densities(item.array, vmin, vmax, bits)[0]
    return derived.cached(("dsat_q", item.key, int(bits)), build)


def table(item, bits):
    """The exclusive uint32 density SAT (nz+1, ny+1, nx+1) the GPU reads, cached by (volume key, bits) only. Built
    plane by plane from the float data (sat.sat3d_uint32_quantized): no quantised copy of the volume is made or
    kept (the reference's ``quantized`` builds its own when it runs)."""
    from ..render import derived
    vmin, vmax = derived.value_range(item)

    def build():
        if not vmax > vmin:
            return np.zeros(tuple(n + 1 for n in item.array.shape), np.uint32)
        return sat.sat3d_uint32_quantized(item.array, vmin, vmax, bits)
    return derived.cached(("dsat", item.key, int(bits)), build)


# ----------------------------------------------------------------------------------------------- numpy model
def boxes(c_zyx, s, octants=True):
    """Half-open boxes (lo, hi) of shape (N, nb, 3), (z, y, x) order, around integer split corners c (N, 3)."""
    c = np.asarray(c_zyx, np.int64)[:, None, :]
    if not octants:
        return c - s, c + s
    bits = np.array([[(i >> a) & 1 for a in range(3)] for i in range(8)], np.int64)[None]  # (1, 8, 3)
    return c - s * (1 - bits), c + s * bits


def voxel_boxes(v_zyx, s, octants=True):
    """Boxes centred on voxels v (N, 3; z, y, x): octants [v-s, v+1) / [v, v+s+1) per axis ((s+1)^3 voxels,
    overlapping at v, symmetric about the voxel centre), or the whole box [v-s, v+s+1)."""
    v = np.asarray(v_zyx, np.int64)[:, None, :]
    if not octants:
        return v - s, v + s + 1
    bits = np.array([[(i >> a) & 1 for a in range(3)] for i in range(8)], np.int64)[None]
    return v - s * (1 - bits), v + 1 + s * bits


def opacity_of(item, vn):
    """TF opacity (post-classification, as the ray caster) of normalised densities vn in [0, 1]."""
    from ..render import derived
    from ..render.desc import tf_mapping
    vmin, vmax = derived.value_range(item)
    tfs, tfo = tf_mapping(vmin, vmax, item.window)
    lut_a = np.asarray(item.lut, np.float64)[:, 3]
    n = len(lut_a)
    u = np.clip(np.asarray(vn, np.float64) * tfs + tfo, 0.0, 1.0) * (n - 1)
    return np.clip(np.interp(u, np.arange(n, dtype=np.float64), lut_a) * item.opacity_scale, 0.0, 1.0)


def reference_table(item, bits):
    """The reference's own float64 SAT of the quantised densities (exact: integers < 2^53), (n+1)^3."""
    from ..render import derived

    def build():
        q = quantized(item, bits).astype(np.float64)
        S = np.zeros(tuple(n + 1 for n in q.shape))
        S[1:, 1:, 1:] = q.cumsum(0).cumsum(1).cumsum(2)
        return S
    return derived.cached(("dsat_ref", item.key, int(bits)), build)


def _box_means(S, lo, hi):
    """Mean of the quantised densities over half-open boxes (clamped to the volume) from a float64 SAT;
    count 0 -> mean 0 (and the count is returned)."""
    n = np.array(S.shape) - 1
    lo = np.clip(lo, 0, n)
    hi = np.clip(hi, lo, n)
    tot = np.zeros(lo.shape[:-1])
    for corner in range(8):
        idx, sign = [], 1.0
        for ax in range(3):
            if corner >> ax & 1:
                idx.append(hi[..., ax])
            else:
                idx.append(lo[..., ax])
                sign = -sign
        tot += sign * S[tuple(idx)]
    cnt = np.prod(hi - lo, axis=-1)
    return np.where(cnt > 0, tot / np.maximum(cnt, 1), 0.0), cnt


def occlusion(item, plain, v_zyx, centred):
    """occ (eq. 5.13, or the 1-box variant) at integer points (N, 3; z, y, x): voxel centres with voxel_boxes
    (``centred``) or split corners with boxes. Reference arithmetic (float64 SAT)."""
    bits = bits_for(dict(plain, volume=centred))
    S = reference_table(item, bits)
    s = half_size(plain["size"])
    lo, hi = (voxel_boxes if centred else boxes)(v_zyx, s, plain.get("octants", True))
    mean, cnt = _box_means(S, lo, hi)
    a = np.where(cnt > 0, opacity_of(item, mean / float((1 << bits) - 1)), 0.0)
    return np.sqrt(a.mean(axis=-1))


def occlusion_at_voxels(item, plain, v_zyx, S=None, bits=None, centred=False):
    """occ from the uint32 table the GPU reads (``sat.box_sum3d``): the report's and tests' check of the table
    against ``occlusion``'s float64 arithmetic."""
    bits = bits_for(dict(plain, volume=centred)) if bits is None else bits
    S = table(item, bits) if S is None else S
    s = half_size(plain["size"])
    lo, hi = (voxel_boxes if centred else boxes)(v_zyx, s, plain.get("octants", True))
    sums, counts = sat.box_sum3d(S, lo, hi)
    with np.errstate(invalid="ignore", divide="ignore"):
        vn = np.where(counts > 0, sums / np.maximum(counts, 1), 0.0) / float((1 << bits) - 1)
    a = np.where(counts > 0, opacity_of(item, vn), 0.0)
    return np.sqrt(a.mean(axis=-1))


def split_corner(p_xyz):
    """Split corner (z, y, x) of index-space points p (..., (x, y, z)): floor(p) + 1, as the GLSL."""
    c = np.floor(np.asarray(p_xyz, np.float64)).astype(np.int64) + 1
    return c[..., ::-1]


def _half(x):
    """float16 as a texture stores it (round to nearest), back in float64."""
    return np.asarray(x).astype(np.float16).astype(np.float64)


def smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _trilinear_corners(p_xyz, dims_xyz):
    """The 8 voxels (z, y, x) and weights a clamp-to-edge trilinear read at p uses: (idx (N, 8, 3), w (N, 8))."""
    p = np.asarray(p_xyz, np.float64)
    n = np.asarray(dims_xyz)
    f = np.clip(p, 0.0, n - 1.0)
    i0 = np.minimum(np.floor(f).astype(np.int64), np.maximum(n - 2, 0))
    w1 = np.where(n > 1, f - i0, 0.0)
    i0 = np.where(n > 1, i0, 0)
    idx, wts = [], []
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                d = np.array([dx, dy, dz])
                q = np.minimum(i0 + d, n - 1)
                w = np.prod(np.where(d == 1, w1, 1.0 - w1), axis=-1)
                idx.append(q[:, ::-1])
                wts.append(w)
    return np.stack(idx, axis=1), np.stack(wts, axis=1)


def reference_shade(item, plain, col, s):
    """numpy shade hook: col (N, 3) shaded colours at samples s (RefSample)."""
    col = np.array(col, np.float64, copy=True)
    if len(col) == 0:
        return col
    alpha = s.tf[:, 3]
    mask = np.ones(len(col), bool) if plain.get("all_samples") else (alpha > plain["min_opacity"])
    if not mask.any():
        return col
    if plain.get("volume"):  # the occlusion grid: exact occ at the 8 points read, float16 as stored, trilinear
        r = grid_step(item, plain)
        p = s.p[mask]
        if r > 1 and item.shading and use_gradient_texture(item, s.settings):  # the grid upsampled into the gradient's w first
            nz, ny, nx = item.array.shape
            vidx, vw = _trilinear_corners(p, (nx, ny, nz))  # the voxels (z, y, x) the sample reads w from
            vox, inv = np.unique(vidx.reshape(-1, 3), axis=0, return_inverse=True)
            gidx, gwt = _trilinear_corners(vox[:, ::-1] / r, grid_dims(item, r))
            occ_g = occlusion(item, plain, r * gidx.reshape(-1, 3), centred=True).reshape(gidx.shape[:2])
            occ_vox = _half(np.sum(gwt * _half(occ_g), axis=1))  # the w the upsampling pass stores
            occ = np.sum(vw * occ_vox[inv.reshape(-1)].reshape(vw.shape), axis=1)
        else:
            idx, w = _trilinear_corners(p / r, grid_dims(item, r))  # grid indices (z, y, x)
            occ_v = occlusion(item, plain, r * idx.reshape(-1, 3), centred=True).reshape(idx.shape[:2])
            occ = np.sum(w * _half(occ_v), axis=1)
    else:
        occ = occlusion(item, plain, split_corner(s.p[mask]), centred=False)
    dark = smoothstep(plain["min_dark"], 0.99, occ)
    col[mask] = np.maximum(col[mask] - dark[:, None] * np.asarray(plain["color"], np.float64)[None], 0.0)
    return col


# ----------------------------------------------------------------------------------------------- grid
GRID_BUDGET = 700_000  # occlusion points a TF edit may recompute (AUTO): ~64 table fetches each


def grid_step(item, plain) -> int:
    """Spacing r (voxels) of the occlusion volume's points: 1, 2, 3 or 4. AUTO: the smallest r whose points in
    the needed bricks fit GRID_BUDGET, at most max(1, s // 2) so the interpolation spans at most half the
    vicinity's half-size (docs/dsat.md: the error this costs, measured)."""
    g = str(plain.get("grid", "AUTO"))
    if g != "AUTO":
        return max(1, int(g))
    from ..render import derived
    need = derived.cached(("dsat_need_count", item.key, occlusion_key(item, plain)[5:]),
                          lambda: int(needed_bricks(item).sum()))
    voxels = need * derived.ESS_BRICK ** 3
    r_max = max(1, half_size(plain["size"]) // 2)
    for r in range(1, 5):
        if voxels / r ** 3 <= GRID_BUDGET or r >= r_max:
            return min(r, 4)
    return 4


def grid_dims(item, r):
    """Points per axis (x, y, z) of a grid of step r over the voxel centres 0..n-1: ceil((n - 1) / r) + 1."""
    nz, ny, nx = item.array.shape
    return tuple(-(-(n - 1) // r) + 1 for n in (nx, ny, nz))


def grid_map(item, r):
    """(scale, offset) with the texture coordinate uv = p * scale + offset of index-space point p on the grid of
    step r (point j sits at voxel r * j; texel centre j at uv = (j + 0.5) / m)."""
    m = np.array(grid_dims(item, r), np.float64)
    return tuple(1.0 / (r * m)), tuple(0.5 / m)


# ----------------------------------------------------------------------------------------------- GPU
OCC_BRICK = 8  # the compute pass's work group: 8^3 points
stats = {"occ_passes": 0, "occ_points": 0, "occ_upsamples": 0}


def occlusion_key(item, plain):
    """What the occlusion volume depends on: the voxels, bits, vicinity and the TF (LUT alpha, window, opacity)."""
    lut_a = np.asarray(item.lut[:, 3], np.float64)
    return ("dsat_occ", item.key, bits_for(dict(plain, volume=True)), half_size(plain["size"]),
            bool(plain.get("octants", True)), hash(lut_a.tobytes()), tuple(item.window), float(item.opacity_scale))


def needed_bricks(item):
    """Occupancy bricks dilated by one brick: every point a shaded sample interpolates from, on a grid of step
    r <= 8, lies in one of them (the sample's brick is occupied; its grid neighbours are within r of it).
    uint8 (bz, by, bx)."""
    from ..render import derived
    occ = derived.occupancy(item, derived.ESS_BRICK) > 0
    p = np.pad(occ, 1)
    out = np.zeros_like(occ)
    bz, by, bx = occ.shape
    for dz in range(3):
        for dy in range(3):
            for dx in range(3):
                out |= p[dz:dz + bz, dy:dy + by, dx:dx + bx]
    return out.astype(np.uint8)


def _occ_shader(target_fmt, octants):
    import gpu
    from ..render import shaders
    key = ("dsat_occ_comp", target_fmt, bool(octants))
    cache = _occ_shaders
    sh = cache.get(key)
    if sh is not None:
        return sh
    info = gpu.types.GPUShaderCreateInfo()
    info.local_group_size(OCC_BRICK, OCC_BRICK, OCC_BRICK)
    if not octants:
        info.define("DSAT_ONE_BOX", "1")
    info.define("GRADIENT_W" if target_fmt == "RGBA16F" else "OWN_VOLUME", "1")
    info.sampler(0, "UINT_3D", "u_dsat")
    info.sampler(1, "FLOAT_2D", "u_lut")
    info.sampler(2, "FLOAT_3D", "u_needed")
    info.image(0, target_fmt, "FLOAT_3D", "occ_img", qualifiers={"READ", "WRITE"})
    info.push_constant("IVEC3", "u_dims")
    info.push_constant("IVEC3", "u_grid")   # points per axis
    info.push_constant("INT", "u_step")     # voxels between points
    info.push_constant("INT", "u_half")
    info.push_constant("FLOAT", "u_inv_levels")
    info.push_constant("VEC4", "u_tf")  # scale, offset, opacity scale, LUT size
    info.compute_source(shaders.load_source("effects/dsat_occ.comp.glsl"))
    sh = cache[key] = shaders.compile_pass(info, "DSAT occlusion pass")
    return sh


_occ_shaders = {}


def release():
    _occ_shaders.clear()


gpu_util.on_release(release)


def _needed_texture(item):
    """The needed bricks (needed_bricks) as an R8 texture, cached per volume and brick mask."""
    need = needed_bricks(item)
    return gpu_util.texture(("dsat_need", item.key, hash(need.tobytes())), lambda: gpu_util.texture_3d(need, "R8"),
                            depth=need.shape[0], replaces=lambda k: k[:2] == ("dsat_need", item.key))


def fill_occlusion(item, plain, target, r=1):
    """Run the compute pass: occ at every point (step r) of the needed bricks into ``target`` (the RGBA16F
    gradient texture's w in place when r = 1, or an R16F grid)."""
    import gpu
    from ..render import derived
    from ..render.desc import tf_mapping
    bits = bits_for(dict(plain, volume=True))
    S = table(item, bits)
    tab = gpu_util.texture(("dsat", item.key, bits), lambda: sat.upload_uint32_texture_gpu(S), depth=S.shape[0])
    need_tex = _needed_texture(item)
    vmin, vmax = derived.value_range(item)
    tfs, tfo = tf_mapping(vmin, vmax, item.window)
    sh = _occ_shader(str(target.format), plain.get("octants", True))
    nz, ny, nx = item.array.shape
    mx, my, mz = grid_dims(item, r)
    from ..render import progress
    progress.note(f"Computing the ambient occlusion ({mx * my * mz / 1e6:.1f} M points)")
    sh.bind()
    sh.uniform_sampler("u_dsat", tab)
    sh.uniform_sampler("u_lut", gpu_util.lut_texture(item.lut))
    sh.uniform_sampler("u_needed", need_tex)
    sh.image("occ_img", target)
    sh.uniform_int("u_dims", (nx, ny, nz))
    sh.uniform_int("u_grid", (mx, my, mz))
    sh.uniform_int("u_step", int(r))
    sh.uniform_int("u_half", half_size(plain["size"]))
    sh.uniform_float("u_inv_levels", 1.0 / float((1 << bits) - 1))
    sh.uniform_float("u_tf", (tfs, tfo, float(item.opacity_scale), float(item.lut.shape[0])))
    g = OCC_BRICK
    gpu.compute.dispatch(sh, -(-mx // g), -(-my // g), -(-mz // g))
    stats["occ_passes"] += 1
    stats["occ_points"] += mx * my * mz


def gradient_w(item, plain):
    """With precomputed gradients the occlusion rides in the gradient texture's w: (key, fill(texture)) for
    gpu_raycast. Step 1: the compute pass writes eq. 5.13 into w. A coarse grid (step > 1): the pass fills the
    R16F grid, then upsample_into_gradient_w interpolates it at every needed voxel into w, so a shaded sample
    fetches nothing extra in either case (docs/dsat.md: what the two passes cost on a TF edit)."""
    if not plain.get("volume"):
        return None
    r = grid_step(item, plain)
    if r == 1:
        def fill(tex):
            fill_occlusion(item, plain, tex)
            _drop_grids(item)  # a grid an earlier frame left (another step, or shading off) is superseded
        return occlusion_key(item, plain), fill
    return occlusion_key(item, plain) + (r,), lambda tex: upsample_into_gradient_w(item, plain, tex)


def _drop_grids(item):
    gpu_util.drop(lambda k: k[:2] == ("dsat_occ", item.key))


def upsample_into_gradient_w(item, plain, gradient_tex):
    """The coarse grid (built or cached by occlusion_texture), trilinearly at every voxel of the needed bricks,
    into the gradient texture's w (dsat_upsample.comp.glsl: one invocation per grid cell writes its r^3 voxels;
    exact weights, rounded to half)."""
    import gpu
    from ..render import progress, shaders
    r = grid_step(item, plain)
    grid = occlusion_texture(item, plain)
    need_tex = _needed_texture(item)
    sh = _occ_shaders.get("dsat_upsample")
    if sh is None:
        info = gpu.types.GPUShaderCreateInfo()
        info.local_group_size(OCC_BRICK, OCC_BRICK, OCC_BRICK)
        info.sampler(0, "FLOAT_3D", "u_grid_occ")
        info.sampler(1, "FLOAT_3D", "u_needed")
        info.image(0, "RGBA16F", "FLOAT_3D", "occ_img", qualifiers={"READ", "WRITE"})
        info.push_constant("IVEC3", "u_dims")
        info.push_constant("INT", "u_step")
        info.compute_source(shaders.load_source("effects/dsat_upsample.comp.glsl"))
        sh = _occ_shaders["dsat_upsample"] = shaders.compile_pass(info, "DSAT occlusion upsampling pass")
    nz, ny, nx = item.array.shape
    progress.note("Interpolating the ambient occlusion")
    sh.bind()
    sh.uniform_sampler("u_grid_occ", grid)
    sh.uniform_sampler("u_needed", need_tex)
    sh.image("occ_img", gradient_tex)
    sh.uniform_int("u_dims", (nx, ny, nz))
    sh.uniform_int("u_step", int(r))
    mx, my, mz = grid_dims(item, r)  # one invocation per grid cell
    g = OCC_BRICK
    gpu.compute.dispatch(sh, -(-mx // g), -(-my // g), -(-mz // g))
    stats["occ_upsamples"] += 1
    del grid
    _drop_grids(item)  # w holds it now: the grid is rebuilt only if the gradient texture itself is


def occlusion_texture(item, plain):
    """The R16F occlusion grid (its own texture: a coarse grid, or step 1 without precomputed gradients), filled
    by the compute pass."""
    r = grid_step(item, plain)
    key = occlusion_key(item, plain) + (r,)
    mx, my, mz = grid_dims(item, r)

    def make():
        tex = gpu_util.texture_3d(np.zeros((mz, my, mx), np.float32), "R16F")
        fill_occlusion(item, plain, tex, r)
        return tex
    return gpu_util.texture(key, make, depth=mz, replaces=lambda k: k[:2] == ("dsat_occ", item.key) and k != key)


def prepare(item, plain, view, defines):
    """Before the draw binds its shader: build / fill the textures this draw reads (the occlusion pass is a compute
    dispatch with samplers of its own, which must not run between the ray march's bind and draw)."""
    if plain.get("volume"):
        if "USE_GRADIENT_TEX" not in defines:  # else the core's gradient_w fill has built it
            occlusion_texture(item, plain)
    else:
        bits = bits_for(plain)
        S = table(item, bits)
        gpu_util.texture(("dsat", item.key, bits), lambda: sat.upload_uint32_texture_gpu(S), depth=S.shape[0])


def bind(shader, item, plain, view):
    """Uniforms and the R32UI table (or the occlusion grid) for one draw (inside the GPU context)."""
    gpu_util.set_uniform(shader, "u_dsat_min_opacity", float(plain["min_opacity"]))
    gpu_util.set_uniform(shader, "u_dsat_min_dark", float(plain["min_dark"]))
    gpu_util.set_uniform(shader, "u_dsat_color", tuple(float(c) for c in plain["color"]))
    if plain.get("volume"):
        try:  # the variant without precomputed gradients: its own R16F texture (any step)
            shader.uniform_from_name("u_dsat_occ")
        except ValueError:
            return  # in the gradient texture's w (filled by the core through gradient_w)
        scale, offset = grid_map(item, grid_step(item, plain))
        gpu_util.set_uniform(shader, "u_dsat_grid_scale", (*scale, 0.0))
        gpu_util.set_uniform(shader, "u_dsat_grid_offset", (*offset, 0.0))
        shader.uniform_sampler("u_dsat_occ", occlusion_texture(item, plain))
        return
    bits = bits_for(plain)  # the per-sample table (plain has volume False here)
    S = table(item, bits)
    tex = gpu_util.texture(("dsat", item.key, bits), lambda: sat.upload_uint32_texture_gpu(S), depth=S.shape[0])
    gpu_util.set_uniform(shader, "u_dsat_half", int(half_size(plain["size"])))
    gpu_util.set_uniform(shader, "u_dsat_inv_levels", 1.0 / float((1 << bits) - 1))
    shader.uniform_sampler("u_dsat", tex)


# ----------------------------------------------------------------------------------------- the effect
class _Dsat(Effect):
    """Directional occlusion from summed-area tables (thesis ch. 5; docs/dsat.md)."""
    NAME = NAME
    SCOPE = SCOPE
    DEFINE = DEFINE
    MODES = MODES
    HOOKS = HOOKS
    SAMPLERS = SAMPLERS
    PUSH = PUSH
    DEFAULTS = DEFAULTS
    Settings = globals().get("Settings")  # None outside Blender
    enabled = staticmethod(enabled)
    plain = staticmethod(plain)
    draw = staticmethod(draw)
    item_defines = staticmethod(item_defines)
    reference_shade = staticmethod(reference_shade)
    gradient_w = staticmethod(gradient_w)
    prepare = staticmethod(prepare)
    bind = staticmethod(bind)

    def defines(self, plain, settings=None):
        return defines(plain)

    def resources(self, kind, defines):
        return list(variant_resources(kind, defines))


EFFECT = _Dsat()
