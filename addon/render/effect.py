"""The effect interface and the registry: the one contract between the ray-march core and the effects.

The core (``render/``) owns this module and never imports an effect: it walks ``ALL``, the registry, and calls
the methods below, every one of which has a no-op default here. An effect is a subclass of ``Effect`` that
overrides what it implements; the effects package registers one instance of each (``effects/__init__.py``, one
line per effect, in chain order). Adding an effect = its room (``addon/effects/<name>/``, ``gpu_shaders/effects/``)
+ that one line; no core file changes (docs/architecture.md, "Adding an effect").

Declarations (class attributes):
    NAME      short identifier: the Settings' property name, the GLSL file ``gpu_shaders/effects/<NAME>.glsl``
    SCOPE     'volume' or 'scene': where its Settings PropertyGroup hangs (props.py)
    INTERNAL  True: no Settings, no panel; the frame switches it on (mesh depth)
    PARAMS    its settings declared once (render/params.Params): a subclass gets Settings, DEFAULTS and plain()
              derived from it (``__init_subclass__``) unless it defines them itself
    Settings  its bpy PropertyGroup (None outside Blender); DEFAULTS: its plain defaults
    CLASSES / UI_CLASSES  its own PropertyGroups (registered before Settings) / UI classes (UIList, operators)
    DEFINE    the define that marks it as compiled into a ray-march variant (None: no ray-march code)
    MODES     render modes it applies to
    HOOKS     {hook: GLSL function}: the hook table is render/hooks.py (or override ``hooks(defines)``)
    GLSL      its ray-march GLSL text (None: the file gpu_shaders/effects/<NAME>.glsl)
    SAMPLERS / PUSH / OUTPUTS  [(type, name)] / [(type, name)] / [(GLSL type, output name, texture format)]
    LABEL_ROWS  per-label table rows it adds (render/labels.py; ``label_row`` fills them)
    POST      True: it has a screen-space post pass (``post_gpu`` / ``post_reference``)
    BACKGROUND_GLSL / BACKGROUND_SAMPLERS / BACKGROUND_PUSH  its part of the composite pass's background chain
"""
from __future__ import annotations

import os


class Effect:
    NAME = ""
    SCOPE = "volume"
    INTERNAL = False
    PARAMS = None
    Settings = None
    DEFAULTS: dict = {}
    CLASSES: tuple = ()
    UI_CLASSES: tuple = ()
    DEFINE = None
    MODES = ("DVR",)
    HOOKS: dict = {}
    GLSL = None
    SAMPLERS: tuple = ()
    PUSH: tuple = ()
    OUTPUTS: tuple = ()
    LABEL_ROWS: tuple = ()
    POST = False
    BACKGROUND_GLSL = None
    BACKGROUND_SAMPLERS: tuple = ()
    BACKGROUND_PUSH: tuple = ()

    def __init_subclass__(cls, **kw):
        """Settings (the PropertyGroup "Settings" of the subclass's module) and DEFAULTS from the class's own
        PARAMS, where the class does not define them itself; plain() reads PARAMS (below)."""
        super().__init_subclass__(**kw)
        params = vars(cls).get("PARAMS")
        if params is not None:
            if "Settings" not in vars(cls):
                cls.Settings = params.property_group("Settings", cls.__module__)
            if "DEFAULTS" not in vars(cls):
                cls.DEFAULTS = params.defaults()

    # ------------------------------------------------------------------ settings (render/snapshot.py, ui.py)
    def enabled(self, settings) -> bool:
        """Whether the effect is on (every effect's Settings has the toggle ``enabled``)."""
        return bool(settings.enabled)

    def plain(self, settings) -> dict:
        """Its settings as plain values for the SceneDesc (no bpy after the snapshot): PARAMS's, if declared."""
        return self.PARAMS.plain(settings) if self.PARAMS is not None else {}

    def draw(self, layout, settings):
        """Its panel section."""

    def forget(self, mentions):
        """Drop what it holds in memory for data no live datablock reads any more: ``mentions(key)`` is true for
        a key naming such data (render/lifetime.py calls it inside the GPU context)."""

    def draw_label(self, layout, context, label):
        """Its rows in the Structures panel for the selected structure ``label`` (a volume's label item)."""

    def adjust_item(self, item, obj, volume_data):
        """Refine a VolumeItem from its object after the snapshot made it (clip: the edited label volume)."""

    def warnings(self, plain) -> list:
        """Messages the engine reports for these settings (a file that could not be read...)."""
        return list(plain.get("warnings") or ()) if isinstance(plain, dict) else []

    # ---------------------------------------------------------------- the ray-march variant (gpu_raycast.py)
    def defines(self, plain, settings) -> dict:
        """Its defines for one variant (has DEFINE when it has ray-march code); ``settings``: the RenderSettings."""
        return {}

    def item_defines(self, item, plain) -> dict:
        """Defines that depend on the volume as well (e.g. its size)."""
        return {}

    def hooks(self, defines) -> dict:
        """{hook: GLSL function} it implements in this variant."""
        return dict(self.HOOKS)

    def resources(self, kind, defines) -> list:
        """Its SAMPLERS / PUSH / OUTPUTS (``kind``) in this variant."""
        return list({"SAMPLERS": self.SAMPLERS, "PUSH": self.PUSH, "OUTPUTS": self.OUTPUTS}[kind])

    def glsl_source(self, seen=None) -> str:
        """The GLSL of its ray-march part, includes resolved: GLSL, or the room's file
        gpu_shaders/effects/<NAME>/<NAME>.glsl (or gpu_shaders/effects/<NAME>.glsl)."""
        from . import shaders
        if self.GLSL is not None:
            return shaders.resolve_includes(self.GLSL, seen)
        room = os.path.join("effects", self.NAME, f"{self.NAME}.glsl")
        if os.path.exists(os.path.join(shaders.SHADER_DIR, room)):
            return shaders.load_source(room, seen)
        return shaders.load_source(os.path.join("effects", f"{self.NAME}.glsl"), seen)

    def needs(self, plain) -> set:
        """Core features it needs: "labels", "label_table" (lazy labels), "selection", "normals"."""
        return set()

    def label_row(self, item, plain, name, n_ids):
        """The per-label table row ``name`` (one of LABEL_ROWS): (n_ids, 4)."""
        raise NotImplementedError(f"{self.NAME}: LABEL_ROWS lists {name} but label_row is not implemented")

    def gradient_w(self, item, plain):
        """(key, make) of a voxel-centred scalar stored in the gradient texture's w, or None."""
        return None

    def refine_occupancy(self, item, plain, occ, brick):
        """Clear empty-space bricks where it draws nothing (conservatively: the picture must not change)."""
        return occ

    def prepare(self, item, plain, view, defines):
        """GPU work before the draw (uploads, compute passes); nothing may dispatch between bind and draw."""

    def bind(self, shader, item, plain, view):
        """Its push constants and samplers for one draw (GPU context)."""

    # ------------------------------------------------------------- the numpy reference of the ray hooks
    def reference_interval(self, item, plain, rays, t0, t1):
        return t0, t1

    def reference_visible(self, item, plain, rays, ii, p, t, label):
        return True

    def reference_classify(self, item, plain, rays, ii, p, t, label, c):
        return c

    def reference_shade(self, item, plain, col, s):
        return col

    def reference_begin(self, item, plain, settings, rays):
        """Per-ray state of the composited / end hooks (None: it keeps none)."""
        return None

    def reference_composited(self, state, s, a, acc):
        pass

    def reference_end(self, state, rays, acc, depth) -> dict:
        return {}

    # -------------------------------------------------------------------------- the frame (frame.py)
    def uses_background(self, plain) -> bool:
        """Whether these settings use its background hook (the finish without its canvas does not)."""
        return "background" in self.hooks({})

    def background_defines(self, plain) -> dict:
        return {}

    def background_glsl(self, seen=None) -> str:
        from . import shaders
        if self.BACKGROUND_GLSL is not None:
            return shaders.resolve_includes(self.BACKGROUND_GLSL, seen)
        return self.glsl_source(seen)

    def prepare_background(self, plain, view):
        """GPU work its background needs, before the composite pass."""

    def bind_background(self, shader, plain, view):
        pass

    def reference_background(self, plain, bg, view):
        return bg

    def wants_front(self, plain) -> bool:
        """Its post pass reads frame.extra["front"] (the composite before the background)."""
        return False

    def post_gpu(self, frame, plain):
        """Its screen-space pass (POST): replaces frame.color."""

    def post_reference(self, frame, plain):
        pass

    def __repr__(self):
        return f"<effect {self.NAME}>"


def make(name, **attrs) -> Effect:
    """An Effect instance with these attributes and methods (functions, called without self): test effects and
    one-off parts."""
    e = Effect()
    e.NAME = name
    for k, v in attrs.items():
        if not hasattr(Effect, k):
            raise AttributeError(f"effect {name}: {k} is not part of the effect interface")
        setattr(e, k, v)
    return e


# ----------------------------------------------------------------------------------------------- registry
ALL: list = []  # the registry, in chain order: an effect not listed is not compiled, built or shown


def register(effect, index=None):
    if not isinstance(effect, Effect):
        raise TypeError(f"{effect!r} is not an Effect")
    old = by_name(effect.NAME)
    if old is not None and old is not effect:  # a reloaded effect module: its new instance takes the old place
        ALL[ALL.index(old)] = effect
    elif old is None:
        ALL.insert(len(ALL) if index is None else index, effect)
    return effect


def unregister(effect):
    if effect in ALL:
        ALL.remove(effect)


def by_name(name):
    return next((e for e in ALL if e.NAME == name), None)


def user_effects():
    """The registered effects a user sees (with Settings and a panel section)."""
    return [e for e in ALL if not e.INTERNAL]


def active(item):
    """The effects enabled on a VolumeItem that apply to its render mode: [(effect, plain)] in chain order."""
    out = []
    for eff in ALL:
        st = item.effects.get(eff.NAME) if item.effects else None
        if st is not None and item.mode in eff.MODES:
            out.append((eff, st))
    return out


def in_defines(defines):
    """The effects compiled into a shader variant (each effect's DEFINE is among the variant's defines)."""
    return [eff for eff in ALL if eff.DEFINE is not None and eff.DEFINE in defines]


def scene_parts(desc):
    """The enabled scene-scope effects of a SceneDesc: [(effect, plain)] in chain order."""
    fx = desc.effects or {}
    return [(eff, fx[eff.NAME]) for eff in ALL if eff.NAME in fx]


def post_passes(desc):
    """The screen-space post passes of a SceneDesc: [(effect, plain)] in chain order."""
    return [(e, st) for e, st in scene_parts(desc) if e.POST]


def background_parts(desc):
    """Scene-scope parts in the background chain for these settings: [(effect, plain)] in chain order."""
    return [(e, st) for e, st in scene_parts(desc) if "background" in e.hooks({}) and e.uses_background(st)]


def wants_front(desc):
    """Whether a post pass of the frame reads the composite of the volumes before the background."""
    return any(e.wants_front(st) for e, st in post_passes(desc))


def warnings(desc):
    """Messages the scene's and the volumes' effect settings carry for the engine to report."""
    out = []
    pairs = scene_parts(desc) + [(by_name(n), st) for it in desc.volumes for n, st in (it.effects or {}).items()]
    for eff, plain in pairs:
        for msg in (eff.warnings(plain) if eff is not None else ()):
            if msg not in out:
                out.append(msg)
    return out
