"""Cross-section operators (thesis ch. 7): Add Clipping Plane and the modal Extrude Structure tool.

Extrude Structure (3D viewport, Fabrica engine): a click picks the structure under the mouse on the cut
(addon/effects/clip/pick.py); dragging sets its Extrusion Distance from the picked plane proportionally to the mouse's
movement along the plane normal's screen projection (the extruded face follows the mouse); the header shows the
distance in mm; Space switches to the other plane when the pick lies in both planes' regions; Esc / right click
restores everything; release confirms as one undo step. On a pick without a label the structure grows on
demand (region growing, slab by slab, as far as the drag reaches). Middle mouse and the wheel pass through
(navigation keeps working). Run from a script (EXEC), it does what ``addon.effects.clip.extrude.extrude`` does with its
properties (also the redo panel's path).

Tests: Blender as a Python module cannot deliver events to a modal operator (``Window.event_simulate`` needs the
``--enable-event-simulate`` command-line flag, which the bpy module never parses, and no event loop runs), so
tests/modal_driver.py drives invoke / modal of a test-only subclass with stand-in events; nothing here serves
them.
"""
import math

import bpy
from bpy.props import BoolProperty, FloatProperty, FloatVectorProperty, IntProperty, StringProperty

from ..addon.effects.clip import drag, extrude, scene
from ..addon.errors import FabricaError


def _target_volume(context, name=""):
    if name:
        return bpy.data.objects.get(name)
    obj = context.object
    if obj is not None and obj.type == "VOLUME":
        return obj
    return next((o for o in context.scene.objects if o.type == "VOLUME"), None)


def view_rotation(context):
    """The 3D view's rotation (camera -> world: +Z towards the viewer), else the scene camera's."""
    rv3d = getattr(context, "region_data", None)
    if rv3d is not None and hasattr(rv3d, "view_rotation"):
        return rv3d.view_rotation.to_matrix()
    cam = context.scene.camera
    if cam is not None:
        return cam.matrix_world.to_3x3().normalized()
    return None


class FABRICA_OT_add_clipping_plane(bpy.types.Operator):
    """Add a clipping plane (an Empty: local +Z points into the part cut away) at the volume's centre, its cut
    facing the view (tilted by Tilt about the view's horizontal axis so a drag along its normal can be measured)"""
    bl_idname = "fabrica.add_clipping_plane"
    bl_label = "Add Clipping Plane"
    bl_options = {"REGISTER", "UNDO"}

    volume: StringProperty(name="Volume", default="", description="Volume object (empty: the active one)")
    tilt: FloatProperty(name="Tilt", default=math.radians(30.0), min=0.0, max=math.radians(89.0),
                        subtype="ANGLE", description="Angle between the plane's normal and the line of sight "
                        "(0: facing the view exactly; a drag along the normal then cannot be measured)")

    @classmethod
    def poll(cls, context):
        return context.scene is not None and any(o.type == "VOLUME" for o in context.scene.objects)

    def execute(self, context):
        try:
            scene.add_clipping_plane(context.scene, _target_volume(context, self.volume), view_rotation(context),
                                     self.tilt, self.volume)
        except FabricaError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        return {"FINISHED"}


class FABRICA_OT_extrude_structure(bpy.types.Operator):
    """Click a structure on the cut and drag to pull it out of the cross-section (release: confirm, Esc or
    right click: cancel, Space: the other plane)"""
    bl_idname = "fabrica.extrude_structure"
    bl_label = "Extrude Structure"
    bl_options = {"REGISTER", "UNDO", "BLOCKING"}

    volume: StringProperty(name="Volume", default="")
    structure: IntProperty(name="Structure", default=0, min=0, max=65535,
                           description="Label id (0: grow a new structure from Seed)")
    plane: IntProperty(name="Plane", default=1, min=1, max=2)
    distance: FloatProperty(name="Distance (mm)", default=0.0, min=0.0, soft_max=300.0)
    seed: FloatVectorProperty(name="Seed", size=3, default=(0.0, 0.0, 0.0),
                              description="Index-space point of the picked voxel (growth)")
    connected: BoolProperty(name="Connected", default=False)

    @classmethod
    def poll(cls, context):
        return (context.scene is not None and context.scene.render.engine == "FABRICA"
                and bool(scene.clip_volumes(context.scene)))

    # ------------------------------------------------------------------ script / redo
    def execute(self, context):
        obj = _target_volume(context, self.volume)
        try:
            extrude.extrude(obj if obj is not None else self.volume, self.structure, self.plane, self.distance,
                            seed=tuple(self.seed) if self.structure == 0 else None, connected=self.connected)
        except FabricaError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        return {"FINISHED"}

    # ------------------------------------------------------------------ interactive (the logic: drag.DragSession)
    def invoke(self, context, event):
        region, rv3d = context.region, context.region_data
        if region is None or rv3d is None or not hasattr(rv3d, "view_matrix"):
            self.report({"ERROR"}, "Extrude Structure works in a 3D viewport")
            return {"CANCELLED"}
        vols = scene.clip_volumes(context.scene)
        obj = _target_volume(context, self.volume)
        if obj not in vols:
            obj = vols[0] if vols else None
        if obj is None:
            self.report({"ERROR"}, "no volume with a clipping plane: add one (Add Clipping Plane) first")
            return {"CANCELLED"}
        import numpy as np
        from ..addon.render.desc import View
        view = View("", np.array(rv3d.view_matrix, np.float64), np.array(rv3d.window_matrix, np.float64),
                    int(region.width), int(region.height))
        try:
            self._session = drag.DragSession(obj, view, (event.mouse_region_x, event.mouse_region_y),
                                             context.evaluated_depsgraph_get())
        except FabricaError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self._header(context, self._session.header())
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        s = self._session
        if event.type in {"MIDDLEMOUSE", "WHEELUPMOUSE", "WHEELDOWNMOUSE", "TRACKPADPAN", "TRACKPADZOOM"}:
            return {"PASS_THROUGH"}
        if event.type == "MOUSEMOVE":
            warning = s.move((event.mouse_region_x, event.mouse_region_y))
            if warning:
                self.report({"WARNING"}, warning)
            area = getattr(context, "area", None)
            if area is not None and hasattr(area, "tag_redraw"):
                area.tag_redraw()
            self._header(context, s.header())
            return {"RUNNING_MODAL"}
        if event.type == "SPACE" and event.value == "PRESS":
            s.switch((event.mouse_region_x, event.mouse_region_y))
            self._header(context, s.header())
            return {"RUNNING_MODAL"}
        if event.type == "LEFTMOUSE" and event.value == "RELEASE":
            self._header(context, None)
            if not s.finish():
                self.report({"WARNING"}, "nothing grew from the picked voxel on the cut-away side")
                return {"CANCELLED"}
            self.structure, self.plane, self.distance = s.pick.structure, s.slot, s.distance
            self.seed = tuple(float(v) for v in s.pick.position)
            self.volume = s.obj.name
            return {"FINISHED"}
        if event.type in {"RIGHTMOUSE", "ESC"} and event.value == "PRESS":
            s.cancel()
            self._header(context, None)
            return {"CANCELLED"}
        return {"RUNNING_MODAL"}

    @staticmethod
    def _header(context, text):
        area = getattr(context, "area", None)
        if area is not None and hasattr(area, "header_text_set"):
            area.header_text_set(text)


class FABRICA_TL_extrude(bpy.types.WorkSpaceTool):
    """The 3D viewport tool: with it active, a left-button drag on a structure runs Extrude Structure."""
    bl_space_type = "VIEW_3D"
    bl_context_mode = "OBJECT"
    bl_idname = "fabrica.extrude_structure_tool"
    bl_label = "Extrude Structure"
    bl_description = ("Drag a structure out of a clipping plane's cross-section (Fabrica volumes): click it on the "
                      "cut and drag along the plane's normal; Esc cancels, Space switches planes")
    bl_icon = "ops.transform.shrink_fatten"
    bl_keymap = (("fabrica.extrude_structure", {"type": "LEFTMOUSE", "value": "PRESS"}, None),)


_classes = (FABRICA_OT_add_clipping_plane, FABRICA_OT_extrude_structure)
_tools = []


def register():
    for c in _classes:
        bpy.utils.register_class(c)
    try:
        bpy.utils.register_tool(FABRICA_TL_extrude, separator=True)
        _tools.append(FABRICA_TL_extrude)
    except (ValueError, RuntimeError):  # a tool of that id exists (a second install): the operator still works
        pass
    from ..addon.effects.clip import outlines
    outlines.register()


def unregister():
    from ..addon.effects.clip import outlines
    outlines.unregister()
    while _tools:
        bpy.utils.unregister_tool(_tools.pop())
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)
