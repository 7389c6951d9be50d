"""The GPU ray march: textures for a VolumeItem, the shader variant, one full-screen draw per volume and view.

``march(item, view, settings)`` leaves its results on the GPU (a Layer of textures: colour, depth, the
selection buffer and the effects' extra outputs); ``frame.render_view`` composites the layers and runs the
screen-space passes. ``render_item`` (march + read-back) is for tests and benches.
Must run where the gpu module may draw: inside RenderEngine.render()/view_draw() (bl_use_gpu_context).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import derived, gpu_util, hooks, labels, maps, modes, progress, shaders, uploads
from . import effect as effects
from .desc import (BACKGROUND_DEPTH, index_to_mm, opacity_reference_mm, rays_for, tf_mapping, unorm16_scale,
                   use_gradient_texture)

ESS_BRICK = derived.ESS_BRICK
lut_texture = gpu_util.lut_texture


# ----------------------------------------------------------------------------------------------- textures
def density_texture(item):
    """The R16 unorm density texture, quantised on the GPU from the float data uploaded slab by slab
    (density_build.comp.glsl: the same float32 formula as desc.quantize_unorm16): no unorm16 copy in memory and
    no volume-sized float buffer."""
    def make():
        a = item.array
        gpu_util.check_texture_size(a.shape)
        progress.note(f"Uploading {item.name or 'the volume'} ({a.size / 1e6:.0f} M voxels)")
        v0, k = unorm16_scale(*derived.value_range(item))
        return uploads.unorm16_texture(a, v0, k)
    return gpu_util.texture(("density", item.key), make, depth=item.array.shape[0])


_gradient_w = {}  # volume key -> (gradient texture, key of the scalar its w holds)


def forget(mentions):
    """Forget the gradient-w bookkeeping of dead data (render/lifetime.py)."""
    for k in [k for k in _gradient_w if mentions(k)]:
        del _gradient_w[k]


def gradient_texture(item, w_source=None):
    """RGBA16F central differences (w = 0 when uploaded). ``w_source = (key, fill)``: an effect's voxel-centred
    scalar (DSAT's occlusion) that ``fill(texture)`` writes into w on the GPU, in place, whenever ``key``
    changes (a TF edit); it then costs shaded samples no fetch of its own. Nothing is re-uploaded for it."""
    def make():
        return build_gradients(density_texture(item), item.array.shape)
    tex = gpu_util.texture(("gradient", item.key), make, depth=item.array.shape[0])
    if w_source is not None:
        wkey, fill = w_source
        held = _gradient_w.get(item.key)
        if held is None or held[0] is not tex or held[1] != wkey:
            fill(tex)
            _gradient_w[item.key] = (tex, wkey)
    return tex


_compute = {}


@gpu_util.on_release
def _forget_w():
    _gradient_w.clear()
    _compute.clear()
    marched.clear()
    deferred_skipped.clear()


def _compute_shader(name, source, declare):
    """A cached compute shader of work groups 8^3 from gpu_shaders/<source>; ``declare(info)`` adds its resources."""
    import gpu
    sh = _compute.get(name)
    if sh is None:
        info = gpu.types.GPUShaderCreateInfo()
        info.local_group_size(8, 8, 8)
        declare(info)
        info.compute_source(shaders.load_source(source))
        sh = _compute[name] = shaders.compile_pass(info, f"compute pass {name}")
    return sh


GRADIENT_RUN = 4  # voxels along x per invocation of the gradient build (docs/performance.md)


def build_gradients(density_tex, shape_zyx):
    """The RGBA16F gradient texture computed on the GPU from the density texture (gradient_build.comp.glsl): no
    numpy copy (8 bytes per voxel) and no upload."""
    import gpu
    sh = _compute_shader("gradient", "gradient_build.comp.glsl", lambda info: (
        info.define("GRADIENT_RUN", str(GRADIENT_RUN)),
        info.image(0, "RGBA16F", "FLOAT_3D", "grad_img", qualifiers={"WRITE"}),
        info.image(1, "R16", "FLOAT_3D", "dens_img", qualifiers={"READ"}),
        info.push_constant("IVEC3", "u_dims"), info.push_constant("INT", "u_z0"), info.push_constant("INT", "u_z1")))
    nz, ny, nx = shape_zyx
    progress.note(f"Computing the gradients ({nx * ny * nz * 8 / 2 ** 20:.0f} MiB)")
    tex = gpu.types.GPUTexture((nx, ny, nz), format="RGBA16F")
    sh.bind()
    sh.image("dens_img", density_tex)
    sh.image("grad_img", tex)
    sh.uniform_int("u_dims", (nx, ny, nz))
    sh.uniform_int("u_z0", 0)
    sh.uniform_int("u_z1", nz)
    gpu.compute.dispatch(sh, -(-nx // (8 * GRADIENT_RUN)), -(-ny // 8), -(-nz // 8))
    return tex


# ----------------------------------------------------------------------------------------------- deferred gradients
# A volume whose gradient policy is DEFERRED (desc.gradient_policy: Auto above 256^3, or "After the First Frame")
# renders its first frame with on-the-fly gradients; the engine calls build_deferred_gradients before a later frame
# (F12: the next one; the viewport: the next settled one), which builds the texture if memory allows, and every
# frame from then on reads it (desc.use_gradient_texture asks the texture cache).
marched = {}  # volume key -> frames marched with shading in DVR (this session); a deferred build waits for one
MARCHED_KEEP = 256
GRADIENT_RAM_HEADROOM = 2.0  # software GPU (llvmpipe: textures in system RAM): build when MemAvailable >= 2 x it


def gradient_bytes(item) -> int:
    return int(item.array.size) * 8  # RGBA16F


def _available_ram():
    """Bytes the system can still hand out (Linux MemAvailable), or None where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for ln in f:
                if ln.startswith("MemAvailable:"):
                    return int(ln.split()[1]) * 1024
    except OSError:
        pass
    return None


def deferred_gradients_fit(item, software=None) -> tuple:
    """(fits, reason): whether a deferred gradient texture may be built now. Blender tells an add-on nothing about
    GPU memory, so the rule is Fabrica's own: the texture must fit the texture cache's budget beside what is cached
    (gpu_util.TEX_BUDGET: it would otherwise push out other textures, maybe the density it is built from), and on a
    software device (llvmpipe: GPU memory is system RAM) the system must have GRADIENT_RAM_HEADROOM times it
    available. ``software``: the device type (None: ask the gpu module)."""
    need = gradient_bytes(item)
    held = gpu_util.cached_texture_bytes()
    if held + need > gpu_util.TEX_BUDGET:
        return False, (f"the gradient texture ({need / 2 ** 30:.2f} GiB) beside the cached textures "
                       f"({held / 2 ** 30:.2f} GiB) would exceed the texture budget ({gpu_util.TEX_BUDGET / 2 ** 30:.0f} GiB)")
    if software is None:
        import gpu
        software = gpu.platform.device_type_get() == "SOFTWARE"
    if software:
        avail = _available_ram()
        if avail is not None and avail < GRADIENT_RAM_HEADROOM * need:
            return False, (f"a software GPU keeps textures in system memory: {avail / 2 ** 30:.2f} GiB available, "
                           f"the gradient texture needs {need / 2 ** 30:.2f} GiB (x{GRADIENT_RAM_HEADROOM:g})")
    return True, ""


deferred_skipped = {}  # volume key -> why its deferred texture was not built (tests, the bench; the status line)


def build_deferred_gradients(items, settings):
    """Before a frame: build the gradient texture of every shaded DVR volume whose policy is DEFERRED, that had a
    frame before (its first frame stays on the fly: fast) and whose texture fits (deferred_gradients_fit). Returns
    the keys built. Must run in the GPU context, outside any draw."""
    from .desc import gradient_policy
    built = []
    for item in items:
        if not (item.shading and item.mode == "DVR") or gradient_policy(item, settings) != "DEFERRED":
            continue
        if marched.get(item.key, 0) < 1 or gpu_util.peek(("gradient", item.key)) is not None:
            continue
        ok, why = deferred_gradients_fit(item)
        if not ok:
            if deferred_skipped.get(item.key) != why:
                progress.note(f"Gradients of {item.name or 'the volume'} stay on the fly: {why}")
            deferred_skipped[item.key] = why
            continue
        deferred_skipped.pop(item.key, None)
        gradient_texture(item)
        built.append(item.key)
    return built


def occupancy_texture(item):
    occ = derived.occupancy(item, ESS_BRICK)
    # effects may clear bricks where they draw nothing (conservatively: the picture must not change), e.g. the
    # cross-sections' cut-away side outside every extrusion (effects/clip.py)
    for eff, st in parts(item):
        occ = eff.refine_occupancy(item, st, occ, ESS_BRICK)
    return gpu_util.texture(("occ", item.key, hash(occ.tobytes())), lambda: gpu_util.texture_3d(occ, "R8"),
                            depth=occ.shape[0], replaces=lambda k: k[:2] == ("occ", item.key))


# ----------------------------------------------------------------------------------------------- variant
def parts(item):
    """The effects active on the item for its mode: [(module, plain settings)] in registry order."""
    return effects.active(item)


def needs_labels(item, settings):
    if item.labels is None:
        return False
    if labels.uses_color(item) or labels.uses_hide(item):
        return True
    return bool({"labels", "selection"} & maps.core_needs(item, settings))  # effects' needs + settings.selection


def needs_lazy_labels(item):
    """Some active effect needs the label volume and the label table but reads labels itself, only where it
    needs them (``needs`` -> {"label_table"}; clip: on the cut-away side only): the core then compiles
    fab_label / fab_label_row without fetching every sample's label (USE_LABELS_LAZY, FabSample.label 0)."""
    if item.labels is None:
        return False
    return any("label_table" in e.needs(st) for e, st in parts(item))


def label_rows(item):
    """{row name: index} of the item's label table (core rows, then the effects' LABEL_ROWS)."""
    return {n: i for i, n in enumerate(labels.table_rows(item, parts(item)))}


def variant_defines(item, settings):
    d = {"BACKGROUND_DEPTH": f"{BACKGROUND_DEPTH:.1f}", f"MODE_{item.mode}": "1"}
    if item.shading and item.mode == "DVR":
        d["USE_SHADING"] = "1"
        if use_gradient_texture(item, settings):
            d["USE_GRADIENT_TEX"] = "1"
    if settings.empty_space_skipping and item.mode == "DVR":
        d["USE_ESS"] = "1"
        d["ESS_BRICK"] = str(ESS_BRICK)
    if settings.jitter:
        d["USE_JITTER"] = "1"
    if item.mode != "DVR":
        d.update(modes.defines(item, settings))
    for eff, st in parts(item):
        d.update(eff.defines(st, settings))  # (settings: effects whose GLSL follows a render setting)
        d.update(eff.item_defines(item, st))  # defines that depend on the volume as well (e.g. its size)
    lazy = not needs_labels(item, settings) and needs_lazy_labels(item)
    if lazy:  # the label volume and table for effects that fetch labels themselves (needs_lazy_labels)
        d["USE_LABELS_LAZY"] = "1"
        d["USE_LABEL_TABLE"] = "1"
        d.update({f"LABEL_ROW_{n}": str(i) for n, i in label_rows(item).items()})
    if needs_labels(item, settings):
        d["USE_LABELS"] = "1"
        if labels.uses_color(item) and item.mode == "DVR":
            d["USE_LABEL_COLOR"] = "1"
        if labels.uses_hide(item):
            d["USE_LABEL_HIDE"] = "1"
        rows = label_rows(item)
        if "USE_LABEL_COLOR" in d or "USE_LABEL_HIDE" in d or len(rows) > len(labels.CORE_ROWS):
            d["USE_LABEL_TABLE"] = "1"
            d.update({f"LABEL_ROW_{n}": str(i) for n, i in rows.items()})
    need = maps.core_needs(item, settings)
    if "selection" in need:  # settings.selection, or an effect's needs (the finish's maps: issue 11)
        d["USE_SELECTION"] = "1"
    if "normals" in need:  # the normal map (render/maps.py); its structure id: one label fetch per ray
        d["USE_NORMALS"] = "1"
        if item.labels is not None and "USE_LABELS" not in d:
            d["USE_LABEL_TEXTURE"] = "1"
    return d


SELECTION_OUTPUTS = [("VEC4", "out_sel_pos", "RGBA32F"), ("FLOAT", "out_sel_label", "R32F")]


def effect_resources(eff, attr, defines):
    """An effect's SAMPLERS / PUSH / OUTPUTS for one variant (``Effect.resources``: some variants use fewer)."""
    return eff.resources(attr, defines)


def outputs(defines):
    """Extra fragment outputs [(type, name, texture format)] of a variant (colour slots 2, ...): the selection
    buffer, the normal map, then the effects' in registry order."""
    out = list(SELECTION_OUTPUTS) if "USE_SELECTION" in defines else []
    out += list(maps.NORMAL_OUTPUTS) if "USE_NORMALS" in defines else []
    return out + [o for e in effects.in_defines(defines) for o in effect_resources(e, "OUTPUTS", defines)]


def core_samplers(defines):
    s = [("FLOAT_3D", "u_density"), ("FLOAT_2D", "u_lut"), ("FLOAT_3D", "u_occupancy")]
    if "USE_GRADIENT_TEX" in defines:
        s.append(("FLOAT_3D", "u_gradient"))
    if "USE_LABELS" in defines or "USE_LABELS_LAZY" in defines or "USE_LABEL_TEXTURE" in defines:
        s.append(("FLOAT_3D", "u_labels"))
    if "USE_LABEL_TABLE" in defines:
        s.append(("FLOAT_2D", "u_label_table"))
    return s


# The core's uniforms live in one uniform buffer (std140, vec4/mat4 members only): push constants are
# limited to 128 bytes on some backends. The GLSL keeps its u_* names through the aliases below.
_CORE_STRUCT = """
struct FabCore {
  vec4 O0; vec4 Ox; vec4 Oy; vec4 D0; vec4 Dx; vec4 Dy;
  mat4 index_to_world; mat4 normal_matrix; mat4 index_to_mm;
  vec4 dims;      // xyz: volume dims, w: LUT size
  vec4 inv_dims;  // xyz: 1 / dims, w: step (voxels)
  vec4 viewport;  // xy: 1 / viewport size, zw: clip near / far (camera depth)
  vec4 tf;        // xy: TF scale / offset, z: opacity scale, w: early termination
  vec4 light;     // ambient, diffuse, specular, shininess
  vec4 misc;      // x: depth opacity, y: seed, z: step / opacity reference length (mm), w: largest label id
  vec4 occ;       // xyz: occupancy brick grid dims, w: label table: texture rows per table row
};
"""
_CORE_ALIASES = {
    "u_O0": "(u_core.O0)", "u_Ox": "(u_core.Ox)", "u_Oy": "(u_core.Oy)",
    "u_D0": "(u_core.D0)", "u_Dx": "(u_core.Dx)", "u_Dy": "(u_core.Dy)",
    "u_index_to_world": "(u_core.index_to_world)", "u_normal_matrix": "(u_core.normal_matrix)",
    "u_index_to_mm": "(u_core.index_to_mm)",
    "u_dims": "(u_core.dims.xyz)", "u_lut_size": "(u_core.dims.w)", "u_inv_dims": "(u_core.inv_dims.xyz)",
    "u_step": "(u_core.inv_dims.w)", "u_inv_viewport": "(u_core.viewport.xy)", "u_clip": "(u_core.viewport.zw)",
    "u_tf": "(u_core.tf.xy)", "u_opacity_scale": "(u_core.tf.z)", "u_ert": "(u_core.tf.w)",
    "u_light": "(u_core.light)", "u_depth_opacity": "(u_core.misc.x)", "u_seed": "int(u_core.misc.y)",
    "u_oc_scale": "(u_core.misc.z)", "u_label_max": "int(u_core.misc.w)",
    "u_occ_dims": "ivec3(u_core.occ.xyz)", "u_label_rows": "int(u_core.occ.w)",
}
CORE_UBO_SLOT = 1


def core_uniforms(item, view, settings, spv, rays, occ_dims=(1, 1, 1), label_table=(1, 0)):
    """The FabCore block as a flat float list (column-major matrices)."""
    vmin, vmax = derived.value_range(item)
    nz, ny, nx = item.array.shape
    tfs, tfo = tf_mapping(vmin, vmax, item.window)
    g3 = np.asarray(item.index_to_world, dtype=np.float64)[:3, :3]
    nm = np.eye(4)
    nm[:3, :3] = np.linalg.inv(g3).T
    i2w = np.eye(4)
    i2w[:3, :3] = g3
    i2mm = np.eye(4)
    i2mm[:3, :3] = index_to_mm(item)
    vals = []
    for n in ("O0", "Ox", "Oy", "D0", "Dx", "Dy"):
        vals += [*getattr(rays, n), 0.0]
    vals += list(i2w.T.ravel()) + list(nm.T.ravel()) + list(i2mm.T.ravel())
    vals += [nx, ny, nz, item.lut.shape[0], 1.0 / nx, 1.0 / ny, 1.0 / nz, 1.0 / spv]
    vals += [1.0 / view.width, 1.0 / view.height, rays.near, rays.far]
    vals += [tfs, tfo, item.opacity_scale, settings.early_termination]
    vals += [settings.ambient, settings.diffuse, settings.specular, settings.shininess]
    vals += [settings.depth_opacity, float(settings.seed), (1.0 / spv) / opacity_reference_mm(item),
             float(label_table[1])]
    vals += [*occ_dims, float(label_table[0])]
    return [float(v) for v in vals]


def fragment_source(defines: dict) -> str:
    """The template with the hook prototypes, the sources of the effects compiled into this variant, the generated
    hook chains and the render mode's file (modes.glsl_file) at its //@FAB_* lines; comments stripped
    (shaders.strip_comments: Blender's GLSL preprocessor mangles some commented sources)."""
    seen = {"common.glsl"}
    fx = effects.in_defines(defines)
    inc = "\n".join(e.glsl_source(seen) for e in fx)
    protos, chains = hooks.ray_hook_sources(fx, defines)
    mode = shaders.load_source(modes.glsl_file(defines), seen)
    src = shaders.load_source("raycast.frag.glsl")
    return shaders.strip_comments(src.replace("//@FAB_PROTOTYPES", protos, 1).replace("//@FAB_EFFECTS", inc, 1)
                                  .replace("//@FAB_CHAINS", chains, 1).replace("//@FAB_MODE", mode, 1))


def variant_key(defines: dict):
    """The compiled variant's identity: its defines and the chain order of the effects compiled into it."""
    return tuple(sorted(defines.items())) + (tuple(e.NAME for e in effects.in_defines(defines)),)


def shader_for(defines: dict):
    import gpu
    key = variant_key(defines)

    def make_info():
        info = gpu.types.GPUShaderCreateInfo()
        for k, v in sorted(defines.items()):
            info.define(k, v)
        for k, v in _CORE_ALIASES.items():
            info.define(k, v)
        info.typedef_source(_CORE_STRUCT + ("" if "MODE_DVR" in defines else modes.STRUCT))
        info.uniform_buf(CORE_UBO_SLOT, "FabCore", "u_core")
        fx = effects.in_defines(defines)
        samplers = core_samplers(defines) + [s for e in fx for s in effect_resources(e, "SAMPLERS", defines)]
        for slot, (typ, name) in enumerate(samplers):
            info.sampler(slot, typ, name)
        for e in fx:
            for typ, name in effect_resources(e, "PUSH", defines):
                info.push_constant(typ, name)
        info.vertex_in(0, "VEC2", "pos")
        info.fragment_out(0, "VEC4", "out_color")
        info.fragment_out(1, "FLOAT", "out_depth")
        for slot, (typ, name, _fmt) in enumerate(outputs(defines), 2):
            info.fragment_out(slot, typ, name)
        info.vertex_source(gpu_util.FULLSCREEN_VERT)
        if "MODE_DVR" not in defines:
            modes.declare(info)
        info.fragment_source(fragment_source(defines))
        return info
    return shaders.get_shader(key, make_info)


# ----------------------------------------------------------------------------------------------- march
@dataclass
class Layer:
    """One volume's ray-march results for one view, on the GPU."""
    item: object
    color: object                       # RGBA32F premultiplied
    depth: object                       # R32F camera depth (BACKGROUND_DEPTH where nothing was hit)
    outputs: dict = field(default_factory=dict)  # output name -> texture (selection buffer, effects' outputs)


def march(item, view, settings, spv=None):
    """Ray-march one volume for one view; results stay on the GPU (Layer)."""
    import gpu
    spv = settings.samples_per_voxel if spv is None else spv
    W, H = view.width, view.height
    defines = variant_defines(item, settings)
    sh = shader_for(defines)
    labels.check(item)
    dens = density_texture(item)
    rays = rays_for(view, item.index_to_world)
    outs = outputs(defines)
    col_tex = gpu_util.new_target(W, H, "RGBA32F")
    dep_tex = gpu_util.new_target(W, H, "R32F")
    out_tex = [gpu_util.new_target(W, H, fmt) for _t, _n, fmt in outs]
    occ_dims = (1, 1, 1)
    if "USE_ESS" in defines:
        bz, by, bx = derived.occupancy(item, ESS_BRICK).shape
        occ_dims = (bx, by, bz)
    samplers = {"u_density": dens, "u_lut": lut_texture(item.lut),
                "u_occupancy": occupancy_texture(item) if "USE_ESS" in defines else dens}
    table_info = (1, 0)
    if "USE_LABELS" in defines or "USE_LABELS_LAZY" in defines or "USE_LABEL_TEXTURE" in defines:
        samplers["u_labels"] = labels.labels_texture(item)
    if "USE_LABEL_TABLE" in defines:
        tex, rows, mx = labels.table_texture(item, parts(item))
        samplers["u_label_table"] = tex
        table_info = (rows, mx)
    if "USE_GRADIENT_TEX" in defines:
        w_src = next((w for w in (e.gradient_w(item, st) for e, st in parts(item))
                      if w is not None), None)
        samplers["u_gradient"] = gradient_texture(item, w_src)
    for eff, st in parts(item):  # GPU work of the effects (uploads, compute passes) before the draw binds
        eff.prepare(item, st, view, defines)  # (not after its shader's bind: a compute pass would rebind units)
    vals = core_uniforms(item, view, settings, spv, rays, occ_dims, table_info)
    if "USE_SHADING" in defines:  # a deferred gradient texture waits for a volume's second frame
        marched[item.key] = marched.pop(item.key, 0) + 1
        for k in list(marched)[:-MARCHED_KEEP]:  # (the most recent volumes only: keys of deleted ones go)
            del marched[k]
    ubo = gpu_util.keep(gpu.types.GPUUniformBuf(gpu.types.Buffer("FLOAT", len(vals), vals)))

    def bind(shader):
        shader.uniform_block("u_core", ubo)
        if item.mode != "DVR":
            modes.bind(shader, item, view, settings)
        for eff, st in parts(item):
            eff.bind(shader, item, st, view)
    gpu_util.draw_pass(sh, (col_tex, dep_tex, *out_tex), samplers=samplers, bind=bind)
    return Layer(item, col_tex, dep_tex, {name: t for (_t, name, _f), t in zip(outs, out_tex)})


def render_item(item, view, settings, spv=None, extras=None):
    """Ray-march one volume and read it back: (premultiplied RGBA (H, W, 4) float32, depth (H, W)); the extra
    outputs go into ``extras[name]`` (float32 (H, W[, C])) when a dict is given."""
    layer = march(item, view, settings, spv)
    if extras is not None:
        for name, tex in layer.outputs.items():
            extras[name] = gpu_util.read(tex)
    return gpu_util.read(layer.color), gpu_util.read(layer.depth)
