"""The GPU path: textures for a VolumeItem, the ray-march shader variant, one full-screen draw per view.

Must run where the gpu module may draw: inside RenderEngine.render()/view_draw() (bl_use_gpu_context).
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from . import derived, modes, shaders
from .. import effects
from .desc import BACKGROUND_DEPTH, rays_for, tf_mapping

ESS_BRICK = 8
_tex_cache: "OrderedDict[tuple, object]" = OrderedDict()
_TEX_MAX = 8
tex_uploads = 0


def _texture(key, make):
    global tex_uploads
    t = _tex_cache.get(key)
    if t is None:
        t = make()
        tex_uploads += 1
        _tex_cache[key] = t
        while len(_tex_cache) > _TEX_MAX:
            _tex_cache.popitem(last=False)
    else:
        _tex_cache.move_to_end(key)
    return t


def clear():
    _tex_cache.clear()


def release():
    """Drop every GPU object Fabrica holds (textures, batches, shaders). GPU objects must not outlive the GPU
    context: freeing them during interpreter shutdown, after Blender's GPU backend is gone, crashes."""
    _tex_cache.clear()
    _batch.clear()
    shaders.clear()
    modes.release()


def _buf(a):
    import gpu
    a = np.ascontiguousarray(a, dtype=np.float32).ravel()
    return gpu.types.Buffer("FLOAT", a.size, a)


def density_texture(item):
    import gpu

    def make():
        q = derived.density_unorm16(item)
        nz, ny, nx = q.shape
        return gpu.types.GPUTexture((nx, ny, nz), format="R16", data=_buf(q / np.float32(65535.0)))
    return _texture(("density", item.key), make)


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
                    lambda: gpu.types.GPUTexture((bx, by, bz), format="R8", data=_buf(occ)))


def variant_defines(item, settings):
    d = {"BACKGROUND_DEPTH": f"{BACKGROUND_DEPTH:.1f}", f"MODE_{item.mode}": "1"}
    if item.shading and item.mode == "DVR":
        d["USE_SHADING"] = "1"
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
_PUSH = [("VEC4", n) for n in ("u_O0", "u_Ox", "u_Oy", "u_D0", "u_Dx", "u_Dy")] + [
    ("MAT4", "u_index_to_world"), ("MAT4", "u_normal_matrix"),
    ("VEC3", "u_dims"), ("VEC3", "u_inv_dims"), ("VEC2", "u_inv_viewport"), ("VEC2", "u_clip"),
    ("VEC2", "u_tf"), ("VEC4", "u_light"), ("FLOAT", "u_step"), ("FLOAT", "u_lut_size"),
    ("FLOAT", "u_opacity_scale"), ("FLOAT", "u_ert"), ("FLOAT", "u_depth_opacity"), ("INT", "u_seed"),
    ("IVEC3", "u_occ_dims"),
]


def shader_for(defines: dict):
    import gpu
    key = tuple(sorted(defines.items()))

    def make_info():
        info = gpu.types.GPUShaderCreateInfo()
        for k, v in sorted(defines.items()):
            info.define(k, v)
        for t, n in _PUSH:
            info.push_constant(t, n)
        info.sampler(0, "FLOAT_3D", "u_density")
        info.sampler(1, "FLOAT_2D", "u_lut")
        info.sampler(2, "FLOAT_3D", "u_occupancy")
        for slot, (typ, name) in enumerate((s for e in effects.in_defines(defines) for s in e.SAMPLERS), 3):
            info.sampler(slot, typ, name)
        for e in effects.in_defines(defines):
            for typ, name in e.PUSH:
                info.push_constant(typ, name)
        info.vertex_in(0, "VEC2", "pos")
        info.fragment_out(0, "VEC4", "out_color")
        info.fragment_out(1, "FLOAT", "out_depth")
        info.vertex_source(_VERT)
        if "MODE_DVR" not in defines:
            modes.declare(info)
        info.fragment_source(fragment_source(defines))
        return info
    return shaders.get_shader(key, make_info)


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


def render_item(item, view, settings, spv=None):
    """Ray-march one volume for one view. Returns (premultiplied RGBA (H,W,4) float32, depth (H,W))."""
    import gpu
    spv = settings.samples_per_voxel if spv is None else spv
    W, H = view.width, view.height
    defines = variant_defines(item, settings)
    sh = shader_for(defines)
    dens = density_texture(item)
    lut = lut_texture(item.lut)
    occ = occupancy_texture(item) if "USE_ESS" in defines else dens
    rays = rays_for(view, item.index_to_world)
    vmin, vmax = derived.value_range(item)
    nz, ny, nx = item.array.shape
    tfs, tfo = tf_mapping(vmin, vmax, item.window)
    g3 = np.asarray(item.index_to_world, dtype=np.float64)[:3, :3]
    nm = np.eye(4)
    nm[:3, :3] = np.linalg.inv(g3).T
    i2w = np.eye(4)
    i2w[:3, :3] = g3
    col_tex = gpu.types.GPUTexture((W, H), format="RGBA32F")
    dep_tex = gpu.types.GPUTexture((W, H), format="R32F")
    fb = gpu.types.GPUFrameBuffer(color_slots=(col_tex, dep_tex))
    with fb.bind():
        fb.clear(color=(0.0, 0.0, 0.0, 0.0))
        gpu.state.blend_set("NONE")
        gpu.state.depth_test_set("NONE")
        sh.bind()
        for n in ("O0", "Ox", "Oy", "D0", "Dx", "Dy"):
            _set(sh, "u_" + n, (*getattr(rays, n), 0.0))
        _set(sh, "u_index_to_world", [float(v) for v in i2w.T.ravel()])
        _set(sh, "u_normal_matrix", [float(v) for v in nm.T.ravel()])
        _set(sh, "u_dims", (float(nx), float(ny), float(nz)))
        _set(sh, "u_inv_dims", (1.0 / nx, 1.0 / ny, 1.0 / nz))
        _set(sh, "u_inv_viewport", (1.0 / W, 1.0 / H))
        _set(sh, "u_clip", (rays.near, rays.far))
        _set(sh, "u_tf", (tfs, tfo))
        _set(sh, "u_light", (settings.ambient, settings.diffuse, settings.specular, settings.shininess))
        _set(sh, "u_step", 1.0 / spv)
        _set(sh, "u_lut_size", float(item.lut.shape[0]))
        _set(sh, "u_opacity_scale", float(item.opacity_scale))
        _set(sh, "u_ert", float(settings.early_termination))
        _set(sh, "u_depth_opacity", float(settings.depth_opacity))
        _set(sh, "u_seed", int(settings.seed))
        if "USE_ESS" in defines:
            bz, by, bx = derived.occupancy(item, ESS_BRICK).shape
            sh.uniform_int("u_occ_dims", (bx, by, bz))
        if item.mode != "DVR":
            modes.bind(sh, item, view, settings, _set)
        for eff, st in effects.active(item):
            eff.bind(sh, item, st, _set, _texture)
        sh.uniform_sampler("u_density", dens)
        sh.uniform_sampler("u_lut", lut)
        sh.uniform_sampler("u_occupancy", occ)
        _fullscreen(sh).draw(sh)
        rgba = fb.read_color(0, 0, W, H, 4, 0, "FLOAT")
        depth = fb.read_color(0, 0, W, H, 1, 1, "FLOAT")
    rgba.dimensions = W * H * 4
    depth.dimensions = W * H
    return (np.asarray(rgba, dtype=np.float32).reshape(H, W, 4),
            np.asarray(depth, dtype=np.float32).reshape(H, W))


def composite(layers, background, film_transparent):
    """Composite per-volume layers (rgba premultiplied, depth) front to back by their depth, then the
    background. Volumes are sorted per pixel by their recorded depth (exact for non-overlapping volumes)."""
    if not layers:
        H, W = 1, 1
    H, W = layers[0][0].shape[:2]
    order = np.argsort(np.stack([d for _, d in layers]), axis=0)
    rgba = np.zeros((H, W, 4), np.float32)
    depth = np.full((H, W), BACKGROUND_DEPTH, np.float32)
    stack_c = np.stack([c for c, _ in layers])
    stack_d = np.stack([d for _, d in layers])
    for r in range(len(layers)):
        idx = order[r]
        c = np.take_along_axis(stack_c, idx[None, :, :, None], axis=0)[0]
        d = np.take_along_axis(stack_d, idx[None], axis=0)[0]
        rgba += (1.0 - rgba[..., 3:4]) * c
        depth = np.minimum(depth, d)
    if not film_transparent:
        bg = np.asarray(background[:3], np.float32)
        rgba[..., :3] += (1.0 - rgba[..., 3:4]) * bg
        rgba[..., 3] = 1.0
    return rgba, depth
