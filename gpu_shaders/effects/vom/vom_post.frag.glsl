/* VOM screen-space pass (thesis 5.2.3-5.2.4; numpy reference: addon/effects/vom/ apply_numpy).
 * One fragment per pixel. u_color: the composited premultiplied RGBA. u_vom: R32UI texture (W+1, H+1, 3),
 * layer 0 zero, layer 1 = exclusive SAT of the 16-bit depth (65535 = nearest, 0 = farthest/background),
 * layer 2 = exclusive SAT of the coverage mask. Every box is 4 texelFetches; boxes are intersected with the
 * image (the mean is over the pixels inside). uint sums are exact (box <= 65537 pixels, checked in Python).
 * Each modification is a premultiplied blend towards an opaque colour: C = (1 - w) C + w (colour, 1), so film
 * transparency gives the same picture once composited over any background.
 * Defines: VOM_AO (5.3-5.6), VOM_HALO_EXT (5.7-5.9, over background pixels), VOM_HALO_INT (5.10),
 * VOM_LABEL (both halo kinds replaced by the halo of one label, occluded by nearer structures; u_vom has 5 layers). */

uint vom_fetch(int layer, ivec2 p)
{
  return texelFetch(u_vom, ivec3(p, layer), 0).r;
}

/* Exact sum of a table layer over lo <= p < hi (already clamped to the image). */
uint vom_box(int layer, ivec2 lo, ivec2 hi)
{
  return vom_fetch(layer, hi) - vom_fetch(layer, ivec2(lo.x, hi.y)) - vom_fetch(layer, ivec2(hi.x, lo.y)) +
         vom_fetch(layer, lo);
}

void main()
{
  ivec2 p = ivec2(gl_FragCoord.xy);
  ivec2 n = textureSize(u_vom, 0).xy - 1;
  vec4 C = texelFetch(u_color, p, 0);
  uint dq = vom_box(1, p, p + 1);  /* this pixel's quantised depth */
  uint cov = vom_box(2, p, p + 1); /* and coverage */
  ivec2 lo = clamp(p - u_vom_half, ivec2(0), n);
  ivec2 hi = clamp(p + u_vom_half + 1, lo, n);
  uint N = uint((hi.x - lo.x) * (hi.y - lo.y));
  uint S = vom_box(1, lo, hi);
  float d = float(dq) / 65535.0;
#ifdef VOM_AO
  if (cov != 0u) {
    uint Nc = vom_box(2, lo, hi); /* >= 1: the pixel itself */
    float avg = float(S) / (65535.0 * float(Nc));      /* (5.3) */
    float occ = (avg - d) * u_vom_factor_vic;           /* (5.4), <= 0 where avg <= depth */
    float dark = smoothstep(0.0, 0.99, occ);            /* (5.5) */
    C = (1.0 - dark) * C + dark * vec4(u_vom_color_vic, 1.0); /* (5.6) */
  }
#endif
#if defined(VOM_LABEL)
  /* Halo around one label only: layers 3 / 4 = SATs of that label's first-hit depth / coverage. Drawn where the
   * label does not cover the pixel, unless a structure nearer than the label's mean depth in the box covers it:
   * cov && dq * sum(cov_l) > sum(dq_l), exact in uint (<= 65535 * 65537 < 2^32). */
  uint SL = vom_box(3, lo, hi);
  uint NL = vom_box(4, lo, hi);
  uint covl = vom_box(4, p, p + 1);
  float w = 0.0;
  if (covl == 0u && !(cov != 0u && dq * NL > SL)) {
    w = float(SL) / (65535.0 * float(N)) * u_vom_factor_halo;
  }
  w = clamp(w, 0.0, 1.0);
  C = (1.0 - w) * C + w * vec4(u_vom_color_halo, 1.0);
#elif defined(VOM_HALO_EXT) || defined(VOM_HALO_INT)
  float avg_all = float(S) / (65535.0 * float(N)); /* (5.7) */
  float w = 0.0;
#  ifdef VOM_HALO_EXT
  if (cov == 0u) {
    w = avg_all * u_vom_factor_halo; /* (5.8) */
  }
#  endif
#  ifdef VOM_HALO_INT
  /* (5.10), gated exactly in integers: sum - dq*N > thr_q*N  <=>  avg - depth > threshold */
  if (cov != 0u && S > dq * N && S - dq * N > uint(u_vom_thr_q) * N) {
    w = (avg_all - d) * u_vom_factor_halo;
  }
#  endif
  w = clamp(w, 0.0, 1.0);
  C = (1.0 - w) * C + w * vec4(u_vom_color_halo, 1.0); /* (5.9) */
#endif
  out_color = C;
}
