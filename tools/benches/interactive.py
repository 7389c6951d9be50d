"""Bench section: what the user waits for (issue 12). In fresh processes, as a new user would meet it:

- ``tf_edit_over_frame_dsat_<n>``: F12 right after a transfer-function edit (window, ramp, opacity, one each) with
  DSAT on, over an unchanged F12 (medians; interleaved: edit, unchanged, edit, ...);
- ``first_f12_over_warm_512``: the first F12 after importing a 512^3 scan over a warm F12 (shaded DVR, defaults:
  gradients Auto, so the first frame shades on the fly and the second builds the gradient texture);
- ``warm_f12_512_over_precomputed``: in the same process, a warm F12 with the defaults (Auto) over the same frame
  with gradients Precomputed, interleaved with On the Fly (``gradient_gain_512``: on the fly over precomputed, what
  the deferred texture wins back); ``first_f12_precomputed_512_s`` etc.: the first frame with the texture built before
  it (the previous release's Auto at 512^3), and at 256^3 both policies (docs/performance.md: how Auto was decided);
- ``first_frame_rss_over_int16_512``: the process's peak RSS (Blender included: the kernel's VmHWM) over import +
  first frame, over the scan's int16 bytes;
- ``import_first_frame_over_read_512``: import + first F12 of a 512x512x300 CT over nibabel's own load
  (get_fdata float32) + one warm F12;
- ``viewport_idle_redraws``: viewport re-renders caused by a selection change (the real depsgraph updates of
  select / active-object changes through the engine's filter).

Each measurement runs in a child process (``--child KIND ARGS``) so the first frame includes what a fresh Blender
session pays (shader compiles, uploads). Scans: a CT-like int16 NIfTI, body ellipse (soft tissue, fat) with a bone
ring, air outside.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve()
if str(HERE.parents[1]) not in sys.path:  # tools/ (run as a script or as the bench's child process)
    sys.path.insert(0, str(HERE.parents[1]))
from benches import targets  # noqa: E402  (bpy-free)

NAME = "interactive"
TARGETS = targets("""
tf_edit_over_frame_dsat_256      <= 2.0   issue 12: a TF edit with DSAT on, F12
tf_edit_over_frame_dsat_512      <= 2.0   issue 12: a TF edit with DSAT on, F12
first_f12_over_warm_512          <= 3.0   issue 12: first F12 after import / warm F12
warm_f12_512_over_precomputed    <= 1.05  issue 21.5: warm F12 (Auto) / the same with precomputed gradients
first_frame_rss_over_int16_512   <= 8.0   issue 12: peak RSS import + first frame / int16 bytes
import_first_frame_over_read_512 <= 3.0   issue 12: import + first F12 / (nibabel load + warm F12)
viewport_idle_redraws            <= 0.0   issue 12: re-renders for a selection change
""")


def ct_like(shape, seed=0):
    """int16 HU (nz, ny, nx): air -1000, a body ellipse (fat -100 rim, soft tissue 40 with noise), a bone ring
    (1200) inside it; 0.8 x 0.8 x 1.0 mm."""
    nz, ny, nx = shape
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:ny, 0:nx].astype(np.float32)
    u, v = (x - nx / 2) / (0.42 * nx), (y - ny / 2) / (0.32 * ny)
    r = np.sqrt(u * u + v * v)
    sl = np.full((ny, nx), -1000.0, np.float32)
    sl[r < 1.0] = -100.0
    sl[r < 0.93] = 40.0
    ring = (r > 0.55) & (r < 0.62)
    out = np.empty(shape, np.int16)
    for k in range(nz):
        z = abs(k - nz / 2) / (nz / 2)
        s = sl.copy()
        s[ring & (z < 0.9)] = 1200.0
        s += rng.standard_normal(s.shape, dtype=np.float32) * 10.0
        out[k] = np.clip(np.rint(s), -1024, 3071).astype(np.int16)
    return out, (0.8, 0.8, 1.0)


def write_nifti(path, arr, spacing):
    import nibabel as nib
    nz, ny, nx = arr.shape
    aff = np.diag([-spacing[0], -spacing[1], spacing[2], 1.0])
    img = nib.Nifti1Image(arr.transpose(2, 1, 0), aff)
    img.header.set_xyzt_units("mm")
    img.header["descrip"] = b"CT bench phantom"
    nib.save(img, str(path))


# ------------------------------------------------------------------------------------------------ children
GRADIENT_LABELS = {"auto": "AUTO", "precomputed": "PRECOMPUTED", "on_the_fly": "ON_THE_FLY",
                   "after_first": "AFTER_FIRST"}


def child(kind, path, reps, gradients="AUTO", grad_rounds=0):
    sys.path.insert(0, str(HERE.parents[1]))
    import harness as H  # noqa: E402 (installs the extension, imports bpy)
    import bpy
    FAB = H.FAB
    out = {}
    work = tempfile.mkdtemp(prefix="fabrica-bench-int-")
    H.fresh()
    bpy.context.scene.fabrica.gradients = gradients
    if kind in ("first", "import"):
        import gc
        gc.collect()
        H.reset_peak_rss()
        out["rss_start_mib"] = H.peak_rss_mib()
        t0 = time.perf_counter()
        obj, _ = FAB.addon.importer.import_volume(bpy.context, path, fmt="nifti", directory=work, name="ct",
                                                  modality="CT")
        t_imp = time.perf_counter() - t0
        bpy.context.view_layer.update()
        nz, ny, nx = (int(v) for v in list(obj.data["fabrica_dims"])[::-1])
        H.frame_camera(obj, (nz, ny, nx), fill=1.25)
        H.setup_render(512, 512, spv=1.0, jitter=False)
        t1 = time.perf_counter()
        first, _, _ = H.render()
        out["import_s"], out["first_f12_s"] = t_imp, first
        out["import_plus_first_s"] = t_imp + first
        out["peak_rss_mib"] = H.peak_rss_mib()
        R = FAB.addon.render
        item_key = H.scene_desc()[0].volumes[0].key
        out["gradient_texture_after_first"] = R.gpu_util.peek(("gradient", item_key)) is not None
        out["warm_f12_s"] = [H.render()[0] for _ in range(reps)]
        out["gradient_texture_after_warm"] = R.gpu_util.peek(("gradient", item_key)) is not None
        out["peak_rss_warm_mib"] = H.peak_rss_mib()
        out["import_timings"] = obj.data["fabrica_import_seconds"].to_dict()
        del t1
        if grad_rounds > 0:  # warm F12: the defaults (Auto) against Precomputed (+ its twin) and On the Fly
            from benches import common as C
            sc = bpy.context.scene.fabrica
            labels = C.with_twin(["auto", "precomputed", "on_the_fly"], "precomputed")
            times, imgs = C.interleaved_f12(labels, lambda lb: setattr(sc, "gradients", GRADIENT_LABELS[lb]),
                                            grad_rounds)
            sc.gradients = gradients
            out["grad_times_s"] = times
            out["grad_auto_vs_precomputed_max"] = float(np.abs(imgs["auto"] - imgs["precomputed"]).max())
            out["grad_on_the_fly_vs_precomputed_max"] = float(np.abs(imgs["on_the_fly"] - imgs["precomputed"]).max())
            out["grad_on_the_fly_vs_precomputed_mean"] = float(np.abs(imgs["on_the_fly"] - imgs["precomputed"]).mean())
    elif kind == "tf":
        obj, _ = FAB.addon.importer.import_volume(bpy.context, path, fmt="nifti", directory=work, name="ct",
                                                  modality="CT")
        bpy.context.view_layer.update()
        nz, ny, nx = (int(v) for v in list(obj.data["fabrica_dims"])[::-1])
        H.frame_camera(obj, (nz, ny, nx), fill=1.25)
        H.setup_render(512, 512, spv=1.0, jitter=False)
        fs = obj.data.fabrica
        fs.dsat.enabled = True
        H.render()
        H.render()
        edits = []
        edit = H.tf_edit(obj, opacities=(1.1, 1.05))  # never the start value: every edit changes the TF
        t_edit, t_same = [], []
        for i in range(reps):
            edit(i)
            t_edit.append(H.render()[0])
            t_same.append(H.render()[0])
        out["tf_edit_f12_s"], out["unchanged_f12_s"] = t_edit, t_same
        out["dsat_grid_step"] = FAB.addon.effects.dsat.grid_step(
            H.scene_desc()[0].volumes[0], H.scene_desc()[0].volumes[0].effects["dsat"])
        edits.append(0)
    elif kind == "viewport":
        E = FAB.addon.render.engine
        obj, _ = FAB.addon.importer.import_volume(bpy.context, path, fmt="nifti", directory=work, name="ct")
        emp = bpy.data.objects.new("other", None)
        bpy.context.scene.collection.objects.link(emp)
        bpy.context.view_layer.update()
        seen = []
        bpy.app.handlers.depsgraph_update_post.append(lambda sc, dg: seen.append(E.update_summary(dg)))
        redraws = 0
        for i in range(reps):
            seen.clear()
            (obj if i % 2 else emp).select_set(bool(i % 3))
            bpy.context.view_layer.objects.active = emp if i % 2 else obj
            bpy.context.view_layer.update()
            redraws += sum(1 for u in seen if E.viewport_change_matters(u))
        seen.clear()
        obj.data.fabrica.window_center += 10.0
        bpy.context.view_layer.update()
        out["viewport_idle_redraws"] = redraws
        out["redraws_after_a_window_change"] = sum(1 for u in seen if E.viewport_change_matters(u))
    print("RESULT " + json.dumps(out))


def _run_child(kind, path, reps, gradients="AUTO", grad_rounds=0):
    env = dict(os.environ)
    p = subprocess.run([sys.executable, str(HERE), "--child", kind, str(path), str(reps), gradients, str(grad_rounds)],
                       capture_output=True, text=True, env=env, timeout=3000)
    for ln in p.stdout.splitlines():
        if ln.startswith("RESULT "):
            return json.loads(ln[7:])
    raise RuntimeError(f"interactive child {kind} failed ({p.returncode}): {p.stderr[-3000:]}")


def _noise(xs):
    """The run's noise floor for a median: |median of the odd rounds / median of the even rounds - 1|."""
    a, b = xs[0::2], xs[1::2]
    return abs(float(np.median(a)) / float(np.median(b)) - 1.0) if len(a) and len(b) else float("nan")


def _paired(times, num, base):
    """(median over rounds of t_num / t_base, its noise floor): the larger of the baseline's twin read the same way
    (|median of t_base#b / t_base - 1|) and the median's standard error from the per-round ratios' own spread."""
    from benches import common as C
    r = np.asarray(times[num]) / np.asarray(times[base])
    twin = np.asarray(times[base + C.TWIN]) / np.asarray(times[base])
    return float(np.median(r)), max(abs(float(np.median(twin)) - 1.0), C.median_se(r))


def run(res, meta, quick):
    import nibabel as nib
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-interactive-"))
    meta["interactive"] = m = {}
    big = (128, 128, 128) if quick else (512, 512, 512)
    ct = (96, 128, 128) if quick else (300, 512, 512)
    mid = (96, 96, 96) if quick else (256, 256, 256)
    reps = 3 if quick else 7
    files = {}
    for key, shape in (("256", mid), ("512", big), ("ct", ct)):
        arr, sp = ct_like(shape)
        files[key] = work / f"ct_{key}.nii"
        write_nifti(files[key], arr, sp)
        del arr
    # TF edits with DSAT on
    for key in ("256", "512"):
        r = _run_child("tf", files[key], reps)
        e, u = r["tf_edit_f12_s"], r["unchanged_f12_s"]
        res[f"tf_edit_over_frame_dsat_{key}"] = float(np.median(e)) / float(np.median(u))
        res[f"tf_edit_over_frame_dsat_{key}_noise"] = _noise(u)
        res[f"tf_edit_dsat_{key}_f12_ms"] = float(np.median(e)) * 1e3
        res[f"tf_unchanged_dsat_{key}_f12_ms"] = float(np.median(u)) * 1e3
        m[f"tf_{key}"] = r
    # first frame after import, memory; then warm frames: Auto against Precomputed and On the Fly, interleaved
    r = _run_child("first", files["512"], max(5, reps // 2 + 2), "AUTO", reps)
    warm_frames = r["warm_f12_s"][1:]  # the second F12 builds the deferred gradient texture: not a warm frame
    warm = float(np.median(warm_frames))
    res["first_f12_over_warm_512"] = r["first_f12_s"] / warm
    res["first_f12_over_warm_512_noise"] = _noise(warm_frames)
    res["first_f12_512_s"], res["warm_f12_512_ms"] = r["first_f12_s"], warm * 1e3
    res["second_f12_512_s"] = r["warm_f12_s"][0]  # the frame before which the deferred gradients are built
    from benches import common as C
    gt = r["grad_times_s"]
    # per-round ratios (each round renders the variants back to back, so the load other jobs put on the shared
    # cores, which drifts from round to round, cancels in the ratio; the pooled medians are kept beside them)
    for key, num in (("warm_f12_512_over_precomputed", "auto"), ("gradient_gain_512", "on_the_fly")):
        res[key], res[key + "_noise"] = _paired(gt, num, "precomputed")
        res[key + "_pooled"] = C.ratio(gt, num, "precomputed")
    for lb in ("auto", "precomputed", "on_the_fly"):
        res[f"warm_f12_512_{lb}_ms"] = C.med(C.pooled(gt, lb)) * 1e3
    res["warm_f12_512_peak_rss_mib"] = r["peak_rss_warm_mib"]
    int16 = 512 ** 3 * 2 / 2 ** 20 if not quick else np.prod(big) * 2 / 2 ** 20
    res["first_frame_rss_over_int16_512"] = r["peak_rss_mib"] / int16
    res["first_frame_peak_rss_512_mib"] = r["peak_rss_mib"]
    m["first_512"] = r
    # how Auto was decided: the first and warm frames with the texture built before the first frame (Precomputed;
    # the previous release's Auto at any size up to 256^3) and deferred (After the First Frame), at 512^3 and 256^3
    for key, mode in (("512", "PRECOMPUTED"), ("256", "PRECOMPUTED"), ("256", "AFTER_FIRST")):
        rr = _run_child("first", files[key], 3, mode)
        tag = f"{'precomputed' if mode == 'PRECOMPUTED' else 'deferred'}_{key}"
        res[f"first_f12_{tag}_s"] = rr["first_f12_s"]
        res[f"warm_f12_{tag}_ms"] = float(np.median(rr["warm_f12_s"])) * 1e3
        res[f"first_f12_rss_{tag}_mib"] = rr["peak_rss_mib"]
        m[f"first_{tag}"] = rr
    # import + first frame of the CT over nibabel's load + a warm frame
    t_nib = []
    for _ in range(reps):
        t = time.perf_counter()
        nib.load(str(files["ct"]), mmap=False).get_fdata(dtype=np.float32)
        t_nib.append(time.perf_counter() - t)
    r = _run_child("import", files["ct"], 3)
    warm = float(np.median(r["warm_f12_s"]))
    res["import_first_frame_over_read_512"] = r["import_plus_first_s"] / (float(np.median(t_nib)) + warm)
    res["import_first_frame_over_read_512_noise"] = _noise(r["warm_f12_s"])
    res["import_plus_first_ct_s"], res["nib_load_ct_s"] = r["import_plus_first_s"], float(np.median(t_nib))
    m["import_ct"] = r
    r = _run_child("viewport", files["256"], 10)
    res["viewport_idle_redraws"] = float(r["viewport_idle_redraws"])
    m["viewport"] = r
    for f in files.values():
        os.unlink(f)


def docs(res, meta):
    g = res.get
    f = lambda k, nd=2: (f"{g(k):.{nd}f}" if isinstance(g(k), float) else "n/a")  # noqa: E731
    m = meta.get("interactive", {})
    L = ["## What the user waits for (issue 12)",
         "Fresh processes, 512x512 image, shaded DVR, defaults; CT-like int16 NIfTI (body ellipse, bone ring, "
         "0.8 x 0.8 x 1 mm). Each ratio's `_noise` is the spread of its baseline (odd vs even rounds).", "",
         "| key | value | noise | what |", "|---|---|---|---|"]
    rows = [("tf_edit_over_frame_dsat_256", "F12 after a window / ramp / opacity edit with DSAT on, over an unchanged "
             f"F12 ({f('tf_edit_dsat_256_f12_ms', 0)} / {f('tf_unchanged_dsat_256_f12_ms', 0)} ms)"),
            ("tf_edit_over_frame_dsat_512", f"the same at 512^3 ({f('tf_edit_dsat_512_f12_ms', 0)} / "
             f"{f('tf_unchanged_dsat_512_f12_ms', 0)} ms)"),
            ("first_f12_over_warm_512", f"first F12 after importing 512^3 ({f('first_f12_512_s')} s, gradients on the "
             f"fly) over a warm one ({f('warm_f12_512_ms', 0)} ms, the texture; the second F12, which builds it: "
             f"{f('second_f12_512_s')} s)"),
            ("warm_f12_512_over_precomputed", f"warm F12 at 512^3 with the defaults ({f('warm_f12_512_auto_ms', 0)} ms) "
             f"over the same with gradients Precomputed ({f('warm_f12_512_precomputed_ms', 0)} ms), interleaved: the "
             f"median of the per-round ratios (of the pooled medians: {f('warm_f12_512_over_precomputed_pooled')})"),
            ("gradient_gain_512", f"the same frame with gradients On the Fly ({f('warm_f12_512_on_the_fly_ms', 0)} ms) "
             f"over Precomputed: what the texture gives a warm frame (per round; pooled medians: "
             f"{f('gradient_gain_512_pooled')})"),
            ("first_frame_rss_over_int16_512", f"peak RSS of the process over import + first frame "
             f"({f('first_frame_peak_rss_512_mib', 0)} MiB) over the int16 bytes (256 MiB)"),
            ("import_first_frame_over_read_512", f"import + first F12 of a 512x512x300 CT ({f('import_plus_first_ct_s')} "
             f"s) over nibabel's load ({f('nib_load_ct_s')} s) + a warm F12"),
            ("viewport_idle_redraws", "viewport re-renders for 10 selection / active-object changes")]
    for k, what in rows:
        L.append(f"| `{k}` | {f(k)} | {f(k + '_noise')} | {what} |")
    if g("first_f12_precomputed_512_s") is not None:
        L += ["", "Gradient policies (first F12 after import / median warm F12 / peak RSS to the first frame):", "",
              "| volume | texture before the first frame (Precomputed) | after the first frame (deferred) |",
              "|---|---|---|",
              f"| 512^3 | {f('first_f12_precomputed_512_s')} s / {f('warm_f12_precomputed_512_ms', 0)} ms / "
              f"{f('first_f12_rss_precomputed_512_mib', 0)} MiB | {f('first_f12_512_s')} s / "
              f"{f('warm_f12_512_ms', 0)} ms / {f('first_frame_peak_rss_512_mib', 0)} MiB (Auto) |",
              f"| 256^3 | {f('first_f12_precomputed_256_s')} s / {f('warm_f12_precomputed_256_ms', 0)} ms / "
              f"{f('first_f12_rss_precomputed_256_mib', 0)} MiB (Auto) | {f('first_f12_deferred_256_s')} s / "
              f"{f('warm_f12_deferred_256_ms', 0)} ms / {f('first_f12_rss_deferred_256_mib', 0)} MiB |"]
    tf = m.get("tf_512", {})
    if tf:
        L.append("")
        L.append(f"DSAT's occlusion grid step chosen at 512^3: {tf.get('dsat_grid_step')} (Auto; docs/dsat.md).")
    return L + [""]


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        child(sys.argv[2], sys.argv[3], int(sys.argv[4]), *(sys.argv[5:6]), *(int(a) for a in sys.argv[6:7]))
    else:  # standalone: run the section and print its keys
        sys.path.insert(0, str(HERE.parents[1]))
        res, meta = {}, {}
        run(res, meta, "--quick" in sys.argv)
        print(json.dumps(res, indent=1))
        print("\n".join(docs(res, meta)))
