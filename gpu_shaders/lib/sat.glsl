/* Exact box sums from uint32 summed-area tables (Fabrica; Python side: addon/lib/sat.py, docs/sat.md).
 *
 * Convention: EXCLUSIVE tables with a zero pad. For data of n = (nx, ny[, nz]) texels the table has n + 1 texels
 * per axis and S(p) = sum of the data over [0, p.x) x [0, p.y) [x [0, p.z)]; S = 0 on the planes p.? = 0.
 * Every lookup is at a coordinate in [0, n], so there is no bounds test or branch per lookup.
 * Boxes are half-open: lo <= texel < hi (texel coordinates, x first), and are intersected with the data
 * ([0, n) per axis); an empty intersection gives sum 0 and count 0. Mean = float(sum) / float(count).
 *
 * EXACTNESS BOUND: uint arithmetic wraps mod 2^32 in GLSL, so the 2^d-corner inclusion-exclusion yields the
 * true box sum mod 2^32 -- the exact sum whenever the true sum < 2^32. For data quantised to B bits (values
 * <= 2^B - 1) that holds for every box of at most floor((2^32 - 1) / (2^B - 1)) texels, whatever the table size:
 *   B = 16: 65537 texels (40^3 = 64000 fits; 2D: 256 x 256)   B = 12: 1048832 (~101^3)   B = 8: 16843009
 *   B = 1 (coverage mask): 2^32 - 1.
 * The Python side chooses B (sat.choose_bits) from the largest box the effect queries; do not query larger.
 *
 * Texture form: usampler3D / usampler2D, an R32UI table (built by build_sat3d_gpu or uploaded by
 * upload_uint32_texture_gpu, which reads an R32F bit pattern only to convert it). The sampler3D / sampler2D forms
 * reading such a bit pattern directly (satf3_* / satf2_*, the same inclusion-exclusion again) are gone: no shader
 * read a table that way.
 */

/* ---- 3D, R32UI ---- */
uint sat3_fetch(usampler3D s, ivec3 p)
{
  return texelFetch(s, p, 0).r; /* p in [0, n]: exclusive table, no test needed */
}

/* Intersect [lo, hi) with the data [0, n); returns the texel count inside. */
int sat3_clamp(ivec3 n, inout ivec3 lo, inout ivec3 hi)
{
  lo = clamp(lo, ivec3(0), n);
  hi = clamp(hi, lo, n);
  ivec3 d = hi - lo;
  return d.x * d.y * d.z;
}

/* Exact sum over the box lo <= p < hi (clamped to the data), 8 lookups. */
uint sat3_box(usampler3D s, ivec3 lo, ivec3 hi)
{
  ivec3 n = textureSize(s, 0) - 1;
  sat3_clamp(n, lo, hi);
  return sat3_fetch(s, hi) - sat3_fetch(s, ivec3(lo.x, hi.y, hi.z)) - sat3_fetch(s, ivec3(hi.x, lo.y, hi.z)) -
         sat3_fetch(s, ivec3(hi.x, hi.y, lo.z)) + sat3_fetch(s, ivec3(lo.x, lo.y, hi.z)) +
         sat3_fetch(s, ivec3(lo.x, hi.y, lo.z)) + sat3_fetch(s, ivec3(hi.x, lo.y, lo.z)) - sat3_fetch(s, lo);
}

/* Same, also giving the number of texels inside the clamped box. */
uint sat3_box_n(usampler3D s, ivec3 lo, ivec3 hi, out int count)
{
  count = sat3_clamp(textureSize(s, 0) - 1, lo, hi);
  return sat3_box(s, lo, hi);
}

/* ---- 2D, R32UI ---- */
uint sat2_fetch(usampler2D s, ivec2 p)
{
  return texelFetch(s, p, 0).r;
}

int sat2_clamp(ivec2 n, inout ivec2 lo, inout ivec2 hi)
{
  lo = clamp(lo, ivec2(0), n);
  hi = clamp(hi, lo, n);
  ivec2 d = hi - lo;
  return d.x * d.y;
}

/* Exact sum over lo <= p < hi (clamped), 4 lookups. */
uint sat2_box(usampler2D s, ivec2 lo, ivec2 hi)
{
  ivec2 n = textureSize(s, 0) - 1;
  sat2_clamp(n, lo, hi);
  return sat2_fetch(s, hi) - sat2_fetch(s, ivec2(lo.x, hi.y)) - sat2_fetch(s, ivec2(hi.x, lo.y)) + sat2_fetch(s, lo);
}

uint sat2_box_n(usampler2D s, ivec2 lo, ivec2 hi, out int count)
{
  count = sat2_clamp(textureSize(s, 0) - 1, lo, hi);
  return sat2_box(s, lo, hi);
}
