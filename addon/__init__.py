"""Fabrica core: data model, readers, VDB I/O, render engine, effects. Registered by the package root."""
from . import caches, colour, compositing, hierarchy, props, region_grow, render  # noqa: F401 (public submodules)

_modules = (props, render, caches)  # caches: the preferences and the clean-on-save handler


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
