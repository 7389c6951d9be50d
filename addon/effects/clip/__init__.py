"""Adaptive cross-sections (thesis ch. 7.1-7.2, Props. 1-3, Fig. 7.5): clipping planes and structures extruded
out of the cut, in the ray march of every render mode. docs/xsection.md has the conventions and measurements.

Planes. Up to two per volume, each an object (an Empty: its local +Z is the normal; ``plane_1`` / ``plane_2``).
Plane i's signed distance ``Pi_i`` of an index-space point p is a perpendicular distance in the scan's
millimetres (index_to_mm, so anisotropic voxels are measured right):

    n_w = normalize(M^-T z), P0 = M's translation          (M = the plane object's world matrix)
    n_i = G^T n_w, c_i = n_w . (g - P0)                    (G, g: index -> world of the volume)
    Pi(p) = N . p + C,  N = n_i / |A^-T n_i|, C = c_i / |A^-T n_i|      (A = index -> mm, 3x3)

The positive half-space (Pi > 0) is plane i's side to cut away. **Kept region** K = union of the negative
half-spaces (Pi_i <= 0 for some i), **editing region** E = intersection of the positive ones (Fig. 7.5 a, b).

Extrusion (Props. 1-2). The Extrusion Distances ``dist[S, i]`` (mm, >= 0; entries of ``Settings.extrusions``)
are independent of the plane position. A sample at p with label S (the nearest voxel's id) is drawn iff

    p in K,  or  p in E and (0 < Pi_i(p) <= dist[S, i] for some plane i  [and, with connectivity on for (S, i),
    the nearest voxel is in the seed's component M_i: Prop. 3])

Label 0 (unsegmented) is never extruded. With two planes a sample may be extruded from both (Fig. 7.5 c: the
overlap, optionally drawn in its own colour, DVR).

Prop. 3 (``connected``): M_i = the voxels of label S face-connected to the seed voxel (the picked one) through
voxels of label S whose centres satisfy ``0 < Pi_i <= dist`` (the thesis's rule: the kept side never connects),
plus their rim: voxels of label S face-adjacent to that path with centres in ``-h < Pi_i <= 0`` or
``dist < Pi_i <= dist + h`` (h = half the voxel diagonal: the cells a sample at 0 < Pi <= dist can have as its
nearest voxel, so the drawn part keeps its layer at the cut and at the end; the rim connects nothing); computed
on the host by region growing (addon/region_grow.py) and uploaded as an R8 bit mask (bit i-1 = plane i).

Interval hook. Rays are shortened to where something can be drawn: with D_i = max_S dist[S, i], the set where
nothing can be drawn is the wedge W = {Pi_1 > D_1 - delta} (and {Pi_2 > D_2 - delta}), convex, so it meets a ray
in one interval; [t0, t1] loses it when it touches an end (a ray that crosses W and comes back keeps its
samples there and the visibility hook rejects them). delta = 1e-3 mm puts the first sample of a cut ray on the
plane's kept side (a crisp section face) whatever the float rounding. With the pale clipped region on, rays are
not shortened (the cut-away part is drawn).

Pale clipped region (``ghost``, DVR): samples in E that no extrusion draws are drawn with their TF colour mixed
towards white by ``ghost_pale`` and their opacity times ``ghost_opacity`` (classify hook).

GPU: gpu_shaders/effects/clip.glsl (hooks interval, visible, classify). Reference: ``reference_interval``,
``reference_visible``, ``reference_classify`` (numpy, float64; the plane distances through the scan's mm space,
not the index-space coefficients the GPU gets).
"""

from ..render.effect import Effect
import numpy as np

from ..errors import FabricaError
from .common import (BoolProperty, CollectionProperty, FloatProperty, FloatVectorProperty, IntProperty,
                     PointerProperty, StringProperty, bpy, section)
from ..render import gpu_util

NAME = "clip"
SCOPE = "volume"
DEFINE = "USE_CLIP"
MODES = ("DVR", "MIP", "MINIP", "LMIP", "MIDA", "DEMIP", "DEMIP_SPHERE")
LABEL_ROWS = ("clip",)  # row CLIP: (dist plane A, dist plane B, connectivity bits, 0) per label id
MAX_PLANES = 2
DELTA_MM = 1e-3          # the interval's inward margin (see the module doc)
PARALLEL_EPS = 1e-9      # planes whose unit normals differ by less (and offsets by < 1e-6 mm) are identical

if bpy is not None:
    def _tag(self, context):
        self.id_data.update_tag()

    def _is_plane_object(self, obj):
        return obj.type == "EMPTY"

    class FabricaExtrusion(bpy.types.PropertyGroup):
        """The Extrusion Distance of one structure from one plane (thesis 7.2.1, table ED)."""
        structure: IntProperty(name="Structure", default=1, min=1, max=65535,
                               description="Label id of the extruded structure")
        plane: IntProperty(name="Plane", default=1, min=1, max=MAX_PLANES,
                           description="The clipping plane the structure is pulled out of")
        distance: FloatProperty(name="Distance (mm)", default=0.0, min=0.0, soft_max=300.0, precision=2,
                                description="How far (mm, perpendicular to the plane) the structure is drawn on "
                                            "the cut-away side; independent of where the plane is")
        connected: BoolProperty(name="Connected", default=False,
                                description="Only the part of the structure face-connected to the picked voxel "
                                            "inside the extruded band (Prop. 3): for label ids that cover "
                                            "several separate parts")
        seed: FloatVectorProperty(name="Seed", size=3, default=(0.0, 0.0, 0.0),
                                  description="Index-space position of the picked voxel (x, y, z)")

    class FabricaLabelEdit(bpy.types.PropertyGroup):
        """One confirmed region-growing step of the label volume (its voxels are in a file beside the .vdb)."""
        token: StringProperty(name="Token", default="")
        structure: IntProperty(name="Structure", default=0, min=0, max=65535)
        voxels: IntProperty(name="Voxels", default=0, min=0)

    class Settings(bpy.types.PropertyGroup):
        enabled: BoolProperty(name="Cross-Sections", default=True,
                              description="Cut the volume with the clipping planes below and pull structures "
                                          "out of the cut (thesis ch. 7); nothing is compiled without a plane")
        plane_1: PointerProperty(name="Plane 1", type=bpy.types.Object, poll=_is_plane_object, update=_tag,
                                 description="Clipping plane: an Empty whose local +Z points into the part "
                                             "that is cut away")
        plane_2: PointerProperty(name="Plane 2", type=bpy.types.Object, poll=_is_plane_object, update=_tag,
                                 description="Second clipping plane: the cut-away part is where both planes "
                                             "cut (the intersection of their positive sides)")
        extrusions: CollectionProperty(type=FabricaExtrusion)
        extrusions_index: IntProperty(default=0, description="The selected extrusion (its plane is highlighted)")
        edits: CollectionProperty(type=FabricaLabelEdit)
        ghost: BoolProperty(name="Show Cut-Away Part", default=False,
                            description="Draw the cut-away part pale and transparent (DVR)")
        ghost_opacity: FloatProperty(name="Cut-Away Opacity", default=0.12, min=0.0, max=1.0, subtype="FACTOR",
                                     description="Opacity of the cut-away part relative to its transfer function")
        ghost_pale: FloatProperty(name="Paleness", default=0.6, min=0.0, max=1.0, subtype="FACTOR",
                                  description="How far the cut-away part's colour is mixed towards white")
        overlap: BoolProperty(name="Overlap Colour", default=True,
                              description="Colour the samples that both planes' extrusions draw (DVR)")
        overlap_color: FloatVectorProperty(name="Overlap", subtype="COLOR", size=3, default=(0.15, 0.8, 0.25),
                                           min=0.0, max=1.0, description="Colour of the two extrusions' overlap")
        overlap_weight: FloatProperty(name="Overlap Weight", default=0.6, min=0.0, max=1.0, subtype="FACTOR")
        connected: BoolProperty(name="Connected Extrusion", default=False,
                                description="New extrusions of segmented structures keep only the part "
                                            "face-connected to the picked voxel (Prop. 3)")
        grow_budget: IntProperty(name="Growth Budget", default=4_000_000, min=1000, soft_max=50_000_000,
                                 description="Most voxels one drag may add by region growing (raw volumes); a "
                                             "growth that would exceed it stops with a message")
        show_feedback: BoolProperty(name="Viewport Outlines", default=True,
                                    description="Draw the bounding box and the plane outlines in the viewport")

    CLASSES = (FabricaExtrusion, FabricaLabelEdit)


def _slots(settings):
    return [(slot, getattr(settings, f"plane_{slot}")) for slot in range(1, MAX_PLANES + 1)
            if getattr(settings, f"plane_{slot}", None) is not None]


def enabled(settings) -> bool:
    return bool(settings.enabled) and bool(_slots(settings))


def plain(settings) -> dict:
    planes = [{"slot": slot, "name": ob.name, "matrix": [list(map(float, r)) for r in ob.matrix_world]}
              for slot, ob in _slots(settings)]
    active = {p["slot"] for p in planes}
    ex = [{"structure": int(e.structure), "plane": int(e.plane), "distance": float(e.distance),
           "connected": bool(e.connected), "seed": tuple(float(v) for v in e.seed)}
          for e in settings.extrusions if e.distance > 0 and e.plane in active]
    return {"planes": planes, "extrusions": ex, "ghost": bool(settings.ghost),
            "ghost_opacity": float(settings.ghost_opacity), "ghost_pale": float(settings.ghost_pale),
            "overlap": bool(settings.overlap),
            "overlap_color": (*map(float, settings.overlap_color), float(settings.overlap_weight))}


DEFAULTS = {"planes": [], "extrusions": [], "ghost": False, "ghost_opacity": 0.12, "ghost_pale": 0.6,
            "overlap": True, "overlap_color": (0.15, 0.8, 0.25, 0.6)}


@section
def draw(box, settings):
    col = box.column(align=True)
    col.prop(settings, "plane_1")
    col.prop(settings, "plane_2")
    box.operator("fabrica.add_clipping_plane", icon="ADD")
    if not _slots(settings):
        box.label(text="Add a clipping plane to cut the volume")
        return
    box.label(text="Extrude: the Extrude Structure tool (3D viewport toolbar), drag on the cut", icon="INFO")
    if len(settings.extrusions):
        box.template_list("UI_UL_list", "fabrica_extrusions", settings, "extrusions", settings,
                          "extrusions_index", rows=3)
        if 0 <= settings.extrusions_index < len(settings.extrusions):
            _draw_extrusion(box.column(align=True), settings.extrusions[settings.extrusions_index])
    col = box.column(align=True)
    col.prop(settings, "connected")
    col.prop(settings, "grow_budget")
    col = box.column(align=True)
    col.prop(settings, "overlap")
    sub = col.row(align=True)
    sub.active = settings.overlap
    sub.prop(settings, "overlap_color", text="")
    sub.prop(settings, "overlap_weight", text="")
    col.prop(settings, "ghost")
    sub = col.column(align=True)
    sub.active = settings.ghost
    sub.prop(settings, "ghost_opacity")
    sub.prop(settings, "ghost_pale")
    box.prop(settings, "show_feedback")
    if len(settings.edits):
        n = sum(int(e.voxels) for e in settings.edits)
        box.label(text=f"{len(settings.edits)} growth steps, {n} voxels labelled on demand")


def _draw_extrusion(col, item):
    for name in ("structure", "plane", "distance", "connected"):
        col.prop(item, name)


# ----------------------------------------------------------------------------------------------- geometry
def world_plane(matrix, name="the plane"):
    """(unit normal n_w, point P0) in world space of a plane object's 4x4 world matrix (local +Z = normal)."""
    M = np.asarray(matrix, np.float64)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise FabricaError(f"clipping plane '{name}': its matrix is not a finite 4x4 transform")
    M3 = M[:3, :3]
    sv = np.linalg.svd(M3, compute_uv=False)
    if not sv[-1] > 1e-12 * max(sv[0], 1e-300):
        raise FabricaError(f"clipping plane '{name}' has a zero scale: its normal (local +Z) is undefined; "
                           "give it a non-zero scale on every axis")
    n = np.linalg.solve(M3.T, np.array([0.0, 0.0, 1.0]))  # (M3^-T) z
    return n / np.linalg.norm(n), M[:3, 3].copy()


def _mm3(item):
    m = item.index_to_mm if item.index_to_mm is not None else item.index_to_world
    return np.asarray(m, np.float64)[:3, :3]


def index_planes(item, plain):
    """[(slot, name, N (3,), C)] of the item's planes in slot order: Pi(p) = N . p + C in mm, p in index space."""
    G = np.asarray(item.index_to_world, np.float64)
    A = _mm3(item)
    out = []
    for pl in plain.get("planes", ()):
        n_w, P0 = world_plane(pl["matrix"], pl.get("name", "the plane"))
        n_i = G[:3, :3].T @ n_w
        c_i = float(n_w @ (G[:3, 3] - P0))
        s = float(np.linalg.norm(np.linalg.solve(A.T, n_i)))  # |A^-T n_i|
        if not (np.isfinite(s) and s > 0):
            raise FabricaError(f"clipping plane '{pl.get('name')}' cannot be measured in the scan's millimetres")
        out.append((int(pl["slot"]), pl.get("name", ""), n_i / s, c_i / s))
    return out


def check_planes(item, plain, planes=None):
    """FabricaError for two identical planes (same unit normal and offset: the second cuts nothing more)."""
    planes = index_planes(item, plain) if planes is None else planes
    if len(planes) == 2:
        (s1, a, N1, C1), (s2, b, N2, C2) = planes
        u1, u2 = N1 / np.linalg.norm(N1), N2 / np.linalg.norm(N2)
        if np.linalg.norm(u1 - u2) < PARALLEL_EPS and abs(C1 / np.linalg.norm(N1) - C2 / np.linalg.norm(N2)) \
                * float(np.linalg.norm(N1)) < 1e-6:
            what = f"'{a}' is both Plane 1 and Plane 2" if a == b else f"'{a}' and '{b}' are the same plane"
            raise FabricaError(f"{item.name or 'the volume'}: the clipping planes {what} (same position and "
                               "orientation): a second identical plane cuts nothing more. Clear Plane 2 or "
                               "move / turn it")
    return planes


def box_corners(item):
    """The 8 corners of the volume's box [-0.5, n - 0.5] in index space (8, 3), (x, y, z)."""
    nz, ny, nx = item.array.shape
    return np.array([[x, y, z] for x in (-0.5, nx - 0.5) for y in (-0.5, ny - 0.5) for z in (-0.5, nz - 0.5)])


def plane_cut(item, N, C):
    """'cuts' when the plane passes through the volume's box, 'kept' when the box lies wholly on its kept side
    (nothing is cut), 'removed' when wholly on the cut-away side."""
    d = box_corners(item) @ N + C
    if d.max() <= 0:
        return "kept"
    if d.min() > 0:
        return "removed"
    return "cuts"


def reach(plain, planes):
    """D_j = the largest Extrusion Distance of active plane j (mm; 0 when none), in the planes' order."""
    return [max([e["distance"] for e in plain.get("extrusions", ()) if e["plane"] == slot] + [0.0])
            for slot, _n, _N, _C in planes]


def half_diagonal_mm(item):
    """Half the longest voxel diagonal in mm (the connectivity band's and the growth's cell margin)."""
    from ..region_grow import voxel_diagonal_mm
    return 0.5 * voxel_diagonal_mm(_mm3(item))


# ----------------------------------------------------------------------------------------------- variant
def has_extrusions(plain) -> bool:
    return bool(plain.get("extrusions"))


def defines(plain) -> dict:
    d = {DEFINE: "1", "CLIP_DELTA": f"{DELTA_MM:.6f}"}
    slots = [p["slot"] for p in plain.get("planes", ())]
    if len(slots) == 2:
        d["CLIP_TWO"] = "1"
    if has_extrusions(plain):
        d["CLIP_EXTRUDE"] = "1"
        if any(e["connected"] for e in plain["extrusions"]):
            d["CLIP_CONNECTED"] = "1"
        if len(slots) == 2 and plain.get("overlap") and len({e["plane"] for e in plain["extrusions"]}) == 2:
            d["CLIP_OVERLAP"] = "1"
    if plain.get("ghost"):
        d["CLIP_GHOST"] = "1"
    return d


def needs(plain):
    # the label volume and table, but no per-sample label fetch: clip_visible reads a label only on the cut-away
    # side (kept samples are drawn whatever their label)
    return {"label_table"} if has_extrusions(plain) else set()


def hooks(defines):
    h = {"visible": "clip_visible"}
    if "CLIP_GHOST" not in defines:  # the cut-away part is drawn: nothing to shorten
        h["interval"] = "clip_interval"
    if "CLIP_GHOST" in defines or "CLIP_OVERLAP" in defines:
        h["classify"] = "clip_classify"
    return h


HOOKS = hooks({})


def variant_resources(attr, defines):
    if attr == "SAMPLERS":
        return [("FLOAT_3D", "u_clip_mask")] if "CLIP_CONNECTED" in defines else []
    if attr == "PUSH":
        p = [("VEC4", "u_clip_p1"), ("VEC4", "u_clip_reach")]
        if "CLIP_TWO" in defines:
            p.append(("VEC4", "u_clip_p2"))
        if "CLIP_OVERLAP" in defines:
            p.append(("VEC4", "u_clip_overlap"))
        if "CLIP_GHOST" in defines:
            p.append(("VEC4", "u_clip_ghost"))
        return p
    return []


def label_row(item, plain, name, n_ids):
    """Row CLIP of the per-label table: (dist on plane A, dist on plane B, connectivity bits, 0) in mm, A/B = the
    active planes in slot order."""
    T = np.zeros((n_ids, 4), np.float32)
    order = [p["slot"] for p in plain.get("planes", ())]
    for e in plain.get("extrusions", ()):
        s = int(e["structure"])
        if not 0 < s < n_ids or e["plane"] not in order:
            continue
        j = order.index(e["plane"])
        T[s, j] = e["distance"]
        if e["connected"]:
            T[s, 2] = float(int(T[s, 2]) | (1 << j))
    return T


# ----------------------------------------------------------------------------------------------- Prop. 3
def connectivity_key(item, plain):
    from ..render import labels as L
    planes = index_planes(item, plain)
    con = tuple((e["structure"], e["plane"], e["distance"], e["seed"]) for e in plain.get("extrusions", ())
                if e["connected"])
    geo = tuple((s, tuple(np.round(N, 12)), round(C, 9)) for s, _n, N, C in planes)
    return ("clip_mask", tuple(item.key), tuple(L.labels_key(item)), geo, con)


def connectivity_mask(item, plain):
    """uint8 (nz, ny, nx): bit j set where the voxel belongs to a connected extrusion's component on active
    plane j (module doc, Prop. 3). Cached by the labels, the planes and the connected extrusions."""
    from ..render import derived
    key = connectivity_key(item, plain)
    # a drag changes the key at every step: the item's older masks go (one volume-sized array each)
    derived.drop(lambda k: k[0] == "clip_mask" and k[1] == key[1] and k != key)
    return derived.cached(key, lambda: _build_mask(item, plain))


def component(labels, structure, seed_xyz, N, C, dist, h, index_to_mm):
    """Prop. 3's M_i: bool (nz, ny, nx). The voxels of ``structure`` face-connected to the seed voxel through
    voxels of that label whose centres have 0 < Pi <= dist (Pi = N . p + C, mm; the seed itself may lie on the
    kept side, Pi > -h), plus the rim: voxels of the label face-adjacent to that path with centres in
    -h < Pi <= 0 or dist < Pi <= dist + h (the cells a drawn sample's nearest voxel can be; they connect
    nothing). Empty when the seed is not such a voxel or nothing of it is on the cut-away side."""
    from ..region_grow import RegionGrower
    lab = np.asarray(labels)
    nz, ny, nx = lab.shape
    si = np.rint(np.asarray(seed_xyz, np.float64)).astype(np.int64)
    out = np.zeros(lab.shape, np.uint8)
    if np.any(si < 0) or np.any(si >= (nx, ny, nz)) or int(lab[si[2], si[1], si[0]]) != int(structure):
        return out.astype(bool)
    if not float(N @ si + C) > -h:
        return out.astype(bool)  # the seed itself is outside the band: no path starts there
    # the grower's editing side is n.(p - p0) > 0: the plane Pi = 0
    Nn = np.asarray(N, np.float64)
    p0 = -C * Nn / float(Nn @ Nn)
    g = RegionGrower(lab, out, si.astype(np.float64), (structure, structure), p0, Nn, 1, index_to_mm=index_to_mm,
                     budget=None, rim_mm=h)
    g.grow_to(dist)
    return out.astype(bool)


def _build_mask(item, plain):
    lab = item.labels
    mask = np.zeros(item.array.shape, np.uint8)
    if lab is None:
        return mask
    planes = index_planes(item, plain)
    order = [s for s, *_ in planes]
    h = half_diagonal_mm(item)
    A = _mm3(item)
    for e in plain.get("extrusions", ()):
        if not e["connected"] or e["plane"] not in order:
            continue
        j = order.index(e["plane"])
        _s, _n, N, C = planes[j]
        comp = component(lab, e["structure"], e["seed"], N, C, e["distance"], h, A)
        mask[comp] |= np.uint8(1 << j)
    return mask


def mask_texture(item, plain):
    key = connectivity_key(item, plain)
    m = connectivity_mask(item, plain)
    return gpu_util.texture(key, lambda: gpu_util.texture_3d(m.astype(np.float32) / 255.0, "R8"),
                            depth=m.shape[0], replaces=lambda k: k[0] == "clip_mask" and k[1] == key[1] and k != key)


# ----------------------------------------------------------------------------------------------- skipping
OCC_MARGIN_MM = 1e-3  # bricks within this of a boundary stay (the GPU measures Pi in float32)


def brick_has_label(item, structure, brick):
    """bool (bz, by, bx): some voxel of the brick has label ``structure`` (cached by the labels)."""
    from ..render import derived, labels as L

    def build():
        lab = item.labels
        nz, ny, nx = lab.shape
        bz, by, bx = (-(-n // brick) for n in (nz, ny, nx))
        m = np.zeros((bz * brick, by * brick, bx * brick), bool)
        m[:nz, :ny, :nx] = lab == structure
        return m.reshape(bz, brick, by, brick, bx, brick).any(axis=(1, 3, 5))
    return derived.cached(("clip_brick_label", tuple(L.labels_key(item)), int(structure), brick), build)


def refine_occupancy(item, plain, occ, brick):
    """Empty-space skipping, sharpened (gpu_raycast.occupancy_texture): a brick lying wholly in the cut-away
    region (every plane's distance > 0 at all its corners) draws nothing unless a structure extruded from some
    plane i is in it and the brick comes within that extrusion's distance of plane i (its nearest corner). Such
    bricks are cleared; the rest stay. A brick's samples read only its own voxels' labels, so this is exact."""
    if plain.get("ghost"):
        return occ
    planes = index_planes(item, plain)
    bz, by, bx = occ.shape
    z, y, x = np.meshgrid(np.arange(bz), np.arange(by), np.arange(bx), indexing="ij")
    lo = [c * brick - 0.5 for c in (x, y, z)]
    mins = []
    for _s, _n, N, C in planes:  # Pi is linear: its minimum over the brick's box is at the corner N points from
        m = C + sum(N[a] * (lo[a] + (0.0 if N[a] >= 0 else brick)) for a in range(3))
        mins.append(m)
    in_e = np.ones(occ.shape, bool)
    for m in mins:
        in_e &= m > OCC_MARGIN_MM
    if not in_e.any():
        return occ
    drawn = np.zeros(occ.shape, bool)
    order = [p[0] for p in planes]
    if item.labels is not None:
        for e in plain.get("extrusions", ()):
            if e["plane"] not in order:
                continue
            j = order.index(e["plane"])
            near = mins[j] <= e["distance"] + OCC_MARGIN_MM
            if near.any():
                drawn |= near & brick_has_label(item, e["structure"], brick)
    return np.where(in_e & ~drawn, 0, occ).astype(occ.dtype)


# ----------------------------------------------------------------------------------------------- GPU
def bind(shader, item, plain, view):
    planes = check_planes(item, plain)
    D = reach(plain, planes)
    _s, _n, N, C = planes[0]
    gpu_util.set_uniform(shader, "u_clip_p1", (*map(float, N), float(C)))
    gpu_util.set_uniform(shader, "u_clip_reach", (float(D[0]), float(D[1]) if len(D) > 1 else 0.0, 0.0, 0.0))
    if len(planes) > 1:
        _s, _n, N, C = planes[1]
        gpu_util.set_uniform(shader, "u_clip_p2", (*map(float, N), float(C)))
    gpu_util.set_uniform(shader, "u_clip_overlap", tuple(float(v) for v in plain["overlap_color"]))
    gpu_util.set_uniform(shader, "u_clip_ghost", (float(plain["ghost_pale"]), float(plain["ghost_opacity"]), 0.0,
                                                  0.0))
    if any(e["connected"] for e in plain.get("extrusions", ())) and item.labels is not None:
        try:
            shader.uniform_from_name("u_clip_mask")
        except ValueError:
            return
        shader.uniform_sampler("u_clip_mask", mask_texture(item, plain))


# ----------------------------------------------------------------------------------------------- snapshot
def adjust_item(item, obj, va):
    """The edited label volume (structures grown on demand, addon/label_edits.py) replaces the file's labels
    when the volume has confirmed or live growth steps; planes are checked (identical planes are refused)."""
    vol = obj.data
    st = getattr(getattr(vol, "fabrica", None), NAME, None)
    if st is None:
        return
    from .. import label_edits
    if len(st.edits) or label_edits.has_work(va.key):
        steps = [(e.token, int(e.structure), int(e.voxels)) for e in st.edits]
        item.labels, item.labels_key = label_edits.working_labels(va.key, va.labels, item.array.shape, steps,
                                                                  va.key[0], name=obj.name)
        fs = vol.fabrica
        if item.labels is None:
            return
        color, hidden = {}, []
        for lab in fs.labels:  # the label list (as snapshot.label_style; also for scans that had no labels)
            if not lab.visible:
                hidden.append(int(lab.label_id))
            if lab.use_color and lab.color_weight > 0:
                color[int(lab.label_id)] = (*map(float, lab.color), float(lab.color_weight))
        item.label_style = {"color": color, "hidden": hidden}
    p = item.effects.get(NAME)
    if p is not None:
        check_planes(item, p)


# ----------------------------------------------------------------------------------------------- reference
def reference_planes(item, plain):
    """[(unit mm-space normal m, offset e)] with Pi = m . (A p + a) + e: the distances through the scan's mm
    space (the object's matrix maps mm to world), computed apart from ``index_planes``."""
    G = np.asarray(item.index_to_world, np.float64)
    Amm = np.eye(4)
    Amm[:3, :] = np.asarray(item.index_to_mm if item.index_to_mm is not None else item.index_to_world,
                            np.float64)[:3, :]
    obj = G @ np.linalg.inv(Amm)  # mm -> world
    out = []
    for pl in plain.get("planes", ()):
        M = np.asarray(pl["matrix"], np.float64)
        z_w = np.linalg.inv(M).T @ np.array([0.0, 0.0, 1.0, 0.0])  # the plane's normal as a covector (world)
        n_mm = obj.T @ z_w                                           # pulled back to mm space
        p0_mm = np.linalg.solve(obj, np.append(M[:3, 3], 1.0))[:3]   # the plane's point in mm
        m = n_mm[:3] / np.linalg.norm(n_mm[:3])
        out.append((m, -float(m @ p0_mm)))
    return out


def _ref_distances(item, plain, p):
    A = np.asarray(item.index_to_mm if item.index_to_mm is not None else item.index_to_world, np.float64)
    y = np.asarray(p, np.float64) @ A[:3, :3].T + A[:3, 3]
    return [y @ m + e for m, e in reference_planes(item, plain)]


def reference_interval(item, plain, rays, t0, t1):
    if plain.get("ghost"):
        return t0, t1
    planes = reference_planes(item, plain)
    D = reach(plain, [(p["slot"], "", None, None) for p in plain["planes"]])
    A = np.asarray(item.index_to_mm if item.index_to_mm is not None else item.index_to_world, np.float64)
    lo = np.full(t0.shape, -np.inf)
    hi = np.full(t0.shape, np.inf)
    for (m, e), Dj in zip(planes, D):
        # Pi(t) = a + b t along the ray (exactly linear: the mm map is affine)
        a = (rays.o @ A[:3, :3].T + A[:3, 3]) @ m + e
        b = (rays.dirn @ A[:3, :3].T) @ m
        lim = Dj - DELTA_MM
        big = np.abs(b) > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            tc = (lim - a) / np.where(big, b, 1.0)
        jlo = np.where(big, np.where(b > 0, tc, -np.inf), np.where(a > lim, -np.inf, np.inf))
        jhi = np.where(big, np.where(b > 0, np.inf, tc), np.where(a > lim, np.inf, -np.inf))
        lo, hi = np.maximum(lo, jlo), np.minimum(hi, jhi)
    w = lo < hi
    t0, t1 = t0.copy(), t1.copy()
    all_in = w & (lo <= t0) & (hi >= t1)
    head = w & ~all_in & (lo <= t0) & (hi > t0)
    tail = w & ~all_in & ~head & (hi >= t1) & (lo < t1)
    t1 = np.where(all_in, t0 - 1.0, t1)
    t0 = np.where(head, hi, t0)
    t1 = np.where(tail, lo, t1)
    return t0, t1


def _region(item, plain, p, label):
    """Per sample: 0 kept, 1/2/3 extruded by plane A / B / both, 4 cut away (not drawn unless ghost)."""
    dist = _ref_distances(item, plain, p)
    kept = np.zeros(len(p), bool)
    for d in dist:
        kept |= d <= 0
    n_ids = int(max(label.max() if len(label) else 0, max([e["structure"] for e in plain["extrusions"]] + [0]))) + 1
    T = label_row(item, plain, "clip", n_ids).astype(np.float64)
    row = T[np.clip(label, 0, n_ids - 1)]
    state = np.full(len(p), 4)
    ext = np.zeros(len(p), int)
    mask = None
    if any(e["connected"] for e in plain["extrusions"]) and item.labels is not None:
        from ..render.labels import nearest_label
        mask = nearest_label(connectivity_mask(item, plain), p)
    for j, d in enumerate(dist):
        e = (d <= row[:, j])
        if mask is not None:
            con = (row[:, 2].astype(int) >> j) & 1
            e &= (con == 0) | (((mask >> j) & 1) == 1)
        ext |= e.astype(int) << j
    state = np.where(ext > 0, ext, state)
    return np.where(kept, 0, state)


def reference_visible(item, plain, rays, ii, p, t, label):
    st = _region(item, plain, p, np.asarray(label, np.int64))
    ok = st < 4
    if plain.get("ghost") and item.mode == "DVR":
        ok |= st == 4
    return ok


def reference_classify(item, plain, rays, ii, p, t, label, c):
    ghost = plain.get("ghost") and item.mode == "DVR"
    d = defines(plain)
    if not (ghost or "CLIP_OVERLAP" in d) or not len(c):
        return c
    st = _region(item, plain, p, np.asarray(label, np.int64))
    c = np.array(c, np.float64, copy=True)
    if "CLIP_OVERLAP" in d:
        o = np.asarray(plain["overlap_color"], np.float64)
        sel = st == 3
        c[sel, :3] = c[sel, :3] * (1 - o[3]) + o[:3] * o[3]
    if ghost:
        sel = st == 4
        c[sel, :3] = c[sel, :3] * (1 - plain["ghost_pale"]) + plain["ghost_pale"]
        c[sel, 3] *= plain["ghost_opacity"]
    return c


# ----------------------------------------------------------------------------------------- the effect
class _Clip(Effect):
    """Clipping planes, drag-extrusion and grown structures (thesis ch. 7; docs/xsection.md)."""
    NAME = NAME
    SCOPE = SCOPE
    DEFINE = DEFINE
    MODES = MODES
    HOOKS = HOOKS
    LABEL_ROWS = LABEL_ROWS
    DEFAULTS = DEFAULTS
    Settings = globals().get("Settings")  # None outside Blender
    CLASSES = tuple(globals().get("CLASSES", ()))
    enabled = staticmethod(enabled)
    plain = staticmethod(plain)
    draw = staticmethod(draw)
    needs = staticmethod(needs)
    hooks = staticmethod(hooks)
    label_row = staticmethod(label_row)
    refine_occupancy = staticmethod(refine_occupancy)
    bind = staticmethod(bind)
    adjust_item = staticmethod(adjust_item)
    reference_interval = staticmethod(reference_interval)
    reference_visible = staticmethod(reference_visible)
    reference_classify = staticmethod(reference_classify)

    def defines(self, plain, settings=None):
        return defines(plain)

    def resources(self, kind, defines):
        return list(variant_resources(kind, defines))


EFFECT = _Clip()
