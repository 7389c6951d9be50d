"""UI panels cannot be drawn headless (no window, no UILayout), so check what a draw call would need:
every property a panel shows exists on the settings it is read from, and the panels are registered for
the Fabrica engine only."""
import ast
import inspect

import bpy
import numpy as np
import pytest


def _props_used(fn):
    """(owner variable, property name) of every `x.prop(owner, "name")` call in fn's source, of every call of the
    panel helper `toggled(layout, owner, "flag", "name", ...)` (addon/effects/common.py: its names) and, for a draw
    decorated with `@section`, the section's toggle (on the draw's settings argument)."""
    tree = ast.parse(inspect.getsource(fn).strip() if not inspect.getsource(fn).startswith(" ")
                     else "if True:\n" + inspect.getsource(fn))
    out = []
    if hasattr(fn, "toggle"):  # @section drew the box and its toggle
        out.append((list(inspect.signature(fn).parameters)[1], fn.toggle))
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "prop" and len(node.args) >= 2:
            owner, name = node.args[0], node.args[1]
            if isinstance(owner, ast.Name) and isinstance(name, ast.Constant):
                out.append((owner.id, name.value))
        elif (isinstance(node, ast.Call) and getattr(node.func, "id", "") == "toggled" and len(node.args) >= 3
              and isinstance(node.args[1], ast.Name)):
            out.extend((node.args[1].id, a.value) for a in node.args[2:] if isinstance(a, ast.Constant))
    return out


def test_panel_properties_exist(fab):
    R = fab.addon.render
    scene_rna = bpy.types.Scene.bl_rna.properties["fabrica"].fixed_type.bl_rna.properties
    vol_rna = bpy.types.Volume.bl_rna.properties["fabrica"].fixed_type.bl_rna.properties
    used = _props_used(R.ui.FABRICA_PT_render.draw) + _props_used(R.ui.FABRICA_PT_volume.draw)
    lab_rna = vol_rna["labels"].fixed_type.bl_rna.properties
    for fn in (R.ui.FABRICA_UL_labels.draw_item, R.ui.FABRICA_PT_volume_labels.draw):
        for owner, name in _props_used(fn):
            assert name in lab_rna or name in vol_rna, f"labels UI shows {owner}.{name}, which does not exist"
    assert len(used) > 20
    for owner, name in used:
        rna = scene_rna if owner == "s" else vol_rna
        assert name in rna, f"panel shows {owner}.{name}, which does not exist"
    for eff in [e for e in fab.addon.effects.ALL if not getattr(e, "INTERNAL", False)]:
        parent = scene_rna if getattr(eff, "SCOPE", "volume") == "scene" else vol_rna
        eff_rna = parent[eff.NAME].fixed_type.bl_rna.properties
        for owner, name in _props_used(eff.draw):
            assert name in eff_rna, f"{eff.NAME} panel shows {name}, which does not exist"


@pytest.mark.parametrize("panel", ["FABRICA_PT_render", "FABRICA_PT_volume", "FABRICA_PT_volume_info",
                                   "FABRICA_PT_volume_labels"])
def test_panels_show_only_with_the_fabrica_engine(fab, tmp_path, panel):
    """Each panel's poll: shown for the Fabrica engine (with a volume in the context for the volume panels;
    the structures list only when the volume has labels), hidden for other engines."""
    from types import SimpleNamespace as NS
    from helpers import add_volume
    from samples import phantoms
    hu, labels, aff, _ = phantoms.torso(16)
    with_labels = add_volume(fab, hu.astype(np.float32), aff, tmp_path, name="lab", labels=labels.astype(np.int32))
    plain = add_volume(fab, hu.astype(np.float32), aff, tmp_path, name="plain")
    cls = getattr(bpy.types, panel)
    for engine in ("CYCLES", "BLENDER_EEVEE_NEXT", "BLENDER_WORKBENCH"):
        assert not cls.poll(NS(engine=engine, volume=with_labels.data, scene=bpy.context.scene))
    assert cls.poll(NS(engine="FABRICA", volume=with_labels.data, scene=bpy.context.scene))
    if panel != "FABRICA_PT_render":
        assert not cls.poll(NS(engine="FABRICA", volume=None, scene=bpy.context.scene))
    if panel == "FABRICA_PT_volume_labels":
        assert not cls.poll(NS(engine="FABRICA", volume=plain.data, scene=bpy.context.scene))


def test_import_menu_entry(fab):
    assert fab.operators.import_volume.menu_import in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()
