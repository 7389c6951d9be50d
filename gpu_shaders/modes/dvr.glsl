// Render mode DVR: front-to-back compositing with the post-classified 1D TF (Blinn-Phong with USE_SHADING).
// The mode interface (raycast.frag.glsl calls these; the variant builder concatenates exactly one mode file):
//   struct FabModeState                    the mode's per-ray state
//   void fab_mode_init(inout FabModeState s)
//   bool fab_mode_sample(inout FabModeState s, FabRay ray, vec3 p, float t, int k, int label, float v)
//                                          one visible sample (density v); true = stop the ray
//   void fab_mode_finish(FabModeState s, FabRay ray, out vec4 acc, out float depth)
//   bool fab_mode_pick(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out float t)      (USE_SELECTION)
//                                          the sample that gave the pixel: the selection buffer's
//   bool fab_mode_normal_sample(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out vec3 g)   (USE_NORMALS)
//                                          where the normal map looks, and the gradient there
// Sample k stands for the stretch up to the next sample, clipped at the exit t1 (the first one also for the
// jitter stretch before it). DVR-only hooks: classify, shade, composited (addon/render/hooks.py).

struct FabModeState {
  vec4 acc;       // premultiplied colour and opacity composited so far
  float depth;    // camera depth where acc.a first reached u_depth_opacity (BACKGROUND_DEPTH: not yet)
#ifdef USE_NORMALS
  float n_wmax;   // the largest compositing weight so far, and where its sample is
  vec3 n_pmax;
  vec3 n_gmax;    // its gradient (shaded variants: the one Phong used)
#endif
#ifdef USE_SELECTION
  bool picked;    // the first sample with opacity: position and ray parameter
  vec3 pick_p;
  float pick_t;
#endif
};

void fab_mode_init(inout FabModeState s)
{
  s.acc = vec4(0.0);
  s.depth = BACKGROUND_DEPTH;
#ifdef USE_NORMALS
  s.n_wmax = 0.0;
  s.n_pmax = vec3(0.0);
  s.n_gmax = vec3(0.0);
#endif
#ifdef USE_SELECTION
  s.picked = false;
  s.pick_p = vec3(0.0);
  s.pick_t = 0.0;
#endif
}

bool fab_mode_sample(inout FabModeState s, FabRay ray, vec3 p, float t, int k, int label, float v)
{
  vec4 c = fab_classify(v);
#ifdef USE_LABEL_COLOR
  vec4 lc = fab_label_row(label, LABEL_ROW_COLOR);
  c.rgb = mix(c.rgb, lc.rgb, lc.w);
#endif
  c = fab_hook_classify(c, ray, p, t, label);  // effects may restyle the sample (the identity without)
  if (c.a > 0.0) {
    FabSample smp;
    smp.p = p;
    smp.t = t;
    smp.k = k;
    smp.v = v;
    smp.tf = c;
    smp.grad = vec3(0.0);
    smp.gw = 0.0;
    smp.label = label;
    smp.light = vec2(1.0, 0.0);  // unshaded: Phong(col) = col
    // The lengths add up to t1 - t0 exactly (docs/numerics.md). In steps, so an inner sample's factor is exactly 1
    // (its opacity bit-equal to a full step's).
    float seg = min(1.0, (ray.t1 - t) / u_step) + (k == 0 ? ray.jit : 0.0);
    float a = fab_opacity_correct(c.a, ray.oc * seg);
    vec3 col = c.rgb;
#ifdef USE_SHADING
#  ifdef USE_GRADIENT_TEX
    vec4 g4 = texture(u_gradient, (p + 0.5) * u_inv_dims);  // precomputed central differences (+ w)
    smp.grad = g4.xyz;
    smp.gw = g4.w;
#  else
    smp.grad = fab_gradient(p);
#  endif
    smp.light = fab_light(smp.grad, ray.view_world);
    col = col * smp.light.x + smp.light.y;  // fab_shade(col, smp.grad, ray.view_world)
#endif
    col = fab_hook_shade(col, smp, ray);
#ifdef USE_NORMALS
    float nw = (1.0 - s.acc.a) * a;  // the weight this sample's colour gets
    if (nw > s.n_wmax) {
      s.n_wmax = nw;
      s.n_pmax = p;
#  ifdef USE_SHADING
      s.n_gmax = smp.grad;
#  endif
    }
#endif
    s.acc.rgb += (1.0 - s.acc.a) * a * col;
    s.acc.a += (1.0 - s.acc.a) * a;
    if (s.depth == BACKGROUND_DEPTH && s.acc.a >= u_depth_opacity) {
      s.depth = t / ray.dlen;
    }
#ifdef USE_SELECTION
    if (!s.picked) {
      s.picked = true;
      s.pick_p = p;
      s.pick_t = t;
    }
#endif
    fab_hook_composited(smp, a, s.acc, ray);
  }
  return s.acc.a > u_ert;  // early ray termination (tested at every visible sample: acc only grows where c.a > 0,
                           // and u_ert >= 0.5, so it stops where the template's test inside the branch stopped,
                           // and the compiled code has no extra phi)
}

void fab_mode_finish(FabModeState s, FabRay ray, out vec4 acc, out float depth)
{
  acc = s.acc;
  depth = s.depth;
}

#ifdef USE_SELECTION
bool fab_mode_pick(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out float t)
{
  p = s.pick_p;
  t = s.pick_t;
  return s.picked;
}
#endif

#ifdef USE_NORMALS
// The sample with the largest compositing weight (unshaded variants: its gradient fetched here, once per ray).
bool fab_mode_normal_sample(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out vec3 g)
{
  p = s.n_pmax;
  g = s.n_gmax;
  if (!(s.n_wmax > 0.0)) {
    return false;
  }
#  ifndef USE_SHADING
  g = fab_gradient(s.n_pmax);
#  endif
  return true;
}
#endif
