"""Gallery strips for volumetric unsharp masking (thesis ch. 4): Phong | lightening | darkening | both | harmonized,
on the MNI ICBM152 2009a T1 template (tests/mni.py; the MRI_T1_HEAD preset's stops over the template's 0-255 range,
colours at 70 %: the cortex and its gyri in mid-tones) and on the CT torso phantom (samples/phantoms.torso).

    FABRICA_ZIP=dist/fabrica-0.1.0-linux_x64.zip .venv/bin/python tools/gallery_unsharp.py [--res 512] [--torso 256]

Writes docs/gallery/strip_unsharp_mni.png, docs/gallery/strip_unsharp_torso.png (and every frame, full size, to
out/gallery_unsharp/). Renders through F12 (bpy.ops.render.render) with the thesis's default levels (lightening 3,
darkening 2) at 2 samples per voxel.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as H  # noqa: E402  (installs the extension, imports bpy)

FAB = H.FAB
GALLERY = H.ROOT / "docs" / "gallery"
OUT = H.ROOT / "out" / "gallery_unsharp"

# the MRI_T1_HEAD preset's stops over the template's 0..255 (CSF and background clear, grey matter opaque), its
# colours at 70 % so that the cortex sits in the mid-tones and lightening has room below white
MNI_WINDOW = (0.0, 255.0)
MNI_COLOUR_SCALE = 0.7
TORSO_RAMP = H.helpers.PLATE_RAMP  # the torso plate (tests/helpers.py), window -200 .. 1200 HU
TORSO_WINDOW = (-200.0, 1200.0)
CONFIGS = {  # name -> unsharp settings (None: plain Phong)
    "phong": None,
    "lighten": dict(lighten=True, darken=False, harmonize=False),
    "darken": dict(lighten=False, darken=True, harmonize=False),
    "both": dict(lighten=True, darken=True, harmonize=False),
    "harmonized": dict(lighten=True, darken=False, harmonize=True),
}


def apply(obj, cfg):
    """Unsharp masking on ``obj`` with the settings ``cfg`` (None: off); levels may be given as ints."""
    import bpy
    u = obj.data.fabrica.unsharp
    u.enabled = cfg is not None
    for k, v in (cfg or {}).items():
        setattr(u, k, str(v) if k.endswith("_level") else v)
    obj.data.update_tag()
    bpy.context.view_layer.update()


def shoot(obj, name, res):
    paths = []
    for c, cfg in CONFIGS.items():
        apply(obj, cfg)
        t, _te, rgba = H.render()
        p = OUT / f"{name}_{c}.png"
        H.save_png(rgba, p)
        paths.append(p)
        print(f"[gallery] {name} {c}: {t:.2f} s", flush=True)
    H.strip(paths, GALLERY / f"strip_unsharp_{name}.png")
    return paths


def scene_settings(res):
    import bpy
    H.setup_render(res, res, spv=2.0, jitter=True, world=(0.02, 0.022, 0.028))
    sc = bpy.context.scene
    sc.render.film_transparent = False


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--torso", type=int, default=256, help="torso phantom size n (n x 3n/4 x n voxels)")
    ap.add_argument("--only", default="mni,torso")
    a = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    GALLERY.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="fabrica-gallery-unsharp-"))
    only = a.only.split(",")
    if "mni" in only:
        import bpy
        import mni
        H.fresh()
        t1 = mni.mni_paths()["t1"]
        obj, _w = FAB.addon.importer.import_volume(bpy.context, t1, modality="MR", preset="MRI_T1_HEAD",
                                                   name="MNI T1", directory=str(work))
        bpy.context.view_layer.update()  # matrix_world is stale until the depsgraph evaluates
        stops = [(p, (r * MNI_COLOUR_SCALE, g * MNI_COLOUR_SCALE, b * MNI_COLOUR_SCALE, a))
                 for p, (r, g, b, a) in FAB.addon.tf.PRESETS["MRI_T1_HEAD"][4]]
        H.helpers.set_ramp(obj, stops, MNI_WINDOW)
        shape = tuple(int(v) for v in obj.data["fabrica_dims"])[::-1]
        H.frame_camera(obj, shape, direction=(0.55, -0.35, 0.75), fill=1.5)  # from above, front left
        scene_settings(a.res)
        shoot(obj, "mni", a.res)
    if "torso" in only:
        import bpy
        from samples import phantoms
        H.fresh()
        hu, _lab, aff, _ = phantoms.torso(a.torso)
        obj = H.add_volume(hu, aff, work, name="torso", preset="CT_BONE", scale=0.01, modality="CT")
        H.helpers.set_ramp(obj, TORSO_RAMP, TORSO_WINDOW)
        H.frame_camera(obj, hu.shape, direction=(-0.35, -1.0, 0.15), fill=1.1)
        scene_settings(a.res)
        shoot(obj, "torso", a.res)
    print(f"[gallery] strips in {GALLERY}, frames in {OUT}")


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"[gallery] {time.perf_counter() - t0:.0f} s")
