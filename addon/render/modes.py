"""Render modes other than DVR (MIP family, MIDA, DeMIP): defines, uniforms and numpy references.

The GLSL side is one file per mode in gpu_shaders/modes/ (``MODE_GLSL``; the projection modes share
modes/projection.glsl), behind the mode interface raycast.frag.glsl calls. Parameters travel in
``item.mode_params`` (filled by snapshot.py from the volume's properties; missing keys take DEFAULTS) and reach
the shader in one uniform buffer ``u_mode`` (struct FabModeParams) so the push constants do not grow.

Conventions shared by the GPU and the reference (both compute exactly this):
- Intensity I = clamp(v * tf_scale + tf_offset, 0, 1): the item's window (lo, hi) mapped to 0..1, the same
  mapping as the LUT position in DVR. The MIP family selects a sample by its raw density v (monotone in I).
- Output of MIP / MinIP / LMIP / DeMIP: colour C = I (grey) or LUT(I).rgb (colour map on); premultiplied
  RGBA = (C, max(C.rgb)) clamped to [0, 1], i.e. "light as coverage": over black it is exactly C, over another
  background a faint structure fades into it instead of leaving a dark box. Depth pass = camera depth of the
  selected sample (DeMIP: of the stored first same-material sample) where alpha > 0, else BACKGROUND_DEPTH.
- LMIP (Sato 1998): the threshold is a fraction of the window; the first local maximum (first sample that is
  lower than the running maximum once that maximum reached the threshold) stops the ray; else global maximum.
- MIDA (Bruckner & Groeller 2009): delta_i = max(I_i - I_max, 0), beta_i = 1 - delta_i * (1 + min(gamma, 0)),
  C' = beta C' + (1 - beta A') a c, A' = beta A' + (1 - beta A') a with the TF colour/opacity (opacity corrected
  like DVR, unshaded); gamma > 0 blends linearly to the MIP output: (1 - gamma) MIDA + gamma MIP.
  gamma = -1 is unshaded DVR (with early termination); for gamma > -1 the ray is never terminated early.
- DeMIP (thesis eq. 6.1): material = TF RGBA of a sample (LUT colour, alpha x opacity); two materials differ
  when max |RGBA_a - RGBA_b| > demip_material_threshold. Depth = exact world-space distance from the eye (the
  camera plane for orthographic views) to the stored sample, normalised by the volume's bounding sphere (the
  box's circumscribed sphere in world space): depth_n = clamp((dist - near) / (far - near)), near =
  max(|eye - centre| - R, 0), far = |eye - centre| + R (orthographic: signed distance of the centre from the
  camera plane -+ R). It does not change when the volume turns about its centre, and is the same for all rays.
  Rays whose maximum intensity is 0 stay empty. DeMIP = clamp(I (1 - d_w) + 2 d_w (1 - depth_n)).
  Faint maxima fade in: the final colour is C_MIP + k (C_eq - C_MIP) with k = clamp(I / thr - 1) (thr = the
  material threshold): a maximum within thr of empty never moved the stored depth off the ray's first sample,
  so its depth means nothing; without the fade every faint halo gets the full 2 d_w (1 - depth) / sphere tint
  and structures show a hard (and, with the sphere, front-coloured) outline. For I >= 2 thr it is exactly
  eq. 6.1/6.2; d_w = 0 (without sphere) is exactly MIP everywhere.
- Colour sphere (eq. 6.2): u = R^T G (p_stored - box centre) (G = index -> world, R = the sphere's rotation,
  local +z = 'front'); s = u.z / |u| (0 at the centre); colour = mix(back, front, (s + 1) / 2);
  C = DeMIP (1 - sph_w) + colour sph_w. Default R = the camera's rotation, so front = towards the camera.
- Legend (DEMIP_SPHERE, ``legend`` on): a per-volume post pass after the scene's post passes draws a shaded
  sphere of radius r = legend_size * min(W, H) / 2 px in the chosen image corner (margin max(2, 0.03 min(W, H))
  px; centre snapped to a pixel centre). Pixel centre q = (pixel + 0.5 - centre) / r; inside, the view-space
  normal is n = (q, sqrt(1 - |q|^2)) (seen orthographically, +z towards the viewer); its colour is the same map,
  u = R^T C n (C = the camera's rotation, camera -> world), f = (u.z + 1) / 2, colour = mix(back, front, f),
  shaded colour * (LEGEND_AMBIENT + (1 - LEGEND_AMBIENT) n.z); coverage = clamp((1 - |q|) r + 0.5) (anti-aliased
  rim; |q| > 1 uses q / |q|); premultiplied blend C = (1 - cov) C + cov (colour, 1). GPU: legend.frag.glsl.
"""
from __future__ import annotations

import numpy as np

from . import shared
from .desc import BACKGROUND_DEPTH
from .shared import quantize_unorm16, tf_mapping

#: The render modes, the one list (id, name, description): the volume settings' Mode items (props.py), ALL_MODES
#: (an effect that applies in every mode), MODES (those this module implements: every mode but DVR).
MODE_ITEMS = (
    ("DVR", "Direct Volume Rendering", "Shaded compositing with the transfer function"),
    ("MIP", "MIP", "Maximum intensity projection over the window"),
    ("MINIP", "MinIP", "Minimum intensity projection over the window"),
    ("LMIP", "LMIP", "Local MIP: first local maximum above a threshold (Sato 1998)"),
    ("MIDA", "MIDA", "Maximum intensity difference accumulation; gamma blends DVR-MIDA-MIP"),
    ("DEMIP", "DeMIP", "Depth-enhanced MIP: brighter where the maximum's material is near"),
    ("DEMIP_SPHERE", "DeMIP + Colour Sphere", "DeMIP tinted by a front/back colour sphere"),
)
ALL_MODES = tuple(m for m, _name, _desc in MODE_ITEMS)
MODES = ALL_MODES[1:]
#: The GLSL of each mode (gpu_shaders/): the variant builder puts exactly one of them into the ray-march template
#: (gpu_raycast.fragment_source); DEMIP_SPHERE is DeMIP with USE_COLOR_SPHERE.
MODE_GLSL = {"DVR": "modes/dvr.glsl", "MIP": "modes/mip.glsl", "MINIP": "modes/minip.glsl",
             "LMIP": "modes/lmip.glsl", "MIDA": "modes/mida.glsl", "DEMIP": "modes/demip.glsl",
             "DEMIP_SPHERE": "modes/demip.glsl"}


def glsl_file(defines) -> str:
    """The mode file of a variant, from its MODE_<mode> define(s) (DEMIP_SPHERE also defines MODE_DEMIP)."""
    files = {MODE_GLSL[m] for m in ALL_MODES if f"MODE_{m}" in defines}
    if len(files) != 1:
        raise ValueError(f"a ray-march variant needs exactly one render mode, got {sorted(files) or 'none'}")
    return files.pop()

# Colour-sphere presets: (front, back) in linear RGB.
SPHERE_PRESETS = {
    "RED_BLUE": ((1.0, 0.05, 0.03), (0.03, 0.12, 1.0)),
    "ORANGE_CYAN": ((1.0, 0.38, 0.02), (0.02, 0.65, 0.85)),
    "MAGENTA_GREEN": ((0.85, 0.05, 0.75), (0.05, 0.65, 0.08)),
    # Okabe-Ito orange #E69F00 / blue #0072B2 (distinguishable with all common colour-vision deficiencies)
    "CB_SAFE": ((0.7913, 0.3467, 0.0), (0.0, 0.1683, 0.4452)),
}

DEFAULTS = {
    "colormap": False,               # MIP family: LUT colours instead of grey
    "lmip_threshold": 0.5,           # fraction of the window
    "mida_gamma": 0.0,               # -1 DVR .. 0 MIDA .. +1 MIP
    "demip_weight": 0.15,            # d_w
    "demip_material_threshold": 0.1,  # max |RGBA| difference for 'same material'
    "sphere_weight": 0.35,           # sph_w
    "sphere_front": SPHERE_PRESETS["RED_BLUE"][0],
    "sphere_back": SPHERE_PRESETS["RED_BLUE"][1],
    "sphere_rotation": None,         # 3x3 local -> world rotation (nested lists); None = the camera's
    "legend": False,                 # DEMIP_SPHERE: draw the colour sphere as a legend in a corner
    "legend_corner": "BOTTOM_RIGHT",  # BOTTOM_LEFT | BOTTOM_RIGHT | TOP_LEFT | TOP_RIGHT
    "legend_size": 0.2,              # legend diameter as a fraction of the image's shorter side
}
LEGEND_AMBIENT = 0.35
LEGEND_CORNERS = ("BOTTOM_LEFT", "BOTTOM_RIGHT", "TOP_LEFT", "TOP_RIGHT")

_STRUCT = """
struct FabModeParams {
  mat4 sphere;   // index-space offset from the box centre -> colour-sphere local frame (R^T G)
  vec4 centre;   // xyz: box centre in index space
  vec4 front;    // rgb: front colour
  vec4 back;     // rgb: back colour
  vec4 p0;       // x: LMIP threshold (raw density), y: MIDA gamma, z: DeMIP d_w, w: material threshold
  vec4 p1;       // x: sphere weight, y: depth near, z: 1 / (far - near), w: material Lipschitz bound
};
"""


def params(item) -> dict:
    p = dict(DEFAULTS)
    p.update(item.mode_params or {})
    return p


STRUCT = _STRUCT  # gpu_raycast puts every struct into the one typedef_source a create-info takes


def declare(info):
    """Add the mode resources to a GPUShaderCreateInfo (called by gpu_raycast.shader_for for non-DVR)."""
    info.uniform_buf(0, "FabModeParams", "u_mode")


def defines(item, settings) -> dict:
    """Extra defines for item.mode (besides MODE_<mode>)."""
    d = {}
    if params(item).get("colormap"):
        d["USE_MODE_LUT"] = "1"
    if item.mode == "DEMIP_SPHERE":
        d["MODE_DEMIP"] = "1"
        d["USE_COLOR_SPHERE"] = "1"
    return d


# ------------------------------------------------------------------------------------- shared geometry
# (render/shared.py: the GPU's uniforms and the reference both use these; analytic tests in tests/test_shared.py)
def _box_center(item):
    return shared.box_center(item.array.shape)


def depth_range(item, view):
    """(near, far) world distances of the volume's bounding sphere from the eye (see module doc)."""
    return shared.depth_range(item.array.shape, item.index_to_world, view)


def sphere_matrix(item, view):
    """R^T G: index-space offsets -> the colour sphere's local frame (local +z = front)."""
    return shared.sphere_matrix(item.index_to_world, params(item).get("sphere_rotation"), view)


def _tf(item):
    vmin, vmax = float(item.array.min()), float(item.array.max())
    return vmin, vmax, tf_mapping(vmin, vmax, item.window)


def lmip_raw_threshold(item):
    _, _, (tfs, tfo) = _tf(item)
    T = float(params(item)["lmip_threshold"])
    return (T - tfo) / tfs if abs(tfs) > 1e-30 else 0.0


def material_lipschitz(item):
    """An upper bound L on |material(v) - material(w)| / |v - w| over normalised densities (max over the RGBA
    channels of the LUT's steepest segment, through the window mapping and the opacity scale). DeMIP uses it
    to skip the LUT lookup of a new maximum whose material cannot differ from the stored one by more than the
    threshold: L * |v - w| <= threshold implies the original test would not fire (exact, not an estimate)."""
    _, _, (tfs, _tfo) = _tf(item)
    lut = np.asarray(item.lut, np.float64).copy()
    lut[:, 3] = np.clip(lut[:, 3] * item.opacity_scale, 0.0, 1.0)
    n = lut.shape[0]
    steep = float(np.abs(np.diff(lut, axis=0)).max()) * (n - 1) if n > 1 else 0.0
    return steep * abs(tfs) * (1.0 + 1e-6) + 1e-12  # a hair above, so rounding never makes it too small


def _uniform_values(item, view):
    p = params(item)
    near, far = depth_range(item, view)
    S = np.eye(4)
    S[:3, :3] = sphere_matrix(item, view)
    c = _box_center(item)
    vals = list(S.T.ravel())  # std140 mat4: column-major
    vals += [*c, 0.0]
    vals += [*map(float, p["sphere_front"]), 0.0]
    vals += [*map(float, p["sphere_back"]), 0.0]
    vals += [lmip_raw_threshold(item), float(p["mida_gamma"]), float(p["demip_weight"]),
             float(p["demip_material_threshold"])]
    vals += [float(p["sphere_weight"]), near, 1.0 / max(far - near, 1e-12), material_lipschitz(item)]
    return vals


def bind(shader, item, view, settings):
    """Set the mode's uniform buffer (the item's window and LUT are the core's u_tf / u_lut)."""
    import gpu
    from . import gpu_util
    vals = _uniform_values(item, view)
    ubo = gpu_util.keep(gpu.types.GPUUniformBuf(gpu.types.Buffer("FLOAT", len(vals), [float(v) for v in vals])))
    shader.uniform_block("u_mode", ubo)


# ------------------------------------------------------------------------------------------ reference
def reference_item(item, view, settings, spv=None, extras=None):
    """Numpy float64 reference for item.mode; returns (premultiplied RGBA (H, W, 4), depth (H, W)). The
    interval and visibility chains and the label visibility apply like in DVR (reference.make_rays/visible)."""
    from . import effect as effects
    from .reference_core import make_rays, sample_labels, visible
    from .sampling import classify as ref_classify
    from .sampling import lut_lookup, opacity_correct, ray_steps, trilinear
    mode = item.mode
    if mode not in MODES:
        raise NotImplementedError(f"no reference for mode {mode}")
    p = params(item)
    spv = settings.samples_per_voxel if spv is None else spv
    step = 1.0 / spv
    vmin, vmax, (tfs, tfo) = _tf(item)
    vol = quantize_unorm16(item.array, vmin, vmax).astype(np.float64) / 65535.0
    lut = np.asarray(item.lut, dtype=np.float64)
    rays = make_rays(item, view, step)
    o, dirn, dlen, t0, t1 = rays.o, rays.dirn, rays.dlen, rays.t0, rays.t1
    H, W = t0.shape
    G = np.asarray(item.index_to_world, dtype=np.float64)[:3, :3]
    nsteps = ray_steps(t0, t1, step)
    table = rays.table
    parts = effects.active(item)
    trackers = [(e, e.reference_begin(item, st, settings, rays)) for e, st in parts]
    def classify(v):
        return ref_classify(item, v, (tfs, tfo))

    gamma = float(p["mida_gamma"])
    T = lmip_raw_threshold(item)
    thr = float(p["demip_material_threshold"])
    is_min = mode == "MINIP"
    m = np.full((H, W), 2.0 if is_min else -1.0)   # selected raw density
    tm = np.zeros((H, W))                           # its t
    td = np.zeros((H, W))                           # DeMIP stored t / MIDA depth t
    pd = np.zeros((H, W, 3))
    matd = np.full((H, W, 4), -1e6)
    acc = np.zeros((H, W, 4))
    imax = np.zeros((H, W))
    dset = np.zeros((H, W), bool)
    active = nsteps > 0
    k = 0
    while active.any():
        ii = np.nonzero(active)
        t = t0[ii] + k * step
        pt = o[ii] + t[:, None] * dirn[ii]
        vis = visible(item, rays, ii, pt, t, sample_labels(item, pt), table)
        if not vis.all():  # skipped samples: the rays go on with the visible ones only
            ii = tuple(q[vis] for q in ii)
            t, pt = t[vis], pt[vis]
        v = trilinear(vol, pt)
        mm = m[ii]
        stop = np.zeros(v.shape, bool)
        if mode in ("MIP", "LMIP", "DEMIP", "DEMIP_SPHERE", "MIDA"):
            new = v > mm
            if mode == "LMIP":
                stop = ~new & (mm >= T) & (v < mm)
        else:
            new = v < mm
        m[ii] = np.where(new, v, mm)
        tm[ii] = np.where(new, t, tm[ii])
        if mode in ("DEMIP", "DEMIP_SPHERE"):
            mat = classify(v)
            diff = np.max(np.abs(mat - matd[ii]), axis=-1) > thr
            upd = new & diff
            sel = tuple(a[upd] for a in ii)
            td[sel] = t[upd]
            pd[sel] = pt[upd]
            matd[sel] = mat[upd]
        if mode == "MIDA":
            c = classify(v)
            a = opacity_correct(c[:, 3], rays.oc[ii])  # per reference length, like DVR
            I = np.clip(v * tfs + tfo, 0.0, 1.0)
            delta = np.maximum(I - imax[ii], 0.0)
            beta = 1.0 - delta * (1.0 + min(gamma, 0.0))
            A = acc[ii][:, 3]
            rgb = acc[ii][:, :3]
            rgb = beta[:, None] * rgb + ((1.0 - beta * A) * a)[:, None] * c[:, :3]
            A = beta * A + (1.0 - beta * A) * a
            acc[ii] = np.concatenate([rgb, A[:, None]], axis=-1)
            imax[ii] = np.maximum(imax[ii], I)
            first = ~dset[ii] & (A >= settings.depth_opacity)
            sel = tuple(q[first] for q in ii)
            td[sel] = t[first]
            dset[sel] = True
            if gamma <= -1.0:
                stop = A > settings.early_termination
        if stop.any():
            active[tuple(q[stop] for q in ii)] = False
        k += 1
        active &= nsteps > k

    def colour(x):
        if p.get("colormap"):
            return lut_lookup(lut, x)[..., :3]
        return np.repeat(x[..., None], 3, axis=-1)

    def output(C):
        C = np.clip(C, 0.0, 1.0)
        return np.concatenate([C, C.max(axis=-1, keepdims=True)], axis=-1)

    anys = (m < 1.5) if is_min else (m > -0.5)  # some visible sample on the ray
    I = np.where(anys, np.clip(m * tfs + tfo, 0.0, 1.0), 0.0)
    depth = np.full((H, W), BACKGROUND_DEPTH)
    tsel = tm  # the selection buffer's sample (fab_mode_pick, gpu_shaders/modes/)
    if mode in ("MIP", "MINIP", "LMIP"):
        out = output(colour(I))
        out[~anys] = 0.0
        hit = out[..., 3] > 0
        depth[hit] = (tm / dlen)[hit]
    elif mode in ("DEMIP", "DEMIP_SPHERE"):
        dw = float(p["demip_weight"])
        near, far = depth_range(item, view)
        ws = np.linalg.norm(dirn @ G.T, axis=-1)
        dn = np.clip((td * ws - near) * (1.0 / max(far - near, 1e-12)), 0.0, 1.0)
        g = np.clip(I * (1.0 - dw) + 2.0 * dw * (1.0 - dn), 0.0, 1.0)
        C = colour(g)
        if mode == "DEMIP_SPHERE":
            S = sphere_matrix(item, view)
            u = (pd - _box_center(item)) @ S.T
            ln = np.linalg.norm(u, axis=-1)
            s = np.where(ln > 0, u[..., 2] / np.where(ln > 0, ln, 1.0), 0.0)
            f = (0.5 * (s + 1.0))[..., None]
            sc = (1.0 - f) * np.asarray(p["sphere_back"], float) + f * np.asarray(p["sphere_front"], float)
            w = float(p["sphere_weight"])
            C = C * (1.0 - w) + sc * w
        k = np.clip(I / thr - 1.0, 0.0, 1.0) if thr > 0 else np.ones_like(I)
        Cm = colour(I)
        C = Cm + k[..., None] * (C - Cm)
        out = output(C)
        empty = ~(I > 0)
        out[empty] = 0.0
        depth[~empty] = (td / dlen)[~empty]
        tsel = td
    else:  # MIDA
        out = acc
        if gamma > 0:
            mip = output(colour(I))
            out = (1.0 - gamma) * acc + gamma * mip
            late = ~dset & (mip[..., 3] > 0)
            depth[late] = (tm / dlen)[late]
        depth[dset] = (td / dlen)[dset]
        out[~anys] = 0.0
        tsel = np.where(dset, td, tm)
    ex = {}
    from .maps import core_needs
    need = core_needs(item, settings)
    if "selection" in need:
        covered = out[..., 3] > 0
        ps = o + tsel[..., None] * dirn
        pos = np.zeros((H, W, 4))
        pos[..., 3] = BACKGROUND_DEPTH
        pos[covered, :3] = ps[covered]
        pos[covered, 3] = (tsel / dlen)[covered]
        lab = np.full((H, W), -1.0)
        lab[covered] = sample_labels(item, ps[covered])
        ex["out_sel_pos"], ex["out_sel_label"] = pos.astype(np.float32), lab.astype(np.float32)
    if "normals" in need:  # the selected sample's normal (central differences) and label (render/maps.py)
        from .reference_core import normal_at
        drawn = out[..., 3] > 0
        nacc = np.full((H, W, 2), -1.0)
        if drawn.any():
            nacc[drawn] = normal_at(item, vol, None, (o + tsel[..., None] * dirn)[drawn], rays.view_world[drawn])
        ex["out_normal"] = nacc.astype(np.float32)
    for eff, state in trackers:  # the end chain (after the selection, as on the GPU)
        ex.update(eff.reference_end(state, rays, out, depth) or {})
    if extras is not None:
        extras.update(ex)
    return out, depth


# ------------------------------------------------------------------------------ colour-sphere legend
def legend_enabled(item) -> bool:
    return item.mode == "DEMIP_SPHERE" and bool(params(item).get("legend"))


def post_passes(item):
    """Per-volume post passes of an item: [(gpu_fn, reference_fn)], each fn(frame, item) replacing frame.color.
    Applied by frame.render_frame / reference.render_frame after the scene's post passes, in volume order."""
    return [(legend_gpu, legend_reference)] if legend_enabled(item) else []


def legend_geometry(item, width, height):
    """(cx, cy, r) of the legend disc in pixels (row 0 = bottom, centre on a pixel centre)."""
    p = params(item)
    return shared.legend_geometry(width, height, p.get("legend_size", 0.2), p.get("legend_corner", "BOTTOM_RIGHT"))


def legend_matrix(item, view):
    """R^T C: view-space normals of the legend disc -> the colour sphere's local frame."""
    return shared.legend_matrix(params(item).get("sphere_rotation"), view)


def legend_reference(frame, item):
    """The legend in numpy float64 over the frame's premultiplied colour (H, W, 4)."""
    p = params(item)
    view, rgba = frame.view, frame.color
    H, W = rgba.shape[:2]
    cx, cy, r = legend_geometry(item, W, H)
    X, Y = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    qx, qy = (X - cx) / r, (Y - cy) / r
    rho = np.sqrt(qx * qx + qy * qy)
    cov = np.clip((1.0 - rho) * r + 0.5, 0.0, 1.0)
    sc = np.where(rho > 1.0, 1.0 / np.where(rho > 0, rho, 1.0), 1.0)
    qx, qy = qx * sc, qy * sc
    nz = np.sqrt(np.maximum(1.0 - qx * qx - qy * qy, 0.0))
    n = np.stack([qx, qy, nz], axis=-1)
    u = n @ legend_matrix(item, view).T
    f = (0.5 * (u[..., 2] + 1.0))[..., None]
    col = (1.0 - f) * np.asarray(p["sphere_back"], float) + f * np.asarray(p["sphere_front"], float)
    col = col * (LEGEND_AMBIENT + (1.0 - LEGEND_AMBIENT) * nz)[..., None]
    C = np.array(rgba, np.float64, copy=True)
    c = cov[..., None]
    C = (1.0 - c) * C + c * np.concatenate([col, np.ones((H, W, 1))], axis=-1)
    frame.color = C


_PUSH_LEGEND = [("MAT4", "u_leg_rot"), ("VEC4", "u_leg"), ("VEC4", "u_leg_front"), ("VEC4", "u_leg_back")]


def legend_gpu(frame, item):
    """The legend on the GPU: a full-screen pass over the frame's colour texture."""
    from . import gpu_util, shaders
    p = params(item)
    W, H = frame.size
    cx, cy, r = legend_geometry(item, W, H)
    M = np.eye(4)
    M[:3, :3] = legend_matrix(item, frame.view)
    sh = gpu_util.pass_shader("legend", shaders.load_source("legend.frag.glsl"), [("FLOAT_2D", "u_color")],
                              [("VEC4", "out_color")], push=_PUSH_LEGEND)
    out = gpu_util.new_target(W, H, "RGBA32F")
    gpu_util.draw_pass(sh, (out,), samplers={"u_color": frame.color}, uniforms={
        "u_leg_rot": [float(v) for v in M.T.ravel()],  # column-major
        "u_leg": (cx, cy, r, LEGEND_AMBIENT),
        "u_leg_front": (*map(float, p["sphere_front"]), 0.0),
        "u_leg_back": (*map(float, p["sphere_back"]), 0.0)})
    frame.color = out
