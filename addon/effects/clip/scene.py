"""The volume an edit works on (the scripting API, the Extrude Structure tool): its object, the VolumeItem the
renderer would build with the clip plain settings, a plane's slot and geometry, and whether a plane cuts it."""
from __future__ import annotations

import numpy as np

from ...errors import FabricaError
from .planes import check_planes, index_planes, plane_cut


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
    from ...render import snapshot
    dg = depsgraph or bpy.context.evaluated_depsgraph_get()
    items = [it for it in snapshot.volume_items(dg) if it.name == obj.name]
    if not items:
        raise FabricaError(f"'{obj.name}' is not drawn by Fabrica (hidden, disabled or scaled to nothing)")
    item = items[0]
    st = obj.data.fabrica.clip
    from . import plain
    p = plain(st)
    if not p["planes"]:
        raise FabricaError(f"'{obj.name}' has no clipping plane: add one (Add Clipping Plane) first")
    check_planes(item, p)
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
    for s, name, N, C in index_planes(item, plain):
        if s == slot:
            return name, N, C
    raise FabricaError(f"there is no clipping plane {slot} on '{item.name}'")


def check_cuts(item, plain, slot):
    name, N, C = plane_geometry(item, plain, slot)
    where = plane_cut(item, N, C)
    if where == "kept":
        raise FabricaError(f"clipping plane '{name}' lies outside the volume '{item.name}': the whole volume is on "
                           "its kept side, so there is no cross-section to extrude from. Move the plane into the "
                           "volume")
    if where == "removed":
        raise FabricaError(f"clipping plane '{name}' lies outside the volume '{item.name}': the whole volume is on "
                           "its cut-away side (nothing is kept). Move the plane into the volume")
    return name, N, C


def clip_volumes(scene):
    """The scene's Fabrica volumes with the cross-sections on and a plane set."""
    return [o for o in scene.objects if o.type == "VOLUME" and getattr(o.data, "fabrica", None) is not None
            and o.data.fabrica.clip.enabled and (o.data.fabrica.clip.plane_1 or o.data.fabrica.clip.plane_2)]


def plane_rotation(view_rot, tilt):
    """Rotation whose +Z is the direction towards the viewer turned down by ``tilt`` about the view's x axis."""
    from mathutils import Matrix
    return view_rot @ Matrix.Rotation(-float(tilt), 3, "X")


def add_clipping_plane(scene, obj, view_rot, tilt, name=""):
    """A new clipping plane in the volume's free slot: an Empty (local +Z into the part cut away) at the volume's
    centre, facing ``view_rot`` (camera -> world) tilted by ``tilt``. Returns it; FabricaError (nothing made) when
    ``obj`` (``name``) is not a Fabrica volume, has two planes already or there is no view (``view_rot`` None)."""
    import bpy
    from mathutils import Matrix, Vector
    if obj is None or obj.type != "VOLUME" or getattr(obj.data, "fabrica", None) is None:
        raise FabricaError(f"'{name or 'the active object'}' is not a Fabrica volume")
    st = obj.data.fabrica.clip
    slot = 1 if st.plane_1 is None else 2 if st.plane_2 is None else 0
    if slot == 0:
        raise FabricaError(f"'{obj.name}' has two clipping planes already (the most a volume takes): clear one in "
                           "the volume's panel first")
    if view_rot is None:
        raise FabricaError("no view to face: run it in a 3D viewport or give the scene a camera")
    corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
    centre = sum(corners, Vector()) / 8
    size = max((corners[0] - corners[6]).length, 1e-6)
    emp = bpy.data.objects.new(f"Clip Plane {slot}", None)
    emp.empty_display_type = "SINGLE_ARROW"
    emp.empty_display_size = 0.35 * size
    scene.collection.objects.link(emp)
    emp.matrix_world = Matrix.Translation(centre) @ plane_rotation(view_rot, tilt).to_4x4()
    setattr(st, f"plane_{slot}", emp)
    st.enabled = True
    obj.data.update_tag()
    return emp
