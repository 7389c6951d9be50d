/* DSAT coarse occlusion grid -> the gradient texture's w (Python side and the numpy reference:
 * addon/effects/dsat/, upsample_into_gradient_w / reference_shade). One invocation per grid cell j (corners j and
 * j + 1, clamped to the grid: points every u_step voxels, R16F u_grid_occ): its 8 corner values are fetched once and
 * every voxel v = u_step * j + f (f in [0, u_step)^3, inside the volume) gets their trilinear interpolation at
 * v / u_step, with exact weights f / u_step, rounded to half so the RGBA16F store is exact. A cell none of whose
 * voxels lies in a needed brick (u_needed: occupancy dilated by one brick) is skipped: its voxels keep their w,
 * which no shaded sample reads. A shaded sample then reads occ with its gradient (s.gw): no fetch of its own, and
 * a TF edit recomputes the grid's few points plus this pass, not eq. 5.13 at every voxel. */

#include "lib/half.glsl"

void main()
{
  ivec3 j0 = ivec3(gl_GlobalInvocationID);
  ivec3 n = textureSize(u_grid_occ, 0);
  ivec3 v0 = j0 * u_step;
  if (any(greaterThanEqual(j0, n)) || any(greaterThanEqual(v0, u_dims))) {
    return;
  }
  ivec3 v1 = min(v0 + u_step, u_dims) - 1; /* the cell's last voxel */
  ivec3 bmax = textureSize(u_needed, 0) - 1;
  ivec3 b0 = clamp(v0 / 8, ivec3(0), bmax), b1 = clamp(v1 / 8, ivec3(0), bmax);
  bool needed = false;
  for (int bz = b0.z; bz <= b1.z; bz++) {
    for (int by = b0.y; by <= b1.y; by++) {
      for (int bx = b0.x; bx <= b1.x; bx++) {
        needed = needed || texelFetch(u_needed, ivec3(bx, by, bz), 0).r >= 0.5;
      }
    }
  }
  if (!needed) {
    return;
  }
  ivec3 j1 = min(j0 + 1, n - 1);
  float c000 = texelFetch(u_grid_occ, ivec3(j0.x, j0.y, j0.z), 0).r;
  float c100 = texelFetch(u_grid_occ, ivec3(j1.x, j0.y, j0.z), 0).r;
  float c010 = texelFetch(u_grid_occ, ivec3(j0.x, j1.y, j0.z), 0).r;
  float c110 = texelFetch(u_grid_occ, ivec3(j1.x, j1.y, j0.z), 0).r;
  float c001 = texelFetch(u_grid_occ, ivec3(j0.x, j0.y, j1.z), 0).r;
  float c101 = texelFetch(u_grid_occ, ivec3(j1.x, j0.y, j1.z), 0).r;
  float c011 = texelFetch(u_grid_occ, ivec3(j0.x, j1.y, j1.z), 0).r;
  float c111 = texelFetch(u_grid_occ, ivec3(j1.x, j1.y, j1.z), 0).r;
  float inv = 1.0 / float(u_step);
  for (int z = v0.z; z <= v1.z; z++) {
    float wz = float(z - v0.z) * inv;
    for (int y = v0.y; y <= v1.y; y++) {
      float wy = float(y - v0.y) * inv;
      float c0 = mix(mix(c000, c010, wy), mix(c001, c011, wy), wz); /* x = j0 */
      float c1 = mix(mix(c100, c110, wy), mix(c101, c111, wy), wz); /* x = j1 */
      for (int x = v0.x; x <= v1.x; x++) {
        ivec3 v = ivec3(x, y, z);
        vec4 g = imageLoad(occ_img, v);
        imageStore(occ_img, v, vec4(g.xyz, fab_round_half(mix(c0, c1, float(x - v0.x) * inv))));
      }
    }
  }
}
