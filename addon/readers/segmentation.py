"""Segmentations of every kind -> SegmentationData, and onto the scan's grid as structures.

    detect_segmentation(path) -> 'seg.nrrd' | 'labelmap' | 'dicom-seg' | 'rtstruct'
    read_segmentation(path, like=None, table=None, *, fmt=None, frame=None) -> SegmentationData
        on its own grid; ``like`` (the scan's VolumeData) is handed to the DICOM readers (RTSTRUCT contours are
        rasterised on the scan's grid)
    resample(seg, like) -> SegmentationData on ``like``'s grid (nearest label in world space, with a note)
    structures(seg) -> Structures: one id per segment, the overlaps resolved into one label volume by priority
    resolve(index, ids, rank, hidden=()) -> the winning id per overlap voxel

Sources: 3D Slicer .seg.nrrd through Slicer's own reader ``slicerio`` (names, colours, label values, layers);
NIfTI / NRRD label maps with an optional class table (label_tables: ITK-SNAP, FreeSurfer / Slicer LUTs, CSV,
JSON, the built-in TotalSegmentator table); DICOM files by SOP Class UID: SEG -> readers/dicom_seg.py,
RTSTRUCT -> readers/rtstruct.py (each ``read(path, like) -> SegmentationData``; imported lazily).

Overlaps (docs/segmentations.md): every segment becomes one structure id. Where segments of different layers
overlap, the one label volume holds the id of the structure with the highest rank (default: the smaller
structure on top, so nested structures stay visible); the overlap voxels and every layer's id there are kept
(``Structures.overlap_index`` / ``overlap_ids``) so the render can resolve them again when the user changes the
order or hides a structure (render/labels.py). No bpy.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from ..errors import FabricaError
from ._common import MAX_LABEL_ID, check_path, int_labels
from .segdata import Segment, SegmentationData

SOP_SEG = "1.2.840.10008.5.1.4.1.1.66.4"
SOP_LABELMAP_SEG = "1.2.840.10008.5.1.4.1.1.66.7"  # Label Map Segmentation Storage (readers/dicom_seg.py reads both)
SOP_RTSTRUCT = "1.2.840.10008.5.1.4.1.1.481.3"


def _is_seg_nrrd(p):
    if p.lower().endswith(".seg.nrrd"):
        return True
    if not p.lower().endswith((".nrrd", ".nhdr")):
        return False
    try:
        with open(p, "rb") as f:
            head = f.read(65536)
    except OSError:
        return False
    end = head.find(b"\n\n")
    return b"Segment0_" in (head if end < 0 else head[:end])


def _dicom_sop(p):
    try:
        import pydicom
    except ImportError:
        raise FabricaError("reading DICOM segmentations needs pydicom (bundled with Fabrica): the extension's "
                           "wheels are missing") from None
    try:
        ds = pydicom.dcmread(p, stop_before_pixels=True, specific_tags=["SOPClassUID"])
    except Exception as e:  # noqa: BLE001 - a corrupt header
        raise FabricaError(f"cannot read the DICOM file '{p}': {type(e).__name__}: {e}") from None
    return str(getattr(ds, "SOPClassUID", ""))


def detect_segmentation(path) -> str:
    p = check_path(path, "file")
    from . import detect_format, is_dicom_file
    if is_dicom_file(p) or p.lower().endswith((".dcm", ".dicom")):
        sop = _dicom_sop(p)
        if sop in (SOP_SEG, SOP_LABELMAP_SEG):
            return "dicom-seg"
        if sop == SOP_RTSTRUCT:
            return "rtstruct"
        raise FabricaError(f"'{p}' is a DICOM file of SOP class {sop or '(none)'}, not a segmentation: "
                           f"expected DICOM SEG ({SOP_SEG}) or RTSTRUCT ({SOP_RTSTRUCT})")
    if _is_seg_nrrd(p):
        return "seg.nrrd"
    fmt = detect_format(p)
    if fmt in ("nifti", "nrrd"):
        return "labelmap"
    raise FabricaError(f"'{p}' is a {fmt} file: segmentations are Slicer .seg.nrrd, NIfTI / NRRD label maps, "
                       "DICOM SEG or DICOM RTSTRUCT files")


def _dicom_reader(kind, p, like):
    mod = {"dicom-seg": "dicom_seg", "rtstruct": "rtstruct"}[kind]
    import importlib
    try:
        reader = importlib.import_module(f"{__package__}.{mod}")
    except ModuleNotFoundError as e:
        if e.name and e.name.endswith(mod):
            name = {"dicom-seg": "DICOM SEG", "rtstruct": "DICOM RTSTRUCT"}[kind]
            raise FabricaError(f"'{p}': {name} files are not supported yet in this version of Fabrica") from None
        raise
    seg = reader.read(p, like)
    if not isinstance(seg, SegmentationData):
        raise FabricaError(f"'{p}': the {mod} reader returned {type(seg).__name__}, not SegmentationData")
    return seg


def _read_seg_nrrd(p):
    from ._common import lib
    slicerio = lib("slicerio", "slicerio")
    try:
        s = slicerio.read_segmentation(p)
    except FabricaError:
        raise
    except Exception as e:  # noqa: BLE001 - the reader's own message says what is wrong
        raise FabricaError(f"cannot read the Slicer segmentation '{p}': {type(e).__name__}: {e}") from None
    vox = s.get("voxels")
    if vox is None or np.asarray(vox).size == 0:
        raise FabricaError(f"'{p}': the segmentation holds no voxels")
    vox = np.asarray(vox)
    what = f"segmentation '{p}'"
    if vox.ndim == 3:
        layers = [vox.transpose(2, 1, 0)]
    elif vox.ndim == 4:
        layers = [vox[i].transpose(2, 1, 0) for i in range(vox.shape[0])]
    else:
        raise FabricaError(f"{what}: expected 3D voxels or 4D layers, got shape {vox.shape}")
    layers = [int_labels(L, what) for L in layers]
    aff = np.asarray(s["ijkToLPS"], np.float64)
    segs, warnings = [], []
    for n, si in enumerate(s.get("segments") or []):
        layer = int(si.get("layer", 0))
        value = int(si.get("labelValue", n + 1))
        name = str(si.get("name") or si.get("id") or f"Segment {n + 1}")
        col = si.get("color")
        col = tuple(float(min(max(c, 0.0), 1.0)) for c in col[:3]) if col is not None and len(col) >= 3 else None
        if not (0 <= layer < len(layers)):
            raise FabricaError(f"{what}: segment '{name}' is in layer {layer}; the file has {len(layers)}")
        segs.append(Segment(value, name, col, layer, str(si.get("id", ""))))
    meta = {"format": "seg.nrrd", "source": p}
    return SegmentationData(layers, aff, segs, meta, warnings).check(what)


def _read_labelmap(p, table, frame):
    from . import load_labels
    from .label_tables import read_table
    what = f"label map '{p}'"
    lab, aff = load_labels(p, None, frame, "label map")
    present = np.flatnonzero(np.bincount(lab.ravel(), minlength=1))
    present = present[present > 0]
    tab = read_table(table) if table else None
    warnings, segs = [], []
    entries = tab.entries if tab is not None else {}
    missing = []
    for v in present:
        v = int(v)
        if v in entries:
            name, col = entries[v]
        else:
            name, col = f"Label {v}", None
            if tab is not None:
                missing.append(v)
        segs.append(Segment(v, name, col, 0, str(v)))
    if missing:
        warnings.append(f"{len(missing)} label value(s) of '{os.path.basename(p)}' have no entry in the class "
                        f"table '{os.path.basename(tab.source)}' (e.g. {', '.join(map(str, missing[:5]))}): kept, "
                        "named 'Label N'")
    if tab is not None:
        empty = sorted(set(entries) - set(int(v) for v in present))
        if empty:
            ex = ", ".join(f"{entries[i][0]} ({i})" for i in empty[:3])
            warnings.append(f"{len(empty)} class-table entr{'y has' if len(empty) == 1 else 'ies have'} no voxels in "
                            f"'{os.path.basename(p)}' (e.g. {ex}): not listed")
    meta = {"format": "labelmap", "source": p, "table": tab.source if tab is not None else ""}
    return SegmentationData([lab], np.asarray(aff, np.float64), segs, meta, warnings).check(what)


def read_segmentation(path, like=None, table=None, *, fmt=None, frame=None) -> SegmentationData:
    """Read any segmentation (see the module doc) on its own grid. ``table``: a class table file (or the name of
    a built-in one) for a plain label map; ignored (with a note) for formats that carry their own names."""
    p = check_path(path, "file")
    kind = fmt or detect_segmentation(p)
    if kind == "seg.nrrd":
        seg = _read_seg_nrrd(p)
    elif kind == "labelmap":
        seg = _read_labelmap(p, table, frame)
    elif kind in ("dicom-seg", "rtstruct"):
        seg = _dicom_reader(kind, p, like)
    else:
        raise FabricaError(f"unknown segmentation format '{kind}'")
    if table and kind != "labelmap":
        seg.warnings.append(f"'{os.path.basename(p)}' carries its own segment names: the class table was not used")
    return seg


# ----------------------------------------------------------------------------------------------- grids
def _same_grid(aff, shape, like_aff, like_shape):
    sp = np.linalg.norm(like_aff[:3, :3], axis=0)
    return tuple(shape) == tuple(like_shape) and float(np.max(np.abs(aff - like_aff))) <= 1e-3 * float(sp.max())


def _grid_text(aff, shape):
    sp = np.linalg.norm(aff[:3, :3], axis=0)
    return (f"{shape[2]}x{shape[1]}x{shape[0]} voxels of {' x '.join(f'{v:.4g}' for v in sp)} mm at "
            f"({', '.join(f'{v:.1f}' for v in aff[:3, 3])}) mm")


def _resample_layer(layer, m, like_shape, slab=16):
    """Nearest neighbour: target voxel (i, j, k) takes the source voxel round(m @ (i, j, k, 1)); 0 outside."""
    nz, ny, nx = like_shape
    sz, sy, sx = layer.shape
    out = np.zeros(like_shape, np.int32)
    jj, ii = np.meshgrid(np.arange(ny, dtype=np.float64), np.arange(nx, dtype=np.float64), indexing="ij")
    base = m[:3, 0, None, None] * ii + m[:3, 1, None, None] * jj + m[:3, 3, None, None]  # (3, ny, nx)
    for k in range(nz):
        q = base + m[:3, 2, None, None] * k
        q = np.floor(q + 0.5 + 1e-9).astype(np.int64)
        ok = (q[0] >= 0) & (q[0] < sx) & (q[1] >= 0) & (q[1] < sy) & (q[2] >= 0) & (q[2] < sz)
        if ok.any():
            out[k][ok] = layer[q[2][ok], q[1][ok], q[0][ok]]
    return out


def resample(seg: SegmentationData, like) -> SegmentationData:
    """``seg`` on the grid of ``like`` (a VolumeData): unchanged when the grids agree (within 1e-3 of a voxel),
    exactly transposed / flipped when only the axis order differs, else by nearest label in world space (with a
    note). A segmentation that does not overlap the scan is refused; segments resampling loses are noted."""
    like_aff = np.asarray(like.affine, np.float64)
    like_shape = tuple(like.array.shape)
    src = os.path.basename(str(seg.meta.get("source", "the segmentation")))
    if _same_grid(seg.affine, seg.shape, like_aff, like_shape):
        return seg
    from . import _reorient
    if sorted(seg.shape) == sorted(like_shape):
        re = [_reorient(L, seg.affine, like_aff) for L in seg.layers]
        if all(r is not None and r.shape == like_shape for r in re):
            return SegmentationData(re, like_aff, seg.segments, dict(seg.meta), list(seg.warnings))
    try:
        m = np.linalg.inv(seg.affine) @ like_aff
    except np.linalg.LinAlgError:
        raise FabricaError(f"'{src}': its voxel-to-world matrix is singular") from None
    before = [np.bincount(L.ravel(), minlength=1) for L in seg.layers]
    layers = [_resample_layer(L, m, like_shape) for L in seg.layers]
    after = [np.bincount(L.ravel(), minlength=1) for L in layers]
    if not any(a[1:].any() for a in after):
        raise FabricaError(f"'{src}' does not overlap the scan: its grid ({_grid_text(seg.affine, seg.shape)}, "
                           f"LPS) and the scan's ({_grid_text(like_aff, like_shape)}) share no labelled voxel")
    warnings = list(seg.warnings)
    warnings.append(f"'{src}' is on another grid than the scan ({_grid_text(seg.affine, seg.shape)} vs "
                    f"{_grid_text(like_aff, like_shape)}): resampled onto the scan's grid by nearest label in "
                    "world space")
    lost = [s.name for s in seg.segments
            if s.value < len(before[s.layer]) and before[s.layer][s.value] > 0
            and (s.value >= len(after[s.layer]) or after[s.layer][s.value] == 0)]
    if lost:
        warnings.append(f"{len(lost)} segment(s) of '{src}' have no voxel on the scan's grid (outside it, or "
                        f"thinner than its voxels): {', '.join(lost[:5])}")
    return SegmentationData(layers, like_aff, seg.segments, dict(seg.meta), warnings)


# ----------------------------------------------------------------------------------------------- structures
@dataclass
class Structures:
    """The segments on the scan's grid as structure ids: ``labels`` (uint16, the resolved label volume),
    ``entries`` ([{id, name, color, voxels, layer, source_id, rank}], file order), the overlap voxels
    (``overlap_index``: flat indices into labels, sorted; ``overlap_ids``: (n, n_layers) uint16, each layer's id
    there, 0 = none) and notes."""
    labels: np.ndarray
    entries: list
    overlap_index: np.ndarray
    overlap_ids: np.ndarray
    warnings: list = field(default_factory=list)


def default_ranks(entries):
    """{id: rank}: the smaller structure ranks higher (drawn on top where structures overlap); ties by id."""
    order = sorted(entries, key=lambda e: (-int(e["voxels"]), -int(e["id"])))
    return {int(e["id"]): r + 1 for r, e in enumerate(order)}


def resolve(ids, rank, hidden=()):
    """The winning id per overlap voxel: ids (n, L) uint16 (0 = none); rank {id: int} (higher on top; missing ids
    rank 0); hidden ids rank below every visible one (a hidden structure gives way to the one beneath)."""
    ids = np.asarray(ids)
    if ids.size == 0:
        return np.zeros(ids.shape[0], np.uint16)
    n_ids = int(ids.max()) + 1
    hidden = {int(i) for i in hidden}
    N = len(rank) + 1
    R = np.zeros(n_ids, np.int64)  # ids without a rank: 0, below every ranked one
    dense = {int(i): n + 1 for n, i in enumerate(sorted(rank, key=lambda i: (rank[i], int(i))))}  # any ints
    for i, r in dense.items():
        if 0 < i < n_ids:
            R[i] = r + (0 if i in hidden else N)  # hidden ranks 1..N-1, visible above N
    R[0] = -1
    r = R[ids]
    return ids[np.arange(ids.shape[0]), np.argmax(r, axis=1)].astype(np.uint16)


def structures(seg: SegmentationData, like_shape=None) -> Structures:
    """Give every segment an id and resolve overlaps by the default rank. Ids: the segments' own values when
    they are unique across layers (a label map's values, a one-layer .seg.nrrd's label values), else 1, 2, ...
    in the file's order."""
    seg.check()
    if like_shape is not None and tuple(seg.shape) != tuple(like_shape):
        raise FabricaError(f"the segmentation {seg.shape[::-1]} is not on the scan's grid {tuple(like_shape)[::-1]}")
    vals = [s.value for s in seg.segments]
    own = len(set(vals)) == len(vals)
    warnings = list(seg.warnings)
    segs = list(seg.segments)
    # values present in a layer without a segment entry: kept as "Label N"
    extra = []
    for li, L in enumerate(seg.layers):
        present = np.flatnonzero(np.bincount(L.ravel().astype(np.int64), minlength=1))
        known = {s.value for s in segs if s.layer == li}
        for v in present[present > 0]:
            if int(v) not in known:
                extra.append(Segment(int(v), f"Label {int(v)}", None, li, ""))
    if extra:
        warnings.append(f"{len(extra)} label value(s) have no segment entry in the file "
                        f"({', '.join(str(s.value) for s in extra[:5])}): kept, named 'Label N'")
        segs += extra
        vals = [s.value for s in segs]
        own = own and len(set(vals)) == len(vals)
    ids = [s.value if own else n + 1 for n, s in enumerate(segs)]
    if max(ids, default=0) > MAX_LABEL_ID:
        raise FabricaError(f"the segmentation has {len(ids)} segments; Fabrica takes at most {MAX_LABEL_ID}")
    id_layers = []
    for li, L in enumerate(seg.layers):
        lut = np.zeros(int(L.max()) + 1 if L.size else 1, np.uint16)
        for s, i in zip(segs, ids):
            if s.layer == li and s.value < len(lut):
                lut[s.value] = i
        id_layers.append(lut[L])
    counts = np.zeros(max(ids, default=0) + 1, np.int64)
    for IL in id_layers:
        c = np.bincount(IL.ravel(), minlength=len(counts))
        counts += c[:len(counts)]
    entries = [{"id": int(i), "name": s.name, "color": s.color, "voxels": int(counts[i]), "layer": int(s.layer),
                "source_id": s.source_id} for s, i in zip(segs, ids)]
    empty = [e["name"] for e in entries if e["voxels"] == 0]
    if empty:
        warnings.append(f"{len(empty)} segment(s) have no voxels: {', '.join(empty[:5])} (not listed)")
    entries = [e for e in entries if e["voxels"] > 0]
    if not entries:
        raise FabricaError(f"'{os.path.basename(str(seg.meta.get('source', 'the segmentation')))}' holds no "
                           "labelled voxel")
    rank = default_ranks(entries)
    for e in entries:
        e["rank"] = rank[e["id"]]
    labels = id_layers[0].copy()
    if len(id_layers) == 1:
        return Structures(labels, entries, np.zeros(0, np.int64), np.zeros((0, 1), np.uint16), warnings)
    nonzero = np.zeros(labels.shape, np.uint8)
    for IL in id_layers:
        nonzero += IL > 0
    for IL in id_layers[1:]:  # voxels in exactly one layer: that layer's id
        one = (labels == 0) & (IL > 0)
        labels[one] = IL[one]
    index = np.flatnonzero(nonzero > 1)
    ov = np.stack([IL.ravel()[index] for IL in id_layers], axis=1).astype(np.uint16)
    if index.size:
        labels.ravel()[index] = resolve(ov, rank)
        warnings.append(f"{index.size} voxels lie in more than one structure: the smaller structure is drawn on "
                        "top (change the order in the Structures list)")
    return Structures(labels, entries, index.astype(np.int64), ov, warnings)


def structure_mask(labels, overlap_index, overlap_ids, sid):
    """Boolean mask of every voxel structure ``sid`` covers (overlaps included): the inverse of ``structures``."""
    m = np.asarray(labels) == sid
    if len(overlap_index):
        flat = m.reshape(-1)
        flat[overlap_index] = np.any(np.asarray(overlap_ids) == sid, axis=1)
    return m
