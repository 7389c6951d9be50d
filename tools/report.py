"""Error vs. time report (``make report``; issue 3 item 8): docs/error-vs-time.md and docs/error-vs-time.png.

    FABRICA_ZIP=dist/fabrica-0.1.0-linux_x64.zip .venv/bin/python tools/report.py [--quick] [--only ID[,ID]]

The report is a registry of *sections*. Each section is one function ``fn(ctx) -> Section`` registered with
``@section(id, title, order)``; it renders what it wants through the real engine (``ctx.sweep`` does the usual
"samples/voxel sweep against a converged reference" for any scene set-up) and returns markdown and/or ``rows``.
Rows from every section go into the shared table and the plot. To add a technique (MIP/DeMIP, DSAT/VOM, ...),
add one function at the marked place at the end of this file, e.g.::

    @section("mip", "MIP and DeMIP", order=50)
    def mip(ctx):
        def setup(obj, scene):
            obj.data.fabrica.mode = "MIP"
        rows = ctx.sweep("vessel_tree", technique="MIP", preset="CT_ANGIO", setup=setup)
        return Section(text="MIP of the vessel tree ...", rows=rows)

Every time is a median of >= 5 renders after one warm-up; every error is linear RGB (composited over the black
background), RMSE and max over all pixels and channels, against the same scene at ``REF_SPV`` samples/voxel with
jitter off (converged reference), unless a section says otherwise.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
from vom_timing import post_timer  # noqa: E402
import numpy as np  # noqa: E402

FAB = H.FAB
DOCS = H.ROOT / "docs"
OUT = H.OUT / "report"
OUT.mkdir(parents=True, exist_ok=True)

SPVS = (0.25, 0.5, 1.0, 2.0, 4.0)
REF_SPV = 8.0
SIZES = (256, 512)
PHANTOM_N = 128
REPS = 5


def log(*a):
    print("[report]", *a, flush=True)


# ============================================================================================== registry
@dataclass
class Section:
    text: str = ""                              # markdown body (without the heading)
    rows: list = field(default_factory=list)    # dicts with the ROW_KEYS (see the shared table)
    data: dict = field(default_factory=dict)    # anything JSON-able for out/bench/report/report.json


OTHER_ORDER = 50  # sections with order >= this go into the marked "other techniques" block
ROW_KEYS = ("technique", "phantom", "size", "spv", "f12_ms", "gpu_ms", "rmse", "max_err")
SECTIONS = []  # (order, id, title, fn)


def section(sid, title, order=100):
    def deco(fn):
        SECTIONS.append((order, sid, title, fn))
        return fn
    return deco


# ================================================================================================= context
class Ctx:
    """What a section gets: the installed package, the harness, settings, and the sweep helper."""

    def __init__(self, quick):
        self.quick = quick
        self.fab = FAB
        self.H = H
        self.reps = 3 if quick else REPS
        self.sizes = (128, 256) if quick else SIZES
        self.spvs = SPVS
        self.ref_spv = REF_SPV
        self.n = 64 if quick else PHANTOM_N
        self.only = False
        self.work = Path(tempfile.mkdtemp(prefix="fabrica-report-"))
        self._phantoms = {}

    def phantom(self, name, n=None):
        """(array, affine, modality) of a samples.phantoms generator at size n (cached)."""
        from samples import phantoms
        n = n or self.n
        key = (name, n)
        if key not in self._phantoms:
            out = getattr(phantoms, name)(n)
            arr, aff, meta = out[0], out[-2], out[-1]
            self._phantoms[key] = (arr, aff, meta.get("modality", "OT"))
        return self._phantoms[key]

    def scene(self, phantom, preset=None, n=None, setup=None, size=256, spv=1.0, fill=1.25):
        """A fresh scene: the phantom imported, a framing camera, the FABRICA engine; setup(obj, scene) last."""
        import bpy
        arr, aff, modality = self.phantom(phantom, n)
        H.fresh()
        preset = preset or FAB.addon.tf.preset_for_modality(modality)
        obj = H.add_volume(arr, aff, self.work, name=phantom, preset=preset, modality=modality)
        H.frame_camera(obj, arr.shape, fill=fill)
        H.setup_render(size, size, spv=spv, jitter=False)
        if setup:
            setup(obj, bpy.context.scene)
        bpy.context.view_layer.update()
        return obj

    def gpu_time(self, reps=None):
        """Median seconds of the core (gpu_raycast.render_view of the active camera) inside a GPU context."""
        reps = reps or self.reps

        def fn(dg):
            desc, view = H.scene_desc(dg)
            t, _, _ = H.repeat(lambda: FAB.addon.render.frame.render_view(desc, view), reps, 1)
            return t
        return H.in_gpu_context(fn)

    def sweep(self, phantom, technique="DVR", preset=None, n=None, setup=None, sizes=None, spvs=None,
              ref_spv=None, save_images=True):
        """For each image size: render the reference at ref_spv, then each spv: F12 time, core GPU time,
        RMSE/max against the reference. Returns rows (see ROW_KEYS) plus 'ref_ms'."""
        import bpy
        rows = []
        ref_spv = ref_spv or self.ref_spv
        for size in sizes or self.sizes:
            self.scene(phantom, preset, n, setup, size=size, spv=ref_spv)
            sc = bpy.context.scene
            t_ref, _, ref = H.render()
            if save_images:
                H.save_png(ref, OUT / f"{technique}_{phantom}_{size}_ref.png")
            for spv in spvs or self.spvs:
                sc.fabrica.samples_per_voxel = spv
                f12, _, _, rgba = H.render_times(self.reps, 1)
                gpu = self.gpu_time()
                rmse, mx = H.rmse_max(rgba, ref)
                dd = np.abs(np.asarray(rgba, np.float64)[..., :3] - np.asarray(ref, np.float64)[..., :3])
                if save_images:
                    H.save_png(rgba, OUT / f"{technique}_{phantom}_{size}_spv{spv:g}.png")
                rows.append({"technique": technique, "phantom": f"{phantom}({n or self.n})", "size": size,
                             "spv": spv, "f12_ms": f12 * 1e3, "gpu_ms": gpu * 1e3, "rmse": rmse, "max_err": mx,
                             "ref_spv": ref_spv, "ref_ms": t_ref * 1e3, "mean_abs": float(dd.mean()),
                             "frac_over_1_255": float(np.mean(dd.max(axis=-1) > 1 / 255)),
                             **_bright_stats(dd, ref)})
                log(f"{technique} {phantom} {size}^2 spv {spv:g}: F12 {f12 * 1e3:.0f} ms, core {gpu * 1e3:.0f} ms,"
                    f" RMSE {rmse:.4f}, max {mx:.3f}")
        return rows


BRIGHT = 0.3  # 'structure' pixels: the reference's largest channel above this (vessels, bone; not the background)


def _bright_stats(dd, ref):
    m = np.asarray(ref, np.float64)[..., :3].max(axis=-1) > BRIGHT
    if not m.any():
        return {"rmse_bright": float("nan"), "frac_over_1_255_bright": float("nan"), "bright_frac": 0.0}
    e = dd[m]
    return {"rmse_bright": float(np.sqrt(np.mean(e * e))), "frac_over_1_255_bright": float(np.mean(e.max(axis=-1) > 1 / 255)),
            "bright_frac": float(m.mean())}


def rows_table(rows):
    L = ["| technique | phantom | image | samples/voxel | GPU core (ms) | F12 (ms) | RMSE | max |",
         "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['technique']} | {r['phantom']} | {r['size']}^2 | {r['spv']:g} | {r['gpu_ms']:.0f} | "
                 f"{r['f12_ms']:.0f} | {r['rmse']:.5f} | {r['max_err']:.4f} |")
    return "\n".join(L)


# ======================================================================================== built-in sections
@section("dvr", "DVR: error vs. time over samples per voxel", order=10)
def dvr_section(ctx):
    rows = []
    for ph in ("shepp_logan_3d", "torso"):
        rows += ctx.sweep(ph, technique="DVR", preset="CT_SKIN_BONE")
    text = (f"Shaded DVR (Blinn-Phong, CT Skin + Bone preset, early termination 0.99, empty-space skipping on, "
            f"jitter off) of two {ctx.n}^3-class CT phantoms, perspective camera framing the volume. Reference: "
            f"the same scene at {ctx.ref_spv:g} samples/voxel. **GPU core** = `frame.render_view` (ray march + "
            f"read-back + compositing) inside a GPU-context RenderEngine; **F12** = `bpy.ops.render.render()` "
            f"through the FABRICA engine. Medians of {ctx.reps} after a warm-up.\n\n" + rows_table(rows))
    # the order of convergence, from the 1 -> 2 -> 4 spv errors
    notes = []
    for ph in sorted({r["phantom"] for r in rows}):
        for size in ctx.sizes:
            rr = {r["spv"]: r["rmse"] for r in rows if r["phantom"] == ph and r["size"] == size}
            if rr.get(1.0) and rr.get(4.0) and rr[4.0] > 0:
                notes.append(f"{ph} {size}^2: RMSE falls {rr[1.0] / rr[4.0]:.1f}x from 1 to 4 samples/voxel")
    if notes:
        text += "\n\n" + "; ".join(notes) + " (errors against an 8 spv reference shrink faster than the true error " \
                                            "near 4 spv, because the reference itself is only ~2x finer)."
    return Section(text=text, rows=rows)


@section("reference", "GPU vs. the numpy reference at identical settings", order=20)
def reference_section(ctx):
    """The GPU image against addon.render.reference (float64 numpy, independent of the GLSL), same SceneDesc."""
    n, size, spv = 64, 128, 1.0
    out = []
    for ph in ("shepp_logan_3d", "torso"):
        ctx.scene(ph, "CT_SKIN_BONE", n=n, size=size, spv=spv)
        f12, _, _, rgba = H.render_times(ctx.reps, 1)
        gpu = ctx.gpu_time()
        desc, _ = H.scene_desc()
        t_ref, (ref, _) = H.timed(FAB.addon.render.reference.render, desc)
        rmse, mx = H.rmse_max(rgba, ref)
        d = np.abs(np.asarray(rgba, np.float64)[..., :3] - np.asarray(ref, np.float64)[..., :3])
        out.append({"phantom": f"{ph}({n})", "size": size, "spv": spv, "gpu_ms": gpu * 1e3, "f12_ms": f12 * 1e3,
                    "numpy_ms": t_ref * 1e3, "rmse": rmse, "max_err": mx, "mean_abs": float(d.mean()),
                    "frac_over_1_255": float(np.mean(d.max(axis=-1) > 1 / 255))})
        H.save_png(ref, OUT / f"reference_{ph}_numpy.png")
        H.save_png(rgba, OUT / f"reference_{ph}_gpu.png")
        log(f"reference {ph}: GPU {gpu * 1e3:.0f} ms, numpy {t_ref:.1f} s, RMSE {rmse:.2e}, max {mx:.2e}")
    L = [f"Same SceneDesc (shaded DVR, CT Skin + Bone, jitter off, {spv:g} sample/voxel, {size}x{size}, {n}^3-class "
         "phantoms), GPU through the engine vs. `addon.render.reference.render` (float64 numpy). Errors in linear "
         "RGB; 1/255 = 0.0039.", "",
         "| phantom | image | spv | GPU core (ms) | F12 (ms) | numpy reference (ms) | RMSE | max | mean abs | "
         "pixels > 1/255 |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in out:
        L.append(f"| {r['phantom']} | {r['size']}^2 | {r['spv']:g} | {r['gpu_ms']:.0f} | {r['f12_ms']:.0f} | "
                 f"{r['numpy_ms']:.0f} | {r['rmse']:.2e} | {r['max_err']:.2e} | {r['mean_abs']:.2e} | "
                 f"{100 * r['frac_over_1_255']:.2f} % |")
    return Section(text="\n".join(L), data={"reference": out})


# ================================================================================================ output
def plot(rows, path):
    """Error (RMSE) vs GPU time, log-log, one line per (technique, phantom, image size)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        log("matplotlib missing: installing it into this venv (report only)")
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "matplotlib"], check=False)
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        log(f"no plot: {e}")
        return False
    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=120)
    series = {}
    for r in rows:
        if r["rmse"] > 0 and r["gpu_ms"] > 0:
            series.setdefault((r["technique"], r["phantom"], r["size"]), []).append(r)
    markers = "osD^v<>ph*"
    for i, (key, rs) in enumerate(sorted(series.items())):
        rs = sorted(rs, key=lambda r: r["spv"])
        x = [r["gpu_ms"] for r in rs]
        y = [r["rmse"] for r in rs]
        ax.loglog(x, y, marker=markers[i % len(markers)], label=f"{key[0]} {key[1]} {key[2]}^2")
        for r in rs:
            ax.annotate(f"{r['spv']:g}", (r["gpu_ms"], r["rmse"]), textcoords="offset points", xytext=(4, 4),
                        fontsize=7)
    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter
    ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("GPU core time per frame (ms, llvmpipe)")
    ax.set_ylabel("RMSE vs. converged reference (linear RGB)")
    ax.set_title("Fabrica: error vs. time (labels = samples per voxel)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return True


def write(results, ctx, meta, seconds, only):
    md_path = DOCS / "error-vs-time.md" if not (ctx.quick or only) else OUT / "error-vs-time.md"
    png_path = md_path.with_suffix(".png")
    rows = [r for _, _, _, s in results for r in s.rows]
    have_plot = plot(rows, png_path) if rows else False
    L = ["# Error vs. time", "",
         f"Generated by `make report` (`tools/report.py`) on {meta['date']} in {seconds:.0f} s. Machine: "
         + H.machine_text(meta["machine"], meta["gpu"]) + "; other jobs shared the cores, so absolute times are "
         "noisy.", "",
         "Method: every time is a median of repeated frames after one warm-up; every error is linear RGB over the "
         f"black background (RMSE and max over all pixels and channels) against the same scene at "
         f"{ctx.ref_spv:g} samples/voxel with jitter off, unless a section says otherwise. Images: "
         "`out/bench/report/`.", ""]
    if have_plot:
        L += [f"![error vs time]({png_path.name})", ""]
    def emit(sel):
        out = []
        for order, sid, title, s in results:
            if sel(order):
                out += [f"<!-- section:{sid} -->", f"## {title}", "", s.text.strip(), f"<!-- /section:{sid} -->", ""]
        return out
    L += emit(lambda o: o < OTHER_ORDER)
    L += ["<!-- BEGIN other techniques -->",
          "## Other techniques (MIP/DeMIP, DSAT/VOM, ...)", "",
          "Each technique adds one `@section(id, title, order>=50)` function at the marked place at the end of "
          "`tools/report.py` (see its docstring); its text appears here and its rows join the table below and "
          "the plot.", ""]
    L += emit(lambda o: o >= OTHER_ORDER) or ["_No technique sections registered yet._", ""]
    L += ["<!-- END other techniques -->", "", "## All rows", "", rows_table(rows), ""]
    md_path.write_text("\n".join(L) + "\n")
    (OUT / "report.json").write_text(json.dumps({"meta": meta, "sections": {
        sid: {"rows": s.rows, "data": s.data} for _, sid, _, s in results}}, indent=1, default=float))
    log(f"wrote {md_path}" + (f" and {png_path}" if have_plot else " (no plot)"))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small sizes, fewer repetitions (checks the script)")
    ap.add_argument("--only", help="comma-separated section ids (writes to out/bench/report/)")
    a = ap.parse_args()
    t0 = time.time()
    ctx = Ctx(a.quick)
    meta = {"machine": H.machine_info(), "gpu": H.gpu_info(), "date": time.strftime("%Y-%m-%d %H:%M"),
            "quick": a.quick, "ref_spv": ctx.ref_spv, "spvs": list(ctx.spvs), "sizes": list(ctx.sizes),
            "phantom_n": ctx.n}
    only = set(a.only.split(",")) if a.only else None
    ctx.only = bool(only)
    results = []
    for order, sid, title, fn in sorted(SECTIONS, key=lambda s: (s[0], s[1])):
        if only and sid not in only:
            continue
        log(f"section {sid}: {title}")
        ts = time.time()
        try:
            s = fn(ctx)
        except Exception as e:  # noqa: BLE001 - one broken section must not hide the others
            import traceback
            traceback.print_exc()
            s = Section(text=f"**This section failed:** `{type(e).__name__}: {e}`")
        s.data.setdefault("seconds", round(time.time() - ts, 1))
        results.append((order, sid, title, s))
    write(results, ctx, meta, time.time() - t0, only)


# ===================================================================== add technique sections below this line
# (one @section(id, title, order>=50) function each; self-contained; use ctx.sweep / ctx.scene / ctx.gpu_time)


set_ramp = H.helpers.set_ramp  # the tests' implementation
import ao_truth  # noqa: E402  (DSAT ground truth and its error report: tool-only, outside the extension)

ao_truth.bind(FAB)


def _desc_in_gpu():
    return H.in_gpu_context(lambda dg: H.scene_desc(dg))


@section("mip", "MIP and DeMIP: error vs. time; does MIP converge at 1 sample/voxel?", order=50)
def mip_section(ctx):
    def setup_mode(mode):
        def setup(obj, scene):
            obj.data.fabrica.mode = mode
        return setup
    rows = []
    rows += ctx.sweep("vessel_tree", technique="MIP", preset="CT_ANGIO", setup=setup_mode("MIP"))
    rows += ctx.sweep("vessel_tree", technique="DeMIP", preset="CT_ANGIO", setup=setup_mode("DEMIP"))
    big = ctx.sizes[-1]
    dvr = ctx.sweep("vessel_tree", technique="DVR", preset="CT_ANGIO", sizes=(big,))  # same volume, for comparison
    rows += dvr
    n = ctx.n
    text = (f"The vessel phantom `vessel_tree({n})` (two interleaved Gaussian-profile vessel trees, thinnest "
            f"branches ~1-2 voxels across at this size, 40 HU tissue with 8 HU noise), preset CT Angiography "
            f"(window -100 .. 800 HU), grey MIP and DeMIP (d_w 0.15, material threshold 0.1) with jitter off, and "
            f"for comparison shaded DVR of the same volume and TF at {big}^2. Reference: the same scene at "
            f"{ctx.ref_spv:g} samples/voxel. Columns as in the DVR section, plus the mean |error| and the fraction "
            f"of pixels whose largest channel error exceeds 1/255 (one 8-bit step); 'structure pixels' = where the "
            f"reference's largest channel exceeds {BRIGHT:g} (the vessels; MIP's grey background box of noisy 40 HU "
            "tissue is excluded there).\n\n")
    L = ["| technique | image | samples/voxel | GPU core (ms) | F12 (ms) | RMSE | RMSE x 255 | max | mean abs | "
         f"pixels > 1/255 | RMSE x 255, structure pixels | structure pixels > 1/255 |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['technique']} | {r['size']}^2 | {r['spv']:g} | {r['gpu_ms']:.0f} | {r['f12_ms']:.0f} | "
                 f"{r['rmse']:.5f} | {r['rmse'] * 255:.2f} | {r['max_err']:.4f} | {r['mean_abs']:.5f} | "
                 f"{100 * r['frac_over_1_255']:.2f} % | {r['rmse_bright'] * 255:.2f} | "
                 f"{100 * r['frac_over_1_255_bright']:.2f} % |")
    text += "\n".join(L)

    def get(tech, size, spv):
        return next((r for r in rows if r["technique"] == tech and r["size"] == size and r["spv"] == spv), None)
    m1, m2, m4 = get("MIP", big, 1.0), get("MIP", big, 2.0), get("MIP", big, 4.0)
    d1, e1 = get("DVR", big, 1.0), get("DeMIP", big, 1.0)
    verdict = {}
    if m1 and d1:
        conv = m1["rmse"] * 255 <= 1.0 and m1["frac_over_1_255"] <= 0.01
        verdict = {"mip_converged_at_1spv": bool(conv), "mip_rmse_1spv": m1["rmse"], "dvr_rmse_1spv": d1["rmse"],
                   "mip_frac_over_1_255_1spv": m1["frac_over_1_255"], "dvr_frac_over_1_255_1spv": d1["frac_over_1_255"]}
        ans = "**Yes**" if conv else "**No, not by this measure**"
        text += (f"\n\n**Does MIP converge at 1 sample/voxel (the thesis's claim)?** {ans}. Criterion used here: "
                 f"against the {ctx.ref_spv:g} spv reference, RMSE <= 1/255 and at most 1 % of the pixels off by more "
                 f"than one 8-bit step. At {big}^2 and 1 spv MIP has RMSE {m1['rmse']:.5f} ({m1['rmse'] * 255:.2f}/255), "
                 f"max {m1['max_err']:.3f}, {100 * m1['frac_over_1_255']:.2f} % of the pixels off by > 1/255; shaded DVR "
                 f"of the same volume and TF at 1 spv: RMSE {d1['rmse']:.5f} ({d1['rmse'] * 255:.2f}/255), max "
                 f"{d1['max_err']:.3f}, {100 * d1['frac_over_1_255']:.2f} % of the pixels "
                 f"(ratio DVR / MIP RMSE {d1['rmse'] / max(m1['rmse'], 1e-12):.2f})")
        if e1:
            text += (f"; DeMIP at 1 spv: RMSE {e1['rmse']:.5f}, {100 * e1['frac_over_1_255']:.2f} % of the pixels "
                     "(its stored depth is quantised to the sample positions, so it converges like MIP plus a depth "
                     "term)")
        text += "."
        if m2 and m4:
            text += (f" MIP's RMSE from 1 to 2 to 4 spv: {m1['rmse']:.5f} -> {m2['rmse']:.5f} -> {m4['rmse']:.5f} "
                     f"({m1['rmse'] / max(m2['rmse'], 1e-12):.1f}x and {m2['rmse'] / max(m4['rmse'], 1e-12):.1f}x per "
                     "doubling). ")
        text += (f"On the structure pixels alone (the vessels) MIP at 1 spv has RMSE {m1['rmse_bright'] * 255:.2f}/255 "
                 f"and {100 * m1['frac_over_1_255_bright']:.2f} % of them off by > 1/255 (DVR: "
                 f"{d1['rmse_bright'] * 255:.2f}/255, {100 * d1['frac_over_1_255_bright']:.2f} %). "
                 "What limits MIP: its result is one sample (the maximum), so undersampling costs the gap between the "
                 "true maximum of the trilinear signal along the ray and the largest sample taken. "
                 + ("Here that error sits on the vessels (structure-pixel RMSE above the whole-image RMSE): the "
                    "thinnest branches are only about a voxel wide, so their peak often falls between samples."
                    if m1["rmse_bright"] > m1["rmse"] else
                    "Here most of the error is outside the vessels: over noisy tissue the maximum of the noise grows "
                    "with the number of samples per ray, so the grey background keeps changing as the step shrinks.")
                 + f" Conclusion: on this phantom MIP at 1 spv is about as far from its converged image as DVR at 1 spv "
                 f"(RMSE ratio {d1['rmse'] / max(m1['rmse'], 1e-12):.2f}); it falls below 1 % of the pixels off by "
                 "> 1/255 only at " + (next((f"{r['spv']:g}" for r in rows if r["technique"] == "MIP" and r["size"] == big
                                             and r["frac_over_1_255"] <= 0.01), "more than 4") + " spv."))
    return Section(text=text, rows=rows, data={"mip_convergence": verdict})


def _surface_pixels(cov, count, seed=0):
    idx = np.argwhere(cov > 0)
    rng = np.random.default_rng(seed)
    if len(idx) > count:
        idx = idx[rng.choice(len(idx), count, replace=False)]
    return idx


def _pearson(a, b):
    return float(np.corrcoef(a, b)[0, 1]) if np.std(a) > 0 and np.std(b) > 0 else float("nan")


@section("ao", "Ambient occlusion against Monte-Carlo ground truth: DSAT and VOM", order=60)
def ao_section(ctx):
    import bpy
    T = ao_truth
    V = FAB.addon.effects.vom
    gr = FAB.addon.render.gpu_raycast
    ref = FAB.addon.render.reference
    n = ctx.n
    size = 256 if ctx.quick else 512
    sizes = (5, 10, 20, 40)
    points, rays = (600, 32) if ctx.quick else (1500, 64)

    def setup(obj, scene):
        set_ramp(obj, T.REPORT_RAMP, T.REPORT_WINDOW)
    obj = ctx.scene("torso", preset="CT_SKIN_BONE", setup=setup, size=size, spv=1.0)
    scene = bpy.context.scene
    ds, vo = obj.data.fabrica.dsat, scene.fabrica.vom

    # ---------- DSAT: error at surface voxels (numpy model, exactly what the GPU computes) + GPU frame time
    desc, view = _desc_in_gpu()
    item = desc.volumes[0]
    t = time.perf_counter()
    drows = T.ao_report(item, sizes=sizes, points=points, rays=rays)
    t_report = time.perf_counter() - t
    base_ms = ctx.gpu_time() * 1e3
    for r in drows:
        ds.enabled = True
        ds.size = r["size"]
        ds.vicinity = "OCTANTS" if r["boxes"] == 8 else "BOX"
        r["gpu_ms"] = ctx.gpu_time() * 1e3
        r["overhead"] = r["gpu_ms"] / base_ms - 1.0
        log(f"DSAT {r['size']} {r['boxes']} box(es): MAE vs mean-opacity {r['mae_mean_opacity']:.3f}, vs sphere AO "
            f"{r['mae_sphere']:.3f} (r {r['r_sphere']:.2f}); frame {r['gpu_ms']:.0f} ms")
    ds.enabled = False
    base2_ms = ctx.gpu_time() * 1e3

    # ---------- VOM: per-pixel darkening (numpy reference) vs Monte-Carlo AO of the pixel's first-hit point
    vo.enabled, vo.ao, vo.halo_external, vo.halo_internal = True, True, False, False
    vo.color_vic = (0.0, 0.0, 0.0)

    def pass1(dg):
        d, v = H.scene_desc(dg)
        ex = {}
        gr.render_item(d.volumes[0], v, d.settings, extras=ex)
        return d, v, ex
    vdesc, vview, ex = H.in_gpu_context(pass1)
    vitem = vdesc.volumes[0]
    # the reference maps from the GPU's own pass-1 output (vom_maps reads a frame's layers' outputs)
    layer = ref.RefLayer(vitem, None, None, ex)
    maps = V.vom_maps(ref.RefFrame(vdesc, vview, [layer], [0]), V.plain(vo))
    pix = _surface_pixels(maps["cov"], points)
    o, dirn, dlen, _, _ = ref.ray_geometry(vitem, vview)
    z = maps["z"][pix[:, 0], pix[:, 1]]
    P = o[pix[:, 0], pix[:, 1]] + (z * dlen[pix[:, 0], pix[:, 1]])[:, None] * dirn[pix[:, 0], pix[:, 1]]  # x y z
    rays_ = FAB.addon.render.desc.rays_for(vview, vitem.index_to_world)
    # index-space size of one pixel at each point's depth (perspective: z * |D_x| * 2 / W)
    px_vox = z * np.linalg.norm(np.asarray(rays_.Dx)) * 2.0 / vview.width if not rays_.ortho else \
        np.full(len(z), np.linalg.norm(np.asarray(rays_.Ox)) * 2.0 / vview.width)
    white = np.ones(maps["dq"].shape + (4,))
    # a second truth without VOM's implicit depth limit: hemisphere AO with rays out to the volume's extent (VOM
    # compares depths in screen space, so an occluder far in front still darkens; a radius-limited AO misses it)
    far_r = float(max(vitem.array.shape))
    t = time.perf_counter()
    truth_far = T.sphere_ao_truth(vitem, P[:, ::-1], far_r, rays=rays, step=1.0, hemisphere=True)
    t_far = time.perf_counter() - t
    vrows = []
    for s in sizes:
        plain = dict(V.DEFAULTS, size=(s, s), ao=True, halo_external=False, halo_internal=False,
                     color_vic=(0.0, 0.0, 0.0))
        t = time.perf_counter()
        out = V.apply_numpy(white, maps["dq"], maps["cov"], plain)
        t_np = time.perf_counter() - t
        dark = 1.0 - out[pix[:, 0], pix[:, 1], 0]
        radius = max(1.0, float(np.median(px_vox)) * (s // 2))
        t = time.perf_counter()
        truth = T.sphere_ao_truth(vitem, P[:, ::-1], radius, rays=rays, hemisphere=True)
        t_mc = time.perf_counter() - t
        vo.size = (s, s)
        with post_timer(FAB) as vom_runs:
            gpu_ms = ctx.gpu_time() * 1e3
        vrows.append({"size": s, "half_size": s // 2, "radius_vox": radius, "points": len(pix),
                      "mae": float(np.abs(dark - truth).mean()), "max": float(np.abs(dark - truth).max()),
                      "r": _pearson(dark, truth), "mean_dark": float(dark.mean()), "mean_truth": float(truth.mean()),
                      "mae_far": float(np.abs(dark - truth_far).mean()), "r_far": _pearson(dark, truth_far),
                      "numpy_ms": t_np * 1e3, "mc_ms_per_1k": t_mc * 1e3 / len(pix) * 1000, "gpu_ms": gpu_ms,
                      "overhead": gpu_ms / base2_ms - 1.0, "post_ms": (vom_runs[-1]["total"] if vom_runs else float("nan")) * 1e3})
        log(f"VOM {s}px (~{radius:.1f} voxels): MAE {vrows[-1]['mae']:.3f}, r {vrows[-1]['r']:.2f}; frame {gpu_ms:.0f} ms")
    vo.enabled = False
    a_lo, a_hi = T.REPORT_WINDOW

    L = [f"Torso phantom `torso({n})` {item.array.shape[::-1]}, the DSAT report ramp over {a_lo:g} .. {a_hi:g} HU "
         "(soft tissue transparent, contrast blood translucent, bone opaque), "
         f"{size}x{size}, 1 sample/voxel, jitter off. Ground truth (`tools/ao_truth.py`, seeded): "
         f"`sphere_ao_truth`, Monte-Carlo ambient occlusion = 1 - mean transmittance of {rays} rays marched through "
         "the trilinear density with the ray caster's TF and opacity correction (full sphere of radius s around a "
         "surface voxel for DSAT, which is what its box measures; cosine-weighted outward hemisphere for the VOM "
         "comparison), and `mean_opacity_truth`, the exact mean of the voxels' own TF opacities over DSAT's box "
         "(what averaging densities approximates). **frame** = `frame.render_view` (GPU core) with the effect, "
         f"median of {ctx.reps}; **overhead** against the same scene without it ({base_ms:.0f} ms; again after the "
         f"DSAT runs: {base2_ms:.0f} ms). These overheads are single medians per row, not interleaved, so on this shared "
         "machine they carry the noise of minutes apart (a negative overhead is noise); the interleaved frame-overhead "
         "measurement is in `docs/bench.md` (`dsat_overhead`, `vom_overhead`).", "",
         f"### DSAT (8 octant sub-boxes vs 1 box), {drows[0]['points']} random surface voxels", "",
         "| vicinity | s | boxes | bits | MAE vs mean-opacity truth | max | MAE vs MC sphere AO | r vs MC sphere | "
         "r vs MC hemisphere | DSAT numpy ms / 1k pts | table build (s) | MC truth ms / 1k pts | frame (ms) | overhead |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in drows:
        L.append(f"| {r['size']}^3 | {r['half_size']} | {r['boxes']} | {r['bits']} | {r['mae_mean_opacity']:.4f} | "
                 f"{r['max_mean_opacity']:.3f} | {r['mae_sphere']:.4f} | {r['r_sphere']:.3f} | "
                 f"{r['r_hemisphere']:.3f} | {r['ms_dsat_per_1k']:.1f} | {r['s_build']:.3f} | "
                 f"{r['ms_truth_sphere_per_1k']:.0f} | {r['gpu_ms']:.0f} | {r['overhead']:+.0%} |")
    best = min(drows, key=lambda r: r["mae_mean_opacity"])
    oct_win = [r["size"] for r in drows if r["boxes"] == 8 and
               r["mae_mean_opacity"] < next(q["mae_mean_opacity"] for q in drows if q["size"] == r["size"] and q["boxes"] == 1)]
    L += ["", f"Reading: the lowest error against the mean-opacity truth is vicinity {best['size']}^3 with "
          f"{best['boxes']} box(es) (MAE {best['mae_mean_opacity']:.3f}); 8 sub-boxes beat 1 box at "
          f"{', '.join(f'{s}^3' for s in oct_win) or 'no size'}. 'r' = Pearson correlation over the points (nan: DSAT "
          "is constant there, e.g. 0 everywhere). DSAT takes the TF opacity of the *mean density* of a box; with a "
          "bone TF the mean density of a large box is soft tissue, whose opacity is 0, so large vicinities report "
          "almost no occlusion although the Monte-Carlo rays do hit bone: that model error, not quantisation "
          "(exact 16-bit sums, step in the 'bits' column's data units), dominates the large-vicinity rows. The "
          "numpy DSAT time is per 1000 points; on the GPU DSAT runs at every opaque sample of every ray, hence the "
          "frame overhead.", "",
          f"### VOM (screen space), {vrows[0]['points']} random covered pixels", "",
          "VOM darkens a pixel by how much nearer its screen-space vicinity is (`dark = smoothstep(0, 0.99, "
          "(avg - d) x factor_vic)`, factor_vic = 2). The per-pixel darkening is taken from VOM's numpy reference "
          "(`vom.apply_numpy` on a white image with AO colour black, from the maps of a real GPU pass 1) and compared "
          "with the Monte-Carlo hemisphere AO of the point that pixel's VOM depth refers to (the first sample where "
          "the accumulated opacity reaches 0.95), with the radius = the vicinity half-size in pixels converted to "
          "voxels at the points' depth (median). VOM is not calibrated to AO, so read both MAE (calibration) and "
          "r (does it darken the right pixels).", "",
          "| vicinity (px) | half-size | ~ radius (voxels) | MAE vs MC hemisphere AO (that radius) | max | r | "
          f"MAE vs MC hemisphere AO, radius {far_r:.0f} | r | mean VOM dark | mean MC AO (radius / {far_r:.0f}) | "
          "VOM numpy (ms, whole image) | MC truth ms / 1k pts | frame (ms) | overhead | post pass (ms) |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in vrows:
        L.append(f"| {r['size']} x {r['size']} | {r['half_size']} | {r['radius_vox']:.1f} | {r['mae']:.4f} | "
                 f"{r['max']:.3f} | {r['r']:.3f} | {r['mae_far']:.4f} | {r['r_far']:.3f} | {r['mean_dark']:.3f} | "
                 f"{r['mean_truth']:.3f} / {float(truth_far.mean()):.3f} | {r['numpy_ms']:.0f} | "
                 f"{r['mc_ms_per_1k']:.0f} | {r['gpu_ms']:.0f} | {r['overhead']:+.0%} | {r['post_ms']:.0f} |")
    rs = [r["r"] for r in vrows if np.isfinite(r["r"])]
    L += ["", f"Reading: VOM's darkening {'correlates' if rs and max(rs) > 0.3 else 'does not correlate well'} with "
          f"the radius-limited Monte-Carlo AO (r {min(rs) if rs else float('nan'):.2f} .. "
          f"{max(rs) if rs else float('nan'):.2f}) and r {min(r['r_far'] for r in vrows):.2f} .. "
          f"{max(r['r_far'] for r in vrows):.2f} with the long-radius AO. VOM compares depths only: a pixel is darkened "
          "when its screen-space neighbours are nearer, however far in front they are (here: spine and organs seen "
          "between ribs), and a convex front surface is never darkened, while 3D AO measures the occluding "
          "material around the point within the radius. So VOM is a depth-discontinuity cue, not an estimate of "
          f"AO; the MAE rows show it is also not calibrated to AO's scale. MC truth with radius {far_r:.0f}: "
          f"{t_far * 1e3 / len(pix) * 1000:.0f} ms / 1k pts."]
    L += ["", "Plot: `ao-error-vs-time.png` (MAE against the Monte-Carlo truth vs frame time; DSAT against the full-"
          "sphere AO, VOM against the hemisphere AO), next to this file.", "",
          "![AO error vs time](ao-error-vs-time.png)"]
    data = {"dsat": drows, "vom": vrows, "base_ms": base_ms, "base2_ms": base2_ms, "dsat_report_s": t_report}
    ao_plot(drows, vrows, (OUT if (ctx.quick or ctx.only) else DOCS) / "ao-error-vs-time.png")
    return Section(text="\n".join(L), data=data)


def ao_plot(drows, vrows, path):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        log(f"no AO plot: {e}")
        return
    fig, ax = plt.subplots(figsize=(7.5, 5), dpi=120)
    for boxes, mk in ((1, "s"), (8, "o")):
        rs = [r for r in drows if r["boxes"] == boxes]
        ax.plot([r["gpu_ms"] for r in rs], [r["mae_sphere"] for r in rs], marker=mk,
                label=f"DSAT {boxes} box{'es' if boxes > 1 else ''} vs MC sphere AO")
        for r in rs:
            ax.annotate(f"{r['size']}", (r["gpu_ms"], r["mae_sphere"]), textcoords="offset points", xytext=(4, 4),
                        fontsize=7)
    ax.plot([r["gpu_ms"] for r in vrows], [r["mae"] for r in vrows], marker="D", label="VOM vs MC hemisphere AO")
    for r in vrows:
        ax.annotate(f"{r['size']}px", (r["gpu_ms"], r["mae"]), textcoords="offset points", xytext=(4, -10), fontsize=7)
    ax.set_xlabel("frame time with the effect, frame.render_view (ms, llvmpipe)")
    ax.set_ylabel("MAE vs Monte-Carlo AO (0..1)")
    ax.set_title("Ambient occlusion: error vs. time (labels = vicinity)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)



def _subreport(args, md_path, ctx):
    """Run one of the stand-alone report scripts in its own process (a fresh Blender session: no texture or
    derived-data cache shared with the sections above) and return its markdown."""
    env = dict(os.environ)
    r = subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{Path(args[0]).name} failed (exit {r.returncode}): {r.stderr.strip()[-600:]}")
    return Path(md_path).read_text()


@section("unsharp", "Volumetric unsharp masking: the hierarchy level against the exact sliding box mean", order=70)
def unsharp_section(ctx):
    here = Path(__file__).resolve().parent
    md = _subreport([str(here / "report_unsharp.py")] + (["--quick"] if ctx.quick else []),
                    H.ROOT / "out" / "report_unsharp.md", ctx)
    return Section(text="Generated by `tools/report_unsharp.py` in its own process; the model and the guards are "
                        "in `docs/unsharp.md`.\n\n" + md)


@section("dsat_grid", "DSAT occlusion grid: what a TF edit costs and what a coarser grid gives up", order=65)
def dsat_grid_section(ctx):
    here = Path(__file__).resolve().parent
    out = H.ROOT / "out" / "report_dsat_grid.md"
    md = _subreport([str(here / "report_dsat_grid.py"), "--n", "128" if ctx.quick else "256",
                     "--reps", "3" if ctx.quick else "5", "--out", str(out)], out, ctx)
    return Section(text="Generated by `tools/report_dsat_grid.py` in its own process (see `docs/dsat.md`).\n\n" + md)



import extao_truth  # noqa: E402  (extinction AO / shadow truth: tool-only)

extao_truth.bind(FAB)


@section("extao", "Extinction-SAT ambient occlusion and soft shadows against Monte-Carlo truth (issue 21)", order=62)
def extao_section(ctx):
    """Extinction AO (nested-shell octants) and DSAT vs MC sphere AO, per vicinity, on the torso phantom and on the
    MNI T1 template (a real MRI); the cone-of-boxes shadow vs MC cone transmittance per softness; frame times."""
    import bpy
    import mni
    X = extao_truth
    T = ao_truth
    E = FAB.addon.effects.extao
    sizes = (5, 10, 20, 40)
    points, rays = (400, 32) if ctx.quick else (1500, 64)
    img = 256 if ctx.quick else 512
    light = (0.45, -0.55, 0.7)
    subjects = []

    def torso_setup(obj, scene):
        set_ramp(obj, T.REPORT_RAMP, T.REPORT_WINDOW)
    obj = ctx.scene("torso", preset="CT_SKIN_BONE", setup=torso_setup, size=img, spv=1.0)
    subjects.append((f"torso({ctx.n})", obj))
    results = {}

    def measure(name, obj):
        e = obj.data.fabrica.extao
        desc, _view = _desc_in_gpu()
        item = desc.volumes[0]
        t = time.perf_counter()
        arows = X.ao_rows(item, sizes=sizes, points=points, rays=rays)
        srows = []
        for soft in (4.0, 8.0, 16.0):
            srows += X.shadow_rows(item, sizes=(16,), points=min(points, 600), rays=2 * rays, light=light,
                                   softness=soft, length=64)
        t_truth = time.perf_counter() - t
        base = ctx.gpu_time() * 1e3
        sun = bpy.data.objects.new("report sun", bpy.data.lights.new("report sun", "SUN"))
        bpy.context.scene.collection.objects.link(sun)
        sun.rotation_euler = Matrix_to_euler(light)
        for r in arows:
            e.enabled, e.size, e.shadows = True, r["size"], False
            r["gpu_ms"] = ctx.gpu_time() * 1e3
            e.shadows = True
            r["gpu_ms_shadows"] = ctx.gpu_time() * 1e3
            r["base_ms"] = base
            e.enabled = False
            log(f"extao {name} {r['size']}^3: r {r['r']:.3f} (DSAT {r['r_dsat']:.3f}), MAE {r['mae']:.3f}; "
                f"frame {r['gpu_ms']:.0f} / {r['gpu_ms_shadows']:.0f} ms (Phong {base:.0f})")
        for r in srows:
            log(f"extao {name} shadow softness {r['softness']:g}: MAE {r['mae']:.3f}, r {r['r']:.3f}")
        results[name] = {"ao": arows, "shadow": srows, "truth_s": t_truth, "shape": item.array.shape[::-1]}

    measure(subjects[0][0], obj)
    H.fresh()
    t1 = mni.mni_paths()["t1"]
    obj, _w = FAB.addon.importer.import_volume(bpy.context, t1, modality="MR", preset="MRI_T1_HEAD", name="MNI T1",
                                               directory=str(ctx.work))
    bpy.context.view_layer.update()
    shape = tuple(int(v) for v in obj.data["fabrica_dims"])[::-1]
    H.frame_camera(obj, shape, fill=1.25)
    H.setup_render(img, img, spv=1.0, jitter=False)
    measure("MNI T1", obj)

    L = ["Extinction AO (`addon/effects/extao.py`, docs/extao.md): the octants' nested shells (radii s/4, s/2, s) "
         "of the TF's extinction coefficient from an exact integer SAT; occ = mean over the 8 octants of "
         "1 - exp(-optical depth). Values: the extension's numpy reference at random surface voxels (equal to the GPU "
         "pass to float16 rounding, tests/test_extao.py). Truth: `ao_truth.sphere_ao_truth` (Monte-Carlo sphere AO "
         f"of radius s, {rays} rays, as the DSAT rows above) at the same voxels; DSAT's 8 octants beside it. "
         "**frame** = `frame.render_view` with AO / AO + soft shadows (a sun), median of "
         f"{ctx.reps}, {img}^2, against Phong (not interleaved: noisy; the interleaved F12 overhead is "
         "`ext_overhead_f12` in docs/bench.md). Shadows: the near ray (post-classified density, up to 4.5 voxels "
         "out) + the cone of boxes toward the sun against `extao_truth.cone_transmittance_truth` (Monte-Carlo "
         f"transmittance of {2 * rays} rays uniform in the same cone, physical opacity correction, the same start "
         "(half a voxel out) and length (64 voxels)) through the ray caster's post-classified field (TF of the "
         "trilinear density: **MAE**) and through the table's own field (each voxel's classified extinction, "
         "trilinear: **MAE voxel field**); the shadow does not depend on the AO vicinity, its rows are per cone "
         "softness.", ""]
    for name, res in results.items():
        a_rows, s_rows = res["ao"], res["shadow"]
        L += [f"### {name} {tuple(res['shape'])}, {a_rows[0]['points']} surface voxels", "",
              "| vicinity | bits | r extinction AO vs MC | MAE | max | r DSAT vs MC | mean occ / MC | numpy ms / 1k pts "
              "| MC ms / 1k pts | frame AO (ms) | frame AO + shadows (ms) | Phong (ms) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in a_rows:
            L.append(f"| {r['size']}^3 | {r['bits']} | {r['r']:.3f} | {r['mae']:.3f} | {r['max']:.3f} | "
                     f"{r['r_dsat']:.3f} | {r['mean_occ']:.3f} / {r['mean_truth']:.3f} | {r['numpy_ms_per_1k']:.1f} | "
                     f"{r['mc_ms_per_1k']:.0f} | {r['gpu_ms']:.0f} | {r['gpu_ms_shadows']:.0f} | {r['base_ms']:.0f} |")
        L += ["", "| shadow softness | near samples + boxes | MAE vs MC cone transmittance | max | r | mean T / MC "
              "| MAE voxel field | numpy ms / 1k pts | MC ms / 1k pts |", "|---|---|---|---|---|---|---|---|---|"]
        for r in s_rows:
            L.append(f"| {r['softness']:g} deg | {r['near']} + {r['boxes']} | {r['mae']:.3f} | {r['max']:.3f} | "
                     f"{r['r']:.3f} | {r['mean_T']:.3f} / {r['mean_truth']:.3f} | {r['mae_voxel']:.3f} | "
                     f"{r['numpy_ms_per_1k']:.1f} | {r['mc_ms_per_1k']:.0f} |")
        L.append("")
    L += ["Reading: summing extinction keeps the correlation with the Monte-Carlo AO where DSAT's opacity of the "
          "mean density loses it (a large box's mean density is transparent tissue). The shadow's remaining error "
          "is the boxes' pre-classified field (each voxel's own extinction) against the picture's post-classified "
          "one; Jensen's exp(-mean) vs mean(exp) is small (0.017 on the torso); the near part, where the cone is "
          "narrower than a voxel, samples the post-classified density itself (docs/extao.md)."]
    return Section(text="\n".join(L), data=results)


def Matrix_to_euler(direction):
    """Euler angles of a sun whose local +Z points along ``direction`` (a sun shines along its -Z)."""
    from mathutils import Vector
    return Vector(direction).normalized().to_track_quat("Z", "Y").to_euler()


if __name__ == "__main__":
    main()
