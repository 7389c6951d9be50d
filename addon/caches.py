"""The .vdb caches the importer writes: which are in use and cleaning the unused ones (what a deleted volume left
in memory is dropped by render/lifetime.collect).

- A cache is *used* when a Volume datablock of this file that has users (an object, a fake user) points at it;
  label-edit sidecars (``<vdb>.edit-<token>.npy``, addon/effects/clip/edits.py) belong to their .vdb.
- ``clean(scope)`` removes unused caches. 'SESSION': the files this Blender session wrote (an import, undone or
  deleted since, leaves one; nothing another .blend could use). 'FOLDER': also every unused cache in this file's
  ``//fabrica_cache`` folder (other .blend files saved in the same folder share it: they would need a
  re-import). The extension's user folder is shared by every unsaved file, so only the session's own files go
  there.
- On save (``Preferences > Add-ons > Fabrica > Clean Caches on Save``): the session's unused files are removed
  after the file was written.
"""
from __future__ import annotations

import os
import time

from bpy.app.handlers import persistent

from . import readback

written: "set[str]" = set()   # caches this session's imports wrote (absolute paths)
pending: "set[str]" = set()   # caches an import is writing or has written but not yet attached (never cleaned)
TMP_GRACE = 3600.0            # seconds: a .vdb.tmp younger than this may be an import's file being written


def _norm(p):
    return os.path.realpath(os.path.abspath(p))


def _package():
    return __package__.rsplit(".", 1)[0]


def user_cache_dir():
    """The extension's user folder for caches (shared by every unsaved file of this user)."""
    import bpy
    try:
        return bpy.utils.extension_path_user(_package(), path="cache", create=True)
    except (ValueError, TypeError, RuntimeError):  # running from a source checkout, not installed
        import tempfile
        return os.path.join(tempfile.gettempdir(), "fabrica_cache")


def cache_dir():
    """Where an import writes its .vdb: beside the .blend when it is saved (//fabrica_cache), else the
    extension's user folder."""
    import bpy
    if bpy.data.filepath:
        return os.path.join(os.path.dirname(bpy.path.abspath(bpy.data.filepath)), "fabrica_cache")
    return user_cache_dir()


def used_files():
    """Absolute real paths of the files the used Volume datablocks of this file point at."""
    import bpy
    out = set()
    for v in bpy.data.volumes:
        if v.users > 0 and v.library is None and v.filepath:
            out.add(_norm(readback.vdb_path(v)))
    return out


def folders():
    """The cache folders of this file: [(path, shared-by-unsaved-files?)]."""
    out = []
    user = user_cache_dir()
    import bpy
    if bpy.data.filepath:
        out.append((cache_dir(), False))
    if user:
        out.append((user, True))
    return out


def _owner_vdb(name):
    """The .vdb a file in a cache folder belongs to (itself, a label-edit sidecar's), or None."""
    if name.endswith(".vdb"):
        return name
    i = name.find(".vdb.edit-")
    if i > 0 and name.endswith(".npy"):
        return name[: i + 4]
    if name.endswith(".vdb.segments.npz"):  # the segment table + overlap voxels (importer.segments_file)
        return name[: -len(".segments.npz")]
    return None


def unused(scope="SESSION"):
    """[(path, bytes)] of the cache files ``clean(scope)`` would remove."""
    used = used_files()
    keep = {_norm(p) for p in pending}
    out = []
    seen = set()
    for d, shared in folders():
        if not os.path.isdir(d):
            continue
        for name in sorted(os.listdir(d)):
            p = _norm(os.path.join(d, name))
            if p in seen:
                continue
            seen.add(p)
            vdb = _owner_vdb(name)
            if vdb is None:
                if name.endswith(".vdb.tmp") and scope == "FOLDER" and not shared:
                    try:
                        if time.time() - os.path.getmtime(p) > TMP_GRACE:  # a crashed write's leftover
                            out.append((p, os.path.getsize(p)))
                    except OSError:
                        pass
                continue
            owner = _norm(os.path.join(d, vdb))
            if owner in used or owner in keep:
                continue
            mine = owner in {_norm(w) for w in written}
            if mine or (scope == "FOLDER" and not shared):
                try:
                    out.append((p, os.path.getsize(p)))
                except OSError:
                    pass
    return out


def clean(scope="SESSION"):
    """Remove the unused cache files (see ``unused``). Returns (files removed, bytes freed, errors)."""
    removed, freed, errors = 0, 0, []
    for p, size in unused(scope):
        try:
            os.unlink(p)
        except OSError as e:
            errors.append(f"{os.path.basename(p)}: {e.strerror}")
            continue
        readback.forget(p)
        written.discard(p)
        removed += 1
        freed += size
    written.difference_update({w for w in written if not os.path.exists(w)})
    return removed, freed, errors


# ------------------------------------------------------------------------------------------ preferences, save


def preferences():
    import bpy
    a = bpy.context.preferences.addons.get(_package())
    return a.preferences if a is not None else None


@persistent
def _on_save(*_args):
    p = preferences()
    if p is not None and p.clean_caches_on_save:
        clean("SESSION")


@persistent
def _on_load_pre(*_args):
    """Another file is opened: the caches the closing *saved* file uses stay its own (never this session's to
    clean from the next file); an unsaved file's caches are garbage once it is closed and stay cleanable."""
    import bpy
    if bpy.data.filepath:
        used = used_files()
        written.difference_update({w for w in written if _norm(w) in used})


_HANDLERS = (("save_post", _on_save), ("load_pre", _on_load_pre))


def register():
    import bpy
    for name, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, name)
        if fn not in lst:
            lst.append(fn)


def unregister():
    import bpy
    for name, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, name)
        if fn in lst:
            lst.remove(fn)
