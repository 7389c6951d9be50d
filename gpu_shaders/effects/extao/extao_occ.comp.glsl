/* Extinction ambient occlusion and shadow transmittance at grid points (addon/effects/extao/: the formulas,
 * gpu.fill_factor, and the numpy reference). One invocation per listed grid point j (u_points: the points a shaded
 * sample reads, shared.needed_points), at voxel v = u_step * j. u_ext: the exclusive uint32 SAT of the quantised
 * optical depth over the occupied bricks' bounding box (gpu.table_box; wrap-around sums exact: bits chosen for the
 * largest box).
 * Output: the shading factor F = (1 - k occ) (1 - ks (1 - T)) (u_strength = (k, ks)), rounded to half to nearest
 * (drivers may truncate): GRADIENT_W -- the w of the RGBA16F gradient texture (xyz kept); OWN_VOLUME -- R16F. */

#include "lib/half.glsl"

float ext_expm1(float y)
{
  return abs(y) < 1e-3 ? y * (1.0 + y * (0.5 + y / 6.0)) : exp(y) - 1.0;
}

/* The full-volume SAT at corner p: the table covers the box [u_box_lo, u_box_hi] (the occupied bricks' bounding box;
 * every voxel outside has optical depth 0), so the SAT at p is the table's at p clamped into the box (exact). */
uint ext_fetch(ivec3 p)
{
  return texelFetch(u_ext, clamp(p, u_box_lo, u_box_hi) - u_box_lo, 0).r;
}

/* Exact level sum over the box [lo, hi) clamped to the volume (wraps mod 2^32: exact below 2^32), and its count. */
uint ext_sum(ivec3 lo, ivec3 hi, out int cnt)
{
  lo = clamp(lo, ivec3(0), u_dims);
  hi = clamp(hi, lo, u_dims);
  cnt = (hi.x - lo.x) * (hi.y - lo.y) * (hi.z - lo.z);
  return ext_fetch(hi) - ext_fetch(ivec3(lo.x, hi.y, hi.z)) - ext_fetch(ivec3(hi.x, lo.y, hi.z)) -
         ext_fetch(ivec3(hi.x, hi.y, lo.z)) + ext_fetch(ivec3(lo.x, lo.y, hi.z)) +
         ext_fetch(ivec3(lo.x, hi.y, lo.z)) + ext_fetch(ivec3(hi.x, lo.y, lo.z)) - ext_fetch(lo);
}

/* Mean optical depth per reference length over the box [lo, hi) clamped to the volume; empty -> 0. */
float ext_mean(ivec3 lo, ivec3 hi)
{
  int cnt;
  uint s = ext_sum(lo, hi, cnt);
  return cnt > 0 ? float(s) / float(cnt) * u_inv_levels : 0.0;
}

void main()
{
  /* the listed grid points (u_points: x, y, z grid indices, u_list.x of them, u_list.y per row) */
  int idx = int(gl_GlobalInvocationID.y) * u_list.y + int(gl_GlobalInvocationID.x);
  if (idx >= u_list.x) {
    return;
  }
  ivec3 j = ivec3(texelFetch(u_points, ivec2(idx % u_list.y, idx / u_list.y), 0).xyz);
  ivec3 v = j * u_step;
  /* 8 voxel-centred octants (per axis [v - r, v + 1) or [v, v + r + 1)), each the nested shells of radii
   * u_radii: tau = sum of (the shell's level sum / its voxel count) x its depth (radius step) */
  float occ = 0.0;
  for (int o = 0; o < 8; o++) {
    ivec3 bit = ivec3(o & 1, (o >> 1) & 1, (o >> 2) & 1);
    uint prev_sum = 0u;
    int prev_cnt = 0;
    int prev_r = 0;
    float tau = 0.0;
    for (int k = 0; k < u_radii.w; k++) {
      int r = u_radii[k];
      int cnt;
      uint sm = ext_sum(v - r * (1 - bit), v + 1 + r * bit, cnt);
      int shell = cnt - prev_cnt;
      if (shell > 0) {
        tau += float(sm - prev_sum) / float(shell) * u_inv_levels * (float(r - prev_r) * u_ao_len);
      }
      prev_sum = sm;
      prev_cnt = cnt;
      prev_r = r;
    }
    occ += -ext_expm1(-tau);
  }
  occ *= 0.125;
  float T = 1.0;
#ifdef EXTAO_SHADOWS
  /* the near part (the cone narrower than a voxel): the central ray through the post-classified density, as the
   * ray caster classifies it, u_cone.z samples NEAR_STEP apart from 0.5 voxel out (midpoints) */
  vec3 p = vec3(v);
  vec3 l = u_light_idx.xyz;
  float tau = 0.0;
  vec3 inv_dims = 1.0 / vec3(u_dims);
  for (int s = 0; s < int(u_cone.z); s++) {
    vec3 x = p + (0.5 + (float(s) + 0.5) * NEAR_STEP) * l;
    float d = texture(u_density, (x + 0.5) * inv_dims).r;
    float xn = clamp(d * u_tf.x + u_tf.y, 0.0, 1.0);
    float a = texture(u_lut, vec2((xn * (u_tf.w - 1.0) + 0.5) / u_tf.w, 0.5)).a;
    a = clamp(a * u_tf.z, 0.0, 1.0);
    float ts = a < 1e-4 ? a * (1.0 + a * (0.5 + a / 3.0)) : -log(max(1.0 - a, 1e-30));
    tau += min(ts, TAU_MAX) * (NEAR_STEP * u_light_idx.w);
  }
  /* then the cone of boxes toward the light: box k covers [e, e + 2h] along the ray, h = max(1, e tan/(1 - tan)),
   * from the near part's end u_cone.w */
  float e = u_cone.w;
  for (int k = 0; k < MAX_BOXES; k++) {
    if (!(e < u_cone.y)) {
      break;
    }
    float h = min(H_MAX, max(1.0, e * u_cone.x));
    vec3 c = p + (e + h) * l;
    ivec3 lo = ivec3(floor(c - h + 0.5));
    ivec3 hi = ivec3(floor(c + h + 0.5));
    tau += ext_mean(lo, hi) * (2.0 * h * u_light_idx.w);
    e += 2.0 * h;
  }
  T = exp(-tau);
#endif
  float F = fab_round_half((1.0 - u_strength.x * occ) * (1.0 - u_strength.y * (1.0 - T)));
  fab_store_grid(j, F);
}
