"""The import's .vdb caches, written in the background (issue 21, item 4; docs/import.md).

An import makes its volume as soon as the scan is read and converted: the object renders from the in-memory
arrays (``readback.seed_pending``) while this module writes the cache:

1. a worker thread puts the float32 density (and the int32 labels) into raw temporary files beside the cache
   (a plain buffered write: the GIL is released, 0.2 s for 300 MB),
2. a child process (``python -I addon/vdb_write.py``, at the lowest priority) memory-maps them, builds the
   grids, writes ``<cache>.vdb-<pid>@<host>.tmp``, flushes it to disk and checks it (grid metadata, voxel
   counts). OpenVDB's Python ``write`` holds the GIL for the whole compressed write; in a thread it would freeze
   Blender, in a child it does not,
3. the worker renames the temporary file to the cache's final name (``os.replace``, atomic) only after the
   child succeeded; then the main thread (a ``bpy.app.timers`` tick, a save, an undo, ``wait``) sets the
   datablocks' file path (``land``).

Until then the datablock's file path is empty and ``fabrica_cache_pending`` names the cache it waits for: a
crash or a cancel at any point leaves no file at the final name and no datablock pointing at a half file; the
temporary files carry their writer's process id, so the next start (or Clean Unused Caches) removes those of
dead processes. A child that cannot run here (no openvdb importable outside Blender) makes the worker write in
its own thread instead (the same files, the same checks).
"""
from __future__ import annotations

import atexit
import hashlib
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from . import readback

PROP = readback.PENDING_PROP
HOST = hashlib.sha1(socket.gethostname().encode()).hexdigest()[:8]
_TEMP = re.compile(r"^(?P<owner>.+\.vdb)\.(?P<what>[a-z]+)-(?P<pid>\d+)@(?P<host>[0-9a-f]+)\.tmp$")
TICK = 0.25  # seconds between the main thread's checks for finished writes

_JOBS: "dict[str, Job]" = {}
_LOCK = threading.Lock()


class Cancelled(Exception):
    pass


def temp_name(final, what):
    """A temporary file of the write of ``final``: ``<final>.<what>-<pid>@<host>.tmp``."""
    return f"{final}.{what}-{os.getpid()}@{HOST}.tmp"


def temp_owner(name):
    """(the cache it belongs to, writer pid, host) of a temporary file's name, or None."""
    m = _TEMP.match(os.path.basename(name))
    return (m.group("owner"), int(m.group("pid")), m.group("host")) if m else None


def _alive(pid):
    if pid == os.getpid():
        return True
    if sys.platform == "win32":  # os.kill(pid, 0) would terminate it there: never sure, keep the file
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # another user's live process
        return True
    return True


TMP_GRACE = 3600.0  # seconds: a temporary file whose writer cannot be probed (another host, Windows) is left


def stale_temp(path):
    """Whether a temporary file is left over from a write that will never finish: its writer process (on this
    machine) is dead, or it is this process's and no write of its cache is running; a writer that cannot be
    probed (another machine on a shared folder, Windows): the file is older than TMP_GRACE."""
    o = temp_owner(path)
    if o is None:
        return False
    owner, pid, host = o
    if host != HOST or (sys.platform == "win32" and pid != os.getpid()):
        try:
            return time.time() - os.path.getmtime(path) > TMP_GRACE
        except OSError:
            return False
    if pid == os.getpid():
        folder = os.path.dirname(os.path.abspath(path))
        job = _JOBS.get(os.path.join(folder, owner))
        return job is None or job.state != "writing"
    return not _alive(pid)


def remove_stale_temps(folder):
    """Remove the stale temporary files (``stale_temp``) in a cache folder. Returns how many."""
    n = 0
    try:
        names = os.listdir(folder)
    except OSError:
        return 0
    for name in names:
        p = os.path.join(folder, name)
        if name.endswith(".tmp") and stale_temp(p):
            try:
                os.unlink(p)
                n += 1
            except OSError:
                pass
    return n


def _openvdb_paths():
    """The folders the child needs on sys.path: openvdb's (Blender as a module hides it in bpy's folder) and
    numpy's (the one Blender bundles)."""
    from . import vdb_io
    out = []
    for m in (vdb_io.openvdb(), np):
        d = os.path.dirname(os.path.abspath(m.__file__))
        if m is np:
            d = os.path.dirname(d)
        if d not in out:
            out.append(d)
    return out


class Job:
    """One background write of a cache. ``state``: 'writing', 'done' (the file is at its final name), 'failed'
    (``error`` says why; no file), 'cancelled' (no file)."""

    def __init__(self, path, name, dens, labels, affine, meta, dims, warnings):
        self.path, self.name = os.path.abspath(path), name
        self.meta, self.warnings = dict(meta), list(warnings)
        self.state, self.error, self.seconds, self.in_process = "writing", None, None, False
        self.t0 = time.perf_counter()
        self._cancel = threading.Event()
        self._proc = None
        self._landed = False
        self._thread = threading.Thread(target=self._run, name="fabrica-cache-write", daemon=False,
                                        args=(dens, labels, np.asarray(affine, np.float64).tolist(),
                                              [int(v) for v in dims]))

    # ------------------------------------------------------------------------------------------ worker thread
    def _check(self):
        if self._cancel.is_set():
            raise Cancelled()

    def _run(self, dens, labels, affine, dims):
        tmps = []
        try:
            os.makedirs(os.path.dirname(self.path), exist_ok=True)
            inputs = {}
            for what, arr in (("density", dens), ("labels", labels)):
                if arr is None:
                    continue
                f = temp_name(self.path, what)
                tmps.append(f)
                with open(f, "wb") as fh:  # releases the GIL while the kernel copies
                    fh.write(memoryview(np.ascontiguousarray(arr)).cast("B"))
                inputs[what] = {"file": f, "shape": list(arr.shape), "dtype": arr.dtype.str}
                self._check()
            dens = labels = arr = None  # the seeded read-back entry keeps the arrays; this thread needs none
            out = temp_name(self.path, "vdb")
            tmps.append(out)
            spec = {"density": inputs["density"], "labels": inputs.get("labels"), "affine": affine,
                    "meta": self.meta, "dims": dims, "warnings": self.warnings, "tmp": out}
            if not self._child(spec):
                self.in_process = True
                self._in_process(spec)
            self._check()
            os.replace(out, self.path)  # complete and checked: now, and only now, at its name
            tmps.remove(out)
            self.state = "done"
        except Cancelled:
            self.state = "cancelled"
        except BaseException as e:  # noqa: BLE001 - the main thread reports it
            self.error = e.strerror if isinstance(e, OSError) and e.strerror else str(e) or type(e).__name__
            if isinstance(e, OSError) and e.filename:
                self.error += f" ({e.filename})"
            self.state = "cancelled" if self._cancel.is_set() else "failed"
        finally:
            for f in tmps:
                try:
                    os.unlink(f)
                except OSError:
                    pass
            self.seconds = time.perf_counter() - self.t0

    def _child(self, spec):
        """Write in a child process. False: no child can run here (write in-process instead)."""
        script = os.path.join(os.path.dirname(os.path.abspath(__file__)), "vdb_write.py")
        err = tempfile.TemporaryFile()
        try:
            try:
                p = subprocess.Popen([sys.executable, "-I", script, *_openvdb_paths()], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=err, close_fds=True)
            except OSError:
                return False
            self._proc = p
            if self._cancel.is_set():
                p.kill()
            try:
                p.stdin.write(json.dumps(spec).encode() + b"\n")
                p.stdin.flush()  # stdin stays open: its end (this process gone, a cancel) ends the child
            except OSError:
                pass
            line = p.stdout.readline()
            rc = p.wait()
            for f in (p.stdin, p.stdout):
                try:
                    f.close()
                except OSError:
                    pass
            self._check()
            try:
                res = json.loads(line) if line.strip() else None
            except ValueError:
                res = None
            if res is not None and res.get("setup"):
                return False
            if rc != 0 or res is None or not res.get("ok"):
                err.seek(0)
                tail = err.read()[-600:].decode("utf-8", "replace").strip()
                why = (res or {}).get("error") or (f"the writer process ended with signal {-rc}" if rc < 0 else
                                                   f"the writer process ended with status {rc}")
                raise RuntimeError(why + (f": {tail}" if tail and not res else ""))
            return True
        finally:
            err.close()

    def _in_process(self, spec):
        from . import vdb_io, vdb_write
        vdb = vdb_io.openvdb()
        d, la = spec["density"], spec["labels"]
        dens = np.memmap(d["file"], dtype=np.dtype(d["dtype"]), mode="c", shape=tuple(d["shape"]))
        lab = None if la is None else np.memmap(la["file"], dtype=np.dtype(la["dtype"]), mode="c",
                                                shape=tuple(la["shape"]))
        grids = vdb_write.build_grids(vdb, dens, lab, spec["affine"], spec["meta"], spec["dims"], spec["warnings"])
        want = vdb_write.expected(grids)
        del dens, lab
        self._check()
        vdb_write.write_file(vdb, spec["tmp"], grids)
        del grids
        vdb_write.check(vdb, spec["tmp"], want, spec["dims"])

    # -------------------------------------------------------------------------------------------- any thread
    def cancel(self, wait=True):
        self._cancel.set()
        p = self._proc
        if p is not None and p.poll() is None:
            try:
                p.kill()
            except OSError:
                pass
        if wait:
            self._thread.join()

    def join(self, timeout=None):
        self._thread.join(timeout)
        return not self._thread.is_alive()

    @property
    def elapsed(self):
        return self.seconds if self.seconds is not None else time.perf_counter() - self.t0


# ------------------------------------------------------------------------------------------------ registry


def start(path, *, name, dens, labels, affine, meta, dims, warnings=()):
    """Start writing the cache ``path`` of the arrays an import seeded (``readback.seed_pending``)."""
    path = os.path.abspath(path)
    with _LOCK:
        old = _JOBS.get(path)
        if old is not None and old.state in ("writing", "done"):
            return old
        job = Job(path, name, dens, labels, affine, meta, dims, warnings)
        _JOBS[path] = job
    job._thread.start()
    _ensure_timer()
    return job


def job(path):
    return _JOBS.get(os.path.abspath(path)) if path else None


def busy(path):
    """Whether a write of ``path`` is running or has finished without being landed yet (its file is coming)."""
    j = job(path)
    return j is not None and j.state in ("writing", "done")


def writing():
    return [j for j in list(_JOBS.values()) if j.state == "writing"]


def status(vol_data):
    """For the volume panel: None (not waiting for a cache), ('WRITING', seconds), ('FAILED', reason),
    ('CANCELLED', '')."""
    p = readback.pending_path(vol_data)
    if p is None:
        return None
    j = job(p)
    if j is None:
        return None
    if j.state in ("writing", "done"):
        return ("WRITING", j.elapsed)
    return (j.state.upper(), j.error or "")


def cancel(path, wait=True):
    """Stop the write of ``path``: no file at its name, its temporary files removed. The volumes waiting for it
    keep rendering from memory in this session (and are missing their cache in a saved file: re-import)."""
    j = job(path)
    if j is None or j.state != "writing":
        return False
    j.cancel(wait=wait)
    return True


def land():
    """Main thread: point the datablocks waiting for a finished cache at it (``fabrica_cache_pending`` ->
    ``filepath``, checked by Blender's own load of the grids), hand its arrays to the read-back cache under the
    file's key, and say once what failed. Also attaches a cache that is complete on disk to a datablock that
    still waits for it (after an undo, or a file saved while it was being written). Returns the paths landed."""
    import bpy
    out = []
    waiting = {}
    for v in bpy.data.volumes:
        p = readback.pending_path(v) if v.library is None else None
        if p is not None:
            waiting.setdefault(p, []).append(v)
    for path, j in list(_JOBS.items()):
        if j.state == "writing":
            continue
        if j.state == "done":
            readback.landed(path)
            with _LOCK:
                if _JOBS.get(path) is j:
                    del _JOBS[path]
        elif not j._landed:  # failed / cancelled: said once, the volume keeps its arrays in memory
            j._landed = True
            if j.state == "failed":
                print(f"Fabrica: the cache of '{j.name}' could not be written: {j.error}. It renders from memory "
                      f"until the file is closed; Re-import from Source (Volume properties) writes it again")
    for path, vols in waiting.items():
        if busy(path) or not os.path.isfile(path):
            continue
        for v in vols:
            if _attach(bpy, v, path):
                out.append(path)
    return out


def drop_unfinished():
    """The file is closed: the arrays of volumes whose write failed or was cancelled (drawn from memory only)
    go with it; a reopened saved file says their cache was never completed."""
    for path, j in list(_JOBS.items()):
        if j.state in ("failed", "cancelled"):
            readback.forget(path)
            with _LOCK:
                if _JOBS.get(path) is j:
                    del _JOBS[path]


def _attach(bpy, v, path):
    v.filepath = bpy.path.relpath(path) if bpy.data.filepath else path
    ok = v.grids.load()
    if not ok:  # Blender cannot read what was written and checked: keep waiting (memory), say why
        msg = v.grids.error_message
        v.filepath = ""
        print(f"Fabrica: Blender could not load the cache '{path}' of '{v.name}': {msg}")
        return False
    if PROP in v:
        del v[PROP]
    readback.own(path, v)
    return True


def wait(paths=None, timeout=None, progress=None):
    """Wait for running writes (all, or those of ``paths``), then ``land`` them. ``progress(fraction, text)`` is
    told before each. Returns the jobs that are still running (a timeout)."""
    want = None if paths is None else {os.path.abspath(p) for p in paths}
    jobs = [j for j in writing() if want is None or j.path in want]
    end = None if timeout is None else time.monotonic() + timeout
    left = []
    for i, j in enumerate(jobs):
        if progress is not None:
            progress(i / max(len(jobs), 1), f"Finishing the cache of '{j.name}' ({i + 1} of {len(jobs)})")
        if not j.join(None if end is None else max(0.0, end - time.monotonic())):
            left.append(j)
    try:
        land()
    except (ImportError, AttributeError, RuntimeError, ReferenceError):  # no bpy data any more (exit)
        pass
    return left


# ------------------------------------------------------------------------------------------ timer, exit


def _tick():
    try:
        land()
    except ReferenceError:
        pass
    return TICK if any(j.state == "writing" or (j.state == "done") for j in list(_JOBS.values())) else None


def _ensure_timer():
    try:
        import bpy
        if not bpy.app.timers.is_registered(_tick):
            bpy.app.timers.register(_tick, first_interval=TICK, persistent=True)
    except (ImportError, AttributeError, ValueError):
        pass


def _at_exit():
    """Leaving Python: writes still running finish (each is only seconds), so no half file stays; a write that
    cannot finish leaves only its temporary files, which the next start removes."""
    for j in writing():
        print(f"Fabrica: finishing the cache of '{j.name}' before exit")
        j.join()


atexit.register(_at_exit)


def stop_timer():
    try:
        import bpy
        if bpy.app.timers.is_registered(_tick):
            bpy.app.timers.unregister(_tick)
    except (ImportError, AttributeError, ValueError):
        pass
