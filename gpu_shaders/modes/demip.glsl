// Render mode DeMIP (thesis eq. 6.1; + the colour sphere of eq. 6.2 with USE_COLOR_SPHERE): MIP brightened where
// the maximum's material is near; the depth is that of the first sample of the maximum's material (the mode
// interface: modes/dvr.glsl's header; the conventions: addon/render/modes.py).
#include "modes/projection.glsl"

struct FabModeState {
  float m;     // the maximum raw density so far (-1: no sample yet)
  float tm;    // its ray parameter
  float td;    // the stored first same-material sample's ray parameter
  vec3 pd;     // its position (index space)
  vec4 matd;   // its material (TF RGBA)
  float vd;    // its density
};

void fab_mode_init(inout FabModeState s)
{
  s.m = -1.0;
  s.tm = 0.0;
  s.td = -1.0;
  s.pd = vec3(0.0);
  s.matd = vec4(-1e6);
  s.vd = -1e6;
}

bool fab_mode_sample(inout FabModeState s, FabRay ray, vec3 p, float t, int k, int label, float v)
{
  bool is_new = v > s.m;
  if (is_new) {
    s.m = v;
    s.tm = t;
  }
  // The LUT lookup is needed only when the material can have changed: |mat(v) - mat(vd)| <= L |v - vd|
  // (u_mode.p1.w = L), so a new maximum within threshold / L of the stored density keeps the stored depth.
  if (is_new && (s.vd < -1e5 || abs(v - s.vd) * u_mode.p1.w > u_mode.p0.w)) {  // (the first sample: always)
    vec4 mat = fab_classify(v);
    vec4 dm = abs(mat - s.matd);
    if (max(max(dm.x, dm.y), max(dm.z, dm.w)) > u_mode.p0.w) {
      s.td = t;
      s.pd = p;
      s.matd = mat;
      s.vd = v;
    }
  }
  return false;
}

void fab_mode_finish(FabModeState s, FabRay ray, out vec4 acc, out float depth)
{
  if (!fab_projection_begin(s.m > -0.5, acc, depth)) {
    return;
  }
  float I = fab_mode_intensity(s.m);
  if (!(I > 0.0)) {
    return;
  }
  float dw = u_mode.p0.z;
  float dist = s.td * length(mat3(u_index_to_world) * ray.dir);
  float dn = clamp((dist - u_mode.p1.y) * u_mode.p1.z, 0.0, 1.0);
  float g = clamp(I * (1.0 - dw) + 2.0 * dw * (1.0 - dn), 0.0, 1.0);
  vec3 C = fab_mode_colour(g);
#ifdef USE_COLOR_SPHERE
  vec3 u = mat3(u_mode.sphere) * (s.pd - u_mode.centre.xyz);
  float ln = length(u);
  float sz = ln > 0.0 ? u.z / ln : 0.0;
  vec3 sc = mix(u_mode.back.rgb, u_mode.front.rgb, 0.5 * (sz + 1.0));
  float w = u_mode.p1.x;
  C = C * (1.0 - w) + sc * w;
#endif
  // faint maxima (I <= material threshold: depth still at the ray's first sample) stay MIP; eq. 6.1/6.2 fade
  // in over thr < I < 2 thr, so structures get no hard halo
  float k = u_mode.p0.w > 0.0 ? clamp(I / u_mode.p0.w - 1.0, 0.0, 1.0) : 1.0;
  vec3 Cm = fab_mode_colour(I);
  C = Cm + k * (C - Cm);
  acc = fab_mode_output(C);
  depth = s.td / ray.dlen;
}

bool fab_mode_pick(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out float t)
{
  t = s.td;
  return fab_projection_pick(ray, acc, t, p);
}

bool fab_mode_normal_sample(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out vec3 g)
{
  return fab_projection_normal(ray, acc, s.td, p, g);
}
