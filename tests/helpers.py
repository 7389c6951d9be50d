"""Shared test helpers: build scenes with real Volume objects and render them through bpy.ops.render.render()."""
import math
import os

import bpy
import numpy as np
from mathutils import Matrix, Vector


def install_extension(root):
    """Build the zip if FABRICA_ZIP does not name one, install it headless into the user repository and enable
    it (BLENDER_USER_RESOURCES must already point at a scratch folder). Returns (package module, zip path)."""
    import glob
    import importlib
    import subprocess
    from pathlib import Path
    z = os.environ.get("FABRICA_ZIP")
    if not (z and Path(z).exists()):
        subprocess.run(["make", "-s", "build"], cwd=root, check=True)
        import sysconfig  # the zip for this platform (make build makes one per platform)
        plat = {"linux": "linux_x64", "macosx": "macos_x64" if "x86_64" in sysconfig.get_platform() else
                "macos_arm64", "win": "windows_x64"}[sysconfig.get_platform().split("-")[0]]
        z = sorted(glob.glob(str(Path(root) / "dist" / f"fabrica-*-{plat}.zip")))[-1]
    r = bpy.ops.extensions.package_install_files(filepath=str(z), repo="user_default", enable_on_install=True)
    if r != {"FINISHED"}:
        raise RuntimeError(f"installing {z} failed: {r}")
    # package_install_files says FINISHED even when it refuses the zip (e.g. blender_version_min above this
    # Blender): check that the module really is there and enabled
    try:
        mod = importlib.import_module("bl_ext.user_default.fabrica")
    except ImportError as e:
        raise RuntimeError(f"installing {z} into Blender {bpy.app.version_string} did not install the extension "
                           f"(refused: see the messages above): {e}") from None
    if "bl_ext.user_default.fabrica" not in bpy.context.preferences.addons:
        raise RuntimeError(f"{z} installed into Blender {bpy.app.version_string} but is not enabled")
    return mod, Path(z)


def set_output(image_settings, kind):
    """Output format across Blender versions: 'MULTILAYER' (float EXR with every pass) or a single-image format ('PNG', 'OPEN_EXR'). Blender 5 has
    ``media_type`` (IMAGE / MULTI_LAYER_IMAGE); 4.5 has only ``file_format`` (OPEN_EXR_MULTILAYER, PNG, OPEN_EXR)."""
    s = image_settings
    if kind == "MULTILAYER":
        if hasattr(s, "media_type"):
            s.media_type = "MULTI_LAYER_IMAGE"
        else:
            s.file_format = "OPEN_EXR_MULTILAYER"
    else:  # a single image: 'PNG', 'OPEN_EXR', ...
        if hasattr(s, "media_type"):
            s.media_type = "IMAGE"
        s.file_format = kind


def add_volume(fab, array, affine, tmpdir, name="vol", preset="LINEAR_GREY", scale=1.0, labels=None,
               modality="OT", wait_for_cache=False):
    """Write `array` (nz, ny, nx) with `affine` (index -> mm) as a VDB and import it like a user would.
    ``wait_for_cache``: return once the imported volume's own .vdb cache is on disk and its datablock points at it
    (api.import_volume's; for a test that reads, damages, packs or hands that file to Cycles)."""
    V = fab.addon.volume
    vol = V.finalize(np.asarray(array), np.asarray(affine, float), {"modality": modality, "format": "test"})
    path = os.path.join(str(tmpdir), f"{name}.vdb")
    fab.addon.vdb_io.write_vdb(path, vol, labels)
    return fab.api.import_volume(path, fmt="vdb", scale=scale, name=name, preset=preset, directory=str(tmpdir),
                                 setup_scene=False, wait_for_cache=wait_for_cache)


def set_ramp(obj, stops, window):
    """Replace the volume's colour ramp with linear stops [(pos, (r,g,b,a))] (positions 0..1 of the window) and set
    the window (lo, hi), through the public API (the stops as control points in data units)."""
    import importlib
    api = importlib.import_module("bl_ext.user_default.fabrica.addon.api")
    lo, hi = float(window[0]), float(window[1])
    api.set_transfer_function(obj, [(lo + p * (hi - lo), c) for p, c in stops], window=(lo, hi),
                              interpolation="LINEAR")


def add_camera(location, target, ortho_scale=None, lens=50.0, clip=(0.01, 1000.0)):
    scene = bpy.context.scene
    cam_data = bpy.data.cameras.new("cam")
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    cam.location = location
    d = Vector(target) - Vector(location)
    cam.rotation_euler = d.to_track_quat("-Z", "Y").to_euler()
    cam_data.clip_start, cam_data.clip_end = clip
    cam_data.lens = lens
    if ortho_scale:
        cam_data.type = "ORTHO"
        cam_data.ortho_scale = ortho_scale
    scene.camera = cam
    bpy.context.view_layer.update()
    return cam


def torso_volume(fab, tmpdir, ramp, window, n=40, aniso=False):
    """The torso phantom (samples/phantoms.torso(n)) imported like a user's CT with the ``ramp`` over ``window``
    (``aniso``: thicker slices, z spacing x 1.6, like a real scan's grid) and a camera looking at its centre from
    the front right. Returns (object, hu array, affine)."""
    from samples import phantoms
    hu, _labels, aff, _meta = phantoms.torso(n)
    aff = np.array(aff, float)
    if aniso:
        aff[:, 2] *= 1.6
    obj = add_volume(fab, hu.astype(np.float32), aff, tmpdir, name="torso", scale=0.01, modality="CT")
    set_ramp(obj, ramp, window)
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(hu.shape[::-1]) / 2 - 0.5), 1.0])
    add_camera(tuple(c[:3] + np.array([1.6, -4.0, 1.3])), tuple(c[:3]))
    return obj, hu, aff


def empty_node_material(name, attribute="density"):
    """A material with no nodes but an output and an Attribute node reading ``attribute`` (a volume's grid):
    (material, node tree, output node, attribute node), for building a Cycles volume shader."""
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    for nd in list(nt.nodes):
        nt.nodes.remove(nd)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    attr = nt.nodes.new("ShaderNodeAttribute")
    attr.attribute_name = attribute
    return mat, nt, out, attr


def setup_render(width=64, height=64, spv=1.0, jitter=False, transparent=False, world=(0.0, 0.0, 0.0)):
    scene = bpy.context.scene
    scene.render.engine = "FABRICA"
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.render.film_transparent = transparent
    scene.view_settings.view_transform = "Standard"
    scene.fabrica.samples_per_voxel = spv
    scene.fabrica.jitter = jitter
    if scene.world is None:
        scene.world = bpy.data.worlds.new("World")
    scene.world.color = world
    scene.view_layers[0].use_pass_z = True


def render(path_png=None):
    """F12 through bpy.ops.render.render(); returns (rgba float32 (H, W, 4) bottom row first, depth (H, W)).

    The linear result is written as a float EXR and read back with OpenImageIO (the real output path); a PNG
    through the view transform is written beside it for looking at."""
    import OpenImageIO as oiio
    scene = bpy.context.scene
    base = path_png[:-4] if path_png else os.path.join(bpy.app.tempdir, "fabrica_test")
    s = scene.render.image_settings
    set_output(s, "MULTILAYER")
    s.color_depth = "32"
    scene.render.filepath = base + ".exr"
    r = bpy.ops.render.render(write_still=True)
    assert r == {"FINISHED"}, r
    inp = oiio.ImageInput.open(base + ".exr")
    spec = inp.spec()
    names = list(spec.channelnames)
    px = inp.read_image(0, 0, 0, spec.nchannels, "float")
    inp.close()
    px = np.asarray(px).reshape(spec.height, spec.width, spec.nchannels)[::-1]  # EXR: top row first

    def ch(suffix):
        return px[..., names.index(next(n for n in names if n.endswith(suffix)))]
    rgba = np.stack([ch("Combined.R"), ch("Combined.G"), ch("Combined.B"), ch("Combined.A")], axis=-1)
    # Blender 5.0's multilayer EXR writer drops custom engines' Depth pass; take the arrays the engine
    # handed to the render result instead (the same buffers Blender shows and the compositor reads).
    last = installed().api.last_render()
    depth = last["Depth"] if last.get("Depth") is not None else None
    if path_png:
        save_png(rgba, path_png)
    return rgba, depth


def installed():
    """The installed extension's package (what the ``fab`` fixture is), for helpers that take no fixture."""
    import importlib
    return importlib.import_module("bl_ext.user_default.fabrica")


def srgb(x):
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def save_png(rgba, path, bottom_first=True):
    """Write linear RGB(A) (bottom row first, as render results are) as an sRGB PNG with OpenImageIO."""
    import OpenImageIO as oiio
    a = np.asarray(rgba, np.float64)
    if bottom_first:
        a = a[::-1]
    img = np.ascontiguousarray(srgb(a).astype(np.float32))
    if img.shape[-1] == 4:
        img[..., 3] = np.clip(a[..., 3], 0, 1)
    h, w, c = img.shape
    path = str(path)
    out = oiio.ImageOutput.create(path)
    out.open(path, oiio.ImageSpec(w, h, c, "uint8"))
    out.write_image(img)
    out.close()


def desc_from_scene(fab):
    """The same SceneDesc the engine builds, for the numpy reference (no GPU needed). Pending property edits are
    evaluated first (a render evaluates them too)."""
    bpy.context.view_layer.update()
    dg = bpy.context.evaluated_depsgraph_get()
    snap = fab.addon.render.snapshot
    view = snap.camera_view(None, dg)
    return snap.snapshot(None, dg, views=[view])


def in_gpu_context(fn):
    """Run fn(depsgraph) where the gpu module may draw and compute: inside the render() of a small engine with
    bl_use_gpu_context, triggered by bpy.ops.render.render() (GPU calls are refused at top level in background
    mode). Returns fn's result; an exception inside is re-raised here with its traceback text."""
    import traceback
    out = {}

    class _GpuContextProbe(bpy.types.RenderEngine):
        bl_idname = "FABRICA_TEST_GPU_CONTEXT"
        bl_label = "Fabrica test GPU context"
        bl_use_gpu_context = True

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)

        def render(self, depsgraph):
            try:
                out["result"] = fn(depsgraph)
            except Exception:  # noqa: BLE001 - reported to the caller below
                out["error"] = traceback.format_exc()
            r = self.begin_result(0, 0, 4, 4)
            self.end_result(r)

    scene = bpy.context.scene
    engine = scene.render.engine  # the resolution stays: fn may build views from the scene's camera
    bpy.utils.register_class(_GpuContextProbe)
    try:
        if scene.camera is None:  # render() needs a camera even though this engine ignores it
            cam = bpy.data.objects.new("GpuProbeCamera", bpy.data.cameras.new("GpuProbeCamera"))
            scene.collection.objects.link(cam)
            scene.camera = cam
        scene.render.engine = _GpuContextProbe.bl_idname
        bpy.ops.render.render()
    finally:
        bpy.utils.unregister_class(_GpuContextProbe)
        scene.render.engine = engine
    if "error" in out:
        raise AssertionError("inside the GPU context:\n" + out["error"])
    return out.get("result")


# ------------------------------------------------------------------------------------ GPU vs reference
def coverage(fab, desc, view=None):
    """Pixels the scene covers in the reference (H, W) bool: some volume's composited opacity, or a post pass
    (a halo, a legend), changes them against the bare background; and the reference image."""
    R = fab.addon.render.reference
    view = view or desc.views[0]
    fr = R.render_frame(desc, view)
    H, W = view.height, view.width
    alpha = 1.0 - np.prod([1.0 - np.asarray(l.color[..., 3], np.float64) for l in fr.layers], axis=0) \
        if fr.layers else np.zeros((H, W))
    bg = R.background(desc, view, (H, W))
    changed = np.abs(fr.color - bg).max(axis=-1) > 1e-6
    return (alpha > 1e-6) | changed, fr.color, fr.depth


def compare_covered(fab, rgba, desc=None, min_cover=0.1, mean=None, mx=None, label="", view=None):
    """GPU image vs the numpy reference on the covered pixels (asserting they are at least ``min_cover`` of the
    image) with tolerances near the measured error; uncovered pixels must be the background (to 1e-5).
    Returns (reference rgba, errors on the covered pixels, the coverage mask)."""
    desc = desc or desc_from_scene(fab)
    cov, ref, _ = coverage(fab, desc, view)
    assert np.isfinite(rgba).all()
    share = cov.mean()
    assert share >= min_cover, f"{label}: the scene covers {share:.1%} of the image, expected >= {min_cover:.0%}"
    err = np.abs(np.asarray(rgba, np.float64) - ref)
    e = err[cov]
    outside = err[~cov].max() if (~cov).any() else 0.0
    print(f"GPU vs reference {label}: covered {share:.1%}, mean {e.mean():.2e}, p99 {np.percentile(e, 99):.2e}, "
          f"max {e.max():.2e}, outside max {outside:.1e}")
    if mean is not None:
        assert e.mean() <= mean, (label, e.mean(), mean)
    if mx is not None:
        assert e.max() <= mx, (label, e.max(), mx)
    assert outside <= 1e-5, (label, outside)
    return ref, e, cov


def gpu_frame(fab, desc, view=None, spv=None):
    """frame.render_view of a SceneDesc inside a real render's GPU context: (rgba, depth)."""
    R = fab.addon.render
    return in_gpu_context(lambda dg: R.frame.render_view(desc, view or desc.views[0], spv=spv))


from contextlib import contextmanager  # noqa: E402


@contextmanager
def bad_input(err_type, path, reason):
    """Expect ``err_type`` whose message names the file (its base name) and matches the ``reason`` pattern."""
    import re
    import pytest
    with pytest.raises(err_type) as e:
        yield e
    msg = str(e.value)
    name = os.path.basename(os.path.normpath(str(path)))
    assert name in msg, f"the message does not name {name!r}: {msg}"
    assert re.search(reason, msg), f"the message does not say {reason!r}: {msg}"


@contextmanager
def label_patches(fab):
    """Record the label texture's patches while the block runs (render/labels.py's registered patchers, wrapped;
    they still run, nothing extra inside the block): a list, after the block one (patched?, voxels changed since
    the cached upload, None when unknown) per call."""
    L, E = fab.addon.render.labels, fab.addon.effects.clip.edits
    calls, real = [], list(L._patchers)

    def counted(fn):
        def patch(item, old_key, tex):
            ok = fn(item, old_key, tex)
            calls.append((bool(ok), tuple(item.key), tuple(old_key)))
            return ok
        return patch
    L._patchers[:] = [counted(fn) for fn in real]
    try:
        yield calls
    finally:
        L._patchers[:] = real
    for n, (ok, key, old) in enumerate(calls):
        ch = E.changes_since(key, old)
        calls[n] = (ok, None if ch is None else int(ch[0].size))


def gpu_layer_outputs(fab, item, view, settings):
    """One volume's ray march on the GPU, its extra outputs (selection buffer, effects' outputs) read back."""
    R = fab.addon.render

    def run(dg):
        layer = R.gpu_raycast.march(item, view, settings)
        return {k: R.gpu_util.read(t) for k, t in layer.outputs.items()}
    return in_gpu_context(run)


def two_blobs(n=32):
    """Two blobs of the same value, one in front (+z, towards a camera above) and one behind the volume centre."""
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float64)
    c = (n - 1) / 2
    arr = np.zeros((n, n, n))
    for bx, bz in ((c - 7, c + 9), (c + 7, c - 9)):
        d = np.sqrt((x - bx) ** 2 + (y - c) ** 2 + (z - bz) ** 2)
        arr = np.maximum(arr, 100 * np.clip(1.5 - d / 3.0, 0, 1))
    return arr.astype(np.float32)


def batch_render(blend, out, commands, script, args=()):
    """Render the saved file ``blend`` in a separate headless Blender process (the `blender -b file.blend` path):
    the script ``script`` (a path, written here) enables the installed extension, opens the file, sets the
    render output path to ``out`` and runs ``commands`` (Python source, ``scene`` bound; ``args`` follow as
    sys.argv[3:]). Returns the finished process (its output captured as text)."""
    import subprocess
    import sys
    import textwrap
    head = textwrap.dedent("""
        import sys, bpy
        bpy.ops.preferences.addon_enable(module="bl_ext.user_default.fabrica")
        bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
        scene = bpy.context.scene
        scene.render.filepath = sys.argv[2]
    """)
    script.write_text(head + textwrap.dedent(commands))
    return subprocess.run([sys.executable, str(script), str(blend), str(out), *map(str, args)],
                          env=dict(os.environ), capture_output=True, text=True, timeout=300)


# the CT ramp and window of the torso scenes (tests and tools/benches): air clear, skin faint, bone opaque
CT_RAMP = [(0.0, (0, 0, 0, 0)), (0.44, (0.9, 0.3, 0.25, 0.0)), (0.5, (0.9, 0.35, 0.3, 0.4)),
           (0.56, (1.0, 0.9, 0.8, 0.7)), (0.7, (1.0, 0.95, 0.85, 1.0)), (1.0, (1, 1, 1, 1.0))]
CT_WINDOW = (-1000.0, 1500.0)
# the torso "plate" of the demo, the galleries and the benches (window PLATE_WINDOW): soft tissue clear, kidneys
# pink, contrast blood red, bone ivory
PLATE_RAMP = [
    (0.00, (0.0, 0.0, 0.0, 0.0)), (0.20, (0.6, 0.3, 0.25, 0.0)), (0.235, (0.85, 0.45, 0.40, 0.25)),
    (0.27, (0.85, 0.45, 0.40, 0.25)), (0.30, (0.80, 0.08, 0.06, 0.7)), (0.40, (0.85, 0.10, 0.08, 0.8)),
    (0.45, (0.9, 0.8, 0.65, 0.0)), (0.55, (0.95, 0.90, 0.80, 0.8)), (1.00, (1.0, 1.0, 0.95, 1.0))]
PLATE_WINDOW = (-200.0, 1200.0)


GEN_PYTHON = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".venv-gen", "bin", "python")


def run_gen(*args, timeout=600):
    """Run a generator / oracle script in .venv-gen (requirements-gen.txt: DICOM encoders, highdicom, GDCM,
    SimpleITK, dcm2niix, slicerio, BAT) as a subprocess and return its stdout. The test process itself holds
    only what a user's Blender has (conftest checks), so whatever these make is read by the extension's own
    bundled readers, as in a user's Blender."""
    import subprocess
    if not os.path.exists(GEN_PYTHON):
        raise RuntimeError(f"{GEN_PYTHON} is missing: run `make setup` (tools/setup.sh makes .venv-gen)")
    r = subprocess.run([GEN_PYTHON, *map(str, args)], capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, args))} failed (rc {r.returncode}):\n{r.stdout[-2000:]}\n"
                           f"{r.stderr[-4000:]}")
    return r.stdout


def landed(fab, *objs):
    """Wait for the background writes of these volumes' .vdb caches (docs/import.md) and check that each datablock
    points at its finished file: for a volume imported through the operator (api.import_volume has
    ``wait_for_cache``) when a test reads, damages or packs that file."""
    paths = [fab.addon.readback.vdb_path(o.data) for o in objs]
    assert fab.addon.cache_writer.wait(paths) == []
    for o, p in zip(objs, paths):
        assert o.data.filepath and bpy.path.abspath(o.data.filepath) == p, (o.name, o.data.filepath, p)


def cache_files(fab):
    """The files of the shared cache folder once every background write has landed (an earlier test's write
    finishing mid-test would look like a file this test left)."""
    import os
    fab.addon.cache_writer.wait()
    d = fab.addon.importer.cache_dir()
    return sorted(os.listdir(d)) if os.path.isdir(d) else []
