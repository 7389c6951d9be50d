"""The finish on the GPU: the post pass (``post_gpu``: gpu_shaders/effects/finish/finish.frag.glsl -- with contours a
pass for L, then one full-screen pass for spheres and contours) and the canvas in the composite pass's background chain
(``background_defines`` / ``prepare_background``: the paper baked once per frame size by finish_canvas.glsl's
FIN_PAPER_BAKE pass / ``bind_background``).
"""
from __future__ import annotations

import numpy as np

from ...render import gpu_util
from .images import canvas_source, file_key
from .spheres import label_layer_table, sphere_set, spheres_on

CANVAS_GLSL = '#include "effects/finish/finish_canvas.glsl"\n'


def background_defines(plain) -> dict:
    (kind, _img), _w = canvas_source(plain)
    return {"FIN_CANVAS_IMAGE" if kind == "IMAGE" else "FIN_CANVAS_PAPER": "1"}


def _canvas_texture(img, plain):
    key = ("finish_canvas", file_key(plain.get("canvas_path", "")), plain.get("space"), img.shape)

    def make():
        rgba = np.concatenate([img, np.ones(img.shape[:2] + (1,), np.float32)], axis=-1)
        return gpu_util.texture_2d(rgba, "RGBA32F")
    return gpu_util.texture(key, make, replaces=lambda k: k[0] == "finish_canvas" and k != key)


_PAPER_PUSH = [("VEC4", "u_fin_paper"), ("INT", "u_fin_seed")]


def paper_texture(plain, width, height):
    """The paper pattern n (R32F, width x height) baked on the GPU by finish_canvas.glsl's FIN_PAPER_BAKE pass,
    cached per (size, seed, scale): every later frame of that size reads one texel per pixel."""
    from ...render import shaders
    key = ("finish_paper", int(width), int(height), int(plain["paper_seed"]), float(plain["paper_scale"]))

    def make():
        sh = gpu_util.pass_shader("finish_paper", shaders.resolve_includes(CANVAS_GLSL), [],
                                  [("FLOAT", "out_n")], push=_PAPER_PUSH, defines={"FIN_PAPER_BAKE": "1"})
        tex = gpu_util.new_target(width, height, "R32F")
        gpu_util.draw_pass(sh, (tex,), bind=lambda s: (
            gpu_util.set_uniform(s, "u_fin_paper", (float(width), float(height), float(plain["paper_scale"]), 0.0)),
            gpu_util.set_uniform(s, "u_fin_seed", int(plain["paper_seed"]), kind="int")))
        return tex
    return gpu_util.texture(key, make, replaces=lambda k: k[0] == "finish_paper" and k[1:3] == key[1:3]
                            and k != key)


def prepare_background(plain, view):
    (kind, _img), _w = canvas_source(plain)
    if kind == "PAPER":
        paper_texture(plain, view.width, view.height)


def bind_background(shader, plain, view):
    (kind, img), _w = canvas_source(plain)
    W, H = view.width, view.height
    gpu_util.set_uniform(shader, "u_fin_paper", (float(W), float(H), float(plain["paper_scale"]),
                                                 float(plain["paper_strength"])))
    col = plain["paper_color"] if kind == "PAPER" else (0.0, 0.0, 0.0)
    gpu_util.set_uniform(shader, "u_fin_paper_col", (*map(float, col), float(plain["canvas_opacity"])))
    gpu_util.set_uniform(shader, "u_fin_seed", int(plain["paper_seed"]), kind="int")
    if kind == "IMAGE":
        gpu_util.set_uniform(shader, "u_fin_canvas_fit", (float(img.shape[1]), float(img.shape[0]), 0.0, 0.0))
        shader.uniform_sampler("u_fin_canvas", _canvas_texture(img, plain))
    else:
        shader.uniform_sampler("u_fin_canvas", paper_texture(plain, W, H))


# ----------------------------------------------------------------------------------------------- post (GPU)
def sphere_textures(spheres):
    """(texture array RGBA16F (S, S, N layers), label table R32F) of a SphereSet, cached by its sources."""
    import gpu
    N, R = spheres.stack.shape[:2]
    key = ("finish_spheres",) + spheres.key

    def make():
        rgba = np.concatenate([spheres.stack, np.ones(spheres.stack.shape[:3] + (1,), np.float32)], axis=-1)
        return gpu.types.GPUTexture((R, R), layers=N, format="RGBA16F", data=gpu_util.buf(rgba))
    arr = gpu_util.texture(key, make, depth=N, replaces=lambda k: k[0] == "finish_spheres" and k != key)
    T, mx = label_layer_table(spheres.layer_of)
    tkey = ("finish_sphere_table", tuple(sorted(spheres.layer_of.items())))
    tab = gpu_util.texture(tkey, lambda: gpu_util.texture_2d(T, "R32F"))
    return arr, tab, mx


_SPHERE_SAMPLERS = [("FLOAT_2D", "u_front"), ("FLOAT_2D", "u_normal"), ("FLOAT_2D_ARRAY", "u_spheres"),
                    ("FLOAT_2D", "u_sphere_of")]


_PUSH = [("VEC4", "u_fin_vn0"), ("VEC4", "u_fin_vn1"), ("VEC4", "u_fin_vn2"), ("VEC4", "u_fin_d0"),
         ("VEC4", "u_fin_dx"), ("VEC4", "u_fin_dy"), ("VEC4", "u_fin_contour"), ("VEC4", "u_fin_contour_col")]


def _view_uniforms(frame, weight, max_id):
    """The world -> view normal matrix (rows) and the camera-space ray direction as a linear function of NDC
    (d0 + x dx + y dy; render/desc.rays_for in camera space); w and the sphere table's largest id ride in the w
    components."""
    from ...render.desc import rays_for
    V = np.asarray(frame.view.view_matrix, np.float64)
    Nm = np.linalg.inv(V[:3, :3]).T
    r = rays_for(frame.view, np.linalg.inv(V))  # index space = camera space
    u = {f"u_fin_vn{i}": (*map(float, Nm[i]), 0.0) for i in range(3)}
    u.update({"u_fin_d0": (*map(float, r.D0), float(weight)), "u_fin_dx": (*map(float, r.Dx), float(max_id)),
              "u_fin_dy": (*map(float, r.Dy), 0.0)})
    return u


def post_gpu(frame, plain):
    from ... import colour
    from ...render import shaders
    space = frame.desc.settings.working_space
    spheres = sphere_set(plain, space) if spheres_on(plain) else None
    use_s = spheres is not None and spheres.ok and "normal" in frame.extra and "front" in frame.extra
    use_c = bool(plain.get("contours"))
    if not (use_s or use_c):
        return
    W, H = frame.size
    src = shaders.load_source("effects/finish/finish.frag.glsl")
    defs = dict(colour.glsl_defines(space))
    samplers = [("FLOAT_2D", "u_color")]
    bound = {"u_color": frame.color}
    mx = 0
    uniforms = {}
    if use_s:  # the sphere textures first: creating the array texture right after a draw crashed llvmpipe
        arr, tab, mx = sphere_textures(spheres)
    if use_c:  # pass 1: L / 100 (and ln depth) of the frame, once per pixel
        depth = bool(plain.get("depth_contours"))
        ldefs = dict(defs, FIN_PASS_L="1", **({"FIN_DEPTH": "1"} if depth else {}))
        lsh = gpu_util.pass_shader("finish_l", src, [("FLOAT_2D", "u_color")] + (
            [("FLOAT_2D", "u_depth")] if depth else []), [("VEC2" if depth else "FLOAT", "out_lz")], defines=ldefs)
        lz = gpu_util.new_target(W, H, "RG32F" if depth else "R32F")
        # bind only declared samplers: binding a name the shader lacks corrupted Blender's memory (a crash later)
        gpu_util.draw_pass(lsh, (lz,), samplers=dict(u_color=frame.color,
                                                     **({"u_depth": frame.depth} if depth else {})))
        defs["FIN_CONTOURS"] = "1"
        if depth:
            defs["FIN_DEPTH"] = "1"
        s_px = 0.5 * float(plain["width"])
        if s_px == 1.0:  # the default width 2: four gathers instead of eight fetches
            defs["FIN_TAPS_GATHER"] = "1"
        elif s_px == int(s_px):
            defs["FIN_TAPS_INTEGER"] = "1"
        samplers.append(("FLOAT_2D", "u_lz"))
        bound["u_lz"] = frame.extra["finish_lz"] = lz  # alive until the frame ends (the draw may run later)
        uniforms.update({"u_fin_contour": (float(plain["threshold"]) / 100.0, s_px, float(plain["strength"]),
                                           float(plain["depth_threshold"])),
                         "u_fin_contour_col": (*map(float, plain["contour_color"]), 0.0)})
    if use_s:
        defs["FIN_SPHERES"] = "1"
        samplers += _SPHERE_SAMPLERS
        bound.update({"u_front": frame.extra["front"], "u_normal": frame.extra["normal"], "u_spheres": arr,
                      "u_sphere_of": tab})
        uniforms.update(_view_uniforms(frame, plain["weight"], mx))
    sh = gpu_util.pass_shader("finish", src, samplers, [("VEC4", "out_color")], push=_PUSH, defines=defs)
    out = gpu_util.new_target(W, H, "RGBA32F")
    gpu_util.draw_pass(sh, (out,), samplers=bound, uniforms=uniforms)
    frame.color = out
