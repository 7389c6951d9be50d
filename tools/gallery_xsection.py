"""Gallery of adaptive cross-sections (thesis ch. 7, Figs. 7.1, 7.5, 7.7): docs/gallery/xsection_*.png.

    FABRICA_ZIP=dist/fabrica-0.1.0-linux_x64.zip .venv/bin/python tools/gallery_xsection.py [--size 512] [--n 256]

1. The CT torso phantom cut by an oblique plane; the ribs, the aorta and the heart pulled out of the section;
   then the same with the cut-away part drawn pale; and a wedge of two planes with the ribs pulled out of both,
   the overlap of the two extrusions in green (Fig. 7.5 c).
2. The MNI ICBM152 2009a T1 brain (tests/mni.py) cut through the middle, with its white matter (label 2 of
   mni_labels()) pulled 14 mm out of the section.
3. The raw torso (no labels at all): the aorta grown on demand from a voxel picked on the cut (region growing
   within the density range the transfer function gives that voxel), shown in its own colour, pulled out.

Every picture is an F12 render (bpy.ops.render.render) through the installed extension; the scenes are set up with
the public scripting API (addon/api.py, docs/scripting.md): planes, extrusions, the TF, the growth (the one the
Extrude Structure tool runs).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as H  # noqa: E402
import numpy as np  # noqa: E402

FAB = H.FAB
GALLERY = H.ROOT / "docs" / "gallery"
# CT window -1000..1500 HU (ramp position = (HU + 1000) / 2500): fat faint, muscle / soft tissue translucent pink
# (the section's context), no opacity around 150 HU (so a contrast vessel's material stops at the soft tissue),
# contrast-filled vessels red, bone ivory
CT_RAMP = [(0.0, (0, 0, 0, 0)), (0.30, (0.9, 0.7, 0.55, 0.0)), (0.36, (0.95, 0.8, 0.62, 0.012)),
           (0.41, (0.78, 0.42, 0.36, 0.08)), (0.44, (0.78, 0.42, 0.36, 0.08)), (0.46, (0.8, 0.3, 0.26, 0.0)),
           (0.48, (0.85, 0.22, 0.2, 0.0)), (0.50, (0.88, 0.22, 0.18, 0.6)), (0.56, (1.0, 0.86, 0.76, 0.75)),
           (0.70, (1.0, 0.95, 0.86, 1.0)), (1.0, (1, 1, 1, 1.0))]
CT_WINDOW = (-1000.0, 1500.0)


def plane(obj, name, point, normal):
    return FAB.api.add_clipping_plane(obj, normal, point, name=name)


def ramp_points(stops, window):
    """Ramp stops at positions 0..1 of ``window`` as control points in data units."""
    lo, hi = window
    return [(lo + p * (hi - lo), col) for p, col in stops]


def shot(name):
    _t, _te, rgba = H.render()
    H.save_png(rgba, GALLERY / f"{name}.png")
    print("wrote", GALLERY / f"{name}.png", flush=True)
    return rgba


def strip(name, images):
    H.save_png(np.concatenate(images, axis=1), GALLERY / f"{name}.png")
    print("wrote", GALLERY / f"{name}.png", flush=True)


def torso(n, size, d, labels=True):
    obj, c, hu, lab, _aff = H.torso_scene(n, d, CT_RAMP, CT_WINDOW, (0.45, -1.0, 0.35), 1.9, 0.3, size, 2.0,
                                          labels=labels)
    return obj, c, hu, lab


def ct_torso(n, size, d):
    import bpy
    api = FAB.api
    H.fresh()
    obj, c, hu, lab = torso(n, size, d)
    full = shot("xsection_torso_full")
    plane(obj, "Coronal Cut", tuple(c), (-0.35, -1.0, 0.1))
    cut = shot("xsection_torso_cut")
    api.extrude(obj, 2, 1, 70.0)   # ribs
    api.extrude(obj, 5, 1, 60.0)   # aorta
    api.extrude(obj, 4, 1, 25.0)   # heart
    out = shot("xsection_torso_extruded")
    api.set_effect("clip", obj, ghost=True)
    ghost = shot("xsection_torso_pale")
    api.set_effect("clip", obj, ghost=False)
    strip("strip_xsection_torso", [full, cut, out, ghost])
    # two planes: a wedge, ribs out of both; the overlap green
    api.clear_clipping_planes(obj)
    plane(obj, "Cut Left", tuple(c), (0.9, -1.0, 0.15))
    plane(obj, "Cut Right", tuple(c), (-0.9, -1.0, 0.15))
    wedge = shot("xsection_torso_wedge")
    api.extrude(obj, 2, 1, 120.0)
    api.extrude(obj, 2, 2, 120.0)
    api.extrude(obj, 5, 1, 60.0)
    both = shot("xsection_torso_two_planes")
    strip("strip_xsection_two_planes", [wedge, both])


def mni_brain(size, d):
    import bpy
    import nibabel as nib
    import mni
    api = FAB.api
    H.fresh()
    lab, aff = mni.mni_labels()
    lp = Path(d) / "mni_labels.nii.gz"
    nib.save(nib.Nifti1Image(lab, aff), str(lp))
    obj = api.import_volume(mni.mni_paths()["t1"], labels=lp, modality="MR", directory=str(d), setup_scene=False)
    # grey matter (T1 ~130-190) pink and translucent, white matter (~195-230) opaque ivory
    api.set_transfer_function(obj, ramp_points([(0.0, (0, 0, 0, 0)), (0.40, (0.8, 0.5, 0.45, 0.0)),
                                                (0.52, (0.85, 0.5, 0.46, 0.12)), (0.72, (0.88, 0.56, 0.52, 0.2)),
                                                (0.78, (0.97, 0.94, 0.88, 0.85)), (1.0, (1, 1, 1, 1))],
                                               (0.0, 255.0)), window=(0.0, 255.0))
    shape = FAB.addon.readback.volume_arrays(obj)[0].shape
    c, r = H.volume_box_world(obj, shape)
    v = np.array([-0.55, -1.0, 0.65])
    H.add_camera(tuple(c + v / np.linalg.norm(v) * r * 1.55), tuple(c), clip=(r * 0.3, r * 6))
    H.setup_render(size, size, spv=2.0, jitter=True)
    plane(obj, "Brain Cut", tuple(c), (-0.35, -1.0, 0.55))
    cut = shot("xsection_mni_cut")
    api.extrude(obj, 2, 1, 14.0)
    wm = shot("xsection_mni_white_matter")
    strip("strip_xsection_mni", [cut, wm])


def raw_growth(n, size, d):
    import bpy
    api, X = FAB.api, FAB.addon.effects.clip.extrude
    H.fresh()
    obj, c, hu, truth = torso(n, size, d, labels=False)
    plane(obj, "Coronal Cut", tuple(c), (-0.35, -1.0, 0.1))
    cut = shot("xsection_raw_cut")
    it, plain = X.item_and_plain(obj)
    _name, N, C = X.plane_geometry(it, plain, 1)
    # the seed: where a click on the aorta's section lands (the phantom's ground truth only picks the voxel; the
    # growth knows nothing but the densities and the TF)
    a = np.argwhere(truth == 5)
    dd = a[:, ::-1] @ N + C
    seed = tuple(float(v) for v in a[np.argmin(np.abs(dd))][::-1])  # argwhere gives (z, y, x): reversed to (x, y, z)
    sid = api.grow(obj, seed, 1, 80.0)
    lab = next(lab for lab in obj.data.fabrica.labels if lab.label_id == sid)
    lab.use_color, lab.color, lab.color_weight = True, (0.95, 0.25, 0.2), 0.8
    g = obj.data.fabrica.clip.edits[0]
    print(f"grown structure {sid}: {g.voxels} voxels", flush=True)
    bpy.context.view_layer.update()
    grown = shot("xsection_raw_grown")
    strip("strip_xsection_raw", [cut, grown])


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--only", default="torso,mni,raw")
    a = ap.parse_args(argv)
    GALLERY.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(H.ROOT / "tools"))
    with tempfile.TemporaryDirectory(prefix="fabrica-gallery-xs-") as d:
        if "torso" in a.only:
            ct_torso(a.n, a.size, d)
        if "mni" in a.only:
            mni_brain(a.size, d)
        if "raw" in a.only:
            raw_growth(a.n, a.size, d)


if __name__ == "__main__":
    main()
