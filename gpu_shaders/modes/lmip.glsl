// Render mode LMIP (Sato 1998): the first local maximum above the threshold u_mode.p0.x (raw density) stops the
// ray; else the global maximum (the mode interface: modes/dvr.glsl's header).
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

bool fab_mode_sample(inout FabModeState s, FabRay ray, vec3 p, float t, int k, int label, float v)
{
  bool is_new = v > s.m;
  if (!is_new && s.m >= u_mode.p0.x && v < s.m) {
    return true;  // the first local maximum above the threshold
  }
  if (is_new) {
    s.m = v;
    s.tm = t;
  }
  return false;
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
