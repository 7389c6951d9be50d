// Render mode MIDA (Bruckner & Groeller 2009): maximum intensity difference accumulation; gamma = u_mode.p0.y
// blends DVR (-1) .. MIDA (0) .. MIP (+1) (the mode interface: modes/dvr.glsl's header).
#include "modes/projection.glsl"

struct FabModeState {
  float m;     // the maximum raw density so far (-1: no sample yet)
  float tm;    // its ray parameter
  float td;    // the ray parameter where acc.a first reached u_depth_opacity (-1: not yet)
  vec4 acc;    // premultiplied colour accumulated so far
  float imax;  // the running maximum intensity
};

void fab_mode_init(inout FabModeState s)
{
  s.m = -1.0;
  s.tm = 0.0;
  s.td = -1.0;
  s.acc = vec4(0.0);
  s.imax = 0.0;
}

bool fab_mode_sample(inout FabModeState s, FabRay ray, vec3 p, float t, int k, int label, float v)
{
  if (v > s.m) {
    s.m = v;
    s.tm = t;
  }
  vec4 c = fab_classify(v);
  float a = fab_opacity_correct(c.a, ray.oc);  // per reference length, like DVR
  float I = fab_mode_intensity(v);
  float gamma = u_mode.p0.y;
  float delta = max(I - s.imax, 0.0);
  float beta = 1.0 - delta * (1.0 + min(gamma, 0.0));
  float A = s.acc.a;
  s.acc.rgb = beta * s.acc.rgb + (1.0 - beta * A) * a * c.rgb;
  s.acc.a = beta * A + (1.0 - beta * A) * a;
  s.imax = max(s.imax, I);
  if (s.td < 0.0 && s.acc.a >= u_depth_opacity) {
    s.td = t;
  }
  return gamma <= -1.0 && s.acc.a > u_ert;  // early termination only as unshaded DVR
}

void fab_mode_finish(FabModeState s, FabRay ray, out vec4 acc, out float depth)
{
  if (!fab_projection_begin(s.m > -0.5, acc, depth)) {
    return;
  }
  float I = fab_mode_intensity(s.m);
  float gamma = u_mode.p0.y;
  acc = s.acc;
  if (gamma > 0.0) {
    vec4 mip = fab_mode_output(fab_mode_colour(I));
    acc = (1.0 - gamma) * acc + gamma * mip;
    if (s.td < 0.0 && mip.a > 0.0) {
      depth = s.tm / ray.dlen;
    }
  }
  if (s.td >= 0.0) {
    depth = s.td / ray.dlen;
  }
}

// The depth-pass crossing, else the maximum.
bool fab_mode_pick(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out float t)
{
  t = s.td >= 0.0 ? s.td : s.tm;
  return fab_projection_pick(ray, acc, t, p);
}

bool fab_mode_normal_sample(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out vec3 g)
{
  return fab_projection_normal(ray, acc, s.td >= 0.0 ? s.td : s.tm, p, g);
}
