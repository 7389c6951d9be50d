"""VOM: Vicinity Occlusion Maps -- screen-space ambient occlusion and halos (thesis ch. 5.2, techniques.md item 2).

Pipeline per view (docs/vom.md):

1. **Pass 1, in the ray march** (``gpu_shaders/effects/vom.glsl``, only in variants with ``USE_VOM``, DVR only;
   hooks ``composited`` and ``end``): a fragment output ``out_vom`` (RG32F) = (eye distance of the first sample
   where the accumulated opacity reaches ``min(opacity, early termination)`` -- default 0.95, "full opacity" --,
   coverage 1/0). Same units as the Depth pass.
2. **VOM maps**, once per view: per pixel the nearest VOM sample over all volumes; normalised to the thesis
   convention ``d = (far - z) / (far - near)`` (1 = nearest, 0 = farthest and background) with ``near``/``far``
   the camera depths of the nearest and farthest corner of the union of the VOM volumes' bounding boxes in this
   view (clamped to the camera's clip range); quantised to 16 bits ``dq = floor(d * 65535 + 0.5)``; coverage
   ``cov``. GPU: a compute pass (``vom_maps.comp.glsl``) straight from the pass-1 textures into the table's
   layers; reference: numpy (``vom_maps``).
3. **VOM** = two exclusive uint32 2D SATs (``sat.sat2d_uint32`` layout) of ``dq`` and ``cov``, layers 1 and 2 of
   a (3, H+1, W+1) table (layer 0 zero). GPU: the compute scans of ``sat_build.comp.glsl`` on that texture;
   reference: numpy cumsums (``tables``).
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

5. **Halo around one label** (setting ``label`` > 0; pass-1 variant ``USE_VOM_LABEL``, reading the core's label
   volume through ``FabSample.label``; post define ``VOM_LABEL``): a second output ``out_vom_label`` = the
   label's VOM sample as if it were rendered alone (its samples composited on their own, depth where that
   opacity reaches the threshold; rays stopped early by nearer structures march on over label samples only,
   respecting the visibility chain). Normalised like ``dq`` into ``dql``/``covl``, SAT layers 3 and 4. Both halo
   kinds are replaced by one halo: ``int = clamp(sum(dql) / N / 65535 * factor_halo)`` on every pixel the label
   does not cover, unless the full VOM says a nearer structure covers it: ``cov and dq * sum(covl) > sum(dql)``
   (exact uint, <= 65535 * 65537). It is drawn over the background and over farther structures alike.

Exactness: 16-bit depth -> any box of <= 65537 pixels (256 x 256) is exact (docs/sat.md); the vicinity is
checked against that bound (``check_vicinity``); the coverage table is exact for any image. The GPU maps are
float32 and the reference's float64, so a depth on a rounding boundary may quantise one level apart.
Up to MAX_VOLUMES volumes with VOM per frame.
"""
from __future__ import annotations
from ..render.effect import Effect

import time

import numpy as np

from . import sat
from .common import (BoolProperty, FloatProperty, FloatVectorProperty, IntProperty, IntVectorProperty, bpy, section,
                     toggled)
from ..render import gpu_util

NAME = "vom"
SCOPE = "scene"
DEFINE = "USE_VOM"
MODES = ("DVR",)
PUSH = [("FLOAT", "u_vom_opacity")]
OUTPUTS = [("VEC2", "out_vom", "RG32F")]  # (eye distance of the VOM sample, coverage)
# Only in the label variant (setting ``label`` > 0, define USE_VOM_LABEL): the label id and a second output
# (first-hit eye distance of that label, coverage). The label volume is the core's (needs "labels").
LABEL_DEFINE = "USE_VOM_LABEL"
LABEL_PUSH = [("INT", "u_vom_label")]
LABEL_OUTPUTS = [("VEC2", "out_vom_label", "RG32F")]
MAX_LABEL = 65535
MAX_VOLUMES = 8

DEPTH_BITS = 16
LEVELS = (1 << DEPTH_BITS) - 1
BACKGROUND_DEPTH = 1.0e10  # = render.desc.BACKGROUND_DEPTH (not imported: keeps this module bpy-free)

#: timings (s) of the last post_gpu call: maps + table, shade, total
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


def enabled(settings) -> bool:
    return bool(settings.enabled) and bool(settings.ao or settings.halo_external or settings.halo_internal)


def plain(settings) -> dict:
    return {"opacity": float(settings.opacity), "size": tuple(int(v) for v in settings.size),
            "ao": bool(settings.ao), "factor_vic": float(settings.factor_vic),
            "color_vic": tuple(float(c) for c in settings.color_vic),
            "halo_external": bool(settings.halo_external), "halo_internal": bool(settings.halo_internal),
            "factor_halo": float(settings.factor_halo), "color_halo": tuple(float(c) for c in settings.color_halo),
            "halo_threshold": float(settings.halo_threshold), "label": int(settings.label)}


DEFAULTS = {"opacity": 0.95, "size": (21, 21), "ao": True, "factor_vic": 2.0, "color_vic": (0.0, 0.0, 0.0),
            "halo_external": False, "halo_internal": False, "factor_halo": 2.0, "color_halo": (0.25, 0.45, 1.0),
            "halo_threshold": 0.05, "label": 0}


@section
def draw(box, settings):
    box.prop(settings, "opacity")
    box.prop(settings, "size")
    toggled(box, settings, "ao", "factor_vic", "color_vic")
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


def needs(plain):
    return {"labels"} if label_of(plain) > 0 else set()


HOOKS = {"composited": "vom_composited", "end": "vom_end"}


def variant_resources(attr, defines):
    """SAMPLERS / PUSH / OUTPUTS of one pass-1 variant: the label resources only in the label variant."""
    base = {"SAMPLERS": [], "PUSH": PUSH, "OUTPUTS": OUTPUTS}[attr]
    if LABEL_DEFINE in defines:
        return base + {"SAMPLERS": [], "PUSH": LABEL_PUSH, "OUTPUTS": LABEL_OUTPUTS}[attr]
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


def bind(shader, item, plain, view):
    from ..render import gpu_util
    gpu_util.set_uniform(shader, "u_vom_opacity", float(plain["opacity"]))
    if label_of(plain) > 0:
        if label_of(plain) > MAX_LABEL:
            from ..errors import FabricaError
            raise FabricaError(f"VOM halo label {label_of(plain)} is above the largest label id {MAX_LABEL}")
        gpu_util.set_uniform(shader, "u_vom_label", label_of(plain), kind="int")


# ----------------------------------------------------------------------------------------------- geometry
def half_size(size):
    """(sx, sy) half-sizes of a vicinity (x, y) in pixels: size // 2 (at least 0)."""
    sx, sy = (int(v) for v in size)
    return max(0, sx // 2), max(0, sy // 2)


def check_vicinity(plain, width, height):
    """FabricaError if the largest box queried (the vicinity, clamped to the image) could overflow uint32."""
    sx, sy = half_size(plain["size"])
    sat.check_box((min(2 * sy + 1, height), min(2 * sx + 1, width)), DEPTH_BITS)


def vom_indices(volumes):
    return [i for i, it in enumerate(volumes) if NAME in (it.effects or {}) and it.mode in MODES]


def _clip_range(view):
    """(near, far) camera depths of the view's clip planes (from its projection matrix)."""
    P = np.asarray(view.proj_matrix, np.float64)
    Pi = np.linalg.inv(P)
    z = [Pi @ np.array([0.0, 0.0, s, 1.0]) for s in (-1.0, 1.0)]
    return -z[0][2] / z[0][3], -z[1][2] / z[1][3]


def depth_range(items, view):
    """(near, far): camera depths of the nearest / farthest bounding-box corner over ``items`` in ``view``,
    clamped to the camera's clip range (the GPU path's: corners through view @ index_to_world)."""
    V = np.asarray(view.view_matrix, np.float64)
    zs = []
    for it in items:
        nz, ny, nx = it.array.shape
        c = np.array([[x, y, z, 1.0] for x in (-0.5, nx - 0.5) for y in (-0.5, ny - 0.5) for z in (-0.5, nz - 0.5)])
        zs.append(-(V @ np.asarray(it.index_to_world, np.float64) @ c.T)[2])
    if not zs:
        return 0.0, 1.0
    cn, cf = _clip_range(view)
    near = max(float(np.min(zs)), cn)
    far = min(float(np.max(zs)), cf)
    if not far > near:
        far = near + 1e-6
    return near, far


def reference_depth_range(items, view):
    """The reference's own (near, far): each box corner's distance along the camera's viewing axis from the eye
    (eye and axis from the camera's world matrix), clamped to the clip range."""
    cam = np.linalg.inv(np.asarray(view.view_matrix, np.float64))
    eye, fwd = cam[:3, 3], -cam[:3, 2] / np.linalg.norm(cam[:3, 2])
    lo, hi = np.inf, -np.inf
    for it in items:
        nz, ny, nx = it.array.shape
        M = np.asarray(it.index_to_world, np.float64)
        for corner in range(8):
            ijk = np.array([(nx, ny, nz)[a] - 0.5 if corner >> a & 1 else -0.5 for a in range(3)])
            d = float(np.dot(M[:3, :3] @ ijk + M[:3, 3] - eye, fwd))
            lo, hi = min(lo, d), max(hi, d)
    if not np.isfinite(lo):
        return 0.0, 1.0
    cn, cf = _clip_range(view)
    lo, hi = max(lo, cn), min(hi, cf)
    return (lo, hi) if hi > lo else (lo, lo + 1e-6)


def vom_maps(frame, plain=None):
    """Reference maps from a RefFrame's pass-1 outputs: {'dq' uint32 (H, W), 'cov' uint32 0/1, 'd' float64
    normalised, 'z' nearest eye distance, 'near', 'far', 'dql', 'covl', 'dl'}. Volumes without the output
    (other modes) are uncovered."""
    W, H = frame.size
    idx = vom_indices(frame.desc.volumes)
    near, far = reference_depth_range([frame.desc.volumes[i] for i in idx], frame.view)

    def nearest(name):
        z = np.full((H, W), np.inf)
        for i in idx:
            o = frame.layers[i].outputs.get(name)
            if o is not None:
                z = np.minimum(z, np.where(o[..., 1] > 0.5, o[..., 0].astype(np.float64), np.inf))
        cov = np.isfinite(z)
        d = np.where(cov, np.clip((far - np.where(cov, z, far)) / (far - near), 0.0, 1.0), 0.0)
        return z, cov, d, np.floor(d * LEVELS + 0.5).astype(np.uint32)
    z, cov, d, dq = nearest("out_vom")
    out = {"dq": dq, "cov": cov.astype(np.uint32), "d": d, "z": np.where(cov, z, BACKGROUND_DEPTH),
           "near": near, "far": far}
    _zl, covl, out["dl"], out["dql"] = nearest("out_vom_label")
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


# ----------------------------------------------------------------------------------------------- reference hooks
def reference_begin(item, plain, settings, rays):
    H, W = rays.t0.shape
    st = {"z": np.full((H, W), BACKGROUND_DEPTH), "thr": min(float(plain["opacity"]), settings.early_termination),
          "dlen": rays.dlen}
    if label_of(plain) > 0:
        st.update(label=label_of(plain), item=item, ert=settings.early_termination, zl=np.full((H, W), BACKGROUND_DEPTH),
                  al=np.zeros((H, W)), A=np.zeros((H, W)), k=np.full((H, W), -1, np.int64))
    return st


def _label_sample(state, hz, hy, a, t, dlen):
    """Composite label samples on their own; take the depth where that opacity reaches the threshold."""
    al = state["al"]
    al[hz, hy] += (1.0 - al[hz, hy]) * a
    reach = al[hz, hy] >= state["thr"]
    state["zl"][hz[reach], hy[reach]] = t[reach] / dlen[reach]
    return reach


def reference_composited(state, s, a, acc):
    hz, hy = s.pixel
    z = state["z"]
    A_new = acc[:, 3]
    first = (z[hz, hy] == BACKGROUND_DEPTH) & (A_new >= state["thr"])
    z[hz[first], hy[first]] = s.t[first] / state["dlen"][hz[first], hy[first]]
    if "label" in state:
        zl = state["zl"]
        hitl = (zl[hz, hy] == BACKGROUND_DEPTH) & (s.label == state["label"])
        _label_sample(state, hz[hitl], hy[hitl], a[hitl], s.t[hitl], state["dlen"][hz[hitl], hy[hitl]])
        state["A"][hz, hy] = A_new
        state["k"][hz, hy] = s.k


def _label_after_termination(state, rays):
    """Rays stopped by early termination before the label's own opacity reached the threshold march on over
    label samples only: the label's depth must not depend on what lies in front of it (GPU: vom_label_end)."""
    from ..render import sampling as R
    from ..render.desc import quantize_unorm16, tf_mapping
    from ..render.labels import nearest_label
    from ..render.sampling import classify
    item = state["item"]
    vmin, vmax = float(item.array.min()), float(item.array.max())
    vol = quantize_unorm16(item.array, vmin, vmax).astype(np.float64) / 65535.0
    tfs, tfo = tf_mapping(vmin, vmax, item.window)
    zl = state["zl"]
    active = (zl == BACKGROUND_DEPTH) & (state["k"] >= 0) & (state["A"] > state["ert"])
    k = state["k"] + 1
    nsteps = R.ray_steps(rays.t0, rays.t1, rays.step)
    active &= k < nsteps
    while active.any():
        ii = np.nonzero(active)
        t = rays.t0[ii] + k[ii] * rays.step
        p = rays.o[ii] + t[:, None] * rays.dirn[ii]
        lab = nearest_label(item.labels, p)
        hit = (lab == state["label"]) & rays.visible(ii, p, t, lab)
        if hit.any():
            ca = classify(item, R.trilinear(vol, p[hit]), (tfs, tfo))[:, 3]
            hit[hit] = ca > 0
            ca = ca[ca > 0]
        if hit.any():
            hz, hy = ii[0][hit], ii[1][hit]
            reach = _label_sample(state, hz, hy, R.opacity_correct(ca, rays.oc[hz, hy]), t[hit], rays.dlen[hz, hy])
            active[hz[reach], hy[reach]] = False
        k += 1
        active &= k < nsteps


def reference_end(state, rays, acc, depth):
    z = state["z"]
    out = {"out_vom": np.stack([z, (z != BACKGROUND_DEPTH).astype(np.float64)], axis=-1).astype(np.float32)}
    if "label" in state:
        if state["item"].labels is not None:
            _label_after_termination(state, rays)
        zl = state["zl"]
        out["out_vom_label"] = np.stack([zl, (zl != BACKGROUND_DEPTH).astype(np.float64)], -1).astype(np.float32)
    return out


def _active(plain):
    return bool(plain.get("ao") or plain.get("halo_external") or plain.get("halo_internal"))


def post_reference(frame, plain):
    if not _active(plain):
        return
    W, H = frame.size
    check_vicinity(plain, W, H)
    m = vom_maps(frame, plain)
    frame.color = apply_numpy(frame.color, m["dq"], m["cov"], plain, dql=m["dql"], covl=m["covl"])


# ----------------------------------------------------------------------------------------------- GPU
_PUSH_POST = [("IVEC2", "u_vom_half"), ("FLOAT", "u_vom_factor_vic"), ("VEC3", "u_vom_color_vic"),
              ("FLOAT", "u_vom_factor_halo"), ("VEC3", "u_vom_color_halo"), ("INT", "u_vom_thr_q")]
_maps_shaders = {}


def release():
    _maps_shaders.clear()


gpu_util.on_release(release)


def _maps_shader(n, label):
    """The maps compute pass for n volumes (one invocation per table texel (x, y) of (W+1) x (H+1))."""
    import gpu
    from ..render import shaders
    key = (n, label)
    sh = _maps_shaders.get(key)
    if sh is not None:
        return sh
    info = gpu.types.GPUShaderCreateInfo()
    info.local_group_size(16, 16, 1)
    info.define("N_VOLUMES", str(n))
    if label:
        info.define("VOM_LABEL", "1")
    slot = 0
    for i in range(n):
        info.sampler(slot, "FLOAT_2D", f"u_vom{i}")
        slot += 1
        if label:
            info.sampler(slot, "FLOAT_2D", f"u_voml{i}")
            slot += 1
    info.image(0, "R32UI", "UINT_3D", "vom_img", qualifiers={"WRITE"})
    info.push_constant("IVEC2", "u_size")
    info.push_constant("VEC2", "u_range")  # near, far
    src = shaders.load_source("effects/vom_maps.comp.glsl")
    fetch = "".join(f"  VOM_TAKE(u_vom{i}, z)\n" for i in range(n))
    fetchl = "".join(f"  VOM_TAKE(u_voml{i}, zl)\n" for i in range(n)) if label else ""
    info.compute_source(src.replace("//@VOM_FETCH", fetch, 1).replace("//@VOM_FETCH_LABEL", fetchl, 1))
    sh = _maps_shaders[key] = shaders.compile_pass(info, "VOM maps pass")
    return sh


def vom_table_gpu(frame, plain):
    """The VOM on the GPU: R32UI (W+1, H+1, 3 or 5): the maps compute pass writes dq, cov (+ the label's) into
    layers 1.. of the zero-padded table, then the compute scans along x and y."""
    import gpu
    from ..errors import FabricaError
    idx = vom_indices(frame.desc.volumes)
    if len(idx) > MAX_VOLUMES:
        raise FabricaError(f"VOM takes at most {MAX_VOLUMES} volumes per frame ({len(idx)} have it)")
    lab = label_of(plain) > 0
    W, H = frame.size
    L = 5 if lab else 3
    tex = gpu.types.GPUTexture((W + 1, H + 1, L), format="R32UI")
    near, far = depth_range([frame.desc.volumes[i] for i in idx], frame.view)
    sh = _maps_shader(len(idx), lab)
    sh.bind()
    for j, i in enumerate(idx):
        sh.uniform_sampler(f"u_vom{j}", frame.layers[i].outputs["out_vom"])
        if lab:
            sh.uniform_sampler(f"u_voml{j}", frame.layers[i].outputs["out_vom_label"])
    sh.image("vom_img", tex)
    # (with no volume taking VOM -- every one in a non-DVR mode -- the compiler drops u_range: skip it, the maps
    # are empty; found by the soak, tools/benches/soak.py)
    from ..render import gpu_util
    gpu_util.set_uniform(sh, "u_size", (W, H), kind="int")
    gpu_util.set_uniform(sh, "u_range", (near, far))
    gpu.compute.dispatch(sh, (W + 1 + 15) // 16, (H + 1 + 15) // 16, 1)
    sat._scan_gpu(tex, (L, H + 1, W + 1), axes=(0, 1))
    return tex


def post_gpu(frame, plain):
    """The screen-space pass on the GPU: frame.color -> AO / halos."""
    if not _active(plain):
        return
    from ..render import gpu_util, shaders
    t0 = time.perf_counter()
    W, H = frame.size
    check_vicinity(plain, W, H)
    tex = vom_table_gpu(frame, plain)
    frame.extra["vom_table"] = tex
    t1 = time.perf_counter()
    sh = gpu_util.pass_shader("vom_post", shaders.load_source("effects/vom_post.frag.glsl"),
                              [("FLOAT_2D", "u_color"), ("UINT_3D", "u_vom")], [("VEC4", "out_color")],
                              push=_PUSH_POST, defines=post_defines(plain))
    sx, sy = half_size(plain["size"])
    out = gpu_util.new_target(W, H, "RGBA32F")
    gpu_util.draw_pass(sh, (out,), samplers={"u_color": frame.color, "u_vom": tex}, uniforms={
        "u_vom_factor_vic": float(plain["factor_vic"]), "u_vom_color_vic": tuple(plain["color_vic"]),
        "u_vom_factor_halo": float(plain["factor_halo"]), "u_vom_color_halo": tuple(plain["color_halo"])},
        bind=lambda s: (gpu_util.set_uniform(s, "u_vom_half", (sx, sy), kind="int"),
                        gpu_util.set_uniform(s, "u_vom_thr_q", int(round(plain["halo_threshold"] * LEVELS)))))
    frame.color = out
    t2 = time.perf_counter()
    last_timing.clear()
    last_timing.update(table=t1 - t0, shade=t2 - t1, total=t2 - t0)


def read_vom_texture_gpu(tex, H, W, layers=3):
    """Read the VOM texture back (layers, H+1, W+1) uint32 (tests)."""
    return sat.read_uint32_texture_gpu(tex, (layers, H + 1, W + 1))


# ----------------------------------------------------------------------------------------- the effect
class _Vom(Effect):
    """Volumetric obscurance maps: AO and halos (thesis ch. 6; docs/vom.md)."""
    NAME = NAME
    SCOPE = SCOPE
    DEFINE = DEFINE
    MODES = MODES
    HOOKS = HOOKS
    PUSH = PUSH
    OUTPUTS = OUTPUTS
    DEFAULTS = DEFAULTS
    Settings = globals().get("Settings")  # None outside Blender
    POST = True
    enabled = staticmethod(enabled)
    plain = staticmethod(plain)
    draw = staticmethod(draw)
    needs = staticmethod(needs)
    bind = staticmethod(bind)
    reference_begin = staticmethod(reference_begin)
    reference_composited = staticmethod(reference_composited)
    reference_end = staticmethod(reference_end)
    post_reference = staticmethod(post_reference)
    post_gpu = staticmethod(post_gpu)

    def defines(self, plain, settings=None):
        return defines(plain)

    def resources(self, kind, defines):
        return list(variant_resources(kind, defines))


EFFECT = _Vom()
