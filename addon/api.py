"""Fabrica's public scripting API (docs/scripting.md): one module for batch scripts (``blender -b -P script.py``),
the headless tests and the gallery tools.

    from bl_ext.user_default.fabrica import api      # the installed extension (repository "user_default")

Everything here wraps what the panels and operators use (``importer``, the TF material's ColorRamp, the volume's
and the scene's settings, the cross-sections' pick / extrude / growth, the cut's reference classification), so a script
and a click give the same scene. Failures raise ``FabricaError`` with the reason and change nothing.

Index order, stated once: every index this API takes or returns (a growth seed, a picked voxel, a position in
index space) is **(x, y, z) = (i, j, k)**, x fastest; the arrays it returns (``cut_regions``) and the arrays the
readers give are **[z, y, x]** (C order, ``array[k, j, i]``). A seed outside the volume is refused (with a note
when its reverse would lie inside: given in array order?), never transposed.

Pixels: (x, y) of the scene camera's image at the render resolution, x to the right, y **upwards** (row 0 is the
bottom row, as Blender's render result and ``bpy.types.Image.pixels`` store it).
"""
from __future__ import annotations

import math

import numpy as np

from . import importer
from . import tf as tfmod
from .effects.clip import extrude as _extrude
from .effects.clip import pick as _pick
from .effects.clip import scene as _clip_scene
from .errors import FabricaError

__all__ = ["FabricaError", "INDEX_ORDER", "import_volume", "last_warnings", "volume", "transfer_function",
           "set_transfer_function", "set_mode", "set_effect", "effect_settings", "add_clipping_plane",
           "clear_clipping_planes", "extrude",
           "grow", "check_index", "pick", "camera_view", "cut_regions", "CutRegions", "keyframe", "orbit_camera",
           "render", "last_render"]

INDEX_ORDER = "xyz"  # (i, j, k); arrays are [z, y, x]
last_warnings: list = []  # the warnings of the last import_volume (also reported to the console)


def _bpy():
    import bpy
    return bpy


def _context(context=None):
    return context if context is not None else _bpy().context


def volume(obj):
    """The Fabrica Volume object ``obj`` (an object or its name); FabricaError otherwise."""
    return _clip_scene.volume_object(obj)


# ------------------------------------------------------------------------------------------------ import
def import_volume(path, *, labels=None, labels_table=None, modality=None, preset="AUTO",
                  scale=importer.DEFAULT_SCALE, name=None, setup_scene=True, directory=None, context=None,
                  wait_for_cache=False, **reader_options):
    """Import a scan (NIfTI, NRRD/NHDR, a DICOM folder, TIFF, raw, .npy, .vdb) as the operator does: the Volume
    object with its TF material and, with ``setup_scene`` (default), the scene set to the Fabrica engine and its
    camera (made when there is none) framing the volume. ``labels``: a segmentation (a .seg.nrrd, a NIfTI / NRRD
    label map, a DICOM SEG or RTSTRUCT; on another grid it is resampled onto the scan's); ``labels_table``: the
    label map's class table (a file, or "totalsegmentator"; docs/segmentations.md).
    ``modality`` None: the file's, and for a NIfTI / NRRD that names none a guess from the value range (a
    Hounsfield range: CT, else MR; ``importer.guess_modality``); ``preset`` "AUTO" follows the modality.
    ``reader_options``: fmt, series_uid, frame, raw, spacing (importer.import_volume). Large scans
    (docs/large-scans.md): ``crop`` (voxel box ((i0, i1), (j0, j1), (k0, k1)), half-open), ``crop_mm`` (a box in
    LPS mm), ``downsample`` (an integer factor, (fx, fy, fz), or "auto": the smallest that fits when the scan does
    not) are applied while reading; an import whose estimated memory exceeds the available RAM (or
    FABRICA_MEMORY_LIMIT_MB) is refused with the numbers and a suggested factor (``importer.TooLarge``) unless
    ``check_memory=False``; ``max_texture``: the GPU's 3D texture size limit (default 2048). Returns the object; the
    reader's warnings are in ``api.last_warnings``.
    The .vdb cache is written in the background (docs/import.md): the object renders from memory at once and its
    datablock gets the file's path once the file is complete. ``wait_for_cache=True`` returns only then (the
    datablock points at the finished, loaded cache), for scripts that copy or pack the file right after the import
    (farm jobs); a write that fails raises FabricaError naming the cache and the reason and removes the import."""
    ctx = _context(context)
    obj, warnings = importer.import_volume(ctx, str(path), labels_path=str(labels) if labels else None,
                                           labels_table=str(labels_table) if labels_table else None,
                                           modality=modality, preset=preset, scale=scale, name=name,
                                           directory=directory, setup_scene=setup_scene, **reader_options)
    last_warnings[:] = list(warnings)
    if wait_for_cache:
        _finish_cache(obj)
    for w in warnings:
        print(f"Fabrica: {obj.name}: {w}")
    ctx.view_layer.update()
    return obj


def _finish_cache(obj):
    """Wait for the background write of ``obj``'s cache and point its datablock at it (cache_writer.wait lands
    it); a write that failed or was cancelled: the object, its datablock and its TF material are removed and
    FabricaError says why."""
    from . import cache_writer, readback
    vd = obj.data
    path = readback.pending_path(vd)
    if path is None:  # a reused cache or one already landed: the datablock has its file
        return
    cache_writer.wait([path])
    if readback.pending_path(vd) is None and vd.filepath:
        return
    j = cache_writer.job(path)
    reason = (j.error or j.state) if j is not None else "the write did not finish"
    name = obj.name
    bpy = _bpy()
    mat = tfmod.find_material(vd)
    bpy.data.objects.remove(obj)
    if vd.users == 0:
        readback.forget(path)
        bpy.data.volumes.remove(vd)
    if mat is not None and mat.users == 0:
        bpy.data.materials.remove(mat)
    raise FabricaError(f"the cache '{path}' of '{name}' could not be written: {reason}")


# ------------------------------------------------------------------------------------------------ transfer function
def _material(obj):
    obj = volume(obj)
    mat = tfmod.find_material(obj.data)
    if mat is None:
        raise FabricaError(f"'{obj.name}' has no Fabrica transfer function (its TF material was removed): set a "
                           "preset first (set_transfer_function(obj, preset=...))")
    return obj, mat


def _window(fs):
    return (fs.window_center - 0.5 * fs.window_width, fs.window_center + 0.5 * fs.window_width)


def transfer_function(obj):
    """The volume's TF: {"points": [(value in data units, (r, g, b, a))], "window": (lo, hi), "interpolation",
    "opacity"} (alpha: the opacity of one 'Opacity per' length of tissue, times ``opacity``)."""
    obj, mat = _material(obj)
    fs = obj.data.fabrica
    lo, hi = _window(fs)
    ramp = mat.node_tree.nodes[tfmod.RAMP_NODE].color_ramp
    pts = [(lo + e.position * (hi - lo), tuple(float(c) for c in e.color)) for e in ramp.elements]
    return {"points": pts, "window": (lo, hi), "interpolation": ramp.interpolation, "opacity": fs.opacity_scale}


def _set_positions(els, want):
    """Move the ramp's (sorted) elements to the sorted positions ``want`` in place, so each keeps its index (an
    animated stop's F-curves stay on it): Blender re-sorts the elements on every change of a position, so raise
    from the right and lower from the left, never passing a neighbour."""
    n = len(want)
    for i in range(n - 1, -1, -1):
        if want[i] > els[i].position:
            els[i].position = want[i]
    for i in range(n):
        if want[i] < els[i].position:
            els[i].position = want[i]


def set_transfer_function(obj, points=None, *, preset=None, window=None, opacity=None, interpolation=None):
    """Set the volume's TF, in this order: ``preset`` (a key of ``tfmod.PRESETS``: ramp and window reset),
    ``window`` (lo, hi) in data units (HU for CT), ``points`` [(value in data units, (r, g, b, a))] (ascending
    values; without a window the window spans the points), ``opacity`` (the alpha's factor), ``interpolation``
    ('LINEAR', 'CONSTANT', 'EASE', ...). The ramp's stops are changed in place when their number stays, so
    keyframed stops stay keyframed (``keyframe``). Returns ``transfer_function(obj)``."""
    obj = volume(obj)
    fs = obj.data.fabrica
    # everything is checked before anything changes
    if preset is not None and preset not in tfmod.PRESETS:
        raise FabricaError(f"unknown transfer-function preset '{preset}' (choose from {', '.join(tfmod.PRESETS)})")
    if preset is None:
        _material(obj)
    pts = None
    if points is not None:
        pts = [(float(v), tuple(float(c) for c in col)) for v, col in points]
        if not pts:
            raise FabricaError("a transfer function needs at least one control point (value, (r, g, b, a))")
        for v, col in pts:
            if not math.isfinite(v) or len(col) != 4 or not all(math.isfinite(c) and c >= 0 for c in col) \
                    or col[3] > 1:
                raise FabricaError(f"control point ({v}, {col}): give a finite value and an (r, g, b, a) colour "
                                   "with components >= 0 and alpha <= 1")
        vals = [v for v, _ in pts]
        if any(b < a for a, b in zip(vals, vals[1:])):
            raise FabricaError(f"the control points' values must ascend, got {vals}")
        if window is None and vals[-1] > vals[0]:
            window = (vals[0], vals[-1])
    if window is not None:
        lo, hi = (float(window[0]), float(window[1]))
        if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
            raise FabricaError(f"the window must be (lo, hi) in data units with lo < hi, got {tuple(window)}")
    if opacity is not None and not (math.isfinite(float(opacity)) and float(opacity) >= 0):
        raise FabricaError(f"the opacity factor must be finite and >= 0, got {opacity}")
    if pts is not None:
        if window is None:  # one point, or all at one value: the window stays (the preset's, if one is set)
            if preset:
                c, w = tfmod.preset_window(preset, float(obj.data.get("fabrica_value_min", 0.0)),
                                           float(obj.data.get("fabrica_value_max", 1.0)))
                lo, hi = c - 0.5 * w, c + 0.5 * w
            else:
                lo, hi = _window(fs)
        pos = [(v - lo) / (hi - lo) for v in vals]
        bad = [v for v, p in zip(vals, pos) if p < -1e-6 or p > 1 + 1e-6]
        if bad:
            raise FabricaError(f"control points {bad} lie outside the window ({lo:g}, {hi:g}): the ramp spans the "
                               "window only; widen the window or move the points")
        pos = [min(max(p, 0.0), 1.0) for p in pos]
    # then the changes, in order
    if preset is not None:
        fs.preset = preset  # the ramp and the window (update callback)
    obj, mat = _material(obj)
    if window is not None:
        fs.window_center, fs.window_width = 0.5 * (lo + hi), hi - lo
    if pts is not None:
        els = mat.node_tree.nodes[tfmod.RAMP_NODE].color_ramp.elements
        while len(els) > len(pos):
            els.remove(els[-1])
        while len(els) < len(pos):
            els.new(1.0)
        _set_positions(els, pos)
        for e, (_v, col) in zip(els, pts):
            e.color = col
    ramp = mat.node_tree.nodes[tfmod.RAMP_NODE].color_ramp
    if interpolation is not None:
        ramp.interpolation = interpolation
    if opacity is not None:
        fs.opacity_scale = float(opacity)
    obj.data.update_tag()
    mat.node_tree.update_tag()
    return transfer_function(obj)


# ------------------------------------------------------------------------------------------------ modes, effects
def _set(group, what, settings):
    names = {p.identifier for p in group.bl_rna.properties if not p.is_readonly and p.identifier != "rna_type"}
    for k, v in settings.items():
        if k not in names:
            raise FabricaError(f"{what} has no setting '{k}' (settings: {', '.join(sorted(names))})")
    for k, v in settings.items():
        try:
            setattr(group, k, v)
        except (TypeError, ValueError) as e:
            raise FabricaError(f"{what}: {k} = {v!r} is not accepted: {e}") from None
    return group


def set_mode(obj, mode, **settings):
    """The volume's render mode ('DVR', 'MIP', 'MINIP', 'LMIP', 'MIDA', 'DEMIP', 'DEMIP_SPHERE') and the mode
    settings of the volume's panel (e.g. ``mip_colormap=True``, ``lmip_threshold=0.4``, ``mida_gamma``,
    ``demip_weight``, ``shading``). Returns the volume's settings."""
    obj = volume(obj)
    fs = obj.data.fabrica
    modes = [m.identifier for m in fs.bl_rna.properties["mode"].enum_items]
    if mode not in modes:
        raise FabricaError(f"unknown mode '{mode}' (choose from {', '.join(modes)})")
    fs.mode = mode
    _set(fs, f"'{obj.name}'", settings)
    obj.data.update_tag()
    return fs


def _effect(name):
    from .render import effect as effects
    for eff in effects.user_effects():
        if eff.NAME == name:
            return eff
    names = [e.NAME for e in effects.user_effects()]
    raise FabricaError(f"unknown effect '{name}' (effects: {', '.join(names)})")


def effect_settings(name, obj=None, scene=None):
    """The settings of effect ``name``: the scene's for scene-wide effects ('vom', 'finish'), the volume's
    otherwise ('clip', 'dsat', 'unsharp'; ``obj`` required)."""
    eff = _effect(name)
    if eff.SCOPE == "scene":
        return getattr((scene or _bpy().context.scene).fabrica, name)
    if obj is None:
        raise FabricaError(f"the effect '{name}' belongs to a volume: give the volume object")
    return getattr(volume(obj).data.fabrica, name)


def set_effect(name, obj=None, *, enabled=True, scene=None, **settings):
    """Turn effect ``name`` on (``enabled``) and set its settings by their panel names (the properties of its
    settings group, e.g. ``set_effect("unsharp", brain, radius=2)``; an unknown name is refused with the list).
    Returns the settings group."""
    st = effect_settings(name, obj, scene)
    _set(st, f"the effect '{name}'", dict(settings, enabled=bool(enabled)))
    st.id_data.update_tag()
    return st


# ------------------------------------------------------------------------------------------------ cross-sections
def add_clipping_plane(obj, normal, point=None, *, name=None):
    """A clipping plane of the volume through world ``point`` (default: the volume's centre) whose world
    ``normal`` points into the part cut away: an Empty in the next free slot (a volume takes two; the second
    cuts away the intersection of both planes' positive sides). Move or keyframe the Empty like any object.
    Returns it."""
    from mathutils import Matrix, Vector
    bpy = _bpy()
    obj = volume(obj)
    st = obj.data.fabrica.clip
    slot = 1 if st.plane_1 is None else 2 if st.plane_2 is None else 0
    if slot == 0:
        raise FabricaError(f"'{obj.name}' has two clipping planes already (the most a volume takes)")
    n = Vector(tuple(float(v) for v in normal))
    if not (all(math.isfinite(v) for v in n) and n.length > 1e-12):
        raise FabricaError(f"the plane's normal must be a finite non-zero vector, got {tuple(normal)}")
    bpy.context.view_layer.update()
    corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
    centre = sum(corners, Vector()) / 8
    p = centre if point is None else Vector(tuple(float(v) for v in point))
    emp = bpy.data.objects.new(name or f"Clip Plane {slot}", None)
    emp.empty_display_type = "SINGLE_ARROW"
    emp.empty_display_size = 0.35 * max((corners[0] - corners[6]).length, 1e-6)
    bpy.context.scene.collection.objects.link(emp)
    emp.matrix_world = Matrix.Translation(p) @ n.normalized().to_track_quat("Z", "Y").to_matrix().to_4x4()
    setattr(st, f"plane_{slot}", emp)
    st.enabled = True
    obj.data.update_tag()
    bpy.context.view_layer.update()
    return emp


def clear_clipping_planes(obj, *, delete=True):
    """Take the volume's clipping planes (and its extrusions) off; ``delete`` also removes the Empties when
    nothing else uses them. Grown structures stay in the label volume."""
    bpy = _bpy()
    obj = volume(obj)
    st = obj.data.fabrica.clip
    empties = [e for e in (st.plane_1, st.plane_2) if e is not None]
    st.plane_1 = st.plane_2 = None
    st.extrusions.clear()
    obj.data.update_tag()
    if delete:
        for emp in empties:
            if emp.users <= 1:
                bpy.data.objects.remove(emp)
    bpy.context.view_layer.update()


def extrude(obj, structure, plane, distance, *, connected=None):
    """Pull label ``structure`` out of the cut of ``plane`` (1, 2 or the plane's Empty) by ``distance`` mm
    (perpendicular to the plane, in the scan's millimetres). ``connected``: only the part face-connected to the
    structure's seed (Prop. 3). Returns the structure id. (``effects.clip.extrude.extrude``.)"""
    obj = volume(obj)
    s = _extrude.extrude(obj, int(structure), plane, distance, connected=connected)
    _bpy().context.view_layer.update()
    return s


def _dims(obj):
    obj = volume(obj)
    d = obj.data.get("fabrica_dims")
    if d is None:
        raise FabricaError(f"'{obj.name}' has no Fabrica dimensions (not imported by Fabrica)")
    return obj, tuple(int(v) for v in d)  # (nx, ny, nz)


def check_index(obj, index, what="index"):
    """``index`` (x, y, z) = (i, j, k) inside the volume, as floats; FabricaError otherwise (nothing transposed:
    a note says so when the reversed triple, array order [z, y, x], would lie inside)."""
    obj, (nx, ny, nz) = _dims(obj)
    try:
        p = tuple(float(v) for v in index)
    except (TypeError, ValueError):
        raise FabricaError(f"the {what} must be three numbers (x, y, z), got {index!r}") from None
    if len(p) != 3 or not all(math.isfinite(v) for v in p):
        raise FabricaError(f"the {what} must be three finite numbers (x, y, z), got {index!r}")

    def inside(q):
        r = np.rint(q)
        return bool(np.all(r >= 0) and np.all(r < (nx, ny, nz)))
    if not inside(p):
        note = ""
        if inside(p[::-1]):
            note = (f"; {p[::-1]} would lie inside: was it given in array order [z, y, x]? Fabrica's indices "
                    "are (x, y, z) and are never transposed")
        raise FabricaError(f"the {what} {p} lies outside '{obj.name}': an index is (x, y, z) with 0 <= x < {nx}, "
                           f"0 <= y < {ny}, 0 <= z < {nz} (arrays are [z, y, x]){note}")
    return p


def grow(obj, seed, plane, distance):
    """Grow a new structure by region growing from ``seed`` (an index (x, y, z) of a voxel on the plane's cross-
    section) over the material the TF gives the seed, as far as an extrusion of ``distance`` mm from ``plane``
    reaches, and extrude it by that distance (the drag tool's growth on a raw scan). Returns the new id."""
    obj = volume(obj)
    p = check_index(obj, seed, "seed")
    s = _extrude.extrude(obj, 0, plane, distance, seed=p)
    _bpy().context.view_layer.update()
    return s


def camera_view(scene=None, depsgraph=None):
    """The scene camera's view at the render resolution (``render.desc.View``)."""
    from .render import snapshot
    bpy = _bpy()
    dg = depsgraph or bpy.context.evaluated_depsgraph_get()
    return snapshot.camera_view(None, dg)


def pick(x, y, obj=None, *, use_gpu=None):
    """What the scene camera's pixel (x, y) (row 0 at the bottom, render resolution) shows of volume ``obj``
    (default: the only / first volume with a clipping plane, else the first volume): an ``effects.clip.pick.Pick`` with
    ``structure`` (label, 0: not segmented), ``voxel`` (x, y, z), ``position`` (index space x, y, z), ``depth``,
    ``planes`` and ``on_section``. FabricaError on the background. ``use_gpu`` None: the GPU unless Blender runs
    in background mode (then the same ray walked on the host: the same sample)."""
    from .render import snapshot
    bpy = _bpy()
    ctx = bpy.context
    if obj is None:
        vols = [o for o in ctx.scene.objects if o.type == "VOLUME" and getattr(o.data, "fabrica", None) is not None]
        clipped = [o for o in vols if o.data.fabrica.clip.plane_1 or o.data.fabrica.clip.plane_2]
        if not vols:
            raise FabricaError("the scene has no Fabrica volume to pick on")
        obj = (clipped or vols)[0]
    obj = volume(obj)
    ctx.view_layer.update()
    dg = ctx.evaluated_depsgraph_get()
    view = snapshot.camera_view(None, dg)
    xi, yi = int(x), int(y)
    if (xi, yi) != (x, y):
        raise FabricaError(f"a pixel is a pair of integers (x, y), got ({x}, {y})")
    return _pick.pick(obj, view, xi, yi, settings=snapshot.render_settings(ctx.scene), use_gpu=use_gpu, depsgraph=dg)


class CutRegions:
    """Which voxels a cut draws how, per voxel centre, as arrays [z, y, x] (the volume's shape): ``state`` 0
    kept (on some plane's kept side), 1 / 2 / 3 extruded by plane slot 1 / 2 / both, 4 cut away (not drawn, or
    drawn pale with 'Show Cut-Away Part'). Geometry and labels only: how opaque the TF makes a voxel, and hidden
    structures, are not part of it."""

    KEPT, CUT_AWAY = 0, 4

    def __init__(self, name, state):
        self.name, self.state = name, state

    @property
    def kept(self):
        return self.state == 0

    @property
    def extruded(self):
        return (self.state >= 1) & (self.state <= 3)

    @property
    def cut_away(self):
        return self.state == 4

    def extruded_by(self, slot):
        """The voxels plane slot ``slot`` (1 or 2) extrudes (both planes' overlap included)."""
        if slot not in (1, 2):
            raise FabricaError(f"plane slots are 1 and 2, got {slot}")
        return self.extruded & ((self.state & slot) != 0)

    def counts(self):
        return {"kept": int(np.count_nonzero(self.kept)), "extruded": int(np.count_nonzero(self.extruded)),
                "cut_away": int(np.count_nonzero(self.cut_away))}


def cut_regions(obj, depsgraph=None, slab_voxels=1 << 20):
    """The voxel classification of the volume's cut (``CutRegions``), by the renderer's reference of the clip
    effect (planes, extrusion distances, connected extrusions, grown structures), at every voxel centre."""
    from .effects import clip
    obj = volume(obj)
    _bpy().context.view_layer.update()
    item, plain = _clip_scene.item_and_plain(obj, depsgraph)
    nz, ny, nx = item.array.shape
    labels = item.labels
    slots = [int(p["slot"]) for p in plain["planes"]]
    state = np.empty((nz, ny, nx), np.uint8)
    step = max(1, int(slab_voxels) // (nx * ny))
    jj, ii = np.mgrid[:ny, :nx]
    for k0 in range(0, nz, step):
        k1 = min(nz, k0 + step)
        kk = np.broadcast_to(np.arange(k0, k1)[:, None, None], (k1 - k0, ny, nx))
        p = np.stack([np.broadcast_to(ii, kk.shape), np.broadcast_to(jj, kk.shape), kk], -1).reshape(-1, 3)
        lab = (labels[k0:k1].reshape(-1).astype(np.int64) if labels is not None
               else np.zeros(len(p), np.int64))
        st = clip.region(item, plain, p.astype(np.float64), lab)
        # the reference numbers extrusions by the planes' order (bit j: the j-th plane); report slot bits
        ext = np.zeros(len(st), np.uint8)
        for j, slot in enumerate(slots):
            ext |= (((st & (1 << j)) != 0) & (st >= 1) & (st <= 3)).astype(np.uint8) << (slot - 1)
        out = np.where(st == 0, 0, np.where(st == 4, 4, ext))
        state[k0:k1] = out.reshape(k1 - k0, ny, nx)
    return CutRegions(obj.name, state)


# ------------------------------------------------------------------------------------------------ animation
def keyframe(obj, frame, *, tf=True, window=True, opacity=True, extrusions=True, planes=False):
    """Keyframe the volume's current state at ``frame``: the TF's control points (positions and colours: keep
    their number the same across keys), the window, the opacity, every extrusion distance and (``planes``) the
    clipping planes' transforms. Set the state (set_transfer_function, extrude, ...) before each call."""
    obj = volume(obj)
    f = float(frame)
    fs = obj.data.fabrica
    if tf:
        _o, mat = _material(obj)
        for e in mat.node_tree.nodes[tfmod.RAMP_NODE].color_ramp.elements:
            e.keyframe_insert("position", frame=f)
            e.keyframe_insert("color", frame=f)
    if window:
        fs.keyframe_insert("window_center", frame=f)
        fs.keyframe_insert("window_width", frame=f)
    if opacity:
        fs.keyframe_insert("opacity_scale", frame=f)
    if extrusions:
        for e in fs.clip.extrusions:
            e.keyframe_insert("distance", frame=f)
    if planes:
        for emp in (fs.clip.plane_1, fs.clip.plane_2):
            if emp is not None:
                emp.keyframe_insert("location", frame=f)
                emp.keyframe_insert("rotation_euler", frame=f)
    return obj


def orbit_camera(obj, frame_start, frame_end, *, turns=1.0, axis=(0.0, 0.0, 1.0), scene=None):
    """A turntable: the scene camera (framed on the volume first when the scene has none) keyframed at every
    frame of frame_start..frame_end on a circle about the volume's centre around world ``axis``, looking at the
    centre; ``turns`` full turns over the range (the last frame one step short of the first: a loop). Sets the
    scene's frame range. Returns the camera."""
    from mathutils import Matrix, Vector
    bpy = _bpy()
    scene = scene or bpy.context.scene
    obj = volume(obj)
    f0, f1 = int(frame_start), int(frame_end)
    if f1 < f0:
        raise FabricaError(f"the frame range {f0}..{f1} is empty")
    if scene.camera is None:
        importer.frame_camera(bpy.context, obj)
    cam = scene.camera
    bpy.context.view_layer.update()
    corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
    centre = sum(corners, Vector()) / 8
    start = cam.matrix_world.translation - centre
    ax = Vector(tuple(float(v) for v in axis)).normalized()
    n = f1 - f0 + 1
    for f in range(f0, f1 + 1):
        a = 2.0 * math.pi * float(turns) * (f - f0) / n
        loc = centre + Matrix.Rotation(a, 3, ax) @ start
        cam.location = loc
        cam.rotation_euler = (centre - loc).to_track_quat("-Z", "Y").to_euler()
        cam.keyframe_insert("location", frame=f)
        cam.keyframe_insert("rotation_euler", frame=f)
    scene.frame_start, scene.frame_end = f0, f1
    return cam


# ------------------------------------------------------------------------------------------------ render
def render(filepath, *, animation=False, frame=None, scene=None):
    """Render with Fabrica (the scene's engine is set to it) to ``filepath`` in the scene's output format
    (``scene.render.image_settings``): a still of ``frame`` (default: the current frame; '#' in the path become
    its number), or with ``animation`` every frame of the scene's range (the ``-a`` of a farm; '#'s give the
    frame number, else it is appended). Returns the written path (a list for an animation)."""
    import os
    bpy = _bpy()
    scene = scene or bpy.context.scene
    scene.render.engine = "FABRICA"
    scene.render.filepath = str(filepath)
    d = os.path.dirname(bpy.path.abspath(str(filepath)))
    if d:
        os.makedirs(d, exist_ok=True)
    if frame is not None:
        scene.frame_set(int(frame))
    if animation:
        r = bpy.ops.render.render(animation=True, scene=scene.name)
        out = [bpy.path.abspath(scene.render.frame_path(frame=f))
               for f in range(scene.frame_start, scene.frame_end + 1, scene.frame_step)]
    else:  # a still is written to the path as it is: put the frame number in for the '#'s here
        import re
        path = re.sub(r"#+", lambda m: f"{scene.frame_current:0{len(m.group(0))}d}", str(filepath))
        scene.render.filepath = path
        ext = scene.render.file_extension
        out = bpy.path.abspath(path)
        if scene.render.use_file_extension and not out.lower().endswith(ext.lower()):
            out += ext
        r = bpy.ops.render.render(write_still=True, scene=scene.name)
    if r != {"FINISHED"}:
        raise FabricaError(f"the render of '{scene.name}' did not finish ({', '.join(sorted(r))}): see the "
                           "messages above")
    return out


def last_render():
    """The last final render of this session (F12, ``render``, a batch ``-f``) as numpy arrays, bottom row first:
    ``{"Combined": (H, W, 4) float32 linear premultiplied, "Depth": (H, W) or None (the view layer's Z pass off),
    "Normal": (H, W, 3) and "Structure": (H, W) with the view layer's Normal pass, "structure_names": {object
    name: {id: name}} beside it, "view": the last view's name, "views": {view name: {"Combined", "Depth"}} (each
    multiview eye; "" without multiview), "seconds": the engine's time, "width", "height", what the frame had to
    make: "built" {kind of derived data: builds} (empty when everything came from the caches), "uploads"
    (textures), "compiled" (shader variants)}``; {} before the first. For scripts: in background mode the Render Result image holds no pixels, and Blender 5.0's multilayer
    EXR leaves a render engine's Depth pass out."""
    from .render import engine
    return engine.last_render()
