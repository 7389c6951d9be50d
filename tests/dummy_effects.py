"""Test-only effects that exercise every hook of the core (render/hooks.py), each with its GLSL and its own numpy
implementor. Registered at run time with ``effects.register`` (tests/test_core.py); never part of the extension.

- TINT: a second shade effect (after DSAT in the chain): col * tint.rgb + tint.w * v.
- CUTTER (every mode): interval (keep p.x <= cut), visible (skip a sphere), composited (count the samples) and
  end (mix the colour with its own bgr by a fixed weight, then darken by the sample count).
- SLAB (every mode): a second implementor of interval (keep p.y >= floor), visible (skip a second sphere),
  composited (sum the opacities) and end (darken by that sum), so every ray chain has two links with CUTTER.
- PAPER (scene scope): background (a smooth premultiplied pattern under the picture).
- GAIN (scene scope): a screen-space post pass (C.rgb * g + b * C.a).
"""
import types

import numpy as np

MODES_ALL = ("DVR", "MIP", "MINIP", "LMIP", "MIDA", "DEMIP", "DEMIP_SPHERE")


def _module(name, **attrs):
    """The spec of a test effect: made into an instance of the installed package's ``render.effect.Effect``
    (through its ``make``, which refuses names outside the interface) by ``build(fab)``."""
    return types.SimpleNamespace(name=name, attrs=attrs)


# ------------------------------------------------------------------------------------------------ TINT
def _tint_bind(shader, item, plain, view):
    shader.uniform_float("u_tint", tuple(float(x) for x in plain["tint"]))


def _tint_ref(item, plain, col, s):
    t = np.asarray(plain["tint"], np.float64)
    return col * t[:3] + t[3] * s.v[:, None]


TINT = _module(
    "tint", SCOPE="volume", DEFINE="USE_TEST_TINT", MODES=("DVR",), HOOKS={"shade": "tint_shade"},
    PUSH=[("VEC4", "u_tint")],
    GLSL="vec3 tint_shade(vec3 col, FabSample s, FabRay ray)\n{\n  return col * u_tint.rgb + u_tint.w * s.v;\n}\n",
    defines=lambda plain, settings=None: {"USE_TEST_TINT": "1"}, bind=_tint_bind, reference_shade=_tint_ref)


# ------------------------------------------------------------------ CUTTER and SLAB: the per-ray hook chain
RAY_HOOKS = ("interval", "visible", "composited", "end")


def _ray_chain_effect(name, define, half_space, hole, glsl, **refs):
    """A volume-scope test effect of every mode implementing the per-ray hooks RAY_HOOKS: GLSL functions
    <name>_<hook>, numpy implementors reference_<hook>. Its interval hook keeps the half-space ``half_space`` =
    (plain key, GLSL uniform, axis, keep_below): p[axis] <= plain[key] (keep_below) or >= it, the uniform's x
    holding plain[key]; its visible hook skips the sphere plain["hole"] (centre xyz, radius w; GLSL uniform
    ``hole``). ``glsl``: its own state and its composited and end hooks; ``refs``: their numpy implementors
    (reference_begin makes the per-ray state)."""
    key, uniform, axis, keep_below = half_space

    def bind(shader, item, plain, view):
        shader.uniform_float(uniform, (float(plain[key]), 0.0, 0.0, 0.0))
        shader.uniform_float(hole, tuple(float(x) for x in plain["hole"]))

    def interval(item, plain, rays, t0, t1):
        return _interval(rays, t0, t1, axis, float(plain[key]), keep_below)
    src = _interval_glsl(name, "xyz"[axis], uniform + ".x", keep_below) + _visible_glsl(name, hole) + glsl
    return _module(name, SCOPE="volume", DEFINE=define, MODES=MODES_ALL,
                   HOOKS={h: f"{name}_{h}" for h in RAY_HOOKS}, PUSH=[("VEC4", uniform), ("VEC4", hole)], GLSL=src,
                   defines=lambda plain, settings=None: {define: "1"}, bind=bind, reference_interval=interval,
                   reference_visible=_outside_hole, **refs)


def _interval_glsl(name, axis, bound, keep_below):
    """GLSL of the hook <name>_interval: keep the part of the ray with p.<axis> <= bound (``keep_below``) or
    >= bound (index space; ``bound`` a GLSL expression)."""
    leave, enter = "t1 = min(t1, tc);", "t0 = max(t0, tc);"
    return f"""
void {name}_interval(FabRay ray, inout float t0, inout float t1)
{{
  /* keep the part of the ray with p.{axis} {"<=" if keep_below else ">="} {bound} (index space) */
  float o = ray.o.{axis}, d = ray.dir.{axis};
  if (abs(d) > 1e-12) {{
    float tc = ({bound} - o) / d;
    if (d > 0.0) {{
      {leave if keep_below else enter}
    }} else {{
      {enter if keep_below else leave}
    }}
  }} else if (o {">" if keep_below else "<"} {bound}) {{
    t1 = t0 - 1.0;
  }}
}}
"""


def _interval(rays, t0, t1, axis, bound, keep_below):
    """numpy of ``_interval_glsl``: [t0, t1] of each ray cut to where p[axis] <= bound (keep_below) or >= bound."""
    o, d = rays.o[..., axis], rays.dirn[..., axis]
    big = np.abs(d) > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = (bound - o) / np.where(big, d, 1.0)
    enters = d < 0 if keep_below else d > 0
    leaves = d > 0 if keep_below else d < 0
    t0 = np.where(big & enters, np.maximum(t0, tc), t0)
    t1 = np.where(big & leaves, np.minimum(t1, tc), t1)
    t1 = np.where(~big & ((o > bound) if keep_below else (o < bound)), t0 - 1.0, t1)
    return t0, t1


def _visible_glsl(name, hole):
    """GLSL of the hook <name>_visible: samples outside the sphere ``hole`` (a vec4 uniform: centre, radius)."""
    return f"""
bool {name}_visible(FabRay ray, vec3 p, float t, int label)
{{
  vec3 d = p - {hole}.xyz;
  return dot(d, d) >= {hole}.w * {hole}.w;
}}
"""


def _outside_hole(item, plain, rays, ii, p, t, label):
    """numpy of ``_visible_glsl``: samples outside the sphere plain["hole"] (centre xyz, radius w)."""
    h = np.asarray(plain["hole"], np.float64)
    return np.sum((p - h[:3]) ** 2, axis=-1) >= h[3] ** 2


# ---------------------------------------------------------------------------------------------- CUTTER
CUTTER_GLSL = """
int cutter_n = 0;

void cutter_composited(FabSample s, float a, vec4 acc, FabRay ray)
{
  cutter_n += 1;
}

void cutter_end(FabRay ray, inout vec4 acc, inout float depth)
{
  acc.rgb = mix(acc.rgb, acc.bgr, 0.3) / (1.0 + 0.01 * float(cutter_n));
}
"""


def _cutter_begin(item, plain, settings, rays):
    return {"n": np.zeros(rays.t0.shape)}


def _cutter_composited(state, s, a, acc):
    np.add.at(state["n"], s.pixel, 1.0)


def _cutter_end(state, rays, acc, depth):
    rgb = acc[..., :3].copy()
    acc[..., :3] = (rgb * 0.7 + rgb[..., ::-1] * 0.3) / (1.0 + 0.01 * state["n"])[..., None]
    return {}


CUTTER = _ray_chain_effect(
    "cutter", "USE_TEST_CUTTER", ("cut", "u_cut", 0, True), "u_hole", CUTTER_GLSL,
    reference_begin=_cutter_begin, reference_composited=_cutter_composited, reference_end=_cutter_end)


# ------------------------------------------------------------------------------------------------ SLAB
SLAB_GLSL = """
float slab_a = 0.0;

void slab_composited(FabSample s, float a, vec4 acc, FabRay ray)
{
  slab_a += a;
}

void slab_end(FabRay ray, inout vec4 acc, inout float depth)
{
  acc.rgb = acc.rgb / (1.0 + 0.05 * slab_a) + vec3(0.02, 0.0, 0.04) * acc.a;
}
"""


def _slab_begin(item, plain, settings, rays):
    return {"a": np.zeros(rays.t0.shape)}


def _slab_composited(state, s, a, acc):
    np.add.at(state["a"], s.pixel, a)


def _slab_end(state, rays, acc, depth):
    A = acc[..., 3].copy()
    acc[..., :3] = acc[..., :3] / (1.0 + 0.05 * state["a"])[..., None] + np.array([0.02, 0.0, 0.04]) * A[..., None]
    return {}


SLAB = _ray_chain_effect(
    "slab", "USE_TEST_SLAB", ("floor", "u_slab", 1, False), "u_slab_hole", SLAB_GLSL,
    reference_begin=_slab_begin, reference_composited=_slab_composited, reference_end=_slab_end)


# ----------------------------------------------------------------------------------------------- PAPER
PAPER_GLSL = """
vec4 paper_background(vec2 px, vec4 bg)
{
  float n = 0.75 + 0.25 * sin(px.x * 0.37) * cos(px.y * 0.23);
  return bg * (1.0 - u_paper.w) + vec4(u_paper.rgb * n, 1.0) * u_paper.w;
}
"""


def _paper_ref(plain, bg, view):
    H, W = bg.shape[:2]
    X, Y = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    n = 0.75 + 0.25 * np.sin(X * 0.37) * np.cos(Y * 0.23)
    p = np.asarray(plain["paper"], np.float64)
    paper = np.concatenate([p[:3] * n[..., None], np.ones((H, W, 1))], axis=-1)
    return bg * (1.0 - p[3]) + paper * p[3]


PAPER = _module(
    "paper", SCOPE="scene", HOOKS={"background": "paper_background"}, BACKGROUND_GLSL=PAPER_GLSL,
    BACKGROUND_PUSH=[("VEC4", "u_paper")],
    bind_background=lambda shader, plain, view: shader.uniform_float("u_paper", tuple(plain["paper"])),
    reference_background=_paper_ref)


# ------------------------------------------------------------------------------------------------ GAIN
GAIN_SRC = """
void main()
{
  vec4 C = texelFetch(u_color, ivec2(gl_FragCoord.xy), 0);
  out_color = vec4(C.rgb * u_gain.x + u_gain.y * C.a, C.a);
}
"""


FAB = None  # the installed package (set by the tests before rendering)


def _gain_gpu(frame, plain):
    gu = FAB.addon.render.gpu_util
    sh = gu.pass_shader("test_gain", GAIN_SRC, [("FLOAT_2D", "u_color")], [("VEC4", "out_color")],
                        push=[("VEC2", "u_gain")])
    W, H = frame.size
    out = gu.new_target(W, H, "RGBA32F")
    gu.draw_pass(sh, (out,), samplers={"u_color": frame.color}, uniforms={"u_gain": tuple(plain["gain"])})
    frame.color = out


def _gain_ref(frame, plain):
    g, b = plain["gain"]
    C = frame.color.copy()
    C[..., :3] = C[..., :3] * g + b * C[..., 3:4]
    frame.color = C


GAIN = _module("gain", SCOPE="scene", POST=True, post_gpu=_gain_gpu, post_reference=_gain_ref)

ALL = (TINT, CUTTER, SLAB, PAPER, GAIN)


def build(fab):
    """Make the test effects instances of the installed package's Effect (once per package); returns ALL."""
    global FAB, TINT, CUTTER, SLAB, PAPER, GAIN, ALL
    if FAB is not fab or not isinstance(TINT, fab.addon.render.effect.Effect):
        FAB = fab
        make = fab.addon.render.effect.make
        made = [s if isinstance(s, fab.addon.render.effect.Effect) else make(s.name, **s.attrs) for s in ALL]
        TINT, CUTTER, SLAB, PAPER, GAIN = made
        ALL = tuple(made)
    return ALL
