/* Precomputed gradients (render/gpu_raycast.py build_gradients): central differences of the R16 unorm density at
 * voxel centres, edge-clamped, in normalised-density units per voxel, written to the RGBA16F gradient texture
 * (w = 0; an effect may fill it later, e.g. DSAT's occlusion). The same field the ray caster computes on the fly
 * (trilinear interpolation commutes with whole-voxel central differences).
 * Each invocation does GRADIENT_RUN consecutive voxels along x (the x neighbours slide along: 5 loads per voxel,
 * not 6) and reads the density as an image: on llvmpipe a sampler's texelFetch costs twice an imageLoad and one
 * voxel per invocation spends much of the pass on invocation overhead (512^3: 3.9 -> 1.4 s of CPU, measured;
 * docs/performance.md). Slices u_z0 .. u_z1 - 1 only: a build may be split into slabs. */
#include "lib/half.glsl"

float fab_d(ivec3 v)
{
  return imageLoad(dens_img, v).r;
}

void main()
{
  ivec3 p0 = ivec3(gl_GlobalInvocationID) * ivec3(GRADIENT_RUN, 1, 1) + ivec3(0, 0, u_z0);
  if (any(greaterThanEqual(p0, u_dims)) || p0.z >= u_z1) {
    return;
  }
  ivec3 n = u_dims - 1;
  int m = min(GRADIENT_RUN, u_dims.x - p0.x);
  float a = fab_d(ivec3(max(p0.x - 1, 0), p0.y, p0.z));  /* density at x - 1 (clamped) */
  float b = fab_d(p0);                                   /* density at x */
  for (int i = 0; i < m; i++) {
    ivec3 v = p0 + ivec3(i, 0, 0);
    float c = fab_d(ivec3(min(v.x + 1, n.x), v.y, v.z));  /* density at x + 1 (clamped) */
    vec3 g;
    g.x = c - a;
    g.y = fab_d(ivec3(v.x, min(v.y + 1, n.y), v.z)) - fab_d(ivec3(v.x, max(v.y - 1, 0), v.z));
    g.z = fab_d(ivec3(v.x, v.y, min(v.z + 1, n.z))) - fab_d(ivec3(v.x, v.y, max(v.z - 1, 0)));
    g *= 0.5;
    imageStore(grad_img, v, vec4(fab_round_half(g.x), fab_round_half(g.y), fab_round_half(g.z), 0.0));
    a = b;
    b = c;
  }
}
