"""Viewport feedback for cross-sections (thesis 7.2.3, Fig. 7.5): the volume's bounding box in wireframe, the
outline of each clipping plane inside the box, the plane of the selected extrusion drawn with double line
width. A POST_VIEW draw handler of the 3D view (drawn over the Fabrica engine's image, with the overlays); the
geometry is plain functions (``box_edges``, ``plane_polygon``, ``feedback_lines``) so it is tested headless.
The pale cut-away part and the overlap colour are drawn by the ray march itself (gpu.py, clip.glsl), so they
also appear in F12 renders when switched on.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from .planes import index_planes

BOX_COLOR = (0.9, 0.9, 0.9, 0.6)
PLANE_COLORS = {1: (1.0, 0.55, 0.1, 0.9), 2: (0.2, 0.6, 1.0, 0.9)}
LINE_WIDTH = 1.5
_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]  # corners differ in 1 bit


def _corners(shape_zyx):
    nz, ny, nx = shape_zyx
    return np.array([[(nx - 0.5) if c & 1 else -0.5, (ny - 0.5) if c & 2 else -0.5, (nz - 0.5) if c & 4 else -0.5]
                     for c in range(8)], np.float64)


def _to_world(item, pts):
    G = np.asarray(item.index_to_world, np.float64)
    return pts @ G[:3, :3].T + G[:3, 3]


def box_edges(item):
    """The 12 edges of the volume's box as 24 world points (pairs)."""
    c = _to_world(item, _corners(item.array.shape))
    return np.array([c[i] for e in _EDGES for i in e])


def plane_polygon(item, N, C):
    """The convex polygon where Pi(p) = N . p + C = 0 meets the box, world points in order (M, 3); empty (0, 3)
    when the plane misses the box."""
    c = _corners(item.array.shape)
    d = c @ N + C
    pts = [c[i] for i in range(8) if d[i] == 0]
    for a, b in _EDGES:
        if d[a] * d[b] < 0:
            t = d[a] / (d[a] - d[b])
            pts.append(c[a] + t * (c[b] - c[a]))
    if len(pts) < 3:
        return np.zeros((0, 3))
    pts = np.unique(np.round(np.array(pts), 9), axis=0)
    if len(pts) < 3:
        return np.zeros((0, 3))
    w = _to_world(item, pts)
    ctr = w.mean(axis=0)
    G = np.asarray(item.index_to_world, np.float64)[:3, :3]
    n = np.linalg.solve(G.T, N)  # the plane's normal in world space (covector)
    n /= np.linalg.norm(n)
    u = w[0] - ctr
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    ang = np.arctan2((w - ctr) @ v, (w - ctr) @ u)
    return w[np.argsort(ang)]


def feedback_lines(item, plain, highlight=None):
    """[(world points as line pairs (2k, 3), colour, width)]: the box, then each plane's outline (the highlighted
    slot at double width)."""
    out = [(box_edges(item), BOX_COLOR, LINE_WIDTH)]
    for slot, _name, N, C in index_planes(item, plain):
        poly = plane_polygon(item, N, C)
        if len(poly) < 3:
            continue
        seg = np.array([poly[i % len(poly)] for k in range(len(poly)) for i in (k, k + 1)])
        width = LINE_WIDTH * (2.0 if slot == highlight else 1.0)
        out.append((seg, PLANE_COLORS.get(slot, BOX_COLOR), width))
    return out


def _item_of(obj):
    from ... import readback
    va = readback.read_cached(readback.vdb_path(obj.data))
    return SimpleNamespace(array=SimpleNamespace(shape=va.array.shape),
                           index_to_world=np.array(obj.matrix_world, np.float64) @ va.grid_affine,
                           index_to_mm=va.grid_affine, name=obj.name)


def highlighted_slot(st):
    if 0 <= st.extrusions_index < len(st.extrusions):
        return int(st.extrusions[st.extrusions_index].plane)
    return None


def _draw():
    import bpy
    import gpu
    from gpu_extras.batch import batch_for_shader
    from . import enabled, plain
    ctx = bpy.context
    scene = ctx.scene
    if scene is None or scene.render.engine != "FABRICA":
        return
    region = ctx.region
    shader = gpu.shader.from_builtin("POLYLINE_UNIFORM_COLOR")
    gpu.state.blend_set("ALPHA")
    for obj in scene.objects:
        if obj.type != "VOLUME" or getattr(obj.data, "fabrica", None) is None or not obj.visible_get():
            continue
        st = obj.data.fabrica.clip
        if not (st.enabled and st.show_feedback and enabled(st)):
            continue
        try:
            item = _item_of(obj)
            lines = feedback_lines(item, plain(st), highlighted_slot(st))
        except Exception:  # noqa: BLE001 - feedback never breaks drawing
            continue
        for pts, col, width in lines:
            batch = batch_for_shader(shader, "LINES", {"pos": [tuple(p) for p in pts]})
            shader.bind()
            shader.uniform_float("viewportSize", (region.width, region.height))
            shader.uniform_float("lineWidth", width)
            shader.uniform_float("color", col)
            batch.draw(shader)
    gpu.state.blend_set("NONE")


_handle = []


def register():
    import bpy
    if not _handle:
        _handle.append(bpy.types.SpaceView3D.draw_handler_add(_draw, (), "WINDOW", "POST_VIEW"))


def unregister():
    import bpy
    while _handle:
        bpy.types.SpaceView3D.draw_handler_remove(_handle.pop(), "WINDOW")


def registered() -> bool:
    return bool(_handle)
