"""NRRD (.nrrd, and .nhdr with detached data) through pynrrd.

Geometry: 'space directions' (one vector per spatial axis, 'none' for the others) and 'space origin' in the
coordinate system named by 'space' (RAS / LAS / LPS, long or short names), converted to LPS. Without 'space'
the directions are taken as LPS; without directions, 'spacings' (default 1 mm) on the identity. Non-spatial
axes ('kinds' list / vector / time ..., or a 'none' direction) are frames: ``frame`` picks one.
"""
from __future__ import annotations

import numpy as np

from ..errors import FabricaError
from ._common import as_native, check_path, finalized, io_failure, lib, modality_from_text, pick_frame, units_for

# sign flips that take each space to LPS
SPACE_TO_LPS = {
    "left-posterior-superior": (1, 1, 1), "lps": (1, 1, 1),
    "right-anterior-superior": (-1, -1, 1), "ras": (-1, -1, 1),
    "left-anterior-superior": (1, -1, 1), "las": (1, -1, 1),
    "right-posterior-superior": (-1, 1, 1), "rps": (-1, 1, 1),
    "scanner-xyz": (1, 1, 1), "3d-right-handed": (1, 1, 1), "3d-left-handed": (1, 1, 1),
}
SPATIAL_KINDS = {"domain", "space"}


def _kinds(header, ndim):
    k = header.get("kinds")
    if k is None:
        return [None] * ndim
    k = [str(v).lower() if v is not None else None for v in k]
    return (k + [None] * ndim)[:ndim]


def load(path, frame=None):
    """Return (array (nz, ny, nx), affine LPS mm, meta) without the common checks."""
    nrrd = lib("nrrd", "pynrrd")
    p = check_path(path, "file")
    try:
        data, header = nrrd.read(p, index_order="F")
    except FabricaError:
        raise
    except Exception as e:
        raise io_failure(p, e, "NRRD") from None
    data = np.asarray(data)
    ndim = data.ndim
    if 0 in data.shape:
        raise FabricaError(f"{p}: the volume is empty (sizes {tuple(data.shape)} have a zero-length axis)")
    kinds = _kinds(header, ndim)
    dirs = header.get("space directions")
    if dirs is not None:
        dirs = np.asarray(dirs, dtype=np.float64)
        if dirs.ndim != 2 or dirs.shape[0] != ndim:
            raise FabricaError(f"{p}: 'space directions' has {dirs.shape[0] if dirs.ndim else 0} entries "
                               f"for {ndim} axes")
        spatial = [a for a in range(ndim) if np.all(np.isfinite(dirs[a]))]
    else:
        spatial = [a for a in range(ndim) if kinds[a] is None or kinds[a] in SPATIAL_KINDS]
        if len(spatial) > 3:  # no information to tell them apart: the first three are space
            spatial = spatial[:3]
    if len(spatial) not in (2, 3):
        raise FabricaError(f"{p}: expected 3 spatial axes, found {len(spatial)} (sizes {tuple(data.shape)}, "
                           f"kinds {kinds})")
    others = [a for a in range(ndim) if a not in spatial]
    idx, used, nframes = pick_frame([data.shape[a] for a in others], frame, p,
                                    axis_names=[kinds[a] for a in others])
    # move spatial axes first (i, j, k), then drop the non-spatial ones at the chosen index
    data = np.moveaxis(data, spatial + others, list(range(ndim)))
    data = data[(slice(None),) * len(spatial) + idx]
    if data.ndim == 2:
        data = data[:, :, None]
    arr = np.ascontiguousarray(as_native(data).transpose(2, 1, 0))

    space = header.get("space")
    sdim = header.get("space dimension")
    flips = (1, 1, 1)
    if space is not None:
        key = str(space).strip().lower()
        if key not in SPACE_TO_LPS:
            raise FabricaError(f"{p}: NRRD space '{space}' is not supported (need RAS, LAS, LPS or "
                               "scanner-xyz)")
        flips = SPACE_TO_LPS[key]
    aff = np.eye(4)
    if dirs is not None:
        if dirs.shape[1] not in (2, 3) or (sdim is not None and int(sdim) not in (2, 3)):
            raise FabricaError(f"{p}: a {dirs.shape[1]}-dimensional space is not supported")
        d = np.zeros((3, 3))
        for c, a in enumerate(spatial):
            d[:dirs.shape[1], c] = dirs[a]
        if len(spatial) == 2:
            n = np.cross(d[:, 0], d[:, 1])
            nn = np.linalg.norm(n)
            d[:, 2] = n / nn if nn > 0 else (0, 0, 1)
        aff[:3, :3] = d
        org = header.get("space origin")
        if org is not None:
            org = np.asarray(org, dtype=np.float64).ravel()
            if not np.all(np.isfinite(org)):
                org = np.zeros(3)
            aff[:len(org[:3]), 3] = org[:3]
    else:
        sp = header.get("spacings")
        sp = [1.0] * ndim if sp is None else [float(v) for v in sp]
        sp = [sp[a] if a < len(sp) and np.isfinite(sp[a]) and sp[a] != 0 else 1.0 for a in spatial]
        sp = (sp + [1.0])[:3]
        aff[:3, :3] = np.diag(sp)
        mins = header.get("axis mins")
        if mins is not None:
            mins = [float(v) for v in mins]
            aff[:len(spatial), 3] = [mins[a] if a < len(mins) and np.isfinite(mins[a]) else 0.0
                                     for a in spatial]
    aff = np.diag(list(flips) + [1]) @ aff
    descr = str(header.get("content", "") or "")
    modality = modality_from_text(descr)
    meta = {"format": "nrrd", "source": p, "modality": modality, "units": units_for(modality),
            "description": descr, "space": str(space) if space is not None else ""}
    if nframes > 1:
        meta["frame"], meta["n_frames"] = used, nframes
    return arr, aff, meta


def read(path, frame=None):
    return finalized(load(path, frame))
