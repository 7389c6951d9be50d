"""OpenVDB storage of Fabrica volumes: write a density (FloatGrid) and optional label (Int32Grid) grid with the
voxel-to-world transform in millimetres, and read them back as VolumeData.

Grid conventions: Fabrica writes the grid in the array's own memory order, so no transposition is needed either
way (it was the largest cost of an import): the VDB index (a, b, c) is the voxel (k, j, i) of VolumeData, and the
grid transform is the VolumeData affine times the axis permutation P (i <-> k), so every voxel still lands at its
true position in millimetres (LPS) for any VDB reader (Blender, Cycles, Houdini). The ``fabrica_axes`` metadata
("kji") marks this; VDBs without it are read in the usual (i, j, k) order. The swap i <-> k is a reflection: with
the (usual) right-handed scan affine the grid transform would have a negative determinant, and Cycles renders such
a grid as nothing (measured, bpy 5.0.1: any mirrored transform, Fabrica's or not). So when det(affine P) < 0 the
slowest index axis is stored negated, a = 7 - k (``vdb_write.PERM_FLIP``, det +1; ``fabrica_flip`` = 1 in the metadata;
the 7 keeps the 8^3 leaf nodes on the same voxels as without the flip, so Blender's leaf-aligned bounds stay the
same): the slabs go in blocks of 8 (one leaf layer), each block reversed (a copy of 8 slabs, not of the volume; one
slab per call was 4x slower). Reading undoes both; what is read is unchanged. The background value is the volume's minimum, so air and padding are
inactive tiles (sparse, smaller files); the full dimensions are kept in the ``fabrica_dims`` metadata so that
reading back restores the whole box exactly. Foreign VDB files (no Fabrica metadata) are read over their active
bounding box.
"""
from __future__ import annotations

import json
import os
import tempfile

import numpy as np

from . import vdb_write
from .errors import FabricaError
from .volume import VolumeData, finalize



def openvdb():
    try:
        import openvdb as m
    except ImportError:
        import bpy
        bpy.utils.expose_bundled_modules()
        import openvdb as m
    return m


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


def cache_arrays(vol: VolumeData, labels: np.ndarray | None = None):
    """(float32 density, int32 labels or None): what a Fabrica cache of ``vol`` holds and reading it back gives.
    Raises FabricaError for what a cache cannot hold exactly."""
    arr = vol.array
    if arr.dtype.kind in "iu" and arr.size and max(abs(int(arr.min())), abs(int(arr.max()))) > 2 ** 24:
        raise FabricaError("integer voxel values beyond +-2^24 cannot be stored exactly as 32-bit floats")
    dens = arr.astype(np.float32, copy=False)
    lab = None
    if labels is not None:
        lab = np.asarray(labels)
        if lab.shape != arr.shape:
            raise FabricaError(f"the label volume's shape {lab.shape[::-1]} differs from the density's "
                               f"{arr.shape[::-1]}")
        lab = lab.astype(np.int32, copy=False)
    return dens, lab


def write_vdb(path, vol: VolumeData, labels: np.ndarray | None = None):
    """Write ``vol`` (and an optional integer label array of the same shape) to ``path`` atomically, in this
    process (the importer writes its caches in a child process: addon/cache_writer.py). Returns (the float32
    density as written, the int32 labels or None): what reading the file back gives."""
    vdb = openvdb()
    dens, lab = cache_arrays(vol, labels)
    grids = vdb_write.build_grids(vdb, dens, lab, vol.affine, dict(vol.meta), vol.shape_xyz,
                                  getattr(vol, "warnings", None) or ())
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
    return dens, lab


MAX_VOXELS = 1 << 30  # a dense float32 copy of 4 GiB: larger foreign grids get a message, not an out-of-memory


def _read_grid(vdb, grid, dtype):
    meta = grid.metadata
    if not grid.transform.isLinear:
        raise FabricaError(f"grid '{grid.name}' has a non-linear (frustum) transform: Fabrica renders volumes on a "
                           "linear voxel grid only (resample it to a linear transform in the tool that wrote it)")
    if meta.get("fabrica_axes") == vdb_write.AXES_KJI and "fabrica_dims" in meta:
        nx, ny, nz = json.loads(meta["fabrica_dims"])
        buf = np.full((nz, ny, nx), grid.background, dtype=dtype)
        if meta.get("fabrica_flip"):
            for k0, k1 in vdb_write.flip_blocks(nz):
                blk = np.full((k1 - k0, ny, nx), grid.background, dtype=dtype)
                grid.copyToArray(blk, ijk=(vdb_write.FLIP_OFFSET + 1 - k1, 0, 0))
                buf[k0:k1] = blk[::-1]
            return buf, _affine_of(grid) @ vdb_write.PERM_FLIP_INV
        grid.copyToArray(buf)
        return buf, _affine_of(grid) @ vdb_write.PERM
    if "fabrica_dims" in meta:
        nx, ny, nz = json.loads(meta["fabrica_dims"])
        off = (0, 0, 0)
    else:
        if grid.activeVoxelCount() == 0:
            raise FabricaError(f"grid '{grid.name}' has no active voxels")
        lo, hi = grid.evalActiveVoxelBoundingBox()
        off = tuple(int(v) for v in lo)
        nx, ny, nz = (int(hi[c]) - int(lo[c]) + 1 for c in range(3))
    if nx * ny * nz > MAX_VOXELS:
        raise FabricaError(f"grid '{grid.name}' spans {nx} x {ny} x {nz} voxels ({nx * ny * nz / 1e9:.1f} G): more "
                           f"than the {MAX_VOXELS / 1e9:.1f} G voxels Fabrica renders densely; crop or resample it")
    buf = np.full((nx, ny, nz), grid.background, dtype=dtype)
    grid.copyToArray(buf, ijk=off)
    return np.ascontiguousarray(buf.transpose(2, 1, 0)), _affine_of(grid, off)


def read_vdb(path, with_labels=True, grid=None):
    """Read a VDB written by Fabrica (or any VDB with a float grid). Returns (VolumeData, labels or None).
    ``grid``: the name of the float grid to read (default: 'density', else the first float grid)."""
    vdb = openvdb()
    if not os.path.isfile(path):
        raise FabricaError(f"cannot read '{path}': no such file")
    try:
        grids, _file_meta = vdb.readAll(str(path))
    except Exception as e:  # openvdb raises RuntimeError/IOError with its own text
        raise FabricaError(f"cannot read '{path}' as OpenVDB: {e}") from None
    floats = [g for g in grids if g.valueTypeName in ("float", "double")]
    if grid:
        dens = next((g for g in floats if g.name == grid), None)
        if dens is None:
            raise FabricaError(f"'{path}' has no float grid named '{grid}' (float grids: "
                               f"{', '.join(g.name for g in floats) or 'none'})")
    else:
        dens = next((g for g in floats if g.name == vdb_write.DENSITY), None)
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
        meta = {"format": "vdb", "source": str(path), "grid": dens.name, "foreign": True}  # not Fabrica's
    labels = None
    if with_labels:
        lg = next((g for g in grids if g.name == vdb_write.LABELS and g.valueTypeName.startswith("int")), None)
        if lg is not None:
            labels, _ = _read_grid(vdb, lg, np.int32)
    if "fabrica_meta" in dens.metadata:
        vol = VolumeData(arr, aff, meta, [])
    else:
        vol = finalize(arr, aff, meta, what=str(path))
    return vol, labels


def read_warnings(path):
    """The reader's warnings stored with a Fabrica VDB (grid metadata only: no voxels are read)."""
    vdb = openvdb()
    try:
        grids = vdb.readAllGridMetadata(str(path))
    except Exception:  # noqa: BLE001 - an unreadable file has no warnings to give
        return []
    for g in grids:
        if g.name == vdb_write.DENSITY and "fabrica_warnings" in g.metadata:
            try:
                return list(json.loads(g.metadata["fabrica_warnings"]))
            except ValueError:
                return []
    return []
