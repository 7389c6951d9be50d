"""NIfTI-1/2 (.nii, .nii.gz, .hdr/.img pairs) through nibabel.

Geometry: the sform when sform_code > 0, else the qform when qform_code > 0, else the voxel sizes (NIfTI
"method 1", origin at voxel 0). The xyz unit (meter / mm / micron) is converted to millimetres, and RAS is
converted to LPS by negating x and y. scl_slope / scl_inter are applied by nibabel. Axes beyond the third
(time, vector components) are frames: ``frame`` picks one.
"""
from __future__ import annotations

import numpy as np

from ..errors import FabricaError
from ..volume import RAS_TO_LPS
from ._common import (apply_scaling, as_native, check_path, finalized, io_failure, lib, modality_from_text,
                      pick_frame, units_for)

UNIT_TO_MM = {"meter": 1000.0, "mm": 1.0, "micron": 1e-3, "unknown": 1.0}
INTENT_LABEL = 1002


def _affine(hdr, what):
    sform, scode = hdr.get_sform(coded=True)
    qform, qcode = hdr.get_qform(coded=True)
    if scode and scode > 0 and sform is not None:
        aff, src = np.asarray(sform, dtype=np.float64), "sform"
    elif qcode and qcode > 0 and qform is not None:
        aff, src = np.asarray(qform, dtype=np.float64), "qform"
    else:
        zooms = [float(z) for z in hdr.get_zooms()[:3]] + [1.0] * 3
        zooms = [abs(z) if z and np.isfinite(z) else 1.0 for z in zooms[:3]]
        aff, src = np.diag(zooms + [1.0]), "pixdim"
    try:
        unit = hdr.get_xyzt_units()[0]
    except Exception:
        unit = "unknown"
    scale = UNIT_TO_MM.get(unit, 1.0)
    aff = aff.copy()
    aff[:3, :] *= scale
    return RAS_TO_LPS @ aff, src, unit


def load(path, frame=None):
    """Return (array (nz, ny, nx), affine LPS mm, meta) without the common checks."""
    nib = lib("nibabel")
    p = check_path(path, "file")
    try:
        img = nib.load(p, mmap=False)
    except FabricaError:
        raise
    except Exception as e:
        raise io_failure(p, e, "NIfTI") from None
    hdr = img.header
    shape = tuple(int(s) for s in img.shape)
    if any(s == 0 for s in shape):
        raise FabricaError(f"{p}: the volume is empty (dimensions {shape} have a zero-length axis)")
    if len(shape) < 3:
        shape3, extra = shape + (1,) * (3 - len(shape)), ()
    else:
        shape3, extra = shape[:3], shape[3:]
    idx, used, nframes = pick_frame(extra, frame, p)
    slicer = (slice(None),) * 3 + idx if extra else (slice(None),) * len(shape)
    try:
        proxy = img.dataobj
        if hasattr(proxy, "_get_unscaled") and hasattr(proxy, "slope"):
            raw = np.asarray(proxy._get_unscaled(slicer=slicer))
            data = apply_scaling(raw, float(proxy.slope), float(proxy.inter))
        else:
            data = np.asarray(proxy[slicer])
    except FabricaError:
        raise
    except Exception as e:  # EOFError, zlib.error, OSError, ValueError from a short buffer, ...
        raise io_failure(p, e, "NIfTI file") from None
    data = data.reshape(shape3)
    arr = np.ascontiguousarray(as_native(data).transpose(2, 1, 0))
    aff, src, unit = _affine(hdr, p)
    try:
        descrip = hdr["descrip"].item()
        descrip = descrip.decode("latin-1") if isinstance(descrip, bytes) else str(descrip)
        descrip = descrip.strip("\x00 ").strip()
    except Exception:
        descrip = ""
    try:
        intent = int(hdr["intent_code"])
    except Exception:
        intent = 0
    modality = "LABEL" if intent == INTENT_LABEL else modality_from_text(descrip)
    meta = {"format": "nifti", "source": p, "modality": modality, "units": units_for(modality),
            "description": descrip, "geometry": src, "xyz_units": unit}
    if nframes > 1:
        meta["frame"], meta["n_frames"] = used, nframes
    return arr, aff, meta


def read(path, frame=None):
    return finalized(load(path, frame))
