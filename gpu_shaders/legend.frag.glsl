/* DeMIP colour-sphere legend (thesis 6.2: "drawn next to the model as a legend"); numpy reference and the
 * conventions: addon/render/modes.py (legend_reference). Full-screen pass over the composited premultiplied
 * image u_color. u_leg = (centre x, centre y, radius in pixels, ambient); u_leg_rot = R^T C (view-space normal
 * -> the colour sphere's local frame, local +z = front). Inside the disc the normal is (q, sqrt(1 - |q|^2)),
 * coloured mix(back, front, (u.z + 1) / 2), Lambert-shaded with a headlight, anti-aliased rim. */

void main()
{
  ivec2 p = ivec2(gl_FragCoord.xy);
  vec4 C = texelFetch(u_color, p, 0);
  vec2 q = (gl_FragCoord.xy - u_leg.xy) / u_leg.z;
  float rho = length(q);
  float cov = clamp((1.0 - rho) * u_leg.z + 0.5, 0.0, 1.0);
  if (cov > 0.0) {
    vec2 qc = rho > 1.0 ? q / rho : q;
    float nz = sqrt(max(1.0 - dot(qc, qc), 0.0));
    vec3 u = mat3(u_leg_rot) * vec3(qc, nz);
    float f = 0.5 * (u.z + 1.0);
    vec3 col = mix(u_leg_back.rgb, u_leg_front.rgb, f) * (u_leg.w + (1.0 - u_leg.w) * nz);
    C = (1.0 - cov) * C + cov * vec4(col, 1.0);
  }
  out_color = C;
}
