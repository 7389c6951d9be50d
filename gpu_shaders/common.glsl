// Shared types and helpers of the Fabrica ray caster. Included once by raycast.frag.glsl.

// One ray through one volume, in the volume's voxel index space (voxel centres at integers).
// Hooks receive it by value; only the interval hook changes t0 / t1 (through its own inout arguments).
struct FabRay {
  vec3 o;           // origin
  vec3 dir;         // unit direction
  float dlen;       // length of the unnormalised direction: t / dlen = camera depth (the Depth pass's units)
  float t0;         // first and last ray parameter where something can be drawn (after the interval hooks)
  float t1;
  float jit;        // jitter, in steps: sample k sits at t0 + (k + jit) * u_step
  float oc;         // opacity-correction exponent of one step: its physical length / the reference length
  vec3 view_world;  // unit vector towards the eye, world space (shading)
};

// One sample along a ray. Built by the core before the shade / composited hooks.
struct FabSample {
  vec3 p;      // index-space position
  float t;     // ray parameter
  int k;       // step index
  float v;     // normalised density (0..1 over the volume's value range)
  vec4 tf;     // TF colour and opacity per reference length (before opacity correction)
  vec3 grad;   // central-difference gradient in index space (0 when unshaded)
  float gw;    // the gradient texture's w: one voxel-centred scalar an effect may supply (0 otherwise)
  int label;   // label id of the nearest voxel (0 without a label volume in this variant)
  vec2 light;  // the sample's lighting (A, B): its Phong colour is tf.rgb * A + B (unshaded: (1, 0))
};

// Ray / axis-aligned box intersection; returns (t_enter, t_exit), empty when x > y.
vec2 fab_box_intersect(vec3 o, vec3 dir, vec3 lo, vec3 hi)
{
  // Zero direction components would give 0 * inf = NaN for origins on a face plane (an orthographic camera
  // along an axis): use a tiny finite slope instead, which moves nothing measurable.
  vec3 safe = mix(dir, mix(vec3(1e-12), vec3(-1e-12), lessThan(dir, vec3(0.0))), lessThan(abs(dir), vec3(1e-12)));
  vec3 inv = 1.0 / safe;
  vec3 ta = (lo - o) * inv;
  vec3 tb = (hi - o) * inv;
  vec3 tmin = min(ta, tb);
  vec3 tmax = max(ta, tb);
  return vec2(max(max(tmin.x, tmin.y), tmin.z), min(min(tmax.x, tmax.y), tmax.z));
}

// Numerically stable helpers (GLSL has no log1p/expm1).
float fab_log1p(float x)
{
  return abs(x) < 1e-4 ? x * (1.0 - x * (0.5 - x / 3.0)) : log(1.0 + x);
}
float fab_expm1(float y)
{
  return abs(y) < 1e-3 ? y * (1.0 + y * (0.5 + y / 6.0)) : exp(y) - 1.0;
}
// Opacity correction a' = 1 - (1 - a)^e for a step whose physical length is e reference lengths; stable for
// tiny steps and a -> 1.
float fab_opacity_correct(float a, float e)
{
  a = clamp(a, 0.0, 1.0 - 1e-6);
  return -fab_expm1(e * fab_log1p(-a));
}

// Deterministic per-pixel jitter in [0, 1) (PCG hash).
float fab_hash(uvec2 p, uint seed)
{
  uint v = p.x * 1973u + p.y * 9277u + seed * 26699u;
  v = v * 747796405u + 2891336453u;
  uint w = ((v >> ((v >> 28u) + 4u)) ^ v) * 277803737u;
  w = (w >> 22u) ^ w;
  return float(w >> 8) * (1.0 / 16777216.0);
}
