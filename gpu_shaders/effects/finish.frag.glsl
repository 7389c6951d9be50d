/* Illustrative finish, the post pass (thesis 7.2.4, eq. 7.1; numpy reference: addon/effects/finish.py
 * post_reference). One fragment per pixel, one pass for both finishes.
 * C = u_color: the frame so far (the ray-cast colour map composited over the background, after earlier post
 * passes) -- eq. 7.1's "Phong".
 * FIN_SPHERES: F = u_front (the volumes before the background). Where the merged map u_normal = (structure id,
 *   packed normal) has both (>= 0): N = the unit view-space normal (rows u_fin_vn*: world -> camera), I = the
 *   unit view vector towards the eye, -(d0 + x dx + y dy) normalised (the camera-space ray at NDC (x, y)),
 *   uv = Blender's matcap_uv_compute(I, N), LS = the structure's sphere (layer u_sphere_of[id], 0 = default) at
 *   uv, bilinear, diffuse + specular; S = w F.rgb + (1 - w) F.a LS (premultiplied eq. 7.1 without the contour
 *   weight), else S = F.rgb. pre = C + (S - F.rgb, 0): the change of the volumes' colour carried into the frame.
 * FIN_CONTOURS: Sobel on L / 100 of C's CIELab L (the working space's; luminance only: the thesis's answer to
 *   clutter), taps at +-s pixels (s = width / 2): the colour read bilinearly with clamp-to-edge and its L taken
 *   (FIN_TAPS_INTEGER: s whole, the same reads by texelFetch):
 *     Gx = [T(s,-s) + 2 T(s,0) + T(s,s)] - [T(-s,-s) + 2 T(-s,0) + T(-s,s)], Gy likewise; g = |(Gx, Gy)| / 4
 *   (a step of dL gives g = dL / 100 across it); edge = clamp((g - t) / max(t, 1e-3), 0, 1) (full at 2 t).
 *   FIN_DEPTH: also on ln of u_depth (read the same way, then ln) with its own threshold, edge = max of both. int = 1 - strength * edge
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
float fin_L(vec3 rgb)
{
  return fab_rgb_to_lab(rgb).x * 0.01;
}

#  ifdef FIN_TAPS_INTEGER
vec2 fin_tap(vec2 d)
{
  ivec2 q = clamp(ivec2(gl_FragCoord.xy) + ivec2(d * u_fin_contour.y), ivec2(0), textureSize(u_color, 0) - 1);
#    ifdef FIN_DEPTH
  return vec2(fin_L(texelFetch(u_color, q, 0).rgb), log(max(texelFetch(u_depth, q, 0).r, 1e-30)));
#    else
  return vec2(fin_L(texelFetch(u_color, q, 0).rgb), 0.0);
#    endif
}
#  else
vec2 fin_tap(vec2 d)
{
  vec2 uv = (gl_FragCoord.xy + d * u_fin_contour.y) / vec2(textureSize(u_color, 0));
#    ifdef FIN_DEPTH
  return vec2(fin_L(texture(u_color, uv).rgb), log(max(texture(u_depth, uv).r, 1e-30)));
#    else
  return vec2(fin_L(texture(u_color, uv).rgb), 0.0);
#    endif
}
#  endif

float fin_ramp(float g, float t)
{
  return clamp((g - t) / max(t, 1e-3), 0.0, 1.0);
}
#endif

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
  vec2 a = fin_tap(vec2(-1.0, -1.0)), b = fin_tap(vec2(0.0, -1.0)), c = fin_tap(vec2(1.0, -1.0));
  vec2 d = fin_tap(vec2(-1.0, 0.0)), f = fin_tap(vec2(1.0, 0.0));
  vec2 g = fin_tap(vec2(-1.0, 1.0)), h = fin_tap(vec2(0.0, 1.0)), k = fin_tap(vec2(1.0, 1.0));
  vec2 gx = (c + 2.0 * f + k) - (a + 2.0 * d + g);
  vec2 gy = (g + 2.0 * h + k) - (a + 2.0 * b + c);
  float edge = fin_ramp(0.25 * length(vec2(gx.x, gy.x)), u_fin_contour.x);
#  ifdef FIN_DEPTH
  edge = max(edge, fin_ramp(0.25 * length(vec2(gx.y, gy.y)), u_fin_contour.w));
#  endif
  float w = 1.0 - u_fin_contour.z * edge;
  pre = w * pre + (1.0 - w) * vec4(u_fin_contour_col.rgb, 1.0);
#endif
  out_color = pre;
}
