"""TIFF stacks through tifffile: one multi-page file, or a folder of single-page files sorted by name
(numbers in names compare numerically). TIFF carries no patient geometry: the spacing comes from the caller
(default 1 mm, with a warning) and the orientation is the identity."""
from __future__ import annotations

import os
import re

import numpy as np

from ..errors import FabricaError
from ._common import as_native, check_path, finalized, io_failure, lib, spacing3

TIFF_EXT = (".tif", ".tiff")


def natural_key(name):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def tiff_files(folder):
    return sorted((n for n in os.listdir(folder) if n.lower().endswith(TIFF_EXT) and not n.startswith(".")),
                  key=natural_key)


def _read_file(tifffile, f):
    try:
        with tifffile.TiffFile(f) as t:
            if not t.series:
                raise FabricaError(f"'{f}' holds no images")
            s = t.series[0]
            axes = s.axes
            a = s.asarray()
    except FabricaError:
        raise
    except Exception as e:
        raise io_failure(f, e, "TIFF") from None
    a = np.asarray(a)
    if "S" in axes and a.shape[axes.index("S")] > 1:
        raise FabricaError(f"'{f}' is a colour image (axes {axes}, shape {a.shape}); Fabrica needs grey values")
    keep = [n for n, s in enumerate(a.shape) if s > 1 or axes[n] in "YX"]
    a = a.reshape([a.shape[n] for n in keep])
    axes = "".join(axes[n] for n in keep)
    if a.ndim == 2:
        a = a[None]
    if a.ndim != 3:
        raise FabricaError(f"'{f}' has {a.ndim} image dimensions (axes {axes}, shape {a.shape}); "
                           "expected a stack of 2D pages")
    return a


def load(path, spacing=None):
    tifffile = lib("tifffile")
    p = check_path(path, "any")
    sp = spacing3(spacing)
    if os.path.isdir(p):
        names = tiff_files(p)
        if not names:
            raise FabricaError(f"'{p}' holds no .tif / .tiff files")
        planes = []
        for n in names:
            f = os.path.join(p, n)
            a = _read_file(tifffile, f)
            if a.shape[0] != 1:
                raise FabricaError(f"'{f}' has {a.shape[0]} pages; a folder of TIFFs must hold one slice per "
                                   "file (or import the multi-page file on its own)")
            if planes and (a.shape != planes[0].shape or a.dtype != planes[0].dtype):
                raise FabricaError(f"'{f}' is {a.shape[2]}x{a.shape[1]} {a.dtype}, but the first slice "
                                   f"{names[0]} is {planes[0].shape[2]}x{planes[0].shape[1]} {planes[0].dtype}")
            planes.append(a)
        arr = np.concatenate(planes, axis=0)
        nfiles = len(names)
    else:
        arr = _read_file(tifffile, p)
        nfiles = 1
    arr = np.ascontiguousarray(as_native(arr))
    aff = np.diag(list(sp) + [1.0])
    meta = {"format": "tiff", "source": p, "modality": "OT", "units": "", "description": "",
            "n_files": nfiles}
    return arr, aff, meta


def read(path, spacing=None):
    return finalized(load(path, spacing), no_spacing="TIFF" if spacing is None else None)
