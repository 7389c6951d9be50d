"""Fabrica operators (import, clipping, extrusion). Each module has register()/unregister()."""
from ..addon import registrar
from . import caches, color_sphere, compositing, import_volume, xsection

# xsection: clipping planes, Extrude Structure (ch. 7); caches: clean, re-import, foreign volumes
register, unregister = registrar((import_volume, color_sphere, xsection, compositing, caches))
