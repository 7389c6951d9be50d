"""Bench section: animation (issue 18, item 3): what a frame of ``render(animation=True)`` rebuilds.

Four animations of the labelled CT torso (96^3 class, one plane, the ribs extruded), 8 frames each at 128^2,
written only with the public API (addon/api.py); a ``render_post`` handler records, per frame, the derived-data
builds by kind (``render.derived.stats``), the textures uploaded through the texture cache
(``gpu_util.tex_uploads``) and the frame's wall time:

- ``anim_camera_builds_per_frame`` / ``..._uploads_per_frame``: a turntable (only the camera moves);
- ``anim_plane_...``: the clipping plane moving along its normal;
- ``anim_extrude_...``: the ribs' extrusion distance growing;
- ``anim_tf_...``: the TF's stops and window changing on every frame.

Per frame means the mean over frames 2..8 (frame 1 builds what the scene needs). Counts are exact (their noise is
0); ``anim_<kind>_frame_ms`` (median of frames 2..8) and ``anim_<kind>_over_camera`` (that median over the
turntable's; ``_noise`` the larger of half the per-frame ratios' interquartile range and the A/A
``anim_camera_b_over_camera``: the turntable rendered again last) are for reading, without targets.

    FABRICA_ZIP=dist/fabrica-0.1.0.zip .venv/bin/python tools/bench.py --only animation
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
from benches import targets  # noqa: E402
import numpy as np  # noqa: E402

NAME = "animation"
KINDS = ("camera", "plane", "extrude", "tf")
TARGETS = targets("""
anim_camera_builds_per_frame  <= 0.0   issue 18: a camera move rebuilds nothing
anim_camera_uploads_per_frame <= 0.0   issue 18: a camera move uploads nothing
anim_tf_builds_per_frame      <= 1.0   issue 18: a TF change rebuilds only what depends on it
""")
FAB = H.FAB
CT_RAMP, CT_WINDOW = H.helpers.CT_RAMP, H.helpers.CT_WINDOW  # the tests' torso ramp (tests/helpers.py)
FRAMES = 8


def log(*a):
    print("[bench animation]", *a, flush=True)


def _scene(kind, directory, n, size):
    import bpy
    api = FAB.api
    H.fresh()
    obj, c, *_ = H.torso_scene(n, directory, CT_RAMP, CT_WINDOW, (0.35, -1.0, 0.3), 2.6, 0.5, size, 1.0,
                               name=f"torso{n}")
    FAB.addon.cache_writer.wait()  # the import writes the cache in the background (docs/import.md): not while timed
    plane = api.add_clipping_plane(obj, normal=(-0.5, -1.0, 0.1), point=tuple(c))
    api.extrude(obj, 2, 1, 20.0)
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, FRAMES
    if kind == "camera":
        api.orbit_camera(obj, 1, FRAMES)
    elif kind == "plane":
        n_w = plane.matrix_world.to_3x3().col[2]
        for f in (1, FRAMES):
            plane.location = plane.location + n_w * (0.1 if f == FRAMES else 0.0)
            plane.keyframe_insert("location", frame=f)
    elif kind == "extrude":
        for f, d in ((1, 5.0), (FRAMES, 60.0)):
            api.extrude(obj, 2, 1, d)
            api.keyframe(obj, f, tf=False, window=False, opacity=False)
    elif kind == "tf":
        pts = [(CT_WINDOW[0] + p * (CT_WINDOW[1] - CT_WINDOW[0]), col) for p, col in CT_RAMP]
        api.set_transfer_function(FAB.api.volume(obj), pts)
        api.keyframe(obj, 1, extrusions=False)
        api.set_transfer_function(obj, [(v + (150.0 if 0 < i < len(pts) - 1 else 0.0), col)
                                        for i, (v, col) in enumerate(pts)], window=(CT_WINDOW[0], CT_WINDOW[1] + 300))
        api.keyframe(obj, FRAMES, extrusions=False)
    scene.frame_set(1)
    return scene


def measure(kind, directory, n, size):
    import bpy
    D, G = FAB.addon.render.derived, FAB.addon.render.gpu_util
    scene = _scene(kind, directory, n, size)
    scene.render.image_settings.file_format = "PNG"
    log_ = []
    last = {"stats": dict(D.stats), "up": G.tex_uploads, "t": None}

    def pre(scene, *_a):
        last["t"] = time.perf_counter()

    def post(scene, *_a):
        now = dict(D.stats)
        log_.append({"frame": scene.frame_current, "seconds": time.perf_counter() - last["t"],
                     "builds": {k: v - last["stats"].get(k, 0) for k, v in now.items()
                                if v != last["stats"].get(k, 0)},
                     "uploads": G.tex_uploads - last["up"]})
        last["stats"], last["up"] = now, G.tex_uploads
    bpy.app.handlers.render_pre.append(pre)
    bpy.app.handlers.render_post.append(post)
    try:
        FAB.api.render(str(H.OUT / f"anim_{kind}_"), animation=True)
    finally:
        bpy.app.handlers.render_pre.remove(pre)
        bpy.app.handlers.render_post.remove(post)
    return log_


def run(res, meta, quick):
    n, size = (48, 64) if quick else (96, 128)
    logs = {}

    def part(d):
        for kind in KINDS + ("camera_b",):  # the turntable again last: the A/A of the frame times
            logs[kind] = measure(kind.split("_")[0], d, n, size)
    H.run_parts(meta, "fabrica-animation-", [("animations", part)], log)
    for kind, lg in logs.items():
        if kind not in KINDS:
            continue
        rest = lg[1:]
        res[f"anim_{kind}_builds_per_frame"] = float(np.mean([sum(e["builds"].values()) for e in rest]))
        res[f"anim_{kind}_builds_per_frame_noise"] = 0.0
        res[f"anim_{kind}_uploads_per_frame"] = float(np.mean([e["uploads"] for e in rest]))
        res[f"anim_{kind}_uploads_per_frame_noise"] = 0.0
        kinds = sorted({k for e in rest for k in e["builds"]})
        meta.setdefault("animation", {})[kind] = {
            "built_kinds": kinds, "first_frame_builds": lg[0]["builds"], "first_frame_uploads": lg[0]["uploads"],
            "frames": len(lg)}
        res[f"anim_{kind}_frame_ms"] = 1e3 * float(np.median([e["seconds"] for e in rest]))
    cam = np.array([e["seconds"] for e in logs["camera"][1:]])
    # the same turntable rendered again after the others: what two identical animations read as in this run (the
    # animations run one after another, not interleaved, so drift between them is noise the per-frame spread misses)
    aa = float(np.median([e["seconds"] for e in logs["camera_b"][1:]]) / np.median(cam))
    res["anim_camera_b_over_camera"] = aa
    for kind in KINDS[1:]:
        t = np.array([e["seconds"] for e in logs[kind][1:]])
        r = t / np.median(cam)
        q25, q50, q75 = np.percentile(r, [25, 50, 75])
        res[f"anim_{kind}_over_camera"] = float(q50)
        res[f"anim_{kind}_over_camera_noise"] = max(float((q75 - q25) / 2), abs(aa - 1.0))
    meta.setdefault("animation", {})["setup"] = {"volume": f"torso {n}", "image": f"{size}^2", "frames": FRAMES}


def docs(res, meta):
    an = meta.get("animation", {})
    st = an.get("setup", {})
    lines = ["## Animation (issue 18)", "",
             f"`render(animation=True)` of the {st.get('volume', '?')} phantom (labels, one plane, ribs extruded), "
             f"{st.get('frames', '?')} frames at {st.get('image', '?')}; per frame = the mean over frames 2.. (frame 1 "
             "builds what the scene needs).", "",
             "| animation | builds / frame | uploads / frame | what is rebuilt | frame ms (median) "
             "| over the turntable's |",
             "|---|---|---|---|---|---|"]
    for kind in KINDS:
        k = f"anim_{kind}"
        over = (f"{res.get(k + '_over_camera', float('nan')):.2f} ±{res.get(k + '_over_camera_noise', 0):.2f}"
                if kind != "camera" else "1")
        lines.append(f"| {kind} | {res.get(k + '_builds_per_frame', float('nan')):.2f} | "
                     f"{res.get(k + '_uploads_per_frame', float('nan')):.2f} | "
                     f"{', '.join(an.get(kind, {}).get('built_kinds', [])) or 'nothing'} | "
                     f"{res.get(k + '_frame_ms', float('nan')):.0f} | {over} |")
    if "anim_camera_b_over_camera" in res:
        lines.append(f"\nThe turntable rendered again after the others reads {res['anim_camera_b_over_camera']:.2f}x "
                     "the first (A/A: the animations run one after another, so that much drift is noise; the ± above "
                     "includes it).")
    lines.append("")
    for k, (op, tgt, src) in TARGETS.items():
        lines.append(f"- `{k}` = {res.get(k, float('nan')):.2f} ({op} {tgt:g}, {src}): "
                     f"{H.target_verdict(TARGETS, res, k)}")
    return lines


if __name__ == "__main__":
    H.run_section(NAME, run, docs)
