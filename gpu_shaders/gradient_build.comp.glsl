/* Precomputed gradients (render/gpu_raycast.py gradient_texture): one invocation per voxel, central differences
 * of the R16 unorm density at voxel centres, edge-clamped, in normalised-density units per voxel, written to the
 * RGBA16F gradient texture (w = 0; an effect may fill it later, e.g. DSAT's occlusion). The same field the ray
 * caster computes on the fly (trilinear interpolation commutes with whole-voxel central differences). */
#include "lib/half.glsl"

void main()
{
  ivec3 v = ivec3(gl_GlobalInvocationID);
  if (any(greaterThanEqual(v, u_dims))) {
    return;
  }
  ivec3 n = u_dims - 1;
  vec3 g;
  g.x = texelFetch(u_density, min(v + ivec3(1, 0, 0), n), 0).r - texelFetch(u_density, max(v - ivec3(1, 0, 0), 0), 0).r;
  g.y = texelFetch(u_density, min(v + ivec3(0, 1, 0), n), 0).r - texelFetch(u_density, max(v - ivec3(0, 1, 0), 0), 0).r;
  g.z = texelFetch(u_density, min(v + ivec3(0, 0, 1), n), 0).r - texelFetch(u_density, max(v - ivec3(0, 0, 1), 0), 0).r;
  g *= 0.5;
  imageStore(grad_img, v, vec4(fab_round_half(g.x), fab_round_half(g.y), fab_round_half(g.z), 0.0));
}
