/* Illustrative finish, the post pass (thesis 7.2.4, eq. 7.1; numpy reference: addon/effects/finish/reference.py
 * post_reference). One fragment per pixel, one pass for both finishes.
 * C = u_color: the frame so far (the ray-cast colour map composited over the background, after earlier post
 * passes) -- eq. 7.1's "Phong".
 * FIN_SPHERES: F = u_front (the volumes before the background). Where the merged map u_normal = (structure id,
 *   packed normal) has both (>= 0): N = the unit view-space normal (rows u_fin_vn*: world -> camera), I = the
 *   unit view vector towards the eye, -(d0 + x dx + y dy) normalised (the camera-space ray at NDC (x, y)),
 *   uv = Blender's matcap_uv_compute(I, N), LS = the structure's sphere (layer u_sphere_of[id], 0 = default) at
 *   uv, bilinear, diffuse + specular; S = w F.rgb + (1 - w) F.a LS (premultiplied eq. 7.1 without the contour
 *   weight), else S = F.rgb. pre = C + (S - F.rgb, 0): the change of the volumes' colour carried into the frame.
 * FIN_CONTOURS: Sobel on u_lz = L / 100 of C's CIELab L (the working space's; luminance only: the thesis's
 *   answer to clutter; written by the FIN_PASS_L variant of this file), taps at +-s pixels (s = width / 2) read
 *   bilinearly with clamp-to-edge (FIN_TAPS_INTEGER: s whole, the same reads by texelFetch; FIN_TAPS_GATHER: s = 1,
 *   four textureGather, half the cost of eight fetches on llvmpipe):
 *     Gx = [T(s,-s) + 2 T(s,0) + T(s,s)] - [T(-s,-s) + 2 T(-s,0) + T(-s,s)], Gy likewise; g = |(Gx, Gy)| / 4
 *   (a step of dL gives g = dL / 100 across it); edge = clamp((g - t) / max(t, 1e-3), 0, 1) (full at 2 t).
 *   FIN_DEPTH: also on u_lz.y = ln of the Depth pass with its own threshold, edge = max of both. int = 1 - strength * edge
 *   (eq. 7.1's weight); out = int * pre + (1 - int) * (contour colour, 1) (black: eq. 7.1's product).
 * Push (128 bytes): u_fin_vn0..2 (xyz), u_fin_d0 = (d0, w), u_fin_dx = (dx, largest id of u_sphere_of),
 * u_fin_dy = (dy, 0), u_fin_contour = (t, s, strength, depth t), u_fin_contour_col = (rgb, 0). */

#include "lib/cielab.glsl"

#ifdef FIN_SPHERES
vec2 fin_matcap_uv(vec3 I, vec3 N)
{
  float a = 1.0 / (1.0 + I.z);
  float b = -I.x * I.y * a;
  vec3 b1 = vec3(1.0 - I.x * I.x * a, b, -I.x);
  vec3 b2 = vec3(b, 1.0 - I.y * I.y * a, -I.y);
  return vec2(dot(b1, N), dot(b2, N)) * 0.496 + 0.5;
}

int fin_sphere_layer(int id)
{
  if (id < 0 || id > int(u_fin_dx.w)) {
    return 0;
  }
  return int(texelFetch(u_sphere_of, ivec2(id & 255, id >> 8), 0).r + 0.5);
}

/* render/maps.py: octahedral, 12 bits each, packed as 4096 u + v */
vec3 fin_unpack_normal(float pn)
{
  vec2 q = vec2(floor(pn / 4096.0), pn - 4096.0 * floor(pn / 4096.0));
  vec2 e = q / 4095.0 * 2.0 - 1.0;
  vec3 n = vec3(e, 1.0 - abs(e.x) - abs(e.y));
  float t = max(-n.z, 0.0);
  n.xy += vec2(n.x >= 0.0 ? -t : t, n.y >= 0.0 ? -t : t);
  return normalize(n);
}
#endif

#ifdef FIN_CONTOURS
/* the taps of u_lz = (L / 100, ln depth) (pass FIN_PASS_L below), at +-s pixels */
#  ifdef FIN_TAPS_GATHER
/* s = 1: the 3 x 3 neighbourhood from four 2 x 2 gathers (clamp to edge); a gather at the texel corner (x, y)
 * returns (T(x-1, y), T(x, y), T(x, y-1), T(x-1, y-1)) */
vec2 fin_sobel_of(vec4 LL, vec4 LR, vec4 UL, vec4 UR)
{
  float a = LL.w, b = LL.z, cc = LR.z, d = LL.x, f = LR.y, g = UL.x, h = UL.y, k = UR.y;
  return vec2((cc + 2.0 * f + k) - (a + 2.0 * d + g), (g + 2.0 * h + k) - (a + 2.0 * b + cc));
}
#    define FIN_SOBEL(c) fin_sobel_of(textureGather(u_lz, g0, c), textureGather(u_lz, g0 + vec2(gt.x, 0.0), c), \
                                      textureGather(u_lz, g0 + vec2(0.0, gt.y), c), textureGather(u_lz, g0 + gt, c))
#  elif defined(FIN_TAPS_INTEGER)
/* s is a whole number of pixels: the bilinear read at a texel centre is that texel (texelFetch, clamped) */
vec2 fin_tap(vec2 d)
{
  ivec2 q = clamp(ivec2(gl_FragCoord.xy) + ivec2(d * u_fin_contour.y), ivec2(0), textureSize(u_lz, 0) - 1);
  return texelFetch(u_lz, q, 0).rg;
}
#  else
vec2 fin_tap(vec2 d)
{
  return texture(u_lz, (gl_FragCoord.xy + d * u_fin_contour.y) / vec2(textureSize(u_lz, 0))).rg;
}
#  endif
#  ifndef FIN_TAPS_GATHER
/* (Gx, Gy) of channel c */
vec2 fin_sobel(int c)
{
  float a = fin_tap(vec2(-1.0, -1.0))[c], b = fin_tap(vec2(0.0, -1.0))[c], cc = fin_tap(vec2(1.0, -1.0))[c];
  float d = fin_tap(vec2(-1.0, 0.0))[c], f = fin_tap(vec2(1.0, 0.0))[c];
  float g = fin_tap(vec2(-1.0, 1.0))[c], h = fin_tap(vec2(0.0, 1.0))[c], k = fin_tap(vec2(1.0, 1.0))[c];
  return vec2((cc + 2.0 * f + k) - (a + 2.0 * d + g), (g + 2.0 * h + k) - (a + 2.0 * b + cc));
}
#    define FIN_SOBEL(c) fin_sobel(c)
#  endif

float fin_ramp(float g, float t)
{
  return clamp((g - t) / max(t, 1e-3), 0.0, 1.0);
}
#endif

#ifdef FIN_PASS_L
/* the contour pass's input: L / 100 of the frame (and ln of the Depth pass with FIN_DEPTH) */
void main()
{
  ivec2 p = ivec2(gl_FragCoord.xy);
  float L = fab_rgb_to_lab(texelFetch(u_color, p, 0).rgb).x * 0.01;
#  ifdef FIN_DEPTH
  out_lz = vec2(L, log(max(texelFetch(u_depth, p, 0).r, 1e-30)));
#  else
  out_lz = L;
#  endif
}
#else
void main()
{
  ivec2 p = ivec2(gl_FragCoord.xy);
  vec4 C = texelFetch(u_color, p, 0);
  vec4 pre = C;
#ifdef FIN_SPHERES
  vec4 F = texelFetch(u_front, p, 0);
  vec2 m = texelFetch(u_normal, p, 0).rg;  /* the merged map: structure id, packed normal */
  if (m.x >= 0.0 && m.y >= 0.0) {
    vec3 n = fin_unpack_normal(m.y);
    vec3 N = normalize(vec3(dot(u_fin_vn0.xyz, n), dot(u_fin_vn1.xyz, n), dot(u_fin_vn2.xyz, n)));
    vec2 ndc = gl_FragCoord.xy / vec2(textureSize(u_color, 0)) * 2.0 - 1.0;
    vec3 I = -normalize(u_fin_d0.xyz + ndc.x * u_fin_dx.xyz + ndc.y * u_fin_dy.xyz);
    vec3 ls = texture(u_spheres, vec3(fin_matcap_uv(I, N), float(fin_sphere_layer(int(m.x + 0.5))))).rgb;
    vec3 S = u_fin_d0.w * F.rgb + (1.0 - u_fin_d0.w) * F.a * ls;
    pre.rgb += S - F.rgb;
  }
#endif
#ifdef FIN_CONTOURS
  vec2 gt = 1.0 / vec2(textureSize(u_lz, 0));
  vec2 g0 = (gl_FragCoord.xy - 0.5) * gt;  /* the texel corner below-left of this pixel's centre (gathers) */
  float edge = fin_ramp(0.25 * length(FIN_SOBEL(0)), u_fin_contour.x);
#  ifdef FIN_DEPTH
  edge = max(edge, fin_ramp(0.25 * length(FIN_SOBEL(1)), u_fin_contour.w));
#  endif
  float w = 1.0 - u_fin_contour.z * edge;
  pre = w * pre + (1.0 - w) * vec4(u_fin_contour_col.rgb, 1.0);
#endif
  out_color = pre;
}
#endif
