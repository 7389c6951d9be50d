"""Scan readers: every supported file format -> VolumeData (array (nz, ny, nx), affine LPS mm, meta).

Pure Python + numpy + the bundled reader libraries (imported lazily, so a missing wheel only affects its
format); no bpy. Every failure is a FabricaError with a message for the user.

    detect_format(path) -> 'nifti' | 'nrrd' | 'dicom' | 'tiff' | 'raw' | 'npy' | 'vdb'
    read_volume(path, fmt=None, series_uid=None, frame=None, raw=None, spacing=None) -> VolumeData
    read_labels(path, like, **kw) -> int32 array shaped like ``like.array``
    list_dicom_series(folder) -> [{uid, description, modality, n_slices, n_frames, series_number, series_uid}]
        (a multi-frame file's stacks are listed like series; n_frames > 1: its time points, the ``frame``)
    read_vdb_with_labels(path) -> (VolumeData, labels or None)
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import FabricaError
from ._common import MAX_LABEL_ID, check_path, int_labels  # noqa: F401 - MAX_LABEL_ID: the package's API
from .dicom import is_dicom_file, list_dicom_series
from .raw import RawOptions
from .tiff import TIFF_EXT
from .vdb import read_vdb_with_labels

FORMATS = ("nifti", "nrrd", "dicom", "tiff", "raw", "npy", "vdb")
_EXT = (
    (".nii.gz", "nifti"), (".nii", "nifti"), (".hdr", "nifti"),
    (".nrrd", "nrrd"), (".nhdr", "nrrd"),
    (".tif", "tiff"), (".tiff", "tiff"),
    (".npy", "npy"), (".vdb", "vdb"),
    (".raw", "raw"), (".img", "raw"), (".bin", "raw"),
    (".dcm", "dicom"), (".dicom", "dicom"),
)

__all__ = ["FORMATS", "RawOptions", "detect_format", "read_volume", "read_labels", "list_dicom_series",
           "read_vdb_with_labels"]


def _sniff(p):
    try:
        with open(p, "rb") as f:
            head = f.read(352)
    except OSError as e:
        raise FabricaError(f"cannot read '{p}': {e.strerror or e}") from None
    if head[128:132] == b"DICM":
        return "dicom"
    if head[:4] == b"NRRD":
        return "nrrd"
    if head[:6] == b"\x93NUMPY":
        return "npy"
    if head[:4] in (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"):
        return "tiff"
    if head[344:348] in (b"n+1\x00", b"n+2\x00") or head[4:8] in (b"n+2\x00",):
        return "nifti"
    if head[:2] == b"\x1f\x8b" and p.lower().endswith(".gz"):
        return "nifti"
    return None


def detect_format(path) -> str:
    """The format of ``path`` from its extension (or, for a folder, its contents; else its magic bytes)."""
    p = check_path(path, "any")
    if os.path.isdir(p):
        names = [n for n in sorted(os.listdir(p)) if not n.startswith(".")]
        files = [os.path.join(p, n) for n in names if os.path.isfile(os.path.join(p, n))]
        if any(is_dicom_file(f) or f.lower().endswith(".dcm") for f in files):
            return "dicom"
        if any(f.lower().endswith(TIFF_EXT) for f in files):
            return "tiff"
        for root, dirs, fs in os.walk(p):  # DICOM exports often nest the files in sub-folders
            dirs[:] = [d for d in dirs if not d.startswith(".")]
            if any(is_dicom_file(os.path.join(root, f)) for f in fs if not f.startswith(".")):
                return "dicom"
        raise FabricaError(f"'{p}' is a folder without DICOM or TIFF files; choose a scan file or a folder "
                           "holding a DICOM series or a TIFF stack")
    low = p.lower()
    for ext, fmt in _EXT:
        if low.endswith(ext):
            if ext == ".img" and (os.path.exists(p[:-4] + ".hdr") or os.path.exists(p[:-4] + ".HDR")):
                return "nifti"  # an Analyze / NIfTI pair
            return fmt
    fmt = _sniff(p)
    if fmt is None:
        raise FabricaError(f"cannot tell the format of '{p}': supported are NIfTI (.nii, .nii.gz), NRRD "
                           "(.nrrd, .nhdr), DICOM (a folder), TIFF (.tif), NumPy (.npy), OpenVDB (.vdb) and raw "
                           "(.raw, .img, .bin)")
    return fmt


def _load(path, fmt, series_uid=None, frame=None, raw=None, spacing=None):
    if fmt == "nifti":
        from . import nifti
        return nifti.load(path, frame)
    if fmt == "nrrd":
        from . import nrrd
        return nrrd.load(path, frame)
    raise FabricaError(f"label volumes must be NIfTI or NRRD files, not {fmt}")


def read_volume(path, *, fmt=None, series_uid=None, frame=None, raw: RawOptions | None = None, spacing=None,
                progress=None, cancelled=None, header=None):
    """Read a scan into a VolumeData.

    fmt: force a format (see FORMATS); series_uid: the DICOM series to read when a folder holds several;
    frame: the frame of a 4D NIfTI / NRRD or the time point of an enhanced DICOM stack; raw: the layout of a raw
    file; spacing: (sx, sy, sz) mm for formats without geometry (TIFF, .npy; overrides RawOptions.spacing for raw).
    progress(fraction, text) / cancelled(): the import's progress and Esc, for readers with long steps of their own
    (DICOM's decoding). header: the import's ``slabs.header`` of the same file and options (a DICOM series'
    headers are then not scanned again).
    """
    p = check_path(path, "any")
    fmt = detect_format(p) if fmt is None else str(fmt).lower()
    if fmt not in FORMATS:
        raise FabricaError(f"unknown format '{fmt}'; supported: {', '.join(FORMATS)}")
    if frame not in (None, 0) and fmt not in ("nifti", "nrrd", "dicom"):
        raise FabricaError(f"{fmt} files have no frames; frame={frame} cannot be used")
    try:
        if fmt == "nifti":
            from . import nifti
            return nifti.read(p, frame)
        if fmt == "nrrd":
            from . import nrrd
            return nrrd.read(p, frame)
        if fmt == "dicom":
            from . import dicom
            geo = header.extra.get("geometry") if header is not None and header.fmt == "dicom" else None
            return dicom.read(p, series_uid, frame, progress=progress, cancelled=cancelled, geometry=geo)
        if fmt == "tiff":
            from . import tiff
            return tiff.read(p, spacing)
        if fmt == "raw":
            from . import raw as raw_mod
            return raw_mod.read(p, raw, spacing)
        if fmt == "npy":
            from . import npy
            return npy.read(p, spacing)
        from . import vdb
        return vdb.read(p)
    except FabricaError:
        raise
    except MemoryError:
        raise FabricaError(f"'{p}' is too large to load into memory") from None
    except PermissionError:
        raise FabricaError(f"cannot read '{p}': permission denied") from None
    except Exception as e:  # a reader library failing in an unforeseen way: still a readable message
        raise FabricaError(f"cannot read '{p}' as {fmt}: {type(e).__name__}: {e}") from None


def _reorient(arr, aff, like_aff):
    """If ``aff`` describes the grid of ``like_aff`` with permuted / flipped axes, return ``arr`` transposed /
    flipped (exactly, no interpolation) onto the ``like`` grid, else None."""
    try:
        m = np.linalg.inv(aff) @ like_aff  # like index (i, j, k) -> label index
    except np.linalg.LinAlgError:
        return None
    r, t = np.round(m[:3, :3]), np.round(m[:3, 3])
    if np.max(np.abs(m[:3, :3] - r)) > 1e-3 or np.max(np.abs(m[:3, 3] - t)) > 1e-3:
        return None
    if not (np.all(np.abs(r).sum(axis=0) == 1) and np.all(np.abs(r).sum(axis=1) == 1)):
        return None
    lab = arr.transpose(2, 1, 0)  # (x, y, z) order
    perm = [int(np.flatnonzero(r[:, c])[0]) for c in range(3)]  # like axis c runs along label axis perm[c]
    out = lab.transpose(perm)
    for c in range(3):
        neg = r[perm[c], c] < 0
        if int(t[perm[c]]) != (out.shape[c] - 1 if neg else 0):
            return None  # shifted: not the same box
        if neg:
            out = np.flip(out, axis=c)
    return np.ascontiguousarray(out.transpose(2, 1, 0))


def load_labels(path, fmt, frame, kind):
    """(int32 labels (nz, ny, nx), affine) of the NIfTI / NRRD label file ``path`` on its own grid, checked by
    ``_common.int_labels``; ``kind`` names it in the messages ("label volume", "label map")."""
    fmt = fmt or detect_format(path)
    try:
        arr, aff, _meta = _load(path, fmt, frame=frame)
    except FabricaError:
        raise
    except Exception as e:  # noqa: BLE001 - a reader library failing in an unforeseen way: its message
        raise FabricaError(f"cannot read the {kind} '{path}': {type(e).__name__}: {e}") from None
    return int_labels(arr, f"{kind} '{path}'", kind), aff


def read_labels(path, like, **kw) -> np.ndarray:
    """Read an integer label volume (NIfTI or NRRD) on the grid of ``like`` (a VolumeData).

    The values must be integers (a float file is accepted when every value is an integer); the dimensions and
    the affine must match ``like`` (within 1e-3 mm x the largest spacing); a label volume stored with permuted
    or flipped axes on the same grid is reoriented. Returns int32 with shape ``like.array.shape``.
    """
    p = check_path(path, "file")
    fmt = kw.pop("fmt", None)
    frame = kw.pop("frame", None)
    if kw:
        raise FabricaError(f"read_labels: unknown options {', '.join(sorted(kw))}")
    arr, aff = load_labels(p, fmt, frame, "label volume")
    what = f"label volume '{p}'"
    like_aff = np.asarray(like.affine, dtype=np.float64)
    sp = np.linalg.norm(like_aff[:3, :3], axis=0)
    tol = 1e-3 * float(sp.max())
    like_shape = tuple(like.array.shape)
    if arr.shape == like_shape and np.max(np.abs(aff - like_aff)) <= tol:
        return arr
    if sorted(arr.shape) == sorted(like_shape):
        re = _reorient(arr, aff, like_aff)
        if re is not None and re.shape == like_shape:
            return np.ascontiguousarray(re)
    if arr.shape != like_shape:
        raise FabricaError(f"{what}: its dimensions {arr.shape[::-1]} differ from the scan's {like_shape[::-1]} "
                           "(x, y, z); the labels must be on the scan's voxel grid")
    lsp = np.linalg.norm(aff[:3, :3], axis=0)
    dev = float(np.max(np.abs(aff - like_aff)))
    raise FabricaError(
        f"{what}: its voxel-to-world matrix differs from the scan's by up to {dev:.4g} mm (tolerance "
        f"{tol:.2g} mm): label spacing {tuple(round(float(v), 4) for v in lsp)} mm, origin "
        f"{tuple(round(float(v), 3) for v in aff[:3, 3])} mm vs the scan's spacing "
        f"{tuple(round(float(v), 4) for v in sp)} mm, origin {tuple(round(float(v), 3) for v in like_aff[:3, 3])} "
        "mm (LPS); the labels must be on the scan's voxel grid")
