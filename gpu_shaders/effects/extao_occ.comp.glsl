/* Extinction ambient occlusion and shadow transmittance at grid points (addon/effects/extao.py: the formulas,
 * occlusion_texture, and the numpy reference). One invocation per grid point j (u_grid per axis), at voxel
 * v = u_step * j; points whose brick no shaded sample reads (u_needed) are skipped. u_ext: the exclusive uint32
 * SAT of the quantised optical depth ((n+1)^3 texels; wrap-around sums exact: bits chosen for the largest box).
 * Output: the shading factor F = (1 - k occ) (1 - ks (1 - T)) (u_strength = (k, ks)), rounded to half to nearest
 * (drivers may truncate): GRADIENT_W -- the w of the RGBA16F gradient texture (xyz kept); OWN_VOLUME -- R16F. */

#include "lib/half.glsl"

float ext_expm1(float y)
{
  return abs(y) < 1e-3 ? y * (1.0 + y * (0.5 + y / 6.0)) : exp(y) - 1.0;
}

uint ext_fetch(ivec3 p)
{
  return texelFetch(u_ext, p, 0).r;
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

/* Exact integral of the level field (each voxel v constant over [v - 0.5, v + 0.5)^3) over the continuous box
 * [lo, hi] (voxel coordinates, clamped to the volume; outside is empty): the SAT is piecewise linear between its
 * texels along each axis, so per axis S(u1) - S(u0) = (S[i1] - S[i0]) + f1 (S[i1+1] - S[i1]) - f0 (S[i0+1] - S[i0])
 * (u = x + 0.5, i = floor(u), f = u - i). The tensor product over the three axes is 27 integer box sums, formed
 * from the 64 texels at i0, i0 + 1, i1, i1 + 1 per axis by uint differences (each an exact box sum, wrap-around
 * included), weighted in float. */
float ext_box_cont(vec3 lo, vec3 hi)
{
  vec3 n = vec3(u_dims);
  vec3 u0 = clamp(lo + 0.5, vec3(0.0), n);
  vec3 u1 = clamp(hi + 0.5, u0, n);
  ivec3 i0 = min(ivec3(floor(u0)), u_dims - 1);
  ivec3 i1 = min(ivec3(floor(u1)), u_dims - 1);
  vec3 f0 = u0 - vec3(i0);
  vec3 f1 = u1 - vec3(i1);
  uint t[64];
  for (int z = 0; z < 4; z++) {
    int pz = (z < 2 ? i0.z : i1.z) + (z & 1);
    for (int y = 0; y < 4; y++) {
      int py = (y < 2 ? i0.y : i1.y) + (y & 1);
      for (int x = 0; x < 4; x++) {
        int px = (x < 2 ? i0.x : i1.x) + (x & 1);
        t[(z * 4 + y) * 4 + x] = ext_fetch(ivec3(px, py, pz));
      }
    }
  }
  /* differences along x: A = [i0, i1) = t2 - t0, B = slab i1 = t3 - t2, C = slab i0 = t1 - t0 (in place: 0..2) */
  for (int q = 0; q < 16; q++) {
    uint a0 = t[q * 4], a1 = t[q * 4 + 1], a2 = t[q * 4 + 2], a3 = t[q * 4 + 3];
    t[q * 4] = a2 - a0;
    t[q * 4 + 1] = a3 - a2;
    t[q * 4 + 2] = a1 - a0;
  }
  /* along y (stride 4), then z (stride 16) */
  for (int z = 0; z < 4; z++) {
    for (int x = 0; x < 3; x++) {
      int b = z * 16 + x;
      uint a0 = t[b], a1 = t[b + 4], a2 = t[b + 8], a3 = t[b + 12];
      t[b] = a2 - a0;
      t[b + 4] = a3 - a2;
      t[b + 8] = a1 - a0;
    }
  }
  for (int y = 0; y < 3; y++) {
    for (int x = 0; x < 3; x++) {
      int b = y * 4 + x;
      uint a0 = t[b], a1 = t[b + 16], a2 = t[b + 32], a3 = t[b + 48];
      t[b] = a2 - a0;
      t[b + 16] = a3 - a2;
      t[b + 32] = a1 - a0;
    }
  }
  vec3 w1 = f1, w2 = -f0;
  float acc = 0.0;
  for (int z = 0; z < 3; z++) {
    float wz = z == 0 ? 1.0 : (z == 1 ? w1.z : w2.z);
    for (int y = 0; y < 3; y++) {
      float wy = wz * (y == 0 ? 1.0 : (y == 1 ? w1.y : w2.y));
      for (int x = 0; x < 3; x++) {
        float wx = wy * (x == 0 ? 1.0 : (x == 1 ? w1.x : w2.x));
        acc += wx * float(t[z * 16 + y * 4 + x]);
      }
    }
  }
  return acc;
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
  /* the cone of boxes toward the light: box k covers [e, e + 2h] along the ray, h = max(1, e tan/(1 - tan));
   * boxes with h < H_CONT continuous (ext_box_cont: the box's exact share of each voxel), larger ones rounded to
   * the voxel grid (their mean extinction) */
  vec3 p = vec3(v);
  vec3 l = u_light_idx.xyz;
  float e = 0.5;
  float tau = 0.0;
  for (int k = 0; k < int(u_cone.w); k++) {
    if (!(e < u_cone.y)) {
      break;
    }
    float h = min(u_cone.z, max(1.0, e * u_cone.x));
    vec3 c = p + (e + h) * l;
    if (h < H_CONT) {
      /* small boxes: exact continuous faces (rounding a face by up to half a voxel is much of a 2-voxel box) */
      tau += ext_box_cont(c - h, c + h) * u_inv_levels / (4.0 * h * h) * u_light_idx.w;
    }
    else {
      ivec3 lo = ivec3(floor(c - h + 0.5));
      ivec3 hi = ivec3(floor(c + h + 0.5));
      tau += ext_mean(lo, hi) * (2.0 * h * u_light_idx.w);
    }
    e += 2.0 * h;
  }
  T = exp(-tau);
#endif
  float F = fab_round_half((1.0 - u_strength.x * occ) * (1.0 - u_strength.y * (1.0 - T)));
#ifdef GRADIENT_W
  vec4 g = imageLoad(occ_img, j);
  imageStore(occ_img, j, vec4(g.xyz, F));
#else
  imageStore(occ_img, j, vec4(F));
#endif
}
