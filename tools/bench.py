"""Fabrica benchmark (``make bench``), one run: import speed (issue 2), DVR speed against VTK 9 (issue 3), the render
modes (MIP, DeMIP, DeMIP + sphere, MIDA, LMIP, DVR) against VTK's GPU MIP (issue 4), and the DSAT table build, the
DSAT/VOM frame overhead and the GPU memory of Fabrica's textures (issue 5).

Every ratio is measured within this one run on this machine (it is noisy; medians of >= 5 where cheap).
Writes docs/bench.json (flat keys -> numbers, plus 'meta') and docs/bench.md (table + what each number means).
Images for eyeballing go to out/bench/.

    FABRICA_ZIP=dist/fabrica-0.1.0.zip .venv/bin/python tools/bench.py [--quick]

``--quick`` uses smaller sizes and fewer repetitions (for checking the script, not for numbers); ``--only
modes,dsat`` runs a subset (both write to out/bench/ instead of docs/).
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
    # ru_maxrss survives fork + exec: a child of a big parent starts with the parent's peak. The kernel's
    # VmHWM can be reset: measure the peak of this import alone.
    hwm = H.reset_peak_rss()
    tracemalloc.start()
    t = import_once(path, d)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    maxrss1 = H.peak_rss_mib() if hwm else H.maxrss_mib()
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


def run_vtk(arr, aff, lut, window, caminfo, size, spvs, reps, settings, mappers=("gpu", "cpu"),
            blend="composite", shade=True, prefix="dvr"):
    """VTK peers in a subprocess. Returns the result dict or {'error': ...}. ``blend`` 'composite' or 'mip';
    images go to out/bench/<prefix>_vtk_<mapper>_spv<k>.png."""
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
           "size": [size, size], "spvs": list(spvs), "reps": reps, "mappers": list(mappers),
           "blend": blend, "shade": bool(shade), "tag": f"{prefix}_",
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
                H.save_png(lin[..., :3], OUT / f"{prefix}_vtk_{which}_spv{spv:g}.png")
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
            # VTK puts the colour values into its 8-bit buffer without sRGB encoding (the MIP comparison shows it:
            # VTK raw = Fabrica linear to ~1/255), so this is the like-for-like difference
            res[f"vtk_{which}_spv{k}_mean_abs_diff_linear"] = float(
                np.mean(np.abs(vt - np.clip(fab_imgs[k][..., :3], 0, 1))))
            res[f"vtk_{which}_spv{k}_coverage"] = float(np.mean(vt.max(axis=-1) > 8 / 255))
            log(f"VTK {which} spv {k}: {d['median'] * 1e3:.0f} ms (warm-up {d['warmup'] * 1e3:.0f} ms); "
                f"speed-up of Fabrica {res[f'dvr_vs_vtk_{which}_speedup{sfx}']:.2f}x (core "
                f"{res[f'dvr_vs_vtk_{which}_speedup_core{sfx}']:.2f}x)")
    shutil.rmtree(r["work"], ignore_errors=True)
    shutil.rmtree(work, ignore_errors=True)


# ======================================================================================== shared helpers
def interleaved_f12(configs, apply, reps):
    """F12 of several configurations of one scene, interleaved: ``apply(c)`` switches to configuration c; each
    renders once as a warm-up (shader variant, derived data, textures), then ``reps`` rounds in which every
    configuration renders once, so a burst of load from other jobs hits all of them alike.
    Returns ({c: [seconds]}, {c: last rgba})."""
    times = {c: [] for c in configs}
    imgs = {}
    for c in configs:
        apply(c)
        H.render()
    for _ in range(reps):
        for c in configs:
            apply(c)
            t, _, rgba = H.render()
            times[c].append(t)
            imgs[c] = rgba
    return times, imgs


def interleaved_core(descs, reps, what="item", after=None):
    """The core alone inside one GPU context, interleaved like ``interleaved_f12``. descs: {c: (desc, view)};
    what='item': ``gpu_raycast.render_item`` of the first volume (one draw + read-back), 'view': ``frame.render_view``
    (all volumes, compositing, the effects' post passes). ``after(c)`` is called after each timed run (e.g. to
    collect a post pass's own timings). Returns {c: [seconds]}."""
    def fn(_dg):
        gr, fr = FAB.addon.render.gpu_raycast, FAB.addon.render.frame

        def one(c):
            desc, view = descs[c]
            if what == "item":
                return gr.render_item(desc.volumes[0], view, desc.settings)
            return fr.render_view(desc, view)
        out = {c: [] for c in descs}
        for c in descs:
            one(c)
        for _ in range(reps):
            for c in descs:
                t, _ = H.timed(one, c)
                out[c].append(t)
                if after:
                    after(c)
        return out
    return H.in_gpu_context(fn)


def desc_now():
    """(SceneDesc, View) as the renderer would see them now. Taken from a render depsgraph (inside a GPU-context
    render): the view layer's evaluated copy does not pick up changed nested effect settings (dsat.enabled)."""
    return H.in_gpu_context(lambda dg: H.scene_desc(dg))


def med_ms(ts):
    return float(np.median(ts)) * 1e3


BYTES_PER_TEXEL = {"R8": 1, "R16": 2, "R32F": 4, "R32UI": 4, "RG32F": 8, "RGBA16F": 8, "RGBA32F": 16}


def texture_inventory(item, settings, W, H, dsat_plain=None, vom=False):
    """Every GPU texture Fabrica allocates to render ``item`` at W x H (from the code paths in render/gpu_raycast.py,
    effects/dsat.py, effects/sat.py, effects/vom.py): dims x bytes per texel. Returns a list of dict rows."""
    gr = FAB.addon.render.gpu_raycast
    derived = FAB.addon.render.derived
    desc_mod = FAB.addon.render.desc
    rows = []

    def add(name, fmt, dims, life):
        rows.append({"texture": name, "format": fmt, "dims": [int(d) for d in dims],
                     "bytes": int(np.prod([int(d) for d in dims])) * BYTES_PER_TEXEL[fmt], "lifetime": life})
    nz, ny, nx = item.array.shape
    add("density", "R16", (nx, ny, nz), "cached per volume")
    if item.mode == "DVR" and item.shading and desc_mod.use_gradient_texture(item, settings):
        add("gradients", "RGBA16F", (nx, ny, nz), "cached per volume")
    if item.mode == "DVR" and settings.empty_space_skipping:
        bz, by, bx = derived.occupancy(item, gr.ESS_BRICK).shape
        add(f"occupancy ({gr.ESS_BRICK}^3 bricks)", "R8", (bx, by, bz), "cached per volume + TF")
    add("LUT", "RGBA32F", (item.lut.shape[0], 1), "cached per TF")
    if dsat_plain is not None:
        add("DSAT table (usampler3D)", "R32UI", (nx + 1, ny + 1, nz + 1), "cached per volume + bits")
        add("DSAT upload staging (bit pattern)", "R32F", (nx + 1, ny + 1, nz + 1), "transient, first frame only")
    add("colour target", "RGBA32F", (W, H), "per frame")
    add("depth target", "R32F", (W, H), "per frame")
    if vom:
        add("VOM pass-1 target out_vom", "RG32F", (W, H), "per frame")
        add("VOM table (2 SATs + zero layer)", "R32UI", (W + 1, H + 1, 3), "per frame")
        add("VOM upload staging (bit pattern)", "R32F", (W + 1, H + 1, 3), "per frame, transient")
        add("VOM post pass input colour", "RGBA32F", (W, H), "per frame")
        add("VOM post pass output", "RGBA32F", (W, H), "per frame")
    return rows


def cached_texture_names():
    return sorted({str(k[0]) for k in FAB.addon.render.gpu_raycast._tex_cache})


# ================================================================================== render modes (issue 4)
MODE_LIST = ("MIP", "DEMIP", "DEMIP_SPHERE", "MIDA", "LMIP", "DVR")


def bench_modes(res, meta, quick):
    import bpy
    from samples import phantoms
    n = 128 if quick else 256
    size = 256 if quick else 512
    reps = 3 if quick else 5
    log(f"modes: vessel_tree({n}), CT_ANGIO, {size}^2, modes {', '.join(MODE_LIST)}")
    arr, aff, _ = phantoms.vessel_tree(n)
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-modes-"))
    H.fresh()
    obj = H.add_volume(arr, aff, work, name="vessels", preset="CT_ANGIO", scale=0.01, modality="CT")
    _, caminfo = H.frame_camera(obj, arr.shape, fill=1.25)
    H.setup_render(size, size, spv=1.0, jitter=False)
    fs = obj.data.fabrica

    def apply(m):
        fs.mode = m
        bpy.context.view_layer.update()
    descs = {}
    for m in MODE_LIST:
        apply(m)
        descs[m] = desc_now()
        if descs[m][0].volumes[0].mode != m:
            raise RuntimeError(f"snapshot has mode {descs[m][0].volumes[0].mode}, expected {m}")
    d0, _ = descs["DVR"]
    item = d0.volumes[0]
    p = FAB.addon.render.modes.params(descs["MIP"][0].volumes[0])
    meta["modes"] = {"volume": f"vessel_tree({n}) int16 HU {arr.shape[::-1]}", "image": [size, size],
                     "preset": "CT_ANGIO", "window": list(item.window), "spv": 1.0, "reps": reps,
                     "dvr_shading": bool(item.shading), "dvr_ess": bool(d0.settings.empty_space_skipping),
                     "params": {k: p[k] for k in ("lmip_threshold", "mida_gamma", "demip_weight",
                                                  "demip_material_threshold", "sphere_weight", "colormap")},
                     "camera_fov_deg": caminfo["fov_deg"]}
    f12, imgs = interleaved_f12(MODE_LIST, apply, reps)
    core = interleaved_core(descs, reps, "item")
    meta["modes"]["f12_ms"] = {m: [t * 1e3 for t in f12[m]] for m in MODE_LIST}
    meta["modes"]["render_item_ms"] = {m: [t * 1e3 for t in core[m]] for m in MODE_LIST}
    pre = f"mode_{n}_{size}"
    for m in MODE_LIST:
        k = m.lower()
        res[f"{pre}_{k}_f12_ms"] = med_ms(f12[m])
        res[f"{pre}_{k}_render_item_ms"] = med_ms(core[m])
        H.save_png(imgs[m], OUT / f"modes_fabrica_{k}.png")
        log(f"mode {m}: F12 {res[f'{pre}_{k}_f12_ms']:.0f} ms, render_item {res[f'{pre}_{k}_render_item_ms']:.0f} ms")
    g = lambda m, w: res[f"{pre}_{m.lower()}_{w}_ms"]  # noqa: E731
    res["demip_over_mip"] = g("DEMIP", "render_item") / g("MIP", "render_item")
    res["demip_over_mip_f12"] = g("DEMIP", "f12") / g("MIP", "f12")
    res["demip_sphere_over_mip"] = g("DEMIP_SPHERE", "render_item") / g("MIP", "render_item")
    res["demip_sphere_over_mip_f12"] = g("DEMIP_SPHERE", "f12") / g("MIP", "f12")
    res["mida_over_dvr"] = g("MIDA", "render_item") / g("DVR", "render_item")
    res["mida_over_dvr_f12"] = g("MIDA", "f12") / g("DVR", "f12")
    res["lmip_over_mip"] = g("LMIP", "render_item") / g("MIP", "render_item")
    res["modes_mip_coverage"] = float(np.mean(imgs["MIP"][..., :3].max(axis=-1) > 8 / 255))
    meta["modes"]["textures"] = {
        m: texture_inventory(descs[m][0].volumes[0], descs[m][0].settings, size, size) for m in ("MIP", "DVR")}
    meta["modes"]["cached_textures_seen"] = cached_texture_names()

    # --- VTK's GPU mapper, MIP blend, same voxels / window / step / image / camera
    try:
        import vtk  # noqa: F401
    except ImportError:
        meta["modes"]["vtk_error"] = "vtk is not installed in this venv"
        return
    nl = 256
    ramp = np.linspace(0.0, 1.0, nl)
    lut = np.stack([ramp, ramp, ramp, np.ones(nl)], axis=-1)  # grey = intensity over the window, opaque
    log("VTK GPU MIP peer (subprocess, EGL)")
    r = run_vtk(arr, aff, lut, item.window, caminfo, size, (1.0,), reps, d0.settings, mappers=("gpu",),
                blend="mip", shade=False, prefix="modes_mip")
    if "error" in r:
        meta["modes"]["vtk_error"] = r["error"]
        log("VTK MIP failed:", r["error"])
        return
    d = r["gpu"]["1"]
    # VTK ran after Fabrica, not interleaved with it: take Fabrica's MIP again right after VTK and use the median of
    # both sets, so a change of the machine's load between the two phases does not land on one side only
    apply("MIP")
    again = [H.render()[0] for _ in range(reps)]
    core_again = H.in_gpu_context(lambda dg: H.repeat(
        lambda: FAB.addon.render.gpu_raycast.render_item(descs["MIP"][0].volumes[0], descs["MIP"][1],
                                                         descs["MIP"][0].settings), reps, 1)[1])
    mip_f12_all = list(f12["MIP"]) + again
    mip_core_all = list(core["MIP"]) + list(core_again)
    meta["modes"]["vtk"] = {"class": r["gpu"].get("class"), "blend": r["gpu"].get("blend"),
                            "times_ms": [t * 1e3 for t in d["times"]], "warmup_ms": d["warmup"] * 1e3,
                            "fabrica_mip_f12_after_vtk_ms": [t * 1e3 for t in again],
                            "fabrica_mip_render_item_after_vtk_ms": [t * 1e3 for t in core_again]}
    res[f"{pre}_mip_f12_both_phases_ms"] = med_ms(mip_f12_all)
    res[f"{pre}_mip_render_item_both_phases_ms"] = med_ms(mip_core_all)
    res[f"vtk_gpu_mip_{n}_{size}_ms"] = d["median"] * 1e3
    res["mip_vs_vtk_gpu_speedup"] = d["median"] * 1e3 / res[f"{pre}_mip_f12_both_phases_ms"]
    res["mip_vs_vtk_gpu_speedup_core"] = d["median"] * 1e3 / res[f"{pre}_mip_render_item_both_phases_ms"]
    vt = d["rgba"][..., :3]  # VTK's 8-bit values
    fab = np.clip(imgs["MIP"][..., :3], 0, 1)  # Fabrica: linear intensity I
    # VTK writes the colour-function value (here I) into the 8-bit buffer as is; Fabrica's result is linear I and
    # is shown sRGB-encoded. Compare like with like (VTK raw vs Fabrica linear) and the other reading too.
    res["vtk_mip_mean_abs_diff"] = float(np.mean(np.abs(vt - fab)))
    res["vtk_mip_mean_abs_diff_vs_srgb"] = float(np.mean(np.abs(vt - H.srgb(fab))))
    res["vtk_mip_coverage"] = float(np.mean(vt.max(axis=-1) > 8 / 255))
    H.save_png(vt, OUT / "modes_mip_vtk_gpu_as_linear.png")  # VTK's values shown like Fabrica's linear result
    log(f"VTK GPU MIP: {d['median'] * 1e3:.0f} ms; Fabrica MIP speed-up {res['mip_vs_vtk_gpu_speedup']:.2f}x "
        f"(core {res['mip_vs_vtk_gpu_speedup_core']:.2f}x); mean |diff| {res['vtk_mip_mean_abs_diff']:.3f}")
    shutil.rmtree(r["work"], ignore_errors=True)
    shutil.rmtree(work, ignore_errors=True)


# ============================================================================== DSAT table build (issue 5)
def gpu_sat_build(a, vmin, vmax, bits, table, reps):
    """sat.build_sat3d_gpu inside a GPU context: quantise (numpy) + upload + compute passes, synchronised by
    reading the table's last layer back (it depends on every pass). Checks the last and the middle layer
    against the numpy ``table``."""
    sat = FAB.addon.effects.sat

    def fn(_dg):
        import gpu

        def layer(tex, z, ny1, nx1):
            fb = gpu.types.GPUFrameBuffer(color_slots={"texture": tex, "layer": int(z)})
            with fb.bind():
                buf = fb.read_color(0, 0, nx1, ny1, 1, 0, "UINT")
            buf.dimensions = nx1 * ny1
            return np.asarray(buf, dtype=np.uint32).reshape(ny1, nx1)
        small = np.arange(512, dtype=np.uint32).reshape(8, 8, 8)  # compile the compute shaders first
        layer(sat.build_sat3d_gpu(small), 8, 9, 9)
        nz1, ny1, nx1 = (n + 1 for n in a.shape)
        out = {"total": [], "quantise": [], "build": []}
        ok = None
        for i in range(reps):
            t0 = time.perf_counter()
            q, _ = sat.quantize_densities(a, vmin, vmax, bits)
            t1 = time.perf_counter()
            tex = sat.build_sat3d_gpu(q)
            top = layer(tex, nz1 - 1, ny1, nx1)
            t2 = time.perf_counter()
            del q
            out["total"].append(t2 - t1 + (t1 - t0))
            out["quantise"].append(t1 - t0)
            out["build"].append(t2 - t1)
            if i == reps - 1:
                mid = layer(tex, nz1 // 2, ny1, nx1)
                ok = bool(np.array_equal(top, table[-1]) and np.array_equal(mid, table[nz1 // 2]))
            del tex
        # the render path's alternative: the numpy table uploaded bit-exactly (dsat.bind)
        t0 = time.perf_counter()
        tex = sat.upload_uint32_texture_gpu(table)
        layer(tex, nz1 - 1, ny1, nx1)
        out["upload_numpy_table"] = time.perf_counter() - t0
        del tex
        out["equal"] = ok
        return out
    return H.in_gpu_context(fn)


def bench_dsat_build(res, meta, quick):
    D = FAB.addon.effects.dsat
    sat = FAB.addon.effects.sat
    bits = D.bits_for(D.DEFAULTS)
    cases = [("256", 128), ("512", 256)] if quick else [("256", 256), ("512", 512)]
    meta["dsat_build"] = {"bits": bits, "volume": "ct_volume (Shepp-Logan CT resampled + noise), float32 as the "
                          "importer stores it", "cases": {}}
    for key, n in cases:
        arr, _ = ct_volume((n, n, n))
        a = arr.astype(np.float32)
        del arr
        gc.collect()
        vmin, vmax = float(a.min()), float(a.max())
        reps = 5 if n <= 256 else 3
        t_np, t_all, table = H.repeat(lambda: D._build_table(a, vmin, vmax, bits), reps, 1)
        tq, tsat = [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            q, _ = sat.quantize_densities(a, vmin, vmax, bits)
            t1 = time.perf_counter()
            S2 = sat.sat3d_uint32(q)
            t2 = time.perf_counter()
            del q, S2
            tq.append(t1 - t0)
            tsat.append(t2 - t1)
        info = {"numpy_s": t_all, "numpy_quantise_s": tq, "numpy_sat_s": tsat, "voxels": int(a.size),
                "table_mib": table.nbytes / 2 ** 20}
        res[f"dsat_build_numpy_s_{key}"] = t_np
        res[f"dsat_build_numpy_quantise_s_{key}"] = float(np.median(tq))
        res[f"dsat_build_numpy_sat_s_{key}"] = float(np.median(tsat))
        log(f"DSAT build {n}^3 numpy: {t_np:.3f} s (quantise {np.median(tq):.3f}, SAT {np.median(tsat):.3f})")
        try:
            gres = gpu_sat_build(a, vmin, vmax, bits, table, 3 if n <= 256 else 2)
            info["gpu"] = gres
            res[f"dsat_build_gpu_s_{key}"] = float(np.median(gres["total"]))
            res[f"dsat_build_gpu_compute_s_{key}"] = float(np.median(gres["build"]))
            res[f"dsat_upload_numpy_table_s_{key}"] = gres["upload_numpy_table"]
            res[f"dsat_build_gpu_equal_{key}"] = int(bool(gres["equal"]))
            log(f"DSAT build {n}^3 GPU: {res[f'dsat_build_gpu_s_{key}']:.3f} s (upload+compute "
                f"{res[f'dsat_build_gpu_compute_s_{key}']:.3f}), equal to numpy: {gres['equal']}; numpy table "
                f"upload {gres['upload_numpy_table']:.3f} s")
        except Exception as e:  # noqa: BLE001 - reported, the numpy path still counts
            info["gpu_error"] = f"{type(e).__name__}: {e}"
            log(f"DSAT GPU build {n}^3 failed: {e}")
        cand = {"numpy": t_np}
        if f"dsat_build_gpu_s_{key}" in res and res.get(f"dsat_build_gpu_equal_{key}"):
            cand["gpu"] = res[f"dsat_build_gpu_s_{key}"]
        best = min(cand, key=cand.get)
        res[f"dsat_build_s_{key}"] = cand[best]
        info["faster"] = best
        info["n"] = n
        meta["dsat_build"]["cases"][key] = info
        del a, table
        gc.collect()


# ========================================================================= AO frame overhead (issue 5)
def bench_ao_overhead(res, meta, quick):
    import bpy
    from samples import phantoms
    n = 128 if quick else 256
    size = 256 if quick else 512
    reps = 3 if quick else 7
    hu, _, aff, _ = phantoms.torso(n)
    log(f"AO overhead: torso({n}) {hu.shape[::-1]}, CT_SKIN_BONE, {size}^2, Phong vs DSAT vs VOM")
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-ao-"))
    H.fresh()
    obj = H.add_volume(hu, aff, work, name="torso", preset="CT_SKIN_BONE", scale=0.01, modality="CT")
    _, caminfo = H.frame_camera(obj, hu.shape, fill=1.25)
    H.setup_render(size, size, spv=1.0, jitter=False)
    sc = bpy.context.scene
    ds = obj.data.fabrica.dsat
    vo = sc.fabrica.vom
    vo.ao, vo.halo_external, vo.halo_internal = True, True, True
    configs = ("phong", "dsat", "vom")

    def apply(c):
        ds.enabled = c == "dsat"
        vo.enabled = c == "vom"
        bpy.context.view_layer.update()
    descs = {}
    for c in configs:
        apply(c)
        descs[c] = desc_now()
        fx = set(descs[c][0].volumes[0].effects)
        if fx != ({c} if c != "phong" else set()):
            raise RuntimeError(f"snapshot effects {fx} for configuration {c}")
    vom_t = []
    vom_mod = FAB.addon.effects.vom

    def after(c):
        if c == "vom":
            vom_t.append(dict(vom_mod.last_timing))
    f12, imgs = interleaved_f12(configs, apply, reps)
    core = interleaved_core(descs, reps, "view", after=after)
    for c in configs:
        res[f"ao_{c}_f12_ms"] = med_ms(f12[c])
        res[f"ao_{c}_render_view_ms"] = med_ms(core[c])
        H.save_png(imgs[c], OUT / f"ao_overhead_{c}.png")
        log(f"AO {c}: F12 {res[f'ao_{c}_f12_ms']:.0f} ms, render_view {res[f'ao_{c}_render_view_ms']:.0f} ms")
    res["dsat_overhead"] = res["ao_dsat_render_view_ms"] / res["ao_phong_render_view_ms"] - 1.0
    res["dsat_overhead_f12"] = res["ao_dsat_f12_ms"] / res["ao_phong_f12_ms"] - 1.0
    res["vom_overhead"] = res["ao_vom_render_view_ms"] / res["ao_phong_render_view_ms"] - 1.0
    res["vom_overhead_f12"] = res["ao_vom_f12_ms"] / res["ao_phong_f12_ms"] - 1.0
    if vom_t:
        for k in ("maps", "table", "shade", "total"):
            res[f"vom_post_{k}_ms"] = float(np.median([t[k] for t in vom_t])) * 1e3
    res["dsat_darkening_mean"] = float(np.mean(imgs["phong"][..., :3] - imgs["dsat"][..., :3]))
    item = descs["dsat"][0].volumes[0]
    plain = item.effects.get("dsat") or dict(FAB.addon.effects.dsat.DEFAULTS)
    q = FAB.addon.effects.dsat.quantization(item, plain)
    meta["ao"] = {"volume": f"torso({n}) int16 HU {hu.shape[::-1]}", "image": [size, size], "preset": "CT_SKIN_BONE",
                  "reps": reps, "dsat": {k: plain[k] for k in ("size", "octants", "min_opacity", "min_dark")},
                  "dsat_bits": q["bits"], "vom": {k: v for k, v in FAB.addon.effects.vom.plain(vo).items()},
                  "f12_ms": {c: [t * 1e3 for t in f12[c]] for c in configs},
                  "render_view_ms": {c: [t * 1e3 for t in core[c]] for c in configs},
                  "vom_post_ms": [{k: (v * 1e3 if isinstance(v, float) else v) for k, v in t.items()} for t in vom_t],
                  "textures": {"phong": texture_inventory(item, descs["phong"][0].settings, size, size),
                               "dsat": texture_inventory(item, descs["dsat"][0].settings, size, size, dsat_plain=plain),
                               "vom": texture_inventory(item, descs["vom"][0].settings, size, size, vom=True)},
                  "cached_textures_seen": cached_texture_names()}
    apply("phong")
    shutil.rmtree(work, ignore_errors=True)


# ================================================================================================ report
TARGETS = {
    # key: (comparison, target, source)
    "import_over_read_512": ("<=", 3.0, "issue 2"),
    "import_over_read_512_dataobj": ("<=", 3.0, "issue 2 (stricter denominator)"),
    "dvr_vs_vtk_gpu_speedup": (">=", 3.0, "issue 3: >= 3x faster than VTK's GPU mapper"),
    "dvr_vs_vtk_cpu_speedup": (">=", 1.0, "issue 3: faster than VTK's CPU mapper"),
    "disabled_effects_overhead": ("<=", 0.03, "issue 3: disabled effects cost <= 3 %"),
    "demip_over_mip": ("<=", 1.25, "issue 4 (render_item)"),
    "mida_over_dvr": ("<=", 1.0, "issue 4 (render_item)"),
    "mip_vs_vtk_gpu_speedup": (">=", 2.0, "issue 4: Fabrica MIP <= 0.5x VTK GPU MIP (F12)"),
    "dsat_build_s_256": ("<=", 0.3, "issue 5 (s, faster path)"),
    "dsat_build_s_512": ("<=", 3.0, "issue 5 (s, faster path)"),
    "dsat_overhead": ("<=", 0.10, "issue 5 (render_view)"),
    "vom_overhead": ("<=", 0.15, "issue 5 (render_view)"),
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


def _ms(v, nd=0):
    return fmt(v, nd) if isinstance(v, float) else "n/a"


def _verdict_line(key, res, what):
    if key not in res:
        return f"- `{key}`: not measured."
    op, tgt, _ = TARGETS[key]
    return f"- `{key}` = {res[key]:.3f} ({what}; target {op} {tgt:g}): **{verdict(key, res)}**."


def docs_modes(res, meta):
    m = meta.get("modes")
    if not m:
        return []
    g = res.get
    n = m["volume"].split("(")[1].split(")")[0]
    size = m["image"][0]
    pre = f"mode_{n}_{size}"
    p = m["params"]
    L = ["## Render modes and VTK's GPU MIP (issue 4)",
         f"Volume {m['volume']}, preset CT_ANGIO (window {m['window'][0]:.0f} .. {m['window'][1]:.0f} HU), "
         f"{m['spv']:g} sample/voxel, jitter off, image {size}x{size}, perspective camera (fov "
         f"{m['camera_fov_deg']:.1f} deg) framing the box. Mode parameters at their defaults: grey MIP "
         f"(colour map {'on' if p['colormap'] else 'off'}), LMIP threshold {p['lmip_threshold']:g}, MIDA gamma "
         f"{p['mida_gamma']:g}, DeMIP d_w {p['demip_weight']:g} and material threshold "
         f"{p['demip_material_threshold']:g}, sphere weight {p['sphere_weight']:g}. DVR: Blinn-Phong shading "
         f"{'on' if m['dvr_shading'] else 'off'}, empty-space skipping {'on' if m['dvr_ess'] else 'off'}, early "
         "termination 0.99. Interleaved: every mode renders once as a warm-up, then "
         f"{m['reps']} rounds in which every mode renders once; medians. **F12** = `bpy.ops.render.render()`; "
         "**render_item** = `gpu_raycast.render_item` alone (one draw + read-back) in a GPU context.", "",
         "| mode | Fabrica F12 (ms) | render_item (ms) | render_item / MIP | F12 / MIP |", "|---|---|---|---|---|"]
    mip_i, mip_f = g(f"{pre}_mip_render_item_ms"), g(f"{pre}_mip_f12_ms")
    names = {"MIP": "MIP", "DEMIP": "DeMIP", "DEMIP_SPHERE": "DeMIP + colour sphere", "MIDA": "MIDA",
             "LMIP": "LMIP", "DVR": "DVR (shaded)"}
    for mode in MODE_LIST:
        k = mode.lower()
        fi, ff = g(f"{pre}_{k}_render_item_ms"), g(f"{pre}_{k}_f12_ms")
        L.append(f"| {names[mode]} | {_ms(ff)} | {_ms(fi)} | {fmt(fi / mip_i) if fi and mip_i else 'n/a'} | "
                 f"{fmt(ff / mip_f) if ff and mip_f else 'n/a'} |")
    vk = g(f"vtk_gpu_mip_{n}_{size}_ms")
    if vk is not None:
        bf, bi = g(f"{pre}_mip_f12_both_phases_ms"), g(f"{pre}_mip_render_item_both_phases_ms")
        L.append(f"| MIP again: median over the rounds above + {m['reps']} more right after VTK | {_ms(bf)} | "
                 f"{_ms(bi)} | | |")
        L.append(f"| VTK `vtkGPUVolumeRayCastMapper`, `SetBlendModeToMaximumIntensity` | {_ms(vk)} (Render() + "
                 f"read-back) | | {fmt(vk / bi)} | {fmt(vk / bf)} |")
    L.append("")
    L.append(_verdict_line("demip_over_mip", res, "DeMIP render_item / MIP render_item") +
             f" F12 ratio {fmt(g('demip_over_mip_f12', 'n/a'))}; with the colour sphere "
             f"{fmt(g('demip_sphere_over_mip', 'n/a'))} (F12 {fmt(g('demip_sphere_over_mip_f12', 'n/a'))}). DeMIP "
             "does MIP's work plus, at every new running maximum, one TF lookup and a material comparison (and the "
             "depth/sphere colour once per ray). "
             + ("Likely why it costs more than 1.25x here: on llvmpipe a branch taken by any lane of a SIMD group of "
                "pixels is executed by the whole group, and with 8 HU noise the running maximum rises often in the "
                "first part of every ray, so the 'new maximum' branch is nearly always taken by some lane (not "
                "profiled further)." if verdict("demip_over_mip", res) == "MISSED" else ""))
    mida = _verdict_line("mida_over_dvr", res, "MIDA render_item / DVR render_item") + \
        f" F12 ratio {fmt(g('mida_over_dvr_f12', 'n/a'))}."
    if verdict("mida_over_dvr", res) == "MISSED":
        mida += (" Why: with gamma > -1 MIDA cannot stop a ray early (a later, higher maximum still rescales what was "
                 "accumulated) and has no empty-space skipping (the accumulation must see every sample of the "
                 "running maximum, even where the TF opacity is 0), so it marches every ray through the whole box; "
                 "DVR on this volume skips the transparent 40 HU background bricks and stops at 0.99 opacity inside "
                 f"the vessels. Here MIDA costs {fmt(g(f'{pre}_mida_render_item_ms', float('nan')) / mip_i)}x MIP "
                 "(MIP's full traversal plus a TF lookup, opacity correction and the accumulation at every sample), "
                 "while DVR's dearer per-sample shading is applied to far fewer samples.")
    L.append(mida)
    vl = _verdict_line("mip_vs_vtk_gpu_speedup", res, "VTK GPU MIP frame / Fabrica MIP F12 (median over both "
                       "phases); >= 2 means Fabrica takes <= 0.5x VTK's time")
    if "mip_vs_vtk_gpu_speedup_core" in res:
        vl += f" Against render_item: {fmt(g('mip_vs_vtk_gpu_speedup_core'))}x."
    L.append(vl)
    if "vtk" in m:
        L.append(f"- VTK: the same int16 voxels, spacing and origin; colour transfer function grey over the same "
                 "window, scalar opacity 1 (so the pixel is the window-mapped maximum, as Fabrica's grey MIP over "
                 "black), SampleDistance = 1 voxel, AutoAdjustSampleDistances off, jitter off, linear "
                 "interpolation, shading off, the same camera, offscreen EGL in a subprocess; warm-up frame "
                 f"{m['vtk']['warmup_ms']:.0f} ms (not in the median). Same picture: mean |VTK - Fabrica| = "
                 f"{fmt(g('vtk_mip_mean_abs_diff', float('nan')), 4)} (VTK's raw 8-bit value vs Fabrica's linear "
                 f"result, 0..1; {fmt(g('vtk_mip_mean_abs_diff', float('nan')) * 255, 1)}/255), non-black "
                 f"fraction VTK {fmt(g('vtk_mip_coverage', float('nan')))} vs Fabrica "
                 f"{fmt(g('modes_mip_coverage', float('nan')))}. Images: `out/bench/modes_*.png`.")
    elif m.get("vtk_error"):
        L.append(f"- VTK was not measured: {m['vtk_error']}.")
    L.append("- On llvmpipe both 'GPU' renderers are shader code on the same 2 CPU cores, so this compares the two "
             "implementations' work per frame, not GPUs.")
    L.append("")
    return L


def docs_dsat_build(res, meta):
    d = meta.get("dsat_build")
    if not d:
        return []
    g = res.get
    L = ["## DSAT table build (issue 5)",
         f"The exclusive uint32 summed-area table ((n+1)^3) of the densities quantised to {d['bits']} bits over "
         "the volume's value range, from a float32 CT-like volume (the Shepp-Logan head resampled, 8 HU noise; "
         "the build does not depend on the content). **numpy** = `dsat._build_table` = `sat.quantize_densities` + "
         "`sat.sat3d_uint32` (medians of 5 at 256^3, 3 at 512^3, after a warm-up). **GPU** = the same quantisation "
         "+ `sat.build_sat3d_gpu` (float32 upload as R32F, one convert pass into the zero-padded R32UI image, one "
         "compute scan per axis) inside a GPU-context RenderEngine, timed until the table's last layer has been "
         "read back (it depends on every pass), median of 3 (256^3) / 2 (512^3) after compiling the shaders; "
         "checked bit-equal to numpy on the last and the middle layer. Today's render path (`dsat.bind`) uses "
         "the numpy table and uploads it bit-exactly (`sat.upload_uint32_texture_gpu`), timed separately.", "",
         "| size | numpy: quantise (s) | numpy: SAT (s) | **numpy total (s)** | + upload of the numpy table (s) | "
         "**GPU total (s)** | GPU: upload + compute (s) | GPU = numpy | faster | key (s) | target | verdict |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key in ("256", "512"):
        c = d["cases"].get(key)
        if not c:
            continue
        n = c["n"]
        eq = g(f"dsat_build_gpu_equal_{key}")
        gpu_cell = fmt(g(f"dsat_build_gpu_s_{key}", "failed"), 3) if "gpu_error" not in c else "failed"
        k = f"dsat_build_s_{key}"
        L.append(f"| {n}^3 | {fmt(g(f'dsat_build_numpy_quantise_s_{key}', 'n/a'), 3)} | "
                 f"{fmt(g(f'dsat_build_numpy_sat_s_{key}', 'n/a'), 3)} | {fmt(g(f'dsat_build_numpy_s_{key}', 'n/a'), 3)} | "
                 f"{fmt(g(f'dsat_upload_numpy_table_s_{key}', 'n/a'), 3)} | {gpu_cell} | "
                 f"{fmt(g(f'dsat_build_gpu_compute_s_{key}', 'n/a'), 3)} | "
                 f"{'yes' if eq else ('NO' if eq is not None else 'n/a')} | {c.get('faster', '?')} | "
                 f"{fmt(g(k, 'n/a'), 3)} | {TARGETS[k][0]} {TARGETS[k][1]:g} | {verdict(k, res)} |")
        if "gpu_error" in c:
            L.append(f"| | GPU build failed: {c['gpu_error']} | | | | | | | | | | |")
    L.append("")
    L.append("`dsat_build_s_256` / `dsat_build_s_512` = the faster of the two paths (the 'faster' column). On "
             "llvmpipe the compute build runs on the same CPU cores as numpy, plus an upload of the float32 copy "
             "and the read-back barrier, so it is not expected to win here; on a real GPU the scans are "
             "bandwidth-bound and the comparison changes. The numpy table still has to be uploaded for "
             "rendering (the '+ upload' column), once per volume: a TF, window or opacity change never rebuilds "
             "it.")
    L.append("")
    return L


def docs_ao(res, meta):
    a = meta.get("ao")
    if not a:
        return []
    g = res.get
    ds, vo = a["dsat"], a["vom"]
    L = ["## Ambient-occlusion frame overhead (issue 5)",
         f"Volume {a['volume']} (the torso phantom: ribs, spine, heart, aorta, kidneys), preset CT_SKIN_BONE, "
         f"image {a['image'][0]}x{a['image'][1]}, 1 sample/voxel, jitter off, shaded DVR. **Phong** = no effect; "
         f"**DSAT** = defaults (vicinity {ds['size']}, {'8 octants' if ds['octants'] else '1 box'}, "
         f"{a['dsat_bits']}-bit table, applied where the TF opacity > {ds['min_opacity']:g}); **VOM** = AO + "
         f"external + internal halos, vicinity {vo['size'][0]}x{vo['size'][1]} px, {vo['sat_build']} table build. "
         f"Interleaved: one warm-up each (it builds the DSAT table and compiles the variants), then {a['reps']} "
         "rounds of Phong, DSAT, VOM; medians. **render_view** = `frame.render_view` (ray march + read-back + "
         "compositing + the effects' post passes, i.e. VOM's maps, tables and screen-space pass) in a GPU context; "
         "the overhead keys use it (the F12 time adds Blender's fixed per-render cost to both sides, which would "
         "make the ratio look smaller).", "",
         "| configuration | F12 (ms) | render_view (ms) | overhead, render_view | overhead, F12 |",
         "|---|---|---|---|---|"]
    for c, label in (("phong", "Phong (no effect)"), ("dsat", "DSAT AO"), ("vom", "VOM AO + halos")):
        ov = f"{g(f'{c}_overhead'):+.1%}" if c != "phong" and f"{c}_overhead" in res else ""
        ovf = f"{g(f'{c}_overhead_f12'):+.1%}" if c != "phong" and f"{c}_overhead_f12" in res else ""
        L.append(f"| {label} | {_ms(g(f'ao_{c}_f12_ms'))} | {_ms(g(f'ao_{c}_render_view_ms'))} | {ov} | {ovf} |")
    L.append("")
    dl = _verdict_line("dsat_overhead", res, "t_DSAT / t_Phong - 1, render_view")
    if verdict("dsat_overhead", res) == "MISSED":
        dl += (" Why: with the default occlusion volume DSAT adds one R32F `texelFetch` and a smoothstep per shaded "
               "sample (the 8-octant occlusion is precomputed at every corner a shaded sample can use, rebuilt "
               "only on a TF change, not in these frame times); on llvmpipe a branch's code runs for every lane of "
               "a SIMD group, so the 'opaque samples only' test saves nothing and the fetch is paid at every "
               "shaded sample on 2 CPU cores (the thesis's <= 8 % was on a GPU). The per-sample evaluation "
               "(27 table fetches + 8 TF lookups, setting 'Per Sample') costs about 1.8x Phong here.")
    L.append(dl)
    vl = _verdict_line("vom_overhead", res, "t_VOM / t_Phong - 1, render_view")
    if "vom_post_total_ms" in res:
        vl += (f" The post pass (median): maps {g('vom_post_maps_ms'):.1f} ms + tables {g('vom_post_table_ms'):.1f} ms"
               f" + screen-space shade incl. upload and read-back {g('vom_post_shade_ms'):.1f} ms = "
               f"{g('vom_post_total_ms'):.1f} ms; the rest is pass 1's extra RG32F target and its read-back.")
    L.append(vl)
    L.append(f"- DSAT's mean darkening of the image (linear RGB): {fmt(g('dsat_darkening_mean', float('nan')), 4)} "
             "(it is on). Images: `out/bench/ao_overhead_*.png`.")
    L.append("")
    return L


def _mib(b):
    return b / 2 ** 20


def docs_memory(res, meta):
    scenes = []
    mo, ao, db = meta.get("modes"), meta.get("ao"), meta.get("dsat_build")
    if mo and "textures" in mo:
        vol = mo["volume"]
        scenes.append((f"vessels, MIP family ({vol}, {mo['image'][0]}^2)", mo["textures"]["MIP"]))
        scenes.append((f"vessels, DVR ({vol}, {mo['image'][0]}^2)", mo["textures"]["DVR"]))
    if ao and "textures" in ao:
        for c, label in (("phong", "Phong"), ("dsat", "DSAT"), ("vom", "VOM AO + halos")):
            scenes.append((f"torso, {label} ({ao['volume']}, {ao['image'][0]}^2)", ao["textures"][c]))
    if db:
        for key, c in db["cases"].items():
            n = c["n"]
            rows = [{"texture": "GPU build: source (quantised values as float)", "format": "R32F", "dims": [n] * 3,
                     "bytes": n ** 3 * 4, "lifetime": "transient, during the build"},
                    {"texture": "GPU build: DSAT table", "format": "R32UI", "dims": [n + 1] * 3,
                     "bytes": (n + 1) ** 3 * 4, "lifetime": "cached per volume + bits"}]
            scenes.append((f"DSAT table of a {n}^3 volume, GPU build", rows))
    if not scenes:
        return []
    L = ["## GPU memory of Fabrica's textures (issue 5)",
         "Every texture Fabrica allocates for the scenes above, from the allocation sites (`render/gpu_raycast.py`, "
         "`effects/dsat.py`, `effects/sat.py`, `effects/vom.py`): dims x bytes per texel (R8 1, R16 2, R32F/R32UI 4, "
         "RG32F/RGBA16F 8, RGBA32F 16). 'cached' textures live in the texture cache (at most 8 entries) until the "
         "volume, TF or session changes; 'per frame' ones exist during one `render_item`/post pass; 'transient' "
         "ones only during an upload or build (the peak includes them). Uniform buffers (core ~0.3 KiB, mode "
         "0.1 KiB) are left out. On llvmpipe all of this is ordinary RAM.", ""]
    for title, rows in scenes:
        L.append(f"**{title}**")
        L.append("")
        L.append("| texture | format | dims | MiB | lifetime |")
        L.append("|---|---|---|---|---|")
        for r in rows:
            L.append(f"| {r['texture']} | {r['format']} | {' x '.join(str(d) for d in r['dims'])} | "
                     f"{_mib(r['bytes']):.2f} | {r['lifetime']} |")
        cached = sum(r["bytes"] for r in rows if r["lifetime"].startswith("cached"))
        peak = sum(r["bytes"] for r in rows)
        L.append(f"| **total** | | | cached {_mib(cached):.1f}, peak {_mib(peak):.1f} | |")
        L.append("")
    seen = sorted(set((mo or {}).get("cached_textures_seen", [])) | set((ao or {}).get("cached_textures_seen", [])))
    if seen:
        L.append(f"Cross-check: the keys found in the texture cache after these renders were {', '.join(seen)} "
                 "(gradient = the RGBA16F gradients, occ = occupancy), the cached rows above.")
        L.append("")
    return L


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
             "in a fresh process (the kernel's peak-RSS mark, reset just before the import, minus the RSS before it; "
             "ru_maxrss is no measure there: it survives fork + exec, so a child starts with its parent's peak).")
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
        L.append("Same picture? Mean |VTK - Fabrica| (0..1; VTK's 8-bit values / 255) and the fraction of non-black "
                 "pixels "
                 f"(Fabrica non-black: {fmt(g('dvr_coverage', 'n/a'))}):")
        L.append("")
        L.append("| mapper | spv | mean abs diff, VTK raw vs Fabrica linear | VTK raw vs Fabrica sRGB | "
                 "VTK non-black fraction | VTK warm-up frame (ms) |")
        L.append("|---|---|---|---|---|---|")
        for which in ("gpu", "cpu"):
            for k in ("1", "2"):
                L.append(f"| {which} | {k} | {fmt(g(f'vtk_{which}_spv{k}_mean_abs_diff_linear', 'n/a'), 3)} | "
                         f"{fmt(g(f'vtk_{which}_spv{k}_mean_abs_diff_srgb', 'n/a'), 3)} | "
                         f"{fmt(g(f'vtk_{which}_spv{k}_coverage', 'n/a'))} | "
                         f"{fmt(g(f'vtk_{which}_spv{k}_warmup_ms', 'n/a'), 0)} |")
        L.append("")
        L.append("VTK writes its colour values into the 8-bit buffer without sRGB encoding (the MIP comparison "
                 "below shows it: VTK's raw MIP equals Fabrica's linear MIP to ~1/255), so the like-for-like "
                 "column is 'VTK raw vs Fabrica linear'; the sRGB column is kept for comparison with earlier runs "
                 "(it made VTK's picture look darker than it is). Same geometry and silhouette (same camera); "
                 "the fixed-point CPU mapper shades differently (its own lighting model with quantised normals and "
                 "8-bit tables), so the CPU comparison is of comparable work, not of identical images. "
                 "Images: `out/bench/dvr_*.png`.")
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
    L += docs_modes(res, meta)
    L += docs_dsat_build(res, meta)
    L += docs_ao(res, meta)
    L += docs_memory(res, meta)
    path_md.write_text("\n".join(L) + "\n")
    log(f"wrote {path_md} and {path_json}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--import-one")
    ap.add_argument("--split-one")
    ap.add_argument("--docs-only", action="store_true", help="rewrite docs/bench.md from docs/bench.json")
    ap.add_argument("--only", help="comma-separated subset of import,dvr,modes,dsat,ao (writes to out/bench/)")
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
    only = set(a.only.split(",")) if a.only else None
    steps = [("import", lambda: bench_import(res, a.quick)), ("dvr", lambda: bench_dvr(res, meta, a.quick)),
             ("modes", lambda: bench_modes(res, meta, a.quick)),
             ("dsat", lambda: bench_dsat_build(res, meta, a.quick)),
             ("ao", lambda: bench_ao_overhead(res, meta, a.quick))]
    meta["section_seconds"] = {}
    for name, fn in steps:
        if only and name not in only:
            continue
        ts = time.time()
        fn()
        meta["section_seconds"][name] = round(time.time() - ts, 1)
        log(f"section {name}: {meta['section_seconds'][name]:.0f} s")
    meta["seconds"] = round(time.time() - t0, 1)
    try:
        meta["load_avg_1min_at_end"] = os.getloadavg()[0]
    except OSError:
        pass
    write_docs(res, meta, a.quick or bool(only))
    log(f"done in {meta['seconds']:.0f} s")


if __name__ == "__main__":
    main()
