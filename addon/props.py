"""Fabrica's Blender properties: scene-wide render settings and per-volume settings (TF, window, mode).

Effects add their own property groups (see addon/effects/__init__.py): each is registered first and attached
to FabricaVolumeSettings / FabricaSceneSettings as a PointerProperty named after the effect.
"""
import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, PointerProperty

from . import tf
from . import effects as _effects

MODES = [
    ("DVR", "Direct Volume Rendering", "Shaded compositing with the transfer function"),
]


def _update_preset(self, context):
    vol = self.id_data
    mat = vol.materials[0] if len(vol.materials) else None
    vmin = float(vol.get("fabrica_value_min", 0.0))
    vmax = float(vol.get("fabrica_value_max", 1.0))
    if mat is None or tf.RAMP_NODE not in mat.node_tree.nodes:
        mat = tf.ensure_material(vol, self.preset, vmin, vmax)
    else:
        tf.apply_preset(mat, self.preset)
    c, w = tf.preset_window(self.preset, vmin, vmax)
    self["window_center"] = c
    self["window_width"] = w
    _update_window(self, context)


def _update_window(self, context):
    vol = self.id_data
    lo, hi = self.window_center - 0.5 * self.window_width, self.window_center + 0.5 * self.window_width
    for mat in vol.materials:
        if mat and mat.node_tree:
            tf.set_window(mat, lo, hi)


class FabricaVolumeSettings(bpy.types.PropertyGroup):
    enabled: BoolProperty(name="Render with Fabrica", default=True,
                          description="Draw this volume in the Fabrica render engine")
    mode: EnumProperty(name="Mode", items=MODES, default="DVR", description="How rays combine the samples")
    preset: EnumProperty(name="Preset", items=tf.preset_items(), default="LINEAR_GREY", update=_update_preset,
                         description="Reset the transfer function ramp and window to a preset")
    window_center: FloatProperty(name="Level", default=0.5, update=_update_window,
                                 description="Data value (e.g. HU) at the middle of the colour ramp")
    window_width: FloatProperty(name="Window", default=1.0, min=1e-6, update=_update_window,
                                description="Range of data values (e.g. HU) that the colour ramp spans")
    opacity_scale: FloatProperty(name="Opacity", default=1.0, min=0.0, soft_max=4.0,
                                 description="Multiplies the ramp's alpha (opacity per voxel length)")
    shading: BoolProperty(name="Shading", default=True,
                          description="Blinn-Phong lighting with gradient normals (off: emission only)")


class FabricaSceneSettings(bpy.types.PropertyGroup):
    samples_per_voxel: FloatProperty(
        name="Samples per Voxel", default=2.0, min=0.05, max=64.0, soft_max=8.0,
        description="Ray step as a fraction of the voxel size; more is smoother and slower")
    viewport_samples_per_voxel: FloatProperty(
        name="Viewport Samples", default=1.0, min=0.05, max=16.0,
        description="Samples per voxel in the viewport once idle (half of it while navigating)")
    viewport_divider: IntProperty(name="Navigation Downscale", default=2, min=1, max=8,
                                  description="Resolution divider while the view is moving")
    jitter: BoolProperty(name="Jitter", default=True,
                         description="Deterministic per-pixel ray-start offset against wood-grain rings")
    early_termination: FloatProperty(name="Early Termination", default=0.99, min=0.5, max=1.0,
                                     description="Stop a ray once its accumulated opacity exceeds this")
    empty_space_skipping: BoolProperty(name="Empty Space Skipping", default=True,
                                       description="Skip bricks that the transfer function makes transparent")
    ambient: FloatProperty(name="Ambient", default=0.3, min=0.0, max=1.0)
    diffuse: FloatProperty(name="Diffuse", default=0.7, min=0.0, max=2.0)
    specular: FloatProperty(name="Specular", default=0.25, min=0.0, max=2.0)
    shininess: FloatProperty(name="Shininess", default=32.0, min=1.0, max=512.0)
    depth_opacity: FloatProperty(name="Depth Opacity", default=0.5, min=0.01, max=1.0,
                                 description="Accumulated opacity at which the Depth pass records the surface")


_classes = (FabricaVolumeSettings, FabricaSceneSettings)


def register():
    for eff in _effects.ALL:
        bpy.utils.register_class(eff.Settings)
        target = FabricaSceneSettings if getattr(eff, "SCOPE", "volume") == "scene" else FabricaVolumeSettings
        target.__annotations__[eff.NAME] = PointerProperty(type=eff.Settings)
    for c in _classes:
        bpy.utils.register_class(c)
    bpy.types.Volume.fabrica = PointerProperty(type=FabricaVolumeSettings)
    bpy.types.Scene.fabrica = PointerProperty(type=FabricaSceneSettings)


def unregister():
    del bpy.types.Scene.fabrica
    del bpy.types.Volume.fabrica
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)
    for eff in reversed(_effects.ALL):
        bpy.utils.unregister_class(eff.Settings)
