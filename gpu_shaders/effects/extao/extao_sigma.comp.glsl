/* Extinction table, step 1 (addon/effects/extao/gpu.py: extinction_table): classification, quantisation and the
 * x prefix sum in one pass. The R32UI image covers the occupied bricks' bounding box (gpu.table_box): texel
 * t = (tx, ty, tz) is the full-volume SAT at voxel corner u_origin + t - 1 ... so voxel v = u_origin + t - 1 goes
 * into texel t, and the pad planes x = 0, y = 0, z = 0 are 0. One invocation per x line (ty, tz) of the image
 * (u_size texels per axis) walks x, adds each voxel's level and stores the running sum: every texel is written
 * once (no clear), and sat.scan_sat3d_gpu then scans y and z. A voxel's level is 0 outside the occupied bricks
 * (u_occ, derived.occupancy: conservative, a voxel with alpha > 0 lies in an occupied brick), else
 *   q = u_levels[unorm16 density]    (gpu.level_table: round(min(-ln(1 - alpha_TF), TAU_MAX) x levels / TAU_MAX)
 *                                     of the ray caster's classification of each of the 65536 densities)
 * uint sums wrap mod 2^32 (the box sums stay exact below 2^32: sat.choose_bits). */

void main()
{
  ivec2 yz = ivec2(gl_GlobalInvocationID.xy);
  if (yz.x >= u_size.y || yz.y >= u_size.z) {
    return;
  }
  bool pad = yz.x == 0 || yz.y == 0;
  ivec3 v = u_origin + ivec3(0, yz.x - 1, yz.y - 1);
  uint acc = 0u;
  imageStore(sat_img, ivec3(0, yz), uvec4(0u));
  bool occ = false;
  for (int t = 1; t < u_size.x; t++, v.x++) {
    if (t == 1 || v.x % BRICK == 0) {
      occ = !pad && texelFetch(u_occ, v / BRICK, 0).r > 0.5;
    }
    if (occ) {
      int k = int(texelFetch(u_density, v, 0).r * 65535.0 + 0.5);
      acc += uint(texelFetch(u_levels, ivec2(k & 255, k >> 8), 0).r);
    }
    imageStore(sat_img, ivec3(t, yz), uvec4(acc));
  }
}
