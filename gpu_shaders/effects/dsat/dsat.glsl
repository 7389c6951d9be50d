/* DSAT volumetric ambient occlusion (thesis 5.3; Python side and numpy reference: addon/effects/dsat/).
 * Shade hook dsat_shade, compiled only into variants with USE_DSAT. Per-sample variant: u_dsat is the exclusive
 * uint32 SAT of the quantised densities (R32UI, (n+1) texels per axis); u_dsat_inv_levels = 1 / (2^bits - 1)
 * maps a box mean back to the normalised density that fab_classify() takes (the same TF window/LUT as the ray
 * caster). Box sums are exact: the bit depth is chosen on the Python side for the largest box queried.
 * Occlusion-volume variant (DSAT_OCC_VOLUME): occ was computed at grid points (every r-th voxel centre) by
 * dsat_occ.comp.glsl. With precomputed gradients it is read from the gradient texture's w (s.gw; at r > 1 the grid
 * is first interpolated at every voxel by dsat_upsample.comp.glsl); without them, or for a coarse grid of a volume
 * above 256^3 (DSAT_OWN_GRID), from its own R16F grid u_dsat_occ. */
#ifndef DSAT_OCC_VOLUME
#include "lib/sat.glsl"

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
#endif

vec3 dsat_shade(vec3 col, FabSample s, FabRay ray)
{
#ifndef DSAT_ALL_SAMPLES
  if (!(s.tf.a > u_dsat_min_opacity)) { /* the sample's TF opacity */
    return col;
  }
#endif
#if defined(DSAT_OCC_VOLUME) && defined(USE_GRADIENT_TEX) && !defined(DSAT_OWN_GRID)
  /* occ at the voxel centres (step 1: eq. 5.13; a coarse grid: upsampled by dsat_upsample.comp.glsl), interpolated
   * with the gradient: no fetch of its own */
  float occ = s.gw;
#elif defined(DSAT_OCC_VOLUME)
  /* its own R16F grid (points every r voxels; r = 1 without the gradient texture; DSAT_OWN_GRID: a coarse grid
   * of a volume above 256^3 beside the gradient texture, not upsampled into its w): uv = p * scale + offset */
  float occ = texture(u_dsat_occ, s.p * u_dsat_grid_scale.xyz + u_dsat_grid_offset.xyz).r;
#else
  ivec3 c = ivec3(floor(s.p)) + 1; /* split corner: octants [c - s, c) and [c, c + s) per axis */
  int h = u_dsat_half;
#  ifdef DSAT_ONE_BOX
  float occ = sqrt(dsat_box_opacity(c - h, c + h));
#  else
  /* The 8 octants share one 3x3x3 lattice of corners (clamped to the table): 27 fetches, not 64. */
  ivec3 n = textureSize(u_dsat, 0) - 1;
  ivec3 g[3] = ivec3[3](clamp(c - h, ivec3(0), n), clamp(c, ivec3(0), n), clamp(c + h, ivec3(0), n));
  uint S[27];
  for (int k = 0; k < 3; k++) {
    for (int j = 0; j < 3; j++) {
      for (int i = 0; i < 3; i++) {
        S[i + 3 * j + 9 * k] = texelFetch(u_dsat, ivec3(g[i].x, g[j].y, g[k].z), 0).r;
      }
    }
  }
  float sum = 0.0;
  for (int o = 0; o < 8; o++) {
    int bx = o & 1, by = (o >> 1) & 1, bz = (o >> 2) & 1;
    ivec3 ext = ivec3(g[bx + 1].x - g[bx].x, g[by + 1].y - g[by].y, g[bz + 1].z - g[bz].z);
    int cnt = ext.x * ext.y * ext.z;
    if (cnt > 0) {
      int i0 = bx + 3 * by + 9 * bz;
      /* inclusion-exclusion over the octant's 8 lattice corners; uint arithmetic wraps mod 2^32 (exact) */
      uint box = S[i0 + 13] - S[i0 + 12] - S[i0 + 10] - S[i0 + 4] + S[i0 + 9] + S[i0 + 3] + S[i0 + 1] - S[i0];
      sum += fab_classify(float(box) / float(cnt) * u_dsat_inv_levels).a;
    }
  }
  float occ = sqrt(sum / 8.0); /* (5.13) */
#  endif
#endif
  float dark = smoothstep(u_dsat_min_dark, 0.99, occ); /* (5.14) */
  return max(col - dark * u_dsat_color, vec3(0.0));     /* (5.15) */
}
