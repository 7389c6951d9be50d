"""The render modes (issue 4): MIP, DeMIP, DeMIP + colour sphere, MIDA, LMIP and shaded DVR of the vessel
phantom, interleaved with VTK's GPU mapper in MIP blend."""
from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np

from . import common as C, targets
from .common import FAB, H, OUT

NAME = "modes"
TARGETS = targets("""
demip_over_mip_f12     <= 1.25  issue 4 (F12; core `demip_over_mip` beside)
mida_over_dvr_f12      <= 1.0   issue 4 (F12; core `mida_over_dvr` beside)
mip_vs_vtk_gpu_speedup >= 2.0   issue 4: Fabrica MIP <= 0.5x VTK GPU MIP (F12)
""")
MODE_LIST = ("MIP", "DEMIP", "DEMIP_SPHERE", "MIDA", "LMIP", "DVR")
NAMES = {"MIP": "MIP", "DEMIP": "DeMIP", "DEMIP_SPHERE": "DeMIP + colour sphere", "MIDA": "MIDA", "LMIP": "LMIP",
         "DVR": "DVR (shaded)"}
# ratio key -> (numerator mode, baseline mode)
RATIOS = {"demip_over_mip": ("DEMIP", "MIP"), "demip_sphere_over_mip": ("DEMIP_SPHERE", "MIP"),
          "mida_over_dvr": ("MIDA", "DVR"), "lmip_over_mip": ("LMIP", "MIP")}


def sizes(quick):
    return (128, 256) if quick else (256, 512)  # volume n, image size


def scene(quick):
    """The vessel phantom imported, framed, CT_ANGIO. Returns (obj, arr, aff, caminfo, n, size, work, apply)."""
    import bpy
    from samples import phantoms
    n, size = sizes(quick)
    arr, aff, _ = phantoms.vessel_tree(n)
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-modes-"))
    obj, caminfo = C.volume_scene(arr, aff, work, "vessels", "CT_ANGIO", size)
    fs = obj.data.fabrica

    def apply(m):
        fs.mode = m
        bpy.context.view_layer.update()
    return obj, arr, aff, caminfo, n, size, work, apply


def run(res, meta, quick):
    R = C.rounds(quick)
    obj, arr, aff, caminfo, n, size, work, apply = scene(quick)
    C.log(f"modes: vessel_tree({n}), CT_ANGIO, {size}^2, modes {', '.join(MODE_LIST)}, {R} interleaved rounds")
    descs = {}
    for m in MODE_LIST:
        apply(m)
        descs[m] = C.desc_now()
        if descs[m][0].volumes[0].mode != m:
            raise RuntimeError(f"snapshot has mode {descs[m][0].volumes[0].mode}, expected {m}")
    d0, _ = descs["DVR"]
    item = d0.volumes[0]
    p = FAB.addon.render.modes.params(descs["MIP"][0].volumes[0])
    meta["modes"] = {"volume": f"vessel_tree({n}) int16 HU {arr.shape[::-1]}", "image": [size, size],
                     "preset": "CT_ANGIO", "window": list(item.window), "spv": 1.0, "reps": R, "rounds": R,
                     "dvr_shading": bool(item.shading), "dvr_ess": bool(d0.settings.empty_space_skipping),
                     "params": {k: p[k] for k in ("lmip_threshold", "mida_gamma", "demip_weight",
                                                  "demip_material_threshold", "sphere_weight", "colormap")},
                     "camera_fov_deg": caminfo["fov_deg"]}
    # --- VTK's GPU mapper, MIP blend, same voxels / window / step / image / camera, in the same rounds
    peer = None
    if not C.have_vtk():
        meta["modes"]["vtk_error"] = "vtk is not installed in this venv"
    else:
        nl = 256
        ramp = np.linspace(0.0, 1.0, nl)
        lut = np.stack([ramp, ramp, ramp, np.ones(nl)], axis=-1)  # grey = intensity over the window, opaque
        C.log("VTK GPU MIP peer (subprocess, EGL)")
        try:
            peer = C.VtkPeer(arr, aff, lut, item.window, caminfo, size, (1.0,), d0.settings, mappers=("gpu",),
                             blend="mip", shade=False, prefix="modes_mip")
        except RuntimeError as e:
            meta["modes"]["vtk_error"] = str(e)
            C.log("VTK MIP failed:", e)
    extra = {"vtk_mip": peer.fn("gpu_1")} if peer else {}
    labels = C.with_twin(C.with_twin(list(MODE_LIST), "MIP"), "DVR")
    try:
        f12, imgs = C.interleaved_f12(labels, apply, R, extra=extra)
        core = C.interleaved_core(descs, labels, R, what="item", extra=extra)
        vimg = peer.images().get("gpu_1") if peer else None
    finally:
        if peer:
            peer.close()
    meta["modes"]["f12_ms"] = {lb: C.ms_list(ts) for lb, ts in f12.items()}
    meta["modes"]["render_item_ms"] = {lb: C.ms_list(ts) for lb, ts in core.items()}
    pre = f"mode_{n}_{size}"
    for m in MODE_LIST:
        k = m.lower()
        res[f"{pre}_{k}_f12_ms"] = C.med_ms(C.pooled(f12, m))
        res[f"{pre}_{k}_render_item_ms"] = C.med_ms(C.pooled(core, m))
        H.save_png(imgs[m], OUT / f"modes_fabrica_{k}.png")
        C.log(f"mode {m}: F12 {res[f'{pre}_{k}_f12_ms']:.0f} ms, render_item {res[f'{pre}_{k}_render_item_ms']:.0f} ms")
    for key, (num, den) in RATIOS.items():
        res[key] = C.ratio(core, num, den)  # the core figure (render_item), the old key
        res[f"{key}_noise"] = C.noise(core, num, den)
        res[f"{key}_f12"] = C.ratio(f12, num, den)
        res[f"{key}_f12_noise"] = C.noise(f12, num, den)
    res["modes_mip_coverage"] = float(np.mean(imgs["MIP"][..., :3].max(axis=-1) > 8 / 255))
    if peer:
        vt_f12, vt_core = C.med_ms(f12["vtk_mip"]), C.med_ms(core["vtk_mip"])
        res[f"vtk_gpu_mip_{n}_{size}_ms"] = vt_f12
        res[f"vtk_gpu_mip_{n}_{size}_core_rounds_ms"] = vt_core
        res["mip_vs_vtk_gpu_speedup"] = vt_f12 / res[f"{pre}_mip_f12_ms"]
        res["mip_vs_vtk_gpu_speedup_noise"] = max(C.noise(f12, "vtk_mip", "MIP"), C.split_noise(f12["vtk_mip"]))
        res["mip_vs_vtk_gpu_speedup_core"] = vt_core / res[f"{pre}_mip_render_item_ms"]
        res["mip_vs_vtk_gpu_speedup_core_noise"] = max(C.noise(core, "vtk_mip", "MIP"),
                                                       C.split_noise(core["vtk_mip"]))
        meta["modes"]["vtk"] = {"class": peer.info["targets"]["gpu_1"]["class"],
                                "blend": peer.info["targets"]["gpu_1"]["blend"],
                                "warmup_ms": peer.info["targets"]["gpu_1"]["warmup"] * 1e3}
        if vimg is not None:
            vt = vimg["rgba"][..., :3]  # VTK's 8-bit values
            fab = np.clip(imgs["MIP"][..., :3], 0, 1)  # Fabrica: linear intensity I
            # VTK writes the colour-function value (here I) into the 8-bit buffer as is; Fabrica's result is linear I
            # and is shown sRGB-encoded. Compare like with like (VTK raw vs Fabrica linear) and the other reading too.
            res["vtk_mip_mean_abs_diff"] = float(np.mean(np.abs(vt - fab)))
            res["vtk_mip_mean_abs_diff_vs_srgb"] = float(np.mean(np.abs(vt - H.srgb(fab))))
            res["vtk_mip_coverage"] = float(np.mean(vt.max(axis=-1) > 8 / 255))
            H.save_png(vt, OUT / "modes_mip_vtk_gpu_as_linear.png")  # VTK's values shown like Fabrica's linear result
        C.log(f"VTK GPU MIP: {vt_f12:.0f} ms; Fabrica MIP speed-up {res['mip_vs_vtk_gpu_speedup']:.2f}x (noise "
              f"{res['mip_vs_vtk_gpu_speedup_noise']:.3f}; core {res['mip_vs_vtk_gpu_speedup_core']:.2f}x)")
    shutil.rmtree(work, ignore_errors=True)


@C.docs_of("modes")
def docs(res, meta, m):
    g = res.get
    n = m["volume"].split("(")[1].split(")")[0]
    size = m["image"][0]
    pre = f"mode_{n}_{size}"
    p = m["params"]
    R = m.get("rounds", m.get("reps"))
    L = ["## Render modes and VTK's GPU MIP (issue 4)",
         f"Volume {m['volume']}, preset CT_ANGIO (window {m['window'][0]:.0f} .. {m['window'][1]:.0f} HU), "
         f"{m['spv']:g} sample/voxel, jitter off, image {size}x{size}, perspective camera (fov "
         f"{m['camera_fov_deg']:.1f} deg) framing the box. Mode parameters at their defaults: grey MIP "
         f"(colour map {'on' if p['colormap'] else 'off'}), LMIP threshold {p['lmip_threshold']:g}, MIDA gamma "
         f"{p['mida_gamma']:g}, DeMIP d_w {p['demip_weight']:g} and material threshold "
         f"{p['demip_material_threshold']:g}, sphere weight {p['sphere_weight']:g}. DVR: Blinn-Phong shading "
         f"{'on' if m['dvr_shading'] else 'off'}, empty-space skipping {'on' if m['dvr_ess'] else 'off'}, early "
         "termination 0.99. Interleaved: every mode renders once as a warm-up, then "
         f"{R} rounds in which every mode renders once (MIP and DVR, the baselines, twice) and "
         "VTK's GPU MIP one frame, the order rotated per round; medians. **F12** = `bpy.ops.render.render()` (the "
         "targets apply to it); **render_item** = `gpu_raycast.render_item` alone (one draw + read-back) in a GPU "
         "context, in rounds of its own with VTK again (the core figures).", "",
         "| mode | Fabrica F12 (ms) | render_item (ms) | F12 / MIP | render_item / MIP |", "|---|---|---|---|---|"]
    mip_i, mip_f = g(f"{pre}_mip_render_item_ms"), g(f"{pre}_mip_f12_ms")
    for mode in MODE_LIST:
        k = mode.lower()
        fi, ff = g(f"{pre}_{k}_render_item_ms"), g(f"{pre}_{k}_f12_ms")
        L.append(f"| {NAMES[mode]} | {C.ms(ff)} | {C.ms(fi)} | {C.fmt(ff / mip_f) if ff and mip_f else 'n/a'} | "
                 f"{C.fmt(fi / mip_i) if fi and mip_i else 'n/a'} |")
    vk = g(f"vtk_gpu_mip_{n}_{size}_ms")
    if vk is not None:
        vkc = g(f"vtk_gpu_mip_{n}_{size}_core_rounds_ms")
        L.append(f"| VTK `vtkGPUVolumeRayCastMapper`, `SetBlendModeToMaximumIntensity` (Render() + read-back; "
                 f"F12 rounds / core rounds) | {C.ms(vk)} | {C.ms(vkc)} | {C.fmt(vk / mip_f) if mip_f else 'n/a'} | "
                 f"{C.fmt(vkc / mip_i) if vkc and mip_i else 'n/a'} |")
    L.append("")
    L.append("Noise floor of each ratio (`<key>_noise`): the larger of its baseline measured twice per round "
             "(|median(A) / median(B) - 1|) and the ratio's standard error from both sides' spread. F12 / core: "
             + "; ".join(f"`{k}` {C.fmt(g(f'{k}_f12_noise', 'n/a'), 3)} / {C.fmt(g(f'{k}_noise', 'n/a'), 3)}"
                         for k in RATIOS) + ".")
    L.append("")
    L.append(C.verdict_with_core(
        "demip_over_mip_f12", res, TARGETS, "DeMIP F12 / MIP F12", "demip_over_mip", "render_item",
        more=f" With the colour sphere: F12 {C.fmt(g('demip_sphere_over_mip_f12', 'n/a'))}, core "
             f"{C.fmt(g('demip_sphere_over_mip', 'n/a'))}. DeMIP does MIP's work plus, at every new running maximum, "
             "one TF lookup and a material comparison (and the depth/sphere colour once per ray). ",
        why="Likely why it costs more than 1.25x here: on llvmpipe a branch taken by any lane of a SIMD group of "
            "pixels is executed by the whole group, and with 8 HU noise the running maximum rises often in the "
            "first part of every ray, so the 'new maximum' branch is nearly always taken by some lane (not "
            "profiled further)."))
    mida = C.verdict_line("mida_over_dvr_f12", res, TARGETS, "MIDA F12 / DVR F12") + \
        C.core_line("mida_over_dvr", res, "render_item")
    if "mida_over_dvr_f12" in res and not C.met("mida_over_dvr_f12", res, TARGETS):
        mida += (" Why: with gamma > -1 MIDA cannot stop a ray early (a later, higher maximum still rescales what was "
                 "accumulated) and has no empty-space skipping (the accumulation must see every sample of the "
                 "running maximum, even where the TF opacity is 0), so it marches every ray through the whole box; "
                 "DVR on this volume skips the transparent 40 HU background bricks and stops at 0.99 opacity inside "
                 f"the vessels. Here MIDA costs {C.fmt(g(f'{pre}_mida_render_item_ms', float('nan')) / mip_i)}x MIP "
                 "(render_item; MIP's full traversal plus a TF lookup, opacity correction and the accumulation at "
                 "every sample), while DVR's dearer per-sample shading is applied to far fewer samples.")
    L.append(mida)
    L.append(f"- `lmip_over_mip`: F12 {C.fmt(g('lmip_over_mip_f12', 'n/a'))}, core {C.fmt(g('lmip_over_mip', 'n/a'))} "
             "(no target).")
    vl = C.verdict_line("mip_vs_vtk_gpu_speedup", res, TARGETS, "VTK GPU MIP frame / Fabrica MIP F12, frames of the "
                        "same rounds; >= 2 means Fabrica takes <= 0.5x VTK's time; noise: the largest of Fabrica's "
                        "MIP twice per round, VTK's odd / even rounds and the ratio's standard error")
    vl += C.core_line("mip_vs_vtk_gpu_speedup_core", res, "VTK's frames of the core rounds / render_item")
    L.append(vl)
    if "vtk" in m:
        L.append("- VTK: the same int16 voxels, spacing and origin; colour transfer function grey over the same "
                 "window, scalar opacity 1 (so the pixel is the window-mapped maximum, as Fabrica's grey MIP over "
                 "black), SampleDistance = 1 voxel, AutoAdjustSampleDistances off, jitter off, linear "
                 "interpolation, shading off, the same camera, offscreen EGL in a subprocess serving one frame per "
                 f"request; warm-up frame {m['vtk']['warmup_ms']:.0f} ms (not in the median). Same picture: mean "
                 f"|VTK - Fabrica| = {C.fmt(g('vtk_mip_mean_abs_diff', float('nan')), 4)} (VTK's raw 8-bit value vs "
                 f"Fabrica's linear result, 0..1; {C.fmt(g('vtk_mip_mean_abs_diff', float('nan')) * 255, 1)}/255), "
                 f"non-black fraction VTK {C.fmt(g('vtk_mip_coverage', float('nan')))} vs Fabrica "
                 f"{C.fmt(g('modes_mip_coverage', float('nan')))}. Images: `out/bench/modes_*.png`.")
    elif m.get("vtk_error"):
        L.append(f"- VTK was not measured: {m['vtk_error']}.")
    L.append("- On llvmpipe both 'GPU' renderers are shader code on the same 2 CPU cores, so this compares the two "
             "implementations' work per frame, not GPUs.")
    L.append("")
    return L
