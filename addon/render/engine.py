"""The FABRICA RenderEngine: F12, `blender -b` batch renders and the viewport's Rendered mode."""
from __future__ import annotations

import time
import traceback

import bpy
import numpy as np

from ..errors import FabricaError
from . import derived, frame, gpu_raycast, lifetime, maps, snapshot
from .desc import View

#: The last final render (api.last_render() hands out a copy): its passes as arrays, per view, and its time.
_last = {}


def update_summary(depsgraph):
    """The depsgraph's updates as plain tuples (id type, object type or '', transform, geometry, shading)."""
    out = []
    for u in depsgraph.updates:
        idb = u.id
        out.append((type(idb).__name__, getattr(idb, "type", "") if isinstance(idb, bpy.types.Object) else "",
                    bool(u.is_updated_transform), bool(u.is_updated_geometry), bool(u.is_updated_shading)))
    return out


def viewport_change_matters(updates) -> bool:
    """Whether depsgraph updates (update_summary tuples) change the viewport's picture:
    - the Scene with any flag: Fabrica's render settings (their update callbacks tag the scene); the Scene with no
      flag is a selection or active-object change: ignored;
    - Volume, Material, node trees, World: the scan, its TF, the background;
    - an object's transform/geometry/shading, except cameras and lights (the viewport's own view matrices decide
      what it sees; a camera view's change reaches view_draw through them) -- volumes, the colour sphere, planes,
      meshes."""
    for id_type, ob_type, tr, geo, sh in updates:
        if id_type == "Scene":
            if tr or geo or sh:
                return True
        elif id_type == "Object":
            if ob_type not in ("CAMERA", "LIGHT") and (tr or geo or sh):
                return True
        elif id_type in ("Volume", "Material", "World") or id_type.endswith("NodeTree"):
            return True
    return False


def last_render() -> dict:
    """The last F12 / batch render (docs/scripting.md, ``api.last_render``), a new dict: {} before the first."""
    out = dict(_last)
    if "views" in out:
        out["views"] = {k: dict(v) for k, v in out["views"].items()}
    return out


class FabricaRenderEngine(bpy.types.RenderEngine):
    bl_idname = "FABRICA"
    bl_label = "Fabrica"
    bl_use_gpu_context = True
    bl_use_preview = False
    bl_use_postprocess = True
    bl_use_eevee_viewport = False

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._view_key = self._drawn_key = self._drawn = None
        self._settled = False
        self._data_version = 0
        self._refine_cb = self._refine_later  # one bound method, so is_registered() recognises it

    # ------------------------------------------------------------------ final render
    def update_render_passes(self, scene=None, renderlayer=None):
        self.register_pass(scene, renderlayer, "Combined", 4, "RGBA", "COLOR")
        if renderlayer.use_pass_z:
            self.register_pass(scene, renderlayer, "Depth", 1, "Z", "VALUE")
        for name, channels, chan_id, kind in maps.render_passes(scene, renderlayer):  # Normal, Structure (issue 11)
            self.register_pass(scene, renderlayer, name, channels, chan_id, kind)

    def render(self, depsgraph):
        from . import progress
        try:
            with progress.reporting(self._status):
                self._render(depsgraph)
        except FabricaError as e:
            self.report({"ERROR"}, str(e))
        except Exception as e:  # never take Blender down; say what happened
            traceback.print_exc()
            self.report({"ERROR"}, f"Fabrica render failed: {e}")

    def _status(self, text):
        """A progress note on the render's status line; in the background (no status line), on the console."""
        self.update_stats("Fabrica", text)
        if bpy.app.background:
            print(f"Fabrica: {text}", flush=True)

    def _render(self, depsgraph):
        scene = depsgraph.scene
        W, H = snapshot.resolution(scene)
        t0 = time.perf_counter()
        multiview = scene.render.use_multiview
        builds_before = derived.stats_total()
        from . import gpu_util, shaders
        kinds_before, uploads_before, compiles_before = dict(derived.stats), gpu_util.tex_uploads, shaders.compile_count
        names = [v.name for v in scene.render.views if v.use] if multiview else [""]
        if multiview and scene.render.views_format == "STEREO_3D":
            names = [n for n in ("left", "right") if n in names] or names
        desc = None
        _last.clear()
        _last["views"] = {}
        for name in names:
            if name:
                self.active_view_set(name)
            view = snapshot.camera_view(self, depsgraph, name=name, width=W, height=H)
            if desc is None:
                lifetime.collect()  # forget deleted volumes' arrays and textures (inside the GPU context)
                desc = snapshot.snapshot(self, depsgraph, views=[view])
                for msg in getattr(desc, "problems", ()):  # unreadable volumes were skipped: say which and why
                    self.report({"WARNING"}, f"Fabrica: {msg}")
                desc.settings.normals = maps.requested(scene, depsgraph.view_layer)  # the map passes (issue 11)
                self._report_warnings(desc)
                # a volume's first frame shades on the fly (fast); from its second frame on (every frame of a
                # farm's animation but one) it reads the gradient texture, built here (docs/performance.md)
                gpu_raycast.build_deferred_gradients(desc.volumes, desc.settings)
            passes = {} if desc.settings.normals else None
            rgba, depth = frame.render_view(desc, view, passes=passes)
            result = self.begin_result(0, 0, W, H, view=name) if name else self.begin_result(0, 0, W, H)
            layer = result.layers[0]
            # foreach_set copies the buffer straight into the pass (assigning .rect converts element by element:
            # ~160 ms for a 512^2 image)
            layer.passes["Combined"].rect.foreach_set(np.ascontiguousarray(rgba, dtype=np.float32).ravel())
            if "Depth" in layer.passes:
                layer.passes["Depth"].rect.foreach_set(np.ascontiguousarray(depth, dtype=np.float32).ravel())
            for pname, arr in (passes or {}).items():  # the finish's maps as render passes (render/maps.py)
                if pname in layer.passes:
                    layer.passes[pname].rect.foreach_set(np.ascontiguousarray(arr, dtype=np.float32).ravel())
            for pname, _c, _i, _k in maps.PASSES:
                _last.pop(pname, None)
            _last.pop("structure_names", None)
            _last.update({"Combined": rgba, "Depth": depth if "Depth" in layer.passes else None,
                          "view": name, **(passes or {})})
            _last["views"][name] = {"Combined": rgba, "Depth": depth}
            self.end_result(result)
            if passes is not None:  # the structures' names beside the Structure pass (file metadata: the EXR header)
                _last["structure_names"] = maps.stamp_structures(self.get_result(), depsgraph)
        if derived.stats_total() != builds_before:  # something was built: hand its temporaries' pages back
            from .. import memory
            memory.trim()
        built = {k: n - kinds_before.get(k, 0) for k, n in derived.stats.items() if n != kinds_before.get(k, 0)}
        _last.update(seconds=time.perf_counter() - t0, width=W, height=H, built=built,
                     uploads=gpu_util.tex_uploads - uploads_before, compiled=shaders.compile_count - compiles_before)

    def _report_warnings(self, desc):
        """Report the effects' warnings (e.g. a lit-sphere file that could not be read: the render fell back)
        through Blender's report system, each message once per change."""
        from . import effect as effects
        msgs = effects.warnings(desc)
        if msgs and msgs != getattr(self, "_reported_warnings", None):
            for m in msgs:
                self.report({"WARNING"}, m)
        self._reported_warnings = msgs

    # ------------------------------------------------------------------ viewport
    # A drawn image is kept with the key it was drawn for (view matrices, region size, data version, quality);
    # a redraw with the same key (a gizmo hover, an overlay change) just draws it again. A view change draws a
    # coarse image at once and one debounced timer asks for the refined one when the view has settled.
    def view_update(self, context, depsgraph):
        if getattr(self, "_data_version", None) is None or viewport_change_matters(update_summary(depsgraph)):
            self._data_version = getattr(self, "_data_version", 0) + 1  # data or settings changed: re-render
        # else a selection change: the drawn image stays

    def view_draw(self, context, depsgraph):
        from . import progress
        try:
            with progress.reporting(lambda text: self.update_stats("Fabrica", text)):
                self._view_draw(context, depsgraph)
            self._last_error = None
        except Exception as e:  # noqa: BLE001
            msg = f"Fabrica viewport: {e}"
            if msg != getattr(self, "_last_error", None):  # once per distinct problem, not at every redraw
                traceback.print_exc()
                self.report({"ERROR"}, msg)
            self._last_error = msg

    def _refine_later(self):
        try:
            self._settled = True
            self.tag_redraw()
        except ReferenceError:  # the engine was freed (viewport closed) before the timer fired
            pass
        return None

    def _view_draw(self, context, depsgraph):
        import gpu
        region, rv3d = context.region, context.region_data
        W, H = region.width, region.height
        if W < 1 or H < 1:
            return
        vm = np.array(rv3d.view_matrix, dtype=np.float64)
        pm = np.array(rv3d.window_matrix, dtype=np.float64)
        view_key = (vm.tobytes(), pm.tobytes(), W, H, getattr(self, "_data_version", 0))
        if view_key != getattr(self, "_view_key", None):
            self._view_key, self._settled = view_key, False
            if not bpy.app.timers.is_registered(self._refine_cb):
                bpy.app.timers.register(self._refine_cb, first_interval=0.25)
        coarse = not getattr(self, "_settled", False)
        key = (view_key, coarse)
        if key != getattr(self, "_drawn_key", None):
            lifetime.collect()
            fr = viewport_frame(depsgraph, vm, pm, W, H, coarse=coarse)
            self._drawn = fr.color  # stays on the GPU
            self._report_warnings(fr.desc)
            self._drawn_key = key
            for msg in last_viewport_problems:  # skipped volumes: once per distinct message
                if msg not in getattr(self, "_reported_problems", ()):
                    self.report({"WARNING"}, f"Fabrica viewport: {msg}")
            self._reported_problems = set(last_viewport_problems)
        gpu.state.blend_set("ALPHA_PREMULT")
        self.bind_display_space_shader(depsgraph.scene)
        from gpu_extras.presets import draw_texture_2d
        draw_texture_2d(self._drawn, (0, 0), W, H)  # a coarse image is scaled up to the region here
        self.unbind_display_space_shader()
        gpu.state.blend_set("NONE")


last_viewport_problems = []  # the last viewport frame's skipped volumes (messages)


def viewport_frame(depsgraph, view_matrix, window_matrix, width, height, coarse=False):
    """The viewport's frame (frame.Frame, on the GPU) for given view matrices.

    While navigating (coarse) it renders at 1/divider of the region's size (the caller scales it up when it
    draws) with half the viewport samples per voxel."""
    scene = depsgraph.scene
    s = scene.fabrica
    div = s.viewport_divider if coarse else 1
    w, h = max(1, width // div), max(1, height // div)
    view = View("", view_matrix, window_matrix, w, h)
    desc = snapshot.snapshot(None, depsgraph, views=[view])
    last_viewport_problems[:] = getattr(desc, "problems", ())  # view_draw reports them
    desc.settings = snapshot.render_settings(scene, viewport=True)
    if not coarse:  # a deferred gradient texture is built before a settled frame, never while navigating
        gpu_raycast.build_deferred_gradients(desc.volumes, desc.settings)
    spv = desc.settings.samples_per_voxel * (0.5 if coarse else 1.0)
    return frame.render_frame(desc, view, spv=spv)


def draw_viewport_image(depsgraph, view_matrix, window_matrix, width, height, coarse=False):
    """The viewport's image read back (tests): float32 (H, W, 4), row 0 = bottom."""
    from . import gpu_util
    fr = viewport_frame(depsgraph, view_matrix, window_matrix, width, height, coarse=coarse)
    return gpu_util.read(fr.color)


def get_panels():
    exclude = {"VIEWLAYER_PT_filter", "VIEWLAYER_PT_layer_passes"}
    panels = []
    for panel in bpy.types.Panel.__subclasses__():
        if hasattr(panel, "COMPAT_ENGINES") and "BLENDER_RENDER" in panel.COMPAT_ENGINES:
            if panel.__name__ not in exclude:
                panels.append(panel)
    return panels


def register():
    bpy.utils.register_class(FabricaRenderEngine)
    for p in get_panels():
        p.COMPAT_ENGINES.add("FABRICA")


def unregister():
    for p in get_panels():
        if "FABRICA" in p.COMPAT_ENGINES:
            p.COMPAT_ENGINES.remove("FABRICA")
    bpy.utils.unregister_class(FabricaRenderEngine)
