"""Reading a Fabrica Volume object back for the renderer: voxels, voxel-to-world matrix, metadata.

``volume_arrays(obj)`` reads the object's VDB with Blender's bundled openvdb and caches the result per
(absolute path, modification time, size), so re-rendering, camera moves and TF edits never re-read the file.

Which file: ``data_file(vol)`` resolves what Blender itself would load -- the packed data (extracted once into
Blender's session temp folder), the current frame's file of an image-sequence volume, or the path. Which volumes:
``is_fabrica(vol)`` (the importer's ``fabrica_*`` properties) and ``renders(vol)`` -- a foreign volume (a smoke
cache, another tool's VDB) only when the user turned it on (``use_foreign``). ``prune()`` forgets the arrays of
files that no live datablock reads any more (a deleted volume, an undone import).

A cache still being written (addon/cache_writer.py): the datablock's file path is empty and its
``fabrica_cache_pending`` property names the cache it waits for; ``vdb_path`` / ``data_file`` give that name and
``read_cached`` serves the arrays the import seeded (``seed_pending``) without touching the disk, so no redraw
ever reads a half file. ``landed`` hands them to the cache under the written file's key once it is complete.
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
    value_range: tuple | None = None  # (min, max) of ``array`` when the import knows it (saves a pass per frame 1)


_PENDING: "dict[str, VolumeArrays]" = {}  # cache path -> what the import seeded while its write runs
PENDING_PROP = "fabrica_cache_pending"  # on a Volume datablock: the cache it waits for (its filepath is empty)
_OWNERS: "dict[str, set]" = {}   # file -> session ids of the volume datablocks that read it (prune)
_PACKED: "dict[tuple, str]" = {}  # (packed file pointer, size) -> the extracted temporary file


def pending_path(vol_data):
    """The cache a datablock waits for (its write is running, failed or was cancelled), or None."""
    try:
        if vol_data.filepath:
            return None
        p = vol_data.get(PENDING_PROP)
    except (AttributeError, TypeError):
        return None
    return os.path.abspath(str(p)) if p else None


def vdb_path(vol_data) -> str:
    """The datablock's file (absolute); a datablock waiting for its cache: that cache's name."""
    import bpy
    p = pending_path(vol_data)
    if p is not None:
        return p
    return os.path.abspath(bpy.path.abspath(vol_data.filepath, library=vol_data.library))


def is_fabrica(vol_data) -> bool:
    """A volume Fabrica imported (the importer sets ``fabrica_dims`` and the other ``fabrica_*`` properties; they
    travel with the datablock into saved files and evaluated copies). Everything else is foreign."""
    try:
        return vol_data.get("fabrica_dims") is not None
    except (AttributeError, TypeError):
        return False


def renders(vol_data) -> bool:
    """Whether Fabrica draws this volume: its own scans unless turned off, foreign ones only when turned on."""
    fs = getattr(vol_data, "fabrica", None)
    if fs is None or not fs.enabled:
        return False
    return is_fabrica(vol_data) or bool(fs.use_foreign)


def _uid(vol_data):
    orig = getattr(vol_data, "original", None) or vol_data
    uid = getattr(orig, "session_uid", None)
    return uid if uid is not None else orig.as_pointer()


def _missing(vol_data, path):
    if is_fabrica(vol_data):
        src = vol_data.get("fabrica_source", "")
        return (f"the volume file '{path}' of '{vol_data.name}' cannot be read: it is missing (moved or deleted "
                f"cache). Re-import it from its source{f' ({src})' if src else ''} with Volume properties > "
                "Fabrica Volume > Re-import from Source, or put the file back")
    return f"the volume file '{path}' of '{vol_data.name}' cannot be read: it is missing"


def _unfinished(vol_data, path):
    src = vol_data.get("fabrica_source", "")
    return (f"the cache '{os.path.basename(path)}' of '{vol_data.name}' was never completed (its write was "
            "cancelled or failed, or Blender stopped while writing it). Re-import it from its source"
            f"{f' ({src})' if src else ''} with Volume properties > Fabrica Volume > Re-import from Source")


def _extract_packed(orig, pf):
    """The packed .vdb as a file openvdb can read (once per packed file, in Blender's session temp folder)."""
    import bpy
    key = (pf.as_pointer(), int(pf.size))
    p = _PACKED.get(key)
    if p and os.path.isfile(p):
        return p
    import hashlib
    data = pf.data
    h = hashlib.sha1(data).hexdigest()[:16]
    d = os.path.join(bpy.app.tempdir or os.path.join(__import__("tempfile").gettempdir(), "fabrica"),
                     "fabrica_packed")
    os.makedirs(d, exist_ok=True)
    p = os.path.join(d, f"{h}.vdb")
    if not (os.path.isfile(p) and os.path.getsize(p) == len(data)):
        tmp = p + ".tmp"
        with open(tmp, "wb") as f:
            f.write(data)
        os.replace(tmp, p)
    _PACKED[key] = p
    return p


def sequence_frame(vol_data, scene_frame):
    """The file number an image-sequence volume shows at ``scene_frame`` (Blender's volume_sequence_frame:
    start, duration, offset, and the Clip/Extend/Repeat/Ping-Pong modes), or None outside a Clip range."""
    dur = int(vol_data.frame_duration)
    if dur <= 0:
        return None
    f = int(scene_frame) - int(vol_data.frame_start) + 1
    mode = vol_data.sequence_mode
    if mode == "CLIP":
        if f < 1 or f > dur:
            return None
    elif mode == "EXTEND":
        f = min(max(f, 1), dur)
    elif mode == "REPEAT":
        f %= dur
        f = dur if f == 0 else f
    elif mode == "PING_PONG":
        pp = dur * 2 - 2
        if pp <= 0:
            f = 1
        else:
            f %= pp
            f = pp if f == 0 else f
            if f > dur:
                f = dur * 2 - f
    return f + int(vol_data.frame_offset)


def _sequence_path(path, number):
    import re
    head, base = os.path.split(path)
    m = re.match(r"^(.*?)(\d+)(\D*)$", base)
    if m is None:
        return path
    return os.path.join(head, f"{m.group(1)}{number:0{len(m.group(2))}d}{m.group(3)}")


def data_file(vol_data, scene_frame=None):
    """The file to read for a Volume datablock (original or evaluated), as Blender loads it: the packed data,
    the current frame's file of a sequence, or the file path. None: a sequence shows nothing at this frame.
    Raises FabricaError naming the volume and the reason."""
    orig = getattr(vol_data, "original", None) or vol_data
    pf = orig.packed_file
    if vol_data.is_sequence and pf is not None:
        raise FabricaError(f"'{vol_data.name}' is a packed image-sequence volume, which Fabrica cannot read: "
                           "unpack it (File > External Data > Unpack Resources)")
    if pf is not None:
        return _extract_packed(orig, pf)
    pend = pending_path(vol_data)
    if pend is not None:  # its cache is being written: the seeded arrays, or the file once it is complete
        if pend in _PENDING or os.path.isfile(pend):
            return pend
        raise FabricaError(_unfinished(vol_data, pend))
    path = vdb_path(vol_data)
    if vol_data.is_sequence:
        grids = vol_data.grids
        fp = grids.frame_filepath if grids.is_loaded else ""
        if fp:
            path = os.path.abspath(fp)
        else:
            if scene_frame is None:
                import bpy
                scene_frame = bpy.context.scene.frame_current
            n = sequence_frame(vol_data, scene_frame)
            if n is None:
                return None
            path = _sequence_path(path, n)
    if not os.path.isfile(path):
        raise FabricaError(_missing(vol_data, path))
    return path


def read_volume(vol_data, scene_frame=None):
    """The arrays of a Volume datablock (original or evaluated): None when a sequence shows nothing now.
    A foreign volume reads its chosen float grid (``fabrica.grid``; default 'density' or the first)."""
    path = data_file(vol_data, scene_frame)
    if path is None:
        return None
    fs = getattr(vol_data, "fabrica", None)
    grid = (fs.grid or None) if (fs is not None and not is_fabrica(vol_data)) else None
    va = read_cached(path, grid=grid)
    _OWNERS.setdefault(va.key[0], set()).add(_uid(vol_data))
    return va


def own(path, vol_data):
    """Record that a datablock reads ``path`` (the importer's seeded entries)."""
    _OWNERS.setdefault(os.path.abspath(path), set()).add(_uid(vol_data))


def prune():
    """Forget the arrays of files that no live (used) Volume datablock reads any more: a deleted volume, an
    undone import. Returns the forgotten paths (their derived data can go too: render/lifetime.collect)."""
    import bpy
    if not _OWNERS:
        return []
    alive = {_uid(v) for v in bpy.data.volumes if v.users > 0}
    dead = [p for p, o in _OWNERS.items() if not (o & alive)]
    for p in dead:
        forget(p)
        del _OWNERS[p]
    return dead


def read_cached(path, grid=None) -> VolumeArrays:
    if grid is None and _PENDING:
        hit = _PENDING.get(os.path.abspath(path))
        if hit is not None:
            return hit
    try:
        st = os.stat(path)
    except OSError as e:
        raise FabricaError(f"the volume file '{path}' cannot be read: {e.strerror}") from None
    key = (path, st.st_mtime_ns, st.st_size) + ((grid,) if grid else ())
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    vol, labels = vdb_io.read_vdb(path, grid=grid)
    arr = np.ascontiguousarray(vol.array, dtype=np.float32)
    arr.setflags(write=False)
    if labels is not None:
        labels.setflags(write=False)
    va = VolumeArrays(key, arr, vol.affine, dict(vol.meta), labels)
    for k in [k for k in _CACHE if k[0] == path and k[3:] == key[3:]]:
        del _CACHE[k]
    _CACHE[key] = va
    while len(_CACHE) > _CACHE_MAX:
        _CACHE.popitem(last=False)
    return va


def seed_pending(path, array, grid_affine, meta, labels=None, value_range=None):
    """What an import has in memory for a cache whose write has only started: served by ``read_cached`` (and so
    by every frame) until ``landed``. Its key is (path, 0, 0) -- no file has that time and size -- and stays
    the entry's key after the landing, so nothing derived from it is rebuilt. ``value_range``: the (min, max)
    the reader measured on the array before its float32 conversion (volume.finalize); rounding to float32 is
    monotonic, so the rounded pair is the float32 array's exact min and max and the first frame need not scan
    134 M voxels for it again."""
    import json
    path = os.path.abspath(path)
    arr = np.ascontiguousarray(array, dtype=np.float32)
    arr.setflags(write=False)
    if labels is not None:
        labels = np.ascontiguousarray(labels, dtype=np.int32)
        labels.setflags(write=False)
    vr = None if value_range is None else tuple(float(np.float32(v)) for v in value_range)
    va = VolumeArrays((path, 0, 0), arr, np.asarray(grid_affine, np.float64),
                      json.loads(json.dumps(dict(meta))), labels, vr)
    forget(path)
    _PENDING[path] = va
    return va


def pending(path):
    """The seeded arrays of a cache being written (None when there are none)."""
    return _PENDING.get(os.path.abspath(path))


def landed(path):
    """The cache ``path`` is complete on disk: its seeded arrays become the cache's entry for the file (same
    object, same key: no re-read, no rebuild of derived data)."""
    path = os.path.abspath(path)
    va = _PENDING.pop(path, None)
    if va is None:
        return None
    try:
        st = os.stat(path)
    except OSError:
        return None
    _CACHE[(path, st.st_mtime_ns, st.st_size)] = va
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
    va = read_volume(obj.data)
    if va is None:
        raise FabricaError(f"'{obj.name}' shows no file at this frame (image sequence)")
    m = np.array(obj.matrix_world, dtype=np.float64) @ va.grid_affine
    return va.array, m, va.meta, va.labels


def forget(path):
    """Drop the cached arrays of a file (it was removed)."""
    path = os.path.abspath(path)
    _PENDING.pop(path, None)
    for k in [k for k in _CACHE if k[0] == path]:
        del _CACHE[k]


def clear_cache():
    """Forget every array read from a file (they are read again). The arrays of caches still being written stay:
    they are the only copy until the write lands."""
    _CACHE.clear()
    for p in list(_OWNERS):
        if p not in _PENDING:
            del _OWNERS[p]
