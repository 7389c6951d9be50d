"""Reading a Fabrica Volume object back for the renderer: voxels, voxel-to-world matrix, metadata.

``volume_arrays(obj)`` reads the object's VDB with Blender's bundled openvdb and caches the result per
(absolute path, modification time, size), so re-rendering, camera moves and TF edits never re-read the file.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .errors import FabricaError
from . import vdb_io

_CACHE: "OrderedDict[tuple, VolumeArrays]" = OrderedDict()
_CACHE_MAX = 16  # files; a scene's volumes must all fit, or every frame re-reads them


@dataclass(frozen=True)
class VolumeArrays:
    key: tuple              # (path, mtime_ns, size): identity of the data, the root key of every derived cache
    array: np.ndarray       # float32 (nz, ny, nx), original units
    grid_affine: np.ndarray  # voxel index -> millimetres (LPS), from the VDB grid transform
    meta: dict
    labels: np.ndarray | None


def vdb_path(vol_data) -> str:
    import bpy
    return os.path.abspath(bpy.path.abspath(vol_data.filepath, library=vol_data.library))


def read_cached(path) -> VolumeArrays:
    try:
        st = os.stat(path)
    except OSError as e:
        raise FabricaError(f"the volume file '{path}' cannot be read: {e.strerror}") from None
    key = (path, st.st_mtime_ns, st.st_size)
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    vol, labels = vdb_io.read_vdb(path)
    arr = np.ascontiguousarray(vol.array, dtype=np.float32)
    arr.setflags(write=False)
    if labels is not None:
        labels.setflags(write=False)
    va = VolumeArrays(key, arr, vol.affine, dict(vol.meta), labels)
    for k in [k for k in _CACHE if k[0] == path]:
        del _CACHE[k]
    _CACHE[key] = va
    while len(_CACHE) > _CACHE_MAX:
        _CACHE.popitem(last=False)
    return va


def seed(path, array, grid_affine, meta, labels=None):
    """Put what a just-written VDB holds into the cache (the importer has it in memory), so the first render
    does not read the file back. The entry is keyed like read_cached's (path, mtime, size)."""
    import json
    path = os.path.abspath(path)
    st = os.stat(path)
    key = (path, st.st_mtime_ns, st.st_size)
    arr = np.ascontiguousarray(array, dtype=np.float32)
    arr.setflags(write=False)
    if labels is not None:
        labels = np.ascontiguousarray(labels, dtype=np.int32)
        labels.setflags(write=False)
    va = VolumeArrays(key, arr, np.asarray(grid_affine, np.float64), json.loads(json.dumps(dict(meta))), labels)
    for k in [k for k in _CACHE if k[0] == path]:
        del _CACHE[k]
    _CACHE[key] = va
    while len(_CACHE) > _CACHE_MAX:
        _CACHE.popitem(last=False)
    return va


def volume_arrays(obj, depsgraph=None):
    """For a Volume object: (array float32 (nz,ny,nx), voxel-to-world 4x4 in Blender units, meta, labels).

    The matrix is the object's world matrix times the VDB grid transform (millimetres), i.e. what the voxel
    centre (i, j, k) maps to in the scene.
    """
    if obj.type != "VOLUME":
        raise FabricaError(f"'{obj.name}' is not a Volume object")
    va = read_cached(vdb_path(obj.data))
    m = np.array(obj.matrix_world, dtype=np.float64) @ va.grid_affine
    return va.array, m, va.meta, va.labels


def forget(path):
    """Drop the cached arrays of a file (it was removed)."""
    path = os.path.abspath(path)
    for k in [k for k in _CACHE if k[0] == path]:
        del _CACHE[k]


def clear_cache():
    _CACHE.clear()
