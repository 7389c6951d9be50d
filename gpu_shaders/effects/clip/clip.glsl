// Adaptive cross-sections (thesis ch. 7; addon/effects/clip.py has the model and the numpy reference).
// Plane j: Pi_j(p) = dot(u_clip_pj.xyz, p) + u_clip_pj.w, a distance in the scan's mm (p in index space);
// positive = the side cut away. u_clip_reach.xy: the largest Extrusion Distance per plane (mm).
// Defines: CLIP_TWO (a second plane), CLIP_EXTRUDE (some structure is extruded: label table row CLIP =
// (dist A, dist B, connectivity bits, 0)), CLIP_CONNECTED (Prop. 3 mask u_clip_mask, R8 bits), CLIP_OVERLAP
// (the overlap of two extrusions in u_clip_overlap.rgb by .w), CLIP_GHOST (the cut-away part pale: colour mixed to
// white by u_clip_ghost.x, opacity times u_clip_ghost.y; DVR), CLIP_DELTA (mm, the interval's inward margin).

int clip_state = 0;  // of the sample clip_visible accepted last: 0 kept, 1 / 2 / 3 extruded by A / B / both, 4 pale

// The part of the ray where plane a + b t > lim (nothing drawable on that plane's side beyond its reach):
// the open interval (lo, hi), empty when lo >= hi.
void clip_beyond(float a, float b, float lim, inout float lo, inout float hi)
{
  if (abs(b) > 1e-12) {
    float tc = (lim - a) / b;
    if (b > 0.0) {
      lo = max(lo, tc);
    } else {
      hi = min(hi, tc);
    }
  } else if (a <= lim) {
    hi = lo;  // parallel and on the drawable side: no wedge
  }
}

void clip_interval(FabRay ray, inout float t0, inout float t1)
{
  float lo = -3.0e38, hi = 3.0e38;
  clip_beyond(dot(u_clip_p1.xyz, ray.o) + u_clip_p1.w, dot(u_clip_p1.xyz, ray.dir), u_clip_reach.x - CLIP_DELTA,
              lo, hi);
#ifdef CLIP_TWO
  clip_beyond(dot(u_clip_p2.xyz, ray.o) + u_clip_p2.w, dot(u_clip_p2.xyz, ray.dir), u_clip_reach.y - CLIP_DELTA,
              lo, hi);
#endif
  if (lo < hi) {  // the wedge (convex): remove it from [t0, t1] where it touches an end
    if (lo <= t0 && hi >= t1) {
      t1 = t0 - 1.0;
    } else if (lo <= t0 && hi > t0) {
      t0 = hi;
    } else if (hi >= t1 && lo < t1) {
      t1 = lo;
    }
  }
}

#ifdef CLIP_CONNECTED
int clip_mask_bits(vec3 p)
{
  ivec3 q = clamp(ivec3(floor(p + 0.5)), ivec3(0), ivec3(u_dims) - 1);
  return int(texelFetch(u_clip_mask, q, 0).r * 255.0 + 0.5);
}
#endif

bool clip_visible(FabRay ray, vec3 p, float t, int label)
{
  float d1 = dot(u_clip_p1.xyz, p) + u_clip_p1.w;
#ifdef CLIP_TWO
  float d2 = dot(u_clip_p2.xyz, p) + u_clip_p2.w;
  bool kept = d1 <= 0.0 || d2 <= 0.0;
#else
  bool kept = d1 <= 0.0;
#endif
  if (kept) {
    clip_state = 0;
    return true;
  }
  int st = 0;
#if defined(CLIP_EXTRUDE) && defined(USE_LABEL_TABLE)
#  ifdef USE_LABELS
  int lab = label;
#  else
  int lab = fab_label(p);  // USE_LABELS_LAZY: only cut-away samples need their label
#  endif
  // label 0 (not segmented): never extruded, no table fetch (most cut-away samples are air)
  vec4 row = lab == 0 ? vec4(0.0) : fab_label_row(lab, LABEL_ROW_CLIP);
  bool e1 = d1 <= row.x;
#  ifdef CLIP_TWO
  bool e2 = d2 <= row.y;
#  else
  bool e2 = false;
#  endif
#  ifdef CLIP_CONNECTED
  int con = int(row.z + 0.5);
  if (con != 0) {
    int m = clip_mask_bits(p);
    e1 = e1 && ((con & 1) == 0 || (m & 1) != 0);
    e2 = e2 && ((con & 2) == 0 || (m & 2) != 0);
  }
#  endif
  st = (e1 ? 1 : 0) + (e2 ? 2 : 0);
#endif
  if (st != 0) {
    clip_state = st;
    return true;
  }
#if defined(CLIP_GHOST) && defined(MODE_DVR)
  clip_state = 4;
  return true;
#else
  return false;
#endif
}

vec4 clip_classify(vec4 c, FabRay ray, vec3 p, float t, int label)
{
#ifdef CLIP_OVERLAP
  if (clip_state == 3) {
    c.rgb = mix(c.rgb, u_clip_overlap.rgb, u_clip_overlap.w);
  }
#endif
#ifdef CLIP_GHOST
  if (clip_state == 4) {
    c.rgb = mix(c.rgb, vec3(1.0), u_clip_ghost.x);
    c.a *= u_clip_ghost.y;
  }
#endif
  return c;
}
