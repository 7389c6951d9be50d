// What the projection modes (MIP, MinIP, LMIP, MIDA, DeMIP: modes/<mode>.glsl) share: the window intensity, the
// grey or LUT colour, the "light as coverage" output and the selected sample's position. Their parameters are the
// uniform buffer u_mode (FabModeParams, declared in addon/render/modes.py, which also documents the conventions
// and holds the numpy reference). Defines: USE_MODE_LUT (colour map on), USE_COLOR_SPHERE (DeMIP + sphere).

float fab_mode_intensity(float v)
{
  return clamp(v * u_tf.x + u_tf.y, 0.0, 1.0);
}

vec3 fab_mode_colour(float x)
{
#ifdef USE_MODE_LUT
  return texture(u_lut, vec2((x * (u_lut_size - 1.0) + 0.5) / u_lut_size, 0.5)).rgb;
#else
  return vec3(x);
#endif
}

vec4 fab_mode_output(vec3 c)
{
  c = clamp(c, 0.0, 1.0);
  return vec4(c, max(max(c.r, c.g), c.b));
}

// Every projection mode's finish starts here: nothing drawn (background depth) unless the ray had a sample.
bool fab_projection_begin(bool any_sample, out vec4 acc, out float depth)
{
  acc = vec4(0.0);
  depth = BACKGROUND_DEPTH;
  return any_sample;
}

// MIP, MinIP and LMIP: the selected density m (any_sample: the ray had one) at ray parameter tm.
void fab_projection_finish(float m, bool any_sample, float tm, FabRay ray, out vec4 acc, out float depth)
{
  if (!fab_projection_begin(any_sample, acc, depth)) {
    return;
  }
  acc = fab_mode_output(fab_mode_colour(fab_mode_intensity(m)));
  if (acc.a > 0.0) {
    depth = tm / ray.dlen;
  }
}

// The selected sample at ray parameter t where the pixel shows something (the selection buffer's sample).
bool fab_projection_pick(FabRay ray, vec4 acc, float t, out vec3 p)
{
  p = ray.o + t * ray.dir;
  return acc.a > 0.0;
}

// The normal map of the projection modes looks at the selected sample.
bool fab_projection_normal(FabRay ray, vec4 acc, float t, out vec3 p, out vec3 g)
{
  p = ray.o + t * ray.dir;
  g = vec3(0.0);
  if (!(acc.a > 0.0)) {
    return false;
  }
  g = fab_gradient(p);
  return true;
}
