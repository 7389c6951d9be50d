"""Bench section: the illustrative finish's frame overhead (issue 11; thesis Table 7.1 "Final": "almost negligible").

Scene: the synthetic CT torso (n^3 x 3/4, 1.25x anisotropic, labels), the gallery's plate ramp, shaded DVR, 512^2,
1 sample per voxel, jitter off. Configurations, rendered with F12 (bpy.ops.render.render(), the whole engine path
including the read-back and the render passes) and **interleaved**: each renders once as a warm-up (shader
variants, textures, sphere stack, paper), then every round renders each configuration once, so load from other
jobs hits all alike:

- ``phong``: no finish; ``phong_b``: the same again (A/A: its ratio to ``phong`` is the noise of the method);
- ``finish``: contours + lit spheres (one per structure: bone, vessels, kidneys, the default) + the paper canvas;
- ``contours``, ``spheres``, ``canvas``: each alone (where the time goes).

Keys: ``finish_overhead`` = the median over rounds of finish / phong - 1 (target <= 0.05), ``finish_overhead_noise``
= the larger of the A/A read the same way (|median over rounds of phong_b / phong - 1|) and that median's standard
error; the parts' ``finish_<part>_overhead`` (+ ``_noise``), ``finish_overhead_pooled`` (+ ``_noise``: the A/A of
the pooled medians): median(finish) / median(phong) - 1, the key's definition until issue 20 (drifting load moves
it: docs/finish.md), ``finish_overhead_min`` (+ ``_noise``): the same from each configuration's fastest round,
medians in ms, ``finish_rounds``.

Standalone: ``FABRICA_ZIP=dist/fabrica-0.1.0-linux_x64.zip .venv/bin/python tools/benches/finish.py [--quick]`` prints the
numbers and the markdown lines and writes out/bench/finish.json (harness.run_section).
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
from benches import common as C  # noqa: E402
from benches import targets  # noqa: E402

import numpy as np  # noqa: E402

NAME = "finish"
TARGETS = targets("""
finish_overhead <= 0.05  issue 11: contours + lit spheres + canvas together, F12, interleaved
""")
RAMP = H.helpers.PLATE_RAMP  # the torso plate (tests/helpers.py), window -200 .. 1200 HU
SPHERES = {2: "basic_bright", 3: "basic_bright", 4: "red_wax", 5: "red_wax", 6: "clay_brown"}
CONFIGS = ("phong", "phong_b", "finish", "contours", "spheres", "canvas")


def log(*a):
    print("[bench finish]", *a, flush=True)


def _apply(c):
    import bpy
    f = bpy.context.scene.fabrica.finish
    f.enabled = c not in ("phong", "phong_b")
    f.contours = c in ("finish", "contours")
    f.lit_spheres = c in ("finish", "spheres")
    f.canvas = c in ("finish", "canvas")
    bpy.context.view_layer.update()


def run(res, meta, quick):
    import bpy
    n, size, reps, hu, labels, aff, work = H.torso_bench(quick, "finish", 15)
    obj = H.add_volume(hu, aff, work, name="torso", labels=labels.astype(np.int32))
    H.FAB.addon.cache_writer.wait()  # the import writes the cache in the background (docs/import.md): not while timed
    H.helpers.set_ramp(obj, RAMP, (-200.0, 1200.0))
    H.frame_camera(obj, hu.shape, direction=(0.35, -1.0, 0.15), fill=1.2)
    H.setup_render(size, size, spv=1.0, jitter=False, world=(0.8, 0.79, 0.76))
    f = bpy.context.scene.fabrica.finish
    for lid, m in SPHERES.items():
        it = f.spheres.add()
        it.label_id, it.matcap = lid, m
    log(f"torso({n}) {hu.shape[::-1]} at {size}^2, {reps} interleaved rounds of {', '.join(CONFIGS)}")
    times, imgs = H.frame_times(CONFIGS, reps, _apply)
    for c in CONFIGS:
        H.save_png(imgs[c], H.OUT / f"finish_{c}.png")
    med = {c: float(np.median(times[c])) for c in CONFIGS}
    # per round (as interactive's gradient keys and xsection's ratios): every round renders all configurations back
    # to back, so load that drifts between rounds -- other jobs on 2 shared cores -- cancels in the round's ratio.
    # Measured at load 15-20: the pooled medians' A/A read 0.043 / 0.202 in two runs, the per-round A/A -0.015 /
    # -0.002. Noise: the larger of the A/A read the same way and the per-round median's standard error.
    aa = H.paired(times, "phong_b", "phong")
    for part in ("finish", "contours", "spheres", "canvas"):
        key = "finish_overhead" if part == "finish" else f"finish_{part}_overhead"
        r = np.asarray(times[part]) / np.asarray(times["phong"])
        res[key] = H.paired(times, part, "phong")
        res[key + "_noise"] = max(abs(aa), C.median_se(r))
    res["finish_overhead_pooled"] = med["finish"] / med["phong"] - 1.0  # the key before issue 20's re-measurement
    res["finish_overhead_pooled_noise"] = abs(med["phong_b"] / med["phong"] - 1.0)
    noise = res["finish_overhead_noise"]
    for c in CONFIGS:
        res[f"finish_{c}_f12_ms"] = med[c] * 1e3
    res["finish_rounds"] = reps
    # the same from the fastest round of each (less sensitive to other jobs' load bursts on a shared machine)
    mn = {c: float(np.min(times[c])) for c in CONFIGS}
    res["finish_overhead_min"] = mn["finish"] / mn["phong"] - 1.0
    res["finish_overhead_min_noise"] = abs(mn["phong_b"] / mn["phong"] - 1.0)
    ratios = np.array(times["finish"]) / np.array(times["phong"])
    meta["finish"] = {"volume": f"torso({n}) int16 HU {hu.shape[::-1]}, labels", "image": [size, size],
                      "spv": 1.0, "rounds": reps, "f12_ms": {c: [round(t * 1e3, 1) for t in times[c]] for c in CONFIGS},
                      "per_round_ratio_finish_over_phong": [round(float(r), 4) for r in ratios],
                      "per_round_ratio_iqr": [round(float(np.percentile(ratios, q)), 4) for q in (25, 75)],
                      "spheres": SPHERES}
    H.note_load(meta["finish"])
    _apply("phong")
    shutil.rmtree(work, ignore_errors=True)
    log(", ".join(f"{c} {med[c] * 1e3:.0f} ms" for c in CONFIGS))
    log(f"finish_overhead {res['finish_overhead']:+.3f} (noise {noise:.3f})")


def docs(res, meta):
    """Markdown lines for docs/bench.md."""
    m = meta.get("finish", {})
    g = res.get

    def body():
        rows = []
        for c in CONFIGS:
            ov = "" if c == "phong" else f"{g(f'finish_{c}_f12_ms') / g('finish_phong_f12_ms') - 1.0:+.1%}"
            key = "finish_overhead" if c == "finish" else f"finish_{c}_overhead"
            rows.append((c, f"{g(f'finish_{c}_f12_ms'):.0f}", ov, f"{g(key):+.1%}" if key in res else ""))
        return (f"{m.get('volume', 'torso')} at {m.get('image', ['?'])[0]}^2, 1 sample per voxel, F12 "
                f"(`bpy.ops.render.render()`), {m.get('rounds')} interleaved rounds after a warm-up; medians.",
                ("configuration", "F12 ms", "overhead vs Phong (pooled medians)", "per round (the keys)"), rows,
                f"- `finish_overhead` = {g('finish_overhead'):.3f}, the median over rounds of finish / Phong - 1 "
                f"(`finish_overhead_noise` = {g('finish_overhead_noise'):.3f}: the A/A of two identical Phong "
                f"configurations read the same way, or the median's standard error; per-round ratio IQR "
                f"{m.get('per_round_ratio_iqr')}; target <= 0.05): {H.target_verdict(TARGETS, res, 'finish_overhead')}. "
                f"Of the pooled medians (the key until issue 20): {g('finish_overhead_pooled', float('nan')):.3f} "
                f"(A/A {g('finish_overhead_pooled_noise', float('nan')):.3f}).")
    return H.table_docs("Illustrative finish (issue 11)", "finish_overhead", res, m, body)


if __name__ == "__main__":
    H.run_section(NAME, run, docs)
