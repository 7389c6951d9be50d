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
- Background writes (addon/cache_writer.py): a cache being written is in use while a datablock waits for it
  (``fabrica_cache_pending``); clean cancels the writes no live datablock waits for. Saving waits for the
  running writes (``save_pre``, with progress) so the saved file points at complete caches; opening a file, an
  undo or redo attach caches that completed meanwhile. Temporary files of writers that died (a crash, a kill)
  are removed at the next start, when a file is opened, and by clean.
"""
from __future__ import annotations

import os
import time

from bpy.app.handlers import persistent

from . import cache_writer, readback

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
        if v.users > 0 and v.library is None and (v.filepath or readback.pending_path(v)):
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
    keep = {_norm(p) for p in pending} | {_norm(j.path) for j in cache_writer.writing()}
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
                if name.endswith(".tmp") and cache_writer.stale_temp(p):  # a dead writer's (any folder)
                    try:
                        out.append((p, os.path.getsize(p)))
                    except OSError:
                        pass
                elif name.endswith(".vdb.tmp") and scope == "FOLDER" and not shared:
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
    used = used_files()
    for j in cache_writer.writing():  # a write no datablock waits for any more (an undone import): stop it
        if _norm(j.path) not in used and j.path not in pending:
            cache_writer.cancel(j.path)
    cache_writer.land()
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
def _on_save_pre(*_args):
    """The saved file must point at complete caches: wait for the running writes (progress in the UI, a line
    per cache in the console / -b), then attach them."""
    import bpy
    jobs = cache_writer.writing()
    if not jobs:
        cache_writer.land()
        return
    wm = bpy.context.window_manager
    bar = wm is not None and not bpy.app.background
    if bar:
        wm.progress_begin(0, 100)

    def progress(f, text):
        print(f"Fabrica: saving: {text}")
        if bar:
            wm.progress_update(int(100 * f))
    try:
        cache_writer.wait(progress=progress)
    finally:
        if bar:
            wm.progress_end()
    for j in jobs:
        if j.state != "done":
            print(f"Fabrica: saving without the cache of '{j.name}' ({j.state}: {j.error or 'no file'}): "
                  "after reopening, Re-import from Source writes it")


@persistent
def _on_load_post(*_args):
    """A file was opened: caches completed since it was saved are attached; dead writers' leftovers go."""
    cache_writer.land()
    for d, _shared in folders():
        cache_writer.remove_stale_temps(d)


@persistent
def _on_undo_redo(*_args):
    cache_writer.land()


@persistent
def _on_load_pre(*_args):
    """Another file is opened: the caches the closing *saved* file uses stay its own (never this session's to
    clean from the next file); an unsaved file's caches are garbage once it is closed and stay cleanable."""
    import bpy
    if bpy.data.filepath:
        used = used_files()
        written.difference_update({w for w in written if _norm(w) in used})
    cache_writer.drop_unfinished()  # the closing file's volumes drawn from memory only: gone with it


_HANDLERS = (("save_pre", _on_save_pre), ("save_post", _on_save), ("load_pre", _on_load_pre),
             ("load_post", _on_load_post), ("undo_post", _on_undo_redo), ("redo_post", _on_undo_redo))


def register():
    import bpy
    for name, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, name)
        if fn not in lst:
            lst.append(fn)
    try:  # the next start: what writers that died (a crash, a kill) left in the shared user folder
        cache_writer.remove_stale_temps(user_cache_dir())
    except (OSError, ValueError, TypeError, RuntimeError):
        pass


def unregister():
    import bpy
    cache_writer.stop_timer()
    for name, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, name)
        if fn in lst:
            lst.remove(fn)
