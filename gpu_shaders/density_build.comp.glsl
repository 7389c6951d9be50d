/* The density texture (render/gpu_raycast.py density_texture): each invocation quantises DENSITY_RUN consecutive
 * voxels along y of a slab of float data (R32F, uploaded slab by slab), so the SIMD lanes of a work group (x
 * fastest) touch consecutive x voxels at each step (a run along x made them stride by DENSITY_RUN: 512^3 on
 * llvmpipe 0.71-0.80 s -> 0.49-0.57 s), exactly like desc.quantize_unorm16: q = rint((x - vmin) * k) clipped to
 * 0..65535, in float32, stored as R16 unorm (q / 65535 converts back to q exactly). */
void main()
{
  ivec3 p0 = ivec3(gl_GlobalInvocationID) * ivec3(1, DENSITY_RUN, 1);
  if (any(greaterThanEqual(p0, u_dims))) {
    return;
  }
  int n = min(DENSITY_RUN, u_dims.y - p0.y);
  for (int i = 0; i < n; i++) {
    ivec3 p = p0 + ivec3(0, i, 0);
    float x = imageLoad(src_img, p).r;
    float q = clamp(roundEven((x - u_quant.x) * u_quant.y), 0.0, 65535.0);
    imageStore(dst_img, p + ivec3(0, 0, u_z0), vec4(q / 65535.0));
  }
}
