"""Adaptive cross-sections, the editing side (thesis 7.1.1, 7.2.1-7.2.3): picking a structure on the cut, which
plane a pick belongs to, mouse drag -> Extrusion Distance, on-demand region growing sessions and the scripting
API ``extrude``. The ray-march side is effects/clip.py; docs/xsection.md has the conventions.

Picking (``pick``): the selection buffer (render/gpu_raycast: first visible non-transparent sample per pixel,
its index-space position and label) of the one clicked pixel, rendered as a 1 x 1 view whose projection is the
pixel's own frustum (so it costs one ray): on the GPU where one is available, else (background mode: the gpu
module may not draw outside a render) with the numpy reference of the same pixel. The cut-away part is never
drawn for a pick (the pale region would hide the cut), jitter is off and at least 4 samples per voxel are taken.
Result: the structure (label of the nearest voxel; 0 = not segmented there), the voxel, the position, the camera
depth and the candidate planes (``pick_planes``).

Drag (``drag_axis``, ``drag_distance``): moving the picked point 1 mm along the plane's normal (in the scan's mm)
moves it ``s`` pixels along the unit screen direction ``u``; the distance follows the mouse's movement along
``u``: d = d0 + (m - m0) . u / s, so the extruded face stays under the mouse. A normal within 10 degrees of the
line of sight (the plane parallel to the view) gives no usable direction: refused with a message.

Growth (``Growth``): for a pick with no label (raw or partly segmented volumes) a new structure id (the smallest
free one) grows from the picked voxel, face-connected, over voxels whose density lies in the seed material's
range under the TF (``region_grow.tf_density_range`` of the LUT alpha and window at the seed's raw value),
label 0, connected through voxel centres with 0 < Pi <= d (the kept side never connects; nor does anything past
the drag), plus their rim: the voxels face-adjacent to that path with centres in -h < Pi <= 0 or d < Pi <= d + h
(h = half the voxel diagonal: the cells the extruded band touches; they connect nothing), slab by slab (2 voxel diagonals) only as far as the drag reaches, keeping the active
front; every call's new voxels go into the label volume's working copy (label_edits) and reach the GPU as a
patch. A structure grown earlier continues from the new pick (its voxels are passable again). A drag that would
add more than the volume's growth budget stops growing with a message (what was grown stays).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import label_edits, region_grow
from .effects import clip
from .errors import FabricaError

PARALLEL_DEG = 10.0   # a plane normal closer than this to the line of sight cannot be dragged along
PICK_MIN_SPV = 4.0


# ----------------------------------------------------------------------------------------------- the volume
def volume_object(volume):
    """The Volume object ``volume`` (an object or its name) with Fabrica settings; FabricaError otherwise."""
    import bpy
    obj = bpy.data.objects.get(volume) if isinstance(volume, str) else volume
    if obj is None or getattr(obj, "type", None) != "VOLUME" or getattr(obj.data, "fabrica", None) is None:
        raise FabricaError(f"'{volume if isinstance(volume, str) else getattr(volume, 'name', volume)}' is not a "
                           "Fabrica volume object")
    return obj


def item_and_plain(obj, depsgraph=None):
    """The VolumeItem the renderer would build for ``obj`` and the clip plain settings (planes checked)."""
    import bpy
    from .render import snapshot
    dg = depsgraph or bpy.context.evaluated_depsgraph_get()
    items = [it for it in snapshot.volume_items(dg) if it.name == obj.name]
    if not items:
        raise FabricaError(f"'{obj.name}' is not drawn by Fabrica (hidden, disabled or scaled to nothing)")
    item = items[0]
    st = obj.data.fabrica.clip
    p = clip.plain(st)
    if not p["planes"]:
        raise FabricaError(f"'{obj.name}' has no clipping plane: add one (Add Clipping Plane) first")
    clip.check_planes(item, p)
    return item, p


def plane_slot(st, plane):
    """Slot 1 / 2 of ``plane`` (a slot number or the plane object) on clip settings ``st``."""
    if isinstance(plane, (int, np.integer)):
        slot = int(plane)
        if slot not in (1, 2) or getattr(st, f"plane_{slot}") is None:
            raise FabricaError(f"there is no clipping plane {slot} on this volume")
        return slot
    for slot in (1, 2):
        if getattr(st, f"plane_{slot}") is plane or getattr(getattr(st, f"plane_{slot}"), "name", None) == \
                getattr(plane, "name", plane):
            return slot
    raise FabricaError(f"'{getattr(plane, 'name', plane)}' is not a clipping plane of this volume")


def plane_geometry(item, plain, slot):
    for s, name, N, C in clip.index_planes(item, plain):
        if s == slot:
            return name, N, C
    raise FabricaError(f"there is no clipping plane {slot} on '{item.name}'")


def check_cuts(item, plain, slot):
    name, N, C = plane_geometry(item, plain, slot)
    where = clip.plane_cut(item, N, C)
    if where == "kept":
        raise FabricaError(f"clipping plane '{name}' lies outside the volume '{item.name}': the whole volume is on "
                           "its kept side, so there is no cross-section to extrude from. Move the plane into the "
                           "volume")
    if where == "removed":
        raise FabricaError(f"clipping plane '{name}' lies outside the volume '{item.name}': the whole volume is on "
                           "its cut-away side (nothing is kept). Move the plane into the volume")
    return name, N, C


# ----------------------------------------------------------------------------------------------- picking
@dataclass
class Pick:
    volume: str
    structure: int               # label of the nearest voxel (0: not segmented there)
    voxel: tuple                 # (i, j, k)
    position: np.ndarray         # index space (x, y, z)
    depth: float                 # camera depth
    planes: tuple                # candidate plane slots, the default first
    distances: dict = field(default_factory=dict)  # slot -> Pi (mm) at the sample
    on_section: bool = True      # on a cut face or an extruded part (not the volume's uncut outside)


def pixel_view(view, x, y):
    """A 1 x 1 view of pixel (x, y) of ``view`` (x, y: pixel indices, row 0 = bottom): its projection maps the
    pixel's frustum to the whole clip square, so the pixel centre is NDC (0, 0)."""
    from .render.desc import View
    W, H = view.width, view.height
    nx, ny = (x + 0.5) / W * 2 - 1, (y + 0.5) / H * 2 - 1
    S = np.array([[W, 0, 0, -nx * W], [0, H, 0, -ny * H], [0, 0, 1, 0], [0, 0, 0, 1]], np.float64)
    return View(view.name, np.asarray(view.view_matrix, np.float64), S @ np.asarray(view.proj_matrix, np.float64),
                1, 1)


def pick_settings(settings):
    import copy
    s = copy.copy(settings)
    s.selection, s.jitter = True, False
    s.samples_per_voxel = max(float(settings.samples_per_voxel), PICK_MIN_SPV)
    return s


def pick_item(item):
    """The item as a pick sees it: the cut-away part not drawn."""
    import copy
    it = copy.copy(item)
    it.effects = dict(item.effects)
    if clip.NAME in it.effects:
        it.effects[clip.NAME] = dict(it.effects[clip.NAME], ghost=False)
    return it


def selection_buffers(item, view, settings, use_gpu):
    """(sel_pos (H, W, 4), sel_label (H, W)) of one volume: on the GPU (inside a GPU context) or the reference."""
    st = pick_settings(settings)
    it = pick_item(item)
    if use_gpu:
        from .render import gpu_raycast, gpu_util
        layer = gpu_raycast.march(it, view, st)
        return gpu_util.read(layer.outputs["out_sel_pos"]), gpu_util.read(layer.outputs["out_sel_label"])
    from .render import reference
    ex = {}
    reference.render_item(it, view, st, extras=ex)
    return ex["out_sel_pos"], ex["out_sel_label"]


def pick_planes(item, plain, p, structure):
    """Candidate planes (slots, the default first), the distances (slot -> mm) and whether p is on a section:
    - p in the cut-away region (every Pi > 0): an extruded sample; the planes whose extrusion of the structure
      reaches it (both: the overlap, Space toggles);
    - p on a cut face: the planes within tol = half a voxel diagonal of p on whose face p lies (the other plane's
      distance >= -tol), nearest first;
    - else (the volume's uncut outside): every plane, the least deep first, and on_section False."""
    planes = clip.index_planes(item, plain)
    # a pick's sample lies within one step of the surface it hit; picks take >= 4 samples per voxel, so a
    # sample of a cut face is within half a voxel diagonal of its plane
    tol = clip.half_diagonal_mm(item)
    d = {s: float(N @ p + C) for s, _n, N, C in planes}
    dist = {e["plane"]: e["distance"] for e in plain.get("extrusions", ()) if e["structure"] == structure}
    if all(v > 0 for v in d.values()):
        cand = [s for s in d if d[s] <= dist.get(s, 0.0) + tol]
        if cand:
            return tuple(sorted(cand, key=lambda s: d[s])), d, True
    else:
        cand = [s for s in d if abs(d[s]) <= tol and all(d[o] >= -tol for o in d if o != s)]
        if cand:
            return tuple(sorted(cand, key=lambda s: abs(d[s]))), d, True
    return tuple(sorted(d, key=lambda s: -d[s])), d, False


def pick_from_buffers(item, plain, sel_pos, sel_label, x, y):
    """The Pick at pixel (x, y) of selection buffers (FabricaError on background)."""
    lab = float(np.asarray(sel_label)[y, x])
    if lab < 0:
        raise FabricaError(f"nothing of '{item.name}' is under the mouse (background): click on the cut "
                           "face or on a structure")
    pos = np.asarray(sel_pos, np.float64)[y, x]
    p = pos[:3]
    s = int(round(lab))
    cand, d, on = pick_planes(item, plain, p, s)
    nz, ny, nx = item.array.shape
    v = np.clip(np.floor(p + 0.5).astype(np.int64), 0, [nx - 1, ny - 1, nz - 1])
    return Pick(item.name, s, tuple(int(c) for c in v), p, float(pos[3]), cand, d, on)


def pick(obj, view, x, y, settings=None, use_gpu=None, depsgraph=None):
    """Pick the structure under pixel (x, y) of ``view`` on volume ``obj`` (module doc). ``use_gpu`` None: the
    GPU unless Blender runs in background mode (then the numpy reference of the same pixel)."""
    import bpy
    from .render import snapshot
    item, plain = item_and_plain(obj, depsgraph)
    if settings is None:
        settings = snapshot.render_settings(bpy.context.scene, viewport=True)
    if not (0 <= x < view.width and 0 <= y < view.height):
        raise FabricaError(f"the pick ({x}, {y}) lies outside the view ({view.width} x {view.height})")
    v1 = pixel_view(view, x, y)
    if use_gpu is None:
        use_gpu = not bpy.app.background
    buf = None
    if use_gpu:
        try:
            buf = selection_buffers(item, v1, settings, True)
        except Exception:  # noqa: BLE001 - no GPU here (or it failed): the reference gives the same pixel
            buf = None
    if buf is None:
        buf = selection_buffers(item, v1, settings, False)
    return pick_from_buffers(item, plain, buf[0], buf[1], 0, 0)


# ----------------------------------------------------------------------------------------------- drag
def _project(view_matrix, window_matrix, width, height, w):
    h = np.asarray(window_matrix, np.float64) @ (np.asarray(view_matrix, np.float64) @ np.append(w, 1.0))
    if h[3] <= 0:
        raise FabricaError("the picked point is behind the view")
    return np.array([(h[0] / h[3] + 1) * 0.5 * width, (h[1] / h[3] + 1) * 0.5 * height])


def normal_step_world(item, N):
    """World displacement that raises Pi by 1 mm along the plane's normal in the scan's mm space."""
    A = clip._mm3(item)
    m = np.linalg.solve(A.T, N)             # A^-T N: unit length by construction (Pi is in mm)
    dx = np.linalg.solve(A, m / np.linalg.norm(m))
    return np.asarray(item.index_to_world, np.float64)[:3, :3] @ dx


def drag_axis(item, N, p_index, view_matrix, window_matrix, width, height, name="the plane"):
    """(unit screen direction u (2,), pixels per mm s) of the plane's normal at index point p (module doc).
    FabricaError when the normal is within PARALLEL_DEG of the line of sight."""
    G = np.asarray(item.index_to_world, np.float64)
    w = G[:3, :3] @ p_index + G[:3, 3]
    dw = normal_step_world(item, N)
    V = np.asarray(view_matrix, np.float64)
    cam = np.linalg.inv(V)
    P = np.asarray(window_matrix, np.float64)
    ortho = abs(P[3, 3] - 1.0) < 1e-9
    sight = -cam[:3, 2] if ortho else (w - cam[:3, 3])
    sight = sight / np.linalg.norm(sight)
    cosang = abs(float(dw @ sight)) / float(np.linalg.norm(dw))
    if cosang > math.cos(math.radians(PARALLEL_DEG)):
        raise FabricaError(f"clipping plane '{name}' is parallel to the view: its normal points along the line of "
                           f"sight (within {PARALLEL_DEG:g} degrees), so a drag cannot be measured along it. Orbit "
                           "the view (or turn the plane) to see the cut at an angle")
    h = 1e-3
    a = _project(V, P, width, height, w)
    b = _project(V, P, width, height, w + h * dw)
    ds = (b - a) / h
    s = float(np.linalg.norm(ds))
    if not (np.isfinite(s) and s > 1e-9):
        raise FabricaError(f"clipping plane '{name}': the drag direction cannot be measured in this view")
    return ds / s, s


def drag_distance(d0, press, mouse, axis, pixels_per_mm):
    """d0 + (mouse - press) . u / s, clamped at 0 (mm)."""
    m = np.asarray(mouse, np.float64) - np.asarray(press, np.float64)
    return max(0.0, float(d0) + float(m @ np.asarray(axis, np.float64)) / float(pixels_per_mm))


# ----------------------------------------------------------------------------------------------- extrusions
def extrusion_entry(st, structure, slot, create=True):
    for e in st.extrusions:
        if e.structure == structure and e.plane == slot:
            return e
    if not create:
        return None
    e = st.extrusions.add()
    e.structure, e.plane = int(structure), int(slot)
    return e


def structure_name(fs, structure):
    for lab in fs.labels:
        if lab.label_id == structure:
            return lab.name or f"Label {structure}"
    return f"Label {structure}"


def is_grown(st, structure):
    return any(e.structure == structure for e in st.edits)


def snapshot_state(obj):
    """Everything an extrusion may change on the volume datablock (for Esc and failed calls)."""
    st = obj.data.fabrica.clip
    fs = obj.data.fabrica
    return {"ex": [(e.name, e.structure, e.plane, e.distance, e.connected, tuple(e.seed)) for e in st.extrusions],
            "edits": [(e.token, e.structure, e.voxels) for e in st.edits],
            "labels": [(lab.label_id, lab.name) for lab in fs.labels], "index": st.extrusions_index}


def restore_state(obj, s):
    st = obj.data.fabrica.clip
    fs = obj.data.fabrica
    st.extrusions.clear()
    for name, sid, pl, d, con, seed in s["ex"]:
        e = st.extrusions.add()
        e.name, e.structure, e.plane, e.distance, e.connected, e.seed = name, sid, pl, d, con, seed
    st.extrusions_index = s["index"]
    # growth only appends (edits, label entries): drop what came after (indexing a collection is linear in RNA,
    # so never scan a 65535-entry label list by index)
    while len(st.edits) > len(s["edits"]):
        st.edits.remove(len(st.edits) - 1)
    while len(fs.labels) > len(s["labels"]):
        fs.labels.remove(len(fs.labels) - 1)
    obj.data.update_tag()


# ----------------------------------------------------------------------------------------------- growth
class Growth:
    """On-demand region growing of one structure from one seed on one plane (module doc). ``grow(d)`` extends it
    to distance d (mm); ``confirm()`` keeps it (sidecar file, datablock entry), ``cancel()`` removes it."""

    def __init__(self, obj, item, plain, slot, seed_xyz, structure=0, budget=None):
        st = obj.data.fabrica.clip
        self.obj, self.item, self.slot = obj, item, slot
        self.key = tuple(item.key)
        self.vdb = item.key[0]
        name, N, C = check_cuts(item, plain, slot)
        self.plane_name = name
        self.budget = int(st.grow_budget if budget is None else budget)
        # item_and_plain synced the working copy with the datablock: item.labels is it, or the base labels when
        # no step is applied (then the working copy, made from them, holds the same ids)
        w = label_edits.work_for(self.key, item.labels, item.array.shape, obj.name)
        self.work = w
        nz, ny, nx = item.array.shape
        si = np.rint(np.asarray(seed_xyz, np.float64)).astype(np.int64)
        if np.any(si < 0) or np.any(si >= (nx, ny, nz)):
            raise FabricaError(f"the seed {tuple(seed_xyz)} lies outside the volume '{obj.name}'")
        self.seed = tuple(float(v) for v in si)
        seed_value = float(item.array[si[2], si[1], si[0]])
        from .render import derived
        vmin, vmax = derived.value_range(item)
        if not item.opacity_scale > 0:
            raise FabricaError(region_grow._AIR.format(s=seed_value))
        self.range = region_grow.tf_density_range(np.asarray(item.lut, np.float64)[:, 3], item.window, vmin, vmax,
                                                  seed_value)
        self.new = structure == 0
        if self.new:
            try:
                structure = region_grow.first_free_id(w.labels)
            except FabricaError:
                raise FabricaError(f"'{obj.name}': no free structure id left: the label texture holds ids "
                                   f"1..{np.iinfo(np.uint16).max} and every one is used, so a new structure "
                                   "cannot be grown") from None
        self.structure = int(structure)
        self.h = clip.half_diagonal_mm(item)
        p0 = -C * N / float(N @ N)  # the grower's editing side: Pi > 0
        if self.new:
            self.target = w.labels            # grows straight into the working copy
            self.existing = 0
        else:
            self.target = w.labels.copy()     # the structure's voxels passable again
            was = self.target == self.structure
            self.existing = int(np.count_nonzero(was))
            self.target[was] = 0
        self.grower = region_grow.RegionGrower(item.array, self.target, self.seed, self.range, p0, N, self.structure,
                                               index_to_mm=clip._mm3(item), budget=self.budget + self.existing,
                                               rim_mm=self.h)
        self.token = label_edits.new_token()
        self.added = 0
        self.distance = 0.0
        self.stopped = None  # the message once over budget
        label_edits.begin_step(self.key, self.token, self.structure)
        label_edits._live.add(self.token)
        e = st.edits.add()
        e.token, e.structure, e.voxels = self.token, self.structure, 0
        obj.data.update_tag()
        self.slabs = 0
        self.seconds = 0.0

    def grow(self, d):
        """Grow to extrusion distance d (mm). Returns the voxels this call added; over the budget: stops (nothing of
        this call kept), remembers the message and raises FabricaError."""
        import time
        if self.stopped is not None:
            raise FabricaError(self.stopped)
        t0 = time.perf_counter()
        self.grower.budget = self.budget - self.added + (0 if self.new else self.existing)
        try:
            r = self.grower.grow_to(float(d))
        except FabricaError as e:
            self.stopped = f"'{self.obj.name}': {e}"
            raise FabricaError(self.stopped) from None
        idx = r.indices
        if not self.new and idx.size:
            idx = idx[self.work.labels.reshape(-1)[idx] == 0]
        label_edits.add_voxels(self.key, self.token, idx, written=self.new)
        self.added += int(idx.size)
        self.distance = max(self.distance, float(d))
        self.slabs += r.slabs
        self.seconds += time.perf_counter() - t0
        if idx.size:
            self.obj.data.update_tag()
        return int(idx.size)

    def confirm(self):
        """Keep the step (its file beside the .vdb, the datablock entry); a step that grew nothing is dropped, no
        file written. Returns the voxel count."""
        if self.added == 0:
            self.cancel()
            return 0
        st = self.obj.data.fabrica.clip
        label_edits._live.discard(self.token)
        n = label_edits.save_step(self.token, self.vdb)
        for e in st.edits:
            if e.token == self.token:
                e.voxels = n
        if self.new and n:
            fs = self.obj.data.fabrica
            if not any(lab.label_id == self.structure for lab in fs.labels):
                lab = fs.labels.add()
                lab.label_id, lab.name = self.structure, f"Grown {self.structure}"
        self.obj.data.update_tag()
        return n

    def _drop_entry(self):
        st = self.obj.data.fabrica.clip
        for i in range(len(st.edits) - 1, -1, -1):
            if st.edits[i].token == self.token:
                st.edits.remove(i)

    def cancel(self):
        label_edits._live.discard(self.token)
        label_edits.discard_step(self.key, self.token)
        self._drop_entry()
        self.obj.data.update_tag()


# ----------------------------------------------------------------------------------------------- scripting API
def set_extrusion(obj, structure, slot, distance, seed=None, connected=None):
    st = obj.data.fabrica.clip
    e = extrusion_entry(st, structure, slot, create=False)
    fresh = e is None
    if fresh:
        e = extrusion_entry(st, structure, slot)
    e.distance = float(distance)
    if seed is not None:
        e.seed = tuple(float(v) for v in seed)
    if connected is not None:
        e.connected = bool(connected)
    elif fresh:  # a new extrusion takes the volume's default (grown structures are connected by construction)
        e.connected = bool(st.connected) and not is_grown(st, structure)
    e.name = f"{structure_name(obj.data.fabrica, structure)} from Plane {slot}"
    st.extrusions_index = list(st.extrusions).index(e)
    obj.data.update_tag()
    return e


def extrude(volume, structure, plane, distance, seed=None, connected=None, depsgraph=None):
    """Pull ``structure`` (a label id) out of the cut of ``plane`` (1, 2 or the plane object) by ``distance`` mm,
    like a drag of the Extrude Structure tool without a mouse (scripts, batch). ``structure`` 0 with ``seed``
    (an index-space point (x, y, z) on the section) grows a new structure on demand (raw and partly segmented
    scans). A structure grown earlier continues growing from ``seed`` (or its stored seed). Returns the
    structure id. FabricaError (nothing changed) for a bad volume, plane, distance, structure or seed, a seed in
    air, a growth over the budget, or no free id."""
    obj = volume_object(volume)
    st = obj.data.fabrica.clip
    slot = plane_slot(st, plane)
    d = float(distance)
    if not (math.isfinite(d) and d >= 0):
        raise FabricaError(f"the extrusion distance must be a finite length >= 0 mm, got {distance}")
    item, plain = item_and_plain(obj, depsgraph)
    check_cuts(item, plain, slot)
    S = int(structure or 0)
    before = snapshot_state(obj)
    try:
        if S == 0:
            if d == 0:
                raise FabricaError(f"'{obj.name}': growing a new structure by 0 mm grows nothing: give the distance "
                                   "(> 0 mm) to pull it out of the cut")
            if seed is None:
                raise FabricaError("growing a new structure needs a seed: the index-space point (x, y, z) of a "
                                   "voxel on the cross-section")
            g = Growth(obj, item, plain, slot, seed)
            try:
                g.grow(d)
            except FabricaError:
                g.cancel()
                raise
            if g.confirm() == 0:
                raise FabricaError(f"nothing grew from the seed {tuple(seed)}: the picked material does not reach "
                                   "the cut-away side of the plane")
            S = g.structure
            set_extrusion(obj, S, slot, d, g.seed)
            return S
        lab = item.labels
        if lab is None or not 0 < S <= 65535 or not np.any(lab == S):
            raise FabricaError(f"structure {S} is not in the label volume of '{obj.name}'")
        e = extrusion_entry(st, S, slot, create=False)
        use_seed = seed if seed is not None else (tuple(e.seed) if e is not None else None)
        if e is None and d == 0:
            return S  # no extrusion to set back: nothing to write
        if is_grown(st, S) and use_seed is not None and d > 0:
            g = Growth(obj, item, plain, slot, use_seed, structure=S)
            try:
                g.grow(d)
            except FabricaError:
                g.cancel()
                raise
            g.confirm()
        set_extrusion(obj, S, slot, d, use_seed, connected)
        return S
    except FabricaError:
        restore_state(obj, before)
        raise
