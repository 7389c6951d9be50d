/* Extinction-SAT ambient occlusion and soft shadows: the shade hook (Python side, formulas and numpy reference:
 * addon/effects/extao.py). The factor F = (1 - k occ) (1 - ks (1 - T)) was computed at grid points by
 * extao_occ.comp.glsl: with precomputed gradients (and DSAT's occlusion volume not in w) it is the gradient
 * texture's w (s.gw, no fetch of its own; a coarse grid upsampled into w first); else its own R16F grid u_extao,
 * read trilinearly at uv = p * u_extao_scale + u_extao_offset. u_extao_light: xyz the world direction toward the
 * light, w = 1 for the head light (the core's own lighting is shadowed) or 0 for a sun (its diffuse term replaces
 * the head light's; the highlight stays). */
vec3 extao_shade(vec3 col, FabSample s, FabRay ray)
{
#if defined(USE_GRADIENT_TEX) && !defined(DSAT_OCC_VOLUME)
  float F = s.gw;
#else
  float F = texture(u_extao, s.p * u_extao_scale.xyz + u_extao_offset.xyz).r;
#endif
#if defined(EXTAO_SHADOWS) && defined(USE_SHADING)
  if (u_extao_light.w < 0.5) {
    vec3 n = mat3(u_normal_matrix) * s.grad;
    float len2 = dot(n, n);
    float ndl = 1.0;
    if (len2 > 1e-20) {
      ndl = abs(dot(n * inversesqrt(len2), u_extao_light.xyz));
    }
    col += s.tf.rgb * (u_light.x + u_light.y * ndl - s.light.x); /* the sun's diffuse term for the head light's */
  }
#endif
  return col * F;
}
