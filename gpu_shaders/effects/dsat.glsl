/* DSAT volumetric ambient occlusion (thesis 5.3; Python side and numpy reference: addon/effects/dsat.py).
 * Compiled only into variants with USE_DSAT. u_dsat: exclusive uint32 SAT of the quantised densities
 * (R32UI, (n+1) texels per axis); u_dsat_inv_levels = 1 / (2^bits - 1) maps a box mean back to the
 * normalised density that fab_classify() takes (the same TF window/LUT as the ray caster).
 * Box sums are exact: the bit depth is chosen on the Python side for the largest box queried. */
#include "sat.glsl"

/* TF opacity of the mean density of the box [lo, hi) (x, y, z texels; clamped to the volume); empty -> 0. */
float dsat_box_opacity(ivec3 lo, ivec3 hi)
{
  int n;
  uint s = sat3_box_n(u_dsat, lo, hi, n);
  if (n <= 0) {
    return 0.0;
  }
  return fab_classify(float(s) / float(n) * u_dsat_inv_levels).a;
}

vec3 dsat_shade(vec3 col, vec3 p)
{
#ifndef DSAT_ALL_SAMPLES
  if (!(fab_classify(fab_density(p)).a > u_dsat_min_opacity)) {
    return col;
  }
#endif
  ivec3 v = ivec3(floor(p + 0.5));
  int s = u_dsat_half;
#ifdef DSAT_ONE_BOX
  float occ = sqrt(dsat_box_opacity(v - s, v + s + 1));
#else
  float sum = 0.0;
  for (int i = 0; i < 8; i++) {
    ivec3 b = ivec3(i & 1, (i >> 1) & 1, (i >> 2) & 1); /* 0: [v - s, v + 1), 1: [v, v + s + 1) */
    sum += dsat_box_opacity(v - s * (1 - b), v + 1 + s * b);
  }
  float occ = sqrt(sum / 8.0); /* (5.13) */
#endif
  float dark = smoothstep(u_dsat_min_dark, 0.99, occ); /* (5.14) */
  return max(col - dark * u_dsat_color, vec3(0.0));     /* (5.15) */
}

#define FAB_HOOK_SHADE(col, p, t, grad) col = dsat_shade(col, p)
