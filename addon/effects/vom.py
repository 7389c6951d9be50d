"""VOM: Vicinity Occlusion Maps -- screen-space ambient occlusion and halos (thesis ch. 5.2, techniques.md item 2).

Pipeline per view (docs/vom.md):

1. **Pass 1, in the ray march** (``gpu_shaders/effects/vom.glsl``, only in variants with ``USE_VOM``, DVR only):
   a third fragment output ``out_vom`` (RG32F) = (eye distance of the first sample where the accumulated
   opacity reaches ``opacity`` -- default 0.95, "full opacity" --, coverage 1/0). Same units as the Depth pass.
2. **VOM maps** (``vom_maps``, numpy, once per view after compositing): per pixel the nearest VOM sample over
   all volumes; normalised to the thesis convention ``d = (far - z) / (far - near)`` (1 = nearest,
   0 = farthest and background) with ``near``/``far`` the camera depths of the nearest and farthest corner of the
   union of the VOM volumes' bounding boxes in this view (clamped to the camera's clip range); quantised to
   16 bits ``dq = floor(d * 65535 + 0.5)``; coverage mask ``cov``.
3. **VOM** = two exclusive uint32 2D SATs (``sat.sat2d_uint32`` layout) of ``dq`` and ``cov``, stacked as layers
   1 and 2 of a (3, H+1, W+1) table (layer 0 zero). Built in numpy and uploaded bit-exactly, or on the GPU with
   the compute scans (``sat.build_sat2d_layers_gpu``): setting ``sat_build``.
4. **Screen-space pass** (``gpu_shaders/effects/vom_post.frag.glsl``; numpy ``apply_numpy``): box of half-size
   ``(sx, sy)`` around each pixel, intersected with the image (mean over the pixels inside):

   - AO (5.3-5.6), covered pixels: ``avg = sum(dq) / sum(cov) / 65535``; ``occ = (avg - d) * factor_vic``;
     ``dark = smoothstep(0, 0.99, occ)``; ``C = (1 - dark) C + dark (Color_vic, 1)``.
   - External halo (5.7-5.9), background pixels: ``avg = sum(dq) / N / 65535`` over all N box pixels;
     ``int = clamp(avg * factor_halo, 0, 1)``; ``C = (1 - int) C + int (Color_halo, 1)``.
   - Internal halo (5.10), covered pixels where ``avg - d > threshold`` (compared exactly in integers):
     ``int = clamp((avg - d) * factor_halo, 0, 1)``, same blend. AO is applied before the halos.

   Blends are premultiplied towards an opaque colour, so with film transparency the halo adds alpha and the
   composited result over any background equals the opaque-film result.

5. **Halo around one label** (setting ``label`` > 0; pass-1 variant ``USE_VOM_LABEL`` with the label volume as an
   R16 unorm texture, nearest voxel by texelFetch; post define ``VOM_LABEL``): a fourth output ``out_vom_label``
   = the label's VOM sample as if it were rendered alone (its samples composited on their own, depth where that
   opacity reaches the threshold; rays stopped early by nearer structures march on over label samples only).
   Normalised like ``dq`` into ``dql``/``covl``, SAT layers 3 and 4. Both halo kinds are replaced by one halo:
   ``int = clamp(sum(dql) / N / 65535 * factor_halo)`` on every pixel the label does not cover, unless the full
   VOM says a nearer structure covers it: ``cov and dq * sum(covl) > sum(dql)`` (exact uint, <= 65535 * 65537).
   It is drawn over the background and over farther structures alike; AO is unchanged.

Exactness: 16-bit depth -> any box of <= 65537 pixels (256 x 256) is exact (docs/sat.md); the vicinity is
checked against that bound (``check_vicinity``); the coverage table is exact for any image.
"""
from __future__ import annotations

import time

import numpy as np

try:  # the reference is pure numpy; only the UI needs bpy
    import bpy
    from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                           IntVectorProperty)
except ImportError:  # pragma: no cover
    bpy = None

from . import sat

NAME = "vom"
SCOPE = "scene"
DEFINE = "USE_VOM"
MODES = ("DVR",)
SAMPLERS = []
PUSH = [("FLOAT", "u_vom_opacity")]
OUTPUTS = [("VEC2", "out_vom", "RG32F")]  # (eye distance of the VOM sample, coverage)
# Only in the label variant (setting ``label`` > 0, define USE_VOM_LABEL): the label volume (R16 unorm of the ids,
# nearest voxel by texelFetch), the label id and a fourth output (first-hit eye distance of that label, coverage).
LABEL_DEFINE = "USE_VOM_LABEL"
LABEL_SAMPLERS = [("FLOAT_3D", "u_vom_labels")]
LABEL_PUSH = [("INT", "u_vom_label")]
LABEL_OUTPUTS = [("VEC2", "out_vom_label", "RG32F")]
MAX_LABEL = 65535

DEPTH_BITS = 16
LEVELS = (1 << DEPTH_BITS) - 1
BACKGROUND_DEPTH = 1.0e10  # = render.desc.BACKGROUND_DEPTH (not imported: keeps this module bpy-free)

#: timings (s) of the last post_gpu call: maps, table, shade (incl. upload and read-back), total
last_timing = {}

if bpy is not None:
    class Settings(bpy.types.PropertyGroup):
        enabled: BoolProperty(name="Vicinity Occlusion Maps", default=False,
                              description="Screen-space ambient occlusion and halos from the depth of the first "
                                          "fully opaque sample (thesis 5.2)")
        opacity: FloatProperty(name="Full Opacity", default=0.95, min=0.01, max=1.0,
                               description="Accumulated opacity at which a ray's VOM depth is taken (rays stopped "
                                           "by early termination count as reaching it)")
        size: IntVectorProperty(name="Vicinity", size=2, default=(21, 21), min=1, max=255,
                                description="Vicinity box in pixels (x, y); half-size = size // 2, so the box is "
                                            "2*(size//2)+1 (thesis: 10x10 to 25x25)")
        ao: BoolProperty(name="Ambient Occlusion", default=True,
                         description="Darken pixels whose vicinity is nearer (eq. 5.3-5.6)")
        factor_vic: FloatProperty(name="AO Factor", default=2.0, min=0.0, max=50.0,
                                  description="factor_vic of eq. 5.4")
        color_vic: FloatVectorProperty(name="AO Color", subtype="COLOR", size=3, default=(0.0, 0.0, 0.0),
                                       min=0.0, max=1.0, description="Color_vic of eq. 5.6")
        halo_external: BoolProperty(name="Halos", default=False,
                                    description="Halos over the background around opaque structures (eq. 5.7-5.9)")
        halo_internal: BoolProperty(name="Internal Halos", default=False,
                                    description="Halos over farther structures at depth discontinuities (eq. 5.10)")
        factor_halo: FloatProperty(name="Halo Factor", default=2.0, min=0.0, max=50.0,
                                   description="factor_halo of eq. 5.8 / 5.10")
        color_halo: FloatVectorProperty(name="Halo Color", subtype="COLOR", size=3, default=(0.25, 0.45, 1.0),
                                        min=0.0, max=1.0, description="Color_halo of eq. 5.9")
        halo_threshold: FloatProperty(name="Depth Threshold", default=0.05, min=0.0, max=1.0,
                                      description="Internal halos only where the vicinity's mean depth is nearer "
                                                  "than the pixel by more than this (normalised depth)")
        label: IntProperty(name="Halo Label", default=0, min=0, max=MAX_LABEL,
                           description="Halos around this segmented structure only (label id of the imported "
                                       "label volume; 0 = all structures): its first-hit depth alone builds the "
                                       "halo, nearer structures occlude it (thesis 5.2)")
        sat_build: EnumProperty(
            name="VOM Build", default="NUMPY",
            items=[("NUMPY", "CPU (numpy)", "Summed-area tables in numpy, uploaded bit-exactly"),
                   ("GPU", "GPU (compute)", "Summed-area tables built with compute shaders")])


def enabled(settings) -> bool:
    return bool(settings.enabled) and bool(settings.ao or settings.halo_external or settings.halo_internal)


def plain(settings) -> dict:
    return {"opacity": float(settings.opacity), "size": tuple(int(v) for v in settings.size),
            "ao": bool(settings.ao), "factor_vic": float(settings.factor_vic),
            "color_vic": tuple(float(c) for c in settings.color_vic),
            "halo_external": bool(settings.halo_external), "halo_internal": bool(settings.halo_internal),
            "factor_halo": float(settings.factor_halo), "color_halo": tuple(float(c) for c in settings.color_halo),
            "halo_threshold": float(settings.halo_threshold), "sat_build": str(settings.sat_build),
            "label": int(settings.label)}


DEFAULTS = {"opacity": 0.95, "size": (21, 21), "ao": True, "factor_vic": 2.0, "color_vic": (0.0, 0.0, 0.0),
            "halo_external": False, "halo_internal": False, "factor_halo": 2.0, "color_halo": (0.25, 0.45, 1.0),
            "halo_threshold": 0.05, "sat_build": "NUMPY", "label": 0}


def draw(layout, settings):
    box = layout.box()
    box.prop(settings, "enabled")
    if not settings.enabled:
        return
    box.prop(settings, "opacity")
    box.prop(settings, "size")
    col = box.column(align=True)
    col.prop(settings, "ao")
    sub = col.column(align=True)
    sub.active = settings.ao
    sub.prop(settings, "factor_vic")
    sub.prop(settings, "color_vic")
    col = box.column(align=True)
    col.prop(settings, "halo_external")
    col.prop(settings, "halo_internal")
    sub = col.column(align=True)
    sub.active = settings.halo_external or settings.halo_internal
    sub.prop(settings, "factor_halo")
    sub.prop(settings, "color_halo")
    row = sub.row()
    row.active = settings.halo_internal and settings.label == 0
    row.prop(settings, "halo_threshold")
    sub.prop(settings, "label")
    box.prop(settings, "sat_build")
    sx, sy = half_size(settings.size)
    n = (2 * sx + 1) * (2 * sy + 1)
    if n <= sat.max_box_voxels(DEPTH_BITS):
        box.label(text=f"Box {2 * sx + 1} x {2 * sy + 1} px: exact 16-bit depth sums")
    else:
        box.label(text=f"Box of {n} px > {sat.max_box_voxels(DEPTH_BITS)}: too large", icon="ERROR")


def label_of(plain) -> int:
    """The structure whose halo is drawn alone (0 = all structures: the plain VOM halos)."""
    return int(plain.get("label", 0) or 0)


def defines(plain) -> dict:
    """Pass-1 variant defines (the ray march only records the VOM depth; the post pass has its own variant)."""
    d = {DEFINE: "1"}
    if label_of(plain) > 0:
        d[LABEL_DEFINE] = "1"
    return d


def variant_resources(attr, defines):
    """SAMPLERS / PUSH / OUTPUTS of one pass-1 variant (gpu_raycast._variant_list): the label resources only in
    the label variant."""
    base = {"SAMPLERS": SAMPLERS, "PUSH": PUSH, "OUTPUTS": OUTPUTS}[attr]
    if LABEL_DEFINE in defines:
        return base + {"SAMPLERS": LABEL_SAMPLERS, "PUSH": LABEL_PUSH, "OUTPUTS": LABEL_OUTPUTS}[attr]
    return base


def post_defines(plain) -> dict:
    d = {}
    if plain.get("ao"):
        d["VOM_AO"] = "1"
    if plain.get("halo_external"):
        d["VOM_HALO_EXT"] = "1"
    if plain.get("halo_internal"):
        d["VOM_HALO_INT"] = "1"
    if label_of(plain) > 0 and (plain.get("halo_external") or plain.get("halo_internal")):
        d["VOM_LABEL"] = "1"
    return d


def labels_texture(item, texture_cache):
    """The item's label volume as an R16 unorm texture of the ids (exact for ids <= 65535); a 1^3 zero texture
    when the volume has no labels (then no sample matches a label > 0)."""
    import gpu
    from ..errors import FabricaError
    from ..render.gpu_raycast import _buf
    lab = item.labels
    if lab is None:
        return texture_cache(("vom_labels", None), lambda: gpu.types.GPUTexture((1, 1, 1), format="R16",
                                                                             data=_buf(np.zeros(1))))
    if lab.shape != item.array.shape:
        raise FabricaError(f"label volume {lab.shape} does not match the density {item.array.shape}")

    def make():
        if lab.size and (int(lab.min()) < 0 or int(lab.max()) > MAX_LABEL):
            raise FabricaError(f"label ids must lie in 0..{MAX_LABEL} for the VOM label halo")
        nz, ny, nx = lab.shape
        return gpu.types.GPUTexture((nx, ny, nz), format="R16", data=_buf(lab / np.float32(MAX_LABEL)))
    return texture_cache(("vom_labels", item.key), make, depth=lab.shape[0])


def bind(shader, item, plain, set_uniform, texture_cache):
    set_uniform(shader, "u_vom_opacity", float(plain["opacity"]))
    if label_of(plain) > 0:
        set_uniform(shader, "u_vom_label", label_of(plain))
        shader.uniform_sampler("u_vom_labels", labels_texture(item, texture_cache))


# ----------------------------------------------------------------------------------------------- geometry
def half_size(size):
    """(sx, sy) half-sizes of a vicinity (x, y) in pixels: size // 2 (at least 0)."""
    sx, sy = (int(v) for v in size)
    return max(0, sx // 2), max(0, sy // 2)


def check_vicinity(plain, width, height):
    """FabricaError if the largest box queried (the vicinity, clamped to the image) could overflow uint32."""
    sx, sy = half_size(plain["size"])
    sat.check_box((min(2 * sy + 1, height), min(2 * sx + 1, width)), DEPTH_BITS)


def _vom_items(desc):
    return [i for i, it in enumerate(desc.volumes) if NAME in (it.effects or {}) and it.mode in MODES]


def depth_range(items, view):
    """(near, far): camera depths of the nearest / farthest bounding-box corner over ``items`` in ``view``,
    clamped to the camera's clip range. Orthographic and perspective alike (depth = -z in camera space)."""
    from ..render.desc import rays_for
    V = np.asarray(view.view_matrix, np.float64)
    zs = []
    for it in items:
        nz, ny, nx = it.array.shape
        c = np.array([[x, y, z, 1.0] for x in (-0.5, nx - 0.5) for y in (-0.5, ny - 0.5) for z in (-0.5, nz - 0.5)])
        cam = (V @ np.asarray(it.index_to_world, np.float64) @ c.T).T
        zs.append(-cam[:, 2])
    if not zs:
        return 0.0, 1.0
    r = rays_for(view, items[0].index_to_world)
    near = max(float(np.min(zs)), r.near)
    far = min(float(np.max(zs)), r.far)
    if not far > near:
        far = near + 1e-6
    return near, far


def vom_maps(desc, view, extras):
    """Pass-1 outputs of all VOM volumes -> {'dq' uint32 (H, W), 'cov' uint32 0/1, 'd' float64 normalised,
    'z' nearest eye distance, 'near', 'far'}. Volumes without the output (other modes) are uncovered."""
    H, W = view.height, view.width
    z = np.full((H, W), np.inf)
    idx = _vom_items(desc)
    for i in idx:
        o = extras[i].get("out_vom") if i < len(extras) else None
        if o is None:
            continue
        zi = np.where(o[..., 1] > 0.5, o[..., 0].astype(np.float64), np.inf)
        z = np.minimum(z, zi)
    cov = np.isfinite(z)
    near, far = depth_range([desc.volumes[i] for i in idx], view)

    def normalise(z, cov):
        d = np.where(cov, np.clip((far - np.where(cov, z, far)) / (far - near), 0.0, 1.0), 0.0)
        return d, np.floor(d * LEVELS + 0.5).astype(np.uint32)
    d, dq = normalise(z, cov)
    out = {"dq": dq, "cov": cov.astype(np.uint32), "d": d, "z": np.where(cov, z, BACKGROUND_DEPTH),
           "near": near, "far": far}
    # label variant: the chosen label's first-hit depth over all VOM volumes, on the same depth scale
    zl = np.full((H, W), np.inf)
    for i in idx:
        o = extras[i].get("out_vom_label") if i < len(extras) else None
        if o is not None:
            zl = np.minimum(zl, np.where(o[..., 1] > 0.5, o[..., 0].astype(np.float64), np.inf))
    covl = np.isfinite(zl)
    out["dl"], out["dql"] = normalise(zl, covl)
    out["covl"] = covl.astype(np.uint32)
    return out


def tables(dq, cov, dql=None, covl=None):
    """The VOM as one uint32 array (3, H+1, W+1): layer 0 zero, 1 = SAT of dq, 2 = SAT of cov (sat2d_uint32);
    with a label map also 3 = SAT of the label's dq, 4 = SAT of its coverage (5, H+1, W+1)."""
    H, W = dq.shape
    layers = [dq, cov] + ([dql, covl] if dql is not None else [])
    S = np.zeros((len(layers) + 1, H + 1, W + 1), np.uint32)
    for i, q in enumerate(layers, 1):
        S[i] = sat.sat2d_uint32(q)
    return S


# ----------------------------------------------------------------------------------------------- numpy model
def smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def box_sums(S, sx, sy):
    """Per pixel: (sum of dq, sum of cov, pixel count) over the clamped box [y-sy, y+sy+1) x [x-sx, x+sx+1)."""
    H, W = S.shape[1] - 1, S.shape[2] - 1
    Y, X = np.mgrid[0:H, 0:W]
    lo = np.stack([Y - sy, X - sx], axis=-1)
    hi = np.stack([Y + sy + 1, X + sx + 1], axis=-1)
    sd, n = sat.box_sum2d(S[1], lo, hi)
    sc, _ = sat.box_sum2d(S[2], lo, hi)
    return sd, sc, n


def label_halo_numpy(S, dq, cov, covl, sx, sy):
    """Label halo intensity before the factor: (mean label depth over all box pixels, mask of the pixels that get
    it). A pixel gets the halo iff the label does not cover it and no structure nearer than the label's mean
    depth in the box covers it: not (cov and dq * sum(cov_l) > sum(dq_l)) (exact integers: <= 65535 * 65537)."""
    H, W = dq.shape
    Y, X = np.mgrid[0:H, 0:W]
    lo = np.stack([Y - sy, X - sx], axis=-1)
    hi = np.stack([Y + sy + 1, X + sx + 1], axis=-1)
    sdl, n = sat.box_sum2d(S[3], lo, hi)
    scl, _ = sat.box_sum2d(S[4], lo, hi)
    sdl, scl = sdl.astype(np.int64), scl.astype(np.int64)
    occluded = cov.astype(bool) & (dq.astype(np.int64) * scl > sdl)
    return sdl / (LEVELS * n), ~covl.astype(bool) & ~occluded


def apply_numpy(rgba, dq, cov, plain, S=None, dql=None, covl=None):
    """The screen-space pass in float64: the composited premultiplied ``rgba`` (H, W, 4) -> new rgba.
    With ``label`` > 0 (and the label maps ``dql``/``covl``), both halo kinds are replaced by the label halo."""
    C = np.array(rgba, np.float64, copy=True)
    use_label = label_of(plain) > 0
    if use_label and dql is None:
        dql, covl = np.zeros_like(dq), np.zeros_like(cov)
    S = (tables(dq, cov, dql, covl) if use_label else tables(dq, cov)) if S is None else S
    sx, sy = half_size(plain["size"])
    sd, sc, n = box_sums(S, sx, sy)
    dqi = dq.astype(np.int64)
    c = cov.astype(bool)
    d = dqi / LEVELS
    if plain.get("ao"):
        with np.errstate(invalid="ignore", divide="ignore"):
            avg = np.where(c, sd / (LEVELS * np.maximum(sc, 1)), 0.0)
        dark = np.where(c, smoothstep(0.0, 0.99, (avg - d) * plain["factor_vic"]), 0.0)
        C = (1 - dark)[..., None] * C + dark[..., None] * np.array([*plain["color_vic"], 1.0])
    if use_label and (plain.get("halo_external") or plain.get("halo_internal")):
        avg_l, gets = label_halo_numpy(S, dq, cov, covl, sx, sy)
        w = np.clip(np.where(gets, avg_l * plain["factor_halo"], 0.0), 0.0, 1.0)
        C = (1 - w)[..., None] * C + w[..., None] * np.array([*plain["color_halo"], 1.0])
    elif plain.get("halo_external") or plain.get("halo_internal"):
        avg = sd / (LEVELS * n)
        w = np.zeros(dq.shape)
        if plain.get("halo_external"):
            w = np.where(~c, avg * plain["factor_halo"], w)
        if plain.get("halo_internal"):
            thr_q = int(round(plain["halo_threshold"] * LEVELS))
            diff = sd - dqi * n
            gate = c & (diff > 0) & (diff > thr_q * n)
            w = np.where(gate, (avg - d) * plain["factor_halo"], w)
        w = np.clip(w, 0.0, 1.0)
        C = (1 - w)[..., None] * C + w[..., None] * np.array([*plain["color_halo"], 1.0])
    return C


# numpy FAB_HOOK_COMPOSITED (reference.render_item)
def _nearest_label(labels, p):
    """Label id of the nearest voxel of index-space points p[..., (x, y, z)] (clamped), like texelFetch."""
    nz, ny, nx = labels.shape
    q = np.floor(p + 0.5).astype(np.int64)
    return labels[np.clip(q[..., 2], 0, nz - 1), np.clip(q[..., 1], 0, ny - 1), np.clip(q[..., 0], 0, nx - 1)]


def reference_begin(item, plain, settings, shape, geometry=None):
    st = {"z": np.full(shape, BACKGROUND_DEPTH), "thr": min(float(plain["opacity"]), settings.early_termination)}
    if label_of(plain) > 0:
        st.update(label=label_of(plain), labels=item.labels, geometry=geometry, ert=settings.early_termination,
                  zl=np.full(shape, BACKGROUND_DEPTH), al=np.zeros(shape), A=np.zeros(shape),
                  k=np.full(shape, -1, np.int64))
    return st


def _label_sample(state, hz, hy, a, t, dlen):
    """Composite label samples on their own; take the depth where that opacity reaches the threshold."""
    al = state["al"]
    al[hz, hy] += (1.0 - al[hz, hy]) * a
    reach = al[hz, hy] >= state["thr"]
    state["zl"][hz[reach], hy[reach]] = t[reach] / dlen[reach]
    return reach


def reference_composited(state, hz, hy, t, A_new, dlen, p=None, a=None):
    z = state["z"]
    first = (z[hz, hy] == BACKGROUND_DEPTH) & (A_new >= state["thr"])
    z[hz[first], hy[first]] = t[first] / dlen[first]
    if "label" in state and state["labels"] is not None:
        g = state["geometry"]
        zl = state["zl"]
        hitl = (zl[hz, hy] == BACKGROUND_DEPTH) & (_nearest_label(state["labels"], p) == state["label"])
        _label_sample(state, hz[hitl], hy[hitl], a[hitl], t[hitl], dlen[hitl])
        state["A"][hz, hy] = A_new
        state["k"][hz, hy] = np.rint((t - g["t0"][hz, hy]) / g["step"]).astype(np.int64)


def _label_after_termination(state):
    """Rays stopped by early termination before the label's own opacity reached the threshold march on over
    label samples only: the label's depth must not depend on what lies in front of it (gpu: vom_label_end)."""
    from ..render.reference import opacity_correct, trilinear
    g, zl = state["geometry"], state["zl"]
    active = (zl == BACKGROUND_DEPTH) & (state["k"] >= 0) & (state["A"] > state["ert"])
    k = state["k"] + 1
    active &= k < g["nsteps"]
    while active.any():
        ii = np.nonzero(active)
        t = g["t0"][ii] + k[ii] * g["step"]
        p = g["o"][ii] + t[:, None] * g["dirn"][ii]
        hit = _nearest_label(state["labels"], p) == state["label"]
        if hit.any():
            ca = g["alpha"](trilinear(g["vol"], p[hit]))
            hit[hit] = ca > 0
            ca = ca[ca > 0]
        if hit.any():
            hz, hy = ii[0][hit], ii[1][hit]
            reach = _label_sample(state, hz, hy, opacity_correct(ca, g["step"]), t[hit], g["dlen"][hz, hy])
            active[hz[reach], hy[reach]] = False
        k += 1
        active &= k < g["nsteps"]


def reference_end(state):
    z = state["z"]
    out = {"out_vom": np.stack([z, (z != BACKGROUND_DEPTH).astype(np.float64)], axis=-1).astype(np.float32)}
    if "label" in state:
        if state["labels"] is not None and state["geometry"] is not None:
            _label_after_termination(state)
        zl = state["zl"]
        out["out_vom_label"] = np.stack([zl, (zl != BACKGROUND_DEPTH).astype(np.float64)], -1).astype(np.float32)
    return out


def _active(plain):
    return bool(plain.get("ao") or plain.get("halo_external") or plain.get("halo_internal"))


def post_reference(desc, view, plain, rgba, depth, extras):
    if not _active(plain):
        return rgba
    check_vicinity(plain, view.width, view.height)
    m = vom_maps(desc, view, extras)
    return apply_numpy(rgba, m["dq"], m["cov"], plain, dql=m["dql"], covl=m["covl"]).astype(np.float32)


# ----------------------------------------------------------------------------------------------- GPU
_PUSH_POST = [("IVEC2", "u_vom_half"), ("FLOAT", "u_vom_factor_vic"), ("VEC3", "u_vom_color_vic"),
              ("FLOAT", "u_vom_factor_halo"), ("VEC3", "u_vom_color_halo"), ("INT", "u_vom_thr_q")]


def post_shader(plain):
    import gpu
    from ..render import gpu_raycast, shaders
    defs = post_defines(plain)
    key = ("vom_post",) + tuple(sorted(defs.items()))

    def make_info():
        info = gpu.types.GPUShaderCreateInfo()
        for k, v in sorted(defs.items()):
            info.define(k, v)
        for t, n in _PUSH_POST:
            info.push_constant(t, n)
        info.sampler(0, "FLOAT_2D", "u_color")
        info.sampler(1, "UINT_3D", "u_vom")
        info.vertex_in(0, "VEC2", "pos")
        info.fragment_out(0, "VEC4", "out_color")
        info.vertex_source(gpu_raycast._VERT)
        info.fragment_source(shaders.load_source("effects/vom_post.frag.glsl"))
        return info
    return shaders.get_shader(key, make_info)


def vom_texture_gpu(dq, cov, build="NUMPY", dql=None, covl=None):
    """The VOM on the GPU: R32UI (W+1, H+1, 3 or 5) in the layout of ``tables`` (numpy build + bit-exact upload,
    or the compute build)."""
    layers = [dq, cov] + ([dql, covl] if dql is not None else [])
    if build == "GPU":
        return sat.build_sat2d_layers_gpu(np.stack(layers))
    return sat.upload_uint32_texture_gpu(tables(*layers))


def post_gpu(desc, view, plain, rgba, depth, extras):
    """The screen-space pass on the GPU (inside the render's GPU context): composited rgba -> rgba."""
    if not _active(plain):
        return rgba
    import gpu
    from ..render import gpu_raycast
    t0 = time.perf_counter()
    W, H = view.width, view.height
    check_vicinity(plain, W, H)
    m = vom_maps(desc, view, extras)
    t1 = time.perf_counter()
    lab = label_of(plain) > 0
    tex = vom_texture_gpu(m["dq"], m["cov"], plain.get("sat_build", "NUMPY"), dql=m["dql"] if lab else None,
                          covl=m["covl"] if lab else None)
    t2 = time.perf_counter()
    col = gpu.types.GPUTexture((W, H), format="RGBA32F", data=gpu_raycast._buf(rgba))
    out = gpu.types.GPUTexture((W, H), format="RGBA32F")
    fb = gpu.types.GPUFrameBuffer(color_slots=(out,))
    sh = post_shader(plain)
    sx, sy = half_size(plain["size"])
    with fb.bind():
        gpu.state.blend_set("NONE")
        gpu.state.depth_test_set("NONE")
        sh.bind()
        vals = {"u_vom_half": (sx, sy), "u_vom_thr_q": int(round(plain["halo_threshold"] * LEVELS)),
                "u_vom_factor_vic": float(plain["factor_vic"]), "u_vom_color_vic": tuple(plain["color_vic"]),
                "u_vom_factor_halo": float(plain["factor_halo"]), "u_vom_color_halo": tuple(plain["color_halo"])}
        for name, v in vals.items():
            try:
                if name in ("u_vom_half", "u_vom_thr_q"):
                    sh.uniform_int(name, v)
                else:
                    sh.uniform_float(name, v)
            except ValueError:
                pass  # optimised out of this variant
        sh.uniform_sampler("u_color", col)
        sh.uniform_sampler("u_vom", tex)
        gpu_raycast._fullscreen(sh).draw(sh)
        buf = fb.read_color(0, 0, W, H, 4, 0, "FLOAT")
    buf.dimensions = W * H * 4
    res = np.asarray(buf, dtype=np.float32).reshape(H, W, 4)
    t3 = time.perf_counter()
    last_timing.clear()
    last_timing.update(maps=t1 - t0, table=t2 - t1, shade=t3 - t2, total=t3 - t0, build=plain.get("sat_build"))
    return res


def read_vom_texture_gpu(tex, H, W):
    """Read the VOM texture back (3, H+1, W+1) uint32 (tests)."""
    return sat.read_uint32_texture_gpu(tex, (3, H + 1, W + 1))
