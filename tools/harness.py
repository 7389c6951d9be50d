"""Shared set-up for tools/bench.py and tools/report.py (and any later measuring script).

Importing this module does what tests/conftest.py does, before bpy is imported: point BLENDER_USER_RESOURCES
at a temp dir, import bpy, expose Blender's bundled modules, install the built extension zip (env FABRICA_ZIP,
else ``make -s build``) and enable it. ``FAB`` is the installed package ``bl_ext.user_default.fabrica``.

Scene helpers build scenes the way a user does (VDB written, imported through addon.importer, a camera, the
FABRICA engine) and render through ``bpy.ops.render.render()``. ``in_gpu_context(fn)`` runs ``fn(depsgraph)``
inside a RenderEngine with a GPU context (a tiny engine registered here) for timing the core alone.
"""
from __future__ import annotations

import math
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "out" / "bench"
OUT.mkdir(parents=True, exist_ok=True)
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # for samples.phantoms

_user = tempfile.mkdtemp(prefix="fabrica-bench-user-")
os.environ["BLENDER_USER_RESOURCES"] = _user

import bpy  # noqa: E402  (after BLENDER_USER_RESOURCES)
import numpy as np  # noqa: E402

bpy.utils.expose_bundled_modules()


sys.path.insert(0, str(ROOT / "tests"))
import helpers  # noqa: E402  (the tests' scene helpers: one implementation for tests and tools)
from helpers import add_camera, in_gpu_context, save_png, setup_render, srgb  # noqa: E402,F401

FAB, ZIP = helpers.install_extension(ROOT)


# ------------------------------------------------------------------------------------------- machine
def machine_info():
    info = {"nproc": os.cpu_count(), "python": platform.python_version(), "bpy": bpy.app.version_string,
            "platform": platform.platform(), "zip": str(ZIP)}
    try:
        info["load_avg_1min_at_start"] = os.getloadavg()[0]
    except OSError:
        pass
    try:
        with open("/proc/cpuinfo") as f:
            info["cpu"] = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "?")
    except OSError:
        pass
    try:
        with open("/proc/meminfo") as f:
            info["mem_gib"] = round(int(f.readline().split()[1]) / 2 ** 20, 1)
    except OSError:
        pass
    return info


def machine_text(m, g):
    """'N cores (cpu), renderer (a CPU rasteriser: ...), bpy X' from ``machine_info()`` and ``gpu_info()``."""
    return (f"{m.get('nproc')} cores ({m.get('cpu', '?')}), {g.get('renderer', '?')} (a CPU rasteriser: 'GPU' times "
            f"are shader code on these cores), bpy {m.get('bpy')}")


def gpu_info():
    """Vendor/renderer strings, read inside a GPU context."""
    def fn(_dg):
        import gpu
        return {"vendor": gpu.platform.vendor_get(), "renderer": gpu.platform.renderer_get(),
                "version": gpu.platform.version_get(), "backend": gpu.platform.backend_type_get()}
    try:
        return in_gpu_context(fn)
    except Exception as e:  # noqa: BLE001
        return {"error": str(e)}


def maxrss_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mib():
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2 ** 20
    except OSError:
        return float("nan")


def reset_peak_rss():
    """Reset the kernel's peak-RSS mark (VmHWM) of this process (Linux >= 4.0); False when not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def peak_rss_mib():
    """VmHWM: the peak resident set since start or the last reset_peak_rss()."""
    try:
        with open("/proc/self/status") as f:
            for ln in f:
                if ln.startswith("VmHWM:"):
                    return int(ln.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


# ------------------------------------------------------------------------------------------- timing
def timed(fn, *a, **kw):
    t0 = time.perf_counter()
    r = fn(*a, **kw)
    return time.perf_counter() - t0, r


def repeat(fn, reps=5, warmup=1):
    """Run fn() warmup + reps times; returns (median seconds, list of the timed runs, last result)."""
    res = None
    for _ in range(warmup):
        res = fn()
    times = []
    for _ in range(reps):
        t, res = timed(fn)
        times.append(t)
    return float(np.median(times)), times, res


# ------------------------------------------------------------------------------------------- scenes
def fresh():
    """The one fresh start of tools/ (the tests' autouse fixture does the same per test): every background cache
    write of the last scene landed (none runs beside what is timed next, none lands into it), an empty file, no
    cached textures, derived data or label edits left from the last scene."""
    FAB.addon.cache_writer.wait()
    bpy.ops.wm.read_homefile(use_empty=True)
    FAB.addon.render.gpu_util.clear()
    FAB.addon.render.derived.clear()
    FAB.addon.effects.clip.edits.clear()


def gallery_scene(res, world, spv=2.0):
    """A fresh file set up for a gallery picture: res x res, ``spv`` samples per voxel, no jitter, the world colour,
    and no render stamps (the PNGs change only with their pixels)."""
    fresh()
    setup_render(res, res, spv=spv, jitter=False, world=world)
    r = bpy.context.scene.render
    for attr in dir(r):
        if attr.startswith("use_stamp"):
            try:
                setattr(r, attr, False)
            except (AttributeError, TypeError):
                pass


def strip(paths, out, height=256, gap=2, decorate=None):
    """The galleries' strips: the images at ``paths`` side by side, each scaled to ``height`` rows, ``gap`` white
    columns between them, as an 8-bit PNG at ``out``. ``decorate(i, rgb)`` may draw into panel i (an inset)."""
    import OpenImageIO as oiio
    tiles = []
    for i, p in enumerate(paths):
        buf = oiio.ImageBuf(str(p))
        spec = buf.spec()
        w = int(round(spec.width * height / spec.height))
        small = oiio.ImageBufAlgo.resize(buf, roi=oiio.ROI(0, w, 0, height, 0, 1, 0, 3))
        rgb = np.asarray(small.get_pixels(oiio.FLOAT))[..., :3].copy()
        if decorate is not None:
            decorate(i, rgb)
        tiles += [rgb, np.ones((height, gap, 3), np.float32)]
    img = np.concatenate(tiles[:-1], axis=1).astype(np.float32)
    o = oiio.ImageOutput.create(str(out))
    o.open(str(out), oiio.ImageSpec(img.shape[1], img.shape[0], 3, "uint8"))
    o.write_image(np.ascontiguousarray(img))
    o.close()


def add_volume(array, affine, directory, name="vol", preset="CT_SKIN_BONE", scale=0.01, labels=None,
               modality="CT"):
    """Write (nz, ny, nx) ``array`` with ``affine`` (index -> mm) as a VDB and import it like a user would."""
    return helpers.add_volume(FAB, array, affine, directory, name=name, preset=preset, scale=scale, labels=labels,
                              modality=modality)


def volume_box_world(obj, shape):
    """Centre and bounding radius (Blender units) of a volume object of array shape (nz, ny, nx)."""
    nz, ny, nx = shape
    M = np.array(obj.matrix_world) @ np.array(
        FAB.addon.readback.read_cached(FAB.addon.readback.vdb_path(obj.data)).grid_affine)
    corners = np.array([[i, j, k, 1.0] for i in (-0.5, nx - 0.5) for j in (-0.5, ny - 0.5) for k in (-0.5, nz - 0.5)])
    w = (M @ corners.T).T[:, :3]
    c = w.mean(axis=0)
    return c, float(np.linalg.norm(w - c, axis=1).max())


def torso_scene(n, directory, ramp, window, direction, distance, near, size, spv, name="torso", labels=True):
    """The CT torso phantom (samples.phantoms.torso(n), with its label volume unless ``labels`` is False) imported
    into the current file, the transfer function ``ramp`` over ``window``, a camera looking at its centre from
    ``direction`` at ``distance`` bounding radii (clip range ``near`` .. 6 radii) and F12 at size^2, ``spv``
    samples per voxel, jittered. Returns (object, centre, hu, labels, affine)."""
    from samples import phantoms
    hu, lab, aff, _ = phantoms.torso(n)
    obj = add_volume(hu.astype(np.float32), aff, directory, name=name, labels=lab.astype(np.int32) if labels else None)
    helpers.set_ramp(obj, ramp, window)
    c, r = volume_box_world(obj, hu.shape)
    d = np.asarray(direction, float)
    add_camera(tuple(c + d / np.linalg.norm(d) * r * distance), tuple(c), clip=(r * near, r * 6))
    setup_render(size, size, spv=spv, jitter=True)
    bpy.context.view_layer.update()
    return obj, c, hu, lab, aff


def frame_camera(obj, shape, direction=(0.45, -1.0, 0.35), fill=0.95, lens=50.0):
    """A perspective camera looking at the volume's centre from ``direction`` with its bounding sphere filling
    ``fill`` of the (square) image. Returns (camera, dict with position/target/up/fov in Blender units)."""
    c, r = volume_box_world(obj, shape)
    d = np.asarray(direction, float)
    d /= np.linalg.norm(d)
    fov = 2 * math.atan(18.0 / lens)  # sensor 36 mm, horizontal fit (square image: vertical too)
    dist = r / math.sin(fov / 2 * fill)
    loc = c + d * dist
    cam = add_camera(tuple(loc), tuple(c), lens=lens, clip=(max(1e-3, dist - 1.5 * r), dist + 1.5 * r))
    up = np.array(cam.matrix_world)[:3, 1]
    return cam, {"position": loc.tolist(), "target": c.tolist(), "up": up.tolist(), "fov_deg": math.degrees(fov),
                 "distance": dist, "radius": r}


def render():
    """F12 through the real engine (no file written). Returns (seconds of bpy.ops.render.render(), engine's own
    seconds, rgba (H, W, 4) linear premultiplied, bottom row first)."""
    t0 = time.perf_counter()
    r = bpy.ops.render.render()
    t = time.perf_counter() - t0
    last = FAB.api.last_render()
    if r != {"FINISHED"} or last.get("Combined") is None:
        raise RuntimeError(f"render failed: {r} (see the console for the engine's report)")
    return t, float(last.get("seconds", float("nan"))), np.array(last["Combined"])


def render_times(reps=5, warmup=1):
    """Median of ``reps`` renders after ``warmup``: (median op seconds, median engine seconds, op times, rgba)."""
    for _ in range(warmup):
        render()
    ops, engs, rgba = [], [], None
    for _ in range(reps):
        t, te, rgba = render()
        ops.append(t)
        engs.append(te)
    return float(np.median(ops)), float(np.median(engs)), ops, rgba


def frame_times(names, rounds, apply):
    """F12 of each configuration, interleaved: ``apply(name)`` switches to one of ``names``; each renders once
    untimed (shader variants, derived data, textures), then every round renders all of them back to back in the
    same order. Returns ({name: [seconds]}, {name: the last picture})."""
    times = {c: [] for c in names}
    imgs = {}
    for c in names:
        apply(c)
        render()
    for _ in range(rounds):
        for c in names:
            apply(c)
            t, _te, rgba = render()
            times[c].append(t)
            imgs[c] = rgba
    return times, imgs


def tf_edit(obj, opacities):
    """``edit(i)``: the i-th of the benches' transfer-function edits of ``obj`` (a TF edit's cost, issues 12 and
    21), in turn the window centre (+-15), the middle ColorRamp stop (+-0.01) and the opacity factor (set to
    ``opacities[i % 2]``)."""
    fs = obj.data.fabrica
    tree = obj.data.materials[0].node_tree
    ramp = tree.nodes["Fabrica TF"].color_ramp

    def edit(i):
        k = i % 3
        if k == 0:
            fs.window_center += 15.0 * (1 if i % 2 else -1)
        elif k == 1:
            el = ramp.elements[len(ramp.elements) // 2]
            el.position = min(0.99, max(0.01, el.position + (0.01 if i % 2 else -0.01)))
            tree.update_tag()
        else:
            fs.opacity_scale = opacities[i % 2]
    return edit


def paired(times, c, base):
    """The median over rounds of t_c / t_base - 1 (``frame_times``: each round renders every configuration back to
    back, so a load that drifts between rounds -- a shared machine -- cancels in the per-round ratio)."""
    return float(np.median(np.asarray(times[c]) / np.asarray(times[base]))) - 1.0


def run_parts(meta, prefix, parts, log=print):
    """A bench section's parts [(name, fn(directory))], in order, in one temporary folder ``prefix``... (removed
    afterwards), each one's duration logged; the machine's load (``uptime``) before and after into ``meta``."""
    meta["uptime_start"] = os.popen("uptime").read().strip()
    with tempfile.TemporaryDirectory(prefix=prefix) as d:
        for name, fn in parts:
            log(name)
            t0 = time.perf_counter()
            fn(d)
            log(f"{name}: {time.perf_counter() - t0:.1f} s")
    meta["uptime_end"] = os.popen("uptime").read().strip()


def torso_bench(quick, prefix, reps):
    """The bench sections' torso scene set-up: the synthetic CT torso at 128^3 for a 256^2 image with --quick, else
    256^3 for 512^2, in a fresh file. Returns (n, image size, rounds (3 with --quick, else ``reps``), hu, labels,
    affine, a new work folder fabrica-bench-<prefix>-...)."""
    from samples import phantoms
    n = 128 if quick else 256
    hu, labels, aff, _ = phantoms.torso(n)
    work = Path(tempfile.mkdtemp(prefix=f"fabrica-bench-{prefix}-"))
    fresh()
    return n, (256 if quick else 512), (3 if quick else reps), hu, labels, aff, work


def run_section(name, run, docs):
    """A bench section on its own (``python tools/benches/<name>.py [--quick]``): run(res, meta, quick), the
    results into out/bench/<name>[_quick].json, its docs lines and the results printed."""
    import json
    quick = "--quick" in sys.argv
    res, meta = {}, {"machine": machine_info(), "date": time.strftime("%Y-%m-%d %H:%M")}
    run(res, meta, quick)
    try:
        meta["load_avg_1min_at_end"] = os.getloadavg()[0]
    except OSError:
        pass
    out = OUT / (f"{name}_quick.json" if quick else f"{name}.json")
    out.write_text(json.dumps({"results": res, "meta": meta}, indent=1, default=str))
    print("\n".join(docs(res, meta)))
    print(json.dumps(res, indent=1))


def note_load(section_meta):
    """The 1-minute load average at the end of a section into its meta (``load_avg_1min``), where the system has
    one."""
    try:
        section_meta["load_avg_1min"] = os.getloadavg()[0]
    except OSError:
        pass


def table_docs(title, key, res, section_meta, body):
    """A bench section's part of docs/bench.md for one interleaved key: '## title', 'Not measured in this run.'
    when ``res`` lacks ``key`` (--only, an older docs/bench.json), else ``body()`` -> (intro, column headers, rows of
    cells, the key's verdict line), the table, then ``fastest_and_load_lines``."""
    L = [f"## {title}", ""]
    if key not in res:
        return L + ["Not measured in this run.", ""]
    intro, columns, rows, verdict = body()
    L += [intro, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    L += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    L += ["", verdict] + fastest_and_load_lines(key, res, section_meta)
    return L + [""]


def fastest_and_load_lines(key, res, section_meta):
    """The docs lines under a key: its value from each configuration's fastest round (``<key>_min``, with its
    noise) and the load average at the end of the section, where measured."""
    L = []
    if f"{key}_min" in res:
        L.append(f"- From each configuration's fastest round: `{key}_min` = {res[key + '_min']:.3f} "
                 f"(`{key}_min_noise` = {res.get(key + '_min_noise', float('nan')):.3f}).")
    if "load_avg_1min" in section_meta:
        L.append(f"- Load average (1 min) at the end: {section_meta['load_avg_1min']:.2f} on {os.cpu_count()} cores.")
    return L


def target_verdict(targets, res, key):
    """'met', '**missed**' or 'not measured' for the measured ``res[key]`` against its entry (op, target, source)
    in a bench section's ``targets``."""
    op, tgt, _src = targets[key]
    v = res.get(key)
    if v is None:
        return "not measured"
    return "met" if (v <= tgt if op == "<=" else v >= tgt) else "**missed**"


# ------------------------------------------------------------------------------- GPU context for the core
def scene_desc(depsgraph=None):
    """The SceneDesc and the camera View the engine would build for the active camera."""
    dg = depsgraph or bpy.context.evaluated_depsgraph_get()
    snap = FAB.addon.render.snapshot
    view = snap.camera_view(None, dg)
    return snap.snapshot(None, dg, views=[view]), view


def core_times(spv, reps=5, warmup=1):
    """Median seconds of gpu_raycast.render_item (shader draw + read-back; textures/shaders cached after the
    warm-up) and of frame.render_view (+ compositing) for the first volume, inside a GPU context."""
    def fn(dg):
        desc, view = scene_desc(dg)
        gr, fr = FAB.addon.render.gpu_raycast, FAB.addon.render.frame
        item = desc.volumes[0]
        t_item, _, _ = repeat(lambda: gr.render_item(item, view, desc.settings, spv=spv), reps, warmup)
        t_view, _, out = repeat(lambda: fr.render_view(desc, view, spv=spv), reps, warmup)
        return t_item, t_view, out[0]
    return in_gpu_context(fn)


# ------------------------------------------------------------------------------------------- images
def rmse_max(a, b):
    d = np.asarray(a, np.float64)[..., :3] - np.asarray(b, np.float64)[..., :3]
    return float(np.sqrt(np.mean(d * d))), float(np.abs(d).max())
