"""OpenVDB storage of Fabrica volumes: write a density (FloatGrid) and optional label (Int32Grid) grid with the
voxel-to-world transform in millimetres, and read them back as VolumeData.

Grid conventions: the VDB index (i, j, k) is the voxel (x, y, z) of VolumeData; the grid transform is the
VolumeData affine (LPS millimetres). The background value is the volume's minimum, so air and padding are
inactive tiles (sparse, smaller files); the full dimensions are kept in the ``fabrica_dims`` metadata so that
reading back restores the whole box exactly. Foreign VDB files (no Fabrica metadata) are read over their active
bounding box.
"""
from __future__ import annotations

import json
import os
import tempfile

import numpy as np

from .errors import FabricaError
from .volume import VolumeData, finalize

DENSITY = "density"
LABELS = "labels"
FORMAT_VERSION = 1


def openvdb():
    try:
        import openvdb as m
    except ImportError:
        import bpy
        bpy.utils.expose_bundled_modules()
        import openvdb as m
    return m


def _transform(vdb, affine):
    # OpenVDB uses row vectors: the translation sits in the last row, i.e. the transpose of ours.
    return vdb.createLinearTransform(np.asarray(affine, dtype=np.float64).T.tolist())


def _affine_of(grid, offset=(0, 0, 0)):
    t = grid.transform
    o = np.array(t.indexToWorld(tuple(float(v) for v in offset)))
    a = np.eye(4)
    for c in range(3):
        e = [float(v) for v in offset]
        e[c] += 1.0
        a[:3, c] = np.array(t.indexToWorld(tuple(e))) - o
    a[:3, 3] = o
    return a


def _grid_from(vdb, cls, arr_zyx, background, affine, name):
    g = cls(background=background)
    # copyFromArray needs a C-contiguous (nx, ny, nz) array: a transposed *view* is read wrongly.
    g.copyFromArray(np.ascontiguousarray(arr_zyx.transpose(2, 1, 0)))
    g.transform = _transform(vdb, affine)
    g.name = name
    return g


def write_vdb(path, vol: VolumeData, labels: np.ndarray | None = None):
    """Write ``vol`` (and an optional integer label array of the same shape) to ``path`` atomically."""
    vdb = openvdb()
    arr = vol.array
    dens = arr.astype(np.float32, copy=False)
    if arr.dtype.kind in "iu" and arr.size and max(abs(int(arr.min())), abs(int(arr.max()))) > 2 ** 24:
        raise FabricaError("integer voxel values beyond +-2^24 cannot be stored exactly as 32-bit floats")
    bg = float(dens.min()) if dens.size else 0.0
    g = _grid_from(vdb, vdb.FloatGrid, dens, bg, vol.affine, DENSITY)
    meta = dict(vol.meta)
    g["fabrica_meta"] = json.dumps(meta)
    g["fabrica_dims"] = json.dumps(list(vol.shape_xyz))
    g["fabrica_format"] = FORMAT_VERSION
    for k in ("modality", "units", "source"):
        if k in meta:
            g[k] = str(meta[k])
    grids = [g]
    if labels is not None:
        lab = np.asarray(labels)
        if lab.shape != arr.shape:
            raise FabricaError(f"the label volume's shape {lab.shape[::-1]} differs from the density's "
                               f"{arr.shape[::-1]}")
        lg = _grid_from(vdb, vdb.Int32Grid, lab.astype(np.int32, copy=False), 0, vol.affine, LABELS)
        lg["fabrica_dims"] = json.dumps(list(vol.shape_xyz))
        grids.append(lg)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".vdb.tmp", dir=d)
    os.close(fd)
    try:
        vdb.write(tmp, grids=grids)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _read_grid(vdb, grid, dtype):
    meta = grid.metadata
    if "fabrica_dims" in meta:
        nx, ny, nz = json.loads(meta["fabrica_dims"])
        off = (0, 0, 0)
    else:
        if grid.activeVoxelCount() == 0:
            raise FabricaError(f"grid '{grid.name}' has no active voxels")
        lo, hi = grid.evalActiveVoxelBoundingBox()
        off = tuple(int(v) for v in lo)
        nx, ny, nz = (int(hi[c]) - int(lo[c]) + 1 for c in range(3))
    buf = np.full((nx, ny, nz), grid.background, dtype=dtype)
    grid.copyToArray(buf, ijk=off)
    return np.ascontiguousarray(buf.transpose(2, 1, 0)), _affine_of(grid, off)


def read_vdb(path, with_labels=True):
    """Read a VDB written by Fabrica (or any VDB with a float grid). Returns (VolumeData, labels or None)."""
    vdb = openvdb()
    if not os.path.isfile(path):
        raise FabricaError(f"cannot read '{path}': no such file")
    try:
        grids, _file_meta = vdb.readAll(str(path))
    except Exception as e:  # openvdb raises RuntimeError/IOError with its own text
        raise FabricaError(f"cannot read '{path}' as OpenVDB: {e}") from None
    dens = next((g for g in grids if g.name == DENSITY and g.valueTypeName in ("float", "double")), None)
    if dens is None:
        dens = next((g for g in grids if g.valueTypeName in ("float", "double")), None)
    if dens is None:
        raise FabricaError(f"'{path}' has no float grid to use as density "
                           f"(grids: {', '.join(g.name + ':' + g.valueTypeName for g in grids) or 'none'})")
    arr, aff = _read_grid(vdb, dens, np.float32)
    meta = {}
    if "fabrica_meta" in dens.metadata:
        meta = json.loads(dens.metadata["fabrica_meta"])
    else:
        meta = {"format": "vdb", "source": str(path), "grid": dens.name}
    labels = None
    if with_labels:
        lg = next((g for g in grids if g.name == LABELS and g.valueTypeName.startswith("int")), None)
        if lg is not None:
            labels, _ = _read_grid(vdb, lg, np.int32)
    if "fabrica_meta" in dens.metadata:
        vol = VolumeData(arr, aff, meta, [])
    else:
        vol = finalize(arr, aff, meta, what=str(path))
    return vol, labels
