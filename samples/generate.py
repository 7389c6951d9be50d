"""Write every phantom as NIfTI (+ a JSON sidecar with its meta) into a folder.

    python samples/generate.py out/samples [--n 128]

Files: shepp_logan, mri_head, torso + torso_labels, vessels, corner_marker, two_bars, sphere (``.nii.gz``
each, ``<name>.json`` beside it). Arrays are (nz, ny, nx) in LPS; NIfTI stores (i, j, k) in RAS, so the data
are transposed and the affine becomes ``RAS = diag(-1, -1, 1, 1) @ LPS``.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: make `samples` importable from the repository root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from samples import phantoms  # noqa: E402

LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
NIFTI_INTENT_LABEL = 1002


def write_nifti(path, array, affine_lps, meta=None, label=False):
    """Save a (nz, ny, nx) LPS volume as NIfTI-1 (RAS affine in both qform and sform, mm units)."""
    import nibabel as nib

    data = np.ascontiguousarray(np.asarray(array).transpose(2, 1, 0))  # -> [i, j, k]
    ras = LPS_TO_RAS @ np.asarray(affine_lps, float)
    img = nib.Nifti1Image(data, ras)
    hdr = img.header
    hdr.set_data_dtype(data.dtype)
    hdr.set_xyzt_units("mm", "sec")
    img.set_qform(ras, code=1)  # scanner
    img.set_sform(ras, code=1)
    desc = (meta or {}).get("description", "")
    hdr["descrip"] = desc.encode("ascii", "replace")[:79]
    if label:
        hdr.set_intent(NIFTI_INTENT_LABEL)
    nib.save(img, str(path))
    if meta is not None:
        side = Path(str(path).replace(".nii.gz", ".json").replace(".nii", ".json"))
        side.write_text(json.dumps(meta, indent=1, sort_keys=True))
    return Path(path)


def main(out_dir="out/samples", n=128):
    """Generate everything at size ``n`` (the tiny test phantoms keep their own sizes) into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    a, aff, meta = phantoms.shepp_logan_3d(n, antialias=True)
    written.append(write_nifti(out / "shepp_logan.nii.gz", a, aff, meta))
    a, aff, meta = phantoms.mri_head(n, antialias=True)
    written.append(write_nifti(out / "mri_head.nii.gz", a, aff, meta))
    hu, labels, aff, meta = phantoms.torso(n)
    written.append(write_nifti(out / "torso.nii.gz", hu, aff, {k: v for k, v in meta.items()
                                                             if not k.startswith("label")}))
    lmeta = dict(meta, modality="LABEL", units="", description="labels of torso.nii.gz")
    written.append(write_nifti(out / "torso_labels.nii.gz", labels, aff, lmeta, label=True))
    a, aff, meta = phantoms.vessel_tree(n)
    written.append(write_nifti(out / "vessels.nii.gz", a, aff, meta))
    for name, fn in (("corner_marker", phantoms.corner_marker), ("two_bars", phantoms.two_bars),
                     ("sphere", phantoms.sphere)):
        a, aff, meta = fn()
        written.append(write_nifti(out / f"{name}.nii.gz", a, aff, meta))
    return written


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", nargs="?", default="out/samples")
    ap.add_argument("--n", type=int, default=128, help="size of the large phantoms (default 128)")
    args = ap.parse_args()
    for p in main(args.out_dir, args.n):
        print(p)
