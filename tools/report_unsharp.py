"""Error against run time for volumetric unsharp masking (issue 9): the block-aligned level-k trilinear average
(what the renderer reads: hierarchy levels, R16F) against the exact sliding k^3 box mean (hierarchy.sliding_box_mean,
from an exact summed-area table) at every shaded sample of a view, for each k of the thesis's set; the build time
and the frame time each way (the renderer's 'Hierarchy Level' and 'Exact Box Mean' evaluations, F12); one level
against two; what each costs per frame over plain Phong.

    FABRICA_ZIP=dist/fabrica-0.1.0-linux_x64.zip .venv/bin/python tools/report_unsharp.py [--quick]

Writes out/report_unsharp.md (a markdown section) and out/report_unsharp.json.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
import numpy as np  # noqa: E402
from gallery_unsharp import apply  # noqa: E402  (one set of scene helpers for the unsharp tools)
fresh = H.fresh

FAB = H.FAB
LEVELS = (2, 3, 4, 5, 6, 8, 16, 32)


def log(*a):
    print("[report unsharp]", *a, flush=True)


def shaded_samples(item, view, spv, ert=0.99):
    """Index-space positions of every sample the shade hook sees along the rays of ``view`` (TF opacity > 0, before
    early ray termination), as the numpy reference marches them."""
    R = FAB.addon.render
    from_ = R.reference_core
    S = R.sampling
    step = 1.0 / spv
    vmin, vmax = R.derived.value_range(item)
    vol = R.derived.density_unorm16(item).astype(np.float64) / 65535.0
    tfs, tfo = R.desc.tf_mapping(vmin, vmax, item.window)
    lut = np.asarray(item.lut, np.float64)
    rays = from_.make_rays(item, view, step)
    nsteps = S.ray_steps(rays.t0, rays.t1, step)
    A = np.zeros(rays.t0.shape)
    active = nsteps > 0
    out, k = [], 0
    while active.any():
        ii = np.nonzero(active)
        t = rays.t0[ii] + k * step
        p = rays.o[ii] + t[:, None] * rays.dirn[ii]
        a = np.clip(S.lut_lookup(lut, S.trilinear(vol, p) * tfs + tfo)[:, 3] * item.opacity_scale, 0, 1)
        hit = a > 0
        out.append(p[hit])
        ac = S.opacity_correct(a[hit], rays.oc[ii][hit])
        hz, hy = ii[0][hit], ii[1][hit]
        A[hz, hy] += (1 - A[hz, hy]) * ac
        k += 1
        active &= (nsteps > k) & (A <= ert)
    return np.concatenate(out) if out else np.zeros((0, 3))


def level_errors(item, points, ks):
    """Per k: level read (float16 as uploaded, trilinear) - exact sliding box mean, normalised density units; and
    the build times of both (the level; the exact SAT)."""
    Hh = FAB.addon.effects.unsharp.hierarchy
    D = FAB.addon.render.derived
    q = D.density_unorm16(item)
    rows = {}
    for k in ks:
        D.forget(("level", item.key, k))
        t0 = time.perf_counter()
        lv = FAB.addon.effects.unsharp.hierarchy_level(item, k)
        t_level = time.perf_counter() - t0
        got = Hh.level_trilinear(lv.astype(np.float64), k, points, q.shape)
        t0 = time.perf_counter()
        tab = Hh.sliding_table(q, k)
        t_sat = time.perf_counter() - t0
        want = Hh.sliding_box_mean(q, k, points, table=tab) / 65535.0
        e = np.abs(got - want)
        rows[k] = {"rms": float(np.sqrt(np.mean(e * e))), "p99": float(np.percentile(e, 99)), "max": float(e.max()),
                   "mean_signal_change": float(np.mean(np.abs(want - Hh.level_trilinear(
                       q.astype(np.float64) / 65535.0, 1, points, q.shape)))),
                   "level_build_s": t_level, "sat_build_s": t_sat, "level_bytes": int(lv.nbytes),
                   "sat_bytes": int(tab[0].nbytes)}
    return rows


def med_ms(ts):
    return float(np.median(ts)) * 1e3


def paired(times, c, base="phong"):
    return H.paired(times, c, base)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    import bpy
    from samples import phantoms
    n = 96 if a.quick else 160
    size = 128 if a.quick else 256
    rounds = 3 if a.quick else 7
    res = {"machine": H.machine_info(), "load_avg_at_start": os.getloadavg(), "rounds": rounds}
    work = Path(tempfile.mkdtemp(prefix="fabrica-report-unsharp-"))
    # ---- the torso CT phantom: errors at the shaded samples, build and frame times each way, one vs two levels
    fresh()
    hu, _lab, aff, _ = phantoms.torso(n)
    obj = H.add_volume(hu, aff, work, name="torso", preset="CT_SKIN_BONE", scale=0.01, modality="CT")
    H.frame_camera(obj, hu.shape, fill=1.25)
    H.setup_render(size, size, spv=2.0, jitter=False)
    desc, view = H.in_gpu_context(lambda dg: H.scene_desc(dg))
    item = desc.volumes[0]
    pts = shaded_samples(item, view, 2.0)
    log(f"torso({n}) {hu.shape[::-1]}: {len(pts)} shaded samples at {size}^2")
    res["torso"] = {"volume": f"torso({n}) {hu.shape[::-1]} int16 HU", "image": size, "spv": 2.0,
                    "samples": int(len(pts)), "levels": {str(k): v for k, v in level_errors(item, pts, LEVELS).items()}}
    # frame times: one small interleaved group per k (Phong, the level, the exact box mean), so that the load of a
    # shared machine drifting during the run hits each ratio's numerator and denominator alike
    frames, noise = {}, []
    groups = [(str(k), k, k) for k in LEVELS] + [("3_2", 3, 2)]
    for name, kl, kd in groups:
        configs = {"phong": None,
                   "level": dict(lighten=True, darken=True, lighten_level=kl, darken_level=kd, evaluation="LEVEL"),
                   "exact": dict(lighten=True, darken=True, lighten_level=kl, darken_level=kd, evaluation="EXACT"),
                   "phong_again": None}
        times, imgs = H.frame_times(configs, rounds, lambda c: apply(obj, configs[c]))
        base = med_ms(times["phong"])
        noise.append(abs(paired(times, "phong_again")))
        ph = np.asarray(imgs["phong"], np.float64)[..., :3]
        lv, ex = (np.asarray(imgs[m], np.float64)[..., :3] for m in ("level", "exact"))
        frames[name] = {"phong_ms": base, "level_ms": med_ms(times["level"]), "exact_ms": med_ms(times["exact"]),
                        "level_ratio": paired(times, "level"), "exact_ratio": paired(times, "exact"),
                        "noise": noise[-1], "vs_exact_rmse": float(np.sqrt(np.mean((lv - ex) ** 2))),
                        "vs_exact_max": float(np.abs(lv - ex).max()), "effect_mean": float(np.abs(lv - ph).mean())}
        H.save_png(imgs["level"], H.OUT / f"report_unsharp_level_{name}.png")
        H.save_png(imgs["exact"], H.OUT / f"report_unsharp_exact_{name}.png")
        log(f"k {name}: Phong {base:.0f} ms, level {frames[name]['level_ms']:.0f}, exact {frames[name]['exact_ms']:.0f} "
            f"(noise {noise[-1]:.3f}); level vs exact RMSE {frames[name]['vs_exact_rmse']:.4f}")
    res["torso"]["frames"] = frames
    res["torso"]["noise"] = float(np.median(noise))
    # ---- the MNI T1 (real MRI): errors at the shaded samples
    import mni
    fresh()
    obj, _ = FAB.addon.importer.import_volume(bpy.context, mni.mni_paths()["t1"], modality="MR",
                                              preset="MRI_T1_HEAD", name="MNI T1", directory=str(work))
    bpy.context.view_layer.update()
    fs = obj.data.fabrica
    fs.window_center, fs.window_width = 127.5, 255.0
    H.frame_camera(obj, tuple(int(v) for v in obj.data["fabrica_dims"])[::-1], direction=(0.55, -0.35, 0.75),
                   fill=1.15)
    H.setup_render(192, 192, spv=1.0, jitter=False)
    desc, view = H.in_gpu_context(lambda dg: H.scene_desc(dg))
    item = desc.volumes[0]
    pts = shaded_samples(item, view, 1.0)
    log(f"MNI T1: {len(pts)} shaded samples at 192^2")
    res["mni"] = {"volume": "MNI ICBM152 2009a T1 197 x 233 x 189 uint8 1 mm", "image": 192, "spv": 1.0,
                  "samples": int(len(pts)), "levels": {str(k): v for k, v in level_errors(item, pts, LEVELS).items()}}
    res["load_avg_at_end"] = os.getloadavg()
    fresh()
    shutil.rmtree(work, ignore_errors=True)
    out = H.ROOT / "out"
    (out / "report_unsharp.json").write_text(json.dumps(res, indent=1))
    md = markdown(res)
    (out / "report_unsharp.md").write_text(md)
    print(md)


def markdown(res):
    t = res["torso"]
    m = res["mni"]
    fr = t["frames"]
    L = ["## Volumetric unsharp masking: hierarchy level against the exact box mean (issue 9)", "",
         f"At every shaded sample of a view (TF opacity > 0, up to early ray termination): the level-k read the renderer "
         f"uses (block means, float16 as uploaded, trilinear at the block centres) against the exact sliding k^3 box "
         f"mean (`hierarchy.sliding_box_mean`, exact SAT), in normalised density (1 = the volume's value range). "
         f"Torso: {t['volume']}, {t['samples']} samples ({t['image']}^2, {t['spv']} per voxel, CT_SKIN_BONE); MNI: "
         f"{m['volume']}, {m['samples']} samples ({m['image']}^2, MRI T1 preset over 0..255). 'signal' = mean |box "
         f"mean - density| at the samples: what unsharp masking responds to. Build: numpy, one process (level: "
         f"exact block means + float16; exact: the uint32/int64 SAT of the unorm16 density).", "",
         "| k | torso RMS | torso p99 | torso max | torso signal | MNI RMS | MNI p99 | MNI max | MNI signal | "
         "level build (torso / MNI) | SAT build (torso / MNI) | level bytes (torso) |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for k in LEVELS:
        a, b = t["levels"][str(k)], m["levels"][str(k)]
        L.append(f"| {k} | {a['rms']:.4f} | {a['p99']:.4f} | {a['max']:.3f} | {a['mean_signal_change']:.4f} | "
                 f"{b['rms']:.4f} | {b['p99']:.4f} | {b['max']:.3f} | {b['mean_signal_change']:.4f} | "
                 f"{a['level_build_s'] * 1e3:.1f} / {b['level_build_s'] * 1e3:.1f} ms | "
                 f"{a['sat_build_s'] * 1e3:.0f} / {b['sat_build_s'] * 1e3:.0f} ms | {a['level_bytes'] / 1024:.0f} KiB |")
    L += ["", f"Frame time each way (F12, torso, {t['image']}^2, lightening and darkening on level k, or 3 + 2; each row "
          f"its own interleaved group of Phong, level, exact box mean, Phong again, {res.get('rounds', 5)} rounds; "
          f"ms: medians, %: median of the per-round ratios; noise = Phong again against Phong, median {t['noise']:.3f}); 'vs exact' = the picture with the "
          f"level against the picture with the exact box mean (linear RGB), 'effect' = the level's picture against Phong:",
          "", "| k | Phong ms | level: over Phong | exact: over Phong | noise | level vs exact RMSE | max | effect (mean abs) |",
          "|---|---|---|---|---|---|---|---|"]
    for k in [str(k) for k in LEVELS] + ["3_2"]:
        f = fr[k]
        name = "3 + 2 (two levels)" if k == "3_2" else k
        L.append(f"| {name} | {f['phong_ms']:.0f} | {f['level_ms'] - f['phong_ms']:+.0f} ms "
                 f"({f['level_ratio']:+.0%}) | {f['exact_ms'] - f['phong_ms']:+.0f} ms "
                 f"({f['exact_ratio']:+.0%}) | {f['noise']:.3f} | {f['vs_exact_rmse']:.4f} | "
                 f"{f['vs_exact_max']:.3f} | {f['effect_mean']:.4f} |")
    L += ["", "One level against two: 'k = 2' / 'k = 3' rows (both effects on one level: one fetch per sample) against "
          "'3 + 2' (the defaults: two fetches). The exact box mean costs 64 table fetches per level and a 4-byte-per-voxel "
          "table; the level costs one fetch and 2 bytes per level voxel (1/8 of the voxels at k = 2).", ""]
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    main()
