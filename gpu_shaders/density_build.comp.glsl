/* The density texture (render/gpu_raycast.py density_texture): one invocation per voxel of a slab of float data
 * (R32F, uploaded slab by slab), quantised exactly like desc.quantize_unorm16 -- q = rint((x - vmin) * k) clipped
 * to 0..65535, in float32 -- and stored as R16 unorm (q / 65535 converts back to q exactly). */
void main()
{
  ivec3 p = ivec3(gl_GlobalInvocationID);
  if (any(greaterThanEqual(p, u_dims))) {
    return;
  }
  float x = imageLoad(src_img, p).r;
  float q = clamp(roundEven((x - u_quant.x) * u_quant.y), 0.0, 65535.0);
  imageStore(dst_img, p + ivec3(0, 0, u_z0), vec4(q / 65535.0));
}
