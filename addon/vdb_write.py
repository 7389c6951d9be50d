"""Building Fabrica's OpenVDB grids and writing them to a file that is checked before anyone may use it.

Two users: ``vdb_io.write_vdb`` (in-process, synchronous) and the background cache writer
(addon/cache_writer.py), which runs this file as a *separate process* (``python -I vdb_write.py``): OpenVDB's
Python ``write`` holds the GIL for its whole compressed write (1.4 s for a 512x512x300 CT), so in a thread it
would freeze Blender's UI and the first render; a child process does not. That is why this module imports
only the standard library, numpy and openvdb (never bpy, never the add-on package): the child imports it as a
top-level module.

The child's protocol: one JSON line on stdin (the spec: the raw density / label files it memory-maps, their
shape, the affine, the metadata, the temporary output name); it writes the temporary file, flushes it to disk
(fsync), checks it (``check``: reopens the grid metadata, names, dimensions, format, voxel counts), prints one
JSON line ``{"ok": true, ...}`` and exits 0. It never renames: the parent does (os.replace) once it has seen
the child succeed, so a dead parent never gets a file at the final name. The child keeps reading stdin after
the spec: end of file (the parent died or cancelled) ends the child at once.
"""
from __future__ import annotations

import json
import os
import sys

if __name__ == "__main__":  # the child: the parent's numpy and openvdb folders (its argv) come first
    sys.path[:0] = [p for p in sys.argv[1:] if p not in sys.path]

import numpy as np  # noqa: E402

DENSITY = "density"
LABELS = "labels"
AXES_KJI = "kji"
FORMAT_VERSION = 1
PERM = np.array([[0, 0, 1, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float64)  # (a,b,c) <-> (i,j,k)
# (a, b, c) = (7 - k, j, i): the same swap with the slowest axis negated, a proper rotation (det +1; Cycles renders a
# grid with a mirrored transform empty); the 7 keeps the leaf nodes (a in [8m, 8m + 8)) on the voxels
# k in [-8m, -8m + 8), as without the flip (vdb_io's docstring)
FLIP_OFFSET = 7
PERM_FLIP = np.array([[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, FLIP_OFFSET], [0, 0, 0, 1]], dtype=np.float64)
PERM_FLIP_INV = np.linalg.inv(PERM_FLIP)  # exact: a signed permutation and an integer shift


def flips(affine) -> bool:
    """Whether the grid stores the slowest axis negated (PERM_FLIP): when the plain swap's transform would be a
    reflection."""
    return bool(np.linalg.det(np.asarray(affine, dtype=np.float64)[:3, :3] @ PERM[:3, :3]) < 0)


def flip_blocks(nz, block=8):
    """Slab ranges [k0, k1) = one leaf layer each (a = 7 - k in [8 - k1, 7 - k0])."""
    return [(k0, min(nz, k0 + block)) for k0 in range(0, nz, block)]


def _transform(vdb, affine):
    # OpenVDB uses row vectors: the translation sits in the last row, i.e. the transpose of ours.
    return vdb.createLinearTransform(np.asarray(affine, dtype=np.float64).T.tolist())


def grid_from(vdb, cls, arr_zyx, background, affine, name):
    g = cls(background=background)
    # copyFromArray needs a C-contiguous array (a transposed *view* is read wrongly): give it the array as it is
    # in memory, index (a, b, c) = (k, j, i), and fold the axis swap into the transform. Flipped: a = 7 - k, one
    # leaf layer of slabs at a time, reversed.
    arr = np.ascontiguousarray(arr_zyx)
    flip = flips(affine)
    if flip:
        for k0, k1 in flip_blocks(arr.shape[0]):
            g.copyFromArray(np.ascontiguousarray(arr[k0:k1][::-1]), ijk=(FLIP_OFFSET + 1 - k1, 0, 0))
        g["fabrica_flip"] = 1
    else:
        g.copyFromArray(arr)
    g.transform = _transform(vdb, np.asarray(affine, dtype=np.float64) @ (PERM_FLIP if flip else PERM))
    g["fabrica_axes"] = AXES_KJI
    g.name = name
    return g


def build_grids(vdb, dens, labels, affine, meta, dims_xyz, warnings=()):
    """The density FloatGrid (+ the label Int32Grid) of a Fabrica cache, with its metadata. ``dens``: float32
    (nz, ny, nx); ``labels``: int32 of the same shape or None; ``dims_xyz``: (nx, ny, nz)."""
    bg = float(dens.min()) if dens.size else 0.0
    g = grid_from(vdb, vdb.FloatGrid, dens, bg, affine, DENSITY)
    g["fabrica_meta"] = json.dumps(meta)
    g["fabrica_dims"] = json.dumps([int(v) for v in dims_xyz])
    g["fabrica_format"] = FORMAT_VERSION
    if warnings:  # what the reader warned of: a re-used cache says it again
        g["fabrica_warnings"] = json.dumps([str(w) for w in warnings])
    for k in ("modality", "units", "source"):
        if k in meta:
            g[k] = str(meta[k])
    grids = [g]
    if labels is not None:
        lg = grid_from(vdb, vdb.Int32Grid, labels, 0, affine, LABELS)
        lg["fabrica_dims"] = json.dumps([int(v) for v in dims_xyz])
        grids.append(lg)
    return grids


def expected(grids):
    """What ``check`` compares a written file with: per grid its name and active voxel count."""
    return {g.name: int(g.activeVoxelCount()) for g in grids}


def write_file(vdb, path, grids):
    """Write the grids and flush them to the disk (a rename after a power cut must not find an empty file)."""
    vdb.write(path, grids=grids)
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check(vdb, path, want, dims_xyz):
    """Reopen a written file's grid metadata and compare it with what was written: every grid is there with its
    name, the Fabrica dimensions and format, and the voxel count OpenVDB stored while writing. Raises ValueError
    naming what differs."""
    got = {g.name: g for g in vdb.readAllGridMetadata(str(path))}
    if set(got) != set(want):
        raise ValueError(f"grids {sorted(got)} instead of {sorted(want)}")
    for name, count in want.items():
        m = got[name].metadata
        if json.loads(m.get("fabrica_dims", "null")) != [int(v) for v in dims_xyz]:
            raise ValueError(f"grid '{name}': dimensions {m.get('fabrica_dims')} instead of {list(dims_xyz)}")
        stored = m.get("file_voxel_count")
        if stored is not None and int(stored) != count:
            raise ValueError(f"grid '{name}': {stored} active voxels stored, {count} written")
    if int(got[DENSITY].metadata.get("fabrica_format", -1)) != FORMAT_VERSION:
        raise ValueError("no Fabrica format version on the density grid")


def _watch_parent():
    """End this process as soon as stdin closes: the parent died, or cancelled the write."""
    import threading

    def run():
        try:
            while sys.stdin.buffer.read(1 << 16):
                pass
        except (OSError, ValueError):
            pass
        os._exit(3)
    threading.Thread(target=run, daemon=True).start()


class _Setup(Exception):
    """The child cannot write at all here (no openvdb in a plain interpreter): not an error of the data."""


def _load(spec):
    if spec is None:
        return None
    # copy-on-write: copyFromArray takes no read-only array; nothing is copied since nothing writes
    return np.memmap(spec["file"], dtype=np.dtype(spec["dtype"]), mode="c", shape=tuple(spec["shape"]))


def main():
    spec = json.loads(sys.stdin.buffer.readline())
    _watch_parent()
    try:  # the write yields to the user's work: this process runs at the lowest priority
        os.nice(19)
    except (AttributeError, OSError):
        pass
    try:
        import openvdb as vdb
    except ImportError as e:  # the parent writes in-process instead
        raise _Setup(f"cannot import openvdb in a child process: {e}") from None
    dens, labels = _load(spec["density"]), _load(spec.get("labels"))
    grids = build_grids(vdb, dens, labels, spec["affine"], spec["meta"], spec["dims"], spec.get("warnings", ()))
    want = expected(grids)
    del dens, labels
    write_file(vdb, spec["tmp"], grids)
    del grids
    check(vdb, spec["tmp"], want, spec["dims"])
    sys.stdout.write(json.dumps({"ok": True, "voxels": want, "bytes": os.path.getsize(spec["tmp"])}) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    try:
        main()
    except BaseException as e:  # noqa: BLE001 - the parent reads the reason
        sys.stdout.write(json.dumps({"ok": False, "setup": isinstance(e, _Setup),
                                     "error": str(e) if isinstance(e, _Setup) else f"{type(e).__name__}: {e}"})
                         + "\n")
        sys.stdout.flush()
        os._exit(2)
    os._exit(0)  # not through the interpreter's exit (the watcher thread blocks on stdin)
