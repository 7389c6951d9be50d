"""Gallery of segmentations (issue 17): the MNI ICBM152 T1 brain with a 3D Slicer .seg.nrrd of three named,
coloured segments -- "Grey matter", "White matter" (from the MNI GM / WM maps) and "Motor ROI" (a sphere over the
right central region that overlaps both, so the file holds two layers). Imported like a user would (File > Import
with a segmentation): names and colours fill the Structures list, own colour on.

- a: as imported (the smaller structure on top: the ROI covers grey and white where they overlap);
- b: the ROI hidden: its overlap voxels go back to grey / white matter (re-resolved at render);
- c: grey matter moved on top of the ROI (its "On Top" value raised);
- d: a cut (the public API's clipping plane, facing the camera, through the brain's centre) shows all three
  structures in their own colours on the section, white matter pulled 8 mm out of it.

Writes docs/gallery/segmentation_mni_<panel>.png and docs/gallery/strip_segmentation_mni.png.

    .venv/bin/python tools/gallery_segmentation.py [--res 512]

The .seg.nrrd is written by slicerio in .venv-gen (tests/gen/segmentations.py --seg-nrrd).
"""
from __future__ import annotations

import argparse
import json
import subprocess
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
GEN_PY = H.ROOT / ".venv-gen" / "bin" / "python"
# the MNI T1 ramp of tools/gallery_finish.py: grey matter a translucent shell, white matter opaque
MNI_RAMP = [
    (0.00, (0.0, 0.0, 0.0, 0.0)), (0.45, (0.80, 0.55, 0.50, 0.0)), (0.55, (0.85, 0.55, 0.50, 0.15)),
    (0.76, (0.85, 0.60, 0.55, 0.15)), (0.83, (0.95, 0.93, 0.88, 1.0)), (1.00, (1.0, 0.98, 0.94, 1.0))]
SEGMENTS = [{"key": "grey", "name": "Grey matter", "color": [0.78, 0.52, 0.45]},
            {"key": "white", "name": "White matter", "color": [0.93, 0.90, 0.78]},
            {"key": "roi", "name": "Motor ROI", "color": [0.20, 0.45, 0.85]}]
BG = (0.80, 0.79, 0.76)


def log(*a):
    print("[gallery_segmentation]", *a, flush=True)


def write_seg(work):
    import mni as M
    lab, ras = M.mni_labels()  # (i, j, k) order, RAS affine
    lab = lab.transpose(2, 1, 0)  # (z, y, x)
    lps = np.diag([-1.0, -1.0, 1.0, 1.0]) @ ras
    nz, ny, nx = lab.shape
    k, j, i = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    pw = np.einsum("ab,bzyx->azyx", lps[:3, :3], np.stack([i, j, k]).astype(np.float32)) \
        + lps[:3, 3, None, None, None]
    # LPS: the patient's right is -x, posterior +y: the right central region, on the side the camera sees
    c = np.array([-48.0, 15.0, 45.0])
    roi = ((pw - c[:, None, None, None]) ** 2).sum(0) < 26.0 ** 2
    roi &= lab > 0
    masks = work / "mni_masks.npz"
    np.savez(masks, affine=lps, grey=lab == 1, white=lab == 2, roi=roi)
    spec = work / "spec.json"
    spec.write_text(json.dumps(SEGMENTS))
    out = work / "mni_brain.seg.nrrd"
    r = subprocess.run([str(GEN_PY), str(H.ROOT / "tests" / "gen" / "segmentations.py"), "--seg-nrrd", str(masks),
                        str(spec), str(out)], capture_output=True, text=True)
    if r.returncode:
        raise RuntimeError(r.stderr[-3000:])
    log(r.stdout.strip())
    return out


def main(argv=None):
    import mni as M
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=512)
    a = ap.parse_args(argv)
    GALLERY.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="fabrica-gallery-seg-"))
    t0 = time.perf_counter()
    seg = write_seg(work)
    H.gallery_scene(a.res, BG)
    obj, warnings = FAB.addon.importer.import_volume(bpy.context, M.mni_paths()["t1"], labels_path=str(seg),
                                                     modality="MR", directory=str(work), name="MNI T1")
    for w in warnings:
        log("note:", w)
    bpy.context.view_layer.update()
    H.helpers.set_ramp(obj, MNI_RAMP, (0.0, 255.0))
    shape = tuple(int(v) for v in obj.data["fabrica_dims"])[::-1]
    H.frame_camera(obj, shape, direction=(-1.0, -0.35, 0.45), fill=1.45)
    labs = {lab.name: lab for lab in obj.data.fabrica.labels}
    log("structures:", ", ".join(f"{lab.label_id} {lab.name} (on top {lab.priority}, {lab.voxels} voxels)"
                                 for lab in obj.data.fabrica.labels))
    for lab in labs.values():
        lab.color_weight = 0.85
    paths = []
    from bl_ext.user_default.fabrica import api
    for panel in ("a_imported", "b_roi_hidden", "c_grey_on_top", "d_cut"):
        if panel == "b_roi_hidden":
            labs["Motor ROI"].visible = False
        if panel == "c_grey_on_top":
            labs["Motor ROI"].visible = True
            labs["Grey matter"].priority = 100
        if panel == "d_cut":
            labs["Grey matter"].priority = 0
            cam = bpy.context.scene.camera
            from mathutils import Vector
            c = np.asarray(sum((obj.matrix_world @ Vector(b) for b in obj.bound_box), Vector()) / 8.0)
            to_cam = np.asarray(cam.matrix_world.translation) - c
            api.add_clipping_plane(obj, tuple(to_cam / np.linalg.norm(to_cam)))
            api.extrude(obj, labs["White matter"].label_id, 1, 8.0)
        bpy.context.view_layer.update()
        t, _, rgba = H.render()
        p = GALLERY / f"segmentation_mni_{panel}.png"
        H.save_png(rgba, p)
        paths.append(p)
        log(f"{panel}: {t:.2f} s")
    strip_out = GALLERY / "strip_segmentation_mni.png"
    H.strip(paths, strip_out, height=384, gap=4)
    log(f"wrote {strip_out}")
    log(f"done in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
