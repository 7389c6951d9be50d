"""DICOM series (a folder of single-frame image files) through pydicom.

Files are grouped by SeriesInstanceUID; slices are sorted along the slice normal (row cosine x column
cosine) by the dot product of ImagePositionPatient with it. The affine: i runs along the row cosine with the
column spacing (PixelSpacing[1]), j along the column cosine with the row spacing (PixelSpacing[0]), k is the
mean step between successive slice positions (which also covers a gantry tilt). RescaleSlope/Intercept are
applied. Missing slices, uneven spacing, mixed sizes / orientations and duplicate positions are refused.

Discovery: a folder with a DICOMDIR at its root is read through it (dicomdir.py); otherwise every file under it
(recursively) with the DICM magic or a .dcm name. Non-image objects (structured reports, presentation states, RT
plans / structure sets, key object notes, SEG) are skipped with a note (the volume's warnings). Multi-frame
(enhanced) files are read by dicom_multiframe.py: each of their stacks is listed like a series.

Pixel data: ``decode`` (one dataset or frame -> array; it picks the decoder for the transfer syntax: pydicom for
the native ones and RLE, the bundled imagecodecs plugin ``dicom_codecs`` for the JPEG family) and
``decode_series`` (a series' files on worker threads, with the import's progress and Esc). docs/dicom.md.
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import FabricaError
from . import dicom_multiframe, dicomdir
from . import dicom_codecs as codecs
from ._common import apply_scaling, as_native, check_path, finalized, io_failure, lib
from .dicom_geometry import fmt as _fmt, grey_images, image_size, numbers, plane_axes
from .dicom_geometry import stack_affine as _stack_affine
from .dicom_multiframe import is_multiframe as _is_multiframe

SKIP_NAMES = {"dicomdir"}


def is_dicom_file(path):
    """True if the file has the DICOM preamble magic ('DICM' at byte 128)."""
    try:
        with open(path, "rb") as f:
            f.seek(128)
            return f.read(4) == b"DICM"
    except OSError:
        return False


def _files(folder):
    out = []
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for n in sorted(files):
            if n.startswith(".") or n.lower() in SKIP_NAMES:
                continue
            out.append(os.path.join(root, n))
    return out


# objects that are not a scan volume: ignored with a note (SEG / RTSTRUCT are label sources, not scans)
NON_IMAGE_MODALITIES = {"SR": "structured report", "PR": "presentation state", "KO": "key object selection",
                        "RTPLAN": "RT plan", "RTSTRUCT": "RT structure set", "RTRECORD": "RT treatment record",
                        "SEG": "segmentation (import it as labels)", "REG": "registration", "DOC": "document",
                        "FID": "fiducials", "PLAN": "plan"}


def _non_image(ds):
    """None for a scan image, else what the object is (for the note)."""
    mod = str(ds.get("Modality", "") or "").upper()
    if mod in NON_IMAGE_MODALITIES:
        return NON_IMAGE_MODALITIES[mod]
    if "Rows" not in ds or "Columns" not in ds:
        sop = ds.get("SOPClassUID")
        name = getattr(sop, "name", "") or str(sop or "") or "object without pixel data"
        return name
    return None


def _scan(folder):
    """Read the headers of every DICOM image file under ``folder`` (through its DICOMDIR when it has one).

    Returns (list of (path, dataset), notes): the notes say what was ignored (non-image objects) or missing."""
    pydicom = lib("pydicom")
    errors_mod = lib("pydicom.errors", "pydicom")
    listing = dicomdir.read(folder)
    notes = list(listing.notes) if listing is not None else []
    indexed = listing is not None and listing.files is not None
    if indexed and not listing.files and not listing.missing:
        notes.append(f"'{listing.path}' lists no images; the folder was searched file by file instead")
        indexed = False
    files = listing.files if indexed else _files(folder)
    out, skipped = [], {}
    for f in files:
        force = indexed  # the DICOMDIR says it is DICOM (files on discs may lack the preamble)
        if not force and not is_dicom_file(f):
            if not f.lower().endswith(".dcm"):
                continue
            force = True  # an old file without preamble, named .dcm
        try:
            ds = pydicom.dcmread(f, stop_before_pixels=True, force=force)
        except (errors_mod.InvalidDicomError, OSError, ValueError, EOFError, KeyError, TypeError):
            continue
        except Exception:
            continue
        if getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", None) == "1.2.840.10008.1.3.10":
            continue  # a DICOMDIR under another name / in a sub-folder
        kind = _non_image(ds)
        if kind is not None:
            skipped[kind] = skipped.get(kind, 0) + 1
            continue
        out.append((f, ds))
    if skipped:
        n = sum(skipped.values())
        what = ", ".join(f"{c} {k}" for k, c in sorted(skipped.items()))
        notes.append(f"'{folder}': {n} non-image DICOM object{'s were' if n > 1 else ' was'} ignored ({what})")
    return out, notes


def _headers(folder):
    """Read the headers of every DICOM image file under ``folder``: list of (path, dataset)."""
    return _scan(folder)[0]


def _series(headers):
    """The importable entries of a folder: {key: entry}. A series of classic single-frame files is one entry
    keyed by its SeriesInstanceUID; the multi-frame (enhanced) files of a series give one entry per stack, keyed
    by the SeriesInstanceUID too, or by 'UID/stack ID' when there are several stacks ('UID/enhanced...' when the
    series also holds classic files). entry: {kind: 'classic' | 'multiframe' | 'error', items, series_uid,
    listing dict, [error]}."""
    by_uid = {}
    for f, ds in headers:
        by_uid.setdefault(str(ds.get("SeriesInstanceUID", "") or ""), []).append((f, ds))
    out = {}
    for uid, items in by_uid.items():
        classic = [(f, ds) for f, ds in items if not _is_multiframe(ds)]
        multi = [(f, ds) for f, ds in items if _is_multiframe(ds)]
        if classic:
            out[uid] = {"kind": "classic", "items": classic, "series_uid": uid, "listing": _describe(uid, classic)}
        if multi:
            prefix = uid + "/enhanced" if classic else uid
            try:
                for e in dicom_multiframe.describe(uid, multi, prefix):
                    out[e["uid"]] = {"kind": "multiframe", "items": multi, "series_uid": uid, "listing": e}
            except FabricaError as err:
                d = _describe(prefix, multi)
                d["series_uid"], d["error"] = uid, str(err)
                out[prefix] = {"kind": "error", "items": multi, "series_uid": uid, "listing": d, "error": str(err)}
    return out


def _describe(uid, items):
    ds = items[0][1]
    try:
        number = int(ds.get("SeriesNumber")) if ds.get("SeriesNumber") not in (None, "") else None
    except (TypeError, ValueError):
        number = None
    return {"uid": uid, "series_uid": str(ds.get("SeriesInstanceUID", "") or ""),
            "description": str(ds.get("SeriesDescription", "") or ""),
            "modality": str(ds.get("Modality", "") or "OT"), "n_slices": len(items), "n_frames": 1,
            "series_number": number}


def _listing(entries):
    out = []
    for e in entries.values():
        d = dict(e["listing"])
        d.setdefault("series_number", _describe(d["uid"], e["items"])["series_number"])
        d.pop("files", None)
        if d.get("stack") is None:
            d.pop("stack", None)
        out.append(d)
    out.sort(key=lambda s: (s["series_number"] is None, s["series_number"] or 0, s["description"], s["uid"]))
    return out


def list_dicom_series(folder):
    """The image series in ``folder`` (searched recursively, or through its DICOMDIR): dicts {uid, description,
    modality, n_slices, n_frames, series_number, series_uid}, ordered by series number and description. ``uid`` is
    what ``read_volume(series_uid=...)`` takes: the SeriesInstanceUID, or 'UID/stack ID' for one stack of an
    enhanced file with several; ``n_frames`` > 1: the entry has time points (``frame``, see ``frame_axis``);
    ``multiframe``: it comes from multi-frame files; ``error``: why it cannot be imported."""
    p = check_path(folder, "dir")
    return _listing(_series(_headers(p)))


def _label(s):
    frames = f" x {s['n_frames']} {s.get('frame_axis') or 'frames'}" if s.get("n_frames", 1) > 1 else ""
    return (f"{s['description'] or 'no description'} [{s['modality']}, {s['n_slices']} slices{frames}, "
            f"UID {s['uid']}]")


def _floats(ds, key, n, f):
    v = ds.get(key)
    if v is None:
        raise FabricaError(f"{f}: the DICOM tag {key} is missing; the slice geometry is unknown")
    return numbers(v, n, f"{f}: the DICOM tag {key}")


def _num(ds, key, default):
    v = ds.get(key)
    if v is None or v == "":
        return default
    return float(v)


def _syntax(ds):
    """The transfer syntax UID of a dataset read from a file (Implicit VR Little Endian when the file has no
    meta header, as pydicom assumes), and its name."""
    ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
    uid = str(ts) if ts else "1.2.840.10008.1.2"
    name = getattr(ts, "name", "") if ts else "Implicit VR Little Endian"
    if not name or name == uid:
        name = codecs.NATIVE.get(uid, "an unknown transfer syntax")
    return uid, name


def _reason(e):
    """pydicom's message for a failed decode without its plugin preamble."""
    text = str(e).strip() or type(e).__name__
    marker = f"{codecs.PLUGIN}: "
    if marker in text:
        text = text.split(marker, 1)[1].strip()
    return text


def decode(f, ds, frame=None, *, n_frames=None, where=""):
    """Decode the pixel data of one dataset ``ds`` (read from file ``f`` with its pixel data) into an array:
    frame ``frame`` (0-based) as (rows, cols), or every frame ((rows, cols) for one frame, else
    (frames, rows, cols)) when ``frame`` is None. The decoder is chosen here from the transfer syntax: pydicom
    itself for the uncompressed, deflated, big-endian and RLE syntaxes, the bundled imagecodecs plugin
    (``dicom_codecs``) for the JPEG family. A syntax nothing here decodes, a missing decoder library or a
    damaged / truncated frame raises a FabricaError naming the file, the frame and the reason.
    ``where`` (e.g. "slice 3 of 120") is added to the message; ``n_frames`` defaults to NumberOfFrames."""
    decoders = lib("pydicom.pixels", "pydicom")
    uid, name = _syntax(ds)
    if n_frames is None:
        try:
            n_frames = int(ds.get("NumberOfFrames", 1) or 1)
        except (TypeError, ValueError):
            n_frames = 1
    which = f"frame {frame + 1} of {n_frames}" if frame is not None else (
        "frame 1 of 1" if n_frames == 1 else f"frames 1-{n_frames}")
    at = f"{f} ({where + ', ' if where else ''}{which})"
    if "PixelData" not in ds:
        raise FabricaError(f"{at}: the file holds no pixel data (Float / Double Float Pixel Data are not "
                           "supported)")
    if uid in codecs.NATIVE:
        plugin = "pydicom"
    elif uid in codecs.SYNTAXES:
        if not codecs.is_available(uid):
            raise FabricaError(f"{at}: the pixel data is compressed as {name} and its decoder, the bundled "
                               "library 'imagecodecs', is not available here; reinstall the Fabrica extension "
                               "zip made for this platform (see README: which zip to take)")
        codecs.register()
        plugin = codecs.PLUGIN
    else:
        raise FabricaError(
            f"{at}: the transfer syntax {name} ({uid}) is not one Fabrica can decode. It decodes "
            f"{', '.join(sorted(set(codecs.NATIVE.values())))}, JPEG baseline / extended, JPEG Lossless "
            "(Process 14, SV1), JPEG-LS, JPEG 2000 and HTJ2K; convert the series to one of them (e.g. "
            "`gdcmconv --raw` or `dcmdjpeg`)")
    try:
        a, _ = decoders.get_decoder(uid).as_array(ds, index=frame, decoding_plugin=plugin)
    except MemoryError:
        raise
    except Exception as e:  # noqa: BLE001 - a decoder failing in any way: the user gets the file and the reason
        raise FabricaError(f"{at}: cannot decode the {name} pixel data: {_reason(e)} (the compressed frame "
                           "is damaged or incomplete; export the series again)") from None
    return np.asarray(a)


def _is_dicomdir(path, ds):
    sop = getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", None)
    return sop == "1.2.840.10008.1.3.10" or os.path.basename(path).upper() == "DICOMDIR"


def decode_workers():
    """Worker threads for decoding a series: the cores (the decoders release the GIL), at most 8."""
    return max(1, min(8, os.cpu_count() or 1))


def _read_plane(f, where):
    pydicom = lib("pydicom")
    try:
        ds = pydicom.dcmread(f, force=f.lower().endswith(".dcm") and not is_dicom_file(f))
    except Exception as e:
        raise io_failure(f, e, "DICOM") from None
    a = decode(f, ds, n_frames=1, where=where)
    try:
        slope, inter = _num(ds, "RescaleSlope", 1.0), _num(ds, "RescaleIntercept", 0.0)
    except (TypeError, ValueError):
        raise FabricaError(f"{f}: unreadable RescaleSlope / RescaleIntercept") from None
    return as_native(a), slope, inter, _syntax(ds)[1]


def decode_series(files, *, progress=None, cancelled=None, workers=None):
    """Read and decode the single-frame files ``files`` (in slice order) on worker threads: list of
    (plane, rescale slope, intercept). ``progress(fraction, text)`` hears of each decoded slice,
    ``cancelled()`` is polled between slices (a cancel stops the workers and raises a FabricaError)."""
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
    n = len(files)
    workers = decode_workers() if workers is None else max(1, int(workers))
    out = [None] * n
    if progress is not None:
        progress(0.0, f"Decoding {n} slice{'s' if n != 1 else ''}")
    with ThreadPoolExecutor(max_workers=min(workers, n) or 1, thread_name_prefix="fabrica-dicom") as ex:
        todo = {ex.submit(_read_plane, f, f"slice {i + 1} of {n}"): i for i, f in enumerate(files)}
        done = 0
        try:
            while todo:
                if cancelled is not None and cancelled():
                    raise FabricaError(f"decoding the series was cancelled after {done} of {n} slices")
                finished, _ = wait(todo, timeout=0.2, return_when=FIRST_COMPLETED)
                for fut in finished:
                    i = todo.pop(fut)
                    out[i] = fut.result()  # the first failure stops the series
                    done += 1
                if finished and progress is not None:
                    progress(done / n, f"Decoded slice {done} of {n} ({out[i][3]})")
        finally:
            for fut in todo:
                fut.cancel()
    return [o[:3] for o in out]


def classic_geometry(path, series_uid=None, frame=None):
    """Everything ``load`` knows before the pixel data: the series chosen, its slices in order and the stack's
    affine (classic single-frame series: {kind: 'classic', items, rows, cols, affine, folder, uid, notes}), or
    for an enhanced stack {kind: 'multiframe', items, key, series_uid, notes, dataset} (its geometry is read with
    its frames). The same checks and messages as ``load``."""
    pydicom = lib("pydicom")
    p = check_path(path, "any")
    notes = []
    if os.path.isfile(p):
        try:
            ds0 = pydicom.dcmread(p, stop_before_pixels=True, force=p.lower().endswith(".dcm"))
        except Exception as e:
            raise io_failure(p, e, "DICOM") from None
        folder = os.path.dirname(p)
        if _is_dicomdir(p, ds0):
            pass
        elif _is_multiframe(ds0):  # the user chose this file: its frames only
            uid = str(ds0.get("SeriesInstanceUID", "") or "")
            kind = _non_image(ds0)
            if kind is not None:
                raise FabricaError(f"{p}: this DICOM object is a {kind}, not a scan volume")
            items = [(p, ds0)]
            entries = {e["uid"]: e for e in dicom_multiframe.describe(uid, items, uid)}
            if series_uid in entries:
                key = series_uid
            elif len(entries) == 1:
                key = next(iter(entries))
            else:
                err = FabricaError(f"{p} holds {len(entries)} stacks; choose one: "
                                   + "; ".join(_label(e) for e in entries.values()))
                err.series = list(entries.values())
                raise err
            return {"kind": "multiframe", "items": items, "key": key, "series_uid": uid, "notes": None,
                    "dataset": ds0}
        else:
            series_uid = series_uid or str(ds0.get("SeriesInstanceUID", "") or "")
    else:
        folder = p
    headers, notes = _scan(folder)
    groups = _series(headers)
    if not groups:
        extra = (" (" + "; ".join(notes) + ")") if notes else ""
        raise FabricaError(f"'{folder}' holds no DICOM image files{extra}")
    if series_uid is not None:
        if series_uid not in groups:
            listing = "; ".join(_label(s) for s in _listing(groups))
            raise FabricaError(f"'{folder}' has no series with SeriesInstanceUID {series_uid}; "
                               f"it holds: {listing}")
        uid = series_uid
    elif len(groups) > 1:
        series = _listing(groups)
        listing = "; ".join(_label(s) for s in series)
        err = FabricaError(f"'{folder}' holds {len(series)} DICOM series; choose one: {listing}")
        err.series = series
        raise err
    else:
        uid = next(iter(groups))
    entry = groups[uid]
    if entry["kind"] == "error":
        raise FabricaError(entry["error"])
    if entry["kind"] == "multiframe":
        return {"kind": "multiframe", "items": entry["items"], "key": uid, "series_uid": entry["series_uid"],
                "notes": notes, "dataset": entry["items"][0][1],
                "n_slices": entry["listing"].get("n_slices")}
    if frame not in (None, 0):
        raise FabricaError(f"DICOM series {uid} in '{folder}' is a series of single-frame files: it has no frames; "
                           f"frame={frame} cannot be used")
    items = entry["items"]
    what = f"DICOM series {uid or '(no UID)'} in '{folder}'"

    grey_images(items)
    rows, cols = image_size(items, what, "slices", lambda c, r, files: f"{len(files)} of {c}x{r}",
                            "the series mixes different images (e.g. a localizer) — remove the odd ones")

    if len(items) == 1 and "ImageOrientationPatient" not in items[0][1]:
        iop = np.array([1.0, 0, 0, 0, 1, 0])
    else:
        iop = _floats(items[0][1], "ImageOrientationPatient", 6, items[0][0])
    for f, ds in items:
        o = _floats(ds, "ImageOrientationPatient", 6, f) if len(items) > 1 or "ImageOrientationPatient" in ds \
            else iop
        if np.max(np.abs(o - iop)) > 1e-3:
            raise FabricaError(f"{what}: the slices have different orientations ({f} has "
                               f"{_fmt(o)}, the first slice {_fmt(iop)}); remove the odd slices "
                               "(e.g. a localizer)")
    row_cos, col_cos, normal = plane_axes(iop, what)

    ps = None
    for f, ds in items:
        key = "PixelSpacing" if "PixelSpacing" in ds else ("ImagerPixelSpacing" if "ImagerPixelSpacing" in ds
                                                           else None)
        v = _floats(ds, key, 2, f) if key else np.array([1.0, 1.0])
        if ps is None:
            ps = v
        elif np.max(np.abs(v - ps)) > 1e-4 * max(ps.max(), 1e-6):
            raise FabricaError(f"{what}: the slices have different pixel spacings ({_fmt(ps)} and "
                               f"{_fmt(v)} mm in {f})")
    if np.any(ps <= 0):
        raise FabricaError(f"{what}: PixelSpacing {_fmt(ps)} must be positive")

    if len(items) == 1 and "ImagePositionPatient" not in items[0][1]:
        ipps = np.zeros((1, 3))
    else:
        ipps = np.array([_floats(ds, "ImagePositionPatient", 3, f) for f, ds in items])
    d = ipps @ normal
    order = np.argsort(d, kind="stable")
    items = [items[o] for o in order]
    ipps, d = ipps[order], d[order]
    n = len(items)
    single = None
    if n == 1:
        ds = items[0][1]
        t = ds.get("SpacingBetweenSlices") or ds.get("SliceThickness") or 1.0
        try:
            t = float(t)
        except (TypeError, ValueError):
            t = 1.0
        single = normal * (t if t > 0 else 1.0)
    aff = _stack_affine(d, ipps, row_cos, col_cos, ps, single, what, "slice")
    return {"kind": "classic", "items": items, "rows": rows, "cols": cols, "affine": aff, "folder": folder,
            "uid": uid, "notes": notes}


def load(path, series_uid=None, frame=None, *, progress=None, cancelled=None, geometry=None):
    """Return (array (nz, ny, nx), affine LPS mm, meta) for one series of a folder (or of a file's folder; a
    multi-frame file: that file; a DICOMDIR: the folder it indexes). ``frame``: the time point of a multi-frame
    stack that has several. meta['notes']: what was ignored on the way (non-image objects, missing files). ``progress`` /
    ``cancelled``: the import's progress bar and Esc, for the decoding (decode_series). ``geometry``: what
    ``classic_geometry`` already gave for the same arguments (the import's header read: not scanned twice)."""
    g = geometry if geometry is not None else classic_geometry(path, series_uid, frame)
    if g["kind"] == "multiframe":
        arr, aff, meta = dicom_multiframe.load(g["items"], g["key"], g["series_uid"], frame, pixels=decode)
        if g["notes"] is not None:
            meta["notes"] = g["notes"] + meta.get("notes", [])
        return arr, aff, meta
    items, rows, cols, aff = g["items"], g["rows"], g["cols"], g["affine"]
    planes = _planes(g, items, decode_series([f for f, _ in items], progress=progress, cancelled=cancelled))
    arr = _rescaled(planes)
    meta = _series_meta(g, items, planes)
    return arr, aff, meta


def _planes(g, items, decoded):
    """(planes, slopes, intercepts) of decoded slices, each checked against Rows x Columns."""
    rows, cols = g["rows"], g["cols"]
    slopes, inters, planes = [], [], []
    for (f, _), (a, slope, inter) in zip(items, decoded):
        if a.shape != (rows, cols):
            raise FabricaError(f"{f}: pixel data of shape {a.shape} does not match Rows x Columns "
                               f"{rows} x {cols}")
        planes.append(a)
        slopes.append(slope)
        inters.append(inter)
    return planes, np.array(slopes), np.array(inters)


def _rescaled(planes_slopes_inters, same_as=None):
    """The stacked planes with the rescale applied (integers stay integers when every slice has the same
    integer slope / intercept, else float32). ``same_as``: the whole series' (slopes, intercepts), so a slab of
    it rescales like the whole series."""
    planes, slopes, inters = planes_slopes_inters
    raw = np.stack(planes)
    a_s, a_i = same_as if same_as is not None else (slopes, inters)
    same = np.all(a_s == a_s[0]) and np.all(a_i == a_i[0])
    if same:
        return apply_scaling(raw, float(slopes[0]), float(inters[0]))
    return (raw.astype(np.float64) * slopes[:, None, None] + inters[:, None, None]).astype(np.float32)


def _series_meta(g, items, planes_slopes_inters):
    _p, slopes, inters = planes_slopes_inters
    uid, folder, notes, n = g["uid"], g["folder"], g["notes"], len(items)
    same = np.all(slopes == slopes[0]) and np.all(inters == inters[0])
    s0, i0 = float(slopes[0]), float(inters[0])
    ds = items[0][1]
    modality = str(ds.get("Modality", "") or "OT").upper()
    units = "HU" if modality == "CT" else (str(ds.get("Units", "") or "") if modality == "PT" else "")
    meta = {"format": "dicom", "source": folder, "modality": modality, "units": units,
            "description": str(ds.get("SeriesDescription", "") or ""), "series_uid": uid,
            "n_slices": n, "rescale_slope": s0 if same else None, "rescale_intercept": i0 if same else None,
            "notes": notes,
            # the UIDs a DICOM SEG / RTSTRUCT is matched against (readers/dicom_seg.py, rtstruct.py)
            "study_uid": str(ds.get("StudyInstanceUID", "") or ""),
            "frame_of_reference_uid": str(ds.get("FrameOfReferenceUID", "") or ""),
            "sop_instance_uids": [str(d.get("SOPInstanceUID", "") or "") for _, d in items]}
    return meta


def _header_rescale(items):
    """Every slice's (slope, intercept) from its header (as ``_read_plane`` reads them with the pixels)."""
    try:
        return (np.array([_num(ds, "RescaleSlope", 1.0) for _, ds in items]),
                np.array([_num(ds, "RescaleIntercept", 0.0) for _, ds in items]))
    except (TypeError, ValueError):
        raise FabricaError(f"DICOM series in '{items[0][0]}': unreadable RescaleSlope / RescaleIntercept") from None


def slab_source(g, box):
    """For ``slabs.read_reduced``: (z0, z1) -> (slices z0..z1 decoded, rescaled like the whole series and cropped
    to the box's rows / columns, the series' meta, the stack's affine, the notes). Only those slices' pixel data
    is read."""
    (i0, i1), (j0, j1), (k0, k1) = box
    items = g["items"]
    whole = _header_rescale(items)

    def get(z0, z1):
        part = items[z0:z1]
        pl = _planes(g, part, decode_series([f for f, _ in part]))
        arr = _rescaled(pl, same_as=whole)[:, j0:j1, i0:i1]
        meta = _series_meta(g, items[k0:k1], (None,) + whole)
        meta.pop("notes", None)
        return np.ascontiguousarray(arr), meta, g["affine"], list(g["notes"] or [])
    return get


def read(path, series_uid=None, frame=None, *, progress=None, cancelled=None, geometry=None):
    arr, aff, meta = load(path, series_uid, frame, progress=progress, cancelled=cancelled, geometry=geometry)
    notes = meta.pop("notes", [])
    vol = finalized((arr, aff, meta), what="DICOM series in '{source}'")
    vol.warnings.extend(notes)
    return vol
