"""What the effect modules share on their Blender side (one place instead of a copy in each).

``bpy`` and the property constructors their Settings use, or None outside Blender: an effect's numpy reference
needs neither, only its settings and its panel section do (an effect declares its Settings under
``if bpy is not None:``).

The building blocks of an effect's panel section ``draw(layout, settings)`` (render/ui.py calls it):
the decorator ``section`` (the box headed by the effect's on/off toggle) and ``toggled`` (a toggle over the
properties it switches, greyed while it is off). tests/test_ui.py reads the property names passed to them.
"""
import functools

try:
    import bpy
    from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, FloatVectorProperty,
                           IntProperty, IntVectorProperty, PointerProperty, StringProperty)
except ImportError:  # pragma: no cover
    bpy = None
    BoolProperty = CollectionProperty = EnumProperty = FloatProperty = FloatVectorProperty = None
    IntProperty = IntVectorProperty = PointerProperty = StringProperty = None

TOGGLE = "enabled"  # every effect's on/off property (effects.<name>.enabled(settings) reads it too)


def section(draw):
    """Decorator of an effect's ``draw(layout, settings)``: the section is a box headed by the effect's on/off
    property ``enabled``; while it is on, the decorated ``draw(box, settings)`` draws the rest into the box."""
    @functools.wraps(draw)
    def draw_section(layout, settings):
        box = layout.box()
        box.prop(settings, TOGGLE)
        if getattr(settings, TOGGLE):
            draw(box, settings)
    draw_section.toggle = TOGGLE  # read by tests/test_ui.py (the properties a panel shows exist)
    return draw_section


def toggled(layout, owner, flag, *names):
    """An aligned column: the boolean ``owner.flag`` over the properties ``names`` it switches on, which are greyed
    while it is off. Returns the column of those properties (for rows the caller adds)."""
    col = layout.column(align=True)
    col.prop(owner, flag)
    sub = col.column(align=True)
    sub.active = getattr(owner, flag)
    for name in names:
        sub.prop(owner, name)
    return sub
