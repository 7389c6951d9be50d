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

#define FAB_HOOK_COMPOSITED(acc, t, dlen) vom_composited(acc, t, dlen)
#define FAB_HOOK_END(acc) out_vom = vec2(fab_vom_z, (fab_vom_z == BACKGROUND_DEPTH) ? 0.0 : 1.0)
