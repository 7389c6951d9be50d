"""Headerless raw voxel files (.raw, .img, .bin): the caller describes the layout with RawOptions."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..errors import FabricaError
from ._common import check_path, finalized, io_failure, spacing3

DTYPES = ("uint8", "int8", "uint16", "int16", "uint32", "int32", "float32", "float64")


@dataclass
class RawOptions:
    """Layout of a raw file: ``dims`` (nx, ny, nz), x fastest; ``dtype`` one of DTYPES; ``endian`` 'little'
    or 'big'; ``spacing`` (sx, sy, sz) mm; ``header_bytes`` skipped at the start."""
    dims: tuple = (0, 0, 0)
    dtype: str = "uint16"
    endian: str = "little"
    spacing: tuple = (1.0, 1.0, 1.0)
    header_bytes: int = 0


def _validate(o):
    try:
        dims = tuple(int(v) for v in o.dims)
    except (TypeError, ValueError):
        raise FabricaError(f"raw dimensions must be three integers (nx, ny, nz), got {o.dims!r}") from None
    if len(dims) != 3 or any(v != w for v, w in zip(dims, o.dims)):
        raise FabricaError(f"raw dimensions must be three integers (nx, ny, nz), got {o.dims!r}")
    if any(v <= 0 for v in dims):
        raise FabricaError(f"raw dimensions {dims} have a zero-length or negative axis")
    dt = str(o.dtype).strip().lower()
    if dt not in DTYPES:
        raise FabricaError(f"raw voxel type '{o.dtype}' is not supported; choose one of {', '.join(DTYPES)}")
    endian = str(o.endian).strip().lower()
    if endian not in ("little", "big"):
        raise FabricaError(f"raw byte order must be 'little' or 'big', got {o.endian!r}")
    try:
        hb = int(o.header_bytes)
    except (TypeError, ValueError):
        raise FabricaError(f"raw header size must be an integer, got {o.header_bytes!r}") from None
    if hb < 0:
        raise FabricaError(f"raw header size must be >= 0, got {hb}")
    sp = spacing3(o.spacing, "raw spacing")
    return dims, np.dtype(dt).newbyteorder("<" if endian == "little" else ">"), hb, sp


def load(path, opts, spacing=None):
    p = check_path(path, "file")
    if opts is None:
        raise FabricaError(f"'{p}' is a raw file: give its dimensions, voxel type, byte order and spacing")
    try:
        dims, dt, hb, sp = _validate(opts)
    except FabricaError as e:
        raise FabricaError(f"'{p}': {e}") from None
    if spacing is not None:
        sp = spacing3(spacing)
    nx, ny, nz = dims
    n = nx * ny * nz
    expected = hb + n * dt.itemsize
    actual = os.path.getsize(p)
    if actual != expected:
        hint = ""
        if actual > expected:
            hint = (f"; {actual - expected} bytes too many (a header of {hb + actual - expected} bytes, or "
                    "larger dimensions / a wider voxel type?)")
        else:
            hint = f"; {expected - actual} bytes missing (the file is truncated or the dimensions are too large)"
        raise FabricaError(f"'{p}': {nx}x{ny}x{nz} voxels of {dt.name} ({dt.itemsize} bytes each) plus a "
                           f"{hb}-byte header need {expected} bytes, but the file has {actual} bytes{hint}")
    try:
        a = np.fromfile(p, dtype=dt, count=n, offset=hb)
    except Exception as e:
        raise io_failure(p, e, "raw data") from None
    if a.size != n:
        raise FabricaError(f"'{p}': read {a.size} voxels, expected {n}")
    arr = a.astype(dt.newbyteorder("="), copy=False).reshape(nz, ny, nx)
    aff = np.diag(list(sp) + [1.0])
    meta = {"format": "raw", "source": p, "modality": "OT", "units": "", "description": "",
            "raw": {"dims": list(dims), "dtype": dt.name, "endian": opts.endian, "header_bytes": hb}}
    return arr, aff, meta


def read(path, opts, spacing=None):
    return finalized(load(path, opts, spacing))
