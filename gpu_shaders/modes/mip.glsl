// Render mode MIP: the maximum density along the ray (the mode interface: modes/dvr.glsl's header).
#include "modes/maximum.glsl"

bool fab_mode_sample(inout FabModeState s, FabRay ray, vec3 p, float t, int k, int label, float v)
{
  if (v > s.m) {
    s.m = v;
    s.tm = t;
  }
  return false;
}
