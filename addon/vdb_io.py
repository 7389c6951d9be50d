"""OpenVDB storage of Fabrica volumes: write a density (FloatGrid) and optional label (Int32Grid) grid with the
voxel-to-world transform in millimetres, and read them back as VolumeData.

Grid conventions: Fabrica writes the grid in the array's own memory order, so no transposition is needed either
way (it was the largest cost of an import): the VDB index (a, b, c) is the voxel (k, j, i) of VolumeData, and the
grid transform is the VolumeData affine times the axis permutation P (i <-> k), so every voxel still lands at its
true position in millimetres (LPS) for any VDB reader (Blender, Cycles, Houdini). The ``fabrica_axes`` metadata
("kji") marks this; VDBs without it are read in the usual (i, j, k) order. The swap i <-> k is a reflection: with
the (usual) right-handed scan affine the grid transform would have a negative determinant, and Cycles renders such
a grid as nothing (measured, bpy 5.0.1: any mirrored transform, Fabrica's or not). So when det(affine P) < 0 the
slowest index axis is stored negated, a = 7 - k (``PERM_FLIP``, det +1; ``fabrica_flip`` = 1 in the metadata;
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

from .errors import FabricaError
from .volume import VolumeData, finalize

DENSITY = "density"
AXES_KJI = "kji"
PERM = np.array([[0, 0, 1, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)  # (a,b,c) <-> (i,j,k)
# (a, b, c) = (7 - k, j, i): the same swap with the slowest axis negated, a proper rotation (det +1; Cycles); the 7
# keeps the leaf nodes (a in [8m, 8m + 8)) on the voxels k in [-8m, -8m + 8), as without the flip
FLIP_OFFSET = 7
PERM_FLIP = np.array([[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, FLIP_OFFSET], [0, 0, 0, 1]], dtype=np.float64)
PERM_FLIP_INV = np.linalg.inv(PERM_FLIP)  # exact: a signed permutation and an integer shift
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


def flips(affine) -> bool:
    """Whether the grid stores the slowest axis negated (PERM_FLIP): when the plain swap's transform would be a
    reflection (Cycles renders a grid with a negative-determinant transform empty)."""
    return bool(np.linalg.det(np.asarray(affine, dtype=np.float64)[:3, :3] @ PERM[:3, :3]) < 0)


def _flip_blocks(nz, block=8):
    """Slab ranges [k0, k1) = one leaf layer each (a = 7 - k in [8 - k1, 7 - k0])."""
    return [(k0, min(nz, k0 + block)) for k0 in range(0, nz, block)]


def _grid_from(vdb, cls, arr_zyx, background, affine, name):
    g = cls(background=background)
    # copyFromArray needs a C-contiguous array (a transposed *view* is read wrongly): give it the array as it is
    # in memory, index (a, b, c) = (k, j, i), and fold the axis swap into the transform. Flipped: a = 7 - k, one
    # leaf layer of slabs at a time, reversed.
    arr = np.ascontiguousarray(arr_zyx)
    flip = flips(affine)
    if flip:
        for k0, k1 in _flip_blocks(arr.shape[0]):
            g.copyFromArray(np.ascontiguousarray(arr[k0:k1][::-1]), ijk=(FLIP_OFFSET + 1 - k1, 0, 0))
        g["fabrica_flip"] = 1
    else:
        g.copyFromArray(arr)
    g.transform = _transform(vdb, np.asarray(affine, dtype=np.float64) @ (PERM_FLIP if flip else PERM))
    g["fabrica_axes"] = AXES_KJI
    g.name = name
    return g


def write_vdb(path, vol: VolumeData, labels: np.ndarray | None = None):
    """Write ``vol`` (and an optional integer label array of the same shape) to ``path`` atomically. Returns
    (the float32 density as written, the int32 labels or None): what reading the file back gives."""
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
    if getattr(vol, "warnings", None):  # what the reader warned of: a re-used cache says it again
        g["fabrica_warnings"] = json.dumps([str(w) for w in vol.warnings])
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
    return dens, (None if labels is None else np.asarray(labels).astype(np.int32, copy=False))


MAX_VOXELS = 1 << 30  # a dense float32 copy of 4 GiB: larger foreign grids get a message, not an out-of-memory


def _read_grid(vdb, grid, dtype):
    meta = grid.metadata
    if not grid.transform.isLinear:
        raise FabricaError(f"grid '{grid.name}' has a non-linear (frustum) transform: Fabrica renders volumes on a "
                           "linear voxel grid only (resample it to a linear transform in the tool that wrote it)")
    if meta.get("fabrica_axes") == AXES_KJI and "fabrica_dims" in meta:
        nx, ny, nz = json.loads(meta["fabrica_dims"])
        buf = np.full((nz, ny, nx), grid.background, dtype=dtype)
        if meta.get("fabrica_flip"):
            for k0, k1 in _flip_blocks(nz):
                blk = np.full((k1 - k0, ny, nx), grid.background, dtype=dtype)
                grid.copyToArray(blk, ijk=(FLIP_OFFSET + 1 - k1, 0, 0))
                buf[k0:k1] = blk[::-1]
            return buf, _affine_of(grid) @ PERM_FLIP_INV
        grid.copyToArray(buf)
        return buf, _affine_of(grid) @ PERM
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
        dens = next((g for g in floats if g.name == DENSITY), None)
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
        lg = next((g for g in grids if g.name == LABELS and g.valueTypeName.startswith("int")), None)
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
        if g.name == DENSITY and "fabrica_warnings" in g.metadata:
            try:
                return list(json.loads(g.metadata["fabrica_warnings"]))
            except ValueError:
                return []
    return []
