"""GPU memory of Fabrica's textures (issue 5): the inventory of every texture the modes and AO scenes allocate
(common.texture_inventory, from the allocation sites), checked against the texture cache after rendering each
configuration from an empty cache."""
from __future__ import annotations

import shutil

from . import ao, common as C, dsat, modes
from .common import FAB, H

NAME = "memory"
TARGETS = {}


def _measure(title, key, item_of, apply, configs, size, out, res):
    """Render each configuration once (F12) from an empty texture cache; its inventory and what the cache holds."""
    gu = FAB.addon.render.gpu_util
    for c, label in configs:
        apply(c)
        gu.clear()
        H.render()
        keys = gu.cached_keys()
        measured = gu.cached_texture_bytes()
        desc, _ = C.desc_now()
        rows = C.texture_inventory(desc.volumes[0], desc.settings, size, size)
        cached = sum(r["bytes"] for r in rows if r["lifetime"].startswith("cached"))
        peak = sum(r["bytes"] for r in rows)
        inv_names = sorted(r["cache"] for r in rows if r["cache"])
        seen = sorted(str(k[0]) for k in keys)
        ok = inv_names == seen and cached == measured
        p = f"mem_{key}_{c}"
        res[f"{p}_cached_mib"] = C.mib(cached)
        res[f"{p}_peak_mib"] = C.mib(peak)
        res[f"{p}_cache_measured_mib"] = C.mib(measured)
        out.append({"title": f"{title}, {label} ({item_of}, {size}^2)", "rows": rows, "config": c,
                    "cache_keys": seen, "inventory_cache_keys": inv_names, "cache_bytes": measured,
                    "inventory_cached_bytes": cached, "match": ok})
        C.log(f"memory {key} {c}: inventory cached {C.mib(cached):.1f} MiB, cache holds {C.mib(measured):.1f} MiB "
              f"({'match' if ok else 'MISMATCH: ' + ', '.join(seen) + ' vs ' + ', '.join(inv_names)}); peak "
              f"{C.mib(peak):.1f} MiB")


def run(res, meta, quick):
    scenes = []
    obj, arr, _aff, _cam, n, size, work, apply = modes.scene(quick)
    _measure("vessels", "vessels", f"vessel_tree({n}) int16 HU {arr.shape[::-1]}", apply,
             [("MIP", "MIP family"), ("DVR", "DVR")], size, scenes, res)
    shutil.rmtree(work, ignore_errors=True)
    obj, hu, n, size, work, apply = ao.scene(quick)
    _measure("torso", "torso", f"torso({n}) int16 HU {hu.shape[::-1]}", apply,
             [("phong", "Phong"), ("dsat", "DSAT"), ("dsat_per_sample", "DSAT per sample"),
              ("vom", "VOM AO + halos")], size, scenes, res)
    apply("phong")
    shutil.rmtree(work, ignore_errors=True)
    for key, n in dsat.cases(quick):
        rows = [{"texture": "GPU build: source (quantised values as float)", "format": "R32F", "dims": [n] * 3,
                 "bytes": n ** 3 * 4, "lifetime": "transient, during the build", "cache": None},
                {"texture": "GPU build: DSAT table", "format": "R32UI", "dims": [n + 1] * 3,
                 "bytes": (n + 1) ** 3 * 4, "lifetime": "built, then cached per volume + bits", "cache": None}]
        scenes.append({"title": f"DSAT table of a {n}^3 volume, GPU build (`sat.build_sat3d_gpu`; not the render "
                                "path's)", "rows": rows})
    res["mem_inventory_matches_cache"] = int(all(s.get("match", True) for s in scenes))
    meta["memory"] = {"scenes": scenes}


@C.docs_of("memory")
def docs(res, meta, mem):
    L = ["## GPU memory of Fabrica's textures (issue 5)",
         "Every texture Fabrica allocates for the scenes of the modes and AO sections, from the allocation sites "
         "(`render/gpu_raycast.py` march, `render/frame.py` composite, `effects/dsat/` occlusion pass and bind, "
         "`lib/sat.py` upload, `effects/vom/` maps/table/post pass, `render/modes.py` legend): dims x bytes "
         "per texel (R8 1, R16/R16F 2, R32F/R32UI 4, RG32F/RGBA16F 8, RGBA32F 16). 'cached' textures live in the "
         "texture cache (`gpu_util`, least recently used dropped beyond its byte budget) until the volume, TF or "
         "session changes; 'per frame' ones exist during one frame (the march's targets, the composite pass's "
         "RGBA32F + R32F, VOM's table and output); 'transient' ones only during an upload or build (the peak "
         "includes them). DSAT's occlusion is computed on the GPU into the gradient texture's w (no texture of its "
         "own, no upload per TF change); VOM's maps are a compute pass straight from pass 1's output into its "
         "table (no upload, no read-back of pass 1). Uniform buffers (core ~0.3 KiB, mode 0.1 KiB) are left out. "
         "On llvmpipe all of this is ordinary RAM.", "",
         "Check: each configuration was rendered once (F12) from an empty texture cache; the cache's keys and "
         "bytes (`gpu_util.cached_keys()`, `gpu_util.cached_texture_bytes()`) are compared with the inventory's "
         "cached rows ('cache check' under each table).", ""]
    for s in mem["scenes"]:
        rows = s["rows"]
        L += [f"**{s['title']}**", "", "| texture | format | dims | MiB | lifetime |", "|---|---|---|---|---|"]
        for r in rows:
            L.append(f"| {r['texture']} | {r['format']} | {' x '.join(str(d) for d in r['dims'])} | "
                     f"{C.mib(r['bytes']):.2f} | {r['lifetime']} |")
        cached = sum(r["bytes"] for r in rows if r["lifetime"].startswith("cached"))
        peak = sum(r["bytes"] for r in rows)
        L.append(f"| **total** | | | cached {C.mib(cached):.1f}, peak {C.mib(peak):.1f} | |")
        L.append("")
        if "match" in s:
            L.append(f"Cache check: the cache held {', '.join(s['cache_keys'])} = {C.mib(s['cache_bytes']):.2f} MiB; "
                     f"the inventory's cached rows {C.mib(s['inventory_cached_bytes']):.2f} MiB: "
                     f"**{'match' if s['match'] else 'MISMATCH'}**.")
            L.append("")
    return L
