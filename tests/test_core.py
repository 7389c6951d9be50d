"""The ray-march core: hook chains (every combination of the registered effects and test effects, on both paths),
opacity per millimetre, labels in the core, the selection buffer, compositing, the import graph."""
import ast
import itertools
import os

import bpy
import numpy as np
import pytest

import dummy_effects as DE
from helpers import (CT_RAMP, CT_WINDOW, add_camera, add_volume, compare_covered, desc_from_scene, gpu_frame,
                     gpu_layer_outputs, in_gpu_context, set_ramp, setup_render)


@pytest.fixture
def dummies(fab):
    """The test effects registered after the real ones (chain order: the real ones, then tint, cutter, slab, paper, gain)."""
    DE.build(fab)
    for m in DE.ALL:
        fab.addon.effects.register(m)
    yield DE
    for m in DE.ALL:
        fab.addon.effects.unregister(m)


def torso_scene(fab, tmp_out, n=32, w=40, h=40, spv=1.3, transparent=False):
    from samples import phantoms
    hu, labels, aff, meta = phantoms.torso(n)
    obj = add_volume(fab, hu.astype(np.float32), aff, tmp_out, name="torso", scale=0.01, modality="CT",
                     labels=labels.astype(np.int32))
    set_ramp(obj, CT_RAMP, CT_WINDOW)
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(hu.shape[::-1]) / 2 - 0.5), 1.0])
    add_camera(tuple(c[:3] + np.array([1.6, -4.0, 1.3])), tuple(c[:3]))
    setup_render(w, h, spv=spv, transparent=transparent)
    return obj


def _vom_plain(fab, **kw):
    p = dict(fab.addon.effects.vom.DEFAULTS, halo_external=True)
    p.update(kw)
    return p


def _configure(fab, desc, names, mode="DVR"):
    """Switch the effects named in ``names`` on in the description (everything else off)."""
    item = desc.volumes[0]
    item.mode = mode
    nx = item.array.shape[2]
    fx = {}
    if "dsat" in names:
        fx["dsat"] = dict(fab.addon.effects.dsat.DEFAULTS, size=8)
    if "dsat_ps" in names:
        fx["dsat"] = dict(fab.addon.effects.dsat.DEFAULTS, size=8, volume=False)
    if "tint" in names:
        fx["tint"] = {"tint": (0.9, 0.75, 1.1, 0.15)}
    if "cutter" in names:
        fx["cutter"] = {"cut": 0.62 * nx, "hole": (0.4 * nx, 0.35 * item.array.shape[1], 0.5 * item.array.shape[0],
                                                    0.22 * nx)}
    if "slab" in names:
        ny = item.array.shape[1]
        fx["slab"] = {"floor": 0.3 * ny, "hole": (0.62 * nx, 0.6 * ny, 0.45 * item.array.shape[0], 0.2 * nx)}
    desc.effects = {}
    if "vom" in names:
        fx["vom"] = desc.effects["vom"] = _vom_plain(fab)
    if "paper" in names:
        desc.effects["paper"] = {"paper": (0.9, 0.85, 0.7, 0.8)}
    if "gain" in names:
        desc.effects["gain"] = {"gain": (0.85, 0.05)}
    item.effects = fx
    return desc


def _render_both(fab, desc):
    rgba, depth = gpu_frame(fab, desc)
    return rgba, depth


COMBO_NAMES = ("dsat", "vom", "tint", "cutter")
# GPU vs reference on the covered pixels, near the measured error (llvmpipe, issue 20: every subset, every mode,
# the hook chains, the labels: mean <= 1.7e-6, max <= 6.5e-5); an effect that "acts" must change the picture by
# far more than these, or a dropped link could hide inside the tolerance
MEAN_TOL, MAX_TOL = 1e-5, 3e-4
ACT_MEAN, ACT_MAX = 20 * MEAN_TOL, 30 * MAX_TOL  # measured: the smallest, the chain order, mean 2.9e-4


def _acts(a, b, cov, label):
    """The pictures a and b differ by far more than the GPU-vs-reference tolerance (mean over the covered pixels
    and max)."""
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    m, x = d[cov].mean(), d.max()
    print(f"effect {label}: mean {m:.2e}, max {x:.2e}")
    assert m > ACT_MEAN and x > ACT_MAX, (label, m, x)


@pytest.mark.parametrize("combo", [c for r in range(len(COMBO_NAMES) + 1)
                                   for c in itertools.combinations(COMBO_NAMES, r)], ids=lambda c: "+".join(c) or "none")
def test_every_combination_of_effects_matches_reference(fab, tmp_out, dummies, combo):
    """Every subset of {DSAT, VOM, a second shade effect, interval+visible+composited+end} on the anisotropic torso
    (slices 1.25x the pixel spacing), at 1.3 samples per voxel, with the background and post-pass test effects
    alternating: GPU = reference on the covered pixels, and each effect changes the picture."""
    i = [c for r in range(len(COMBO_NAMES) + 1) for c in itertools.combinations(COMBO_NAMES, r)].index(combo)
    extra = (("paper",) if i % 2 else ()) + (("gain",) if i % 3 == 0 else ())
    torso_scene(fab, tmp_out, transparent=bool(i % 2))
    desc = _configure(fab, desc_from_scene(fab), combo + extra)
    rgba, _ = _render_both(fab, desc)
    label = "+".join(combo + extra) or "none"
    _ref, _e, cov = compare_covered(fab, rgba, desc, min_cover=0.3, mean=MEAN_TOL, mx=MAX_TOL, label=label)
    from helpers import save_png
    save_png(rgba, tmp_out / f"{label}.png")
    if combo:  # the last effect really acts (a chain that dropped it would give the picture without it)
        rgba_wo, _ = _render_both(fab, _configure(fab, desc_from_scene(fab), combo[:-1] + extra))
        _acts(rgba, rgba_wo, cov, f"{combo[-1]} in {label}")


def test_two_shade_effects_chain_in_registry_order(fab, tmp_out, dummies):
    """DSAT then the tint (registry order) differs from the tint then DSAT (DSAT subtracts, the tint scales): both
    paths follow the order."""
    torso_scene(fab, tmp_out)
    desc = _configure(fab, desc_from_scene(fab), ("dsat", "tint"))
    a, _ = gpu_frame(fab, desc)
    _r, _e, cov = compare_covered(fab, a, desc, min_cover=0.3, mean=MEAN_TOL, mx=MAX_TOL, label="dsat, tint")
    E = fab.addon.effects
    E.unregister(DE.TINT)
    E.register(DE.TINT, index=0)  # the tint first
    try:
        b, _ = gpu_frame(fab, desc)
        compare_covered(fab, b, desc, min_cover=0.3, mean=MEAN_TOL, mx=MAX_TOL, label="tint, dsat")
    finally:
        E.unregister(DE.TINT)
        E.register(DE.TINT)
    _acts(a, b, cov, "the order")  # far beyond the tolerance: either path in the wrong order fails its compare


@pytest.mark.parametrize("mode", ["DVR", "MIP"])
def test_every_ray_hook_chains_two_implementors(fab, tmp_out, dummies, mode):
    """interval, visible, composited and end with two implementors each (cutter, slab): the GPU chains and the
    reference's walk agree, and each link acts (the picture differs from either effect alone). Catches a chain
    that calls one link only or joins the visibility tests with 'or'."""
    torso_scene(fab, tmp_out)
    both = _configure(fab, desc_from_scene(fab), ("cutter", "slab"), mode=mode)
    rgba, _ = gpu_frame(fab, both)
    _r, _e, cov = compare_covered(fab, rgba, both, min_cover=0.2, mean=MEAN_TOL, mx=MAX_TOL,
                                  label=f"cutter+slab {mode}")
    for one in ("cutter", "slab"):
        alone, _ = gpu_frame(fab, _configure(fab, desc_from_scene(fab), (one,), mode=mode))
        _acts(rgba, alone, cov, f"the other link than {one}, {mode}")


@pytest.mark.parametrize("mode", ["MIP", "MINIP", "LMIP", "MIDA", "DEMIP", "DEMIP_SPHERE"])
def test_ray_hooks_apply_in_every_mode(fab, tmp_out, dummies, mode):
    """The interval, visibility and end hooks (and the background) act in every render mode, the same on the GPU
    and in the reference; MIDA composites with per-length opacity at 1.3 samples per voxel."""
    torso_scene(fab, tmp_out)
    desc = _configure(fab, desc_from_scene(fab), ("cutter", "paper"), mode=mode)
    rgba, _ = gpu_frame(fab, desc)
    # MinIP shows the air: only the paper-lit body outline and the cut differ from the background
    _r, _e, cov = compare_covered(fab, rgba, desc, min_cover=0.05 if mode == "MINIP" else 0.3, mean=MEAN_TOL,
                                  mx=MAX_TOL, label=mode)
    plain, _ = gpu_frame(fab, _configure(fab, desc_from_scene(fab), ("paper",), mode=mode))
    _acts(rgba, plain, cov, f"the cutter, {mode}")


def test_no_effect_compiles_the_bare_template(fab, tmp_out):
    """Without effects the hook chains are identities: no effect function, push constant or output is compiled."""
    R = fab.addon.render
    torso_scene(fab, tmp_out)
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    d = R.gpu_raycast.variant_defines(item, desc.settings)
    assert not any(k.startswith("USE_") and k not in ("USE_SHADING", "USE_GRADIENT_TEX", "USE_ESS", "USE_JITTER")
                   for k in d), d
    src = R.gpu_raycast.fragment_source(d)
    for h in R.hooks.RAY_HOOKS:  # every chain is the identity
        assert R.hooks.chain_source(h, []) in src, h.name
    assert "dsat" not in src.lower() and "vom" not in src.lower()
    assert R.gpu_raycast.outputs(d) == []


def _import_graph(fab):
    """{module: set of modules} of the installed package's own modules (module-level and function-level relative
    imports), and {module: its file}."""
    root = os.path.dirname(fab.__file__)
    mods = {}
    for dp, dn, fn in os.walk(root):
        dn[:] = [d for d in dn if d not in ("wheels", "__pycache__")]
        for f in fn:
            if f.endswith(".py"):
                rel = os.path.relpath(os.path.join(dp, f), root)[:-3].replace(os.sep, ".")
                mods[rel[:-9].rstrip(".") if rel.endswith("__init__") else rel] = os.path.join(dp, f)
    assert "addon.render.gpu_raycast" in mods and "addon.effects.vom" in mods
    edges = {m: set() for m in mods}
    for m, path in mods.items():
        pkg = m if path.endswith("__init__.py") else m.rpartition(".")[0]
        for node in ast.walk(ast.parse(open(path, encoding="utf-8").read())):
            if isinstance(node, ast.ImportFrom) and node.level > 0:
                base = [p for p in pkg.split(".") if p]
                base = base[:len(base) - (node.level - 1)] if node.level > 1 else base
                target = ".".join(base + ([node.module] if node.module else []))
                for a in node.names:
                    sub = f"{target}.{a.name}" if target else a.name
                    if sub in mods:
                        edges[m].add(sub)
                    elif target in mods:
                        edges[m].add(target)
    assert sum(len(e) for e in edges.values()) > 50  # the walk sees the imports
    return edges, mods


def _cycles(edges):
    state, cycles = {}, []

    def visit(u, stack):
        state[u] = 1
        stack.append(u)
        for v in sorted(edges.get(u, ())):
            if state.get(v) == 1:
                cycles.append(stack[stack.index(v):] + [v])
            elif v not in state:
                visit(v, stack)
        stack.pop()
        state[u] = 2
    for m in sorted(edges):
        if m not in state:
            visit(m, [])
    return cycles


def _package_graph(fab):
    """The import graph with every module of a subpackage (addon/render, addon/effects, addon/readers, ...)
    merged into that package; the add-on's top-level modules (addon/caches.py, ...) stay nodes of their own."""
    edges, mods = _import_graph(fab)

    def group(m):
        parts = m.split(".")
        if len(parts) >= 3 or (len(parts) == 2 and mods[m].endswith("__init__.py")):
            return ".".join(parts[:2])
        return m
    pe = {}
    for m, es in edges.items():
        for e in es:
            a, b = group(m), group(e)
            if a != b:
                pe.setdefault(a, set()).add(b)
                pe.setdefault(b, set())
    return pe


def test_import_graph_has_no_cycles(fab):
    """Walk every module of the installed package: the graph of Fabrica's own modules is acyclic."""
    cycles = _cycles(_import_graph(fab)[0])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_package_graph_finds_a_planted_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []


def test_readers_are_a_leaf_package(fab):
    """The readers (pure Python + numpy, no bpy) import nothing of the add-on but the error class, the volume /
    VDB plain data and the box filter (numpy only): never the renderer, the effects, the importer or the settings."""
    pe = _package_graph(fab)
    assert pe["addon.readers"] <= {"addon.errors", "addon.volume", "addon.vdb_io", "addon.boxfilter"}, \
        pe["addon.readers"]
    assert "addon.render" not in pe["addon.vdb_io"] | pe["addon.volume"]
    assert not pe.get("addon.boxfilter")  # numpy only


def test_render_does_not_import_effects(fab):
    """The core (render/) knows effects only through its interface (render/effect.py): no module of render/ imports
    addon/effects/ (effects register themselves)."""
    assert "addon.effects" not in _package_graph(fab)["addon.render"]


def test_package_graph_has_no_cycles(fab):
    """Subpackages merged (render, effects, readers, operators): no cycle among them and the add-on's top-level
    modules."""
    cycles = _cycles(_package_graph(fab))
    assert not cycles, "package import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


# ------------------------------------------------------------------------------------------ opacity per mm
def _uniform_cube(fab, tmp_out, spacing, n_mm=100.0, alpha=0.03, name="cube"):
    sx, sy, sz = spacing
    shape = tuple(int(round(n_mm / s)) for s in (sz, sy, sx))
    arr = np.full(shape, 500.0, np.float32)
    aff = np.diag([sx, sy, sz, 1.0])
    aff[:3, 3] = -0.5 * (np.array(shape[::-1]) - 1) * np.array(spacing)
    obj = add_volume(fab, arr, aff, tmp_out, name=name, scale=0.01)
    set_ramp(obj, [(0.0, (0.8, 0.6, 0.4, alpha)), (1.0, (0.8, 0.6, 0.4, alpha))], (0.0, 1000.0))
    obj.data.fabrica.shading = False
    return obj


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 4.0), (0.6, 0.9, 2.5)])
def test_opacity_per_mm_is_the_same_along_every_axis(fab, tmp_out, spacing):
    """A 100 mm cube of uniform tissue (TF opacity 0.03 per reference length = the smallest spacing), anisotropic
    voxels, seen orthographically along x, y, z and two oblique directions: the accumulated alpha at the centre
    is 1 - (1 - 0.03)^(L / ref) for the path length L in mm, whatever the axis, on the GPU and in the reference
    (the old per-voxel definition gave 0.954 along x but 0.547 along z for 1 x 1 x 4 mm)."""
    ref_mm = min(spacing)
    for direction in ((1, 0, 0), (0, 1, 0), (0, 0, 1), (1, 1, 0), (1, 0.6, 0.8)):
        bpy.ops.wm.read_homefile(use_empty=True)
        _uniform_cube(fab, tmp_out, spacing)
        d = np.array(direction, float) / np.linalg.norm(direction)
        add_camera(tuple(-3.0 * d), (0, 0, 0), ortho_scale=0.2, clip=(0.1, 10.0))
        setup_render(9, 9, spv=4.0, transparent=True)
        bpy.context.scene.fabrica.early_termination = 1.0  # accumulate the whole path
        desc = desc_from_scene(fab)
        rgba, _ = gpu_frame(fab, desc)
        ref, _ = fab.addon.render.reference.render(desc)
        # path length through the cube (mm) along d at the centre ray: the cube spans n_mm in every axis
        L = 100.0 / np.max(np.abs(d))
        want = 1.0 - (1.0 - 0.03) ** (L / ref_mm)
        a_gpu, a_ref = rgba[4, 4, 3], ref[4, 4, 3]
        # samples every 1/4 voxel: the sampled length differs from L by less than one step (<= max spacing / 4)
        step_mm = max(spacing) / 4.0
        lo = 1.0 - (1.0 - 0.03) ** ((L - step_mm) / ref_mm)
        hi = 1.0 - (1.0 - 0.03) ** ((L + step_mm) / ref_mm)
        assert lo <= a_ref <= hi and abs(a_gpu - a_ref) < 2e-5, (direction, a_gpu, a_ref, want)


def _slab(fab, tmp_out, spacing, thick_vox, alpha):
    """A uniform slab (every voxel the same density, a TF of constant opacity ``alpha`` per reference length =
    the smallest spacing): 48 x 48 voxels wide, ``thick_vox`` voxels thick along z, centred on the origin."""
    sx, sy, sz = spacing
    shape = (thick_vox, 48, 48)
    arr = np.full(shape, 500.0, np.float32)
    aff = np.diag([sx, sy, sz, 1.0])
    aff[:3, 3] = -0.5 * (np.array(shape[::-1]) - 1) * np.array(spacing)
    obj = add_volume(fab, arr, aff, tmp_out, name="slab", scale=0.01)
    set_ramp(obj, [(0.0, (0.8, 0.6, 0.4, alpha)), (1.0, (0.8, 0.6, 0.4, alpha))], (0.0, 1000.0))
    obj.data.fabrica.shading = False
    return obj


@pytest.mark.parametrize("spacing,thick", [((1.0, 1.0, 1.0), 11), ((0.7, 0.9, 2.3), 6)], ids=["iso", "aniso"])
def test_uniform_slab_transmittance_is_exact_at_any_step(fab, tmp_out, spacing, thick):
    """Issue 20: every sampled interval is weighted by its true length (the last one ends at the ray's exit), so a
    uniform slab of thickness d mm lets through exactly exp(-sigma L) (L = d / cos(theta), the path in mm) at
    any step size (0.3 .. 1.6 voxels), jitter off, on the GPU and in the reference; also straight along the
    normal and on an oblique ray, isotropic and anisotropic voxels. (Full steps gave floor(L/step) + 1 steps:
    1.6-3.5 % too dark.) With jitter on the GPU is exact as well (the stretch before the first sample belongs to
    it)."""
    alpha = 0.04
    ref_mm = min(spacing)
    sigma = -np.log1p(-alpha) / ref_mm  # per mm
    d_mm = thick * spacing[2]
    worst = []
    for direction in ((0.0, 0.0, 1.0), (0.35, -0.25, 1.0)):
        n = np.array(direction) / np.linalg.norm(direction)
        L = d_mm / abs(n[2])  # the slab's normal is z (mm space = world space / 0.01)
        want = np.exp(-sigma * L)
        for step in (0.3, 0.5, 0.77, 1.0, 1.6):
            for jitter in (False, True):
                bpy.ops.wm.read_homefile(use_empty=True)
                _slab(fab, tmp_out, spacing, thick, alpha)
                # 9 x 9 pixels over 6 mm: every ray enters through the top face and leaves through the bottom
                add_camera(tuple(3.0 * n), (0, 0, 0), ortho_scale=0.06, clip=(0.1, 10.0))
                setup_render(9, 9, spv=1.0 / step, jitter=jitter, transparent=True)
                bpy.context.scene.fabrica.early_termination = 1.0  # accumulate the whole path
                desc = desc_from_scene(fab)
                rgba, _ = gpu_frame(fab, desc)
                T_gpu = 1.0 - rgba[..., 3].astype(np.float64)
                e_gpu = np.abs(T_gpu - want).max()
                worst.append((e_gpu, "gpu", direction, step, jitter))
                # measured: <= 2e-6 (float32); the bound is 1e-3
                assert e_gpu < 2e-5, (direction, step, jitter, T_gpu.min(), T_gpu.max(), want)
                if not jitter:
                    ref, _ = fab.addon.render.reference.render(desc)
                    e_ref = np.abs(1.0 - ref[..., 3] - want).max()
                    worst.append((e_ref, "ref", direction, step, jitter))
                    assert e_ref < 1e-6, (direction, step, (1.0 - ref[..., 3]).min(), want)  # measured <= 3e-8
    print("slab transmittance: worst |T - exp(-sigma L)|", max(worst))


def test_slab_thinner_than_a_step_is_exact(fab, tmp_out):
    """Extreme case of the true-length weighting: a slab one voxel thick (0.7 mm voxels) sampled every 1.6 and 3
    voxels (a single sample, standing for less than a step) and every 0.3: exp(-sigma d), jitter off, both paths."""
    alpha = 0.3
    spacing = (0.7, 0.7, 0.7)
    sigma = -np.log1p(-alpha) / 0.7
    for step in (0.3, 1.6, 3.0):
        bpy.ops.wm.read_homefile(use_empty=True)
        _slab(fab, tmp_out, spacing, 1, alpha)
        add_camera((0.0, 0.0, 3.0), (0, 0, 0), ortho_scale=0.06, clip=(0.1, 10.0))
        setup_render(9, 9, spv=1.0 / step, transparent=True)
        bpy.context.scene.fabrica.early_termination = 1.0
        desc = desc_from_scene(fab)
        rgba, _ = gpu_frame(fab, desc)
        ref, _ = fab.addon.render.reference.render(desc)
        want = np.exp(-sigma * 0.7)
        assert np.abs(1.0 - rgba[..., 3] - want).max() < 2e-5, (step, rgba[4, 4, 3], 1 - want)
        assert np.abs(1.0 - ref[..., 3] - want).max() < 1e-6, (step, ref[4, 4, 3], 1 - want)


def test_opacity_reference_length_setting(fab, tmp_out):
    """'Opacity per' = 2 mm on a 1 mm scan halves the per-mm opacity exponent: alpha = 1 - (1 - a)^(L / 2)."""
    obj = _uniform_cube(fab, tmp_out, (1.0, 1.0, 1.0))
    obj.data.fabrica.opacity_reference = 2.0
    add_camera((0, -3.0, 0), (0, 0, 0), ortho_scale=0.2, clip=(0.1, 10.0))
    setup_render(9, 9, spv=4.0, transparent=True)
    desc = desc_from_scene(fab)
    assert desc.volumes[0].opacity_reference == 2.0
    rgba, _ = gpu_frame(fab, desc)
    want = 1.0 - 0.97 ** (100.0 / 2.0)
    assert abs(rgba[4, 4, 3] - want) < 0.004, (rgba[4, 4, 3], want)


# ------------------------------------------------------------------------------------------ labels, selection
def test_every_label_id_decodes_exactly(fab, tmp_out):
    """A 256 x 256 x 1 label volume holding every id 0..65535 once, seen orthographically voxel by voxel: the
    selection buffer returns each voxel's id exactly (R16 unorm decode) and its index-space position."""
    ids = np.arange(65536, dtype=np.int32).reshape(1, 256, 256)
    arr = np.full((1, 256, 256), 800.0, np.float32)
    arr[0, 0, 0] = 0.0
    obj = add_volume(fab, arr, np.eye(4), tmp_out, name="ids", scale=0.01, labels=ids)
    set_ramp(obj, [(0.0, (1, 1, 1, 1.0)), (1.0, (1, 1, 1, 1.0))], (0.0, 1000.0))
    obj.data.fabrica.shading = False
    add_camera((1.275, 1.275, 3.0), (1.275, 1.275, 0.0), ortho_scale=2.56, clip=(0.1, 10.0))
    setup_render(256, 256, spv=1.0, transparent=True)
    desc = desc_from_scene(fab)
    desc.settings.selection = True
    out = gpu_layer_outputs(fab, desc.volumes[0], desc.views[0], desc.settings)
    lab = out["out_sel_label"]
    assert np.array_equal(lab.astype(np.int64), ids[0]), np.count_nonzero(lab.astype(np.int64) != ids[0])
    pos = out["out_sel_pos"]
    jj, ii = np.mgrid[0:256, 0:256]
    assert np.abs(pos[..., 0] - ii).max() < 1e-3 and np.abs(pos[..., 1] - jj).max() < 1e-3


def test_label_ids_beyond_the_limit_are_refused(fab, tmp_out):
    """Label ids above 65535 (or negative) are refused with a message naming the limit, at import and in the core."""
    import nibabel as nib
    from samples import phantoms
    hu, labels, aff, _ = phantoms.torso(16)
    lab = labels.astype(np.int32)
    lab[0, 0, 0] = 70000
    p = tmp_out / "labels_big.nii.gz"
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ aff
    nib.save(nib.Nifti1Image(np.ascontiguousarray(lab.transpose(2, 1, 0)), ras), str(p))
    pscan = tmp_out / "scan.nii.gz"
    nib.save(nib.Nifti1Image(np.ascontiguousarray(hu.transpose(2, 1, 0)), ras), str(pscan))
    n_obj = len(bpy.data.objects)
    with pytest.raises(fab.addon.errors.FabricaError) as e:
        fab.addon.importer.import_volume(bpy.context, str(pscan), labels_path=str(p), directory=str(tmp_out))
    assert "65535" in str(e.value) and "labels_big" in str(e.value)
    assert len(bpy.data.objects) == n_obj
    item = fab.addon.render.desc.VolumeItem(key=("big",), array=hu.astype(np.float32), index_to_world=aff,
                                            lut=np.ones((4, 4)), window=(0, 1), labels=lab, name="big labels")
    with pytest.raises(fab.addon.errors.FabricaError) as e:
        fab.addon.render.labels.check(item)
    assert "65535" in str(e.value) and "big labels" in str(e.value)


@pytest.mark.parametrize("mode", ["DVR", "MIP"])
def test_label_colour_and_visibility(fab, tmp_out, mode):
    """Per-label tables: the kidneys (6) in their own colour, the ribs (2) hidden (in every mode); GPU = reference,
    and the style really changes the picture; the label list came from the import."""
    obj = torso_scene(fab, tmp_out, n=40, w=48, h=48)
    fs = obj.data.fabrica
    assert sorted(lab.label_id for lab in fs.labels) == [1, 2, 3, 4, 5, 6, 7]
    fs.mode = mode
    base = desc_from_scene(fab)
    plain, _ = gpu_frame(fab, base)
    for lab in fs.labels:
        if lab.label_id == 6:
            lab.use_color, lab.color = True, (0.1, 0.9, 0.2)
        if lab.label_id == 2:
            lab.visible = False
    bpy.context.view_layer.update()
    desc = desc_from_scene(fab)
    st = desc.volumes[0].label_style
    assert st["hidden"] == [2] and 6 in st["color"]
    rgba, _ = gpu_frame(fab, desc)
    compare_covered(fab, rgba, desc, min_cover=0.3, mean=MEAN_TOL, mx=MAX_TOL, label=f"labels {mode}")
    assert np.abs(rgba - plain).max() > 0.05


@pytest.mark.parametrize("mode", ["DVR", "MIP", "DEMIP"])
def test_selection_buffer_matches_reference(fab, tmp_out, mode):
    """The selection buffer (first visible sample: index-space position, camera depth, label) on the GPU and in the
    reference agree on the covered pixels."""
    obj = torso_scene(fab, tmp_out, n=40, w=48, h=48)
    obj.data.fabrica.mode = mode
    desc = desc_from_scene(fab)
    desc.settings.selection = True
    R = fab.addon.render
    g = gpu_layer_outputs(fab, desc.volumes[0], desc.views[0], desc.settings)
    ex = {}
    R.reference.render_item(desc.volumes[0], desc.views[0], desc.settings, extras=ex)
    hit = (g["out_sel_label"] >= 0) & (ex["out_sel_label"] >= 0)
    assert hit.mean() > 0.3
    assert np.mean((g["out_sel_label"] >= 0) != (ex["out_sel_label"] >= 0)) < 0.01
    dp = np.abs(g["out_sel_pos"][hit, :3] - ex["out_sel_pos"][hit, :3]).max(axis=-1)
    assert np.percentile(dp, 99) < 1e-3, np.percentile(dp, 99)
    assert np.mean(g["out_sel_label"][hit] != ex["out_sel_label"][hit]) < 0.01
    assert len(set(np.unique(g["out_sel_label"][hit]).astype(int))) >= 2


# ------------------------------------------------------------------------------------------ compositing
def test_two_overlapping_volumes_composite_analytically(fab, tmp_out):
    """Two constant slabs (unshaded) overlapping in the image, one behind the other, seen orthographically along
    their thin axis: per slab alpha a_i = 1 - (1 - a)^(L_i / ref) for its path L_i (every sample weighted by
    its true length, issue 20: exact whatever the step); composited
    colour c1 a1 + (1 - a1) c2 a2, alpha 1 - (1 - a1)(1 - a2), over the world colour. GPU and reference alike."""
    slab = np.full((4, 10, 10), 500.0, np.float32)
    slab[0, 0, 0] = 0.0  # a value range; the corner voxel is outside the centre ray's neighbourhood
    objs = []
    for name, col, a, y in (("front", (0.9, 0.2, 0.1), 0.2, -2.0), ("back", (0.1, 0.3, 0.9), 0.5, 2.0)):
        aff = np.array([[1.0, 0, 0, -4.5], [0, 0, 1.0, y], [0, 1.0, 0, -4.5], [0, 0, 0, 1.0]])  # z index -> +y mm
        o = add_volume(fab, slab, aff, tmp_out, name=name, scale=0.1)
        set_ramp(o, [(0.0, (*col, a)), (1.0, (*col, a))], (0.0, 1000.0))
        o.data.fabrica.shading = False
        objs.append((o, np.array(col), a))
    add_camera((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), ortho_scale=0.6, clip=(0.1, 10.0))
    setup_render(9, 9, spv=1.3, world=(0.05, 0.1, 0.05))
    desc = desc_from_scene(fab)
    rgba, _ = gpu_frame(fab, desc)
    ref, _ = fab.addon.render.reference.render(desc)
    # each slab: 4 voxels of 1 mm along the ray (span 4 mm, ref 1 mm), sampled at 1.3 per voxel
    (_o1, c1, a1), (_o2, c2, a2) = objs
    A1, A2 = 1 - (1 - a1) ** 4.0, 1 - (1 - a2) ** 4.0
    C = c1 * A1 + (1 - A1) * c2 * A2
    A = 1 - (1 - A1) * (1 - A2)
    want = C + (1 - A) * np.array([0.05, 0.1, 0.05])
    for img in (rgba, ref):
        assert np.abs(img[4, 4, :3] - want).max() < 1e-4, (img[4, 4], want)
        assert abs(img[4, 4, 3] - 1.0) < 1e-6


def test_volume_order_paths_agree(fab):
    """The GPU path's volume order (camera-space z of the box centres) and the reference's (distance along the
    viewing axis from the eye) agree for random volumes and cameras."""
    R = fab.addon.render
    rng = np.random.default_rng(4)
    for _ in range(50):
        items = []
        for i in range(4):
            M = np.eye(4)
            M[:3, :3] = rng.normal(size=(3, 3)) * 0.1
            M[:3, 3] = rng.uniform(-5, 5, 3)
            items.append(R.desc.VolumeItem(key=(i,), array=np.zeros(tuple(rng.integers(1, 9, 3)), np.float32),
                                           index_to_world=M, lut=np.ones((2, 4)), window=(0, 1)))
        eye = rng.uniform(-20, 20, 3)
        view = R.desc.View("", R.desc.look_at(eye, rng.uniform(-1, 1, 3)),
                           R.desc.perspective(0.8, 1.0, 0.1, 100.0), 8, 8)
        assert R.frame.volume_order(items, view) == R.reference.volume_order(items, view)


def _unorm16_levels(R, build, shape, slab_voxels):
    """The unorm16 levels (0..65535) of the R16 texture ``build()`` makes in the GPU context, with the slab builder
    (render/uploads.py) cut to ``slab_voxels`` so that the volume spans several slabs."""
    old = R.uploads.SLAB_VOXELS
    R.uploads.SLAB_VOXELS = slab_voxels
    try:
        got = in_gpu_context(lambda dg: R.gpu_util.read_3d(build(), shape))
    finally:
        R.uploads.SLAB_VOXELS = old
    return np.rint(got.astype(np.float64) * 65535).astype(np.int64)


@pytest.mark.parametrize("kind", ["float", "int16"])
def test_gpu_density_quantisation_equals_the_reference_bit_for_bit(fab, tmp_out, kind):
    """The density texture is quantised on the GPU slab by slab (float32: rint((x - vmin) * k)); the reference's
    quantize_unorm16 computes the same float32 operations: equal at every voxel, for random floats (incl. the
    range's ends) and for CT integers; slabs smaller than the volume exercise the slab offsets."""
    R = fab.addon.render
    rng = np.random.default_rng(11)
    if kind == "float":
        a = rng.normal(size=(37, 23, 29)).astype(np.float32) * 317.3
    else:
        a = rng.integers(-1024, 3072, size=(37, 23, 29)).astype(np.float32)
    a[0, 0, 0], a[-1, -1, -1] = a.min() - 1.5, a.max() + 2.25
    item = R.desc.VolumeItem(key=("quant", kind), array=a, index_to_world=np.eye(4), lut=np.ones((2, 4)),
                             window=(0, 1))
    got = _unorm16_levels(R, lambda: R.gpu_raycast.density_texture(item), a.shape, slab_voxels=23 * 29 * 5)  # 8 slabs
    want = R.desc.quantize_unorm16(a, float(a.min()), float(a.max())).astype(np.int64)
    assert want.min() == 0 and want.max() == 65535
    assert np.array_equal(got, want), np.count_nonzero(got != want)


def test_gpu_label_texture_holds_every_id_exactly(fab):
    """The label texture is built on the GPU slab by slab like the density (render/uploads.py, v0 = 0, k = 1): every
    id 0 .. 65535 reads back as itself, including 257 (which a truncating float upload turned into 256 on Vulkan)
    and 65535, across slab boundaries (slabs smaller than the volume) and at odd sizes."""
    R = fab.addon.render
    nz, ny, nx = 37, 23, 29
    ids = np.concatenate([np.array([0, 1, 256, 257, 1000, 4097, 65534, 65535]),
                          np.random.default_rng(5).integers(0, 65536, nz * ny * nx - 8)])
    lab = ids.reshape(nz, ny, nx).astype(np.int32)
    item = R.desc.VolumeItem(key=("labels-exact",), array=np.zeros(lab.shape, np.float32), index_to_world=np.eye(4),
                             lut=np.ones((2, 4)), window=(0, 1), labels=lab)
    got = _unorm16_levels(R, lambda: R.labels.labels_texture(item), lab.shape, slab_voxels=ny * nx * 4)  # 10 slabs
    assert np.array_equal(got, lab), np.count_nonzero(got != lab)


@pytest.mark.parametrize("order", [("u_a", "u_b", "u_c"), ("u_b", "u_a", "u_c"), ("u_c", "u_b", "u_a")])
def test_pass_samplers_bind_by_name(fab, order):
    """A full-screen pass with several samplers and no push constants reads each texture through its own name,
    whatever the declaration order (Blender 5.1+ put the last-bound texture in the first sampler's unit too:
    gpu_util.draw_pass binds that sampler last)."""
    from helpers import in_gpu_context
    gu = fab.addon.render.gpu_util
    src = ("void main() { ivec2 p = ivec2(0); out_v = vec4(texelFetch(u_a, p, 0).r, texelFetch(u_b, p, 0).r, "
           "texelFetch(u_c, p, 0).r, 1.0); }")

    def draw(_):
        tex = {n: gu.texture_2d(np.full((2, 2, 1), v, np.float32), "R32F")
               for n, v in (("u_a", 1.0), ("u_b", 2.0), ("u_c", 3.0))}
        sh = gu.pass_shader(("test_bind", order), src, [("FLOAT_2D", n) for n in order], [("VEC4", "out_v")])
        out = gu.new_target(2, 2, "RGBA32F")
        gu.draw_pass(sh, (out,), samplers=tex)
        return gu.read(out)[0, 0]
    assert np.array_equal(in_gpu_context(draw), [1.0, 2.0, 3.0, 1.0])
