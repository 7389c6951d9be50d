"""Import speed and memory (issue 2, issue 21 item 4): CT-like int16 NIfTI at 256^3 and 512x512x300 through
``addon.importer.import_volume``, its steps one by one, against nibabel's own load; memory in fresh processes.

Two times per import: to a *renderable object* (``import_volume`` returned and the volume's arrays are what F12
reads: the import's key, ``import_over_read_512``) and *with the cache written* (the background write of the
.vdb waited for: ``import_with_cache_over_read_512``, what the import cost before it stopped waiting)."""
from __future__ import annotations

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

import numpy as np

from . import common as C, targets
from .common import FAB, H

NAME = "import"
TARGETS = targets("""
import_over_read_512         <= 3.0   issue 2, issue 21 item 4: import to a renderable object
import_over_read_512_dataobj <= 3.0   issue 2 (stricter denominator)
""")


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
        g.transform = FAB.addon.vdb_write._transform(vdb, state["vol"].affine)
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
    """One import: seconds to a renderable object ("total": import_volume returned and the arrays F12 reads are
    there) and with the cache written ("with_cache": the background write waited for), the importer's steps."""
    import bpy
    t0 = time.perf_counter()
    obj, _ = FAB.addon.importer.import_volume(bpy.context, str(path), fmt="nifti", directory=str(directory),
                                              name="bench")
    FAB.addon.readback.volume_arrays(obj)  # what the first frame reads: served from memory
    t1 = time.perf_counter()
    left = FAB.addon.cache_writer.wait()
    t2 = time.perf_counter()
    vdb = FAB.addon.readback.vdb_path(obj.data)
    if left or obj.data.filepath == "":
        j = FAB.addon.cache_writer.job(vdb)
        raise RuntimeError(f"the background write of {vdb} did not land: "
                           f"{(j.state, j.error) if j is not None else 'no job'}")
    steps = obj.data["fabrica_import_seconds"].to_dict() if "fabrica_import_seconds" in obj.data else {}
    t = {"total": t1 - t0, "with_cache": t2 - t0, "background_write": t2 - t1,
         "read": steps.get("read", float("nan")), "convert": steps.get("convert", float("nan")),
         "create_object": steps.get("create_object", float("nan"))}
    size = os.path.getsize(vdb) / 2 ** 20
    H.fresh()
    if os.path.exists(vdb):
        os.unlink(vdb)
    t["vdb_mib"] = size
    return t


def import_memory_child(path):
    """Run in a fresh process (bench.py --import-one): one import with tracemalloc on; peak Python allocations
    and the RSS peak."""
    d = tempfile.mkdtemp(prefix="fabrica-bench-mem-")
    tiny = os.path.join(d, "tiny.nii")  # first-use costs (openvdb, Blender's volume code) out of the measurement
    C.write_nifti(tiny, np.full((8, 8, 8), -1000, np.int16), [1.0, 1.0, 1.0])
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
    """Run in a fresh process (bench.py --split-one): the split steps with the cumulative peak RSS after each."""
    d = tempfile.mkdtemp(prefix="fabrica-bench-mem-")
    steps = split_import(path, d, memory=True)
    shutil.rmtree(d, ignore_errors=True)
    print("RESULT " + json.dumps({k: v for k, v in steps.items() if k.startswith("mem_")}))


def run_child_memory(path, flag="--import-one"):
    p = subprocess.run([sys.executable, str(C.BENCH_PY), flag, str(path)], capture_output=True, text=True,
                       env=dict(os.environ), timeout=900)
    for ln in p.stdout.splitlines():
        if ln.startswith("RESULT "):
            return json.loads(ln[7:])
    raise RuntimeError(f"memory child failed ({p.returncode}): {p.stderr[-2000:]}")


def run(res, meta, quick):
    import nibabel as nib
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-import-"))
    cases = [("256", (256, 256, 256)), ("512", (300, 512, 512))]
    if quick:
        cases = [("256", (128, 128, 128)), ("512", (150, 256, 256))]
    R = C.rounds(quick)
    meta["import"] = {"rounds": R, "cases": {}}
    for key, shape in cases:
        C.log(f"import {key}: generating {shape[::-1]} int16 NIfTI")
        arr, sp = C.ct_volume(shape)
        path = work / f"ct_{key}.nii"
        C.write_nifti(path, arr, sp)
        nbytes = arr.nbytes
        del arr
        gc.collect()
        runs, splits = [], []

        def timed(fn):
            t0 = time.perf_counter()
            fn()
            return time.perf_counter() - t0

        def do_import():
            t0 = time.perf_counter()
            runs.append(import_once(path, work))
            gc.collect()
            return time.perf_counter() - t0

        def do_split():
            t0 = time.perf_counter()
            splits.append(split_import(path, work))
            gc.collect()
            return time.perf_counter() - t0
        # mmap=False: with nibabel's default memory map, asarray(dataobj) returns before reading a byte (the
        # Fabrica reader loads with mmap=False too). Both nibabel baselines run twice per round (the noise floor).
        fns = {"fdata": lambda: timed(lambda: nib.load(str(path), mmap=False).get_fdata(dtype=np.float32)),
               "dataobj": lambda: timed(lambda: np.asarray(nib.load(str(path), mmap=False).dataobj)),
               "import": do_import, "split": do_split}
        labels = C.with_twin(C.with_twin(list(fns), "fdata"), "dataobj")
        fns["fdata" + C.TWIN], fns["dataobj" + C.TWIN] = fns["fdata"], fns["dataobj"]
        fns = {lb: fns[lb] for lb in labels}
        times = C.interleave(fns, R)  # the warm-up import (first openvdb use, page cache) is the untimed one
        runs, splits = runs[1:], splits[1:]
        med = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
        smed = {k: float(np.median([s[k] for s in splits])) for k in splits[0]}
        fdata = C.med(C.pooled(times, "fdata"))
        dataobj = C.med(C.pooled(times, "dataobj"))
        n_fd, n_do = C.noise(times, "import", "fdata"), C.noise(times, "import", "dataobj")
        n_rd = max(C.pair_noise(times, "dataobj"), C.ratio_se([sp["read"] for sp in splits], C.pooled(times, "dataobj")))
        C.log(f"import {key}: renderable {med['total']:.2f}s (read {med['read']:.2f}, convert {med['convert']:.2f}, "
              f"object {med['create_object']:.2f}), with the cache {med['with_cache']:.2f}s; nib fdata "
              f"{fdata:.2f}s (noise {n_fd:.3f}), dataobj {dataobj:.2f}s (noise {n_do:.3f})")
        mem = run_child_memory(path)
        p = f"import_{key}"
        res[f"{p}_file_mib"] = os.path.getsize(path) / 2 ** 20
        res[f"{p}_voxels"] = int(np.prod(shape))
        for k in ("total", "read", "convert", "create_object", "with_cache", "background_write"):
            res[f"{p}_{k}_s"] = med[k]
        res[f"{p}_vdb_mib"] = med["vdb_mib"]
        for k in ("read", "convert", "grid", "file", "total"):
            res[f"{p}_split_{k}_s"] = smed[k]
        res[f"nib_get_fdata_f32_{key}_s"] = fdata
        res[f"nib_asarray_dataobj_{key}_s"] = dataobj
        res[f"import_over_read_{key}"] = med["total"] / fdata
        res[f"import_over_read_{key}_noise"] = n_fd
        res[f"import_over_read_{key}_dataobj"] = med["total"] / dataobj
        res[f"import_over_read_{key}_dataobj_noise"] = n_do
        res[f"import_with_cache_over_read_{key}"] = med["with_cache"] / fdata
        res[f"import_with_cache_over_read_{key}_noise"] = n_fd
        res[f"reader_over_nib_{key}"] = smed["read"] / dataobj
        res[f"reader_over_nib_{key}_noise"] = n_rd
        res[f"{p}_tracemalloc_peak_mib"] = mem["tracemalloc_peak_mib"]
        res[f"{p}_rss_peak_delta_mib"] = mem["rss_peak_delta_mib"]
        res[f"{p}_peak_over_int16_bytes"] = mem["rss_peak_delta_mib"] * 2 ** 20 / nbytes
        res[f"{p}_fresh_process_total_s"] = mem["timings_traced"]["total"]
        for k, v in run_child_memory(path, "--split-one").items():
            res[f"{p}_split_{k}"] = v
        meta["import"]["cases"][key] = {"shape": list(shape), "round_ms": {lb: C.ms_list(ts) for lb, ts in times.items()},
                                        "import_total_s": [r["total"] for r in runs]}
        os.unlink(path)
    shutil.rmtree(work, ignore_errors=True)


def docs(res, meta):
    g = res.get
    if not any(k.startswith("import_") for k in res):
        return []
    reps = meta.get("import", {}).get("rounds")
    L = ["## Import (issue 2)",
         "CT-like int16 NIfTI (uncompressed `.nii`): the Shepp-Logan head resampled to the size, 8 HU noise, "
         "air -1000. Files are freshly written, so every read below comes from the page cache (warm). "
         "`addon.importer.import_volume` = read (addon.readers: nibabel + axis reorder + checks) + the float32 "
         "conversion + create the Blender object/material: the volume renders from memory; the .vdb "
         "(FloatGrid.copyFromArray, openvdb.write) is written meanwhile by a child process at the lowest "
         "priority (addon/cache_writer.py), which the 'with the cache written' rows wait for. Interleaved: after one untimed run of each, "
         f"{reps or '?'} rounds in which nibabel's two loads (each twice: the noise floor), the import and the "
         "split steps run once each, the order rotated per round; medians.", "",
         "| | 256^3 | 512x512x300 |", "|---|---|---|"]
    rows = [("file size (MiB)", "import_{k}_file_mib", 1),
            ("import to a renderable object (s)", "import_{k}_total_s", 2),
            ("  read (s)", "import_{k}_read_s", 2), ("  convert to float32 (s)", "import_{k}_convert_s", 2),
            ("  create object (s)", "import_{k}_create_object_s", 2),
            ("import with the cache written (s)", "import_{k}_with_cache_s", 2),
            ("  the background write after the object (s)", "import_{k}_background_write_s", 2),
            ("split: read_volume (s)", "import_{k}_split_read_s", 2),
            ("split: convert float32 + transpose (s)", "import_{k}_split_convert_s", 2),
            ("split: FloatGrid.copyFromArray (s)", "import_{k}_split_grid_s", 2),
            ("split: openvdb.write (s)", "import_{k}_split_file_s", 2),
            ("VDB file (MiB)", "import_{k}_vdb_mib", 1),
            ("nibabel `get_fdata(float32)` (s)", "nib_get_fdata_f32_{k}_s", 2),
            ("nibabel `asarray(dataobj)` (s)", "nib_asarray_dataobj_{k}_s", 2),
            ("**import / get_fdata(float32)**", "import_over_read_{k}", 2),
            ("  noise floor", "import_over_read_{k}_noise", 3),
            ("import / asarray(dataobj)", "import_over_read_{k}_dataobj", 2),
            ("  noise floor", "import_over_read_{k}_dataobj_noise", 3),
            ("import with the cache written / get_fdata(float32)", "import_with_cache_over_read_{k}", 2),
            ("  noise floor", "import_with_cache_over_read_{k}_noise", 3),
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
        L.append(f"| {label} | {C.fmt(g(pat.format(k='256'), 'n/a'), nd)} | {C.fmt(g(pat.format(k='512'), 'n/a'), nd)} |")
    L.append("")
    L.append("`import_over_read_512` is the import to a renderable object (`import_volume` returned, the arrays "
             "the first frame reads are in memory; the .vdb is still being written by a child process, "
             "docs/import.md) over nibabel's "
             "`nib.load(p, mmap=False).get_fdata(dtype=np.float32)` (the reader's own load into the float32 array "
             "the import produces). `import_over_read_512_dataobj` divides by "
             "`np.asarray(nib.load(p, mmap=False).dataobj)` instead (native int16, no conversion: the stricter "
             "ratio). `import_with_cache_over_read_512`: the same import until its background write has landed "
             "(the old, waiting import). `mmap=False` in both: with nibabel's default memory map `asarray(dataobj)` returns without "
             "reading the voxels, and Fabrica's reader loads with `mmap=False` too. Noise floor of a ratio: the larger of "
             "|median(first load of the round) / median(second load) - 1| of the denominator and the ratio's "
             "standard error from both sides' spread (`common.noise`). Memory: tracemalloc "
             "sees numpy's allocations (and "
             "Python's); the RSS figure also counts OpenVDB's C++ grid and Blender's own load of the grid, measured "
             "in a fresh process (the kernel's peak-RSS mark, reset just before the import, minus the RSS before it; "
             "ru_maxrss is no measure there: it survives fork + exec, so a child starts with its parent's peak).")
    L.append("")
    return L
