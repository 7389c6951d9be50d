"""VTK peer renderer for the bench (tools/benches/), run in its own process (its GL context must not meet Blender's).

    python tools/vtk_peer.py config.json result.json     # batch: warm-up + ``reps`` frames per target
    python tools/vtk_peer.py --serve config.json         # serve: frames on request, to interleave with Fabrica's

config.json: {"volume": "vol.npy" (int16/float (nz, ny, nx)), "spacing": [sx, sy, sz] mm, "origin": [x, y, z] mm,
              "lut": "lut.npy" ((N, 4) linear RGBA, alpha = opacity per voxel length), "window": [lo, hi],
              "camera": {"position", "focal_point", "view_up", "view_angle" (deg, vertical)},
              "size": [W, H], "spvs": [1, 2], "reps": 5, "mappers": ["gpu", "cpu"],
              "light": {"ambient", "diffuse", "specular", "specular_power"}, "out_dir": "...",
              "blend": "composite" (default) | "mip" (SetBlendModeToMaximumIntensity), "shade": true (default),
              "tag": "" (prefix of the saved image names)}

A *target* is one mapper at one sampling rate, named "<mapper>_<spv>" (e.g. "gpu_1"): its own offscreen render
window, renderer, volume and mapper, so switching between targets re-uploads nothing. Each target renders one
warm-up frame at start (shader compile, texture upload, gradient tables).

Serve mode: after the warm-ups it prints ``@@ {"ready": true, "vtk_version", "window_class", "targets":
{name: {"class", "blend", "warmup", "sample_distance_mm"}}}``; then it reads one command per line from stdin and
answers with one ``@@ {...}`` line: ``render NAME`` -> {"t": seconds}; ``save`` -> {"images": {name: .npy path of
its last frame}, "coverage": {name: fraction}}; ``quit`` -> {} and exit. Other stdout lines are not answers.

Batch mode (result.json): {"vtk_version", "window_class", "gpu": {"1": {"times", "median", "warmup", "coverage",
"image"}, ...}, "cpu": {...}}.

Timing of one frame = renderWindow.Render() + reading the pixels back (the read waits for the GPU; Fabrica's
frame also ends with a read-back).
"""
import json
import os
import sys
import time

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

import numpy as np  # noqa: E402


def build(cfg):
    """{name: target dict} for every mapper x spv of the config, each with its own render window."""
    import vtk
    from vtk.util import numpy_support as ns

    arr = np.load(cfg["volume"])
    if arr.dtype not in (np.int16, np.uint16, np.uint8, np.float32):
        arr = arr.astype(np.float32)
    nz, ny, nx = arr.shape
    img = vtk.vtkImageData()
    img.SetDimensions(nx, ny, nz)
    img.SetSpacing(*cfg["spacing"])
    img.SetOrigin(*cfg["origin"])
    flat = np.ascontiguousarray(arr).ravel()  # x fastest: VTK's point order
    va = ns.numpy_to_vtk(flat, deep=True)
    va.SetName("density")
    img.GetPointData().SetScalars(va)

    lut = np.load(cfg["lut"])
    lo, hi = cfg["window"]
    n = lut.shape[0]
    ctf = vtk.vtkColorTransferFunction()
    otf = vtk.vtkPiecewiseFunction()
    for i in range(n):
        x = lo + (hi - lo) * i / (n - 1)
        ctf.AddRGBPoint(x, *(float(c) for c in lut[i, :3]))
        otf.AddPoint(x, float(lut[i, 3]))
    ctf.ClampingOn()
    otf.ClampingOn()
    light = cfg["light"]
    prop = vtk.vtkVolumeProperty()
    prop.SetColor(ctf)
    prop.SetScalarOpacity(otf)
    prop.SetInterpolationTypeToLinear()
    prop.SetScalarOpacityUnitDistance(float(min(cfg["spacing"])))  # opacity per voxel length, like Fabrica
    if cfg.get("shade", True):
        prop.ShadeOn()
    else:
        prop.ShadeOff()
    prop.SetAmbient(light["ambient"])
    prop.SetDiffuse(light["diffuse"])
    prop.SetSpecular(light["specular"])
    prop.SetSpecularPower(light["specular_power"])
    W, H = cfg["size"]
    spacing = float(min(cfg["spacing"]))
    blend = cfg.get("blend", "composite")
    if blend not in ("mip", "composite"):
        raise ValueError(f"unknown blend mode {blend!r}")
    targets = {}
    for which in cfg.get("mappers", ["gpu", "cpu"]):
        for spv in cfg["spvs"]:
            rw = vtk.vtkRenderWindow()
            rw.SetOffScreenRendering(1)
            rw.SetSize(W, H)
            ren = vtk.vtkRenderer()
            ren.SetBackground(0, 0, 0)
            rw.AddRenderer(ren)
            cam = ren.GetActiveCamera()
            c = cfg["camera"]
            cam.SetPosition(*c["position"])
            cam.SetFocalPoint(*c["focal_point"])
            cam.SetViewUp(*c["view_up"])
            cam.SetViewAngle(c["view_angle"])
            if which == "gpu":
                m = vtk.vtkGPUVolumeRayCastMapper()
                m.SetUseJittering(0)
            else:
                m = vtk.vtkFixedPointVolumeRayCastMapper()
                m.SetImageSampleDistance(1.0)
                m.SetMinimumImageSampleDistance(1.0)
                m.SetMaximumImageSampleDistance(1.0)
                m.SetLockSampleDistanceToInputSpacing(0)
                m.SetNumberOfThreads(os.cpu_count() or 1)
                m.SetInteractiveSampleDistance(spacing / float(spv))
            m.SetInputData(img)
            if blend == "mip":
                m.SetBlendModeToMaximumIntensity()
            else:
                m.SetBlendModeToComposite()
            m.SetAutoAdjustSampleDistances(0)
            m.SetSampleDistance(spacing / float(spv))
            volume = vtk.vtkVolume()
            volume.SetProperty(prop)
            volume.SetMapper(m)
            ren.AddVolume(volume)
            ren.ResetCameraClippingRange()
            targets[f"{which}_{spv:g}"] = {"rw": rw, "ren": ren, "mapper": m, "volume": volume, "W": W, "H": H,
                                           "which": which, "spv": spv, "class": m.GetClassName(), "blend": blend,
                                           "sample_distance_mm": spacing / float(spv), "pix": None}
    meta = {"vtk_version": vtk.vtkVersion.GetVTKVersion(),
            "window_class": next(iter(targets.values()))["rw"].GetClassName() if targets else "",
            "size": [W, H], "voxels": [nx, ny, nz]}
    return targets, meta


def frame(t):
    """One frame of a target: Render() + pixel read-back; returns seconds (the pixels stay on the target)."""
    import vtk
    t0 = time.perf_counter()
    t["rw"].Render()
    pix = vtk.vtkUnsignedCharArray()
    t["rw"].GetRGBACharPixelData(0, 0, t["W"] - 1, t["H"] - 1, 0, pix)
    dt = time.perf_counter() - t0
    t["pix"] = pix
    return dt


def rgba(t):
    from vtk.util import numpy_support as ns
    return ns.vtk_to_numpy(t["pix"]).reshape(t["H"], t["W"], 4)


def save(targets, cfg):
    images, cov = {}, {}
    od = cfg.get("out_dir") or "."
    for name, t in targets.items():
        if t["pix"] is None:
            continue
        a = rgba(t)
        p = os.path.join(od, f"vtk_{cfg.get('tag', '')}{name}.npy")
        np.save(p, a)
        images[name] = p
        cov[name] = float(np.mean(a[..., :3].max(axis=-1) > 8))
    return images, cov


def answer(d):
    sys.stdout.write("@@ " + json.dumps(d) + "\n")
    sys.stdout.flush()


def serve(cfg_path):
    cfg = json.load(open(cfg_path))
    try:
        targets, meta = build(cfg)
        info = {}
        for name, t in targets.items():
            info[name] = {"class": t["class"], "blend": t["blend"], "warmup": frame(t),
                          "sample_distance_mm": t["sample_distance_mm"]}
    except Exception as e:  # noqa: BLE001 - the bench reports it
        answer({"error": f"{type(e).__name__}: {e}"})
        return
    answer(dict(meta, ready=True, targets=info))
    for ln in sys.stdin:
        words = ln.split()
        if not words:
            continue
        try:
            if words[0] == "render":
                answer({"t": frame(targets[words[1]])})
            elif words[0] == "save":
                images, cov = save(targets, cfg)
                answer({"images": images, "coverage": cov})
            elif words[0] == "quit":
                answer({})
                return
            else:
                answer({"error": f"unknown command {ln.strip()!r}"})
        except Exception as e:  # noqa: BLE001
            answer({"error": f"{type(e).__name__}: {e}"})


def batch(cfg_path, out_path):
    cfg = json.load(open(cfg_path))
    targets, result = build(cfg)
    reps = int(cfg.get("reps", 5))
    for name, t in targets.items():
        times = [frame(t) for _ in range(reps + 1)]
        a = rgba(t)
        d = {"warmup": times[0], "times": times[1:], "median": float(np.median(times[1:])),
             "sample_distance_mm": t["sample_distance_mm"], "coverage": float(np.mean(a[..., :3].max(axis=-1) > 8))}
        od = cfg.get("out_dir")
        if od:
            p = os.path.join(od, f"vtk_{cfg.get('tag', '')}{t['which']}_spv{t['spv']:g}.npy")
            np.save(p, a)
            d["image"] = p
        res = result.setdefault(t["which"], {"class": t["class"], "blend": t["blend"]})
        res[f"{t['spv']:g}"] = d
    json.dump(result, open(out_path, "w"), indent=1)


if __name__ == "__main__":
    if sys.argv[1] == "--serve":
        serve(sys.argv[2])
    else:
        batch(sys.argv[1], sys.argv[2])
