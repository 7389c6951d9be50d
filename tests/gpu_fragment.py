"""Run a small fragment shader over a grid of pixels and read the RGBA32F result back (for testing GLSL
libraries against numpy). Call inside ``helpers.in_gpu_context``: a full-screen triangle is drawn into an RGBA32F
``GPUFrameBuffer`` of ``width x height``; the shader gets ``ivec2 px = ivec2(gl_FragCoord.xy)`` and samplers."""
import os
import tempfile

import numpy as np

_VERT = "void main() { gl_Position = vec4(pos, 0.0, 1.0); }"


def float_texture_2d(rgba):
    """(h, w, 4) float array -> RGBA32F 2D texture (row 0 = y 0), read in GLSL with texelFetch(tex, px, 0)."""
    import gpu
    a = np.ascontiguousarray(rgba, np.float32)
    h, w, _ = a.shape
    return gpu.types.GPUTexture((w, h), format="RGBA32F", data=gpu.types.Buffer("FLOAT", a.size, a.ravel()))


def float_texture_3d(vol):
    """(nz, ny, nx) float array -> R32F 3D texture (texture() filters LINEAR with clamp-to-edge)."""
    import gpu
    a = np.ascontiguousarray(vol, np.float32)
    nz, ny, nx = a.shape
    return gpu.types.GPUTexture((nx, ny, nz), format="R32F", data=gpu.types.Buffer("FLOAT", a.size, a.ravel()))


def run_fragment(main_source, width, height, samplers=(), defines=None, library=""):
    """Compile ``library + main_source`` (which must define ``void main()`` writing ``out_color``) with the given
    defines and samplers [(type, name, texture)], draw it over width x height pixels, return float32 (h, w, 4).

    A compile error raises RuntimeError with the GLSL log (captured from the C-level stderr)."""
    import gpu
    from gpu_extras.batch import batch_for_shader
    info = gpu.types.GPUShaderCreateInfo()
    for name, value in (defines or {}).items():
        info.define(name, value)
    for slot, (typ, name, _) in enumerate(samplers):
        info.sampler(slot, typ, name)
    info.vertex_in(0, "VEC2", "pos")
    info.fragment_out(0, "VEC4", "out_color")
    info.vertex_source(_VERT)
    info.fragment_source(library + "\n" + main_source)
    shader = _compile(info)
    out = gpu.types.GPUTexture((width, height), format="RGBA32F")
    fb = gpu.types.GPUFrameBuffer(color_slots=(out,))
    batch = batch_for_shader(shader, "TRIS", {"pos": [(-1, -1), (3, -1), (-1, 3)]})
    with fb.bind():
        gpu.state.blend_set("NONE")
        gpu.state.depth_test_set("NONE")
        shader.bind()
        for _, name, tex in samplers:
            shader.uniform_sampler(name, tex)
        if len(samplers) > 1:  # Blender 5.1+: the first declared sampler bound last (see gpu_util.draw_pass)
            shader.uniform_sampler(samplers[0][1], samplers[0][2])
        batch.draw(shader)
        buf = fb.read_color(0, 0, width, height, 4, 0, "FLOAT")
    buf.dimensions = width * height * 4
    return np.asarray(buf, dtype=np.float32).reshape(height, width, 4)


def _compile(info):
    import gpu
    import sys
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            sh, err = gpu.shader.create_from_info(info), None
        except Exception as e:  # noqa: BLE001 - re-raised with the log below
            sh, err = None, e
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        tmp.seek(0)
        log = tmp.read().decode("utf-8", "replace")
    if err is not None:
        raise RuntimeError(f"shader compile failed: {err}\n{log}")
    return sh
