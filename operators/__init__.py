"""Fabrica operators (import, clipping, extrusion). Each module has register()/unregister()."""
from . import caches, color_sphere, import_volume, xsection

_modules = (import_volume, color_sphere, xsection, caches)  # caches: clean, re-import, foreign volumes  # xsection: clipping planes, Extrude Structure (ch. 7)


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
