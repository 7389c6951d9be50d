"""Bench section: volumetric unsharp masking and the multi-scale hierarchy (issue 9, thesis 4.3, Tables 4.1, 4.2).

    unsharp_1level_overhead          F12 of lightening + darkening on ONE level (2) over plain Phong - 1
    unsharp_2level_overhead          F12 with two levels (the defaults: lightening 3, darkening 2) over Phong - 1
    (medians over >= 7 rounds of the per-round ratio: each round renders Phong, one level, two levels, Phong again
    back to back; ``<key>_noise``: Phong again against Phong the same way; ``<key>_core``: the ray march alone,
    gpu_raycast.render_item inside one GPU context, interleaved the same way)
    hierarchy_build_over_import_512  building the levels the default settings use (3 and 2, numpy, exact block
                                     means, float16 as uploaded) for a 512^3 int16 CT / that scan's import time
                                     through addon.importer.import_volume (read NIfTI, write VDB, make the object)
    hierarchy_23_memory_fraction     levels 2 + 3 as uploaded (R16F, 2 bytes per texel) / the volume as int16

The section interface (tools/bench.py runs every section): NAME, TARGETS, run(res, meta, quick), docs(res, meta).
Run alone: ``FABRICA_ZIP=dist/fabrica-0.1.0-linux_x64.zip .venv/bin/python tools/benches/unsharp.py [--quick]`` writes
out/bench_unsharp.json and out/bench_unsharp.md.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
from benches import targets  # noqa: E402
import numpy as np  # noqa: E402

FAB = H.FAB
NAME = "unsharp"
TARGETS = targets("""
unsharp_1level_overhead         <= 0.2   issue 9 (thesis Table 4.2: up to 20 % with one level; F12)
unsharp_2level_overhead         <= 0.5   issue 9 (thesis Table 4.2: up to 50 % with two levels; F12)
hierarchy_build_over_import_512 <= 0.1   issue 9 (thesis Table 4.1: ~10x faster than loading)
hierarchy_23_memory_fraction    <= 1/6   thesis 4.3: levels 2 + 3 < 1/6 of the volume
""")
CONFIGS = {  # name -> unsharp settings (None: plain Phong)
    "phong": None,
    "one_level": dict(lighten=True, darken=True, lighten_level="2", darken_level="2"),
    "two_levels": dict(lighten=True, darken=True, lighten_level="3", darken_level="2"),
    "phong_again": None,
}


def log(*a):
    print("[bench unsharp]", *a, flush=True)


def apply(obj, cfg):
    import bpy
    u = obj.data.fabrica.unsharp
    u.enabled = cfg is not None
    for k, v in (cfg or {}).items():
        setattr(u, k, v)
    obj.data.update_tag()
    bpy.context.view_layer.update()


def med(ts):
    return float(np.median(ts))


def paired(times, c, base="phong"):
    return H.paired(times, c, base)


# ----------------------------------------------------------------------------------------------- frame cost
def bench_overhead(res, meta, quick):
    n, size, rounds, hu, _lab, aff, work = H.torso_bench(quick, "unsharp", 9)
    obj = H.add_volume(hu, aff, work, name="torso", preset="CT_SKIN_BONE", scale=0.01, modality="CT")
    H.frame_camera(obj, hu.shape, fill=1.25)
    H.setup_render(size, size, spv=2.0, jitter=False)
    log(f"overhead: torso({n}) {hu.shape[::-1]}, CT_SKIN_BONE, {size}^2, 2 samples/voxel, {rounds} rounds")
    f12, imgs = H.frame_times(CONFIGS, rounds, lambda c: apply(obj, CONFIGS[c]))
    # the ray march alone (one draw + read-back), interleaved inside one GPU context
    descs = {}
    for c, cfg in CONFIGS.items():
        apply(obj, cfg)
        descs[c] = H.in_gpu_context(lambda dg: H.scene_desc(dg))
    apply(obj, None)

    def core(_dg):
        gr = FAB.addon.render.gpu_raycast
        out = {c: [] for c in descs}
        for c, (d, v) in descs.items():
            gr.render_item(d.volumes[0], v, d.settings)
        for _ in range(rounds):
            for c, (d, v) in descs.items():
                t0 = time.perf_counter()
                gr.render_item(d.volumes[0], v, d.settings)
                out[c].append(time.perf_counter() - t0)
        return out
    cores = H.in_gpu_context(core)
    noise = abs(paired(f12, "phong_again"))
    for key, c in (("unsharp_1level_overhead", "one_level"), ("unsharp_2level_overhead", "two_levels")):
        res[key] = paired(f12, c)
        res[key + "_noise"] = noise
        res[key + "_core"] = paired(cores, c)
        res[key + "_core_noise"] = abs(paired(cores, "phong_again"))
    for c in CONFIGS:
        res[f"unsharp_{c}_f12_ms"] = med(f12[c]) * 1e3
        res[f"unsharp_{c}_core_ms"] = med(cores[c]) * 1e3
        H.save_png(imgs[c], H.OUT / f"unsharp_overhead_{c}.png")
    item = descs["two_levels"][0].volumes[0]
    U = FAB.addon.effects.unsharp
    res["unsharp_levels_23_bytes_torso"] = float(U.level_bytes(item, dict(U.DEFAULTS)))
    meta["unsharp_overhead"] = {
        "volume": f"torso({n}) int16 HU {hu.shape[::-1]}", "image": [size, size], "spv": 2.0,
        "preset": "CT_SKIN_BONE", "rounds": rounds, "configs": {c: cfg for c, cfg in CONFIGS.items()},
        "f12_ms": {c: [t * 1e3 for t in f12[c]] for c in f12},
        "core_ms": {c: [t * 1e3 for t in cores[c]] for c in cores},
        "level_textures": [list(k[:1]) + [k[2]] for k in FAB.addon.render.gpu_util.cached_keys() if k[0] == "level"]}
    log(f"F12 ms: " + ", ".join(f"{c} {res[f'unsharp_{c}_f12_ms']:.0f}" for c in CONFIGS) +
        f"; 1 level {res['unsharp_1level_overhead']:+.3f}, 2 levels {res['unsharp_2level_overhead']:+.3f} "
        f"(noise {noise:.3f}); core {res['unsharp_1level_overhead_core']:+.3f} / "
        f"{res['unsharp_2level_overhead_core']:+.3f} (noise {res['unsharp_1level_overhead_core_noise']:.3f})")
    H.fresh()
    shutil.rmtree(work, ignore_errors=True)


# ----------------------------------------------------------------------------------------------- hierarchy build
def ct_volume_512(n=512, seed=0):
    """A 512^3 int16 CT: the Shepp-Logan head phantom (HU) at 256^3, nearest-upsampled, plus 8 HU noise."""
    from samples import phantoms
    base, _aff, _ = phantoms.shepp_logan_3d(256)
    idx = np.minimum((np.arange(n) * (256 / n)).astype(np.int64), 255)
    out = np.empty((n, n, n), np.int16)
    rng = np.random.default_rng(seed)
    for k in range(n):
        sl = base[idx[k]][idx][:, idx].astype(np.float32) + rng.standard_normal((n, n), dtype=np.float32) * 8.0
        out[k] = np.clip(np.rint(sl), -1024, 3071).astype(np.int16)
    return out


def write_nifti(path, arr_zyx, spacing=(0.5, 0.5, 0.5)):
    import nibabel as nib
    aff = np.diag([-spacing[0], -spacing[1], spacing[2], 1.0])
    img = nib.Nifti1Image(arr_zyx.transpose(2, 1, 0), aff)
    img.header.set_data_dtype(np.int16)
    img.header.set_xyzt_units("mm")
    nib.save(img, str(path))


def bench_build(res, meta, quick):
    import bpy
    n = 256 if quick else 512
    reps = 2 if quick else 3
    U = FAB.addon.effects.unsharp
    D = FAB.addon.render.derived
    work = Path(tempfile.mkdtemp(prefix="fabrica-bench-hier-"))
    arr = ct_volume_512(n)
    path = work / "ct.nii"
    write_nifti(path, arr)
    del arr
    imports, builds, per_level = [], [], {}
    ks = U.levels_used(U.DEFAULTS)
    for r in range(reps):
        H.fresh()  # the last round's cache landed: remove it, so that this import reads the scan again
        for f in work.glob("*.vdb"):
            os.unlink(f)
        t0 = time.perf_counter()
        obj, _ = FAB.addon.importer.import_volume(bpy.context, str(path), fmt="nifti", directory=str(work),
                                                  name="ct", modality="CT")
        imports.append(time.perf_counter() - t0)
        va = FAB.addon.readback.read_cached(FAB.addon.readback.vdb_path(obj.data))  # what the renderer reads
        item = FAB.addon.render.desc.VolumeItem(key=("bench_hier", r), array=va.array, index_to_world=np.eye(4),
                                                lut=np.zeros((2, 4)), window=(0.0, 1.0))
        # no density_unorm16 first: the renderer quantises on the GPU, so the levels quantise their own slabs and
        # that time is part of the build
        t0 = time.perf_counter()
        lv = FAB.addon.effects.unsharp.hierarchy_levels(item, ks)  # what the render does (unsharp.bind): one pass for the levels used
        builds.append(time.perf_counter() - t0)
        for k in ks:  # each level alone as well (its own quantisation of the volume), for the per-level column
            D.clear()
            t1 = time.perf_counter()
            FAB.addon.effects.unsharp.hierarchy_level(item, k)
            per_level.setdefault(k, []).append(time.perf_counter() - t1)
        shape = va.array.shape
        lv_bytes = {k: int(FAB.addon.effects.unsharp.hierarchy_level(item, k).nbytes) for k in (2, 3)}
        del va, item, lv
    res[f"hierarchy_build_s_{n}"] = med(builds)
    res[f"import_s_{n}"] = med(imports)
    res["hierarchy_build_over_import_512" if n == 512 else f"hierarchy_build_over_import_{n}"] = \
        med(builds) / med(imports)
    vol_bytes = math.prod(shape) * 2
    res["hierarchy_23_memory_fraction"] = (lv_bytes[2] + lv_bytes[3]) / vol_bytes
    meta["hierarchy_build"] = {"volume": f"{n}^3 int16 CT (Shepp-Logan 256^3 upsampled + 8 HU noise), NIfTI",
                               "levels": ks, "reps": reps, "import_s": imports, "build_s": builds,
                               "per_level_s": {str(k): v for k, v in per_level.items()},
                               "import_timings_last": obj.data["fabrica_import_seconds"].to_dict(),
                               "levels_23_bytes": lv_bytes, "volume_int16_bytes": vol_bytes}
    log(f"{n}^3: import {med(imports):.2f} s, levels {ks} {med(builds):.3f} s "
        f"({', '.join(f'{k}: {med(v):.3f}' for k, v in per_level.items())}), ratio {med(builds) / med(imports):.3f}; "
        f"levels 2+3 {sum(lv_bytes.values()) / 2 ** 20:.1f} MiB = {res['hierarchy_23_memory_fraction']:.4f} of int16")
    H.fresh()
    shutil.rmtree(work, ignore_errors=True)


def run(res, meta, quick):
    try:
        meta["unsharp_load_avg_at_start"] = os.getloadavg()
    except OSError:
        pass
    bench_overhead(res, meta, quick)
    bench_build(res, meta, quick)


# ----------------------------------------------------------------------------------------------- docs
def docs(res, meta):
    g = res.get
    ov = meta.get("unsharp_overhead", {})
    hb = meta.get("hierarchy_build", {})
    lines = ["## Volumetric unsharp masking and the hierarchy (issue 9)", "",
             "| key | measured | noise | target | |", "|---|---|---|---|---|"]
    for key, (op, tgt, src) in TARGETS.items():
        v = g(key)
        noise = g(key + "_noise")
        lines.append(f"| `{key}` | {v:.3f} | {'' if noise is None else f'{noise:.3f}'} | {op} {tgt:.3g} ({src}) | "
                     f"{H.target_verdict(TARGETS, res, key)} |" if v is not None else f"| `{key}` | not measured | | {op} {tgt:.3g} | |")
    lines += ["", f"- Frame cost: {ov.get('volume', '?')} at {ov.get('image', '?')}, {ov.get('spv', '?')} samples per "
              f"voxel, {ov.get('preset', '?')} (semi-transparent skin: most samples are shaded), {ov.get('rounds', '?')} "
              "interleaved rounds of F12 (bpy.ops.render.render): Phong "
              f"{g('unsharp_phong_f12_ms', float('nan')):.0f} ms, one level (2 for both) "
              f"{g('unsharp_one_level_f12_ms', float('nan')):.0f} ms, two levels (3 lighten, 2 darken) "
              f"{g('unsharp_two_levels_f12_ms', float('nan')):.0f} ms; Phong again "
              f"{g('unsharp_phong_again_f12_ms', float('nan')):.0f} ms (the noise column). The ray march alone "
              f"(render_item): one level {g('unsharp_1level_overhead_core', float('nan')):+.3f}, two levels "
              f"{g('unsharp_2level_overhead_core', float('nan')):+.3f} (noise "
              f"{g('unsharp_1level_overhead_core_noise', float('nan')):.3f}).",
              f"- Hierarchy build: {hb.get('volume', '?')}; levels {hb.get('levels', '?')} (the defaults) in "
              f"{g('hierarchy_build_s_512', float('nan')):.3f} s against an import of "
              f"{g('import_s_512', float('nan')):.2f} s (median of {hb.get('reps', '?')}), the 16-bit "
              f"quantisation of each slab included (the renderer quantises its own copy on the GPU).",
              "- Memory: levels 2 + 3 as uploaded (R16F) over the int16 volume; as float32 they would be twice that.",
              ""]
    return lines


def main():
    import argparse
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    res, meta = {}, {"machine": H.machine_info()}
    t0 = time.perf_counter()
    run(res, meta, a.quick)
    meta["seconds"] = time.perf_counter() - t0
    try:
        meta["load_avg_at_end"] = os.getloadavg()
    except OSError:
        pass
    out = H.ROOT / "out"
    (out / "bench_unsharp.json").write_text(json.dumps({**res, "meta": meta}, indent=1))
    (out / "bench_unsharp.md").write_text("\n".join(docs(res, meta)) + "\n")
    print("\n".join(docs(res, meta)))


if __name__ == "__main__":
    main()
