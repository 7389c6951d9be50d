"""The lit spheres a frame uses (docs/finish.md): sources ("matcap:<name>" = Blender's bundled multilayer EXR, or a
file), loading one (diffuse + specular, resampled to SPHERE_RES, in the working space, rounded to float16 as the
RGBA16F texture array holds it), the SphereSet of a frame with its fall-backs (a bad structure's sphere -> the
default; a bad default -> Blender's DEFAULT_MATCAP; if even that fails, lit spheres are skipped) and the per-label
table of sphere layers (``label_layer_table``). The GPU pass and the numpy reference read the same SphereSet.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from ...errors import FabricaError
from .images import bpy, cached_image, file_key, image_path, read_image, resample, rgb_of, space_matrix

SPHERE_RES = 256            # every sphere is resampled to this (Blender's matcaps are 512 x 512: bound per draw,
                            # half the size costs llvmpipe a quarter of the time; 256 px is finer than a lit
                            # structure needs)
DEFAULT_MATCAP = "clay_studio"
MATCAP_PREFIX = "matcap:"   # a source "matcap:<name>" is Blender's bundled studiolights/matcap/<name>.exr


def bundled_dir():
    """Blender's bundled matcap folder (None outside Blender)."""
    if bpy is None:
        return None
    return bpy.utils.system_resource("DATAFILES", path="studiolights/matcap")


def bundled_names():
    """Names (file stems) of the bundled matcaps, sorted."""
    d = bundled_dir()
    if not d or not os.path.isdir(d):
        return []
    return sorted(f[:-4] for f in os.listdir(d) if f.lower().endswith(".exr"))


def source_path(source):
    """The file a sphere source names: 'matcap:<name>' -> the bundled EXR, anything else is a file path."""
    s = str(source or "")
    if s.startswith(MATCAP_PREFIX):
        return os.path.join(bundled_dir() or "", s[len(MATCAP_PREFIX):] + ".exr")
    return s


def source_of(matcap, image, what="Lit sphere"):
    """The source of a sphere setting (a matcap enum value + its Image): "matcap:<name>" or the image's file."""
    if matcap == "FILE":
        return image_path(image, what)
    return MATCAP_PREFIX + matcap


def spheres_on(plain):
    """Whether these plain settings draw lit spheres."""
    return bool(plain.get("lit_spheres"))


_sphere_cache = {}  # (path, mtime, size, space) -> float32 (S, S, 3) or FabricaError


def load_sphere(source, space=None):
    """The lit colour (diffuse + specular) of a sphere source: float32 (SPHERE_RES, SPHERE_RES, 3), rows bottom
    first, in the working space, rounded to float16 (what the RGBA16F texture array holds). A non-square image
    gives its centred square. Cached by file (path, mtime, size); FabricaError for a bad file."""
    path = source_path(source)

    def load():
        a, names, is_float = read_image(path, "Lit sphere")
        rgb = rgb_of(a, names, is_float)
        h, w = rgb.shape[:2]
        m = min(h, w)
        rgb = rgb[(h - m) // 2:(h - m) // 2 + m, (w - m) // 2:(w - m) // 2 + m]
        rgb = resample(rgb, SPHERE_RES, SPHERE_RES)
        T = space_matrix(space)
        if T is not None:
            rgb = rgb @ T.T.astype(np.float32)
        return np.clip(rgb, -65504.0, 65504.0).astype(np.float16).astype(np.float32)
    return cached_image(_sphere_cache, path, space, load)


@dataclass
class SphereSet:
    """The spheres a frame uses: stack (N, S, S, 3) float32 (layer 0 = the default sphere), layer of each label
    id with its own sphere, the sources per layer, messages for the sources that failed."""
    stack: np.ndarray | None
    layer_of: dict = field(default_factory=dict)
    sources: tuple = ()
    warnings: list = field(default_factory=list)
    key: tuple = ()  # identity of the stack's content: the layers' files (path, mtime, size) and the space

    @property
    def ok(self):
        return self.stack is not None


def sphere_set(plain, space=None):
    """Load the plain settings' spheres with the fall-backs of the module doc."""
    warnings = []

    def try_load(src, what):
        try:
            return load_sphere(src, space)
        except FabricaError as e:
            warnings.append(f"{e}; {what}")
            return None
    default_src = plain.get("default_sphere") or MATCAP_PREFIX + DEFAULT_MATCAP
    default = try_load(default_src, f"using Blender's '{DEFAULT_MATCAP}' matcap as the default sphere")
    if default is None:
        default_src = MATCAP_PREFIX + DEFAULT_MATCAP
        default = try_load(default_src, "lit spheres are skipped")
    if default is None:
        return SphereSet(None, {}, (), warnings)
    layers, sources, layer_of = [default], [default_src], {}
    keys = [file_key(source_path(default_src))]
    for lab, src in sorted((int(k), v) for k, v in (plain.get("label_spheres") or {}).items()):
        if lab < 0 or not src:
            continue
        if src in sources:
            layer_of[lab] = sources.index(src)
            continue
        img = try_load(src, f"structure {lab} uses the default sphere")
        if img is None:
            continue
        layer_of[lab] = len(layers)
        layers.append(img)
        sources.append(src)
        keys.append(file_key(source_path(src)))
    key = tuple(keys) + (space,)
    hit = _stack_cache.get(key)
    if hit is None:
        _stack_cache.clear()  # keep one stack: the current scene's
        hit = _stack_cache[key] = np.stack(layers)
    return SphereSet(hit, layer_of, tuple(sources), warnings, key)


_stack_cache = {}


def label_layer_table(layer_of):
    """(table (rows, 256) float32 of sphere layers per id, 256 ids per row; largest id in it)."""
    mx = max(layer_of) if layer_of else 0
    rows = mx // 256 + 1
    T = np.zeros(rows * 256, np.float32)
    for k, v in layer_of.items():
        T[k] = v
    return T.reshape(rows, 256), mx
