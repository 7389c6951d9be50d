"""Fabrica core: data model, readers, VDB I/O, render engine, effects. Registered by the package root."""
from . import caches, colour, compositing, hierarchy, props, render  # noqa: F401 (public submodules)


def registrar(modules):
    """(register, unregister) of a package made of ``modules`` (each with its own register()/unregister()):
    register them in order, unregister them in the reverse order."""
    def register():
        for m in modules:
            m.register()

    def unregister():
        for m in reversed(modules):
            m.unregister()
    return register, unregister


# caches: the preferences and the clean-on-save handler
register, unregister = registrar((props, render, caches))
