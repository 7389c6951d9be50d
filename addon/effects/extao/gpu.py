"""The GPU side: the variant, the extinction table built on the GPU (extao_sigma.comp.glsl + sat's scans),
the factor grid (extao_occ.comp.glsl), its place in the gradient texture's w, prepare and bind."""
from __future__ import annotations

import math

import numpy as np

from .. import dsat
from ...lib import sat, upsample
from ...render import gpu_util
from .shared import _dsat_has_w, _tf_key, H_MAX, MAX_BOXES, NEAR_STEP, TAU_MAX, ao_radii, bits_for, factor, grid_step, half_size, light_index, light_world, near_end, near_samples, needed_points, voxel_length
from .consts import DEFINE, PUSH, SAMPLERS


_shaders = {}


LIST_ROW = 1024  # entries per row of a 2D list texture (the pass's points); work groups of LIST_LOCAL along a row


LIST_LOCAL = 64


def _in_w(defines):
    """The variant reads the factor from the gradient texture's w: precomputed gradients, and DSAT's occlusion
    volume (which rides in w first) is not compiled in."""
    return "USE_GRADIENT_TEX" in defines and "DSAT_OCC_VOLUME" not in defines


def variant_resources(attr, defines):
    if attr == "SAMPLERS":
        return [] if _in_w(defines) else SAMPLERS
    if attr == "PUSH":
        return PUSH
    return []


def table_key(item, plain):
    return ("extao_sat", item.key, bits_for(plain)) + _tf_key(item) + (table_box(item),)


def level_table(item, bits):
    """(256, 256) float32: the quantised level of each of the 65536 unorm16 densities (row-major: density k at
    [k >> 8, k & 255]): round(min(-ln(1 - alpha), TAU_MAX) x (2^bits - 1) / TAU_MAX), alpha the ray caster's
    post-classification (dsat.opacity_of: window, LUT, opacity scale); alpha = 0 gives 0 exactly, alpha = 1 the
    cap. Levels < 2^16: exact in float32."""
    a = dsat.opacity_of(item, np.arange(65536, dtype=np.float64) / 65535.0)
    with np.errstate(divide="ignore"):
        tau = np.minimum(-np.log1p(-a), TAU_MAX)
    q = np.floor(tau * (float((1 << bits) - 1) / TAU_MAX) + 0.5)
    return q.astype(np.float32).reshape(256, 256, 1)


def table_box(item):
    """The box the table covers (x, y, z voxel corners lo, hi): the bounding box of the occupied bricks
    (derived.occupancy, conservative: every voxel with alpha > 0 lies in one), clipped to the volume; (0, 0) when
    nothing is occupied. Exact: outside it every voxel's optical depth is 0, so the full-volume SAT at a corner p
    equals the SAT at p clamped into [lo, hi] per axis, which is what the pass looks up (extao_occ.comp.glsl)."""
    from ...render import derived
    occ = derived.occupancy(item, derived.ESS_BRICK)
    nz, ny, nx = item.array.shape
    if not occ.any():
        return (0, 0, 0), (0, 0, 0)
    idx = np.argwhere(occ > 0)
    lo = idx.min(0) * derived.ESS_BRICK
    hi = np.minimum((idx.max(0) + 1) * derived.ESS_BRICK, (nz, ny, nx))
    return tuple(int(v) for v in lo[::-1]), tuple(int(v) for v in hi[::-1])


def volume_key(item, plain):
    l, m = light_index(item, plain) if plain.get("shadows") else ((0.0, 0.0, 0.0), 0.0)
    return ("extao_occ", item.key, bits_for(plain), half_size(plain["size"]), bool(plain.get("shadows")),
            float(plain["softness"]), int(plain["length"]), tuple(np.round(l, 6)), round(m, 9),
            grid_step(item, plain), float(plain["strength"]),
            float(plain.get("shadow_strength", 0.7)) if plain.get("shadows") else 0.0) + _tf_key(item)


def release():
    _shaders.clear()


def _shader(name, declare, source, defines=None, local=(8, 8, 8)):
    import gpu
    from ...render import shaders
    key = (name, tuple(sorted((defines or {}).items())), tuple(local))
    sh = _shaders.get(key)
    if sh is None:
        info = gpu.types.GPUShaderCreateInfo()
        info.local_group_size(*local)
        for k, v in (defines or {}).items():
            info.define(k, v)
        declare(info)
        info.compute_source(shaders.load_source(source))
        sh = _shaders[key] = shaders.compile_pass(info, f"extinction AO pass {name}")
    return sh


def extinction_table(item, plain):
    """The exclusive uint32 SAT of the quantised extinction over ``table_box`` (R32UI (hi - lo + 1) per axis: texel
    t is the full-volume SAT at corner lo + t), built on the GPU from the density texture, cached by the volume and
    the TF (a TF edit rebuilds it; nothing is uploaded but the 65536 densities' levels and the brick occupancy)."""
    import gpu
    from ...render import derived, progress
    bits = bits_for(plain)
    key = table_key(item, plain)
    nz, ny, nx = item.array.shape
    box_lo, box_hi = table_box(item)
    tx, ty, tz = (h - l + 1 for l, h in zip(box_lo, box_hi))
    # a TF edit that keeps the box reuses the old table's texture (the pass below writes every texel): allocating
    # a new one was ~70 ms of the 256^3 bench scan's TF edit
    reuse = None
    if gpu_util.peek(key) is None:
        old = [k for k in gpu_util.cached_keys() if k[:2] == ("extao_sat", item.key) and k[-1] == key[-1]]
        reuse = gpu_util.take(old[0]) if old else None

    def make():
        progress.note("Building the extinction table")

        def declare(info):
            info.sampler(0, "FLOAT_3D", "u_density")
            info.sampler(1, "FLOAT_2D", "u_levels")
            info.sampler(2, "FLOAT_3D", "u_occ")
            info.image(0, "R32UI", "UINT_3D", "sat_img", qualifiers={"WRITE"})
            info.push_constant("IVEC3", "u_size")
            info.push_constant("IVEC3", "u_origin")  # the table box's lo corner (voxel v -> texel v - lo + 1)
        sh = _shader("sigma", declare, "effects/extao/extao_sigma.comp.glsl", {"BRICK": str(derived.ESS_BRICK)},
                     local=(LIST_LOCAL, 1, 1))
        gpu_util.check_texture_size((tz, ty, tx), "the extinction table")
        tex = reuse if reuse is not None else gpu.types.GPUTexture((tx, ty, tz), format="R32UI")
        # the core's density texture, built by the march before gradient_w / prepare run (no import of
        # gpu_raycast here: it imports the effects)
        dens = gpu_util.peek(("density", item.key))
        if dens is None:
            raise RuntimeError("extao: the volume's density texture is not built yet (gpu_raycast.density_texture)")
        occ = derived.occupancy(item, derived.ESS_BRICK)
        sh.bind()
        sh.uniform_sampler("u_density", dens)
        # kept alive past the dispatch (it may run after Python dropped the textures)
        sh.uniform_sampler("u_levels", gpu_util.keep(gpu_util.texture_2d(level_table(item, bits), "R32F")))
        sh.uniform_sampler("u_occ", gpu_util.keep(gpu_util.texture_3d(occ, "R8")))
        sh.image("sat_img", tex)
        sh.uniform_int("u_size", (tx, ty, tz))
        sh.uniform_int("u_origin", box_lo)
        gpu.compute.dispatch(sh, -(-ty // LIST_LOCAL), tz, 1)  # the x lines, then the y and z scans
        sat.scan_sat3d_gpu(tex, (tz, ty, tx), axes=(1, 2))
        return tex
    return gpu_util.texture(key, make, depth=tz,
                            replaces=lambda k: k[:2] == ("extao_sat", item.key) and k != key)


def _needed_texture(item):
    need = dsat.needed_bricks(item)
    return gpu_util.texture(("extao_need", item.key, hash(need.tobytes())), lambda: gpu_util.texture_3d(need, "R8"),
                            depth=need.shape[0], replaces=lambda k: k[:2] == ("extao_need", item.key))


def _list_texture(key_kind, item, ijk, extra=()):
    """A list of integer (x, y, z) triples as an RGBA32F 2D texture of rows of LIST_ROW (exact below 2^24), cached
    by its content; returns (texture or None, count, entries per row)."""
    n = len(ijk)
    if n == 0:
        return None, 0, LIST_ROW
    rows = -(-n // LIST_ROW)
    lst = np.zeros((rows * LIST_ROW, 4), np.float32)
    lst[:n, :3] = ijk
    key = (key_kind, item.key) + tuple(extra) + (hash(lst.tobytes()),)
    tex = gpu_util.texture(key, lambda: gpu_util.texture_2d(lst.reshape(rows, LIST_ROW, 4), "RGBA32F"),
                           replaces=lambda k: k[:2] == (key_kind, item.key) and k != key)
    return tex, n, LIST_ROW


def fill_factor(item, plain, target, r):
    """Run the compute pass: F at the grid points (step r) a shaded sample reads (shared.needed_points, listed: one
    invocation per point, so no SIMD lane of llvmpipe idles on a skipped point) into ``target``: the RGBA16F
    gradient texture's w in place (r = 1) or an R16F grid."""
    import gpu
    from ...render import progress
    table = extinction_table(item, plain)
    pts = np.argwhere(needed_points(item, r) > 0)[:, ::-1]  # (x, y, z) grid indices
    plist, n_pts, row = _list_texture("extao_points", item, pts, (r,))
    if n_pts == 0:
        return
    shadows = bool(plain.get("shadows"))
    fmt = str(target.format)

    def declare(info):
        info.sampler(0, "UINT_3D", "u_ext")
        info.sampler(1, "FLOAT_2D", "u_points")
        if shadows:
            info.sampler(2, "FLOAT_3D", "u_density")
            info.sampler(3, "FLOAT_2D", "u_lut")
            info.push_constant("VEC4", "u_tf")  # scale, offset, opacity scale, LUT size
        info.image(0, fmt, "FLOAT_3D", "occ_img", qualifiers={"READ", "WRITE"})
        info.push_constant("IVEC3", "u_dims")
        info.push_constant("IVEC2", "u_list")        # points listed, entries per row of the list
        info.push_constant("INT", "u_step")
        info.push_constant("IVEC3", "u_box_lo")      # the table's box (table_box): lookups clamp into it
        info.push_constant("IVEC3", "u_box_hi")
        info.push_constant("FLOAT", "u_inv_levels")  # optical depth per reference length of one level
        info.push_constant("FLOAT", "u_ao_len")      # reference lengths per voxel
        info.push_constant("IVEC4", "u_radii")       # the shells' radii, count
        info.push_constant("VEC2", "u_strength")     # k, ks
        info.push_constant("VEC4", "u_light_idx")    # xyz unit index direction, w reference lengths per unit
        info.push_constant("VEC4", "u_cone")         # tan / (1 - tan), length, near samples, near end
    defs = {"GRADIENT_W" if fmt == "RGBA16F" else "OWN_VOLUME": "1"}
    if shadows:
        defs.update(EXTAO_SHADOWS="1", H_MAX=repr(float(H_MAX)), MAX_BOXES=str(MAX_BOXES),
                    NEAR_STEP=repr(float(NEAR_STEP)), TAU_MAX=repr(float(TAU_MAX)))
    sh = _shader("occ", declare, "effects/extao/extao_occ.comp.glsl", defs, local=(LIST_LOCAL, 1, 1))
    progress.note(f"Computing the extinction occlusion ({n_pts / 1e6:.2f} M points)")
    nz, ny, nx = item.array.shape
    bits = bits_for(plain)
    t = math.tan(math.radians(float(plain["softness"])))
    sh.bind()
    sh.uniform_sampler("u_ext", table)
    sh.uniform_sampler("u_points", gpu_util.keep(plist))
    sh.image("occ_img", target)
    sh.uniform_int("u_dims", (nx, ny, nz))
    sh.uniform_int("u_list", (n_pts, row))
    sh.uniform_int("u_step", int(r))
    box_lo, box_hi = table_box(item)
    sh.uniform_int("u_box_lo", box_lo)
    sh.uniform_int("u_box_hi", box_hi)
    sh.uniform_float("u_inv_levels", TAU_MAX / float((1 << bits) - 1))
    sh.uniform_float("u_ao_len", voxel_length(item))
    rad = ao_radii(plain)
    sh.uniform_int("u_radii", (*(rad + [rad[-1]] * (3 - len(rad))), len(rad)))
    sh.uniform_float("u_strength", factor(plain))
    if shadows:
        l, m = light_index(item, plain)
        sh.uniform_float("u_light_idx", (*map(float, l), float(m)))
        sh.uniform_float("u_cone", (t / (1.0 - t), float(plain["length"]), float(near_samples(plain)),
                                    near_end(plain)))
        dens = gpu_util.peek(("density", item.key))
        if dens is None:
            raise RuntimeError("extao: the volume's density texture is not built yet (gpu_raycast.density_texture)")
        from ...render import derived
        from ...render.desc import tf_mapping
        vmin, vmax = derived.value_range(item)
        tfs, tfo = tf_mapping(vmin, vmax, item.window)
        sh.uniform_sampler("u_density", dens)
        sh.uniform_sampler("u_lut", gpu_util.lut_texture(item.lut))
        sh.uniform_float("u_tf", (tfs, tfo, float(item.opacity_scale), float(item.lut.shape[0])))
    gpu.compute.dispatch(sh, row // LIST_LOCAL, -(-n_pts // row), 1)


def occlusion_texture(item, plain):
    """The R16F grid of F at the points of step r (its own texture: a coarse grid, or without the gradient
    texture's w), filled by the compute pass, cached by volume_key."""
    key = volume_key(item, plain)
    r = grid_step(item, plain)
    mx, my, mz = dsat.grid_dims(item, r)

    def make():
        tex = gpu_util.texture_3d(np.zeros((mz, my, mx), np.float32), "R16F")
        fill_factor(item, plain, tex, r)
        return tex
    # an older grid of the same kind (with / without shadows) is superseded; the other kind stays (toggling the
    # shadows does not recompute)
    return gpu_util.texture(key, make, depth=mz, replaces=lambda k: k[:2] == ("extao_occ", item.key)
                            and k[4] == key[4] and k != key)


def gradient_w(item, plain):
    """With precomputed gradients F rides in the gradient texture's w (no fetch of its own per shaded sample),
    unless DSAT's occlusion volume holds w (DSAT comes first in the chain): then its own R16F grid. Step 1: the
    pass writes w; a coarse grid: the pass fills the R16F grid, which DSAT's upsampling pass
    (dsat_upsample.comp.glsl) interpolates into w at every needed voxel."""
    if _dsat_has_w(item):
        return None
    r = grid_step(item, plain)
    key = volume_key(item, plain) + ("w",)
    if r == 1:
        return key, lambda tex: fill_factor(item, plain, tex, 1)
    return key, lambda tex: _upsample_into_w(item, plain, tex)


def _upsample_into_w(item, plain, gradient_tex):
    from ...render import progress
    r = grid_step(item, plain)
    grid = occlusion_texture(item, plain)
    need = _needed_texture(item)

    def declare(info):
        info.sampler(0, "FLOAT_3D", "u_grid_occ")
        info.sampler(1, "FLOAT_3D", "u_needed")
        info.image(0, "RGBA16F", "FLOAT_3D", "occ_img", qualifiers={"READ", "WRITE"})
        info.push_constant("IVEC3", "u_dims")
        info.push_constant("INT", "u_step")
    sh = _shader("upsample", declare, "effects/dsat/dsat_upsample.comp.glsl")
    progress.note("Interpolating the extinction occlusion")
    upsample.dispatch(sh, grid, need, gradient_tex, item.array.shape, r, dsat.grid_dims(item, r), 8)
    del grid
    gpu_util.drop(lambda k: k[:2] == ("extao_occ", item.key))  # w holds it now


def prepare(item, plain, view, defines):
    if not _in_w(defines):
        occlusion_texture(item, plain)


def bind(shader, item, plain, view):
    if plain.get("shadows"):
        lw = light_world(item, light_index(item, plain)[0])
        gpu_util.set_uniform(shader, "u_extao_light", (*map(float, lw), 1.0 if plain.get("head", True) else 0.0))
    else:
        gpu_util.set_uniform(shader, "u_extao_light", (0.0, 0.0, 1.0, 1.0))
    try:
        shader.uniform_from_name("u_extao")
    except ValueError:
        return  # F in the gradient texture's w (filled by the core through gradient_w)
    scale, offset = dsat.grid_map(item, grid_step(item, plain))
    gpu_util.set_uniform(shader, "u_extao_scale", (*scale, 0.0))
    gpu_util.set_uniform(shader, "u_extao_offset", (*offset, 0.0))
    shader.uniform_sampler("u_extao", occlusion_texture(item, plain))


def defines(plain) -> dict:
    d = {DEFINE: "1"}
    if plain.get("shadows"):
        d["EXTAO_SHADOWS"] = "1"
    return d
