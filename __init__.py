"""Fabrica: illustrative medical volume rendering for Blender (extension package root)."""
from . import addon, operators


def register():
    addon.register()
    operators.register()


def unregister():
    operators.unregister()
    addon.unregister()
