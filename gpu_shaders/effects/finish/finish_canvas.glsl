/* Illustrative finish, canvas (thesis 7.2.4): the background hook of the composite pass (numpy reference and the
 * model: addon/effects/finish/paper.py canvas_paper, reference.py canvas_image_numpy). Under the picture,
 * premultiplied:
 *   bg' = opacity * (canvas, 1) + (1 - opacity) * bg.
 * FIN_CANVAS_PAPER: procedural paper, defined in image-height units u = (px - size / 2) / size.y, so every
 *   resolution shows the same sheet. paper = colour * (1 + strength * n(u)), n = sum_k w_k band_k (2 v_k - 1)
 *   (sum w_k = 1, so |n| <= 1): value noise v_k on an unbounded integer lattice (hashed: no tiles, so no seams)
 *   at FIN_PAPER_F[k] * scale cycles per image height, each octave turned by 2.4 k radians; octaves k >= 3
 *   are stretched along their own direction (x 0.3) and ridged (1 - 2 |v - 1/2|): the fibres. band_k fades an
 *   octave out between 0.25 and 0.5 cycles per pixel (no aliasing at low resolutions).
 *   The pattern n is baked by this file's FIN_PAPER_BAKE pass into an R32F texture per frame size and pattern
 *   (cached: later frames read one texel); the composite reads it (u_fin_canvas) and applies colour and strength.
 * FIN_CANVAS_IMAGE: an image (linear RGB, rows bottom first) scaled to cover the frame, centred, bilinear.
 * Push: u_fin_paper = (width, height, scale, strength), u_fin_paper_col = (rgb, opacity), u_fin_seed (bake),
 * u_fin_canvas_fit = (image width, image height, 0, 0). */

#ifdef FIN_PAPER_BAKE
const int FIN_PAPER_N = 7;
const float FIN_PAPER_F[7] = float[7](2.0, 5.0, 11.0, 60.0, 140.0, 300.0, 700.0);
const float FIN_PAPER_W[7] = float[7](0.25, 0.2, 0.12, 0.08, 0.12, 0.14, 0.10);  /* normalised below */

/* lattice value in [0, 1): one PCG step of a 32-bit linear mix of the point and the octave's seed (two points
 * share a value only when they differ by a lattice vector of length ~2^16 cells: no visible repeat) */
float fin_lattice(ivec2 c, uint s)
{
  uint v = uint(c.x) * 1664525u + uint(c.y) * 2246822519u + s * 3266489917u;
  v = v * 747796405u + 2891336453u;
  uint w = ((v >> ((v >> 28u) + 4u)) ^ v) * 277803737u;
  w = (w >> 22u) ^ w;
  return float(w >> 8u) * (1.0 / 16777216.0);
}

float fin_vnoise(vec2 x, uint s)
{
  vec2 i = floor(x);
  vec2 f = x - i;
  vec2 q = f * f * f * (f * (f * 6.0 - 15.0) + 10.0);
  ivec2 c = ivec2(i);
  float a = fin_lattice(c, s), b = fin_lattice(c + ivec2(1, 0), s);
  float d = fin_lattice(c + ivec2(0, 1), s), e = fin_lattice(c + ivec2(1, 1), s);
  float lo = a + (b - a) * q.x;
  float hi = d + (e - d) * q.x;
  return lo + (hi - lo) * q.y;
}

/* the paper's relative brightness n in [-1, 1] at pixel coordinates px (u_fin_paper: width, height, scale) */
float fin_paper_n(vec2 px)
{
  vec2 u = (px - 0.5 * u_fin_paper.xy) / u_fin_paper.y;
  float wsum = 0.0;
  for (int k = 0; k < FIN_PAPER_N; k++) {
    wsum += FIN_PAPER_W[k];
  }
  float n = 0.0;
  for (int k = 0; k < FIN_PAPER_N; k++) {
    float F = FIN_PAPER_F[k] * u_fin_paper.z;
    float band = clamp(2.0 - 4.0 * F / u_fin_paper.y, 0.0, 1.0);
    if (band <= 0.0) {
      continue;
    }
    float ang = 2.4 * float(k);
    float ca = cos(ang), sa = sin(ang);
    vec2 r = vec2(ca * u.x - sa * u.y, sa * u.x + ca * u.y) * F;
    uint s = uint(u_fin_seed) * 16u + uint(k);
    float v;
    if (k >= 3) {
      v = 1.0 - 2.0 * abs(fin_vnoise(vec2(r.x, 0.3 * r.y), s) - 0.5);
    } else {
      v = fin_vnoise(r, s);
    }
    n += FIN_PAPER_W[k] / wsum * band * (2.0 * v - 1.0);
  }
  return n;
}

void main()
{
  out_n = fin_paper_n(gl_FragCoord.xy);
}
#else

vec4 fin_canvas(vec2 px, vec4 bg)
{
#  if defined(FIN_CANVAS_IMAGE)
  float k = max(u_fin_paper.x / u_fin_canvas_fit.x, u_fin_paper.y / u_fin_canvas_fit.y);
  vec2 t = (px - 0.5 * u_fin_paper.xy) / k + 0.5 * u_fin_canvas_fit.xy;
  vec3 c = texture(u_fin_canvas, t / u_fin_canvas_fit.xy).rgb;
#  else /* FIN_CANVAS_PAPER: n baked once per frame size and pattern (prepare_background) */
  vec3 c = u_fin_paper_col.rgb * (1.0 + u_fin_paper.w * texelFetch(u_fin_canvas, ivec2(px), 0).r);
#  endif
  return u_fin_paper_col.w * vec4(c, 1.0) + (1.0 - u_fin_paper_col.w) * bg;
}
#endif
