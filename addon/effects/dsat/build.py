"""DSAT's host side (docs/dsat.md): the exclusive uint32 density table (cached per volume and bit depth), the bit
depth that keeps its box sums exact, the boxes, and the occlusion grid (its step, size, texture mapping, the bricks
it covers, its cache key)."""
from __future__ import annotations

import numpy as np

from ...lib import sat
from ...render.desc import GRADIENT_TEX_MAX_VOXELS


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
    from ...render import derived
    bits = bits_for(plain)
    vmin, vmax = derived.value_range(item)
    e = largest_box(plain["size"], plain.get("octants", True), plain.get("volume", False))
    return {"bits": bits, "step": sat.quantization_step(vmin, vmax, bits) if vmax > vmin else 0.0,
            "largest_box": e ** 3, "max_box_voxels": sat.max_box_voxels(bits), "half_size": half_size(plain["size"])}


def quantized(item, bits):
    """The densities quantised to ``bits`` bits (uint32; zeros for a constant volume), cached per volume."""
    from ...render import derived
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
    from ...render import derived
    vmin, vmax = derived.value_range(item)

    def build():
        if not vmax > vmin:
            return np.zeros(tuple(n + 1 for n in item.array.shape), np.uint32)
        return sat.sat3d_uint32_quantized(item.array, vmin, vmax, bits)
    return derived.cached(("dsat", item.key, int(bits)), build)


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


# ----------------------------------------------------------------------------------------------- grid
GRID_BUDGET = 700_000  # occlusion points a TF edit may recompute (AUTO): ~64 table fetches each


def grid_step(item, plain) -> int:
    """Spacing r (voxels) of the occlusion volume's points: 1, 2, 3 or 4. AUTO: the smallest r whose points in
    the needed bricks fit GRID_BUDGET, at most max(1, s // 2) so the interpolation spans at most half the
    vicinity's half-size (docs/dsat.md: the error this costs, measured)."""
    g = str(plain.get("grid", "AUTO"))
    if g != "AUTO":
        return max(1, int(g))
    from ...render import derived
    need = derived.cached(("dsat_need_count", item.key, occlusion_key(item, plain)[5:]),
                          lambda: int(needed_bricks(item).sum()))
    voxels = need * derived.ESS_BRICK ** 3
    r_max = max(1, half_size(plain["size"]) // 2)
    for r in range(1, 5):
        if voxels / r ** 3 <= GRID_BUDGET or r >= r_max:
            return min(r, 4)
    return 4


OWN_GRID_MIN_VOXELS = GRADIENT_TEX_MAX_VOXELS  # above it a coarse grid keeps its own texture (own_grid)


def own_grid(item, plain) -> bool:
    """Whether shaded samples read the coarse grid (step > 1) from its own R16F texture even when the gradient
    texture exists, instead of having it upsampled into the texture's w: for volumes above OWN_GRID_MIN_VOXELS
    (256^3, where Auto defers the gradient texture). There the upsampling pass rewrites every needed voxel of the
    RGBA16F texture (1 GiB at 512^3) after each TF edit, which costs the edit more than the one trilinear fetch
    per shaded sample costs a frame (docs/dsat.md, measured). Step 1 always writes w in place."""
    return (bool(plain.get("volume")) and item.array.size > OWN_GRID_MIN_VOXELS
            and grid_step(item, plain) > 1)


def grid_dims(item, r):
    """Points per axis (x, y, z) of a grid of step r over the voxel centres 0..n-1: ceil((n - 1) / r) + 1."""
    nz, ny, nx = item.array.shape
    return tuple(-(-(n - 1) // r) + 1 for n in (nx, ny, nz))


def grid_map(item, r):
    """(scale, offset) with the texture coordinate uv = p * scale + offset of index-space point p on the grid of
    step r (point j sits at voxel r * j; texel centre j at uv = (j + 0.5) / m)."""
    m = np.array(grid_dims(item, r), np.float64)
    return tuple(1.0 / (r * m)), tuple(0.5 / m)


def occlusion_key(item, plain):
    """What the occlusion volume depends on: the voxels, bits, vicinity and the TF (LUT alpha, window, opacity)."""
    lut_a = np.asarray(item.lut[:, 3], np.float64)
    return ("dsat_occ", item.key, bits_for(dict(plain, volume=True)), half_size(plain["size"]),
            bool(plain.get("octants", True)), hash(lut_a.tobytes()), tuple(item.window), float(item.opacity_scale))


def needed_bricks(item):
    """Occupancy bricks dilated by one brick: every point a shaded sample interpolates from, on a grid of step
    r <= 8, lies in one of them (the sample's brick is occupied; its grid neighbours are within r of it).
    uint8 (bz, by, bx)."""
    from ...render import derived
    occ = derived.occupancy(item, derived.ESS_BRICK) > 0
    p = np.pad(occ, 1)
    out = np.zeros_like(occ)
    bz, by, bx = occ.shape
    for dz in range(3):
        for dy in range(3):
            for dx in range(3):
                out |= p[dz:dz + bz, dy:dy + by, dx:dx + bx]
    return out.astype(np.uint8)


