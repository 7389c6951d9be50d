"""Properties-editor panels: render settings (Render tab) and volume data (Volume data tab)."""
import bpy

from . import effect as effects
from .panel import toggled


def draw_effects(layout, owner, scope):
    """Each registered effect of this scope draws its own section (effect.draw(layout, settings))."""
    for eff in effects.user_effects():
        if eff.SCOPE == scope:
            eff.draw(layout, getattr(owner, eff.NAME))


class _FabricaPanel:
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    COMPAT_ENGINES = {"FABRICA"}


class _VolumePanel(_FabricaPanel):
    bl_context = "data"

    @classmethod
    def poll(cls, context):
        return context.volume is not None and context.engine in cls.COMPAT_ENGINES


def volume_status(vol):
    """What the volume panel says about a volume: (state, lines). States: 'FOREIGN_OFF' (no Fabrica metadata, not
    drawn), 'FOREIGN_ON', 'MISSING' (its cache file is gone: re-import), 'OK'."""
    import os
    from .. import readback
    if not readback.is_fabrica(vol):
        if not vol.fabrica.use_foreign:
            return "FOREIGN_OFF", ["Not a Fabrica scan: Fabrica does not draw it",
                                   "(no Fabrica metadata: a simulation cache or another tool's VDB)"]
        return "FOREIGN_ON", ["Foreign volume drawn by Fabrica (its own material stays for Cycles/EEVEE)"]
    if vol.packed_file is None and not os.path.isfile(readback.vdb_path(vol)):
        src = vol.get("fabrica_source", "")
        return "MISSING", [f"Cache file missing: {os.path.basename(readback.vdb_path(vol))}",
                           f"Source: {src}" if src else "No source stored"]
    return "OK", []


def draw_status(lay, vol, fs):
    """The top of the volume panel: on/off, foreign or missing-cache notes and their one-click fixes. Returns
    False when nothing else applies (a foreign volume that is off)."""
    state, lines = volume_status(vol)
    if state == "FOREIGN_OFF":
        box = lay.box()
        for i, t in enumerate(lines):
            box.label(text=t, icon="INFO" if i == 0 else "BLANK1")
        box.operator("fabrica.use_foreign_volume", icon="CHECKMARK").volume = vol.name
        return False
    if state == "FOREIGN_ON":
        box = lay.box()
        box.prop(fs, "use_foreign")
        box.prop_search(fs, "grid", vol, "grids", text="Grid")
        box.label(text=lines[0], icon="INFO")
        return True
    lay.prop(fs, "enabled")
    if state == "MISSING":
        box = lay.box()
        box.alert = True
        for i, t in enumerate(lines):
            box.label(text=t, icon="ERROR" if i == 0 else "BLANK1")
        box.operator("fabrica.reimport_volume", icon="FILE_REFRESH").volume = vol.name
    return True


class FABRICA_PT_render(_FabricaPanel, bpy.types.Panel):
    bl_label = "Fabrica"
    bl_context = "render"

    @classmethod
    def poll(cls, context):
        return context.engine in cls.COMPAT_ENGINES

    def draw(self, context):
        s = context.scene.fabrica
        lay = self.layout
        lay.use_property_split = True
        col = lay.column(align=True)
        col.prop(s, "samples_per_voxel")
        col.prop(s, "viewport_samples_per_voxel")
        col.prop(s, "viewport_divider")
        col = lay.column(heading="Rays")
        col.prop(s, "jitter")
        col.prop(s, "empty_space_skipping")
        col.prop(s, "early_termination")
        col.prop(s, "depth_opacity")
        col.prop(s, "gradients")
        col = lay.column(align=True, heading="Light")
        col.prop(s, "ambient")
        col.prop(s, "diffuse")
        col.prop(s, "specular")
        col.prop(s, "shininess")
        draw_effects(lay, s, "scene")
        row = lay.row(align=True)
        row.operator("fabrica.compose_with_eevee", icon="NODE_COMPOSITING")
        row.operator("fabrica.clean_caches", icon="TRASH")


class FABRICA_PT_volume(_VolumePanel, bpy.types.Panel):
    bl_label = "Fabrica Volume"

    def draw(self, context):
        vol = context.volume
        fs = vol.fabrica
        lay = self.layout
        lay.use_property_split = True
        if not draw_status(lay, vol, fs):
            return  # a foreign volume that is off: nothing else applies
        lay.prop(fs, "mode")
        lay.prop(fs, "preset")
        col = lay.column(align=True)
        col.prop(fs, "window_center")
        col.prop(fs, "window_width")
        lay.prop(fs, "opacity_scale")
        row = lay.row()
        row.prop(fs, "opacity_reference", text="Opacity per (mm)")
        sp = [float(v) for v in vol.get("fabrica_spacing", [])] if vol.get("fabrica_spacing") else []
        if fs.opacity_reference <= 0 and sp:
            lay.label(text=f"Opacity per {min(sp):.3g} mm of tissue (the smallest spacing)")
        if fs.mode == "DVR":
            lay.prop(fs, "shading")
        else:
            col = lay.column(align=True)
            col.prop(fs, "mip_colormap")
            if fs.mode == "LMIP":
                col.prop(fs, "lmip_threshold")
            elif fs.mode == "MIDA":
                col.prop(fs, "mida_gamma")
            elif fs.mode in ("DEMIP", "DEMIP_SPHERE"):
                col.prop(fs, "demip_weight")
                col.prop(fs, "demip_material_threshold")
            if fs.mode == "DEMIP_SPHERE":
                col = lay.column(align=True)
                col.prop(fs, "sphere_weight")
                col.prop(fs, "sphere_preset")
                row = col.row(align=True)
                row.prop(fs, "sphere_front", text="")
                row.prop(fs, "sphere_back", text="")
                row = lay.row(align=True)
                row.prop(fs, "sphere_object")
                row.operator("fabrica.add_color_sphere", text="", icon="ADD")
                toggled(lay, fs, "sphere_legend", "sphere_legend_corner", "sphere_legend_size")
        from .. import tf
        mat = vol.materials[0] if len(vol.materials) else None
        if mat and mat.node_tree and tf.RAMP_NODE in mat.node_tree.nodes:
            lay.label(text="Transfer Function (colour and opacity):")
            lay.template_color_ramp(mat.node_tree.nodes[tf.RAMP_NODE], "color_ramp", expand=True)
        draw_effects(lay, fs, "volume")


class FABRICA_UL_labels(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.prop(item, "visible", text="", icon="HIDE_OFF" if item.visible else "HIDE_ON", emboss=False)
        row.label(text=str(item.label_id))
        row.prop(item, "name", text="", emboss=False)
        if item.priority:
            row.prop(item, "priority", text="")
        row.prop(item, "use_color", text="")
        sub = row.row(align=True)
        sub.active = item.use_color
        sub.prop(item, "color", text="")


class FABRICA_PT_volume_labels(_VolumePanel, bpy.types.Panel):
    bl_label = "Structures"
    bl_parent_id = "FABRICA_PT_volume"

    @classmethod
    def poll(cls, context):
        return super().poll(context) and len(context.volume.fabrica.labels) > 0

    def draw(self, context):
        fs = context.volume.fabrica
        self.layout.template_list("FABRICA_UL_labels", "", fs, "labels", fs, "labels_index", rows=4)
        if 0 <= fs.labels_index < len(fs.labels):
            lab = fs.labels[fs.labels_index]
            col = self.layout.column()
            col.use_property_split = True
            sub = col.column()
            sub.active = lab.use_color
            sub.prop(lab, "color_weight")
            if lab.priority:
                col.prop(lab, "priority")
            if lab.voxels:
                col.label(text=f"{lab.voxels} voxels")
            for eff in effects.user_effects():  # effects' rows for the selected structure (the finish: its sphere)
                eff.draw_label(col, context, lab)


class FABRICA_PT_volume_info(_VolumePanel, bpy.types.Panel):
    bl_label = "Scan Info"
    bl_parent_id = "FABRICA_PT_volume"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        vol = context.volume
        lay = self.layout
        for k in ("modality", "units", "format", "dims", "spacing", "value_min", "value_max", "source"):
            v = vol.get("fabrica_" + k)
            if v is not None:
                if hasattr(v, "to_list"):
                    v = ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v.to_list())
                lay.label(text=f"{k.replace('_', ' ').title()}: {v}")


_classes = (FABRICA_PT_render, FABRICA_PT_volume, FABRICA_UL_labels, FABRICA_PT_volume_labels,
            FABRICA_PT_volume_info)


def _effect_ui_classes():
    return [c for eff in effects.ALL for c in eff.UI_CLASSES]  # e.g. the finish's sphere list


def register():
    for c in _classes + tuple(_effect_ui_classes()):
        bpy.utils.register_class(c)


def unregister():
    for c in reversed(_classes + tuple(_effect_ui_classes())):
        bpy.utils.unregister_class(c)
