// What MIP and LMIP (modes/mip.glsl, modes/lmip.glsl) share: the state (the largest raw density so far and its ray
// parameter) and everything but the per-sample rule; each of them defines only fab_mode_sample.
#include "modes/projection.glsl"

struct FabModeState {
  float m;   // the maximum raw density so far (-1: no sample yet)
  float tm;  // its ray parameter
};

void fab_mode_init(inout FabModeState s)
{
  s.m = -1.0;
  s.tm = 0.0;
}

void fab_mode_finish(FabModeState s, FabRay ray, out vec4 acc, out float depth)
{
  fab_projection_finish(s.m, s.m > -0.5, s.tm, ray, acc, depth);
}

bool fab_mode_pick(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out float t)
{
  t = s.tm;
  return fab_projection_pick(ray, acc, t, p);
}

bool fab_mode_normal_sample(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out vec3 g)
{
  return fab_projection_normal(ray, acc, s.tm, p, g);
}
