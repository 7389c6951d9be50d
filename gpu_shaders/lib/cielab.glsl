/* CIELab in the scene's working colour space (addon/colour.py; docs/numerics.md).
 *
 * Needs the defines of colour.glsl_defines(space) (GPUShaderCreateInfo.define(name, value)):
 *   FAB_LAB_RGB_TO_XYZN  mat3  RGB -> XYZ / reference white (the white is the space's own: RGB (1,1,1))
 *   FAB_LAB_XYZN_TO_RGB  mat3  its inverse
 *   FAB_LAB_WHITE        vec3  the reference white XYZ (not needed by the functions below)
 * Input RGB is scene linear (never view-transformed). Same formulas as colour.rgb_to_lab / lab_to_rgb:
 * g(t) = f(t) - 4/29, cube root above (6/29)^3, linear below (negative t too: pow never sees t <= 0), so
 * L = 116 g(Y/Yn) has no 116*4/29 - 16 cancellation near black. fab_lab_to_rgb clamps RGB >= 0.
 */
#ifndef FAB_LAB_RGB_TO_XYZN
#error "cielab.glsl needs the defines from addon/colour.py glsl_defines(space)"
#endif

const float FAB_LAB_T0 = 0.00885645168;   /* (6/29)^3 */
const float FAB_LAB_LIN = 7.78703704;     /* 1 / (3 (6/29)^2) */
const float FAB_LAB_G0 = 0.0689655172;    /* 6/29 - 4/29 */
const float FAB_LAB_4_29 = 0.137931034;   /* 4/29 */

float fab_lab_g(float t)
{
  return (t > FAB_LAB_T0) ? pow(max(t, FAB_LAB_T0), 1.0 / 3.0) - FAB_LAB_4_29 : t * FAB_LAB_LIN;
}

float fab_lab_g_inv(float g)
{
  float u = g + FAB_LAB_4_29;
  return (g > FAB_LAB_G0) ? u * u * u : g / FAB_LAB_LIN;
}

vec3 fab_rgb_to_lab(vec3 rgb)
{
  vec3 t = FAB_LAB_RGB_TO_XYZN * rgb;
  vec3 g = vec3(fab_lab_g(t.x), fab_lab_g(t.y), fab_lab_g(t.z));
  return vec3(116.0 * g.y, 500.0 * (g.x - g.y), 200.0 * (g.y - g.z));
}

vec3 fab_lab_to_rgb(vec3 lab)
{
  float gy = lab.x / 116.0;
  vec3 g = vec3(gy + lab.y / 500.0, gy, gy - lab.z / 200.0);
  vec3 t = vec3(fab_lab_g_inv(g.x), fab_lab_g_inv(g.y), fab_lab_g_inv(g.z));
  return max(FAB_LAB_XYZN_TO_RGB * t, vec3(0.0));
}
