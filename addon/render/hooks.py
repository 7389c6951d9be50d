"""The hook table of the ray-march core: where effects, modes and finishes plug in.

A hook is a **chain**: every enabled implementor is called, in registry order (``render.effect.ALL``), with
explicit arguments only. An implementor (an ``render.effect.Effect``) declares ``HOOKS = {hook name: GLSL function
name}`` (or overrides ``hooks(defines)`` for hooks that only some of its variants implement) and, for the numpy
reference, overrides ``reference_<hook>`` with the signature in the table below (the interface's default is the
identity). ``chain_source(hook, functions)`` writes the GLSL
function the template calls (``fab_hook_<name>``); with no implementor it is the identity, which the compiler
removes, so a scene without effects runs the same code as a template without hooks.

| hook        | where (GLSL template)                         | GLSL implementor                                   | modes |
|-------------|-----------------------------------------------|----------------------------------------------------|-------|
| interval    | once per ray, before the march                | void f(FabRay ray, inout float t0, inout float t1) | all   |
| visible     | per sample, before the density fetch          | bool f(FabRay ray, vec3 p, float t, int label)     | all   |
| classify    | per DVR sample, after the TF (+ label colour) | vec4 f(vec4 c, FabRay ray, vec3 p, float t, int label) | DVR |
| shade       | per DVR sample with opacity, after Phong      | vec3 f(vec3 col, FabSample s, FabRay ray)          | DVR   |
| composited  | after a DVR sample is composited              | void f(FabSample s, float a, vec4 acc, FabRay ray) | DVR   |
| end         | once per ray, after the march (and the mode)  | void f(FabRay ray, inout vec4 acc, inout float depth) | all |
| background  | per pixel of the composite pass, under the picture | vec4 f(vec2 px, vec4 bg)                     | (frame) |
| post        | screen-space passes on the composited frame   | Python: post_gpu(frame, plain) / post_reference(frame, plain) | (frame) |

Reference (numpy, vectorised; ``reference.py`` walks the same chains with these):

| hook        | numpy implementor                                                                  |
|-------------|------------------------------------------------------------------------------------|
| interval    | reference_interval(item, plain, rays, t0, t1) -> (t0, t1)    (arrays (H, W))       |
| visible     | reference_visible(item, plain, rays, ii, p, t, label) -> bool (N,)                  |
| classify    | reference_classify(item, plain, rays, ii, p, t, label, c) -> c (N, 4)              |
| shade       | reference_shade(item, plain, col, s) -> col (N, 3); s: RefSample                    |
| composited  | reference_begin(item, plain, settings, rays) -> state;                             |
|             | reference_composited(state, s, a, acc) with s.pixel = (rows, cols) of the samples  |
| end         | reference_end(state, rays, acc, depth) -> extras dict (may change acc/depth in place) |
| background  | reference_background(plain, bg (H, W, 4), view) -> bg                              |

``interval`` may only shrink [t0, t1]; ``visible`` returns false to skip a sample in every mode (the chain is
their conjunction). A sample skipped by ``visible`` is not classified, shaded or composited. ``classify`` may
change a DVR sample's TF colour and opacity (before opacity correction, shading and compositing; the cut-away
region drawn pale and transparent, the overlap of two extrusions in its own colour: effects/clip.py); it runs
right after ``visible`` accepted the same sample.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Hook:
    name: str
    modes: tuple       # render modes whose template calls it; () = a frame-level hook
    ret: str           # GLSL return type of the chain
    params: str        # GLSL parameter list of the chain (and of every implementor)
    args: str          # the call's argument list
    identity: str      # body of the empty chain
    thread: str = ""   # the argument a value-returning chain threads through its implementors


RAY_HOOKS = (
    Hook("interval", ("ALL",), "void", "FabRay ray, inout float t0, inout float t1", "ray, t0, t1", ""),
    Hook("visible", ("ALL",), "bool", "FabRay ray, vec3 p, float t, int label", "ray, p, t, label",
         "return true;"),
    # added for the cross-sections (effects/clip.py): change a DVR sample's TF colour / opacity
    Hook("classify", ("DVR",), "vec4", "vec4 c, FabRay ray, vec3 p, float t, int label", "c, ray, p, t, label",
         "return c;", "c"),
    Hook("shade", ("DVR",), "vec3", "vec3 col, FabSample s, FabRay ray", "col, s, ray", "return col;", "col"),
    Hook("composited", ("DVR",), "void", "FabSample s, float a, vec4 acc, FabRay ray", "s, a, acc, ray", ""),
    Hook("end", ("ALL",), "void", "FabRay ray, inout vec4 acc, inout float depth", "ray, acc, depth", ""),
)
FRAME_HOOKS = (
    Hook("background", (), "vec4", "vec2 px, vec4 bg", "px, bg", "return bg;", "bg"),
)
HOOKS = {h.name: h for h in RAY_HOOKS + FRAME_HOOKS}
POST = "post"  # screen-space passes: Python-level (effects' post_gpu / post_reference), no GLSL chain


def prototype(hook: Hook) -> str:
    return f"{hook.ret} fab_hook_{hook.name}({hook.params});"


def chain_source(hook: Hook, functions) -> str:
    """The GLSL chain function ``fab_hook_<name>`` calling ``functions`` in order."""
    fs = list(functions)
    head = f"{hook.ret} fab_hook_{hook.name}({hook.params})\n{{\n"
    if not fs:
        return head + (f"  {hook.identity}\n" if hook.identity else "") + "}\n"
    if hook.ret == "bool":
        body = "  return " + " && ".join(f"{f}({hook.args})" for f in fs) + ";\n"
    elif hook.ret == "void":
        body = "".join(f"  {f}({hook.args});\n" for f in fs)
    else:  # a value threaded through the chain
        v = hook.thread
        body = "".join(f"  {v} = {f}({hook.args});\n" for f in fs) + f"  return {v};\n"
    return head + body + "}\n"


def implementors(parts, hook_name, defines):
    """GLSL function names implementing ``hook_name`` among ``parts`` (effect modules compiled into a variant),
    in their order."""
    out = []
    for part in parts:
        hk = part.hooks(defines)
        if hook_name in hk:
            out.append(hk[hook_name])
    return out


def ray_hook_sources(parts, defines):
    """(prototypes, chain definitions) for the ray-march hooks of one variant."""
    protos = "\n".join(prototype(h) for h in RAY_HOOKS)
    chains = "\n".join(chain_source(h, implementors(parts, h.name, defines)) for h in RAY_HOOKS)
    return protos, chains
