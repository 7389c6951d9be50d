"""Scenes for the cross-section tests (tests/test_clip.py, tests/test_xsection.py)."""
import bpy
import numpy as np
from mathutils import Matrix, Vector

from helpers import CT_RAMP, CT_WINDOW, add_camera, add_volume, set_ramp, setup_render


def add_plane(name, point, normal):
    """An Empty at world ``point`` whose local +Z is ``normal``."""
    emp = bpy.data.objects.new(name, None)
    bpy.context.scene.collection.objects.link(emp)
    q = Vector(normal).normalized().to_track_quat("Z", "Y")
    emp.matrix_world = Matrix.Translation(Vector(point)) @ q.to_matrix().to_4x4()
    bpy.context.view_layer.update()
    return emp


def centre_world(obj, shape, aff):
    return np.array(obj.matrix_world) @ aff @ np.array([*(np.array(shape[::-1]) / 2 - 0.5), 1.0])


def torso(fab, tmp_out, n=32, w=40, h=40, spv=1.3, labels=True, transparent=False, eye=(1.6, -4.0, 1.3)):
    """The CT torso phantom (1.25x anisotropic) with its labels, the CT ramp and a camera from the front-right."""
    from samples import phantoms
    hu, lab, aff, meta = phantoms.torso(n)
    obj = add_volume(fab, hu.astype(np.float32), aff, tmp_out, name="torso", scale=0.01, modality="CT",
                     labels=lab.astype(np.int32) if labels else None)
    set_ramp(obj, CT_RAMP, CT_WINDOW)
    c = centre_world(obj, hu.shape, aff)
    add_camera(tuple(c[:3] + np.array(eye)), tuple(c[:3]))
    setup_render(w, h, spv=spv, transparent=transparent)
    return obj, c[:3], hu, lab, aff


def cut(obj, centre, normal=(-0.5, -1.0, 0.1), offset=(0.0, 0.0, 0.0), slot=1, name=None):
    """A plane through centre + offset with ``normal`` (world) in slot ``slot`` of the volume."""
    emp = add_plane(name or f"Plane {slot}", tuple(np.asarray(centre) + np.asarray(offset)), normal)
    setattr(obj.data.fabrica.clip, f"plane_{slot}", emp)
    bpy.context.view_layer.update()
    return emp


def extrude(obj, structure, slot, distance, connected=False, seed=(0.0, 0.0, 0.0)):
    st = obj.data.fabrica.clip
    e = next((e for e in st.extrusions if e.structure == structure and e.plane == slot), None) or st.extrusions.add()
    e.structure, e.plane, e.distance, e.connected, e.seed = structure, slot, distance, connected, seed
    obj.data.update_tag()
    bpy.context.view_layer.update()
    return e
