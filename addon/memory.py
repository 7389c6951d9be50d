"""Return freed heap memory to the system after big temporary allocations (import, first-frame builds).

OpenVDB's grids and numpy's temporaries are freed at once, but glibc keeps the freed heap pages mapped: after a
512^3 import the process held ~550 MB of free heap (measured). ``trim()`` calls glibc's malloc_trim(0), which
releases them (a few ms); elsewhere it does nothing.

How much fits (docs/large-scans.md): ``available_ram`` (MemAvailable / GlobalMemoryStatusEx / vm_stat, else an
assumed 4 GB), ``ram_limit`` (capped by FABRICA_MEMORY_LIMIT_MB), ``gpu_limit``, ``estimate`` (an import's peak
from the header: the formula and its measured error) and ``suggest_factor``.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import math
import os
import sys
from dataclasses import dataclass

import numpy as np

_libc = None


def trim() -> bool:
    global _libc
    if not sys.platform.startswith("linux"):
        return False
    try:
        if _libc is None:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(_libc.malloc_trim(0))
    except (OSError, AttributeError):  # not glibc
        _libc = False
        return False


# ------------------------------------------------------------------------------------------------ how much fits
# (docs/large-scans.md: the estimate, its measured error, the platforms' sources of "available")
LIMIT_ENV = "FABRICA_MEMORY_LIMIT_MB"      # caps the RAM an import may plan with (tests, shared machines)
GPU_LIMIT_ENV = "FABRICA_GPU_MEMORY_LIMIT_MB"  # the GPU texture budget an import plans with
GPU_BUDGET = 6 << 30                       # = render.gpu_util.TEX_BUDGET: the textures the engine keeps
FALLBACK_AVAILABLE = 4 << 30               # when the platform tells nothing: assume 4 GiB are free
GB = 1e9


def _linux_available():
    with open("/proc/meminfo") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return None


def _windows_available():
    class MEMORYSTATUSEX(ctypes.Structure):
        _fields_ = [("dwLength", ctypes.c_ulong), ("dwMemoryLoad", ctypes.c_ulong),
                    ("ullTotalPhys", ctypes.c_ulonglong), ("ullAvailPhys", ctypes.c_ulonglong),
                    ("ullTotalPageFile", ctypes.c_ulonglong), ("ullAvailPageFile", ctypes.c_ulonglong),
                    ("ullTotalVirtual", ctypes.c_ulonglong), ("ullAvailVirtual", ctypes.c_ulonglong),
                    ("ullAvailExtendedVirtual", ctypes.c_ulonglong)]
    st = MEMORYSTATUSEX()
    st.dwLength = ctypes.sizeof(MEMORYSTATUSEX)
    if not ctypes.windll.kernel32.GlobalMemoryStatusEx(ctypes.byref(st)):
        return None
    return int(st.ullAvailPhys)


def _mac_available():
    """Free + inactive + purgeable pages (what Activity Monitor counts as available) from host_statistics64."""
    import subprocess
    out = subprocess.run(["vm_stat"], capture_output=True, text=True, timeout=5).stdout
    page = 4096
    vals = {}
    for line in out.splitlines():
        if "page size of" in line:
            page = int(line.split("page size of")[1].split()[0])
        elif ":" in line:
            k, v = line.split(":", 1)
            try:
                vals[k.strip()] = int(v.strip().rstrip("."))
            except ValueError:
                pass
    pages = sum(vals.get(k, 0) for k in ("Pages free", "Pages inactive", "Pages purgeable", "Pages speculative"))
    return pages * page if pages else None


def available_ram():
    """(bytes of RAM available to a new allocation, where the number comes from). Linux: MemAvailable
    (/proc/meminfo); Windows: GlobalMemoryStatusEx's ullAvailPhys; macOS: vm_stat's free + inactive + purgeable +
    speculative pages; elsewhere (or when the call fails) FALLBACK_AVAILABLE."""
    try:
        if sys.platform.startswith("linux"):
            v, src = _linux_available(), "MemAvailable"
        elif sys.platform == "win32":
            v, src = _windows_available(), "GlobalMemoryStatusEx"
        elif sys.platform == "darwin":
            v, src = _mac_available(), "vm_stat"
        else:
            v, src = None, ""
    except Exception:  # noqa: BLE001 - any failure of the platform call: the documented fallback
        v, src = None, ""
    if v is None:
        return FALLBACK_AVAILABLE, "an assumed 4 GB (the system did not tell)"
    return int(v), src


def _env_mb(name):
    v = os.environ.get(name, "").strip()
    if not v:
        return None
    try:
        mb = float(v)
    except ValueError:
        return None
    return int(mb * (1 << 20)) if mb > 0 else None


def ram_limit():
    """(bytes an import may plan with, a text saying why): the available RAM, capped by FABRICA_MEMORY_LIMIT_MB."""
    avail, src = available_ram()
    cap = _env_mb(LIMIT_ENV)
    if cap is not None and cap < avail:
        return cap, f"{LIMIT_ENV}={os.environ[LIMIT_ENV]}"
    return avail, src


def gpu_limit():
    cap = _env_mb(GPU_LIMIT_ENV)
    if cap is not None:
        return cap, f"{GPU_LIMIT_ENV}={os.environ[GPU_LIMIT_ENV]}"
    return GPU_BUDGET, "Fabrica's texture budget"


def gb(n):
    """Bytes as GB with three significant digits (0.00459 GB, 1.23 GB, 12.3 GB)."""
    return f"{n / GB:.3g} GB"


# ------------------------------------------------------------------------------------------------ the estimate
GRADIENT_TEX_MAX_VOXELS = 256 ** 3  # = render.derived: Auto precomputes RGBA16F gradients up to this size
READ_COPIES = 2       # a whole-file read holds the source twice at its peak (the decoded planes / the file's
                      # axis order, and the contiguous (z, y, x) array made of them)
SLAB_WORK = 3         # a slab read's working set in slabs: the raw slab, the cropped contiguous (z, y, x) slab and
                      # the block sums (measured 2.4 - 2.7 on a 384 x 384 x 192 NIfTI, docs/large-scans.md)
RESCALE_WORK = 8      # bytes a voxel an integer rescale holds beside the raw planes (readers._common.apply_scaling:
                      # the int32 temporary + the int16 result + the reader's copies; measured 6 - 12)
RENDER_BASE = 150 << 20  # the first F12 of a process: the GL driver (llvmpipe here), shaders, frame buffers
                         # (measured 140 MB with a 48 x 48 x 24 volume, docs/large-scans.md)
RENDER_BUILD = 6      # bytes a voxel the first render's builds hold beside the textures (value range, upload
                      # slabs, gradient pass; measured 19.4 - 19.5 B a voxel in all with gradients)


@dataclass
class Estimate:
    """The peak memory of an import and its first render (bytes, beyond what Blender already holds), its parts,
    and the GPU's share. ``fits``: RAM and GPU within their limits and every axis within the 3D texture limit."""
    shape: tuple            # (nz, ny, nx) after the crop / downsampling
    source_shape: tuple
    source_dtype: str
    parts: dict             # name -> bytes (the import phase's; 'render' the first render's)
    ram: int                # the peak: max(import phase, first render)
    ram_limit: int
    ram_source: str
    gpu: int
    gpu_limit: int
    gpu_source: str
    max_texture: int
    slabs: bool

    @property
    def fits_ram(self):
        return self.ram <= self.ram_limit

    @property
    def fits_gpu(self):
        return self.gpu <= self.gpu_limit and max(self.shape) <= self.max_texture

    @property
    def import_peak(self):
        """The import process's own peak (read / convert), without the first render: the .vdb's dense grids are
        built in the background writer's process (addon/cache_writer.py), so ``vdb`` and the label grid's half of
        ``labels`` are not in it (``ram`` still counts them: they are on the same machine)."""
        p = self.parts
        return max(p["read"], p["held"] + p["float32"] + p["labels"] // 2)

    @property
    def fits(self):
        return self.fits_ram and self.fits_gpu

    def summary(self):
        nz, ny, nx = self.shape
        p = self.parts
        return (f"{nx} x {ny} x {nz} voxels need about {gb(self.ram)} of RAM (read {gb(p['read'])}, write "
                f"{gb(p['held'] + p['float32'] + p['vdb'] + p['labels'])}, first render {gb(p['render'])}) and {gb(self.gpu)} of GPU memory; {gb(self.ram_limit)} RAM "
                f"({self.ram_source}) and {gb(self.gpu_limit)} GPU ({self.gpu_source}) are there, at most "
                f"{self.max_texture} voxels per axis")


def slab_size(source_shape, source_dtype, box_shape=None, factor_z=1, slab_bytes=8 << 20):
    """Source bytes one slab of a slab read holds: ``slab_bytes``, at least ``factor_z`` cropped planes (one
    output plane), at most the whole crop box."""
    box = tuple(int(v) for v in (box_shape or source_shape))
    b = int(np.dtype(source_dtype).itemsize)
    plane = box[1] * box[2] * b
    return min(box[0] * plane, max(int(slab_bytes) // (plane * factor_z) * plane * factor_z, factor_z * plane))


def estimate(source_shape, source_dtype, out_shape=None, *, slabs=True, reduced=False, downsampled=False,
             labels=False, max_texture=2048, slab_bytes=8 << 20, rescaled=False) -> Estimate:
    """The memory an import of a (nz, ny, nx) ``source_shape`` scan of ``source_dtype`` voxels needs, read into
    ``out_shape`` (after a crop / downsampling: ``reduced``; ``downsampled``: by a factor > 1 on some axis; None:
    the whole scan). The formula (its measured error in docs/large-scans.md), N = output voxels, Ns = source
    voxels, b = source bytes per voxel, o = bytes per output voxel (4: float32 when downsampled, else b):

        read   = READ_COPIES * Ns * b                   (whole read, or a format without a slab path)
               = o N + SLAB_WORK * slab_bytes            (slab read: the result + one slab's working set)
                 + RESCALE_WORK per voxel read at once when the header asks for an integer rescale (the
                 int32 temporary and the result: a CT's RescaleIntercept, NIfTI's scl_slope / scl_inter)
        write  = held + float32 + vdb + labels (vdb and the label grid in the background writer's process): held = the read's array while its float32 copy exists (o N;
                 0 when it is float32 itself), float32 = 4 N, vdb = 4 N (OpenVDB's dense FloatGrid copy),
                 labels = 8 N (int32 + Int32Grid)
        GPU    = 2 N (the R16 density texture) + 8 N if N <= 256^3 (RGBA16F gradients) + 2 N with labels
        render = RENDER_BASE + 4 N (the float32 kept for the first frame) + GPU (host memory on software GL)
                 + RENDER_BUILD N
        RAM peak = max(read, write, render)
    """
    out_shape = tuple(int(v) for v in (out_shape or source_shape))
    n = int(math.prod(out_shape))
    ns = int(math.prod(int(v) for v in source_shape))
    dt = np.dtype(source_dtype)
    b = int(dt.itemsize)
    float_out = dt == np.float32 or (downsampled and reduced)
    if reduced and slabs:
        read = (4 if float_out else b) * n + SLAB_WORK * int(slab_bytes)
        read += RESCALE_WORK * int(slab_bytes) // b if rescaled else 0
        held = 0 if float_out else b * n
    else:
        read = READ_COPIES * ns * b + (4 * n if reduced else 0)  # (+ the reduced copy made of it)
        read += RESCALE_WORK * ns if rescaled else 0
        held = 0 if float_out else b * n
    parts = {"read": read, "held": held, "float32": 4 * n, "vdb": 4 * n, "labels": 8 * n if labels else 0}
    gpu = 2 * n + (8 * n if n <= GRADIENT_TEX_MAX_VOXELS else 0) + (2 * n if labels else 0)
    parts["render"] = RENDER_BASE + 4 * n + gpu + RENDER_BUILD * n
    ram = max(read, held + 8 * n + parts["labels"], parts["render"])
    rl, rs = ram_limit()
    gl, gs = gpu_limit()
    return Estimate(out_shape, tuple(int(v) for v in source_shape), str(dt), parts, ram, rl, rs,
                    gpu, gl, gs, int(max_texture), bool(slabs))


def suggest_factor(source_shape, source_dtype, box_shape=None, *, slabs=True, labels=False, max_texture=2048,
                   slab_bytes=8 << 20, largest=64, rescaled=False):
    """The smallest integer factor f (the same on every axis) whose downsampled import fits (None if none up to
    ``largest`` does). ``box_shape``: the crop's (nz, ny, nx) when there is one; ``slab_bytes``: the slab read's
    SLAB_BYTES."""
    box = tuple(int(v) for v in (box_shape or source_shape))
    for f in range(1, largest + 1):
        out = tuple(-(-n // f) for n in box)
        e = estimate(source_shape, source_dtype, out, slabs=slabs, reduced=f > 1 or box != tuple(source_shape),
                     downsampled=f > 1, labels=labels, max_texture=max_texture, rescaled=rescaled,
                     slab_bytes=slab_size(source_shape, source_dtype, box, f, slab_bytes))
        if e.fits:
            return f, e
    return None, None
