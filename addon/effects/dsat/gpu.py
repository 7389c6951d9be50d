"""DSAT on the GPU: the variant's resources, the table upload (R32UI, bit-exact), the occlusion compute pass and its
upsampling into the gradient texture's w, and prepare / bind of one draw (gpu_shaders/effects/dsat/)."""
from __future__ import annotations

import numpy as np

from ...lib import sat
from ...render import gpu_util
from .build import (bits_for, grid_dims, grid_map, grid_step, half_size, needed_bricks, occlusion_key, own_grid,
                    table)


SAMPLERS = [("UINT_3D", "u_dsat")]


OCC_SAMPLERS = [("FLOAT_3D", "u_dsat_occ")]


OCC_DEFINE = "DSAT_OCC_VOLUME"
OWN_GRID_DEFINE = "DSAT_OWN_GRID"  # a coarse grid read from its own texture beside the gradient texture (own_grid)


GRID_PUSH = [("VEC4", "u_dsat_grid_scale"), ("VEC4", "u_dsat_grid_offset")]  # uv = p * scale + offset


PUSH = [("INT", "u_dsat_half"), ("FLOAT", "u_dsat_inv_levels"), ("FLOAT", "u_dsat_min_opacity"),
        ("FLOAT", "u_dsat_min_dark"), ("VEC3", "u_dsat_color")]


def variant_resources(attr, defines):
    """The occlusion-volume variant reads the gradient texture's w (shaded with the gradient texture, any grid
    step, unless build.own_grid keeps a coarse grid apart: DSAT_OWN_GRID) or its own R16F volume u_dsat_occ,
    never the table."""
    own = OCC_DEFINE in defines and ("USE_GRADIENT_TEX" not in defines or OWN_GRID_DEFINE in defines)
    if attr == "SAMPLERS":
        if OCC_DEFINE in defines:
            return OCC_SAMPLERS if own else []
        return SAMPLERS
    if attr == "PUSH":
        return PUSH + (GRID_PUSH if own else [])
    return []


def table_texture(item, bits):
    """The density table (table(item, bits)) uploaded bit-exactly as an R32UI texture, cached per (volume, bits)."""
    S = table(item, bits)
    return gpu_util.texture(("dsat", item.key, bits), lambda: sat.upload_uint32_texture_gpu(S), depth=S.shape[0])


OCC_BRICK = 8  # the compute pass's work group: 8^3 points


_occ_shaders = {}


def _occ_shader(target_fmt, octants):
    import gpu
    from ...render import shaders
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
    info.compute_source(shaders.load_source("effects/dsat/dsat_occ.comp.glsl"))
    sh = cache[key] = shaders.compile_pass(info, "DSAT occlusion pass")
    return sh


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
    from ...render import derived
    from ...render.shared import tf_mapping
    bits = bits_for(dict(plain, volume=True))
    tab = table_texture(item, bits)
    need_tex = _needed_texture(item)
    vmin, vmax = derived.value_range(item)
    tfs, tfo = tf_mapping(vmin, vmax, item.window)
    sh = _occ_shader(str(target.format), plain.get("octants", True))
    nz, ny, nx = item.array.shape
    mx, my, mz = grid_dims(item, r)
    from ...render import progress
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


def gradient_w(item, plain):
    """With precomputed gradients the occlusion rides in the gradient texture's w: (key, fill(texture)) for
    gpu_raycast. Step 1: the compute pass writes eq. 5.13 into w. A coarse grid (step > 1): the pass fills the
    R16F grid, then upsample_into_gradient_w interpolates it at every needed voxel into w, so a shaded sample
    fetches nothing extra in either case (docs/dsat.md: what the two passes cost on a TF edit)."""
    if not plain.get("volume") or own_grid(item, plain):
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
    from ...render import progress, shaders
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
        info.compute_source(shaders.load_source("effects/dsat/dsat_upsample.comp.glsl"))
        sh = _occ_shaders["dsat_upsample"] = shaders.compile_pass(info, "DSAT occlusion upsampling pass")
    progress.note("Interpolating the ambient occlusion")
    from ...lib import upsample  # one invocation per grid cell (shared with the extinction AO)
    upsample.dispatch(sh, grid, need_tex, gradient_tex, item.array.shape, r, grid_dims(item, r), OCC_BRICK)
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
        if "USE_GRADIENT_TEX" not in defines or OWN_GRID_DEFINE in defines:  # its own grid (else the core's
            occlusion_texture(item, plain)                                     # gradient_w fill has built w)
    else:
        table_texture(item, bits_for(plain))


def bind(shader, item, plain, view):
    """Uniforms and the R32UI table (or the occlusion grid) for one draw (inside the GPU context)."""
    gpu_util.set_uniform(shader, "u_dsat_min_opacity", float(plain["min_opacity"]))
    gpu_util.set_uniform(shader, "u_dsat_min_dark", float(plain["min_dark"]))
    gpu_util.set_uniform(shader, "u_dsat_color", tuple(float(c) for c in plain["color"]))
    if plain.get("volume"):
        try:  # the variant with its own R16F texture (no gradient texture, any step; or DSAT_OWN_GRID)
            shader.uniform_from_name("u_dsat_occ")
        except ValueError:
            return  # in the gradient texture's w (filled by the core through gradient_w)
        scale, offset = grid_map(item, grid_step(item, plain))
        gpu_util.set_uniform(shader, "u_dsat_grid_scale", (*scale, 0.0))
        gpu_util.set_uniform(shader, "u_dsat_grid_offset", (*offset, 0.0))
        shader.uniform_sampler("u_dsat_occ", occlusion_texture(item, plain))
        return
    bits = bits_for(plain)  # the per-sample table (plain has volume False here)
    tex = table_texture(item, bits)
    gpu_util.set_uniform(shader, "u_dsat_half", int(half_size(plain["size"])))
    gpu_util.set_uniform(shader, "u_dsat_inv_levels", 1.0 / float((1 << bits) - 1))
    shader.uniform_sampler("u_dsat", tex)


