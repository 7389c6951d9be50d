"""Gallery of the illustrative finish (issue 11, thesis Fig. 7.6): contours | lit spheres | both over a canvas, on
the synthetic CT torso (bone, vessels, kidneys each with its own sphere) and on the MNI ICBM152 T1 brain with its
grey / white matter labels. Writes docs/gallery/finish_<scene>_<panel>.png and the strips
docs/gallery/strip_finish_torso.png, strip_finish_mni.png (the spheres used are inset under panel b, as in 7.6b).

    .venv/bin/python tools/gallery_finish.py [--res 512] [--torso 192] [--only torso|mni]

Renders through bpy.ops.render.render() (F12) with the extension installed from the zip (tools/harness.py).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as H  # noqa: E402

import bpy  # noqa: E402
import numpy as np  # noqa: E402

FAB = H.FAB
GALLERY = H.ROOT / "docs" / "gallery"

TORSO_RAMP = H.helpers.PLATE_RAMP  # the torso plate (tests/helpers.py), window -200 .. 1200 HU
TORSO_SPHERES = {2: "basic_bright", 3: "basic_bright", 4: "red_wax", 5: "red_wax", 6: "clay_brown"}
# MNI T1 (0..255; grey matter 132-192, white matter 196-230): background and CSF clear, grey matter a
# translucent warm shell (alpha 0.15 per mm), white matter opaque ivory from ~205 (inside the white-matter label,
# not at its partial-volume rim): both structures show, each with its own sphere
MNI_RAMP = [
    (0.00, (0.0, 0.0, 0.0, 0.0)), (0.45, (0.80, 0.55, 0.50, 0.0)), (0.55, (0.85, 0.55, 0.50, 0.15)),
    (0.76, (0.85, 0.60, 0.55, 0.15)), (0.83, (0.95, 0.93, 0.88, 1.0)), (1.00, (1.0, 0.98, 0.94, 1.0))]
MNI_SPHERES = {1: "clay_warm", 2: "pearl"}
PLAIN_BG = (0.80, 0.79, 0.76)


def log(*a):
    print("[gallery_finish]", *a, flush=True)


# contour threshold per scene (L units): the torso's thin ribs are textured, only their strongest edges are drawn;
# the brain keeps the default
THRESHOLD = {"torso": 16.0, "mni": 10.0}


def set_finish(contours, spheres, canvas, table, threshold):
    f = bpy.context.scene.fabrica.finish
    f.enabled = True
    f.contours, f.lit_spheres, f.canvas = contours, spheres, canvas
    f.contour_threshold = threshold
    f.spheres.clear()
    for lid, name in table.items():
        it = f.spheres.add()
        it.label_id, it.matcap = lid, name
    bpy.context.view_layer.update()


PANELS = (("a_contours", True, False, False), ("b_lit_spheres", False, True, False),
          ("c_both_canvas", True, True, True))


def render_panels(key, table):
    paths, times = [], {}
    for name, c, s, cv in PANELS:
        set_finish(c, s, cv, table, THRESHOLD[key])
        t, _, rgba = H.render()
        times[name] = t
        p = GALLERY / f"finish_{key}_{name}.png"
        H.save_png(rgba, p)
        paths.append(p)
        log(f"{key} {name}: {t:.2f} s")
    return paths, times


def swatches(table, size):
    """The spheres used (the default first), side by side: (size, n*size, 3) sRGB, rows top first."""
    fin = FAB.addon.effects.finish
    names = [fin.DEFAULT_MATCAP] + sorted(set(table.values()) - {fin.DEFAULT_MATCAP})
    tiles = []
    for n in names:
        img = fin.resample(fin.load_sphere(fin.MATCAP_PREFIX + n), size, size)[::-1]
        tiles.append(H.srgb(img))
    return np.concatenate(tiles, axis=1), names


def strip(paths, out, table, height=384):
    def inset(i, rgb):
        if i == 1:  # panel b: the spheres used, inset at the bottom (thesis Fig. 7.6b)
            sw, _ = swatches(table, height // 8)
            rgb[-sw.shape[0] - 6:-6, 6:6 + sw.shape[1]] = sw
    H.strip(paths, out, height=height, gap=4, decorate=inset)
    log(f"wrote {out}")


def setup(res):
    H.gallery_scene(res, PLAIN_BG)  # no jitter: its noise would feed the Sobel


def torso(res, n, work):
    from samples import phantoms
    setup(res)
    hu, labels, aff, _ = phantoms.torso(n)
    obj = H.add_volume(hu, aff, work, name="torso", labels=labels.astype(np.int32))
    H.helpers.set_ramp(obj, TORSO_RAMP, (-200.0, 1200.0))
    H.frame_camera(obj, hu.shape, direction=(0.35, -1.0, 0.15), fill=1.2)
    paths, times = render_panels("torso", TORSO_SPHERES)
    strip(paths, GALLERY / "strip_finish_torso.png", TORSO_SPHERES)
    return times


def mni(res, work):
    import nibabel as nib
    import mni as M
    setup(res)
    paths = M.mni_paths()
    lab, laff = M.mni_labels()
    lp = Path(work) / "mni_labels.nii.gz"
    nib.save(nib.Nifti1Image(lab, laff), str(lp))
    obj, _ = FAB.addon.importer.import_volume(bpy.context, paths["t1"], labels_path=str(lp), modality="MR",
                                              directory=str(work), name="MNI T1")
    bpy.context.view_layer.update()
    H.helpers.set_ramp(obj, MNI_RAMP, (0.0, 255.0))
    shape = tuple(int(v) for v in obj.data["fabrica_dims"])[::-1]
    H.frame_camera(obj, shape, direction=(-1.0, -0.35, 0.45), fill=1.45)
    paths_, times = render_panels("mni", MNI_SPHERES)
    strip(paths_, GALLERY / "strip_finish_mni.png", MNI_SPHERES)
    return times


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=512)
    ap.add_argument("--torso", type=int, default=192, help="torso phantom size n (n x 3n/4 x n voxels)")
    ap.add_argument("--only", choices=("torso", "mni"))
    a = ap.parse_args(argv)
    GALLERY.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="fabrica-gallery-finish-"))
    t0 = time.perf_counter()
    if a.only in (None, "torso"):
        torso(a.res, a.torso, work)
    if a.only in (None, "mni"):
        mni(a.res, work)
    log(f"done in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
