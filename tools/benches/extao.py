"""Extinction-SAT ambient occlusion and soft shadows (issue 21): accuracy against Monte-Carlo truth, F12 overhead
over Phong, and the F12 after a TF edit over an unchanged F12.

- ``ext_ao_r_vs_mc_{5,10,20,40}``: Pearson r of the extinction AO (the numpy reference = what the GPU pass
  computes, tests/test_extao.py) against Monte-Carlo sphere AO (tools/ao_truth.py) at random surface voxels of the
  torso phantom (128) with the DSAT report ramp; ``dsat_r_vs_mc_*`` beside it (DSAT's 8 octants, same points).
- ``ext_shadow_mae_vs_mc``: mean |T - T_MC| of the shadow transmittance toward a sun (near ray + cone of boxes)
  against Monte-Carlo transmittance of rays uniformly in the same cone, same start and length, through the ray
  caster's post-classified extinction (tools/extao_truth.py), same points; ``ext_shadow_mae_vs_mc_voxel`` against
  the table's own field (each voxel's classified optical depth, trilinear), ``ext_shadow_mc_post_vs_voxel`` the
  two truths' own difference.
- ``ext_overhead_f12`` (AO + shadows, a sun) and ``ext_ao_overhead_f12`` (AO only) over Phong, interleaved F12,
  torso(256) 512^2, with noise floors.
- ``tf_edit_over_frame_ext_{256,512}``: F12 right after a TF edit (window / ramp / opacity in turn) with AO +
  shadows on, over an unchanged F12 (interleaved edit, unchanged, ...), on a CT-like n^3 scan.
"""
from __future__ import annotations

import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from . import common as C, targets
from .common import FAB, H, OUT

NAME = "extao"
TARGETS = targets("""
ext_ao_r_vs_mc_10          >= 0.8   issue 21: Pearson r vs Monte-Carlo sphere AO, torso 128, 10^3
ext_ao_r_vs_mc_20          >= 0.8   issue 21: Pearson r vs Monte-Carlo sphere AO, torso 128, 20^3
ext_shadow_mae_vs_mc       <= 0.05  issue 21: shadow transmittance MAE vs Monte-Carlo
tf_edit_over_frame_ext_256 <= 2.0   issue 21: a TF edit with AO + shadows on, F12
tf_edit_over_frame_ext_512 <= 2.0   issue 21: a TF edit with AO + shadows on, F12
ext_overhead_f12           <= 0.15  issue 21: AO + shadows over Phong, F12
""")
CONFIGS = ("phong", "ext_ao", "ext_shadows")
SUN = (0.55, 0.25, 0.6)  # Euler angles of the bench's sun


def _truth(res, meta, quick):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    import ao_truth
    import extao_truth as X
    X.bind(FAB)
    n = 64 if quick else 128
    item = ao_truth.report_item(n)
    points, rays = (400, 32) if quick else (1500, 64)
    t = time.perf_counter()
    rows = X.ao_rows(item, points=points, rays=rays)
    for r in rows:
        res[f"ext_ao_r_vs_mc_{r['size']}"] = r["r"]
        res[f"ext_ao_mae_vs_mc_{r['size']}"] = r["mae"]
        res[f"dsat_r_vs_mc_{r['size']}"] = r["r_dsat"]
    srows = X.shadow_rows(item, sizes=(16,), points=min(points, 600), rays=2 * rays)
    res["ext_shadow_mae_vs_mc"] = srows[0]["mae"]
    res["ext_shadow_r_vs_mc"] = srows[0]["r"]
    res["ext_shadow_mae_vs_mc_voxel"] = srows[0]["mae_voxel"]  # against the table's voxel field (no target)
    res["ext_shadow_mc_post_vs_voxel"] = srows[0]["mae_truths"]  # the two truths' own difference
    meta["extao_truth"] = {"torso": n, "points": points, "rays": rays, "ao": rows, "shadow": srows,
                           "seconds": time.perf_counter() - t}
    C.log(f"extao truth: r {[round(r['r'], 3) for r in rows]} (DSAT {[round(r['r_dsat'], 3) for r in rows]}), "
          f"shadow MAE {srows[0]['mae']:.3f} (against the table's voxel field {srows[0]['mae_voxel']:.3f}; "
          f"the two truths differ by {srows[0]['mae_truths']:.3f})")


def _add_sun():
    import bpy
    ld = bpy.data.lights.new("bench sun", "SUN")
    so = bpy.data.objects.new("bench sun", ld)
    bpy.context.scene.collection.objects.link(so)
    so.rotation_euler = SUN
    bpy.context.view_layer.update()


def _overhead(res, meta, quick):
    import bpy
    from samples import phantoms
    R = C.rounds(quick)
    n, size = (128, 256) if quick else (256, 512)
    hu, _, aff, _ = phantoms.torso(n)
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-extao-"))
    obj, _ = C.volume_scene(hu, aff, work, "torso", "CT_SKIN_BONE", size)
    _add_sun()
    e = obj.data.fabrica.extao

    def apply(c):
        on, sh = c != "phong", c == "ext_shadows"
        if e.enabled != on:
            e.enabled = on
        if e.shadows != sh:
            e.shadows = sh
        bpy.context.view_layer.update()
    # two interleaved runs, each against Phong: the gradient texture's w holds one factor, so alternating AO-only
    # and AO + shadows frames would refill it every frame (a user toggling them pays one pass per toggle)
    f12, imgs = {}, {}
    runs_passes = {}
    for cfg in ("ext_shadows", "ext_ao"):
        tex = FAB.addon.render.gpu_util
        t, im = C.interleaved_f12(C.with_twin(["phong", cfg], "phong"), apply, R)
        # the extao textures held after the run (one table; a grid only where F is not in w)
        runs_passes[cfg] = sorted(str(k[0]) for k in tex.cached_keys() if str(k[0]).startswith("extao"))
        imgs.update(im)
        f12.update({(k if k == cfg else f"{k}@{cfg}"): v for k, v in t.items()})
        key = "ext_overhead_f12" if cfg == "ext_shadows" else "ext_ao_overhead_f12"
        res[key] = C.ratio(t, cfg, "phong") - 1.0
        res[f"{key}_noise"] = C.noise(t, cfg, "phong")
        res[f"extao_{cfg}_f12_ms"] = C.med_ms(C.pooled(t, cfg))
        res[f"extao_phong_f12_ms@{cfg}"] = C.med_ms(C.pooled(t, "phong"))
    res["extao_phong_f12_ms"] = res["extao_phong_f12_ms@ext_shadows"]
    for c in CONFIGS:
        H.save_png(imgs[c], OUT / f"extao_overhead_{c}.png")
    apply("ext_shadows")
    d, _v = C.desc_now()
    item = d.volumes[0]
    plain = item.effects["extao"]
    E = FAB.addon.effects.extao
    meta["extao_overhead"] = {"volume": f"torso({n}) {hu.shape[::-1]}", "image": [size, size], "rounds": R,
                              "extao_textures_per_run": runs_passes,
                              "grid_step": E.grid_step(item, plain), "bits": E.bits_for(plain),
                              "boxes": len(E.shadow_boxes(plain)), "radii": E.ao_radii(plain),
                              "f12_ms": {lb: C.ms_list(ts) for lb, ts in f12.items()}}
    C.log(f"extao overhead: AO {res['ext_ao_overhead_f12']:+.3f}, AO + shadows {res['ext_overhead_f12']:+.3f} "
          f"(noise {res['ext_overhead_f12_noise']:.3f}); extao textures held {runs_passes}, grid step "
          f"{meta['extao_overhead']['grid_step']}")
    FAB.addon.cache_writer.wait()  # the import's background write lands in work/ before it goes
    shutil.rmtree(work, ignore_errors=True)


def _tf_edit(res, meta, quick):
    import bpy
    reps = 3 if quick else 5
    out = {}
    for key, n in (("256", 128), ("512", 256)) if quick else (("256", 256), ("512", 512)):
        arr, sp = C.ct_volume((n, n, n))
        work = Path(tempfile.mkdtemp(prefix="fabrica-bench-extao-tf-"))
        aff = np.diag([*sp, 1.0])
        obj, _ = C.volume_scene(arr, aff, work, "ct", "CT_BONE", 512)
        del arr
        _add_sun()
        fs = obj.data.fabrica
        fs.extao.enabled = True
        fs.extao.shadows = True
        H.render()
        H.render()
        edit = H.tf_edit(obj, opacities=(1.1, 1.05))  # never the start value: every edit changes the TF
        E = FAB.addon.effects.extao
        gu = FAB.addon.render.gpu_util

        def table():
            return [k for k in gu.cached_keys() if k[0] == "extao_sat"]
        t_edit, t_same, tables = [], [], []
        for i in range(reps):
            edit(i)
            t_edit.append(H.render()[0])
            tables.append(table())
            t_same.append(H.render()[0])
            if FAB.api.last_render()["uploads"] or table() != tables[-1]:
                raise RuntimeError("the unchanged F12 after a TF edit made textures")
        if len({tuple(k) for t in tables for k in t}) != reps or any(len(t) != 1 for t in tables):
            raise RuntimeError(f"expected {reps} table rebuilds (one table each), got {tables}")
        d, _v = C.desc_now()
        it = d.volumes[0]
        res[f"tf_edit_over_frame_ext_{key}"] = float(np.median(t_edit)) / float(np.median(t_same))
        res[f"tf_edit_over_frame_ext_{key}_noise"] = C.split_noise(t_same)
        res[f"tf_edit_ext_{key}_f12_ms"] = float(np.median(t_edit)) * 1e3
        res[f"tf_unchanged_ext_{key}_f12_ms"] = float(np.median(t_same)) * 1e3
        out[key] = {"n": n, "edit_s": t_edit, "unchanged_s": t_same,
                    "grid_step": E.grid_step(it, it.effects["extao"])}
        C.log(f"extao TF edit {n}^3: {res[f'tf_edit_over_frame_ext_{key}']:.2f}x "
              f"({res[f'tf_edit_ext_{key}_f12_ms']:.0f} / {res[f'tf_unchanged_ext_{key}_f12_ms']:.0f} ms, "
              f"grid step {out[key]['grid_step']})")
        FAB.addon.cache_writer.wait()  # the import's background write lands in work/ before it goes
        bpy.ops.wm.read_homefile(use_empty=True)
        FAB.addon.render.derived.clear()
        shutil.rmtree(work, ignore_errors=True)
    meta["extao_tf_edit"] = out


def run(res, meta, quick):
    _truth(res, meta, quick)
    _overhead(res, meta, quick)
    _tf_edit(res, meta, quick)


def docs(res, meta):
    t = meta.get("extao_truth")
    if not t:
        return []
    g = res.get
    L = ["## Extinction-SAT ambient occlusion and soft shadows (issue 21)",
         f"Accuracy: torso({t['torso']}) with the DSAT report ramp (bone opaque, soft tissue clear), {t['points']} "
         f"random surface voxels, Monte-Carlo truth ({t['rays']} rays; tools/ao_truth.py sphere AO of radius s, "
         "tools/extao_truth.py cone transmittance); the extinction AO is the extension's numpy reference (equal to the "
         "GPU pass, tests/test_extao.py). Overhead: interleaved F12 of Phong / AO / AO + shadows (a sun), "
         f"{meta.get('extao_overhead', {}).get('volume', '')}, {meta.get('extao_overhead', {}).get('image', [''])[0]}^2. "
         "TF edit: the F12 right after a window / ramp / opacity edit (in turn) with AO + shadows on, over an "
         "unchanged F12, on the CT-like bench scan (docs: docs/extao.md).", "",
         "| vicinity | r extinction AO vs MC | MAE | r DSAT vs MC |", "|---|---|---|---|"]
    for r in t["ao"]:
        L.append(f"| {r['size']}^3 | {r['r']:.3f} | {r['mae']:.3f} | {r['r_dsat']:.3f} |")
    L.append("")
    for key, what in (("ext_ao_r_vs_mc_10", "r vs MC, 10^3"), ("ext_ao_r_vs_mc_20", "r vs MC, 20^3"),
                      ("ext_shadow_mae_vs_mc", "shadow MAE vs MC"),
                      ("ext_overhead_f12", "t_AO+shadows / t_Phong - 1, F12"),
                      ("tf_edit_over_frame_ext_256", "TF-edit F12 / unchanged F12, 256^3"),
                      ("tf_edit_over_frame_ext_512", "TF-edit F12 / unchanged F12, 512^3")):
        if key in res:
            L.append(C.verdict_line(key, res, TARGETS, what))
    if "ext_shadow_mae_vs_mc_voxel" in res:
        L.append(f"- `ext_shadow_mae_vs_mc_voxel` (MC through the table's own voxel field) = "
                 f"{C.fmt(g('ext_shadow_mae_vs_mc_voxel'), 3)}; the two truths differ by "
                 f"{C.fmt(g('ext_shadow_mc_post_vs_voxel'), 3)} (pre- vs post-classification).")
    if "ext_ao_overhead_f12" in res:
        L.append(f"- `ext_ao_overhead_f12` (AO only) = {C.fmt(g('ext_ao_overhead_f12'), 3)} (noise "
                 f"{C.fmt(g('ext_ao_overhead_f12_noise'), 3)}); images `out/bench/extao_overhead_*.png`.")
    L.append("")
    return L
