"""Fabrica operators (import, clipping, extrusion). Each module has register()/unregister()."""
from . import caches, color_sphere, compositing, import_volume, xsection

# xsection: clipping planes, Extrude Structure (ch. 7); caches: clean, re-import, foreign volumes
_modules = (import_volume, color_sphere, xsection, compositing, caches)


def register():
    for m in _modules:
        m.register()


def unregister():
    for m in reversed(_modules):
        m.unregister()
