"""Fabrica core: data model, readers, VDB I/O, render engine, effects. Registered by the package root."""
from . import props, render

_modules = (props, render)


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
