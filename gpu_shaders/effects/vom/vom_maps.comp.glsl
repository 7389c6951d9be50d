/* VOM maps on the GPU (thesis 5.2.2; the numpy reference: addon/effects/vom/ vom_maps + tables). One
 * invocation per texel (x, y) of the zero-padded table (W+1) x (H+1): texel (x, y) of layer 1 / 2 holds the
 * quantised depth dq / coverage of pixel (x-1, y-1) (0 on the planes x = 0 and y = 0 and in layer 0); the
 * compute scans along x and y then turn the layers into exclusive SATs. Per pixel: the nearest pass-1 sample over
 * the N_VOLUMES volumes (u_vom<i>: RG32F (eye distance, coverage)), normalised d = clamp((far - z) / (far -
 * near)), dq = floor(d * 65535 + 0.5). VOM_LABEL: layers 3 / 4 from the label's outputs u_voml<i>. */
#define VOM_TAKE(tex, zvar) { vec2 o_ = texelFetch(tex, q, 0).rg; if (o_.g > 0.5) { zvar = min(zvar, o_.r); } }

uint vom_quantise(float z)
{
  float d = clamp((u_range.y - z) / (u_range.y - u_range.x), 0.0, 1.0);
  return uint(floor(d * 65535.0 + 0.5));
}

void main()
{
  ivec2 p = ivec2(gl_GlobalInvocationID.xy);
  if (p.x > u_size.x || p.y > u_size.y) {
    return;
  }
  uint dq = 0u, cov = 0u, dql = 0u, covl = 0u;
  if (p.x > 0 && p.y > 0) {
    ivec2 q = p - 1;
    float z = 3.0e38;
//@VOM_FETCH
    if (z < 1.0e38) {
      cov = 1u;
      dq = vom_quantise(z);
    }
#ifdef VOM_LABEL
    float zl = 3.0e38;
//@VOM_FETCH_LABEL
    if (zl < 1.0e38) {
      covl = 1u;
      dql = vom_quantise(zl);
    }
#endif
  }
  imageStore(vom_img, ivec3(p, 0), uvec4(0u));
  imageStore(vom_img, ivec3(p, 1), uvec4(dq));
  imageStore(vom_img, ivec3(p, 2), uvec4(cov));
#ifdef VOM_LABEL
  imageStore(vom_img, ivec3(p, 3), uvec4(dql));
  imageStore(vom_img, ivec3(p, 4), uvec4(covl));
#endif
}
