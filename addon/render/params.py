"""Settings declared once: an effect lists its parameters in one ``Params``; the bpy PropertyGroup (its user
controls), the plain values the snapshot hands the renderer (``plain(settings)``) and their defaults
(``DEFAULTS``, what the numpy reference and the tests use without Blender) are all derived from that list.

    PARAMS = Params(
        enabled=Bool("Volumetric Ambient Occlusion (DSAT)", False, description="..."),  # never in plain
        size=Int("Vicinity", 16, min=2, max=200),
        vicinity=Enum("Boxes", "OCTANTS", items=[...], plain=("octants", lambda v: v == "OCTANTS")),
        color=Color("Color", (0.6, 0.6, 0.6)),
    )
    Settings = PARAMS.property_group("FabricaDsatSettings", __name__)   # None outside Blender
    plain, DEFAULTS = PARAMS.plain, PARAMS.defaults()

A parameter's plain entry is its own name and its value converted by its kind (bool, int, float, str, a tuple
for vectors) unless ``plain=(key, convert)`` renames / converts it, or ``plain=None`` leaves it out (``enabled``
is always left out: the snapshot only takes enabled effects). Every other keyword goes to bpy's property
constructor (min, max, soft_min, subtype, items, update, description, ...). ``Params.plain(settings, **extra)``
adds computed entries.
"""
from __future__ import annotations

try:
    import bpy
    from bpy import props as _props
except ImportError:  # pragma: no cover - the reference and tools without Blender
    bpy = None
    _props = None

_SKIP = object()


class Param:
    kind = ""          # the bpy property constructor's name
    convert = None     # value -> plain value

    def __init__(self, name, default, plain=_SKIP, **kw):
        self.label, self.default, self.kw = name, default, kw
        self.plain_spec = plain  # _SKIP: (own name, the kind's conversion); None: not in plain; (key, fn)

    def prop(self):
        return getattr(_props, self.kind)(name=self.label, default=self.default, **self.kw)


class Bool(Param):
    kind, convert = "BoolProperty", staticmethod(bool)


class Int(Param):
    kind, convert = "IntProperty", staticmethod(int)


class Float(Param):
    kind, convert = "FloatProperty", staticmethod(float)


class Str(Param):
    kind, convert = "StringProperty", staticmethod(str)


class Enum(Param):
    kind, convert = "EnumProperty", staticmethod(str)


class FloatVector(Param):
    kind = "FloatVectorProperty"

    @staticmethod
    def convert(v):
        return tuple(float(x) for x in v)

    def __init__(self, name, default, plain=_SKIP, **kw):
        kw.setdefault("size", len(default))
        super().__init__(name, tuple(default), plain, **kw)


class IntVector(FloatVector):
    kind = "IntVectorProperty"

    @staticmethod
    def convert(v):
        return tuple(int(x) for x in v)


class Color(FloatVector):
    """An RGB colour (scene-linear), 0..2 unless told otherwise."""

    def __init__(self, name, default, plain=_SKIP, **kw):
        kw.setdefault("subtype", "COLOR")
        kw.setdefault("min", 0.0)
        kw.setdefault("max", 2.0)
        super().__init__(name, default, plain, **kw)


class Pointer(Param):
    """A nested PropertyGroup (never in plain by itself: use ``plain(settings, **extra)``) or a datablock
    (``label``: its UI name, none by default)."""
    kind = "PointerProperty"

    def __init__(self, type_, label="", **kw):
        super().__init__(label, None, None, **kw)
        self.type_ = type_

    def prop(self):
        return _props.PointerProperty(type=self.type_, **({"name": self.label} if self.label else {}), **self.kw)


class Collection(Pointer):
    kind = "CollectionProperty"

    def prop(self):
        return _props.CollectionProperty(type=self.type_, **self.kw)


class Params:
    def __init__(self, **params):
        self.params = params
        for name, p in params.items():
            if not isinstance(p, Param):
                raise TypeError(f"{name}: {p!r} is not a Param")

    def _plain_items(self):
        for name, p in self.params.items():
            spec = p.plain_spec
            if name == "enabled" or spec is None:
                continue
            key, fn = (name, p.convert) if spec is _SKIP else spec
            yield name, key, fn

    def plain(self, settings, **extra) -> dict:
        """The plain values of a settings datablock (and ``extra`` computed entries)."""
        out = {key: fn(getattr(settings, name)) for name, key, fn in self._plain_items()}
        out.update(extra)
        return out

    def defaults(self, **extra) -> dict:
        """The plain values of the declared defaults (what ``plain`` gives for untouched settings)."""
        out = {key: fn(self.params[name].default) for name, key, fn in self._plain_items()}
        out.update(extra)
        return out

    def annotations(self) -> dict:
        return {name: p.prop() for name, p in self.params.items()}

    def property_group(self, class_name, module):
        """The bpy PropertyGroup class of these parameters (None outside Blender)."""
        if bpy is None:
            return None
        return type(class_name, (bpy.types.PropertyGroup,), {"__annotations__": self.annotations(),
                                                              "__module__": module})
