"""Ambient-occlusion frame overhead (issue 5): Phong vs. DSAT (occlusion volume, and per sample) vs. VOM AO +
halos on the torso phantom, interleaved, F12 and ``frame.render_view``."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from . import common as C, targets
from .common import FAB, H, OUT
from vom_timing import post_timer

NAME = "ao"
TARGETS = targets("""
dsat_overhead_f12 <= 0.1   issue 5 (F12; core `dsat_overhead` beside)
vom_overhead_f12  <= 0.15  issue 5 (F12; core `vom_overhead` beside)
""")
CONFIGS = ("phong", "dsat", "dsat_per_sample", "vom")
LABELS = {"phong": "Phong (no effect)", "dsat": "DSAT AO (occlusion volume, the default)",
          "dsat_per_sample": "DSAT AO, per sample (27 table fetches)", "vom": "VOM AO + halos"}
KEYS = {"dsat": "dsat_overhead", "dsat_per_sample": "dsat_per_sample_overhead", "vom": "vom_overhead"}


def sizes(quick):
    return (128, 256) if quick else (256, 512)


def scene(quick):
    """The torso phantom imported, framed, CT_SKIN_BONE, VOM set to AO + both halos (off). Returns (obj, hu, n,
    size, work, apply) with apply(config) switching between CONFIGS."""
    import bpy
    from samples import phantoms
    n, size = sizes(quick)
    hu, _, aff, _ = phantoms.torso(n)
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-ao-"))
    obj, _ = C.volume_scene(hu, aff, work, "torso", "CT_SKIN_BONE", size)
    sc = bpy.context.scene
    ds = obj.data.fabrica.dsat
    vo = sc.fabrica.vom
    vo.ao, vo.halo_external, vo.halo_internal = True, True, True

    def apply(c):
        on = c in ("dsat", "dsat_per_sample")
        ev = "PER_SAMPLE" if c == "dsat_per_sample" else "VOLUME"
        if ds.evaluation != ev:
            ds.evaluation = ev
        if ds.enabled != on:
            ds.enabled = on
        if vo.enabled != (c == "vom"):
            vo.enabled = c == "vom"
        bpy.context.view_layer.update()
    return obj, hu, n, size, work, apply


def run(res, meta, quick):
    R = C.rounds(quick)
    obj, hu, n, size, work, apply = scene(quick)
    C.log(f"AO overhead: torso({n}) {hu.shape[::-1]}, CT_SKIN_BONE, {size}^2, {', '.join(CONFIGS)}, {R} rounds")
    descs = {}
    for c in CONFIGS:
        apply(c)
        descs[c] = C.desc_now()
        fx = set(descs[c][0].volumes[0].effects)
        want = set() if c == "phong" else {c.split("_")[0]}
        if fx != want:
            raise RuntimeError(f"snapshot effects {fx} for configuration {c}")
        if c.startswith("dsat") and bool(descs[c][0].volumes[0].effects["dsat"].get("volume")) != (c == "dsat"):
            raise RuntimeError(f"DSAT evaluation in the snapshot does not match {c}")
    labels = C.with_twin(list(CONFIGS), "phong")
    f12, imgs = C.interleaved_f12(labels, apply, R)
    with post_timer(FAB) as vom_t:  # the VOM post passes of the core runs (only the vom configuration has one)
        core = C.interleaved_core(descs, labels, R, what="view")
    for c in CONFIGS:
        res[f"ao_{c}_f12_ms"] = C.med_ms(C.pooled(f12, c))
        res[f"ao_{c}_render_view_ms"] = C.med_ms(C.pooled(core, c))
        H.save_png(imgs[c], OUT / f"ao_overhead_{c}.png")
        C.log(f"AO {c}: F12 {res[f'ao_{c}_f12_ms']:.0f} ms, render_view {res[f'ao_{c}_render_view_ms']:.0f} ms")
    for c, key in KEYS.items():
        res[key] = C.ratio(core, c, "phong") - 1.0  # the core figure (render_view), the old key
        res[f"{key}_noise"] = C.noise(core, c, "phong")
        res[f"{key}_f12"] = C.ratio(f12, c, "phong") - 1.0
        res[f"{key}_f12_noise"] = C.noise(f12, c, "phong")
    if vom_t:
        for k in ("table", "shade", "total"):
            res[f"vom_post_{k}_ms"] = float(np.median([t[k] for t in vom_t])) * 1e3
    res["dsat_darkening_mean"] = float(np.mean(imgs["phong"][..., :3] - imgs["dsat"][..., :3]))
    res["dsat_per_sample_vs_volume_mean_abs"] = float(np.mean(np.abs(imgs["dsat"][..., :3] -
                                                                     imgs["dsat_per_sample"][..., :3])))
    item = descs["dsat"][0].volumes[0]
    plain = item.effects["dsat"]
    q = FAB.addon.effects.dsat.quantization(item, plain)
    vplain = descs["vom"][0].volumes[0].effects["vom"]
    meta["ao"] = {"volume": f"torso({n}) int16 HU {hu.shape[::-1]}", "image": [size, size], "preset": "CT_SKIN_BONE",
                  "reps": R, "rounds": R,
                  "dsat": {k: plain[k] for k in ("size", "octants", "min_opacity", "min_dark", "volume")},
                  "dsat_bits": q["bits"], "vom": dict(vplain),
                  "f12_ms": {lb: C.ms_list(ts) for lb, ts in f12.items()},
                  "render_view_ms": {lb: C.ms_list(ts) for lb, ts in core.items()},
                  "vom_post_ms": [{k: (v * 1e3 if isinstance(v, float) else v) for k, v in t.items()} for t in vom_t]}
    apply("phong")
    shutil.rmtree(work, ignore_errors=True)


@C.docs_of("ao")
def docs(res, meta, a):
    g = res.get
    ds, vo = a["dsat"], a["vom"]
    L = ["## Ambient-occlusion frame overhead (issue 5)",
         f"Volume {a['volume']} (the torso phantom: ribs, spine, heart, aorta, kidneys), preset CT_SKIN_BONE, "
         f"image {a['image'][0]}x{a['image'][1]}, 1 sample/voxel, jitter off, shaded DVR. **Phong** = no effect; "
         f"**DSAT** = defaults (vicinity {ds['size']}, {'8 octants' if ds['octants'] else '1 box'}, "
         f"{a['dsat_bits']}-bit table, applied where the TF opacity > {ds['min_opacity']:g}; the occlusion volume is "
         "computed once by a GPU compute pass into the gradient texture's w, so a shaded sample fetches nothing "
         "extra); **DSAT per sample** = the same with the 27-fetch table lookup at every shaded sample; **VOM** = "
         f"AO + external + internal halos, vicinity {vo['size'][0]}x{vo['size'][1]} px (pass 1's RG32F output, then "
         "the maps compute pass into the table, the compute scans and the screen-space pass, all on the GPU). "
         f"Interleaved: one warm-up each (it builds the DSAT table and occlusion and compiles the variants), then "
         f"{a.get('rounds', a.get('reps'))} rounds of every configuration (Phong twice), the order rotated per round; "
         "medians; noise floor of an overhead = the larger of Phong vs Phong again and the ratio's standard error "
         "from both sides' spread. **F12** = `bpy.ops.render.render()`, what the user feels: the targets apply "
         "to the `_f12` keys. **render_view** = `frame.render_view` (ray march + composite + the effects' post "
         "passes + one read-back) in a GPU context, in rounds of its own: the core figures (the old keys, no "
         "target; Blender's fixed per-render cost is not in them, so their ratios read larger).", "",
         "| configuration | F12 (ms) | render_view (ms) | overhead, F12 | overhead, render_view (core) |",
         "|---|---|---|---|---|"]
    for c in CONFIGS:
        key = KEYS.get(c)
        ovf = C.pct(g(f"{key}_f12")) if key else ""
        ov = C.pct(g(key)) if key else ""
        L.append(f"| {LABELS[c]} | {C.ms(g(f'ao_{c}_f12_ms'))} | {C.ms(g(f'ao_{c}_render_view_ms'))} | {ovf} | {ov} |")
    L.append("| noise floors (DSAT / DSAT per sample / VOM) | | | " + " / ".join(
        C.fmt(g(f"{k}_f12_noise", "n/a"), 3) for k in KEYS.values()) + " | " + " / ".join(
        C.fmt(g(f"{k}_noise", "n/a"), 3) for k in KEYS.values()) + " |")
    L.append("")
    L.append(C.verdict_with_core(
        "dsat_overhead_f12", res, TARGETS, "t_DSAT / t_Phong - 1, F12", "dsat_overhead", "render_view",
        why=" Why: with the occlusion volume in the gradient texture's w DSAT adds no fetch, only a smoothstep and a "
            "subtraction per shaded sample, and its compute pass runs on a TF change, not per frame; on llvmpipe a "
            "branch's code runs for every lane of a SIMD group, so the 'opaque samples only' test saves nothing "
            "there."))
    L.append(f"- `dsat_per_sample_overhead_f12` = {C.fmt(g('dsat_per_sample_overhead_f12', 'n/a'), 3)} (core "
             f"{C.fmt(g('dsat_per_sample_overhead', 'n/a'), 3)}; no target): the setting for editing the TF, "
             "nothing rebuilt on a TF change. Mean |occlusion volume - per sample| of the images: "
             f"{C.fmt(g('dsat_per_sample_vs_volume_mean_abs', float('nan')), 4)} (linear RGB).")
    vl = C.verdict_line("vom_overhead_f12", res, TARGETS, "t_VOM / t_Phong - 1, F12")
    vl += C.core_line("vom_overhead", res, "render_view")
    if "vom_post_total_ms" in res:
        vl += (f" Host time inside `vom.post_gpu` (median; the GPU work may finish only at the frame's read-back, "
               f"so this is what issuing costs, not the pass's run time): maps + tables "
               f"{g('vom_post_table_ms'):.1f} ms + screen-space pass {g('vom_post_shade_ms'):.1f} ms = "
               f"{g('vom_post_total_ms'):.1f} ms; the rest of the overhead is pass 1's extra RG32F output and the "
               "deferred GPU work.")
    L.append(vl)
    L.append(f"- DSAT's mean darkening of the image (linear RGB): {C.fmt(g('dsat_darkening_mean', float('nan')), 4)} "
             "(it is on). Images: `out/bench/ao_overhead_*.png`.")
    L.append("")
    return L
