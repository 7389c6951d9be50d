"""`make demo`: generate the sample phantoms, import them through Fabrica's import path, save out/demo.blend,
and render the gallery (docs/gallery/*.png) with the Fabrica engine.

Runs headless with the bpy module; the built extension zip (env FABRICA_ZIP) is installed into a temporary
user folder exactly as a user (or a render-farm worker) would install it.
"""
import math
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="fabrica-demo-"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402
from mathutils import Vector  # noqa: E402

bpy.utils.expose_bundled_modules()
OUT = os.path.join(ROOT, "out")
GALLERY = os.path.join(ROOT, "docs", "gallery")
SIZE = int(os.environ.get("FABRICA_DEMO_SIZE", "128"))
RES = int(os.environ.get("FABRICA_DEMO_RES", "512"))


def install():
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    import helpers  # one install / ramp implementation for tests, tools and the demo
    return helpers.install_extension(ROOT)[0]


def camera_for(obj, direction=(0.25, -1.0, 0.3), distance=2.6):
    import importlib
    imp = importlib.import_module("bl_ext.user_default.fabrica.addon.importer")
    return imp.frame_camera(bpy.context, obj, direction=direction, distance=distance)


def render_still(path):
    scene = bpy.context.scene
    scene.render.filepath = path
    sys.path.insert(0, os.path.join(ROOT, "tests"))
    import helpers
    helpers.set_output(scene.render.image_settings, "PNG")  # (Blender 4.5 has no media_type)
    scene.render.image_settings.color_mode = "RGBA" if scene.render.film_transparent else "RGB"
    t = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    return time.perf_counter() - t


TORSO_DIR = (-0.35, 1.0, -0.15)  # from the front (patient anterior is -y in LPS), slightly from the left
MIPW = {"window_center": 300.0, "window_width": 400.0}
HEAD_RAMP = [  # window -60 .. 140 HU: ventricles (5 HU) blue, brain (35) clear, lesions (70) orange, skull faint
    (0.00, (0.0, 0.0, 0.0, 0.0)), (0.22, (0.2, 0.4, 0.9, 0.0)), (0.32, (0.25, 0.45, 1.0, 0.35)),
    (0.40, (0.3, 0.5, 1.0, 0.0)), (0.55, (0.9, 0.5, 0.1, 0.0)), (0.65, (1.0, 0.55, 0.1, 0.6)),
    (0.75, (1.0, 0.6, 0.2, 0.0)), (0.95, (0.95, 0.92, 0.85, 0.0)), (1.00, (0.95, 0.92, 0.85, 0.05))]


def set_ramp(obj, stops, window):
    import helpers
    helpers.set_ramp(obj, stops, window)


def strip(paths, out, height=256):
    """Place images side by side (downscaled to `height`) into one PNG for the README."""
    import OpenImageIO as oiio
    tiles = []
    for p in paths:
        buf = oiio.ImageBuf(p)
        spec = buf.spec()
        w = int(round(spec.width * height / spec.height))
        small = oiio.ImageBufAlgo.resize(buf, roi=oiio.ROI(0, w, 0, height, 0, 1, 0, 3))
        tiles.append(np.asarray(small.get_pixels(oiio.FLOAT))[..., :3])
    img = np.concatenate(tiles, axis=1).astype(np.float32)
    o = oiio.ImageOutput.create(out)
    o.open(out, oiio.ImageSpec(img.shape[1], img.shape[0], 3, "uint8"))
    o.write_image(np.ascontiguousarray(img))
    o.close()


def main():
    fab = install()
    import mni  # tests/mni.py: fetches the template into out/data/mni/ on a fresh machine
    from samples import generate
    sample_dir = os.path.join(OUT, "samples")
    t0 = time.perf_counter()
    files = generate.main(sample_dir, n=SIZE)
    print(f"samples generated in {time.perf_counter() - t0:.1f} s: {sample_dir}")
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scene.render.engine = "FABRICA"
    scene.render.resolution_x = scene.render.resolution_y = RES
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    r = scene.render  # no date / render-time metadata in the PNGs: the gallery files change only with pixels
    for attr in ("use_stamp_date", "use_stamp_time", "use_stamp_render_time", "use_stamp_frame", "use_stamp_camera",
                 "use_stamp_scene", "use_stamp_filename", "use_stamp_memory", "use_stamp_hostname"):
        if hasattr(r, attr):
            setattr(r, attr, False)
    scene.world = bpy.data.worlds.new("World")
    scene.world.color = (0.02, 0.022, 0.028)
    scene.fabrica.samples_per_voxel = 2.0
    imp = fab.addon.importer
    spec = [  # (file, labels, modality, preset, name)
        ("shepp_logan.nii.gz", None, "CT", "CT_SKIN_BONE", "CT Head Phantom"),
        ("torso.nii.gz", "torso_labels.nii.gz", "CT", "CT_BONE", "Torso"),
        (mni.mni_paths()["t1"], None, "MR", "MRI_T1_HEAD", "MRI Head"),  # the real MNI ICBM152 T1 (absolute path)
        ("vessels.nii.gz", None, "CT", "CT_ANGIO", "Vessels"),
    ]
    objs = {}
    for i, (f, lab, mod, preset, name) in enumerate(spec):
        p = os.path.join(sample_dir, f)
        obj, warns = imp.import_volume(bpy.context, p, modality=mod, preset=preset, name=name,
                                       directory=os.path.join(OUT, "fabrica_cache"),
                                       labels_path=os.path.join(sample_dir, lab) if lab else None)
        for w in warns:
            print("warning:", w)
        obj.location.x = i * 4.0
        objs[name] = obj
        print(f"imported {name}: {tuple(obj.data['fabrica_dims'])}, seconds {obj.data['fabrica_import_seconds'].to_dict()}")
    os.makedirs(GALLERY, exist_ok=True)
    times = {}

    def shot(key, obj, setup=None, direction=(0.25, -1.0, 0.3)):
        for o in objs.values():
            o.data.fabrica.enabled = o is obj
        fs = obj.data.fabrica
        saved = {k: getattr(fs, k) for k in ("mode", "shading", "window_center", "window_width")}
        dsat = getattr(fs, "dsat", None)
        saved_dsat = dsat.enabled if dsat is not None else None
        if setup:
            setup(fs)
        obj.data.update_tag()
        camera_for(obj, direction=direction)
        times[key] = render_still(os.path.join(GALLERY, f"{key}.png"))
        print(f"rendered {key}: {times[key]:.2f} s")
        for k, v in saved.items():
            setattr(fs, k, v)
        if dsat is not None:
            dsat.enabled = saved_dsat
        return os.path.join(GALLERY, f"{key}.png")

    def mode(m, **kw):
        def f(fs):
            fs.mode = m
            for k, v in kw.items():
                setattr(fs, k, v)
        return f

    def with_dsat(fs):
        fs.dsat.enabled = True

    def vom(ao=True, halo=False):
        def f(fs):
            v = scene.fabrica.vom
            v.enabled, v.ao, v.halo_external = True, ao, halo
            v.factor_vic, v.size = 6.0, (31, 31)  # thin bones: a stronger, wider vicinity than the default
        return f

    def vom_off():
        scene.fabrica.vom.enabled = False

    head, torso, mri, vessels = (objs[k] for k in ("CT Head Phantom", "Torso", "MRI Head", "Vessels"))
    # The torso as an anatomy plate: contrast-filled heart and aorta red, kidneys pink, bone ivory
    import helpers
    set_ramp(torso, helpers.PLATE_RAMP, helpers.PLATE_WINDOW)  # the torso plate (tests/helpers.py)
    # The head phantom with a translucent skull: ventricles blue, lesions orange inside
    head_ramp = (head.data.materials[0], list(HEAD_RAMP), (-60.0, 140.0))
    strips = {
        "dvr": [shot("ct_head_phantom", head, lambda fs: set_ramp(head, *head_ramp[1:]),
                     direction=(0.35, 1.0, -0.25)),
                shot("torso", torso, direction=TORSO_DIR), shot("mri_head", mri, direction=(-0.55, 0.35, -0.75))],
        # the MIP family reads the window as grey levels: 100 .. 500 HU puts the 40 HU background at black
        "mip_family": [shot("vessels_mip", vessels, mode("MIP", **MIPW)),
                       shot("vessels_demip", vessels, mode("DEMIP", **MIPW)),
                       shot("vessels_demip_sphere", vessels, mode("DEMIP_SPHERE", **MIPW)),
                       shot("vessels_mida", vessels, mode("MIDA", **MIPW)), shot("vessels_dvr", vessels)],
    }
    ao = [shot("torso_phong", torso, direction=TORSO_DIR)]
    ao.append(shot("torso_vom_ao", torso, vom(True, False), direction=TORSO_DIR))
    ao.append(shot("torso_vom_ao_halo", torso, vom(True, True), direction=TORSO_DIR))
    vom_off()
    ao.append(shot("torso_dsat", torso, with_dsat, direction=TORSO_DIR))
    strips["ambient_occlusion"] = ao
    for name, paths in strips.items():
        strip(paths, os.path.join(GALLERY, f"strip_{name}.png"))
    for o in objs.values():
        o.data.fabrica.enabled = True
    camera_for(objs["CT Head Phantom"])
    blend = os.path.join(OUT, "demo.blend")
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    print(f"saved {blend}; gallery in {GALLERY}")


if __name__ == "__main__":
    main()
