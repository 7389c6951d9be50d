"""The finish's panel parts: the per-structure sphere list (UIList), its three operators (add / select a
structure's sphere, remove, one row per structure of the scene: ``UI_CLASSES``), the selected row's sphere chooser
and the view layer's Normal + Structure passes toggle. The panel section itself is ``Finish.draw`` (__init__.py).
"""
from __future__ import annotations

from .images import bpy
from .previews import preview_of

if bpy is not None:
    from bpy.props import IntProperty

    class FABRICA_UL_finish_spheres(bpy.types.UIList):
        def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
            row = layout.row(align=True)
            row.prop(item, "label_id", text="", emboss=False)
            row.label(text=structure_name(context, item.label_id))
            row.label(text=item.matcap if item.matcap != "FILE" else (item.image.name if item.image else "(no image)"),
                      icon_value=preview_of(item.matcap, item.image))

    class _SpheresOperator:
        """An edit of the scene's per-structure sphere list: ``edit(context, st, used)`` with st the finish settings
        and used the label ids that have a row (before the edit)."""
        bl_options = {"REGISTER", "UNDO"}

        def execute(self, context):
            st = context.scene.fabrica.finish
            self.edit(context, st, {s.label_id for s in st.spheres})
            return {"FINISHED"}

    class FABRICA_OT_finish_sphere_add(_SpheresOperator, bpy.types.Operator):
        bl_idname = "fabrica.finish_sphere_add"
        bl_label = "Add Lit Sphere"
        bl_description = "Give a structure (label id) its own lit sphere"
        label_id: IntProperty(name="Structure", default=0, min=0, max=65535, options={"SKIP_SAVE"},
                              description="The structure (0: the next id without a sphere)")

        def edit(self, context, st, used):
            if self.label_id in used:  # that structure has one: select it
                st.spheres_index = next(n for n, s in enumerate(st.spheres) if s.label_id == self.label_id)
                return
            it = st.spheres.add()
            it.label_id = self.label_id or next(i for i in range(1, 65536) if i not in used)
            st.spheres_index = len(st.spheres) - 1

    class FABRICA_OT_finish_sphere_remove(_SpheresOperator, bpy.types.Operator):
        bl_idname = "fabrica.finish_sphere_remove"
        bl_label = "Remove Lit Sphere"
        bl_description = "The structure goes back to the default sphere"

        def edit(self, context, st, used):
            if 0 <= st.spheres_index < len(st.spheres):
                st.spheres.remove(st.spheres_index)
                st.spheres_index = max(0, st.spheres_index - 1)

    class FABRICA_OT_finish_spheres_from_labels(_SpheresOperator, bpy.types.Operator):
        bl_idname = "fabrica.finish_spheres_from_labels"
        bl_label = "Spheres for the Structures"
        bl_description = "Add a lit-sphere row for every structure of the scene's volumes that has none"

        def edit(self, context, st, used):
            for lid, _name in scene_structures(context):
                if lid not in used:
                    st.spheres.add().label_id = lid
                    used.add(lid)

    UI_CLASSES = (FABRICA_UL_finish_spheres, FABRICA_OT_finish_sphere_add, FABRICA_OT_finish_sphere_remove,
                  FABRICA_OT_finish_spheres_from_labels)
else:  # pragma: no cover
    UI_CLASSES = ()


def scene_structures(context):
    """[(label id, name)] of the structures in the scene's Fabrica volumes (label lists), sorted by id."""
    out = {}
    for obj in context.scene.objects:
        fs = getattr(getattr(obj, "data", None), "fabrica", None) if obj.type == "VOLUME" else None
        for lab in (fs.labels if fs is not None else ()):
            out.setdefault(int(lab.label_id), lab.name)
    return sorted(out.items())


def structure_name(context, label_id):
    return dict(scene_structures(context)).get(int(label_id), "")


def draw_passes(layout):
    """The view layer's Normal pass toggle: F12 then writes the Normal and Structure passes (render/maps.py)."""
    vl = getattr(bpy.context, "view_layer", None)
    if vl is not None:
        layout.prop(vl, "use_pass_normal", text="Normal + Structure Passes")


def draw_sphere_item(layout, item):
    """The selected structure's sphere chooser (FinishSphere) with its preview."""
    layout.template_icon_view(item, "matcap", show_labels=True, scale=4.0, scale_popup=4.0)
    if item.matcap == "FILE":
        layout.template_ID(item, "image", open="image.open")
        layout.template_icon(icon_value=preview_of("FILE", item.image), scale=4.0)
