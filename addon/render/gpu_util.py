"""GPU utilities every GPU module of Fabrica uses: buffers, the texture cache, full-screen passes, read-back,
uniform setting and the release of everything at exit.

Must run where the gpu module may draw: inside RenderEngine.render()/view_draw() (bl_use_gpu_context).
GPU objects are cached at module level; ``release()`` frees them all (at exit and on unregister: freeing them
during interpreter teardown, after Blender's GPU backend is gone, crashes).
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np

from ..errors import FabricaError

FULLSCREEN_VERT = "void main() { gl_Position = vec4(pos, 0.0, 1.0); }"

_tex_cache: "OrderedDict[tuple, tuple]" = OrderedDict()  # key -> (texture, bytes)
TEX_BUDGET = 6 << 30  # bytes of cached textures before the least recently used go (several volumes fit)
tex_uploads = 0       # textures made through the cache (tests: a camera move uploads nothing)
_BPP = {"R8": 1, "R16": 2, "R16F": 2, "R32F": 4, "R32UI": 4, "RG16F": 4, "RG32F": 8, "RGBA8": 4,
        "RGBA16F": 8, "RGBA32F": 16}
_release_hooks = []   # callables that drop GPU objects other modules keep
_batch = {}
_keep = []            # uniform buffers that must live until the draw that uses them was issued


def buf(a):
    """A FLOAT gpu.types.Buffer of any array-like (C order)."""
    import gpu
    a = np.ascontiguousarray(a, dtype=np.float32).ravel()
    return gpu.types.Buffer("FLOAT", a.size, a)


def tex_bytes(t, depth=1):
    return int(t.width) * int(t.height) * depth * _BPP.get(str(t.format), 4)


def texture(key, make, depth=1, replaces=None):
    """A cached GPU texture. ``depth`` (slices) sizes it for the byte budget; ``replaces(k)`` marks older entries
    that the new one supersedes (e.g. the same volume's occupancy under an old TF), dropped at once."""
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
    _tex_cache[key] = (t, tex_bytes(t, depth))
    total = sum(b for _t, b in _tex_cache.values())
    while total > TEX_BUDGET and len(_tex_cache) > 1:
        _k, (_t, b) = _tex_cache.popitem(last=False)
        total -= b
    return t


def peek(key):
    """The texture cached under ``key`` or None (no upload, no LRU change)."""
    hit = _tex_cache.get(key)
    return hit[0] if hit is not None else None


def take(key):
    """Remove the texture cached under ``key`` from the cache and return it (None if absent): a caller that
    updates it in place (labels.py's incremental label edits) stores it again under its new key."""
    hit = _tex_cache.pop(key, None)
    return hit[0] if hit is not None else None


MAX_LUTS = 32  # LUT textures kept (one per TF seen: every TF edit makes one; the least recently used go)


def lut_texture(lut):
    import gpu
    lut = np.asarray(lut, dtype=np.float32)
    key = ("lut", hash(lut.tobytes()))
    if key not in _tex_cache:
        luts = [k for k in _tex_cache if k[0] == "lut"]
        for k in luts[:max(0, len(luts) - (MAX_LUTS - 1))]:
            del _tex_cache[k]
    return texture(key,
                            lambda: gpu.types.GPUTexture((lut.shape[0], 1), format="RGBA32F", data=buf(lut)))


def drop(predicate):
    """Free every cached texture whose key satisfies ``predicate(key)`` (a deleted volume's). GPU context only."""
    for k in [k for k in _tex_cache if predicate(k)]:
        del _tex_cache[k]


def cached_keys():
    return list(_tex_cache)


def cached_texture_bytes():
    return sum(b for _t, b in _tex_cache.values())


def clear():
    _tex_cache.clear()


def on_release(fn):
    """Register ``fn()`` to be called by ``release()`` (modules that keep GPU objects of their own)."""
    if fn not in _release_hooks:
        _release_hooks.append(fn)
    return fn


def release():
    """Drop every GPU object Fabrica holds (textures, batches, uniform buffers, shaders, modules' own)."""
    from . import shaders
    _tex_cache.clear()
    _batch.clear()
    _keep.clear()
    _first_sampler.clear()
    shaders.clear()
    for fn in _release_hooks:  # modules that keep compiled passes or state of their own (on_release)
        fn()


def keep(obj):
    """Keep a GPU object (a uniform buffer) alive after the draw that uses it was issued: the last few stay
    referenced until newer ones replace them (a draw may execute after Python dropped its buffer)."""
    _keep.append(obj)
    del _keep[:-32]
    return obj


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


def texture_3d(array_zyx, fmt="R16F", scale=1.0):
    """An uncached 3D texture of a (nz, ny, nx[, c]) array (values times ``scale``)."""
    import gpu
    a = np.asarray(array_zyx)
    nz, ny, nx = a.shape[:3]
    return gpu.types.GPUTexture((nx, ny, nz), format=fmt, data=buf(a if scale == 1.0 else a * np.float32(scale)))


def texture_2d(array_hw, fmt="RGBA32F"):
    """An uncached 2D texture of a (H, W[, C]) array (row 0 = bottom, as render results)."""
    import gpu
    a = np.asarray(array_hw)
    return gpu.types.GPUTexture((a.shape[1], a.shape[0]), format=fmt, data=buf(a))


def new_target(width, height, fmt):
    import gpu
    return gpu.types.GPUTexture((int(width), int(height)), format=fmt)


def fullscreen(shader):
    """The full-screen triangle batch of a shader (vertex input ``pos``)."""
    from gpu_extras.batch import batch_for_shader
    b = _batch.get(id(shader))
    if b is None:
        b = batch_for_shader(shader, "TRIS", {"pos": [(-1, -1), (3, -1), (-1, 3)]})
        _batch[id(shader)] = b
    return b


def set_uniform(shader, name, value, kind=None):
    """Set a push constant (``kind`` 'int' for INT/IVEC* constants; a plain Python int is one too); silently
    skip one the compiler optimised out of this variant."""
    try:
        if kind == "int" or (kind is None and isinstance(value, (int, np.integer)) and not isinstance(value, bool)):
            shader.uniform_int(name, value)
        else:
            shader.uniform_float(name, value)
    except ValueError:
        pass


def draw_pass(shader, targets, samplers=None, uniforms=None, bind=None):
    """One full-screen draw of ``shader`` into colour ``targets`` (GPU textures of one size), with samplers
    {name: texture}, push constants {name: value} and an optional ``bind(shader)`` for the rest."""
    import gpu
    fb = gpu.types.GPUFrameBuffer(color_slots=tuple(targets))
    with fb.bind():
        fb.clear(color=(0.0, 0.0, 0.0, 0.0))
        gpu.state.blend_set("NONE")
        gpu.state.depth_test_set("NONE")
        shader.bind()
        for k, v in (uniforms or {}).items():
            set_uniform(shader, k, v)
        for k, t in (samplers or {}).items():
            shader.uniform_sampler(k, t)
        first = _first_sampler.get(id(shader))
        if first is not None and samplers and first in samplers and len(samplers) > 1:
            # Blender 5.1+ (measured on 5.3.1, llvmpipe): in a shader without push constants the texture bound
            # last also lands in the first declared sampler's unit; binding that sampler last makes every unit
            # right (tests/test_core.py: test_pass_samplers_bind_by_name). Only a name the caller bound.
            shader.uniform_sampler(first, samplers[first])
        if bind is not None:
            bind(shader)
        fullscreen(shader).draw(shader)
    return fb


def pass_shader(key, source, samplers, outputs, push=(), defines=None, typedefs=None, ubos=()):
    """A cached full-screen pass shader: ``samplers`` [(type, name)], ``outputs`` [(type, name)], ``push``
    [(type, name)], ``ubos`` [(slot, struct name, instance name)] with their ``typedefs`` source."""
    import gpu
    from . import shaders
    defs = dict(defines or {})

    def make_info():
        info = gpu.types.GPUShaderCreateInfo()
        for k, v in sorted(defs.items()):
            info.define(k, v)
        if typedefs:
            info.typedef_source(typedefs)
        for slot, struct, inst in ubos:
            info.uniform_buf(slot, struct, inst)
        for t, n in push:
            info.push_constant(t, n)
        for slot, (t, n) in enumerate(samplers):
            info.sampler(slot, t, n)
        info.vertex_in(0, "VEC2", "pos")
        for slot, (t, n) in enumerate(outputs):
            info.fragment_out(slot, t, n)
        info.vertex_source(FULLSCREEN_VERT)
        info.fragment_source(source)
        return info
    sh = shaders.get_shader((key,) + tuple(sorted(defs.items())), make_info)
    if samplers:
        _first_sampler[id(sh)] = samplers[0][1]
    return sh


_first_sampler = {}  # id(pass shader) -> its first declared sampler (draw_pass binds it last); cleared on release


_NCH = {"R8": 1, "R16": 1, "R16F": 1, "R32F": 1, "RG16F": 2, "RG32F": 2, "RGBA8": 4, "RGBA16F": 4,
        "RGBA32F": 4}


def read(tex, channels=None):
    """Read a 2D colour texture back: float32 (H, W[, C]), row 0 = bottom."""
    import gpu
    W, H = int(tex.width), int(tex.height)
    n = channels or _NCH.get(str(tex.format), 4)
    fb = gpu.types.GPUFrameBuffer(color_slots=(tex,))
    with fb.bind():
        b = fb.read_color(0, 0, W, H, n, 0, "FLOAT")
    b.dimensions = W * H * n
    a = np.asarray(b, dtype=np.float32)
    return a.reshape((H, W, n) if n > 1 else (H, W))


def read_pixel(tex, x, y, channels=None):
    """One texel of a 2D colour texture: float32 (C,)."""
    import gpu
    n = channels or _NCH.get(str(tex.format), 4)
    fb = gpu.types.GPUFrameBuffer(color_slots=(tex,))
    with fb.bind():
        b = fb.read_color(int(x), int(y), 1, 1, n, 0, "FLOAT")
    b.dimensions = n
    return np.asarray(b, dtype=np.float32)


_READ3D_SRC = """
void main()
{
  ivec2 q = ivec2(gl_FragCoord.xy);
  ivec3 p = ivec3(q.x, q.y % u_ny, q.y / u_ny + u_z0);
#ifdef READ_UINT
  out_value = uvec4(texelFetch(u_src, p, 0).r, 0u, 0u, 0u);
#else
  out_value = texelFetch(u_src, p, 0);
#endif
}
"""


def read_3d(tex, shape_zyx, channels=1, uint=False):
    """Read a 3D texture back: (nz, ny, nx[, channels]) float32, or uint32 for R32UI textures (``uint``). Slices
    are unrolled into 2D targets by a full-screen pass (no layered framebuffer: some Blender versions refuse
    texture layers as attachments), at most 8192 rows per pass."""
    nz, ny, nx = (int(v) for v in shape_zyx)
    defs = {"READ_UINT": "1"} if uint else {}
    sh = pass_shader("read3d", _READ3D_SRC, [("UINT_3D" if uint else "FLOAT_3D", "u_src")],
                     [("UVEC4" if uint else "VEC4", "out_value")], push=[("INT", "u_ny"), ("INT", "u_z0")],
                     defines=defs)
    per = max(1, 8192 // max(ny, 1))
    out = np.empty((nz, ny, nx, channels), np.uint32 if uint else np.float32)
    import gpu
    for z0 in range(0, nz, per):
        n = min(per, nz - z0)
        tgt = new_target(nx, ny * n, "R32UI" if uint else "RGBA32F")
        fb = draw_pass(sh, (tgt,), samplers={"u_src": tex},
                       bind=lambda s, z0=z0: (s.uniform_int("u_ny", ny), s.uniform_int("u_z0", z0)))
        with fb.bind():
            b = fb.read_color(0, 0, nx, ny * n, 1 if uint else 4, 0, "UINT" if uint else "FLOAT")
        b.dimensions = nx * ny * n * (1 if uint else 4)
        a = np.asarray(b, dtype=np.uint32 if uint else np.float32).reshape(n, ny, nx, 1 if uint else 4)
        out[z0:z0 + n] = a[..., :channels]
    del gpu
    return out[..., 0] if channels == 1 else out
