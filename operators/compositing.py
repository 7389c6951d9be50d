"""Render > Fabrica: Compose Meshes with EEVEE (docs/compositing.md)."""
import bpy

from ..addon import compositing
from ..addon.errors import FabricaError


class FABRICA_OT_compose_with_eevee(bpy.types.Operator):
    """Move the selected meshes into a new EEVEE scene and combine it with this scan scene in the compositor
    through the Depth pass"""
    bl_idname = "fabrica.compose_with_eevee"
    bl_label = "Compose Meshes with EEVEE"
    bl_options = {"REGISTER", "UNDO"}

    engine: bpy.props.EnumProperty(name="Mesh Engine", default="BLENDER_EEVEE", items=[
        ("BLENDER_EEVEE", "EEVEE", ""), ("CYCLES", "Cycles", ""), ("BLENDER_WORKBENCH", "Workbench", "")])

    def execute(self, context):
        try:
            ms = compositing.compose_with_eevee(context.scene, list(context.selected_objects), engine=self.engine)
        except FabricaError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Render the scene '{ms.name}' for the combined picture")
        return {"FINISHED"}


def register():
    bpy.utils.register_class(FABRICA_OT_compose_with_eevee)


def unregister():
    bpy.utils.unregister_class(FABRICA_OT_compose_with_eevee)
