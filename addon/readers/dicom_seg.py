"""DICOM Segmentation (SEG) objects: BINARY, FRACTIONAL and LABELMAP, read into a SegmentationData.

    read(path, like=None) -> SegmentationData

A SEG is one multi-frame file; each frame is one segment's mask on one plane (LABELMAP: all segments' values on
one plane). Frames are placed by their Plane Position (Patient) and the shared / per-frame Plane Orientation and
Pixel Measures onto a regular grid (affine index (i, j, k) -> LPS mm as in addon/volume.py: i along the row
cosine with the column spacing, j along the column cosine with the row spacing, k along row x column):

- with ``like`` (the scan's VolumeData) whose lattice the frames lie on (same orientation and pixel spacing,
  every frame on one of the scan's planes at a whole-pixel offset): the scan's own grid, so nothing needs
  resampling;
- otherwise the SEG's own grid: the bounding box of the frames, slice step = Spacing Between Slices (or the
  smallest gap between frame planes).

FRACTIONAL frames are thresholded: a voxel is in the segment when its stored value >= 0.5 x Maximum Fractional
Value (fraction >= 0.5). Overlapping segments are kept (packed into the fewest layers, the rule of
segdata.pack_masks). Colours: RecommendedDisplayCIELabValue (PS3.3 C.10.7.1.1: L* = v/65535*100, a*, b* =
v/65535*255 - 128) -> sRGB (display-encoded, 0..1, like the other segmentation formats) with the D65 white and no
chromatic adaptation, as the toolkits that write SEGs do (pixelmed, dcmtk / dcmqi / 3D Slicer, highdicom), so
their colours round-trip; the standard's "same form of encoding as the ICC PCS" suggests D50 (``white="D50"``:
Bradford-adapted), which turns their pure blue purple. See ``dicom_lab_to_srgb`` and docs/dicom-seg-rtstruct.md.
Matching with ``like``: FrameOfReferenceUID, ReferencedSeriesSequence and each frame's Source Image references
against the scan's meta (readers/dicom.py); a different scan is refused.

No bpy; pydicom (bundled) + numpy.
"""
from __future__ import annotations

import numpy as np

from ..errors import FabricaError
from ._common import check_path, io_failure, lib
from .dicom_geometry import numbers, plane_axes
from .segdata import Segment, SegmentationData, first_fit

SEG_CLASSES = {"1.2.840.10008.5.1.4.1.1.66.4": "Segmentation Storage",
               "1.2.840.10008.5.1.4.1.1.66.7": "Label Map Segmentation Storage"}
RTSTRUCT_CLASS = "1.2.840.10008.5.1.4.1.1.481.3"
GRID_TOL = 0.01   # voxels: a frame / contour plane within this of a lattice position lies on it

# ---------------------------------------------------------------------------------------------- colour
# sRGB (IEC 61966-2-1) linear RGB -> XYZ; its white (the row sums) is D65 as sRGB defines it
_SRGB_TO_XYZ = np.array([[0.4124, 0.3576, 0.1805],
                         [0.2126, 0.7152, 0.0722],
                         [0.0193, 0.1192, 0.9505]])
WHITE_D65 = _SRGB_TO_XYZ.sum(axis=1)
WHITE_D50 = np.array([0.9642, 1.0, 0.8249])      # the ICC profile connection space illuminant
_BRADFORD = np.array([[0.8951, 0.2664, -0.1614],
                      [-0.7502, 1.7135, 0.0367],
                      [0.0389, -0.0685, 1.0296]])


def _adapt(src_white, dst_white):
    """Bradford chromatic adaptation matrix XYZ(src white) -> XYZ(dst white)."""
    s, d = _BRADFORD @ src_white, _BRADFORD @ dst_white
    return np.linalg.inv(_BRADFORD) @ np.diag(d / s) @ _BRADFORD


def dicom_lab_decode(v):
    """The three unsigned 16-bit values of a DICOM CIELab attribute -> (L*, a*, b*) (PS3.3 C.10.7.1.1)."""
    v = np.asarray(v, np.float64)
    return np.array([v[0] * 100.0 / 65535.0, v[1] * 255.0 / 65535.0 - 128.0, v[2] * 255.0 / 65535.0 - 128.0])


def lab_to_xyz(lab, white):
    L, a, b = lab
    fy = (L + 16.0) / 116.0
    f = np.array([fy + a / 500.0, fy, fy - b / 200.0])
    d = 6.0 / 29.0
    t = np.where(f > d, f ** 3, 3 * d * d * (f - 4.0 / 29.0))
    return t * np.asarray(white, np.float64)


LAB_WHITE = "D65"   # the reading used for segment colours (see the module text)


def dicom_lab_to_linear(v, white=None):
    """DICOM CIELab (3 x uint16) -> linear sRGB (Rec.709 primaries, D65), unclipped.

    ``white="D65"`` (the default, LAB_WHITE): Lab relative to D65 without adaptation (what pixelmed, dcmtk and
    highdicom do, so the colours they write round-trip); ``"D50"``: Lab relative to the ICC PCS illuminant D50,
    Bradford-adapted to sRGB's D65 white (a literal reading of "the same form of encoding as the PCS")."""
    white = white or LAB_WHITE
    if white not in ("D50", "D65"):
        raise FabricaError(f"CIELab white point {white!r}: expected 'D50' or 'D65'")
    if white == "D50":
        xyz = _adapt(WHITE_D50, WHITE_D65) @ lab_to_xyz(dicom_lab_decode(v), WHITE_D50)
    else:
        xyz = lab_to_xyz(dicom_lab_decode(v), WHITE_D65)
    return np.linalg.solve(_SRGB_TO_XYZ, xyz)


def srgb_encode(c):
    c = np.asarray(c, np.float64)
    return np.where(c > 0.0031308, 1.055 * np.abs(c) ** (1 / 2.4) - 0.055, 12.92 * c)


def dicom_lab_to_srgb(v, white=None):
    """DICOM CIELab (3 x uint16) -> display sRGB (r, g, b) in 0..1 (out-of-gamut components clipped)."""
    return tuple(float(x) for x in np.clip(srgb_encode(np.clip(dicom_lab_to_linear(v, white), 0, None)), 0, 1))


# ---------------------------------------------------------------------------------------------- geometry
def _floats(item, key, n, where):
    v = item.get(key) if item is not None else None
    return None if v is None else numbers(v, n, f"{where}: the DICOM tag {key}")


def _group(fg, seq):
    if fg is None or seq not in fg or not len(fg.get(seq)):
        return None
    return fg.get(seq)[0]


def scan_uids(like):
    """The scan's DICOM UIDs from its meta (readers/dicom.py), or None for a scan that is not a DICOM series."""
    m = getattr(like, "meta", None) or {}
    if not (m.get("series_uid") or m.get("frame_of_reference_uid")):
        return None
    return {"series": str(m.get("series_uid") or ""), "for": str(m.get("frame_of_reference_uid") or ""),
            "study": str(m.get("study_uid") or ""), "sops": [str(u) for u in (m.get("sop_instance_uids") or [])]}


def match_scan(p, like, noun, ref_series, ref_sops, ref_for, placed, warnings):
    """Does the file ``p`` (a ``noun``: "SEG", "structure set") belong to the scan ``like``? Its references: the
    series UIDs ``ref_series``, image (SOP instance) UIDs ``ref_sops``, frames of reference ``ref_for`` (sets).
    A scan without DICOM UIDs: a warning (matched by patient coordinates), returns None. A file that references
    neither the scan's series, one of its images nor its frame of reference belongs to another scan: an error.
    Only the frame of reference shared: a warning (``placed`` says how: "placed" / "drawn"). Else returns
    (the scan's uids (scan_uids), series referenced, an image referenced)."""
    uids = scan_uids(like)
    series_txt = ", ".join(sorted(ref_series))
    if uids is None:
        warnings.append(f"{p}: the scan {scan_name(like)} is not a DICOM series (it has no UIDs); the {noun} "
                        f"(series {series_txt or 'unknown'}) is matched to it by patient coordinates only")
        return None
    series_ok = uids["series"] in ref_series
    sop_ok = bool(ref_sops & set(uids["sops"]))
    if not (series_ok or sop_ok or uids["for"] in ref_for):
        raise FabricaError(
            f"'{p}' belongs to a different scan: it references series {series_txt or '(none)'} in frame of "
            f"reference {', '.join(sorted(ref_for)) or '(none)'}, but the scan {scan_name(like)} is series "
            f"{uids['series']} in frame of reference {uids['for'] or '(none)'}")
    if not (series_ok or sop_ok):
        warnings.append(f"{p}: the {noun} references series {series_txt or '(none)'}, not the scan's series "
                        f"{uids['series']}; both share frame of reference {uids['for']}: {placed} by patient "
                        "coordinates")
    return uids, series_ok, sop_ok


def scan_name(like):
    m = getattr(like, "meta", None) or {}
    return f"'{m.get('source', 'the scan')}'"


def grid_overlap(affine, shape, like):
    """Number of voxel centres of the grid (affine, shape (nz, ny, nx)) that fall inside the scan's box."""
    inv = np.linalg.inv(np.asarray(like.affine, float))
    nz, ny, nx = shape
    corners = np.array([[i, j, k, 1.0] for i in (0, nx - 1) for j in (0, ny - 1) for k in (0, nz - 1)])
    idx = (inv @ np.asarray(affine, float) @ corners.T)[:3].T
    lz, ly, lx = like.array.shape
    lo, hi = idx.min(axis=0), idx.max(axis=0)
    box_hi = np.array([lx - 1, ly - 1, lz - 1]) + 0.5
    return bool(np.all(hi >= -0.5) and np.all(lo <= box_hi))


def pack_sparse(voxels, shape, segments):
    """Like segdata.pack_masks, from each segment's flat voxel indices (sorted, unique) instead of full boolean
    masks (a SEG with a hundred segments on a 512 x 512 x 300 grid would need gigabytes of masks): first fit in
    the given order, value 1, 2, ... within each layer."""
    return [L.reshape(shape) for L in first_fit(voxels, segments, int(np.prod(shape)))]


# ---------------------------------------------------------------------------------------------- reading
def _truncated(p):
    """True if a top-level element of the DICOM file ``p`` ends past the end of the file. pydicom reads a
    truncated file without complaint (it keeps what it could parse), so the raw elements are walked here."""
    fr = lib("pydicom.filereader", "pydicom")
    try:
        with open(p, "rb") as fp:
            fr.read_preamble(fp, True)
            meta = fr._read_file_meta_info(fp)
            ts = meta.get("TransferSyntaxUID")
            implicit = bool(ts is not None and ts.is_implicit_VR)
            little = ts is None or ts.is_little_endian
            if ts is not None and ts.is_deflated:
                return False
            for e in fr.data_element_generator(fp, implicit, little):
                if e.length != 0xFFFFFFFF and e.value is not None and len(e.value) < e.length:
                    return True
    except EOFError:
        return True
    except Exception:
        return False
    return False


def _open(path, what):
    pydicom = lib("pydicom")
    p = check_path(path, "file")
    try:
        ds = pydicom.dcmread(p, force=True)
        _ = ds.get("SOPClassUID")
    except Exception as e:
        raise io_failure(p, e, what) from None
    if _truncated(p):
        raise FabricaError(f"'{p}' is truncated or damaged: the file ends inside a DICOM element (expected a "
                           f"complete {what})")
    if "SOPClassUID" not in ds and "MediaStorageSOPClassUID" not in getattr(ds, "file_meta", {}):
        raise FabricaError(f"'{p}' is not a DICOM file (no SOP Class UID); expected a {what}")
    return p, ds


def sop_class(ds):
    uid = ds.get("SOPClassUID") or getattr(ds, "file_meta", {}).get("MediaStorageSOPClassUID")
    uid = str(uid or "")
    try:
        from pydicom.uid import UID
        name = UID(uid).name
    except Exception:
        name = uid
    return uid, name


def _frame_reader(p, ds, n_frames, rows, cols):
    """A function frame(f) -> (rows, cols) array of stored values. Native 1-bit data is unpacked here: its
    frames are packed back to back (not byte aligned when rows x cols is no multiple of 8), which pydicom's
    per-frame decoding does not handle."""
    ts = getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)
    bits = int(ds.get("BitsAllocated", 8) or 8)
    if "PixelData" not in ds:
        raise FabricaError(f"'{p}': the SEG holds no pixel data")
    encapsulated = bool(ts is not None and getattr(ts, "is_encapsulated", False))
    if bits == 1 and not encapsulated:
        data = np.frombuffer(ds.PixelData, np.uint8)
        n = rows * cols
        need = (n * n_frames + 7) // 8
        if data.size < need:
            raise FabricaError(f"'{p}' is truncated or damaged: its 1-bit pixel data holds {data.size} bytes, "
                               f"{n_frames} frames of {rows} x {cols} need {need}")

        def frame(f):
            off = f * n
            chunk = data[off // 8:(off + n + 7) // 8 + 1]
            return np.unpackbits(chunk, bitorder="little")[off % 8:off % 8 + n].reshape(rows, cols)
        return frame
    if not encapsulated:
        per = rows * cols * (bits // 8)
        if len(ds.PixelData) < per * n_frames:
            raise FabricaError(f"'{p}' is truncated or damaged: its pixel data holds {len(ds.PixelData)} bytes, "
                               f"{n_frames} frames of {rows} x {cols} x {bits} bits need {per * n_frames}")

    from .dicom import decode  # the scans' decoder: pydicom for native / RLE, the bundled imagecodecs for JPEG*

    def frame(f):
        return np.asarray(decode(p, ds, frame=f, n_frames=n_frames, where="SEG")).reshape(rows, cols)
    return frame


def read(path, like=None) -> SegmentationData:
    """A DICOM SEG file -> SegmentationData (see the module text). ``like``: the scan's VolumeData or None."""
    p, ds = _open(path, "DICOM SEG")
    uid, name = sop_class(ds)
    if uid not in SEG_CLASSES:
        hint = " (an RT Structure Set: read it with readers.rtstruct)" if uid == RTSTRUCT_CLASS else ""
        raise FabricaError(f"'{p}' is not a DICOM SEG: its SOP class is {name or 'missing'} ({uid or '-'})"
                           f"{hint}; expected Segmentation Storage (1.2.840.10008.5.1.4.1.1.66.4)")
    stype = str(ds.get("SegmentationType", "") or "").upper()
    if stype not in ("BINARY", "FRACTIONAL", "LABELMAP"):
        raise FabricaError(f"'{p}': unsupported SegmentationType {stype or '(missing: damaged or truncated?)'}; "
                           "expected BINARY, FRACTIONAL or LABELMAP")
    warnings = []
    try:
        rows, cols = int(ds.Rows), int(ds.Columns)
        n_frames = int(ds.get("NumberOfFrames", 1) or 1)
    except (AttributeError, TypeError, ValueError):
        raise FabricaError(f"'{p}': Rows / Columns / NumberOfFrames are missing or unreadable") from None
    if rows <= 0 or cols <= 0 or n_frames <= 0:
        raise FabricaError(f"'{p}': the SEG has {n_frames} frames of {rows} x {cols} pixels")

    # segments
    segs, seg_by_number = [], {}
    for item in ds.get("SegmentSequence", []) or []:
        try:
            num = int(item.SegmentNumber)
        except (AttributeError, TypeError, ValueError):
            raise FabricaError(f"'{p}': a Segment Sequence item has no readable Segment Number") from None
        if stype == "LABELMAP" and num == 0:
            continue  # the background
        label = str(item.get("SegmentLabel", "") or f"Segment {num}")
        lab = item.get("RecommendedDisplayCIELabValue")
        color = None
        if lab is not None:
            try:
                lab = [int(v) for v in lab]
                if len(lab) != 3 or min(lab) < 0 or max(lab) > 65535:
                    raise ValueError
                color = dicom_lab_to_srgb(lab)
            except (TypeError, ValueError):
                warnings.append(f"{p}: segment '{label}' has an unreadable colour {lab!r}; ignored")
                color = None
        if num in seg_by_number:
            raise FabricaError(f"'{p}': two segments share Segment Number {num}")
        s = Segment(0, label, color, 0, str(num))
        seg_by_number[num] = s
        segs.append((num, s, lab))
    if not segs:
        raise FabricaError(f"'{p}': the SEG's Segment Sequence is empty; there is nothing to import")

    # geometry of every frame
    shared = _group(ds, "SharedFunctionalGroupsSequence")
    per = ds.get("PerFrameFunctionalGroupsSequence") or []
    if len(per) != n_frames:
        raise FabricaError(f"'{p}': {n_frames} frames but {len(per)} Per-Frame Functional Groups items (the file "
                           "is damaged or truncated)")

    def fg_value(fg, seq, key, n):
        v = _floats(_group(fg, seq), key, n, p)
        return v if v is not None else _floats(_group(shared, seq), key, n, p)

    iop0, ps0 = None, None
    ipps, seg_nums, refs = np.zeros((n_frames, 3)), [], []
    for f, fg in enumerate(per):
        iop = fg_value(fg, "PlaneOrientationSequence", "ImageOrientationPatient", 6)
        ps = fg_value(fg, "PixelMeasuresSequence", "PixelSpacing", 2)
        ipp = fg_value(fg, "PlanePositionSequence", "ImagePositionPatient", 3)
        if iop is None or ps is None or ipp is None:
            missing = [n for n, v in (("Plane Orientation (Patient)", iop), ("Pixel Spacing", ps),
                                      ("Plane Position (Patient)", ipp)) if v is None]
            raise FabricaError(f"'{p}': frame {f + 1} has no {' / '.join(missing)}; the SEG cannot be placed in "
                               "patient space (a SEG of a slide microscopy image or without a frame of "
                               "reference is not supported)")
        if iop0 is None:
            iop0, ps0 = iop, ps
        elif np.max(np.abs(iop - iop0)) > 1e-4 or np.max(np.abs(ps - ps0)) > 1e-4 * max(ps0.max(), 1e-6):
            raise FabricaError(f"'{p}': the frames do not share one orientation and pixel spacing (frame {f + 1}: "
                               f"{list(np.round(iop, 5))} / {list(ps)} mm, frame 1: {list(np.round(iop0, 5))} / "
                               f"{list(ps0)} mm); a SEG on several image planes is not supported")
        ipps[f] = ipp
        if stype != "LABELMAP":
            si = _group(fg, "SegmentIdentificationSequence") or _group(shared, "SegmentIdentificationSequence")
            try:
                sn = int(si.ReferencedSegmentNumber)
            except (AttributeError, TypeError, ValueError):
                raise FabricaError(f"'{p}': frame {f + 1} names no Referenced Segment Number") from None
            if sn not in seg_by_number:
                raise FabricaError(f"'{p}': frame {f + 1} belongs to segment {sn}, which the Segment Sequence does "
                                   f"not describe (it has {sorted(seg_by_number)})")
            seg_nums.append(sn)
        r = set()
        for d in fg.get("DerivationImageSequence", []) or []:
            for s in d.get("SourceImageSequence", []) or []:
                if s.get("ReferencedSOPInstanceUID"):
                    r.add(str(s.ReferencedSOPInstanceUID))
        refs.append(r)
    if np.any(ps0 <= 0):
        raise FabricaError(f"'{p}': Pixel Spacing {list(ps0)} must be positive")
    row, col, normal = plane_axes(iop0, p)
    spacing_between = _floats(_group(shared, "PixelMeasuresSequence"), "SpacingBetweenSlices", 1, p)

    # matching against the scan
    seg_for = str(ds.get("FrameOfReferenceUID", "") or "")
    ref_series = {str(it.get("SeriesInstanceUID", "")) for it in ds.get("ReferencedSeriesSequence", []) or []}
    ref_series.discard("")
    meta = {"format": "dicom-seg", "source": p, "segmentation_type": stype, "sop_class_uid": uid,
            "series_uid": str(ds.get("SeriesInstanceUID", "") or ""), "frame_of_reference_uid": seg_for,
            "referenced_series_uids": sorted(ref_series), "color_space": "sRGB", "lab_white": LAB_WHITE,
            "segment_lab": {s.source_id: (list(lab) if lab is not None else None) for _, s, lab in segs}}
    if stype == "FRACTIONAL":
        try:
            maxf = int(ds.get("MaximumFractionalValue"))
        except (TypeError, ValueError):
            raise FabricaError(f"'{p}': a FRACTIONAL SEG without a readable Maximum Fractional Value") from None
        if maxf <= 0:
            raise FabricaError(f"'{p}': Maximum Fractional Value {maxf} must be positive")
        meta["maximum_fractional_value"] = maxf
        meta["fractional_type"] = str(ds.get("SegmentationFractionalType", "") or "")
        meta["fractional_threshold"] = 0.5
    all_refs = set().union(*refs) if refs else set()
    match = None
    if like is None:
        warnings.append(f"{p}: no scan was given; the segmentation keeps its own grid")
    else:
        match = match_scan(p, like, "SEG", ref_series, all_refs, {seg_for} - {""}, "placed", warnings)
    if match is not None:
        uids, series_ok, sop_ok = match
        if (series_ok or sop_ok) and seg_for and uids["for"] and seg_for != uids["for"]:
            warnings.append(f"{p}: the SEG's frame of reference {seg_for} differs from the scan's {uids['for']} "
                            "although it references the scan's images; placed by patient coordinates")
        missing = all_refs - set(uids["sops"])
        if series_ok and missing:
            warnings.append(f"{p}: {len(missing)} image(s) the SEG's frames derive from are not in the scan's "
                            f"series {uids['series']} (e.g. {sorted(missing)[0]}): the series may be "
                            "incomplete; frames are placed by patient coordinates")
        meta["matched_series_uid"] = uids["series"] if (series_ok or sop_ok) else ""

    # the grid
    base = np.eye(4)
    base[:3, 0], base[:3, 1] = row * ps0[1], col * ps0[0]
    grid = None
    if like is not None:
        A = np.asarray(like.affine, float)
        if np.allclose(A[:3, 0], base[:3, 0], atol=1e-4 * ps0.max()) and \
                np.allclose(A[:3, 1], base[:3, 1], atol=1e-4 * ps0.max()) and \
                abs(abs(np.dot(A[:3, 2], normal)) - np.linalg.norm(A[:3, 2])) < 1e-6 * np.linalg.norm(A[:3, 2]):
            idx = (np.linalg.inv(A) @ np.c_[ipps, np.ones(n_frames)].T)[:3].T
            if np.all(np.abs(idx - np.round(idx)) < GRID_TOL):
                grid = (A, tuple(like.array.shape), np.round(idx).astype(int))
                meta["grid"] = "scan"
    if grid is None:
        d = ipps @ normal
        planes = np.unique(np.round(d, 4))
        if spacing_between is not None and spacing_between[0] > 0:
            step = float(spacing_between[0])
        elif planes.size > 1:
            step = float(np.min(np.diff(planes)))
        else:
            t = _floats(_group(shared, "PixelMeasuresSequence"), "SliceThickness", 1, p)
            step = float(t[0]) if t is not None and t[0] > 0 else 1.0
        base[:3, 2] = normal * step
        base[:3, 3] = ipps[int(np.argmin(d))]
        idx = (np.linalg.inv(base) @ np.c_[ipps, np.ones(n_frames)].T)[:3].T
        if np.any(np.abs(idx - np.round(idx)) >= GRID_TOL):
            bad = int(np.argmax(np.max(np.abs(idx - np.round(idx)), axis=1)))
            raise FabricaError(f"'{p}': the frames are not on one regular grid (frame {bad + 1} at "
                               f"{list(np.round(ipps[bad], 3))} mm is off the lattice of spacing "
                               f"{ps0[1]:.4g} x {ps0[0]:.4g} x {step:.4g} mm)")
        idx = np.round(idx).astype(int)
        lo = idx.min(axis=0)
        idx = idx - lo
        base[:3, 3] = base[:3, 3] + base[:3, :3] @ lo
        hi = idx.max(axis=0)
        shape = (int(hi[2]) + 1, int(hi[1]) + rows, int(hi[0]) + cols)
        grid = (base, shape, idx)
        meta["grid"] = "own"
        if like is not None and not grid_overlap(base, shape, like):
            raise FabricaError(f"'{p}': the segmentation does not overlap the scan {scan_name(like)} (its frames "
                               f"lie at {list(np.round(ipps.min(axis=0), 1))} .. "
                               f"{list(np.round(ipps.max(axis=0), 1))} mm in patient space)")
    affine, shape, idx = grid
    nz, ny, nx = shape

    # pixels -> flat voxel indices per segment
    frame = _frame_reader(p, ds, n_frames, rows, cols)
    maxf = meta.get("maximum_fractional_value")
    parts = {num: [] for num, _, _ in segs}
    outside = 0
    for f in range(n_frames):
        i0, j0, k = (int(v) for v in idx[f])
        if not (0 <= k < nz) or i0 >= nx or j0 >= ny or i0 + cols <= 0 or j0 + rows <= 0:
            outside += 1
            continue
        a = frame(f)
        if stype == "LABELMAP":
            px = np.flatnonzero(a)
            vals = a.reshape(-1)[px]
        elif stype == "BINARY":
            px = np.flatnonzero(a)
        else:
            px = np.flatnonzero(2 * a.astype(np.int64) >= maxf)
        if not px.size:
            continue
        gj, gi = px // cols + j0, px % cols + i0
        ok = (gi >= 0) & (gi < nx) & (gj >= 0) & (gj < ny)
        flat = ((k * ny + gj) * nx + gi)[ok]
        if stype == "LABELMAP":
            vals = vals[ok]
            for num in np.unique(vals).tolist():
                if num in parts:
                    parts[num].append(flat[vals == num])
        else:
            parts[seg_nums[f]].append(flat)
    if outside:
        if outside == n_frames:
            raise FabricaError(f"'{p}': none of its {n_frames} frames lies within the scan {scan_name(like)}; "
                               "the segmentation does not overlap the scan")
        warnings.append(f"{p}: {outside} of {n_frames} frames lie outside the scan's grid and were dropped")
    voxels, segments = [], []
    for num, s, _ in segs:
        v = np.unique(np.concatenate(parts[num])) if parts[num] else np.zeros(0, np.int64)
        if v.size == 0:
            warnings.append(f"{p}: segment '{s.name}' (number {num}) has no voxels" +
                            (" at or above the 0.5 threshold" if stype == "FRACTIONAL" else ""))
        voxels.append(v)
        segments.append(s)
    layers = pack_sparse(voxels, shape, segments)
    return SegmentationData(layers, affine, segments, meta, warnings).check(f"'{p}'")
