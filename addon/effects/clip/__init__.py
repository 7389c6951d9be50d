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
on the host by region growing (grow.py) and uploaded as an R8 bit mask (bit i-1 = plane i).

Interval hook. Rays are shortened to where something can be drawn: with D_i = max_S dist[S, i], the set where
nothing can be drawn is the wedge W = {Pi_1 > D_1 - delta} (and {Pi_2 > D_2 - delta}), convex, so it meets a ray
in one interval; [t0, t1] loses it when it touches an end (a ray that crosses W and comes back keeps its
samples there and the visibility hook rejects them). delta = 1e-3 mm puts the first sample of a cut ray on the
plane's kept side (a crisp section face) whatever the float rounding. With the pale clipped region on, rays are
not shortened (the cut-away part is drawn).

Pale clipped region (``ghost``, DVR): samples in E that no extrusion draws are drawn with their TF colour mixed
towards white by ``ghost_pale`` and their opacity times ``ghost_opacity`` (classify hook).

GPU: gpu_shaders/effects/clip/clip.glsl (hooks interval, visible, classify). Reference: ``reference_interval``,
``reference_visible``, ``reference_classify`` (numpy, float64; the plane distances through the scan's mm space,
not the index-space coefficients the GPU gets).

The room (docs/xsection.md):
  __init__.py      this door: the settings (PARAMS -> Settings, plain, DEFAULTS), the panel section, the effect
                   ``Clip`` and ``EFFECT``
  planes.py        plane geometry: world_plane, index_planes, check_planes, plane_cut, reach, half_diagonal_mm
  connectivity.py  Prop. 3: a connected extrusion's component, the bit mask of all of them
  gpu.py           the ray-march variant (defines, hooks, resources, the label row CLIP), empty-space skipping,
                   the draw's uniforms and samplers
  reference.py     the numpy hooks (its own plane distances), ``region`` (a sample's kept / extruded / cut class)
  grow.py          region growing (RegionGrower, the TF's density range, the free ids)
  edits.py         the edited label volumes: grown steps, undo / redo, files beside the .vdb, the GPU patch
  pick.py          picking a structure on the cut (the selection buffer on the GPU, else a one-ray walk)
  extrude.py       extrusions, growth sessions and the scripting call ``extrude``
  drag.py          the drag: mouse -> Extrusion Distance, the Extrude Structure tool's session (operators/xsection.py
                   holds only the Blender classes)
  outlines.py      the viewport outlines (box, planes)

"""

from __future__ import annotations

from ...render.effect import Effect
from ...render.modes import ALL_MODES
from ...render.panel import toggled
from ...render.params import Bool, Collection, Color, Float, Int, Params, Pointer, Str, FloatVector, bpy
from . import gpu, reference
from .connectivity import connectivity_mask  # noqa: F401 (public: tests, tools)
from .planes import (DELTA_MM, MAX_PLANES, check_planes, half_diagonal_mm, index_planes, plane_cut,  # noqa: F401
                     reach)
from .reference import region  # noqa: F401 (public: api.cut_regions)

NAME = "clip"


def _tag(self, context):
    self.id_data.update_tag()


def _is_plane_object(self, obj):
    return obj.type == "EMPTY"


_OBJECT = bpy.types.Object if bpy is not None else None


#: The Extrusion Distance of one structure from one plane (thesis 7.2.1, table ED).
EXTRUSION = Params(
    structure=Int("Structure", 1, min=1, max=65535, description="Label id of the extruded structure"),
    plane=Int("Plane", 1, min=1, max=MAX_PLANES, description="The clipping plane the structure is pulled out of"),
    distance=Float("Distance (mm)", 0.0, min=0.0, soft_max=300.0, precision=2,
                   description="How far (mm, perpendicular to the plane) the structure is drawn on the cut-away "
                               "side; independent of where the plane is"),
    connected=Bool("Connected", False,
                   description="Only the part of the structure face-connected to the picked voxel inside the "
                               "extruded band (Prop. 3): for label ids that cover several separate parts"),
    seed=FloatVector("Seed", (0.0, 0.0, 0.0), description="Index-space position of the picked voxel (x, y, z)"),
)
#: One confirmed region-growing step of the label volume (its voxels are in a file beside the .vdb).
LABEL_EDIT = Params(
    token=Str("Token", ""),
    structure=Int("Structure", 0, min=0, max=65535),
    voxels=Int("Voxels", 0, min=0),
)
FabricaExtrusion = EXTRUSION.property_group("FabricaExtrusion", __name__)
FabricaLabelEdit = LABEL_EDIT.property_group("FabricaLabelEdit", __name__)
if bpy is not None:  # their RNA descriptions, as before
    FabricaExtrusion.__doc__ = "The Extrusion Distance of one structure from one plane (thesis 7.2.1, table ED)."
    FabricaLabelEdit.__doc__ = ("One confirmed region-growing step of the label volume (its voxels are in a file "
                                "beside the .vdb).")

PARAMS = Params(
    enabled=Bool("Cross-Sections", True,
                 description="Cut the volume with the clipping planes below and pull structures out of the cut "
                             "(thesis ch. 7); nothing is compiled without a plane"),
    plane_1=Pointer(_OBJECT, label="Plane 1", poll=_is_plane_object, update=_tag,
                    description="Clipping plane: an Empty whose local +Z points into the part that is cut away"),
    plane_2=Pointer(_OBJECT, label="Plane 2", poll=_is_plane_object, update=_tag,
                    description="Second clipping plane: the cut-away part is where both planes cut (the "
                                "intersection of their positive sides)"),
    extrusions=Collection(FabricaExtrusion),
    extrusions_index=Int("", 0, plain=None, description="The selected extrusion (its plane is highlighted)"),
    edits=Collection(FabricaLabelEdit),
    ghost=Bool("Show Cut-Away Part", False, description="Draw the cut-away part pale and transparent (DVR)"),
    ghost_opacity=Float("Cut-Away Opacity", 0.12, min=0.0, max=1.0, subtype="FACTOR",
                        description="Opacity of the cut-away part relative to its transfer function"),
    ghost_pale=Float("Paleness", 0.6, min=0.0, max=1.0, subtype="FACTOR",
                     description="How far the cut-away part's colour is mixed towards white"),
    overlap=Bool("Overlap Colour", True, description="Colour the samples that both planes' extrusions draw (DVR)"),
    overlap_color=Color("Overlap", (0.15, 0.8, 0.25), plain=None, min=0.0, max=1.0,
                        description="Colour of the two extrusions' overlap"),
    overlap_weight=Float("Overlap Weight", 0.6, plain=None, min=0.0, max=1.0, subtype="FACTOR"),
    connected=Bool("Connected Extrusion", False, plain=None,
                   description="New extrusions of segmented structures keep only the part face-connected to the "
                               "picked voxel (Prop. 3)"),
    grow_budget=Int("Growth Budget", 4_000_000, plain=None, min=1000, soft_max=50_000_000,
                    description="Most voxels one drag may add by region growing (raw volumes); a growth that "
                                "would exceed it stops with a message"),
    show_feedback=Bool("Viewport Outlines", True, plain=None,
                       description="Draw the bounding box and the plane outlines in the viewport"),
)
Settings = PARAMS.property_group("Settings", __name__)  # None outside Blender


def slots(settings):
    """[(slot, plane object)] of the planes set on clip settings, in slot order."""
    return [(slot, getattr(settings, f"plane_{slot}")) for slot in range(1, MAX_PLANES + 1)
            if getattr(settings, f"plane_{slot}", None) is not None]


def plain(settings) -> dict:
    planes = [{"slot": slot, "name": ob.name, "matrix": [list(map(float, r)) for r in ob.matrix_world]}
              for slot, ob in slots(settings)]
    active = {p["slot"] for p in planes}
    ex = [{"structure": int(e.structure), "plane": int(e.plane), "distance": float(e.distance),
           "connected": bool(e.connected), "seed": tuple(float(v) for v in e.seed)}
          for e in settings.extrusions if e.distance > 0 and e.plane in active]
    return PARAMS.plain(settings, planes=planes, extrusions=ex,
                        overlap_color=(*map(float, settings.overlap_color), float(settings.overlap_weight)))


DEFAULTS = PARAMS.defaults(planes=[], extrusions=[],
                           overlap_color=(*PARAMS.params["overlap_color"].default,
                                          PARAMS.params["overlap_weight"].default))


def enabled(settings) -> bool:
    return bool(settings.enabled) and bool(slots(settings))


# ----------------------------------------------------------------------------------------- the effect
class Clip(Effect):
    """Clipping planes, drag-extrusion and grown structures (thesis ch. 7; docs/xsection.md)."""
    NAME = NAME
    SCOPE = "volume"
    DEFINE = gpu.DEFINE
    MODES = ALL_MODES
    HOOKS = gpu.HOOKS
    LABEL_ROWS = ("clip",)  # row CLIP: (dist plane A, dist plane B, connectivity bits, 0) per label id
    DEFAULTS = DEFAULTS
    Settings = Settings
    CLASSES = (FabricaExtrusion, FabricaLabelEdit) if bpy is not None else ()

    def enabled(self, settings):
        return enabled(settings)

    def plain(self, settings):
        return plain(settings)

    def draw(self, layout, settings):
        box = layout.box()
        box.prop(settings, "enabled")
        if not settings.enabled:
            return
        col = box.column(align=True)
        col.prop(settings, "plane_1")
        col.prop(settings, "plane_2")
        box.operator("fabrica.add_clipping_plane", icon="ADD")
        if not slots(settings):
            box.label(text="Add a clipping plane to cut the volume")
            return
        box.label(text="Extrude: the Extrude Structure tool (3D viewport toolbar), drag on the cut", icon="INFO")
        if len(settings.extrusions):
            box.template_list("UI_UL_list", "fabrica_extrusions", settings, "extrusions", settings,
                              "extrusions_index", rows=3)
            if 0 <= settings.extrusions_index < len(settings.extrusions):
                col = box.column(align=True)
                for name in EXTRUSION.params:
                    if name != "seed":
                        col.prop(settings.extrusions[settings.extrusions_index], name)
        col = box.column(align=True)
        col.prop(settings, "connected")
        col.prop(settings, "grow_budget")
        col = box.column(align=True)
        col.prop(settings, "overlap")
        sub = col.row(align=True)
        sub.active = settings.overlap
        sub.prop(settings, "overlap_color", text="")
        sub.prop(settings, "overlap_weight", text="")
        toggled(box, settings, "ghost", "ghost_opacity", "ghost_pale")
        box.prop(settings, "show_feedback")
        if len(settings.edits):
            n = sum(int(e.voxels) for e in settings.edits)
            box.label(text=f"{len(settings.edits)} growth steps, {n} voxels labelled on demand")

    def defines(self, plain, settings=None):
        return gpu.defines(plain)

    def hooks(self, defines):
        return gpu.hooks(defines)

    def resources(self, kind, defines):
        return list(gpu.variant_resources(kind, defines))

    def needs(self, plain):
        return gpu.needs(plain)

    def label_row(self, item, plain, name, n_ids):
        return gpu.label_row(item, plain, name, n_ids)

    def refine_occupancy(self, item, plain, occ, brick):
        return gpu.refine_occupancy(item, plain, occ, brick)

    def bind(self, shader, item, plain, view):
        gpu.bind(shader, item, plain, view)

    def forget(self, mentions):
        edits.forget(mentions)

    def adjust_item(self, item, obj, va):
        """The edited label volume (structures grown on demand, edits.py) replaces the file's labels when the
        volume has confirmed or live growth steps; planes are checked (identical planes are refused)."""
        st = getattr(getattr(obj.data, "fabrica", None), NAME, None)
        if st is None:
            return
        from . import edits
        if len(st.edits) or edits.has_work(va.key):
            steps = [(e.token, int(e.structure), int(e.voxels)) for e in st.edits]
            item.labels, item.labels_key = edits.working_labels(va.key, va.labels, item.array.shape, steps,
                                                                va.key[0], name=obj.name)
            if item.labels is None:
                return
            color, hidden = {}, []
            for lab in obj.data.fabrica.labels:  # the label list (as snapshot.label_style; also for unlabelled scans)
                if not lab.visible:
                    hidden.append(int(lab.label_id))
                if lab.use_color and lab.color_weight > 0:
                    color[int(lab.label_id)] = (*map(float, lab.color), float(lab.color_weight))
            item.label_style = {"color": color, "hidden": hidden}
        p = item.effects.get(NAME)
        if p is not None:
            check_planes(item, p)

    def reference_interval(self, item, plain, rays, t0, t1):
        return reference.reference_interval(item, plain, rays, t0, t1)

    def reference_visible(self, item, plain, rays, ii, p, t, label):
        return reference.reference_visible(item, plain, rays, ii, p, t, label)

    def reference_classify(self, item, plain, rays, ii, p, t, label, c):
        return reference.reference_classify(item, plain, rays, ii, p, t, label, c)


EFFECT = Clip()
