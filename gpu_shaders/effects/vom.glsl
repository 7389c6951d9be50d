/* VOM pass 1 (thesis 5.2.1; Python side and numpy reference: addon/effects/vom.py, docs/vom.md).
 * Compiled only into variants with USE_VOM (DVR only). Besides colour and Depth, the ray march writes
 * out_vom = (eye distance of the first sample where the accumulated opacity reaches u_vom_opacity, coverage):
 * the same units as the Depth pass (camera-space depth), BACKGROUND_DEPTH and coverage 0 where no sample
 * reaches it. The threshold is min(u_vom_opacity, u_ert): a ray stopped by early termination counts as
 * full. The normalisation to the thesis convention (1 = nearest, 0 = farthest/background) happens once per
 * view over all VOM volumes (vom.vom_maps), so several volumes share one depth scale. */
float fab_vom_z = BACKGROUND_DEPTH;

void vom_composited(vec4 acc, float t, float dlen)
{
  if (fab_vom_z == BACKGROUND_DEPTH && acc.a >= min(u_vom_opacity, u_ert)) {
    fab_vom_z = t / dlen;
  }
}

#ifdef USE_VOM_LABEL
/* Label variant (setting label > 0): out_vom_label = (eye distance, coverage) of the label's VOM sample as if
 * the label were rendered alone: the samples whose nearest voxel has label u_vom_label are composited on their
 * own (opacity fab_vom_al, the same corrected opacities) and the depth is taken where that opacity reaches
 * min(u_vom_opacity, u_ert), like out_vom. It must not depend on what lies in front of the label, so a ray
 * stopped by early termination before that marches on over the rest of its samples (the same t_k), looking at
 * label samples only (vom_label_end). The hooks use the ray-march template's locals p, a, k, jit (loop) and
 * o, dir, t0, t1 (main): see raycast.frag.glsl. */
float fab_vom_zl = BACKGROUND_DEPTH;
float fab_vom_al = 0.0;  /* the label's own accumulated opacity */
int fab_vom_k = -1;      /* index of the last composited sample */
float fab_vom_jit = 0.0; /* the ray's jitter */

bool vom_is_label(vec3 p)
{
  ivec3 q = clamp(ivec3(floor(p + 0.5)), ivec3(0), ivec3(u_dims) - 1);
  return int(texelFetch(u_vom_labels, q, 0).r * 65535.0 + 0.5) == u_vom_label;
}

void vom_label_sample(vec3 p, float a, float t, float dlen)
{
  fab_vom_al += (1.0 - fab_vom_al) * a;
  if (fab_vom_al >= min(u_vom_opacity, u_ert)) {
    fab_vom_zl = t / dlen;
  }
}

void vom_label_composited(vec3 p, float a, float t, float dlen, int k, float jit)
{
  if (fab_vom_zl == BACKGROUND_DEPTH && vom_is_label(p)) {
    vom_label_sample(p, a, t, dlen);
  }
  fab_vom_k = k;
  fab_vom_jit = jit;
}

void vom_label_end(vec4 acc, vec3 o, vec3 dir, float t0, float t1, float dlen)
{
  if (fab_vom_zl == BACKGROUND_DEPTH && fab_vom_k >= 0 && acc.a > u_ert) { /* stopped early */
    int nsteps = int(floor((t1 - t0) / u_step - fab_vom_jit)) + 1;
    for (int k = fab_vom_k + 1; k < nsteps; k++) {
      float t = t0 + (float(k) + fab_vom_jit) * u_step;
      vec3 p = o + t * dir;
      if (vom_is_label(p)) {
        float ca = fab_classify(fab_density(p)).a;
        if (ca > 0.0) {
          vom_label_sample(p, fab_opacity_correct(ca, u_step), t, dlen);
          if (fab_vom_zl != BACKGROUND_DEPTH) {
            break;
          }
        }
      }
    }
  }
  out_vom_label = vec2(fab_vom_zl, (fab_vom_zl == BACKGROUND_DEPTH) ? 0.0 : 1.0);
}

#  define FAB_HOOK_COMPOSITED(acc, t, dlen) \
    vom_composited(acc, t, dlen); \
    vom_label_composited(p, a, t, dlen, k, jit)
#  define FAB_HOOK_END(acc) \
    out_vom = vec2(fab_vom_z, (fab_vom_z == BACKGROUND_DEPTH) ? 0.0 : 1.0); \
    vom_label_end(acc, o, dir, t0, t1, dlen)
#else
#  define FAB_HOOK_COMPOSITED(acc, t, dlen) vom_composited(acc, t, dlen)
#  define FAB_HOOK_END(acc) out_vom = vec2(fab_vom_z, (fab_vom_z == BACKGROUND_DEPTH) ? 0.0 : 1.0)
#endif
