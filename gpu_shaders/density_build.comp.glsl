/* The density texture (render/gpu_raycast.py density_texture): each invocation quantises DENSITY_RUN consecutive
 * voxels along x of a slab of float data (R32F, uploaded slab by slab) -- on llvmpipe one voxel per invocation
 * spends a quarter of the pass on invocation overhead -- exactly like desc.quantize_unorm16: q = rint((x - vmin)
 * * k) clipped to 0..65535, in float32, stored as R16 unorm (q / 65535 converts back to q exactly). */
void main()
{
  ivec3 p0 = ivec3(gl_GlobalInvocationID) * ivec3(DENSITY_RUN, 1, 1);
  if (any(greaterThanEqual(p0, u_dims))) {
    return;
  }
  int n = min(DENSITY_RUN, u_dims.x - p0.x);
  for (int i = 0; i < n; i++) {
    ivec3 p = p0 + ivec3(i, 0, 0);
    float x = imageLoad(src_img, p).r;
    float q = clamp(roundEven((x - u_quant.x) * u_quant.y), 0.0, 65535.0);
    imageStore(dst_img, p + ivec3(0, 0, u_z0), vec4(q / 65535.0));
  }
}
