"""Cache and foreign-volume operators: Clean Unused Caches, Re-import from Source, Render a foreign volume."""
import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from ..addon import caches, importer
from ..addon.errors import FabricaError


def _volume(context, name):
    if name:
        return bpy.data.volumes.get(name)
    vol = getattr(context, "volume", None)
    if vol is None:
        obj = getattr(context, "object", None) or getattr(context, "active_object", None)
        vol = obj.data if obj is not None and obj.type == "VOLUME" else None
    return vol


def _mib(n):
    return f"{n / 2 ** 20:.1f} MiB"


class FABRICA_OT_clean_caches(bpy.types.Operator):
    """Remove Fabrica's .vdb caches that no volume of this file uses (deleted or undone imports)"""
    bl_idname = "fabrica.clean_caches"
    bl_label = "Clean Unused Fabrica Caches"
    bl_options = {"REGISTER"}

    scope: EnumProperty(name="Which", default="SESSION", items=[
        ("SESSION", "Written in This Session", "Only the caches this Blender session wrote (safe: no other .blend "
                                               "can use them unless saved with them)"),
        ("FOLDER", "All in //fabrica_cache", "Also every unused cache in this file's //fabrica_cache folder "
                                             "(other .blend files saved in the same folder lose theirs)")])

    def invoke(self, context, event):
        if self.scope == "FOLDER":
            return context.window_manager.invoke_confirm(self, event)
        return self.execute(context)

    def execute(self, context):
        n, freed, errors = caches.clean(self.scope)
        for e in errors:
            self.report({"WARNING"}, f"Fabrica could not remove a cache: {e}")
        self.report({"INFO"}, f"Removed {n} unused Fabrica cache file{'s' if n != 1 else ''} ({_mib(freed)})"
                    if n else "No unused Fabrica caches")
        return {"FINISHED"}


class _VolumeOperator:
    """An operator on one volume datablock: the one its ``volume`` names, else the context's (``_volume``); without
    one it reports "<what>: no volume given and none is active". ``run(context, vol)`` does the work."""
    bl_options = {"REGISTER", "UNDO"}
    what = ""

    volume: StringProperty(name="Volume", default="", description="Volume datablock (empty: the active one)")

    def execute(self, context):
        vol = _volume(context, self.volume)
        if vol is None:
            self.report({"ERROR"}, f"{self.what}: no volume given and none is active")
            return {"CANCELLED"}
        return self.run(context, vol)


class FABRICA_OT_reimport_volume(_VolumeOperator, bpy.types.Operator):
    """Rebuild this volume's cache from its source scan with the options it was imported with (the transfer
    function, window and settings stay)"""
    bl_idname = "fabrica.reimport_volume"
    bl_label = "Re-import from Source"
    what = "Re-import"

    def run(self, context, vol):
        try:
            warnings = importer.reimport(context, vol)
        except (FabricaError, OSError) as e:
            msg = str(e) if isinstance(e, FabricaError) else \
                f"Fabrica could not write the volume cache: {e.strerror or e} ({e.filename or importer.cache_dir()})"
            self.report({"ERROR"}, msg)
            return {"CANCELLED"}
        for w in warnings:
            self.report({"WARNING"}, w)
        self.report({"INFO"}, f"Re-imported '{vol.name}' from {importer.stored_options(vol)['path']}")
        return {"FINISHED"}


class FABRICA_OT_use_foreign_volume(_VolumeOperator, bpy.types.Operator):
    """Draw this volume (it has no Fabrica metadata: a simulation cache or another tool's VDB) with Fabrica: reads
    its float grid and adds a transfer function over its values (its own material stays for Cycles/EEVEE)"""
    bl_idname = "fabrica.use_foreign_volume"
    bl_label = "Render with Fabrica"
    what = "Render with Fabrica"

    def run(self, context, vol):
        try:
            lo, hi = importer.use_foreign(vol, context.scene.frame_current)
        except FabricaError as e:
            self.report({"ERROR"}, str(e))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Fabrica draws '{vol.name}' (values {lo:g} .. {hi:g})")
        return {"FINISHED"}


class FabricaPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__.rsplit(".", 1)[0]  # the extension's package (bl_ext.<repo>.fabrica)
    clean_caches_on_save: BoolProperty(
        name="Clean Caches on Save", default=False,
        description="After saving, remove the .vdb caches this session wrote that no volume uses any more "
                    "(deleted or undone imports)")

    def draw(self, context):
        self.layout.prop(self, "clean_caches_on_save")


def menu_cleanup(self, context):
    self.layout.operator(FABRICA_OT_clean_caches.bl_idname, text="Unused Fabrica Caches")


_classes = (FabricaPreferences, FABRICA_OT_clean_caches, FABRICA_OT_reimport_volume, FABRICA_OT_use_foreign_volume)


def register():
    for c in _classes:
        bpy.utils.register_class(c)
    menu = getattr(bpy.types, "TOPBAR_MT_file_cleanup", None)
    if menu is not None:
        menu.append(menu_cleanup)


def unregister():
    menu = getattr(bpy.types, "TOPBAR_MT_file_cleanup", None)
    if menu is not None:
        menu.remove(menu_cleanup)
    for c in reversed(_classes):
        bpy.utils.unregister_class(c)

