"""The effect interface (addon/render/effect.py): the core never imports an effect and never probes one; every
registered effect is an Effect whose members are all part of the interface; an effect that only declares itself
(every hook the interface's no-op) leaves the picture bit-identical on both paths."""
import ast
import os

import numpy as np
import pytest
from helpers import desc_from_scene, gpu_frame

from test_core import torso_scene


def _render_sources(fab):
    root = os.path.dirname(fab.addon.render.__file__)
    for name in sorted(os.listdir(root)):
        if name.endswith(".py"):
            with open(os.path.join(root, name), encoding="utf-8") as f:
                yield name, ast.parse(f.read())


def test_the_core_imports_no_effect(fab):
    """No module of addon/render imports the effects package (at module level or inside a function): the arrows
    go from the effects down to the core only."""
    found = []
    for name, tree in _render_sources(fab):
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                mod = "." * node.level + (node.module or "")
                names = [a.name for a in node.names]
                if "effects" in mod.split(".") or (mod in ("..", "...") and "effects" in names):
                    found.append(f"{name}:{node.lineno} from {mod} import {', '.join(names)}")
            elif isinstance(node, ast.Import):
                found += [f"{name}:{node.lineno} import {a.name}" for a in node.names if ".effects" in a.name]
    assert not found, "render/ imports the effects: " + "; ".join(found)


PROBE_NAMES = {"eff", "e", "part", "effect", "m", "mod"}


def test_the_core_probes_no_effect(fab):
    """The core calls the interface: no hasattr/getattr on an effect (the names the core's loops give effects)."""
    found = []
    for name, tree in _render_sources(fab):
        if name == "effect.py":
            continue
        for node in ast.walk(tree):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                    and node.func.id in ("hasattr", "getattr") and node.args
                    and isinstance(node.args[0], ast.Name) and node.args[0].id in PROBE_NAMES):
                found.append(f"{name}:{node.lineno} {node.func.id}({node.args[0].id}, ...)")
    assert not found, "attribute probing in the core: " + "; ".join(found)


def test_registered_effects_speak_only_the_interface(fab):
    """Every registered effect is an Effect, its NAME unique, and every public member its class defines is a
    member of the interface (a misspelt hook -- reference_shaed -- would never be called: it fails here)."""
    E = fab.addon.render.effect
    names = [e.NAME for e in E.ALL]
    assert len(names) == len(set(names)) and all(names)
    assert names == fab.addon.effects.CHAIN  # the chain order is CHAIN's
    iface = set(dir(E.Effect))
    for eff in E.ALL:
        assert isinstance(eff, E.Effect)
        own = [k for c in type(eff).__mro__ if c is not E.Effect and c is not object
               for k in vars(c) if not k.startswith("_")]
        stray = sorted(set(own) - iface)
        assert not stray, f"{eff.NAME}: not in the effect interface: {stray}"
        for hook, fn in eff.hooks({}).items():
            assert hook in fab.addon.render.hooks.HOOKS and isinstance(fn, str) and fn
        if eff.POST:
            assert type(eff).post_gpu is not E.Effect.post_gpu and type(eff).post_reference is not E.Effect.post_reference


def test_make_refuses_what_is_not_the_interface(fab):
    E = fab.addon.render.effect
    with pytest.raises(AttributeError, match="reference_shaed"):
        E.make("typo", reference_shaed=lambda *a: None)
    with pytest.raises(TypeError):
        E.register(object())


def test_an_effect_of_defaults_changes_nothing(fab, tmp_out):
    """Two declared-only effects -- one with ray-march code of its own (a DEFINE, GLSL without hooks) and one
    scene part -- active on the torso: the GPU frame and the reference are bit-identical to the frame without
    them, and the variant compiles no hook call of theirs."""
    E, R = fab.addon.render.effect, fab.addon.render
    ray = E.make("noop_ray", DEFINE="USE_TEST_NOOP", MODES=("DVR", "MIP"), GLSL="/* noop */\n",
                 defines=lambda plain, settings=None: {"USE_TEST_NOOP": "1"})
    scene = E.make("noop_scene", SCOPE="scene")
    torso_scene(fab, tmp_out)
    base = desc_from_scene(fab)
    ref0 = R.reference.render_frame(base).color
    gpu0, dep0 = gpu_frame(fab, base)
    E.register(ray)
    E.register(scene)
    try:
        d = desc_from_scene(fab)
        d.volumes[0].effects = {**d.volumes[0].effects, "noop_ray": {}}
        d.effects = {**(d.effects or {}), "noop_scene": {}}
        defines = R.gpu_raycast.variant_defines(d.volumes[0], d.settings)
        assert "USE_TEST_NOOP" in defines
        assert "noop" not in R.hooks.ray_hook_sources(E.in_defines(defines), defines)[1]
        gpu1, dep1 = gpu_frame(fab, d)
        ref1 = R.reference.render_frame(d).color
    finally:
        E.unregister(ray)
        E.unregister(scene)
    assert gpu0[..., 3].max() > 0.5  # the torso is in the picture
    assert np.array_equal(gpu0, gpu1) and np.array_equal(dep0, dep1)
    assert np.array_equal(ref0, ref1)


def test_params_derive_the_property_group_plain_and_defaults(fab):
    """One declaration gives the PropertyGroup, plain() and DEFAULTS: untouched settings' plain values equal the
    defaults (to float32, Blender's storage), renamed/converted and left-out entries behave as declared."""
    import bpy
    import importlib
    P = importlib.import_module(fab.addon.render.__name__ + ".params")
    par = P.Params(enabled=P.Bool("On", False), size=P.Int("Vicinity", 16, min=2, max=200),
                   boxes=P.Enum("Boxes", "OCTANTS", items=[("OCTANTS", "8", ""), ("BOX", "1", "")],
                                plain=("octants", lambda v: v == "OCTANTS")),
                   color=P.Color("Color", (0.6, 0.6, 0.6)), note=P.Str("Note", "x", plain=None),
                   gain=P.Float("Gain", 0.1))
    cls = par.property_group("FabricaTestParamsSettings", __name__)
    bpy.utils.register_class(cls)
    bpy.types.Scene.fabrica_test_params = bpy.props.PointerProperty(type=cls)
    try:
        s = bpy.context.scene.fabrica_test_params
        d = par.defaults()
        assert set(d) == {"size", "octants", "color", "gain"}
        got = par.plain(s)
        assert got.keys() == d.keys() and got["size"] == 16 and got["octants"] is True
        assert np.allclose(got["color"], d["color"], rtol=0, atol=1e-7) and abs(got["gain"] - 0.1) < 1e-8
        s.boxes, s.size, s.color = "BOX", 7, (2.0, 0.0, 1.0)
        got = par.plain(s, extra=3)
        assert got["octants"] is False and got["size"] == 7 and got["color"] == (2.0, 0.0, 1.0) and got["extra"] == 3
        s.size = 1000  # the declared max clamps
        assert par.plain(s)["size"] == 200
    finally:
        del bpy.types.Scene.fabrica_test_params
        bpy.utils.unregister_class(cls)
    with pytest.raises(TypeError):
        P.Params(size=16)
