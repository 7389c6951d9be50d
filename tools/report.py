"""Error vs. time report (``make report``; issue 3 item 8): docs/error-vs-time.md and docs/error-vs-time.png.

    FABRICA_ZIP=dist/fabrica-0.1.0.zip .venv/bin/python tools/report.py [--quick] [--only ID[,ID]]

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
                if save_images:
                    H.save_png(rgba, OUT / f"{technique}_{phantom}_{size}_spv{spv:g}.png")
                rows.append({"technique": technique, "phantom": f"{phantom}({n or self.n})", "size": size,
                             "spv": spv, "f12_ms": f12 * 1e3, "gpu_ms": gpu * 1e3, "rmse": rmse, "max_err": mx,
                             "ref_spv": ref_spv, "ref_ms": t_ref * 1e3})
                log(f"{technique} {phantom} {size}^2 spv {spv:g}: F12 {f12 * 1e3:.0f} ms, core {gpu * 1e3:.0f} ms,"
                    f" RMSE {rmse:.4f}, max {mx:.3f}")
        return rows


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
    m = meta["machine"]
    g = meta["gpu"]
    L = ["# Error vs. time", "",
         f"Generated by `make report` (`tools/report.py`) on {meta['date']} in {seconds:.0f} s. Machine: "
         f"{m.get('nproc')} cores ({m.get('cpu', '?')}), {g.get('renderer', '?')} (a CPU rasteriser: 'GPU' "
         f"times are shader code on these cores), bpy {m.get('bpy')}; other jobs shared the cores, so absolute "
         "times are noisy.", "",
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


if __name__ == "__main__":
    main()
