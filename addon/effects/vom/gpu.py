"""VOM on the GPU: pass 1's uniforms (bind), the maps compute pass and the table's scans (``vom_table_gpu``), the
screen-space pass (``post_gpu``; gpu_shaders/effects/vom/)."""
from __future__ import annotations

from ...lib import sat
from ...render import gpu_util
from .maps import LEVELS, MAX_LABEL, MAX_VOLUMES, depth_range, half_size, label_of, post_runs, vom_indices

PUSH = [("FLOAT", "u_vom_opacity")]
OUTPUTS = [("VEC2", "out_vom", "RG32F")]  # (eye distance of the VOM sample, coverage)
# Only in the label variant (setting ``label`` > 0, define USE_VOM_LABEL): the label id and a second output
# (first-hit eye distance of that label, coverage). The label volume is the core's (needs "labels").
LABEL_DEFINE = "USE_VOM_LABEL"
LABEL_PUSH = [("INT", "u_vom_label")]
LABEL_OUTPUTS = [("VEC2", "out_vom_label", "RG32F")]


def variant_resources(attr, defines):
    """SAMPLERS / PUSH / OUTPUTS of one pass-1 variant: the label resources only in the label variant."""
    base = {"SAMPLERS": [], "PUSH": PUSH, "OUTPUTS": OUTPUTS}[attr]
    if LABEL_DEFINE in defines:
        return base + {"SAMPLERS": [], "PUSH": LABEL_PUSH, "OUTPUTS": LABEL_OUTPUTS}[attr]
    return base


def post_defines(plain) -> dict:
    d = {}
    if plain.get("ao"):
        d["VOM_AO"] = "1"
    if plain.get("halo_external"):
        d["VOM_HALO_EXT"] = "1"
    if plain.get("halo_internal"):
        d["VOM_HALO_INT"] = "1"
    if label_of(plain) > 0 and (plain.get("halo_external") or plain.get("halo_internal")):
        d["VOM_LABEL"] = "1"
    return d


def bind(shader, item, plain, view):
    gpu_util.set_uniform(shader, "u_vom_opacity", float(plain["opacity"]))
    if label_of(plain) > 0:
        if label_of(plain) > MAX_LABEL:
            from ...errors import FabricaError
            raise FabricaError(f"VOM halo label {label_of(plain)} is above the largest label id {MAX_LABEL}")
        gpu_util.set_uniform(shader, "u_vom_label", label_of(plain), kind="int")


_PUSH_POST = [("IVEC2", "u_vom_half"), ("FLOAT", "u_vom_factor_vic"), ("VEC3", "u_vom_color_vic"),
              ("FLOAT", "u_vom_factor_halo"), ("VEC3", "u_vom_color_halo"), ("INT", "u_vom_thr_q")]


_maps_shaders = {}


def release():
    _maps_shaders.clear()


gpu_util.on_release(release)


def _maps_shader(n, label):
    """The maps compute pass for n volumes (one invocation per table texel (x, y) of (W+1) x (H+1))."""
    import gpu
    from ...render import shaders
    key = (n, label)
    sh = _maps_shaders.get(key)
    if sh is not None:
        return sh
    info = gpu.types.GPUShaderCreateInfo()
    info.local_group_size(16, 16, 1)
    info.define("N_VOLUMES", str(n))
    if label:
        info.define("VOM_LABEL", "1")
    slot = 0
    for i in range(n):
        info.sampler(slot, "FLOAT_2D", f"u_vom{i}")
        slot += 1
        if label:
            info.sampler(slot, "FLOAT_2D", f"u_voml{i}")
            slot += 1
    info.image(0, "R32UI", "UINT_3D", "vom_img", qualifiers={"WRITE"})
    info.push_constant("IVEC2", "u_size")
    info.push_constant("VEC2", "u_range")  # near, far
    src = shaders.load_source("effects/vom/vom_maps.comp.glsl")
    fetch = "".join(f"  VOM_TAKE(u_vom{i}, z)\n" for i in range(n))
    fetchl = "".join(f"  VOM_TAKE(u_voml{i}, zl)\n" for i in range(n)) if label else ""
    info.compute_source(src.replace("//@VOM_FETCH", fetch, 1).replace("//@VOM_FETCH_LABEL", fetchl, 1))
    sh = _maps_shaders[key] = shaders.compile_pass(info, "VOM maps pass")
    return sh


def vom_table_gpu(frame, plain):
    """The VOM on the GPU: R32UI (W+1, H+1, 3 or 5): the maps compute pass writes dq, cov (+ the label's) into
    layers 1.. of the zero-padded table, then the compute scans along x and y."""
    import gpu
    from ...errors import FabricaError
    idx = vom_indices(frame.desc.volumes)
    if len(idx) > MAX_VOLUMES:
        raise FabricaError(f"VOM takes at most {MAX_VOLUMES} volumes per frame ({len(idx)} have it)")
    lab = label_of(plain) > 0
    W, H = frame.size
    L = 5 if lab else 3
    tex = gpu.types.GPUTexture((W + 1, H + 1, L), format="R32UI")
    near, far = depth_range([frame.desc.volumes[i] for i in idx], frame.view)
    sh = _maps_shader(len(idx), lab)
    sh.bind()
    for j, i in enumerate(idx):
        sh.uniform_sampler(f"u_vom{j}", frame.layers[i].outputs["out_vom"])
        if lab:
            sh.uniform_sampler(f"u_voml{j}", frame.layers[i].outputs["out_vom_label"])
    sh.image("vom_img", tex)
    # (with no volume taking VOM -- every one in a non-DVR mode -- the compiler drops u_range: skip it, the maps
    # are empty; found by the soak, tools/benches/soak.py)
    gpu_util.set_uniform(sh, "u_size", (W, H), kind="int")
    gpu_util.set_uniform(sh, "u_range", (near, far))
    gpu.compute.dispatch(sh, (W + 1 + 15) // 16, (H + 1 + 15) // 16, 1)
    sat.scan_sat3d_gpu(tex, (L, H + 1, W + 1), axes=(0, 1))
    return tex


def post_gpu(frame, plain):
    """The screen-space pass on the GPU: frame.color -> AO / halos."""
    if not post_runs(frame, plain):
        return
    from ...render import shaders
    W, H = frame.size
    tex = vom_table_gpu(frame, plain)
    frame.extra["vom_table"] = tex
    sh = gpu_util.pass_shader("vom_post", shaders.load_source("effects/vom/vom_post.frag.glsl"),
                              [("FLOAT_2D", "u_color"), ("UINT_3D", "u_vom")], [("VEC4", "out_color")],
                              push=_PUSH_POST, defines=post_defines(plain))
    sx, sy = half_size(plain["size"])
    out = gpu_util.new_target(W, H, "RGBA32F")
    gpu_util.draw_pass(sh, (out,), samplers={"u_color": frame.color, "u_vom": tex}, uniforms={
        "u_vom_factor_vic": float(plain["factor_vic"]), "u_vom_color_vic": tuple(plain["color_vic"]),
        "u_vom_factor_halo": float(plain["factor_halo"]), "u_vom_color_halo": tuple(plain["color_halo"])},
        bind=lambda s: (gpu_util.set_uniform(s, "u_vom_half", (sx, sy), kind="int"),
                        gpu_util.set_uniform(s, "u_vom_thr_q", int(round(plain["halo_threshold"] * LEVELS)))))
    frame.color = out


def read_vom_texture_gpu(tex, H, W, layers=3):
    """Read the VOM texture back (layers, H+1, W+1) uint32 (tests)."""
    return sat.read_uint32_texture_gpu(tex, (layers, H + 1, W + 1))


