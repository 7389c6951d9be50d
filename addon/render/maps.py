"""Maps for screen-space finishes (issue 11): the normal map and the structure-id map of a frame, also the render
passes Blender's compositor reads ("Normal", "Structure").

Core features an effect asks for with ``needs(plain)`` (or the render settings): ``"labels"`` (the label volume in
``FabSample.label``), ``"selection"`` (the selection buffer: first visible sample's position, camera depth and
label), ``"normals"`` (the normal map with the structure ids). ``core_needs(item, settings)`` is the one place both
paths (GPU variant, numpy reference) read them from.

Per volume (ray march, ``USE_NORMALS``; output ``out_normal`` RG32F = (structure id, packed normal)):
- **DVR**: the normal and the structure of the sample with the **largest compositing weight** ``w = (1 - A) a``
  (A the opacity accumulated before it, a its corrected opacity: the weight its colour gets; the first of equal
  ones): the sample that gives the pixel most of its colour. For an opaque surface that is the first visible
  sample (a sample with ``w >= 1/2`` outweighs all the others together); for a semi-transparent ray it is the
  structure that shows most, not a faint first sample (noise at a TF edge), and a translucent grey matter over
  opaque white matter shades with the white matter's normal and sphere where the white matter shows most.
  Normal = the unit world-space normal of the gradient there (the precomputed field Phong uses, or central
  differences; unshaded variants the same), turned towards the eye (``dot(n, view) >= 0``: shading is
  two-sided); structure = the label of the nearest voxel (0 without labels). The sample's position is kept while
  marching (a compare per composited sample); gradient and label are fetched **once per ray** at the end
  (``USE_LABEL_TEXTURE``: no per-sample label fetch). Early ray termination ends it where it ends the colour.
- **Other modes** (MIP family, MIDA, DeMIP): the same at the selected sample (the selection buffer's sample),
  gradient by central differences.
- The normal is stored **octahedral**, 12 bits per coordinate, both in one float holding the integer
  ``4096 u + v < 2^24`` (exact in float32): 8 bytes per pixel for the whole map (an RGBA32F output cost the ray
  march 4.9 % of its time on llvmpipe, RG32F 1.6 %). ``normals.pack_normals`` / ``unpack_normals`` (numpy) and
  ``fab_pack_normal`` (raycast.frag.glsl) / ``fin_unpack_normal`` (finish.frag.glsl); the quantisation error is
  at most ``QUANT_MAX_DEG`` = 0.07 degrees (measured 0.058; tests/test_finish.py).
- Nothing drawn: (-1, -1). A zero gradient (squared world-space length <= 1e-20) gives packed normal -1: the pixel
  has a structure but no normal.

Per frame (``merge_gpu`` / ``merge_reference``, after the composite): ``frame.extra["normal"]`` (RG32F) = (the
structure id, the packed normal) of one volume per pixel: the nearest by the Depth pass (camera depth where the
opacity reaches the depth opacity) among the volumes that draw something there (structure >= 0); ties -- also two
semi-transparent volumes that both never reach the depth opacity -- go to the earlier volume in ``desc.volumes``.
With one volume it is that volume's map (no pass). A pixel **has a normal** iff it has a structure (>= 0) and a
packed normal (>= 0).

Render passes (F12 and batch): "Normal" = the unit world-space normal where the pixel has one, else 0 (Blender's
Normal pass is world space too); "Structure" = the structure id (-1 where nothing is drawn). Both are registered and
written when the view layer's Normal pass is on (``use_pass_normal``; the finish's panel shows the toggle), with
or without the finish (then the maps are made for the compositor alone). With the passes, the render result
carries the structures' names as metadata (``stamp_structures``: one field "Fabrica Structures <object>" per
labelled volume, "id=name; ..."; written into the EXR header, tested), so a compositor or a script can tell what
a Structure value means. Off by default: the read-back and the
unpacking cost F12 time (``read_passes``: one decode pass on the GPU, one RGBA32F read-back).
"""
from __future__ import annotations

import numpy as np

from .desc import BACKGROUND_DEPTH
from .normals import OCT_LEVELS, QUANT_MAX_DEG, has_normal, pack_normals, unpack_normals  # noqa: F401

NORMAL_OUTPUTS = [("VEC2", "out_normal", "RG32F")]
PASSES = (("Normal", 3, "XYZ", "VECTOR"), ("Structure", 1, "X", "VALUE"))
MAX_LAYERS_PER_PASS = 6  # 2 samplers per layer + the running result: 14 samplers, within every GPU's 16


def core_needs(item, settings) -> set:
    """The core features the item's variant compiles: the union of the active effects' ``needs(plain)`` and the
    render settings' ``selection`` / ``normals``."""
    from . import effect as effects
    s = set()
    for eff, st in effects.active(item):
        s |= set(eff.needs(st))
    if getattr(settings, "selection", False):
        s.add("selection")
    if getattr(settings, "normals", False):
        s.add("normals")
    return s


def wanted(desc) -> bool:
    """Whether any volume of the frame writes the normal map (then the frame has frame.extra["normal"])."""
    return any("normals" in core_needs(it, desc.settings) for it in desc.volumes)


# ----------------------------------------------------------------------------------------------- GPU merge
_MERGE_SRC = """
// Nearest-by-depth merge of the volumes' maps: u_n<i> = out_normal (x: structure id, -1 none; y: packed normal),
// u_d<i> = the layer's depth; u_prev_* the result of an earlier pass (HAS_PREV). out_depth: the winner's depth.
void main()
{
  ivec2 px = ivec2(gl_FragCoord.xy);
  vec2 best = vec2(-1.0);
  float z = BACKGROUND_DEPTH * 2.0;
#ifdef HAS_PREV
  best = texelFetch(u_prev_n, px, 0).rg;
  z = best.x >= 0.0 ? texelFetch(u_prev_d, px, 0).r : z;
#endif
//@MERGE_LAYERS
  out_normal = best;
  out_depth = z;
}
"""


def _merge_shader(n, prev):
    from . import gpu_util
    body = "".join(
        f"  {{ vec2 n = texelFetch(u_n{i}, px, 0).rg; float d = texelFetch(u_d{i}, px, 0).r;\n"
        f"    if (n.x >= 0.0 && d < z) {{ best = n; z = d; }} }}\n" for i in range(n))
    samplers = ([("FLOAT_2D", "u_prev_n"), ("FLOAT_2D", "u_prev_d")] if prev else [])
    for i in range(n):
        samplers += [("FLOAT_2D", f"u_n{i}"), ("FLOAT_2D", f"u_d{i}")]
    defines = {"BACKGROUND_DEPTH": f"{BACKGROUND_DEPTH:.1f}"}
    if prev:
        defines["HAS_PREV"] = "1"
    return gpu_util.pass_shader(("maps_merge", n), _MERGE_SRC.replace("//@MERGE_LAYERS", body, 1), samplers,
                                [("VEC2", "out_normal"), ("FLOAT", "out_depth")], defines=defines)


def merge_gpu(frame):
    """frame.extra["normal"] (RG32F: structure id, packed normal) from the layers' maps, on the GPU."""
    from . import gpu_util
    W, H = frame.size
    todo = [L for L in frame.layers if "out_normal" in L.outputs]
    if len(todo) == 1:  # one volume: its own map
        frame.extra["normal"] = todo[0].outputs["out_normal"]
        return
    prev = None
    while todo:
        chunk, todo = todo[:MAX_LAYERS_PER_PASS], todo[MAX_LAYERS_PER_PASS:]
        sh = _merge_shader(len(chunk), prev is not None)
        nt = gpu_util.new_target(W, H, "RG32F")
        dt = gpu_util.new_target(W, H, "R32F")
        samplers = {}
        if prev is not None:
            samplers["u_prev_n"], samplers["u_prev_d"] = prev
        for i, L in enumerate(chunk):
            samplers.update({f"u_n{i}": L.outputs["out_normal"], f"u_d{i}": L.depth})
        gpu_util.draw_pass(sh, (nt, dt), samplers=samplers)
        prev = (nt, dt)
    if prev is not None:
        frame.extra["normal"] = prev[0]


_DECODE_SRC = """
// The map as render passes: (unit normal or 0, structure id); the octahedral decode of unpack_normals.
void main()
{
  vec2 m = texelFetch(u_map, ivec2(gl_FragCoord.xy), 0).rg;
  vec3 n = vec3(0.0);
  if (m.y >= 0.0) {
    vec2 q = vec2(floor(m.y / 4096.0), m.y - 4096.0 * floor(m.y / 4096.0));
    vec2 e = q / 4095.0 * 2.0 - 1.0;
    n = vec3(e, 1.0 - abs(e.x) - abs(e.y));
    float t = max(-n.z, 0.0);
    n.xy += vec2(n.x >= 0.0 ? -t : t, n.y >= 0.0 ? -t : t);
    n = normalize(n);
  }
  out_pass = vec4(n, m.x);
}
"""


def read_passes(frame):
    """The render passes of a GPU frame read back (float32, bottom row first): {"Normal": (H, W, 3),
    "Structure": (H, W)}, decoded on the GPU; {} when the frame has no maps."""
    from . import gpu_util
    if "normal" not in frame.extra:
        return {}
    W, H = frame.size
    sh = gpu_util.pass_shader("maps_decode", _DECODE_SRC, [("FLOAT_2D", "u_map")], [("VEC4", "out_pass")])
    out = gpu_util.new_target(W, H, "RGBA32F")
    gpu_util.draw_pass(sh, (out,), samplers={"u_map": frame.extra["normal"]})
    a = gpu_util.read(out)
    return {"Normal": np.ascontiguousarray(a[..., :3]), "Structure": np.ascontiguousarray(a[..., 3])}


def passes_from_map(m):
    """Render-pass arrays from a merged map (H, W, 2): the unit normal (0 where none), the structure id (-1)."""
    m = np.asarray(m, np.float32)
    return {"Normal": unpack_normals(m[..., 1]).astype(np.float32), "Structure": np.ascontiguousarray(m[..., 0])}


# ----------------------------------------------------------------------------------------------- reference
def merge_reference(frame):
    """The same map in numpy from a RefFrame's layers (written apart from the GPU pass: argmin over a stack)."""
    W, H = frame.size
    zs, ns = [], []
    for L in frame.layers:
        if "out_normal" not in L.outputs:
            continue
        n = np.asarray(L.outputs["out_normal"], np.float64)
        zs.append(np.where(n[..., 0] >= 0, np.asarray(L.depth, np.float64), np.inf))
        ns.append(n)
    normal = np.full((H, W, 2), -1.0)
    if ns:
        Z = np.stack(zs)
        k = np.argmin(Z, axis=0)  # the first minimum: ties go to the earlier volume
        hit = np.isfinite(np.take_along_axis(Z, k[None], 0)[0])
        N = np.take_along_axis(np.stack(ns), k[None, ..., None], 0)[0]
        normal[hit] = N[hit]
    frame.extra["normal"] = normal


# ----------------------------------------------------------------------------------------------- passes
def requested(scene, view_layer) -> bool:
    """Whether F12 writes the Normal and Structure passes for this view layer: its Normal pass toggle (the
    finish's panel shows it); the maps are then written even without the finish."""
    return bool(getattr(view_layer, "use_pass_normal", False))


def render_passes(scene, view_layer):
    """[(name, channels, channel ids, type)] to register for the view layer."""
    return list(PASSES) if requested(scene, view_layer) else []


def structure_names(depsgraph) -> dict:
    """{object name: {label id: structure name}} of the Fabrica volumes with a structures list."""
    out = {}
    for inst in depsgraph.object_instances:
        obj = inst.object
        if obj.type != "VOLUME":
            continue
        fs = getattr(obj.data, "fabrica", None)
        if fs is None or not len(fs.labels):
            continue
        out[obj.name] = {int(lab.label_id): str(lab.name) for lab in fs.labels}
    return out


def stamp_structures(result, depsgraph) -> dict:
    """Write every labelled volume's structure names into the render result's metadata; returns them."""
    names = structure_names(depsgraph)
    for obj, table in names.items():
        text = "; ".join(f"{i}={n.replace(';', ',')}" for i, n in sorted(table.items()))
        try:
            result.stamp_data_add_field(f"Fabrica Structures {obj}", text)
        except (AttributeError, RuntimeError, TypeError):  # an older RenderResult without stamp fields
            break
    return names
