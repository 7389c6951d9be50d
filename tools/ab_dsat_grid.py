"""A/B of DSAT's coarse occlusion grid on a transfer-function edit (issue 20; docs/dsat.md "Large volumes"): 'w' =
upsampled into the gradient texture's w, 'own' = its own R16F texture (``effects.dsat.build.OWN_GRID_MIN_VOXELS``
set huge / 0 in turn), both in one process, interleaved per round; 'old' = whatever the installed build does (for a
build without that constant, e.g. c2ce2b6: run this file with TREE set to a checkout whose tools/harness.py has
``tf_edit``, and FABRICA_ZIP to the old build). The scan and the edits are
the interactive bench section's (tools/benches/interactive.py: ct_like, the 'tf' child's window / ramp / opacity
edits). Each round and mode: one untimed F12 (the switch), an edit + F12, an unchanged F12; wall time and the
process's CPU time (``time.process_time()``: llvmpipe's threads included, which other jobs on the cores do not
inflate). Prints ``RESULT {json}``.

    FABRICA_ZIP=dist/fabrica-0.1.0-linux_x64.zip .venv-bench/bin/python tools/ab_dsat_grid.py 512 6 w,own
"""
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.environ.get("TREE", str(Path(__file__).resolve().parents[1])) + "/tools")
import numpy as np  # noqa: E402
from benches.interactive import ct_like, write_nifti  # noqa: E402
import harness as H  # noqa: E402
import bpy  # noqa: E402

FAB = H.FAB
TH = {"w": 1 << 62, "own": 0, "old": None}


def main(n, reps, modes):
    work = Path(tempfile.mkdtemp(prefix="fabrica-ab-dsat-"))
    arr, sp = ct_like((n, n, n))
    path = work / "ct.nii"
    write_nifti(path, arr, sp)
    del arr
    H.fresh()
    obj, _ = FAB.addon.importer.import_volume(bpy.context, str(path), fmt="nifti", directory=str(work), name="ct",
                                              modality="CT")
    bpy.context.view_layer.update()
    H.frame_camera(obj, (n, n, n), fill=1.25)
    H.setup_render(512, 512, spv=1.0, jitter=False)
    fs = obj.data.fabrica
    fs.dsat.enabled = True
    B = getattr(FAB.addon.effects.dsat, "build", None)

    def mode(m):
        if TH[m] is not None:
            B.OWN_GRID_MIN_VOXELS = TH[m]

    edit = H.tf_edit(obj, (1.1, 1.05))  # the interactive section's edits (each changes the TF)
    for m in modes:  # warm-up: both variants compiled, the deferred gradient texture built (second frame)
        mode(m)
        H.render()
        H.render()
    t = {m: {"edit": [], "same": [], "edit_cpu": [], "same_cpu": []} for m in modes}

    def timed(m, kind):
        c0 = time.process_time()
        t[m][kind].append(H.render()[0])
        t[m][kind + "_cpu"].append(time.process_time() - c0)
    for i in range(reps):
        for m in modes[i % len(modes):] + modes[:i % len(modes)]:
            mode(m)
            H.render()  # the switch (untimed)
            edit(i)
            timed(m, "edit")
            timed(m, "same")
    d = H.scene_desc()[0].volumes[0]
    out = {"n": n, "grid_step": FAB.addon.effects.dsat.grid_step(d, d.effects["dsat"]), "load": list(os.getloadavg()),
           "t": t}
    for m in modes:
        out[m] = {}
        for suf in ("", "_cpu"):
            e, u = np.median(t[m]["edit" + suf]), np.median(t[m]["same" + suf])
            a, b = t[m]["same" + suf][0::2], t[m]["same" + suf][1::2]
            out[m].update({f"ratio{suf}": e / u, f"edit{suf}_ms": e * 1e3, f"same{suf}_ms": u * 1e3,
                           f"noise{suf}": abs(np.median(a) / np.median(b) - 1)})
    print("RESULT " + json.dumps(out))


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3].split(",") if len(sys.argv) > 3 else ["w", "own"])
