"""Unsharp masking's data on the host and the GPU: the hierarchy levels it reads (block means of the unorm16
density, built lazily in the core's derived-data cache, the levels a setting uses in one pass over the volume), their
R16F textures, the exact box mean's table (DSAT's), and bind of one draw."""
from __future__ import annotations

import math

import numpy as np

from ...render import derived, gpu_util
from ...render.shared import quantize_unorm16
from ..dsat import table as dsat_table
from ..dsat import table_texture
from . import hierarchy

EXACT_BITS = 16  # the unorm16 density's own resolution: boxes up to 65537 voxels (k <= 40) are exact in uint32
PUSH = [("VEC4", "u_unsharp_l"), ("VEC4", "u_unsharp_d"), ("VEC4", "u_unsharp_p")]


def levels_used(plain) -> list:
    """The hierarchy levels a setting reads, in sampler order: [level of lv0 (lightening, else darkening),
    darkening level when it differs]."""
    out = []
    if plain.get("lighten", True):
        out.append(int(plain["lighten_level"]))
    if plain.get("darken", True) and int(plain["darken_level"]) not in out:
        out.append(int(plain["darken_level"]))
    return out


def variant_resources(attr, defines):
    """One level sampler, or two when lightening and darkening read different levels (the exact box mean: the
    summed-area table only)."""
    if attr == "SAMPLERS":
        if "UNSHARP_EXACT" in defines:
            return [("UINT_3D", "u_unsharp_sat")]
        s = [("FLOAT_3D", "u_unsharp_lv0")]
        return s + [("FLOAT_3D", "u_unsharp_lv1")] if "UNSHARP_TWO_LEVELS" in defines else s
    return {"PUSH": PUSH, "OUTPUTS": []}[attr]


# ----------------------------------------------------------------------------------------------- levels (host)
def hierarchy_level(item, k):
    """Level k of the multi-scale hierarchy (thesis 4.1.2; hierarchy.py: each voxel the exact mean of its
    k^3 block of the unorm16 density, partial blocks at the far edges) normalised to [0, 1] and rounded once to
    float16: the values the R16F level texture holds. Shape ``hierarchy.level_shape(shape, k)``. Keyed by the
    volume and k only: a TF, window or camera change never rebuilds it."""
    return derived.cached(("level", item.key, int(k)), lambda: _build_levels(item, [int(k)])[int(k)])


def hierarchy_levels(item, ks):
    """{k: hierarchy_level(item, k)} for several levels; the missing ones are built in one pass over the volume
    (each slab quantised once for all of them, not once per level)."""
    ks = sorted({int(k) for k in ks})
    missing = [k for k in ks if derived.peek(("level", item.key, k)) is None]
    if len(missing) > 1:
        built = {}

        def build_all():
            built.update(_build_levels(item, missing))
            return built[missing[0]]
        derived.cached(("level", item.key, missing[0]), build_all)
        for k in missing[1:]:
            derived.cached(("level", item.key, k), lambda k=k: built[k])
    return {k: hierarchy_level(item, k) for k in ks}


LEVEL_SLAB_VOXELS = 1 << 25  # at most ~32 M voxels (64 MiB of unorm16) per slab of a joint build


def _build_levels(item, ks):
    nz, ny, nx = item.array.shape
    L = math.lcm(*ks)
    if len(ks) > 1 and L * ny * nx > LEVEL_SLAB_VOXELS:  # slabs of lcm(ks) slices would be too large
        return {k: _build_levels(item, [k])[k] for k in ks}
    q = derived.peek(("unorm16", item.key))  # the reference's copy, when it exists
    out = {k: np.empty(hierarchy.level_shape(item.array.shape, k), np.float16) for k in ks}
    if q is None:
        vmin, vmax = derived.value_range(item)
    # one slab of lcm(ks) slices at a time: a level block never straddles two slabs, so the values equal the level
    # of the whole unorm16 volume, without its copy (256 MiB at 512^3; the renderer quantises on the GPU). Slabs
    # are independent and write disjoint rows: numpy releases the GIL, so worker threads share them out.

    def one(z):
        slab = q[z:z + L] if q is not None else quantize_unorm16(item.array[z:z + L], vmin, vmax)
        for k in ks:
            lv = hierarchy.level(slab, k)  # float32 in unorm16 units (exact mean, rounded once)
            np.divide(lv, np.float32(65535.0), out=lv)
            out[k][z // k:z // k + lv.shape[0]] = lv
    derived.parallel_map(one, range(0, nz, L), work=item.array.size)
    return out


# ----------------------------------------------------------------------------------------------- GPU
def level_texture(item, k):
    """The R16F 3D texture of level k (hierarchy_level), cached by (volume key, k)."""
    lv = hierarchy_level(item, k)

    def make():
        gpu_util.check_texture_size(lv.shape, f"level {k} of the hierarchy")
        return gpu_util.texture_3d(lv.astype(np.float32), "R16F")
    return gpu_util.texture(("level", item.key, int(k)), make, depth=lv.shape[0])


def sat_texture(item):
    """The R32UI summed-area table of the 16-bit density for the exact box means: DSAT's table (the same cache
    entries, shared when DSAT runs per sample at 16 bits)."""
    S = dsat_table(item, EXACT_BITS)
    gpu_util.check_texture_size(S.shape, "the summed-area table of the exact box mean (one more voxel per axis)")
    return table_texture(item, EXACT_BITS)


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
    hierarchy_levels(item, ks)  # both levels in one pass over the volume when neither is built yet
    shader.uniform_sampler("u_unsharp_lv0", level_texture(item, ks[0]))
    if len(ks) == 2:
        shader.uniform_sampler("u_unsharp_lv1", level_texture(item, ks[1]))


def level_bytes(item, plain) -> int:
    """GPU bytes of the levels a setting uses (R16F: 2 per texel)."""
    return sum(hierarchy.level_bytes(item.array.shape, k, 2) for k in levels_used(plain))


