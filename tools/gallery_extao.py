"""Gallery strip for the extinction-SAT ambient occlusion and soft shadows (issue 21), the torso phantom:

    thesis DSAT | extinction AO | extinction AO + soft shadows (a sun) | Cycles, the same .vdb, a matching volume

    FABRICA_ZIP=dist/fabrica-0.1.0.zip .venv/bin/python tools/gallery_extao.py [--res 384] [--torso 128]
        [--cycles-samples 16] [--cycles-res 160]

Writes docs/gallery/strip_extao_torso.png (every frame, full size, in out/gallery_extao/). Cycles renders a grid
whose transform is a mirror (negative determinant) as nothing; Fabrica's .vdb used to be one for every right-handed
scan (the k <-> i axis swap), which is why this panel was missing: vdb_io now stores such grids with the slowest
axis negated (a proper rotation; tests/test_extao.py renders a ball through Cycles). Should Cycles still draw a
uniform image, the panel is left out with a warning. Fabrica frames: F12 at 2 samples per voxel. The Cycles frame renders the same Volume object (the same .vdb) with a Principled Volume whose
density is the TF's extinction coefficient, in Blender units: sigma = min(-ln(1 - alpha_TF(HU)), ln 1e4) / ref_mm x
(mm per Blender unit), colour = the TF colour as albedo, lit by the same sun (CPU, few samples, small image).
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
import numpy as np  # noqa: E402

FAB = H.FAB
GALLERY = H.ROOT / "docs" / "gallery"
OUT = H.ROOT / "out" / "gallery_extao"
# the unsharp gallery's torso plate: contrast blood red, kidneys pink, bone ivory (window -200 .. 1200 HU)
RAMP = [
    (0.00, (0.0, 0.0, 0.0, 0.0)), (0.20, (0.6, 0.3, 0.25, 0.0)), (0.235, (0.85, 0.45, 0.40, 0.25)),
    (0.27, (0.85, 0.45, 0.40, 0.25)), (0.30, (0.80, 0.08, 0.06, 0.7)), (0.40, (0.85, 0.10, 0.08, 0.8)),
    (0.45, (0.9, 0.8, 0.65, 0.0)), (0.55, (0.95, 0.90, 0.80, 0.8)), (1.00, (1.0, 1.0, 0.95, 1.0))]
WINDOW = (-200.0, 1200.0)
SUN_DIR = (0.85, -0.35, 0.55)  # world direction toward the sun: from the right, above (the camera is front left)


def strip(paths, out, height=256):
    import OpenImageIO as oiio
    tiles = []
    for p in paths:
        buf = oiio.ImageBuf(str(p))
        spec = buf.spec()
        w = int(round(spec.width * height / spec.height))
        small = oiio.ImageBufAlgo.resize(buf, roi=oiio.ROI(0, w, 0, height, 0, 1, 0, 3))
        tiles.append(np.asarray(small.get_pixels(oiio.FLOAT))[..., :3])
        tiles.append(np.full((height, 2, 3), 1.0, np.float32))
    img = np.concatenate(tiles[:-1], axis=1).astype(np.float32)
    o = oiio.ImageOutput.create(str(out))
    o.open(str(out), oiio.ImageSpec(img.shape[1], img.shape[0], 3, "uint8"))
    o.write_image(np.ascontiguousarray(img))
    o.close()


def add_sun():
    import bpy
    from mathutils import Vector
    sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    bpy.context.scene.collection.objects.link(sun)
    sun.rotation_euler = Vector(SUN_DIR).normalized().to_track_quat("Z", "Y").to_euler()
    sun.data.energy = 3.0
    sun.data.angle = math.radians(8.0)  # the extinction shadows' default cone half-angle: 8 degrees... as a disc
    bpy.context.view_layer.update()
    return sun


def cycles_material(obj, ref_mm, mm_per_bu):
    """A Principled Volume: density attribute (HU) -> window -> the same ramp (colour, alpha) -> extinction
    min(-ln(1 - alpha), ln 1e4) / ref_mm x mm_per_bu (per Blender unit)."""
    import bpy
    E = FAB.addon.effects.extao
    from helpers import empty_node_material  # tests/helpers.py (on the path through harness)
    mat, nt, out, attr = empty_node_material("extao cycles")
    rng = nt.nodes.new("ShaderNodeMapRange")
    rng.inputs["From Min"].default_value, rng.inputs["From Max"].default_value = WINDOW
    rng.clamp = True
    ramp = nt.nodes.new("ShaderNodeValToRGB")
    ramp.color_ramp.interpolation = "LINEAR"
    els = ramp.color_ramp.elements
    while len(els) > 1:
        els.remove(els[-1])
    els[0].position, els[0].color = RAMP[0][0], RAMP[0][1]
    for p, c in RAMP[1:]:
        e = els.new(p)
        e.color = c
    one_minus = nt.nodes.new("ShaderNodeMath")
    one_minus.operation = "SUBTRACT"
    one_minus.inputs[0].default_value = 1.0
    floor_ = nt.nodes.new("ShaderNodeMath")
    floor_.operation = "MAXIMUM"
    floor_.inputs[1].default_value = math.exp(-E.TAU_MAX)  # the cap: tau <= TAU_MAX
    ln = nt.nodes.new("ShaderNodeMath")
    ln.operation = "LOGARITHM"
    ln.inputs[1].default_value = math.e
    scale = nt.nodes.new("ShaderNodeMath")
    scale.operation = "MULTIPLY"
    scale.inputs[1].default_value = -mm_per_bu / ref_mm
    vol = nt.nodes.new("ShaderNodeVolumePrincipled")
    # the node multiplies Density by its Density Attribute, "density" by default: our HU values (x 1200 in bone,
    # negative in soft tissue) -- the density is computed above, so no attribute here
    vol.inputs["Density Attribute"].default_value = ""
    L = nt.links
    L.new(attr.outputs["Fac"], rng.inputs["Value"])
    L.new(rng.outputs["Result"], ramp.inputs["Fac"])
    L.new(ramp.outputs["Alpha"], one_minus.inputs[1])
    L.new(one_minus.outputs[0], floor_.inputs[0])
    L.new(floor_.outputs[0], ln.inputs[0])
    L.new(ln.outputs[0], scale.inputs[0])
    L.new(scale.outputs[0], vol.inputs["Density"])
    L.new(ramp.outputs["Color"], vol.inputs["Color"])
    L.new(vol.outputs["Volume"], out.inputs["Volume"])
    return mat


def main():
    import bpy
    from samples import phantoms
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, default=384)
    ap.add_argument("--torso", type=int, default=128)
    ap.add_argument("--cycles-samples", type=int, default=16)
    ap.add_argument("--cycles-res", type=int, default=160, help="Cycles image size (CPU path tracing of a dense "
                    "volume: ~10 min at 320^2 x 24 samples on this machine)")
    a = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    GALLERY.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="fabrica-gallery-extao-"))
    bpy.ops.wm.read_homefile(use_empty=True)
    FAB.addon.render.derived.clear()
    hu, _lab, aff, _ = phantoms.torso(a.torso)
    obj = H.add_volume(hu, aff, work, name="torso", preset="CT_BONE", scale=0.01, modality="CT")
    H.helpers.set_ramp(obj, RAMP, WINDOW)
    H.frame_camera(obj, hu.shape, direction=(-0.35, -1.0, 0.15), fill=1.1)
    H.setup_render(a.res, a.res, spv=2.0, jitter=True, world=(0.02, 0.022, 0.028))
    sc = bpy.context.scene
    sc.render.film_transparent = False
    add_sun()
    fs = obj.data.fabrica
    paths = []
    for name, dsat_on, ext_on, shadows in (("dsat", True, False, False), ("extao", False, True, False),
                                           ("extao_shadows", False, True, True)):
        fs.dsat.enabled = dsat_on
        fs.extao.enabled = ext_on
        fs.extao.shadows = shadows
        bpy.context.view_layer.update()
        t, _te, rgba = H.render()
        p = OUT / f"torso_{name}.png"
        H.save_png(rgba, p)
        paths.append(p)
        print(f"[gallery] {name}: {t:.2f} s", flush=True)
    # Cycles: the same object (the same .vdb), a matching principled volume. Cycles reads the file, which the
    # import writes in the background (docs/import.md): wait until the datablock points at it
    FAB.addon.cache_writer.wait()
    d, _v = H.in_gpu_context(lambda dg: H.scene_desc(dg))
    item = d.volumes[0]
    ref_mm = FAB.addon.effects.extao.ref_mm(item)
    mm_per_bu = 1.0 / 0.01  # the import scale: 0.01 Blender units per mm
    old = list(obj.data.materials)
    obj.data.materials.clear()
    obj.data.materials.append(cycles_material(obj, ref_mm, mm_per_bu))
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = a.cycles_samples
    sc.render.resolution_x = sc.render.resolution_y = a.cycles_res
    # a scattering volume reflects ~albedo / (4 pi) of a sun where Phong's diffuse surface gives albedo / pi: the sun
    # 4x brighter for Cycles (the Fabrica frames' ambient has no counterpart here); one volume bounce; denoised
    # (OpenImageDenoise: 16 samples of a dense volume are speckle otherwise)
    sun = bpy.data.objects["sun"]
    sun.data.energy *= 4.0
    sc.cycles.use_denoising = True
    sc.cycles.volume_bounces = 1
    sc.cycles.max_bounces = 2
    sc.render.image_settings.file_format = "PNG"
    p = OUT / "torso_cycles.png"
    sc.render.filepath = str(p)
    t = time.perf_counter()
    bpy.ops.render.render(write_still=True)
    print(f"[gallery] cycles: {time.perf_counter() - t:.1f} s", flush=True)
    img = bpy.data.images.load(str(p))
    px = np.array(img.pixels[:], np.float32).reshape(-1, 4)[:, :3]
    if float(np.mean(np.abs(px - np.median(px, axis=0)).max(-1) > 0.03)) > 0.01:  # more than sampling noise
        paths.append(p)
    else:  # before vdb_write's PERM_FLIP (a mirrored grid transform) Cycles showed only the world here
        print("[gallery] WARNING: Cycles rendered no volume (a uniform image): its panel is left out of the strip",
              flush=True)
    obj.data.materials.clear()
    for m in old:
        obj.data.materials.append(m)
    sun.data.energy /= 4.0
    sc.render.engine = "FABRICA"
    strip(paths, GALLERY / "strip_extao_torso.png")
    print(f"[gallery] strip in {GALLERY / 'strip_extao_torso.png'}")


if __name__ == "__main__":
    t0 = time.perf_counter()
    main()
    print(f"[gallery] {time.perf_counter() - t0:.0f} s")
