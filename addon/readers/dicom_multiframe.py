"""Multi-frame DICOM images: Enhanced CT / MR / PET, Legacy Converted Enhanced, and classic multi-frame files.

A multi-frame file holds many slices ("frames") in one object. Each frame's geometry and value mapping come from
its functional groups: the frame's own item of the Per-Frame Functional Groups Sequence first, then the Shared
Functional Groups Sequence, then the file's top level (classic multi-frame files, e.g. with a Grid Frame Offset
Vector):

    Plane Position Sequence         > ImagePositionPatient       where the frame's first voxel is
    Plane Orientation Sequence      > ImageOrientationPatient    row / column cosines
    Pixel Measures Sequence         > PixelSpacing               row spacing, column spacing (mm)
    Pixel Value Transformation Seq. > RescaleSlope / Intercept   stored value -> real value
    Frame Content Sequence          > StackID, TemporalPositionIndex

Frames are grouped into *stacks* (Stack ID) and, inside a stack, into *time points*: the distinct values of the
non-spatial dimensions of the Dimension Index Sequence (e.g. Temporal Position Index, an echo, a b-value; the
spatial ones, Image Position, In-Stack Position and Stack ID, are not frames). Frames of all the multi-frame files
of one series are pooled (some scanners split a volume into several files, or write one single-frame "enhanced"
file per slice). Each stack is offered like a series (``list_dicom_series``); its time points are the import's
``frame`` option, as for a 4D NIfTI. Inside one time point the frames are sorted along the slice normal and
checked exactly like a classic series (dicom.py): same orientation and pixel spacing, no duplicate positions, no
gaps, even steps, positions on a straight line. The time points of a stack must share the slice positions.
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import FabricaError
from ._common import apply_scaling, as_native, io_failure, lib, pick_frame
from .dicom_geometry import fmt as _fmt, grey_images, image_size, numbers, plane_axes
from .dicom_geometry import stack_affine as _stack_affine

# Dimension Index Pointers that place a frame in space (not a frame axis of their own)
SPATIAL_DIMS = {0x00200032, 0x00209057, 0x00209056, 0x00201041, 0x00200037}
TEMPORAL_POSITION_INDEX = 0x00209128
FRAME_CONTENT = 0x00209111


def is_multiframe(ds):
    """True for a multi-frame image object, or an enhanced one (functional groups) with a single frame."""
    if "PerFrameFunctionalGroupsSequence" in ds or "SharedFunctionalGroupsSequence" in ds:
        return True
    try:
        return int(ds.get("NumberOfFrames") or 1) > 1
    except (TypeError, ValueError):
        return False


def n_frames(f, ds):
    try:
        n = int(ds.get("NumberOfFrames") or 1)
    except (TypeError, ValueError):
        raise FabricaError(f"{f}: NumberOfFrames {ds.get('NumberOfFrames')!r} is not a number") from None
    if n < 1:
        raise FabricaError(f"{f}: NumberOfFrames is {n}; the file holds no image")
    pf = ds.get("PerFrameFunctionalGroupsSequence")
    if pf is not None and len(pf) != n:
        raise FabricaError(f"{f}: NumberOfFrames says {n} frames but the Per-Frame Functional Groups Sequence "
                           f"describes {len(pf)}; the file is inconsistent")
    return n


def _group_item(g, seq_kw):
    if g is None or seq_kw not in g:
        return None
    seq = g.get(seq_kw)
    return seq[0] if seq is not None and len(seq) else None


def _frame_groups(ds, i):
    """The functional groups of frame ``i`` (0-based) in the order they are searched: its per-frame item, then
    the shared item (either None when the file has none)."""
    pf = ds.get("PerFrameFunctionalGroupsSequence")
    sh = ds.get("SharedFunctionalGroupsSequence")
    return (pf[i] if pf is not None and i < len(pf) else None), (sh[0] if sh is not None and len(sh) else None)


def _lookup(ds, i, seq_kw, attr):
    """The value of ``attr`` for frame ``i`` (0-based): per-frame group, shared group, then the top level."""
    for g in _frame_groups(ds, i):
        it = _group_item(g, seq_kw)
        if it is not None and attr in it and it[attr].value not in (None, ""):
            return it[attr].value
    v = ds.get(attr)
    return None if v in (None, "") else v


def _lookup_tag(ds, i, group_tag, tag):
    """The value of ``tag`` (in the functional group ``group_tag``, or directly in the group item when None)
    for frame ``i``: per-frame group, shared group, then the top level; an empty value is kept."""
    for g in _frame_groups(ds, i):
        if g is None:
            continue
        if group_tag is not None and group_tag in g:
            seq = g[group_tag].value
            if seq and tag in seq[0]:
                return seq[0][tag].value
        elif group_tag is None and tag in g:
            return g[tag].value
    return ds[tag].value if tag in ds else None


def _numbers(v, n, f, i, what):
    return None if v is None else numbers(v, n, f"{f}: frame {i + 1}: {what}")


def _sort_key(v):
    try:
        return (0, float(v), "")
    except (TypeError, ValueError):
        return (1, 0.0, str(v))


def frame_records(f, ds):
    """Header-only description of every frame of the file: dicts {file, index, ipp, iop, ps, slope, inter,
    stack, key, thickness}. ``key`` is the frame's value of the non-spatial dimensions (its time point)."""
    n = n_frames(f, ds)
    dims = []  # (group tag, attribute tag, keyword) of the non-spatial dimensions
    for d in ds.get("DimensionIndexSequence") or []:
        ptr = d.get("DimensionIndexPointer")
        if ptr is None:
            continue
        ptr = int(ptr)
        if ptr in SPATIAL_DIMS:
            continue
        gp = d.get("FunctionalGroupPointer")
        dims.append((None if gp is None else int(gp), ptr))
    if TEMPORAL_POSITION_INDEX not in [p for _, p in dims]:
        dims.append((FRAME_CONTENT, TEMPORAL_POSITION_INDEX))
    offsets = ds.get("GridFrameOffsetVector")
    out = []
    for i in range(n):
        ipp = _numbers(_lookup(ds, i, "PlanePositionSequence", "ImagePositionPatient"), 3, f, i,
                       "ImagePositionPatient")
        iop = _numbers(_lookup(ds, i, "PlaneOrientationSequence", "ImageOrientationPatient"), 6, f, i,
                       "ImageOrientationPatient")
        ps = _numbers(_lookup(ds, i, "PixelMeasuresSequence", "PixelSpacing"), 2, f, i, "PixelSpacing")
        th = _lookup(ds, i, "PixelMeasuresSequence", "SpacingBetweenSlices") \
            or _lookup(ds, i, "PixelMeasuresSequence", "SliceThickness")
        try:
            slope = _lookup(ds, i, "PixelValueTransformationSequence", "RescaleSlope")
            if slope is None and str(ds.get("Modality", "")).upper() == "RTDOSE":
                slope = ds.get("DoseGridScaling")  # RT dose: stored value x DoseGridScaling = dose (DoseUnits)
            slope = float(slope or 1.0)
            inter = float(_lookup(ds, i, "PixelValueTransformationSequence", "RescaleIntercept") or 0.0)
        except (TypeError, ValueError):
            raise FabricaError(f"{f}: frame {i + 1}: unreadable RescaleSlope / RescaleIntercept") from None
        if not (np.isfinite(slope) and np.isfinite(inter)):
            raise FabricaError(f"{f}: frame {i + 1}: the rescale slope / intercept ({slope}, {inter}) are not "
                               "finite numbers")
        if offsets is not None and ipp is not None and iop is not None and "PerFrameFunctionalGroupsSequence" \
                not in ds:
            try:
                off = float(offsets[i])
            except (TypeError, ValueError, IndexError):
                raise FabricaError(f"{f}: the Grid Frame Offset Vector has no usable value for frame {i + 1}") \
                    from None
            ipp = ipp + off * np.cross(iop[:3], iop[3:])
        stack = _lookup(ds, i, "FrameContentSequence", "StackID")
        key = tuple(_lookup_tag(ds, i, g, t) for g, t in dims)
        key = tuple(str(v) if v is not None else "" for v in key)
        try:
            thickness = float(th) if th is not None else None
        except (TypeError, ValueError):
            thickness = None
        out.append({"file": f, "index": i, "ipp": ipp, "iop": iop, "ps": ps, "slope": slope, "inter": inter,
                    "stack": None if stack is None else str(stack), "key": key, "thickness": thickness})
    return out


def axis_name(ds):
    """What the time points of the file are (for messages and the import panel)."""
    pydicom = lib("pydicom")
    names = []
    for d in ds.get("DimensionIndexSequence") or []:
        ptr = d.get("DimensionIndexPointer")
        if ptr is None or int(ptr) in SPATIAL_DIMS:
            continue
        kw = pydicom.datadict.keyword_for_tag(int(ptr)) or f"({int(ptr) >> 16:04X},{int(ptr) & 0xFFFF:04X})"
        names.append("temporal positions" if int(ptr) == TEMPORAL_POSITION_INDEX else kw)
    return ", ".join(names) or "temporal positions"


def stacks(records):
    """Group frame records: {stack id (or None): {time key: [records]}}, stacks and keys in sorted order."""
    out = {}
    for r in records:
        out.setdefault(r["stack"], {}).setdefault(r["key"], []).append(r)
    res = {}
    for s in sorted(out, key=lambda s: _sort_key("" if s is None else s)):
        res[s] = {k: out[s][k] for k in sorted(out[s], key=lambda k: tuple(_sort_key(v) for v in k))}
    return res


def _geometry(what, recs, notes):
    """Sort the frames of one time point along the normal; return (sorted records, affine)."""
    f0 = recs[0]["file"]
    have_pos = [r["ipp"] is not None for r in recs]
    if not all(have_pos):
        if any(have_pos):
            r = recs[have_pos.index(False)]
            raise FabricaError(f"{r['file']}: frame {r['index'] + 1} has no ImagePositionPatient (Plane Position "
                               "Sequence) while other frames do; the slice geometry is unknown")
    have_iop = [r["iop"] is not None for r in recs]
    if any(have_iop) and not all(have_iop):
        r = recs[have_iop.index(False)]
        raise FabricaError(f"{r['file']}: frame {r['index'] + 1} has no ImageOrientationPatient (Plane "
                           "Orientation Sequence) while other frames do")
    iop = recs[0]["iop"] if recs[0]["iop"] is not None else np.array([1.0, 0, 0, 0, 1, 0])
    for r in recs:
        if r["iop"] is not None and np.max(np.abs(r["iop"] - iop)) > 1e-3:
            raise FabricaError(f"{r['file']}: frame {r['index'] + 1} has the orientation {_fmt(r['iop'])}, frame "
                               f"{recs[0]['index'] + 1} {_fmt(iop)}: the frames of {what} disagree in orientation")
    row_cos, col_cos, normal = plane_axes(iop, f0)
    ps = recs[0]["ps"]
    for r in recs:
        v = r["ps"]
        if (v is None) != (ps is None) or (v is not None and np.max(np.abs(v - ps)) > 1e-4 * max(ps.max(), 1e-6)):
            raise FabricaError(
                f"{r['file']}: frame {r['index'] + 1} has the pixel spacing "
                f"{'none' if v is None else _fmt(v)} mm, frame {recs[0]['index'] + 1} "
                f"{'none' if ps is None else _fmt(ps)} mm: the frames of {what} disagree in spacing; Fabrica "
                "needs one regular grid")
    assumed = []
    if ps is None:
        ps = np.array([1.0, 1.0])
        assumed.append("1 x 1 mm pixels")
    if np.any(ps <= 0):
        raise FabricaError(f"{f0}: PixelSpacing {_fmt(ps)} must be positive")
    n = len(recs)
    if recs[0]["ipp"] is None:
        files = sorted({r["file"] for r in recs})
        if len(files) > 1:
            raise FabricaError(f"{what}: the frames carry no position (Plane Position Sequence) and come from "
                               f"{len(files)} files ({files[0]}, {files[1]}, ...): how they stack is unknown; "
                               "import one file at a time")
        t = recs[0]["thickness"] if recs[0]["thickness"] and recs[0]["thickness"] > 0 else 1.0
        assumed.append(f"a slice step of {t:g} mm" + (" (SpacingBetweenSlices)" if recs[0]["thickness"] else ""))
        if recs[0]["iop"] is None:
            assumed.append("axial slices")
        notes.append(f"{f0}: the frames carry no position (Plane Position Sequence): they were stacked in file "
                     f"order with {', '.join(assumed)}; where the scan lies in the patient is unknown")
        ipps = np.array([k * t * normal for k in range(n)])
        order = np.arange(n)
    else:
        if assumed:
            notes.append(f"{f0}: no PixelSpacing (Pixel Measures Sequence): {', '.join(assumed)} assumed")
        ipps = np.array([r["ipp"] for r in recs])
        order = np.argsort(ipps @ normal, kind="stable")
    recs = [recs[o] for o in order]
    ipps = ipps[order]
    d = ipps @ normal
    t0 = recs[0]["thickness"]
    aff = _stack_affine(d, ipps, row_cos, col_cos, ps, normal * (t0 if t0 and t0 > 0 else 1.0), what, "frame")
    return recs, aff


def describe(series_uid, items, key_prefix):
    """Listing entries for the multi-frame files ``items`` [(path, header)] of one series: one per stack."""
    recs = []
    for f, ds in items:
        recs.extend(frame_records(f, ds))
    groups = stacks(recs)
    ds = items[0][1]
    out = []
    for s, times in groups.items():
        key = key_prefix if len(groups) == 1 else f"{key_prefix}/stack {s if s is not None else '-'}"
        first = next(iter(times.values()))
        desc = str(ds.get("SeriesDescription", "") or "")
        if len(groups) > 1:
            desc = (desc + " " if desc else "") + f"(stack {s if s is not None else 'without ID'})"
        out.append({"uid": key, "series_uid": series_uid, "description": desc,
                    "modality": str(ds.get("Modality", "") or "OT"), "n_slices": len(first),
                    "n_frames": len(times), "frame_axis": axis_name(ds) if len(times) > 1 else "",
                    "multiframe": True, "files": [f for f, _ in items], "stack": s})
    return out


def load(items, key, series_uid, frame=None, *, pixels):
    """Read one stack (``key`` from ``describe``) of the multi-frame files ``items`` [(path, header)].

    Returns (array (nz, ny, nx), affine LPS mm, meta). ``frame``: the time point when the stack has several.
    ``pixels(path, dataset) -> array``: the pixel decoder (dicom.py's, which knows the transfer syntaxes)."""
    pydicom = lib("pydicom")
    entries = {e["uid"]: e for e in describe(series_uid, items, key.split("/stack ")[0])}
    if key not in entries:
        raise FabricaError(f"no stack {key!r} in {', '.join(entries)}")
    entry = entries[key]
    files = [f for f, _ in items]
    what = f"the multi-frame DICOM {'file ' + repr(files[0]) if len(files) == 1 else 'series ' + series_uid}"
    if entry["stack"] is not None and len(entries) > 1:
        what += f" (stack {entry['stack']})"
    grey_images(items)
    rows, cols = image_size(items, what, "frames",
                            lambda c, r, files: f"{len(files)} file{'s' if len(files) > 1 else ''} of {c}x{r} "
                                                f"({files[0]})",
                            "Fabrica needs one regular grid")

    recs = []
    for f, ds in items:
        recs.extend(frame_records(f, ds))
    times = stacks(recs)[entry["stack"]]
    keys = list(times)
    _, t, nt = pick_frame((len(keys),), frame, "T" + what[1:],
                          axis_names=[axis_name(items[0][1])])
    t = t or 0
    notes = []
    sel, aff = _geometry(what, times[keys[t]], notes)
    if nt > 1:  # every time point must lie on the same slices (else it is not one 4D scan)
        for k2 in keys:
            other, aff2 = _geometry(what, times[k2], [])
            if len(other) != len(sel) or np.max(np.abs(aff2 - aff)) > 1e-3 * max(1.0, float(np.abs(aff).max())):
                raise FabricaError(f"{what}: time point {keys.index(k2)} ({'/'.join(k2)}) has {len(other)} frames "
                                   f"at other positions than time point {t} ({len(sel)} frames); the time points "
                                   "do not share one grid")

    # pixel data: read each file once
    needed = {}
    for r in sel:
        needed.setdefault(r["file"], []).append(r["index"])
    planes = {}
    for f, idx in needed.items():
        try:
            ds = pydicom.dcmread(f, force=True)  # found as DICOM by dicom.py (a DICOMDIR's files may lack DICM)
        except Exception as e:
            raise io_failure(f, e, "DICOM") from None
        nf = n_frames(f, ds)
        a = pixels(f, ds)
        a = a.reshape((1,) + a.shape) if a.ndim == 2 else a
        if a.shape != (nf, rows, cols):
            raise FabricaError(f"{f}: pixel data of shape {a.shape} does not match NumberOfFrames x Rows x Columns "
                               f"{nf} x {rows} x {cols}")
        for i in idx:
            planes[(f, i)] = as_native(a[i])
    raw = np.stack([planes[(r["file"], r["index"])] for r in sel])
    slopes = np.array([r["slope"] for r in sel])
    inters = np.array([r["inter"] for r in sel])
    same = np.all(slopes == slopes[0]) and np.all(inters == inters[0])
    s0, i0 = float(slopes[0]), float(inters[0])
    if same:
        arr = apply_scaling(raw, s0, i0)
    else:
        arr = (raw.astype(np.float64) * slopes[:, None, None] + inters[:, None, None]).astype(np.float32)

    ds = items[0][1]
    modality = str(ds.get("Modality", "") or "OT").upper()
    units = "HU" if modality == "CT" else ""
    if modality == "RTDOSE":
        units = str(ds.get("DoseUnits", "") or "").upper()
    if modality == "PT":  # a legacy-converted PET keeps Units among its unassigned shared attributes
        units = str(ds.get("Units", "") or _lookup(ds, 0, "UnassignedSharedConvertedAttributesSequence", "Units")
                    or "")
    headers = dict(items)
    uids = [str(headers[r["file"]].get("SOPInstanceUID", "") or "") for r in sel]
    meta = {"format": "dicom", "source": files[0] if len(files) == 1 else os.path.dirname(files[0]),
            "modality": modality, "units": units, "description": entry["description"],
            "series_uid": series_uid, "frame_of_reference_uid": str(ds.get("FrameOfReferenceUID", "") or ""),
            "sop_instance_uids": uids[:1] if len(set(uids)) == 1 else uids,
            "frame_numbers": [r["index"] + 1 for r in sel], "multiframe": True,
            "n_slices": len(sel), "rescale_slope": s0 if same else None, "rescale_intercept": i0 if same else None,
            "notes": notes}
    if entry["stack"] is not None and len(stacks(recs)) > 1:
        meta["stack"] = entry["stack"]
    if nt > 1:
        meta["frame"], meta["n_frames"] = t, nt
    return arr, aff, meta
