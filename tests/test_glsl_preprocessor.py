"""Blender's GLSL preprocessor and Fabrica's shader sources (docs/architecture.md, "The shader source and Blender's
preprocessor").

Blender 4.5 .. 5.0 rewrite a Python shader's source before compiling it: the comments go (block comments first; a
``/*`` with no ``*/`` -- ``modes/*.glsl`` in a line comment -- stops that before the line comments go) and every
``<in|out|inout|shared> <word> <word>`` gets macros spliced in, with no word boundary in front and across line
breaks: a comment ending in ``origin`` swallows the next line's ``vec3 dir;``, so ``ray.dir`` "cannot access
field". The reproducer compiles that on the GPU; the ray-march variants are checked to be immune: the variant
builder strips the comments itself (``shaders.strip_comments``) and no source has a word the rewrite would hit.
"""
import itertools
import os

import numpy as np
import pytest
from helpers import in_gpu_context
from oracles import blender_glsl

# The reproducer: a line comment holding "/*" (Blender's block-comment pass finds no end and stops before the
# line comments go), then a struct whose first member's comment ends in "origin" ("in" + "vec3 dir").
REPRODUCER = """// the modes live in gpu_shaders/modes/*.glsl
struct R {
  vec3 o;    // origin
  vec3 dir;  // unit direction
};
void main()
{
  R r;
  r.o = vec3(0.0);
  r.dir = vec3(u_x, 0.25, 0.5);
  out_color = vec4(r.dir, 1.0);
}
"""


def test_strip_comments_keeps_the_code_and_the_lines(fab):
    S = fab.addon.render.shaders
    cases = {
        "a; // x /* y\nb;": "a;\nb;",                            # "/*" inside a line comment ends with the line
        "a /* x // y\n z */ b;\nc;": "a\n b;\nc;",               # "//" inside a block comment; its line break kept
        "float origin;  // in vec3 dir\nvec3 dir;": "float origin;\nvec3 dir;",
        "x = a / b * c / d;": "x = a / b * c / d;",              # division is no comment
        "/**/y;/* */z;": "y; z;",
        "no comment at all\n  in vec3 p;\n": "no comment at all\n  in vec3 p;\n",
    }
    for src, want in cases.items():
        got = S.strip_comments(src)
        assert got.count("\n") == src.count("\n"), (src, got)  # the compiler's line numbers stay
        assert [ln.strip() for ln in got.splitlines()] == [ln.strip() for ln in want.splitlines()], (src, got)
        assert "//" not in got and "/*" not in got


def test_the_model_of_blenders_preprocessor_splices_the_reproducer():
    """The test-only model (tests/oracles/blender_glsl.py) does what the dumped source showed on 4.5.0 / 5.0.1:
    ``vec3 o;    // origin vec3 _in_sta dir _in_end;  // unit direction`` -- the member dir inside a comment."""
    text, complete = blender_glsl.remove_comments(REPRODUCER)
    assert not complete and "// origin" in text  # the line comments stayed
    out = blender_glsl.preprocess(REPRODUCER)
    assert "// origin vec3 _in_sta dir _in_end;" in out
    assert blender_glsl.hazards(REPRODUCER) == ["in\n  vec3 dir"]
    # without the "/*" the comments go first and nothing is hit
    fixed = REPRODUCER.replace("/*", "/")
    assert blender_glsl.hazards(fixed) == [] and "vec3 dir;" in blender_glsl.preprocess(fixed)
    # code is hit too (4.5.0 / 5.0.1 fail to compile this; 5.3.1 does not): a word ending in "in" before a declaration
    assert blender_glsl.hazards("#ifdef fab_origin\n  vec3 a = vec3(1.0);\n#endif\n") == ["in\n  vec3 a"]
    # whole-word qualifiers get the (empty on OpenGL) macros, nothing else
    assert blender_glsl.preprocess("void f(inout S s, in float x)") == \
        "void f(inout S _inout_sta s _inout_end, in float _in_sta x _in_end)"


def _variants(fab):
    """Defines of ray-march variants: every mode, bare and with the core's features, DVR also with every effect."""
    M = fab.addon.render.modes
    E = fab.addon.render.effect
    features = [
        {},
        {"USE_SHADING": "1", "USE_GRADIENT_TEX": "1", "USE_ESS": "1", "ESS_BRICK": "8", "USE_JITTER": "1"},
        {"USE_SHADING": "1", "USE_LABELS": "1", "USE_LABEL_TABLE": "1", "USE_LABEL_HIDE": "1",
         "USE_LABEL_COLOR": "1", "LABEL_ROW_COLOR": "0", "LABEL_ROW_VISIBLE": "1", "USE_SELECTION": "1",
         "USE_NORMALS": "1"},
        {"USE_LABELS_LAZY": "1", "USE_LABEL_TABLE": "1", "USE_LABEL_TEXTURE": "1", "USE_NORMALS": "1",
         "USE_SELECTION": "1", "USE_MODE_LUT": "1"},
    ]
    effect_defines = {e.DEFINE: "1" for e in E.ALL if e.DEFINE is not None}
    assert effect_defines, "no effect registered"
    for mode, feat in itertools.product(M.ALL_MODES, features):
        d = {"BACKGROUND_DEPTH": "1e30", f"MODE_{mode}": "1", **feat}
        if mode == "DEMIP_SPHERE":
            d.update({"MODE_DEMIP": "1", "USE_COLOR_SPHERE": "1"})
        yield d
        if mode == "DVR":
            yield {**d, **effect_defines}


def test_ray_march_sources_are_immune_to_blenders_preprocessor(fab):
    """Every ray-march variant reaches Blender without a comment and without a word the qualifier rewrite would
    hit; each has exactly one mode file and the mode interface."""
    R = fab.addon.render
    n = 0
    for d in _variants(fab):
        src = R.gpu_raycast.fragment_source(d)
        assert "//" not in src and "/*" not in src, d
        assert blender_glsl.hazards(src) == [], d
        assert src.count("struct FabModeState") == 1, d
        for fn in ("fab_mode_init(", "fab_mode_sample(", "fab_mode_finish(", "fab_mode_pick(",
                   "fab_mode_normal_sample("):
            assert fn in src, (fn, d)
        n += 1
    assert n == 4 * len(R.modes.ALL_MODES) + 4  # 4 feature sets per mode, DVR's also with every effect


def test_every_shader_file_survives_blenders_comment_removal(fab):
    """The files other passes compile as they are (compute passes, post passes): Blender's comment removal
    finishes and gives what C's rules give (no block comment opened inside a line comment), and the qualifier
    rewrite hits no word."""
    S = fab.addon.render.shaders
    files = []
    for dp, _dn, fn in os.walk(S.SHADER_DIR):
        files += [os.path.join(dp, f) for f in fn if f.endswith(".glsl")]
    assert len(files) >= 20
    for f in files:
        with open(f, encoding="utf-8") as fh:
            src = fh.read()
        text, complete = blender_glsl.remove_comments(src)
        assert complete, f
        assert text.split() == S.strip_comments(src).split(), f
        assert blender_glsl.hazards(src) == [], f


def test_blender_preprocessor_reproducer(fab, FabricaError):
    """On the GPU: the reproducer as it is (4.5.0 and 5.0.1 on OpenGL: "cannot access field `dir' of structure";
    5.3.1 on Vulkan compiles it) and with Fabrica's comment stripping, which compiles and draws r.dir everywhere."""
    import bpy
    U = fab.addon.render.gpu_util
    S = fab.addon.render.shaders
    x = 0.125

    def draw(key, src):
        sh = U.pass_shader(key, src, [], [("VEC4", "out_color")], push=[("FLOAT", "u_x")])
        tex = U.new_target(4, 4, "RGBA32F")
        U.draw_pass(sh, (tex,), uniforms={"u_x": x})
        return U.read(tex)

    def run(_dg):
        import gpu
        out = {"backend": gpu.platform.backend_type_get()}
        out["stripped"] = draw(("glsl_reproducer", "stripped"), S.strip_comments(REPRODUCER))
        try:
            out["raw"] = draw(("glsl_reproducer", "raw"), REPRODUCER)
        except FabricaError as e:
            out["raw"] = str(e)
        return out
    out = in_gpu_context(run)
    want = np.broadcast_to(np.float32([x, 0.25, 0.5, 1.0]), (4, 4, 4))
    assert np.array_equal(out["stripped"], want)
    raw = out["raw"]
    print(f"Blender {bpy.app.version_string} ({out['backend']}): the raw reproducer",
          "compiles" if not isinstance(raw, str) else f"fails: {raw}")
    if isinstance(raw, str):
        assert "cannot access field" in raw and "dir" in raw, raw
    else:
        assert np.array_equal(raw, want)
    if bpy.app.version < (5, 1, 0) and out["backend"] == "OPENGL":  # measured: 4.5.0, 5.0.1 (Mesa llvmpipe)
        assert isinstance(raw, str), "this Blender compiles the reproducer: update docs/architecture.md"
