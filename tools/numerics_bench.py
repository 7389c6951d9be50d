"""Timings and error/memory numbers for the pure numerics modules (docs/numerics.md): hierarchy, colour,
effects/clip/grow.py. Imports the modules straight from this source tree (they are pure numpy; no Blender install needed).

    .venv/bin/python tools/numerics_bench.py [--only hierarchy,region,colour] [--repeats 7] [--quick]

Prints one JSON object (and writes it to out/numerics_bench.json). Every timing is reported as min and median of
``--repeats`` runs in one process on this machine (2 cores, a VM: expect +-30 % between runs).
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
import types
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _load(name):
    """Import addon.<name> from the source tree under a private package name (no bpy needed)."""
    for pkg, path in (("_fab_src", ROOT), ("_fab_src.addon", ROOT / "addon")):
        if pkg not in sys.modules:
            m = types.ModuleType(pkg)
            m.__path__ = [str(path)]
            sys.modules[pkg] = m
    return importlib.import_module(f"_fab_src.addon.{name}")


def timed(fn, repeats, setup=None):
    """(min, median, all) seconds of fn(state) over repeats; setup() -> state is not timed."""
    ts = []
    out = None
    for _ in range(repeats):
        st = setup() if setup else None
        t = time.perf_counter()
        out = fn(st)
        ts.append(time.perf_counter() - t)
    return {"min": min(ts), "median": float(np.median(ts)), "runs": [round(v, 5) for v in ts]}, out


# ----------------------------------------------------------------------------------------------- hierarchy
def bench_hierarchy(rep, quick):
    H = _load("hierarchy")
    sat = _load("effects.sat")
    rng = np.random.default_rng(0)
    res = {}
    for n in ((128,) if quick else (256, 512)):
        a = rng.integers(0, 65536, (n, n, n), dtype=np.uint16)
        r = {}
        r["level2"], _ = timed(lambda _: H.level(a, 2), rep)
        r["level3"], _ = timed(lambda _: H.level(a, 3), rep)
        thesis = (2, 3, 4, 8, 16, 32)  # the levels of Table 4.1
        r["table41_levels_composed"], _ = timed(lambda _: H.levels(a, thesis), rep)
        r["all_levels_composed"], _ = timed(lambda _: H.levels(a, H.LEVELS), rep)
        r["all_levels_each_from_volume"], _ = timed(lambda _: [H.level(a, k) for k in H.LEVELS], max(1, rep // 2))
        r["sat_build"], S = timed(lambda _: sat.sat3d_uint32(a), max(1, rep // 2))
        r["level2_from_sat"], _ = timed(lambda _: H.level_from_sat(S, a.shape, 2), max(1, rep // 2))
        r["all_levels_from_sat"], _ = timed(lambda _: [H.level_from_sat(S, a.shape, k) for k in H.LEVELS],
                                            max(1, rep // 2))
        assert np.array_equal(H.level_from_sat(S, a.shape, 3), H.level(a, 3))
        del S
        r["memory"] = {
            "volume_uint16_MiB": a.nbytes / 2 ** 20,
            "per_level_float32_MiB": {k: H.level_bytes(a.shape, k, 4) / 2 ** 20 for k in H.LEVELS},
            "levels_2_3_fraction_float32": H.memory_fraction(a.shape, (2, 3), 4),
            "levels_2_3_fraction_16bit": H.memory_fraction(a.shape, (2, 3), 2),
        }
        res[f"{n}^3"] = r
    # error of the block-aligned level read against the sliding box mean (smooth phantom + noise)
    n = 96 if quick else 160
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    rr = np.sqrt((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2)
    vol = 20000 + 30000 * (rr < 0.35 * n) + 8000 * np.sin(x / 5.0) * np.cos(y / 7.0) + rng.normal(0, 1500, x.shape)
    vol = np.clip(vol, 0, 65535).astype(np.uint16)
    pts = rng.uniform(0, n - 1, (200_000, 3))
    err = {}
    for k in H.LEVELS:
        lv = H.level(vol, k)
        t0 = time.perf_counter()
        tab = H.sliding_table(vol, k)
        truth = H.sliding_box_mean(vol, k, pts, table=tab)
        t_truth = time.perf_counter() - t0
        t0 = time.perf_counter()
        read = H.level_trilinear(lv, k, pts)
        t_read = time.perf_counter() - t0
        e = (read - truth) / 65535.0
        err[k] = {"rms_of_range": float(np.sqrt(np.mean(e ** 2))), "max_of_range": float(np.abs(e).max()),
                  "truth_s": t_truth, "read_s": t_read}
    res["level_read_vs_sliding_mean"] = {"volume": f"{n}^3 uint16 phantom (ball + waves + noise)",
                                         "points": len(pts), "per_k": err}
    return res


# ----------------------------------------------------------------------------------------------- colour
def bench_colour(rep, quick):
    C = _load("colour")
    rng = np.random.default_rng(1)
    rgb = rng.uniform(0, 1, (1_000_000 if not quick else 100_000, 3))
    res = {}
    for s in C.SPACES:
        t, lab = timed(lambda _: C.rgb_to_lab(rgb, s), rep)
        back = C.lab_to_rgb(lab, s)
        res[s] = {"rgb_to_lab_1M_s": t, "round_trip_max_abs": float(np.abs(back - rgb).max())}
    # ACEScg: own-white (von Kries in XYZ) Lab vs Lab of the same colour converted to Rec.709 (Bradford, as
    # Blender's config converts) -- how much the white-point choice changes (a, b) for non-greys
    brad = np.array([[0.8951, 0.2664, -0.1614], [-0.7502, 1.7135, 0.0367], [0.0389, -0.0685, 1.0296]])
    W_aces = C.reference_white("ACEScg")
    W_d65 = C.reference_white("Linear Rec.709")
    cone_s, cone_d = brad @ W_aces, brad @ W_d65
    adapt = np.linalg.inv(brad) @ np.diag(cone_d / cone_s) @ brad
    to709 = C.xyz_to_rgb_matrix("Linear Rec.709") @ adapt @ C.rgb_to_xyz_matrix("ACEScg")
    lab_own = C.rgb_to_lab(rgb, "ACEScg")
    lab_709 = C.rgb_to_lab(rgb @ to709.T, "Linear Rec.709")
    de = np.linalg.norm(lab_own - lab_709, axis=-1)
    res["acescg_own_white_vs_bradford_d65"] = {"deltaE76_median": float(np.median(de)),
                                               "deltaE76_p99": float(np.percentile(de, 99)),
                                               "deltaE76_max": float(de.max()),
                                               "dL_max": float(np.abs(lab_own[:, 0] - lab_709[:, 0]).max())}
    return res


# ----------------------------------------------------------------------------------------------- region growing
def bench_region(rep, quick):
    R = _load("effects.clip.grow")
    res = {}
    # A: the thesis's worst case (7.3): air in "a large slab covering 4 slices of 512x512" -> 958K voxels, 0.19 s
    nxy = 256 if quick else 512
    dens = np.full((16, nxy, nxy), 100, np.uint16)

    def setup_a():
        lab = np.zeros(dens.shape, np.uint8)
        lab.fill(0)  # touch the pages: the label volume exists before a click
        return R.RegionGrower(dens, lab, (nxy // 2, nxy // 2, 1), (50, 150), (0, 0, 0.5), (0, 0, 1), 1)

    t, r = timed(lambda g: g.grow_to(4.0), rep, setup_a)
    res["grow_1M_voxels_s"] = t
    res["grow_1M_voxels_count"] = int(r.added)
    res["grow_1M_voxels_scene"] = f"4 slices of {nxy}^2, seed in the middle, one call"
    # B: a ~1M-voxel ball in 256^3, one call (compact region: fewer, fatter waves)
    n = 128 if quick else 256
    z, y, x = np.ogrid[:n, :n, :n]
    c = n // 2
    rad = int(0.242 * n)
    ball = ((x - c) ** 2 + (y - c) ** 2 + (z - c) ** 2) <= rad ** 2
    dball = np.where(ball, 1000, 0).astype(np.uint16)

    def setup_b():
        lab = np.zeros(dball.shape, np.uint8)
        lab.fill(0)
        return R.RegionGrower(dball, lab, (c, c, c - rad + 4), (500, 1500), (0, 0, c - rad + 3.5), (0, 0, 1), 1)

    t, r = timed(lambda g: g.grow_to(1e9), rep, setup_b)
    res["grow_ball_one_call_s"] = t
    res["grow_ball_voxels"] = int(r.added)
    # C/D: slab by slab on 256^3, oblique plane: a cylinder r = 40 (typical extrusion) and a full cross-section
    nrm = np.array([0.2, 0.1, 1.0])
    nrm /= np.linalg.norm(nrm)
    cyl = ((x - c) ** 2 + (y - c) ** 2 <= (40 * n // 256) ** 2) & (z >= 0)
    for key, vol in (("cylinder_r40", np.where(cyl, 1000, 0).astype(np.uint16)),
                     ("full_cross_section", np.full((n, n, n), 1000, np.uint16))):
        firsts, laters, sizes = [], [], []
        for _ in range(max(1, rep // 2)):
            lab = np.zeros(vol.shape, np.uint8)
            lab.fill(0)
            g = R.RegionGrower(vol, lab, (c, c, 60 * n // 256), (500, 1500), (c, c, 60 * n // 256 + 0.2), nrm, 1)
            d = 0.0
            for s in range(30):
                d += g.slab
                t0 = time.perf_counter()
                r = g.grow_to(d)
                dt = time.perf_counter() - t0
                (firsts if s == 0 else laters).append(dt)
                if s:
                    sizes.append(r.added)
        res[f"slab_{key}_256"] = {"first_slab_from_seed_ms": 1e3 * float(np.median(firsts)),
                                  "later_slab_ms_median": 1e3 * float(np.median(laters)),
                                  "later_slab_ms_p90": 1e3 * float(np.percentile(laters, 90)),
                                  "voxels_per_slab_median": float(np.median(sizes)),
                                  "slab_mm": g.slab}
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default="hierarchy,colour,region")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    out = {"meta": {"nproc": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
                    "platform": platform.platform(), "load_avg_1min": os.getloadavg()[0],
                    "repeats": args.repeats, "quick": args.quick}}
    for name in args.only.split(","):
        t0 = time.perf_counter()
        out[name] = {"hierarchy": bench_hierarchy, "colour": bench_colour, "region": bench_region}[name](
            args.repeats, args.quick)
        print(f"[numerics_bench] {name}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    txt = json.dumps(out, indent=1, default=float)
    print(txt)
    dst = ROOT / "out" / "numerics_bench.json"
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_text(txt)


if __name__ == "__main__":
    main()
