"""Helpers shared by the bench sections: logging, scene builders, interleaved timing (F12 and core) with the
noise floor of every comparison, the VTK peer client, the texture inventory and the markdown/verdict helpers.

Importing this module installs the extension and imports bpy (through tools/harness.py).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[1]
if str(TOOLS) not in sys.path:
    sys.path.insert(0, str(TOOLS))
import harness as H  # noqa: E402  (installs the extension, imports bpy)
import numpy as np  # noqa: E402

FAB = H.FAB
ROOT = H.ROOT
DOCS = ROOT / "docs"
OUT = H.OUT
BENCH_PY = TOOLS / "bench.py"      # the command line (child processes re-enter it: --import-one, --split-one)
VTK_PEER = TOOLS / "vtk_peer.py"

ROUNDS = 7        # rounds of an interleaved comparison in a full run (frames < 1 s: a stable median)
ROUNDS_QUICK = 3  # --quick checks the script, not the numbers
TWIN = "#b"       # suffix of the baseline's second copy inside a round (the noise floor)


def log(*a):
    print("[bench]", *a, flush=True)


def rounds(quick):
    return ROUNDS_QUICK if quick else ROUNDS


# ============================================================================================ scenes
def ct_volume(shape, seed=0):
    """CT-like int16 HU volume of ``shape`` (nz, ny, nx): the Shepp-Logan head at 256^3, resampled
    (nearest) to the shape, plus 8 HU Gaussian noise. Air -1000, skull 1200, brain ~35."""
    from samples import phantoms
    base, aff, _ = phantoms.shepp_logan_3d(256)
    if tuple(shape) == base.shape:
        out = base.copy()
    else:
        idx = [np.minimum((np.arange(n) * (256 / n)).astype(np.int64), 255) for n in shape]
        out = base[idx[0]][:, idx[1]][:, :, idx[2]]
    rng = np.random.default_rng(seed)
    for k in range(out.shape[0]):  # slab-wise: bounded temporaries
        sl = out[k].astype(np.float32) + rng.standard_normal(out[k].shape, dtype=np.float32) * 8.0
        out[k] = np.clip(np.rint(sl), -1024, 3071).astype(np.int16)
    fov = 290.0
    sp = [fov / shape[2], fov / shape[1], fov * 0.8 / shape[0]]
    return np.ascontiguousarray(out, dtype=np.int16), sp


def write_nifti(path, arr_zyx, spacing):
    import nibabel as nib
    nz, ny, nx = arr_zyx.shape
    aff = np.diag([-spacing[0], -spacing[1], spacing[2], 1.0])  # RAS: LPS-diagonal data, like a scanner
    aff[:3, 3] = [spacing[0] * (nx - 1) / 2, spacing[1] * (ny - 1) / 2, -spacing[2] * (nz - 1) / 2]
    img = nib.Nifti1Image(arr_zyx.transpose(2, 1, 0), aff)  # nibabel is (x, y, z); F-order view = C data
    img.header.set_data_dtype(np.int16)
    img.header.set_xyzt_units("mm")
    img.header.set_sform(aff, code=1)
    img.header.set_qform(aff, code=1)
    img.header["descrip"] = b"CT bench phantom"
    nib.save(img, str(path))


def volume_scene(arr, aff, directory, name, preset, size, spv=1.0, fill=1.25):
    """A fresh file with the volume imported the way a user does it, a framing camera and the FABRICA engine.
    Returns (object, camera info)."""
    H.fresh()
    obj = H.add_volume(arr, aff, directory, name=name, preset=preset, scale=0.01, modality="CT")
    _, caminfo = H.frame_camera(obj, arr.shape, fill=fill)
    H.setup_render(size, size, spv=spv, jitter=False)
    return obj, caminfo


def desc_now():
    """(SceneDesc, View) as the renderer would see them now. Taken from a render depsgraph (inside a GPU-context
    render): the view layer's evaluated copy does not pick up changed nested effect settings (dsat.enabled)."""
    return H.in_gpu_context(lambda dg: H.scene_desc(dg))


# ================================================================================= interleaved timing
def with_twin(labels, base):
    """``labels`` with the baseline's second copy ``base#b`` inserted half-way, so the two copies of the
    baseline sit apart in every round."""
    labels = list(labels)
    i = labels.index(base)
    labels.insert(i + (len(labels) + 1) // 2, base + TWIN)
    return labels


def base_of(label):
    return label[:-len(TWIN)] if label.endswith(TWIN) else label


def interleave(fns, n_rounds, warm=None, settle=0, on_timed=None):
    """Time several variants alternately. ``fns``: {label: fn() -> seconds} (each fn switches to its variant, runs
    it once and returns the time it measured). Every label in ``warm`` (default: all but the '#b' twins) runs once
    untimed first (shader variants, derived data, textures); then ``n_rounds`` rounds in which every label runs
    once, the order rotated by one per round (no variant always follows the same other one), so a burst of load
    from other jobs lands on all of them alike. ``settle``: untimed runs of the same variant right before each
    timed one (for switches whose first frame is known to differ). ``on_timed(label)`` runs after each timed call.
    Returns {label: [seconds]}."""
    labels = list(fns)
    warm = [lb for lb in labels if not lb.endswith(TWIN)] if warm is None else list(warm)
    for lb in warm:
        fns[lb]()
    out = {lb: [] for lb in labels}
    for r in range(n_rounds):
        k = r % len(labels)
        for lb in labels[k:] + labels[:k]:
            for _ in range(settle):
                fns[lb]()
            out[lb].append(float(fns[lb]()))
            if on_timed is not None:
                on_timed(lb)
    return out


def f12_fns(labels, apply, imgs=None, last=None):
    """{label: fn} rendering F12 (``bpy.ops.render.render``) after ``apply(base label)``; the last image of each
    base label goes into ``imgs``, the engine's own timer of the last call into ``last[label]``."""
    def make(lb):
        def fn():
            apply(base_of(lb))
            t, te, rgba = H.render()
            if imgs is not None:
                imgs[base_of(lb)] = rgba
            if last is not None:
                last[lb] = te
            return t
        return fn
    return {lb: make(lb) for lb in labels}


def interleaved_f12(labels, apply, n_rounds, settle=0, extra=None, imgs=None, engine=None):
    """F12 of the configurations ``labels`` (``apply(label)`` switches to one; '#b' twins reuse their base),
    interleaved with ``extra`` {label: fn() -> seconds} (e.g. a VTK peer's frames; not warmed up again).
    ``engine`` (a dict) receives the engine's own timer per label. Returns ({label: [seconds]}, {base label:
    last rgba})."""
    imgs = {} if imgs is None else imgs
    last = {}
    fns = f12_fns(labels, apply, imgs, last)
    warm = [lb for lb in labels if not lb.endswith(TWIN)]
    fns.update(extra or {})

    def on_timed(lb):
        if engine is not None and lb in last:
            engine.setdefault(lb, []).append(last[lb])
    return interleave(fns, n_rounds, warm=warm, settle=settle, on_timed=on_timed), imgs


def core_fns(descs, what="item", after=None, spv=None):
    """{label: fn} timing the core alone (call inside a GPU context): what='item' ``gpu_raycast.render_item`` of
    the first volume (one draw + read-back), 'view' ``frame.render_view`` (every volume, compositing, the post
    passes, one read-back). ``descs``: {label: (desc, view[, spv[, what]])}; '#b' twins reuse their base's. ``after(label)`` runs after each timed call (untimed)."""
    gr, fr = FAB.addon.render.gpu_raycast, FAB.addon.render.frame

    def make(lb):
        d = descs[base_of(lb)]
        desc, view = d[0], d[1]
        s = d[2] if len(d) > 2 and d[2] is not None else spv
        w = d[3] if len(d) > 3 else what

        def fn():
            t0 = time.perf_counter()
            if w == "item":
                gr.render_item(desc.volumes[0], view, desc.settings, spv=s)
            else:
                fr.render_view(desc, view, spv=s)
            t = time.perf_counter() - t0
            if after:
                after(lb)
            return t
        return fn
    return make


def interleaved_core(descs, labels, n_rounds, what="item", after=None, extra=None):
    """The core alone inside one GPU context, interleaved like ``interleaved_f12`` (``extra`` likewise).
    Returns {label: [seconds]}."""
    def fn(_dg):
        make = core_fns(descs, what, after)
        fns = {lb: make(lb) for lb in labels}
        warm = [lb for lb in labels if not lb.endswith(TWIN)]
        fns.update(extra or {})
        return interleave(fns, n_rounds, warm=warm)
    return H.in_gpu_context(fn)


# ============================================================================================ statistics
def med(ts):
    return float(np.median(ts))


def med_ms(ts):
    return med(ts) * 1e3


def pooled(times, label):
    """All samples of a configuration: its own and its '#b' twin's."""
    return list(times[label]) + list(times.get(label + TWIN, []))


def ratio(times, num, den):
    """median(num) / median(den) over the pooled samples of both."""
    return med(pooled(times, num)) / med(pooled(times, den))


def pair_noise(times, base):
    """The noise floor of a comparison against ``base``: the baseline measured twice in every round,
    |median(A) / median(B) - 1| (what the ratio of two identical configurations reads in this run)."""
    return abs(med(times[base]) / med(times[base + TWIN]) - 1.0)


def split_noise(ts):
    """The series split into two interleaved halves (odd / even rounds): |median(A) / median(B) - 1|."""
    ts = list(ts)
    if len(ts) < 2:
        return float("nan")
    return abs(med(ts[0::2]) / med(ts[1::2]) - 1.0)


def median_se(ts):
    """Relative standard error of the median of ``ts`` from its own spread: 1.2533 x robust sigma / median / sqrt(n),
    robust sigma = 1.4826 x the median absolute deviation (a normal distribution's sigma; bursts of load from other
    jobs do not inflate it the way they inflate the standard deviation)."""
    ts = np.asarray(list(ts), np.float64)
    if len(ts) < 2:
        return float("nan")
    m = np.median(ts)
    return float(1.2533 * 1.4826 * np.median(np.abs(ts - m)) / m / np.sqrt(len(ts)))


def ratio_se(num, den):
    """Relative standard error of median(num) / median(den) (independent sides)."""
    return float(np.hypot(median_se(num), median_se(den)))


def noise(times, num, base):
    """``<key>_noise`` of median(num) / median(base): the larger of the baseline measured twice in every round
    (``pair_noise``: what two identical configurations read as in this run) and the ratio's standard error from
    both sides' own spread (``ratio_se``). The first alone is one draw and can come out small by luck when the
    frames scatter (a loaded machine); the second says how far two medians of such frames may lie apart."""
    return max(pair_noise(times, base), ratio_se(pooled(times, num), pooled(times, base)))


def ms_list(ts):
    return [round(t * 1e3, 2) for t in ts]


# ============================================================================================ VTK peer
def have_vtk():
    try:
        import vtk  # noqa: F401
        return True
    except ImportError:
        return False


class VtkPeer:
    """tools/vtk_peer.py in serve mode: its own process (its GL context must not meet Blender's), one offscreen
    EGL render window per target (mapper x samples per voxel), each warmed up once at start. ``render(name)``
    renders one frame there and returns the peer's time (Render() + pixel read-back), so VTK frames can be
    interleaved with Fabrica's. The peer waits on its pipe between requests (no CPU)."""

    def __init__(self, arr, aff, lut, window, caminfo, size, spvs, settings, mappers=("gpu", "cpu"),
                 blend="composite", shade=True, prefix="dvr"):
        self.work = Path(tempfile.mkdtemp(prefix="fabrica-bench-vtk-"))
        self.prefix = prefix
        np.save(self.work / "vol.npy", arr)
        np.save(self.work / "lut.npy", np.asarray(lut, np.float64))
        mm = 1.0 / 0.01  # Blender units -> mm (the import scale)
        cfg = {"volume": str(self.work / "vol.npy"), "lut": str(self.work / "lut.npy"), "window": list(window),
               "spacing": [float(aff[0, 0]), float(aff[1, 1]), float(aff[2, 2])],
               "origin": [float(v) for v in aff[:3, 3]],
               "camera": {"position": [v * mm for v in caminfo["position"]],
                          "focal_point": [v * mm for v in caminfo["target"]],
                          "view_up": caminfo["up"], "view_angle": caminfo["fov_deg"]},
               "size": [size, size], "spvs": list(spvs), "mappers": list(mappers),
               "blend": blend, "shade": bool(shade), "tag": f"{prefix}_",
               "light": {"ambient": settings.ambient, "diffuse": settings.diffuse, "specular": settings.specular,
                         "specular_power": settings.shininess},
               "out_dir": str(self.work)}
        (self.work / "cfg.json").write_text(json.dumps(cfg))
        env = dict(os.environ, VTK_DEFAULT_OPENGL_WINDOW="vtkEGLRenderWindow")
        env.pop("BLENDER_USER_RESOURCES", None)
        self._err = open(self.work / "stderr.txt", "w")
        self.p = subprocess.Popen([sys.executable, str(VTK_PEER), "--serve", str(self.work / "cfg.json")],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._err, text=True,
                                  env=env, bufsize=1)
        self.info = self._answer()
        self.targets = list(self.info["targets"])

    def _answer(self):
        while True:
            ln = self.p.stdout.readline()
            if not ln:
                self._err.flush()
                tail = (self.work / "stderr.txt").read_text().strip().splitlines()[-3:]
                raise RuntimeError(f"VTK peer stopped (rc {self.p.poll()}): {' | '.join(tail)}")
            if ln.startswith("@@ "):
                d = json.loads(ln[3:])
                if "error" in d:
                    raise RuntimeError(f"VTK peer: {d['error']}")
                return d

    def _ask(self, *words):
        self.p.stdin.write(" ".join(words) + "\n")
        self.p.stdin.flush()
        return self._answer()

    def render(self, name):
        return float(self._ask("render", name)["t"])

    def fn(self, name):
        return lambda: self.render(name)

    def images(self):
        """{target: {'rgba': VTK's 8-bit values / 255, 'rgba_linear': read as sRGB-encoded}} of each target's
        last frame; also saved as out/bench/<prefix>_vtk_<target>.png."""
        d = self._ask("save")
        out = {}
        for name, path in d["images"].items():
            img = np.load(path).astype(np.float64) / 255.0
            lin = np.where(img <= 0.04045, img / 12.92, ((img + 0.055) / 1.055) ** 2.4)
            out[name] = {"rgba": img, "rgba_linear": lin, "coverage": d["coverage"][name]}
            which, spv = name.split("_")
            H.save_png(lin[..., :3], OUT / f"{self.prefix}_vtk_{which}_spv{spv}.png")
        return out

    def close(self):
        try:
            if self.p.poll() is None:
                self._ask("quit")
        except (RuntimeError, OSError, ValueError):
            pass
        try:
            self.p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.p.kill()
        self._err.close()
        import shutil
        shutil.rmtree(self.work, ignore_errors=True)


# ===================================================================================== texture inventory
BYTES_PER_TEXEL = {"R8": 1, "R16": 2, "R16F": 2, "R32F": 4, "R32UI": 4, "RG32F": 8, "RGBA16F": 8, "RGBA32F": 16}


def texture_inventory(item, settings, W, H):
    """Every GPU texture Fabrica allocates to render ``item`` (a SceneDesc volume with its effects' plain settings)
    at W x H through F12 / ``frame.render_view``, from the allocation sites: gpu_raycast.march (density, LUT,
    occupancy, gradients, labels, the colour/depth targets and the effects' outputs), frame.composite (one RGBA32F
    + R32F target per frame), dsat.fill_occlusion / dsat.bind (table, needed bricks, the occlusion volume),
    sat.upload_uint32_texture_gpu (the R32F bit-pattern staging of the table), vom.vom_table_gpu / post_gpu and
    modes.legend_gpu. Rows: texture, format, dims, bytes, lifetime, cache (the texture-cache key's first element
    for cached rows)."""
    gr = FAB.addon.render.gpu_raycast
    derived = FAB.addon.render.derived
    modes = FAB.addon.render.modes
    D = FAB.addon.effects.dsat
    rows = []

    def add(name, fmt, dims, life, cache=None):
        rows.append({"texture": name, "format": fmt, "dims": [int(d) for d in dims],
                     "bytes": int(np.prod([int(d) for d in dims])) * BYTES_PER_TEXEL[fmt], "lifetime": life,
                     "cache": cache})
    defines = gr.variant_defines(item, settings)
    nz, ny, nx = item.array.shape
    add("density", "R16", (nx, ny, nz), "cached per volume", "density")
    # DSAT's occlusion volume rides in the gradient texture's w, unless the variant gives it a texture of its own
    # (no precomputed gradients); a coarse grid (DSAT_OCC_GRID) is its own R16F texture either way (with gradients
    # it is upsampled into w and dropped)
    occ_own = "DSAT_OCC_VOLUME" in defines and "USE_GRADIENT_TEX" not in defines
    occ_grid = "DSAT_OCC_VOLUME" in defines and "DSAT_OCC_GRID" in defines  # its R16F grid stays cached
    if "USE_GRADIENT_TEX" in defines:
        w = " (w: DSAT's occlusion, filled in place)" if "DSAT_OCC_VOLUME" in defines and not occ_own else ""
        add("gradients" + w, "RGBA16F", (nx, ny, nz), "cached per volume", "gradient")
    if "USE_ESS" in defines:
        bz, by, bx = derived.occupancy(item, gr.ESS_BRICK).shape
        add(f"occupancy ({gr.ESS_BRICK}^3 bricks)", "R8", (bx, by, bz), "cached per volume + TF", "occ")
    add("LUT", "RGBA32F", (item.lut.shape[0], 1), "cached per TF", "lut")
    if "USE_LABELS" in defines:
        add("labels", "R16", (nx, ny, nz), "cached per label volume", "labels")
    plain = (item.effects or {}).get("dsat")
    if "USE_DSAT" in defines and plain is not None:
        volume = bool(plain.get("volume"))
        bits = D.bits_for(dict(plain, volume=volume))
        add(f"DSAT table ({bits}-bit sums, usampler3D)", "R32UI", (nx + 1, ny + 1, nz + 1),
            "cached per volume + bits", "dsat")
        add("DSAT table upload staging (bit pattern)", "R32F", (nx + 1, ny + 1, nz + 1),
            "transient, first frame of a volume only")
        if volume:
            bz, by, bx = D.needed_bricks(item).shape
            add("DSAT needed bricks (occupancy dilated by one brick)", "R8", (bx, by, bz), "cached per volume + TF",
                "dsat_need")
            if occ_own or occ_grid:
                r = D.grid_step(item, plain) if "DSAT_OCC_GRID" in defines else 1
                dims = D.grid_dims(item, r) if r > 1 else (nx, ny, nz)
                if occ_own:
                    add(f"DSAT occlusion volume (grid step {r})", "R16F", dims,
                        "cached per volume + bits + vicinity + TF", "dsat_occ")
                else:
                    add(f"DSAT occlusion grid (step {r}, upsampled into the gradients' w)", "R16F", dims,
                        "transient, a TF edit only")
    add("march: colour target", "RGBA32F", (W, H), "per frame")
    add("march: depth target", "R32F", (W, H), "per frame")
    for _t, name, fmt in gr.outputs(defines):
        add(f"march: output {name}", fmt, (W, H), "per frame")
    add("composite: colour", "RGBA32F", (W, H), "per frame")
    add("composite: depth", "R32F", (W, H), "per frame")
    vplain = (item.effects or {}).get("vom")
    if vplain is not None and item.mode == "DVR":
        layers = 5 if FAB.addon.effects.vom.label_of(vplain) > 0 else 3
        add(f"VOM table ({layers - 1} SATs + zero layer, written by the maps compute pass)", "R32UI",
            (W + 1, H + 1, layers), "per frame")
        add("VOM screen-space pass output", "RGBA32F", (W, H), "per frame")
    if modes.post_passes(item):
        add("legend pass output", "RGBA32F", (W, H), "per frame")
    return rows


def cached_texture_names():
    """The first element of every key in the texture cache (gpu_util.cached_keys())."""
    return sorted({str(k[0]) for k in FAB.addon.render.gpu_util.cached_keys()})


def mib(b):
    return b / 2 ** 20


# ======================================================================================== markdown helpers
def fmt(v, nd=2):
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def ms(v, nd=0):
    return fmt(v, nd) if isinstance(v, float) else "n/a"


def pct(v):
    return f"{v:+.1%}" if isinstance(v, float) else ""


def met(key, res, targets):
    op, tgt, _ = targets[key]
    v = res[key]
    return v <= tgt if op == "<=" else v >= tgt


def within_noise(key, res, targets):
    """True when the distance to the target is inside this run's noise floor for the key (the verdict could
    flip on a re-run). Overhead keys (t / t0 - 1) compare absolutely, ratio keys relatively."""
    nk = f"{key}_noise"
    if nk not in res or key not in res:
        return False
    _, tgt, _ = targets[key]
    v, n = res[key], res[nk]
    if "overhead" in key:
        return abs(v - tgt) <= n
    return tgt != 0 and abs(v / tgt - 1.0) <= n


def docs_of(meta_key):
    """Decorator of a section's ``docs``: no lines when ``meta`` holds nothing under ``meta_key`` (the section did not
    run, or an older docs/bench.json), else ``docs(res, meta, part)`` with ``part = meta[meta_key]``."""
    def wrap(fn):
        def docs(res, meta):
            part = meta.get(meta_key)
            return fn(res, meta, part) if part else []
        docs.__doc__, docs.__name__ = fn.__doc__, fn.__name__
        return docs
    return wrap


def verdict(key, res, targets):
    if key not in res:
        return "not measured"
    s = "met" if met(key, res, targets) else "MISSED"
    return s + (" (within the noise floor)" if within_noise(key, res, targets) else "")


def noise_text(key, res, nd=3):
    nk = f"{key}_noise"
    return f"noise floor {fmt(res[nk], nd)}" if nk in res else "noise floor not measured"


def verdict_line(key, res, targets, what):
    if key not in res:
        return f"- `{key}`: not measured."
    op, tgt, _ = targets[key]
    return (f"- `{key}` = {res[key]:.3f} ({what}; target {op} {tgt:g}; {noise_text(key, res)}): "
            f"**{verdict(key, res, targets)}**.")


def verdict_with_core(key, res, targets, what, core, core_what, more="", why=""):
    """``verdict_line`` of ``key``, the core figure ``core`` beside it, ``more`` and, when the target is missed in
    this run, ``why`` (the section's explanation of the miss)."""
    line = verdict_line(key, res, targets, what) + core_line(core, res, core_what) + more
    if why and key in res and not met(key, res, targets):
        line += why
    return line


def core_line(key, res, what):
    """The core figure beside an F12 key (no target applies to it)."""
    if key not in res:
        return ""
    return f" Core figure (no target): `{key}` = {res[key]:.3f} ({what}; {noise_text(key, res)})."
