"""Bench section: adaptive cross-sections (issue 10, thesis ch. 7, Table 7.1 and 7.3).

What the user feels, measured with F12 (``bpy.ops.render.render()``) and with the growth the Extrude Structure
tool runs per mouse move:

- ``edit_over_clipped_phong``: F12 of the editing frames (torso 256^3 with labels, one plane, ribs + aorta + heart
  pulled out, averaged over a drag: 1/4 .. 4/4 of 60 / 45 / 30 mm) over F12 of the clipped Phong frame (the
  same plane, nothing extruded: no label code at all); thesis Table 7.1 (averages over minutes of editing):
  1.1-1.45. ``edit_final_over_clipped_phong``: the final state alone.
- ``two_planes_over_one``: the same drag with two planes (a wedge, extrusions from both) over one.
- ``slab_grow_ms_256``: one slab (the plane moved by two voxel diagonals) of on-demand growth of the contrast-
  filled aorta (picked on an axial cut, grown upwards along it) on the raw 256^3 torso, as the tool runs it (xsection.Growth.grow: the grower +
  the label edit log), median over the slabs after the first that still add voxels; thesis 8-12 ms.
- ``grow_1M_voxels_s``: the thesis's worst case, air-like material filling 4 slices of 512^2 (1 048 576 voxels)
  grown in one call as the tool grows it: with the rim of half a voxel diagonal on both ends of the path (issue 20
  item 4), 6 slices (1 572 864 voxels); thesis 958K voxels in 0.19 s. ``grow_1M_norim_s`` (interleaved): the
  grower alone without the rim, the thesis's 4 slices.
- extra: ``label_patch_ms_256`` (the GPU patch of the label texture after one slab) against
  ``label_upload_ms_256`` (a full re-upload), ``grow_first_slab_ms_256``.

The three F12 variants are interleaved (each round renders all three, the order rotating), >= 7 rounds; each
ratio is the median of the per-round ratios and ``<key>_noise`` half their interquartile range.

    FABRICA_ZIP=dist/fabrica-0.1.0-linux_x64.zip .venv/bin/python tools/benches/xsection.py [--quick]
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
from benches import common as C  # noqa: E402
from benches import targets  # noqa: E402
import numpy as np  # noqa: E402

NAME = "xsection"
TARGETS = targets("""
edit_over_clipped_phong <= 1.45  thesis Table 7.1: editing costs 1.1-1.45x the clipped Phong frame
two_planes_over_one     <= 1.1   thesis Table 7.1: almost no difference between one and two planes
slab_grow_ms_256        <= 12.0  thesis 7.3: 8-12 ms per slab
grow_1M_voxels_s        <= 0.19  thesis 7.3: worst case 958K voxels in 0.19 s
""")
FAB = H.FAB
CT_RAMP, CT_WINDOW = H.helpers.CT_RAMP, H.helpers.CT_WINDOW  # the tests' torso ramp (tests/helpers.py)


def log(*a):
    print("[bench xsection]", *a, flush=True)


def _plane(name, point, normal):
    import bpy
    from mathutils import Matrix, Vector
    emp = bpy.data.objects.new(name, None)
    bpy.context.scene.collection.objects.link(emp)
    q = Vector(normal).normalized().to_track_quat("Z", "Y")
    emp.matrix_world = Matrix.Translation(Vector(point)) @ q.to_matrix().to_4x4()
    return emp


def _torso(n, directory, labels=True, size=512):
    out = H.torso_scene(n, directory, CT_RAMP, CT_WINDOW, (0.35, -1.0, 0.3), 2.6, 0.5, size, 1.0, name=f"torso{n}",
                        labels=labels)
    FAB.addon.cache_writer.wait()  # the import writes the cache in the background (docs/import.md): not while timed
    return out


def _ratios(a, b):
    r = np.asarray(b, float) / np.asarray(a, float)
    q25, q50, q75 = np.percentile(r, [25, 50, 75])
    return float(q50), float((q75 - q25) / 2)


def frames(res, meta, quick, directory):
    """The F12 ratios (interleaved). The editing frames follow a drag, as the thesis's "average frame rates
    obtained in several minutes of edition": the ribs, aorta and heart at 1/4, 2/4, 3/4 and all of their final
    distances (60, 45, 30 mm); the ratios use the mean over those states. The final state alone is reported too
    (``edit_final_over_clipped_phong``)."""
    import bpy
    H.fresh()
    n, size, rounds = (96, 256, 3) if quick else (256, 512, 7)
    obj, c, hu, lab, aff = _torso(n, directory, size=size)
    st = obj.data.fabrica.clip
    p1 = _plane("Plane 1", tuple(c), (-0.5, -1.0, 0.1))
    p2 = _plane("Plane 2", tuple(c), (0.8, -1.0, 0.0))
    st.plane_1 = p1
    X = FAB.addon.effects.clip.extrude
    ex = {2: 60.0, 5: 45.0, 4: 30.0}  # ribs, aorta, heart (mm)
    fracs = (0.25, 0.5, 0.75, 1.0)

    def set_variant(v):
        kind, f = v
        st.extrusions.clear()
        st.plane_2 = p2 if kind in ("two", "clipped2") else None
        if kind in ("one", "two"):
            for s, d in ex.items():
                X.set_extrusion(obj, s, 1, d * f)
                if kind == "two":
                    X.set_extrusion(obj, s, 2, d * f)
        obj.data.update_tag()
        bpy.context.view_layer.update()
    variants = [("clipped", 0.0), ("clipped2", 0.0)] + [("one", f) for f in fracs] + [("two", f) for f in fracs]
    for v in variants:  # compile, upload, warm up
        set_variant(v)
        H.render()
        _t, _te, rgba = H.render()
        if v[1] in (0.0, 1.0):
            H.save_png(rgba, H.OUT / f"xsection_{v[0]}.png")
    times = {v: [] for v in variants}
    for r in range(rounds):
        k = r % len(variants)
        for v in variants[k:] + variants[:k]:
            set_variant(v)
            t, _te, _rgba = H.render()
            times[v].append(t)
    clipped = np.array(times[("clipped", 0.0)])
    one = np.mean([times[("one", f)] for f in fracs], axis=0)
    two = np.mean([times[("two", f)] for f in fracs], axis=0)
    res["f12_clipped_ms"] = 1e3 * float(np.median(clipped))
    res["f12_one_ms"] = 1e3 * float(np.median(one))
    res["f12_two_ms"] = 1e3 * float(np.median(two))
    res["f12_one_final_ms"] = 1e3 * float(np.median(times[("one", 1.0)]))
    res["edit_over_clipped_phong"], res["edit_over_clipped_phong_noise"] = _ratios(clipped, one)
    res["two_planes_over_one"], res["two_planes_over_one_noise"] = _ratios(one, two)
    res["edit_final_over_clipped_phong"], res["edit_final_over_clipped_phong_noise"] = _ratios(
        clipped, times[("one", 1.0)])
    res["two_planes_final_over_one"], res["two_planes_final_over_one_noise"] = _ratios(
        times[("one", 1.0)], times[("two", 1.0)])
    # how much of that is the scene: the wedge keeps more of the torso to draw, extrusions or not
    res["two_planes_clipped_over_one"], res["two_planes_clipped_over_one_noise"] = _ratios(
        clipped, times[("clipped2", 0.0)])
    res["f12_clipped2_ms"] = 1e3 * float(np.median(times[("clipped2", 0.0)]))
    meta["frames"] = {"volume": f"torso {n}^3 ({hu.shape[::-1]} x, y, z), labels", "image": f"{size}^2",
                      "samples_per_voxel": 1.0, "rounds": rounds, "extrusions_mm": ex, "drag_fractions": fracs,
                      "times_s": {f"{k}@{f}": [round(x, 4) for x in v] for (k, f), v in times.items()}}


def growth_256(res, meta, quick, directory):
    """Slab-by-slab growth of the aorta on the raw torso, as the tool runs it; then the label texture patch."""
    import bpy
    H.fresh()
    n = 96 if quick else 256
    obj, c, hu, truth, aff = _torso(n, directory, labels=False, size=64)
    # an axial cut (the upper half cut away), the contrast-filled aorta picked on its section (CT ramp: opacity from
    # 100 HU) and grown upwards along it (the arch, the heart and the vessels it meets on the way)
    obj.data.fabrica.clip.plane_1 = _plane("Plane 1", tuple(c - np.array([0, 0, 0.4])), (0.0, 0.0, 1.0))
    bpy.context.view_layer.update()
    X = FAB.addon.effects.clip.extrude
    it, plain = X.item_and_plain(obj)
    _name, N, C = X.plane_geometry(it, plain, 1)
    a = np.argwhere((truth == 5) & (hu > 150))
    dd = a[:, ::-1] @ N + C
    # an aorta voxel on the cut: the nearest one on the cut-away side (growth connects only there, issue 20)
    seed = a[dd > 0][np.argmin(dd[dd > 0])][::-1].astype(float)
    g = X.Growth(obj, it, plain, 1, seed)
    slab = g.grower.slab
    per, vox = [], []
    d = 0.0
    for k in range(25 if not quick else 10):
        d += slab
        t0 = time.perf_counter()
        added = g.grow(d)
        per.append(time.perf_counter() - t0)
        vox.append(added)
    g.confirm()
    res["grow_first_slab_ms_256"] = 1e3 * per[0]
    grew = [i for i in range(1, len(per)) if vox[i] > 0]  # the slabs the structure still reaches
    res["slab_grow_ms_256"] = 1e3 * float(np.median([per[i] for i in grew]))
    res["slab_grow_ms_256_p90"] = 1e3 * float(np.percentile([per[i] for i in grew], 90))
    res["slab_grow_voxels_256"] = float(np.median([vox[i] for i in grew]))
    res["slab_grow_slabs_256"] = float(len(grew))
    meta["growth_256"] = {"volume": f"raw torso {hu.shape[::-1]}", "slab_mm": slab, "slabs": len(per),
                          "voxels_per_slab": vox, "ms_per_slab": [round(1e3 * x, 2) for x in per],
                          "range": list(g.range), "total_voxels": int(sum(vox))}
    # the GPU label texture: full upload, then one more slab patched
    R = FAB.addon.render

    def gpu(_dg):
        desc, _view = H.scene_desc()
        item = desc.volumes[0]
        R.gpu_util.take(("labels", tuple(R.labels.labels_key(item))))
        t0 = time.perf_counter()
        R.labels.labels_texture(item)
        import gpu as _g
        R.gpu_util.read_pixel(R.gpu_util.new_target(1, 1, "R32F"), 0, 0)  # sync
        t_full = time.perf_counter() - t0
        X.extrude(obj, g.structure, 1, d + slab, seed=tuple(g.seed))
        desc, _view = H.scene_desc()
        item = desc.volumes[0]
        with H.helpers.label_patches(FAB) as patches:
            t0 = time.perf_counter()
            R.labels.labels_texture(item)
            R.gpu_util.read_pixel(R.gpu_util.new_target(1, 1, "R32F"), 0, 0)
            t_patch = time.perf_counter() - t0
        return t_full, t_patch, sum(v for ok, v in patches if ok)
    t_full, t_patch, nv = H.in_gpu_context(gpu)
    res["label_upload_ms_256"] = 1e3 * t_full
    res["label_patch_ms_256"] = 1e3 * t_patch
    res["label_patch_voxels_256"] = float(nv)


def growth_1m(res, meta, quick, directory):
    """4 slices of 512^2 of one material, grown in one call from the middle of the cut (the thesis's worst case)."""
    import bpy
    H.fresh()
    nx = 256 if quick else 512
    nz = 8
    arr = np.full((nz, nx, nx), 500.0, np.float32)
    arr[0, 0, 0] = 0.0
    aff = np.eye(4)
    obj = H.add_volume(arr, aff, directory, name="slab1m", labels=None, preset="LINEAR_GREY", modality="OT")
    FAB.addon.cache_writer.wait()  # (as _torso)
    H.helpers.set_ramp(obj, [(0.0, (1, 1, 1, 0.0)), (0.2, (1, 1, 1, 0.5)), (1.0, (1, 1, 1, 0.5))], (0.0, 1000.0))
    c, r = H.volume_box_world(obj, arr.shape)
    H.add_camera(tuple(c + np.array([0.3, -1.0, 1.5]) * r), tuple(c))
    H.setup_render(32, 32)
    # the plane between slices 1 and 2 (index z = 1.5), its cut-away side up: growing 4 mm reaches slices 2..5
    kz = 1.5
    zw = (np.array(obj.matrix_world) @ np.array([0, 0, kz, 1.0]))[2]
    obj.data.fabrica.clip.plane_1 = _plane("Plane 1", (c[0], c[1], zw), (0, 0, 1.0))
    bpy.context.view_layer.update()
    X = FAB.addon.effects.clip.extrude
    it, plain = X.item_and_plain(obj)
    seed = (nx / 2, nx / 2, 2.0)
    reps, bare, cpu, bare_cpu = [], [], [], []
    added = bare_added = 0
    G = FAB.addon.effects.clip.grow
    for rep in range(1 if quick else 7):
        # as the tool grows: the path through 0 < Pi <= 4 mm (slices 2..5) plus the rim of half a voxel diagonal
        # on both ends (issue 20 item 4: slice 1 on the kept side, slice 6 past d), 6 slices in all
        g = X.Growth(obj, it, plain, 1, seed, budget=5_000_000)
        t0, c0 = time.perf_counter(), time.process_time()
        added = g.grow(4.0 - 1e-9)
        reps.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        gr = g.grower
        g.cancel()
        # interleaved: the grower alone without the rim, exactly the thesis's 4 slices above the cut
        lab = np.zeros(it.array.shape, np.uint16)
        t0, c0 = time.perf_counter(), time.process_time()
        r = G.RegionGrower(it.array, lab, g.seed, gr.density_range, gr.plane_point, gr.plane_normal, 1,
                           index_to_mm=gr.index_to_mm, budget=None, rim_mm=0.0).grow_to(4.0 - 1e-9)
        bare.append(time.perf_counter() - t0)
        bare_cpu.append(time.process_time() - c0)
        bare_added = int(r.indices.size)
    res["grow_1M_voxels_s"] = float(np.median(reps))
    # a time's noise floor (benches/common): its odd vs even repetitions and its median's standard error
    res["grow_1M_voxels_s_noise"] = max(C.split_noise(reps), C.median_se(reps))
    res["grow_1M_voxels"] = float(added)
    res["grow_1M_norim_s"] = float(np.median(bare))
    res["grow_1M_norim_s_noise"] = max(C.split_noise(bare), C.median_se(bare))
    res["grow_1M_norim_voxels"] = float(bare_added)
    # the process's CPU time beside (the growth is one thread of numpy: on an idle machine wall = CPU; other jobs
    # on the 2 shared cores stretch the wall time, hardly this)
    for key, ts in (("grow_1M_voxels_cpu_s", cpu), ("grow_1M_norim_cpu_s", bare_cpu)):
        res[key], res[key + "_noise"] = float(np.median(ts)), max(C.split_noise(ts), C.median_se(ts))
    meta["growth_1m"] = {"volume": f"{nx} x {nx} x {nz}", "voxels": int(added), "seconds": reps,
                         "norim_voxels": bare_added, "norim_seconds": bare, "cpu_seconds": cpu,
                         "norim_cpu_seconds": bare_cpu}


def run(res, meta, quick):
    H.run_parts(meta, "fabrica-xsection-", [(name, lambda d, fn=fn: fn(res, meta, quick, d))
                                            for name, fn in (("growth_1m", growth_1m), ("growth_256", growth_256),
                                                             ("frames", frames))], log)


def docs(res, meta):
    def met(k):
        return H.target_verdict(TARGETS, res, k)
    fr = meta.get("frames", {})
    lines = ["## Adaptive cross-sections (thesis ch. 7)", "",
             f"F12 of the torso ({fr.get('volume', '?')}) at {fr.get('image', '?')}, 1 sample per voxel, "
             f"{fr.get('rounds', '?')} interleaved rounds; growth as the Extrude Structure tool runs it. "
             f"Load: {meta.get('uptime_start', '?')}", "",
             "| key | measured | noise | target | |", "|---|---|---|---|---|"]
    for k, (op, tgt, src) in TARGETS.items():
        v = res.get(k, float("nan"))
        nz = res.get(f"{k}_noise")
        lines.append(f"| `{k}` | {v:.3g} | {'' if nz is None else f'±{nz:.2g}'} | {op} {tgt:g} ({src}) | {met(k)} |")
    lines += ["", f"F12 medians: clipped Phong {res.get('f12_clipped_ms', 0):.0f} ms, editing (1 plane, mean over "
              f"the drag) {res.get('f12_one_ms', 0):.0f} ms (final state {res.get('f12_one_final_ms', 0):.0f} ms: "
              f"{res.get('edit_final_over_clipped_phong', 0):.2f} ±{res.get('edit_final_over_clipped_phong_noise', 0):.2f}"
              f"x), editing (2 planes) {res.get('f12_two_ms', 0):.0f} ms (final: "
              f"{res.get('two_planes_final_over_one', 0):.2f} ±{res.get('two_planes_final_over_one_noise', 0):.2f}x one); "
              f"the two planes' wedge alone, nothing extruded, costs {res.get('two_planes_clipped_over_one', 0):.2f} "
              f"±{res.get('two_planes_clipped_over_one_noise', 0):.2f}x the one-plane cut (it keeps more to draw). "
              f"Growth: first slab {res.get('grow_first_slab_ms_256', 0):.1f} ms, then "
              f"{res.get('slab_grow_ms_256', 0):.2f} ms per slab (p90 {res.get('slab_grow_ms_256_p90', 0):.2f}, "
              f"median {res.get('slab_grow_voxels_256', 0):.0f} voxels, {res.get('slab_grow_slabs_256', 0):.0f} "
              f"slabs); 4 x 512^2 slices: "
              f"{res.get('grow_1M_voxels', 0):.0f} voxels with the rim in {res.get('grow_1M_voxels_s', 0):.3f} s "
              f"(CPU {res.get('grow_1M_voxels_cpu_s', 0):.3f} s), the grower without the rim "
              f"{res.get('grow_1M_norim_voxels', 0):.0f} voxels in {res.get('grow_1M_norim_s', 0):.3f} s (CPU "
              f"{res.get('grow_1M_norim_cpu_s', 0):.3f} s). Label texture "
              f"after a slab: patched {res.get('label_patch_ms_256', 0):.1f} ms "
              f"({res.get('label_patch_voxels_256', 0):.0f} voxels) vs full upload "
              f"{res.get('label_upload_ms_256', 0):.1f} ms."]
    return lines


if __name__ == "__main__":
    H.run_section(NAME, run, docs)
