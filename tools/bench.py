"""Fabrica benchmark (``make bench``): import speed (issue 2) and DVR speed against VTK 9 (issue 3), one run.

Every ratio is measured within this one run on this machine (it is noisy; medians of >= 5 where cheap).
Writes docs/bench.json (flat keys -> numbers, plus 'meta') and docs/bench.md (table + what each number means).
Images for eyeballing go to out/bench/.

    FABRICA_ZIP=dist/fabrica-0.1.0.zip .venv/bin/python tools/bench.py [--quick]

``--quick`` uses smaller sizes and fewer repetitions (for checking the script, not for numbers).
Internal: ``--import-one PATH`` imports one file in a fresh process and prints its timings and memory as JSON.
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
import numpy as np  # noqa: E402

FAB = H.FAB
ROOT = H.ROOT
DOCS = ROOT / "docs"
OUT = H.OUT


def log(*a):
    print("[bench]", *a, flush=True)


# ================================================================================================ import
def ct_volume(shape, seed=0):
    """CT-like int16 HU volume of ``shape`` (nz, ny, nx): the Shepp-Logan head at 256^3, resampled
    (nearest) to the shape, plus 8 HU Gaussian noise. Air -1000, skull 1200, brain ~35."""
    from samples import phantoms
    base, aff, _ = phantoms.shepp_logan_3d(256)
    if tuple(shape) == base.shape:
        out = base.copy()
    else:
        idx = [np.minimum((np.arange(n) * (256 / n)).astype(np.int64), 255) for n in shape]
        out = base[idx[0]][:, idx[1]][:, :, idx[2]]
    rng = np.random.default_rng(seed)
    for k in range(out.shape[0]):  # slab-wise: bounded temporaries
        sl = out[k].astype(np.float32) + rng.standard_normal(out[k].shape, dtype=np.float32) * 8.0
        out[k] = np.clip(np.rint(sl), -1024, 3071).astype(np.int16)
    fov = 290.0
    sp = [fov / shape[2], fov / shape[1], fov * 0.8 / shape[0]]
    return np.ascontiguousarray(out, dtype=np.int16), sp


def write_nifti(path, arr_zyx, spacing):
    import nibabel as nib
    nz, ny, nx = arr_zyx.shape
    aff = np.diag([-spacing[0], -spacing[1], spacing[2], 1.0])  # RAS: LPS-diagonal data, like a scanner
    aff[:3, 3] = [spacing[0] * (nx - 1) / 2, spacing[1] * (ny - 1) / 2, -spacing[2] * (nz - 1) / 2]
    img = nib.Nifti1Image(arr_zyx.transpose(2, 1, 0), aff)  # nibabel is (x, y, z); F-order view = C data
    img.header.set_data_dtype(np.int16)
    img.header.set_xyzt_units("mm")
    img.header.set_sform(aff, code=1)
    img.header.set_qform(aff, code=1)
    img.header["descrip"] = b"CT bench phantom"
    nib.save(img, str(path))


def split_import(path, directory, memory=False):
    """The import's steps timed one by one with the same calls the importer makes:
    read (addon.readers.read_volume), convert (astype float32 + transpose to the (x, y, z) C array that
    copyFromArray needs), grid (FloatGrid.copyFromArray), file (openvdb.write). Returns a dict of seconds.
    memory=True adds, after each step, the process's peak RSS so far above the RSS before the first step (MiB;
    run it in a fresh process: freed memory that the allocator keeps would hide later growth)."""
    vdb = FAB.addon.vdb_io.openvdb()
    t = {}
    mem = {}
    state = {}

    def step(name, fn):
        ts = time.perf_counter()
        fn()
        t[name] = time.perf_counter() - ts
        if memory:  # cumulative: the process's peak RSS so far above the RSS before the first step
            mem[f"mem_{name}_peak_mib"] = H.peak_rss_mib() - state["rss0"]

    if memory:
        gc.collect()
        H.reset_peak_rss()
        state["rss0"] = H.current_rss_mib()
    def read():
        state["vol"] = FAB.addon.readers.read_volume(str(path))

    def convert():
        state["dens"] = state["vol"].array.astype(np.float32, copy=False)
        state["xyz"] = np.ascontiguousarray(state["dens"].transpose(2, 1, 0))

    def grid():
        g = vdb.FloatGrid(background=float(state["dens"].min()))
        g.copyFromArray(state["xyz"])
        g.transform = FAB.addon.vdb_io._transform(vdb, state["vol"].affine)
        g.name = "density"
        state["g"] = g

    out = os.path.join(str(directory), "split.vdb")
    step("read", read)
    step("convert", convert)
    step("grid", grid)
    step("file", lambda: vdb.write(out, grids=[state["g"]]))
    t["total"] = sum(t[k] for k in ("read", "convert", "grid", "file"))
    t["vdb_mib"] = os.path.getsize(out) / 2 ** 20
    t.update(mem)
    os.unlink(out)
    state.clear()
    return t


def import_once(path, directory):
    import bpy
    obj, _ = FAB.addon.importer.import_volume(bpy.context, str(path), fmt="nifti", directory=str(directory),
                                              name="bench")
    t = dict(FAB.addon.importer.timings)
    vdb = FAB.addon.readback.vdb_path(obj.data)
    size = os.path.getsize(vdb) / 2 ** 20
    H.fresh()
    if os.path.exists(vdb):
        os.unlink(vdb)
    t["vdb_mib"] = size
    return t


def import_memory_child(path):
    """Run in a fresh process: one import with tracemalloc on; peak Python allocations and the RSS peak."""
    d = tempfile.mkdtemp(prefix="fabrica-bench-mem-")
    tiny = os.path.join(d, "tiny.nii")  # first-use costs (openvdb, Blender's volume code) out of the measurement
    write_nifti(tiny, np.full((8, 8, 8), -1000, np.int16), [1.0, 1.0, 1.0])
    import_once(tiny, d)
    gc.collect()
    rss0 = H.current_rss_mib()
    maxrss0 = H.maxrss_mib()
    tracemalloc.start()
    t = import_once(path, d)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    maxrss1 = H.maxrss_mib()
    shutil.rmtree(d, ignore_errors=True)
    print("RESULT " + json.dumps({"tracemalloc_peak_mib": peak / 2 ** 20, "rss_before_mib": rss0,
                                  "maxrss_before_mib": maxrss0, "maxrss_after_mib": maxrss1,
                                  "rss_peak_delta_mib": maxrss1 - rss0, "timings_traced": t}))


def split_memory_child(path):
    """Run in a fresh process: the split steps with the cumulative peak RSS after each."""
    d = tempfile.mkdtemp(prefix="fabrica-bench-mem-")
    steps = split_import(path, d, memory=True)
    shutil.rmtree(d, ignore_errors=True)
    print("RESULT " + json.dumps({k: v for k, v in steps.items() if k.startswith("mem_")}))


def run_child_memory(path, flag="--import-one"):
    env = dict(os.environ)
    p = subprocess.run([sys.executable, __file__, flag, str(path)], capture_output=True, text=True,
                       env=env, timeout=900)
    for ln in p.stdout.splitlines():
        if ln.startswith("RESULT "):
            return json.loads(ln[7:])
    raise RuntimeError(f"memory child failed ({p.returncode}): {p.stderr[-2000:]}")


def bench_import(res, quick):
    import nibabel as nib
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-import-"))
    cases = [("256", (256, 256, 256)), ("512", (300, 512, 512))]
    if quick:
        cases = [("256", (128, 128, 128)), ("512", (150, 256, 256))]
    for key, shape in cases:
        log(f"import {key}: generating {shape[::-1]} int16 NIfTI")
        arr, sp = ct_volume(shape)
        path = work / f"ct_{key}.nii"
        write_nifti(path, arr, sp)
        nbytes = arr.nbytes
        del arr
        gc.collect()
        reps = 5
        # mmap=False: with nibabel's default memory map, asarray(dataobj) returns before reading a byte (the
        # Fabrica reader loads with mmap=False too)
        fdata, _, _ = H.repeat(lambda: nib.load(str(path), mmap=False).get_fdata(dtype=np.float32), reps, 1)
        dataobj, _, _ = H.repeat(lambda: np.asarray(nib.load(str(path), mmap=False).dataobj), reps, 1)
        gc.collect()
        runs = []
        import_once(path, work)  # warm-up (first openvdb use, page cache)
        for _ in range(reps):
            runs.append(import_once(path, work))
            gc.collect()
        med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
        splits = [split_import(path, work) for _ in range(reps)]
        gc.collect()
        smed = {k: float(np.median([s[k] for s in splits])) for k in splits[0]}
        log(f"import {key}: total {med['total']:.2f}s (read {med['read']:.2f}, write_vdb {med['write_vdb']:.2f}, "
            f"object {med['create_object']:.2f}); nib fdata {fdata:.2f}s, dataobj {dataobj:.2f}s")
        mem = run_child_memory(path)
        p = f"import_{key}"
        res[f"{p}_file_mib"] = os.path.getsize(path) / 2 ** 20
        res[f"{p}_voxels"] = int(np.prod(shape))
        for k in ("total", "read", "write_vdb", "create_object"):
            res[f"{p}_{k}_s"] = med[k]
        res[f"{p}_vdb_mib"] = med["vdb_mib"]
        for k in ("read", "convert", "grid", "file", "total"):
            res[f"{p}_split_{k}_s"] = smed[k]
        res[f"nib_get_fdata_f32_{key}_s"] = fdata
        res[f"nib_asarray_dataobj_{key}_s"] = dataobj
        res[f"import_over_read_{key}"] = med["total"] / fdata
        res[f"import_over_read_{key}_dataobj"] = med["total"] / dataobj
        res[f"reader_over_nib_{key}"] = smed["read"] / dataobj
        res[f"{p}_tracemalloc_peak_mib"] = mem["tracemalloc_peak_mib"]
        res[f"{p}_rss_peak_delta_mib"] = mem["rss_peak_delta_mib"]
        res[f"{p}_peak_over_int16_bytes"] = mem["rss_peak_delta_mib"] * 2 ** 20 / nbytes
        res[f"{p}_fresh_process_total_s"] = mem["timings_traced"]["total"]
        for k, v in run_child_memory(path, "--split-one").items():
            res[f"{p}_split_{k}"] = v
        os.unlink(path)
    shutil.rmtree(work, ignore_errors=True)


# ================================================================================================== DVR
def effect_toggles():
    """(owner_getter, effect, toggle property name) for every registered effect (addon.effects.ALL)."""
    out = []
    for eff in FAB.addon.effects.ALL:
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
        setattr(st, tog, bool(on))
        n += 1
    return n


def dvr_scene(arr, aff, directory, spv, size):
    H.fresh()
    obj = H.add_volume(arr, aff, directory, name="dvr", preset="CT_SKIN_BONE", scale=0.01, modality="CT")
    cam, caminfo = H.frame_camera(obj, arr.shape, fill=1.25)
    H.setup_render(size, size, spv=spv, jitter=False)
    return obj, caminfo


def run_vtk(arr, aff, lut, window, caminfo, size, spvs, reps, settings):
    """VTK peers in a subprocess. Returns the result dict or {'error': ...}."""
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-vtk-"))
    np.save(work / "vol.npy", arr)
    np.save(work / "lut.npy", np.asarray(lut, np.float64))
    mm = 1.0 / 0.01  # Blender units -> mm (the import scale)
    cfg = {"volume": str(work / "vol.npy"), "lut": str(work / "lut.npy"), "window": list(window),
           "spacing": [float(aff[0, 0]), float(aff[1, 1]), float(aff[2, 2])],
           "origin": [float(v) for v in aff[:3, 3]],
           "camera": {"position": [v * mm for v in caminfo["position"]],
                      "focal_point": [v * mm for v in caminfo["target"]],
                      "view_up": caminfo["up"], "view_angle": caminfo["fov_deg"]},
           "size": [size, size], "spvs": list(spvs), "reps": reps, "mappers": ["gpu", "cpu"],
           "light": {"ambient": settings.ambient, "diffuse": settings.diffuse, "specular": settings.specular,
                     "specular_power": settings.shininess},
           "out_dir": str(work)}
    (work / "cfg.json").write_text(json.dumps(cfg))
    env = dict(os.environ, VTK_DEFAULT_OPENGL_WINDOW="vtkEGLRenderWindow")
    env.pop("BLENDER_USER_RESOURCES", None)
    try:
        p = subprocess.run([sys.executable, str(Path(__file__).parent / "vtk_peer.py"), str(work / "cfg.json"),
                            str(work / "res.json")], capture_output=True, text=True, env=env, timeout=1500)
    except subprocess.TimeoutExpired:
        return {"error": "VTK peer timed out"}
    if p.returncode != 0 or not (work / "res.json").exists():
        tail = (p.stderr or "").strip().splitlines()[-3:]
        return {"error": f"VTK peer failed (rc {p.returncode}): {' | '.join(tail)}"}
    r = json.loads((work / "res.json").read_text())
    for which in ("gpu", "cpu"):
        for spv in spvs:
            d = r.get(which, {}).get(f"{spv:g}")
            if d and d.get("image"):
                img = np.load(d["image"]).astype(np.float64) / 255.0
                lin = np.where(img <= 0.04045, img / 12.92, ((img + 0.055) / 1.055) ** 2.4)  # VTK writes sRGB-ish 8 bit
                d["rgba"] = img
                d["rgba_linear"] = lin
                H.save_png(lin[..., :3], OUT / f"dvr_vtk_{which}_spv{spv:g}.png")
    r["work"] = str(work)
    return r


def bench_dvr(res, meta, quick):
    from samples import phantoms
    n = 128 if quick else 256
    size = 256 if quick else 512
    reps = 3 if quick else 5
    spvs = (1.0, 2.0)
    log(f"DVR: shepp_logan_3d({n}), {size}^2, spv {spvs}")
    arr, aff, _ = phantoms.shepp_logan_3d(n)
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-dvr-"))
    obj, caminfo = dvr_scene(arr, aff, work, 1.0, size)
    desc, view = H.scene_desc()
    item = desc.volumes[0]
    meta["dvr"] = {"volume": f"shepp_logan_3d({n}) int16 HU {arr.shape[::-1]}", "image": [size, size],
                   "preset": "CT_SKIN_BONE", "window": list(item.window), "shading": bool(item.shading),
                   "empty_space_skipping": bool(desc.settings.empty_space_skipping),
                   "early_termination": desc.settings.early_termination, "jitter": False,
                   "camera": {k: caminfo[k] for k in ("position", "target", "fov_deg")}, "reps": reps}
    fab_imgs = {}
    for spv in spvs:
        import bpy
        bpy.context.scene.fabrica.samples_per_voxel = spv
        op, eng, _, rgba = H.render_times(reps, 1)
        t_item, t_view, _ = H.core_times(spv, reps, 1)
        k = f"{spv:g}"
        res[f"dvr_{n}_{size}_spv{k}_render_op_ms"] = op * 1e3
        res[f"dvr_{n}_{size}_spv{k}_engine_ms"] = eng * 1e3
        res[f"dvr_{n}_{size}_spv{k}_render_item_ms"] = t_item * 1e3
        res[f"dvr_{n}_{size}_spv{k}_render_view_ms"] = t_view * 1e3
        fab_imgs[k] = rgba
        H.save_png(rgba, OUT / f"dvr_fabrica_spv{k}.png")
        log(f"DVR spv {k}: op {op * 1e3:.0f} ms, engine {eng * 1e3:.0f} ms, render_item {t_item * 1e3:.0f} ms, "
            f"render_view {t_view * 1e3:.0f} ms")
    res["dvr_coverage"] = float(np.mean(H.srgb(fab_imgs["1"][..., :3]).max(axis=-1) > 8 / 255))

    # --- disabled effects: the same variant as the bare scene (only enabled effects are compiled)
    import bpy
    bpy.context.scene.fabrica.samples_per_voxel = 1.0
    toggles = effect_toggles()
    meta["effects_registered"] = [e.NAME for _, e, _ in toggles]
    er = max(reps, 7)
    bare, _, bare_t, _ = H.render_times(er, 1)
    compiled0 = FAB.addon.render.shaders.compile_count
    n_on = set_effects(obj, True)
    on, on_t = None, []
    if n_on:
        try:
            t_first, _, _ = H.render()  # builds the effects' derived data and shader variant
            meta["effects_first_on_render_ms"] = t_first * 1e3
            on, _, on_t, _ = H.render_times(reps, 0)
        except RuntimeError as e:
            meta["effects_enable_error"] = str(e)
    set_effects(obj, False)
    d2, _ = H.scene_desc()
    meta["effects_in_snapshot_after_disabling"] = sorted(d2.volumes[0].effects)
    compiled1 = FAB.addon.render.shaders.compile_count
    transient = [H.render()[0] for _ in range(3)]  # the first frames after switching off, kept apart
    dis, _, dis_t, _ = H.render_times(er, 0)
    compiled2 = FAB.addon.render.shaders.compile_count
    bare2, _, bare2_t, _ = H.render_times(er, 0)  # the same state again: the noise floor of this comparison
    if on is not None:
        res["dvr_effects_all_on_ms"] = on * 1e3
        res["effects_all_on_over_bare"] = on / bare
    res["dvr_bare_ms"] = bare * 1e3
    res["dvr_effects_disabled_ms"] = dis * 1e3
    res["disabled_effects_overhead"] = dis / bare - 1.0
    res["disabled_effects_noise_floor"] = bare2 / bare - 1.0
    meta["disabled_effects"] = {"effects_switched": n_on, "shader_compiles_while_enabled": compiled1 - compiled0,
                                "shader_compiles_after_disabling": compiled2 - compiled1,
                                "bare_ms": [t * 1e3 for t in bare_t], "disabled_ms": [t * 1e3 for t in dis_t],
                                "bare_again_ms": [t * 1e3 for t in bare2_t], "on_ms": [t * 1e3 for t in on_t],
                                "first_3_after_disabling_ms": [t * 1e3 for t in transient]}
    log(f"effects ({len(toggles)} registered, {n_on} switched): bare {bare * 1e3:.0f} ms, disabled "
        f"{dis * 1e3:.0f} ms, bare again {bare2 * 1e3:.0f} ms")

    # --- VTK peers, same volume / LUT / step / image / camera
    try:
        import vtk  # noqa: F401
        have_vtk = True
    except ImportError:
        have_vtk = False
    if not have_vtk:
        meta["vtk"] = {"error": "vtk is not installed in this venv (make bench installs requirements-bench.txt)"}
        log("VTK unavailable: skipping the VTK keys")
        return
    log("VTK peers (subprocess, EGL)")
    r = run_vtk(arr, aff, item.lut, item.window, caminfo, size, spvs, reps, desc.settings)
    if "error" in r:
        meta["vtk"] = {"error": r["error"]}
        log("VTK failed:", r["error"])
        return
    meta["vtk"] = {"version": r["vtk_version"], "window": r["window_class"],
                   "gpu_class": r.get("gpu", {}).get("class"), "cpu_class": r.get("cpu", {}).get("class")}
    for which in ("gpu", "cpu"):
        for spv in spvs:
            k = f"{spv:g}"
            d = r.get(which, {}).get(k)
            if not d:
                continue
            res[f"vtk_{which}_{n}_{size}_spv{k}_ms"] = d["median"] * 1e3
            res[f"vtk_{which}_spv{k}_warmup_ms"] = d["warmup"] * 1e3
            fab = res[f"dvr_{n}_{size}_spv{k}_render_op_ms"]
            core = res[f"dvr_{n}_{size}_spv{k}_render_item_ms"]
            sfx = "" if k == "1" else f"_spv{k}"
            res[f"dvr_vs_vtk_{which}_speedup{sfx}"] = d["median"] * 1e3 / fab
            res[f"dvr_vs_vtk_{which}_speedup_core{sfx}"] = d["median"] * 1e3 / core
            # sanity: do both draw the same picture? (8-bit VTK vs Fabrica, sRGB)
            vt = d["rgba"][..., :3]
            fb = H.srgb(fab_imgs[k][..., :3])
            res[f"vtk_{which}_spv{k}_mean_abs_diff_srgb"] = float(np.mean(np.abs(vt - fb)))
            res[f"vtk_{which}_spv{k}_coverage"] = float(np.mean(vt.max(axis=-1) > 8 / 255))
            log(f"VTK {which} spv {k}: {d['median'] * 1e3:.0f} ms (warm-up {d['warmup'] * 1e3:.0f} ms); "
                f"speed-up of Fabrica {res[f'dvr_vs_vtk_{which}_speedup{sfx}']:.2f}x (core "
                f"{res[f'dvr_vs_vtk_{which}_speedup_core{sfx}']:.2f}x)")
    shutil.rmtree(r["work"], ignore_errors=True)
    shutil.rmtree(work, ignore_errors=True)


# ================================================================================================ report
TARGETS = {
    # key: (comparison, target, source)
    "import_over_read_512": ("<=", 3.0, "issue 2"),
    "import_over_read_512_dataobj": ("<=", 3.0, "issue 2 (stricter denominator)"),
    "dvr_vs_vtk_gpu_speedup": (">=", 1.0, "assumed: at least as fast as VTK GPU"),
    "dvr_vs_vtk_cpu_speedup": (">=", 1.0, "assumed: at least as fast as VTK CPU"),
    "disabled_effects_overhead": ("<=", 0.05, "assumed: ~0 within noise"),
}


def verdict(key, res):
    if key not in res:
        return "not measured"
    op, tgt, _ = TARGETS[key]
    v = res[key]
    ok = v <= tgt if op == "<=" else v >= tgt
    return "met" if ok else "MISSED"


def fmt(v, nd=2):
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def write_docs(res, meta, quick):
    out = {"meta": meta}
    out.update({k: (round(v, 5) if isinstance(v, float) else v) for k, v in sorted(res.items())})
    path_json = DOCS / "bench.json"
    path_md = DOCS / "bench.md"
    if quick:
        path_json, path_md = OUT / "bench.json", OUT / "bench.md"
    path_json.write_text(json.dumps(out, indent=1) + "\n")
    g = res.get
    m = meta["machine"]
    L = []
    L.append("# Fabrica benchmark")
    L.append("")
    L.append(f"Generated by `make bench` (`tools/bench.py`) on {meta['date']}; numbers from one run, every ratio "
             "inside that run. Raw values: `docs/bench.json`.")
    L.append("")
    L.append("## Machine")
    L.append(f"- {m.get('nproc')} cores ({m.get('cpu', '?')}), {m.get('mem_gib', '?')} GiB RAM, load average "
             f"{m.get('load_avg_1min_at_start', 0):.2f} at start (other jobs share these cores: timings are noisy, "
             "ratios within the run are what to read).")
    gi = meta.get("gpu", {})
    L.append(f"- GPU: {gi.get('renderer', '?')} ({gi.get('vendor', '?')}, OpenGL {gi.get('version', '?')}): a CPU "
             "rasteriser, so 'GPU' times are shader code running on these 2 cores.")
    L.append(f"- bpy {m.get('bpy')}, Python {m.get('python')}; VTK {meta.get('vtk', {}).get('version', 'n/a')}"
             f" through {meta.get('vtk', {}).get('window', 'n/a')}.")
    L.append("")
    L.append("## Targets")
    L.append("| key | value | target | source | verdict |")
    L.append("|---|---|---|---|---|")
    for k, (op, tgt, src) in TARGETS.items():
        L.append(f"| `{k}` | {fmt(g(k, 'n/a'), 3)} | {op} {tgt:g} | {src} | {verdict(k, res)} |")
    L.append("")
    L.append("## Import (issue 2)")
    L.append("CT-like int16 NIfTI (uncompressed `.nii`): the Shepp-Logan head resampled to the size, 8 HU noise, "
             "air -1000. Files are freshly written, so every read below comes from the page cache (warm). "
             "`addon.importer.import_volume` = read (addon.readers: nibabel + axis reorder + checks) + write VDB "
             "(float32 conversion, transpose, FloatGrid.copyFromArray, openvdb.write) + create the Blender "
             "object/material and load the grid. Medians of 5 after a warm-up.")
    L.append("")
    L.append("| | 256^3 | 512x512x300 |")
    L.append("|---|---|---|")
    rows = [("file size (MiB)", "import_{k}_file_mib", 1), ("import total (s)", "import_{k}_total_s", 2),
            ("  read (s)", "import_{k}_read_s", 2), ("  write VDB (s)", "import_{k}_write_vdb_s", 2),
            ("  create object (s)", "import_{k}_create_object_s", 2),
            ("split: read_volume (s)", "import_{k}_split_read_s", 2),
            ("split: convert float32 + transpose (s)", "import_{k}_split_convert_s", 2),
            ("split: FloatGrid.copyFromArray (s)", "import_{k}_split_grid_s", 2),
            ("split: openvdb.write (s)", "import_{k}_split_file_s", 2),
            ("VDB file (MiB)", "import_{k}_vdb_mib", 1),
            ("nibabel `get_fdata(float32)` (s)", "nib_get_fdata_f32_{k}_s", 2),
            ("nibabel `asarray(dataobj)` (s)", "nib_asarray_dataobj_{k}_s", 2),
            ("**import / get_fdata(float32)**", "import_over_read_{k}", 2),
            ("import / asarray(dataobj)", "import_over_read_{k}_dataobj", 2),
            ("Fabrica reader / asarray(dataobj)", "reader_over_nib_{k}", 2),
            ("peak Python allocations, tracemalloc (MiB)", "import_{k}_tracemalloc_peak_mib", 0),
            ("RSS peak above pre-import RSS (MiB)", "import_{k}_rss_peak_delta_mib", 0),
            ("RSS peak / int16 voxel bytes", "import_{k}_peak_over_int16_bytes", 1),
            ("import total in a fresh process, traced (s)", "import_{k}_fresh_process_total_s", 2),
            ("split, fresh process: peak RSS so far above start, after read (MiB)",
             "import_{k}_split_mem_read_peak_mib", 0),
            ("  after convert (MiB)", "import_{k}_split_mem_convert_peak_mib", 0),
            ("  after copyFromArray (MiB)", "import_{k}_split_mem_grid_peak_mib", 0),
            ("  after openvdb.write (MiB)", "import_{k}_split_mem_file_peak_mib", 0)]
    for label, pat, nd in rows:
        L.append(f"| {label} | {fmt(g(pat.format(k='256'), 'n/a'), nd)} | {fmt(g(pat.format(k='512'), 'n/a'), nd)} |")
    L.append("")
    L.append("`import_over_read_512` uses the first definition: the whole import over nibabel's "
             "`nib.load(p, mmap=False).get_fdata(dtype=np.float32)` (the reader's own load into the float32 array "
             "the import produces). `import_over_read_512_dataobj` divides by "
             "`np.asarray(nib.load(p, mmap=False).dataobj)` instead (native int16, no conversion: the stricter "
             "ratio). `mmap=False` in both: with nibabel's default memory map `asarray(dataobj)` returns without "
             "reading the voxels, and Fabrica's reader loads with `mmap=False` too. Memory: tracemalloc sees numpy's allocations (and "
             "Python's); the RSS figure also counts OpenVDB's C++ grid and Blender's own load of the grid, measured "
             "in a fresh process (ru_maxrss after the import minus RSS before it).")
    L.append("")
    d = meta.get("dvr", {})
    n, size = (d.get("volume", "?"), d.get("image", ["?"])[0])
    L.append("## DVR against VTK 9 (issue 3)")
    L.append(f"Volume {d.get('volume')}, preset {d.get('preset')} (window {fmt(d.get('window', ['?'])[0], 0)} .. "
             f"{fmt(d.get('window', ['?', '?'])[1], 0)} HU), Blinn-Phong shading on "
             "(ambient 0.3, diffuse 0.7, specular 0.25, shininess 32), jitter off, early termination 0.99, "
             f"empty-space skipping {'on' if d.get('empty_space_skipping') else 'off'}, image {size}x{size}, "
             f"perspective camera (fov {fmt(d.get('camera', {}).get('fov_deg', 0), 1)} deg). Median of "
             f"{d.get('reps')} frames after one warm-up frame.")
    L.append("")
    L.append("- **Fabrica F12**: `bpy.ops.render.render()` with the FABRICA engine (snapshot, LUT sampling, ray "
             "march, read-back, compositing, Blender's render result). **engine**: the engine's own timer inside "
             "render(). **render_item**: `gpu_raycast.render_item` alone (one draw + read-back, textures cached) "
             "inside a RenderEngine with a GPU context; **render_view** adds compositing.")
    L.append("- **VTK**: the same int16 voxels, spacing and origin; the same 256-entry LUT sampled into "
             "vtkColorTransferFunction/vtkPiecewiseFunction over the same window (ScalarOpacityUnitDistance = 1 "
             "voxel, so opacity per voxel length as in Fabrica); SampleDistance = 1 voxel / spv in mm with "
             "AutoAdjustSampleDistances off; linear interpolation; shading on with the same coefficients; the same "
             "camera; offscreen EGL in a subprocess; time = Render() + pixel read-back. "
             "vtkFixedPointVolumeRayCastMapper: ImageSampleDistance 1, all CPU threads.")
    L.append("")
    L.append("| samples/voxel | Fabrica F12 (ms) | engine (ms) | render_item (ms) | render_view (ms) | "
             "VTK GPU (ms) | VTK CPU (ms) | VTK GPU / Fabrica F12 | VTK CPU / Fabrica F12 | VTK GPU / render_item |")
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    pre = [k for k in res if k.startswith("dvr_") and k.endswith("_spv1_render_op_ms")]
    base = pre[0][: -len("_spv1_render_op_ms")] if pre else "dvr"
    nn = base.split("_")[1] if pre else "?"
    for k in ("1", "2"):
        sfx = "" if k == "1" else f"_spv{k}"
        L.append(f"| {k} | {fmt(g(f'{base}_spv{k}_render_op_ms', 'n/a'), 0)} | {fmt(g(f'{base}_spv{k}_engine_ms', 'n/a'), 0)} | "
                 f"{fmt(g(f'{base}_spv{k}_render_item_ms', 'n/a'), 0)} | {fmt(g(f'{base}_spv{k}_render_view_ms', 'n/a'), 0)} | "
                 f"{fmt(g(f'vtk_gpu_{nn}_{size}_spv{k}_ms', 'n/a'), 0)} | {fmt(g(f'vtk_cpu_{nn}_{size}_spv{k}_ms', 'n/a'), 0)} | "
                 f"{fmt(g(f'dvr_vs_vtk_gpu_speedup{sfx}', 'n/a'))} | {fmt(g(f'dvr_vs_vtk_cpu_speedup{sfx}', 'n/a'))} | "
                 f"{fmt(g(f'dvr_vs_vtk_gpu_speedup_core{sfx}', 'n/a'))} |")
    L.append("")
    L.append("`dvr_vs_vtk_gpu_speedup` / `dvr_vs_vtk_cpu_speedup` = VTK's frame time / Fabrica's F12 time at 1 "
             "sample per voxel (> 1: Fabrica is faster); the `_core` variants divide by render_item instead. "
             "The F12 time carries Blender's fixed per-render cost (render result, passes), which VTK's Render() "
             "does not have.")
    vtk = meta.get("vtk", {})
    if "error" in vtk:
        L.append("")
        L.append(f"VTK was not measured: {vtk['error']}.")
    else:
        L.append("")
        L.append("Same picture? Mean |VTK - Fabrica| in 8-bit sRGB (0..1) and the fraction of non-black pixels "
                 f"(Fabrica non-black: {fmt(g('dvr_coverage', 'n/a'))}):")
        L.append("")
        L.append("| mapper | spv | mean abs diff | VTK non-black fraction | VTK warm-up frame (ms) |")
        L.append("|---|---|---|---|---|")
        for which in ("gpu", "cpu"):
            for k in ("1", "2"):
                L.append(f"| {which} | {k} | {fmt(g(f'vtk_{which}_spv{k}_mean_abs_diff_srgb', 'n/a'), 3)} | "
                         f"{fmt(g(f'vtk_{which}_spv{k}_coverage', 'n/a'))} | "
                         f"{fmt(g(f'vtk_{which}_spv{k}_warmup_ms', 'n/a'), 0)} |")
        L.append("")
        L.append("Same geometry and silhouette (same camera); the shading differs: VTK's GPU picture is somewhat "
                 "darker than Fabrica's and the fixed-point CPU mapper's much darker (its own lighting model with "
                 "quantised normals and 8-bit tables), so the CPU comparison is of comparable work, not of "
                 "identical images. Images: `out/bench/dvr_*.png`.")
    L.append("")
    L.append("## Effects: bare vs. disabled at run time")
    de = meta.get("disabled_effects", {})
    effs = meta.get("effects_registered", [])
    L.append("The renderer compiles only the enabled effects into the shader variant, so the 'full build with "
             "every effect disabled at run time' *is* the bare variant. Measured: F12 at 1 sample/voxel with every "
             "effect property present and never enabled (bare) vs. after switching every registered effect on, "
             "rendering once and switching it off again (disabled); then the bare state again (noise floor).")
    L.append("")
    L.append(f"- effects registered in `addon.effects.ALL`: {', '.join(effs) if effs else 'none yet'}; "
             f"shader variants compiled while they were on: {de.get('shader_compiles_while_enabled', 'n/a')}, "
             f"after switching them off: {de.get('shader_compiles_after_disabling', 'n/a')} (0 = same variant).")
    L.append(f"- bare {fmt(g('dvr_bare_ms', 'n/a'), 0)} ms, disabled {fmt(g('dvr_effects_disabled_ms', 'n/a'), 0)} ms:"
             f" `disabled_effects_overhead` = {fmt(g('disabled_effects_overhead', 'n/a'), 3)} "
             f"(bare measured again: {fmt(g('disabled_effects_noise_floor', 'n/a'), 3)}, the run's noise). "
             f"Medians of {max(d.get('reps', 5), 7)}.")
    if "dvr_effects_all_on_ms" in res:
        L.append(f"- for scale, with every registered effect on (default settings): "
                 f"{fmt(g('dvr_effects_all_on_ms'), 0)} ms = {fmt(g('effects_all_on_over_bare'))}x bare "
                 f"(first render with them on, which builds their derived data: "
                 f"{fmt(meta.get('effects_first_on_render_ms', float('nan')), 0)} ms).")
    L.append(f"- the first 3 frames after switching the effects off (not in the medians): "
             f"{', '.join(f'{v:.0f}' for v in de.get('first_3_after_disabling_ms', []))} ms.")
    if not effs:
        L.append("- With no effect registered yet this measures the property plumbing only; re-run `make bench` "
                 "as effects land.")
    L.append("")
    path_md.write_text("\n".join(L) + "\n")
    log(f"wrote {path_md} and {path_json}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--import-one")
    ap.add_argument("--split-one")
    ap.add_argument("--docs-only", action="store_true", help="rewrite docs/bench.md from docs/bench.json")
    ap.add_argument("--only", choices=["import", "dvr"])
    a = ap.parse_args()
    if a.import_one:
        import_memory_child(a.import_one)
        return
    if a.split_one:
        split_memory_child(a.split_one)
        return
    if a.docs_only:
        d = json.loads((DOCS / "bench.json").read_text())
        meta = d.pop("meta")
        write_docs(d, meta, False)
        return
    t0 = time.time()
    meta = {"machine": H.machine_info(), "gpu": H.gpu_info(), "date": time.strftime("%Y-%m-%d %H:%M"),
            "quick": a.quick,
            "import_over_read_512_definition": "importer total / nib.load(p, mmap=False).get_fdata(dtype=np.float32)"}
    res = {}
    if a.only in (None, "import"):
        bench_import(res, a.quick)
    if a.only in (None, "dvr"):
        bench_dvr(res, meta, a.quick)
    meta["seconds"] = round(time.time() - t0, 1)
    try:
        meta["load_avg_1min_at_end"] = os.getloadavg()[0]
    except OSError:
        pass
    write_docs(res, meta, a.quick)
    log(f"done in {meta['seconds']:.0f} s")


if __name__ == "__main__":
    main()
