// Fabrica ray-march template. One fragment per pixel of a full-screen triangle.
// Everything is in the volume's voxel index space: voxel centres at integer (i, j, k), the box spans
// [-0.5, dims - 0.5]. Samples sit at t_k = t_enter + (k + jitter) * u_step along the normalised ray.
// Variants are chosen by defines (compiled only when a scene uses them):
//   MODE_DVR           front-to-back compositing with a post-classified 1D TF
//   USE_SHADING        Blinn-Phong with central-difference gradients (headlight)
//   USE_GRADIENT_TEX   gradients precomputed at voxel centres (RGBA16F), 1 fetch instead of 6: the same field,
//                      since trilinear interpolation commutes with whole-voxel central differences
//   USE_ESS            empty-space skipping over occupancy bricks of size ESS_BRICK
//   USE_JITTER         deterministic per-pixel ray start offset
// Effects add their includes and fill the hooks below (each hook is a no-op unless defined):
//   FAB_HOOK_DECL      declarations at file scope
//   FAB_HOOK_SHADE(col, p, t, grad, alpha)   modify the shaded colour of a sample (alpha: its TF opacity)
//   FAB_HOOK_COMPOSITED(acc, t, dlen) after a DVR sample was composited into acc (e.g. VOM depth)
//   FAB_HOOK_END(acc)  after the march, before writing

#include "common.glsl"
#ifndef MODE_DVR
// Non-compositing modes (MIP family, DeMIP...) live in modes.glsl: it defines
//   struct FabModeState; void fab_mode_init(inout FabModeState s);
//   bool fab_mode_sample(inout FabModeState s, float v, vec3 p, float t, float dlen)  (true = stop the ray)
//   void fab_mode_finish(FabModeState s, vec3 o, vec3 dir, float dlen, out vec4 acc, out float depth)
#  include "modes.glsl"
#endif

float fab_density(vec3 p)
{
  return texture(u_density, (p + 0.5) * u_inv_dims).r;
}

vec4 fab_classify(float v)
{
  float x = clamp(v * u_tf.x + u_tf.y, 0.0, 1.0);
  vec4 c = texture(u_lut, vec2((x * (u_lut_size - 1.0) + 0.5) / u_lut_size, 0.5));
  c.a = clamp(c.a * u_opacity_scale, 0.0, 1.0);
  return c;
}

vec3 fab_gradient(vec3 p)
{
  return 0.5 * vec3(fab_density(p + vec3(1, 0, 0)) - fab_density(p - vec3(1, 0, 0)),
                    fab_density(p + vec3(0, 1, 0)) - fab_density(p - vec3(0, 1, 0)),
                    fab_density(p + vec3(0, 0, 1)) - fab_density(p - vec3(0, 0, 1)));
}

// Blinn-Phong with a headlight (L = V = towards the eye); two-sided; zero gradient -> unlit (ambient+diffuse).
vec3 fab_shade(vec3 col, vec3 grad, vec3 view_world)
{
  vec3 n = mat3(u_normal_matrix) * grad;
  float len2 = dot(n, n);
  float ndl = 1.0;
  float spec = 0.0;
  if (len2 > 1e-20) {
    n *= inversesqrt(len2);
    ndl = abs(dot(n, view_world));
    spec = pow(ndl, u_light.w);
  }
  return col * (u_light.x + u_light.y * ndl) + u_light.z * spec;
}

// The enabled effects' sources (gpu_shaders/effects/<NAME>.glsl) replace the next line (gpu_raycast.py).
//@FAB_EFFECTS

#ifndef FAB_HOOK_SHADE
#  define FAB_HOOK_SHADE(col, p, t, grad, alpha)
#endif
#ifndef FAB_HOOK_COMPOSITED
#  define FAB_HOOK_COMPOSITED(acc, t, dlen)
#endif
#ifndef FAB_HOOK_END
#  define FAB_HOOK_END(acc)
#endif

void main()
{
  vec2 ndc = gl_FragCoord.xy * u_inv_viewport * 2.0 - 1.0;
  vec3 o = u_O0.xyz + ndc.x * u_Ox.xyz + ndc.y * u_Oy.xyz;
  vec3 d = u_D0.xyz + ndc.x * u_Dx.xyz + ndc.y * u_Dy.xyz;
  float dlen = length(d);
  vec3 dir = d / dlen;
  vec2 tb = fab_box_intersect(o, dir, vec3(-0.5), u_dims - 0.5);
  float t0 = max(tb.x, u_clip.x * dlen);
  float t1 = min(tb.y, u_clip.y * dlen);
  vec4 acc = vec4(0.0);
  float depth = BACKGROUND_DEPTH;
#ifndef MODE_DVR
  FabModeState ms;
  fab_mode_init(ms);
#endif
  if (t0 <= t1) {
#ifdef USE_JITTER
    float jit = fab_hash(uvec2(gl_FragCoord.xy), uint(u_seed));
#else
    float jit = 0.0;
#endif
    vec3 view_world = normalize(-(mat3(u_index_to_world) * dir));
    int nsteps = int(floor((t1 - t0) / u_step - jit)) + 1;
    for (int k = 0; k < nsteps; k++) {
      float t = t0 + (float(k) + jit) * u_step;
      vec3 p = o + t * dir;
#ifdef USE_ESS
      ivec3 b = ivec3(floor((p + 0.5) / float(ESS_BRICK)));
      if (texelFetch(u_occupancy, clamp(b, ivec3(0), u_occ_dims - 1), 0).r < 0.5) {
        vec3 blo = vec3(b * ESS_BRICK) - 0.5;
        float texit = fab_box_intersect(o, dir, blo, blo + float(ESS_BRICK)).y;
        int knext = int(ceil((texit - t0) / u_step - jit));
        k = max(k, knext - 1);
        continue;
      }
#endif
      float v = fab_density(p);
#ifdef MODE_DVR
      vec4 c = fab_classify(v);
      if (c.a > 0.0) {
        float a = fab_opacity_correct(c.a, u_step);
        vec3 col = c.rgb;
        vec3 grad = vec3(0.0);
#  ifdef USE_SHADING
#    ifdef USE_GRADIENT_TEX
        vec4 g4 = texture(u_gradient, (p + 0.5) * u_inv_dims);  // precomputed central differences
        grad = g4.xyz;
#      define FAB_GRADIENT_W g4.w  // the gradient texture's w: one interpolated scalar an effect may supply
#    else
        grad = fab_gradient(p);
#    endif
        col = fab_shade(col, grad, view_world);
#  endif
        FAB_HOOK_SHADE(col, p, t, grad, c.a);
        acc.rgb += (1.0 - acc.a) * a * col;
        acc.a += (1.0 - acc.a) * a;
        if (depth == BACKGROUND_DEPTH && acc.a >= u_depth_opacity) {
          depth = t / dlen;
        }
        FAB_HOOK_COMPOSITED(acc, t, dlen);
        if (acc.a > u_ert) {
          break;
        }
      }
#else
      if (fab_mode_sample(ms, v, p, t, dlen)) {
        break;
      }
#endif
    }
  }
#ifndef MODE_DVR
  fab_mode_finish(ms, o, dir, dlen, acc, depth);
#endif
  FAB_HOOK_END(acc);
  out_color = acc;
  out_depth = depth;
}
