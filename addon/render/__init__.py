"""Rendering: description (desc), bpy snapshot, GPU ray caster, numpy reference, the RenderEngine, UI."""


def _at_exit():
    # GPU objects must be freed while Blender's GPU backend still exists: freeing the module-level caches
    # during interpreter teardown crashed batch renders at exit (SIGSEGV after the frames were written).
    from . import gpu_util
    gpu_util.release()


def register():
    import atexit
    from . import desc, engine, reference, snapshot, ui  # noqa: F401 (public submodules, loaded once the package is)
    atexit.register(_at_exit)
    engine.register()
    ui.register()


def unregister():
    import atexit
    atexit.unregister(_at_exit)
    _at_exit()
    from . import engine, ui
    ui.unregister()
    engine.unregister()
