"""Meshes in the picture (issue 13): the scene's visible mesh-like objects drawn with a depth test and a simple
shading, and the volumes' rays stopped at the opaque mesh depth (the interval hook: effects/meshdepth.py).

- ``mesh_items(depsgraph)`` (the bpy side, called by the snapshot): every visible mesh of the depsgraph's object
  instances, evaluated (modifiers applied; curves, surfaces and text arrive converted as Blender converts them, as
  mesh instances of their geometry; metaballs through ``to_mesh``), as a triangle soup in world space (float64): corner positions, corner normals, corner colours
  (the active colour attribute, else the material's base colour: a Principled BSDF's Base Color, else the
  material's viewport colour, else light grey). Meshes are opaque (their alpha is ignored).
- Shading: Blinn-Phong with a headlight and the scene's ambient / diffuse / specular / shininess (the volumes'
  light), two-sided: ``c (ka + kd |n.v|) + ks |n.v|^shininess`` with v towards the eye.
- ``raster_gpu(meshes, view, settings)``: one draw with a depth test into an RGBA32F colour (premultiplied, alpha
  1 where a mesh is) and an R32F camera depth (BACKGROUND_DEPTH elsewhere). Positions go to the GPU in camera
  space (transformed in float64 on the host), so a mesh far from the origin keeps its precision.
- ``raster_reference(meshes, view, settings)``: the numpy reference: pixel centres inside each projected triangle
  (edge functions), perspective-correct barycentrics, the nearest camera depth wins. Pixels a triangle edge passes
  through exactly may differ from the GPU's fill rule: tests compare away from the silhouettes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .desc import BACKGROUND_DEPTH

# curves, surfaces and text reach the depsgraph's instances as the MESH of their evaluated geometry (an instance
# whose parent is the curve object): taking MESH instances draws them converted exactly as Blender converts them
KINDS = ("MESH", "META")
DEFAULT_COLOR = (0.8, 0.8, 0.8, 1.0)


@dataclass
class MeshItem:
    name: str
    positions: np.ndarray   # (3M, 3) float64 world, corners of M triangles
    normals: np.ndarray     # (3M, 3) float64 world (unit)
    colors: np.ndarray      # (3M, 4) float32 linear RGBA


# ------------------------------------------------------------------------------------------------ bpy side
def _material_color(mat):
    if mat is None:
        return DEFAULT_COLOR
    try:
        if mat.node_tree is not None:  # (Material.use_nodes is deprecated: every material has its tree in 5.x)
            for node in mat.node_tree.nodes:
                if node.type == "BSDF_PRINCIPLED":
                    return tuple(float(v) for v in node.inputs["Base Color"].default_value)
    except (AttributeError, KeyError):
        pass
    return tuple(float(v) for v in getattr(mat, "diffuse_color", DEFAULT_COLOR))


def _soup(mesh, matrix, materials):
    mesh.calc_loop_triangles()
    nt = len(mesh.loop_triangles)
    if nt == 0:
        return None
    loops = np.empty(nt * 3, np.int64)
    mesh.loop_triangles.foreach_get("loops", loops)
    mat_idx = np.empty(nt, np.int64)
    mesh.loop_triangles.foreach_get("material_index", mat_idx)
    vidx = np.empty(len(mesh.loops), np.int64)
    mesh.loops.foreach_get("vertex_index", vidx)
    co = np.empty(len(mesh.vertices) * 3, np.float64)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    nrm = np.empty(len(mesh.loops) * 3, np.float64)
    try:
        mesh.corner_normals.foreach_get("vector", nrm)  # Blender >= 4.1
    except AttributeError:  # older: split normals on the loops
        mesh.calc_normals_split()
        mesh.loops.foreach_get("normal", nrm)
    nrm = nrm.reshape(-1, 3)
    M = np.asarray(matrix, np.float64)
    N = np.linalg.inv(M[:3, :3]).T
    pos = co[vidx[loops]] @ M[:3, :3].T + M[:3, 3]
    nor = nrm[loops] @ N.T
    nor /= np.maximum(np.linalg.norm(nor, axis=1, keepdims=True), 1e-30)
    cols = None
    attr = mesh.color_attributes.active_color if hasattr(mesh, "color_attributes") else None
    if attr is not None and attr.domain in ("POINT", "CORNER"):
        n = len(attr.data)
        c = np.empty(n * 4, np.float32)
        attr.data.foreach_get("color", c)
        c = c.reshape(-1, 4)
        cols = c[vidx[loops]] if attr.domain == "POINT" else c[loops]
    if cols is None:
        table = np.array([_material_color(m) for m in materials] or [DEFAULT_COLOR], np.float32)
        cols = np.repeat(table[np.clip(mat_idx, 0, len(table) - 1)], 3, axis=0)
    cols = np.array(cols, np.float32)
    cols[:, 3] = 1.0
    return pos, nor, cols


def mesh_items(depsgraph):
    """The visible mesh-like objects of the depsgraph as MeshItems (evaluated, in world space)."""
    out = []
    for inst in depsgraph.object_instances:
        obj = inst.object
        if obj.type not in KINDS:
            continue
        try:
            mesh = obj.to_mesh()
        except RuntimeError:
            continue
        try:
            if mesh is None:
                continue
            mats = [s.material for s in obj.material_slots] if obj.material_slots else list(mesh.materials)
            soup = _soup(mesh, inst.matrix_world, mats)
        finally:
            obj.to_mesh_clear()
        if soup is not None:
            out.append(MeshItem(obj.name, *soup))
    return out


def with_mesh_depth(items, plain):
    """Copies of the volume items with the internal meshdepth part on (effects/meshdepth.py: their rays stop at
    the meshes' depth through the interval hook)."""
    from dataclasses import replace
    return [replace(it, effects={**(it.effects or {}), "meshdepth": plain}) for it in items]


# ------------------------------------------------------------------------------------------------ shading
def _camera_space(meshes, view):
    V = np.asarray(view.view_matrix, np.float64)
    R = V[:3, :3]
    pos = np.concatenate([m.positions for m in meshes]) @ R.T + V[:3, 3]
    nor = np.concatenate([m.normals for m in meshes]) @ R.T  # the view matrix is a rigid transform
    col = np.concatenate([m.colors for m in meshes])
    return pos, nor, col


def _is_ortho(P):
    return abs(P[3, 3] - 1.0) < 1e-9 and abs(P[3, 2]) < 1e-12


# --------------------------------------------------------------------------------------------------- GPU
_VERT = """
void main()
{
  v_pos = pos;
  v_nor = nor;
  v_col = col;
  gl_Position = u_proj * vec4(pos, 1.0);
}
"""
_FRAG = """
void main()
{
  vec3 n = normalize(v_nor);
  vec3 v = u_ortho != 0 ? vec3(0.0, 0.0, 1.0) : normalize(-v_pos);
  float ndl = abs(dot(n, v));
  vec3 c = v_col.rgb * (u_light.x + u_light.y * ndl) + u_light.z * pow(ndl, u_light.w);
  out_color = vec4(c, 1.0);
  out_depth = -v_pos.z;
}
"""
_shader = {}


def _mesh_shader():
    import gpu
    from . import gpu_util, shaders
    sh = _shader.get("mesh")
    if sh is not None:
        return sh
    info = gpu.types.GPUShaderCreateInfo()
    iface = gpu.types.GPUStageInterfaceInfo("fabrica_mesh")
    iface.smooth("VEC3", "v_pos")
    iface.smooth("VEC3", "v_nor")
    iface.smooth("VEC4", "v_col")
    info.vertex_in(0, "VEC3", "pos")
    info.vertex_in(1, "VEC3", "nor")
    info.vertex_in(2, "VEC4", "col")
    info.vertex_out(iface)
    info.push_constant("MAT4", "u_proj")
    info.push_constant("VEC4", "u_light")
    info.push_constant("INT", "u_ortho")
    info.fragment_out(0, "VEC4", "out_color")
    info.fragment_out(1, "FLOAT", "out_depth")
    info.vertex_source(_VERT)
    info.fragment_source(_FRAG)
    sh = shaders.get_shader(("mesh",), lambda: info)
    _shader["mesh"] = sh
    gpu_util.on_release(_shader.clear)
    return sh


def raster_gpu(meshes, view, settings):
    """(colour RGBA32F, camera depth R32F) textures of the meshes in ``view``."""
    import gpu
    from gpu_extras.batch import batch_for_shader
    from . import gpu_util
    W, H = view.width, view.height
    col = gpu_util.new_target(W, H, "RGBA32F")
    dep = gpu_util.new_target(W, H, "R32F")
    zbuf = gpu.types.GPUTexture((W, H), format="DEPTH_COMPONENT32F")
    pos, nor, cols = _camera_space(meshes, view)
    sh = _mesh_shader()
    batch = batch_for_shader(sh, "TRIS", {"pos": pos.astype(np.float32), "nor": nor.astype(np.float32),
                                          "col": cols.astype(np.float32)})
    P = np.asarray(view.proj_matrix, np.float64)
    fb = gpu.types.GPUFrameBuffer(depth_slot=zbuf, color_slots=(col, dep))
    with fb.bind():
        fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
        # the depth target holds BACKGROUND_DEPTH where no mesh is: clear slot 1 on its own
        fb.clear(color=(0.0, 0.0, 0.0, 0.0))
        gpu.state.blend_set("NONE")
        gpu.state.depth_test_set("LESS")
        gpu.state.depth_mask_set(True)
        gpu.state.face_culling_set("NONE")
        sh.bind()
        sh.uniform_float("u_proj", [float(v) for v in P.T.ravel()])
        sh.uniform_float("u_light", (settings.ambient, settings.diffuse, settings.specular, settings.shininess))
        sh.uniform_int("u_ortho", 1 if _is_ortho(P) else 0)
        batch.draw(sh)
        gpu.state.depth_test_set("NONE")
        gpu.state.depth_mask_set(False)
    return col, _background_fill(dep, col)


_FILL = """
void main()
{
  ivec2 p = ivec2(gl_FragCoord.xy);
  out_depth = texelFetch(u_col, p, 0).a > 0.5 ? texelFetch(u_dep, p, 0).r : BACKGROUND_DEPTH;
}
"""


def _background_fill(dep, col):
    """The camera depth with BACKGROUND_DEPTH where no mesh was drawn (a colour clear cannot write 1e10 into one
    target of several)."""
    from . import gpu_util
    sh = gpu_util.pass_shader("mesh_depth_fill", _FILL, [("FLOAT_2D", "u_dep"), ("FLOAT_2D", "u_col")],
                              [("FLOAT", "out_depth")], defines={"BACKGROUND_DEPTH": f"{BACKGROUND_DEPTH:.1f}"})
    out = gpu_util.new_target(int(dep.width), int(dep.height), "R32F")
    gpu_util.draw_pass(sh, (out,), samplers={"u_dep": dep, "u_col": col})
    return out


# ------------------------------------------------------------------------------------------------ numpy
def raster_reference(meshes, view, settings):
    """The numpy reference: (colour (H, W, 4) float64 premultiplied, camera depth (H, W))."""
    W, H = view.width, view.height
    color = np.zeros((H, W, 4))
    depth = np.full((H, W), BACKGROUND_DEPTH)
    if not meshes:
        return color, depth
    pos, nor, cols = _camera_space(meshes, view)
    P = np.asarray(view.proj_matrix, np.float64)
    ortho = _is_ortho(P)
    clip = np.concatenate([pos, np.ones((len(pos), 1))], axis=1) @ P.T
    w = clip[:, 3]
    ndc = clip[:, :2] / w[:, None]
    sx = (ndc[:, 0] + 1.0) * 0.5 * W  # window coordinates: pixel centres at i + 0.5
    sy = (ndc[:, 1] + 1.0) * 0.5 * H
    ka, kd, ks, sh = settings.ambient, settings.diffuse, settings.specular, settings.shininess
    for t in range(len(pos) // 3):
        i = slice(3 * t, 3 * t + 3)
        if np.any(w[i] <= 0):
            continue  # behind the eye (the GPU clips it; the tests keep meshes in front)
        x, y = sx[i], sy[i]
        x0, x1 = int(max(0, np.floor(x.min()))), int(min(W - 1, np.ceil(x.max())))
        y0, y1 = int(max(0, np.floor(y.min()))), int(min(H - 1, np.ceil(y.max())))
        if x0 > x1 or y0 > y1:
            continue
        X, Y = np.meshgrid(np.arange(x0, x1 + 1) + 0.5, np.arange(y0, y1 + 1) + 0.5)
        area = (x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0])
        if abs(area) < 1e-12:
            continue
        b0 = ((x[1] - X) * (y[2] - Y) - (x[2] - X) * (y[1] - Y)) / area
        b1 = ((x[2] - X) * (y[0] - Y) - (x[0] - X) * (y[2] - Y)) / area
        b2 = 1.0 - b0 - b1
        inside = (b0 >= 0) & (b1 >= 0) & (b2 >= 0)
        if not inside.any():
            continue
        bs = np.stack([b0, b1, b2], -1)[inside]
        pb = bs / w[i][None, :]  # perspective-correct barycentrics
        pb /= pb.sum(axis=1, keepdims=True)
        pc = pb @ pos[i]
        z = -pc[:, 2]
        yy, xx = (Y[inside] - 0.5).astype(int), (X[inside] - 0.5).astype(int)
        nearer = z < depth[yy, xx]
        if not nearer.any():
            continue
        yy, xx, z, pb, pc = yy[nearer], xx[nearer], z[nearer], pb[nearer], pc[nearer]
        n = pb @ nor[i]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
        v = np.tile([0.0, 0.0, 1.0], (len(pc), 1)) if ortho else -pc / np.linalg.norm(pc, axis=1, keepdims=True)
        ndl = np.abs(np.sum(n * v, axis=1))
        c = pb @ cols[i].astype(np.float64)
        rgb = c[:, :3] * (ka + kd * ndl)[:, None] + ks * (ndl ** sh)[:, None]
        color[yy, xx, :3] = rgb
        color[yy, xx, 3] = 1.0
        depth[yy, xx] = z
    return color, depth
