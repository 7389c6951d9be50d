"""The viewport path (view_draw's image) run into an offscreen with given view matrices: there is no display
here, so a small engine calls the same draw code inside a real render() (where the GPU may draw)."""
import bpy
import numpy as np

from helpers import add_camera, add_volume, compare_covered, in_gpu_context, set_ramp, setup_render


def test_viewport_image_matches_reference(fab, tmp_out):
    from helpers import save_png
    R = fab.addon.render
    n = 24
    z, y, x = np.mgrid[:n, :n, :n]
    arr = (np.clip(1 - np.sqrt((x - 11.5) ** 2 + (y - 11.5) ** 2 + (z - 11.5) ** 2) / 10, 0, 1) * 1000)
    obj = add_volume(fab, arr.astype(np.float32), np.eye(4), tmp_out, scale=0.1)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.3, (0.9, 0.4, 0.2, 0.0)), (1.0, (1, 0.9, 0.8, 0.8))], (0, 1000))
    add_camera((4, -6, 3), (1.15, 1.15, 1.15))
    setup_render(8, 8)
    scene = bpy.context.scene
    scene.fabrica.viewport_samples_per_voxel = 1.0
    vm = R.desc.look_at((-1.3, -2.4, 2.0), (1.15, 1.15, 1.15))
    pm = R.desc.perspective(0.8, 64 / 48, 0.1, 100.0)
    engine = R.engine
    _got = in_gpu_context(lambda dg: {
        "full": engine.draw_viewport_image(dg, vm, pm, 64, 48, coarse=False),
        "coarse": engine.draw_viewport_image(dg, vm, pm, 64, 48, coarse=True)})
    full = _got["full"]
    save_png(full, str(tmp_out / "viewport.png"))
    save_png(_got["coarse"], str(tmp_out / "viewport_coarse.png"))
    dg = bpy.context.evaluated_depsgraph_get()
    view = R.desc.View("", vm, pm, 64, 48)
    desc = R.snapshot.snapshot(None, dg, views=[view])
    desc.settings = R.snapshot.render_settings(scene, viewport=True)
    assert full[..., :3].max() > 0.2
    compare_covered(fab, full, desc, min_cover=0.1, mean=2e-6, mx=2e-5, label="viewport", view=view)
    # navigating: half the resolution (the viewport scales it up when drawing), still the same picture
    coarse = _got["coarse"]
    assert coarse.shape == (24, 32, 4)
    assert np.abs(coarse - full.reshape(24, 2, 32, 2, 4).mean(axis=(1, 3))).mean() < 0.05


def test_viewport_redraws_only_for_changes_that_matter(fab, tmp_out):
    """view_update's filter, fed with the depsgraph updates Blender really sends: a selection or active-object
    change (and a render-resolution change) re-render nothing; Fabrica settings, nested effect settings, the TF,
    the window, a volume or empty moving, the world colour do."""
    from helpers import set_ramp
    E = fab.addon.render.engine
    n = 8
    obj = add_volume(fab, np.random.default_rng(0).random((n, n, n)).astype(np.float32), np.eye(4), tmp_out,
                     scale=0.1)
    add_camera((0, -5, 0), (0, 0, 0))
    emp = bpy.data.objects.new("plane", None)
    bpy.context.scene.collection.objects.link(emp)
    scene = bpy.context.scene
    scene.world = bpy.data.worlds.new("W")
    bpy.context.view_layer.update()
    seen = []

    def handler(sc, dg):
        seen.append(E.update_summary(dg))
    bpy.app.handlers.depsgraph_update_post.append(handler)

    def step(fn):
        seen.clear()
        fn()
        bpy.context.view_layer.update()
        return any(E.viewport_change_matters(u) for u in seen)
    try:
        quiet = {"select": lambda: obj.select_set(True),
                 "active": lambda: setattr(bpy.context.view_layer.objects, "active", emp),
                 "resolution": lambda: setattr(scene.render, "resolution_x", 321)}
        loud = {"samples": lambda: setattr(scene.fabrica, "samples_per_voxel", 1.7),
                "window": lambda: setattr(obj.data.fabrica, "window_center", 0.3),
                "dsat size": lambda: setattr(obj.data.fabrica.dsat, "size", 10),
                "ramp": lambda: set_ramp(obj, [(0.0, (1, 0, 0, 0)), (1.0, (1, 1, 1, 1))], (0, 1)),
                "volume moves": lambda: setattr(obj, "location", (1, 0, 0)),
                "empty moves": lambda: setattr(emp, "location", (0, 1, 0)),
                "world": lambda: setattr(scene.world, "color", (0.2, 0.3, 0.4))}
        for name, fn in quiet.items():
            assert not step(fn), name
        for name, fn in loud.items():
            assert step(fn), name
    finally:
        bpy.app.handlers.depsgraph_update_post.remove(handler)
