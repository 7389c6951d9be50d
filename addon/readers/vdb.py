"""OpenVDB files (as written by Fabrica, or any VDB with a float grid) through addon/vdb_io."""
from __future__ import annotations

import os

from .. import vdb_io
from ..volume import finalize
from ._common import check_path


def read_vdb_with_labels(path):
    """Return (VolumeData, labels int32 array or None)."""
    p = check_path(path, "file")
    vol, labels = vdb_io.read_vdb(p, with_labels=True)
    return _finish(vol, p), labels


def _finish(vol, p):
    meta = dict(vol.meta)
    meta.pop("foreign", None)  # (vdb_io marks other tools' files; the import makes a Fabrica file of it)
    if meta.get("source") and os.path.abspath(str(meta["source"])) != p:
        meta["original_source"] = meta["source"]
    if meta.get("format") and meta["format"] != "vdb":
        meta["original_format"] = meta["format"]
    if meta.get("dtype") and meta["dtype"] != str(vol.array.dtype):
        meta["original_dtype"] = meta["dtype"]
    meta["source"], meta["format"] = p, "vdb"
    meta.setdefault("description", "")
    out = finalize(vol.array, vol.affine, meta, what=p)
    out.warnings = list(vol.warnings) + out.warnings
    return out


def read(path):
    p = check_path(path, "file")
    vol, _ = vdb_io.read_vdb(p, with_labels=False)
    return _finish(vol, p)
