"""Extinction-SAT ambient occlusion and directional soft shadows (issue 21; Schlegel, Makhinya & Pajarola, IEEE TVCG
2011, "Extinction-based shading and illumination in GPU volume ray-casting"). docs/extao.md.

DSAT (dsat.py) takes the TF opacity of a box's *mean density*: with a bone TF the mean density of a large box is
soft tissue, opacity 0, so large vicinities report no occlusion although rays hit bone. Here the summed quantity
is the TF-classified **extinction coefficient**, so a box sum is the box's optical depth exactly (up to the
quantisation of the coefficient):

    tau_v = min(-ln(1 - alpha_TF(v)), TAU_MAX)         optical depth of one opacity reference length of voxel v
    sigma_v = tau_v / ref_mm                            extinction per mm (docs/architecture.md, opacity per mm)
    q_v   = round(tau_v / TAU_MAX * (2^B - 1))          B-bit integer; exclusive uint32 SAT of q (sat.py)
    mean tau of a box [lo, hi) = sum(q) / count * TAU_MAX / (2^B - 1)

``alpha_TF`` is the post-classified LUT alpha times the opacity scale (the ray caster's classification of the
unorm16 density at the voxel centre). ALPHA_MAX = 1 - 1e-4 caps the coefficient (TAU_MAX = ln 1e4 = 9.21 per
reference length: an opaque voxel lets 1e-4 through per reference length, invisible after one voxel); alpha = 0
gives q = 0 exactly.

Ambient occlusion at voxel v (half-size s = size // 2, the thesis's 8 sub-boxes, voxel-centred like DSAT's
occlusion volume: per axis [v - s, v + 1) or [v, v + s + 1)):

    occ   = mean_i (1 - exp(-tau_i)),   tau_i = sum_k mean_tau(shell_k of octant i) * (r_k - r_(k-1)) * g / ref_mm

with the nested radii r_k = s/4, s/2, s (``ao_radii``; g: geometric mean voxel spacing in mm): each octant's rays
cross the shells in turn, each through its mean extinction (exact for a uniform box; the shells restore the rays'
weighting of near material that one box's volume mean misses). Directional soft shadow toward a light (unit index-space direction l,
``m`` = mm per index unit along l): a cone of boxes along the ray p + t l, box k covering [e_k, e_k + 2 h_k] with
e_0 = e_near, h_k = max(1, e_k tan(theta) / (1 - tan(theta))) (so the box's half-width is tan(theta) times its
centre distance: a cone of half-angle theta), capped at H_MAX, until e reaches the shadow length. Before e_near the
cone is narrower than a voxel: there the central ray samples the density texture like the ray caster does
(trilinear density, then the TF: post-classified), every NEAR_STEP from 0.5 voxel out (midpoints), e_near =
0.5 + NEAR_STEP x n_near, n_near = floor((min(1 / tan(theta), NEAR_MAX) - 0.5) / NEAR_STEP):

    T = exp(-(sum_s tau(TF(density(p + t_s l))) NEAR_STEP + sum_k mean_tau_k 2 h_k) * m / ref_mm)
    box k = per axis [round(c - h), round(c + h)), c = p + (e + h) l

Both go into one shading factor F = (1 - k occ) (1 - ks (1 - T)) (k = strength, ks = shadow strength), computed
on the GPU by a compute pass (extao_occ.comp.glsl) at the points of a grid of step r (voxel centres; the needed
bricks only, as DSAT's occlusion volume), rebuilt with the table when the TF changes. With precomputed gradients
F rides in the gradient texture's w (r = 1: written in place; r > 1: an R16F grid upsampled into w by DSAT's
upsampling shader), so a shaded sample fetches nothing extra; without them (or when DSAT's occlusion volume holds
w) its own R16F grid is read trilinearly. The table is built on the GPU from the density texture
(extao_sigma.comp.glsl: classification + quantisation of the occupied bricks only into the cleared, zero-padded
R32UI image, then sat.scan_sat3d_gpu's three scans): nothing is uploaded on a TF edit but the LUT and the brick
list.

Shading (shade hook ``extao_shade``): ``col * F``; with a sun (not the head light) the head light's diffuse term is
first replaced by the sun's, ``col + tf.rgb (ka + kd |n.L| - A)`` (A = the core's ambient + diffuse; the
highlight stays).

Reference (numpy, ``reference_shade``): float64 tau from the unorm16 densities, its own float64 SAT and box
walk; the grid points' values rounded to float16 as stored, interpolated trilinearly. Analytic cases
(tests/test_extao.py): a uniform box's optical depth (box sum = sigma x volume in mm^3 exactly), a cube's
shadow on a plane against the cone model's analytic penumbra (box / cube overlap volumes).
"""
from __future__ import annotations
from ..render.effect import Effect

import math

import numpy as np

from . import dsat, sat
from .common import BoolProperty, EnumProperty, FloatProperty, IntProperty, bpy, section
from ..render import gpu_util

NAME = "extao"
SCOPE = "volume"
DEFINE = "USE_EXTAO"
MODES = ("DVR",)  # the modes that shade (the shade hook is DVR's)
HOOKS = {"shade": "extao_shade"}
SAMPLERS = [("FLOAT_3D", "u_extao")]  # its own R16F grid of the factor (without the gradient texture's w)
PUSH = [("VEC4", "u_extao_scale"), ("VEC4", "u_extao_offset"), ("VEC4", "u_extao_light")]

ALPHA_MAX = 1.0 - 1e-4          # opacity cap per reference length: the extinction coefficient stays finite
TAU_MAX = -math.log1p(-ALPHA_MAX)  # = ln(1e4) = 9.2103 optical depth per reference length (the cap is on tau)
H_MAX = 16                      # largest shadow box half-width (voxels): boxes up to 33^3
H_MIN = 1.0                     # smallest: 2 x 2 x 2 voxels
NEAR_STEP = 0.5                 # the near part of the shadow ray: samples every half voxel ...
NEAR_MAX = 4.5                  # ... up to 4.5 voxels out (or where the cone is 1 voxel wide, if nearer)
MAX_BOXES = 32                  # shadow boxes per point at most (the loop bound of the pass)
GRID_BUDGET = 45_000_000        # table fetches a TF edit may spend in the occlusion pass (Auto grid)

if bpy is not None:
    class Settings(bpy.types.PropertyGroup):
        enabled: BoolProperty(name="Extinction Ambient Occlusion", default=False,
                              description="Ambient occlusion from a summed-area table of the TF's extinction "
                                          "coefficient (the optical depth of a box exactly; rebuilt on a TF edit)")
        size: IntProperty(name="Vicinity", default=16, min=2, max=80,
                          description="Edge of the vicinity box in voxels; 8 octant boxes of size/2 + 1 voxels")
        strength: FloatProperty(name="Strength", default=0.8, min=0.0, max=1.0,
                                description="How much of the light full occlusion takes away")
        shadows: BoolProperty(name="Soft Shadows", default=False,
                              description="Directional soft shadows toward the scene's sun (or a head light) "
                                          "from the same table: a cone of boxes toward the light")
        shadow_strength: FloatProperty(name="Shadow Strength", default=0.7, min=0.0, max=1.0,
                                       description="How much of the light a full shadow takes away (the rest: "
                                                   "the ambient share)")
        softness: FloatProperty(name="Softness", default=8.0, min=0.5, max=30.0, subtype="NONE",
                                description="Half-angle of the shadow cone in degrees (larger: softer)")
        length: IntProperty(name="Shadow Length", default=96, min=2, max=1024,
                            description="How far (voxels) the shadow cone reaches toward the light")
        light: EnumProperty(
            name="Light", default="AUTO",
            items=[("AUTO", "Scene Sun", "The scene's first visible sun light (by name); a head light without one"),
                   ("HEAD", "Head Light", "Toward the scene camera (the shadow volume is recomputed when the "
                                          "camera moves)")])
        grid: EnumProperty(
            name="Grid", default="AUTO",
            items=[("AUTO", "Auto", "Every voxel for small scans, coarser (interpolated) for large ones"),
                   ("1", "Every Voxel", ""), ("2", "Every 2nd Voxel", ""), ("3", "Every 3rd Voxel", ""),
                   ("4", "Every 4th Voxel", "")],
            description="Spacing of the points where occlusion and shadow are computed")


def enabled(settings) -> bool:
    return bool(settings.enabled)


def plain(settings) -> dict:
    return {"size": int(settings.size), "strength": float(settings.strength), "shadows": bool(settings.shadows),
            "shadow_strength": float(settings.shadow_strength),
            "softness": float(settings.softness), "length": int(settings.length), "light": str(settings.light),
            "grid": str(settings.grid), "light_dir": None, "head": True}


DEFAULTS = {"size": 16, "strength": 0.8, "shadows": False, "shadow_strength": 0.7, "softness": 8.0, "length": 96, "light": "AUTO",
            "grid": "AUTO", "light_dir": None, "head": True}


@section
def draw(box, settings):
    col = box.column(align=True)
    col.prop(settings, "size")
    col.prop(settings, "strength")
    col = box.column(align=True)
    col.prop(settings, "shadows")
    sub = col.column(align=True)
    sub.active = settings.shadows
    sub.prop(settings, "light")
    sub.prop(settings, "shadow_strength")
    sub.prop(settings, "softness")
    sub.prop(settings, "length")
    box.prop(settings, "grid")
    try:
        box.label(text=f"Exact {bits_for(plain(settings))}-bit extinction table")
    except Exception as e:  # noqa: BLE001 - shown to the user
        box.label(text=str(e), icon="ERROR")


def defines(plain) -> dict:
    d = {DEFINE: "1"}
    if plain.get("shadows"):
        d["EXTAO_SHADOWS"] = "1"
    return d


def _in_w(defines):
    """The variant reads the factor from the gradient texture's w: precomputed gradients, and DSAT's occlusion
    volume (which rides in w first) is not compiled in."""
    return "USE_GRADIENT_TEX" in defines and "DSAT_OCC_VOLUME" not in defines


def variant_resources(attr, defines):
    if attr == "SAMPLERS":
        return [] if _in_w(defines) else SAMPLERS
    if attr == "PUSH":
        return PUSH
    return []


def _dsat_has_w(item):
    st = (item.effects or {}).get("dsat")
    return bool(st) and bool(st.get("volume"))


def adjust_item(item, obj, va):
    """The light's world direction (toward the light) into the plain settings when shadows are on: 'Scene Sun':
    the first visible SUN light by name; 'Head Light' (or no sun): toward the scene camera from the volume's
    centre (along the camera's view axis if it is orthographic). The viewport uses the same light, so navigating
    never recomputes the shadow volume; without a camera the light is world +Z."""
    p = (item.effects or {}).get(NAME)
    if p is None or not p.get("shadows"):
        return
    scene = None
    try:
        scenes = obj.original.users_scene
        scene = scenes[0] if len(scenes) else None
    except (AttributeError, ReferenceError):
        pass
    if scene is None and bpy is not None:
        scene = bpy.context.scene
    d, head = None, True
    if p.get("light") == "AUTO":
        for ob in sorted(getattr(scene, "objects", ()), key=lambda o: o.name):
            if ob.type == "LIGHT" and ob.data.type == "SUN" and not ob.hide_render:
                d = np.array(ob.matrix_world, np.float64)[:3, :3] @ np.array([0.0, 0.0, 1.0])  # shines along -Z
                head = False
                break
    cam = getattr(scene, "camera", None)
    if d is None and cam is not None:
        m = np.array(cam.matrix_world, np.float64)
        if getattr(cam.data, "type", "PERSP") == "ORTHO":
            d = m[:3, 2]
        else:
            nz, ny, nx = item.array.shape
            c = np.asarray(item.index_to_world, np.float64) @ np.array([(nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 2, 1.0])
            d = m[:3, 3] - c[:3]
    if d is None:
        d = np.array([0.0, 0.0, 1.0])
    n = np.linalg.norm(d)
    if not (n > 0 and np.isfinite(d).all()):
        d, n = np.array([0.0, 0.0, 1.0]), 1.0
    item.effects[NAME] = dict(p, light_dir=tuple(float(x) for x in d / n), head=head)


# ----------------------------------------------------------------------------------------------- geometry
def half_size(size) -> int:
    return max(1, int(size) // 2)


def largest_box(plain) -> int:
    """Most voxels of a box the effect queries: the octants (s + 1)^3, the shadow boxes up to (2 H_MAX + 1)^3."""
    e = half_size(plain["size"]) + 1
    n = e ** 3
    if plain.get("shadows"):
        n = max(n, (2 * H_MAX + 1) ** 3)
    return n


def bits_for(plain) -> int:
    """Bits of the quantised extinction (exact uint32 box sums for the largest box queried; 16 at most)."""
    return sat.choose_bits(largest_box(plain))


def spacing(item):
    from ..render.desc import spacing_mm
    return np.asarray(spacing_mm(item), np.float64)


def ref_mm(item) -> float:
    from ..render.desc import opacity_reference_mm
    return float(opacity_reference_mm(item))


def voxel_length(item) -> float:
    """Reference lengths per voxel along the AO rays: the geometric mean spacing / ref."""
    return float(np.prod(spacing(item)) ** (1.0 / 3.0)) / ref_mm(item)


def light_index(item, plain):
    """(unit index-space direction toward the light (x, y, z), reference lengths per index unit along it), from
    plain["light_dir"] (world; set by adjust_item; world +Z without it)."""
    M = np.asarray(item.index_to_world, np.float64)
    d_world = plain.get("light_dir") or (0.0, 0.0, 1.0)
    d = np.linalg.solve(M[:3, :3], np.asarray(d_world, np.float64))
    n = np.linalg.norm(d)
    if not (n > 0 and np.isfinite(n)):
        d, n = np.array([0.0, 0.0, 1.0]), 1.0
    d = d / n
    from ..render.desc import index_to_mm
    mm = float(np.linalg.norm(index_to_mm(item) @ d))
    return d, mm / ref_mm(item)


def light_world(item, l_idx):
    """Unit world direction of an index-space direction (the shading's L)."""
    v = np.asarray(item.index_to_world, np.float64)[:3, :3] @ np.asarray(l_idx, np.float64)
    return v / np.linalg.norm(v)


def near_samples(plain) -> int:
    """Samples of the shadow ray's near part (post-classified density, NEAR_STEP apart from 0.5 voxel out): while
    the cone is narrower than a voxel (e tan(theta) < 1), at most up to NEAR_MAX. The boxes start after them."""
    t = math.tan(math.radians(float(plain["softness"])))
    e = min(1.0 / t, NEAR_MAX, float(plain["length"]))
    return max(0, int(math.floor((e - 0.5) / NEAR_STEP + 1e-9)))


def near_end(plain) -> float:
    return 0.5 + NEAR_STEP * near_samples(plain)


def shadow_boxes(plain):
    """The cone's boxes along the ray: (e_k start, h_k half-width) in index units, float64 (the GPU loop runs the
    same recurrence in float32). h >= H_MIN = 1: the first boxes are the 2 x 2 x 2 voxels a trilinear fetch at the
    box centre reads (a 1-voxel box is a nearest-voxel sample: twice the error against Monte-Carlo, docs/extao.md)."""
    t = math.tan(math.radians(float(plain["softness"])))
    g = t / (1.0 - t)
    e, out = near_end(plain), []
    length = float(plain["length"])
    while e < length and len(out) < MAX_BOXES:
        h = min(float(H_MAX), max(H_MIN, e * g))
        out.append((e, h))
        e += 2.0 * h
    return out


def ao_radii(plain):
    """The octants' nested radii (voxels): s/4, s/2, s rounded half up, at least 1, distinct. Each shell between
    two radii adds its own mean extinction times its depth along the rays: the rays' 1/r^2 weighting of near
    material that one box's volume mean misses (measured: r 0.83 -> 0.92 at 20^3, 0.65 -> 0.82 at 40^3)."""
    s = half_size(plain["size"])
    out = []
    for f in (0.25, 0.5, 1.0):
        r = max(1, int(math.floor(s * f + 0.5)))
        if r not in out:
            out.append(r)
    return out


# ----------------------------------------------------------------------------------------------- grid
def grid_step(item, plain) -> int:
    """Spacing r of the occlusion/shadow points: the smallest r (1..4) whose needed points x table fetches fit
    GRID_BUDGET (Auto), at most max(1, s // 2); or the setting."""
    g = str(plain.get("grid", "AUTO"))
    if g != "AUTO":
        return max(1, int(g))
    from ..render import derived
    need = derived.cached(("extao_need_count", item.key, _tf_key(item)), lambda: int(dsat.needed_bricks(item).sum()))
    voxels = need * derived.ESS_BRICK ** 3
    fetches = 64 * len(ao_radii(plain)) + (8 * len(shadow_boxes(plain)) + 2 * near_samples(plain)
                                           if plain.get("shadows") else 0)
    r_max = max(1, half_size(plain["size"]) // 2)
    for r in range(1, 5):
        if voxels / r ** 3 * fetches <= GRID_BUDGET or r >= r_max:
            return min(r, 4)
    return 4


def _tf_key(item):
    lut_a = np.asarray(item.lut, np.float64)[:, 3]
    return (hash(lut_a.tobytes()), tuple(item.window), float(item.opacity_scale))


def table_key(item, plain):
    return ("extao_sat", item.key, bits_for(plain)) + _tf_key(item)


def volume_key(item, plain):
    l, m = light_index(item, plain) if plain.get("shadows") else ((0.0, 0.0, 0.0), 0.0)
    return ("extao_occ", item.key, bits_for(plain), half_size(plain["size"]), bool(plain.get("shadows")),
            float(plain["softness"]), int(plain["length"]), tuple(np.round(l, 6)), round(m, 9),
            grid_step(item, plain), float(plain["strength"]),
            float(plain.get("shadow_strength", 0.7)) if plain.get("shadows") else 0.0) + _tf_key(item)


# ----------------------------------------------------------------------------------------------- GPU
stats = {"sat_builds": 0, "occ_passes": 0, "occ_points": 0, "upsamples": 0, "sigma_bricks": 0}
_shaders = {}


def release():
    _shaders.clear()


gpu_util.on_release(release)


def _shader(name, declare, source, defines=None):
    import gpu
    from ..render import shaders
    key = (name, tuple(sorted((defines or {}).items())))
    sh = _shaders.get(key)
    if sh is None:
        info = gpu.types.GPUShaderCreateInfo()
        info.local_group_size(8, 8, 8)
        for k, v in (defines or {}).items():
            info.define(k, v)
        declare(info)
        info.compute_source(shaders.load_source(source))
        sh = _shaders[key] = shaders.compile_pass(info, f"extinction AO pass {name}")
    return sh


def extinction_table(item, plain):
    """The exclusive uint32 SAT of the quantised extinction (R32UI (nx+1, ny+1, nz+1)), built on the GPU from the
    density texture, cached by the volume and the TF (a TF edit rebuilds it; nothing but the LUT is uploaded)."""
    import gpu
    from ..render import derived, progress
    from ..render.desc import tf_mapping
    bits = bits_for(plain)
    key = table_key(item, plain)
    nz, ny, nx = item.array.shape

    def make():
        progress.note("Building the extinction table")

        def declare(info):
            info.sampler(0, "FLOAT_3D", "u_density")
            info.sampler(1, "FLOAT_2D", "u_lut")
            info.sampler(2, "FLOAT_2D", "u_bricks")
            info.image(0, "R32UI", "UINT_3D", "sat_img", qualifiers={"WRITE"})
            info.push_constant("IVEC3", "u_size")
            info.push_constant("IVEC2", "u_list")  # bricks listed, work groups per row of the dispatch
            info.push_constant("VEC4", "u_tf")  # scale, offset, opacity scale, LUT size
            info.push_constant("VEC2", "u_q")   # the optical depth cap, levels per unit optical depth
        sh = _shader("sigma", declare, "effects/extao_sigma.comp.glsl", {"BRICK": str(derived.ESS_BRICK)})
        gpu_util.check_texture_size((nz + 1, ny + 1, nx + 1), "the extinction table")
        tex = gpu.types.GPUTexture((nx + 1, ny + 1, nz + 1), format="R32UI")
        # only the bricks where the TF may see anything are classified (derived.occupancy, conservative: a voxel
        # with alpha > 0 lies in an occupied brick); the rest of the table is cleared to 0
        tex.clear(format="UINT", value=(0,))
        bricks = np.argwhere(derived.occupancy(item, derived.ESS_BRICK) > 0)[:, ::-1].astype(np.float32)  # x, y, z
        n_b = len(bricks)
        stats["sigma_bricks"] = n_b
        vmin, vmax = derived.value_range(item)
        tfs, tfo = tf_mapping(vmin, vmax, item.window)
        sh.bind()
        # the core's density texture, built by the march before gradient_w / prepare run (no import of
        # gpu_raycast here: it imports the effects)
        dens = gpu_util.peek(("density", item.key))
        if dens is None:
            raise RuntimeError("extao: the volume's density texture is not built yet (gpu_raycast.density_texture)")
        sh.uniform_sampler("u_density", dens)
        sh.uniform_sampler("u_lut", gpu_util.lut_texture(item.lut))
        sh.image("sat_img", tex)
        sh.uniform_int("u_size", (nx + 1, ny + 1, nz + 1))
        sh.uniform_float("u_tf", (tfs, tfo, float(item.opacity_scale), float(item.lut.shape[0])))
        sh.uniform_float("u_q", (TAU_MAX, float((1 << bits) - 1) / TAU_MAX))
        if n_b:
            row = min(n_b, 1024)
            rows = -(-n_b // row)
            lst = np.zeros((rows * row, 4), np.float32)
            lst[:n_b, :3] = bricks
            # kept alive past the dispatch (it may run after Python dropped the texture)
            sh.uniform_sampler("u_bricks", gpu_util.keep(gpu_util.texture_2d(lst.reshape(rows, row, 4), "RGBA32F")))
            sh.uniform_int("u_list", (n_b, row))
            gpu.compute.dispatch(sh, row, rows, 1)
        sat.scan_sat3d_gpu(tex, (nz + 1, ny + 1, nx + 1))
        stats["sat_builds"] += 1
        return tex
    return gpu_util.texture(key, make, depth=nz + 1,
                            replaces=lambda k: k[:2] == ("extao_sat", item.key) and k != key)


def _needed_texture(item):
    need = dsat.needed_bricks(item)
    return gpu_util.texture(("extao_need", item.key, hash(need.tobytes())), lambda: gpu_util.texture_3d(need, "R8"),
                            depth=need.shape[0], replaces=lambda k: k[:2] == ("extao_need", item.key))


def factor(plain):
    """(k, ks): the shading factor F = (1 - k occ) (1 - ks (1 - T)) the pass stores (ks = 0 without shadows)."""
    return float(plain["strength"]), float(plain.get("shadow_strength", 0.7)) if plain.get("shadows") else 0.0


def fill_factor(item, plain, target, r):
    """Run the compute pass: F at every point (step r) of the needed bricks into ``target``: the RGBA16F gradient
    texture's w in place (r = 1) or an R16F grid."""
    import gpu
    from ..render import progress
    table = extinction_table(item, plain)
    need = _needed_texture(item)
    shadows = bool(plain.get("shadows"))
    fmt = str(target.format)

    def declare(info):
        info.sampler(0, "UINT_3D", "u_ext")
        info.sampler(1, "FLOAT_3D", "u_needed")
        if shadows:
            info.sampler(2, "FLOAT_3D", "u_density")
            info.sampler(3, "FLOAT_2D", "u_lut")
            info.push_constant("VEC4", "u_tf")  # scale, offset, opacity scale, LUT size
        info.image(0, fmt, "FLOAT_3D", "occ_img", qualifiers={"READ", "WRITE"})
        info.push_constant("IVEC3", "u_dims")
        info.push_constant("IVEC3", "u_grid")
        info.push_constant("INT", "u_step")
        info.push_constant("FLOAT", "u_inv_levels")  # optical depth per reference length of one level
        info.push_constant("FLOAT", "u_ao_len")      # reference lengths per voxel
        info.push_constant("IVEC4", "u_radii")       # the shells' radii, count
        info.push_constant("VEC2", "u_strength")     # k, ks
        info.push_constant("VEC4", "u_light_idx")    # xyz unit index direction, w reference lengths per unit
        info.push_constant("VEC4", "u_cone")         # tan / (1 - tan), length, near samples, near end
    defs = {"GRADIENT_W" if fmt == "RGBA16F" else "OWN_VOLUME": "1"}
    if shadows:
        defs.update(EXTAO_SHADOWS="1", H_MAX=repr(float(H_MAX)), MAX_BOXES=str(MAX_BOXES),
                    NEAR_STEP=repr(float(NEAR_STEP)), TAU_MAX=repr(float(TAU_MAX)))
    sh = _shader("occ", declare, "effects/extao_occ.comp.glsl", defs)
    mx, my, mz = dsat.grid_dims(item, r)
    progress.note(f"Computing the extinction occlusion ({mx * my * mz / 1e6:.1f} M points)")
    nz, ny, nx = item.array.shape
    bits = bits_for(plain)
    t = math.tan(math.radians(float(plain["softness"])))
    sh.bind()
    sh.uniform_sampler("u_ext", table)
    sh.uniform_sampler("u_needed", need)
    sh.image("occ_img", target)
    sh.uniform_int("u_dims", (nx, ny, nz))
    sh.uniform_int("u_grid", (mx, my, mz))
    sh.uniform_int("u_step", int(r))
    sh.uniform_float("u_inv_levels", TAU_MAX / float((1 << bits) - 1))
    sh.uniform_float("u_ao_len", voxel_length(item))
    rad = ao_radii(plain)
    sh.uniform_int("u_radii", (*(rad + [rad[-1]] * (3 - len(rad))), len(rad)))
    sh.uniform_float("u_strength", factor(plain))
    if shadows:
        l, m = light_index(item, plain)
        sh.uniform_float("u_light_idx", (*map(float, l), float(m)))
        sh.uniform_float("u_cone", (t / (1.0 - t), float(plain["length"]), float(near_samples(plain)),
                                    near_end(plain)))
        dens = gpu_util.peek(("density", item.key))
        if dens is None:
            raise RuntimeError("extao: the volume's density texture is not built yet (gpu_raycast.density_texture)")
        from ..render import derived
        from ..render.desc import tf_mapping
        vmin, vmax = derived.value_range(item)
        tfs, tfo = tf_mapping(vmin, vmax, item.window)
        sh.uniform_sampler("u_density", dens)
        sh.uniform_sampler("u_lut", gpu_util.lut_texture(item.lut))
        sh.uniform_float("u_tf", (tfs, tfo, float(item.opacity_scale), float(item.lut.shape[0])))
    gpu.compute.dispatch(sh, -(-mx // 8), -(-my // 8), -(-mz // 8))
    stats["occ_passes"] += 1
    stats["occ_points"] += mx * my * mz


def occlusion_texture(item, plain):
    """The R16F grid of F at the points of step r (its own texture: a coarse grid, or without the gradient
    texture's w), filled by the compute pass, cached by volume_key."""
    key = volume_key(item, plain)
    r = grid_step(item, plain)
    mx, my, mz = dsat.grid_dims(item, r)

    def make():
        tex = gpu_util.texture_3d(np.zeros((mz, my, mx), np.float32), "R16F")
        fill_factor(item, plain, tex, r)
        return tex
    # an older grid of the same kind (with / without shadows) is superseded; the other kind stays (toggling the
    # shadows does not recompute)
    return gpu_util.texture(key, make, depth=mz, replaces=lambda k: k[:2] == ("extao_occ", item.key)
                            and k[4] == key[4] and k != key)


def gradient_w(item, plain):
    """With precomputed gradients F rides in the gradient texture's w (no fetch of its own per shaded sample),
    unless DSAT's occlusion volume holds w (DSAT comes first in the chain): then its own R16F grid. Step 1: the
    pass writes w; a coarse grid: the pass fills the R16F grid, which DSAT's upsampling pass
    (dsat_upsample.comp.glsl) interpolates into w at every needed voxel."""
    if _dsat_has_w(item):
        return None
    r = grid_step(item, plain)
    key = volume_key(item, plain) + ("w",)
    if r == 1:
        return key, lambda tex: fill_factor(item, plain, tex, 1)
    return key, lambda tex: _upsample_into_w(item, plain, tex)


def _upsample_into_w(item, plain, gradient_tex):
    import gpu
    from ..render import progress, shaders
    r = grid_step(item, plain)
    grid = occlusion_texture(item, plain)
    need = _needed_texture(item)

    def declare(info):
        info.sampler(0, "FLOAT_3D", "u_grid_occ")
        info.sampler(1, "FLOAT_3D", "u_needed")
        info.image(0, "RGBA16F", "FLOAT_3D", "occ_img", qualifiers={"READ", "WRITE"})
        info.push_constant("IVEC3", "u_dims")
        info.push_constant("INT", "u_step")
    sh = _shader("upsample", declare, "effects/dsat_upsample.comp.glsl")
    nz, ny, nx = item.array.shape
    progress.note("Interpolating the extinction occlusion")
    sh.bind()
    sh.uniform_sampler("u_grid_occ", grid)
    sh.uniform_sampler("u_needed", need)
    sh.image("occ_img", gradient_tex)
    sh.uniform_int("u_dims", (nx, ny, nz))
    sh.uniform_int("u_step", int(r))
    mx, my, mz = dsat.grid_dims(item, r)
    gpu.compute.dispatch(sh, -(-mx // 8), -(-my // 8), -(-mz // 8))
    stats["upsamples"] += 1
    del grid
    gpu_util.drop(lambda k: k[:2] == ("extao_occ", item.key))  # w holds it now


def prepare(item, plain, view, defines):
    if not _in_w(defines):
        occlusion_texture(item, plain)


def bind(shader, item, plain, view):
    if plain.get("shadows"):
        lw = light_world(item, light_index(item, plain)[0])
        gpu_util.set_uniform(shader, "u_extao_light", (*map(float, lw), 1.0 if plain.get("head", True) else 0.0))
    else:
        gpu_util.set_uniform(shader, "u_extao_light", (0.0, 0.0, 1.0, 1.0))
    try:
        shader.uniform_from_name("u_extao")
    except ValueError:
        return  # F in the gradient texture's w (filled by the core through gradient_w)
    scale, offset = dsat.grid_map(item, grid_step(item, plain))
    gpu_util.set_uniform(shader, "u_extao_scale", (*scale, 0.0))
    gpu_util.set_uniform(shader, "u_extao_offset", (*offset, 0.0))
    shader.uniform_sampler("u_extao", occlusion_texture(item, plain))


# ----------------------------------------------------------------------------------------------- numpy reference
def reference_tau(item):
    """float64 optical depth per reference length of every voxel: min(-log1p(-alpha), TAU_MAX) of the TF alpha
    at the unorm16 density (the ray caster's classification at the voxel centre)."""
    from ..render import derived
    vn = derived.density_unorm16(item).astype(np.float64) / 65535.0
    a = dsat.opacity_of(item, vn)
    with np.errstate(divide="ignore"):
        return np.minimum(-np.log1p(-a), TAU_MAX)  # a = 1: inf -> the cap


def reference_levels(item, plain):
    """The quantised extinction (float64 integers): round half up of tau / TAU_MAX * (2^B - 1)."""
    levels = float((1 << bits_for(plain)) - 1)
    return np.floor(reference_tau(item) * (levels / TAU_MAX) + 0.5)


class RefTable:
    """The reference's own float64 summed-area table of the levels (integers < 2^53: exact) and its box means."""

    def __init__(self, q, unit):
        self.shape = np.array(q.shape)
        self.S = np.zeros(tuple(n + 1 for n in q.shape))
        self.S[1:, 1:, 1:] = np.cumsum(np.cumsum(np.cumsum(q, 0), 1), 2)
        self.unit = unit  # optical depth per reference length of one level

    def box_sum(self, lo, hi):
        """Sum of the levels over [lo, hi) (z, y, x; clamped to the volume) and the voxel count."""
        lo = np.clip(lo, 0, self.shape)
        hi = np.clip(hi, lo, self.shape)
        S = self.S
        z0, y0, x0 = lo[..., 0], lo[..., 1], lo[..., 2]
        z1, y1, x1 = hi[..., 0], hi[..., 1], hi[..., 2]
        tot = (S[z1, y1, x1] - S[z0, y1, x1] - S[z1, y0, x1] - S[z1, y1, x0]
               + S[z0, y0, x1] + S[z0, y1, x0] + S[z1, y0, x0] - S[z0, y0, x0])
        return tot, np.prod(hi - lo, axis=-1)

    def mean_tau(self, lo, hi):
        tot, cnt = self.box_sum(lo, hi)
        return np.where(cnt > 0, tot / np.maximum(cnt, 1), 0.0) * self.unit


def reference_table(item, plain):
    from ..render import derived
    bits = bits_for(plain)

    def build():
        return RefTable(reference_levels(item, plain), TAU_MAX / float((1 << bits) - 1))
    return derived.cached(("extao_ref", item.key, bits) + _tf_key(item), build)


def reference_occ(item, plain, v_zyx, table=None):
    """Ambient occlusion at voxels v (N, 3; z, y, x): the mean over the 8 voxel-centred octants of
    1 - exp(-tau), tau = sum over the nested shells (ao_radii) of the shell's mean extinction x its depth."""
    T = reference_table(item, plain) if table is None else table
    g = float(np.prod(spacing(item)) ** (1.0 / 3.0)) / ref_mm(item)  # reference lengths per voxel (geometric)
    v = np.asarray(v_zyx, np.int64)
    occ = np.zeros(len(v))
    for o in range(8):
        bit = np.array([(o >> 2) & 1, (o >> 1) & 1, o & 1])  # z, y, x bits (the order does not matter: all 8)
        tau = np.zeros(len(v))
        prev_sum, prev_cnt, prev_r = np.zeros(len(v)), np.zeros(len(v)), 0
        for r in ao_radii(plain):
            tot, cnt = T.box_sum(v - r * (1 - bit), v + 1 + r * bit)
            shell = cnt - prev_cnt
            tau += np.where(shell > 0, (tot - prev_sum) / np.maximum(shell, 1), 0.0) * T.unit * ((r - prev_r) * g)
            prev_sum, prev_cnt, prev_r = tot, cnt, r
        occ += -np.expm1(-tau)
    return occ / 8.0


def reference_transmittance(item, plain, p_xyz, l_idx, m_ref, table=None):
    """Transmittance of the shadow cone from points p (N, 3; x, y, z index space, float) toward l (unit index
    direction); m_ref: reference lengths per index unit along l."""
    from ..render import derived
    from ..render.sampling import trilinear
    T = reference_table(item, plain) if table is None else table
    p = np.asarray(p_xyz, np.float64)
    l = np.asarray(l_idx, np.float64)
    tau = np.zeros(len(p))
    n_near = near_samples(plain)
    if n_near:  # the near part: the central ray through the post-classified density (the ray caster's field)
        vn = derived.density_unorm16(item).astype(np.float64) / 65535.0
        for s in range(n_near):
            a = dsat.opacity_of(item, trilinear(vn, p + (0.5 + (s + 0.5) * NEAR_STEP) * l))
            with np.errstate(divide="ignore"):
                tau += np.minimum(-np.log1p(-a), TAU_MAX) * (NEAR_STEP * m_ref)
    for e, h in shadow_boxes(plain):
        c = p + (e + h) * l
        lo = np.floor(c - h + 0.5).astype(np.int64)[:, ::-1]
        hi = np.floor(c + h + 0.5).astype(np.int64)[:, ::-1]
        tau += T.mean_tau(lo, hi) * (2.0 * h * m_ref)
    return np.exp(-tau)


def reference_grid(item, plain, g_zyx):
    """F = (1 - k occ) (1 - ks (1 - T)) at grid points g (N, 3; z, y, x grid indices of step r), float16 as the pass
    stores it."""
    r = grid_step(item, plain)
    v = np.asarray(g_zyx, np.int64) * r
    occ = reference_occ(item, plain, v)
    k, ks = factor(plain)
    F = 1.0 - k * occ
    if plain.get("shadows"):
        l, m = light_index(item, plain)
        T = reference_transmittance(item, plain, v[:, ::-1].astype(np.float64), l, m)
        F = F * (1.0 - ks * (1.0 - T))
    return dsat._half(F)


def reference_factor(item, plain, p_xyz, settings):
    """F at samples p as the GPU reads it: trilinear on the grid (its own texture, or w at step 1); at r > 1 in
    w, the grid first interpolated at the 8 voxels the sample reads (rounded to half, as the upsampling stores)."""
    from ..render.desc import use_gradient_texture
    r = grid_step(item, plain)
    in_w = item.shading and use_gradient_texture(item, settings) and not _dsat_has_w(item)
    if r > 1 and in_w:
        nz, ny, nx = item.array.shape
        vidx, vw = dsat._trilinear_corners(p_xyz, (nx, ny, nz))
        vox, inv = np.unique(vidx.reshape(-1, 3), axis=0, return_inverse=True)
        gidx, gwt = dsat._trilinear_corners(vox[:, ::-1] / r, dsat.grid_dims(item, r))
        flat, ginv = np.unique(gidx.reshape(-1, 3), axis=0, return_inverse=True)
        Fg = reference_grid(item, plain, flat)[ginv.reshape(-1)].reshape(gidx.shape[:2])
        Fv = dsat._half(np.sum(gwt * Fg, axis=1))
        return np.sum(vw * Fv[inv.reshape(-1)].reshape(vw.shape), axis=1)
    idx, w = dsat._trilinear_corners(p_xyz / r, dsat.grid_dims(item, r))
    flat, inv = np.unique(idx.reshape(-1, 3), axis=0, return_inverse=True)
    Fg = reference_grid(item, plain, flat)[inv.reshape(-1)].reshape(w.shape)
    return np.sum(w * Fg, axis=1)


def reference_shade(item, plain, col, s):
    col = np.array(col, np.float64, copy=True)
    if len(col) == 0:
        return col
    F = reference_factor(item, plain, s.p, s.settings)[:, None]
    if plain.get("shadows") and item.shading and not plain.get("head", True):
        L = light_world(item, light_index(item, plain)[0])
        nmat = np.linalg.inv(np.asarray(item.index_to_world, np.float64)[:3, :3]).T
        n = s.grad @ nmat.T
        l2 = np.sum(n * n, axis=-1)
        ok = l2 > 1e-20
        n[ok] /= np.sqrt(l2[ok])[:, None]
        ndl = np.where(ok, np.abs(n @ L), 1.0)
        ka, kd = s.settings.ambient, s.settings.diffuse
        # the sun's diffuse term instead of the head light's (s.light[0] = ka + kd |n.V|); the highlight stays
        col = col + s.tf[:, :3] * (ka + kd * ndl - s.light[0])[:, None]
    return col * F


# ----------------------------------------------------------------------------------------- the effect
class _ExtAO(Effect):
    """Extinction-SAT ambient occlusion and soft shadows (docs/extao.md)."""
    NAME = NAME
    SCOPE = SCOPE
    DEFINE = DEFINE
    MODES = MODES
    HOOKS = HOOKS
    SAMPLERS = SAMPLERS
    PUSH = PUSH
    DEFAULTS = DEFAULTS
    Settings = globals().get("Settings")  # None outside Blender
    enabled = staticmethod(enabled)
    plain = staticmethod(plain)
    draw = staticmethod(draw)
    adjust_item = staticmethod(adjust_item)
    gradient_w = staticmethod(gradient_w)
    prepare = staticmethod(prepare)
    bind = staticmethod(bind)
    reference_shade = staticmethod(reference_shade)

    def defines(self, plain, settings=None):
        return defines(plain)

    def resources(self, kind, defines):
        return list(variant_resources(kind, defines))


EFFECT = _ExtAO()
