"""The plain scene description that the GPU renderer and the numpy reference both consume.

``snapshot(engine, depsgraph)`` is the bpy boundary: after it there are only numbers and arrays. Tests build
descriptions directly (``make_view``/``VolumeItem``) with any matrices.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# the helpers both paths share live in shared.py (with analytic tests); their old names stay importable here
from .shared import (Rays, index_to_mm, opacity_reference_mm, quantize_unorm16, rays_for,  # noqa: F401
                     spacing_mm, tf_mapping, unorm16_scale)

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
    known_range: tuple | None = None  # (min, max) of ``array`` when the import measured it (readback.seed_pending)

    @property
    def value_range(self):
        if self.known_range is not None:
            return self.known_range
        return float(self.array.min()), float(self.array.max())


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


def pixel_ndc(width, height):
    """NDC of pixel centres, arrays of shape (H, W), row 0 = bottom (Blender's result order)."""
    x = (np.arange(width) + 0.5) / width * 2 - 1
    y = (np.arange(height) + 0.5) / height * 2 - 1
    return np.meshgrid(x, y)
