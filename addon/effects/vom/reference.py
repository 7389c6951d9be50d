"""VOM's numpy reference: pass 1 (the composited / end hooks, the label's own depth), the maps and their tables,
the screen-space pass in float64 (``apply_numpy``), the post pass (``post_reference``)."""
from __future__ import annotations

import numpy as np

from ...lib import sat
from .maps import BACKGROUND_DEPTH, LEVELS, clip_range, half_size, label_of, post_runs, vom_indices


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
    cn, cf = clip_range(view)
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
    from ...render import sampling as R
    from ...render.shared import quantize_unorm16, tf_mapping
    from ...render.labels import nearest_label
    from ...render.sampling import classify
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


def post_reference(frame, plain):
    if not post_runs(frame, plain):
        return
    m = vom_maps(frame, plain)
    frame.color = apply_numpy(frame.color, m["dq"], m["cov"], plain, dql=m["dql"], covl=m["covl"])


