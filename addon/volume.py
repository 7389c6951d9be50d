"""The in-memory volume every reader returns and every consumer takes.

Conventions (used throughout Fabrica; see docs/architecture.md):
- ``array`` is C-ordered with shape ``(nz, ny, nx)``: index ``[k, j, i]``, x fastest in memory. This is the
  GPU texture order and the order of a DICOM stack (slice, row, column).
- ``affine`` (4x4, float64) maps the voxel index ``(i, j, k, 1)`` (x first) of a voxel *centre* to patient
  coordinates in millimetres, **LPS** (DICOM): +x = patient left, +y = posterior, +z = superior. NIfTI's RAS
  is converted by negating x and y. In Blender this makes the Front view (looking along +Y) face the patient.
- ``meta`` holds plain JSON-able values: modality ('CT', 'MR', 'PT', 'LABEL', 'OT'), units ('HU', ''),
  source path, format, original dtype, value range, spacing, description.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import FabricaError

MAX_VOXELS = 2048 ** 3  # a guard against absurd headers; far beyond what a 24 GiB machine renders


@dataclass
class VolumeData:
    array: np.ndarray
    affine: np.ndarray
    meta: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)

    @property
    def shape_xyz(self):
        nz, ny, nx = self.array.shape
        return (nx, ny, nz)

    @property
    def spacing(self):
        """Voxel size along i, j, k in millimetres (column norms of the affine)."""
        return tuple(float(v) for v in np.linalg.norm(self.affine[:3, :3], axis=0))


def check_affine(affine, what="the file") -> np.ndarray:
    """Validate a voxel-to-world matrix: finite, invertible, spacing neither absurdly small nor large."""
    a = np.asarray(affine, dtype=np.float64)
    if a.shape != (4, 4):
        raise FabricaError(f"{what}: the voxel-to-world matrix has shape {a.shape}, expected 4x4")
    if not np.all(np.isfinite(a)):
        raise FabricaError(f"{what}: the voxel-to-world matrix contains NaN or infinite values")
    sp = np.linalg.norm(a[:3, :3], axis=0)
    if np.any(sp < 1e-6) or np.any(sp > 1e6):
        raise FabricaError(
            f"{what}: voxel spacing {tuple(round(float(s), 9) for s in sp)} mm is outside 1e-6 .. 1e6 mm")
    if abs(np.linalg.det(a[:3, :3])) < 1e-12 * float(np.prod(sp)):
        raise FabricaError(f"{what}: the voxel axes are degenerate (the orientation matrix is singular)")
    out = a.copy()
    out[3] = (0, 0, 0, 1)
    return out


def finalize(array, affine, meta, what="the file") -> VolumeData:
    """Common checks and clean-up for every reader. Returns a VolumeData or raises FabricaError.

    - complex, bool, object, string and structured dtypes are refused;
    - a zero-length axis or a non-3D array (after squeezing trailing singleton axes) is refused;
    - NaN / +-Inf voxels are replaced (NaN -> the finite minimum, +-Inf -> the finite max/min) with a warning
      that says how many;
    - the affine is validated (check_affine).
    """
    a = np.asarray(array)
    if a.dtype.kind == "c":
        raise FabricaError(f"{what}: complex voxel values ({a.dtype}) are not supported; "
                           "export the magnitude or real part first")
    if a.dtype.kind == "b":
        raise FabricaError(f"{what}: boolean voxels are not supported as a density volume; "
                           "import them as a label volume or convert to uint8")
    if a.dtype.kind not in "iuf":
        raise FabricaError(f"{what}: voxel type {a.dtype} is not supported (need integer or float)")
    while a.ndim > 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 3:
        raise FabricaError(f"{what}: expected a 3D volume, got {a.ndim} dimensions with shape {a.shape}")
    if 0 in a.shape:
        raise FabricaError(f"{what}: the volume is empty (shape {a.shape} has a zero-length axis)")
    if a.size > MAX_VOXELS:
        raise FabricaError(f"{what}: {a.size} voxels is more than Fabrica handles ({MAX_VOXELS})")
    warnings = []
    if a.dtype.kind == "f":
        bad = ~np.isfinite(a)
        nbad = int(np.count_nonzero(bad))
        if nbad:
            finite = a[~bad]
            if finite.size == 0:
                raise FabricaError(f"{what}: every voxel is NaN or infinite")
            lo, hi = finite.min(), finite.max()
            a = np.array(a, copy=True)
            nnan = int(np.count_nonzero(np.isnan(a)))
            a[np.isnan(a)] = lo
            a[np.isposinf(a)] = hi
            a[np.isneginf(a)] = lo
            warnings.append(f"{nbad} of {a.size} voxels were NaN or infinite ({nnan} NaN) and were replaced "
                            f"by the finite range [{lo:g}, {hi:g}]")
    a = np.ascontiguousarray(a)
    aff = check_affine(affine, what)
    meta = dict(meta)
    meta.setdefault("modality", "OT")
    meta.setdefault("units", "")
    meta["dtype"] = str(np.asarray(array).dtype)
    meta["value_min"] = float(a.min())
    meta["value_max"] = float(a.max())
    meta["dims"] = [int(a.shape[2]), int(a.shape[1]), int(a.shape[0])]
    meta["spacing"] = [float(v) for v in np.linalg.norm(aff[:3, :3], axis=0)]
    return VolumeData(a, aff, meta, warnings)


RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
