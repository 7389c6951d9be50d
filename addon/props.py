"""Fabrica's Blender properties: scene-wide render settings and per-volume settings (TF, window, mode).

Effects add their own property groups (see addon/effects/__init__.py): each is registered first and attached
to FabricaVolumeSettings / FabricaSceneSettings as a PointerProperty named after the effect.
"""
import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, FloatVectorProperty,
                       IntProperty, PointerProperty, StringProperty)

from . import tf
from . import effects as _effects
from .render.modes import MODE_ITEMS

MODES = list(MODE_ITEMS)  # the one list of render modes is render/modes.py's

SPHERE_PRESETS = [
    ("RED_BLUE", "Red-Blue", "Front red, back blue"),
    ("ORANGE_CYAN", "Orange-Cyan", "Front orange, back cyan"),
    ("MAGENTA_GREEN", "Magenta-Green", "Front magenta, back green"),
    ("CB_SAFE", "Colour-Blind Safe", "Okabe-Ito orange (front) and blue (back)"),
]


def _update_sphere_preset(self, context):
    from .render.modes import SPHERE_PRESETS as P
    front, back = P[self.sphere_preset]
    self["sphere_front"] = front
    self["sphere_back"] = back
    _update_sphere_colours(self, context)


def _update_sphere_colours(self, context):
    obj = self.sphere_object
    if obj is not None and obj.type == "MESH":
        from .sphere import paint_sphere
        paint_sphere(obj, self.sphere_front, self.sphere_back)


def _update_preset(self, context):
    vol = self.id_data
    mat = tf.find_material(vol)  # any slot: a foreign volume keeps its own material in the first one
    vmin = float(vol.get("fabrica_value_min", 0.0))
    vmax = float(vol.get("fabrica_value_max", 1.0))
    if mat is None:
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


class FabricaLabel(bpy.types.PropertyGroup):
    """One structure of the volume's label (segmentation) volume: the core's per-label table row source."""
    label_id: IntProperty(name="Id", default=0, min=0, max=65535, description="Label id in the label volume")
    name: StringProperty(name="Name", default="", description="Name of the structure")
    visible: BoolProperty(name="Visible", default=True, description="Draw this structure (every render mode)")
    use_color: BoolProperty(name="Own Colour", default=False,
                            description="Replace the transfer function's colour on this structure (DVR)")
    color: FloatVectorProperty(name="Colour", subtype="COLOR", size=3, default=(0.8, 0.8, 0.8), min=0.0,
                               soft_max=1.0, description="The structure's colour")
    color_weight: FloatProperty(name="Weight", default=1.0, min=0.0, max=1.0, subtype="FACTOR",
                                description="How much of the TF colour the structure's colour replaces")
    priority: IntProperty(name="On Top", default=0,
                          description="Where structures overlap (a voxel in several segments, e.g. Slicer's layers), "
                                      "the one with the higher value is drawn there, in every effect; a hidden "
                                      "structure gives way to the next. Import: the smaller structure on top")
    voxels: IntProperty(name="Voxels", default=0, min=0, description="Voxels of the structure (at import)")


class FabricaVolumeSettings(bpy.types.PropertyGroup):
    enabled: BoolProperty(name="Render with Fabrica", default=True,
                          description="Draw this volume in the Fabrica render engine")
    # Volumes Fabrica did not import (smoke/fire caches, other tools' VDBs) are foreign: not drawn unless this
    # is on (readback.renders). Operator fabrica.use_foreign_volume turns it on with a window over the data.
    use_foreign: BoolProperty(name="Render with Fabrica", default=False,
                              description="This volume has no Fabrica metadata (a simulation cache or another "
                                          "tool's VDB): draw its float grid in the Fabrica render engine anyway")
    grid: StringProperty(name="Grid", default="",
                         description="Float grid of a foreign volume to draw (empty: 'density', else the first "
                                     "float grid)")
    opacity_reference: FloatProperty(
        name="Opacity per", default=0.0, min=0.0, soft_max=10.0, precision=3,
        description="Length of tissue (mm) that the ramp's opacity is for; 0 = the scan's smallest voxel spacing. "
                    "Opacity is corrected for the physical length of every ray step, so anisotropic scans look "
                    "the same from every direction")
    labels: CollectionProperty(type=FabricaLabel, description="Structures of the label volume")
    labels_index: IntProperty(default=0)
    mode: EnumProperty(name="Mode", items=MODES, default="DVR", description="How rays combine the samples")
    preset: EnumProperty(name="Preset", items=tf.preset_items(), default="LINEAR_GREY", update=_update_preset,
                         description="Reset the transfer function ramp and window to a preset")
    window_center: FloatProperty(name="Level", default=0.5, update=_update_window,
                                 description="Data value (e.g. HU) at the middle of the colour ramp")
    window_width: FloatProperty(name="Window", default=1.0, min=1e-6, update=_update_window,
                                description="Range of data values (e.g. HU) that the colour ramp spans")
    opacity_scale: FloatProperty(name="Opacity", default=1.0, min=0.0, soft_max=4.0,
                                 description="Multiplies the ramp's alpha (opacity per 'Opacity per' length)")
    shading: BoolProperty(name="Shading", default=True,
                          description="Blinn-Phong lighting with gradient normals (off: emission only)")
    mip_colormap: BoolProperty(name="Colour Map", default=False,
                               description="MIP family: colour the intensity with the ramp's colours (off: grey)")
    lmip_threshold: FloatProperty(name="LMIP Threshold", default=0.5, min=0.0, max=1.0, subtype="FACTOR",
                                  description="Fraction of the window a local maximum must reach to stop the ray")
    mida_gamma: FloatProperty(name="MIDA Gamma", default=0.0, min=-1.0, max=1.0,
                              description="-1 DVR (unshaded), 0 MIDA, +1 MIP")
    demip_weight: FloatProperty(name="Depth Weight", default=0.15, min=0.0, max=1.0, subtype="FACTOR",
                                description="DeMIP d_w: how strongly near structures are lightened (0 = MIP)")
    demip_material_threshold: FloatProperty(
        name="Material Threshold", default=0.1, min=0.0, max=1.0,
        description="Largest ramp RGBA difference at which two samples count as the same material")
    sphere_weight: FloatProperty(name="Sphere Weight", default=0.35, min=0.0, max=1.0, subtype="FACTOR",
                                 description="How strongly the colour sphere tints DeMIP")
    sphere_preset: EnumProperty(name="Sphere Colours", items=SPHERE_PRESETS, default="RED_BLUE",
                                update=_update_sphere_preset, description="Front/back colour pair")
    sphere_front: FloatVectorProperty(name="Front", subtype="COLOR", size=3, min=0.0, max=1.0,
                                      default=(1.0, 0.05, 0.03), update=_update_sphere_colours,
                                      description="Colour of structures in front of the volume's centre")
    sphere_back: FloatVectorProperty(name="Back", subtype="COLOR", size=3, min=0.0, max=1.0,
                                     default=(0.03, 0.12, 1.0), update=_update_sphere_colours,
                                     description="Colour of structures behind the volume's centre")
    sphere_object: PointerProperty(name="Sphere", type=bpy.types.Object, update=_update_sphere_colours,
                                   description="Object whose rotation orients the colour sphere "
                                               "(empty: front = towards the camera)")
    sphere_legend: BoolProperty(name="Legend", default=False,
                                description="Draw the colour sphere, oriented like the volume's, in a corner of "
                                            "the image so its colours can be read")
    sphere_legend_corner: EnumProperty(name="Legend Corner", default="BOTTOM_RIGHT", items=[
        ("BOTTOM_LEFT", "Bottom Left", ""), ("BOTTOM_RIGHT", "Bottom Right", ""),
        ("TOP_LEFT", "Top Left", ""), ("TOP_RIGHT", "Top Right", "")],
        description="Image corner of the legend sphere")
    sphere_legend_size: FloatProperty(name="Legend Size", default=0.2, min=0.02, max=1.0, subtype="FACTOR",
                                      description="Legend diameter as a fraction of the image's shorter side")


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
    gradients: EnumProperty(name="Gradients", default="AUTO", items=[
        ("AUTO", "Auto", "Precomputed up to 256^3 voxels (128 MiB of RGBA16F); larger volumes: after the first frame"),
        ("PRECOMPUTED", "Precomputed", "An RGBA16F gradient volume (8 bytes per voxel), built before the first frame: "
                                       "1 texture fetch per shaded sample"),
        ("ON_THE_FLY", "On the Fly", "Six density fetches per shaded sample, no extra memory"),
        ("AFTER_FIRST", "After the First Frame", "On the fly in a volume's first frame, so it comes fast; the RGBA16F "
                                                 "volume is built before the next frame (F12) or the next settled "
                                                 "viewport frame, where memory allows, and used from then on")],
        description="Where the shading normals come from (the same central differences either way)")
    depth_opacity: FloatProperty(name="Depth Opacity", default=0.5, min=0.01, max=1.0,
                                 description="Accumulated opacity at which the Depth pass records the surface")


_classes = (FabricaLabel, FabricaVolumeSettings, FabricaSceneSettings)


def _tag(self, context):
    """Mark the owning datablock changed, so the depsgraph re-evaluates it: without this a property set from a
    script stays invisible to the evaluated copy that renders and the viewport read."""
    self.id_data.update_tag()


_tag.tags = True


def tag_on_update(cls):
    """Give every property of a PropertyGroup class an update callback that tags its datablock (keeping any
    update callback it already has). Called before registering the class."""
    import sys
    for name, prop in list(cls.__annotations__.items()):
        if isinstance(prop, str):  # a module with `from __future__ import annotations` (the effects): evaluate
            prop = eval(prop, vars(sys.modules[cls.__module__]))  # noqa: S307 - our own property declarations
            cls.__annotations__[name] = prop
        fn, kw = getattr(prop, "function", None), getattr(prop, "keywords", None)
        if (fn is None or kw is None or fn in (PointerProperty, CollectionProperty)
                or getattr(kw.get("update"), "tags", False)):
            continue
        own = kw.get("update")
        cls.__annotations__[name] = fn(**dict(kw, update=_tag if own is None else _chain(own)))
    return cls


def _chain(own):
    def update(self, context):  # Blender requires exactly (self, context)
        own(self, context)
        _tag(self, context)
    update.tags = True
    return update


def register():
    for eff in _effects.user_effects():
        for c in eff.CLASSES:  # an effect's own property groups, nested in its Settings
            bpy.utils.register_class(tag_on_update(c))
        bpy.utils.register_class(tag_on_update(eff.Settings))
        target = FabricaSceneSettings if eff.SCOPE == "scene" else FabricaVolumeSettings
        target.__annotations__[eff.NAME] = PointerProperty(type=eff.Settings)
    for c in _classes:
        bpy.utils.register_class(tag_on_update(c))
    bpy.types.Volume.fabrica = PointerProperty(type=FabricaVolumeSettings)
    bpy.types.Scene.fabrica = PointerProperty(type=FabricaSceneSettings)


def unregister():
    del bpy.types.Scene.fabrica
    del bpy.types.Volume.fabrica
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)
    for eff in reversed(_effects.user_effects()):
        bpy.utils.unregister_class(eff.Settings)
        for c in reversed(eff.CLASSES):
            bpy.utils.unregister_class(c)
