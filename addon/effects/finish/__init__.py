"""Illustrative finish (thesis 7.2.4, eq. 7.1): contours on CIELab L, lit spheres per structure, a canvas.

Three finishes, each compiled and run only when it is on (docs/finish.md has the whole model and the numbers).
The post pass (``gpu_shaders/effects/finish.frag.glsl``: with contours a pass for L, then one full-screen pass for
spheres and contours) computes
eq. 7.1, ``Color = (w Phong + (1 - w) LS(Normal)) * int_contour``, on the frame the earlier passes left:

- **Lit spheres**: ``S = w F.rgb + (1 - w) F.a LS(N)`` (premultiplied) with F the volumes' composite before the
  background (``frame.extra["front"]``: the layer itself for one volume), w = ``weight`` (0.5: the thesis's equal
  weights). N = the pixel's normal from the merged normal map (render/maps.py: the normal of the sample with the
  largest compositing weight in DVR, of the selected sample in the other modes; octahedral, 12 + 12 bits) in view
  space; LS = the sphere of the pixel's structure (the label at that sample; one sphere per label id plus a default
  one for every other id and for volumes without labels) looked up like Blender's matcap shading
  (``matcap_uv_compute``: view vector I towards the eye, uv = (b1.N, b2.N) * 0.496 + 0.5), bilinear, from one
  RGBA16F texture array (``SPHERE_RES`` square layers): the diffuse + specular layers of Blender's bundled
  multilayer EXR matcaps (OpenImageIO), or any image file. Pixels without a structure or a normal keep F.
  The frame gets ``pre = C + (S - F)``: the change of the volumes' colour carried into the frame, so whatever an
  earlier post pass (VOM) added stays; without one it is exactly ``S + (1 - F.a) background``.
- **Contours**: ``int_contour`` from a Sobel filter on the CIELab L (the scene's working space, addon/colour.py)
  of C, the frame as ray cast and composited ("Phong" of 7.1, over the canvas) -- L only: the thesis's reason,
  luminance carries the most perceptible edges, all channels give clutter. Taps at +-width/2 pixels (the colour
  read bilinearly, clamp to edge, then its L); ``g = |Sobel| / 4`` (a step of dL gives g = dL);
  ``edge = clamp((g - t) / t)`` (t = threshold in L units; full at 2t), optionally the max with the same on
  ln(depth) (depth discontinuities, beyond the thesis, off by default). ``int_contour = 1 - strength * edge``;
  ``out = int_contour * pre + (1 - int_contour) * (contour colour, 1)`` (a black contour is 7.1's product).
- **Canvas**: the composite pass's background hook: ``bg' = opacity (canvas, 1) + (1 - opacity) bg`` under the
  picture: a procedural paper (seeded value-noise octaves on an unbounded hashed lattice, in image-height units:
  resolution independent, no tiles, so no seams; baked once per frame size into an R32F texture by
  ``prepare_background``) or an image file scaled to cover the frame. In F12, batch and the viewport alike (the
  viewport runs the same composite). The paper's luminance varies by < 4 L across any Sobel kernel, so the
  default threshold (10 L) draws no contour on it.

Defaults: enabling the finish turns on what eq. 7.1 is -- contours and lit spheres (Blender's clay_studio matcap,
w = 0.5) --; the canvas replaces the world colour (beyond the thesis) and stays off until asked for.

Files: a sphere or canvas image is an Image datablock (``image_path``: its file, or its packed bytes), so Blender
and BAT track it (docs/farm.md); the bundled matcaps are in Blender's own folder on every machine. Settings from
files saved before (StringProperty paths) are converted on load (``upgrade``).

Order: the finish is the last scene post pass (after VOM), before the per-volume legend. Bad files (a sphere or
canvas image missing, not an image, no colour channels, NaN) never stop a render: the structure falls back to the
default sphere (a bad default to the bundled ``DEFAULT_MATCAP``; if even that fails, lit spheres are skipped), a
bad canvas image to the paper; ``plain(settings)["warnings"]`` carries the messages, which the engine reports
(Blender's report system: a WARNING per message).

Reference (numpy, float64, written apart from the GLSL): ``reference_background`` (``canvas_paper`` /
``canvas_image_numpy``) and ``post_reference`` (``lit_spheres_numpy``, ``contour_edges``: Lab through
addon/colour.py, its own bilinear taps). Both paths read the same sphere stack (rounded to float16 as the RGBA16F
texture array holds it) and the same canvas image array.
"""
from __future__ import annotations
from ...render.effect import Effect

import os
import zlib
from dataclasses import dataclass, field

import numpy as np

from ...errors import FabricaError
from ..common import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, FloatVectorProperty,
                     IntProperty, PointerProperty, StringProperty, bpy, section, toggled)
from ...render import gpu_util

NAME = "finish"
SCOPE = "scene"
MODES = ("DVR", "MIP", "MINIP", "LMIP", "MIDA", "DEMIP", "DEMIP_SPHERE")
# no ray-march code of its own (no DEFINE): the maps are core features (needs), the rest is frame-level
HOOKS = {"background": "fin_canvas"}
BACKGROUND_GLSL = '#include "effects/finish/finish_canvas.glsl"\n'
BACKGROUND_SAMPLERS = [("FLOAT_2D", "u_fin_canvas")]
BACKGROUND_PUSH = [("VEC4", "u_fin_paper"), ("VEC4", "u_fin_paper_col"), ("VEC4", "u_fin_canvas_fit"),
                   ("INT", "u_fin_seed")]

SPHERE_RES = 256            # every sphere is resampled to this (Blender's matcaps are 512 x 512: bound per draw, half the
                            # size costs llvmpipe a quarter of the time; 256 px is finer than a lit structure needs)
DEFAULT_MATCAP = "clay_studio"
MATCAP_PREFIX = "matcap:"   # a source "matcap:<name>" is Blender's bundled studiolights/matcap/<name>.exr
CANVAS_MAX = 4096           # a canvas image is resampled to at most this many pixels on its long side
PAPER_F = (2.0, 5.0, 11.0, 60.0, 140.0, 300.0, 700.0)   # cycles per image height (times the scale)
PAPER_W = (0.25, 0.2, 0.12, 0.08, 0.12, 0.14, 0.10)     # octave weights (normalised to sum 1)
PAPER_FIBRES_FROM = 3       # octaves from this one on are stretched and ridged (fibres)

DEFAULTS = {
    "contours": True, "threshold": 10.0, "width": 2.0, "strength": 1.0, "contour_color": (0.02, 0.015, 0.01),
    "depth_contours": False, "depth_threshold": 0.1,
    "lit_spheres": True, "weight": 0.5, "default_sphere": MATCAP_PREFIX + DEFAULT_MATCAP, "label_spheres": {},
    "canvas": False, "canvas_kind": "PAPER", "canvas_path": "", "paper_color": (0.90, 0.86, 0.76),
    "paper_seed": 0, "paper_scale": 1.0, "paper_strength": 0.2, "canvas_opacity": 1.0,
}


# ----------------------------------------------------------------------------------------------- sources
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


def _rgb_of(a, names, is_float, what, path):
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


_sphere_cache = {}  # (path, mtime, size, space) -> float32 (S, S, 3) or FabricaError


def _file_key(path):
    try:
        st = os.stat(path)
        return (path, st.st_mtime_ns, st.st_size)
    except OSError:
        return (path, None, None)


def _cached_image(cache, path, space, load):
    """``load()`` cached in ``cache`` by file (path, mtime, size) and space -- a FabricaError too: a bad file fails
    again with the same message, without being read again, until it changes."""
    key = _file_key(path) + (space,)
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


def load_sphere(source, space=None):
    """The lit colour (diffuse + specular) of a sphere source: float32 (SPHERE_RES, SPHERE_RES, 3), rows bottom
    first, in the working space, rounded to float16 (what the RGBA16F texture array holds). A non-square image
    gives its centred square. Cached by file (path, mtime, size); FabricaError for a bad file."""
    path = source_path(source)

    def load():
        a, names, is_float = read_image(path, "Lit sphere")
        rgb = _rgb_of(a, names, is_float, "Lit sphere", path)
        h, w = rgb.shape[:2]
        m = min(h, w)
        rgb = rgb[(h - m) // 2:(h - m) // 2 + m, (w - m) // 2:(w - m) // 2 + m]
        rgb = resample(rgb, SPHERE_RES, SPHERE_RES)
        T = space_matrix(space)
        if T is not None:
            rgb = rgb @ T.T.astype(np.float32)
        return np.clip(rgb, -65504.0, 65504.0).astype(np.float16).astype(np.float32)
    return _cached_image(_sphere_cache, path, space, load)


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
    keys = [_file_key(source_path(default_src))]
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
        keys.append(_file_key(source_path(src)))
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


_canvas_cache = {}


def load_canvas(path, space=None):
    """A canvas image as linear RGB float32 (H, W, 3), rows bottom first, at most CANVAS_MAX on its long side."""
    def load():
        a, names, is_float = read_image(path, "Canvas image")
        rgb = _rgb_of(a, names, is_float, "Canvas image", path)
        h, w = rgb.shape[:2]
        if max(h, w) > CANVAS_MAX:
            f = CANVAS_MAX / max(h, w)
            rgb = resample(rgb, max(1, round(w * f)), max(1, round(h * f)))
        T = space_matrix(space)
        return (rgb @ T.T.astype(np.float32) if T is not None else rgb).astype(np.float32)
    return _cached_image(_canvas_cache, path, space, load)


def canvas_source(plain):
    """('IMAGE', array) or ('PAPER', None) -- a canvas image that cannot be read falls back to the paper --, and
    the warnings. The image is converted to plain["space"] (the working space when the settings were read)."""
    if plain.get("canvas_kind") == "IMAGE":
        try:
            return ("IMAGE", load_canvas(plain.get("canvas_path", ""), plain.get("space"))), []
        except FabricaError as e:
            return ("PAPER", None), [f"{e}; the canvas falls back to the procedural paper"]
    return ("PAPER", None), []


# ----------------------------------------------------------------------------------------------- settings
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
    key = _file_key(path)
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


def _default_index():
    names = bundled_names()
    return names.index(DEFAULT_MATCAP) if DEFAULT_MATCAP in names else 0


# ----------------------------------------------------------------------------------------------- images as dependencies
# The images the finish reads are Image datablocks (docs/farm.md): Blender then tracks them like any texture --
# File > External Data (pack, make paths relative, report missing files), relocating, linking, and Blender Asset
# Tracer (`bat pack`, Flamenco). The plain settings carry the file each one's pixels come from.
FILE_VERSION = 1        # stamped on every scene's settings at save; 0 (absent) = saved before the images were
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


def _legacy_path(path_attr, image_attr):
    """Update callback of a deprecated StringProperty path (files and scripts from before FILE_VERSION 1): the
    path becomes the Image datablock ``image_attr`` and the string is cleared."""
    def update(self, context):
        p = self.get(path_attr)
        if p:
            setattr(self, image_attr, image_for(p))
            self[path_attr] = ""
    return update


def _image_update(self, context):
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


def _source_of(matcap, image, what="Lit sphere"):
    if matcap == "FILE":
        return image_path(image, what)
    return MATCAP_PREFIX + matcap


if bpy is not None:
    class FinishSphere(bpy.types.PropertyGroup):
        """One structure's lit sphere (label id -> matcap or image file)."""
        label_id: IntProperty(name="Label", default=1, min=0, max=65535,
                              description="Label id of the structure (in every volume of the scene)")
        matcap: EnumProperty(name="Sphere", items=matcap_items, default=_default_index(),
                             description="The structure's lit sphere")
        image: PointerProperty(name="Image", type=bpy.types.Image, update=_image_update,
                               description="Lit-sphere image (when the sphere is 'Image')")
        path: StringProperty(name="Image Path", subtype="FILE_PATH", default="", update=_legacy_path("path", "image"),
                             description="Deprecated (older files and scripts): a path set here becomes the Image "
                                         "datablock 'image'")

    class Settings(bpy.types.PropertyGroup):
        enabled: BoolProperty(name="Illustrative Finish", default=False,
                              description="Contours and lit-sphere shading (thesis 7.2.4, eq. 7.1); a canvas on "
                                          "request")
        contours: BoolProperty(name="Contours", default=True,
                               description="Sobel contours on the CIELab L of the picture (luminance only)")
        contour_threshold: FloatProperty(name="Threshold", default=10.0, min=0.0, max=100.0,
                                         description="Luminance difference (CIELab L, 0..100) across the Sobel "
                                                     "kernel where a contour starts; full strength at twice it")
        contour_width: FloatProperty(name="Width", default=2.0, min=0.5, max=16.0, subtype="PIXEL",
                                     description="Line width in pixels (the Sobel taps sit width/2 from the pixel)")
        contour_strength: FloatProperty(name="Strength", default=1.0, min=0.0, max=1.0, subtype="FACTOR",
                                        description="How much of the contour colour a full edge gets")
        contour_color: FloatVectorProperty(name="Colour", subtype="COLOR", size=3, min=0.0, max=1.0,
                                           default=(0.02, 0.015, 0.01), description="Contour colour")
        depth_contours: BoolProperty(name="Depth Contours", default=False,
                                     description="Also draw contours at depth discontinuities (beyond the thesis)")
        depth_threshold: FloatProperty(name="Depth Threshold", default=0.1, min=0.0, max=10.0,
                                       description="Relative depth jump (difference of ln depth) of a contour")
        lit_spheres: BoolProperty(name="Lit Spheres", default=True,
                                  description="Shade each structure with its lit sphere (eq. 7.1)")
        sphere_weight: FloatProperty(name="Phong Weight", default=0.5, min=0.0, max=1.0, subtype="FACTOR",
                                     description="w of C = w Phong + (1 - w) LS(normal) (thesis: 0.5)")
        default_matcap: EnumProperty(name="Default Sphere", items=matcap_items, default=_default_index(),
                                     description="Sphere of every structure without its own")
        default_image: PointerProperty(name="Image", type=bpy.types.Image, update=_image_update,
                                       description="Default lit-sphere image (when the default sphere is 'Image')")
        default_path: StringProperty(name="Image Path", subtype="FILE_PATH", default="",
                                     update=_legacy_path("default_path", "default_image"),
                                     description="Deprecated: a path set here becomes the Image 'default_image'")
        spheres: CollectionProperty(type=FinishSphere, description="Lit spheres per structure (label id)")
        spheres_index: IntProperty(default=0)
        canvas: BoolProperty(name="Canvas", default=False,
                             description="Paper or an image under the picture, instead of the world colour (beyond "
                                         "the thesis: off until asked for)")
        canvas_kind: EnumProperty(name="Canvas", default="PAPER", items=[
            ("PAPER", "Paper", "Procedural paper (seeded, the same at every resolution, no seams)"),
            ("IMAGE", "Image", "An image file, scaled to cover the frame")])
        canvas_image: PointerProperty(name="Image", type=bpy.types.Image, update=_image_update,
                                      description="Canvas image (when the canvas is 'Image')")
        canvas_path: StringProperty(name="Image Path", subtype="FILE_PATH", default="",
                                    update=_legacy_path("canvas_path", "canvas_image"),
                                    description="Deprecated: a path set here becomes the Image 'canvas_image'")
        paper_color: FloatVectorProperty(name="Paper", subtype="COLOR", size=3, min=0.0, max=1.0,
                                         default=(0.90, 0.86, 0.76), description="Paper colour")
        paper_seed: IntProperty(name="Seed", default=0, min=0, max=1 << 24, description="Paper pattern")
        paper_scale: FloatProperty(name="Grain", default=1.0, min=0.1, max=10.0,
                                   description="Grain frequency (1 = the default sheet; 2 = twice as fine)")
        paper_strength: FloatProperty(name="Texture", default=0.2, min=0.0, max=1.0, subtype="FACTOR",
                                      description="Relative brightness variation of the paper")
        canvas_opacity: FloatProperty(name="Canvas Opacity", default=1.0, min=0.0, max=1.0, subtype="FACTOR",
                                      description="How much of the background the canvas covers")
        version: IntProperty(default=0, options={"HIDDEN"},
                             description="FILE_VERSION of the file these settings were saved in (0: older)")

        @classmethod
        def register(cls):
            for name, fn in _HANDLERS:
                lst = getattr(bpy.app.handlers, name)
                if fn not in lst:
                    lst.append(fn)

        @classmethod
        def unregister(cls):
            for name, fn in _HANDLERS:
                lst = getattr(bpy.app.handlers, name)
                if fn in lst:
                    lst.remove(fn)

    class FABRICA_UL_finish_spheres(bpy.types.UIList):
        def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
            row = layout.row(align=True)
            row.prop(item, "label_id", text="", emboss=False)
            row.label(text=structure_name(context, item.label_id))
            row.label(text=item.matcap if item.matcap != "FILE" else (item.image.name if item.image else "(no image)"),
                      icon_value=_preview_of(item.matcap, item.image))

    class _SpheresOperator:
        """An edit of the scene's per-structure sphere list: ``edit(context, st, used)`` with st the finish settings
        and used the label ids that have a row (before the edit)."""
        bl_options = {"REGISTER", "UNDO"}

        def execute(self, context):
            st = context.scene.fabrica.finish
            self.edit(context, st, {s.label_id for s in st.spheres})
            return {"FINISHED"}

    class FABRICA_OT_finish_sphere_add(_SpheresOperator, bpy.types.Operator):
        bl_idname = "fabrica.finish_sphere_add"
        bl_label = "Add Lit Sphere"
        bl_description = "Give a structure (label id) its own lit sphere"
        label_id: IntProperty(name="Structure", default=0, min=0, max=65535, options={"SKIP_SAVE"},
                              description="The structure (0: the next id without a sphere)")

        def edit(self, context, st, used):
            if self.label_id in used:  # that structure has one: select it
                st.spheres_index = next(n for n, s in enumerate(st.spheres) if s.label_id == self.label_id)
                return
            it = st.spheres.add()
            it.label_id = self.label_id or next(i for i in range(1, 65536) if i not in used)
            st.spheres_index = len(st.spheres) - 1

    class FABRICA_OT_finish_sphere_remove(_SpheresOperator, bpy.types.Operator):
        bl_idname = "fabrica.finish_sphere_remove"
        bl_label = "Remove Lit Sphere"
        bl_description = "The structure goes back to the default sphere"

        def edit(self, context, st, used):
            if 0 <= st.spheres_index < len(st.spheres):
                st.spheres.remove(st.spheres_index)
                st.spheres_index = max(0, st.spheres_index - 1)

    class FABRICA_OT_finish_spheres_from_labels(_SpheresOperator, bpy.types.Operator):
        bl_idname = "fabrica.finish_spheres_from_labels"
        bl_label = "Spheres for the Structures"
        bl_description = "Add a lit-sphere row for every structure of the scene's volumes that has none"

        def edit(self, context, st, used):
            for lid, _name in scene_structures(context):
                if lid not in used:
                    st.spheres.add().label_id = lid
                    used.add(lid)

    CLASSES = (FinishSphere,)
    UI_CLASSES = (FABRICA_UL_finish_spheres, FABRICA_OT_finish_sphere_add, FABRICA_OT_finish_sphere_remove,
                  FABRICA_OT_finish_spheres_from_labels)


def scene_structures(context):
    """[(label id, name)] of the structures in the scene's Fabrica volumes (label lists), sorted by id."""
    out = {}
    for obj in context.scene.objects:
        fs = getattr(getattr(obj, "data", None), "fabrica", None) if obj.type == "VOLUME" else None
        for lab in (fs.labels if fs is not None else ()):
            out.setdefault(int(lab.label_id), lab.name)
    return sorted(out.items())


def structure_name(context, label_id):
    return dict(scene_structures(context)).get(int(label_id), "")


def enabled(settings) -> bool:
    return bool(settings.enabled) and bool(settings.contours or settings.lit_spheres or settings.canvas)


def plain(settings) -> dict:
    from ... import colour
    warnings = []

    def source(matcap, image, what):
        try:
            return _source_of(matcap, image, what)
        except FabricaError as e:
            warnings.append(f"{e}; {'the canvas falls back to the procedural paper' if what == 'Canvas image' else 'it uses the default sphere'}")
            return ""
    p = {"contours": bool(settings.contours), "threshold": float(settings.contour_threshold),
         "width": float(settings.contour_width), "strength": float(settings.contour_strength),
         "contour_color": tuple(map(float, settings.contour_color)),
         "depth_contours": bool(settings.depth_contours), "depth_threshold": float(settings.depth_threshold),
         "lit_spheres": bool(settings.lit_spheres), "weight": float(settings.sphere_weight),
         "default_sphere": source(settings.default_matcap, settings.default_image, "Lit sphere"),
         "label_spheres": {int(s.label_id): source(s.matcap, s.image, "Lit sphere") for s in settings.spheres},
         "canvas": bool(settings.canvas), "canvas_kind": str(settings.canvas_kind),
         "canvas_path": (source("FILE", settings.canvas_image, "Canvas image")
                         if settings.canvas_kind == "IMAGE" else ""),
         "paper_color": tuple(map(float, settings.paper_color)), "paper_seed": int(settings.paper_seed),
         "paper_scale": float(settings.paper_scale), "paper_strength": float(settings.paper_strength),
         "canvas_opacity": float(settings.canvas_opacity)}
    space = p["space"] = colour.current_space()
    if not p["lit_spheres"]:
        warnings = [w for w in warnings if not w.startswith("Lit sphere")]
    if not p["canvas"]:
        warnings = [w for w in warnings if not w.startswith("Canvas")]
    if p["lit_spheres"]:
        warnings += sphere_set(p, space).warnings
    if p["canvas"]:
        warnings += canvas_source(p)[1]
    p["warnings"] = warnings
    return p


@section
def draw(box, settings):
    sub = toggled(box, settings, "contours", "contour_threshold", "contour_width", "contour_strength",
                  "contour_color", "depth_contours")
    row = sub.row()
    row.active = settings.depth_contours
    row.prop(settings, "depth_threshold")
    sub = toggled(box, settings, "lit_spheres", "sphere_weight")
    sub.label(text="Default Sphere")
    sub.template_icon_view(settings, "default_matcap", show_labels=True, scale=4.0, scale_popup=4.0)
    if settings.default_matcap == "FILE":
        sub.template_ID(settings, "default_image", open="image.open")
        sub.template_icon(icon_value=_preview_of("FILE", settings.default_image), scale=4.0)
    sub.label(text="Spheres per Structure")
    row = sub.row()
    row.template_list("FABRICA_UL_finish_spheres", "", settings, "spheres", settings, "spheres_index", rows=3)
    ops = row.column(align=True)
    ops.operator("fabrica.finish_sphere_add", text="", icon="ADD")
    ops.operator("fabrica.finish_sphere_remove", text="", icon="REMOVE")
    ops.operator("fabrica.finish_spheres_from_labels", text="", icon="OUTLINER_DATA_VOLUME")
    if 0 <= settings.spheres_index < len(settings.spheres):
        draw_sphere_item(sub, settings.spheres[settings.spheres_index])
    draw_passes(sub)
    sub = toggled(box, settings, "canvas")
    sub.prop(settings, "canvas_kind", expand=True)
    if settings.canvas_kind == "IMAGE":
        sub.template_ID(settings, "canvas_image", open="image.open")
    else:
        sub.prop(settings, "paper_color")
        sub.prop(settings, "paper_seed")
        sub.prop(settings, "paper_scale")
        sub.prop(settings, "paper_strength")
    sub.prop(settings, "canvas_opacity")
    for msg in plain(settings)["warnings"]:
        box.label(text=msg, icon="ERROR")


def draw_passes(layout):
    """The view layer's Normal pass toggle: F12 then writes the Normal and Structure passes (render/maps.py)."""
    vl = getattr(bpy.context, "view_layer", None)
    if vl is not None:
        layout.prop(vl, "use_pass_normal", text="Normal + Structure Passes")


def draw_sphere_item(layout, item):
    """The selected structure's sphere chooser (FinishSphere) with its preview."""
    layout.template_icon_view(item, "matcap", show_labels=True, scale=4.0, scale_popup=4.0)
    if item.matcap == "FILE":
        layout.template_ID(item, "image", open="image.open")
        layout.template_icon(icon_value=_preview_of("FILE", item.image), scale=4.0)


def _preview_of(matcap, image):
    try:
        return sphere_preview(_source_of(matcap, image))
    except FabricaError:
        return 0


# ----------------------------------------------------------------------------------------------- core hooks
def spheres_on(plain):
    return bool(plain.get("lit_spheres"))


def defines(plain) -> dict:
    return {}  # nothing of its own in the ray march


def needs(plain):
    """The lit spheres need the normal map and the structure ids (render/maps.py); contours and the canvas
    need nothing from the ray march."""
    return {"normals"} if spheres_on(plain) else set()


def bind(shader, item, plain, view):
    pass


def uses_background(plain) -> bool:
    return bool(plain.get("canvas"))


def wants_front(plain) -> bool:
    return spheres_on(plain)


def background_defines(plain) -> dict:
    (kind, _img), _w = canvas_source(plain)
    return {"FIN_CANVAS_IMAGE" if kind == "IMAGE" else "FIN_CANVAS_PAPER": "1"}


def _canvas_texture(img, plain):
    key = ("finish_canvas", _file_key(plain.get("canvas_path", "")), plain.get("space"), img.shape)

    def make():
        rgba = np.concatenate([img, np.ones(img.shape[:2] + (1,), np.float32)], axis=-1)
        return gpu_util.texture_2d(rgba, "RGBA32F")
    return gpu_util.texture(key, make, replaces=lambda k: k[0] == "finish_canvas" and k != key)


_PAPER_PUSH = [("VEC4", "u_fin_paper"), ("INT", "u_fin_seed")]


def paper_texture(plain, width, height):
    """The paper pattern n (R32F, width x height) baked on the GPU by finish_canvas.glsl's FIN_PAPER_BAKE pass,
    cached per (size, seed, scale): every later frame of that size reads one texel per pixel."""
    from ...render import shaders
    key = ("finish_paper", int(width), int(height), int(plain["paper_seed"]), float(plain["paper_scale"]))

    def make():
        sh = gpu_util.pass_shader("finish_paper", shaders.resolve_includes(BACKGROUND_GLSL), [],
                                  [("FLOAT", "out_n")], push=_PAPER_PUSH, defines={"FIN_PAPER_BAKE": "1"})
        tex = gpu_util.new_target(width, height, "R32F")
        gpu_util.draw_pass(sh, (tex,), bind=lambda s: (
            gpu_util.set_uniform(s, "u_fin_paper", (float(width), float(height), float(plain["paper_scale"]), 0.0)),
            gpu_util.set_uniform(s, "u_fin_seed", int(plain["paper_seed"]), kind="int")))
        return tex
    return gpu_util.texture(key, make, replaces=lambda k: k[0] == "finish_paper" and k[1:3] == key[1:3]
                            and k != key)


def prepare_background(plain, view):
    (kind, _img), _w = canvas_source(plain)
    if kind == "PAPER":
        paper_texture(plain, view.width, view.height)


def bind_background(shader, plain, view):
    (kind, img), _w = canvas_source(plain)
    W, H = view.width, view.height
    gpu_util.set_uniform(shader, "u_fin_paper", (float(W), float(H), float(plain["paper_scale"]),
                                                 float(plain["paper_strength"])))
    col = plain["paper_color"] if kind == "PAPER" else (0.0, 0.0, 0.0)
    gpu_util.set_uniform(shader, "u_fin_paper_col", (*map(float, col), float(plain["canvas_opacity"])))
    gpu_util.set_uniform(shader, "u_fin_seed", int(plain["paper_seed"]), kind="int")
    if kind == "IMAGE":
        gpu_util.set_uniform(shader, "u_fin_canvas_fit", (float(img.shape[1]), float(img.shape[0]), 0.0, 0.0))
        shader.uniform_sampler("u_fin_canvas", _canvas_texture(img, plain))
    else:
        shader.uniform_sampler("u_fin_canvas", paper_texture(plain, W, H))


# ----------------------------------------------------------------------------------------------- canvas (numpy)
_M32 = np.uint64(0xFFFFFFFF)


def _pcg(v):
    v = (v * np.uint64(747796405) + np.uint64(2891336453)) & _M32
    w = (((v >> ((v >> np.uint64(28)) + np.uint64(4))) ^ v) * np.uint64(277803737)) & _M32
    return (w >> np.uint64(22)) ^ w


def _lattice(ix, iy, s):
    """Hash of integer lattice points (int64 arrays) and a seed -> [0, 1): one PCG step of the 32-bit mix
    x * 1664525 + y * 2246822519 + s * 3266489917, the same integers as the GLSL's uint arithmetic (32-bit
    wrap-around, done here in uint64 and masked)."""
    u32 = lambda a: (np.asarray(a, np.int64) & 0xFFFFFFFF).astype(np.uint64)  # noqa: E731 (two's complement)
    v = (u32(ix) * np.uint64(1664525) + u32(iy) * np.uint64(2246822519)
         + np.uint64((int(s) * 3266489917) & 0xFFFFFFFF)) & _M32
    return (_pcg(v) >> np.uint64(8)).astype(np.float64) / 16777216.0


def _vnoise(x, y, s):
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    qx = fx ** 3 * (fx * (fx * 6 - 15) + 10)
    qy = fy ** 3 * (fy * (fy * 6 - 15) + 10)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    a, b = _lattice(ix, iy, s), _lattice(ix + 1, iy, s)
    c, d = _lattice(ix, iy + 1, s), _lattice(ix + 1, iy + 1, s)
    lo = a * (1 - qx) + b * qx
    hi = c * (1 - qx) + d * qx
    return lo * (1 - qy) + hi * qy


def paper_value(px, py, width, height, plain):
    """The paper's relative brightness n (|n| <= 1) at pixel coordinates (px, py) (pixel centres are +0.5) of a
    width x height frame: the model of finish_canvas.glsl in float64."""
    u = (np.asarray(px, np.float64) - 0.5 * width) / height
    v = (np.asarray(py, np.float64) - 0.5 * height) / height
    wsum = float(sum(PAPER_W))
    n = np.zeros(np.broadcast(u, v).shape)
    for k, (f, w) in enumerate(zip(PAPER_F, PAPER_W)):
        F = f * float(plain["paper_scale"])
        band = min(max(2.0 - 4.0 * F / height, 0.0), 1.0)
        if band <= 0.0:
            continue
        ang = 2.4 * k
        ru = (np.cos(ang) * u - np.sin(ang) * v) * F
        rv = (np.sin(ang) * u + np.cos(ang) * v) * F
        s = (int(plain["paper_seed"]) * 16 + k) & 0xFFFFFFFF
        if k >= PAPER_FIBRES_FROM:
            val = 1.0 - 2.0 * np.abs(_vnoise(ru, 0.3 * rv, s) - 0.5)
        else:
            val = _vnoise(ru, rv, s)
        n += w / wsum * band * (2.0 * val - 1.0)
    return n


def canvas_paper(width, height, plain, px=None, py=None):
    """Paper RGB (H, W, 3) (or at given pixel coordinates)."""
    if px is None:
        px, py = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    n = paper_value(px, py, width, height, plain)
    return np.asarray(plain["paper_color"], np.float64) * (1.0 + float(plain["paper_strength"]) * n)[..., None]


def bilinear(img, x, y):
    """Bilinear read with clamp-to-edge of img (H, W, C) at texel coordinates (x, y) (texel centres at
    integers), the way a GPU's LINEAR filter reads it."""
    H, W = img.shape[:2]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xa, xb = np.clip(x0, 0, W - 1), np.clip(x0 + 1, 0, W - 1)
    ya, yb = np.clip(y0, 0, H - 1), np.clip(y0 + 1, 0, H - 1)
    img = np.asarray(img, np.float64)
    top = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
    bot = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
    return bot * (1 - fy) + top * fy


def canvas_image_numpy(img, width, height):
    """An image canvas (cover fit, centred, bilinear) for a width x height frame: (H, W, 3)."""
    ih, iw = img.shape[:2]
    k = max(width / iw, height / ih)
    X, Y = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    tx = (X - 0.5 * width) / k + 0.5 * iw
    ty = (Y - 0.5 * height) / k + 0.5 * ih
    return bilinear(img, tx - 0.5, ty - 0.5)


def reference_background(plain, bg, view):
    H, W = bg.shape[:2]
    (kind, img), _w = canvas_source(plain)
    c = canvas_image_numpy(img, W, H) if kind == "IMAGE" else canvas_paper(W, H, plain)
    o = float(plain["canvas_opacity"])
    return o * np.concatenate([c, np.ones((H, W, 1))], axis=-1) + (1.0 - o) * np.asarray(bg, np.float64)


# ----------------------------------------------------------------------------------------------- post (numpy)
def matcap_uv(I, N):
    """Blender's matcap_uv_compute (workbench) for unit view vectors I (towards the eye) and unit view-space
    normals N, arrays (..., 3) -> uv (..., 2)."""
    a = 1.0 / (1.0 + I[..., 2])
    b = -I[..., 0] * I[..., 1] * a
    b1 = np.stack([1.0 - I[..., 0] ** 2 * a, b, -I[..., 0]], axis=-1)
    b2 = np.stack([b, 1.0 - I[..., 1] ** 2 * a, -I[..., 1]], axis=-1)
    return np.stack([np.sum(b1 * N, -1), np.sum(b2 * N, -1)], axis=-1) * 0.496 + 0.5


def view_vectors(view, pixels=None):
    """Unit vectors (H, W, 3) from each pixel's point towards the eye, in camera space: the camera ray through the
    pixel centre, from unprojecting its near and far points with the inverse projection. ``pixels`` = (rows,
    cols): only those pixels, (N, 3)."""
    W, H = view.width, view.height
    if pixels is None:
        X, Y = np.meshgrid((np.arange(W) + 0.5) / W * 2 - 1, (np.arange(H) + 0.5) / H * 2 - 1)
    else:
        Y, X = ((np.asarray(pixels[0], np.float64) + 0.5) / H * 2 - 1, (np.asarray(pixels[1], np.float64) + 0.5) / W * 2 - 1)
    Pi = np.linalg.inv(np.asarray(view.proj_matrix, np.float64))

    def unproject(z):
        q = np.stack([X, Y, np.full_like(X, z), np.ones_like(X)], axis=-1) @ Pi.T
        return q[..., :3] / q[..., 3:4]
    d = unproject(1.0) - unproject(-1.0)
    return -d / np.linalg.norm(d, axis=-1, keepdims=True)


def lit_spheres_numpy(front, normal, view, plain, spheres, pixels=None):
    """S (H, W, 3): eq. 7.1's blend of the front colour with the structures' spheres (premultiplied); ``normal``
    is the merged map (H, W, 2) = (structure id, packed normal). With ``pixels`` = (rows, cols) the maps are
    (N, ...) arrays of those pixels of the view."""
    from ...render import normals
    F = np.asarray(front, np.float64)
    S = F[..., :3].copy()
    m = np.asarray(normal, np.float64)
    has = normals.has_normal(m)
    if not has.any():
        return S
    V3 = np.asarray(view.view_matrix, np.float64)[:3, :3]
    N = normals.unpack_normals(m[has][:, 1]) @ np.linalg.inv(V3)  # (inverse transpose) applied to row vectors
    N /= np.linalg.norm(N, axis=-1, keepdims=True)
    I = view_vectors(view)[has] if pixels is None else view_vectors(view, pixels)[has]
    uv = matcap_uv(I, N)
    ids = np.rint(m[has][:, 0]).astype(np.int64)
    layer = np.array([spheres.layer_of.get(int(i), 0) for i in ids], np.int64)
    R = spheres.stack.shape[1]
    ls = np.zeros((len(ids), 3))
    for li in np.unique(layer):
        sel = layer == li
        ls[sel] = bilinear(spheres.stack[li], uv[sel, 0] * R - 0.5, uv[sel, 1] * R - 0.5)
    w = float(plain["weight"])
    S[has] = w * F[has, :3] + (1.0 - w) * F[has, 3:4] * ls
    return S


def contour_edges(color, depth, plain, space):
    """The contour strength (H, W) in float64: Sobel on the CIELab L of ``color`` (and ln depth with depth
    contours), taps at +-width/2 pixels reading the L (ln depth) image bilinearly with clamp to edge."""
    from ... import colour
    color = np.asarray(color, np.float64)
    H, W = color.shape[:2]
    s = 0.5 * float(plain["width"])
    X, Y = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    use_d = bool(plain.get("depth_contours"))
    Lz = colour.rgb_to_lab(color[..., :3], space)[..., :1] / 100.0  # L once per pixel, then read bilinearly
    if use_d:
        Lz = np.concatenate([Lz, np.log(np.maximum(np.asarray(depth, np.float64), 1e-30))[..., None]], axis=-1)

    def tap(dx, dy):
        t = bilinear(Lz, X + dx * s, Y + dy * s)
        return (t[..., 0], t[..., 1] if use_d else None)
    k = {(dx, dy): tap(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if (dx, dy) != (0, 0)}

    def sobel(i):
        gx = (k[1, -1][i] + 2 * k[1, 0][i] + k[1, 1][i]) - (k[-1, -1][i] + 2 * k[-1, 0][i] + k[-1, 1][i])
        gy = (k[-1, 1][i] + 2 * k[0, 1][i] + k[1, 1][i]) - (k[-1, -1][i] + 2 * k[0, -1][i] + k[1, -1][i])
        return 0.25 * np.hypot(gx, gy)

    def ramp(x, t):
        return np.clip((x - t) / max(t, 1e-3), 0.0, 1.0)
    edge = ramp(sobel(0), float(plain["threshold"]) / 100.0)
    if use_d:
        edge = np.maximum(edge, ramp(sobel(1), float(plain["depth_threshold"])))
    return edge


def post_reference(frame, plain):
    space = frame.desc.settings.working_space
    spheres = sphere_set(plain, space) if spheres_on(plain) else None
    use_s = spheres is not None and spheres.ok and "normal" in frame.extra
    if not (use_s or plain.get("contours")):
        return
    C = np.asarray(frame.color, np.float64)
    pre = np.array(C, copy=True)
    if use_s:
        F = np.asarray(frame.extra["front"], np.float64)
        S = lit_spheres_numpy(F, frame.extra["normal"], frame.view, plain, spheres)
        pre[..., :3] += S - F[..., :3]
    if plain.get("contours"):
        edge = contour_edges(C, frame.depth, plain, space)
        wgt = (1.0 - float(plain["strength"]) * edge)[..., None]
        pre = wgt * pre + (1.0 - wgt) * np.array([*map(float, plain["contour_color"]), 1.0])
        frame.extra["contour_edge"] = edge
    frame.color = pre


# ----------------------------------------------------------------------------------------------- post (GPU)
def _sphere_textures(spheres):
    """(texture array RGBA16F (S, S, N layers), label table R32F) of a SphereSet, cached by its sources."""
    import gpu
    N, R = spheres.stack.shape[:2]
    key = ("finish_spheres",) + spheres.key

    def make():
        rgba = np.concatenate([spheres.stack, np.ones(spheres.stack.shape[:3] + (1,), np.float32)], axis=-1)
        return gpu.types.GPUTexture((R, R), layers=N, format="RGBA16F", data=gpu_util.buf(rgba))
    arr = gpu_util.texture(key, make, depth=N, replaces=lambda k: k[0] == "finish_spheres" and k != key)
    T, mx = label_layer_table(spheres.layer_of)
    tkey = ("finish_sphere_table", tuple(sorted(spheres.layer_of.items())))
    tab = gpu_util.texture(tkey, lambda: gpu_util.texture_2d(T, "R32F"))
    return arr, tab, mx


_SPHERE_SAMPLERS = [("FLOAT_2D", "u_front"), ("FLOAT_2D", "u_normal"), ("FLOAT_2D_ARRAY", "u_spheres"),
                    ("FLOAT_2D", "u_sphere_of")]
_PUSH = [("VEC4", "u_fin_vn0"), ("VEC4", "u_fin_vn1"), ("VEC4", "u_fin_vn2"), ("VEC4", "u_fin_d0"),
         ("VEC4", "u_fin_dx"), ("VEC4", "u_fin_dy"), ("VEC4", "u_fin_contour"), ("VEC4", "u_fin_contour_col")]
# 128 bytes: the push-constant limit of some backends


def _view_uniforms(frame, weight, max_id):
    """The world -> view normal matrix (rows) and the camera-space ray direction as a linear function of NDC
    (d0 + x dx + y dy; render/desc.rays_for in camera space); w and the sphere table's largest id ride in the w
    components."""
    from ...render.desc import rays_for
    V = np.asarray(frame.view.view_matrix, np.float64)
    Nm = np.linalg.inv(V[:3, :3]).T
    r = rays_for(frame.view, np.linalg.inv(V))  # index space = camera space
    u = {f"u_fin_vn{i}": (*map(float, Nm[i]), 0.0) for i in range(3)}
    u.update({"u_fin_d0": (*map(float, r.D0), float(weight)), "u_fin_dx": (*map(float, r.Dx), float(max_id)),
              "u_fin_dy": (*map(float, r.Dy), 0.0)})
    return u


def post_gpu(frame, plain):
    from ... import colour
    from ...render import shaders
    space = frame.desc.settings.working_space
    spheres = sphere_set(plain, space) if spheres_on(plain) else None
    use_s = spheres is not None and spheres.ok and "normal" in frame.extra and "front" in frame.extra
    use_c = bool(plain.get("contours"))
    if not (use_s or use_c):
        return
    W, H = frame.size
    src = shaders.load_source("effects/finish/finish.frag.glsl")
    defs = dict(colour.glsl_defines(space))
    samplers = [("FLOAT_2D", "u_color")]
    bound = {"u_color": frame.color}
    mx = 0
    uniforms = {}
    if use_s:  # the sphere textures first: creating the array texture right after a draw crashed llvmpipe
        arr, tab, mx = _sphere_textures(spheres)
    if use_c:  # pass 1: L / 100 (and ln depth) of the frame, once per pixel
        depth = bool(plain.get("depth_contours"))
        ldefs = dict(defs, FIN_PASS_L="1", **({"FIN_DEPTH": "1"} if depth else {}))
        lsh = gpu_util.pass_shader("finish_l", src, [("FLOAT_2D", "u_color")] + (
            [("FLOAT_2D", "u_depth")] if depth else []), [("VEC2" if depth else "FLOAT", "out_lz")], defines=ldefs)
        lz = gpu_util.new_target(W, H, "RG32F" if depth else "R32F")
        # bind only declared samplers: binding a name the shader lacks corrupted Blender's memory (a crash later)
        gpu_util.draw_pass(lsh, (lz,), samplers=dict(u_color=frame.color, **({"u_depth": frame.depth} if depth else {})))
        defs["FIN_CONTOURS"] = "1"
        if depth:
            defs["FIN_DEPTH"] = "1"
        s_px = 0.5 * float(plain["width"])
        if s_px == 1.0:  # the default width 2: four gathers instead of eight fetches
            defs["FIN_TAPS_GATHER"] = "1"
        elif s_px == int(s_px):
            defs["FIN_TAPS_INTEGER"] = "1"
        samplers.append(("FLOAT_2D", "u_lz"))
        bound["u_lz"] = frame.extra["finish_lz"] = lz  # alive until the frame ends (the draw may run later)
        uniforms.update({"u_fin_contour": (float(plain["threshold"]) / 100.0, s_px, float(plain["strength"]),
                                           float(plain["depth_threshold"])),
                         "u_fin_contour_col": (*map(float, plain["contour_color"]), 0.0)})
    if use_s:
        defs["FIN_SPHERES"] = "1"
        samplers += _SPHERE_SAMPLERS
        bound.update({"u_front": frame.extra["front"], "u_normal": frame.extra["normal"], "u_spheres": arr,
                      "u_sphere_of": tab})
        uniforms.update(_view_uniforms(frame, plain["weight"], mx))
    sh = gpu_util.pass_shader("finish", src, samplers, [("VEC4", "out_color")], push=_PUSH, defines=defs)
    out = gpu_util.new_target(W, H, "RGBA32F")
    gpu_util.draw_pass(sh, (out,), samplers=bound, uniforms=uniforms)
    frame.color = out


def draw_label(layout, context, lab):
    """The Structures panel's row for the selected structure: add (or select) its lit sphere."""
    fin = context.scene.fabrica.finish
    has = any(s.label_id == lab.label_id for s in fin.spheres)
    op = layout.operator("fabrica.finish_sphere_add", icon="SHADING_RENDERED",
                         text=f"{'Select' if has else 'Add'} Lit Sphere for {lab.name or lab.label_id}")
    op.label_id = lab.label_id


# ----------------------------------------------------------------------------------------- the effect
class _Finish(Effect):
    """Lit spheres, contours and the canvas (thesis ch. 7.1; docs/finish.md)."""
    NAME = NAME
    SCOPE = SCOPE
    MODES = MODES
    HOOKS = HOOKS
    BACKGROUND_GLSL = BACKGROUND_GLSL
    BACKGROUND_SAMPLERS = BACKGROUND_SAMPLERS
    BACKGROUND_PUSH = BACKGROUND_PUSH
    DEFAULTS = DEFAULTS
    Settings = globals().get("Settings")  # None outside Blender
    CLASSES = tuple(globals().get("CLASSES", ()))
    UI_CLASSES = tuple(globals().get("UI_CLASSES", ()))
    POST = True
    enabled = staticmethod(enabled)
    plain = staticmethod(plain)
    draw = staticmethod(draw)
    needs = staticmethod(needs)
    bind = staticmethod(bind)
    uses_background = staticmethod(uses_background)
    wants_front = staticmethod(wants_front)
    background_defines = staticmethod(background_defines)
    prepare_background = staticmethod(prepare_background)
    bind_background = staticmethod(bind_background)
    reference_background = staticmethod(reference_background)
    post_reference = staticmethod(post_reference)
    post_gpu = staticmethod(post_gpu)
    draw_label = staticmethod(draw_label)

    def defines(self, plain, settings=None):
        return defines(plain)


EFFECT = _Finish()
