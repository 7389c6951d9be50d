"""Scans larger than the machine: a cheap header read, crop and box-filtered downsampling applied while reading.

``header(path, ...)`` reads only what a reader knows before the pixel data (shape, voxel type, affine, frames):
NIfTI / NRRD headers, a raw file's layout, a .npy header, TIFF page descriptions, DICOM headers (no pixel data),
a VDB's metadata. ``Reduction`` is a crop box (voxel indices, or millimetres through the affine) and an integer
downsampling factor per axis; ``read_reduced`` reads the scan slab by slab (a few output planes of source data at
a time: nibabel's dataobj slices, seek + read for raw / .npy / raw-encoded NRRD, a zlib stream for gzip NRRD, one
DICOM slice or TIFF page after the other), crops and box-filters each slab, and returns the reduced VolumeData:
the full-resolution float32 array is never made. Formats without a slab path (enhanced multi-frame DICOM,
.vdb, Fortran-ordered .npy, NRRD with a frame axis or skips) are read whole and then reduced (``Header.slabs``
False: the estimate counts the whole source array then).

Box filter: the hierarchy's definition (``addon/boxfilter.py``, also the unsharp hierarchy's) per axis: output voxel ``b`` along an axis with
factor ``f`` is the mean of source voxels ``[s + b*f, min(s + (b+1)*f, e))`` (``s .. e``: the crop box), the
last block ragged when ``f`` does not divide the box (the mean of the voxels present, nothing padded). Integer
voxels are summed exactly (the hierarchy's accumulator rule), floats in float64; one float64 division, then
float32. The affine keeps full blocks' centres exact: output index ``b`` maps to source index
``s + b*f + (f-1)/2``; the ragged last block's true centre lies ``(f - c)/2`` source voxels nearer (``c`` voxels
in it) -- the same convention as the hierarchy's levels (docs/large-scans.md).
"""
from __future__ import annotations

import math
import os
import zlib
from dataclasses import dataclass, field

import numpy as np

from ..boxfilter import acc_dtype, reduce_axis

from ..errors import FabricaError
from ..volume import MAX_VOXELS, finalize
from ._common import apply_scaling, as_native, check_path, io_failure, lib, pick_frame, spacing3

SLAB_BYTES = 8 << 20  # source bytes read per slab (at least one output plane's worth of source planes)


@dataclass
class Header:
    """What an import will read, known before its pixel data: ``shape`` (nz, ny, nx) of the one 3D volume (the
    chosen frame), ``dtype`` the source voxel type (before the float32 conversion), ``affine`` (LPS mm; None
    where the format has none before reading), ``slabs`` whether ``read_reduced`` can read it slab by slab,
    ``frames`` the frames in the file."""
    path: str
    fmt: str
    shape: tuple
    dtype: np.dtype
    affine: np.ndarray | None = None
    slabs: bool = True
    frames: int = 1
    extra: dict = field(default_factory=dict)

    @property
    def voxels(self):
        return int(math.prod(self.shape))

    @property
    def source_bytes(self):
        return self.voxels * int(np.dtype(self.dtype).itemsize)


@dataclass
class Reduction:
    """A crop box and a downsampling factor. ``box`` = ((i0, i1), (j0, j1), (k0, k1)) half-open voxel ranges
    along x, y, z of the source; ``factor`` = (fx, fy, fz) integers >= 1."""
    box: tuple
    factor: tuple = (1, 1, 1)

    def out_shape(self):
        """(nz, ny, nx) of the reduced volume: ceil(box length / factor) per axis."""
        n = [-(-(hi - lo) // f) for (lo, hi), f in zip(self.box, self.factor)]
        return (n[2], n[1], n[0])

    def is_identity(self, shape):
        nz, ny, nx = shape
        return tuple(self.factor) == (1, 1, 1) and tuple(self.box) == ((0, nx), (0, ny), (0, nz))


# ----------------------------------------------------------------------------------------------- options
def _factor(downsample):
    if downsample is None:
        return (1, 1, 1)
    if isinstance(downsample, (int, np.integer)) and not isinstance(downsample, bool):
        v = (int(downsample),) * 3
    else:
        try:
            v = tuple(downsample)
        except TypeError:
            raise FabricaError(f"downsample must be an integer factor or three (fx, fy, fz), got {downsample!r}") \
                from None
        if len(v) != 3:
            raise FabricaError(f"downsample must be an integer factor or three (fx, fy, fz), got {downsample!r}")
    out = []
    for f in v:
        if isinstance(f, bool) or not float(f).is_integer() or int(f) < 1:
            raise FabricaError(f"downsample factors must be integers >= 1, got {downsample!r}")
        out.append(int(f))
    return tuple(out)


def crop_from_mm(affine, shape, box_mm):
    """The index box of the voxels whose centres lie inside the millimetre box ``box_mm`` ((x0, x1), (y0, y1),
    (z0, z1), LPS patient mm): the source indices of the box's 8 corners, rounded inwards to voxel centres."""
    try:
        b = np.asarray(box_mm, dtype=np.float64).reshape(3, 2)
    except (TypeError, ValueError):
        raise FabricaError(f"crop_mm must be ((x0, x1), (y0, y1), (z0, z1)) in mm, got {box_mm!r}") from None
    if not np.all(np.isfinite(b)):
        raise FabricaError(f"crop_mm must be finite numbers, got {box_mm!r}")
    corners = np.array([[b[0, a], b[1, c], b[2, d], 1.0] for a in (0, 1) for c in (0, 1) for d in (0, 1)])
    ijk = (np.linalg.inv(np.asarray(affine, np.float64)) @ corners.T)[:3]
    lo, hi = ijk.min(axis=1), ijk.max(axis=1)
    eps = 1e-6
    nz, ny, nx = shape
    box = []
    for ax, n in enumerate((nx, ny, nz)):
        a, e = int(math.ceil(lo[ax] - eps)), int(math.floor(hi[ax] + eps)) + 1
        box.append((max(a, 0), min(e, n)))
    return tuple(box)


def reduction(shape, crop=None, crop_mm=None, downsample=None, affine=None, what="the scan"):
    """A validated Reduction for a source of ``shape`` (nz, ny, nx), or None for none. ``crop``: index box
    ((i0, i1), (j0, j1), (k0, k1)) half-open, or (i0, j0, k0, i1, j1, k1); ``crop_mm``: a box in LPS mm (needs
    ``affine``); both given: their intersection."""
    f = _factor(downsample)
    nz, ny, nx = (int(v) for v in shape)
    box = ((0, nx), (0, ny), (0, nz))
    if crop is not None:
        bad = FabricaError(f"crop must be six integer voxel indices ((i0, i1), (j0, j1), (k0, k1)) (None: the "
                           f"scan's start / end), got {crop!r}")
        try:
            items = list(crop)
            if len(items) == 3 and all(np.ndim(v) == 1 or isinstance(v, (list, tuple)) for v in items):
                pairs = [list(v) for v in items]
            elif len(items) == 6:
                pairs = [[items[a], items[a + 3]] for a in range(3)]
            else:
                raise bad
            if any(len(v) != 2 for v in pairs):
                raise bad
            box = []
            for (a, b), n in zip(pairs, (nx, ny, nz)):
                a, b = (0 if a is None else a), (n if b is None else b)
                if isinstance(a, bool) or isinstance(b, bool) or not (float(a).is_integer() and float(b).is_integer()):
                    raise bad
                box.append((int(a), int(b)))
            box = tuple(box)
        except (TypeError, ValueError):
            raise bad from None
        for (a, b), n, ax in zip(box, (nx, ny, nz), "xyz"):
            if not (0 <= a < b <= n):
                raise FabricaError(f"{what}: crop {ax} range {a} .. {b} is not inside 0 .. {n} (the scan is "
                                   f"{nx} x {ny} x {nz} voxels; the range is half-open, start < end)")
    if crop_mm is not None:
        if affine is None:
            raise FabricaError(f"{what}: a crop in millimetres needs the scan's geometry, which this format does "
                               "not give before reading; crop by voxel indices instead")
        mm = crop_from_mm(affine, shape, crop_mm)
        box = tuple((max(a, c), min(b, d)) for (a, b), (c, d) in zip(box, mm))
        if any(a >= b for a, b in box):
            raise FabricaError(f"{what}: the crop box {crop_mm!r} mm holds no voxel centre of the scan")
    r = Reduction(box, f)
    return None if r.is_identity((nz, ny, nx)) else r


def reduced_affine(affine, red: Reduction):
    """The affine of the reduced grid: output index b -> source index start + b*f + (f-1)/2 per axis (the centre
    of a full block), spacing times f."""
    m = np.eye(4)
    for ax, ((lo, _hi), f) in enumerate(zip(red.box, red.factor)):
        m[ax, ax] = f
        m[ax, 3] = lo + (f - 1) / 2.0
    return np.asarray(affine, np.float64) @ m


# ----------------------------------------------------------------------------------------------- box filter
def _acc(dtype, nvox):
    return acc_dtype(np.empty(0, dtype), nvox)


def block_sums(a, factor, acc):
    """Sums of consecutive blocks of ``factor`` = (fz, fy, fx) along each axis of ``a`` (the last ragged) in
    dtype ``acc``: the hierarchy's per-axis reduction with a factor per axis."""
    s = a
    for axis, f in enumerate(factor):
        if f > 1 or s is a:
            s = reduce_axis(s, f, axis, acc) if f > 1 else np.asarray(s, dtype=acc)
    return s


def block_counts(n, f):
    """Voxels per block along an axis of ``n`` voxels: min(f, n - b*f)."""
    L = -(-int(n) // int(f))
    return np.minimum(int(f), int(n) - int(f) * np.arange(L, dtype=np.int64))


def box_reduce(a, factor):
    """The box-filtered reduction of a (nz, ny, nx) array by ``factor`` = (fx, fy, fz) (ragged last blocks: the
    mean of the voxels present): float32, the exact block mean rounded once (integer input) or float64 sums."""
    a = np.asarray(a)
    fx, fy, fz = factor
    if a.dtype.kind == "b":
        a = a.view(np.uint8)
    acc = _acc(a.dtype, fx * fy * fz)
    s = block_sums(a, (fz, fy, fx), acc)
    cz, cy, cx = (block_counts(n, f) for n, f in zip(a.shape, (fz, fy, fx)))
    counts = cz[:, None, None] * cy[None, :, None] * cx[None, None, :]
    out = np.empty(s.shape, np.float32)
    np.divide(s, counts, out=out, dtype=np.float64, casting="unsafe")
    return out


# ----------------------------------------------------------------------------------------------- headers
def header(path, *, fmt=None, series_uid=None, frame=None, raw=None, spacing=None) -> Header:
    """The cheap header read of ``path`` (no pixel data). Raises FabricaError as the reader would."""
    from . import detect_format
    p = check_path(path, "any")
    fmt = detect_format(p) if fmt is None else str(fmt).lower()
    readers = {"nifti": lambda: _nifti_header(p, frame), "nrrd": lambda: _nrrd_header(p, frame),
               "raw": lambda: _raw_header(p, raw, spacing), "npy": lambda: _npy_header(p, spacing),
               "tiff": lambda: _tiff_header(p, spacing), "dicom": lambda: _dicom_header(p, series_uid, frame),
               "vdb": lambda: _vdb_header(p)}
    if fmt not in readers:
        raise FabricaError(f"unknown format '{fmt}'")
    try:
        return readers[fmt]()
    except FabricaError:
        raise
    except Exception as e:  # noqa: BLE001 - a header that cannot be read: the reader's message
        raise io_failure(p, e, fmt) from None


def _nifti_open(p):
    nib = lib("nibabel")
    try:
        return nib.load(p, mmap=False, keep_file_open=True) if p.lower().endswith(".gz") else nib.load(p, mmap=False)
    except TypeError:  # an image class without keep_file_open
        return nib.load(p, mmap=False)


def _nifti_header(p, frame):
    from .nifti import _affine
    img = _nifti_open(p)
    shape = tuple(int(s) for s in img.shape)
    if any(s == 0 for s in shape):
        raise FabricaError(f"{p}: the volume is empty (dimensions {shape} have a zero-length axis)")
    shape3 = (shape + (1, 1, 1))[:3]
    extra = shape[3:]
    idx, _used, n = pick_frame(extra, frame, p)
    hdr = img.header
    dt = np.dtype(hdr.get_data_dtype())
    slope, inter = hdr.get_slope_inter()
    scaled = not (slope in (None, 1.0) and inter in (None, 0.0))
    if scaled and not (dt.kind in "iu" and float(slope or 1).is_integer() and float(inter or 0).is_integer()):
        dt = np.dtype(np.float32)
    elif scaled:
        dt = np.dtype(np.int32)  # integer scaling: at most int32 (apply_scaling's smallest type that holds it)
    aff = _affine(hdr, p)[0]
    return Header(p, "nifti", (shape3[2], shape3[1], shape3[0]), as_native(np.empty(0, dt)).dtype, aff, True, n,
                  {"frame_index": idx, "rescaled": bool(scaled and dt.kind in "iu")})


def _nrrd_fields(p):
    nrrd = lib("nrrd", "pynrrd")
    with open(p, "rb") as fh:
        hdr = nrrd.read_header(fh)
        offset = fh.tell()
    return nrrd, hdr, offset


def _nrrd_header(p, frame):
    nrrd, hdr, offset = _nrrd_fields(p)
    sizes = [int(s) for s in hdr["sizes"]]
    if 0 in sizes:
        raise FabricaError(f"{p}: the volume is empty (sizes {tuple(sizes)} have a zero-length axis)")
    dt = np.dtype(nrrd.reader._determine_datatype(hdr))
    enc = str(hdr.get("encoding", "raw")).lower()
    skips = int(hdr.get("byte skip", 0) or 0) or int(hdr.get("line skip", 0) or 0)
    slabs = len(sizes) == 3 and enc in ("raw", "gzip", "gz") and not skips
    aff = None
    if slabs:
        # the affine exactly as the reader makes it, from the header alone
        from . import nrrd as nrrd_mod
        aff = _nrrd_affine(nrrd_mod, hdr, p)
        shape = (sizes[2], sizes[1], sizes[0])
        frames = 1
        if frame not in (None, 0):
            raise FabricaError(f"{p}: the volume has a single frame; frame {frame} does not exist")
    else:
        spatial = sizes[:3]
        shape = (spatial[2] if len(spatial) > 2 else 1, spatial[1] if len(spatial) > 1 else 1, spatial[0])
        frames = int(math.prod(sizes[3:])) if len(sizes) > 3 else 1
    data_file = hdr.get("data file") or hdr.get("datafile")
    return Header(p, "nrrd", shape, as_native(np.empty(0, dt)).dtype, aff, slabs, frames,
                  {"offset": offset, "encoding": enc, "data_file": data_file, "dtype": dt})


def _nrrd_affine(nrrd_mod, hdr, p):
    aff = np.eye(4)
    dirs = hdr.get("space directions")
    flips = (1, 1, 1)
    space = hdr.get("space")
    if space is not None:
        key = str(space).strip().lower()
        if key not in nrrd_mod.SPACE_TO_LPS:
            raise FabricaError(f"{p}: NRRD space '{space}' is not supported (need RAS, LAS, LPS or scanner-xyz)")
        flips = nrrd_mod.SPACE_TO_LPS[key]
    if dirs is not None:
        d = np.asarray(dirs, dtype=np.float64)
        aff[:d.shape[1], :3] = d[:3].T
        org = hdr.get("space origin")
        if org is not None:
            org = np.asarray(org, dtype=np.float64).ravel()
            if np.all(np.isfinite(org)):
                aff[:len(org[:3]), 3] = org[:3]
    else:
        sp = hdr.get("spacings")
        sp = [1.0] * 3 if sp is None else [float(v) for v in sp]
        aff[:3, :3] = np.diag([v if np.isfinite(v) and v != 0 else 1.0 for v in (sp + [1.0] * 3)[:3]])
        mins = hdr.get("axis mins")
        if mins is not None:
            aff[:3, 3] = [float(v) if np.isfinite(float(v)) else 0.0 for v in (list(mins) + [0.0] * 3)[:3]]
    return np.diag(list(flips) + [1]) @ aff


def _raw_header(p, opts, spacing):
    from .raw import _validate
    if opts is None:
        raise FabricaError(f"'{p}' is a raw file: give its dimensions, voxel type, byte order and spacing")
    dims, dt, hb, sp = _validate(opts)
    if spacing is not None:
        sp = spacing3(spacing)
    nx, ny, nz = dims
    expected = hb + nx * ny * nz * dt.itemsize
    return Header(p, "raw", (nz, ny, nx), dt.newbyteorder("="), np.diag(list(sp) + [1.0]),
                  os.path.getsize(p) == expected, 1, {"offset": hb, "dtype": dt})


def _npy_header(p, spacing):
    sp = spacing3(spacing)
    with open(p, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, fortran, dt = read(f)
        except ValueError as e:
            raise io_failure(p, e, "a NumPy .npy file") from None
        offset = f.tell()
    shape = tuple(int(s) for s in shape)
    if len(shape) == 2:
        shape = (1,) + shape
    slabs = len(shape) == 3 and not fortran and dt.kind in "iuf" and os.path.getsize(p) >= offset + \
        math.prod(shape) * dt.itemsize
    shape3 = shape if len(shape) == 3 else (shape + (1, 1, 1))[:3]
    return Header(p, "npy", shape3, as_native(np.empty(0, dt)).dtype if dt.kind in "iuf" else dt,
                  np.diag(list(sp) + [1.0]), slabs, 1, {"offset": offset, "dtype": dt})


def _tiff_header(p, spacing):
    tifffile = lib("tifffile")
    from .tiff import tiff_files
    sp = spacing3(spacing)
    files = [os.path.join(p, n) for n in tiff_files(p)] if os.path.isdir(p) else [p]
    if not files:
        raise FabricaError(f"'{p}' holds no .tif / .tiff files")
    with tifffile.TiffFile(files[0]) as t:
        if not t.series:
            raise FabricaError(f"'{files[0]}' holds no images")
        s = t.series[0]
        shape, dt, axes = tuple(int(v) for v in s.shape), np.dtype(s.dtype), s.axes
        npages = len(s.pages) if hasattr(s, "pages") else 1
    keep = [n for n, v in enumerate(shape) if v > 1 or axes[n] in "YX"]
    plane = [shape[n] for n in keep if axes[n] in "YX"]
    ok = len(plane) == 2 and "S" not in "".join(axes[n] for n in keep)
    if os.path.isdir(p):
        nz = len(files)
    else:
        nz = int(math.prod(shape[n] for n in keep if axes[n] not in "YX")) or 1
    ny, nx = plane if len(plane) == 2 else (shape[-2], shape[-1])
    slabs = ok and (os.path.isdir(p) or npages == nz)
    return Header(p, "tiff", (nz, ny, nx), as_native(np.empty(0, dt)).dtype, np.diag(list(sp) + [1.0]), slabs, 1,
                  {"files": files})


def _dicom_header(p, series_uid, frame):
    from . import dicom
    g = dicom.classic_geometry(p, series_uid, frame)
    if g["kind"] == "classic":
        n, rows, cols = len(g["items"]), g["rows"], g["cols"]
        dt = _dicom_dtype(g["items"])
        ds = g["items"][0][1]
        try:
            rescaled = any(float(d.get("RescaleSlope", 1) or 1) != 1.0 or float(d.get("RescaleIntercept", 0) or 0)
                           != 0.0 for _, d in g["items"])
        except (TypeError, ValueError):
            rescaled = True
        return Header(p, "dicom", (n, rows, cols), dt, g["affine"], True, 1,
                      {"geometry": g, "rescaled": rescaled and dt.kind in "iu", "bits": int(ds.get("BitsAllocated", 16))})
    ds = g["dataset"]  # multi-frame: its frames' size from the header (read whole, then reduced)
    rows, cols = int(ds.Rows), int(ds.Columns)
    n = int(g.get("n_slices") or ds.get("NumberOfFrames", 1) or 1)
    return Header(p, "dicom", (n, rows, cols), _dicom_dtype([(None, ds)]), None, False, 1, {})


def _dicom_dtype(items):
    ds = items[0][1]
    bits = int(ds.get("BitsAllocated", 16) or 16)
    signed = int(ds.get("PixelRepresentation", 0) or 0) == 1
    slopes = {(str(d.get("RescaleSlope", 1) or 1), str(d.get("RescaleIntercept", 0) or 0)) for _, d in items}
    ints = all(float(s).is_integer() and float(i).is_integer() for s, i in slopes)
    if len(slopes) > 1 or not ints:
        return np.dtype(np.float32)
    s, i = (float(v) for v in next(iter(slopes)))
    if (s, i) != (1.0, 0.0):
        return np.dtype(np.int32 if bits > 16 else np.int16 if bits <= 16 else np.int32)
    return np.dtype({8: np.int8 if signed else np.uint8, 16: np.int16 if signed else np.uint16}.get(
        bits, np.int32 if signed else np.uint32))


def _vdb_header(p):
    from .. import vdb_io
    vdb = vdb_io.openvdb()
    import json
    try:
        grids, _meta = vdb.readAllGridMetadata(p), None
    except Exception as e:  # noqa: BLE001
        raise io_failure(p, e, "OpenVDB") from None
    shape = None
    for g in grids:
        m = g.metadata
        if "fabrica_dims" in m:
            nx, ny, nz = json.loads(m["fabrica_dims"])
            shape = (nz, ny, nx)
            break
    if shape is None:  # a foreign grid: its active bounding box, when the file lists it
        for g in grids:
            m = g.metadata
            if "file_bbox_min" in m and "file_bbox_max" in m:
                lo, hi = np.array(m["file_bbox_min"]), np.array(m["file_bbox_max"])
                n = hi - lo + 1
                shape = (int(n[2]), int(n[1]), int(n[0]))
                break
    if shape is None:
        shape = (1, 1, 1)
    return Header(p, "vdb", shape, np.dtype(np.float32), None, False, 1, {})


# ----------------------------------------------------------------------------------------------- slab sources
def _slab_source(h: Header, box):
    """A function (z0, z1) -> the source voxels [z0, z1) cropped to the box's y / x ranges, (z, y, x) in the
    reader's voxel type (scaling applied), and the meta the full reader would give."""
    (i0, i1), (j0, j1), _k = box
    if h.fmt == "nifti":
        img = _nifti_open(h.path)
        proxy = img.dataobj
        idx = h.extra["frame_index"]
        slope = float(getattr(proxy, "slope", 1.0))
        inter = float(getattr(proxy, "inter", 0.0))

        def get(z0, z1):
            sl = (slice(i0, i1), slice(j0, j1), slice(z0, z1)) + tuple(idx)
            if len(img.shape) < 3:
                sl = sl[:len(img.shape)]
            if hasattr(proxy, "_get_unscaled"):
                raw = np.asarray(proxy._get_unscaled(slicer=sl))
                data = apply_scaling(raw, slope, inter)
            else:
                data = np.asarray(proxy[sl])
            data = data.reshape((i1 - i0, j1 - j0, z1 - z0))
            return np.ascontiguousarray(as_native(data).transpose(2, 1, 0))
        from . import nifti
        return get, _meta_only(nifti, h)
    if h.fmt in ("raw", "npy") or (h.fmt == "nrrd" and h.extra["encoding"] == "raw"):
        dt = h.extra["dtype"]
        nz, ny, nx = h.shape
        path = h.path
        offset = h.extra["offset"]
        if h.fmt == "nrrd" and h.extra.get("data_file"):
            path = os.path.join(os.path.dirname(h.path), str(h.extra["data_file"]))
            offset = 0
        plane = ny * nx * dt.itemsize

        def get(z0, z1):
            with open(path, "rb") as f:
                f.seek(offset + z0 * plane)
                a = np.fromfile(f, dtype=dt, count=(z1 - z0) * ny * nx)
            if a.size != (z1 - z0) * ny * nx:
                raise FabricaError(f"'{path}' is truncated or damaged: the file ends before all voxel data was "
                                   "read")
            a = a.reshape(z1 - z0, ny, nx)[:, j0:j1, i0:i1]
            return np.ascontiguousarray(a.astype(dt.newbyteorder("="), copy=False))
        return get, _meta_for(h)
    if h.fmt == "nrrd":
        return _gzip_nrrd_source(h, box), _meta_for(h)
    if h.fmt == "tiff":
        return _tiff_source(h, box), _meta_for(h)
    if h.fmt == "dicom":
        from . import dicom
        return dicom.slab_source(h.extra["geometry"], box), None
    raise FabricaError(f"{h.fmt} files are not read slab by slab")


def _gzip_nrrd_source(h, box):
    """Consecutive slabs of a gzip-encoded NRRD from one zlib stream (slabs are asked for in order)."""
    (i0, i1), (j0, j1), _k = box
    dt = h.extra["dtype"]
    nz, ny, nx = h.shape
    plane = ny * nx * dt.itemsize
    path = h.path
    offset = h.extra["offset"]
    if h.extra.get("data_file"):
        path, offset = os.path.join(os.path.dirname(h.path), str(h.extra["data_file"])), 0
    state = {"f": None, "z": 0, "d": zlib.decompressobj(zlib.MAX_WBITS | 32)}

    def read_planes(n):
        """The next n planes' bytes: decompressed no further than needed (a well-compressed scan inflates a
        1 MiB chunk to far more than a slab)."""
        need = n * plane
        f, d = state["f"], state["d"]
        buf = bytearray()
        while len(buf) < need:
            if d.unconsumed_tail:
                buf += d.decompress(d.unconsumed_tail, need - len(buf))
                continue
            chunk = f.read(1 << 16)
            if not chunk:
                buf += d.flush()
                if len(buf) < need:
                    raise FabricaError(f"'{path}' is truncated or damaged: the file ends before all voxel data was "
                                       "read")
                break
            buf += d.decompress(chunk, need - len(buf))
        return bytes(buf[:need])

    def get(z0, z1):
        if state["f"] is None:
            state["f"] = open(path, "rb")
            state["f"].seek(offset)
        if z0 < state["z"]:
            raise FabricaError("gzip NRRD slabs must be read in order")
        if z0 > state["z"]:
            read_planes(z0 - state["z"])
        b = read_planes(z1 - z0)
        state["z"] = z1
        if z1 >= nz:
            state["f"].close()
        a = np.frombuffer(b, dtype=dt).reshape(z1 - z0, ny, nx)[:, j0:j1, i0:i1]
        return np.ascontiguousarray(a.astype(dt.newbyteorder("="), copy=False))
    return get


def _tiff_source(h, box):
    tifffile = lib("tifffile")
    (i0, i1), (j0, j1), _k = box
    files = h.extra["files"]

    def page(z):
        if len(files) > 1:
            with tifffile.TiffFile(files[z]) as t:
                a = t.series[0].asarray()
        else:
            with tifffile.TiffFile(files[0]) as t:
                a = t.series[0].pages[z].asarray()
        a = np.asarray(a)
        a = a.reshape(a.shape[-2:]) if a.ndim > 2 else a
        if a.shape != h.shape[1:]:
            raise FabricaError(f"'{files[z if len(files) > 1 else 0]}' page {z}: {a.shape[1]}x{a.shape[0]}, but the "
                               f"stack is {h.shape[2]}x{h.shape[1]}")
        return as_native(a)[j0:j1, i0:i1]

    def get(z0, z1):
        return np.stack([page(z) for z in range(z0, z1)])
    return get


def _meta_for(h):
    base = {"format": h.fmt, "source": h.path, "modality": "OT", "units": "", "description": ""}
    if h.fmt == "nrrd":
        from . import nrrd
        return _meta_only(nrrd, h)
    if h.fmt == "raw":
        base["raw"] = {"dims": list(h.shape[::-1]), "dtype": h.extra["dtype"].name,
                       "endian": "big" if h.extra["dtype"].byteorder == ">" else "little",
                       "header_bytes": h.extra["offset"]}
    if h.fmt == "tiff":
        base["n_files"] = len(h.extra["files"])
    return base


def _meta_only(mod, h):
    """The meta the format's reader would give, without its pixel data (descriptions, modality)."""
    from ._common import modality_from_text, units_for
    if h.fmt == "nifti":
        img = _nifti_open(h.path)
        hdr = img.header
        try:
            descrip = hdr["descrip"].item()
            descrip = (descrip.decode("latin-1") if isinstance(descrip, bytes) else str(descrip)).strip("\x00 ").strip()
        except Exception:  # noqa: BLE001
            descrip = ""
        try:
            intent = int(hdr["intent_code"])
        except Exception:  # noqa: BLE001
            intent = 0
        modality = "LABEL" if intent == mod.INTENT_LABEL else modality_from_text(descrip)
        _a, src, unit = mod._affine(hdr, h.path)
        meta = {"format": "nifti", "source": h.path, "modality": modality, "units": units_for(modality),
                "description": descrip, "geometry": src, "xyz_units": unit}
        if h.frames > 1:
            meta["frame"], meta["n_frames"] = int(max(h.extra["frame_index"] or (0,))), h.frames
        return meta
    _n, hdr, _o = _nrrd_fields(h.path)
    descr = str(hdr.get("content", "") or "")
    modality = modality_from_text(descr)
    space = hdr.get("space")
    return {"format": "nrrd", "source": h.path, "modality": modality, "units": units_for(modality),
            "description": descr, "space": str(space) if space is not None else ""}


# ----------------------------------------------------------------------------------------------- the reduced read
def read_reduced(h: Header, red: Reduction, *, progress=None, cancelled=None, read_whole=None):
    """Read ``h``'s scan cropped to ``red.box`` and box-filtered by ``red.factor``, slab by slab: a few output
    planes at a time, so only one slab of source voxels is in memory beside the reduced result. Returns the
    VolumeData (finalized like every reader's: value range, NaN replacement, the affine of the reduced grid).
    ``read_whole()``: for a format without a slab path, the full read (then reduced). ``progress(fraction,
    text)`` hears of every slab, ``cancelled()`` is polled between slabs (raises FabricaError)."""
    (i0, i1), (j0, j1), (k0, k1) = red.box
    fx, fy, fz = red.factor
    out_shape = red.out_shape()
    if math.prod(out_shape) > MAX_VOXELS:
        raise FabricaError(f"'{h.path}': {math.prod(out_shape)} voxels after the crop / downsampling is more than "
                           f"Fabrica handles ({MAX_VOXELS}): downsample more")
    reduce = (fx, fy, fz) != (1, 1, 1)
    warnings, notes = [], []
    if not h.slabs:
        vol = read_whole()
        a = vol.array[k0:k1, j0:j1, i0:i1]
        arr = box_reduce(a, red.factor) if reduce else np.ascontiguousarray(a)
        meta, aff, warnings = dict(vol.meta), vol.affine, list(vol.warnings)
        del vol, a
    else:
        get, meta = _slab_source(h, red.box)
        plane_bytes = max(1, (j1 - j0) * (i1 - i0) * np.dtype(h.dtype).itemsize)
        per = max(1, SLAB_BYTES // (plane_bytes * fz))  # output planes per slab
        nb = out_shape[0]
        arr = None
        aff = h.affine
        for b0 in range(0, nb, per):
            if cancelled is not None and cancelled():
                raise FabricaError(f"reading '{h.path}' was cancelled after {b0} of {nb} planes")
            b1 = min(nb, b0 + per)
            z0, z1 = k0 + b0 * fz, min(k1, k0 + b1 * fz)
            slab = get(z0, z1)
            if isinstance(slab, tuple):  # DICOM: (planes, meta, affine) on the first slab
                slab, m, aff, notes = slab
                meta = meta or m
            part = box_reduce(slab, red.factor) if reduce else slab
            if arr is None:
                arr = np.empty(out_shape, part.dtype if not reduce else np.float32)
            elif not reduce and not np.can_cast(part.dtype, arr.dtype, "safe"):
                # a later slab needs a wider type (integer rescaling picks the smallest type per slab)
                arr = arr.astype(np.promote_types(arr.dtype, part.dtype))
            arr[b0:b1] = part
            del slab, part
            if progress is not None:
                progress(b1 / nb, f"Reading plane {b1} of {nb}" + (f" (downsampled {fx} x {fy} x {fz})" if reduce
                                                                   else " (cropped)"))
        if aff is None:
            raise FabricaError(f"'{h.path}': the scan's geometry is unknown")
    aff = reduced_affine(aff, red)
    meta = dict(meta or {})
    meta["source_dims"] = [int(v) for v in h.shape[::-1]]
    meta["source_dtype"] = str(np.dtype(h.dtype))
    meta["crop"] = [list(map(int, r)) for r in red.box]
    meta["downsample"] = [int(v) for v in red.factor]
    what = str(meta.get("source", h.path))
    vol = finalize(arr, aff, meta, what=what)
    vol.warnings = warnings + list(notes) + vol.warnings
    if reduce:
        nz, ny, nx = h.shape
        vol.warnings.append(f"downsampled {fx} x {fy} x {fz} (box filter) from {nx} x {ny} x {nz} voxels"
                            + (f", cropped to x {i0}..{i1}, y {j0}..{j1}, z {k0}..{k1}" if
                               red.box != ((0, nx), (0, ny), (0, nz)) else ""))
    return vol
