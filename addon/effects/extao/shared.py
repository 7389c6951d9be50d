"""The cone and box geometry, the table's quantisation and the light: the host-side set-up both the GPU pass
(gpu.py) and the numpy reference (reference.py) use (tests/test_extao.py checks them analytically)."""
from __future__ import annotations

import math

import numpy as np

from .. import dsat
from ...lib import sat
from .consts import NAME
from ..common import bpy


ALPHA_MAX = 1.0 - 1e-4          # opacity cap per reference length: the extinction coefficient stays finite


TAU_MAX = -math.log1p(-ALPHA_MAX)  # = ln(1e4) = 9.2103 optical depth per reference length (the cap is on tau)


H_MAX = 16                      # largest shadow box half-width (voxels): boxes up to 33^3


H_MIN = 1.0                     # smallest: 2 x 2 x 2 voxels


NEAR_STEP = 0.5                 # the near part of the shadow ray: samples every half voxel ...


NEAR_MAX = 4.5                  # ... up to 4.5 voxels out (or where the cone is 1 voxel wide, if nearer)


MAX_BOXES = 32                  # shadow boxes per point at most (the loop bound of the pass)


GRID_BUDGET = 45_000_000        # table fetches a TF edit may spend in the occlusion pass (Auto grid)


def half_size(size) -> int:
    return max(1, int(size) // 2)


def largest_box(plain) -> int:
    """Most voxels of a box the effect queries: the octants (s + 1)^3, the shadow boxes up to (2 H_MAX + 1)^3."""
    e = half_size(plain["size"]) + 1
    n = e ** 3
    if plain.get("shadows"):
        n = max(n, (2 * H_MAX + 1) ** 3)
    return n


def bits_for(plain) -> int:
    """Bits of the quantised extinction (exact uint32 box sums for the largest box queried; 16 at most)."""
    return sat.choose_bits(largest_box(plain))


def spacing(item):
    from ...render.desc import spacing_mm
    return np.asarray(spacing_mm(item), np.float64)


def ref_mm(item) -> float:
    from ...render.desc import opacity_reference_mm
    return float(opacity_reference_mm(item))


def voxel_length(item) -> float:
    """Reference lengths per voxel along the AO rays: the geometric mean spacing / ref."""
    return float(np.prod(spacing(item)) ** (1.0 / 3.0)) / ref_mm(item)


def light_index(item, plain):
    """(unit index-space direction toward the light (x, y, z), reference lengths per index unit along it), from
    plain["light_dir"] (world; set by adjust_item; world +Z without it)."""
    M = np.asarray(item.index_to_world, np.float64)
    d_world = plain.get("light_dir") or (0.0, 0.0, 1.0)
    d = np.linalg.solve(M[:3, :3], np.asarray(d_world, np.float64))
    n = np.linalg.norm(d)
    if not (n > 0 and np.isfinite(n)):
        d, n = np.array([0.0, 0.0, 1.0]), 1.0
    d = d / n
    from ...render.desc import index_to_mm
    mm = float(np.linalg.norm(index_to_mm(item) @ d))
    return d, mm / ref_mm(item)


def light_world(item, l_idx):
    """Unit world direction of an index-space direction (the shading's L)."""
    v = np.asarray(item.index_to_world, np.float64)[:3, :3] @ np.asarray(l_idx, np.float64)
    return v / np.linalg.norm(v)


def near_samples(plain) -> int:
    """Samples of the shadow ray's near part (post-classified density, NEAR_STEP apart from 0.5 voxel out): while
    the cone is narrower than a voxel (e tan(theta) < 1), at most up to NEAR_MAX. The boxes start after them."""
    t = math.tan(math.radians(float(plain["softness"])))
    e = min(1.0 / t, NEAR_MAX, float(plain["length"]))
    return max(0, int(math.floor((e - 0.5) / NEAR_STEP + 1e-9)))


def near_end(plain) -> float:
    return 0.5 + NEAR_STEP * near_samples(plain)


def shadow_boxes(plain):
    """The cone's boxes along the ray: (e_k start, h_k half-width) in index units, float64 (the GPU loop runs the
    same recurrence in float32). h >= H_MIN = 1: the first boxes are the 2 x 2 x 2 voxels a trilinear fetch at the
    box centre reads (a 1-voxel box is a nearest-voxel sample: twice the error against Monte-Carlo, docs/extao.md)."""
    t = math.tan(math.radians(float(plain["softness"])))
    g = t / (1.0 - t)
    e, out = near_end(plain), []
    length = float(plain["length"])
    while e < length and len(out) < MAX_BOXES:
        h = min(float(H_MAX), max(H_MIN, e * g))
        out.append((e, h))
        e += 2.0 * h
    return out


def ao_radii(plain):
    """The octants' nested radii (voxels): s/4, s/2, s rounded half up, at least 1, distinct. Each shell between
    two radii adds its own mean extinction times its depth along the rays: the rays' 1/r^2 weighting of near
    material that one box's volume mean misses (measured: r 0.83 -> 0.92 at 20^3, 0.65 -> 0.82 at 40^3)."""
    s = half_size(plain["size"])
    out = []
    for f in (0.25, 0.5, 1.0):
        r = max(1, int(math.floor(s * f + 0.5)))
        if r not in out:
            out.append(r)
    return out


def grid_step(item, plain) -> int:
    """Spacing r of the occlusion/shadow points: the smallest r (1..4) whose needed points x table fetches fit
    GRID_BUDGET (Auto), at most max(1, s // 2); or the setting."""
    g = str(plain.get("grid", "AUTO"))
    if g != "AUTO":
        return max(1, int(g))
    from ...render import derived
    need = derived.cached(("extao_need_count", item.key, _tf_key(item)), lambda: int(dsat.needed_bricks(item).sum()))
    voxels = need * derived.ESS_BRICK ** 3
    fetches = 64 * len(ao_radii(plain)) + (8 * len(shadow_boxes(plain)) + 2 * near_samples(plain)
                                           if plain.get("shadows") else 0)
    r_max = max(1, half_size(plain["size"]) // 2)
    for r in range(1, 5):
        if voxels / r ** 3 * fetches <= GRID_BUDGET or r >= r_max:
            return min(r, 4)
    return 4


def needed_points(item, r):
    """uint8 (mz, my, mx): the grid points (step r) a shaded sample reads with a non-zero weight, directly (its own
    grid, trilinear) or through the voxels the upsampling writes into w. A shaded sample lies in an occupied brick b
    (derived.occupancy; per axis its position p in (8b - 1, 8b + 8)), so it reads the voxels 8b - 1 .. 8b + 8 and,
    through them or directly, the grid points g with |g - p| < r: per axis 8b - r <= g <= 8b + 7 + r. Tighter than
    DSAT's needed bricks (the occupied bricks dilated by a whole brick): the pass evaluates only these points."""
    from ...render import derived
    B = derived.ESS_BRICK
    occ = derived.occupancy(item, B) > 0
    m = dsat.grid_dims(item, r)  # x, y, z
    out = occ
    for axis, n in zip((2, 1, 0), m):  # the array's x, y, z axes
        g = np.arange(n) * r
        nb = out.shape[axis]
        lo = np.clip(-(-(g - r - (B - 1)) // B), 0, nb)  # ceil((g - r - 7) / 8)
        hi = np.clip((g + r) // B, -1, nb - 1)          # floor((g + r) / 8)
        c = np.concatenate([np.zeros_like(np.take(out, [0], axis=axis), dtype=np.int32),
                            np.cumsum(out, axis=axis, dtype=np.int32)], axis=axis)
        cnt = np.take(c, np.maximum(hi + 1, lo), axis=axis) - np.take(c, lo, axis=axis)
        out = cnt > 0
    return out.astype(np.uint8)


def factor(plain):
    """(k, ks): the shading factor F = (1 - k occ) (1 - ks (1 - T)) the pass stores (ks = 0 without shadows)."""
    return float(plain["strength"]), float(plain.get("shadow_strength", 0.7)) if plain.get("shadows") else 0.0


def adjust_item(item, obj, va):
    """The light's world direction (toward the light) into the plain settings when shadows are on: 'Scene Sun':
    the first visible SUN light by name; 'Head Light' (or no sun): toward the scene camera from the volume's
    centre (along the camera's view axis if it is orthographic). The viewport uses the same light, so navigating
    never recomputes the shadow volume; without a camera the light is world +Z."""
    p = (item.effects or {}).get(NAME)
    if p is None or not p.get("shadows"):
        return
    scene = None
    try:
        scenes = obj.original.users_scene
        scene = scenes[0] if len(scenes) else None
    except (AttributeError, ReferenceError):
        pass
    if scene is None and bpy is not None:
        scene = bpy.context.scene
    d, head = None, True
    if p.get("light") == "AUTO":
        for ob in sorted(getattr(scene, "objects", ()), key=lambda o: o.name):
            if ob.type == "LIGHT" and ob.data.type == "SUN" and not ob.hide_render:
                d = np.array(ob.matrix_world, np.float64)[:3, :3] @ np.array([0.0, 0.0, 1.0])  # shines along -Z
                head = False
                break
    cam = getattr(scene, "camera", None)
    if d is None and cam is not None:
        m = np.array(cam.matrix_world, np.float64)
        if getattr(cam.data, "type", "PERSP") == "ORTHO":
            d = m[:3, 2]
        else:
            nz, ny, nx = item.array.shape
            c = np.asarray(item.index_to_world, np.float64) @ np.array([(nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 2, 1.0])
            d = m[:3, 3] - c[:3]
    if d is None:
        d = np.array([0.0, 0.0, 1.0])
    n = np.linalg.norm(d)
    if not (n > 0 and np.isfinite(d).all()):
        d, n = np.array([0.0, 0.0, 1.0]), 1.0
    item.effects[NAME] = dict(p, light_dir=tuple(float(x) for x in d / n), head=head)


def _tf_key(item):
    lut_a = np.asarray(item.lut, np.float64)[:, 3]
    return (hash(lut_a.tobytes()), tuple(item.window), float(item.opacity_scale))


def _dsat_has_w(item):
    st = (item.effects or {}).get("dsat")
    return bool(st) and bool(st.get("volume"))
