// Fabrica ray-march template. One fragment per pixel of a full-screen triangle.
// Everything is in the volume's voxel index space: voxel centres at integer (i, j, k), the box spans
// [-0.5, dims - 0.5]. Samples sit at t_k = t0 + (k + jitter) * u_step along the normalised ray.
// The render mode is one file of gpu_shaders/modes/ (dvr, mip, minip, lmip, mida, demip: addon/render/modes.py
// MODE_GLSL), which the variant builder puts in below the hook chains; main calls its functions, the mode interface:
//   struct FabModeState    the mode's per-ray state
//   void fab_mode_init(inout FabModeState s)
//   bool fab_mode_sample(inout FabModeState s, FabRay ray, vec3 p, float t, int k, int label, float v)
//                          one visible sample (density v); true = stop the ray
//   void fab_mode_finish(FabModeState s, FabRay ray, out vec4 acc, out float depth)
//                          the pixel: premultiplied colour and camera depth (BACKGROUND_DEPTH: nothing)
//   bool fab_mode_pick(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out float t)           (USE_SELECTION)
//                          the sample that gave the pixel (false: none), for the selection buffer
//   bool fab_mode_normal_sample(FabModeState s, FabRay ray, vec4 acc, out vec3 p, out vec3 g)   (USE_NORMALS)
//                          where the normal map looks (false: nowhere) and the gradient there
// Variants are chosen by defines (compiled only when a scene uses them):
//   MODE_<mode>        the render mode (the mode file is chosen by it; effects may test MODE_DVR)
//   USE_SHADING        Blinn-Phong with central-difference gradients (headlight)
//   USE_GRADIENT_TEX   gradients precomputed at voxel centres (RGBA16F), 1 fetch instead of 6: the same field,
//                      since trilinear interpolation commutes with whole-voxel central differences
//   USE_ESS            empty-space skipping over occupancy bricks of size ESS_BRICK
//   USE_JITTER         deterministic per-pixel ray start offset
//   USE_LABELS         the label volume (R16 unorm ids, nearest voxel): FabSample.label, the hooks' label
//   USE_LABELS_LAZY    fab_label(p) and the label table for effects that fetch labels only where they need them
//                      (every sample's label stays 0)
//   USE_LABEL_TABLE    per-label table rows (fab_label_row): LABEL_ROW_COLOR, LABEL_ROW_VISIBLE, effects' rows
//   USE_LABEL_COLOR    per-label colour override of the TF colour (row LABEL_ROW_COLOR: rgb, weight), DVR
//   USE_LABEL_HIDE     per-label visibility (row LABEL_ROW_VISIBLE: x < 0.5 = hidden), every mode
//   USE_SELECTION      selection buffer: out_sel_pos = (index-space position, camera depth) and
//                      out_sel_label = label id (-1: no sample) of the mode's picked sample (DVR: the first
//                      visible sample with opacity)
//   USE_NORMALS        normal map out_normal = (structure id, packed unit world normal towards the eye) at the
//                      mode's normal sample (DVR: the largest compositing weight; the others: the picked sample):
//                      its label and gradient, looked up once per ray; the normal octahedral, 12 + 12 bits in one
//                      exact float (-1: none); (-1, -1): no sample (render/maps.py)
//   USE_LABEL_TEXTURE  the label volume for one lookup per ray (fab_label) without USE_LABELS' per-sample fetch
// Hooks (addon/render/hooks.py has the table): the generated chains fab_hook_<name> call every enabled
// effect's implementor in registry order; their prototypes, the effects' sources and the chains replace the
// //@FAB_* lines below.
// Blender 5's GLSL preprocessor rewrites this source (docs/architecture.md, "The shader source and Blender's
// preprocessor"): gpu_raycast.fragment_source strips the comments before Blender sees it.

#include "common.glsl"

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
// fab_light gives the lighting (A, B) with Phong(col) = col * A + B (FabSample.light: effects shade other colours
// at the sample without recomputing it).
vec2 fab_light(vec3 grad, vec3 view_world)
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
  return vec2(u_light.x + u_light.y * ndl, u_light.z * spec);
}

vec3 fab_shade(vec3 col, vec3 grad, vec3 view_world)
{
  vec2 l = fab_light(grad, view_world);
  return col * l.x + l.y;
}

#if defined(USE_LABELS) || defined(USE_LABELS_LAZY) || defined(USE_LABEL_TEXTURE)
// Label id of the nearest voxel (R16 unorm holds id / 65535 exactly; ids <= 65535).
int fab_label(vec3 p)
{
  ivec3 q = clamp(ivec3(floor(p + 0.5)), ivec3(0), ivec3(u_dims) - 1);
  return int(texelFetch(u_labels, q, 0).r * 65535.0 + 0.5);
}
#endif
#ifdef USE_LABEL_TABLE
// Row `row` of the per-label table (RGBA32F, 256 ids per texture row, u_label_rows texture rows per table row).
vec4 fab_label_row(int label, int row)
{
  int id = clamp(label, 0, u_label_max);
  return texelFetch(u_label_table, ivec2(id & 255, (id >> 8) + row * u_label_rows), 0);
}
#endif

#ifdef USE_NORMALS
// A unit vector in octahedral coordinates, 12 bits each, packed into one float holding an integer < 2^24 (exact).
float fab_pack_normal(vec3 n)
{
  n /= abs(n.x) + abs(n.y) + abs(n.z);
  vec2 e = n.z >= 0.0 ? n.xy : (1.0 - abs(n.yx)) * vec2(n.x >= 0.0 ? 1.0 : -1.0, n.y >= 0.0 ? 1.0 : -1.0);
  vec2 q = floor(clamp(e * 0.5 + 0.5, 0.0, 1.0) * 4095.0 + 0.5);
  return q.x * 4096.0 + q.y;
}

// The normal map (issue 11) at index-space point p with index-space gradient g: (the label there: 0 without
// labels; the packed unit world-space normal, turned towards the eye; -1 for a zero gradient -- the same 1e-20
// cut as fab_shade).
vec2 fab_normal_at(vec3 p, vec3 g, vec3 view_world)
{
  vec3 n = mat3(u_normal_matrix) * g;
  float len2 = dot(n, n);
  float pn = -1.0;
  if (len2 > 1e-20) {
    n *= inversesqrt(len2);
    pn = fab_pack_normal(dot(n, view_world) < 0.0 ? -n : n);
  }
#  if defined(USE_LABELS) || defined(USE_LABEL_TEXTURE)
  return vec2(float(fab_label(p)), pn);
#  else
  return vec2(0.0, pn);
#  endif
}
#endif

//@FAB_PROTOTYPES
//@FAB_EFFECTS
//@FAB_CHAINS
//@FAB_MODE

void main()
{
  vec2 ndc = gl_FragCoord.xy * u_inv_viewport * 2.0 - 1.0;
  vec3 o = u_O0.xyz + ndc.x * u_Ox.xyz + ndc.y * u_Oy.xyz;
  vec3 d = u_D0.xyz + ndc.x * u_Dx.xyz + ndc.y * u_Dy.xyz;
  FabRay ray;
  ray.o = o;
  ray.dlen = length(d);
  ray.dir = d / ray.dlen;
  vec2 tb = fab_box_intersect(o, ray.dir, vec3(-0.5), u_dims - 0.5);
  float t0 = max(tb.x, u_clip.x * ray.dlen);
  float t1 = min(tb.y, u_clip.y * ray.dlen);
#ifdef USE_JITTER
  ray.jit = fab_hash(uvec2(gl_FragCoord.xy), uint(u_seed));
#else
  ray.jit = 0.0;
#endif
  ray.oc = u_oc_scale * length(mat3(u_index_to_mm) * ray.dir);  // step length in reference lengths
  ray.view_world = normalize(-(mat3(u_index_to_world) * ray.dir));
  ray.t0 = t0;
  ray.t1 = t1;
  fab_hook_interval(ray, t0, t1);
  ray.t0 = t0;
  ray.t1 = t1;
  FabModeState ms;
  fab_mode_init(ms);
  if (t0 <= t1) {
    int nsteps = int(floor((t1 - t0) / u_step - ray.jit)) + 1;
    for (int k = 0; k < nsteps; k++) {
      float t = t0 + (float(k) + ray.jit) * u_step;
      vec3 p = o + t * ray.dir;
#ifdef USE_ESS
      ivec3 b = ivec3(floor((p + 0.5) / float(ESS_BRICK)));
      if (texelFetch(u_occupancy, clamp(b, ivec3(0), u_occ_dims - 1), 0).r < 0.5) {
        vec3 blo = vec3(b * ESS_BRICK) - 0.5;
        float texit = fab_box_intersect(o, ray.dir, blo, blo + float(ESS_BRICK)).y;
        int knext = int(ceil((texit - t0) / u_step - ray.jit));
        k = max(k, knext - 1);
        continue;
      }
#endif
      int label = 0;
#ifdef USE_LABELS
      label = fab_label(p);
#endif
#ifdef USE_LABEL_HIDE
      if (fab_label_row(label, LABEL_ROW_VISIBLE).x < 0.5) {
        continue;
      }
#endif
      if (!fab_hook_visible(ray, p, t, label)) {
        continue;
      }
      if (fab_mode_sample(ms, ray, p, t, k, label, fab_density(p))) {
        break;
      }
    }
  }
  vec4 acc;
  float depth;
  fab_mode_finish(ms, ray, acc, depth);
#ifdef USE_NORMALS
  vec2 nmap = vec2(-1.0);  // (-1, -1): no sample
  vec3 pn;
  vec3 gn;
  if (fab_mode_normal_sample(ms, ray, acc, pn, gn)) {  // one label fetch per ray
    nmap = fab_normal_at(pn, gn, ray.view_world);
  }
#endif
#ifdef USE_SELECTION
  vec4 sel_pos = vec4(0.0, 0.0, 0.0, BACKGROUND_DEPTH);
  float sel_label = -1.0;
  vec3 ps;
  float ts;
  if (fab_mode_pick(ms, ray, acc, ps, ts)) {
    sel_pos = vec4(ps, ts / ray.dlen);
#  ifdef USE_LABELS
    sel_label = float(fab_label(ps));
#  else
    sel_label = 0.0;
#  endif
  }
#endif
  fab_hook_end(ray, acc, depth);
  out_color = acc;
  out_depth = depth;
#ifdef USE_SELECTION
  out_sel_pos = sel_pos;
  out_sel_label = sel_label;
#endif
#ifdef USE_NORMALS
  out_normal = nmap;
#endif
}
