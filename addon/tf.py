"""Transfer functions: Blender's ColorRamp node is the editor; window/level maps data units onto the ramp.

The volume's material holds a node chain that Cycles/EEVEE can render too:
    Attribute("density") -> Map Range(window) -> ColorRamp("Fabrica TF") -> Principled Volume
Fabrica samples the same ColorRamp into a LUT (``lut_from_ramp``) with Blender's own ``evaluate`` so that every
interpolation mode is honoured. Ramp colours are scene-linear; alpha is the opacity per voxel-length step.
"""
from __future__ import annotations

import numpy as np

LUT_SIZE = 256
RAMP_NODE = "Fabrica TF"
MAP_NODE = "Fabrica Window"

# name: (label, description, window centre, window width, [(position, (r, g, b, a)), ...]) in data units
PRESETS = {
    "CT_BONE": ("CT Bone", "Bone only: soft tissue transparent", 700.0, 1800.0, [
        (0.00, (0.0, 0.0, 0.0, 0.0)),
        (0.32, (0.55, 0.25, 0.12, 0.0)),
        (0.40, (0.85, 0.62, 0.42, 0.35)),
        (0.60, (0.95, 0.88, 0.75, 0.85)),
        (1.00, (1.00, 1.00, 0.95, 1.0)),
    ]),
    "CT_SKIN_BONE": ("CT Skin + Bone", "Faint skin and soft tissue over opaque bone", 300.0, 2400.0, [
        (0.00, (0.0, 0.0, 0.0, 0.0)),
        (0.27, (0.75, 0.45, 0.35, 0.0)),
        (0.31, (0.88, 0.60, 0.50, 0.008)),
        (0.42, (0.85, 0.55, 0.45, 0.008)),
        (0.47, (0.90, 0.80, 0.65, 0.0)),
        (0.53, (0.95, 0.88, 0.75, 0.55)),
        (0.65, (1.00, 0.95, 0.85, 0.9)),
        (1.00, (1.00, 1.00, 0.95, 1.0)),
    ]),
    "CT_ANGIO": ("CT Angiography", "Contrast-filled vessels red, bone ivory", 350.0, 900.0, [
        (0.00, (0.0, 0.0, 0.0, 0.0)),
        (0.25, (0.5, 0.05, 0.02, 0.0)),
        (0.35, (0.85, 0.12, 0.08, 0.5)),
        (0.60, (0.95, 0.35, 0.25, 0.8)),
        (0.85, (0.95, 0.90, 0.80, 0.9)),
        (1.00, (1.00, 1.00, 0.95, 1.0)),
    ]),
    # MR intensities have no physical unit: the window spans the scan's own range (None), the stops do the rest
    "MRI_T1_HEAD": ("MRI T1 Head", "Grey/white matter of a T1 head, scalp faint; window over the scan's range", None, None, [
        (0.00, (0.0, 0.0, 0.0, 0.0)),
        (0.20, (0.45, 0.30, 0.25, 0.0)),
        (0.35, (0.70, 0.55, 0.50, 0.05)),
        (0.60, (0.85, 0.75, 0.70, 0.4)),
        (1.00, (1.00, 0.97, 0.92, 0.9)),
    ]),
    "LINEAR_GREY": ("Linear Grey", "Linear ramp over the full range", None, None, [
        (0.00, (0.0, 0.0, 0.0, 0.0)),
        (1.00, (1.0, 1.0, 1.0, 1.0)),
    ]),
}


def preset_items():
    return [(k, v[0], v[1]) for k, v in PRESETS.items()]


def preset_for_modality(modality: str) -> str:
    m = (modality or "").upper()
    if m == "CT":
        return "CT_SKIN_BONE"
    if m in ("MR", "MRI"):
        return "MRI_T1_HEAD"
    return "LINEAR_GREY"


def preset_window(key, vmin, vmax):
    _, _, c, w, _ = PRESETS[key]
    if c is None:
        c, w = 0.5 * (vmin + vmax), max(vmax - vmin, 1e-6)
    return float(c), float(w)


def ensure_material(vol_data, preset_key, vmin, vmax):
    """Create (or reset) the TF material of a Volume datablock. Returns the material."""
    import bpy
    if preset_key not in PRESETS:
        from .errors import FabricaError
        raise FabricaError(f"unknown transfer-function preset '{preset_key}' (choose from {', '.join(PRESETS)})")
    # always a new material: one of the same name may belong to something else (Blender renames it .001)
    mat = bpy.data.materials.new(f"Fabrica TF {vol_data.name}")
    nt = mat.node_tree
    if nt is None:
        mat.use_nodes = True
        nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    out.location = (600, 0)
    attr = nt.nodes.new("ShaderNodeAttribute")
    attr.attribute_name = "density"
    attr.location = (-600, 0)
    mr = nt.nodes.new("ShaderNodeMapRange")
    mr.name = mr.label = MAP_NODE
    mr.clamp = True
    mr.location = (-400, 0)
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    ramp.name = ramp.label = RAMP_NODE
    ramp.location = (-200, 0)
    pv = nt.nodes.new("ShaderNodeVolumePrincipled")
    pv.location = (200, 0)
    nt.links.new(attr.outputs["Fac"], mr.inputs["Value"])
    nt.links.new(mr.outputs["Result"], ramp.inputs["Fac"])
    nt.links.new(ramp.outputs["Color"], pv.inputs["Color"])
    nt.links.new(ramp.outputs["Alpha"], pv.inputs["Density"])
    nt.links.new(pv.outputs["Volume"], out.inputs["Volume"])
    apply_preset(mat, preset_key)
    slots = [i for i, m in enumerate(vol_data.materials) if m and m.node_tree and RAMP_NODE in m.node_tree.nodes]
    if slots:
        vol_data.materials[slots[0]] = mat  # replace the old TF material
    else:  # a new slot: a foreign volume's own material (smoke shading for Cycles/EEVEE) stays first
        vol_data.materials.append(mat)
    return mat


def apply_preset(mat, preset_key):
    ramp = mat.node_tree.nodes[RAMP_NODE].color_ramp
    stops = PRESETS[preset_key][4]
    els = ramp.elements
    while len(els) > 1:
        els.remove(els[-1])
    els[0].position = stops[0][0]
    els[0].color = stops[0][1]
    for pos, col in stops[1:]:
        e = els.new(pos)
        e.color = col
    ramp.interpolation = "LINEAR"


def set_window(mat, lo, hi):
    mr = mat.node_tree.nodes.get(MAP_NODE)
    if mr is not None:
        mr.inputs["From Min"].default_value = lo
        mr.inputs["From Max"].default_value = hi


def find_material(vol_data):
    """The volume's Fabrica TF material (in any slot) or None."""
    for mat in vol_data.materials:
        if mat and mat.node_tree and RAMP_NODE in mat.node_tree.nodes:
            return mat
    return None


def find_ramp(vol_data):
    for mat in vol_data.materials:
        if mat and mat.node_tree and RAMP_NODE in mat.node_tree.nodes:
            return mat.node_tree.nodes[RAMP_NODE].color_ramp
    return None


def lut_from_ramp(ramp, n=LUT_SIZE) -> np.ndarray:
    """Sample a ColorRamp at n evenly spaced positions 0..1 (inclusive). Returns float64 (n, 4) RGBA."""
    xs = np.linspace(0.0, 1.0, n)
    return np.array([tuple(ramp.evaluate(float(x))) for x in xs], dtype=np.float64)


def lut_from_stops(stops, n=LUT_SIZE) -> np.ndarray:
    """Linear interpolation of (position, rgba) stops, for tests and scripts without a material."""
    pos = np.array([s[0] for s in stops], dtype=np.float64)
    col = np.array([s[1] for s in stops], dtype=np.float64)
    xs = np.linspace(0.0, 1.0, n)
    return np.stack([np.interp(xs, pos, col[:, c]) for c in range(4)], axis=1)
