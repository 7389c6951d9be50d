// Render mode LMIP (Sato 1998): the first local maximum above the threshold u_mode.p0.x (raw density) stops the
// ray; else the global maximum (the mode interface: modes/dvr.glsl's header).
#include "modes/maximum.glsl"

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
