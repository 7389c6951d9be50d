"""The GPU path: textures for a VolumeItem, the ray-march shader variant, one full-screen draw per view.

Must run where the gpu module may draw: inside RenderEngine.render()/view_draw() (bl_use_gpu_context).
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from ..errors import FabricaError
from . import derived, modes, shaders
from .. import effects
from .desc import BACKGROUND_DEPTH, rays_for, tf_mapping, use_gradient_texture

ESS_BRICK = 8
_tex_cache: "OrderedDict[tuple, tuple]" = OrderedDict()  # key -> (texture, bytes)
TEX_BUDGET = 6 << 30  # bytes of cached textures before the least recently used go (several volumes fit)
tex_uploads = 0
_BPP = {"R8": 1, "R16": 2, "R16F": 2, "R32F": 4, "R32UI": 4, "RG32F": 8, "RGBA16F": 8, "RGBA32F": 16}


def _tex_bytes(t, depth=1):
    return int(t.width) * int(t.height) * depth * _BPP.get(str(t.format), 4)


def _texture(key, make, depth=1, replaces=None):
    """Cached GPU texture. ``depth`` (slices) sizes it for the byte budget; ``replaces(k)`` marks older entries
    that the new one supersedes (e.g. the same volume's gradient texture under an old TF), dropped at once."""
    global tex_uploads
    hit = _tex_cache.get(key)
    if hit is not None:
        _tex_cache.move_to_end(key)
        return hit[0]
    if replaces is not None:
        for k in [k for k in _tex_cache if replaces(k)]:
            del _tex_cache[k]
    t = make()
    tex_uploads += 1
    _tex_cache[key] = (t, _tex_bytes(t, depth))
    total = sum(b for _t, b in _tex_cache.values())
    while total > TEX_BUDGET and len(_tex_cache) > 1:
        _k, (_t, b) = _tex_cache.popitem(last=False)
        total -= b
    return t


def clear():
    _tex_cache.clear()


def cached_texture_bytes():
    return sum(b for _t, b in _tex_cache.values())


def release():
    """Drop every GPU object Fabrica holds (textures, batches, shaders). GPU objects must not outlive the GPU
    context: freeing them during interpreter shutdown, after Blender's GPU backend is gone, crashes."""
    _tex_cache.clear()
    _batch.clear()
    _ubo_keep.clear()
    shaders.clear()
    modes.release()
    from ..effects import sat
    sat.release()
    for eff in effects.ALL:
        if hasattr(eff, "release"):
            eff.release()


def _buf(a):
    import gpu
    a = np.ascontiguousarray(a, dtype=np.float32).ravel()
    return gpu.types.Buffer("FLOAT", a.size, a)


def check_texture_size(shape_zyx, what="the volume"):
    """3D textures are limited per axis (GL_MAX_3D_TEXTURE_SIZE, typically 2048): say so instead of failing in
    the driver."""
    import gpu
    try:
        limit = int(gpu.capabilities.max_texture_size_3d_get())
    except AttributeError:  # not exposed in this Blender: the common minimum of current GPUs
        limit = 2048
    if max(shape_zyx) > limit:
        nz, ny, nx = shape_zyx
        raise FabricaError(f"{what} is {nx} x {ny} x {nz} voxels; this GPU takes at most {limit} per axis "
                           "for a 3D texture: crop or downsample the scan")


def density_texture(item):
    import gpu

    def make():
        q = derived.density_unorm16(item)
        check_texture_size(q.shape)
        nz, ny, nx = q.shape
        return gpu.types.GPUTexture((nx, ny, nz), format="R16", data=_buf(q / np.float32(65535.0)))
    return _texture(("density", item.key), make, depth=item.array.shape[0])


def gradient_texture(item, w_source=None):
    """RGBA16F central differences; w = 0, or an effect's voxel-centred scalar (``w_source = (key, array)``,
    e.g. DSAT's occlusion volume) that then costs no fetch of its own."""
    import gpu
    wkey = None if w_source is None else w_source[0]

    def make():
        g = derived.gradient_half(item)
        if w_source is not None:
            g = g.copy()
            g[..., 3] = np.asarray(w_source[1], np.float16)
        nz, ny, nx, _ = g.shape
        return gpu.types.GPUTexture((nx, ny, nz), format="RGBA16F", data=_buf(g))
    return _texture(("gradient", item.key, wkey), make, depth=item.array.shape[0],
                    # a new occlusion (TF edit) supersedes the old one; the plain gradients stay for when the
                    # effect is switched off again (toggling must not re-upload)
                    replaces=None if wkey is None else
                    (lambda k: k[:2] == ("gradient", item.key) and k[2] is not None and k[2] != wkey))


def lut_texture(lut):
    import gpu
    lut = np.asarray(lut, dtype=np.float32)
    return _texture(("lut", hash(lut.tobytes())),
                    lambda: gpu.types.GPUTexture((lut.shape[0], 1), format="RGBA32F", data=_buf(lut)))


def occupancy_texture(item):
    import gpu
    occ = derived.occupancy(item, ESS_BRICK)
    bz, by, bx = occ.shape
    return _texture(("occ", item.key, hash(occ.tobytes())),
                    lambda: gpu.types.GPUTexture((bx, by, bz), format="R8", data=_buf(occ)), depth=bz,
                    replaces=lambda k: k[:2] == ("occ", item.key))


def variant_defines(item, settings):
    d = {"BACKGROUND_DEPTH": f"{BACKGROUND_DEPTH:.1f}", f"MODE_{item.mode}": "1"}
    if item.shading and item.mode == "DVR":
        d["USE_SHADING"] = "1"
        if use_gradient_texture(item, settings):
            d["USE_GRADIENT_TEX"] = "1"
    if settings.empty_space_skipping and item.mode == "DVR":
        d["USE_ESS"] = "1"
        d["ESS_BRICK"] = str(ESS_BRICK)
    if settings.jitter:
        d["USE_JITTER"] = "1"
    if item.mode != "DVR":
        d.update(modes.defines(item, settings))
    for eff, st in effects.active(item):
        d.update(eff.defines(st))
    return d


_VERT = "void main() { gl_Position = vec4(pos, 0.0, 1.0); }"
# The core's uniforms live in one uniform buffer (std140, vec4/mat4 members only): push constants are
# limited to 128 bytes on some backends. The GLSL keeps its u_* names through the aliases below.
_CORE_STRUCT = """
struct FabCore {
  vec4 O0; vec4 Ox; vec4 Oy; vec4 D0; vec4 Dx; vec4 Dy;
  mat4 index_to_world; mat4 normal_matrix;
  vec4 dims;      // xyz: volume dims, w: LUT size
  vec4 inv_dims;  // xyz: 1 / dims, w: step (voxels)
  vec4 viewport;  // xy: 1 / viewport size, zw: clip near / far (camera depth)
  vec4 tf;        // xy: TF scale / offset, z: opacity scale, w: early termination
  vec4 light;     // ambient, diffuse, specular, shininess
  vec4 misc;      // x: depth opacity, y: seed
  vec4 occ;       // xyz: occupancy brick grid dims
};
"""
_CORE_ALIASES = {
    "u_O0": "(u_core.O0)", "u_Ox": "(u_core.Ox)", "u_Oy": "(u_core.Oy)",
    "u_D0": "(u_core.D0)", "u_Dx": "(u_core.Dx)", "u_Dy": "(u_core.Dy)",
    "u_index_to_world": "(u_core.index_to_world)", "u_normal_matrix": "(u_core.normal_matrix)",
    "u_dims": "(u_core.dims.xyz)", "u_lut_size": "(u_core.dims.w)", "u_inv_dims": "(u_core.inv_dims.xyz)",
    "u_step": "(u_core.inv_dims.w)", "u_inv_viewport": "(u_core.viewport.xy)", "u_clip": "(u_core.viewport.zw)",
    "u_tf": "(u_core.tf.xy)", "u_opacity_scale": "(u_core.tf.z)", "u_ert": "(u_core.tf.w)",
    "u_light": "(u_core.light)", "u_depth_opacity": "(u_core.misc.x)", "u_seed": "int(u_core.misc.y)",
    "u_occ_dims": "ivec3(u_core.occ.xyz)",
}
CORE_UBO_SLOT = 1
_ubo_keep = []


def core_uniforms(item, view, settings, spv, rays, occ_dims=(1, 1, 1)):
    """The FabCore block as a flat float list (column-major matrices)."""
    vmin, vmax = derived.value_range(item)
    nz, ny, nx = item.array.shape
    tfs, tfo = tf_mapping(vmin, vmax, item.window)
    g3 = np.asarray(item.index_to_world, dtype=np.float64)[:3, :3]
    nm = np.eye(4)
    nm[:3, :3] = np.linalg.inv(g3).T
    i2w = np.eye(4)
    i2w[:3, :3] = g3
    vals = []
    for n in ("O0", "Ox", "Oy", "D0", "Dx", "Dy"):
        vals += [*getattr(rays, n), 0.0]
    vals += list(i2w.T.ravel()) + list(nm.T.ravel())
    vals += [nx, ny, nz, item.lut.shape[0], 1.0 / nx, 1.0 / ny, 1.0 / nz, 1.0 / spv]
    vals += [1.0 / view.width, 1.0 / view.height, rays.near, rays.far]
    vals += [tfs, tfo, item.opacity_scale, settings.early_termination]
    vals += [settings.ambient, settings.diffuse, settings.specular, settings.shininess]
    vals += [settings.depth_opacity, float(settings.seed), 0.0, 0.0]
    vals += [*occ_dims, 0.0]
    return [float(v) for v in vals]


def shader_for(defines: dict):
    import gpu
    key = tuple(sorted(defines.items()))

    def make_info():
        info = gpu.types.GPUShaderCreateInfo()
        for k, v in sorted(defines.items()):
            info.define(k, v)
        for k, v in _CORE_ALIASES.items():
            info.define(k, v)
        info.typedef_source(_CORE_STRUCT + ("" if "MODE_DVR" in defines else modes.STRUCT))
        info.uniform_buf(CORE_UBO_SLOT, "FabCore", "u_core")
        info.sampler(0, "FLOAT_3D", "u_density")
        info.sampler(1, "FLOAT_2D", "u_lut")
        info.sampler(2, "FLOAT_3D", "u_occupancy")
        if "USE_GRADIENT_TEX" in defines:
            info.sampler(3, "FLOAT_3D", "u_gradient")
        for slot, (typ, name) in enumerate((s for e in effects.in_defines(defines)
                                            for s in _variant_list(e, "SAMPLERS", defines)), 4):
            info.sampler(slot, typ, name)
        for e in effects.in_defines(defines):
            for typ, name in _variant_list(e, "PUSH", defines):
                info.push_constant(typ, name)
        info.vertex_in(0, "VEC2", "pos")
        info.fragment_out(0, "VEC4", "out_color")
        info.fragment_out(1, "FLOAT", "out_depth")
        for slot, (typ, name, _fmt) in enumerate(_effect_outputs(defines), 2):  # e.g. VOM depth + coverage
            info.fragment_out(slot, typ, name)
        info.vertex_source(_VERT)
        if "MODE_DVR" not in defines:
            modes.declare(info)
        info.fragment_source(fragment_source(defines))
        return info
    return shaders.get_shader(key, make_info)


def _variant_list(eff, attr, defines):
    """An effect's SAMPLERS / PUSH / OUTPUTS for one variant: ``eff.variant_resources(attr, defines)`` when the
    effect has it (resources that only some of its variants use, e.g. VOM's label texture), else the constant."""
    f = getattr(eff, "variant_resources", None)
    return list(f(attr, defines)) if f is not None else list(getattr(eff, attr, ()))


def _effect_outputs(defines):
    """Extra fragment outputs [(type, name, texture format)] of the effects compiled into a variant (slots 2...)."""
    return [o for e in effects.in_defines(defines) for o in _variant_list(e, "OUTPUTS", defines)]


def fragment_source(defines: dict) -> str:
    """The template with the sources of the effects compiled into this variant at its //@FAB_EFFECTS line."""
    seen = {"common.glsl"}
    inc = "\n".join(shaders.load_source(f"effects/{e.NAME}.glsl", seen) for e in effects.in_defines(defines))
    return shaders.load_source("raycast.frag.glsl").replace("//@FAB_EFFECTS", inc, 1)


_batch = {}


def _fullscreen(shader):
    from gpu_extras.batch import batch_for_shader
    b = _batch.get(id(shader))
    if b is None:
        b = batch_for_shader(shader, "TRIS", {"pos": [(-1, -1), (3, -1), (-1, 3)]})
        _batch[id(shader)] = b
    return b


def _set(shader, name, value):
    try:
        if isinstance(value, int):
            shader.uniform_int(name, value)
        else:
            shader.uniform_float(name, value)
    except ValueError:
        pass  # optimised out of this variant


def render_item(item, view, settings, spv=None, extras=None):
    """Ray-march one volume for one view. Returns (premultiplied RGBA (H,W,4) float32, depth (H,W)).

    Effects with extra fragment outputs (``OUTPUTS``, e.g. VOM) write them to more colour targets; they are read
    back into ``extras[name]`` (float32 (H, W[, C])) when a dict is given."""
    import gpu
    spv = settings.samples_per_voxel if spv is None else spv
    W, H = view.width, view.height
    defines = variant_defines(item, settings)
    sh = shader_for(defines)
    dens = density_texture(item)
    lut = lut_texture(item.lut)
    occ = occupancy_texture(item) if "USE_ESS" in defines else dens
    rays = rays_for(view, item.index_to_world)
    col_tex = gpu.types.GPUTexture((W, H), format="RGBA32F")
    dep_tex = gpu.types.GPUTexture((W, H), format="R32F")
    outs = _effect_outputs(defines)
    out_tex = [gpu.types.GPUTexture((W, H), format=fmt) for _t, _n, fmt in outs]
    fb = gpu.types.GPUFrameBuffer(color_slots=(col_tex, dep_tex, *out_tex))
    with fb.bind():
        fb.clear(color=(0.0, 0.0, 0.0, 0.0))
        gpu.state.blend_set("NONE")
        gpu.state.depth_test_set("NONE")
        sh.bind()
        occ_dims = (1, 1, 1)
        if "USE_ESS" in defines:
            bz, by, bx = derived.occupancy(item, ESS_BRICK).shape
            occ_dims = (bx, by, bz)
        vals = core_uniforms(item, view, settings, spv, rays, occ_dims)
        ubo = gpu.types.GPUUniformBuf(gpu.types.Buffer("FLOAT", len(vals), vals))
        _ubo_keep[:] = [ubo]
        sh.uniform_block("u_core", ubo)
        if item.mode != "DVR":
            modes.bind(sh, item, view, settings, _set)
        for eff, st in effects.active(item):
            eff.bind(sh, item, st, _set, _texture)
        sh.uniform_sampler("u_density", dens)
        sh.uniform_sampler("u_lut", lut)
        sh.uniform_sampler("u_occupancy", occ)
        if "USE_GRADIENT_TEX" in defines:
            w_src = next((w for w in (e.gradient_w(item, st) for e, st in effects.active(item)
                                      if hasattr(e, "gradient_w")) if w is not None), None)
            sh.uniform_sampler("u_gradient", gradient_texture(item, w_src))
        _fullscreen(sh).draw(sh)
        rgba = fb.read_color(0, 0, W, H, 4, 0, "FLOAT")
        depth = fb.read_color(0, 0, W, H, 1, 1, "FLOAT")
        for slot, (typ, name, _fmt) in enumerate(outs, 2):
            nc = {"FLOAT": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[typ]
            buf = fb.read_color(0, 0, W, H, nc, slot, "FLOAT")
            buf.dimensions = W * H * nc
            if extras is not None:
                extras[name] = np.asarray(buf, dtype=np.float32).reshape((H, W, nc) if nc > 1 else (H, W))
    rgba.dimensions = W * H * 4
    depth.dimensions = W * H
    return (np.asarray(rgba, dtype=np.float32).reshape(H, W, 4),
            np.asarray(depth, dtype=np.float32).reshape(H, W))


def volume_order(items, view):
    """Front-to-back order of the volumes for a view: by the camera depth of each bounding-box centre.
    (Per-pixel depth is no key: a translucent volume never reaching the Depth pass's opacity would go behind
    everything.) Exact for volumes that do not overlap in depth; intersecting volumes are not interleaved."""
    depths = []
    for it in items:
        nz, ny, nx = it.array.shape
        c = np.asarray(it.index_to_world, np.float64) @ np.array([(nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 2, 1.0])
        depths.append(-(np.asarray(view.view_matrix, np.float64) @ c)[2])
    return list(np.argsort(depths, kind="stable"))


def composite(layers, background, film_transparent, order=None, size=None):
    """Composite per-volume layers (rgba premultiplied, depth) front to back in ``order`` (default: as given),
    then the background. ``size`` (H, W) is needed when there are no layers."""
    H, W = layers[0][0].shape[:2] if layers else size
    rgba = np.zeros((H, W, 4), np.float32)
    depth = np.full((H, W), BACKGROUND_DEPTH, np.float32)
    for i in (order if order is not None else range(len(layers))):
        c, d = layers[i]
        rgba += (1.0 - rgba[..., 3:4]) * c
        depth = np.minimum(depth, d)
    if not film_transparent:
        bg = np.asarray(background[:3], np.float32)
        rgba[..., :3] += (1.0 - rgba[..., 3:4]) * bg
        rgba[..., 3] = 1.0
    return rgba, depth
