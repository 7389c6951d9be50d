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

The vicinity size parameter is the edge of the whole vicinity in voxels (the thesis's "40 x 40 x 40"):
``s = size // 2``, so size 16 -> s = 8, octants 8^3, whole box 16^3.

Cost: the 8 octants touch without overlapping, so their corners are one 3x3x3 lattice around c: 27 table fetches
per shaded sample instead of 64 (the earlier octants overlapped at the centre voxel and needed 4 corners per
axis), and the split sits within half a voxel of the sample in every direction.
"""
from __future__ import annotations

import time

import numpy as np

try:  # the reference/report functions are pure numpy; only the UI needs bpy
    import bpy
    from bpy.props import BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty
except ImportError:  # pragma: no cover
    bpy = None

from . import sat

NAME = "dsat"
SCOPE = "volume"
DEFINE = "USE_DSAT"
MODES = ("DVR",)
SAMPLERS = [("UINT_3D", "u_dsat")]
OCC_SAMPLERS = [("FLOAT_3D", "u_dsat_occ")]
OCC_DEFINE = "DSAT_OCC_VOLUME"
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


def enabled(settings) -> bool:
    return bool(settings.enabled)


def plain(settings) -> dict:
    return {"size": int(settings.size), "octants": settings.vicinity == "OCTANTS",
            "all_samples": bool(settings.all_samples), "min_opacity": float(settings.min_opacity),
            "min_dark": float(settings.min_dark), "color": tuple(float(c) for c in settings.color),
            "volume": settings.evaluation == "VOLUME"}


DEFAULTS = {"size": 16, "octants": True, "all_samples": False, "min_opacity": 0.1, "min_dark": 0.1,
            "color": (0.6, 0.6, 0.6), "volume": True}


def draw(layout, settings):
    box = layout.box()
    box.prop(settings, "enabled")
    if not settings.enabled:
        return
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
    s = half_size(settings.size)
    try:
        bits = bits_for({"size": settings.size, "octants": settings.vicinity == "OCTANTS"})
        box.label(text=f"Exact {bits}-bit density table (largest box {largest_box(settings.size, settings.vicinity == 'OCTANTS')}^3, s = {s})")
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


def variant_resources(attr, defines):
    """The occlusion-volume variant reads the gradient texture's w (shaded with precomputed gradients) or its own
    R16F volume u_dsat_occ, never the table."""
    if attr == "SAMPLERS":
        if OCC_DEFINE in defines:
            return [] if "USE_GRADIENT_TEX" in defines else OCC_SAMPLERS
        return SAMPLERS
    return {"PUSH": PUSH, "OUTPUTS": []}[attr]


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


def _build_table(array, vmin, vmax, bits):
    if not vmax > vmin:
        q = np.zeros(array.shape, np.uint32)
    else:
        q, _ = sat.quantize_densities(array, vmin, vmax, bits)
    return sat.sat3d_uint32(q)


def table(item, bits):
    """The exclusive uint32 density SAT (nz+1, ny+1, nx+1), cached by (volume key, bits) only."""
    from ..render import derived
    vmin, vmax = derived.value_range(item)
    return derived.cached(("dsat", item.key, int(bits)), lambda: _build_table(item.array, vmin, vmax, bits))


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


def occlusion_at_voxels(item, plain, v_zyx, S=None, bits=None, centred=False):
    """occ (eq. 5.13, or the 1-box variant) at integer split corners (N, 3) in (z, y, x) order (a sample p
    has its corner at split_corner(p)); with ``centred``, at voxel centres with voxel_boxes."""
    bits = bits_for(plain) if bits is None else bits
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


def smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def reference_shade(item, plain, col, p, alpha):
    """numpy FAB_HOOK_SHADE: col (N, 3) shaded colours at points p (N, 3, x y z) with TF opacities alpha (N,)."""
    col = np.array(col, np.float64, copy=True)
    if len(col) == 0:
        return col
    mask = np.ones(len(col), bool) if plain.get("all_samples") else (np.asarray(alpha) > plain["min_opacity"])
    if not mask.any():
        return col
    if plain.get("volume"):
        from ..render.reference import trilinear
        _key, occ_vox = occlusion_voxels(item, plain)
        occ = trilinear(occ_vox.astype(np.float64), p[mask])
    else:
        occ = occlusion_at_voxels(item, plain, split_corner(p[mask]))
    dark = smoothstep(plain["min_dark"], 0.99, occ)
    col[mask] = np.maximum(col[mask] - dark[:, None] * np.asarray(plain["color"], np.float64)[None], 0.0)
    return col


# ----------------------------------------------------------------------------------------------- occlusion volume
def _candidate_corners(item, plain):
    """Split corners c (0..n per axis) that a sample with TF opacity > min_opacity can have (conservative):
    a sample in the cell below corner c interpolates the voxels {c-1, c}^3, so its density lies in their
    [min, max]; the corner is kept when some LUT entry over that range (with LUT interpolation) is opaque."""
    from ..render import derived
    from ..render.desc import tf_mapping
    q = derived.density_unorm16(item)
    if plain.get("all_samples"):
        return np.ones(tuple(n + 1 for n in q.shape), bool)
    lo = hi = np.pad(q, 1, mode="edge")
    for ax in range(3):  # pairwise min/max along each axis: padded index i and i+1 = voxels c-1 and c
        n = lo.shape[ax]
        a0 = [slice(None)] * 3
        a1 = [slice(None)] * 3
        a0[ax], a1[ax] = slice(0, n - 1), slice(1, n)
        lo = np.minimum(lo[tuple(a0)], lo[tuple(a1)])
        hi = np.maximum(hi[tuple(a0)], hi[tuple(a1)])
    vmin, vmax = derived.value_range(item)
    s_, o_ = tf_mapping(vmin, vmax, item.window)
    lut_a = np.clip(np.asarray(item.lut[:, 3], np.float64) * item.opacity_scale, 0, 1)
    n = len(lut_a)
    # LUT entry range per unorm16 value, as 65536-entry tables (the mapping is monotonic, either direction)
    x = np.clip(np.arange(65536) / 65535.0 * s_ + o_, 0, 1) * (n - 1)
    f_lo = np.clip(np.floor(x) - 1, 0, n - 1).astype(np.int32)
    f_hi = np.clip(np.ceil(x) + 1, 0, n - 1).astype(np.int32)
    i0 = np.minimum(f_lo[lo], f_lo[hi])
    i1 = np.maximum(f_hi[lo], f_hi[hi])
    cnt = np.concatenate([[0], np.cumsum(lut_a > plain["min_opacity"])]).astype(np.int32)
    return (cnt[i1 + 1] - cnt[i0]) > 0


def occlusion_voxels(item, plain, chunk=1 << 20):
    """occ (eq. 5.13 with voxel_boxes) at every voxel a shaded sample interpolates from, float16 values in a
    float32 array (nz, ny, nx); 0 elsewhere. Shaded samples read it trilinearly (from the gradient texture's w,
    or its own R16F texture), so it is smooth where the per-sample lookup is constant per voxel cell. Depends on
    the voxels, bits, vicinity and the TF (LUT alpha, window, opacity scale, threshold): rebuilt on TF changes,
    the density table never."""
    from ..render import derived
    lut_a = np.asarray(item.lut[:, 3], np.float64)
    key = ("dsat_occ", item.key, bits_for(plain), half_size(plain["size"]), bool(plain.get("octants", True)),
           bool(plain.get("all_samples")), float(plain["min_opacity"]), hash(lut_a.tobytes()),
           tuple(item.window), float(item.opacity_scale))

    def build():
        for k in [k for k in derived._cache if k[:2] == ("dsat_occ", item.key)]:
            del derived._cache[k]  # a TF edit supersedes the volume of the previous TF
        cells = _candidate_corners(item, plain)  # cell c holds voxels {c-1, c}^3 per axis
        nz, ny, nx = item.array.shape
        need = np.zeros((nz, ny, nx), bool)      # voxel v is read by cells c in {v, v+1}^3
        for dz in (0, 1):
            for dy in (0, 1):
                for dx in (0, 1):
                    need |= cells[dz:dz + nz, dy:dy + ny, dx:dx + nx]
        occ = np.zeros((nz, ny, nx), np.float32)
        idx = np.argwhere(need)
        bits = bits_for(plain)
        S = table(item, bits)
        for a in range(0, len(idx), chunk):
            v = idx[a:a + chunk]
            occ[tuple(v.T)] = occlusion_at_voxels(item, plain, v, S=S, bits=bits, centred=True)
        return occ.astype(np.float16).astype(np.float32)  # as the GPU stores it
    return key, derived.cached(key, build)


def gradient_w(item, plain):
    """The occlusion volume rides in the gradient texture's w channel (gpu_raycast.gradient_texture)."""
    return occlusion_voxels(item, plain) if plain.get("volume") else None


# ----------------------------------------------------------------------------------------------- GPU
def bind(shader, item, plain, set_uniform, texture_cache):
    """Uniforms and the R32UI table (or the R32F occlusion volume) for one draw (inside the GPU context)."""
    bits = bits_for(plain)
    if plain.get("volume"):
        import gpu
        set_uniform(shader, "u_dsat_min_opacity", float(plain["min_opacity"]))
        set_uniform(shader, "u_dsat_min_dark", float(plain["min_dark"]))
        set_uniform(shader, "u_dsat_color", tuple(float(c) for c in plain["color"]))
        try:  # the variant without precomputed gradients reads its own R16F copy
            shader.uniform_from_name("u_dsat_occ")
        except ValueError:
            return  # in the gradient texture's w (bound by the core)
        key, occ = occlusion_voxels(item, plain)
        nz, ny, nx = occ.shape
        tex = texture_cache(key, lambda: gpu.types.GPUTexture(
            (nx, ny, nz), format="R16F", data=gpu.types.Buffer("FLOAT", occ.size, occ.ravel())), depth=nz,
            replaces=lambda k: k[:2] == ("dsat_occ", item.key) and k != key)
        shader.uniform_sampler("u_dsat_occ", tex)
        return
    S = table(item, bits)
    tex = texture_cache(("dsat", item.key, bits), lambda: sat.upload_uint32_texture_gpu(S), depth=S.shape[0])
    set_uniform(shader, "u_dsat_half", int(half_size(plain["size"])))
    set_uniform(shader, "u_dsat_inv_levels", 1.0 / float((1 << bits) - 1))
    set_uniform(shader, "u_dsat_min_opacity", float(plain["min_opacity"]))
    set_uniform(shader, "u_dsat_min_dark", float(plain["min_dark"]))
    set_uniform(shader, "u_dsat_color", tuple(float(c) for c in plain["color"]))
    shader.uniform_sampler("u_dsat", tex)


# ----------------------------------------------------------------------------------------------- ground truth
# CT ramp over [-1000, 1500] HU used by the error report (and tests/test_dsat.py): soft tissue transparent,
# contrast blood translucent, bone opaque.
REPORT_RAMP = [(0.0, (0, 0, 0, 0)), (0.44, (0.9, 0.3, 0.25, 0.0)), (0.5, (0.9, 0.35, 0.3, 0.4)),
               (0.56, (1.0, 0.9, 0.8, 0.7)), (0.7, (1.0, 0.95, 0.85, 1.0)), (1.0, (1, 1, 1, 1.0))]
REPORT_WINDOW = (-1000.0, 1500.0)


def _voxel_opacity(item):
    """TF opacity of every voxel (its unorm16 density, as the ray caster classifies it): float64 (nz, ny, nx)."""
    from ..render import derived
    vn = derived.density_unorm16(item).astype(np.float64) / 65535.0
    return opacity_of(item, vn)


def surface_voxels(item, count, seed=0, min_opacity=0.1):
    """Random (seeded) voxels (N, 3; z, y, x) on the boundary of the opaque structures: opacity > min_opacity
    with at least one 6-neighbour at or below it."""
    a = _voxel_opacity(item) > min_opacity
    p = np.pad(a, 1, constant_values=False)
    inner = np.ones_like(a)
    for ax in range(3):
        for d in (-1, 1):
            inner &= np.roll(p, d, axis=ax)[1:-1, 1:-1, 1:-1]
    idx = np.argwhere(a & ~inner)
    rng = np.random.default_rng(seed)
    if len(idx) > count:
        idx = idx[rng.choice(len(idx), count, replace=False)]
    return idx


def mean_opacity_truth(item, v_zyx, s):
    """Exact occlusion of the DSAT model's intent: occ = sqrt(mean over the vicinity box [v-s, v+s+1) of the
    voxels' own TF opacities) -- opacity averaged, not density (float64 SAT of the opacities)."""
    A = _voxel_opacity(item)
    S = np.zeros(tuple(n + 1 for n in A.shape))
    S[1:, 1:, 1:] = A.cumsum(0).cumsum(1).cumsum(2)
    lo, hi = sat._clamp_boxes(A.shape, np.asarray(v_zyx) - s, np.asarray(v_zyx) + s + 1)
    acc = np.zeros(len(lo))
    for corner in range(8):
        idx, sign = [], 1
        for ax in range(3):
            if corner >> ax & 1:
                idx.append(hi[:, ax])
            else:
                idx.append(lo[:, ax])
                sign = -sign
        acc += sign * S[tuple(idx)]
    n = np.prod(hi - lo, axis=-1)
    return np.sqrt(np.clip(acc / np.maximum(n, 1), 0.0, 1.0))


def _fibonacci_dirs(n, rng):
    """n roughly uniform unit directions (spherical Fibonacci) under a random rotation; (n, 3) x y z."""
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    th = np.pi * (1 + 5 ** 0.5) * k
    d = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=-1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return d @ q.T


def sphere_ao_truth(item, v_zyx, radius, rays=64, step=0.5, seed=0, hemisphere=False):
    """Monte-Carlo ambient occlusion (seeded): 1 - mean transmittance of ``rays`` rays from the voxel centre out to
    ``radius`` voxels, marching the trilinear density with the ray caster's TF and opacity correction.

    Full sphere by default (what DSAT's box measures: the structure itself occludes half of it). ``hemisphere``:
    cosine-weighted over the outward hemisphere around -gradient (classic surface AO), starting 1 voxel out."""
    from ..render import derived
    from ..render.reference import opacity_correct, trilinear
    rng = np.random.default_rng(seed)
    vol = derived.density_unorm16(item).astype(np.float64) / 65535.0
    P = np.asarray(v_zyx, np.float64)[:, ::-1]  # x y z
    dirs = _fibonacci_dirs(rays, rng)
    D = np.broadcast_to(dirs, (len(P), rays, 3)).copy()
    w = np.ones((len(P), rays))
    if hemisphere:
        g = np.stack([trilinear(vol, P + e) - trilinear(vol, P - e) for e in np.eye(3)], axis=-1)
        nrm = -g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
        cos = np.einsum("prc,pc->pr", D, nrm)
        D = np.where(cos[..., None] < 0, -D, D)  # fold onto the hemisphere
        w = np.abs(cos)  # cosine weighting
    T = np.ones((len(P), rays))
    r0 = 1.0 if hemisphere else step * 0.5
    for r in np.arange(r0, radius + 1e-9, step):
        x = P[:, None, :] + r * D
        a = opacity_of(item, trilinear(vol, x))
        T *= 1.0 - opacity_correct(a, step)
    return 1.0 - (w * T).sum(-1) / w.sum(-1)


def report_item(n=64, seed=0):
    """The torso phantom as a VolumeItem with REPORT_RAMP (needs the package's samples/ on sys.path)."""
    from samples import phantoms
    from .. import tf
    from ..render.desc import VolumeItem
    hu, _, aff, _ = phantoms.torso(n, seed=seed)
    return VolumeItem(key=("ao_report_torso", n, seed), array=hu.astype(np.float32), index_to_world=aff,
                      lut=tf.lut_from_stops(REPORT_RAMP), window=REPORT_WINDOW)


def ao_report(item=None, sizes=(5, 10, 20, 40), points=1500, rays=64, seed=0):
    """DSAT occlusion vs ground truth at `points` surface voxels, per vicinity size and 1 box / 8 octants.

    Columns: bits and quantisation step (data units); MAE / max vs the exact mean-opacity truth
    (``mean_opacity_truth``: what averaging densities approximates); MAE and Pearson r vs Monte-Carlo sphere AO
    (``sphere_ao_truth`` with radius s) and r vs hemisphere AO; timings (numpy, per 1000 points) of DSAT,
    the table build and the Monte-Carlo truth. Returns a list of dict rows."""
    from ..render import derived
    item = report_item() if item is None else item
    v = surface_voxels(item, points, seed=seed)
    rows = []
    for size in sizes:
        s = half_size(size)
        t = time.perf_counter()
        gt_mean = mean_opacity_truth(item, v, s)
        t_mean = time.perf_counter() - t
        t = time.perf_counter()
        gt_sph = sphere_ao_truth(item, v, s, rays=rays, seed=seed)
        t_sph = time.perf_counter() - t
        gt_hemi = sphere_ao_truth(item, v, s, rays=rays, seed=seed, hemisphere=True)
        for octants in (False, True):
            plain = dict(DEFAULTS, size=size, octants=octants)
            bits = bits_for(plain)
            derived._cache.pop(("dsat", item.key, bits), None)
            t = time.perf_counter()
            S = table(item, bits)
            t_build = time.perf_counter() - t
            t = time.perf_counter()
            occ = occlusion_at_voxels(item, plain, v + 1, S=S, bits=bits)  # corners of the voxel centres
            t_dsat = time.perf_counter() - t
            e = np.abs(occ - gt_mean)
            q = quantization(item, plain)
            rows.append({
                "size": size, "half_size": s, "boxes": 8 if octants else 1, "bits": bits, "step": q["step"],
                "points": len(v), "mae_mean_opacity": float(e.mean()), "max_mean_opacity": float(e.max()),
                "mae_sphere": float(np.abs(occ - gt_sph).mean()),
                "r_sphere": float(np.corrcoef(occ, gt_sph)[0, 1]) if occ.std() > 0 else float("nan"),
                "r_hemisphere": float(np.corrcoef(occ, gt_hemi)[0, 1]) if occ.std() > 0 else float("nan"),
                "ms_dsat_per_1k": 1e3 * t_dsat / len(v) * 1000, "s_build": t_build,
                "ms_truth_mean_per_1k": 1e3 * t_mean / len(v) * 1000,
                "ms_truth_sphere_per_1k": 1e3 * t_sph / len(v) * 1000, "rays": rays})
    return rows


def format_report(rows) -> str:
    """Markdown table of ``ao_report`` rows."""
    head = ("| vicinity | s | boxes | bits | step (HU) | MAE vs mean-opacity | max | MAE vs sphere AO | r sphere "
            "| r hemisphere | DSAT ms/1k pts | build s | MC sphere ms/1k pts |")
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        lines.append(f"| {r['size']}^3 | {r['half_size']} | {r['boxes']} | {r['bits']} | {r['step']:.4f} | "
                     f"{r['mae_mean_opacity']:.4f} | {r['max_mean_opacity']:.3f} | {r['mae_sphere']:.4f} | "
                     f"{r['r_sphere']:.3f} | {r['r_hemisphere']:.3f} | {r['ms_dsat_per_1k']:.1f} | "
                     f"{r['s_build']:.3f} | {r['ms_truth_sphere_per_1k']:.0f} |")
    return "\n".join(lines)
