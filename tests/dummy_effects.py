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
    m = types.ModuleType(f"fabrica_test_{name}")
    m.NAME = name
    for k, v in attrs.items():
        setattr(m, k, v)
    return m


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
    defines=lambda plain: {"USE_TEST_TINT": "1"}, bind=_tint_bind, reference_shade=_tint_ref)


# ---------------------------------------------------------------------------------------------- CUTTER
CUTTER_GLSL = """
int cutter_n = 0;

void cutter_interval(FabRay ray, inout float t0, inout float t1)
{
  /* keep the part of the ray with p.x <= u_cut.x (index space) */
  float ox = ray.o.x, dx = ray.dir.x;
  if (abs(dx) > 1e-12) {
    float tc = (u_cut.x - ox) / dx;
    if (dx > 0.0) {
      t1 = min(t1, tc);
    } else {
      t0 = max(t0, tc);
    }
  } else if (ox > u_cut.x) {
    t1 = t0 - 1.0;
  }
}

bool cutter_visible(FabRay ray, vec3 p, float t, int label)
{
  vec3 d = p - u_hole.xyz;
  return dot(d, d) >= u_hole.w * u_hole.w;
}

void cutter_composited(FabSample s, float a, vec4 acc, FabRay ray)
{
  cutter_n += 1;
}

void cutter_end(FabRay ray, inout vec4 acc, inout float depth)
{
  acc.rgb = mix(acc.rgb, acc.bgr, 0.3) / (1.0 + 0.01 * float(cutter_n));
}
"""


def _cutter_bind(shader, item, plain, view):
    shader.uniform_float("u_cut", (float(plain["cut"]), 0.0, 0.0, 0.0))
    shader.uniform_float("u_hole", tuple(float(x) for x in plain["hole"]))


def _cutter_interval(item, plain, rays, t0, t1):
    cut = float(plain["cut"])
    ox, dx = rays.o[..., 0], rays.dirn[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = (cut - ox) / np.where(np.abs(dx) > 1e-12, dx, 1.0)
    t0 = np.where((np.abs(dx) > 1e-12) & (dx < 0), np.maximum(t0, tc), t0)
    t1 = np.where((np.abs(dx) > 1e-12) & (dx > 0), np.minimum(t1, tc), t1)
    t1 = np.where((np.abs(dx) <= 1e-12) & (ox > cut), t0 - 1.0, t1)
    return t0, t1


def _cutter_visible(item, plain, rays, ii, p, t, label):
    h = np.asarray(plain["hole"], np.float64)
    return np.sum((p - h[:3]) ** 2, axis=-1) >= h[3] ** 2


def _cutter_begin(item, plain, settings, rays):
    return {"n": np.zeros(rays.t0.shape)}


def _cutter_composited(state, s, a, acc):
    np.add.at(state["n"], s.pixel, 1.0)


def _cutter_end(state, rays, acc, depth):
    rgb = acc[..., :3].copy()
    acc[..., :3] = (rgb * 0.7 + rgb[..., ::-1] * 0.3) / (1.0 + 0.01 * state["n"])[..., None]
    return {}


CUTTER = _module(
    "cutter", SCOPE="volume", DEFINE="USE_TEST_CUTTER", MODES=MODES_ALL,
    HOOKS={"interval": "cutter_interval", "visible": "cutter_visible", "composited": "cutter_composited",
           "end": "cutter_end"},
    PUSH=[("VEC4", "u_cut"), ("VEC4", "u_hole")], GLSL=CUTTER_GLSL,
    defines=lambda plain: {"USE_TEST_CUTTER": "1"}, bind=_cutter_bind, reference_interval=_cutter_interval,
    reference_visible=_cutter_visible, reference_begin=_cutter_begin, reference_composited=_cutter_composited,
    reference_end=_cutter_end)


# ------------------------------------------------------------------------------------------------ SLAB
SLAB_GLSL = """
float slab_a = 0.0;

void slab_interval(FabRay ray, inout float t0, inout float t1)
{
  /* keep the part of the ray with p.y >= u_slab.x (index space) */
  float oy = ray.o.y, dy = ray.dir.y;
  if (abs(dy) > 1e-12) {
    float tc = (u_slab.x - oy) / dy;
    if (dy > 0.0) {
      t0 = max(t0, tc);
    } else {
      t1 = min(t1, tc);
    }
  } else if (oy < u_slab.x) {
    t1 = t0 - 1.0;
  }
}

bool slab_visible(FabRay ray, vec3 p, float t, int label)
{
  vec3 d = p - u_slab_hole.xyz;
  return dot(d, d) >= u_slab_hole.w * u_slab_hole.w;
}

void slab_composited(FabSample s, float a, vec4 acc, FabRay ray)
{
  slab_a += a;
}

void slab_end(FabRay ray, inout vec4 acc, inout float depth)
{
  acc.rgb = acc.rgb / (1.0 + 0.05 * slab_a) + vec3(0.02, 0.0, 0.04) * acc.a;
}
"""


def _slab_bind(shader, item, plain, view):
    shader.uniform_float("u_slab", (float(plain["floor"]), 0.0, 0.0, 0.0))
    shader.uniform_float("u_slab_hole", tuple(float(x) for x in plain["hole"]))


def _slab_interval(item, plain, rays, t0, t1):
    fl = float(plain["floor"])
    oy, dy = rays.o[..., 1], rays.dirn[..., 1]
    big = np.abs(dy) > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        tc = (fl - oy) / np.where(big, dy, 1.0)
    t0 = np.where(big & (dy > 0), np.maximum(t0, tc), t0)
    t1 = np.where(big & (dy < 0), np.minimum(t1, tc), t1)
    t1 = np.where(~big & (oy < fl), t0 - 1.0, t1)
    return t0, t1


def _slab_visible(item, plain, rays, ii, p, t, label):
    h = np.asarray(plain["hole"], np.float64)
    return np.sum((p - h[:3]) ** 2, axis=-1) >= h[3] ** 2


def _slab_begin(item, plain, settings, rays):
    return {"a": np.zeros(rays.t0.shape)}


def _slab_composited(state, s, a, acc):
    np.add.at(state["a"], s.pixel, a)


def _slab_end(state, rays, acc, depth):
    A = acc[..., 3].copy()
    acc[..., :3] = acc[..., :3] / (1.0 + 0.05 * state["a"])[..., None] + np.array([0.02, 0.0, 0.04]) * A[..., None]
    return {}


SLAB = _module(
    "slab", SCOPE="volume", DEFINE="USE_TEST_SLAB", MODES=MODES_ALL,
    HOOKS={"interval": "slab_interval", "visible": "slab_visible", "composited": "slab_composited",
           "end": "slab_end"},
    PUSH=[("VEC4", "u_slab"), ("VEC4", "u_slab_hole")], GLSL=SLAB_GLSL,
    defines=lambda plain: {"USE_TEST_SLAB": "1"}, bind=_slab_bind, reference_interval=_slab_interval,
    reference_visible=_slab_visible, reference_begin=_slab_begin, reference_composited=_slab_composited,
    reference_end=_slab_end)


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


GAIN = _module("gain", SCOPE="scene", post_gpu=_gain_gpu, post_reference=_gain_ref)

ALL = (TINT, CUTTER, SLAB, PAPER, GAIN)
