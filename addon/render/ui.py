"""Properties-editor panels: render settings (Render tab) and volume data (Volume data tab)."""
import bpy

from ..effects import ALL as EFFECTS


def draw_effects(layout, owner, scope):
    """Each registered effect of this scope draws its own section (effect.draw(layout, settings))."""
    for eff in EFFECTS:
        if getattr(eff, "SCOPE", "volume") == scope and hasattr(eff, "draw"):
            eff.draw(layout, getattr(owner, eff.NAME))


class _FabricaPanel:
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    COMPAT_ENGINES = {"FABRICA"}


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


class FABRICA_PT_volume(_FabricaPanel, bpy.types.Panel):
    bl_label = "Fabrica Volume"
    bl_context = "data"

    @classmethod
    def poll(cls, context):
        return context.volume is not None and context.engine in cls.COMPAT_ENGINES

    def draw(self, context):
        vol = context.volume
        fs = vol.fabrica
        lay = self.layout
        lay.use_property_split = True
        lay.prop(fs, "enabled")
        lay.prop(fs, "mode")
        lay.prop(fs, "preset")
        col = lay.column(align=True)
        col.prop(fs, "window_center")
        col.prop(fs, "window_width")
        lay.prop(fs, "opacity_scale")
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
                col = lay.column(align=True)
                col.prop(fs, "sphere_legend")
                sub = col.column(align=True)
                sub.active = fs.sphere_legend
                sub.prop(fs, "sphere_legend_corner")
                sub.prop(fs, "sphere_legend_size")
        from .. import tf
        mat = vol.materials[0] if len(vol.materials) else None
        if mat and mat.node_tree and tf.RAMP_NODE in mat.node_tree.nodes:
            lay.label(text="Transfer Function (colour and opacity):")
            lay.template_color_ramp(mat.node_tree.nodes[tf.RAMP_NODE], "color_ramp", expand=True)
        draw_effects(lay, fs, "volume")


class FABRICA_PT_volume_info(_FabricaPanel, bpy.types.Panel):
    bl_label = "Scan Info"
    bl_context = "data"
    bl_parent_id = "FABRICA_PT_volume"
    bl_options = {"DEFAULT_CLOSED"}

    @classmethod
    def poll(cls, context):
        return context.volume is not None and context.engine in cls.COMPAT_ENGINES

    def draw(self, context):
        vol = context.volume
        lay = self.layout
        for k in ("modality", "units", "format", "dims", "spacing", "value_min", "value_max", "source"):
            v = vol.get("fabrica_" + k)
            if v is not None:
                if hasattr(v, "to_list"):
                    v = ", ".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v.to_list())
                lay.label(text=f"{k.replace('_', ' ').title()}: {v}")


_classes = (FABRICA_PT_render, FABRICA_PT_volume, FABRICA_PT_volume_info)


def register():
    for c in _classes:
        bpy.utils.register_class(c)


def unregister():
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)
