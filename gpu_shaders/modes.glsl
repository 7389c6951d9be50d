// Non-compositing render modes: MIP, MinIP, LMIP, MIDA, DeMIP (+ colour sphere).
// Included by raycast.frag.glsl when MODE_DVR is not defined (after the core functions and the hook chains). Parameters: uniform buffer u_mode (FabModeParams,
// declared in addon/render/modes.py, which also documents the conventions and holds the numpy reference).
// Defines: MODE_MIP | MODE_MINIP | MODE_LMIP | MODE_MIDA | MODE_DEMIP (+ USE_COLOR_SPHERE), USE_MODE_LUT.

#if defined(MODE_DEMIP_SPHERE) && !defined(MODE_DEMIP)
#  define MODE_DEMIP 1
#endif

struct FabModeState {
  float m;     // selected raw density (max; min for MinIP), -1 / 2 before the first sample
  float tm;    // its ray parameter
  float td;    // DeMIP: stored first same-material sample; MIDA: depth-pass crossing (-1 = none)
  vec3 pd;     // DeMIP: position of the stored sample (index space)
  vec4 matd;   // DeMIP: material (TF RGBA) at the stored sample
  float vd;    // DeMIP: density at the stored sample
  vec4 acc;    // MIDA: accumulated premultiplied colour
  float imax;  // MIDA: running maximum intensity
};

void fab_mode_init(inout FabModeState s)
{
#ifdef MODE_MINIP
  s.m = 2.0;
#else
  s.m = -1.0;
#endif
  s.tm = 0.0;
  s.td = -1.0;
  s.pd = vec3(0.0);
  s.matd = vec4(-1e6);
  s.vd = -1e6;
  s.acc = vec4(0.0);
  s.imax = 0.0;
}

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

bool fab_mode_sample(inout FabModeState s, float v, vec3 p, float t, FabRay ray)
{
#ifdef MODE_MINIP
  if (v < s.m) {
    s.m = v;
    s.tm = t;
  }
  return false;
#else
  bool is_new = v > s.m;
#  ifdef MODE_LMIP
  if (!is_new && s.m >= u_mode.p0.x && v < s.m) {
    return true;  // first local maximum above the threshold
  }
#  endif
  if (is_new) {
    s.m = v;
    s.tm = t;
  }
#  ifdef MODE_DEMIP
  // The LUT lookup is needed only when the material can have changed: |mat(v) - mat(vd)| <= L |v - vd|
  // (u_mode.p1.w = L), so a new maximum within threshold / L of the stored density keeps the stored depth.
  if (is_new && (s.vd < -1e5 || abs(v - s.vd) * u_mode.p1.w > u_mode.p0.w)) {  // (the first sample: always)
    vec4 mat = fab_classify(v);
    vec4 dm = abs(mat - s.matd);
    if (max(max(dm.x, dm.y), max(dm.z, dm.w)) > u_mode.p0.w) {
      s.td = t;
      s.pd = p;
      s.matd = mat;
      s.vd = v;
    }
  }
#  endif
#  ifdef MODE_MIDA
  vec4 c = fab_classify(v);
  float a = fab_opacity_correct(c.a, ray.oc);  // per reference length, like DVR
  float I = fab_mode_intensity(v);
  float gamma = u_mode.p0.y;
  float delta = max(I - s.imax, 0.0);
  float beta = 1.0 - delta * (1.0 + min(gamma, 0.0));
  float A = s.acc.a;
  s.acc.rgb = beta * s.acc.rgb + (1.0 - beta * A) * a * c.rgb;
  s.acc.a = beta * A + (1.0 - beta * A) * a;
  s.imax = max(s.imax, I);
  if (s.td < 0.0 && s.acc.a >= u_depth_opacity) {
    s.td = t;
  }
  if (gamma <= -1.0 && s.acc.a > u_ert) {
    return true;
  }
#  endif
  return false;
#endif
}

// The ray parameter of the sample that gave the pixel (the selection buffer's sample): the maximum / minimum;
// DeMIP: the stored first same-material sample; MIDA: the depth-pass crossing, else the maximum.
float fab_mode_selected(FabModeState s)
{
#if defined(MODE_DEMIP)
  return s.td;
#elif defined(MODE_MIDA)
  return s.td >= 0.0 ? s.td : s.tm;
#else
  return s.tm;
#endif
}

void fab_mode_finish(FabModeState s, FabRay ray, out vec4 acc, out float depth)
{
  acc = vec4(0.0);
  depth = BACKGROUND_DEPTH;
#ifdef MODE_MINIP
  bool any_sample = s.m < 1.5;
#else
  bool any_sample = s.m > -0.5;
#endif
  if (!any_sample) {
    return;
  }
  float I = fab_mode_intensity(s.m);
#if defined(MODE_MIP) || defined(MODE_MINIP) || defined(MODE_LMIP)
  acc = fab_mode_output(fab_mode_colour(I));
  if (acc.a > 0.0) {
    depth = s.tm / ray.dlen;
  }
#elif defined(MODE_DEMIP)
  if (!(I > 0.0)) {
    return;
  }
  float dw = u_mode.p0.z;
  float dist = s.td * length(mat3(u_index_to_world) * ray.dir);
  float dn = clamp((dist - u_mode.p1.y) * u_mode.p1.z, 0.0, 1.0);
  float g = clamp(I * (1.0 - dw) + 2.0 * dw * (1.0 - dn), 0.0, 1.0);
  vec3 C = fab_mode_colour(g);
#  ifdef USE_COLOR_SPHERE
  vec3 u = mat3(u_mode.sphere) * (s.pd - u_mode.centre.xyz);
  float ln = length(u);
  float sz = ln > 0.0 ? u.z / ln : 0.0;
  vec3 sc = mix(u_mode.back.rgb, u_mode.front.rgb, 0.5 * (sz + 1.0));
  float w = u_mode.p1.x;
  C = C * (1.0 - w) + sc * w;
#  endif
  // faint maxima (I <= material threshold: depth still at the ray's first sample) stay MIP; eq. 6.1/6.2 fade
  // in over thr < I < 2 thr, so structures get no hard halo
  float k = u_mode.p0.w > 0.0 ? clamp(I / u_mode.p0.w - 1.0, 0.0, 1.0) : 1.0;
  vec3 Cm = fab_mode_colour(I);
  C = Cm + k * (C - Cm);
  acc = fab_mode_output(C);
  depth = s.td / ray.dlen;
#elif defined(MODE_MIDA)
  float gamma = u_mode.p0.y;
  acc = s.acc;
  if (gamma > 0.0) {
    vec4 mip = fab_mode_output(fab_mode_colour(I));
    acc = (1.0 - gamma) * acc + gamma * mip;
    if (s.td < 0.0 && mip.a > 0.0) {
      depth = s.tm / ray.dlen;
    }
  }
  if (s.td >= 0.0) {
    depth = s.td / ray.dlen;
  }
#endif
}
