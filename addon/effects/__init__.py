"""Effects that plug into the ray-march core. Each effect module has the same small shape:

    NAME      short identifier (also the property name and the GLSL include gpu_shaders/effects/<NAME>.glsl)
    SCOPE     'volume' or 'scene': where its Settings PropertyGroup is attached (props.py)
    Settings  bpy PropertyGroup with its user controls (thesis values as defaults)
    enabled(settings) -> bool, plain(settings) -> dict   read by render/snapshot.py into the SceneDesc
    draw(layout, settings)                               its panel section (render/ui.py)
    release()                                            optional: drop GPU objects it keeps (at exit)

Ray-march effects (DSAT, VOM pass 1), wired generically by render/gpu_raycast.py and render/reference.py:
    DEFINE    the define that marks the effect as compiled into a variant (e.g. "USE_DSAT"); defines(plain)
    MODES     render modes it applies to (default ("DVR",): the hooks exist only there)
    SAMPLERS  [(sampler type, name)], given slots 4, 5, ... (0-3 are the core's) in the order of ALL
    PUSH      [(type, name)] its push constants (keep them small; the core's uniforms are a UBO)
    OUTPUTS   [(GLSL type, fragment output name, texture format)]: extra ray-march outputs (colour slots 2, 3,
              ...), read back per volume into extras[name] (gpu_raycast.render_item(..., extras=dict))
    variant_resources(attr, defines)   optional: SAMPLERS/PUSH/OUTPUTS that only some variants use
    bind(shader, item, plain, set_uniform, texture_cache)      uniforms + samplers for one draw
    reference_shade(item, plain, col, p, alpha) -> col         numpy version of its FAB_HOOK_SHADE
    reference_begin(..., geometry) / reference_composited(..., p, a) / reference_end
                                        numpy version of its FAB_HOOK_COMPOSITED outputs
Screen-space effects (VOM) also provide:
    post_gpu(desc, view, plain, rgba, depth, extras) -> rgba        post pass on the composited image (frame.py)
    post_reference(desc, view, plain, rgba, depth, extras) -> rgba  the same in numpy (reference.render)
Their plain settings are in SceneDesc.effects and, for the ray-march part, copied into every item's effects.
Per-volume post passes of render modes (the colour-sphere legend) come from render/modes.post_passes(item).

The list below is the registry; an effect not listed is not compiled, built or shown.
"""
from . import dsat, vom

ALL = (dsat, vom)


def active(item):
    """The effects enabled on a VolumeItem that apply to its render mode: [(module, plain settings)].

    Both the GPU path (variant defines, samplers, binding) and the numpy reference iterate this list, in the
    order of ALL."""
    out = []
    for eff in ALL:
        st = item.effects.get(eff.NAME) if item.effects else None
        if st is not None and item.mode in getattr(eff, "MODES", ("DVR",)):
            out.append((eff, st))
    return out


def in_defines(defines):
    """The effects compiled into a shader variant (each effect's DEFINE is among the variant's defines)."""
    return [eff for eff in ALL if getattr(eff, "DEFINE", None) in defines]


def post_passes(desc):
    """The screen-space post passes of a SceneDesc: [(module, plain settings)] in the order of ALL.

    frame.render_view applies ``post_gpu`` and reference.render ``post_reference`` of each, after compositing."""
    fx = getattr(desc, "effects", None) or {}
    return [(eff, fx[eff.NAME]) for eff in ALL if hasattr(eff, "post_gpu") and eff.NAME in fx]
