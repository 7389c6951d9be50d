"""Rendering: description (desc), bpy snapshot, GPU ray caster, numpy reference, the RenderEngine, UI."""
from . import desc, engine, reference, snapshot, ui  # noqa: F401 (public submodules)


def register():
    engine.register()
    ui.register()


def unregister():
    ui.unregister()
    engine.unregister()
