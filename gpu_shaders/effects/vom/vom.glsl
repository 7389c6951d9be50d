/* VOM pass 1 (thesis 5.2.1; Python side and numpy reference: addon/effects/vom/, docs/vom.md).
 * Hooks composited (vom_composited) and end (vom_end); compiled only into variants with USE_VOM (DVR only).
 * Besides colour and Depth, the ray march writes out_vom = (eye distance of the first sample where the
 * accumulated opacity reaches min(u_vom_opacity, u_ert), coverage): the Depth pass's units, BACKGROUND_DEPTH and
 * coverage 0 where no sample reaches it (a ray stopped by early termination counts as full). The normalisation
 * to the thesis convention (1 = nearest, 0 = farthest/background) happens once per view over all VOM volumes
 * (the maps pass), so several volumes share one depth scale. */
float fab_vom_z = BACKGROUND_DEPTH;

#ifdef USE_VOM_LABEL
/* Label variant (setting label > 0): out_vom_label = (eye distance, coverage) of the label's VOM sample as if
 * the label were rendered alone: the samples whose label (FabSample.label, the core's label volume) is
 * u_vom_label are composited on their own (opacity fab_vom_al, the same corrected opacities) and the depth is
 * taken where that opacity reaches min(u_vom_opacity, u_ert). It must not depend on what lies in front of the
 * label, so a ray stopped by early termination before that marches on over the rest of its samples (the same
 * t_k), looking at visible label samples only (vom_label_end). */
float fab_vom_zl = BACKGROUND_DEPTH;
float fab_vom_al = 0.0;  /* the label's own accumulated opacity */
int fab_vom_k = -1;      /* index of the last composited sample */

void vom_label_sample(float a, float t, float dlen)
{
  fab_vom_al += (1.0 - fab_vom_al) * a;
  if (fab_vom_al >= min(u_vom_opacity, u_ert)) {
    fab_vom_zl = t / dlen;
  }
}

void vom_label_end(vec4 acc, FabRay ray)
{
  if (fab_vom_zl == BACKGROUND_DEPTH && fab_vom_k >= 0 && acc.a > u_ert) { /* stopped early */
    int nsteps = int(floor((ray.t1 - ray.t0) / u_step - ray.jit)) + 1;
    for (int k = fab_vom_k + 1; k < nsteps; k++) {
      float t = ray.t0 + (float(k) + ray.jit) * u_step;
      vec3 p = ray.o + t * ray.dir;
      int label = fab_label(p);
      if (label == u_vom_label && fab_hook_visible(ray, p, t, label)) {
        float ca = fab_classify(fab_density(p)).a;
        if (ca > 0.0) {
          vom_label_sample(fab_opacity_correct(ca, ray.oc), t, ray.dlen);
          if (fab_vom_zl != BACKGROUND_DEPTH) {
            break;
          }
        }
      }
    }
  }
  out_vom_label = vec2(fab_vom_zl, (fab_vom_zl == BACKGROUND_DEPTH) ? 0.0 : 1.0);
}
#endif

void vom_composited(FabSample s, float a, vec4 acc, FabRay ray)
{
  if (fab_vom_z == BACKGROUND_DEPTH && acc.a >= min(u_vom_opacity, u_ert)) {
    fab_vom_z = s.t / ray.dlen;
  }
#ifdef USE_VOM_LABEL
  if (fab_vom_zl == BACKGROUND_DEPTH && s.label == u_vom_label) {
    vom_label_sample(a, s.t, ray.dlen);
  }
  fab_vom_k = s.k;
#endif
}

void vom_end(FabRay ray, inout vec4 acc, inout float depth)
{
  out_vom = vec2(fab_vom_z, (fab_vom_z == BACKGROUND_DEPTH) ? 0.0 : 1.0);
#ifdef USE_VOM_LABEL
  vom_label_end(acc, ray);
#endif
}
