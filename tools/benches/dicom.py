"""Compressed DICOM import (issue 19 A): a 300-slice 512 x 512 12-bit CT series in JPEG 2000 lossless (and HTJ2K
lossless) against its uncompressed twin, through ``addon.importer.import_volume`` (read + decode on worker
threads + VDB + object); and the decode alone with 1 worker thread against the default pool."""
from __future__ import annotations

import gc
import glob
import hashlib
import json
import os
import subprocess
import time
from pathlib import Path

import numpy as np

from . import common as C, targets
from .common import FAB, H

NAME = "dicom"
TARGETS = targets("""
import_j2k_over_raw_300 <= 2.5   issue 19 (decode on worker threads)
""")
GEN = C.ROOT / "tests" / "gen" / "dicom_codecs.py"
GEN_PY = C.ROOT / ".venv-gen" / "bin" / "python"
ROUNDS = 5  # an import of the J2K series takes tens of seconds here: 5 interleaved rounds


def corpus(slices, rows, cols):
    """The series (generated once in .venv-gen, cached under out/bench by the generator's content and size)."""
    args = ["--slices", str(slices), "--rows", str(rows), "--cols", str(cols), "--only", "j2k_lossless,htj2k_lossless"]
    key = hashlib.sha1(GEN.read_bytes() + repr(args).encode()).hexdigest()[:12]
    out = C.OUT / f"dicom_{slices}_{key}"
    if not (out / "manifest.json").exists():
        C.log(f"dicom: generating {slices} x {rows} x {cols} (uncompressed, JPEG 2000 and HTJ2K lossless)")
        subprocess.run([str(GEN_PY), str(GEN), str(out), *args], check=True, capture_output=True, timeout=3600)
    return out, json.loads((out / "manifest.json").read_text())


def run(res, meta, quick):
    import bpy
    slices, rows, cols = (60, 256, 256) if quick else (300, 512, 512)
    out, m = corpus(slices, rows, cols)
    folders = {"raw": out / m["references"]["u12"]["folder"], "j2k": out / "j2k_lossless",
               "htj2k": out / "htj2k_lossless"}
    work = Path(H.OUT) / "dicom_import"
    work.mkdir(parents=True, exist_ok=True)
    reads = {}

    def importer(label):
        def fn():
            H.fresh()  # it lets the last round's background write land: else the import would share it (0 s)
            for f in glob.glob(str(work / "*.vdb")):
                os.unlink(f)
            gc.collect()
            t0 = time.perf_counter()
            obj, _ = FAB.addon.importer.import_volume(bpy.context, str(folders[label]), fmt="dicom",
                                                      directory=str(work), name=f"bench_{label}")
            dt = time.perf_counter() - t0
            reads.setdefault(label, []).append(obj.data["fabrica_import_seconds"].to_dict())
            return dt
        return fn

    fns = {lb: importer(lb) for lb in ("raw", "j2k", "htj2k")}
    labels = C.with_twin(list(fns), "raw")
    fns["raw" + C.TWIN] = fns["raw"]
    fns = {lb: fns[lb] for lb in labels}
    R = C.rounds(quick) if quick else ROUNDS
    times = C.interleave(fns, R)
    H.fresh()
    raw = C.med(C.pooled(times, "raw"))
    res["dicom_series_slices"] = slices
    res["dicom_import_raw_300_s"] = raw
    for lb in ("j2k", "htj2k"):
        res[f"dicom_import_{lb}_300_s"] = C.med(times[lb])
        res[f"import_{lb}_over_raw_300"] = C.med(times[lb]) / raw
        res[f"import_{lb}_over_raw_300_noise"] = C.noise(times, lb, "raw")
    C.log(f"dicom: raw {raw:.2f}s, J2K {res['dicom_import_j2k_300_s']:.2f}s "
          f"({res['import_j2k_over_raw_300']:.2f}x, noise {res['import_j2k_over_raw_300_noise']:.3f}), HTJ2K "
          f"{res['dicom_import_htj2k_300_s']:.2f}s ({res['import_htj2k_over_raw_300']:.2f}x)")

    # the decode alone (read + decode of the files, no VDB): one worker against the default pool
    D = FAB.addon.readers.dicom
    files = sorted(glob.glob(str(folders["j2k"] / "*.dcm")))[: max(20, slices // 5)]
    dfns = {"serial": lambda: _timed(lambda: D.decode_series(files, workers=1)),
            "pool": lambda: _timed(lambda: D.decode_series(files))}
    dl = C.with_twin(list(dfns), "serial")
    dfns["serial" + C.TWIN] = dfns["serial"]
    dtimes = C.interleave({lb: dfns[lb] for lb in dl}, R)
    res["dicom_decode_workers"] = D.decode_workers()
    res["dicom_decode_j2k_ms_per_slice_serial"] = C.med(C.pooled(dtimes, "serial")) / len(files) * 1e3
    res["dicom_decode_j2k_ms_per_slice_pool"] = C.med(dtimes["pool"]) / len(files) * 1e3
    res["dicom_decode_pool_over_serial"] = C.med(dtimes["pool"]) / C.med(C.pooled(dtimes, "serial"))
    res["dicom_decode_pool_over_serial_noise"] = C.noise(dtimes, "pool", "serial")
    try:
        res["dicom_machine_load_1min"] = os.getloadavg()[0]
    except OSError:
        pass
    meta["dicom"] = {"rounds": R, "shape": [slices, rows, cols], "cpu_count": os.cpu_count(),
                     "round_s": {lb: [round(t, 3) for t in ts] for lb, ts in times.items()},
                     "decode_round_s": {lb: [round(t, 3) for t in ts] for lb, ts in dtimes.items()},
                     "decode_files": len(files),
                     "file_mib": {lb: sum(os.path.getsize(f) for f in glob.glob(str(p / "*.dcm"))) / 2 ** 20
                                  for lb, p in folders.items()}}


def _timed(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def docs(res, meta):
    g = res.get
    if "import_j2k_over_raw_300" not in res:
        return []
    md = meta.get("dicom", {})
    shape = md.get("shape", [300, 512, 512])
    mib = md.get("file_mib", {})
    L = ["## Compressed DICOM import (issue 19)",
         f"A {shape[0]}-slice {shape[1]} x {shape[2]} 12-bit CT series (tests/gen/dicom_codecs.py: body, lungs, "
         "bone ring, 12 HU noise) as uncompressed files "
         f"({C.fmt(mib.get('raw', 'n/a'), 0)} MiB), JPEG 2000 lossless ({C.fmt(mib.get('j2k', 'n/a'), 0)} MiB, "
         f"OpenJPEG) and HTJ2K lossless ({C.fmt(mib.get('htj2k', 'n/a'), 0)} MiB, OpenJPH), each imported with "
         "`addon.importer.import_volume` (read, decode on worker threads, VDB, object); "
         f"{md.get('rounds', '?')} interleaved rounds, the uncompressed import twice per round (the noise floor), "
         f"medians. {md.get('cpu_count', '?')} cores; 1-minute load average at the end "
         f"{C.fmt(g('dicom_machine_load_1min', 'n/a'), 1)}.", "",
         "| | seconds | / uncompressed | noise floor |", "|---|---|---|---|",
         f"| uncompressed | {C.fmt(g('dicom_import_raw_300_s', 'n/a'))} | 1 | |",
         f"| JPEG 2000 lossless | {C.fmt(g('dicom_import_j2k_300_s', 'n/a'))} | "
         f"**{C.fmt(g('import_j2k_over_raw_300', 'n/a'))}** | {C.fmt(g('import_j2k_over_raw_300_noise', 'n/a'), 3)} |",
         f"| HTJ2K lossless | {C.fmt(g('dicom_import_htj2k_300_s', 'n/a'))} | "
         f"{C.fmt(g('import_htj2k_over_raw_300', 'n/a'))} | {C.fmt(g('import_htj2k_over_raw_300_noise', 'n/a'), 3)} |",
         "",
         f"Decode alone ({md.get('decode_files', '?')} J2K files: read + decode): "
         f"{C.fmt(g('dicom_decode_j2k_ms_per_slice_serial', 'n/a'), 1)} ms a slice on one worker, "
         f"{C.fmt(g('dicom_decode_j2k_ms_per_slice_pool', 'n/a'), 1)} ms with the pool of "
         f"{g('dicom_decode_workers', '?')} workers (pool / serial {C.fmt(g('dicom_decode_pool_over_serial', 'n/a'))}, "
         f"noise {C.fmt(g('dicom_decode_pool_over_serial_noise', 'n/a'), 3)}).", "",
         C.verdict_line("import_j2k_over_raw_300", res, TARGETS, "JPEG 2000 import / uncompressed import"), ""]
    return L
