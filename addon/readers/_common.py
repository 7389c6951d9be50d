"""Helpers shared by the readers: path checks, lazy imports of the reader libraries, frame selection."""
from __future__ import annotations

import importlib
import math
import os

import numpy as np

from ..errors import FabricaError
from ..volume import finalize


def lib(module, package=None):
    """Import a third-party reader library, or raise a FabricaError naming the missing wheel."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise FabricaError(
            f"the Python library '{package or module}' needed for this format is not available ({e}); "
            "reinstall the Fabrica extension so that its bundled wheels are installed") from None


def check_path(path, kind="file"):
    """Return the absolute path as a str, or raise FabricaError if it is missing / unreadable.

    kind: 'file', 'dir' or 'any'.
    """
    if path is None or (isinstance(path, str) and not path.strip()):
        raise FabricaError("no file was given")
    try:
        p = os.path.abspath(os.fspath(path))
    except TypeError:
        raise FabricaError(f"'{path}' is not a file path") from None
    if not os.path.exists(p):
        raise FabricaError(f"cannot read '{p}': no such file or folder")
    if kind == "file" and not os.path.isfile(p):
        raise FabricaError(f"cannot read '{p}': it is a folder, expected a file")
    if kind == "dir" and not os.path.isdir(p):
        raise FabricaError(f"cannot read '{p}': it is a file, expected a folder")
    if not os.access(p, os.R_OK) or (os.path.isdir(p) and not os.access(p, os.X_OK)):
        raise FabricaError(f"cannot read '{p}': permission denied")
    return p


def io_failure(path, e, what="file"):
    """A FabricaError for an exception raised while reading ``path``."""
    if isinstance(e, FabricaError):
        return e
    if isinstance(e, PermissionError):
        return FabricaError(f"cannot read '{path}': permission denied")
    text = str(e).lower()
    if isinstance(e, EOFError) or "end-of-stream" in text or "truncated" in text or "damaged" in text \
            or ("expected" in text and "bytes" in text) or "zlib" in type(e).__module__ + text \
            or "crc" in text:
        return FabricaError(f"'{path}' is truncated or damaged: the {what} ends before all voxel data "
                            f"was read ({type(e).__name__}: {e})")
    msg = str(e) or type(e).__name__
    if type(e).__name__ == "ImageFileError":
        return FabricaError(f"'{path}' is not a readable {what} (damaged or unrecognised header): {msg}")
    return FabricaError(f"cannot read '{path}' as {what}: {msg}")


def spacing3(spacing, what="spacing"):
    """Validate a (sx, sy, sz) spacing in mm; None -> (1, 1, 1)."""
    if spacing is None:
        return (1.0, 1.0, 1.0)
    try:
        sp = tuple(float(v) for v in spacing)
    except (TypeError, ValueError):
        raise FabricaError(f"{what} must be three numbers (sx, sy, sz) in mm, got {spacing!r}") from None
    if len(sp) != 3 or not all(math.isfinite(v) and v > 0 for v in sp):
        raise FabricaError(f"{what} must be three positive numbers (sx, sy, sz) in mm, got {spacing!r}")
    return sp


def finalized(loaded, what="{source}", no_spacing=None):
    """A reader's ``load`` result (array, affine, meta) as a VolumeData (``volume.finalize``). ``what`` names the
    data in its messages (``{source}``: meta's source path). ``no_spacing``: the format's name when the caller gave
    no spacing and 1 mm was assumed (the volume carries a warning saying so)."""
    arr, aff, meta = loaded
    vol = finalize(arr, aff, meta, what=what.format(source=meta["source"]))
    if no_spacing:
        vol.warnings.append(f"{no_spacing} files carry no voxel spacing: 1 x 1 x 1 mm was assumed")
    return vol


def pick_frame(extra_shape, frame, what, axis_names=None):
    """Choose the index along the non-spatial axes ``extra_shape`` (sizes of the axes after the 3 spatial ones).

    Returns (index tuple for the extra axes, frame used or None, number of frames). At most one extra axis may
    have a size > 1: it is the frame axis. ``frame=None`` on a multi-frame file is an error telling how many
    frames there are.
    """
    big = [n for n, s in enumerate(extra_shape) if s > 1]
    if len(big) > 1:
        shape = tuple(int(s) for s in extra_shape)
        raise FabricaError(f"{what}: more than one non-spatial axis (sizes {shape}); only one frame axis "
                           "(time, echo, vector component, ...) is supported")
    if not big:
        if frame not in (None, 0):
            raise FabricaError(f"{what}: the volume has a single frame; frame {frame} does not exist")
        return tuple(0 for _ in extra_shape), None, 1
    ax = big[0]
    n = int(extra_shape[ax])
    name = f" ({axis_names[ax]})" if axis_names and axis_names[ax] else ""
    if frame is None:
        raise FabricaError(f"{what} holds {n} frames{name}; choose one (frame 0 .. {n - 1}) to import")
    try:
        f = int(frame)
    except (TypeError, ValueError):
        raise FabricaError(f"{what}: frame must be an integer, got {frame!r}") from None
    if f != frame or not 0 <= f < n:
        raise FabricaError(f"{what}: frame {frame} is out of range; the file holds {n} frames (0 .. {n - 1})")
    idx = tuple(f if a == ax else 0 for a in range(len(extra_shape)))
    return idx, f, n


def modality_from_text(text):
    """Guess a modality from a free-text description; 'OT' if nothing matches."""
    import re
    t = (text or "").upper()
    if re.search(r"\bCT\b|\bCTA\b|COMPUTED TOMOGRAPHY", t):
        return "CT"
    if re.search(r"\bMRI?\b|\bT1W?\b|\bT2W?\b|\bFLAIR\b|MAGNETIC RESONANCE", t):
        return "MR"
    if re.search(r"\bPET\b|\bPT\b", t):
        return "PT"
    return "OT"


def units_for(modality):
    return "HU" if modality == "CT" else ""


def as_native(a):
    """Return ``a`` with native byte order (numpy and the GPU upload want native data)."""
    a = np.asarray(a)
    if a.dtype.byteorder not in ("=", "|") and a.dtype.kind in "iuf":
        a = a.astype(a.dtype.newbyteorder("="))
    return a


def int_type(lo, hi):
    """The smallest of uint8 / int16 / uint16 / int32 holding [lo, hi], or None."""
    for t in (np.uint8, np.int16, np.uint16, np.int32):
        info = np.iinfo(t)
        if info.min <= lo and hi <= info.max:
            return t
    return None


MAX_LABEL_ID = 65535  # = render.labels.MAX_ID (16-bit label texture)


def int_labels(arr, what, kind="label map"):
    """A label volume (nz, ny, nx) as contiguous int32, checked: 3D and not empty, integer values (booleans are
    0 / 1; a float array is taken when every value is an integer) in 0 .. MAX_LABEL_ID. ``what`` names the file
    in the messages, ``kind`` what it is ("label map", "label volume")."""
    arr = np.asarray(arr)
    if arr.ndim != 3 or 0 in arr.shape:
        raise FabricaError(f"{what}: expected a non-empty 3D volume, got shape {arr.shape[::-1]}")
    if arr.dtype.kind == "b":
        arr = arr.astype(np.uint8)
    if arr.dtype.kind not in "iuf":
        raise FabricaError(f"{what}: voxel type {arr.dtype} cannot hold labels (need integers)")
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            n = int(np.count_nonzero(~np.isfinite(arr)))
            raise FabricaError(f"{what}: {n} voxels are NaN or infinite; labels must be integers")
        frac = arr != np.round(arr)
        if np.any(frac):
            n = int(np.count_nonzero(frac))
            raise FabricaError(f"{what}: {n} voxels have non-integer values (e.g. {float(arr[frac][0]):g}); "
                               f"a {kind} must hold integer label numbers")
    lo, hi = float(arr.min()), float(arr.max())
    if lo < 0:
        n = int(np.count_nonzero(arr < 0))
        raise FabricaError(f"{what}: {n} voxels have negative labels (down to {lo:g}); labels are 0 (none) "
                           f"or 1 .. {MAX_LABEL_ID}")
    if hi > MAX_LABEL_ID:
        raise FabricaError(f"{what}: label values up to {hi:g}; Fabrica takes label ids 0 .. {MAX_LABEL_ID} (the "
                           "GPU label texture holds 16-bit ids): renumber the labels")
    return np.ascontiguousarray(arr.astype(np.int32))


def apply_scaling(raw, slope, inter):
    """raw * slope + inter: integer data with integer slope / intercept stay integers (the smallest type that
    holds the result), anything else becomes float32."""
    raw = as_native(raw)
    if (slope == 1.0 and inter == 0.0) or raw.dtype.kind not in "iuf":
        return raw
    if not (np.isfinite(slope) and np.isfinite(inter)):
        raise FabricaError(f"the rescale slope / intercept ({slope}, {inter}) are not finite numbers")
    if raw.dtype.kind in "iu" and float(slope).is_integer() and float(inter).is_integer() and raw.size:
        s, i = int(slope), int(inter)
        rmin, rmax = int(raw.min()), int(raw.max())
        lo, hi = sorted((rmin * s + i, rmax * s + i))
        t = int_type(lo, hi)
        if t is not None:
            # the product and the sum in the narrowest exact type (int32 when raw * slope fits it: a CT's
            # uint16 + intercept -1024 needs 4 bytes a voxel of temporary, not 16), in place
            m = max(abs(rmin * s), abs(rmax * s), abs(lo), abs(hi))
            w = np.int32 if m < 2 ** 31 else np.int64
            out = raw.astype(w)
            if s != 1:
                out *= s
            if i:
                out += i
            return out.astype(t, copy=False)
    work = np.float32 if raw.dtype.itemsize <= 2 else np.float64
    return (raw.astype(work) * work(slope) + work(inter)).astype(np.float32)
