"""The finish's image files (docs/finish.md, docs/farm.md): reading (OpenImageIO: float32, rows bottom first, sRGB
decoded, NaN refused), resampling, the Rec.709 -> working space matrix, the per-file cache of loaded pixels
(``cached_image``: a bad file fails again with the same message until it changes), the canvas image and its
fall-back to the paper (``load_canvas`` / ``canvas_source``), and the Image datablocks the settings point at
(``image_path`` / ``image_for``) with the conversion of files saved before they were datablocks (``upgrade``, run by
the load_post handler ``set_handlers`` installs).

The images the finish reads are Image datablocks: Blender then tracks them like any texture -- File > External Data
(pack, make paths relative, report missing files), relocating, linking, and Blender Asset Tracer (`bat pack`,
Flamenco). The plain settings carry the file each one's pixels come from.
"""
from __future__ import annotations

import os
import zlib

import numpy as np

from ...errors import FabricaError

try:
    import bpy
except ImportError:  # pragma: no cover - the reference and tools without Blender
    bpy = None

CANVAS_MAX = 4096           # a canvas image is resampled to at most this many pixels on its long side


def _oiio():
    try:
        import OpenImageIO as oiio
    except ImportError:
        import bpy as _bpy
        _bpy.utils.expose_bundled_modules()
        import OpenImageIO as oiio
    return oiio


def srgb_to_linear(x):
    x = np.asarray(x, np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((np.maximum(x, 0.0) + 0.055) / 1.055) ** 2.4)


def read_image(path, what):
    """An image file as float32 (H, W, C) with rows bottom first, its channel names, and whether it was stored as
    float (scene linear) or as integers (sRGB-encoded: decoded here). FabricaError naming the file otherwise."""
    if not path:
        raise FabricaError(f"{what}: no file is chosen")
    name = os.path.basename(path)
    if not os.path.isfile(path):
        raise FabricaError(f"{what} '{name}': the file does not exist ({path})")
    oiio = _oiio()
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise FabricaError(f"{what} '{name}' is not an image OpenImageIO can read ({oiio.geterror().strip()})")
    try:
        spec = inp.spec()
        px = inp.read_image(0, 0, 0, spec.nchannels, "float")
        names = list(spec.channelnames)
        is_float = spec.format.basetype in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE)
    finally:
        inp.close()
    if px is None or spec.width < 1 or spec.height < 1:
        raise FabricaError(f"{what} '{name}': its pixels could not be read ({oiio.geterror().strip()})")
    a = np.asarray(px, np.float32).reshape(spec.height, spec.width, spec.nchannels)[::-1]
    if not np.isfinite(a).all():
        raise FabricaError(f"{what} '{name}' holds NaN or infinite values")
    return a, names, is_float


def rgb_of(a, names, is_float):
    """Linear RGB (H, W, 3) of an image: a multilayer matcap's diffuse + specular layers, else R, G, B (or the
    first three channels, or grey)."""
    lower = [n.lower() for n in names]

    def layer(prefix):
        idx = [lower.index(f"{prefix}.{c}") for c in "rgb" if f"{prefix}.{c}" in lower]
        return a[..., idx] if len(idx) == 3 else None
    diffuse = layer("diffuse")
    if diffuse is not None:
        spec = layer("specular")
        return diffuse + (spec if spec is not None else 0.0)
    if all(c in lower for c in "rgb"):
        rgb = a[..., [lower.index(c) for c in "rgb"]]
    elif a.shape[-1] >= 3:
        rgb = a[..., :3]
    else:
        rgb = np.repeat(a[..., :1], 3, axis=-1)
    return rgb if is_float else srgb_to_linear(rgb).astype(np.float32)


def resample(img, width, height):
    """Bilinear resampling (clamp to edge) of (H, W, C) to (height, width, C) at the new pixels' centres."""
    H, W = img.shape[:2]
    if (H, W) == (height, width):
        return img
    ys = (np.arange(height) + 0.5) * H / height - 0.5
    xs = (np.arange(width) + 0.5) * W / width - 0.5
    y0 = np.floor(ys).astype(np.int64)
    x0 = np.floor(xs).astype(np.int64)
    fy, fx = (ys - y0)[:, None, None], (xs - x0)[None, :, None]
    y0c, y1c = np.clip(y0, 0, H - 1), np.clip(y0 + 1, 0, H - 1)
    x0c, x1c = np.clip(x0, 0, W - 1), np.clip(x0 + 1, 0, W - 1)
    a = img[y0c][:, x0c] * (1 - fx) + img[y0c][:, x1c] * fx
    b = img[y1c][:, x0c] * (1 - fx) + img[y1c][:, x1c] * fx
    return (a * (1 - fy) + b * fy).astype(np.float32)


def space_matrix(space):
    """3x3 Rec.709 linear RGB -> the working space's linear RGB, through XYZ normalised by each space's white (so
    greys stay grey); None for Rec.709 itself. Matcaps and 8-bit images are Rec.709 / sRGB."""
    from ... import colour
    name = colour.resolve_space(space or colour.DEFAULT_SPACE)
    if name == colour.DEFAULT_SPACE:
        return None

    def norm(s):
        M = colour.rgb_to_xyz_matrix(s)
        return M / colour.reference_white(s)[:, None]
    return np.linalg.inv(norm(name)) @ norm(colour.DEFAULT_SPACE)


def file_key(path):
    try:
        st = os.stat(path)
        return (path, st.st_mtime_ns, st.st_size)
    except OSError:
        return (path, None, None)


def cached_image(cache, path, space, load):
    """``load()`` cached in ``cache`` by file (path, mtime, size) and space -- a FabricaError too: a bad file fails
    again with the same message, without being read again, until it changes."""
    key = file_key(path) + (space,)
    hit = cache.get(key)
    if hit is None:
        try:
            hit = load()
        except FabricaError as e:
            # cache the message, not the exception: its traceback would keep every caller's frame (and the GPU
            # textures in them) alive until interpreter exit, after Blender's GPU backend is gone
            hit = FabricaError(str(e))
        cache[key] = hit
    if isinstance(hit, FabricaError):
        raise FabricaError(str(hit))
    return hit


# ----------------------------------------------------------------------------------------------- the canvas image
_canvas_cache = {}


def load_canvas(path, space=None):
    """A canvas image as linear RGB float32 (H, W, 3), rows bottom first, at most CANVAS_MAX on its long side."""
    def load():
        a, names, is_float = read_image(path, "Canvas image")
        rgb = rgb_of(a, names, is_float)
        h, w = rgb.shape[:2]
        if max(h, w) > CANVAS_MAX:
            f = CANVAS_MAX / max(h, w)
            rgb = resample(rgb, max(1, round(w * f)), max(1, round(h * f)))
        T = space_matrix(space)
        return (rgb @ T.T.astype(np.float32) if T is not None else rgb).astype(np.float32)
    return cached_image(_canvas_cache, path, space, load)


def canvas_source(plain):
    """('IMAGE', array) or ('PAPER', None) -- a canvas image that cannot be read falls back to the paper --, and
    the warnings. The image is converted to plain["space"] (the working space when the settings were read)."""
    if plain.get("canvas_kind") == "IMAGE":
        try:
            return ("IMAGE", load_canvas(plain.get("canvas_path", ""), plain.get("space"))), []
        except FabricaError as e:
            return ("PAPER", None), [f"{e}; the canvas falls back to the procedural paper"]
    return ("PAPER", None), []


# ----------------------------------------------------------------------------------------- Image datablocks
FILE_VERSION = 1        # stamped on every scene's settings at save; 0 (absent) = saved before the images were
                        # datablocks (StringProperty paths, canvas on by default): converted on load


                        # datablocks (StringProperty paths, canvas on by default): converted on load
_EXT = {"PNG": ".png", "JPEG": ".jpg", "OPEN_EXR": ".exr", "OPEN_EXR_MULTILAYER": ".exr", "TIFF": ".tif",
        "TARGA": ".tga", "TARGA_RAW": ".tga", "BMP": ".bmp", "HDR": ".hdr", "JPEG2000": ".jp2", "WEBP": ".webp"}


_packed_files = {}      # (image name, packed file address, size) -> the file its bytes were written to


def image_path(image, what="Image"):
    """The file an Image datablock's pixels come from: its file (absolute; a relative path resolved against the
    .blend, or the library it is linked from), or -- packed into the .blend -- its bytes written once into the
    session's temporary folder under the image's own file name (messages name the user's file). "" without an
    image; FabricaError for an image that is neither a file nor packed (generated, a render result)."""
    if image is None:
        return ""
    name = os.path.basename(bpy.path.abspath(image.filepath_raw, library=image.library)) or image.name
    pf = image.packed_file
    if pf is not None:
        if not os.path.splitext(name)[1]:
            name += _EXT.get(image.file_format, "")
        key = (image.name_full, pf.as_pointer(), pf.size)
        out = _packed_files.get(key)
        if out is None or not os.path.isfile(out):
            import tempfile
            data = bytes(pf.data)
            folder = os.path.join(bpy.app.tempdir or tempfile.gettempdir(), "fabrica_packed",
                                  f"{zlib.crc32(data):08x}_{len(data)}")
            os.makedirs(folder, exist_ok=True)
            out = os.path.join(folder, name)
            if not os.path.isfile(out):
                with open(out + ".part", "wb") as fh:
                    fh.write(data)
                os.replace(out + ".part", out)
            _packed_files[key] = out
        return out
    if image.source not in ("FILE", "SEQUENCE", "MOVIE") or not image.filepath_raw:
        raise FabricaError(f"{what} '{image.name}' has no file (a {image.source.lower()} image): save it to a file "
                           f"or pack it (Image > Pack)")
    return os.path.normpath(bpy.path.abspath(image.filepath_raw, library=image.library))


def image_for(path):
    """The Image datablock of a file path: one that already reads that file, else a new one (relative '//' paths
    stay relative). A missing file still gets its datablock, so Report Missing Files and BAT list it and the
    render reports it."""
    if not path:
        return None
    want = os.path.normpath(bpy.path.abspath(path))
    for im in bpy.data.images:
        if (im.source == "FILE" and im.packed_file is None and im.library is None
                and os.path.normpath(bpy.path.abspath(im.filepath_raw)) == want):
            return im
    try:
        return bpy.data.images.load(path, check_existing=True)
    except RuntimeError:  # the file is missing or unreadable: a datablock all the same
        im = bpy.data.images.new(os.path.basename(want) or "image", 1, 1)
        im.source = "FILE"
        im.filepath = path
        return im


def legacy_path(path_attr, image_attr):
    """Update callback of a deprecated StringProperty path (files and scripts from before FILE_VERSION 1): the
    path becomes the Image datablock ``image_attr`` and the string is cleared."""
    def update(self, context):
        p = self.get(path_attr)
        if p:
            setattr(self, image_attr, image_for(p))
            self[path_attr] = ""
    return update


def image_update(self, context):
    self.id_data.update_tag()  # props.tag_on_update leaves pointer properties alone


def upgrade(settings):
    """Convert one scene's finish settings saved before FILE_VERSION 1 (an old .blend, on load): the image paths
    become Image datablocks, and the canvas keeps the old default (on) where the file never set it, so the old
    file renders the picture it did. Settings that were never touched (a new file) stay as they are. True if
    anything changed."""
    if settings.version >= FILE_VERSION or not settings.keys():
        return False
    owners = [(settings, "default_path", "default_image"), (settings, "canvas_path", "canvas_image")]
    owners += [(it, "path", "image") for it in settings.spheres]
    for owner, attr, img in owners:
        p = owner.get(attr)
        if p:
            setattr(owner, img, image_for(p))
            owner[attr] = ""
    if settings.get("canvas") is None:
        settings.canvas = True
    settings.version = FILE_VERSION
    return True


if bpy is not None:
    from bpy.app.handlers import persistent

    @persistent
    def _on_load_post(*_args):
        for sc in bpy.data.scenes:
            st = getattr(getattr(sc, "fabrica", None), "finish", None)
            if st is not None and sc.library is None:
                upgrade(st)

    @persistent
    def _on_save_pre(*_args):
        for sc in bpy.data.scenes:
            st = getattr(getattr(sc, "fabrica", None), "finish", None)
            if st is not None and sc.library is None and st.version != FILE_VERSION:
                st.version = FILE_VERSION

    _HANDLERS = (("load_post", _on_load_post), ("save_pre", _on_save_pre))


def set_handlers(on):
    """Install (on) or remove the load / save handlers: the finish's Settings do when Blender (un)registers them."""
    for name, fn in _HANDLERS:
        lst = getattr(bpy.app.handlers, name)
        if on and fn not in lst:
            lst.append(fn)
        elif not on and fn in lst:
            lst.remove(fn)
