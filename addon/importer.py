"""Import a scan as an OpenVDB-backed Blender Volume object, transactionally.

``import_volume(...)`` reads the file (addon/readers), converts it to the arrays of its .vdb cache, then creates the
Volume datablock, object and TF material, which render from those arrays at once; the .vdb is written in the
background (addon/cache_writer.py, docs/import.md) and the datablock points at it once it is complete. Any failure
removes everything it created and raises a FabricaError with the reason; nothing half-made stays behind.

Caches: the .vdb's name is a hash of the source (absolute path, modification time, size; the label file's too)
and of every option that changes its content, so importing the same source with the same options again reuses
the file (read back instead of re-read and re-written). The import's options are kept on the datablock
(``fabrica_import``), so ``reimport`` can rebuild a missing cache from the source and point the datablock at it,
keeping the user's TF, window and settings. Unused caches are removed by addon/caches.clean.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
import time
from dataclasses import dataclass, field

import numpy as np

from . import cache_writer, caches, colour, readback, readers, tf, vdb_io, vdb_write
from .errors import FabricaError

DEFAULT_SCALE = 0.01  # Blender units per millimetre: a 200 mm head is 2 units, like the default cube


def _package():
    return __package__.rsplit(".", 1)[0]


# where caches go (addon/caches.py owns them; these names stay for scripts and the operators)
user_cache_dir = caches.user_cache_dir
cache_dir = caches.cache_dir


def _stat(path):
    try:
        st = os.stat(path)
    except (OSError, TypeError):
        return None
    if os.path.isdir(path):  # a DICOM / TIFF folder: its files' names, sizes and times
        try:
            ents = sorted((e.name, e.stat().st_mtime_ns, e.stat().st_size) for e in os.scandir(path) if e.is_file())
        except OSError:
            ents = []
        return hashlib.sha1(repr(ents).encode()).hexdigest()
    return (st.st_mtime_ns, st.st_size)


def _cache_name(path, name, opts):
    """``<name>-<hash>.vdb``: the hash of the source's identity and every option that changes the content."""
    lab, tab = opts.get("labels"), opts.get("labels_table")
    tab = tab and (os.path.abspath(tab) if os.path.exists(tab) else str(tab))  # a file, or a built-in table's name
    key = (os.path.abspath(path), _stat(path), lab and os.path.abspath(lab), lab and _stat(lab),
           sorted((k, repr(v)) for k, v in opts.items()), vdb_write.FORMAT_VERSION) + ((tab, _stat(tab)) if tab else ())
    h = hashlib.sha1(repr(key).encode()).hexdigest()[:12]
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)[:48]
    return f"{safe}-{h}.vdb"


def _options(path, fmt, series_uid, frame, raw, spacing, labels_path, name, modality, labels_table=None,
             reduce=None):
    """The import's options as plain JSON-able values (stored on the datablock for a re-import)."""
    out = {"path": os.path.abspath(path), "fmt": fmt, "series_uid": series_uid, "frame": frame,
           "raw": dataclasses.asdict(raw) if raw is not None else None,
           "spacing": list(spacing) if spacing is not None else None,
           "labels_path": os.path.abspath(labels_path) if labels_path else None, "name": name,
           "modality": modality, "labels_table": _table_ref(labels_table)}
    out.update(_reduce_json(reduce))
    return out


def _reduce_json(reduce):
    """The crop / downsampling options as JSON-able values (only those given: older caches keep their names)."""
    out = {}
    for k in REDUCE_OPTIONS:
        v = (reduce or {}).get(k)
        if v is not None:
            out[k] = _jsonable(v)
    return out


def _jsonable(v):
    if isinstance(v, (str, bool, type(None))):
        return v
    if isinstance(v, (int, float, np.integer, np.floating)):
        return v.item() if hasattr(v, "item") else v
    return [_jsonable(x) for x in v]


def _table_ref(table):
    if not table:
        return None
    return os.path.abspath(table) if os.path.exists(str(table)) else str(table)


def frame_camera(context, obj, direction=(0.3, 1.0, -0.2), distance=2.6):
    """Point the scene camera (created if there is none) at a volume object, from the patient's front
    (LPS: anterior is -y, so the camera sits at -y looking along +y), a little from the left and above."""
    import bpy
    from mathutils import Vector
    context.view_layer.update()
    corners = [obj.matrix_world @ Vector(c) for c in _local_box(obj)]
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


def _local_box(obj):
    """A volume's box in object space: for Fabrica's, the voxel box of its arrays (Blender has no grid to bound
    while the cache is being written); else Blender's bounds."""
    va = None
    if obj.type == "VOLUME" and readback.is_fabrica(obj.data):
        try:
            va = readback.read_volume(obj.data)
        except FabricaError:
            va = None
    if va is None:
        return [tuple(c) for c in obj.bound_box]
    nz, ny, nx = va.array.shape
    idx = np.array([[i, j, k, 1.0] for i in (-0.5, nx - 0.5) for j in (-0.5, ny - 0.5) for k in (-0.5, nz - 0.5)])
    return [tuple(c) for c in (va.grid_affine @ idx.T).T[:, :3]]


def set_up_scene(context, obj):
    """What File > Import does after an import (and ``api.import_volume`` by default): the scene renders with
    Fabrica and its camera (made if there is none) looks at the volume, so F12 shows it."""
    context.scene.render.engine = "FABRICA"
    return frame_camera(context, obj)


# the value range of a CT in Hounsfield units: air (-1000, or the scanner's padding down to -3024/-3071)
# below, bone / contrast (>= +200) above; anything else (MR intensities, probability maps, uint8 templates) is MR
CT_MIN_RANGE = (-4096.0, -500.0)
CT_MAX_AT_LEAST = 200.0
GUESSED_FORMATS = ("nifti", "nrrd")


def guess_modality(meta):
    """The modality of a NIfTI / NRRD scan whose header does not name one (modality 'OT'): 'CT' when its values
    lie in a Hounsfield range (minimum in CT_MIN_RANGE, maximum >= CT_MAX_AT_LEAST), else 'MR'. Other formats
    and scans whose header names a modality keep theirs. Returns (modality, guessed)."""
    m = str(meta.get("modality") or "OT").upper()
    if m not in ("OT", "") or meta.get("format") not in GUESSED_FORMATS:
        return m, False
    lo, hi = float(meta.get("value_min", 0.0)), float(meta.get("value_max", 0.0))
    ct = CT_MIN_RANGE[0] <= lo <= CT_MIN_RANGE[1] and hi >= CT_MAX_AT_LEAST
    return ("CT" if ct else "MR"), True


def fill_label_list(vol_data, present, structures=None):
    """One entry per label id present (0 = no structure is left out) in the volume's label list. ``structures``
    (the segmentation's entries: id, name, colour, voxels, rank) names them and turns their own colour on; a
    structure without a colour in the file gets one from a fixed palette (``segments.palette``)."""
    present = np.asarray(present, np.int64)
    lst = vol_data.fabrica.labels
    lst.clear()
    by_id = {int(e["id"]): e for e in (structures or ())}
    for n, i in enumerate(present[present > 0]):
        e = lst.add()
        e.label_id = int(i)
        s = by_id.get(int(i))
        if s is None:
            e.name = f"Label {int(i)}"
            continue
        e.name = str(s["name"])
        # file colours are display sRGB (what Slicer / ITK-SNAP / a PACS viewer shows); the property is scene-linear
        e.color = (tuple(float(v) for v in colour.display_to_working(s["color"])) if s.get("color") is not None
                   else palette(int(i)))
        e.use_color = bool(structures_coloured(structures))
        e.voxels = int(s.get("voxels", 0))
        e.priority = int(s.get("rank", 0))


def structures_coloured(structures):
    """Whether the import turns the structures' own colours on: a file that names or colours them (a
    .seg.nrrd, a class table, DICOM SEG / RTSTRUCT); a bare label map keeps the transfer function's colours."""
    return any(s.get("color") is not None or not str(s.get("name", "")).startswith("Label ") for s in structures)


def palette(i):
    """A fixed colour for label id ``i`` (golden-angle hues, soft saturation): neighbours differ."""
    import colorsys
    h = (i * 0.618033988749895) % 1.0
    return colorsys.hsv_to_rgb(h, 0.55, 0.9)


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
    reused: bool = False    # the .vdb existed (same source, same options): not written, never removed on failure
    pending: bool = False   # the .vdb is not (yet) on disk: the datablock waits for it (cache_writer)
    write: dict = None      # what ``create`` hands to the background write (cache_writer.start), or None
    options: dict = field(default_factory=dict)  # the import's options (``fabrica_import`` on the datablock)
    structures: list = field(default_factory=list)  # the segmentation's entries (names, colours, voxels, rank)


def _note(progress, fraction, text):
    if progress is not None:
        progress(float(fraction), text)


def _discard(vdb_file):
    readback.forget(vdb_file)
    caches.pending.discard(vdb_file)
    caches.written.discard(vdb_file)
    for f in (vdb_file, segments_file(vdb_file)):
        try:
            if os.path.exists(f):
                os.unlink(f)
        except OSError:  # never let the clean-up hide the real error
            pass


def _reuse(vdb_file, name, opts, t0):
    """A Prepared from an existing cache of the same source and options (None if it cannot be read), or from
    the arrays of the same cache whose background write is running (the new datablock waits for it too)."""
    va = readback.pending(vdb_file)
    if va is not None and cache_writer.busy(vdb_file):
        ids = None
        if va.labels is not None and va.labels.size:
            ids = np.nonzero(np.bincount(va.labels.ravel().astype(np.int64), minlength=1))[0]
        structures = read_segments(vdb_file)[0] if opts.get("labels_path") else []
        return Prepared(name, vdb_file, dict(va.meta), va.labels is not None, ids,
                        list(cache_writer.job(vdb_file).warnings), {"read": 0.0, "reuse_vdb": time.perf_counter() - t0},
                        reused=True, pending=True, options=opts, structures=structures)
    if not os.path.isfile(vdb_file):
        return None
    try:
        va = readback.read_cached(vdb_file)
    except Exception:  # noqa: BLE001 - a damaged or foreign file: write it again
        return None
    if not va.meta or "value_min" not in va.meta or va.meta.get("foreign"):
        return None
    ids = None
    if va.labels is not None and va.labels.size:
        ids = np.nonzero(np.bincount(va.labels.ravel().astype(np.int64), minlength=1))[0]
    warnings = list(vdb_io.read_warnings(vdb_file))
    structures = []
    if opts.get("labels_path"):
        side = segments_file(vdb_file)
        if not os.path.isfile(side):
            return None  # written before segment tables: write it again
        structures, _i, _o = read_segments(vdb_file)
    return Prepared(name, vdb_file, dict(va.meta), va.labels is not None, ids, warnings,
                    {"read": 0.0, "reuse_vdb": time.perf_counter() - t0}, reused=True, options=opts,
                    structures=structures)


def segments_file(vdb_file):
    """The segment table + overlap voxels beside a .vdb (docs/segmentations.md)."""
    return str(vdb_file) + ".segments.npz"


def write_segments(vdb_file, st):
    side = segments_file(vdb_file)
    fd, tmp = tempfile.mkstemp(suffix=".npz.tmp", dir=os.path.dirname(os.path.abspath(side)))
    os.close(fd)
    try:
        with open(tmp, "wb") as f:
            np.savez(f, table=np.array(json.dumps(st.entries)), overlap_index=st.overlap_index,
                     overlap_ids=st.overlap_ids)
        os.replace(tmp, side)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return side


def read_segments(vdb_file):
    """(entries, overlap_index, overlap_ids) from the file beside ``vdb_file`` ([] and empty arrays if none)."""
    side = segments_file(vdb_file)
    if not os.path.isfile(side):
        return [], np.zeros(0, np.int64), np.zeros((0, 1), np.uint16)
    try:
        with np.load(side, allow_pickle=False) as z:
            return json.loads(str(z["table"])), z["overlap_index"].astype(np.int64), z["overlap_ids"]
    except Exception as e:  # noqa: BLE001 - a damaged file
        raise FabricaError(f"cannot read the segment table '{side}': {type(e).__name__}: {e}") from None


def _check(cancelled, vdb_file=None):
    if cancelled is not None and cancelled():
        if vdb_file:
            _discard(vdb_file)
        raise ImportCancelled("import cancelled: nothing was created")


DEFAULT_MAX_TEXTURE = 2048  # GL_MAX_3D_TEXTURE_SIZE of current GPUs when the caller does not say
REDUCE_OPTIONS = ("crop", "crop_mm", "downsample")


class TooLarge(FabricaError):
    """An import refused before reading: the estimate (``estimate``, memory.Estimate) exceeds the RAM or GPU
    limit; ``suggested``: the smallest downsampling factor that fits (None if none does)."""

    def __init__(self, text, estimate=None, suggested=None):
        super().__init__(text)
        self.estimate, self.suggested = estimate, suggested


def plan(path, *, fmt=None, series_uid=None, frame=None, raw=None, spacing=None, labels=False, crop=None,
         crop_mm=None, downsample=None, check_memory=True, max_texture=DEFAULT_MAX_TEXTURE):
    """Before reading: the header (readers.slabs.header), the reduction asked for (crop / downsample; "auto":
    the suggested factor when the scan does not fit, else none) and the estimate (memory.estimate). Raises
    TooLarge with the numbers (needed vs available, GB) and a suggested factor when ``check_memory`` and the
    import does not fit. Returns (header, Reduction or None, Estimate); (None, None, None) when the header cannot
    be read without the pixel data and nothing was asked (the reader then reads as always)."""
    from . import memory
    from .readers import slabs
    max_texture = int(max_texture or DEFAULT_MAX_TEXTURE)
    auto = isinstance(downsample, str)
    if auto and downsample.strip().lower() != "auto":
        raise FabricaError(f"downsample must be an integer factor, three (fx, fy, fz) or 'auto', got {downsample!r}")
    asked = crop is not None or crop_mm is not None or (downsample not in (None, 1, (1, 1, 1)) and not auto)
    try:
        head = slabs.header(path, fmt=fmt, series_uid=series_uid, frame=frame, raw=raw, spacing=spacing)
    except FabricaError:
        if asked or auto:
            raise
        return None, None, None  # the reader says what is wrong (or reads what the header read could not)
    where = f"'{head.path}'"
    red = slabs.reduction(head.shape, crop, crop_mm, None if auto else downsample, head.affine, where)
    box_shape = slabs.Reduction(red.box).out_shape() if red is not None else head.shape
    kw = dict(slabs=head.slabs, labels=labels, max_texture=max_texture, rescaled=bool(head.extra.get("rescaled")))
    slab = memory.slab_size(head.shape, head.dtype, box_shape, red.factor[2] if red else 1, slabs.SLAB_BYTES)
    est = memory.estimate(head.shape, head.dtype, red.out_shape() if red else None, reduced=red is not None,
                          downsampled=red is not None and tuple(red.factor) != (1, 1, 1), slab_bytes=slab, **kw)
    if est.fits or not check_memory and not auto:
        return head, red, est
    f, fit = memory.suggest_factor(head.shape, head.dtype, box_shape, slab_bytes=slabs.SLAB_BYTES, **kw)
    if auto and f is not None:
        box = red.box if red is not None else slabs.Reduction(((0, head.shape[2]), (0, head.shape[1]),
                                                              (0, head.shape[0]))).box
        red = slabs.Reduction(box, (f, f, f))
        red = None if red.is_identity(head.shape) else red
        return head, red, fit
    if not check_memory:
        return head, red, est
    nz, ny, nx = head.shape
    what = "RAM" if not est.fits_ram else "GPU memory"
    if est.fits_ram and max(est.shape) > max_texture:
        what = f"the GPU's 3D texture limit ({max_texture} voxels per axis)"
    need = (f"needs about {memory.gb(est.ram)} of RAM, but {memory.gb(est.ram_limit)} are available "
            f"({est.ram_source})"
            if not est.fits_ram else f"needs {memory.gb(est.gpu)} of GPU memory ({memory.gb(est.gpu_limit)}, "
                                     f"{est.gpu_source}), at most {max_texture} voxels per axis")
    if f is not None:
        fz, fy, fx = fit.shape
        hint = (f"; downsample by {f} ({fx} x {fy} x {fz} voxels, about {memory.gb(fit.ram)}) or crop to a box "
                "(the import's Downsample / Crop options; scripts: downsample=, crop=, crop_mm=)")
    else:
        hint = "; even downsampled by 64 it does not fit: crop to a smaller box"
    raise TooLarge(f"{where}: {nx} x {ny} x {nz} {np.dtype(head.dtype)} voxels do not fit {what}: the import "
                   f"{need}{hint}", est, f)


def estimate_text(path, **kw):
    """One line for the import dialog: the estimate (or why it cannot be made), what fits."""
    try:
        head, red, est = plan(path, check_memory=False, **kw)
    except FabricaError as e:
        return str(e), None, None
    if head is None:
        return "", None, None
    from . import memory
    if est.fits:
        return f"Fits: {est.summary()}", est, None
    from .readers import slabs
    f, _fit = memory.suggest_factor(head.shape, head.dtype, slabs.Reduction(red.box).out_shape() if red else None,
                                    slabs=head.slabs, labels=kw.get("labels", False),
                                    rescaled=bool(head.extra.get("rescaled")),
                                    max_texture=kw.get("max_texture", DEFAULT_MAX_TEXTURE),
                                    slab_bytes=slabs.SLAB_BYTES)
    return f"Does not fit: {est.summary()}", est, f


def prepare(path, *, directory, fmt=None, series_uid=None, frame=None, raw=None, spacing=None, labels_path=None,
            name=None, modality=None, progress=None, cancelled=None, labels_table=None, crop=None, crop_mm=None,
            downsample=None, check_memory=True, max_texture=None) -> Prepared:
    """Read the scan (and labels), convert it to what its .vdb in ``directory`` will hold and seed the read-back
    cache with it (``Prepared.write``: ``create`` starts the background write). No bpy: it may run in a worker
    thread. ``progress(fraction, text)`` is told of each step; ``cancelled()`` is polled between steps. Raises
    FabricaError / ImportCancelled, leaving no file. The same source with the same options reuses its existing
    .vdb, or the running write of it (``Prepared.reused``).
    Large scans (docs/large-scans.md): ``crop`` (voxel index box ((i0, i1), (j0, j1), (k0, k1))), ``crop_mm``
    (a box in LPS mm), ``downsample`` (an integer factor, (fx, fy, fz), or "auto": the smallest factor that fits
    when the scan does not) are applied while reading; before reading, the memory the import needs is estimated
    from the header and, with ``check_memory``, an import that does not fit is refused (``TooLarge``, with the
    numbers and a suggested factor). ``max_texture``: the GPU's 3D texture size limit (default 2048)."""
    t0 = time.perf_counter()
    name = name or default_name(path)
    reduce = {"crop": crop, "crop_mm": crop_mm, "downsample": downsample}
    opts = _options(path, fmt, series_uid, frame, raw, spacing, labels_path, name, modality, labels_table, reduce)
    cache_opts = {"fmt": fmt, "series": series_uid, "frame": frame, "labels": labels_path, "raw": opts["raw"],
                  "spacing": opts["spacing"], "modality": modality}
    if labels_table:
        cache_opts["labels_table"] = opts["labels_table"]
    cache_opts.update(_reduce_json(reduce))  # (none given: the same names as before)
    reduce.update(check_memory=bool(check_memory), max_texture=int(max_texture or DEFAULT_MAX_TEXTURE))
    vdb_file = os.path.join(directory, _cache_name(path, name, cache_opts))
    caches.pending.add(vdb_file)  # an import owns it until create attaches it: never cleaned meanwhile
    try:
        _note(progress, 0.0, f"Looking for a cache of {os.path.basename(os.path.normpath(path))}")
        prep = _reuse(vdb_file, name, opts, t0)
        if prep is not None:
            _check(cancelled)
            _note(progress, 0.95, "Creating the volume object (the cache of this source was reused)")
            return prep
        return _prepare(path, vdb_file, opts, t0, fmt=fmt, series_uid=series_uid, frame=frame, raw=raw,
                        spacing=spacing, labels_path=labels_path, name=name, modality=modality,
                        progress=progress, cancelled=cancelled, labels_table=labels_table, reduce=reduce)
    except BaseException:
        caches.pending.discard(vdb_file)
        raise


def _prepare(path, vdb_file, opts, t0, *, fmt, series_uid, frame, raw, spacing, labels_path, name, modality,
             progress, cancelled, labels_table=None, reduce=None):
    kw = {}
    if spacing is not None:
        kw["spacing"] = spacing
    labels = None
    _note(progress, 0.0, f"Reading {os.path.basename(os.path.normpath(path))}")
    reduce = reduce or {}
    try:
        head, red, _est = plan(path, fmt=fmt, series_uid=series_uid, frame=frame, raw=raw, spacing=spacing,
                               labels=labels_path is not None, **reduce)
    except FabricaError:
        _check(cancelled)
        raise
    whole_vdb = labels_path is None and (fmt or readers.detect_format(path)) == "vdb"
    if whole_vdb and red is None:
        vol, labels = readers.read_vdb_with_labels(path)  # a Fabrica VDB carries its label grid along
    else:
        try:
            def read_whole():
                return readers.read_volume(path, fmt=fmt, series_uid=series_uid, frame=frame, raw=raw,
                                           progress=lambda f, t: _note(progress, 0.35 * f, t), cancelled=cancelled,
                                           header=head, **kw)
            if red is None:
                vol = read_whole()
            else:
                if whole_vdb and readers.read_vdb_with_labels(path)[1] is not None:
                    raise FabricaError(f"'{path}' carries a label grid, which cannot be cropped or downsampled "
                                       "with it; import it whole, or its source scan with the crop / downsampling")
                from .readers import slabs
                vol = slabs.read_reduced(head, red, progress=lambda f, t: _note(progress, 0.35 * f, t),
                                         cancelled=cancelled, read_whole=read_whole)
        except FabricaError:
            _check(cancelled)  # a reader stopped by Esc: a cancel, not an error
            raise
    if modality:
        vol.meta["modality"] = modality
        if modality == "CT":
            vol.meta.setdefault("units", "HU")
    _check(cancelled)
    st = None
    if labels_path:
        _note(progress, 0.3, f"Reading the segmentation {os.path.basename(labels_path)}")
        from .readers import segmentation
        seg = segmentation.read_segmentation(labels_path, like=vol, table=labels_table)
        _check(cancelled)
        seg = segmentation.resample(seg, vol)
        st = segmentation.structures(seg, vol.array.shape)
        del seg
        labels = st.labels.astype(np.int32)
        vol.warnings = list(vol.warnings) + list(st.warnings)
        _check(cancelled)
    ids = None
    if labels is not None:
        lab = np.asarray(labels)
        if lab.size and (int(lab.min()) < 0 or int(lab.max()) > readers.MAX_LABEL_ID):
            raise FabricaError(f"label ids must lie in 0 .. {readers.MAX_LABEL_ID} (found {int(lab.min())} .. "
                               f"{int(lab.max())})")
        ids = np.nonzero(np.bincount(lab.ravel().astype(np.int64), minlength=1))[0] if lab.size else None
    t1 = time.perf_counter()
    vox = int(np.prod(vol.array.shape))
    _note(progress, 0.4, f"Converting {vox / 1e6:.0f} M voxels (the cache is written in the background)")
    try:
        dens, labels_written = vdb_io.cache_arrays(vol, labels)
        if st is not None:  # small (the table, the overlap voxels), and the first frame needs it
            write_segments(vdb_file, st)
        # the volume renders from these arrays while the cache is written (cache_writer), then from the cache
        known = (vol.meta["value_min"], vol.meta["value_max"]) if "value_max" in vol.meta else None
        va = readback.seed_pending(vdb_file, dens, vol.affine, vol.meta, labels_written, value_range=known)
        del dens, labels_written
    except BaseException:
        _discard(vdb_file)
        raise
    _check(cancelled, vdb_file)
    t2 = time.perf_counter()
    _note(progress, 0.95, "Creating the volume object")
    prep = Prepared(name, vdb_file, dict(vol.meta), labels is not None, ids, list(vol.warnings),
                    {"read": t1 - t0, "convert": t2 - t1}, options=opts,
                    structures=list(st.entries) if st is not None else [], pending=True,
                    write={"dens": va.array, "labels": va.labels, "affine": va.grid_affine, "meta": va.meta,
                           "dims": vol.shape_xyz, "warnings": [str(w) for w in vol.warnings]})
    del vol, labels
    from . import memory
    memory.trim()  # the reader's array and OpenVDB's grid were freed: give their pages back
    return prep


def create(context, prep: Prepared, *, scale=DEFAULT_SCALE, preset="AUTO", collection=None):
    """The Blender side of an import: Volume datablock, object, TF material, label list, then the background
    write of the cache (the datablock waits for it: ``fabrica_cache_pending``). Any failure removes what it made
    and writes nothing. Returns (object, warnings)."""
    import bpy
    t2 = time.perf_counter()
    created = []
    materials_before = set(bpy.data.materials)
    vdb_file, name, meta = prep.vdb_file, prep.name, dict(prep.meta)
    modality, guessed = guess_modality(meta)
    if guessed:  # a NIfTI / NRRD without a modality: from its value range (the preset follows)
        meta["modality"] = modality
        meta["units"] = "HU" if modality == "CT" else meta.get("units", "")
    try:
        vd = bpy.data.volumes.new(name)
        created.append(vd)
        if prep.pending:  # no path until the cache is complete (cache_writer.land): never a half file
            vd[readback.PENDING_PROP] = vdb_file
        else:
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
        if guessed:
            vd["fabrica_modality_guessed"] = True
        if prep.options:
            vd["fabrica_import"] = json.dumps(prep.options)  # for a re-import (a missing cache)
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
            fill_label_list(vd, prep.labels_ids, prep.structures)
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
        if prep.reused:  # another datablock may use it: keep the file
            caches.pending.discard(vdb_file)
        else:
            _discard(vdb_file)
        raise
    readback.own(vdb_file, vd)
    if prep.write is not None:  # the volume is made: write its cache in the background
        caches.written.add(vdb_file)  # this session's file: clean may remove it once nothing uses it
        cache_writer.start(vdb_file, name=name, **prep.write)
        prep.write = None
    caches.pending.discard(vdb_file)  # the datablock uses it now (its path, or the cache it waits for)
    sec = dict(prep.seconds, create_object=t3 - t2)
    # the phases' seconds on the datablock (Custom Properties; scripts and the bench read them)
    obj.data["fabrica_import_seconds"] = dict({k: float(v) for k, v in sec.items()}, total=float(sum(sec.values())))
    return obj, list(prep.warnings)


def check_options(scale, preset):
    if not (np.isfinite(scale) and 1e-9 < scale < 1e9):
        raise FabricaError(f"the unit scale {scale} is not usable: give a positive Blender-units-per-mm factor")
    if preset not in ("AUTO", "", None) and preset not in tf.PRESETS:
        raise FabricaError(f"unknown transfer-function preset '{preset}' (choose from AUTO, {', '.join(tf.PRESETS)})")


def import_volume(context, path, *, fmt=None, series_uid=None, frame=None, raw=None, spacing=None,
                  scale=DEFAULT_SCALE, labels_path=None, name=None, preset="AUTO", modality=None,
                  directory=None, collection=None, progress=None, labels_table=None, setup_scene=False,
                  crop=None, crop_mm=None, downsample=None, check_memory=True, max_texture=None):
    """Import a scan (synchronously: scripts, batch, the operator without a window). Returns (object, warnings).
    Raises FabricaError (and leaves nothing behind) on failure. ``progress(fraction, text)``: optional; the
    window manager's progress bar is used when there is a window. ``setup_scene``: also what the operator does
    after an import (``set_up_scene``: the Fabrica engine, the camera framed)."""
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
                       labels_table=labels_table, crop=crop, crop_mm=crop_mm, downsample=downsample,
                       check_memory=check_memory, max_texture=max_texture,
                       progress=note)
        obj, warnings = create(context, prep, scale=scale, preset=preset, collection=collection)
        if setup_scene:
            set_up_scene(context, obj)
        return obj, warnings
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


def stored_options(vol_data):
    """The import options kept on a volume datablock (older imports: the source path and format only)."""
    raw = vol_data.get("fabrica_import")
    if raw:
        try:
            return json.loads(raw)
        except ValueError:
            pass
    src = vol_data.get("fabrica_source")
    if not src:
        return None
    fmt = vol_data.get("fabrica_format") or None
    return {"path": str(src), "fmt": None if fmt in (None, "", "raw") else str(fmt), "name": vol_data.name}


def reimport(context, vol_data, directory=None, progress=None):
    """Rebuild a volume's cache from the source stored on the datablock with the stored options and point the
    datablock at it; the TF, window, mode, labels and every setting stay. Returns the warnings. Raises
    FabricaError naming the volume and the reason (nothing changes then)."""
    import bpy
    opts = stored_options(vol_data)
    if not opts:
        raise FabricaError(f"'{vol_data.name}' has no stored source to re-import from (it was not imported by "
                           "Fabrica): import the scan again with File > Import > Medical Volume")
    src = opts["path"]
    if not os.path.exists(src):
        raise FabricaError(f"cannot re-import '{vol_data.name}': its source '{src}' is missing; put the scan back "
                           "there or import it again from where it is now")
    if opts.get("fmt") is None and str(vol_data.get("fabrica_format", "")) == "raw" and not opts.get("raw"):
        raise FabricaError(f"cannot re-import '{vol_data.name}': the raw file's layout was not stored; import "
                           f"'{src}' again with File > Import > Medical Volume")
    raw = readers.RawOptions(**{k: tuple(v) if isinstance(v, list) else v for k, v in opts["raw"].items()}) \
        if opts.get("raw") else None
    prep = prepare(src, directory=directory or cache_dir(), fmt=opts.get("fmt"), series_uid=opts.get("series_uid"),
                   frame=opts.get("frame"), raw=raw,
                   spacing=tuple(opts["spacing"]) if opts.get("spacing") else None,
                   labels_path=opts.get("labels_path"), name=opts.get("name") or vol_data.name,
                   labels_table=opts.get("labels_table"),
                   modality=opts.get("modality"), progress=progress,
                   **{k: opts[k] for k in REDUCE_OPTIONS if opts.get(k) is not None})
    old = vol_data.filepath
    try:
        if prep.pending:  # a repair: the user waits for the cache (in the background: the UI stays responsive)
            if prep.write is not None:
                caches.written.add(prep.vdb_file)
                cache_writer.start(prep.vdb_file, name=vol_data.name, **prep.write)
                prep.write = None
            cache_writer.wait([prep.vdb_file], progress=progress)
            j = cache_writer.job(prep.vdb_file)
            if j is not None and j.state != "done" and not os.path.isfile(prep.vdb_file):
                raise FabricaError(f"cannot write the cache of '{vol_data.name}': {j.error or j.state}")
        vol_data.filepath = bpy.path.relpath(prep.vdb_file) if bpy.data.filepath else prep.vdb_file
        vol_data.grids.unload()
        if not vol_data.grids.load():
            raise FabricaError(f"Blender could not load the re-imported grid of '{vol_data.name}': "
                               f"{vol_data.grids.error_message}")
        if readback.PENDING_PROP in vol_data:
            del vol_data[readback.PENDING_PROP]
        readback.landed(prep.vdb_file)
    except BaseException:
        vol_data.filepath = old
        if prep.reused:
            caches.pending.discard(prep.vdb_file)
        else:
            _discard(prep.vdb_file)
        raise
    caches.pending.discard(prep.vdb_file)
    meta = prep.meta
    vol_data["fabrica_value_min"] = float(meta["value_min"])
    vol_data["fabrica_value_max"] = float(meta["value_max"])
    vol_data["fabrica_dims"] = [int(v) for v in meta["dims"]]
    vol_data["fabrica_spacing"] = [float(v) for v in meta["spacing"]]
    vol_data["fabrica_import"] = json.dumps(prep.options)
    readback.own(prep.vdb_file, vol_data)
    vol_data.update_tag()
    return list(prep.warnings)


def use_foreign(vol_data, scene_frame=None):
    """Turn a foreign volume (no Fabrica metadata) on: read its float grid (FabricaError naming the volume and
    the reason if it cannot be, and the volume stays off), then give it a Fabrica TF over its value range in a
    material slot of its own (its first material, what Cycles/EEVEE shade it with, stays). A VDB that Fabrica
    wrote but Blender's own importer loaded gets the importer's metadata and becomes a Fabrica volume.
    Returns the value range."""
    fs = vol_data.fabrica
    was = fs.use_foreign
    fs.use_foreign = True
    try:
        va = readback.read_volume(vol_data, scene_frame)
        if va is None:
            raise FabricaError(f"'{vol_data.name}' shows no file at frame {scene_frame} (image sequence): go to a "
                               "frame of its sequence first")
    except FabricaError as e:
        fs.use_foreign = was
        raise FabricaError(f"Fabrica cannot draw '{vol_data.name}': {e}") from None
    meta = va.meta or {}
    lo, hi = float(va.array.min()), float(va.array.max())
    vol_data["fabrica_value_min"] = lo
    vol_data["fabrica_value_max"] = hi
    key = "LINEAR_GREY"
    if not meta.get("foreign"):  # written by Fabrica: the metadata the importer sets
        for k in ("modality", "units", "format", "source", "description"):
            if k in meta:
                vol_data["fabrica_" + k] = str(meta[k])
        vol_data["fabrica_dims"] = [int(v) for v in meta["dims"]]
        vol_data["fabrica_spacing"] = [float(v) for v in meta["spacing"]]
        vol_data["fabrica_has_labels"] = va.labels is not None
        key = tf.preset_for_modality(meta.get("modality"))
    if tf.find_material(vol_data) is None:  # a TF the user already edited (turned off and on again) stays
        tf.ensure_material(vol_data, key, lo, hi)
        vol_data.fabrica.preset = key  # the ramp and a window over the values (update callback)
    vol_data.update_tag()
    return lo, hi
