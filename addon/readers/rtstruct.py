"""DICOM RT Structure Sets (RTSTRUCT): closed planar contours rasterised onto the scan's grid.

    read(path, like) -> SegmentationData       like: the scan's VolumeData (required: contours are in patient mm)

Each ROI (Structure Set ROI Sequence: number, name; ROI Contour Sequence: ROI Display Color 0..255, contours)
becomes one segment on the scan's own grid. A CLOSED_PLANAR contour is drawn on the scan slice whose plane it lies
in (every point within PLANE_TOL of the slice's k index); the inside rule (our reading of PS3.3 C.8.8.6,
docs/dicom-seg-rtstruct.md):

- several contours of one ROI on one plane combine by the even-odd rule (exclusive or): a contour inside another
  cuts a hole (the XOR encoding), a "keyhole" contour (PS3.3 C.8.8.6.3: one contour whose narrow channel joins
  the outer and the inner outline) gives the same hole;
- a voxel is in when its centre is inside; "points lying along the path defined by the contour are considered
  inside the ROI" (C.8.8.6.3): a centre on a contour's edge (within EDGE_TOL voxels) is in;
- a self-intersecting contour is filled by the even-odd rule too (with a note).

OPEN_PLANAR, OPEN_NONPLANAR and POINT contours are not areas: ignored with a note. A contour off every slice
plane is skipped with a note; a contour whose plane is oblique to the slices is refused. Overlapping ROIs are
kept (layers, as segdata.pack_masks). Matching: ReferencedFrameOfReferenceSequence (frame of reference, series)
and the contours' Contour Image Sequence (SOP instances) against the scan's meta (readers/dicom.py).

No bpy; pydicom (bundled) + numpy.
"""
from __future__ import annotations

import numpy as np

from ..errors import FabricaError
from .dicom_seg import RTSTRUCT_CLASS, SEG_CLASSES, _open, match_scan, pack_sparse, scan_name, sop_class
from .segdata import Segment, SegmentationData

PLANE_TOL = 0.05    # slice steps: a contour whose points all lie within this of slice k is on slice k
EDGE_TOL = 1e-6     # voxels: a voxel centre this close to a contour edge lies on it (inside)
AREA_TYPES = {"CLOSED_PLANAR"}
SKIP_TYPES = {"OPEN_PLANAR", "OPEN_NONPLANAR", "POINT"}


def _ranges(starts, counts):
    """Concatenated aranges: for each i, starts[i] + 0 .. counts[i]-1; and the index i of each."""
    counts = np.maximum(counts, 0)
    total = int(counts.sum())
    owner = np.repeat(np.arange(len(counts)), counts)
    offs = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    return owner, np.repeat(starts, counts) + offs


def _segments_cross(P):
    """Index pairs (a, b) of non-adjacent edges of the closed polygon P (n, 2) that cross properly (each edge's
    end points strictly on both sides of the other's line). Touching or collinear overlaps (a keyhole channel
    drawn with zero width) are not crossings. Candidate pairs come from a sort on the edges' x extents (a pair
    whose x ranges overlap has one edge starting inside the other's range), then their y extents."""
    n = len(P)
    if n < 4:
        return []
    A, B = P, np.roll(P, -1, axis=0)
    xlo, xhi = np.minimum(A[:, 0], B[:, 0]), np.maximum(A[:, 0], B[:, 0])
    ylo, yhi = np.minimum(A[:, 1], B[:, 1]), np.maximum(A[:, 1], B[:, 1])
    order = np.argsort(xlo, kind="stable")
    xs = xlo[order]
    pos = np.arange(n)
    hi = np.searchsorted(xs, xhi[order], side="right")
    owner, other = _ranges(pos + 1, hi - pos - 1)
    ea, eb = order[owner], order[other]
    keep = (ylo[ea] <= yhi[eb]) & (ylo[eb] <= yhi[ea])
    ea, eb = ea[keep], eb[keep]
    gap = np.abs(ea - eb)
    keep = (gap != 1) & (gap != n - 1) & (gap != 0)
    ea, eb = ea[keep], eb[keep]
    if not ea.size:
        return []
    d = B - A

    def orient(o, v, q):
        return v[:, 0] * (q[:, 1] - o[:, 1]) - v[:, 1] * (q[:, 0] - o[:, 0])
    scale = 1e-12 * (float(np.abs(d).max()) ** 2 + 1e-300)
    o1, o2 = orient(A[ea], d[ea], A[eb]), orient(A[ea], d[ea], B[eb])
    o3, o4 = orient(A[eb], d[eb], A[ea]), orient(A[eb], d[eb], B[ea])
    hit = (o1 * o2 < -scale) & (o3 * o4 < -scale)
    return sorted(zip(np.minimum(ea, eb)[hit].tolist(), np.maximum(ea, eb)[hit].tolist()))


def rasterise(P, ny, nx):
    """The voxel centres (integer (i, j) in 0..nx-1, 0..ny-1) of one closed polygon P (n, 2) in index
    coordinates (i, j): returns (parity, edge, (j0, i0)) over the polygon's bounding box clipped to the slice:
    parity = even-odd inside of this polygon alone (crossing number along +i, half-open in j: an edge crosses row
    y when min(y1, y2) <= y < max(y1, y2)), edge = centres on the polygon's path (within EDGE_TOL). (None, None,
    None) when the box misses the slice."""
    j0, j1 = max(int(np.ceil(P[:, 1].min() - EDGE_TOL)), 0), min(int(np.floor(P[:, 1].max() + EDGE_TOL)), ny - 1)
    i0, i1 = max(int(np.ceil(P[:, 0].min() - EDGE_TOL)), 0), min(int(np.floor(P[:, 0].max() + EDGE_TOL)), nx - 1)
    if j1 < j0 or i1 < i0:
        return None, None, None
    H, W = j1 - j0 + 1, i1 - i0 + 1
    x1, y1 = P[:, 0], P[:, 1]
    x2, y2 = np.roll(x1, -1), np.roll(y1, -1)
    # (row, edge) pairs of every crossing: integer rows y in [min(y1, y2), max(y1, y2)), clipped to the box
    r0 = np.maximum(np.ceil(np.minimum(y1, y2)).astype(np.int64), j0)
    r1 = np.minimum(np.ceil(np.maximum(y1, y2)).astype(np.int64), j1 + 1)
    e, rows = _ranges(r0, r1 - r0)
    xs = x1[e] + (rows - y1[e]) * (x2[e] - x1[e]) / (y2[e] - y1[e]) - i0
    r = rows - j0
    # a crossing at x toggles every centre i > x of its row
    col = np.clip(np.floor(xs).astype(np.int64) + 1, 0, W)
    tog = np.zeros((H, W + 1), np.int64)
    np.add.at(tog, (r, col), 1)
    parity = (np.cumsum(tog[:, :W], axis=1) & 1).astype(bool)
    edge = np.zeros((H, W), bool)
    # centres on a crossing edge
    near = np.abs(xs - np.round(xs)) <= EDGE_TOL
    ci = np.round(xs[near]).astype(np.int64)
    ok = (ci >= 0) & (ci < W)
    edge[r[near][ok], ci[ok]] = True
    # horizontal edges lying on a row, and vertices on a row (local extrema are in no crossing)
    flat = (np.abs(y1 - y2) <= EDGE_TOL) & (np.abs(y1 - np.round(y1)) <= EDGE_TOL)
    for (ax, ay, bx) in zip(x1[flat], y1[flat], x2[flat]):
        rr = int(round(ay)) - j0
        if 0 <= rr < H:
            lo = max(int(np.ceil(min(ax, bx) - EDGE_TOL)) - i0, 0)
            hi = min(int(np.floor(max(ax, bx) + EDGE_TOL)) - i0, W - 1)
            if hi >= lo:
                edge[rr, lo:hi + 1] = True
    vx, vy = x1 - i0, y1 - j0
    on = (np.abs(vx - np.round(vx)) <= EDGE_TOL) & (np.abs(vy - np.round(vy)) <= EDGE_TOL)
    vi, vj = np.round(vx[on]).astype(np.int64), np.round(vy[on]).astype(np.int64)
    ok = (vi >= 0) & (vi < W) & (vj >= 0) & (vj < H)
    edge[vj[ok], vi[ok]] = True
    return parity, edge, (j0, i0)


def _contour_data(ct):
    """Contour Data as a float array, parsed from the raw element (pydicom's per-value DS objects take seconds
    for a structure set of a few hundred thousand points)."""
    raw = ct.get_item(0x30060050) if 0x30060050 in ct else None
    if raw is None:
        return np.zeros(0)
    val = getattr(raw, "value", None)
    if isinstance(val, (bytes, bytearray)):
        text = bytes(val).decode("ascii", "replace").replace("\x00", " ").strip()
        if not text:
            return np.zeros(0)
        return np.array([t.strip() for t in text.split("\\")], np.float64)
    v = ct.ContourData
    return np.array([float(x) for x in (v if hasattr(v, "__len__") and not isinstance(v, str) else [v])],
                    np.float64)


def read(path, like=None) -> SegmentationData:
    """An RTSTRUCT file -> SegmentationData on the scan's grid (see the module text)."""
    p, ds = _open(path, "DICOM RT Structure Set")
    uid, name = sop_class(ds)
    if uid != RTSTRUCT_CLASS:
        hint = " (a DICOM SEG: read it with readers.dicom_seg)" if uid in SEG_CLASSES else ""
        raise FabricaError(f"'{p}' is not an RT Structure Set: its SOP class is {name or 'missing'} "
                           f"({uid or '-'}){hint}; expected RT Structure Set Storage ({RTSTRUCT_CLASS})")
    if like is None:
        raise FabricaError(f"'{p}': an RT Structure Set needs the scan it was drawn on (its contours are in "
                           "patient millimetres, drawn on that scan's slices); import the scan first")
    warnings = []
    A = np.asarray(like.affine, float)
    inv = np.linalg.inv(A)
    nz, ny, nx = like.array.shape

    # references
    ref_for, ref_series, ref_sops = set(), set(), set()
    for fr in ds.get("ReferencedFrameOfReferenceSequence", []) or []:
        if fr.get("FrameOfReferenceUID"):
            ref_for.add(str(fr.FrameOfReferenceUID))
        for st in fr.get("RTReferencedStudySequence", []) or []:
            for se in st.get("RTReferencedSeriesSequence", []) or []:
                if se.get("SeriesInstanceUID"):
                    ref_series.add(str(se.SeriesInstanceUID))
                for ci in se.get("ContourImageSequence", []) or []:
                    if ci.get("ReferencedSOPInstanceUID"):
                        ref_sops.add(str(ci.ReferencedSOPInstanceUID))

    rois = []
    by_number = {}
    for item in ds.get("StructureSetROISequence", []) or []:
        try:
            num = int(item.ROINumber)
        except (AttributeError, TypeError, ValueError):
            raise FabricaError(f"'{p}': a Structure Set ROI Sequence item has no readable ROI Number") from None
        if num in by_number:
            raise FabricaError(f"'{p}': two ROIs share ROI Number {num}")
        nm = str(item.get("ROIName", "") or f"ROI {num}")
        if item.get("ReferencedFrameOfReferenceUID"):
            ref_for.add(str(item.ReferencedFrameOfReferenceUID))
        by_number[num] = {"name": nm, "color": None, "contours": []}
        rois.append(num)
    if not rois:
        raise FabricaError(f"'{p}': the Structure Set ROI Sequence is empty; there is nothing to import")
    for item in ds.get("ROIContourSequence", []) or []:
        try:
            num = int(item.ReferencedROINumber)
        except (AttributeError, TypeError, ValueError):
            raise FabricaError(f"'{p}': an ROI Contour Sequence item has no readable Referenced ROI Number") \
                from None
        if num not in by_number:
            warnings.append(f"{p}: contours for ROI number {num}, which the Structure Set ROI Sequence does not "
                            "name, were ignored")
            continue
        r = by_number[num]
        c = item.get("ROIDisplayColor")
        if c is not None:
            try:
                c = [float(v) for v in c]
                if len(c) != 3 or min(c) < 0 or max(c) > 255:
                    raise ValueError
                r["color"] = tuple(v / 255.0 for v in c)
            except (TypeError, ValueError):
                warnings.append(f"{p}: ROI '{r['name']}' has an unreadable ROI Display Color {c!r}; ignored")
        for ct in item.get("ContourSequence", []) or []:
            r["contours"].append(ct)
            for ci in ct.get("ContourImageSequence", []) or []:
                if ci.get("ReferencedSOPInstanceUID"):
                    ref_sops.add(str(ci.ReferencedSOPInstanceUID))

    meta = {"format": "rtstruct", "source": p, "sop_class_uid": uid,
            "series_uid": str(ds.get("SeriesInstanceUID", "") or ""),
            "frame_of_reference_uid": ", ".join(sorted(ref_for)), "referenced_series_uids": sorted(ref_series),
            "color_space": "sRGB", "grid": "scan", "structure_set_label": str(ds.get("StructureSetLabel", "") or "")}
    sop_slice = {}
    match = match_scan(p, like, "structure set", ref_series, ref_sops, ref_for, "drawn", warnings)
    if match is not None:
        uids, series_ok, sop_ok = match
        missing = ref_sops - set(uids["sops"])
        if (series_ok or sop_ok) and missing:
            warnings.append(f"{p}: {len(missing)} image(s) the contours were drawn on are not in the scan's series "
                            f"{uids['series']} (e.g. {sorted(missing)[0]}); contours are placed by patient "
                            "coordinates")
        sop_slice = {u: k for k, u in enumerate(uids["sops"])}
        meta["matched_series_uid"] = uids["series"] if (series_ok or sop_ok) else ""

    step = float(np.linalg.norm(A[:3, 2]))
    voxels, segments = [], []
    n_closed = 0
    slice_mismatch = 0
    for num in rois:
        r = by_number[num]
        what = f"ROI '{r['name']}' (number {num})"
        skipped, off_plane, outside, crossing, degenerate = {}, 0, 0, [], 0
        planes = {}    # k -> (parity XOR, edge OR) over the slice, as full (ny, nx) arrays
        for ci, ct in enumerate(r["contours"]):
            gtype = str(ct.get("ContourGeometricType", "") or "").upper()
            if gtype not in AREA_TYPES:
                skipped[gtype or "(no type)"] = skipped.get(gtype or "(no type)", 0) + 1
                continue
            try:
                data = _contour_data(ct)
            except (TypeError, ValueError, AttributeError):
                raise FabricaError(f"'{p}': {what}: contour {ci + 1} has unreadable Contour Data") from None
            if data.size % 3 or not np.all(np.isfinite(data)):
                raise FabricaError(f"'{p}': {what}: contour {ci + 1}'s Contour Data holds {data.size} numbers "
                                   "(not x, y, z triplets, or not finite); the file is damaged")
            pts = data.reshape(-1, 3)
            if len(pts) > 1 and np.allclose(pts[0], pts[-1]):
                pts = pts[:-1]   # a closing point repeated
            if len(pts) < 3:
                degenerate += 1
                continue
            n_closed += 1
            q = (inv @ np.c_[pts, np.ones(len(pts))].T)[:3].T    # (i, j, k)
            k_lo, k_hi = float(q[:, 2].min()), float(q[:, 2].max())
            if k_hi - k_lo > PLANE_TOL:
                raise FabricaError(
                    f"'{p}': {what}: contour {ci + 1} is oblique to the scan's slices: its points span "
                    f"{(k_hi - k_lo) * step:.3f} mm along the slice normal (k = {k_lo:.3f} .. {k_hi:.3f}); Fabrica "
                    "draws contours only on planes parallel to the scan's slices (the scan "
                    f"{scan_name(like)} is not the one they were drawn on, or was resampled)")
            km = 0.5 * (k_lo + k_hi)
            k = int(round(km))
            if abs(km - k) > PLANE_TOL:
                off_plane += 1
                continue
            if not (0 <= k < nz):
                outside += 1
                continue
            for ref in ct.get("ContourImageSequence", []) or []:
                u = str(ref.get("ReferencedSOPInstanceUID", "") or "")
                if u in sop_slice and sop_slice[u] != k:
                    slice_mismatch += 1
            P = q[:, :2]
            if _segments_cross(P):
                crossing.append(ci + 1)
            par, edge, org = rasterise(P, ny, nx)
            if par is None:
                outside += 1
                continue
            if k not in planes:
                planes[k] = [np.zeros((ny, nx), bool), np.zeros((ny, nx), bool), ny, 0, nx, 0]
            pl = planes[k]
            j0, i0 = org
            h, w = par.shape
            pl[0][j0:j0 + h, i0:i0 + w] ^= par
            pl[1][j0:j0 + h, i0:i0 + w] |= edge
            pl[2:] = [min(pl[2], j0), max(pl[3], j0 + h), min(pl[4], i0), max(pl[5], i0 + w)]
        for t, n in sorted(skipped.items()):
            warnings.append(f"{p}: {what}: {n} {t} contour{'s' if n > 1 else ''} ignored (not a closed area)")
        if degenerate:
            warnings.append(f"{p}: {what}: {degenerate} closed contour(s) with fewer than 3 points ignored")
        if off_plane:
            warnings.append(f"{p}: {what}: {off_plane} contour(s) lie between the scan's slice planes (off every "
                            "slice) and were skipped")
        if outside:
            warnings.append(f"{p}: {what}: {outside} contour(s) lie outside the scan's grid and were skipped")
        if crossing:
            warnings.append(f"{p}: {what}: contour(s) {', '.join(map(str, crossing[:10]))} cross themselves; "
                            "filled by the even-odd rule")
        idx = []
        for k in sorted(planes):
            acc_p, acc_e, ja, jb, ia, ib = planes[k]
            jj, ii = np.nonzero(acc_p[ja:jb, ia:ib] | acc_e[ja:jb, ia:ib])
            idx.append((k * ny + jj + ja) * nx + ii + ia)
        v = np.concatenate(idx) if idx else np.zeros(0, np.int64)
        if v.size == 0:
            warnings.append(f"{p}: {what} has no voxels on the scan" +
                            ("" if r["contours"] else " (it has no contours)"))
        voxels.append(v)
        segments.append(Segment(0, r["name"], r["color"], 0, str(num)))
    if slice_mismatch:
        warnings.append(f"{p}: {slice_mismatch} contour(s) lie on a different slice than the image they reference "
                        "(placed by their patient coordinates)")
    if not any(v.size for v in voxels):
        raise FabricaError(f"'{p}': none of its {len(rois)} ROIs has a closed contour on the scan "
                           f"{scan_name(like)}'s slices ({n_closed} closed planar contours in the file); the "
                           "structure set does not overlap the scan")
    layers = pack_sparse(voxels, tuple(like.array.shape), segments)
    return SegmentationData(layers, A.copy(), segments, meta, warnings).check(f"'{p}'")
