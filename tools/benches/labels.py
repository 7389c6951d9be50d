"""Bench section: many structures (issue 17): F12 with 100 structures vs 3 on the torso, lit spheres on.

Scene: the synthetic CT torso (n^3 x 3/4, 1.25x anisotropic; n = 256, 128 with --quick), the finish's plate ramp,
shaded DVR, 512^2, 1 sample per voxel, jitter off; every structure its own colour (the Structures list, as a
segmentation import leaves it) and the finish's lit spheres on with one sphere row per structure id 1..100
(four bundled matcaps in turn). Two volumes of the same scan, only one renders at a time:

- ``three`` / ``three_b``: the torso's labels merged into 3 structures (bone, vessels + heart, the rest; A/A: the
  ratio of the two is the method's noise);
- ``hundred``: the torso's 7 labels cut into 100 structures (each label's voxels, slice by slice, split into runs).

Configurations are rendered interleaved (as tools/harness.frame_times): a warm-up each, then every round renders
each one twice and times the second (after a switch of volume the first F12 may re-upload textures). Keys: ``labels_100_over_3_frame`` = median over rounds of t(hundred) / t(three) (target <= 1.10),
``labels_100_over_3_frame_noise`` = |median t(three_b) / t(three) - 1|, the same from each configuration's fastest
round (``labels_100_over_3_frame_min`` + ``_noise``), the medians in ms, ``labels_rounds``.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
from benches import targets  # noqa: E402

import numpy as np  # noqa: E402

NAME = "labels"
TARGETS = targets("""
labels_100_over_3_frame <= 1.1   issue 17: F12, 100 structures vs 3, torso 256^3, lit spheres on
""")
RAMP = H.helpers.PLATE_RAMP  # the torso plate (tests/helpers.py), window -200 .. 1200 HU
MATCAPS = ("basic_bright", "red_wax", "clay_brown", "resin")
CONFIGS = ("three", "three_b", "hundred")


def log(*a):
    print("[bench labels]", *a, flush=True)


def split_labels(labels, n_out=100):
    """The torso's labels 1..7 cut into ``n_out`` structures (ids 1..n_out): each label's voxels, in memory order
    (slice by slice), split into equal runs, so every structure has voxels (a few slabs of its label); background
    stays 0."""
    present = [int(v) for v in np.unique(labels) if v > 0]
    per = [n_out // len(present) + (1 if i < n_out % len(present) else 0) for i in range(len(present))]
    out = np.zeros(labels.shape, np.int32)
    flat = out.reshape(-1)
    nid = 0
    for L, k in zip(present, per):
        idx = np.flatnonzero(labels.reshape(-1) == L)
        for part in np.array_split(idx, k):
            nid += 1
            flat[part] = nid
    return out


def merge_labels(labels):
    """3 structures: 1 = bone (ribs 2, spine 3), 2 = heart 4 + aorta 5, 3 = the rest (body 1, kidneys 6, lungs 7)."""
    lut = np.array([0, 3, 1, 1, 2, 2, 3, 3], np.int32)
    return lut[labels]


def frame_times_settled(names, rounds, apply):
    """As harness.frame_times (interleaved rounds), but after each switch one untimed F12 first: switching which
    volume renders can re-upload its textures (the GPU texture cache's budget), a cost of the switch, not of the
    number of structures. Returns ({name: [seconds]}, {name: the last picture})."""
    times = {c: [] for c in names}
    imgs = {}
    for c in names:
        apply(c)
        H.render()
    for _ in range(rounds):
        for c in names:
            apply(c)
            H.render()
            t, _te, rgba = H.render()
            times[c].append(t)
            imgs[c] = rgba
    return times, imgs


def _colour_list(obj):
    from importlib import import_module
    imp = import_module(H.FAB.__name__ + ".addon.importer")
    for lab in obj.data.fabrica.labels:
        lab.use_color = True
        lab.color = imp.palette(int(lab.label_id))
        lab.color_weight = 0.6


def run(res, meta, quick):
    import bpy
    n, size, reps, hu, labels, aff, work = H.torso_bench(quick, "labels", 10)
    three = H.add_volume(hu, aff, work, name="three", labels=merge_labels(labels))
    (work / "h").mkdir()
    hundred = H.add_volume(hu, aff, work / "h", name="hundred", labels=split_labels(labels))
    n_ids = len(hundred.data.fabrica.labels)
    for obj in (three, hundred):
        H.helpers.set_ramp(obj, RAMP, (-200.0, 1200.0))
        _colour_list(obj)
    H.frame_camera(three, hu.shape, direction=(0.35, -1.0, 0.15), fill=1.2)
    H.setup_render(size, size, spv=1.0, jitter=False, world=(0.8, 0.79, 0.76))
    f = bpy.context.scene.fabrica.finish
    f.enabled, f.lit_spheres, f.contours, f.canvas = True, True, False, False
    for lid in range(1, n_ids + 1):
        it = f.spheres.add()
        it.label_id, it.matcap = lid, MATCAPS[lid % len(MATCAPS)]

    def apply(c):
        on = hundred if c == "hundred" else three
        for obj in (three, hundred):
            obj.hide_render = obj is not on
        bpy.context.view_layer.update()

    log(f"torso({n}) {hu.shape[::-1]} at {size}^2, {n_ids} vs 3 structures, {reps} interleaved rounds")
    times, imgs = frame_times_settled(CONFIGS, reps, apply)
    for c in CONFIGS:
        H.save_png(imgs[c], H.OUT / f"labels_{c}.png")
    med = {c: float(np.median(times[c])) for c in CONFIGS}
    res["labels_100_over_3_frame"] = float(np.median(np.asarray(times["hundred"]) / np.asarray(times["three"])))
    res["labels_100_over_3_frame_noise"] = abs(float(np.median(np.asarray(times["three_b"])
                                                               / np.asarray(times["three"]))) - 1.0)
    mn = {c: float(np.min(times[c])) for c in CONFIGS}  # each one's fastest round: robuster to other jobs' bursts
    res["labels_100_over_3_frame_min"] = mn["hundred"] / mn["three"]
    res["labels_100_over_3_frame_min_noise"] = abs(mn["three_b"] / mn["three"] - 1.0)
    for c in CONFIGS:
        res[f"labels_{c}_f12_ms"] = med[c] * 1e3
    res["labels_rounds"] = reps
    res["labels_structures"] = n_ids
    meta["labels"] = {"volume": f"torso({n}) int16 HU {hu.shape[::-1]}", "image": [size, size], "spv": 1.0,
                      "rounds": reps, "structures": n_ids,
                      "f12_ms": {c: [round(t * 1e3, 1) for t in times[c]] for c in CONFIGS}}
    H.note_load(meta["labels"])
    shutil.rmtree(work, ignore_errors=True)
    log(", ".join(f"{c} {med[c] * 1e3:.0f} ms" for c in CONFIGS))
    log(f"labels_100_over_3_frame {res['labels_100_over_3_frame']:.3f} "
        f"(noise {res['labels_100_over_3_frame_noise']:.3f})")


def docs(res, meta):
    """Markdown lines for docs/bench.md."""
    m = meta.get("labels", {})
    g = res.get
    key = "labels_100_over_3_frame"

    def body():
        return (f"{m.get('volume', 'torso')} at {m.get('image', ['?'])[0]}^2, 1 sample per voxel, own colours + lit "
                f"spheres per structure, F12, {m.get('rounds')} interleaved rounds after a warm-up; medians.",
                ("configuration", "F12 ms"), [(c, f"{g(f'labels_{c}_f12_ms'):.0f}") for c in CONFIGS],
                f"- `{key}` = {g(key):.3f} (`{key}_noise` = {g(key + '_noise'):.3f}, the A/A ratio; target <= 1.10): "
                f"{H.target_verdict(TARGETS, res, key)}.")
    return H.table_docs("Many structures (issue 17)", key, res, m, body)


if __name__ == "__main__":
    H.run_section(NAME, run, docs)
