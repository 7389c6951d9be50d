"""Scans larger than the machine (issue 21 item 6, docs/large-scans.md): the estimate from the header, refusal
with the numbers, crop and box-filtered downsampling applied while reading (slab by slab), progress and Esc.

Files are written by the writers other tools use (tests/gen/large_scans.py in .venv-gen) and read by the
extension's bundled readers. The slab-wise read is compared with a brute-force block mean of the whole read of
the same file, the affine with the brute-force centre of every block, and the peak RSS of a downsampled import
(in a separate Blender process, /proc/self/status VmHWM after /proc/self/clear_refs) with the full float32 array
it must never allocate."""
import importlib
import itertools
import json
import os
import subprocess
import sys
import textwrap

import bpy
import numpy as np
import pytest

from helpers import run_gen

HERE = os.path.dirname(os.path.abspath(__file__))
GEN = os.path.join(HERE, "gen", "large_scans.py")
KINDS = ("nii", "nii.gz", "nii-scaled", "nrrd-raw", "nrrd-gzip", "tiff", "tiff-dir", "dicom", "raw", "npy")


@pytest.fixture(scope="module")
def gen_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("large_scans")


def scan(gen_dir, kind, dims=(13, 11, 9), dtype="int16"):
    return run_gen(GEN, gen_dir, kind, *dims, dtype).strip().splitlines()[-1]


def mods(fab):
    m = lambda n: importlib.import_module(f"{fab.__name__}.addon.{n}")  # noqa: E731
    return m("readers.slabs"), m("memory"), m("importer"), m("readers")


def raw_opts(readers, dims=(13, 11, 9), dtype="int16"):
    return readers.RawOptions(dims=dims, dtype=dtype, endian="little", spacing=(0.7, 0.9, 2.5))


def brute_mean(a, box, factor):
    """Block means by explicit loops over the output voxels (float64), the ragged last blocks included."""
    (i0, i1), (j0, j1), (k0, k1) = box
    fx, fy, fz = factor
    c = np.asarray(a, np.float64)[k0:k1, j0:j1, i0:i1]
    out = np.empty([-(-n // f) for n, f in zip(c.shape, (fz, fy, fx))])
    for bz, by, bx in itertools.product(*(range(n) for n in out.shape)):
        out[bz, by, bx] = c[bz * fz:(bz + 1) * fz, by * fy:(by + 1) * fy, bx * fx:(bx + 1) * fx].mean()
    return out


# ------------------------------------------------------------------------------------------- the box filter
@pytest.mark.parametrize("dtype", ["int16", "uint8", "float32", "uint16"])
@pytest.mark.parametrize("factor", [(2, 3, 4), (5, 1, 2), (1, 1, 1), (20, 2, 3)])
def test_box_reduce_is_the_block_mean(fab, dtype, factor):
    """Every output voxel is the mean of its block (the ragged last block: of the voxels present), like the
    hierarchy's levels; a factor beyond an axis gives one voxel, the mean of the whole axis."""
    slabs = mods(fab)[0]
    rng = np.random.default_rng(7)
    a = (rng.normal(0, 300, (9, 11, 13)) if dtype != "uint8" else rng.integers(0, 255, (9, 11, 13)))
    a = np.abs(a).astype(dtype) if dtype.startswith("u") else a.astype(dtype)
    got = slabs.box_reduce(a, factor)
    ref = brute_mean(a, ((0, 13), (0, 11), (0, 9)), factor)
    assert got.dtype == np.float32 and got.shape == ref.shape
    assert np.max(np.abs(got - ref) / np.maximum(np.abs(ref), 1)) <= 2 ** -23  # the exact mean, rounded once


def test_box_reduce_agrees_with_the_hierarchy(fab):
    """The same definition as the unsharp hierarchy's levels (k on every axis)."""
    slabs = mods(fab)[0]
    hier = importlib.import_module(f"{fab.__name__}.addon.effects.unsharp.hierarchy")
    a = np.random.default_rng(3).integers(-1000, 2000, (17, 10, 23)).astype(np.int16)
    for k in (2, 3, 5):
        assert np.array_equal(slabs.box_reduce(a, (k, k, k)), hier.level(a, k))


def test_reduced_affine_puts_every_block_at_its_centre(fab):
    """Full blocks: the affine maps output index b to the brute-force mean of the block's source voxel centres
    (exact); the ragged last block's true centre lies (f - c)/2 source voxels nearer (the hierarchy's convention):
    measured, and bounded by (f - 1)/2 spacings."""
    slabs = mods(fab)[0]
    aff = np.array([[0.0, 0.0, 2.5, -40.0], [0.7 * 0.8, -0.9 * 0.6, 0.0, 30.0], [0.7 * 0.6, 0.9 * 0.8, 0.0, 12.0],
                    [0, 0, 0, 1]])  # oblique and permuted, anisotropic
    shape = (9, 11, 13)
    red = slabs.reduction(shape, crop=((1, 12), (2, 11), (0, 9)), downsample=(3, 2, 4))
    out = slabs.reduced_affine(aff, red)
    (i0, i1), (j0, j1), (k0, k1) = red.box
    fx, fy, fz = red.factor
    sp = np.linalg.norm(aff[:3, :3], axis=0)
    nz, ny, nx = red.out_shape()
    worst = 0.0
    for bz, by, bx in itertools.product(range(nz), range(ny), range(nx)):
        ii = np.arange(i0 + bx * fx, min(i1, i0 + (bx + 1) * fx))
        jj = np.arange(j0 + by * fy, min(j1, j0 + (by + 1) * fy))
        kk = np.arange(k0 + bz * fz, min(k1, k0 + (bz + 1) * fz))
        pts = np.array([aff @ [i, j, k, 1.0] for i in ii for j in jj for k in kk])
        centre = pts.mean(axis=0)[:3]
        got = (out @ [bx, by, bz, 1.0])[:3]
        full = len(ii) == fx and len(jj) == fy and len(kk) == fz
        if full:
            assert np.allclose(got, centre, atol=1e-9)
        else:
            # the shift: along each ragged axis (f - c)/2 source steps
            shift = sum(((f - len(r)) / 2.0) * aff[:3, ax] for ax, (f, r) in enumerate(((fx, ii), (fy, jj), (fz, kk))))
            assert np.allclose(got - centre, shift, atol=1e-9)
            worst = max(worst, float(np.linalg.norm(got - centre)))
    assert worst > 0  # the box has ragged blocks
    assert worst <= np.linalg.norm(((np.array(red.factor) - 1) / 2) * sp) + 1e-9
    assert np.allclose(np.linalg.norm(out[:3, :3], axis=0), sp * red.factor)


def test_crop_in_millimetres(fab):
    """crop_mm keeps exactly the voxels whose centres lie inside the box (brute force over every voxel)."""
    slabs = mods(fab)[0]
    aff = np.diag([0.7, 0.9, 2.5, 1.0])
    aff[:3, 3] = (-40.0, 30.0, 12.0)
    shape = (9, 11, 13)
    box_mm = ((-38.0, -33.2), (31.5, 36.0), (14.5, 30.0))
    red = slabs.reduction(shape, crop_mm=box_mm, affine=aff)
    keep = []
    for i, j, k in itertools.product(range(13), range(11), range(9)):
        p = aff @ [i, j, k, 1]
        if all(lo <= v <= hi for v, (lo, hi) in zip(p[:3], box_mm)):
            keep.append((i, j, k))
    keep = np.array(keep)
    assert red.box == tuple((int(keep[:, a].min()), int(keep[:, a].max()) + 1) for a in range(3))


def test_bad_crop_and_factor_are_refused(fab, FabricaError):
    slabs = mods(fab)[0]
    for kw, text in ((dict(crop=((0, 14), (0, 11), (0, 9))), "not inside"), (dict(crop=((5, 5), (0, 11), (0, 9))),
                                                                                   "start < end"),
                     (dict(downsample=0), "integers >= 1"), (dict(downsample=(2, 2)), "three"),
                     (dict(downsample=1.5), "an integer factor"), (dict(crop=(0, 1, 2)), "six integer"),
                     (dict(crop_mm=((500, 600), (0, 1), (0, 1)), affine=np.eye(4)), "no voxel centre"),
                     (dict(crop_mm=((0, 5), (0, 5), (0, 5))), "geometry")):
        with pytest.raises(FabricaError, match=text):
            slabs.reduction((9, 11, 13), **kw)


# ------------------------------------------------------------------------------------------- every reader
@pytest.mark.parametrize("kind", KINDS)
def test_slab_read_equals_the_whole_read_reduced(fab, gen_dir, kind, monkeypatch):
    """For every format: the header gives the whole read's shape (and voxel type, affine); the slab-wise crop +
    downsampling (one output plane per slab: SLAB_BYTES = 1) equals the brute-force block mean of the whole
    read, the affine the reduced one, and a crop alone keeps the voxels and their type exactly."""
    slabs, memory, importer, readers = mods(fab)
    path = scan(gen_dir, kind)
    kw = {"raw": raw_opts(readers)} if kind == "raw" else {}
    if kind in ("tiff", "tiff-dir", "npy", "raw"):
        kw["spacing"] = (0.7, 0.9, 2.5)
    whole = readers.read_volume(path, **kw)
    h = slabs.header(path, **kw)
    assert h.shape == whole.array.shape
    assert h.slabs
    assert np.dtype(h.dtype).itemsize >= whole.array.dtype.itemsize
    assert np.allclose(h.affine, whole.affine, atol=1e-9)
    monkeypatch.setattr(slabs, "SLAB_BYTES", 1)
    notes = []
    red = slabs.reduction(h.shape, crop=((1, 12), (0, 10), (2, 9)), downsample=(3, 2, 2), affine=h.affine)
    vol = slabs.read_reduced(h, red, progress=lambda f, t: notes.append((f, t)))
    ref = brute_mean(whole.array, red.box, red.factor)
    assert vol.array.shape == ref.shape == red.out_shape()
    assert np.max(np.abs(vol.array - ref)) <= 1e-3
    assert np.allclose(vol.affine, slabs.reduced_affine(whole.affine, red), atol=1e-9)
    assert vol.meta["dims"] == [4, 5, 4] and vol.meta["downsample"] == [3, 2, 2]
    assert vol.meta["source_dims"] == [13, 11, 9] and vol.meta["format"] == whole.meta["format"]
    assert vol.meta.get("modality") == whole.meta.get("modality")
    assert len(notes) == 4 and notes[-1][0] == 1.0  # progress per slab
    crop = slabs.reduction(h.shape, crop=((2, 7), (3, 11), (1, 8)))
    vc = slabs.read_reduced(h, crop)
    assert np.array_equal(vc.array, whole.array[1:8, 3:11, 2:7])
    assert vc.array.dtype == whole.array.dtype


def test_esc_during_the_slab_read(fab, gen_dir, monkeypatch):
    """Esc between slabs: the import stops (ImportCancelled), no file is left."""
    slabs, memory, importer, readers = mods(fab)
    path = scan(gen_dir, "nii")
    monkeypatch.setattr(slabs, "SLAB_BYTES", 1)
    calls = []

    def cancelled():
        calls.append(1)
        return len(calls) > 3
    d = gen_dir / "esc"
    d.mkdir()
    with pytest.raises(importer.ImportCancelled):
        importer.prepare(path, directory=str(d), downsample=2, cancelled=cancelled)
    assert len(calls) >= 3  # polled during the read, not only before it
    assert list(d.iterdir()) == []


# ------------------------------------------------------------------------------------------- estimate + refusal
def test_estimate_formula(fab):
    """The formula of memory.estimate on the cases it distinguishes (docs/large-scans.md)."""
    memory = mods(fab)[1]
    n = 100 * 200 * 300
    e = memory.estimate((100, 200, 300), "int16")
    # whole read: the source twice; write: the int16 source + float32 + the VDB grid; below 256^3 voxels the
    # first shaded render precomputes RGBA16F gradients (8 bytes a voxel)
    base = memory.RENDER_BASE
    assert e.parts == {"read": 4 * n, "held": 2 * n, "float32": 4 * n, "vdb": 4 * n, "labels": 0,
                       "render": base + 20 * n}
    # the import's own peak: the source + float32 (the grids are built in the background writer's process)
    assert e.ram == base + 20 * n and e.gpu == 10 * n and e.import_peak == 6 * n
    big = memory.estimate((300, 300, 300), "int16")
    nb = 300 ** 3
    assert big.parts["render"] == base + 12 * nb and big.ram == base + 12 * nb and big.gpu == 2 * nb
    m = 50 * 100 * 150
    r = memory.estimate((100, 200, 300), "int16", (50, 100, 150), reduced=True, downsampled=True, slab_bytes=1 << 20)
    assert r.parts["read"] == 4 * m + (3 << 20) and r.parts["held"] == 0 and r.ram == base + 20 * m
    assert r.import_peak == 4 * m + (3 << 20)
    c = memory.estimate((100, 200, 300), "int16", (100, 200, 150), reduced=True, slab_bytes=1 << 20)
    assert c.parts["held"] == 2 * n // 2 and c.parts["read"] == n + (3 << 20)  # a crop keeps the int16 voxels
    w = memory.estimate((100, 200, 300), "int16", (50, 100, 150), slabs=False, reduced=True, downsampled=True)
    assert w.parts["read"] == 4 * n + 4 * m  # no slab path: read whole, then reduced
    f = memory.estimate((10, 10, 10), "float32", labels=True)
    assert f.parts["held"] == 0 and f.parts["labels"] == 8000
    assert f.parts["render"] == base + 4000 + 2000 + 8000 + 2000 + 6000  # gradients and labels on the GPU
    rs = memory.estimate((100, 200, 300), "int16", rescaled=True)
    assert rs.parts["read"] == 4 * n + memory.RESCALE_WORK * n  # a CT's intercept: the rescale's temporaries
    rr = memory.estimate((100, 200, 300), "int16", (50, 100, 150), reduced=True, downsampled=True,
                         slab_bytes=1 << 20, rescaled=True)
    assert rr.parts["read"] == 4 * m + (3 << 20) + memory.RESCALE_WORK * (1 << 19)
    assert memory.slab_size((100, 200, 300), "int16", None, 1, 1 << 20) == 8 * 120000  # whole planes
    assert memory.slab_size((100, 200, 300), "int16", None, 3, 1 << 20) == 6 * 120000  # whole output planes
    assert memory.slab_size((100, 200, 300), "int16", None, 9, 1 << 20) == 9 * 120000  # at least one
    assert memory.slab_size((2, 200, 300), "int16", None, 1, 1 << 30) == 2 * 120000  # at most the scan


def test_limits_and_available_ram(fab, monkeypatch):
    memory = mods(fab)[1]
    avail, src = memory.available_ram()
    assert avail > 0 and src == "MemAvailable"
    with open("/proc/meminfo") as f:
        total = int(next(l for l in f if l.startswith("MemTotal")).split()[1]) * 1024
    assert avail <= total
    monkeypatch.setenv(memory.LIMIT_ENV, "64")
    assert memory.ram_limit() == (64 << 20, f"{memory.LIMIT_ENV}=64")
    monkeypatch.setenv(memory.LIMIT_ENV, "not a number")
    assert memory.ram_limit()[0] == memory.available_ram()[0] or abs(memory.ram_limit()[0] - avail) < 1 << 30
    monkeypatch.setenv(memory.GPU_LIMIT_ENV, "1")
    assert memory.gpu_limit()[0] == 1 << 20


def _limit_between(memory, slabs, shape=(40, 80, 96)):
    """A FABRICA_MEMORY_LIMIT_MB between the estimate of the whole scan and that of the scan downsampled by 2."""
    whole = memory.estimate(shape, "int16").ram
    half = memory.estimate(shape, "int16", tuple(-(-n // 2) for n in shape), reduced=True,
                           slab_bytes=memory.slab_size(shape, "int16", None, 2, slabs.SLAB_BYTES)).ram
    assert half < whole
    return f"{(half + whole) / 2 / 2 ** 20:.4f}"


def _made():
    return len(bpy.data.objects), len(bpy.data.volumes), len(bpy.data.materials)


def test_refused_with_the_numbers_then_downsampled(fab, gen_dir, monkeypatch, tmp_path, FabricaError):
    """A limit below the estimate: refused before reading with needed vs available in GB and a suggested factor,
    nothing made; downsampled by that factor (or 'auto') the import succeeds on the reduced grid."""
    slabs, memory, importer, readers = mods(fab)
    path = scan(gen_dir, "nii.gz", (96, 80, 40))
    limit = _limit_between(memory, slabs)
    monkeypatch.setenv(memory.LIMIT_ENV, limit)
    before = _made()
    with pytest.raises(FabricaError) as e:
        fab.api.import_volume(path, directory=str(tmp_path))
    msg = str(e.value)
    assert "96 x 80 x 40 int16 voxels do not fit RAM" in msg and f"FABRICA_MEMORY_LIMIT_MB={limit}" in msg
    assert "GB" in msg and "downsample by 2" in msg
    assert isinstance(e.value, importer.TooLarge) and e.value.suggested == 2
    assert e.value.estimate.ram > float(limit) * 2 ** 20
    assert _made() == before and list(tmp_path.iterdir()) == []
    obj = fab.api.import_volume(path, directory=str(tmp_path), downsample=e.value.suggested)
    assert list(obj.data["fabrica_dims"]) == [48, 40, 20]
    assert np.allclose(list(obj.data["fabrica_spacing"]), [1.4, 1.8, 5.0])
    obj2 = fab.api.import_volume(path, directory=str(tmp_path), downsample="auto", name="auto")
    assert list(obj2.data["fabrica_dims"]) == [48, 40, 20]
    opts = json.loads(obj.data["fabrica_import"])
    assert opts["downsample"] == 2
    # the GPU side: an axis beyond the 3D texture limit
    monkeypatch.delenv(memory.LIMIT_ENV)
    with pytest.raises(FabricaError, match="3D texture limit .64 voxels per axis.*downsample by 2"):
        fab.api.import_volume(path, directory=str(tmp_path), max_texture=64, name="tex")
    # check_memory=False: imported anyway
    monkeypatch.setenv(memory.LIMIT_ENV, limit)
    obj3 = fab.api.import_volume(path, directory=str(tmp_path), check_memory=False, name="anyway")
    assert list(obj3.data["fabrica_dims"]) == [96, 80, 40]


def test_operator_options_and_estimate(fab, gen_dir, monkeypatch, tmp_path):
    """File > Import: the Downsample / Crop options reach the import; the dialog's estimate line says whether
    it fits and suggests the factor; a refusal cancels with nothing made."""
    slabs, memory, importer, readers = mods(fab)
    path = scan(gen_dir, "nrrd-gzip", (96, 80, 40))
    monkeypatch.setenv(memory.LIMIT_ENV, _limit_between(memory, slabs))
    text, est, f = importer.estimate_text(path)
    assert text.startswith("Does not fit") and f == 2 and "GB" in text
    before = _made()
    with pytest.raises(RuntimeError, match="do not fit RAM: the import needs about .* GB of RAM, but .* GB are "
                                           "available .FABRICA_MEMORY_LIMIT_MB=.*downsample by 2"):
        bpy.ops.fabrica.import_volume(filepath=path, setup_scene=False)  # the ERROR report (background mode)
    assert _made() == before
    r = bpy.ops.fabrica.import_volume(filepath=path, downsample=(2, 2, 2), setup_scene=False)
    assert r == {"FINISHED"}
    assert list(bpy.context.active_object.data["fabrica_dims"]) == [48, 40, 20]
    r = bpy.ops.fabrica.import_volume(filepath=path, use_crop=True, crop_min=(10, 0, 5), crop_max=(40, 30, 25),
                                      downsample=(1, 1, 1), setup_scene=False)
    assert r == {"FINISHED"}
    assert list(bpy.context.active_object.data["fabrica_dims"]) == [30, 30, 20]
    r = bpy.ops.fabrica.import_volume(filepath=path, if_too_large="DOWNSAMPLE", setup_scene=False)
    assert r == {"FINISHED"}
    assert list(bpy.context.active_object.data["fabrica_dims"]) == [48, 40, 20]


# ------------------------------------------------------------------------------------------- peak RSS
PEAK_SCRIPT = textwrap.dedent("""
    import json, os, sys, bpy
    bpy.ops.preferences.addon_enable(module="bl_ext.user_default.fabrica")
    from bl_ext.user_default.fabrica import api
    from bl_ext.user_default.fabrica.addon import readers, vdb_io
    vdb_io.openvdb(); readers.slabs if hasattr(readers, "slabs") else None
    import nibabel, numpy  # (imported before the baseline: the reader's libraries are not the scan)
    def status(key):
        with open("/proc/self/status") as f:
            return int(next(l for l in f if l.startswith(key)).split()[1]) * 1024
    path, out, kw = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    base = status("VmRSS:")
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset VmHWM to the current RSS
    render = kw.pop("render", False)
    import time
    t0 = time.perf_counter()
    try:
        obj = api.import_volume(path, directory=out, setup_scene=render, **kw)
        res = {"dims": list(obj.data["fabrica_dims"]), "seconds": time.perf_counter() - t0}
    except Exception as e:
        res = {"error": str(e), "type": type(e).__name__}
    res["peak"] = status("VmHWM:") - base
    if render and "dims" in res:  # the first F12 (64 x 64): its derived data and textures
        r = bpy.context.scene.render
        r.resolution_x = r.resolution_y = 64
        r.resolution_percentage = 100
        bpy.ops.render.render()
        res["peak_render"] = status("VmHWM:") - base
    print("RESULT " + json.dumps(res))
    sys.stdout.flush()
    os._exit(0)
""")


def _peak(path, out, env, **kw):
    script = out / "peak.py"
    script.write_text(PEAK_SCRIPT)
    r = subprocess.run([sys.executable, str(script), path, str(out), json.dumps(kw)], env=env, capture_output=True,
                       text=True, timeout=300)
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, r.stdout[-2000:] + r.stderr[-3000:]
    return json.loads(line[-1][7:])


def test_downsampled_import_never_holds_the_full_array(fab, gen_dir, tmp_path):
    """The must-show: a 384 x 384 x 192 int16 NIfTI (54 MiB on disk, its float32 copy 108 MiB) under a limit of
    300 MiB (the whole import and first render are estimated at ~700 MB): refused before reading (nothing made);
    downsampled by 2 it imports with a peak RSS increase below half the full float32 copy -- the full array was
    never allocated -- and with its first render stays within the limit. The same import without the limit
    (check_memory off) peaks above the full float32 copy, so the measurement does see a full allocation when there
    is one. Each estimate is checked against its measured peak (docs/large-scans.md)."""
    memory = mods(fab)[1]
    path = scan(gen_dir, "nii", (384, 384, 192))
    full_f32 = 384 * 384 * 192 * 4
    env = dict(os.environ, FABRICA_MEMORY_LIMIT_MB="300")
    refused = _peak(path, tmp_path, env)
    assert refused.get("type") == "TooLarge" and "do not fit RAM" in refused["error"], refused
    assert "FABRICA_MEMORY_LIMIT_MB=300" in refused["error"] and "downsample by 2" in refused["error"]
    assert refused["peak"] < 16 << 20  # refused from the header: nothing read
    assert not [p for p in tmp_path.iterdir() if p.suffix == ".vdb"]
    small = _peak(path, tmp_path, env, downsample=2, render=True)
    assert small.get("dims") == [192, 192, 96], small
    assert small["peak"] < full_f32 / 2, small
    assert small["peak_render"] < 300 << 20, small
    whole = _peak(path, tmp_path, dict(os.environ), check_memory=False, name="whole")
    assert whole.get("dims") == [384, 384, 192], whole
    assert whole["peak"] > full_f32, whole
    est_small = memory.estimate((192, 384, 384), "int16", (96, 192, 192), reduced=True, downsampled=True,
                                slab_bytes=memory.slab_size((192, 384, 384), "int16", None, 2, 8 << 20))
    est_whole = memory.estimate((192, 384, 384), "int16")
    for est, got in ((est_small.import_peak, small["peak"]), (est_small.ram, small["peak_render"]),
                     (est_whole.import_peak, whole["peak"])):
        assert 0.85 * got <= est <= 1.3 * got, (est, got)
    print(f"peak RSS increase: downsampled {small['peak'] / 2**20:.1f} MiB (estimate "
          f"{est_small.import_peak / 2**20:.1f}; with the first render {small['peak_render'] / 2**20:.1f}, estimate "
          f"{est_small.ram / 2**20:.1f}), whole {whole['peak'] / 2**20:.1f} MiB (estimate "
          f"{est_whole.import_peak / 2**20:.1f})")


def test_formats_without_a_slab_path_are_read_whole_then_reduced(fab, gen_dir, tmp_path):
    """A Fortran-ordered .npy and a .vdb have no slab path (Header.slabs False: the estimate counts the whole
    read); their crop / downsampling is the same block mean of the whole read."""
    slabs, memory, importer, readers = mods(fab)
    a = np.load(scan(gen_dir, "npy"))
    f = tmp_path / "fortran.npy"
    np.save(f, np.asfortranarray(a))
    h = slabs.header(str(f), spacing=(0.7, 0.9, 2.5))
    assert not h.slabs and h.shape == a.shape
    red = slabs.reduction(h.shape, crop=((1, 12), (0, 10), (2, 9)), downsample=(3, 2, 2))
    vol = slabs.read_reduced(h, red, read_whole=lambda: readers.read_volume(str(f), spacing=(0.7, 0.9, 2.5)))
    assert np.max(np.abs(vol.array - brute_mean(a, red.box, red.factor))) <= 1e-3
    e = memory.estimate(h.shape, h.dtype, red.out_shape(), slabs=False, reduced=True, downsampled=True)
    assert e.parts["read"] >= memory.READ_COPIES * a.nbytes
    # a .vdb written by an import, imported again downsampled (its header: the fabrica_dims metadata)
    obj = fab.api.import_volume(scan(gen_dir, "nii"), directory=str(tmp_path), setup_scene=False,
                                wait_for_cache=True)
    vdb = bpy.path.abspath(obj.data.filepath)
    hv = slabs.header(vdb)
    assert hv.shape == (9, 11, 13) and not hv.slabs
    o2 = fab.api.import_volume(vdb, directory=str(tmp_path), downsample=(2, 2, 3), setup_scene=False, name="v2")
    assert list(o2.data["fabrica_dims"]) == [7, 6, 3]


def test_segmentation_follows_the_downsampled_grid(fab, gen_dir, tmp_path):
    """A label map on the source grid goes onto the reduced grid (the segmentation's resampling onto the scan)."""
    scan_path = scan(gen_dir, "nii", (96, 80, 40))
    lab = scan(gen_dir, "nii", (96, 80, 40), "uint8")
    obj = fab.api.import_volume(scan_path, labels=lab, directory=str(tmp_path), downsample=2, setup_scene=False)
    assert list(obj.data["fabrica_dims"]) == [48, 40, 20]
    assert obj.data["fabrica_has_labels"] and len(obj.data.fabrica.labels) > 100


def test_crop_in_millimetres_through_the_api(fab, gen_dir, tmp_path):
    """crop_mm= on the scripting import: the box of voxel centres inside, the origin moved to the first kept voxel."""
    slabs, memory, importer, readers = mods(fab)
    path = scan(gen_dir, "nrrd-raw")
    whole = readers.read_volume(path)
    box_mm = ((-38.0, -33.2), (31.5, 36.0), (14.5, 30.0))
    obj = fab.api.import_volume(path, directory=str(tmp_path), crop_mm=box_mm, setup_scene=False)
    red = slabs.reduction(whole.array.shape, crop_mm=box_mm, affine=whole.affine)
    (i0, i1), (j0, j1), (k0, k1) = red.box
    assert list(obj.data["fabrica_dims"]) == [i1 - i0, j1 - j0, k1 - k0] != [13, 11, 9]
    va = importlib.import_module(f"{fab.__name__}.addon.readback").read_volume(obj.data)
    assert np.array_equal(va.array, whole.array[k0:k1, j0:j1, i0:i1].astype(np.float32))
    assert np.allclose(va.grid_affine[:3, 3], (whole.affine @ [i0, j0, k0, 1])[:3])


def test_integer_rescale_is_exact_in_its_narrow_type(fab):
    """readers._common.apply_scaling computes an integer rescale in int32 when raw * slope fits (a CT's uint16 +
    intercept -1024: 4 bytes a voxel of temporary instead of int64's 16) and in int64 beyond: both equal the
    int64 formula, at the ends of the ranges too."""
    common = importlib.import_module(f"{fab.__name__}.addon.readers._common")
    raw = np.array([0, 1, 2, 65535, 40000], np.uint16)
    got = common.apply_scaling(raw, 1.0, -1024.0)
    assert got.dtype == np.int32 and np.array_equal(got, raw.astype(np.int64) - 1024)
    small = np.array([0, 1, 3071 + 1024], np.uint16)
    got = common.apply_scaling(small, 1.0, -1024.0)
    assert got.dtype == np.int16 and np.array_equal(got, small.astype(np.int64) - 1024)
    big = np.array([-2 ** 31, 2 ** 31 - 1, 0], np.int32)  # raw * 2 leaves int32: the int64 path, result too wide
    got = common.apply_scaling(big, 2.0, 5.0)
    assert got.dtype == np.float32
    edge = np.array([-(2 ** 30), 2 ** 30 - 1], np.int32)  # raw * 2 is just inside int32
    got = common.apply_scaling(edge, 2.0, 0.0)
    assert got.dtype == np.int32 and np.array_equal(got, edge.astype(np.int64) * 2)


def _dialog_lines(fab, **props):
    """The lines the dialog's ``draw`` shows: the shipped ``_estimate_lines`` run on a plain stand-in for the
    operator instance holding the properties' defaults (plus ``props``) and the operator's own methods.
    (``draw`` needs a file browser's layout, which the bpy module has none of; registering a subclass of the
    operator to call it replaces the operator itself for later calls.)"""
    import types
    cls = importlib.import_module(f"{fab.__name__}.operators.import_volume").FABRICA_OT_import_volume
    op = types.SimpleNamespace()
    for klass in reversed(cls.__mro__):  # the declared properties' defaults (ImportHelper's filepath too)
        for name, prop in getattr(klass, "__annotations__", {}).items():
            kw = getattr(prop, "keywords", None)
            if kw is not None:
                setattr(op, name, kw.get("default", ""))
    op.series, op.directory = "AUTO", ""
    for k, v in props.items():
        setattr(op, k, v)
    for meth in ("_args", "_reduce", "_table", "_estimate_lines"):
        setattr(op, meth, types.MethodType(getattr(cls, meth), op))
    return op._estimate_lines()


def test_the_dialog_shows_the_estimate_and_the_suggestion(fab, gen_dir, monkeypatch):
    """The import dialog's Large Scans box: the estimate of the chosen file with the chosen options, and the
    suggested factor when it does not fit."""
    slabs, memory, importer, readers = mods(fab)
    path = scan(gen_dir, "nii", (96, 80, 40))
    monkeypatch.setenv(memory.LIMIT_ENV, _limit_between(memory, slabs))
    lines = _dialog_lines(fab, filepath=path)
    text = " ".join(lines)
    assert text.startswith("Does not fit: 96 x 80 x 40 voxels") and "Suggested: Downsample 2 x 2 x 2" in text
    assert all(len(ln) <= 70 for ln in lines)
    assert " ".join(_dialog_lines(fab, filepath=path, downsample=(2, 2, 2))).startswith("Fits: 48 x 40 x 20 voxels")
    assert " ".join(_dialog_lines(fab, filepath=path, if_too_large="DOWNSAMPLE")).startswith(
        "Fits: 48 x 40 x 20 voxels")
    assert _dialog_lines(fab, filepath=path + ".missing") == []
