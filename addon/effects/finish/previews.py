"""The panel's sphere previews (bpy.utils.previews: one icon per sphere file, cached by file) and the matcap enum's
items (Blender's bundled matcaps with their previews, and 'FILE').
"""
from __future__ import annotations

import numpy as np

from ...errors import FabricaError
from .images import file_key, resample
from .spheres import DEFAULT_MATCAP, MATCAP_PREFIX, bundled_names, load_sphere, source_of, source_path


_previews = {"coll": None, "icons": {}}


def _preview_collection():
    if _previews["coll"] is None:
        import atexit
        import bpy.utils.previews
        _previews["coll"] = bpy.utils.previews.new()
        atexit.register(release_previews)  # runs before bpy.utils.previews' own leak check
    return _previews["coll"]


def sphere_preview(source, size=96):
    """Icon id of a small preview of a sphere source (diffuse + specular, view transform sRGB), 0 if it cannot be
    read. Cached per file."""
    path = source_path(source)
    key = file_key(path)
    icon = _previews["icons"].get(key)
    if icon is not None:
        return icon
    try:
        img = resample(load_sphere(source), size, size)
    except FabricaError:
        _previews["icons"][key] = 0
        return 0
    enc = np.clip(np.where(img <= 0.0031308, 12.92 * img, 1.055 * np.power(np.maximum(img, 0), 1 / 2.4) - 0.055),
                  0, 1)
    rgba = np.concatenate([enc, np.ones(enc.shape[:2] + (1,))], axis=-1).astype(np.float32)  # rows bottom first
    pv = _preview_collection().new(f"fabrica_sphere_{len(_previews['icons'])}")
    pv.image_size = (size, size)
    pv.image_pixels_float = rgba.ravel().tolist()
    _previews["icons"][key] = pv.icon_id
    return pv.icon_id


def release_previews():
    if _previews["coll"] is not None:
        import bpy.utils.previews
        bpy.utils.previews.remove(_previews["coll"])
        _previews["coll"] = None
        _previews["icons"].clear()


_enum_items = []  # Blender keeps only references to the strings we hold


def matcap_items(self, context):
    """Enum items: Blender's bundled matcaps (with previews) and 'FILE' (any image file)."""
    if not _enum_items:
        for i, n in enumerate(bundled_names()):
            _enum_items.append((n, n.replace("_", " ").title(), f"Blender's bundled matcap {n}.exr",
                                sphere_preview(MATCAP_PREFIX + n), i))
        _enum_items.append(("FILE", "Image", "An image (datablock: packed, relative or linked like any image; "
                            "multilayer EXR matcaps: diffuse + specular)", "FILE_IMAGE", len(_enum_items)))
    return _enum_items


def default_index():
    names = bundled_names()
    return names.index(DEFAULT_MATCAP) if DEFAULT_MATCAP in names else 0


def preview_of(matcap, image):
    try:
        return sphere_preview(source_of(matcap, image))
    except FabricaError:
        return 0
