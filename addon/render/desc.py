"""The plain scene description that the GPU renderer and the numpy reference both consume.

``snapshot(engine, depsgraph)`` is the bpy boundary: after it there are only numbers and arrays. Tests build
descriptions directly (``make_view``/``VolumeItem``) with any matrices.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BACKGROUND_DEPTH = 1.0e10  # what Blender's Depth pass holds where nothing was hit


@dataclass
class View:
    name: str
    view_matrix: np.ndarray   # world -> camera, 4x4 float64
    proj_matrix: np.ndarray   # camera -> clip (OpenGL), 4x4 float64
    width: int
    height: int


@dataclass
class RenderSettings:
    samples_per_voxel: float = 2.0
    jitter: bool = False
    early_termination: float = 0.99
    empty_space_skipping: bool = True
    ambient: float = 0.3
    diffuse: float = 0.7
    specular: float = 0.25
    shininess: float = 32.0
    depth_opacity: float = 0.5
    seed: int = 0
    gradients: str = "AUTO"  # GRADIENT_MODES: 'AUTO' | 'PRECOMPUTED' | 'ON_THE_FLY' | 'AFTER_FIRST'
    selection: bool = False  # write the selection buffer (first visible sample's position and label per pixel)
    normals: bool = False  # write the normal map (+ selection buffer) for the Normal / Structure passes (render/maps.py)
    working_space: str = "Linear Rec.709"  # the scene's working colour space (bpy.data.colorspace.working_space)


GRADIENT_TEX_MAX_VOXELS = 2 ** 24  # Auto: precomputed from the first frame up to 256^3 (128 MiB of RGBA16F)
GRADIENT_MODES = ("AUTO", "PRECOMPUTED", "ON_THE_FLY", "AFTER_FIRST")


def gradient_policy(item, settings) -> str:
    """Where a volume's shading gradients come from: 'TEXTURE' (the RGBA16F texture, built before the first frame),
    'ON_THE_FLY' (6 density fetches per shaded sample) or 'DEFERRED' (on the fly in the volume's first frame; the
    texture is built before a later one and used from then on: render/gpu_raycast.build_deferred_gradients).
    Auto: TEXTURE up to GRADIENT_TEX_MAX_VOXELS, DEFERRED above (docs/performance.md has the measurements)."""
    mode = settings.gradients
    if mode == "ON_THE_FLY":
        return "ON_THE_FLY"
    if mode == "PRECOMPUTED":
        return "TEXTURE"
    if mode == "AUTO" and item.array.size <= GRADIENT_TEX_MAX_VOXELS:
        return "TEXTURE"
    return "DEFERRED"


def use_gradient_texture(item, settings) -> bool:
    """Whether this frame's shaded samples read the precomputed gradient texture (1 RGBA16F fetch, w free for an
    effect's scalar) instead of computing the same central differences from 6 density fetches. A deferred volume
    reads it once it exists: the GPU texture cache holds it (built between frames, never inside one, so the core,
    the effects and the numpy reference of a frame all see the same answer)."""
    policy = gradient_policy(item, settings)
    if policy != "DEFERRED":
        return policy == "TEXTURE"
    from . import gpu_util  # (no bpy: the cache's keys are plain tuples)
    return gpu_util.peek(("gradient", item.key)) is not None


@dataclass
class VolumeItem:
    key: tuple                 # identity of the voxel data (path, mtime, size) or any hashable for tests
    array: np.ndarray          # float32 (nz, ny, nx) original units
    index_to_world: np.ndarray  # voxel centre index -> Blender world, 4x4 float64
    lut: np.ndarray            # (N, 4) float64 RGBA; alpha = opacity per opacity reference length (mm)
    window: tuple              # (lo, hi) data values mapped to LUT positions 0 and 1
    opacity_scale: float = 1.0
    shading: bool = True
    mode: str = "DVR"
    name: str = ""
    labels: np.ndarray | None = None
    effects: dict = field(default_factory=dict)  # effect NAME -> plain settings (dict)
    mode_params: dict = field(default_factory=dict)  # non-DVR mode parameters (see render/modes.py)
    index_to_mm: np.ndarray | None = None  # voxel index -> scan millimetres (3x3 or 4x4); None: index_to_world
    opacity_reference: float = 0.0  # mm of tissue the TF opacity is defined for; 0: the smallest spacing
    labels_key: tuple | None = None  # identity of the label data (edits bump it); None: derived from key
    label_style: dict = field(default_factory=dict)  # {"color": {id: (r, g, b, w)}, "hidden": [ids]}

    @property
    def value_range(self):
        return float(self.array.min()), float(self.array.max())


def index_to_mm(item) -> np.ndarray:
    """3x3 voxel index -> scan millimetres (the physical lengths opacity is defined in). Items built without it
    (tests) take their index -> world matrix."""
    m = item.index_to_mm if item.index_to_mm is not None else item.index_to_world
    return np.asarray(m, dtype=np.float64)[:3, :3]


def spacing_mm(item) -> np.ndarray:
    """Voxel spacing (x, y, z) in mm: the lengths of the index axes."""
    return np.linalg.norm(index_to_mm(item), axis=0)


def opacity_reference_mm(item) -> float:
    """The physical length the TF opacity is defined for: the item's setting, or its smallest spacing."""
    ref = float(item.opacity_reference or 0.0)
    if ref > 0 and np.isfinite(ref):
        return ref
    sp = spacing_mm(item)
    sp = sp[np.isfinite(sp) & (sp > 0)]
    return float(sp.min()) if sp.size else 1.0


@dataclass
class SceneDesc:
    views: list
    volumes: list
    settings: RenderSettings
    background: tuple = (0.0, 0.0, 0.0, 1.0)   # linear RGB + alpha 1
    film_transparent: bool = False
    frame: int = 1
    effects: dict = field(default_factory=dict)  # scene-scope effect NAME -> plain settings (e.g. VOM)
    meshes: list = field(default_factory=list)  # render/meshes.MeshItem: opaque meshes drawn with the volumes


# ----------------------------------------------------------------------------------------------- cameras
def perspective(fov_x, aspect, near, far, shift=(0.0, 0.0)):
    """OpenGL projection like Blender's for a sensor fit of HORIZONTAL; fov in radians; aspect = w/h."""
    r = near * np.tan(fov_x / 2)
    t = r / aspect
    sx, sy = shift
    l, rr = -r + 2 * r * sx, r + 2 * r * sx
    b, tt = -t + 2 * r * sy, t + 2 * r * sy
    return np.array([
        [2 * near / (rr - l), 0, (rr + l) / (rr - l), 0],
        [0, 2 * near / (tt - b), (tt + b) / (tt - b), 0],
        [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0, 0, -1, 0]], dtype=np.float64)


def orthographic(scale_x, aspect, near, far):
    r, t = scale_x / 2, scale_x / 2 / aspect
    return np.array([
        [1 / r, 0, 0, 0],
        [0, 1 / t, 0, 0],
        [0, 0, -2 / (far - near), -(far + near) / (far - near)],
        [0, 0, 0, 1]], dtype=np.float64)


def look_at(eye, target, up=(0, 0, 1)):
    """World -> camera matrix of a camera at eye looking at target (camera looks along its -z)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    if abs(np.dot(f, up / np.linalg.norm(up))) > 0.999:
        up = np.array([0.0, 1.0, 0.0]) if abs(f[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


@dataclass
class Rays:
    """Rays of one view through one volume, in that volume's voxel index space.

    For the pixel with NDC (x, y): origin o = O0 + x*Ox + y*Oy, direction d = D0 + x*Dx + y*Dy, scaled so that
    the parameter s along o + s*d is the camera-space depth (-z): clip s in [near, far]. Linear in NDC for both
    perspective and orthographic projections.
    """
    O0: np.ndarray
    Ox: np.ndarray
    Oy: np.ndarray
    D0: np.ndarray
    Dx: np.ndarray
    Dy: np.ndarray
    near: float
    far: float
    ortho: bool


def rays_for(view: View, index_to_world: np.ndarray) -> Rays:
    P = np.asarray(view.proj_matrix, dtype=np.float64)
    Pinv = np.linalg.inv(P)

    def unproj(x, y, z):
        h = Pinv @ np.array([x, y, z, 1.0])
        return h[:3] / h[3]

    ortho = abs(P[3, 3] - 1.0) < 1e-9 and abs(P[3, 2]) < 1e-12
    near = -unproj(0, 0, -1)[2]
    far = -unproj(0, 0, 1)[2]

    def od(x, y):
        q = unproj(x, y, -1)
        if ortho:
            return np.array([q[0], q[1], 0.0]), np.array([0.0, 0.0, -1.0])
        return np.zeros(3), q / -q[2]

    (o0, d0), (o1, d1), (o2, d2) = od(0, 0), od(1, 0), od(0, 1)
    M = np.linalg.inv(np.asarray(index_to_world, dtype=np.float64)) @ np.linalg.inv(view.view_matrix)
    pt = lambda v: M[:3, :3] @ v + M[:3, 3]  # noqa: E731
    dr = lambda v: M[:3, :3] @ v  # noqa: E731
    return Rays(pt(o0), dr(o1 - o0), dr(o2 - o0), dr(d0), dr(d1 - d0), dr(d2 - d0), float(near), float(far), ortho)


def pixel_ndc(width, height):
    """NDC of pixel centres, arrays of shape (H, W), row 0 = bottom (Blender's result order)."""
    x = (np.arange(width) + 0.5) / width * 2 - 1
    y = (np.arange(height) + 0.5) / height * 2 - 1
    return np.meshgrid(x, y)


# ------------------------------------------------------------------------------------------- data mapping
def unorm16_scale(vmin, vmax):
    """(vmin, k) as float32: the density texture holds q = rint((x - vmin) * k) clipped to 0..65535, every
    operation in float32 (the GPU's quantisation pass computes exactly the same IEEE float32 values)."""
    span = float(vmax) - float(vmin)
    if not np.isfinite(span) or span <= 0:
        return np.float32(vmin if np.isfinite(vmin) else 0.0), np.float32(0.0)
    return np.float32(vmin), np.float32(65535.0 / span)


def quantize_unorm16(array, vmin, vmax):
    """The density texture: values normalised over [vmin, vmax] and quantised to 16 bits in float32 arithmetic
    (``unorm16_scale``; exact for integer data spanning 65535 steps; a step of the quantisation otherwise). A
    constant volume maps to 0. Returns uint16. Works in slabs, so no float64 or float32 copy of the volume."""
    a = np.asarray(array)
    v0, k = unorm16_scale(vmin, vmax)
    if k == 0:
        return np.zeros(a.shape, np.uint16)
    out = np.empty(a.shape, np.uint16)
    flat_in = a.reshape(a.shape[0], -1) if a.ndim > 1 else a.reshape(1, -1)
    flat_out = out.reshape(flat_in.shape)
    step = max(1, (1 << 18) // max(1, flat_in.shape[1]))  # ~256 K values (1 MB, cache-sized) at a time
    buf = np.empty((min(step, flat_in.shape[0]), flat_in.shape[1]), np.float32)
    for s in range(0, flat_in.shape[0], step):
        x = flat_in[s:s + step]
        t = buf[: len(x)]
        np.subtract(x, v0, out=t, dtype=np.float32)
        np.multiply(t, k, out=t)
        np.rint(t, out=t)
        np.clip(t, 0, 65535, out=flat_out[s:s + step], casting="unsafe")  # integers in range: the cast is exact
    return out


def tf_mapping(vmin, vmax, window):
    """(scale, offset) with lut_pos = normalised_density * scale + offset, lut_pos 0..1 across the window."""
    lo, hi = float(window[0]), float(window[1])
    w = hi - lo
    if not np.isfinite(w) or abs(w) < 1e-12:
        w = 1e-12
    span = vmax - vmin if vmax > vmin else 0.0
    lim = 1e30  # stays finite in the float32 uniform buffer (0 * inf would be NaN on the GPU)
    return float(np.clip(span / w, -lim, lim)), float(np.clip((vmin - lo) / w, -lim, lim))
