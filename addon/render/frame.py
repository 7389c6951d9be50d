"""Render a SceneDesc view on the GPU: every volume's ray march, the composite pass (with the background hook),
then the screen-space post passes -- all on the GPU; the image is read back once (F12) or drawn as it is
(viewport).

Order of a frame:
    1. gpu_raycast.march(item) per volume                   -> Layer (colour, depth, extra outputs)
    2. composite pass: layers front to back (volume_order), then the background chain under them (the background
       parts' prepare_background first; with a post pass that wants it, also extra["front"]: the layers alone)
    3. the normal / structure map, nearest by depth (render/maps.py), when a volume writes one
    4. post passes: scene-scope effects' post_gpu (registry order), then per-volume mode passes (the legend)
The numpy reference (render/reference.py) does the same steps with its own code.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import gpu_raycast, gpu_util, hooks, maps, modes, shaders
from . import effect as effects

MAX_LAYERS_PER_PASS = 6


@dataclass
class Frame:
    """A frame on the GPU, handed along the post passes (each may replace ``color``)."""
    desc: object
    view: object
    layers: list                    # gpu_raycast.Layer per volume, in desc.volumes order
    order: list                     # front-to-back indices into layers
    color: object = None            # RGBA32F premultiplied, composited (+ background)
    depth: object = None            # R32F camera depth, the nearest over the volumes
    extra: dict = field(default_factory=dict)  # frame-level maps passes may share

    @property
    def size(self):
        return self.view.width, self.view.height


def volume_order(items, view):
    """Front-to-back order of the volumes for a view: by the camera depth (-z in camera space) of each bounding
    box centre. (Per-pixel depth is no key: a translucent volume never reaching the Depth pass's opacity would
    go behind everything.) Exact for volumes that do not overlap in depth; intersecting volumes are not
    interleaved."""
    V = np.asarray(view.view_matrix, np.float64)
    depths = []
    for it in items:
        nz, ny, nx = it.array.shape
        c = np.asarray(it.index_to_world, np.float64) @ np.array([(nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 2, 1.0])
        depths.append(-(V @ c)[2])
    return [int(i) for i in np.argsort(depths, kind="stable")]


_COMPOSITE_SRC = """
// Composite pass: premultiplied layers front to back (u_c0 nearest), then the background chain under them.
// Depth: the nearest over the layers. Defines: N_LAYERS (0..6), USE_BACKGROUND (the last pass of a frame),
// USE_FRONT (also out_front = the layers alone, before the background: a post pass asked for it).
//@FAB_BACKGROUND
void main()
{
  ivec2 px = ivec2(gl_FragCoord.xy);
  vec4 C = vec4(0.0);
  float z = BACKGROUND_DEPTH;
//@FAB_LAYERS
#ifdef USE_FRONT
  out_front = C;
#endif
#ifdef USE_BACKGROUND
  vec4 bg = u_film_transparent != 0 ? vec4(0.0) : vec4(u_world.rgb, 1.0);
  bg = fab_hook_background(gl_FragCoord.xy, bg);
  C += (1.0 - C.a) * bg;
#endif
  out_color = C;
  out_depth = z;
}
"""


def _background_parts(desc):
    return effects.background_parts(desc)


def _composite_shader(n, background, bg_parts, front=False):
    fx = [e for e, _st in bg_parts]
    src = _COMPOSITE_SRC.replace("//@FAB_LAYERS", "".join(
        f"  {{ vec4 c = texelFetch(u_c{i}, px, 0); C += (1.0 - C.a) * c; z = min(z, texelFetch(u_d{i}, px, 0).r); }}\n"
        for i in range(n)), 1)
    if background:
        seen = set()
        inc = "\n".join(e.background_glsl(seen) for e in fx)
        chain = hooks.chain_source(hooks.HOOKS["background"], hooks.implementors(fx, "background", {}))
        src = src.replace("//@FAB_BACKGROUND", inc + "\n" + chain, 1)
    samplers = [("FLOAT_2D", f"u_c{i}") for i in range(n)] + [("FLOAT_2D", f"u_d{i}") for i in range(n)]
    push = [("VEC4", "u_world"), ("INT", "u_film_transparent")]
    defines = {"N_LAYERS": str(n), "BACKGROUND_DEPTH": f"{gpu_raycast.BACKGROUND_DEPTH:.1f}"}
    if background:
        defines["USE_BACKGROUND"] = "1"
        for e, st in bg_parts:
            samplers += list(e.BACKGROUND_SAMPLERS)
            push += list(e.BACKGROUND_PUSH)
            defines.update(e.background_defines(st))
    outs = [("VEC4", "out_color"), ("FLOAT", "out_depth")]
    if front:  # the finish's lit spheres need the volumes without the background (issue 11)
        defines["USE_FRONT"] = "1"
        outs.append(("VEC4", "out_front"))
    key = ("composite", n, background, tuple(e.NAME for e in fx))
    return gpu_util.pass_shader(key, src, samplers, outs, push=push, defines=defines)


def composite(desc, view, layers, order, under=(), extra=None):
    """The composite pass(es): (colour RGBA32F, depth R32F) textures of the frame. ``under``: (colour, depth)
    layers behind all volumes (the opaque meshes, whose depth the volumes' rays stop at). With ``extra`` (a dict)
    and a post pass that asks for it (effects.wants_front), also ``extra["front"]``: the layers before the
    background."""
    W, H = view.width, view.height
    todo = [(layers[i].color, layers[i].depth) for i in order] + list(under)
    bg_parts = _background_parts(desc)
    want_front = extra is not None and effects.wants_front(desc)
    if want_front and len(todo) == 1:  # one volume: the layer is the composite before the background
        extra["front"] = todo[0][0]
        want_front = False
    for e, st in bg_parts:  # GPU work a background needs, outside any draw (the finish bakes its paper)
        e.prepare_background(st, view)
    while True:
        n = min(len(todo), MAX_LAYERS_PER_PASS)
        last = len(todo) <= MAX_LAYERS_PER_PASS
        front = want_front and last
        sh = _composite_shader(n, last, bg_parts if last else [], front)
        col = gpu_util.new_target(W, H, "RGBA32F")
        dep = gpu_util.new_target(W, H, "R32F")
        targets = (col, dep) + ((gpu_util.new_target(W, H, "RGBA32F"),) if front else ())
        samplers = {}
        for i, (c, d) in enumerate(todo[:n]):
            samplers[f"u_c{i}"] = c
            samplers[f"u_d{i}"] = d
        uniforms = {"u_world": tuple(float(x) for x in desc.background[:3]) + (1.0,),
                    "u_film_transparent": 1 if desc.film_transparent else 0}

        def bind(shader, last=last):
            if last:
                for e, st in bg_parts:
                    e.bind_background(shader, st, view)
        gpu_util.draw_pass(sh, targets, samplers=samplers, uniforms=uniforms, bind=bind)
        if last:
            if front:
                extra["front"] = targets[2]
            return col, dep
        todo = [(col, dep)] + todo[n:]


def render_frame(desc, view, spv=None):
    """The whole frame on the GPU (Frame with its colour and depth textures)."""
    items, under = desc.volumes, []
    if desc.meshes:  # opaque meshes first: their depth ends the volumes' rays, they go under the volumes
        from . import meshes
        mcol, mdep = meshes.raster_gpu(desc.meshes, view, desc.settings)
        items, under = meshes.with_mesh_depth(desc.volumes, {"texture": mdep}), [(mcol, mdep)]
    layers = [gpu_raycast.march(it, view, desc.settings, spv=spv) for it in items]
    fr = Frame(desc, view, layers, volume_order(desc.volumes, view))
    fr.color, fr.depth = composite(desc, view, layers, fr.order, under, extra=fr.extra)
    if maps.wanted(desc):  # the normal / structure maps, nearest by depth (render/maps.py, issue 11)
        maps.merge_gpu(fr)
    for eff, st in effects.post_passes(desc):  # screen-space effects, registry order
        eff.post_gpu(fr, st)
    for it in desc.volumes:  # per-volume post passes of render modes (the DeMIP colour-sphere legend)
        for gpu_fn, _ref in modes.post_passes(it):
            gpu_fn(fr, it)
    return fr


def render_view(desc, view, spv=None, passes=None):
    """The frame read back: (premultiplied RGBA (H, W, 4) float32, depth (H, W) float32), row 0 = bottom. With a
    dict ``passes``, the frame's map passes ("Normal", "Structure": render/maps.py) are read back into it."""
    fr = render_frame(desc, view, spv=spv)
    if passes is not None:
        passes.update(maps.read_passes(fr))
    return gpu_util.read(fr.color), gpu_util.read(fr.depth)
