"""Import a scan as an OpenVDB-backed Blender Volume object, transactionally.

``import_volume(...)`` reads the file (addon/readers), writes the .vdb cache, then creates the Volume datablock,
object and TF material. Any failure removes everything it created (datablocks and the cache file) and raises a
FabricaError with the reason; nothing half-made stays behind.
"""
from __future__ import annotations

import hashlib
import os
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from . import readback, readers, tf, vdb_io
from .errors import FabricaError

DEFAULT_SCALE = 0.01  # Blender units per millimetre: a 200 mm head is 2 units, like the default cube
timings = {}


def _package():
    return __package__.rsplit(".", 1)[0]


def cache_dir():
    """Beside the .blend when it is saved (//fabrica_cache), else the extension's user folder."""
    import bpy
    if bpy.data.filepath:
        return os.path.join(os.path.dirname(bpy.path.abspath(bpy.data.filepath)), "fabrica_cache")
    try:
        return bpy.utils.extension_path_user(_package(), path="cache", create=True)
    except (ValueError, TypeError, RuntimeError):  # running from a source checkout, not installed
        return os.path.join(tempfile.gettempdir(), "fabrica_cache")


def _cache_name(path, name, opts):
    st = os.stat(path) if os.path.exists(path) else None
    h = hashlib.sha1(repr((os.path.abspath(path), st and st.st_mtime_ns, st and st.st_size,
                           sorted(opts.items()))).encode()).hexdigest()[:10]
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)[:48]
    return f"{safe}-{h}.vdb"


def frame_camera(context, obj, direction=(0.3, 1.0, -0.2), distance=2.6):
    """Point the scene camera (created if there is none) at a volume object, from the patient's front
    (LPS: anterior is -y, so the camera sits at -y looking along +y), a little from the left and above."""
    import bpy
    from mathutils import Vector
    context.view_layer.update()
    corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
    centre = sum(corners, Vector()) / 8
    radius = max((c - centre).length for c in corners) or 1.0
    scene = context.scene
    cam = scene.camera
    if cam is None:
        cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
        scene.collection.objects.link(cam)
        scene.camera = cam
    d = Vector(direction).normalized()
    cam.location = centre - d * radius * distance
    cam.rotation_euler = d.to_track_quat("-Z", "Y").to_euler()
    cam.data.clip_start = radius * 0.01
    cam.data.clip_end = radius * 50
    return cam


def fill_label_list(vol_data, present):
    """One entry per label id present (0 = no structure is left out) in the volume's label list."""
    present = np.asarray(present, np.int64)
    lst = vol_data.fabrica.labels
    lst.clear()
    for i in present[present > 0]:
        e = lst.add()
        e.label_id = int(i)
        e.name = f"Label {int(i)}"


def default_name(path):
    base = os.path.basename(os.path.normpath(path))
    for ext in (".nii.gz", ".nii", ".nrrd", ".nhdr", ".tiff", ".tif", ".npy", ".vdb", ".raw", ".img", ".bin"):
        if base.lower().endswith(ext):
            return base[: -len(ext)] or "Volume"
    return base or "Volume"


class ImportCancelled(FabricaError):
    """The user cancelled an import (Esc): nothing was created, no file left."""


@dataclass
class Prepared:
    """What ``prepare`` read and wrote, for ``create`` to turn into Blender datablocks."""
    name: str
    vdb_file: str
    meta: dict
    has_labels: bool
    labels_ids: object      # the label ids present (for the label list), or None
    warnings: list
    seconds: dict


def _note(progress, fraction, text):
    if progress is not None:
        progress(float(fraction), text)


def _check(cancelled, vdb_file=None):
    if cancelled is not None and cancelled():
        if vdb_file:
            readback.forget(vdb_file)
            if os.path.exists(vdb_file):
                try:
                    os.unlink(vdb_file)
                except OSError:
                    pass
        raise ImportCancelled("import cancelled: nothing was created")


def prepare(path, *, directory, fmt=None, series_uid=None, frame=None, raw=None, spacing=None, labels_path=None,
            name=None, modality=None, progress=None, cancelled=None) -> Prepared:
    """Read the scan (and labels), write its .vdb into ``directory`` and seed the read-back cache. No bpy: it may
    run in a worker thread. ``progress(fraction, text)`` is told of each step; ``cancelled()`` is polled between
    steps (a cancel after the write removes the file). Raises FabricaError / ImportCancelled, leaving no file."""
    t0 = time.perf_counter()
    kw = {}
    if spacing is not None:
        kw["spacing"] = spacing
    labels = None
    _note(progress, 0.0, f"Reading {os.path.basename(os.path.normpath(path))}")
    if labels_path is None and (fmt or readers.detect_format(path)) == "vdb":
        vol, labels = readers.read_vdb_with_labels(path)  # a Fabrica VDB carries its label grid along
    else:
        vol = readers.read_volume(path, fmt=fmt, series_uid=series_uid, frame=frame, raw=raw, **kw)
    if modality:
        vol.meta["modality"] = modality
        if modality == "CT":
            vol.meta.setdefault("units", "HU")
    _check(cancelled)
    if labels_path:
        _note(progress, 0.3, f"Reading the labels {os.path.basename(labels_path)}")
        labels = readers.read_labels(labels_path, like=vol)
        _check(cancelled)
    ids = None
    if labels is not None:
        lab = np.asarray(labels)
        if lab.size and (int(lab.min()) < 0 or int(lab.max()) > readers.MAX_LABEL_ID):
            raise FabricaError(f"label ids must lie in 0 .. {readers.MAX_LABEL_ID} (found {int(lab.min())} .. "
                               f"{int(lab.max())})")
        ids = np.nonzero(np.bincount(lab.ravel().astype(np.int64), minlength=1))[0] if lab.size else None
    t1 = time.perf_counter()
    name = name or default_name(path)
    vdb_file = os.path.join(directory, _cache_name(path, name, {"fmt": fmt, "series": series_uid, "frame": frame,
                                                                "labels": labels_path, "t": time.time_ns()}))
    vox = int(np.prod(vol.array.shape))
    _note(progress, 0.4, f"Writing the OpenVDB cache ({vox / 1e6:.0f} M voxels)")
    try:
        dens, labels_written = vdb_io.write_vdb(vdb_file, vol, labels)
        # the first render needs no read-back: the cache holds what the file holds
        readback.seed(vdb_file, dens, vol.affine, vol.meta, labels_written)
        del dens, labels_written
    except BaseException:
        readback.forget(vdb_file)
        if os.path.exists(vdb_file):
            try:
                os.unlink(vdb_file)
            except OSError:  # never let the clean-up hide the real error
                pass
        raise
    _check(cancelled, vdb_file)
    t2 = time.perf_counter()
    _note(progress, 0.95, "Creating the volume object")
    prep = Prepared(name, vdb_file, dict(vol.meta), labels is not None, ids, list(vol.warnings),
                    {"read": t1 - t0, "write_vdb": t2 - t1})
    del vol, labels
    from . import memory
    memory.trim()  # the reader's array and OpenVDB's grid were freed: give their pages back
    return prep


def create(context, prep: Prepared, *, scale=DEFAULT_SCALE, preset="AUTO", collection=None):
    """The Blender side of an import: Volume datablock, object, TF material, label list. Any failure removes what
    it made and the .vdb. Returns (object, warnings)."""
    import bpy
    t2 = time.perf_counter()
    created = []
    materials_before = set(bpy.data.materials)
    vdb_file, name, meta = prep.vdb_file, prep.name, prep.meta
    try:
        vd = bpy.data.volumes.new(name)
        created.append(vd)
        vd.filepath = bpy.path.relpath(vdb_file) if bpy.data.filepath else vdb_file
        if not vd.grids.load():
            raise FabricaError(f"Blender could not load the written grid: {vd.grids.error_message}")
        for k in ("modality", "units", "format", "source", "description"):
            if k in meta:
                vd["fabrica_" + k] = str(meta[k])
        vd["fabrica_value_min"] = float(meta["value_min"])
        vd["fabrica_value_max"] = float(meta["value_max"])
        vd["fabrica_dims"] = [int(v) for v in meta["dims"]]
        vd["fabrica_spacing"] = [float(v) for v in meta["spacing"]]
        vd["fabrica_has_labels"] = prep.has_labels
        obj = bpy.data.objects.new(name, vd)
        created.insert(0, obj)
        for k in ("modality", "units", "source"):
            if k in meta:
                obj["fabrica_" + k] = str(meta[k])
        obj.scale = (scale, scale, scale)
        key = preset if preset not in ("AUTO", "", None) else tf.preset_for_modality(meta.get("modality"))
        tf.ensure_material(vd, key, meta["value_min"], meta["value_max"])
        vd.fabrica.preset = key  # sets the ramp and the window through the update callback
        if prep.labels_ids is not None:
            fill_label_list(vd, prep.labels_ids)
        coll = collection or context.collection or context.scene.collection
        coll.objects.link(obj)
        t3 = time.perf_counter()
    except BaseException:
        created += [m for m in bpy.data.materials if m not in materials_before]  # the TF material(s) made here
        for idb in created:
            try:
                if isinstance(idb, bpy.types.Object):
                    bpy.data.objects.remove(idb)
                elif isinstance(idb, bpy.types.Volume):
                    bpy.data.volumes.remove(idb)
                elif isinstance(idb, bpy.types.Material):
                    bpy.data.materials.remove(idb)
            except ReferenceError:
                pass
        readback.forget(vdb_file)
        try:
            if os.path.exists(vdb_file):
                os.unlink(vdb_file)
        except OSError:  # never let the clean-up hide the real error
            pass
        raise
    sec = dict(prep.seconds, create_object=t3 - t2)
    timings.clear()
    timings.update(sec, total=sum(sec.values()))
    return obj, list(prep.warnings)


def check_options(scale, preset):
    if not (np.isfinite(scale) and 1e-9 < scale < 1e9):
        raise FabricaError(f"the unit scale {scale} is not usable: give a positive Blender-units-per-mm factor")
    if preset not in ("AUTO", "", None) and preset not in tf.PRESETS:
        raise FabricaError(f"unknown transfer-function preset '{preset}' (choose from AUTO, {', '.join(tf.PRESETS)})")


def import_volume(context, path, *, fmt=None, series_uid=None, frame=None, raw=None, spacing=None,
                  scale=DEFAULT_SCALE, labels_path=None, name=None, preset="AUTO", modality=None,
                  directory=None, collection=None, progress=None):
    """Import a scan (synchronously: scripts, batch, the operator without a window). Returns (object, warnings).
    Raises FabricaError (and leaves nothing behind) on failure. ``progress(fraction, text)``: optional; the
    window manager's progress bar is used when there is a window."""
    check_options(scale, preset)
    wm = getattr(context, "window_manager", None)
    bar = wm is not None and getattr(context, "window", None) is not None
    if bar:
        wm.progress_begin(0, 100)

    def note(f, text):
        if bar:
            wm.progress_update(int(100 * f))
        if progress is not None:
            progress(f, text)
    try:
        prep = prepare(path, directory=directory or cache_dir(), fmt=fmt, series_uid=series_uid, frame=frame,
                       raw=raw, spacing=spacing, labels_path=labels_path, name=name, modality=modality,
                       progress=note)
        return create(context, prep, scale=scale, preset=preset, collection=collection)
    finally:
        if bar:
            wm.progress_end()


class ImportJob:
    """``prepare`` in a worker thread (the reader and OpenVDB's writer release the GIL for their heavy parts), so a
    big import leaves Blender's window responsive, shows progress and can be cancelled between its steps. The
    main thread polls ``done``/``fraction``/``text`` and then calls ``create`` with ``prepared`` (bpy only there)."""

    def __init__(self, path, directory, **kw):
        import threading
        self.fraction, self.text = 0.0, "Starting"
        self.prepared, self.error, self.done = None, None, False
        self._cancel = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(path, directory, kw), daemon=True,
                                        name="fabrica-import")

    def _progress(self, f, text):
        self.fraction, self.text = f, text

    def _run(self, path, directory, kw):
        try:
            self.prepared = prepare(path, directory=directory, progress=self._progress,
                                    cancelled=self._cancel.is_set, **kw)
        except BaseException as e:  # noqa: BLE001 - handed to the main thread
            self.error = e
        finally:
            self.done = True

    def start(self):
        self._thread.start()
        return self

    def cancel(self):
        self._cancel.set()

    def wait(self, timeout=None):
        self._thread.join(timeout)
        return self.done
