/* Summed-area table build on the GPU (Fabrica, addon/lib/sat.py: build_sat3d_gpu).
 *
 * Table convention: exclusive with a zero pad. For a volume q of nx*ny*nz voxels the R32UI table has
 * (nx+1)*(ny+1)*(nz+1) texels and S(x, y, z) = sum of q over [0, x) x [0, y) x [0, z); the planes x=0, y=0, z=0 are 0.
 * uint arithmetic wraps mod 2^32 (GLSL spec), so the table equals numpy's uint32 cumsum bit for bit.
 *
 * Two variants (Blender prepends #version 430 and the declarations from GPUShaderCreateInfo):
 *   SAT_CONVERT: src_img (R32F, read) -> sat_img (R32UI, write). One invocation per texel of an x-row;
 *                rows are work groups (y, z). bitpattern=1: floatBitsToUint (bit-exact copy of a uint32 array
 *                uploaded as R32F); bitpattern=0: uint(value) (q uploaded as float values, exact below 2^24).
 *                pad=1 writes src(p - 1) at p and 0 on the planes x=0, y=0, z=0.
 *   default:     in-place inclusive prefix sum of sat_img along `axis` (0=x, 1=y, 2=z). One invocation scans
 *                one whole line; the two other axes index the line (first: global x, second: work group y).
 *                One dispatch per axis; Blender's gpu.compute.dispatch inserts the image barriers between them.
 * push constants: size = the table's size (x, y, z).
 */
#ifdef SAT_CONVERT
void main()
{
  ivec3 p = ivec3(gl_GlobalInvocationID);
  if (p.x >= size.x || p.y >= size.y || p.z >= size.z) {
    return;
  }
  uint v = 0u;
  ivec3 s = p - ivec3(pad);
  if (all(greaterThanEqual(s, ivec3(0)))) {
    float f = imageLoad(src_img, s).r;
    v = (bitpattern != 0) ? floatBitsToUint(f) : uint(round(f));
  }
  imageStore(sat_img, p, uvec4(v));
}
#else
void main()
{
  int u = int(gl_GlobalInvocationID.x);
  int w = int(gl_GlobalInvocationID.y);
  ivec3 p;
  ivec3 step;
  int n;
  if (axis == 0) {
    if (u >= size.y || w >= size.z) {
      return;
    }
    p = ivec3(0, u, w);
    step = ivec3(1, 0, 0);
    n = size.x;
  }
  else if (axis == 1) {
    if (u >= size.x || w >= size.z) {
      return;
    }
    p = ivec3(u, 0, w);
    step = ivec3(0, 1, 0);
    n = size.y;
  }
  else {
    if (u >= size.x || w >= size.y) {
      return;
    }
    p = ivec3(u, w, 0);
    step = ivec3(0, 0, 1);
    n = size.z;
  }
  uint acc = 0u;
  for (int t = 0; t < n; t++) {
    acc += imageLoad(sat_img, p).r;
    imageStore(sat_img, p, uvec4(acc));
    p += step;
  }
}
#endif
