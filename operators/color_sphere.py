"""Add the DeMIP colour-sphere legend: a UV sphere beside the volume, aligned to the camera, whose rotation
orients the volume's colour sphere (FabricaVolumeSettings.sphere_object; local +Z = the 'front' colour)."""
import bmesh
import bpy
from mathutils import Vector

from ..addon.sphere import paint_sphere


def _target_volume(context):
    obj = context.object
    if obj is not None and obj.type == "VOLUME":
        return obj
    return next((o for o in context.scene.objects if o.type == "VOLUME"), None)


class FABRICA_OT_add_color_sphere(bpy.types.Operator):
    """Add a colour-sphere legend beside the volume, aligned to the camera; rotate it to re-orient the colours"""
    bl_idname = "fabrica.add_color_sphere"
    bl_label = "Add Colour Sphere"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        vol_obj = _target_volume(context)
        if vol_obj is None:
            self.report({"ERROR"}, "no volume object: import a scan first")
            return {"CANCELLED"}
        fs = vol_obj.data.fabrica
        corners = [vol_obj.matrix_world @ Vector(c) for c in vol_obj.bound_box]
        lo = Vector([min(c[i] for c in corners) for i in range(3)])
        hi = Vector([max(c[i] for c in corners) for i in range(3)])
        size = max((hi - lo).length, 1e-6)
        radius = 0.12 * size
        me = bpy.data.meshes.new("Fabrica Colour Sphere")
        bm = bmesh.new()
        bmesh.ops.create_uvsphere(bm, u_segments=32, v_segments=16, radius=radius)
        for f in bm.faces:
            f.smooth = True
        bm.to_mesh(me)
        bm.free()
        obj = bpy.data.objects.new("Fabrica Colour Sphere", me)
        context.scene.collection.objects.link(obj)
        cam = context.scene.camera
        if cam is not None:
            rot = cam.matrix_world.to_3x3().normalized()
            obj.rotation_mode = "QUATERNION"
            obj.rotation_quaternion = rot.to_quaternion()
            right = rot.col[0].normalized()
        else:
            right = Vector((1.0, 0.0, 0.0))
        obj.location = 0.5 * (lo + hi) + right * (0.5 * size + 1.5 * radius)
        paint_sphere(obj, fs.sphere_front, fs.sphere_back)
        fs.sphere_object = obj
        return {"FINISHED"}


def register():
    bpy.utils.register_class(FABRICA_OT_add_color_sphere)


def unregister():
    bpy.utils.unregister_class(FABRICA_OT_add_color_sphere)
