"""Fabrica operators (import, clipping, extrusion). Each module has register()/unregister()."""
from . import color_sphere, compositing, import_volume, xsection

_modules = (import_volume, color_sphere, xsection, compositing)  # xsection: clipping planes, Extrude Structure


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
