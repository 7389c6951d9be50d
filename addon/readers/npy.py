"""NumPy .npy arrays (no pickles). The array is (nz, ny, nx); spacing from the caller (default 1 mm)."""
from __future__ import annotations

import numpy as np

from ..errors import FabricaError
from ._common import as_native, check_path, finalized, io_failure, spacing3


def load(path, spacing=None):
    p = check_path(path, "file")
    sp = spacing3(spacing)
    try:
        a = np.load(p, allow_pickle=False)
    except ValueError as e:
        if "pickle" in str(e).lower():
            raise FabricaError(f"'{p}' holds Python objects (a pickled array), which Fabrica does not load; "
                               "save a plain numeric array") from None
        raise io_failure(p, e, "a NumPy .npy file") from None
    except Exception as e:
        raise io_failure(p, e, "a NumPy .npy file") from None
    if not isinstance(a, np.ndarray):
        raise FabricaError(f"'{p}' is a .npz archive or not a single array; save one array with np.save")
    if a.ndim == 2:
        a = a[None]
    arr = np.ascontiguousarray(as_native(a)) if a.dtype.kind in "iuf" else a
    aff = np.diag(list(sp) + [1.0])
    meta = {"format": "npy", "source": p, "modality": "OT", "units": "", "description": ""}
    return arr, aff, meta


def read(path, spacing=None):
    return finalized(load(path, spacing), no_spacing=".npy" if spacing is None else None)
