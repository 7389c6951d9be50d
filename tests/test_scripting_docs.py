"""docs/scripting.md's examples run as written: every ```python block after a `<!-- run -->` line, in order, in
one session (a fresh file), with MNI_T1 (tests/mni.py) and OUT given. Then what they claim is checked: a
four-frame turntable of the MNI brain with a cut and the finish, frames that differ; the pick's voxel and the
cut's classes in their stated orders; the keyframed in-between frame = the numpy reference of that frame."""
import re
from pathlib import Path

import bpy
import numpy as np

from helpers import desc_from_scene, srgb

ROOT = Path(__file__).resolve().parents[1]
import mni

DOC = ROOT / "docs" / "scripting.md"


def blocks():
    return re.findall(r"<!-- run -->\s*```python\n(.*?)```", DOC.read_text(), re.S)


def _png(path):
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(path))
    spec = inp.spec()
    px = np.asarray(inp.read_image(0, 0, 0, spec.nchannels, "float")).reshape(spec.height, spec.width, -1)
    inp.close()
    return px[::-1]  # bottom row first, like the reference


def test_the_examples_run_and_show_what_they_say(fab, tmp_out):
    code = blocks()
    assert len(code) == 3, "docs/scripting.md: the turntable, the pick / cut, the keyframes"
    ns = {"MNI_T1": mni.mni_paths()["t1"], "OUT": str(tmp_out) + "/", "__name__": "__docs__"}
    for i, src in enumerate(code):
        exec(compile(src, f"docs/scripting.md block {i + 1}", "exec"), ns)  # noqa: S102 - our own documentation
    brain = ns["brain"]
    # the turntable: four frames written, drawn (not the paper alone), each different
    assert brain.data["fabrica_modality"] == "MR" and brain.data.get("fabrica_modality_guessed")
    frames = [_png(p) for p in ns["frames"]]
    assert len(frames) == 4 and all(f.shape[:2] == (96, 96) for f in frames)
    for a, b in zip(frames, frames[1:]):
        assert np.abs(a - b).mean() > 2e-3
    for f in frames:  # the brain covers part of each frame; the finish's paper canvas is in the corners
        assert (np.abs(f[..., :3] - f[0, 0, :3]).max(-1) > 0.1).mean() > 0.05
        assert np.abs(f[0, 0, :3] - frames[0][0, 0, :3]).max() < 0.1 and f[0, 0, :3].min() > 0.5
    # the pick and the cut: index (x, y, z), arrays [z, y, x]
    nx, ny, nz = brain.data["fabrica_dims"]
    reg = ns["regions"]
    assert reg.state.shape == (nz, ny, nx) == (189, 233, 197)
    x, y, z = ns["hit"].voxel
    assert 0 <= x < nx and 0 <= y < ny and 0 <= z < nz
    assert ns["state_at_pick"] in (0, 4)  # no labels: a voxel is kept or cut away
    arr = fab.addon.readback.volume_arrays(brain)[0]
    assert arr[z, y, x] > 20, arr[z, y, x]  # the picked voxel is brain (the skull-stripped background is 0)
    c = reg.counts()
    assert c["kept"] > 0 and c["cut_away"] > 0 and c["extruded"] == 0  # no labels: nothing extruded
    # the keyframes: the in-between frame 2 of the fading TF = the numpy reference of frame 2
    fading = [_png(p) for p in ns["fading"]]
    assert len(fading) == 2 and np.abs(fading[0] - fading[1]).mean() > 1e-3
    scene = bpy.context.scene
    scene.frame_set(2)
    desc = desc_from_scene(fab)
    assert 0.7 < desc.volumes[0].opacity_scale < 1.0  # halfway between the keys' 1.0 and 0.7
    # the animation's frame 2 = a still of frame 2 (8-bit, Blender's dither: within 1.5 / 255)
    from helpers import render as f12
    still, _ = f12(str(tmp_out / "still_frame2.png"))
    assert np.abs(srgb(np.clip(still[..., :3], 0, 1)) - fading[1][..., :3]).max() < 1.5 / 255
    # and, with the jitter off (the reference samples without it), the still = the numpy reference
    scene.fabrica.jitter = False
    desc = desc_from_scene(fab)
    ref, _ = fab.addon.render.reference.render(desc)
    rgba, _ = f12(str(tmp_out / "still_frame2_nojitter.png"))
    err = np.abs(rgba[..., :3] - ref[..., :3])
    print(f"frame 2 without jitter vs the reference: mean {err.mean():.2e}, max {err.max():.2e}")
    assert err.mean() < 1e-5 and err.max() < 1e-3  # measured: mean 1.1e-6, max 2.2e-4
