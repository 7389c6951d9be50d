"""A render farm's frame split (issue 18, item 3; docs/scripting.md "Render farms"): an animated scene saved to a
.blend, its frame range rendered by one headless process and, split in three, by three separate processes (as
three farm workers would: each opens the file and renders its part with render(animation=True)); every frame is
bit-identical. A worker without the extension: the recipe's guard stops it before it renders anything (Blender
itself would fall back to EEVEE with only an error line in the log)."""
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import bpy
import numpy as np

from helpers import batch_render
from xs_helpers import CT_WINDOW, cut, torso

DOCS = Path(__file__).resolve().parents[1] / "docs" / "scripting.md"

WORKER = """
    s = scene.render.image_settings
    s.file_format = "OPEN_EXR"
    s.color_depth = "32"
    scene.frame_start, scene.frame_end = int(sys.argv[3]), int(sys.argv[4])
    assert scene.render.engine == "FABRICA", scene.render.engine
    r = bpy.ops.render.render(animation=True)
    assert r == {"FINISHED"}, r
"""


def _read(path):
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(path))
    spec = inp.spec()
    px = np.asarray(inp.read_image(0, 0, 0, spec.nchannels, "float")).reshape(spec.height, spec.width, -1)
    inp.close()
    return px


def _worker(blend, out, first, last, script):
    """One farm worker: batch_render with the frame range as extra arguments."""
    return batch_render(blend, out, WORKER, script, args=(first, last))


def test_three_workers_give_the_frames_of_one(fab, tmp_out):
    api = fab.api
    obj, c, *_ = torso(fab, tmp_out, n=24, w=32, h=32)
    scene = bpy.context.scene
    scene.fabrica.jitter = True  # the per-frame seeded jitter must also be the same in every process
    plane = cut(obj, c)
    api.orbit_camera(obj, 1, 6, turns=0.5)
    api.set_transfer_function(obj, window=CT_WINDOW)
    api.extrude(obj, 2, 1, 5.0)
    api.keyframe(obj, 1, planes=True)
    api.set_transfer_function(obj, window=(CT_WINDOW[0] + 300, CT_WINDOW[1] + 300), opacity=0.7)
    api.extrude(obj, 2, 1, 35.0)
    plane.location = plane.location + plane.matrix_world.to_3x3().col[2] * 0.05
    api.keyframe(obj, 6, planes=True)
    api.set_effect("finish", contour_width=1.0)
    blend = tmp_out / "farm.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    one, three = tmp_out / "one" / "f_", tmp_out / "three" / "f_"
    r = _worker(blend, one, 1, 6, tmp_out / "worker.py")
    assert r.returncode == 0, r.stderr[-3000:]
    for a, b in ((1, 2), (3, 4), (5, 6)):
        r = _worker(blend, three, a, b, tmp_out / f"worker_{a}.py")
        assert r.returncode == 0, r.stderr[-3000:]
    frames = []
    for f in range(1, 7):
        p1, p3 = Path(f"{one}{f:04d}.exr"), Path(f"{three}{f:04d}.exr")
        assert p1.exists() and p3.exists(), f
        x1, x3 = _read(p1), _read(p3)
        assert x1.dtype == np.float32 and x1.shape == x3.shape == (32, 32, 4)
        assert np.array_equal(x1.view(np.uint32), x3.view(np.uint32)), f"frame {f} differs between the splits"
        frames.append(x1)
    # an animation, not six copies of one frame, and something drawn
    assert all(np.abs(frames[i] - frames[i + 1]).mean() > 1e-3 for i in range(5))
    assert all((fr[..., 3] > 0.5).mean() > 0.05 for fr in frames)


def _guard():
    """The farm recipe's guard, as docs/scripting.md gives it."""
    text = DOCS.read_text()
    m = re.search(r"<!-- farm-guard -->\s*```python\n(.*?)```", text, re.S)
    assert m, "docs/scripting.md has no farm guard block"
    return m.group(1)


def test_the_farm_guard_stops_a_worker_without_the_extension(fab, tmp_out):
    """A worker whose Blender lacks the extension: opening the file leaves the engine as EEVEE (measured: Blender
    logs "Engine 'FABRICA' not available" and would render EEVEE frames); the guard exits with status 1 and says
    what to install, and no frame is written. With the extension the guard passes."""
    torso(fab, tmp_out, n=16, w=16, h=16)
    blend = tmp_out / "farm.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    guard = tmp_out / "guard.py"
    guard.write_text(_guard())
    empty_user = tmp_out / "user_without_fabrica"
    empty_user.mkdir(exist_ok=True)
    render = tmp_out / "without.py"
    out = tmp_out / "without_"
    render.write_text(textwrap.dedent(f"""
        import runpy, sys, bpy
        bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
        print("ENGINE", bpy.context.scene.render.engine)
        runpy.run_path({str(guard)!r}, run_name="__main__")
        bpy.context.scene.render.filepath = sys.argv[2]
        bpy.ops.render.render(animation=True)
    """))
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(empty_user))
    r = subprocess.run([sys.executable, str(render), str(blend), str(out)], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 1, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    assert "ENGINE BLENDER_EEVEE" in r.stdout
    assert "Fabrica is not installed" in r.stdout + r.stderr
    assert not list(tmp_out.glob("without_*.png"))
    ok = batch_render(blend, tmp_out / "with_", f"import runpy\nrunpy.run_path({str(guard)!r}, run_name='__main__')\n"
                      "print('GUARD PASSED')\n", tmp_out / "with.py")
    assert ok.returncode == 0 and "GUARD PASSED" in ok.stdout, ok.stderr[-2000:]
