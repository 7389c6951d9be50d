"""Ground truth and the error rows of the extinction-SAT ambient occlusion and soft shadows (issue 21; tool-only:
tools/report.py's "extao" section, tools/benches/extao.py). Not part of the extension.

- AO: the extension's numpy reference (``extao.reference_occ``, what the GPU pass computes) at random surface
  voxels against ``ao_truth.sphere_ao_truth`` (Monte-Carlo full-sphere AO of radius s, the truth of the DSAT
  rows), beside DSAT's 8 octants at the same points.
- Shadows: ``extao.reference_transmittance`` (the cone of boxes) against ``cone_transmittance_truth``:
  Monte-Carlo transmittance of rays uniformly distributed in the cone's solid angle around the light direction,
  marched from the same start (half a voxel out) to the same length (step 0.5 voxel, midpoints), with the
  physical opacity correction (step length in mm over the opacity reference length), through one of two
  extinction fields:
  ``post`` -- the ray caster's post-classified field, tau(alpha_TF(trilinear density)) capped at ln 1e4: what the
  picture shows, and what the shadow's near part samples -- ``ext_shadow_mae_vs_mc``;
  ``voxel`` -- the field the table sums: each voxel's classified optical depth tau_v = min(-ln(1 - alpha_TF(v)),
  ln 1e4) (the voxel's own density through the TF), reconstructed trilinearly between voxel centres
  (``ext_shadow_mae_vs_mc_voxel``). The two truths differ by pre- vs post-classification, which any per-voxel
  table carries in its boxes.

``bind(fab)`` first (it binds ao_truth too).
"""
from __future__ import annotations

import math
import time

import numpy as np

import ao_truth

E = None  # the package's addon.effects.extao
_fab = None


def bind(fab):
    global E, _fab
    _fab = fab
    ao_truth.bind(fab)
    E = fab.addon.effects.extao
    return E


def _pearson(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else float("nan")


def ao_rows(item, sizes=(5, 10, 20, 40), points=1500, rays=64, seed=0):
    """Per vicinity: extinction AO and DSAT (8 octants) vs MC sphere AO at the same surface voxels."""
    D = ao_truth.D
    v = ao_truth.surface_voxels(item, points, seed=seed)
    rows = []
    for size in sizes:
        s = E.half_size(size)
        t = time.perf_counter()
        truth = ao_truth.sphere_ao_truth(item, v, s, rays=rays, seed=seed)
        t_mc = time.perf_counter() - t
        plain = dict(E.DEFAULTS, size=size)
        _fab.addon.render.derived.forget(("extao_ref", item.key, E.bits_for(plain)) + E.shared._tf_key(item))
        t = time.perf_counter()
        table = E.reference_table(item, plain)
        t_table = time.perf_counter() - t
        t = time.perf_counter()
        occ = E.reference_occ(item, plain, v, table=table)
        t_occ = time.perf_counter() - t
        dplain = dict(D.DEFAULTS, size=size, octants=True)
        docc = ao_truth.occlusion_at_voxels(item, dplain, v + 1, bits=D.bits_for(dplain))
        rows.append({"size": size, "half_size": s, "points": len(v), "bits": E.bits_for(plain),
                     "mae": float(np.abs(occ - truth).mean()), "max": float(np.abs(occ - truth).max()),
                     "r": _pearson(occ, truth), "r_dsat": _pearson(docc, truth),
                     "mean_occ": float(occ.mean()), "mean_truth": float(truth.mean()),
                     "numpy_ms_per_1k": t_occ * 1e6 / len(v), "table_s": t_table,
                     "mc_ms_per_1k": t_mc * 1e6 / len(v), "rays": rays})
    return rows


def cone_dirs(l, half_angle_deg, n, rng):
    """n directions uniform in solid angle within the cone of half-angle theta around unit l (index space)."""
    ct = math.cos(math.radians(half_angle_deg))
    u = rng.random(n)
    cos = 1.0 - u * (1.0 - ct)
    phi = rng.random(n) * 2 * math.pi
    sin = np.sqrt(np.maximum(0.0, 1.0 - cos * cos))
    l = np.asarray(l, float) / np.linalg.norm(l)
    a = np.array([1.0, 0, 0]) if abs(l[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(l, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(l, e1)
    return cos[:, None] * l + (sin * np.cos(phi))[:, None] * e1 + (sin * np.sin(phi))[:, None] * e2


def cone_transmittance_truth(item, p_xyz, l_idx, plain, rays=48, step=0.5, seed=0, fields=("voxel", "post")):
    """Monte-Carlo transmittance from points p (N, 3; x, y, z) over ``rays`` directions in the cone of
    plain["softness"] around l, from 0.5 voxel out to plain["length"] voxels (index units along each ray), through
    each of ``fields`` (module docstring). Returns {field: T (N,)}."""
    R = _fab.addon.render
    desc = R.desc
    rng = np.random.default_rng(seed)
    vol = R.derived.density_unorm16(item).astype(np.float64) / 65535.0
    tau_v = E.reference_tau(item)  # per voxel, capped at TAU_MAX
    dirs = cone_dirs(l_idx, float(plain["softness"]), rays, rng)  # (rays, 3) index space, unit
    A = desc.index_to_mm(item)
    mm_per = np.linalg.norm(dirs @ A.T, axis=-1) / desc.opacity_reference_mm(item)  # ref lengths per index unit
    P = np.asarray(p_xyz, float)
    tau = {f: np.zeros((len(P), rays)) for f in fields}
    length = float(plain["length"])
    for t in np.arange(0.5 + 0.5 * step, length, step):
        x = (P[:, None, :] + t * dirs[None]).reshape(-1, 3)
        if "post" in fields:
            a = ao_truth.D.opacity_of(item, R.reference.trilinear(vol, x)).reshape(len(P), rays)
            with np.errstate(divide="ignore"):
                tau["post"] += np.minimum(-np.log1p(-a), E.TAU_MAX) * (step * mm_per[None, :])
        if "voxel" in fields:
            tau["voxel"] += R.reference.trilinear(tau_v, x).reshape(len(P), rays) * (step * mm_per[None, :])
    return {f: np.exp(-tau[f]).mean(-1) for f in fields}


def shadow_rows(item, sizes=(5, 10, 20, 40), points=800, rays=48, seed=0, light=(0.45, -0.55, 0.7),
                softness=8.0, length=64):
    """Shadow transmittance at surface voxels toward a sun (world direction ``light``): cone boxes vs MC. The
    shadow does not depend on the AO vicinity, but the table's bits do (the largest box): one row per size."""
    v = ao_truth.surface_voxels(item, points, seed=seed)
    p = v[:, ::-1].astype(float)
    rows = []
    truth = None
    for size in sizes:
        plain = dict(E.DEFAULTS, size=size, shadows=True, softness=softness, length=length,
                     light_dir=tuple(np.asarray(light, float) / np.linalg.norm(light)), head=False)
        l, m = E.light_index(item, plain)
        if truth is None:
            t = time.perf_counter()
            truths = cone_transmittance_truth(item, p, l, plain, rays=rays, seed=seed)
            truth, voxel = truths["post"], truths["voxel"]
            t_mc = time.perf_counter() - t
        t = time.perf_counter()
        T = E.reference_transmittance(item, plain, p, l, m)
        t_np = time.perf_counter() - t
        rows.append({"size": size, "points": len(p), "bits": E.bits_for(plain), "boxes": len(E.shadow_boxes(plain)),
                     "near": E.near_samples(plain),
                     "mae": float(np.abs(T - truth).mean()), "max": float(np.abs(T - truth).max()),
                     "r": _pearson(T, truth), "mean_T": float(T.mean()), "mean_truth": float(truth.mean()),
                     "mae_voxel": float(np.abs(T - voxel).mean()), "r_voxel": _pearson(T, voxel),
                     "mean_truth_voxel": float(voxel.mean()),
                     "mae_truths": float(np.abs(truth - voxel).mean()),
                     "numpy_ms_per_1k": t_np * 1e6 / len(p), "mc_ms_per_1k": t_mc * 1e6 / len(p),
                     "softness": softness, "length": length, "rays": rays})
    return rows
