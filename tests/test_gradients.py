"""Shading gradients: the precomputed RGBA16F texture against numpy, and the policy that decides when a volume reads
it (desc.gradient_policy / use_gradient_texture; render/gpu_raycast.build_deferred_gradients): Auto precomputes up to
256^3 and defers above, "After the First Frame" forces the deferred policy at any size (docs/performance.md)."""
import bpy
import numpy as np
import pytest

from helpers import add_camera, add_volume, compare_covered, desc_from_scene, in_gpu_context, render, setup_render


def _cached_gradient(R, key):
    return R.gpu_util.peek(("gradient", key)) is not None


@pytest.mark.parametrize("shape", [(13, 22, 37), (9, 8, 4), (5, 3, 1)])
def test_gradient_texture_bit_equal_to_numpy(fab, shape):
    """The compute pass (runs of voxels along x, the x neighbours carried along) stores exactly the numpy central
    differences of the unorm16 density rounded to float16, w = 0: odd sizes (a run cut short at the x edge, work
    groups cut at every edge), a one-voxel-thick axis (both neighbours clamped), the extremes (0 next to 65535:
    a gradient of 0.5, the largest) and a flat region (exactly 0)."""
    R = fab.addon.render
    nz, ny, nx = shape
    rng = np.random.default_rng(1)
    arr = rng.normal(0.0, 300.0, shape).astype(np.float32)
    arr[:, :, : nx // 2] = -1000.0  # flat: zero gradient in x, y, z inside
    arr[0, 0, -1], arr[-1, -1, -1] = -3000.0, 5000.0  # the value range's ends
    if nx >= 6:
        arr[nz // 2, ny // 2, -3], arr[nz // 2, ny // 2, -1] = -3000.0, 5000.0  # 0 and 65535 two voxels apart
    item = R.desc.VolumeItem(key=("grad-bits", shape), array=arr, index_to_world=np.diag([0.7, 0.7, 2.0, 1.0]),
                             lut=np.ones((4, 4)), window=(-1000.0, 1000.0))
    got = in_gpu_context(lambda dg: R.gpu_util.read_3d(R.gpu_raycast.gradient_texture(item), shape, channels=4))
    vmin, vmax = float(arr.min()), float(arr.max())
    vol = R.desc.quantize_unorm16(arr, vmin, vmax).astype(np.float64) / 65535.0
    for c in range(3):
        want = R.sampling.gradient_volume(vol, c).astype(np.float16).astype(np.float32)
        assert np.array_equal(got[..., c], want), (c, np.abs(got[..., c] - want).max())
    assert np.all(got[..., 3] == 0.0)
    if nx >= 6:
        assert got[nz // 2, ny // 2, -2, 0] == np.float32(0.5)
    assert np.all(got[1:-1, 1:-1, 1:nx // 2 - 1, :3] == 0.0)


def test_auto_policy_by_size(fab):
    """Auto: the texture from the first frame up to 256^3 voxels, deferred above (any shape of that many voxels);
    the settings force each policy at any size; a deferred volume reads the texture exactly when it is cached."""
    D = fab.addon.render.desc
    S = D.RenderSettings

    def item(shape):  # a zero-stride view: the policy looks at the size only
        return D.VolumeItem(key=("policy", shape), array=np.broadcast_to(np.float32(0), shape),
                            index_to_world=np.eye(4), lut=np.ones((2, 4)), window=(0, 1))
    small, edge, big, flat = item((256, 256, 256)), item((64, 512, 512)), item((257, 256, 256)), item((1, 4096, 4097))
    assert D.gradient_policy(small, S(gradients="AUTO")) == "TEXTURE"
    assert D.gradient_policy(edge, S(gradients="AUTO")) == "TEXTURE"  # exactly 2^24
    assert D.gradient_policy(big, S(gradients="AUTO")) == "DEFERRED"
    assert D.gradient_policy(flat, S(gradients="AUTO")) == "DEFERRED"
    for it in (small, big):
        assert D.gradient_policy(it, S(gradients="PRECOMPUTED")) == "TEXTURE"
        assert D.gradient_policy(it, S(gradients="ON_THE_FLY")) == "ON_THE_FLY"
        assert D.gradient_policy(it, S(gradients="AFTER_FIRST")) == "DEFERRED"
    assert D.use_gradient_texture(small, S()) and not D.use_gradient_texture(big, S())
    assert not D.use_gradient_texture(small, S(gradients="AFTER_FIRST"))
    assert not D.use_gradient_texture(big, S(gradients="ON_THE_FLY"))
    assert D.use_gradient_texture(big, S(gradients="PRECOMPUTED"))
    items = bpy.context.scene.fabrica.bl_rna.properties["gradients"].enum_items
    assert set(D.GRADIENT_MODES) == {i.identifier for i in items}


def _scene(fab, tmp_out, n=40):
    """The Shepp-Logan head as CT on an anisotropic grid, like a real scan: every other slice of the n^3 head
    (n x n x n/2 voxels, 2x the spacing along z)."""
    from samples import phantoms
    arr, aff, _meta = phantoms.shepp_logan_3d(n, antialias=True)
    aff = aff @ np.diag([1.0, 1.0, 2.0, 1.0])
    obj = add_volume(fab, np.ascontiguousarray(arr[::2]), aff, tmp_out, preset="CT_SKIN_BONE", scale=0.01,
                     modality="CT")
    add_camera((1.0, -3.5, 1.2), (0, 0, 0))
    setup_render(64, 64, spv=1.0)
    return obj


def test_after_first_frame_on_the_fly_then_the_texture(fab, tmp_out):
    """The deferred policy through F12 (forced by the setting at a size the suite affords): the first frame shades
    on the fly (no texture built, the variant without USE_GRADIENT_TEX) and matches the on-the-fly reference; the
    texture is built before the second frame, which reads it and matches the texture's reference; the two pictures
    agree within the bound of tests/test_render.py's precomputed-vs-on-the-fly test; a third frame builds nothing."""
    R = fab.addon.render
    _scene(fab, tmp_out)
    bpy.context.scene.fabrica.gradients = "AFTER_FIRST"
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    assert R.desc.gradient_policy(item, desc.settings) == "DEFERRED"
    assert not _cached_gradient(R, item.key)
    first, _ = render(str(tmp_out / "first.png"))
    assert not _cached_gradient(R, item.key), "the first frame must not build the gradient texture"
    assert not R.desc.use_gradient_texture(item, desc.settings)
    assert "USE_GRADIENT_TEX" not in R.gpu_raycast.variant_defines(item, desc.settings)
    compare_covered(fab, first, desc, mean=3e-6, mx=2e-4, min_cover=0.3, label="first (on the fly)")
    second, _ = render(str(tmp_out / "second.png"))
    assert _cached_gradient(R, item.key), "the second frame must build and read the texture"
    assert R.desc.use_gradient_texture(item, desc.settings)
    assert "USE_GRADIENT_TEX" in R.gpu_raycast.variant_defines(item, desc.settings)
    compare_covered(fab, second, desc, mean=3e-6, mx=2e-4, min_cover=0.3, label="second (texture)")
    d = np.abs(second - first)
    print(f"first vs second: max {d.max() * 255:.3f}/255, mean {d.mean() * 255:.4f}/255")
    assert d.max() < 2 / 255 and d.mean() < 0.1 / 255, (d.max() * 255, d.mean() * 255)
    assert d.max() > 0, "the second frame did not read the texture (float16 gradients differ in the last bits)"
    uploads = R.gpu_util.tex_uploads
    third, _ = render()
    assert R.gpu_util.tex_uploads == uploads
    assert np.array_equal(third, second)
    # the setting back to On the Fly: the texture stays cached but is not read; the picture is the first one's
    bpy.context.scene.fabrica.gradients = "ON_THE_FLY"
    again, _ = render()
    assert np.array_equal(again, first)


def test_deferred_texture_waits_for_memory(fab, tmp_out, monkeypatch, capfd):
    """The memory rule: a deferred texture that would not fit the texture budget beside the cached textures, or
    (software GPU: textures in system RAM) the available memory with headroom, is not built: the frames stay on the
    fly, correct, and the status line says why; once it fits, the next frame builds it."""
    R = fab.addon.render
    G = R.gpu_raycast
    _scene(fab, tmp_out)
    bpy.context.scene.fabrica.gradients = "AFTER_FIRST"
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    render()
    need = G.gradient_bytes(item)
    assert need == item.array.size * 8
    held = R.gpu_util.cached_texture_bytes()
    monkeypatch.setattr(R.gpu_util, "TEX_BUDGET", held + need - 1)
    ok, why = G.deferred_gradients_fit(item, software=False)
    assert not ok and "texture budget" in why
    capfd.readouterr()
    rgba, _ = render()
    out = capfd.readouterr()
    assert not _cached_gradient(R, item.key)
    assert "texture budget" in G.deferred_skipped[item.key]
    assert "stay on the fly" in out.out + out.err  # the status line; in a background render, the console
    compare_covered(fab, rgba, desc, mean=3e-6, mx=2e-4, min_cover=0.3, label="over budget (on the fly)")
    monkeypatch.setattr(R.gpu_util, "TEX_BUDGET", held + need)
    assert G.deferred_gradients_fit(item, software=False)[0]
    avail = G._available_ram()
    if avail is not None:  # Linux: the software-GPU rule against MemAvailable
        monkeypatch.setattr(G, "GRADIENT_RAM_HEADROOM", 2.0 * avail / need)
        ok, why = G.deferred_gradients_fit(item, software=True)
        assert not ok and "system memory" in why
        assert G.deferred_gradients_fit(item, software=False)[0]  # a hardware GPU: the budget rule only
        monkeypatch.setattr(G, "GRADIENT_RAM_HEADROOM", 2.0)
    render()
    assert _cached_gradient(R, item.key) and item.key not in G.deferred_skipped


def test_viewport_builds_before_a_settled_frame_only(fab, tmp_out):
    """The viewport: navigating (coarse) frames never build a deferred texture; the next settled frame after a
    first one does, and reads it; its picture matches the texture's reference."""
    R = fab.addon.render
    _scene(fab, tmp_out)
    scene = bpy.context.scene
    scene.fabrica.gradients = "AFTER_FIRST"
    scene.fabrica.viewport_samples_per_voxel = 1.0
    vm = R.desc.look_at((1.0, -3.5, 1.2), (0.0, 0.0, 0.0))
    pm = R.desc.perspective(0.7, 1.0, 0.1, 100.0)
    key = desc_from_scene(fab).volumes[0].key

    def run(dg):
        out = {}
        for name, coarse in (("coarse1", True), ("coarse2", True), ("settled", False)):
            out[name] = R.engine.draw_viewport_image(dg, vm, pm, 48, 48, coarse=coarse)
            out[name + "_built"] = _cached_gradient(R, key)
        return out
    got = in_gpu_context(run)
    assert not got["coarse1_built"] and not got["coarse2_built"]
    assert got["settled_built"]
    dg = bpy.context.evaluated_depsgraph_get()
    view = R.desc.View("", vm, pm, 48, 48)
    desc = R.snapshot.snapshot(None, dg, views=[view])
    desc.settings = R.snapshot.render_settings(scene, viewport=True)
    assert R.desc.use_gradient_texture(desc.volumes[0], desc.settings)
    compare_covered(fab, got["settled"], desc, mean=3e-6, mx=2e-4, min_cover=0.3, label="viewport", view=view)
