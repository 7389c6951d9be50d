"""Rendering: description (desc), bpy snapshot, GPU ray caster, numpy reference, the RenderEngine, UI."""
from . import desc, engine, reference, snapshot, ui  # noqa: F401 (public submodules)


def _at_exit():
    # GPU objects must be freed while Blender's GPU backend still exists: freeing the module-level caches
    # during interpreter teardown crashed batch renders at exit (SIGSEGV after the frames were written).
    from . import gpu_raycast
    gpu_raycast.release()


def register():
    import atexit
    atexit.register(_at_exit)
    engine.register()
    ui.register()


def unregister():
    import atexit
    atexit.unregister(_at_exit)
    _at_exit()
    ui.unregister()
    engine.unregister()
