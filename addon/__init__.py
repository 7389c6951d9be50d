"""Fabrica core: data model, readers, VDB I/O, render engine, effects. Registered by the package root."""
from . import colour, compositing, hierarchy, props, region_grow, render  # noqa: F401 (public submodules)

_modules = (props, render)


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
