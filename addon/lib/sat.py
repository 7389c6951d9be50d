"""Exact summed-area tables (SATs) in uint32: the library of the VOM (2D), DSAT, extao and unsharp (3D) effects.

Pure numpy + the GLSL in ``gpu_shaders/lib/sat.glsl`` (box queries) / ``gpu_shaders/lib/sat_build.comp.glsl`` (the
GPU build); see ``docs/sat.md``. The brute-force oracle of the box sums is the tests' (tests/oracles/sat.py).

Convention: **exclusive tables with a zero pad**. For an input ``q`` of shape ``(n0, n1[, n2])`` the table has
shape ``(n0+1, n1+1[, n2+1])`` and ``S[a, b, c] = sum(q[:a, :b, :c])`` (so row/plane 0 is all zeros). A box is
half-open, ``lo <= index < hi`` per axis, and its sum is the 2^d-corner inclusion-exclusion of ``S`` at ``lo`` and
``hi`` -- every corner index lies in ``[0, n]``, so the GLSL lookups need no bounds test or branch.

Exactness: everything is uint32 and wraps mod 2^32. Inclusion-exclusion of values taken mod 2^32 gives the true box
sum mod 2^32, hence the *exact* sum whenever the true sum is < 2^32. With data quantised to ``bits`` bits
(values <= 2^bits - 1) that holds for every box of at most ``max_box_voxels(bits)`` voxels, whatever the volume's
size (the table itself may wrap many times: a 512^3 table of 16-bit data does).

Arrays are C-ordered ``(nz, ny, nx)`` / ``(ny, nx)``; box corners given here are in the same axis order. GLSL uses
``ivec3(x, y, z)``.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import FabricaError
from ..render import gpu_util

#: The fewest quantisation bits we accept for densities (below that the quantisation error is visible).
MIN_BITS = 8
#: The most bits: quantised values must stay exact in float32 for the GPU upload path (< 2^24).
MAX_BITS = 24

_U32_MAX = 0xFFFFFFFF

SHADER_DIR = Path(__file__).resolve().parents[2] / "gpu_shaders"


# ----------------------------------------------------------------------------------------------- bounds
def max_box_voxels(bits: int) -> int:
    """The most voxels a box may have so that its sum of ``bits``-bit values is < 2^32 (so exact in uint32).

    ``floor((2^32 - 1) / (2^bits - 1))``: 16 bits -> 65537 (40^3 = 64000 fits), 12 bits -> 1048832 (~101^3),
    8 bits -> 16843009 (~256^3), 1 bit (a coverage mask) -> 2^32 - 1.
    """
    bits = int(bits)
    if not 1 <= bits <= 32:
        raise ValueError(f"bits must be in 1..32, got {bits}")
    return _U32_MAX // ((1 << bits) - 1)


def _box_voxels(box_dims) -> int:
    """Voxel count of a box given by its dimensions (sequence of ints) or directly by a count (int)."""
    if np.isscalar(box_dims):
        return int(box_dims)
    return int(math.prod(int(d) for d in box_dims))


def choose_bits(box_dims, max_bits: int = 16, min_bits: int = MIN_BITS) -> int:
    """The largest bit depth <= ``max_bits`` for which a box of ``box_dims`` (or that many voxels) is exact.

    Pass the largest box that will ever be queried (e.g. the whole vicinity box ``(2s+1,)*3``; its 8 octant
    sub-boxes are smaller). Raises FabricaError when even ``min_bits`` does not suffice.
    """
    n = _box_voxels(box_dims)
    for bits in range(int(max_bits), int(min_bits) - 1, -1):
        if n <= max_box_voxels(bits):
            return bits
    check_box(box_dims, min_bits)  # raises with the explanation
    return min_bits  # pragma: no cover


def check_box(box_dims, bits: int) -> None:
    """Raise FabricaError if a box of ``box_dims`` (or that many voxels) could overflow at ``bits`` bits."""
    n = _box_voxels(box_dims)
    limit = max_box_voxels(bits)
    if n > limit:
        side = int(round(limit ** (1.0 / 3.0)))
        raise FabricaError(
            f"Vicinity box of {n} voxels is too large for an exact summed-area table with {bits}-bit densities: "
            f"at most {limit} voxels (about {side}^3) fit in 32 bits. Make the vicinity smaller"
            + (f" or quantise to fewer bits (>= {MIN_BITS})" if bits > MIN_BITS else "")
        )


def quantization_step(lo: float, hi: float, bits: int) -> float:
    """Data units per quantisation level; any box mean is exact to +-step/2 of the mean of the clipped data."""
    return (float(hi) - float(lo)) / ((1 << int(bits)) - 1)


# ----------------------------------------------------------------------------------------------- quantisation
def quantize_densities(array, lo: float, hi: float, bits: int, out=None):
    """Map data values in [lo, hi] to integers 0..2^bits-1 (rounded, clipped). Returns ``(q uint32, scale)``.

    A value (or a box mean of values) maps back as ``lo + q * scale`` with ``scale = (hi - lo) / (2^bits - 1)``;
    the round-off is at most ``scale / 2`` per voxel and hence for any mean. NaNs become 0. Works in chunks of
    planes so a 512^3 float32 volume needs no float64 copy.
    """
    bits = int(bits)
    if not 1 <= bits <= MAX_BITS:
        raise ValueError(f"bits must be in 1..{MAX_BITS}, got {bits}")
    lo = float(lo)
    hi = float(hi)
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        raise FabricaError(f"Density range for the summed-area table is empty or invalid: [{lo}, {hi}]")
    a = np.asarray(array)
    levels = (1 << bits) - 1
    scale = (hi - lo) / levels
    q = np.empty(a.shape, np.uint32) if out is None else out
    if q.shape != a.shape or q.dtype != np.uint32 or not q.flags.c_contiguous:
        raise ValueError("out must be a C-contiguous uint32 array of the input's shape")
    k = levels / (hi - lo)
    c = 0.5 - lo * k  # t = (x - lo) * k + 0.5, truncated: round half up
    flat_in = a.reshape(a.shape[0], -1) if a.ndim > 1 else a.reshape(1, -1)
    flat_out = q.reshape(flat_in.shape)
    step = max(1, (1 << 21) // max(1, flat_in.shape[1]))
    buf = np.empty((min(step, flat_in.shape[0]), flat_in.shape[1]), np.float64)
    for s in range(0, flat_in.shape[0], step):
        x = flat_in[s:s + step]
        t = buf[: len(x)]
        np.multiply(x, k, out=t)
        np.add(t, c, out=t)
        np.fmax(t, 0.0, out=t)  # also NaN -> 0
        np.fmin(t, levels, out=t)
        flat_out[s:s + step] = t  # truncation of t >= 0
    return q, scale


# ----------------------------------------------------------------------------------------------- building
def _sat_nd(q, ndim: int):
    a = np.asarray(q)
    if a.ndim != ndim:
        raise ValueError(f"expected a {ndim}D array, got shape {a.shape}")
    if a.dtype.kind not in "ub":
        raise TypeError(f"SAT input must be unsigned integers (quantise first), got {a.dtype}")
    s = np.empty(tuple(n + 1 for n in a.shape), np.uint32)
    for ax in range(ndim):  # zero pad: the first plane along each axis
        s[(slice(None),) * ax + (0,)] = 0
    v = s[(slice(1, None),) * ndim]
    v[...] = a
    for ax in range(ndim):  # in place; uint32 cumsum wraps mod 2^32
        np.cumsum(v, axis=ax, dtype=np.uint32, out=v)
    return s


def sat3d_uint32(q):
    """Exclusive 3D SAT with zero pad, uint32 (wraps mod 2^32): ``S[k, j, i] = sum(q[:k, :j, :i])``.

    ``q``: unsigned integer array ``(nz, ny, nx)``; result ``(nz+1, ny+1, nx+1)`` uint32, built in place.
    """
    return _sat_nd(q, 3)


def sat3d_uint32_quantized(array, lo: float, hi: float, bits: int):
    """``sat3d_uint32(quantize_densities(array, lo, hi, bits)[0])`` without the volume-sized quantised copy: one
    plane at a time, quantised (the same function), summed along y and x while it is in cache and added to the
    previous plane of the table. Equal bit for bit (uint32 wrap-around included); the volume is read once and the
    table written once (three in-place cumulative sums over the whole table read and wrote it three times)."""
    a = np.asarray(array)
    if a.ndim != 3:
        raise ValueError(f"expected a 3D array, got shape {a.shape}")
    nz, ny, nx = a.shape
    s = np.empty((nz + 1, ny + 1, nx + 1), np.uint32)
    s[0] = 0
    s[:, 0, :] = 0
    s[:, :, 0] = 0
    plane = np.empty((ny, nx), np.uint32)
    for k in range(nz):
        quantize_densities(a[k:k + 1], lo, hi, bits, out=plane.reshape(1, ny, nx))
        np.cumsum(plane, axis=1, dtype=np.uint32, out=plane)
        np.cumsum(plane, axis=0, dtype=np.uint32, out=plane)
        np.add(s[k, 1:, 1:], plane, out=s[k + 1, 1:, 1:])
    return s


def sat2d_uint32(q):
    """Exclusive 2D SAT with zero pad, uint32: ``S[j, i] = sum(q[:j, :i])``; ``q`` is ``(ny, nx)``."""
    return _sat_nd(q, 2)


# ----------------------------------------------------------------------------------------------- queries
def clamp_boxes(shape, lo, hi):
    """Boxes [lo, hi) (int arrays (..., d)) intersected with an array of ``shape``: (lo, hi) clamped, hi >= lo."""
    n = np.asarray(shape, np.int64)
    lo = np.asarray(lo, np.int64)
    hi = np.asarray(hi, np.int64)
    lo, hi = np.broadcast_arrays(lo, hi)
    if lo.shape[-1] != len(shape):
        raise ValueError(f"box corners need {len(shape)} coordinates, got shape {lo.shape}")
    lo_c = np.clip(lo, 0, n)
    hi_c = np.clip(hi, lo_c, n)  # empty (count 0) when hi <= lo
    return lo_c, hi_c


def _box_sum_nd(sat, lo, hi, ndim: int, bits=None):
    sat = np.asarray(sat)
    if sat.ndim != ndim or sat.dtype != np.uint32:
        raise ValueError(f"expected a {ndim}D uint32 SAT, got {sat.dtype} {sat.shape}")
    shape = tuple(d - 1 for d in sat.shape)
    lo_c, hi_c = clamp_boxes(shape, lo, hi)
    counts = np.prod(hi_c - lo_c, axis=-1)
    if bits is not None and counts.size:
        check_box(int(counts.max()), bits)
    acc = corner_sum(sat, [lo_c[..., ax] for ax in range(ndim)], [hi_c[..., ax] for ax in range(ndim)],
                     np.zeros(lo_c.shape[:-1], np.uint32))
    return acc.astype(np.int64), counts


def corner_sum(S, lo, hi, acc, take=tuple):
    """The 2^d-corner inclusion-exclusion of the table ``S`` over boxes [lo, hi), added into ``acc`` (in place;
    returned). ``lo``, ``hi``: d per-axis index arrays (already clamped); the corner with bit ``ax`` set takes
    ``hi[ax]`` on that axis, else ``lo[ax]``, and counts with the sign of its number of ``lo`` axes.
    ``take(indices)`` makes S's index from the per-axis arrays (``tuple``: elementwise; ``lambda i: np.ix_(*i)``:
    their outer product). In acc's dtype: uint32 wraps mod 2^32 (the exact sum of any box whose sum is < 2^32)."""
    ndim = len(lo)
    for corner in range(1 << ndim):
        idx = []
        neg = 0
        for ax in range(ndim):
            if corner >> ax & 1:
                idx.append(hi[ax])
            else:
                idx.append(lo[ax])
                neg ^= 1
        val = S[take(idx)]
        if neg:
            np.subtract(acc, val, out=acc)
        else:
            np.add(acc, val, out=acc)
    return acc


def box_sum3d(sat, lo, hi, bits=None):
    """Sums of boxes ``lo <= (k, j, i) < hi`` from a table of ``sat3d_uint32``: ``(sums int64, counts int64)``.

    ``lo``, ``hi``: int arrays ``(..., 3)`` in (z, y, x) order, broadcast against each other. Each box is
    intersected with the volume (``[0, n)`` per axis; an empty intersection has count 0 and sum 0); ``counts``
    is the number of voxels inside, so the mean is ``sums / counts``. 8 lookups per box, uint32 wrap-around:
    exact when the true sum is < 2^32 -- guaranteed for ``count <= max_box_voxels(bits)``; pass ``bits`` to
    have that checked (FabricaError otherwise).
    """
    return _box_sum_nd(sat, lo, hi, 3, bits)


def box_sum2d(sat, lo, hi, bits=None):
    """2D version of ``box_sum3d`` for tables of ``sat2d_uint32``; corners ``(..., 2)`` in (y, x) order."""
    return _box_sum_nd(sat, lo, hi, 2, bits)


def box_mean3d(sat, lo, hi, lo_value: float, scale: float):
    """Mean data value of each (clamped) box, mapped back: ``lo_value + sum/count * scale`` (NaN if empty)."""
    s, c = box_sum3d(sat, lo, hi)
    with np.errstate(invalid="ignore", divide="ignore"):
        return lo_value + (s / c) * scale


# ----------------------------------------------------------------------------------------------- GPU build
def glsl_library() -> str:
    """The GLSL box-query functions (``gpu_shaders/lib/sat.glsl``) to prepend to a shader's source."""
    return (SHADER_DIR / "lib" / "sat.glsl").read_text()


_SHADERS = {}
_LOCAL = 64  # invocations per work group (lines scanned per group)


def release():
    """Drop the compiled compute shaders (GPU objects must be freed before Blender's GPU backend goes)."""
    _SHADERS.clear()


gpu_util.on_release(release)


def _compute_shader(variant: str):
    """Compile (once per session) the 'convert' or 'scan' variant of ``gpu_shaders/lib/sat_build.comp.glsl``."""
    sh = _SHADERS.get(variant)
    if sh is not None:
        return sh
    import gpu

    info = gpu.types.GPUShaderCreateInfo()
    info.local_group_size(_LOCAL, 1, 1)
    if variant == "convert":
        info.define("SAT_CONVERT", "1")
        info.image(0, "R32F", "FLOAT_3D", "src_img", qualifiers={"READ"})
        info.image(1, "R32UI", "UINT_3D", "sat_img", qualifiers={"WRITE"})
        info.push_constant("INT", "bitpattern")
        info.push_constant("INT", "pad")
    else:
        info.image(0, "R32UI", "UINT_3D", "sat_img", qualifiers={"READ", "WRITE"})
        info.push_constant("INT", "axis")
    info.push_constant("IVEC3", "size")  # the table's size (n + 1 per axis), x, y, z
    info.compute_source((SHADER_DIR / "lib" / "sat_build.comp.glsl").read_text())
    sh = gpu.shader.create_from_info(info)
    _SHADERS[variant] = sh
    return sh


def _upload_r32f(arr32):
    import gpu

    nz, ny, nx = arr32.shape
    buf = gpu.types.Buffer("FLOAT", arr32.size, np.ascontiguousarray(arr32).ravel())
    return gpu.types.GPUTexture((nx, ny, nz), format="R32F", data=buf)


def _convert_to_table(src, shape_zyx, bitpattern: bool, pad: int):
    """One compute pass: R32F texture ``src`` -> new R32UI texture (zero pad if ``pad``)."""
    import gpu

    nz, ny, nx = (d + pad for d in shape_zyx)
    tex = gpu.types.GPUTexture((nx, ny, nz), format="R32UI")
    sh = _compute_shader("convert")
    sh.bind()
    sh.image("src_img", src)
    sh.image("sat_img", tex)
    sh.uniform_int("bitpattern", 1 if bitpattern else 0)
    sh.uniform_int("pad", int(pad))
    sh.uniform_int("size", (nx, ny, nz))
    # one invocation per texel of an x-row: x over groups of _LOCAL, y and z as groups
    gpu.compute.dispatch(sh, (nx + _LOCAL - 1) // _LOCAL, ny, nz)
    return tex


def build_sat3d_gpu(q):
    """Build the same table as ``sat3d_uint32(q)`` on the GPU; returns an R32UI ``GPUTexture`` (nx+1, ny+1, nz+1).

    Only inside a GPU context (``RenderEngine.render`` with ``bl_use_gpu_context``). ``q`` (values < 2^24,
    i.e. at most 24 bits) is uploaded as float32 *values* (exact), one compute pass converts it to uint into the
    zero-padded R32UI image, then one pass per axis (x, y, z) where each invocation prefix-sums one line.
    """
    return _build_gpu(q, "a 3D array", axes=(0, 1, 2))


def _build_gpu(q, what, axes):
    """Upload ``q`` (3D, values < 2^MAX_BITS) as float32 values, convert it into a zero-padded R32UI table and
    prefix-sum that along ``axes`` (0 = x, 1 = y, 2 = z). ``what``: the shape expected, for the error message."""
    a = np.asarray(q)
    if a.ndim != 3:
        raise ValueError(f"expected {what}, got shape {a.shape}")
    if a.size and int(a.max()) >= (1 << MAX_BITS):
        raise ValueError(f"GPU SAT build needs values < 2^{MAX_BITS}")
    src = _upload_r32f(a.astype(np.float32))
    tex = _convert_to_table(src, a.shape, bitpattern=False, pad=1)
    del src
    _scan_gpu(tex, tuple(d + 1 for d in a.shape), axes=axes)
    return tex


def _scan_gpu(tex, shape_zyx, axes=(0, 1, 2)):
    import gpu

    nz, ny, nx = shape_zyx
    size = (nx, ny, nz)
    sh = _compute_shader("scan")
    for axis in axes:
        sh.bind()
        sh.image("sat_img", tex)
        sh.uniform_int("axis", axis)
        sh.uniform_int("size", size)
        # lines along `axis` are indexed by the two other axes: first over groups of _LOCAL, second as groups
        u, v = [size[a] for a in range(3) if a != axis]
        gpu.compute.dispatch(sh, (u + _LOCAL - 1) // _LOCAL, v, 1)


def upload_uint32_texture_gpu(arr):
    """Upload a uint32 3D array (e.g. a numpy-built SAT) bit-exactly into an R32UI texture (GPU context only).

    Integer textures cannot be filled from a FLOAT buffer, so the bit pattern goes through an R32F texture and
    a compute pass applies ``floatBitsToUint``.
    """
    a = np.ascontiguousarray(arr, dtype=np.uint32)
    src = _upload_r32f(a.view(np.float32))
    return _convert_to_table(src, a.shape, bitpattern=True, pad=0)


def read_uint32_texture_gpu(tex, shape_zyx):
    """Read an R32UI 3D texture back into a uint32 numpy array ``(nz, ny, nx)`` (gpu_util.read_3d)."""
    return gpu_util.read_3d(tex, shape_zyx, uint=True)


def scan_sat3d_gpu(tex, shape_zyx, axes=(0, 1, 2)):
    """Prefix-sum an R32UI 3D texture of size ``shape_zyx`` (z, y, x) in place along ``axes`` (0 = x, 1 = y,
    2 = z; the scans of ``build_sat3d_gpu``): a table whose texels already hold the zero-padded values (pad planes
    0) becomes the exclusive SAT. For effects that fill the padded image with a compute pass of their own (extao;
    VOM: a stack of 2D tables, axes x and y). GPU context."""
    _scan_gpu(tex, tuple(int(d) for d in shape_zyx), axes=tuple(axes))
