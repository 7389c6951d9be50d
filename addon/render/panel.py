"""The building blocks of a panel section (the core's render/ui.py and every effect's ``draw(layout, settings)``):
the decorator ``section`` (the box headed by the effect's on/off toggle) and ``toggled`` (a toggle over the
properties it switches, greyed while it is off). tests/test_ui.py reads the property names passed to them."""
import functools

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
