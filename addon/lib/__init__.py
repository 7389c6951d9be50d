"""Libraries the effects share (no effect of their own, no bpy at import): ``sat`` -- exact uint32 summed-area
tables (numpy builds and box sums, the GPU builds; GLSL in gpu_shaders/lib/sat*.glsl; docs/sat.md), used by
DSAT, VOM, unsharp masking's hierarchy and the extinction-SAT occlusion; ``upsample`` -- running the coarse-grid
upsampling pass into the gradient texture's w (DSAT and the extinction AO)."""
