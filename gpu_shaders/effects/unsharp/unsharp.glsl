/* Volumetric unsharp masking (thesis ch. 4; Python side, the numpy reference and the conventions:
 * addon/effects/unsharp/, docs/unsharp.md). Shade hook unsharp_shade, compiled only into variants with
 * USE_UNSHARP; CIELab in the scene's working colour space (the FAB_LAB_* defines of colour.glsl_defines).
 *
 *   UNSHARP_LIGHTEN     eq. 4.4: smoothed signal = L of the Phong colour of the level-k average density
 *   UNSHARP_DARKEN      eq. 4.5: smoothed signal = L of the unshaded TF colour of the average density
 *   (both)              eq. 4.6: 0.5 (RGB(U) + RGB(D))
 *   UNSHARP_HARMONIZE   4.2.3: where the sample is denser than its neighbourhood by more than the threshold (in
 *                       TF-window units), its hue turns to the complement (a, b) -> (-a, -b) (smoothly over one
 *                       threshold), then eq. 4.4 emphasises it
 *   UNSHARP_TWO_LEVELS  the darkening reads its own level (u_unsharp_lv1); else both read u_unsharp_lv0
 *   UNSHARP_EXACT       instead of the levels, the exact sliding k^3 box mean (hierarchy.sliding_box_mean) from
 *                       the uint32 SAT of the 16-bit density u_unsharp_sat: 64 fetches per level (the report's
 *                       ground truth on the GPU, docs/unsharp.md)
 *
 * u_unsharp_lv0/1: R16F levels of the normalised density, read with texture() at uv = (p + 0.5) * scale
 * (hierarchy.uv_scale: texel centres at the block centres). u_unsharp_l = (uv scale of lv0, gamma lighten),
 * u_unsharp_d = (uv scale of the darkening level, gamma darken), u_unsharp_p = (air factor, harmonize threshold,
 * k of lv0, k of the darkening level).
 */
#include "lib/cielab.glsl"
#ifdef UNSHARP_EXACT
#include "lib/sat.glsl"

/* The exact sliding k^3 box mean at p: box means B(a) of the boxes a .. a+k-1 per axis (clamped to the volume)
 * sit at a + (k-1)/2; trilinear between the 8 around p (clamped to [0, n-1], as hierarchy.sliding_box_mean) */
float unsharp_box_mean(vec3 p, float kf)
{
  int k = int(kf + 0.5);
  ivec3 n = ivec3(u_dims);
  vec3 t = clamp(p, vec3(0.0), vec3(n - 1)) - 0.5 * float(k - 1);
  vec3 f = floor(t);
  vec3 w = t - f;
  ivec3 a0 = ivec3(f);
  ivec3 a1 = min(a0 + 1, n - 1);
  float m[8];
  for (int i = 0; i < 8; i++) {
    ivec3 c = ivec3((i & 1) != 0 ? a1.x : a0.x, (i & 2) != 0 ? a1.y : a0.y, (i & 4) != 0 ? a1.z : a0.z);
    int cnt;
    uint sum = sat3_box_n(u_unsharp_sat, c, c + k, cnt);
    m[i] = float(sum) / float(cnt);
  }
  float x00 = mix(m[0], m[1], w.x), x10 = mix(m[2], m[3], w.x), x01 = mix(m[4], m[5], w.x), x11 = mix(m[6], m[7], w.x);
  return mix(mix(x00, x10, w.y), mix(x01, x11, w.y), w.z) * (1.0 / 65535.0);
}
#endif

/* eq. 4.4 divides by L: at or below this (Y < 1.1e-6 of white) a sample is black and left as it is */
#define UNSHARP_L_MIN 1e-3

/* TF colour of a level's average density, with the sample's label colour mixed in like the core does for the
 * sample (a structure drawn in its own colour is compared with its own colour) */
vec4 unsharp_classify(float v, FabSample s)
{
  vec4 c = fab_classify(v);
#ifdef USE_LABEL_COLOR
  vec4 lc = fab_label_row(s.label, LABEL_ROW_COLOR);
  c.rgb = mix(c.rgb, lc.rgb, lc.w);
#endif
  return c;
}

/* Lab works here in g-space: L = 116 gy, a = 500 (gx - gy), b = 200 (gy - gz) with g = f - 4/29 of X/Xn, Y/Yn,
 * Z/Zn (cielab.glsl), so k * [L, a, b] is k * g and (L, -a, -b) is (2 gy - gx, gy, 2 gy - gz): a luminance alone
 * costs one cube root, and eqs. 4.4 / 4.5 scale g. */
float unsharp_gy(vec3 rgb)
{
  return fab_lab_g((FAB_LAB_RGB_TO_XYZN * rgb).y);
}

/* RGB of g-space values, brought into the gamut at constant luminance: a negative component is removed by mixing,
 * in linear RGB, towards the grey of the same L (Y is linear in RGB, so L stays); no hue turns by clamping */
vec3 unsharp_rgb(vec3 g)
{
  vec3 rgb = FAB_LAB_XYZN_TO_RGB * vec3(fab_lab_g_inv(g.x), fab_lab_g_inv(g.y), fab_lab_g_inv(g.z));
  float m = min(rgb.r, min(rgb.g, rgb.b));
  if (m < 0.0) {
    float grey = fab_lab_g_inv(g.y); /* the grey (grey, grey, grey) with this L: Y / Yn = grey */
    rgb = vec3(grey) + (grey / (grey - m)) * (rgb - vec3(grey));
  }
  return max(rgb, vec3(0.0));
}

/* the unsharped luminance (eq. 4.1 on L) over L: the factor k of eq. 4.3, with L' kept in [0, max(L, 100)];
 * exactly 1 where L' = L (no division that a GPU may do as L * (1 / L)) */
float unsharp_factor(float L, float Ls, float gamma)
{
  float Lp = clamp(L + gamma * (L - Ls), 0.0, max(L, 100.0));
  return Lp == L ? 1.0 : Lp / L;
}

vec3 unsharp_shade(vec3 col, FabSample s, FabRay ray)
{
  float gy = unsharp_gy(col);
  float L = 116.0 * gy;
  if (!(L > UNSHARP_L_MIN)) {
    return col;
  }
#ifdef UNSHARP_EXACT
  float v0 = unsharp_box_mean(s.p, u_unsharp_p.z);
#else
  float v0 = texture(u_unsharp_lv0, (s.p + 0.5) * u_unsharp_l.xyz).r;
#endif
  vec4 c0 = unsharp_classify(v0, s);
  float kl = 1.0;
  float kd = 1.0;
  float w = 0.0;
#ifdef UNSHARP_LIGHTEN
  /* the Phong colour of the average (the sample's normal and light: s.light); TF opacity 0 at the average: its
   * colour means nothing, a darker one (air factor * L) stands in (4.2.1) */
  float Ll = c0.a > 0.0 ? 116.0 * unsharp_gy(c0.rgb * s.light.x + s.light.y) : u_unsharp_p.x * L;
  kl = unsharp_factor(L, Ll, u_unsharp_l.w);
#  ifdef UNSHARP_HARMONIZE
  float thr = max(u_unsharp_p.y, 1e-6);
  w = smoothstep(thr, 2.0 * thr, (s.v - v0) * u_tf.x);
#  endif
#endif
#ifdef UNSHARP_DARKEN
#  if defined(UNSHARP_TWO_LEVELS) && defined(UNSHARP_EXACT)
  vec4 cd = unsharp_classify(unsharp_box_mean(s.p, u_unsharp_p.w), s);
#  elif defined(UNSHARP_TWO_LEVELS)
  vec4 cd = unsharp_classify(texture(u_unsharp_lv1, (s.p + 0.5) * u_unsharp_d.xyz).r, s);
#  else
  vec4 cd = c0;
#  endif
  /* the unshaded TF colour of the average; TF opacity 0 there: an empty neighbourhood casts no shadow */
  float Ld = cd.a > 0.0 ? 116.0 * unsharp_gy(cd.rgb) : L;
  kd = unsharp_factor(L, Ld, u_unsharp_d.w);
#endif
  /* where the signal equals its smoothed version (k = 1) the Phong colour stays exactly as it was */
  if (kl == 1.0 && kd == 1.0 && w == 0.0) {
    return col;
  }
  vec3 t = FAB_LAB_RGB_TO_XYZN * col;
  vec3 g = vec3(fab_lab_g(t.x), gy, fab_lab_g(t.z));
  g.xz = gy + (g.xz - gy) * (1.0 - 2.0 * w); /* the harmonic colour (L, -a, -b) where w = 1 */
  vec3 u = (kl == 1.0 && w == 0.0) ? col : unsharp_rgb(kl * g);
#if defined(UNSHARP_LIGHTEN) && defined(UNSHARP_DARKEN)
  vec3 d = (kd == 1.0 && w == 0.0) ? col : unsharp_rgb(kd * g);
  return 0.5 * (u + d); /* (4.6) */
#elif defined(UNSHARP_DARKEN)
  return unsharp_rgb(kd * g);
#else
  return u;
#endif
}
