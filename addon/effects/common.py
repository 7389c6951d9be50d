"""What the effect modules share on their Blender side (one place instead of a copy in each).

``bpy`` and the property constructors their Settings use, or None outside Blender: an effect's numpy reference
needs neither, only its settings and its panel section do (an effect declares its Settings under
``if bpy is not None:``).

The panel helpers ``section`` / ``toggled`` / ``TOGGLE`` are the core's (render/panel.py), re-exported here.
"""

try:
    import bpy
    from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, FloatVectorProperty,
                           IntProperty, IntVectorProperty, PointerProperty, StringProperty)
except ImportError:  # pragma: no cover
    bpy = None
    BoolProperty = CollectionProperty = EnumProperty = FloatProperty = FloatVectorProperty = None
    IntProperty = IntVectorProperty = PointerProperty = StringProperty = None

from ..render.panel import TOGGLE, section, toggled  # noqa: E402,F401
