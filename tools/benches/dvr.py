"""Shaded DVR against VTK 9 (issue 3), frames interleaved with VTK's GPU and CPU mappers, and the cost of
disabled effects (bare variant vs. every effect switched on and off again)."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from . import common as C, targets
from .common import FAB, H, OUT

NAME = "dvr"
TARGETS = targets("""
dvr_vs_vtk_gpu_speedup    >= 3.0   issue 3: >= 3x faster than VTK's GPU mapper (F12)
dvr_vs_vtk_cpu_speedup    >= 1.0   issue 3: faster than VTK's CPU mapper (F12)
disabled_effects_overhead <= 0.03  issue 3: disabled effects cost <= 3 % (F12)
""")
SPVS = (1.0, 2.0)


def effect_toggles():
    """(scope, effect, toggle property name) for every registered effect (addon.effects.ALL)."""
    out = []
    for eff in [e for e in FAB.addon.effects.ALL if not getattr(e, "INTERNAL", False)]:
        scope = getattr(eff, "SCOPE", "volume")
        props = eff.Settings.bl_rna.properties
        names = [p.identifier for p in props if p.type == "BOOLEAN"]
        tog = next((n for n in ("enabled", "enable", "use", f"use_{eff.NAME}") if n in names), None)
        if tog is None:
            tog = next((n for n in names if n.startswith("use")), None)
        out.append((scope, eff, tog))
    return out


def set_effects(obj, on):
    """Switch every registered effect on or off through its toggle; returns how many could be switched."""
    import bpy
    n = 0
    for scope, eff, tog in effect_toggles():
        owner = bpy.context.scene.fabrica if scope == "scene" else obj.data.fabrica
        st = getattr(owner, eff.NAME, None)
        if st is None or tog is None:
            continue
        if bool(getattr(st, tog)) != bool(on):
            setattr(st, tog, bool(on))
        n += 1
    return n


def _vtk_compare(res, r, which, k, fab_img):
    """Do both draw the same picture? (8-bit VTK vs Fabrica)"""
    vt = r["rgba"][..., :3]
    res[f"vtk_{which}_spv{k}_mean_abs_diff_srgb"] = float(np.mean(np.abs(vt - H.srgb(fab_img[..., :3]))))
    # VTK puts the colour values into its 8-bit buffer without sRGB encoding (the MIP comparison shows it: VTK raw =
    # Fabrica linear to ~1/255), so this is the like-for-like difference
    res[f"vtk_{which}_spv{k}_mean_abs_diff_linear"] = float(np.mean(np.abs(vt - np.clip(fab_img[..., :3], 0, 1))))
    res[f"vtk_{which}_spv{k}_coverage"] = float(np.mean(vt.max(axis=-1) > 8 / 255))


def run(res, meta, quick):
    import bpy
    from samples import phantoms
    n = 128 if quick else 256
    size = 256 if quick else 512
    R = C.rounds(quick)
    C.log(f"DVR: shepp_logan_3d({n}), {size}^2, spv {SPVS}, {R} interleaved rounds")
    arr, aff, _ = phantoms.shepp_logan_3d(n)
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-dvr-"))
    H.fresh()
    obj = H.add_volume(arr, aff, work, name="dvr", preset="CT_SKIN_BONE", scale=0.01, modality="CT")
    # the same scan imported again, for the 'disabled effects' comparison: only one of the two renders at a time
    obj_fx = H.add_volume(arr, aff, work, name="dvr_fx", preset="CT_SKIN_BONE", scale=0.01, modality="CT")
    obj_fx.data.fabrica.enabled = False
    _, caminfo = H.frame_camera(obj, arr.shape, fill=1.25)
    H.setup_render(size, size, spv=1.0, jitter=False)
    sc = bpy.context.scene
    desc, view = C.desc_now()
    item = desc.volumes[0]
    meta["dvr"] = {"volume": f"shepp_logan_3d({n}) int16 HU {arr.shape[::-1]}", "image": [size, size],
                   "preset": "CT_SKIN_BONE", "window": list(item.window), "shading": bool(item.shading),
                   "empty_space_skipping": bool(desc.settings.empty_space_skipping),
                   "early_termination": desc.settings.early_termination, "jitter": False,
                   "camera": {k: caminfo[k] for k in ("position", "target", "fov_deg")}, "reps": R, "rounds": R}

    # --- Fabrica and the VTK peers, frames interleaved (F12 rounds, then core rounds)
    peer = None
    if not C.have_vtk():
        meta["vtk"] = {"error": "vtk is not installed in this venv (make bench installs requirements-bench.txt)"}
        C.log("VTK unavailable: skipping the VTK keys")
    else:
        C.log("VTK peers (subprocess, EGL, one window per mapper and rate; warm-up frames)")
        try:
            peer = C.VtkPeer(arr, aff, item.lut, item.window, caminfo, size, SPVS, desc.settings)
            meta["vtk"] = {"version": peer.info["vtk_version"], "window": peer.info["window_class"],
                           "gpu_class": peer.info["targets"].get("gpu_1", {}).get("class"),
                           "cpu_class": peer.info["targets"].get("cpu_1", {}).get("class")}
        except RuntimeError as e:
            meta["vtk"] = {"error": str(e)}
            C.log("VTK failed:", e)
    vtk_extra = {f"vtk_{t}": peer.fn(t) for t in peer.targets} if peer else {}
    labels = [f"fab_{s:g}" for s in SPVS]
    for lb in list(labels):
        labels = C.with_twin(labels, lb)

    def apply(lb):
        sc.fabrica.samples_per_voxel = float(lb.split("_")[1])
    engine = {}
    try:
        f12, imgs = C.interleaved_f12(labels, apply, R, extra=vtk_extra, engine=engine)
        core_descs = {}
        for s in SPVS:
            core_descs[f"item_{s:g}"] = (desc, view, s, "item")
            core_descs[f"view_{s:g}"] = (desc, view, s, "view")
        core_labels = list(core_descs)
        for s in SPVS:
            core_labels = C.with_twin(core_labels, f"item_{s:g}")
        core = C.interleaved_core(core_descs, core_labels, R, extra=vtk_extra)
        vimgs = peer.images() if peer else {}
    finally:
        if peer:
            peer.close()
        apply("fab_1")
    meta["dvr"]["f12_ms"] = {lb: C.ms_list(ts) for lb, ts in f12.items()}
    meta["dvr"]["core_ms"] = {lb: C.ms_list(ts) for lb, ts in core.items()}
    for s in SPVS:
        k = f"{s:g}"
        p = f"dvr_{n}_{size}_spv{k}"
        res[f"{p}_render_op_ms"] = C.med_ms(C.pooled(f12, f"fab_{k}"))
        res[f"{p}_engine_ms"] = C.med_ms(C.pooled(engine, f"fab_{k}"))
        res[f"{p}_render_item_ms"] = C.med_ms(C.pooled(core, f"item_{k}"))
        res[f"{p}_render_view_ms"] = C.med_ms(core[f"view_{k}"])
        res[f"{p}_f12_noise"] = max(C.pair_noise(f12, f"fab_{k}"), C.median_se(C.pooled(f12, f"fab_{k}")))
        res[f"{p}_render_item_noise"] = max(C.pair_noise(core, f"item_{k}"), C.median_se(C.pooled(core, f"item_{k}")))
        H.save_png(imgs[f"fab_{k}"], OUT / f"dvr_fabrica_spv{k}.png")
        C.log(f"DVR spv {k}: F12 {res[f'{p}_render_op_ms']:.0f} ms, engine {res[f'{p}_engine_ms']:.0f} ms, "
              f"render_item {res[f'{p}_render_item_ms']:.0f} ms, render_view {res[f'{p}_render_view_ms']:.0f} ms")
        if not peer:
            continue
        sfx = "" if k == "1" else f"_spv{k}"
        for which in ("gpu", "cpu"):
            lb = f"vtk_{which}_{k}"
            if lb not in f12:
                continue
            v_f12, v_core = C.med_ms(f12[lb]), C.med_ms(core[lb])
            res[f"vtk_{which}_{n}_{size}_spv{k}_ms"] = v_f12
            res[f"vtk_{which}_{n}_{size}_spv{k}_core_rounds_ms"] = v_core
            res[f"vtk_{which}_spv{k}_warmup_ms"] = peer.info["targets"][f"{which}_{k}"]["warmup"] * 1e3
            key = f"dvr_vs_vtk_{which}_speedup{sfx}"
            res[key] = v_f12 / res[f"{p}_render_op_ms"]
            # the noise of either side: Fabrica's F12 twice per round, VTK's frames split into odd/even rounds
            res[f"{key}_noise"] = max(C.pair_noise(f12, f"fab_{k}"), C.split_noise(f12[lb]),
                                      C.ratio_se(f12[lb], C.pooled(f12, f"fab_{k}")))
            kc = f"dvr_vs_vtk_{which}_speedup_core{sfx}"
            res[kc] = v_core / res[f"{p}_render_item_ms"]
            res[f"{kc}_noise"] = max(C.pair_noise(core, f"item_{k}"), C.split_noise(core[lb]),
                                     C.ratio_se(core[lb], C.pooled(core, f"item_{k}")))
            if f"{which}_{k}" in vimgs:
                _vtk_compare(res, vimgs[f"{which}_{k}"], which, k, imgs[f"fab_{k}"])
            C.log(f"VTK {which} spv {k}: {v_f12:.0f} ms; speed-up of Fabrica {res[key]:.2f}x (noise "
                  f"{res[f'{key}_noise']:.3f}; core {res[kc]:.2f}x)")
    res["dvr_coverage"] = float(np.mean(H.srgb(imgs["fab_1"][..., :3]).max(axis=-1) > 8 / 255))
    _disabled_effects(res, meta, obj, obj_fx, R)
    shutil.rmtree(work, ignore_errors=True)


def _disabled_effects(res, meta, obj, obj_fx, R):
    """Bare variant vs. every effect switched on and off again, on two imports of the same scan: 'bare' never
    had an effect on, 'disabled' had every effect on for a frame first. Interleaved, with 'all on' for scale."""
    import bpy
    shaders = FAB.addon.render.shaders
    toggles = effect_toggles()
    meta["effects_registered"] = [e.NAME for _, e, _ in toggles]

    def apply(c):
        bare = c == "bare"
        obj.data.fabrica.enabled = bare
        obj_fx.data.fabrica.enabled = not bare
        set_effects(obj_fx, c == "on")
        bpy.context.view_layer.update()
    compiled0 = shaders.compile_count
    apply("on")
    n_on = len([1 for s, e, t in toggles if t is not None])
    configs = ["bare", "disabled", "on"]
    try:
        t_first, _, _ = H.render()  # builds the effects' derived data and shader variant
        meta["effects_first_on_render_ms"] = t_first * 1e3
    except RuntimeError as e:
        meta["effects_enable_error"] = str(e)
        configs.remove("on")
    compiled1 = shaders.compile_count
    apply("disabled")
    transient = [H.render()[0] for _ in range(3)]  # the first frames after switching off, kept apart
    d2, _ = C.desc_now()
    meta["effects_in_snapshot_after_disabling"] = sorted(d2.volumes[0].effects)
    labels = C.with_twin(configs, "bare")
    # settle=1: every timed frame is the second after its switch (the first after switching effects off is
    # known to differ: the transient above)
    f12, _ = C.interleaved_f12(labels, apply, R, settle=1)
    descs = {}
    for c in configs:
        apply(c)
        descs[c] = C.desc_now()
    core = C.interleaved_core(descs, labels, R, what="view")
    compiled2 = shaders.compile_count
    apply("bare")
    res["dvr_bare_ms"] = C.med_ms(C.pooled(f12, "bare"))
    res["dvr_effects_disabled_ms"] = C.med_ms(f12["disabled"])
    res["disabled_effects_overhead"] = C.ratio(f12, "disabled", "bare") - 1.0
    res["disabled_effects_overhead_noise"] = C.noise(f12, "disabled", "bare")
    res["disabled_effects_noise_floor"] = C.med(f12["bare" + C.TWIN]) / C.med(f12["bare"]) - 1.0  # signed, as before
    res["dvr_bare_render_view_ms"] = C.med_ms(C.pooled(core, "bare"))
    res["dvr_effects_disabled_render_view_ms"] = C.med_ms(core["disabled"])
    res["disabled_effects_overhead_core"] = C.ratio(core, "disabled", "bare") - 1.0
    res["disabled_effects_overhead_core_noise"] = C.noise(core, "disabled", "bare")
    if "on" in configs:
        res["dvr_effects_all_on_ms"] = C.med_ms(f12["on"])
        res["effects_all_on_over_bare"] = C.ratio(f12, "on", "bare")
        res["effects_all_on_over_bare_noise"] = C.noise(f12, "on", "bare")
        res["dvr_effects_all_on_render_view_ms"] = C.med_ms(core["on"])
        res["effects_all_on_over_bare_core"] = C.ratio(core, "on", "bare")
        res["effects_all_on_over_bare_core_noise"] = C.noise(core, "on", "bare")
    meta["disabled_effects"] = {"effects_switched": n_on, "shader_compiles_while_enabled": compiled1 - compiled0,
                                "shader_compiles_after_disabling": compiled2 - compiled1, "rounds": R, "settle": 1,
                                "f12_ms": {lb: C.ms_list(ts) for lb, ts in f12.items()},
                                "render_view_ms": {lb: C.ms_list(ts) for lb, ts in core.items()},
                                "first_3_after_disabling_ms": [t * 1e3 for t in transient]}
    C.log(f"effects ({len(toggles)} registered, {n_on} switched): bare {res['dvr_bare_ms']:.0f} ms, disabled "
          f"{res['dvr_effects_disabled_ms']:.0f} ms: overhead {res['disabled_effects_overhead']:+.3f} (noise "
          f"{res['disabled_effects_overhead_noise']:.3f}); core {res['disabled_effects_overhead_core']:+.3f}")


@C.docs_of("dvr")
def docs(res, meta, d):
    g = res.get
    size = d.get("image", ["?"])[0]
    R = d.get("rounds", d.get("reps"))
    L = ["## DVR against VTK 9 (issue 3)",
         f"Volume {d.get('volume')}, preset {d.get('preset')} (window {C.fmt(d.get('window', ['?'])[0], 0)} .. "
         f"{C.fmt(d.get('window', ['?', '?'])[1], 0)} HU), Blinn-Phong shading on "
         "(ambient 0.3, diffuse 0.7, specular 0.25, shininess 32), jitter off, early termination 0.99, "
         f"empty-space skipping {'on' if d.get('empty_space_skipping') else 'off'}, image {size}x{size}, "
         f"perspective camera (fov {C.fmt(d.get('camera', {}).get('fov_deg', 0), 1)} deg). Interleaved: after one "
         f"warm-up frame of each, {R} rounds in which Fabrica (each rate twice: the noise floor) and every VTK "
         "target render one frame each, the order rotated per round; first the F12 rounds, then the same with "
         "the core in one GPU context (VTK again in those rounds); medians.", "",
         "- **Fabrica F12**: `bpy.ops.render.render()` with the FABRICA engine (snapshot, LUT sampling, ray "
         "march, read-back, compositing, Blender's render result). **engine**: the engine's own timer inside "
         "render(). **render_item**: `gpu_raycast.render_item` alone (one draw + read-back, textures cached) "
         "inside a RenderEngine with a GPU context; **render_view** = `frame.render_view` (ray march, composite "
         "pass, post passes, one read-back).",
         "- **VTK**: the same int16 voxels, spacing and origin; the same 256-entry LUT sampled into "
         "vtkColorTransferFunction/vtkPiecewiseFunction over the same window (ScalarOpacityUnitDistance = 1 "
         "voxel, so opacity per voxel length as in Fabrica); SampleDistance = 1 voxel / spv in mm with "
         "AutoAdjustSampleDistances off; linear interpolation; shading on with the same coefficients; the same "
         "camera; offscreen EGL in a subprocess that serves one frame per request (one render window per mapper "
         "and rate, so switching re-uploads nothing); time = Render() + pixel read-back. "
         "vtkFixedPointVolumeRayCastMapper: ImageSampleDistance 1, all CPU threads.", "",
         "| samples/voxel | Fabrica F12 (ms) | engine (ms) | render_item (ms) | render_view (ms) | "
         "VTK GPU (ms) | VTK CPU (ms) | VTK GPU / Fabrica F12 | VTK CPU / Fabrica F12 | core: VTK GPU / render_item "
         "| core: VTK CPU / render_item |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    pre = [k for k in res if k.startswith("dvr_") and k.endswith("_spv1_render_op_ms")]
    base = pre[0][: -len("_spv1_render_op_ms")] if pre else "dvr"
    nn = base.split("_")[1] if pre else "?"

    def rn(key):
        v = g(key)
        if v is None:
            return "n/a"
        return f"{v:.2f}" + (f" (noise {g(key + '_noise'):.3f})" if key + "_noise" in res else "")
    for k in ("1", "2"):
        sfx = "" if k == "1" else f"_spv{k}"
        L.append(f"| {k} | {C.fmt(g(f'{base}_spv{k}_render_op_ms', 'n/a'), 0)} | "
                 f"{C.fmt(g(f'{base}_spv{k}_engine_ms', 'n/a'), 0)} | "
                 f"{C.fmt(g(f'{base}_spv{k}_render_item_ms', 'n/a'), 0)} | "
                 f"{C.fmt(g(f'{base}_spv{k}_render_view_ms', 'n/a'), 0)} | "
                 f"{C.fmt(g(f'vtk_gpu_{nn}_{size}_spv{k}_ms', 'n/a'), 0)} | "
                 f"{C.fmt(g(f'vtk_cpu_{nn}_{size}_spv{k}_ms', 'n/a'), 0)} | "
                 f"{rn(f'dvr_vs_vtk_gpu_speedup{sfx}')} | {rn(f'dvr_vs_vtk_cpu_speedup{sfx}')} | "
                 f"{rn(f'dvr_vs_vtk_gpu_speedup_core{sfx}')} | {rn(f'dvr_vs_vtk_cpu_speedup_core{sfx}')} |")
    L.append("")
    L.append("`dvr_vs_vtk_gpu_speedup` / `dvr_vs_vtk_cpu_speedup` = VTK's frame time / Fabrica's F12 time at 1 "
             "sample per voxel (> 1: Fabrica is faster); the targets apply to these. The `_core` keys (core "
             "figures, no target) divide VTK's frames of the core rounds by render_item instead. The F12 time "
             "carries Blender's fixed per-render cost (render result, passes), which VTK's Render() does not have. "
             "Noise floor of a speed-up: the largest of Fabrica's frame twice per round (|median(A) / median(B) - "
             "1|), VTK's frames split into odd and even rounds, and the ratio's standard error from both sides' "
             "spread.")
    vtk = meta.get("vtk", {})
    if "error" in vtk:
        L += ["", f"VTK was not measured: {vtk['error']}."]
    else:
        L += ["", "Same picture? Mean |VTK - Fabrica| (0..1; VTK's 8-bit values / 255) and the fraction of non-black "
              f"pixels (Fabrica non-black: {C.fmt(g('dvr_coverage', 'n/a'))}):", "",
              "| mapper | spv | mean abs diff, VTK raw vs Fabrica linear | VTK raw vs Fabrica sRGB | "
              "VTK non-black fraction | VTK warm-up frame (ms) |", "|---|---|---|---|---|---|"]
        for which in ("gpu", "cpu"):
            for k in ("1", "2"):
                L.append(f"| {which} | {k} | {C.fmt(g(f'vtk_{which}_spv{k}_mean_abs_diff_linear', 'n/a'), 3)} | "
                         f"{C.fmt(g(f'vtk_{which}_spv{k}_mean_abs_diff_srgb', 'n/a'), 3)} | "
                         f"{C.fmt(g(f'vtk_{which}_spv{k}_coverage', 'n/a'))} | "
                         f"{C.fmt(g(f'vtk_{which}_spv{k}_warmup_ms', 'n/a'), 0)} |")
        L += ["", "VTK writes its colour values into the 8-bit buffer without sRGB encoding (the MIP comparison "
              "below shows it: VTK's raw MIP equals Fabrica's linear MIP to ~1/255), so the like-for-like "
              "column is 'VTK raw vs Fabrica linear'; the sRGB column is kept for comparison with earlier runs "
              "(it made VTK's picture look darker than it is). Same geometry and silhouette (same camera); "
              "the fixed-point CPU mapper shades differently (its own lighting model with quantised normals and "
              "8-bit tables), so the CPU comparison is of comparable work, not of identical images. "
              "Images: `out/bench/dvr_*.png`."]
    L.append("")
    de = meta.get("disabled_effects", {})
    effs = meta.get("effects_registered", [])
    L += ["## Effects: bare vs. disabled at run time",
          "The renderer compiles only the enabled effects into the shader variant, so the 'full build with "
          "every effect disabled at run time' *is* the bare variant. Measured on two imports of the same scan at "
          "1 sample/voxel, one rendering at a time: **bare** = the first, whose effect properties were never "
          "enabled; **disabled** = the second, after switching every registered effect on, rendering once and "
          "switching it off again; **all on** = the second with every effect on (for scale). Interleaved: "
          f"{de.get('rounds', '?')} rounds of bare, disabled, all on and bare again (the noise floor), the order "
          "rotated per round; noise floor = the larger of bare vs. bare again and the ratio's standard error from "
          "both sides' spread; every timed frame is the second after its switch (the first after switching the "
          "effects off is listed apart below); F12 rounds, then `frame.render_view` rounds in a GPU context.", "",
          f"- effects registered in `addon.effects.ALL`: {', '.join(effs) if effs else 'none yet'}; "
          f"shader variants compiled while they were on: {de.get('shader_compiles_while_enabled', 'n/a')}, "
          f"after switching them off (and through all the rounds): {de.get('shader_compiles_after_disabling', 'n/a')} "
          "(0 = the same variants reused).",
          f"- F12: bare {C.fmt(g('dvr_bare_ms', 'n/a'), 0)} ms, disabled {C.fmt(g('dvr_effects_disabled_ms', 'n/a'), 0)} "
          f"ms: `disabled_effects_overhead` = {C.fmt(g('disabled_effects_overhead', 'n/a'), 3)}, noise floor "
          f"`disabled_effects_overhead_noise` = {C.fmt(g('disabled_effects_overhead_noise', 'n/a'), 3)} (the larger "
          "of bare vs. bare again, signed "
          f"{C.fmt(g('disabled_effects_noise_floor', 'n/a'), 3)}, and the ratio's standard error); target <= "
          f"{TARGETS['disabled_effects_overhead'][1]:g}: **{C.verdict('disabled_effects_overhead', res, TARGETS)}**.",
          f"- core figure (`frame.render_view`, no target): bare {C.fmt(g('dvr_bare_render_view_ms', 'n/a'), 0)} ms, "
          f"disabled {C.fmt(g('dvr_effects_disabled_render_view_ms', 'n/a'), 0)} ms: "
          f"`disabled_effects_overhead_core` = {C.fmt(g('disabled_effects_overhead_core', 'n/a'), 3)} (noise floor "
          f"{C.fmt(g('disabled_effects_overhead_core_noise', 'n/a'), 3)})."]
    if "dvr_effects_all_on_ms" in res:
        L.append(f"- for scale, with every registered effect on (default settings): F12 "
                 f"{C.fmt(g('dvr_effects_all_on_ms'), 0)} ms = {C.fmt(g('effects_all_on_over_bare'))}x bare (noise "
                 f"floor {C.fmt(g('effects_all_on_over_bare_noise', 'n/a'), 3)}); render_view "
                 f"{C.fmt(g('dvr_effects_all_on_render_view_ms', 'n/a'), 0)} ms = "
                 f"{C.fmt(g('effects_all_on_over_bare_core', 'n/a'))}x (first render with them on, which builds "
                 f"their derived data: {C.fmt(meta.get('effects_first_on_render_ms', float('nan')), 0)} ms).")
    L.append(f"- the first 3 frames after switching the effects off (not in the medians): "
             f"{', '.join(f'{v:.0f}' for v in de.get('first_3_after_disabling_ms', []))} ms.")
    if not effs:
        L.append("- With no effect registered yet this measures the property plumbing only; re-run `make bench` "
                 "as effects land.")
    L.append("")
    return L
