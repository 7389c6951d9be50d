"""Ground truth and the error report of DSAT ambient occlusion (tool-only: tools/ao_report.py, tools/report.py,
tests/test_dsat.py). Not part of the extension: it needs samples/ and runs Monte-Carlo references.

``bind(fab)`` must be called once with the package (the installed extension or the source tree) to use.
"""
from __future__ import annotations

import time

import numpy as np

D = None  # the package's addon.effects.dsat module
sat = None
_fab = None


def bind(fab):
    global D, sat, _fab
    _fab = fab
    D = fab.addon.effects.dsat
    sat = fab.addon.lib.sat
    return D


def occlusion_at_voxels(item, plain, v_zyx, S=None, bits=None, centred=False):
    """occ from the uint32 table the GPU reads (``sat.box_sum3d``): the report's check of the table against the
    reference's float64 arithmetic (``D.occlusion``)."""
    bits = D.bits_for(dict(plain, volume=centred)) if bits is None else bits
    S = D.table(item, bits) if S is None else S
    s = D.half_size(plain["size"])
    lo, hi = (D.voxel_boxes if centred else D.boxes)(v_zyx, s, plain.get("octants", True))
    sums, counts = sat.box_sum3d(S, lo, hi)
    with np.errstate(invalid="ignore", divide="ignore"):
        vn = np.where(counts > 0, sums / np.maximum(counts, 1), 0.0) / float((1 << bits) - 1)
    a = np.where(counts > 0, D.opacity_of(item, vn), 0.0)
    return np.sqrt(a.mean(axis=-1))


# ----------------------------------------------------------------------------------------------- ground truth
# CT ramp over [-1000, 1500] HU used by the error report (and tests/test_dsat.py): soft tissue transparent,
# contrast blood translucent, bone opaque.
REPORT_RAMP = [(0.0, (0, 0, 0, 0)), (0.44, (0.9, 0.3, 0.25, 0.0)), (0.5, (0.9, 0.35, 0.3, 0.4)),
               (0.56, (1.0, 0.9, 0.8, 0.7)), (0.7, (1.0, 0.95, 0.85, 1.0)), (1.0, (1, 1, 1, 1.0))]
REPORT_WINDOW = (-1000.0, 1500.0)


def _voxel_opacity(item):
    """TF opacity of every voxel (its unorm16 density, as the ray caster classifies it): float64 (nz, ny, nx)."""
    derived = _fab.addon.render.derived
    vn = derived.density_unorm16(item).astype(np.float64) / 65535.0
    return D.opacity_of(item, vn)


def surface_voxels(item, count, seed=0, min_opacity=0.1):
    """Random (seeded) voxels (N, 3; z, y, x) on the boundary of the opaque structures: opacity > min_opacity
    with at least one 6-neighbour at or below it."""
    a = _voxel_opacity(item) > min_opacity
    p = np.pad(a, 1, constant_values=False)
    inner = np.ones_like(a)
    for ax in range(3):
        for d in (-1, 1):
            inner &= np.roll(p, d, axis=ax)[1:-1, 1:-1, 1:-1]
    idx = np.argwhere(a & ~inner)
    rng = np.random.default_rng(seed)
    if len(idx) > count:
        idx = idx[rng.choice(len(idx), count, replace=False)]
    return idx


def mean_opacity_truth(item, v_zyx, s):
    """Exact occlusion of the DSAT model's intent: occ = sqrt(mean over the vicinity box [v-s, v+s+1) of the
    voxels' own TF opacities) -- opacity averaged, not density (float64 SAT of the opacities)."""
    A = _voxel_opacity(item)
    S = np.zeros(tuple(n + 1 for n in A.shape))
    S[1:, 1:, 1:] = A.cumsum(0).cumsum(1).cumsum(2)
    lo, hi = sat.clamp_boxes(A.shape, np.asarray(v_zyx) - s, np.asarray(v_zyx) + s + 1)
    acc = np.zeros(len(lo))
    for corner in range(8):
        idx, sign = [], 1
        for ax in range(3):
            if corner >> ax & 1:
                idx.append(hi[:, ax])
            else:
                idx.append(lo[:, ax])
                sign = -sign
        acc += sign * S[tuple(idx)]
    n = np.prod(hi - lo, axis=-1)
    return np.sqrt(np.clip(acc / np.maximum(n, 1), 0.0, 1.0))


def _fibonacci_dirs(n, rng):
    """n roughly uniform unit directions (spherical Fibonacci) under a random rotation; (n, 3) x y z."""
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    th = np.pi * (1 + 5 ** 0.5) * k
    d = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], axis=-1)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return d @ q.T


def sphere_ao_truth(item, v_zyx, radius, rays=64, step=0.5, seed=0, hemisphere=False):
    """Monte-Carlo ambient occlusion (seeded): 1 - mean transmittance of ``rays`` rays from the voxel centre out to
    ``radius`` voxels, marching the trilinear density with the ray caster's TF and opacity correction.

    Full sphere by default (what DSAT's box measures: the structure itself occludes half of it). ``hemisphere``:
    cosine-weighted over the outward hemisphere around -gradient (classic surface AO), starting 1 voxel out."""
    derived = _fab.addon.render.derived
    from_ref = _fab.addon.render.reference; opacity_correct, trilinear = from_ref.opacity_correct, from_ref.trilinear
    rng = np.random.default_rng(seed)
    vol = derived.density_unorm16(item).astype(np.float64) / 65535.0
    P = np.asarray(v_zyx, np.float64)[:, ::-1]  # x y z
    dirs = _fibonacci_dirs(rays, rng)
    Dr = np.broadcast_to(dirs, (len(P), rays, 3)).copy()  # (not ``D``: that is the dsat module)
    w = np.ones((len(P), rays))
    if hemisphere:
        g = np.stack([trilinear(vol, P + e) - trilinear(vol, P - e) for e in np.eye(3)], axis=-1)
        nrm = -g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-12)
        cos = np.einsum("prc,pc->pr", Dr, nrm)
        Dr = np.where(cos[..., None] < 0, -Dr, Dr)  # fold onto the hemisphere
        w = np.abs(cos)  # cosine weighting
    T = np.ones((len(P), rays))
    r0 = 1.0 if hemisphere else step * 0.5
    for r in np.arange(r0, radius + 1e-9, step):
        x = P[:, None, :] + r * Dr
        a = D.opacity_of(item, trilinear(vol, x))
        T *= 1.0 - opacity_correct(a, step)
    return 1.0 - (w * T).sum(-1) / w.sum(-1)


def report_item(n=64, seed=0):
    """The torso phantom as a VolumeItem with REPORT_RAMP (needs the package's samples/ on sys.path)."""
    from samples import phantoms
    tf = _fab.addon.tf
    VolumeItem = _fab.addon.render.desc.VolumeItem
    hu, _, aff, _ = phantoms.torso(n, seed=seed)
    return VolumeItem(key=("ao_report_torso", n, seed), array=hu.astype(np.float32), index_to_world=aff,
                      lut=tf.lut_from_stops(REPORT_RAMP), window=REPORT_WINDOW)


def ao_report(item=None, sizes=(5, 10, 20, 40), points=1500, rays=64, seed=0):
    """DSAT occlusion vs ground truth at `points` surface voxels, per vicinity size and 1 box / 8 octants.

    Columns: bits and quantisation step (data units); MAE / max vs the exact mean-opacity truth
    (``mean_opacity_truth``: what averaging densities approximates); MAE and Pearson r vs Monte-Carlo sphere AO
    (``sphere_ao_truth`` with radius s) and r vs hemisphere AO; timings (numpy, per 1000 points) of DSAT,
    the table build and the Monte-Carlo truth. Returns a list of dict rows."""
    derived = _fab.addon.render.derived
    item = report_item() if item is None else item
    v = surface_voxels(item, points, seed=seed)
    rows = []
    for size in sizes:
        s = D.half_size(size)
        t = time.perf_counter()
        gt_mean = mean_opacity_truth(item, v, s)
        t_mean = time.perf_counter() - t
        t = time.perf_counter()
        gt_sph = sphere_ao_truth(item, v, s, rays=rays, seed=seed)
        t_sph = time.perf_counter() - t
        gt_hemi = sphere_ao_truth(item, v, s, rays=rays, seed=seed, hemisphere=True)
        for octants in (False, True):
            plain = dict(D.DEFAULTS, size=size, octants=octants)
            bits = D.bits_for(plain)
            derived.forget(("dsat", item.key, bits))
            t = time.perf_counter()
            S = D.table(item, bits)
            t_build = time.perf_counter() - t
            t = time.perf_counter()
            occ = occlusion_at_voxels(item, plain, v + 1, S=S, bits=bits)  # corners of the voxel centres
            t_dsat = time.perf_counter() - t
            e = np.abs(occ - gt_mean)
            q = D.quantization(item, plain)
            rows.append({
                "size": size, "half_size": s, "boxes": 8 if octants else 1, "bits": bits, "step": q["step"],
                "points": len(v), "mae_mean_opacity": float(e.mean()), "max_mean_opacity": float(e.max()),
                "mae_sphere": float(np.abs(occ - gt_sph).mean()),
                "r_sphere": float(np.corrcoef(occ, gt_sph)[0, 1]) if occ.std() > 0 else float("nan"),
                "r_hemisphere": float(np.corrcoef(occ, gt_hemi)[0, 1]) if occ.std() > 0 else float("nan"),
                "ms_dsat_per_1k": 1e3 * t_dsat / len(v) * 1000, "s_build": t_build,
                "ms_truth_mean_per_1k": 1e3 * t_mean / len(v) * 1000,
                "ms_truth_sphere_per_1k": 1e3 * t_sph / len(v) * 1000, "rays": rays})
    return rows


def format_report(rows) -> str:
    """Markdown table of ``ao_report`` rows."""
    head = ("| vicinity | s | boxes | bits | step (HU) | MAE vs mean-opacity | max | MAE vs sphere AO | r sphere "
            "| r hemisphere | DSAT ms/1k pts | build s | MC sphere ms/1k pts |")
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        lines.append(f"| {r['size']}^3 | {r['half_size']} | {r['boxes']} | {r['bits']} | {r['step']:.4f} | "
                     f"{r['mae_mean_opacity']:.4f} | {r['max_mean_opacity']:.3f} | {r['mae_sphere']:.4f} | "
                     f"{r['r_sphere']:.3f} | {r['r_hemisphere']:.3f} | {r['ms_dsat_per_1k']:.1f} | "
                     f"{r['s_build']:.3f} | {r['ms_truth_sphere_per_1k']:.0f} |")
    return "\n".join(lines)
