"""Volume-sized R16 unorm textures built on the GPU from float slabs (gpu_shaders/density_build.comp.glsl): the
density (quantised: q = rint((x - v0) * k) clipped to 0..65535, in float32 like desc.quantize_unorm16) and the label
ids (v0 = 0, k = 1: the id itself, exact up to 65535). Only one slab of float data (SLAB_VOXELS) exists at a time:
no volume-sized float or unorm16 copy in memory (a 512^3 label volume uploaded as one float buffer took ~1.5 GB of
transient copies)."""
from __future__ import annotations

import numpy as np

from . import gpu_util, shaders

SLAB_VOXELS = 1 << 21  # float voxels uploaded per slab (8 MB; 32 MB slabs: the same 512^3 first frame within the
#                        noise, 5 interleaved rounds, docs/performance.md)
RUN = 4  # voxels along y per invocation of the build (density_build.comp.glsl)

_shader = {}


@gpu_util.on_release
def _forget():
    _shader.clear()


def _build_shader():
    import gpu
    sh = _shader.get("unorm16")
    if sh is None:
        info = gpu.types.GPUShaderCreateInfo()
        info.local_group_size(8, 8, 8)
        info.define("DENSITY_RUN", str(RUN))
        info.image(0, "R32F", "FLOAT_3D", "src_img", qualifiers={"READ"})
        info.image(1, "R16", "FLOAT_3D", "dst_img", qualifiers={"WRITE"})
        info.push_constant("IVEC3", "u_dims")
        info.push_constant("INT", "u_z0")
        info.push_constant("VEC2", "u_quant")
        info.compute_source(shaders.load_source("density_build.comp.glsl"))
        sh = _shader["unorm16"] = shaders.compile_pass(info, "compute pass unorm16 build")
    return sh


def unorm16_texture(a, v0, k):
    """The R16 unorm texture of the (nz, ny, nx) array ``a``: texel = clip(rint((a - v0) * k), 0, 65535) / 65535,
    built slab by slab on the GPU (inside the GPU context)."""
    import gpu
    nz, ny, nx = a.shape
    tex = gpu.types.GPUTexture((nx, ny, nz), format="R16")
    sh = _build_shader()
    dz = max(1, SLAB_VOXELS // max(1, nx * ny))
    for z0 in range(0, nz, dz):
        slab = np.ascontiguousarray(a[z0:z0 + dz], dtype=np.float32)
        src = gpu_util.texture_3d(slab, "R32F")
        sh.bind()
        sh.image("src_img", src)
        sh.image("dst_img", tex)
        sh.uniform_int("u_dims", (nx, ny, slab.shape[0]))
        sh.uniform_int("u_z0", z0)
        sh.uniform_float("u_quant", (float(v0), float(k)))
        gpu.compute.dispatch(sh, -(-nx // 8), -(-ny // (8 * RUN)), -(-slab.shape[0] // 8))
        del src, slab
    return tex
