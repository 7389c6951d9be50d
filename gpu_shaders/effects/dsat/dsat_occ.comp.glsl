/* DSAT occlusion volume (thesis eq. 5.13 at voxel centres; Python side and the numpy reference:
 * addon/effects/dsat/). One invocation per grid point j (u_grid points per axis), at voxel v = u_step * j
 * (the last point per axis may lie beyond the volume by < u_step: its boxes are clamped); work groups of 8^3
 * points. A point whose brick no shaded sample can read from (u_needed: occupancy dilated by one brick) is
 * skipped (at u_step = 1 a whole group at once).
 * Octants around voxel v, per axis [v - s, v + 1) (bit 0) or [v, v + s + 1) (bit 1), clamped to the volume;
 * DSAT_ONE_BOX: the whole box [v - s, v + s + 1). Box sums from the exact uint32 table u_dsat ((n+1)^3 texels,
 * wrap-around arithmetic: exact while a box's true sum < 2^32, guaranteed by the bit depth). Opacity of a box =
 * the TF alpha of its mean density (the ray caster's window mapping and LUT, times the opacity scale, clamped).
 * Output: GRADIENT_W -- the w of the RGBA16F gradient texture (xyz kept); OWN_VOLUME -- an R16F volume. */

#include "lib/half.glsl"

float dsat_alpha(float vn)
{
  float x = clamp(vn * u_tf.x + u_tf.y, 0.0, 1.0);
  float a = texture(u_lut, vec2((x * (u_tf.w - 1.0) + 0.5) / u_tf.w, 0.5)).a;
  return clamp(a * u_tf.z, 0.0, 1.0);
}

uint dsat_fetch(ivec3 p)
{
  return texelFetch(u_dsat, p, 0).r;
}

/* Exact sum and count of the box [lo, hi) clamped to the volume. */
float dsat_box_alpha(ivec3 lo, ivec3 hi)
{
  lo = clamp(lo, ivec3(0), u_dims);
  hi = clamp(hi, lo, u_dims);
  int cnt = (hi.x - lo.x) * (hi.y - lo.y) * (hi.z - lo.z);
  if (cnt <= 0) {
    return 0.0;
  }
  uint s = dsat_fetch(hi) - dsat_fetch(ivec3(lo.x, hi.y, hi.z)) - dsat_fetch(ivec3(hi.x, lo.y, hi.z)) -
           dsat_fetch(ivec3(hi.x, hi.y, lo.z)) + dsat_fetch(ivec3(lo.x, lo.y, hi.z)) +
           dsat_fetch(ivec3(lo.x, hi.y, lo.z)) + dsat_fetch(ivec3(hi.x, lo.y, lo.z)) - dsat_fetch(lo);
  return dsat_alpha(float(s) / float(cnt) * u_inv_levels);
}

void main()
{
  ivec3 j = ivec3(gl_GlobalInvocationID);
  if (any(greaterThanEqual(j, u_grid))) {
    return;
  }
  ivec3 v = j * u_step;
  ivec3 b = clamp(v / 8, ivec3(0), textureSize(u_needed, 0) - 1);
  if (texelFetch(u_needed, b, 0).r < 0.5) {
    return;
  }
  int s = u_half;
#ifdef DSAT_ONE_BOX
  float occ = sqrt(dsat_box_alpha(v - s, v + s + 1));
#else
  /* the octants' corners: per axis v - s, v, v + 1, v + s + 1 (octants overlap at the voxel) */
  float sum = 0.0;
  for (int o = 0; o < 8; o++) {
    ivec3 bit = ivec3(o & 1, (o >> 1) & 1, (o >> 2) & 1);
    ivec3 lo = v - s * (1 - bit);
    ivec3 hi = v + 1 + s * bit;
    sum += dsat_box_alpha(lo, hi);
  }
  float occ = sqrt(sum / 8.0);
#endif
  occ = fab_round_half(occ); /* the half store is then exact (the reference rounds to nearest too) */
  fab_store_grid(j, occ);
}
