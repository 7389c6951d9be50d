"""Illustrative finish (thesis 7.2.4, eq. 7.1): contours on CIELab L, lit spheres per structure, a canvas.

Three finishes, each compiled and run only when it is on (docs/finish.md has the whole model and the numbers).
The post pass (``gpu_shaders/effects/finish/finish.frag.glsl``: with contours a pass for L, then one full-screen pass
for spheres and contours) computes eq. 7.1, ``Color = (w Phong + (1 - w) LS(Normal)) * int_contour``, on the frame
the earlier passes left:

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

The room (each file's docstring says more):
    __init__.py   the effect: PARAMS (render/params.py) -> Settings (+ the FinishSphere rows), plain, DEFAULTS; the
                  panel section (``Finish.draw``) and the Structures panel's row (``draw_label``); EFFECT
    images.py     image files (OpenImageIO read, sRGB decode, resample, Rec.709 -> working space, per-file cache),
                  the canvas image and its fall-back, the Image datablocks (image_path / image_for) and ``upgrade``
                  of files saved before them (load / save handlers)
    spheres.py    sphere sources (bundled matcaps or files), load_sphere, the SphereSet of a frame, the label table
    previews.py   the panel's sphere previews (bpy.utils.previews) and the matcap enum items
    paper.py      the procedural paper in numpy (the model finish_canvas.glsl implements; the check of its bake)
    gpu.py        the post pass (post_gpu) and the canvas background (defines, the paper bake, bind)
    reference.py  the numpy reference: reference_background, post_reference (lit_spheres_numpy, contour_edges)
    ui.py         the sphere list (UIList) and its operators (UI_CLASSES), the sphere chooser, the passes toggle
    gpu_shaders/effects/finish/finish.frag.glsl, finish_canvas.glsl   the GLSL of the post pass and the canvas
    tests/test_finish.py, tests/test_farm_pack.py (its image datablocks in BAT packs), docs/finish.md
"""
from __future__ import annotations

from ...errors import FabricaError
from ...render.effect import Effect
from ...render.modes import ALL_MODES
from ...render.panel import toggled
from ...render.params import Bool, Collection, Color, Enum, Float, Int, Params, Pointer, Str
from . import gpu, images, previews, reference, spheres, ui
from .images import bpy, resample, srgb_to_linear  # noqa: F401 (re-exported: tools/gallery_finish.py, test_farm_pack)
from .spheres import DEFAULT_MATCAP, MATCAP_PREFIX, load_sphere  # noqa: F401 (re-exported: the same)


_IMAGE = bpy.types.Image if bpy is not None else None


SPHERE_PARAMS = Params(  # one structure's lit sphere (label id -> matcap or image file)
    label_id=Int("Label", 1, min=0, max=65535, description="Label id of the structure (in every volume of the scene)"),
    matcap=Enum("Sphere", previews.default_index(), items=previews.matcap_items,
                description="The structure's lit sphere"),
    image=Pointer(_IMAGE, label="Image", update=images.image_update,
                  description="Lit-sphere image (when the sphere is 'Image')"),
    path=Str("Image Path", "", subtype="FILE_PATH", update=images.legacy_path("path", "image"),
             description="Deprecated (older files and scripts): a path set here becomes the Image datablock 'image'"),
)
FinishSphere = SPHERE_PARAMS.property_group("FinishSphere", __name__)  # None outside Blender

PARAMS = Params(
    enabled=Bool("Illustrative Finish", False,
                 description="Contours and lit-sphere shading (thesis 7.2.4, eq. 7.1); a canvas on request"),
    contours=Bool("Contours", True, description="Sobel contours on the CIELab L of the picture (luminance only)"),
    contour_threshold=Float("Threshold", 10.0, plain=("threshold", float), min=0.0, max=100.0,
                            description="Luminance difference (CIELab L, 0..100) across the Sobel kernel where a "
                                        "contour starts; full strength at twice it"),
    contour_width=Float("Width", 2.0, plain=("width", float), min=0.5, max=16.0, subtype="PIXEL",
                        description="Line width in pixels (the Sobel taps sit width/2 from the pixel)"),
    contour_strength=Float("Strength", 1.0, plain=("strength", float), min=0.0, max=1.0, subtype="FACTOR",
                           description="How much of the contour colour a full edge gets"),
    contour_color=Color("Colour", (0.02, 0.015, 0.01), max=1.0, description="Contour colour"),
    depth_contours=Bool("Depth Contours", False,
                        description="Also draw contours at depth discontinuities (beyond the thesis)"),
    depth_threshold=Float("Depth Threshold", 0.1, min=0.0, max=10.0,
                          description="Relative depth jump (difference of ln depth) of a contour"),
    lit_spheres=Bool("Lit Spheres", True, description="Shade each structure with its lit sphere (eq. 7.1)"),
    sphere_weight=Float("Phong Weight", 0.5, plain=("weight", float), min=0.0, max=1.0, subtype="FACTOR",
                        description="w of C = w Phong + (1 - w) LS(normal) (thesis: 0.5)"),
    # the sphere and canvas sources are files read from these (plain: default_sphere, label_spheres, canvas_path)
    default_matcap=Enum("Default Sphere", previews.default_index(), plain=None, items=previews.matcap_items,
                        description="Sphere of every structure without its own"),
    default_image=Pointer(_IMAGE, label="Image", update=images.image_update,
                          description="Default lit-sphere image (when the default sphere is 'Image')"),
    default_path=Str("Image Path", "", plain=None, subtype="FILE_PATH",
                     update=images.legacy_path("default_path", "default_image"),
                     description="Deprecated: a path set here becomes the Image 'default_image'"),
    spheres=Collection(FinishSphere, description="Lit spheres per structure (label id)"),
    spheres_index=Int("spheres_index", 0, plain=None),  # (the name Blender gives a property without one)
    canvas=Bool("Canvas", False, description="Paper or an image under the picture, instead of the world colour "
                                             "(beyond the thesis: off until asked for)"),
    canvas_kind=Enum("Canvas", "PAPER", items=[
        ("PAPER", "Paper", "Procedural paper (seeded, the same at every resolution, no seams)"),
        ("IMAGE", "Image", "An image file, scaled to cover the frame")]),
    canvas_image=Pointer(_IMAGE, label="Image", update=images.image_update,
                         description="Canvas image (when the canvas is 'Image')"),
    canvas_path=Str("Image Path", "", plain=None, subtype="FILE_PATH",
                    update=images.legacy_path("canvas_path", "canvas_image"),
                    description="Deprecated: a path set here becomes the Image 'canvas_image'"),
    paper_color=Color("Paper", (0.90, 0.86, 0.76), max=1.0, description="Paper colour"),
    paper_seed=Int("Seed", 0, min=0, max=1 << 24, description="Paper pattern"),
    paper_scale=Float("Grain", 1.0, min=0.1, max=10.0,
                      description="Grain frequency (1 = the default sheet; 2 = twice as fine)"),
    paper_strength=Float("Texture", 0.2, min=0.0, max=1.0, subtype="FACTOR",
                         description="Relative brightness variation of the paper"),
    canvas_opacity=Float("Canvas Opacity", 1.0, min=0.0, max=1.0, subtype="FACTOR",
                         description="How much of the background the canvas covers"),
    version=Int("version", 0, plain=None, options={"HIDDEN"},
                description="FILE_VERSION of the file these settings were saved in (0: older)"),
)
Settings = PARAMS.property_group("Settings", __name__)  # None outside Blender
if Settings is not None:  # the load / save handlers live as long as the settings are registered
    Settings.register = classmethod(lambda cls: images.set_handlers(True))
    Settings.unregister = classmethod(lambda cls: images.set_handlers(False))
DEFAULTS = PARAMS.defaults(default_sphere=MATCAP_PREFIX + DEFAULT_MATCAP, label_spheres={}, canvas_path="")
_FALLBACK = {"Lit sphere": "it uses the default sphere",  # what a source that cannot be used falls back to
             "Canvas image": "the canvas falls back to the procedural paper"}


class Finish(Effect):
    """Lit spheres, contours and the canvas (thesis ch. 7.1; docs/finish.md)."""
    NAME = "finish"
    SCOPE = "scene"
    MODES = ALL_MODES
    # no ray-march code of its own (no DEFINE): the maps are core features (needs), the rest is frame-level
    HOOKS = {"background": "fin_canvas"}
    BACKGROUND_GLSL = gpu.CANVAS_GLSL
    BACKGROUND_SAMPLERS = [("FLOAT_2D", "u_fin_canvas")]
    BACKGROUND_PUSH = [("VEC4", "u_fin_paper"), ("VEC4", "u_fin_paper_col"), ("VEC4", "u_fin_canvas_fit"),
                       ("INT", "u_fin_seed")]
    POST = True
    DEFAULTS = DEFAULTS
    Settings = Settings
    CLASSES = (FinishSphere,) if FinishSphere is not None else ()
    UI_CLASSES = ui.UI_CLASSES

    # ---------------------------------------------------------------------------------------------- settings
    def enabled(self, settings) -> bool:
        return bool(settings.enabled) and bool(settings.contours or settings.lit_spheres or settings.canvas)

    def plain(self, settings) -> dict:
        """PARAMS' plain values, the files of the spheres and the canvas (messages for the ones that cannot be
        used), the working space and the warnings of the sources that cannot be read."""
        from ... import colour
        warnings = []

        def source(matcap, image, what):
            try:
                return spheres.source_of(matcap, image, what)
            except FabricaError as e:
                warnings.append(f"{e}; {_FALLBACK[what]}")
                return ""
        p = PARAMS.plain(
            settings,
            default_sphere=source(settings.default_matcap, settings.default_image, "Lit sphere"),
            label_spheres={int(s.label_id): source(s.matcap, s.image, "Lit sphere") for s in settings.spheres},
            canvas_path=(source("FILE", settings.canvas_image, "Canvas image")
                         if settings.canvas_kind == "IMAGE" else ""))
        space = p["space"] = colour.current_space()
        if not p["lit_spheres"]:
            warnings = [w for w in warnings if not w.startswith("Lit sphere")]
        if not p["canvas"]:
            warnings = [w for w in warnings if not w.startswith("Canvas")]
        if p["lit_spheres"]:
            warnings += spheres.sphere_set(p, space).warnings
        if p["canvas"]:
            warnings += images.canvas_source(p)[1]
        p["warnings"] = warnings
        return p

    def draw(self, layout, settings):
        """The panel section: a box headed by the on/off toggle (render/panel.section's layout, inline: a method)."""
        box = layout.box()
        box.prop(settings, "enabled")
        if not settings.enabled:
            return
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
            sub.template_icon(icon_value=previews.preview_of("FILE", settings.default_image), scale=4.0)
        sub.label(text="Spheres per Structure")
        row = sub.row()
        row.template_list("FABRICA_UL_finish_spheres", "", settings, "spheres", settings, "spheres_index", rows=3)
        ops = row.column(align=True)
        ops.operator("fabrica.finish_sphere_add", text="", icon="ADD")
        ops.operator("fabrica.finish_sphere_remove", text="", icon="REMOVE")
        ops.operator("fabrica.finish_spheres_from_labels", text="", icon="OUTLINER_DATA_VOLUME")
        if 0 <= settings.spheres_index < len(settings.spheres):
            ui.draw_sphere_item(sub, settings.spheres[settings.spheres_index])
        ui.draw_passes(sub)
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
        for msg in self.plain(settings)["warnings"]:
            box.label(text=msg, icon="ERROR")

    def draw_label(self, layout, context, label):
        """The Structures panel's row for the selected structure: add (or select) its lit sphere."""
        fin = context.scene.fabrica.finish
        has = any(s.label_id == label.label_id for s in fin.spheres)
        op = layout.operator("fabrica.finish_sphere_add", icon="SHADING_RENDERED",
                             text=f"{'Select' if has else 'Add'} Lit Sphere for {label.name or label.label_id}")
        op.label_id = label.label_id

    # ----------------------------------------------------------------------------------- what the core builds
    def needs(self, plain):
        """The lit spheres need the normal map and the structure ids (render/maps.py); contours and the canvas
        need nothing from the ray march."""
        return {"normals"} if spheres.spheres_on(plain) else set()

    def wants_front(self, plain) -> bool:
        return spheres.spheres_on(plain)

    # -------------------------------------------------------------------------- the canvas (background hook)
    def uses_background(self, plain) -> bool:
        return bool(plain.get("canvas"))

    def background_defines(self, plain) -> dict:
        return gpu.background_defines(plain)

    def prepare_background(self, plain, view):
        gpu.prepare_background(plain, view)

    def bind_background(self, shader, plain, view):
        gpu.bind_background(shader, plain, view)

    def reference_background(self, plain, bg, view):
        return reference.reference_background(plain, bg, view)

    # ----------------------------------------------------------------------------------- the post pass
    def post_gpu(self, frame, plain):
        gpu.post_gpu(frame, plain)

    def post_reference(self, frame, plain):
        reference.post_reference(frame, plain)


EFFECT = Finish()
plain = EFFECT.plain  # the settings' plain values (tests/test_farm_pack.py)
