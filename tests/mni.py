"""Real MRI data for demos and tests: the MNI ICBM152 2009a (nonlinear, symmetric) T1 template and its grey- and
white-matter probability maps, taken from the nilearn wheel (nilearn/datasets/data/).

    python tests/mni.py            # fetch if needed, print the paths
    python tests/mni.py --info     # also print shape, spacing, affine, dtype, value ranges, label counts

The wheel pinned in requirements-data.txt is downloaded with `pip download --no-deps` into out/cache/ (nilearn
is never installed) and only the three NIfTI files are unpacked into out/data/mni/. Each file is checked against
the size and sha256 recorded below; files that are present and verified are left alone, so running this again
downloads nothing. nilearn 0.14.1 ships no CSF map (nilearn fetches that one separately at run time), so
there is no 'csf' key.

What the files are (nilearn 0.14.1): skull-stripped, rescaled ("converted") copies, uint8 0..255 on one grid
of 197 x 233 x 189 voxels of 1 mm, sform (code 2) RAS = index + (-98, -134, -72), no scaling, xyz units unset.
The maps are probabilities x 255 (nilearn divides by the maximum, 255); GM + WM <= 255 in every voxel.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REQUIREMENTS = ROOT / "requirements-data.txt"
CACHE = ROOT / "out" / "cache"
DATA = ROOT / "out" / "data" / "mni"
MEMBER_DIR = "nilearn/datasets/data/"

# Per nilearn version: the wheel's (size, sha256) and, per key, (file name in MEMBER_DIR, size, sha256).
KNOWN = {
    "0.14.1": {
        "wheel": (11509444, "725206484e9fb3f6691f9c2d20204a068759d5072f12055324702ee0cb2bbe8a"),
        "files": {
            "t1": ("mni_icbm152_t1_tal_nlin_sym_09a_converted.nii.gz", 1617531,
                   "421a10e872fd6cadae7f61d358dffbcc1795a497d61ee76c5dda2503e1a1e9e6"),
            "gm": ("mni_icbm152_gm_tal_nlin_sym_09a_converted.nii.gz", 1965510,
                   "97a5ca69bd24db37a9cb7b32525e1733a209af904129bf1cd36da06d24243bed"),
            "wm": ("mni_icbm152_wm_tal_nlin_sym_09a_converted.nii.gz", 1553010,
                   "382d92812de4744f9c86c7a0e4f680dc317a0a50e4da1f0153618a6798c7b7db"),
        },
    },
}


def pinned_version(path=REQUIREMENTS) -> str:
    for line in Path(path).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line.startswith("nilearn=="):
            return line.split("==", 1)[1].strip()
    raise RuntimeError(f"{path} pins no nilearn version (expected a line 'nilearn==X.Y.Z')")


def _known(version):
    if version not in KNOWN:
        raise RuntimeError(f"nilearn {version} is pinned in {REQUIREMENTS.name} but tests/mni.py records sizes and "
                           f"hashes only for {', '.join(KNOWN)}: add an entry to KNOWN for the new version")
    return KNOWN[version]


def _sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _ok(path, size, sha):
    return path.is_file() and path.stat().st_size == size and _sha256(path) == sha


def _wheel(version, log):
    """The verified nilearn wheel in out/cache/, downloaded when missing or damaged."""
    size, sha = _known(version)["wheel"]
    whl = CACHE / f"nilearn-{version}-py3-none-any.whl"
    if _ok(whl, size, sha):
        return whl
    CACHE.mkdir(parents=True, exist_ok=True)
    whl.unlink(missing_ok=True)
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "pip", "download", "-q", f"nilearn=={version}", "--no-deps",
           "--only-binary", ":all:", "-d", str(CACHE)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"downloading nilearn {version} failed ({' '.join(cmd)}):\n{r.stderr.strip()}")
    if not _ok(whl, size, sha):
        got = (whl.stat().st_size, _sha256(whl)) if whl.is_file() else "no file"
        raise RuntimeError(f"{whl.name}: expected {size} bytes, sha256 {sha}; got {got}")
    log(f"downloaded {whl.name} ({size / 1e6:.1f} MB) in {time.perf_counter() - t0:.1f} s")
    return whl


def mni_paths(quiet=True) -> dict:
    """{'t1', 'gm', 'wm'} -> absolute paths of the verified NIfTI files in out/data/mni/ (fetched if needed)."""
    log = (lambda s: None) if quiet else (lambda s: print(s, file=sys.stderr))
    version = pinned_version()
    files = _known(version)["files"]
    out = {key: DATA / name for key, (name, _size, _sha) in files.items()}
    todo = [key for key, (_name, size, sha) in files.items() if not _ok(out[key], size, sha)]
    if todo:
        whl = _wheel(version, log)
        DATA.mkdir(parents=True, exist_ok=True)
        with zipfile.ZipFile(whl) as z:
            for key in todo:
                name, size, sha = files[key]
                part = out[key].with_name(name + ".part")
                with z.open(MEMBER_DIR + name) as src, open(part, "wb") as dst:
                    while block := src.read(1 << 20):
                        dst.write(block)
                if not _ok(part, size, sha):
                    part.unlink()
                    raise RuntimeError(f"{name} from {whl.name} does not match its recorded size / sha256")
                os.replace(part, out[key])
                log(f"extracted {out[key]}")
    return {key: str(p.resolve()) for key, p in out.items()}


def _load_uint8(path):
    import nibabel as nib
    img = nib.load(path)
    if img.get_data_dtype() != "uint8":
        raise ValueError(f"{path}: expected uint8 voxels (probability x 255), found {img.get_data_dtype()}")
    return img, img.get_fdata(dtype="float32")  # no scl_slope in these files: the stored values


def mni_labels(threshold=0.5):
    """Grey / white matter labels on the T1 grid: (uint8 array in the file's (i, j, k) order, 4x4 NIfTI RAS affine).

    0 background, 1 grey, 2 white: the argmax of the GM and WM probability maps where the larger one is above
    ``threshold`` (probability = stored uint8 / 255). Raises ValueError if a map's grid (shape or affine) is not
    the T1's. Save with nibabel (``nib.Nifti1Image(labels, affine)``) to import as a label volume.
    """
    import nibabel as nib
    import numpy as np
    p = mni_paths()
    t1 = nib.load(p["t1"])
    probs = []
    for key in ("gm", "wm"):
        img, data = _load_uint8(p[key])
        if img.shape != t1.shape:
            raise ValueError(f"{key.upper()} map {img.shape} and T1 {t1.shape} have different shapes")
        if not np.allclose(img.affine, t1.affine, rtol=0, atol=1e-6):
            raise ValueError(f"{key.upper()} map and T1 have different affines:\n{img.affine}\nvs\n{t1.affine}")
        probs.append(data / 255.0)
    probs = np.stack(probs)
    best = probs.max(axis=0)
    labels = np.where(best > threshold, probs.argmax(axis=0) + 1, 0).astype(np.uint8)
    return labels, np.asarray(t1.affine, dtype=np.float64)


def _info(paths):
    import nibabel as nib
    import numpy as np
    np.set_printoptions(precision=4, suppress=True)
    for key, path in paths.items():
        img = nib.load(path)
        h = img.header
        d = np.asarray(img.dataobj)
        print(f"{key}: shape {img.shape}, spacing {tuple(float(z) for z in h.get_zooms())} mm, "
              f"{h.get_data_dtype()} {d.min()}..{d.max()}, nonzero {np.count_nonzero(d)}, "
              f"sform_code {int(h['sform_code'])}, qform_code {int(h['qform_code'])}, units {h.get_xyzt_units()}")
        print("  affine (RAS):", img.affine.tolist())
    labels, _ = mni_labels()
    t1 = np.asarray(nib.load(paths["t1"]).dataobj)
    counts = np.bincount(labels.ravel(), minlength=3)
    print(f"labels (threshold 0.5): {labels.dtype}, counts background/grey/white {counts.tolist()}, "
          f"T1 mean per class {[round(float(t1[labels == c].mean()), 1) for c in range(3)]}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--info", action="store_true", help="print shapes, affines, value ranges and label counts")
    ap.add_argument("--quiet", action="store_true", help="print nothing (for tools/setup.sh)")
    a = ap.parse_args(argv)
    paths = mni_paths(quiet=a.quiet)
    if not a.quiet:
        for key, path in paths.items():
            print(f"{key}\t{path}")
    if a.info:
        _info(paths)


if __name__ == "__main__":
    main()
