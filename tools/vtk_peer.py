"""VTK peer renderer for tools/bench.py, run in its own process (its GL context must not meet Blender's).

    python tools/vtk_peer.py config.json result.json

config.json: {"volume": "vol.npy" (int16/float (nz, ny, nx)), "spacing": [sx, sy, sz] mm, "origin": [x, y, z] mm,
              "lut": "lut.npy" ((N, 4) linear RGBA, alpha = opacity per voxel length), "window": [lo, hi],
              "camera": {"position", "focal_point", "view_up", "view_angle" (deg, vertical), "parallel_scale"?},
              "size": [W, H], "spvs": [1, 2], "reps": 5, "mappers": ["gpu", "cpu"],
              "light": {"ambient", "diffuse", "specular", "specular_power"}, "out_dir": "...",
              "blend": "composite" (default) | "mip" (SetBlendModeToMaximumIntensity), "shade": true (default),
              "tag": "" (prefix of the saved image names)}
result.json: {"vtk_version", "window_class", "gpu": {"1": {"times": [...], "median": s, "warmup": s,
              "coverage": fraction of pixels with alpha-ish content}, ...}, "cpu": {...}}

Timing of one frame = renderWindow.Render() + reading the pixels back (the read waits for the GPU; Fabrica's
frame also ends with a read-back), after one warm-up frame (shader compile, texture upload, gradient tables).
"""
import json
import os
import sys
import time

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

import numpy as np  # noqa: E402


def main(cfg_path, out_path):
    cfg = json.load(open(cfg_path))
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
    volume = vtk.vtkVolume()
    volume.SetProperty(prop)
    ren.AddVolume(volume)
    result = {"vtk_version": vtk.vtkVersion.GetVTKVersion(), "window_class": rw.GetClassName(),
              "size": [W, H], "voxels": [nx, ny, nz]}
    spacing = float(min(cfg["spacing"]))
    reps = int(cfg.get("reps", 5))
    for which in cfg.get("mappers", ["gpu", "cpu"]):
        if which == "gpu":
            m = vtk.vtkGPUVolumeRayCastMapper()
            m.SetUseJittering(0)
        else:
            m = vtk.vtkFixedPointVolumeRayCastMapper()
            m.SetImageSampleDistance(1.0)
            m.SetMinimumImageSampleDistance(1.0)
            m.SetMaximumImageSampleDistance(1.0)
            m.SetAutoAdjustSampleDistances(0)
            m.SetLockSampleDistanceToInputSpacing(0)
            m.SetNumberOfThreads(os.cpu_count() or 1)
        m.SetInputData(img)
        blend = cfg.get("blend", "composite")
        if blend == "mip":
            m.SetBlendModeToMaximumIntensity()
        elif blend == "composite":
            m.SetBlendModeToComposite()
        else:
            raise ValueError(f"unknown blend mode {blend!r}")
        m.SetAutoAdjustSampleDistances(0)
        volume.SetMapper(m)
        res = {"class": m.GetClassName(), "blend": blend}
        for spv in cfg["spvs"]:
            m.SetSampleDistance(spacing / float(spv))
            if which == "cpu":
                m.SetInteractiveSampleDistance(spacing / float(spv))
            ren.ResetCameraClippingRange()
            times = []
            pix = None
            for k in range(reps + 1):
                t0 = time.perf_counter()
                rw.Render()
                pix = vtk.vtkUnsignedCharArray()
                rw.GetRGBACharPixelData(0, 0, W - 1, H - 1, 0, pix)
                times.append(time.perf_counter() - t0)
            rgba = ns.vtk_to_numpy(pix).reshape(H, W, 4)
            d = {"warmup": times[0], "times": times[1:], "median": float(np.median(times[1:])),
                 "sample_distance_mm": spacing / float(spv),
                 "coverage": float(np.mean(rgba[..., :3].max(axis=-1) > 8))}
            od = cfg.get("out_dir")
            if od:
                p = os.path.join(od, f"vtk_{cfg.get('tag', '')}{which}_spv{spv:g}.npy")
                np.save(p, rgba)
                d["image"] = p
            res[f"{spv:g}"] = d
        result[which] = res
        volume.SetMapper(None)
        del m
    json.dump(result, open(out_path, "w"), indent=1)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
