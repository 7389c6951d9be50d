"""Running the coarse-grid upsampling pass (gpu_shaders/effects/dsat/dsat_upsample.comp.glsl): a grid of step r
(R16F, point j at voxel r j) interpolated trilinearly into the w of the RGBA16F gradient texture at every voxel of
the needed bricks. Shared by DSAT's occlusion grid and the extinction AO's factor grid (each compiles the shader
with the same interface: samplers u_grid_occ, u_needed, image occ_img, push constants u_dims, u_step). GPU
context only; no bpy."""
from __future__ import annotations


def dispatch(sh, grid, needed, target, shape_zyx, r, grid_dims_xyz, group):
    """Bind ``grid`` (the coarse grid), ``needed`` (the brick mask), ``target`` (the gradient texture) and run
    ``sh`` with one invocation per grid cell (work groups of ``group``^3)."""
    import gpu
    nz, ny, nx = shape_zyx
    sh.bind()
    sh.uniform_sampler("u_grid_occ", grid)
    sh.uniform_sampler("u_needed", needed)
    sh.image("occ_img", target)
    sh.uniform_int("u_dims", (nx, ny, nz))
    sh.uniform_int("u_step", int(r))
    mx, my, mz = grid_dims_xyz
    gpu.compute.dispatch(sh, -(-mx // group), -(-my // group), -(-mz // group))
