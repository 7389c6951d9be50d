/* Shared by the compute passes that write half-float textures (gradients, DSAT occlusion, the extinction AO). */
/* Round to the nearest half-precision value (ties to even), so the RGBA16F store is exact: drivers may truncate
 * when converting to half (llvmpipe does), while the numpy reference rounds to nearest like astype(float16). */
float fab_round_half(float x)
{
  if (abs(x) < 6.103515625e-05) { /* half subnormals: multiples of 2^-24 (x * 2^24 is exact in float) */
    return roundEven(x * 16777216.0) / 16777216.0;
  }
  uint b = floatBitsToUint(x);
  b = (b + 0xfffu + ((b >> 13) & 1u)) & ~0x1fffu; /* keep 10 mantissa bits, ties to even */
  return uintBitsToFloat(b);
}


#if defined(GRADIENT_W) || defined(OWN_VOLUME)
/* A grid pass's result at grid point j (DSAT's occlusion, the extinction AO's factor; x already rounded to half):
 * GRADIENT_W -- the w of the RGBA16F gradient texture occ_img (xyz kept); OWN_VOLUME -- the R16F occ_img. */
void fab_store_grid(ivec3 j, float x)
{
#ifdef GRADIENT_W
  vec4 g = imageLoad(occ_img, j);
  imageStore(occ_img, j, vec4(g.xyz, x));
#else
  imageStore(occ_img, j, vec4(x));
#endif
}
#endif
