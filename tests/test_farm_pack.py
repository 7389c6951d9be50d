"""Every file a scene reads is a Blender dependency (issue 18 item 1, docs/farm.md): the finish's sphere and canvas
images are Image datablocks, so Blender Asset Tracer (`bat pack`, what Flamenco uses), File > External Data (pack
into the .blend, make paths relative, report missing files) and moving the project folder all carry them. Each
packed / moved copy is rendered by a fresh headless process (the `blender -b file.blend -f N` path) where the
artist's folder no longer exists, and must give the artist's pixels; a file saved with the old StringProperty
paths loads and renders the same; a missing image is a warning naming the file."""
import os
import shutil
import subprocess
import sys
import textwrap

import bpy
import numpy as np

from helpers import CT_RAMP, GEN_PYTHON, add_camera, add_volume, render, save_png, set_ramp, setup_render


def _write(path, img, fmt):
    import OpenImageIO as oiio
    os.makedirs(os.path.dirname(path), exist_ok=True)
    h, w, c = img.shape
    o = oiio.ImageOutput.create(str(path))
    assert o is not None and o.open(str(path), oiio.ImageSpec(w, h, c, fmt)), oiio.geterror()
    o.write_image(np.ascontiguousarray(img, np.float32))
    o.close()


def _read_exr(path):
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(path))
    sp = inp.spec()
    px = np.asarray(inp.read_image(0, 0, 0, sp.nchannels, "float")).reshape(sp.height, sp.width, sp.nchannels)
    inp.close()
    return px[::-1, :, :4]


def _user_images(folder):
    """The artist's own images: a float EXR sphere (cool, with a highlight), an 8-bit PNG default sphere (warm),
    an 8-bit PNG canvas (a coloured pattern not of the frame's aspect)."""
    y, x = np.mgrid[:64, :64] / 63.0 * 2 - 1
    r = np.sqrt(x ** 2 + y ** 2)
    shade = np.clip(1.0 - r, 0, 1)[..., None]
    hi = np.exp(-((x + 0.35) ** 2 + (y + 0.35) ** 2) / 0.02)[..., None]
    cool = shade * np.array([0.1, 0.35, 0.9]) + hi * 0.8
    warm = shade * np.array([0.95, 0.55, 0.15]) + 0.05
    yy, xx = np.mgrid[:30, :50]
    canvas = np.stack([0.5 + 0.4 * np.sin(xx / 5.0), 0.5 + 0.4 * np.cos(yy / 4.0), 0.3 + 0.2 * np.sin((xx + yy) / 7.0)],
                      axis=-1)
    paths = {"sphere": os.path.join(folder, "spheres", "cool.exr"),
             "default": os.path.join(folder, "spheres", "warm.png"),
             "canvas": os.path.join(folder, "paper", "canvas.png")}
    _write(paths["sphere"], cool, "half")
    _write(paths["default"], np.clip(warm, 0, 1), "uint8")
    _write(paths["canvas"], np.clip(canvas, 0, 1), "uint8")
    return paths


def _scene(fab, folder):
    """The synthetic CT torso (an anisotropic grid) imported with its cache into the artist's folder, the finish
    on with the artist's images: the default sphere, bone's sphere, the canvas."""
    from samples import phantoms
    hu, labels, aff, _ = phantoms.torso(32)
    obj = add_volume(fab, hu.astype(np.float32), aff, folder, name="torso", scale=0.01, modality="CT",
                     labels=labels.astype(np.int32))
    set_ramp(obj, CT_RAMP, (-1000.0, 1500.0))
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(hu.shape[::-1]) / 2 - 0.5), 1.0])
    add_camera(tuple(c[:3] + np.array([2.2, -5.5, 1.8])), tuple(c[:3]))
    setup_render(48, 40, spv=1.3, world=(0.55, 0.6, 0.65))
    paths = _user_images(folder)
    F = fab.addon.effects.finish
    st = bpy.context.scene.fabrica.finish
    st.enabled = True
    st.canvas = True
    st.default_matcap, st.default_image = "FILE", bpy.data.images.load(paths["default"])
    for lid in (2, 3):  # ribs and spine
        it = st.spheres.add()
        it.label_id, it.matcap, it.image = lid, "FILE", bpy.data.images.load(paths["sphere"])
    st.canvas_kind, st.canvas_image = "IMAGE", bpy.data.images.load(paths["canvas"])
    bpy.context.view_layer.update()
    assert F.plain(st)["warnings"] == []
    return st, paths


RUNNER = """
    import sys, bpy
    bpy.ops.preferences.addon_enable(module="bl_ext.user_default.fabrica")
    for blend, out in zip(sys.argv[1::2], sys.argv[2::2]):
        bpy.ops.wm.open_mainfile(filepath=blend)
        scene = bpy.context.scene
        st = scene.fabrica.finish
        imgs = [st.default_image, st.canvas_image] + [s.image for s in st.spheres]
        print("FILE", blend, "canvas", st.canvas, "version", st.version,
              "images", [bpy.path.abspath(i.filepath, library=i.library) if i and not i.packed_file else
                         ("packed" if i else None) for i in imgs], flush=True)
        bpy.ops.file.report_missing_files()
        scene.render.filepath = out
        if hasattr(scene.render.image_settings, "media_type"):  # Blender 5
            scene.render.image_settings.media_type = "IMAGE"
        scene.render.image_settings.file_format = "OPEN_EXR"
        scene.render.image_settings.color_depth = "32"
        bpy.ops.render.render(write_still=True)
        print("DONE", blend, flush=True)
"""


def _fresh_render(tmp_out, pairs):
    """Render each (blend, exr) in one new headless process (the installed extension, no test machinery);
    returns its stdout, split per file."""
    script = tmp_out / "farm_runner.py"
    script.write_text(textwrap.dedent(RUNNER))
    args = [str(a) for p in pairs for a in p]
    r = subprocess.run([sys.executable, str(script), *args], env=dict(os.environ), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, (r.returncode, r.stdout[-3000:], r.stderr[-3000:])
    per = {}
    cur = None
    for line in r.stdout.splitlines():
        if line.startswith("FILE "):
            cur = line.split()[1]
            per[cur] = []
        if cur is not None:
            per[cur].append(line)
    return {k: "\n".join(v) for k, v in per.items()}


def test_bat_pack_pack_into_blend_relative_paths_and_old_files_render_the_artists_pixels(fab, tmp_out):
    for d in ("artist", "moved", "packed", "inside_only"):  # tmp_out is kept between runs
        shutil.rmtree(tmp_out / d, ignore_errors=True)
    art = tmp_out / "artist"
    art.mkdir()
    st, paths = _scene(fab, str(art))
    F = fab.addon.effects.finish.images  # the load / save handlers
    want, _ = render(str(tmp_out / "artist.png"))
    # the images matter: the same scene with the fall-backs (Blender's clay_studio, the paper) differs
    st.default_matcap, st.canvas_kind = "clay_studio", "PAPER"
    for it in st.spheres:
        it.matcap = "clay_studio"
    bpy.context.view_layer.update()
    fallback, _ = render()
    st.default_matcap, st.canvas_kind = "FILE", "IMAGE"
    for it in st.spheres:
        it.matcap = "FILE"
    bpy.context.view_layer.update()
    assert np.abs(fallback - want).max() > 0.1 and np.abs(fallback - want).mean() > 0.02
    assert np.abs(render()[0] - want).max() == 0.0  # back to the artist's images: the same pixels
    # 1. absolute paths (preference "Default Relative Paths" off); BAT packs it. 2. File > External Data > Make
    #    Paths Relative (it needs a saved file), then moved with its folder
    fp = bpy.context.preferences.filepaths
    keep, fp.use_relative_paths = fp.use_relative_paths, False  # else saving makes new paths relative already
    try:
        bpy.ops.wm.save_as_mainfile(filepath=str(art / "abs.blend"), copy=True, relative_remap=False)
        bpy.ops.wm.save_as_mainfile(filepath=str(art / "rel.blend"), relative_remap=False)
    finally:
        fp.use_relative_paths = keep
    assert not st.canvas_image.filepath.startswith("//")
    assert bpy.ops.file.make_paths_relative() == {"FINISHED"}
    assert all(im.filepath.startswith("//") for im in (st.default_image, st.canvas_image))
    bpy.ops.wm.save_mainfile()
    # 3. a file from before the images were datablocks: StringProperty paths (relative), no version stamp, the
    #    canvas never set (its old default was on)
    im_keep = (st.default_image, st.canvas_image, [it.image for it in st.spheres])
    st.default_image = st.canvas_image = None
    for it in st.spheres:
        it.image = None
        it["path"] = "//spheres/cool.exr"
    st["default_path"] = "//spheres/warm.png"
    st["canvas_path"] = "//paper/canvas.png"
    del st["canvas"], st["version"]  # (the earlier saves stamped the session's settings)
    assert st.canvas is False  # the new default
    bpy.app.handlers.save_pre.remove(F._on_save_pre)  # the old add-on did not stamp
    try:
        bpy.ops.wm.save_as_mainfile(filepath=str(art / "old.blend"), copy=True)
    finally:
        bpy.app.handlers.save_pre.append(F._on_save_pre)
    st.canvas = True
    st.default_image, st.canvas_image = im_keep[0], im_keep[1]
    for it, im in zip(st.spheres, im_keep[2]):
        it.image = im
    # 4. File > External Data > Pack Resources: the images (and the volume) inside the .blend
    assert bpy.ops.file.pack_all() == {"FINISHED"}
    assert st.canvas_image.packed_file is not None and st.default_image.packed_file is not None
    bpy.ops.wm.save_as_mainfile(filepath=str(art / "inside.blend"), copy=True)
    bpy.ops.file.unpack_all(method="USE_ORIGINAL")
    # BAT, as Flamenco runs it
    packed = tmp_out / "packed"
    bat = os.path.join(os.path.dirname(GEN_PYTHON), "bat")
    r = subprocess.run([bat, "pack", str(art / "abs.blend"), str(packed)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-2000:])
    copied = {q.name for q in packed.rglob("*") if q.is_file()}  # (absolute paths go under _outside_project/)
    for p in paths.values():  # BAT found the images and copied them
        assert os.path.basename(p) in copied, (p, copied)
    # the artist's folder is gone: moved elsewhere (rel.blend, inside.blend and old.blend travel with it)
    moved = tmp_out / "moved"
    shutil.move(str(art), str(moved))
    jobs = [(packed / "abs.blend", tmp_out / "bat.exr"), (moved / "rel.blend", tmp_out / "rel.exr"),
            (moved / "inside.blend", tmp_out / "inside.exr"), (moved / "old.blend", tmp_out / "old.exr"),
            (moved / "abs.blend", tmp_out / "missing.exr")]
    inside_only = tmp_out / "inside_only"  # the packed .blend alone, without its folder
    inside_only.mkdir()
    shutil.copy(moved / "inside.blend", inside_only / "inside.blend")
    jobs.insert(3, (inside_only / "inside.blend", tmp_out / "inside_only.exr"))
    logs = _fresh_render(tmp_out, jobs)
    for blend, out in jobs[:-1]:
        log = logs[str(blend)]
        assert "Warning" not in log and "not found" not in log, log
        got = _read_exr(out)
        save_png(got, str(out)[:-4] + ".png")
        assert np.abs(got - want).max() < 1e-6, (blend, np.abs(got - want).max())
    old_log = logs[str(moved / "old.blend")]
    assert "canvas True version 1" in old_log and "None" not in old_log.split("images")[1], old_log
    # the original file, its folder moved: Report Missing Files and the render name each image
    log = logs[str(moved / "abs.blend")]
    for p in paths.values():
        name = os.path.basename(p)
        assert any(name in ln and "not found" in ln for ln in log.splitlines()), (name, log)  # Report Missing Files
        assert any(ln.startswith("Warning") and name in ln and "does not exist" in ln for ln in log.splitlines()), \
            (name, log)


def test_image_datablocks_count_as_users_and_report_unusable_images(fab, tmp_out):
    """The finish's Image pointers are real users (the images survive a save without a fake user); an image with
    no file (generated, never saved) is a warning naming it and the fall-back is used; a deprecated path set from
    a script becomes an Image datablock (existing files reused, missing ones still get theirs)."""
    F = fab.addon.effects.finish
    st = bpy.context.scene.fabrica.finish
    paths = _user_images(str(tmp_out))
    im = bpy.data.images.load(paths["canvas"])
    users = im.users
    st.canvas_image = im
    assert im.users == users + 1
    st.enabled, st.canvas, st.canvas_kind = True, True, "IMAGE"
    gen = bpy.data.images.new("painted", 8, 8)
    st.default_matcap, st.default_image = "FILE", gen
    w = F.plain(st)["warnings"]
    assert len(w) == 1 and "'painted' has no file" in w[0] and "pack it" in w[0], w
    gen.pixels.foreach_set(np.tile([0.8, 0.4, 0.2, 1.0], 64).astype(np.float32))  # painted: it can be packed
    gen.update()
    gen.pack()  # packed (as PNG), it is a file again
    p = F.plain(st)
    assert p["warnings"] == [] and os.path.isfile(p["default_sphere"]) and p["default_sphere"].endswith(".png")
    assert np.allclose(F.load_sphere(p["default_sphere"]), F.srgb_to_linear(np.array(gen.pixels[:3])), atol=2e-3)
    st.canvas_path = paths["canvas"]  # deprecated: reuses the datablock of that file
    assert st.canvas_image == im and st.canvas_path == ""
    st.canvas_path = str(tmp_out / "nowhere.png")
    assert st.canvas_image is not None and st.canvas_image.filepath.endswith("nowhere.png")
    w = F.plain(st)["warnings"]
    assert len(w) == 1 and "nowhere.png" in w[0] and "does not exist" in w[0]
    st.canvas = False  # a part that is off reads nothing and warns of nothing
    assert F.plain(st)["warnings"] == []
