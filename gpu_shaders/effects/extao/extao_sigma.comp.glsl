/* Extinction table, step 1 (addon/effects/extao.py: extinction_table). One work group (BRICK^3 invocations) per
 * listed brick (u_bricks: x, y, z brick coordinates of the occupied bricks, u_list.x of them, u_list.y per row of
 * the dispatch); the rest of the zero-padded R32UI image is cleared to 0 beforehand. The image covers the occupied
 * bricks' bounding box [u_origin, u_origin + u_size - 1) (extao.gpu.table_box): voxel v of the brick goes into texel
 * v - u_origin + 1 (the pad planes x = 0, y = 0, z = 0 stay 0):
 *   a   = clamp(LUT alpha(window(density)) * opacity scale, 0, 1)             (the ray caster's classification)
 *   tau = min(-ln(1 - a), TAU_MAX)                                               (per opacity reference length;
 *         the cap on tau, not on a: 1 - 1e-4 is not a float32, and 1 - a near it carries a's rounding)
 *   q   = round(tau * levels / TAU_MAX)                                          (u_q.y = levels / TAU_MAX)
 * and sat.scan_sat3d_gpu then makes it the exclusive SAT. */

void main()
{
  int idx = int(gl_WorkGroupID.y) * u_list.y + int(gl_WorkGroupID.x);
  if (idx >= u_list.x) {
    return;
  }
  ivec3 b = ivec3(texelFetch(u_bricks, ivec2(idx % u_list.y, idx / u_list.y), 0).xyz);
  ivec3 v = b * BRICK + ivec3(gl_LocalInvocationID);
  ivec3 p = v - u_origin + 1;
  if (any(greaterThanEqual(p, u_size))) {
    return;
  }
  float d = texelFetch(u_density, v, 0).r;
  float x = clamp(d * u_tf.x + u_tf.y, 0.0, 1.0);
  float a = texture(u_lut, vec2((x * (u_tf.w - 1.0) + 0.5) / u_tf.w, 0.5)).a;
  a = clamp(a * u_tf.z, 0.0, 1.0);
  /* -log1p(-a): the series for small a (log(1 - a) loses digits there); a = 1: the cap */
  float tau = a < 1e-4 ? a * (1.0 + a * (0.5 + a / 3.0)) : -log(max(1.0 - a, 1e-30));
  tau = min(tau, u_q.x);
  imageStore(sat_img, p, uvec4(uint(floor(tau * u_q.y + 0.5))));
}
