"""The DSAT density table build (issue 5): the render path's numpy build (``dsat.table``) against the GPU compute
build (``sat.build_sat3d_gpu``), interleaved inside one GPU context, at 256^3 and 512^3."""
from __future__ import annotations

import gc
import time

import numpy as np

from . import common as C, targets
from .common import FAB, H

NAME = "dsat"
TARGETS = targets("""
dsat_build_s_256 <= 0.3   issue 5 (s, faster path)
dsat_build_s_512 <= 3.0   issue 5 (s, faster path)
""")


def cases(quick):
    return [("256", 128), ("512", 256)] if quick else [("256", 256), ("512", 512)]


def bench_item(n):
    """A float32 CT-like volume (as the importer stores it) as a SceneDesc VolumeItem, for the render path's own
    functions (``dsat.quantized`` / ``dsat.table`` take an item)."""
    arr, _ = C.ct_volume((n, n, n))
    a = arr.astype(np.float32)
    del arr
    tf = FAB.addon.tf
    return FAB.addon.render.desc.VolumeItem(key=("bench_dsat_build", n), array=a, index_to_world=np.eye(4),
                                            lut=tf.lut_from_stops([(0.0, (0, 0, 0, 0)), (1.0, (1, 1, 1, 1))]),
                                            window=(-1000.0, 3071.0))


def _layer(tex, z, ny1, nx1):
    import gpu
    fb = gpu.types.GPUFrameBuffer(color_slots={"texture": tex, "layer": int(z)})
    with fb.bind():
        buf = fb.read_color(0, 0, nx1, ny1, 1, 0, "UINT")
    buf.dimensions = nx1 * ny1
    return np.asarray(buf, dtype=np.uint32).reshape(ny1, nx1)


def build_rounds(item, bits, n_rounds):
    """Inside one GPU context, interleaved per round: the numpy build exactly as rendering does it
    (``dsat.table(item, bits)`` = ``sat.sat3d_uint32_quantized``: each plane quantised, summed and added to the
    table, no quantised copy of the volume; its derived-data cache emptied first) and the GPU build (the same quantisation + ``sat.build_sat3d_gpu``: float32 upload as R32F, a convert
    pass into the zero-padded R32UI image, one compute scan per axis), timed until the table's last layer is read
    back (it depends on every pass). The last GPU table is compared with numpy's on the last and middle layer; the
    render path's bit-exact upload of the numpy table (``sat.upload_uint32_texture_gpu``) is timed once."""
    D = FAB.addon.effects.dsat
    sat = FAB.addon.lib.sat
    derived = FAB.addon.render.derived

    def forget():
        derived.forget(("dsat_q", item.key, int(bits)))
        derived.forget(("dsat", item.key, int(bits)))

    def fn(_dg):
        small = np.arange(512, dtype=np.uint32).reshape(8, 8, 8)  # compile the compute shaders first
        _layer(sat.build_sat3d_gpu(small), 8, 9, 9)
        derived.value_range(item)  # the value range is cached per volume before any build
        nz1, ny1, nx1 = (n + 1 for n in item.array.shape)
        out = {"numpy": [], "gpu": [], "gpu_quantise": [], "gpu_build": []}
        state = {}

        def numpy_build():
            forget()
            t0 = time.perf_counter()
            S = D.table(item, bits)  # the render path's own call: quantised and summed plane by plane
            t2 = time.perf_counter()
            state["table"] = S
            return t2 - t0

        def gpu_build():
            vmin, vmax = derived.value_range(item)
            t0 = time.perf_counter()
            q, _ = sat.quantize_densities(item.array, vmin, vmax, bits)
            t1 = time.perf_counter()
            tex = sat.build_sat3d_gpu(q)
            top = _layer(tex, nz1 - 1, ny1, nx1)
            t2 = time.perf_counter()
            del q
            out["gpu_quantise"].append(t1 - t0)
            out["gpu_build"].append(t2 - t1)
            state["gpu"] = (tex, top)
            return t2 - t0
        times = C.interleave({"numpy": numpy_build, "gpu": gpu_build}, n_rounds)
        out["numpy"], out["gpu"] = times["numpy"], times["gpu"]
        for k in ("gpu_quantise", "gpu_build"):
            out[k] = out[k][1:]  # the warm-up run of each is not timed
        table = state["table"]
        tex, top = state.pop("gpu")
        mid = _layer(tex, nz1 // 2, ny1, nx1)
        out["equal"] = bool(np.array_equal(top, table[-1]) and np.array_equal(mid, table[nz1 // 2]))
        del tex
        t0 = time.perf_counter()
        up = sat.upload_uint32_texture_gpu(table)
        _layer(up, nz1 - 1, ny1, nx1)
        out["upload_numpy_table"] = time.perf_counter() - t0
        out["table_mib"] = table.nbytes / 2 ** 20
        del up
        state.clear()
        forget()
        return out
    return H.in_gpu_context(fn)


def run(res, meta, quick):
    D = FAB.addon.effects.dsat
    bits = D.bits_for(D.DEFAULTS)
    meta["dsat_build"] = {"bits": bits, "volume": "ct_volume (Shepp-Logan CT resampled + noise), float32 as the "
                          "importer stores it", "cases": {}}
    for key, n in cases(quick):
        item = bench_item(n)
        gc.collect()
        R = (C.rounds(quick) if n <= 256 else max(2, C.rounds(quick) - 3))
        info = {"n": n, "voxels": int(item.array.size), "rounds": R}
        try:
            b = build_rounds(item, bits, R)
        except Exception as e:  # noqa: BLE001 - reported in the docs
            info["error"] = f"{type(e).__name__}: {e}"
            meta["dsat_build"]["cases"][key] = info
            C.log(f"DSAT build {n}^3 failed: {e}")
            continue
        info.update({k: b[k] for k in ("numpy", "gpu", "gpu_build", "equal",
                                       "upload_numpy_table", "table_mib")})
        res[f"dsat_build_numpy_s_{key}"] = C.med(b["numpy"])
        res[f"dsat_build_gpu_s_{key}"] = C.med(b["gpu"])
        res[f"dsat_build_gpu_compute_s_{key}"] = C.med(b["gpu_build"])
        res[f"dsat_upload_numpy_table_s_{key}"] = b["upload_numpy_table"]
        res[f"dsat_build_gpu_equal_{key}"] = int(bool(b["equal"]))
        cand = {"numpy": res[f"dsat_build_numpy_s_{key}"]}
        if b["equal"]:
            cand["gpu"] = res[f"dsat_build_gpu_s_{key}"]
        best = min(cand, key=cand.get)
        res[f"dsat_build_s_{key}"] = cand[best]
        # the spread of the faster path's own rounds (odd vs even), for reading the target verdict
        res[f"dsat_build_s_{key}_noise"] = max(C.split_noise(b[best]), C.median_se(b[best]))
        info["faster"] = best
        meta["dsat_build"]["cases"][key] = info
        C.log(f"DSAT build {n}^3: numpy {res[f'dsat_build_numpy_s_{key}']:.3f} s (quantised and summed plane by "
              f"plane); GPU "
              f"{res[f'dsat_build_gpu_s_{key}']:.3f} s, equal to numpy: {b['equal']}; numpy table upload "
              f"{b['upload_numpy_table']:.3f} s")
        del item
        gc.collect()


@C.docs_of("dsat_build")
def docs(res, meta, d):
    g = res.get
    L = ["## DSAT table build (issue 5)",
         f"The exclusive uint32 summed-area table ((n+1)^3) of the densities quantised to {d['bits']} bits over "
         "the volume's value range, from a float32 CT-like volume (the Shepp-Logan head resampled, 8 HU noise; "
         "the build does not depend on the content). **numpy** = the render path's own `dsat.table(item, bits)` "
         "= `sat.sat3d_uint32_quantized` (each plane quantised, summed along y and x and added to the previous "
         "plane of the table: no quantised copy of the volume; its derived-data cache emptied before each run). "
         "**GPU** = the same quantisation (of the whole volume) + "
         "`sat.build_sat3d_gpu` (float32 upload as R32F, one convert pass into the zero-padded R32UI image, one "
         "compute scan per axis), timed until the table's last layer has been read back (it depends on every "
         "pass); checked bit-equal to numpy on the last and the middle layer. Both inside one GPU-context "
         "RenderEngine, interleaved: one untimed run of each, then rounds of numpy and GPU (rounds per size in "
         "the table); medians. The render path (`dsat.fill_occlusion`, `dsat.bind`) uses the numpy table and "
         "uploads it bit-exactly (`sat.upload_uint32_texture_gpu`), timed once.", "",
         "| size | rounds | **numpy total (s)** | + upload of the numpy table (s) | "
         "**GPU total (s)** | GPU: upload + compute (s) | GPU = numpy | faster | key (s) | spread | "
         "target | verdict |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for key in ("256", "512"):
        c = d["cases"].get(key)
        if not c:
            continue
        n = c["n"]
        k = f"dsat_build_s_{key}"
        if "error" in c:
            L.append(f"| {n}^3 | build failed: {c['error']} | | | | | | | | | | |")
            continue
        eq = g(f"dsat_build_gpu_equal_{key}")
        L.append(f"| {n}^3 | {c.get('rounds', '?')} | "
                 f"{C.fmt(g(f'dsat_build_numpy_s_{key}', 'n/a'), 3)} | "
                 f"{C.fmt(g(f'dsat_upload_numpy_table_s_{key}', 'n/a'), 3)} | "
                 f"{C.fmt(g(f'dsat_build_gpu_s_{key}', 'n/a'), 3)} | "
                 f"{C.fmt(g(f'dsat_build_gpu_compute_s_{key}', 'n/a'), 3)} | "
                 f"{'yes' if eq else ('NO' if eq is not None else 'n/a')} | {c.get('faster', '?')} | "
                 f"{C.fmt(g(k, 'n/a'), 3)} | {C.fmt(g(k + '_noise', 'n/a'), 3)} | {TARGETS[k][0]} {TARGETS[k][1]:g} | "
                 f"{C.verdict(k, res, TARGETS)} |")
    L.append("")
    L.append("`dsat_build_s_256` / `dsat_build_s_512` = the faster of the two paths (the 'faster' column); "
             "'spread' = the larger of |median(odd rounds) / median(even rounds) - 1| and the median's "
             "relative standard error, of that path (its `_noise` key: a time's spread, not a comparison's). On llvmpipe the compute build runs on the same CPU cores as "
             "numpy, plus an upload of the float32 copy and the read-back barrier, so it is not expected to win "
             "here; on a real GPU the scans are bandwidth-bound and the comparison changes. The numpy table still "
             "has to be uploaded for rendering (the '+ upload' column), once per volume: a TF, window or opacity "
             "change never rebuilds it (it re-runs DSAT's occlusion compute pass only).")
    L.append("")
    return L
