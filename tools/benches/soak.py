"""Bench section: long runs (issue 13, part 6). ``make soak`` runs it alone.

- **F12 soak**: two scans (the torso CT with its labels, the vessel tree) in one scene; ``N_F12`` (200)
  consecutive F12s (``bpy.ops.render.render()``), with settings changed at random (seeded) before each: each
  volume's render mode, shading, every registered effect that has an ``enabled`` toggle (DSAT, VOM and its
  AO/halo switches, cross-sections, any later one), the TF ramp (stops moved, alpha), window, opacity, and the
  camera (an orbit at a random angle and distance). A warm-up renders every mode and every effect combination
  once first (so each shader variant is compiled before the measurement starts), then ``N_WARM`` random F12s.
  - ``soak_rss_growth``: (RSS after the soak - RSS after the warm-up) / RSS after the warm-up (glibc heap trimmed
    before each reading, as the engine does after builds); both readings in one *probe* state (the same seeded
    random settings rendered once at each end), so a cache entry whose size depends on the last frame's settings
    (e.g. DSAT's occlusion grid step, one entry per volume) is the same at both ends;
  - ``soak_gpu_tex_growth``: the same for the bytes of Fabrica's cached GPU textures
    (addon/render/gpu_util.cached_texture_bytes);
  - ``soak_f12_failed``: F12s that did not finish or drew nothing.
- **Import soak**: ``N_CYCLES`` (20) cycles of: import a scan with File > Import (the operator, into the saved
  .blend's //fabrica_cache; odd cycles another modality, so a new .vdb is written every time), F12, delete the
  object (``bpy.data.objects.remove``), purge orphans (what saving and reopening does), Clean Unused Caches.
  - ``soak_leaked_datablocks``: datablocks of every kind more than before the cycles (0);
  - ``soak_files_left``: files left in the cache folder (0); ``soak_readback_left``: read-back entries of deleted
    files (0);
  - ``soak_import_rss_growth``: RSS after the cycles over RSS after the first two.

    FABRICA_ZIP=dist/fabrica-0.1.0-linux_x64.zip .venv/bin/python tools/benches/soak.py [--quick] [--seed N]

Standalone it merges its keys into docs/bench.json (``meta.soak``) and writes docs/soak.md (``--quick``: out/bench/).
"""
from __future__ import annotations

import gc
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
from benches import targets  # noqa: E402
import numpy as np  # noqa: E402

import bpy  # noqa: E402

NAME = "soak"
TARGETS = targets("""
soak_rss_growth        <= 0.05  issue 13: RSS growth over 200 F12s with random settings, after a warm-up
soak_gpu_tex_growth    <= 0.05  issue 13: GPU texture memory growth over the same F12s
soak_leaked_datablocks <= 0.0   issue 13: datablocks left by 20 import/delete cycles
soak_files_left        <= 0.0   issue 13: files left in the cache folder after the cycles
soak_f12_failed        <= 0.0   every F12 of the soak finishes and draws
""")
FAB = H.FAB
N_F12, N_WARM, N_CYCLES = 200, 60, 20  # warm-up: until the TF-keyed caches are at their caps (32 LUTs, 4 per volume)
MODES = ("DVR", "MIP", "MINIP", "LMIP", "MIDA", "DEMIP", "DEMIP_SPHERE")
DATA_KINDS = ("objects", "meshes", "volumes", "materials", "node_groups", "images", "textures", "cameras",
              "lights", "worlds", "collections", "actions")


def log(*a):
    print("[soak]", *a, flush=True)


def rss_mib():
    gc.collect()
    FAB.addon.memory.trim()
    return H.current_rss_mib()


def datablocks():
    return {k: len(getattr(bpy.data, k)) for k in DATA_KINDS}


def toggles():
    """(owner getter, effect module) for every registered effect with an ``enabled`` toggle."""
    out = []
    for eff in FAB.addon.effects.ALL:
        s = getattr(eff, "Settings", None)
        if s is not None and "enabled" in s.__annotations__:
            out.append(eff)
    return out


def owner_of(eff, vol_obj):
    if getattr(eff, "SCOPE", "volume") == "scene":
        return getattr(bpy.context.scene.fabrica, eff.NAME)
    return getattr(vol_obj.data.fabrica, eff.NAME)


def random_ramp(rng, obj):
    mat = FAB.addon.tf.find_material(obj.data)
    ramp = mat.node_tree.nodes[FAB.addon.tf.RAMP_NODE].color_ramp
    els = ramp.elements
    while len(els) > 1:
        els.remove(els[-1])
    pos = np.sort(rng.uniform(0.05, 0.95, int(rng.integers(2, 5))))
    els[0].position, els[0].color = 0.0, (0, 0, 0, 0)
    for p in pos:
        e = els.new(float(p))
        e.color = (*rng.uniform(0.2, 1.0, 3), float(rng.uniform(0.0, 0.9)))


def place_camera(cam, centre, radius, rng):
    az, el = rng.uniform(0, 2 * math.pi), rng.uniform(-0.6, 0.9)
    dist = radius * rng.uniform(2.2, 3.5)
    d = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    from mathutils import Vector
    cam.location = tuple(centre + d * dist)
    cam.rotation_euler = Vector(tuple(-d)).to_track_quat("-Z", "Y").to_euler()
    cam.data.clip_start, cam.data.clip_end = dist * 0.05, dist * 4


def randomise(rng, vols, cam, centre, radius, effs):
    for o in vols:
        fs = o.data.fabrica
        fs.mode = str(rng.choice(MODES))
        fs.shading = bool(rng.random() < 0.8)
        lo, hi = float(o.data["fabrica_value_min"]), float(o.data["fabrica_value_max"])
        fs.window_center = float(rng.uniform(lo + 0.2 * (hi - lo), lo + 0.7 * (hi - lo)))
        fs.window_width = float(rng.uniform(0.2, 1.2) * (hi - lo))
        fs.opacity_scale = float(rng.uniform(0.3, 2.5))
        if rng.random() < 0.5:
            random_ramp(rng, o)
    for eff in effs:
        for o in (vols if getattr(eff, "SCOPE", "volume") == "volume" else vols[:1]):
            owner_of(eff, o).enabled = bool(rng.random() < 0.4)
    vom = getattr(bpy.context.scene.fabrica, "vom", None)
    if vom is not None:
        vom.ao, vom.halo_external, vom.halo_internal = (bool(rng.random() < p) for p in (0.8, 0.4, 0.3))
    place_camera(cam, centre, radius, rng)


def tex_kinds():
    """Cached texture bytes per kind (the key's first element): which cache grows, if one does."""
    out = {}
    for k, (_t, b) in FAB.addon.render.gpu_util._tex_cache.items():
        out[str(k[0])] = out.get(str(k[0]), 0) + b
    return out


def render_ok():
    t0 = time.perf_counter()
    try:
        r = bpy.ops.render.render()
    except RuntimeError as e:
        log("F12 failed:", e)
        return False, time.perf_counter() - t0
    c = FAB.api.last_render().get("Combined")
    return (r == {"FINISHED"} and c is not None and np.isfinite(c).all()), time.perf_counter() - t0


def build_scene(d, quick):
    from samples import phantoms
    n = 48 if quick else 96
    hu, labels, aff, _ = phantoms.torso(n)
    torso = H.add_volume(hu.astype(np.float32), aff, d, name="torso", preset="CT_SKIN_BONE",
                         labels=labels.astype(np.int32))
    vt, vaff, _ = phantoms.vessel_tree(n)
    vessels = H.add_volume(vt.astype(np.float32), vaff, d, name="vessels", preset="CT_ANGIO")
    vessels.location.x += 2.2
    bpy.context.view_layer.update()
    cam, info = H.frame_camera(torso, hu.shape)
    res = 128 if quick else 256
    H.setup_render(res, res, spv=1.0, jitter=True)
    c1, r1 = H.volume_box_world(torso, hu.shape)
    c2, r2 = H.volume_box_world(vessels, vt.shape)
    centre = (c1 + c2) / 2
    radius = max(np.linalg.norm(c1 - centre) + r1, np.linalg.norm(c2 - centre) + r2)
    return [torso, vessels], cam, centre, radius


def f12_soak(res, meta, quick, d, seed):
    rng = np.random.default_rng(seed)
    H.fresh()
    vols, cam, centre, radius = build_scene(d, quick)
    effs = toggles()
    meta["effects_toggled"] = [e.NAME for e in effs]
    fails = 0
    # warm-up 1: every mode with all effects off, then DVR with every subset of the toggled effects
    for eff in effs:
        for o in vols:
            owner_of(eff, o).enabled = False
    for m in MODES:
        for o in vols:
            o.data.fabrica.mode = m
        fails += not render_ok()[0]
    for mask in range(1 << len(effs)):
        for o in vols:
            o.data.fabrica.mode = "DVR"
        for i, eff in enumerate(effs):
            for o in vols:
                owner_of(eff, o).enabled = bool(mask >> i & 1)
        fails += not render_ok()[0]
    n_warm = 5 if quick else N_WARM
    for _ in range(n_warm):  # warm-up 2: random settings
        randomise(rng, vols, cam, centre, radius, effs)
        fails += not render_ok()[0]
    # growth is measured in one probe state (the same random settings, rendered once, at both ends): a cache
    # entry whose size depends on the last frame's settings (DSAT's grid step, one per volume) is then the same
    # size at both ends, and only what the frames in between left behind shows as growth

    def probe():
        randomise(np.random.default_rng(seed + 1000), vols, cam, centre, radius, effs)
        return render_ok()[0]
    fails += not probe()
    tex0, rss0 = FAB.addon.render.gpu_util.cached_texture_bytes(), rss_mib()
    kinds0 = tex_kinds()
    n = 30 if quick else N_F12
    times, rss_trace = [], []
    t_all = time.perf_counter()
    for i in range(n):
        randomise(rng, vols, cam, centre, radius, effs)
        ok, t = render_ok()
        fails += not ok
        times.append(t)
        if (i + 1) % 25 == 0:
            rss_trace.append(round(rss_mib(), 1))
            log(f"F12 {i + 1}/{n}: {t * 1000:.0f} ms, RSS {rss_trace[-1]:.0f} MiB, textures "
                f"{FAB.addon.render.gpu_util.cached_texture_bytes() / 2 ** 20:.1f} MiB")
    tex_last = FAB.addon.render.gpu_util.cached_texture_bytes()
    fails += not probe()
    tex1, rss1 = FAB.addon.render.gpu_util.cached_texture_bytes(), rss_mib()
    kinds1 = tex_kinds()
    res["soak_gpu_tex_last_frame_mib"] = tex_last / 2 ** 20  # after the last random frame (settings-dependent)
    meta["tex_kinds_mib"] = {k: [round(kinds0.get(k, 0) / 2 ** 20, 3), round(kinds1.get(k, 0) / 2 ** 20, 3)]
                             for k in sorted(set(kinds0) | set(kinds1))}
    res["soak_rss_growth"] = (rss1 - rss0) / rss0
    res["soak_gpu_tex_growth"] = (tex1 - tex0) / max(tex0, 1)
    res["soak_f12_failed"] = float(fails)
    res["soak_f12_count"] = float(n)
    res["soak_f12_ms_median"] = float(np.median(times) * 1000)
    res["soak_f12_ms_p95"] = float(np.percentile(times, 95) * 1000)
    res["soak_rss_after_warmup_mib"] = rss0
    res["soak_gpu_tex_after_warmup_mib"] = tex0 / 2 ** 20
    meta["f12"] = {"count": n, "warmup": len(MODES) + (1 << len(effs)) + n_warm, "seconds": time.perf_counter() - t_all,
                   "rss_trace_mib": rss_trace, "rss_mib": [rss0, rss1], "tex_mib": [tex0 / 2 ** 20, tex1 / 2 ** 20],
                   "image": bpy.context.scene.render.resolution_x, "volume_n": vols[0].data["fabrica_dims"][0]}


def import_soak(res, meta, quick, d):
    import nibabel as nib
    from samples import phantoms
    H.fresh()
    blend = os.path.join(d, "soak.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    hu, aff, _ = phantoms.shepp_logan_3d(48 if quick else 96)
    src = os.path.join(d, "head.nii.gz")
    nib.save(nib.Nifti1Image(np.ascontiguousarray(hu.transpose(2, 1, 0)), np.diag([-1.0, -1.0, 1.0, 1.0]) @ aff), src)
    H.add_camera((0.0, -6.0, 0.0), (0.0, 0.0, 0.0))
    H.setup_render(96, 96)
    render_ok()  # Blender's own 'Render Result' image exists from the first F12 on: count from here
    before = datablocks()
    cache = FAB.addon.importer.cache_dir()
    n = 5 if quick else N_CYCLES
    rss_after2 = None
    fails = 0
    for i in range(n):
        r = bpy.ops.fabrica.import_volume(filepath=src, preset="CT_BONE" if i % 2 else "AUTO", setup_scene=True,
                                          format="AUTO", scale=0.01 if i % 2 == 0 else 0.011)
        obj = bpy.context.view_layer.objects.active
        obj.data["soak_cycle"] = i
        fails += r != {"FINISHED"}
        fails += not render_ok()[0]
        bpy.data.objects.remove(obj)
        bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=False, do_recursive=True)
        bpy.ops.fabrica.clean_caches()
        render_ok()  # the engine forgets the deleted volume's arrays and textures at its next frame
        if i == 1:
            rss_after2 = rss_mib()
    after = datablocks()
    bpy.ops.wm.save_mainfile()
    left = sorted(os.listdir(cache)) if os.path.isdir(cache) else []
    rb_left = [k for k in FAB.addon.readback._CACHE if not os.path.exists(k[0])]
    res["soak_leaked_datablocks"] = float(sum(max(0, after[k] - before[k]) for k in DATA_KINDS))
    res["soak_files_left"] = float(len(left))
    res["soak_readback_left"] = float(len(rb_left))
    res["soak_import_rss_growth"] = (rss_mib() - rss_after2) / rss_after2 if rss_after2 else float("nan")
    res["soak_import_failed"] = float(fails)
    meta["import"] = {"cycles": n, "datablocks_before": before, "datablocks_after": after, "files_left": left,
                      "cache_dir": cache}


def run(res, meta, quick):
    seed = int(meta.get("seed", 13))
    H.run_parts(meta, "fabrica-soak-", [("f12", lambda d: f12_soak(res, meta, quick, d, seed)),
                                        ("import", lambda d: import_soak(res, meta, quick, d))], log)


def docs(res, meta):
    def met(k):
        return H.target_verdict(TARGETS, res, k)
    f = meta.get("f12", {})
    im = meta.get("import", {})
    L = ["## Long runs (issue 13)", "",
         f"{f.get('count', '?')} consecutive F12s of two {f.get('volume_n', '?')}-voxel scans at {f.get('image', '?')}^2 "
         f"with random settings before each (modes, shading, the effects {', '.join(meta.get('effects_toggled', []))} "
         f"and VOM's AO/halos, TF ramp, window, opacity, camera), after {f.get('warmup', '?')} warm-up F12s; then "
         f"{im.get('cycles', '?')} import / F12 / delete / purge / clean cycles. Load: {meta.get('uptime_start', '?')}", "",
         "| key | measured | target | |", "|---|---|---|---|"]
    for k, (op, tgt, src) in TARGETS.items():
        v = res.get(k)
        L.append(f"| `{k}` | {'-' if v is None else f'{v:.4g}'} | {op} {tgt:g} ({src}) | {met(k)} |")
    L += ["", f"RSS after the warm-up {res.get('soak_rss_after_warmup_mib', float('nan')):.0f} MiB, every 25 F12s: "
              f"{f.get('rss_trace_mib', [])} MiB; cached textures in the probe state {f.get('tex_mib', ['?', '?'])} MiB "
              f"(after the last random frame {res.get('soak_gpu_tex_last_frame_mib', float('nan')):.2f} MiB); F12 median "
              f"{res.get('soak_f12_ms_median', float('nan')):.0f} ms, p95 {res.get('soak_f12_ms_p95', float('nan')):.0f} ms.",
          f"Cached textures per kind in the probe state after the warm-up / at the end (MiB): "
          f"{meta.get('tex_kinds_mib', {})}.",
          f"Import cycles: RSS growth after the first two {res.get('soak_import_rss_growth', float('nan')):+.3f}, "
          f"read-back entries of deleted files {res.get('soak_readback_left', float('nan')):g}, files left "
          f"{im.get('files_left', '?')}.", ""]
    return L


def main(argv):
    quick = "--quick" in argv
    seed = int(argv[argv.index("--seed") + 1]) if "--seed" in argv else 13
    res, meta = {}, {"machine": H.machine_info(), "seed": seed, "date": time.strftime("%Y-%m-%d %H:%M")}
    run(res, meta, quick)
    lines = docs(res, meta)
    print("\n".join(lines))
    print(json.dumps(res, indent=1))
    docs_dir = H.ROOT / "docs"
    path_json = (H.OUT if quick else docs_dir) / "bench.json"
    path_md = (H.OUT if quick else docs_dir) / "soak.md"
    out = json.loads(path_json.read_text()) if path_json.exists() else {"meta": {}}
    out.setdefault("meta", {})["soak"] = meta
    out.update({k: (round(v, 5) if isinstance(v, float) else v) for k, v in sorted(res.items())})
    path_json.write_text(json.dumps(out, indent=1, default=str) + "\n")
    path_md.write_text("\n".join(["# Fabrica long runs", "", "Generated by `make soak` (`tools/benches/soak.py`) on "
                                  f"{meta['date']}, seed {seed}; raw values in `docs/bench.json`.", ""] + lines))
    missed = [k for k in TARGETS if k in res and not (res[k] <= TARGETS[k][1])]
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
