"""Clipping planes and extrusion in the ray march (addon/effects/clip/, thesis ch. 7 Props. 1-3, Fig. 7.5): GPU against
the numpy reference on the covered pixels (anisotropic CT torso, a 0.7 x 0.7 x 3 mm grid, the MNI T1 brain),
analytic cuts, Prop. 3 against a brute-force flood fill, only what a scene needs compiled, extreme cases."""
import collections

import bpy
import numpy as np
import pytest

from helpers import (add_camera, add_volume, compare_covered, desc_from_scene, gpu_frame, in_gpu_context, render,
                     save_png, set_ramp, setup_render)
from xs_helpers import add_plane, centre_world, cut, extrude, torso



def _clip(fab):
    return fab.addon.effects.clip


# ------------------------------------------------------------------------------------------ GPU vs reference
@pytest.mark.parametrize("spv", [1.0, 1.7])
def test_one_plane_ribs_and_aorta_match_reference(fab, tmp_out, spv):
    """The torso cut by an oblique plane, ribs (2) and aorta (5) pulled out 40 / 25 mm: GPU = reference on the
    covered pixels at 1 and 1.7 samples per voxel; the extrusion changes the cut picture."""
    obj, c, *_ = torso(fab, tmp_out, spv=spv)
    full, _ = gpu_frame(fab, desc_from_scene(fab))
    cut(obj, c)
    desc = desc_from_scene(fab)
    base, _ = gpu_frame(fab, desc)
    compare_covered(fab, base, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label=f"cut spv {spv}")
    extrude(obj, 2, 1, 40.0)
    extrude(obj, 5, 1, 25.0)
    desc = desc_from_scene(fab)
    rgba, _ = gpu_frame(fab, desc)
    for name, im in (("full", full), ("cut", base), ("extruded", rgba)):
        save_png(im, tmp_out / f"{name}.png")
    # measured over every GPU-vs-reference case of this file (torso): mean <= 1.8e-6, max <= 6.9e-5 (samples
    # on a TF edge, float32 vs float64); tolerances 10x that. MNI: mean 2.7e-6, max 1.5e-4.
    compare_covered(fab, rgba, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label=f"extruded spv {spv}")
    assert np.abs(base - full).max() > 0.2 and np.abs(rgba - base).max() > 0.2
    # empty-space skipping (with the cut-away bricks no extrusion reaches cleared) changes nothing
    R = fab.addon.render
    occ = R.derived.occupancy(desc.volumes[0], R.derived.ESS_BRICK)
    ref_occ = _clip(fab).gpu.refine_occupancy(desc.volumes[0], desc.volumes[0].effects["clip"], occ, R.derived.ESS_BRICK)
    assert 0 < (occ > ref_occ).sum() and (ref_occ <= occ).all()
    bpy.context.scene.fabrica.empty_space_skipping = False
    bpy.context.view_layer.update()
    no_ess, _ = gpu_frame(fab, desc_from_scene(fab))
    assert np.abs(no_ess - rgba).max() < 1e-6, np.abs(no_ess - rgba).max()


@pytest.mark.parametrize("mode", ["MIP", "LMIP", "MIDA", "DEMIP_SPHERE"])
def test_every_mode_cuts_and_extrudes(fab, tmp_out, mode):
    obj, c, *_ = torso(fab, tmp_out, spv=1.3)
    obj.data.fabrica.mode = mode
    cut(obj, c)
    extrude(obj, 2, 1, 40.0)
    desc = desc_from_scene(fab)
    rgba, _ = gpu_frame(fab, desc)
    save_png(rgba, tmp_out / f"{mode}.png")
    compare_covered(fab, rgba, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label=mode)
    obj.data.fabrica.clip.plane_1 = None
    bpy.context.view_layer.update()
    plain, _ = gpu_frame(fab, desc_from_scene(fab))
    assert np.abs(rgba - plain).max() > 0.1


def test_two_planes_overlap_colour_and_pale_cut(fab, tmp_out):
    """Two planes (a wedge cut, Fig. 7.5): the kept region is the union of their negative sides, ribs pulled out
    of both with the overlap drawn green; then the cut-away part pale and transparent. GPU = reference."""
    obj, c, *_ = torso(fab, tmp_out, n=36, w=48, h=48, spv=1.3)
    cut(obj, c, normal=(0.8, -1.0, 0.0), slot=1)
    cut(obj, c, normal=(-0.8, -1.0, 0.0), slot=2, offset=(0.0, 0.0, 0.0))
    desc = desc_from_scene(fab)
    wedge, _ = gpu_frame(fab, desc)
    compare_covered(fab, wedge, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label="wedge")
    extrude(obj, 2, 1, 110.0)
    extrude(obj, 2, 2, 110.0)
    st = obj.data.fabrica.clip
    st.overlap_color, st.overlap_weight = (0.0, 1.0, 0.0), 1.0
    desc = desc_from_scene(fab)
    assert "CLIP_OVERLAP" in fab.addon.render.gpu_raycast.variant_defines(desc.volumes[0], desc.settings)
    rgba, _ = gpu_frame(fab, desc)
    save_png(wedge, tmp_out / "wedge.png")
    save_png(rgba, tmp_out / "overlap.png")
    compare_covered(fab, rgba, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label="overlap")
    green = (rgba[..., 1] > 1.5 * rgba[..., 0] + 0.02) & (rgba[..., 1] > 1.5 * rgba[..., 2] + 0.02)
    assert green.sum() > 10, green.sum()
    st.overlap = False
    bpy.context.view_layer.update()
    plain_rgba, _ = gpu_frame(fab, desc_from_scene(fab))
    assert ((plain_rgba[..., 1] > 1.5 * plain_rgba[..., 0] + 0.02)).sum() < green.sum() / 4
    st.ghost = True
    bpy.context.view_layer.update()
    desc = desc_from_scene(fab)
    ghost, _ = gpu_frame(fab, desc)
    compare_covered(fab, ghost, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label="ghost")
    for name, im in (("no_overlap", plain_rgba), ("ghost", ghost)):
        save_png(im, tmp_out / f"{name}.png")
    d = np.abs(ghost - plain_rgba).max(axis=-1)
    assert d.max() > 0.03 and np.mean(d > 0.01) > 0.05  # the cut-away part shows, faintly


# ------------------------------------------------------------------------------------------ analytic
def _cube(fab, tmp_out, spacing, n=(16, 16, 20), a=0.02, labels=True):
    nx, ny, nz = n
    arr = np.full((nz, ny, nx), 1000.0, np.float32)
    arr[0, 0, 0] = 0.0  # value range 0..1000; the corner voxel is hidden behind the cut
    aff = np.diag([*spacing, 1.0])
    lab = np.ones((nz, ny, nx), np.int32) if labels else None
    obj = add_volume(fab, arr, aff, tmp_out, name="cube", scale=0.01, labels=lab)
    set_ramp(obj, [(0.0, (1, 1, 1, a)), (1.0, (1, 1, 1, a))], (0.0, 1000.0))
    obj.data.fabrica.shading = False
    c = centre_world(obj, arr.shape, aff)[:3]
    ext = 0.01 * np.array(spacing) * np.array(n)
    add_camera(tuple(c + np.array([0, 0, 3.0])), tuple(c), ortho_scale=0.6 * min(ext[0], ext[1]), clip=(0.1, 10.0))
    return obj, c, aff, arr.shape


@pytest.mark.parametrize("spv", [1.0, 1.7])
@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (0.7, 0.7, 3.0)])
def test_analytic_cut_and_extrusion(fab, tmp_out, spv, spacing):
    """A constant unshaded cube seen straight down its slice axis, cut by a plane across that axis at k = 12.3:
    each ray's samples stand for the path from k_plane - delta/dz down to the bottom face, whatever the step, so
    alpha = 1 - (1 - a)^(L / ref) for that length L in mm. Extruding the cube's label by D mm adds D / dz index units. Both paths, exactly."""
    obj, c, aff, shape = _cube(fab, tmp_out, spacing)
    nz = shape[0]
    dz = spacing[2]
    kp = 12.3
    zw = (np.array(obj.matrix_world) @ aff @ np.array([0, 0, kp, 1.0]))[2]
    cut(obj, (c[0], c[1], zw), normal=(0, 0, 1.0))
    setup_render(24, 24, spv=spv, transparent=True)
    ref_len = min(spacing)
    delta = _clip(fab).DELTA_MM
    for D in (0.0, 2.0 * dz):
        if D:
            extrude(obj, 1, 1, D)
        desc = desc_from_scene(fab)
        rgba, _ = gpu_frame(fab, desc)
        k0 = min(kp + (D - delta) / dz, nz - 0.5)
        # every sample weighted by its true length (issue 20): the path from the cut's margin to the bottom face
        alpha = 1.0 - (1.0 - 0.02) ** ((k0 + 0.5) * dz / ref_len)
        ref, _e, _cov = compare_covered(fab, rgba, desc, min_cover=0.9, mean=2e-5, mx=2e-5, label=f"analytic D {D}")
        inner = rgba[2:-2, 2:-2, 3]
        assert np.abs(inner - alpha).max() < 2e-5, (inner.min(), inner.max(), alpha)
        assert np.abs(ref[2:-2, 2:-2, 3] - alpha).max() < 1e-7  # the reference's layers are float32


# ------------------------------------------------------------------------------------------ Prop. 3
def _bfs_component(lab, s, seed, N, C, dist, h):
    """Brute force: face-connected voxels of label s from the seed through centres with 0 < Pi <= dist (a seed with
    -h < Pi <= 0 starts the path), plus the voxels of label s face-adjacent to the path with -h < Pi <= 0 or
    dist < Pi <= dist + h."""
    nz, ny, nx = lab.shape
    nbrs = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))

    def P(i, j, k):
        return N @ np.array([i, j, k], float) + C

    def inside(i, j, k):
        return 0 <= i < nx and 0 <= j < ny and 0 <= k < nz and lab[k, j, i] == s

    path = np.zeros(lab.shape, bool)
    i, j, k = seed
    if not inside(i, j, k) or not P(i, j, k) > -h:
        return path
    q = collections.deque()
    starts = [(i, j, k)] if P(i, j, k) > 0 else [(i + a, j + b, k + c) for a, b, c in nbrs]
    for a, b, c in starts:
        if inside(a, b, c) and 0 < P(a, b, c) <= dist and not path[c, b, a]:
            path[c, b, a] = True
            q.append((a, b, c))
    while q:
        i, j, k = q.popleft()
        for di, dj, dk in nbrs:
            a, b, cc = i + di, j + dj, k + dk
            if inside(a, b, cc) and not path[cc, b, a] and 0 < P(a, b, cc) <= dist:
                path[cc, b, a] = True
                q.append((a, b, cc))
    out = path.copy()
    for k, j, i in np.argwhere(path):
        for di, dj, dk in nbrs:
            a, b, cc = i + di, j + dj, k + dk
            if inside(a, b, cc) and (-h < P(a, b, cc) <= 0 or dist < P(a, b, cc) <= dist + h):
                out[cc, b, a] = True
    return out


def test_connected_component_equals_brute_force(fab):
    """Prop. 3's component (region growing over the label volume, with its rim) equals a pure-Python flood fill on
    random labels, oblique planes and an anisotropic sheared grid; seeds on both sides of the plane."""
    C = _clip(fab)
    rng = np.random.default_rng(3)
    nonempty = 0
    for case in range(12):
        lab = (rng.random((9, 11, 10)) < 0.55).astype(np.int32) * (1 + (rng.random((9, 11, 10)) < 0.3))
        A = np.array([[0.8, 0.1, 0.0], [0.0, 1.1, 0.2], [0.0, 0.0, 2.5]]) if case % 2 else np.eye(3)
        n = rng.normal(size=3)
        n_i = n / np.linalg.norm(np.linalg.solve(A.T, n))
        N, Cc = n_i, -float(n_i @ np.array([4.5, 5.0, 4.0]))
        h = 0.5 * np.linalg.norm(A @ np.ones(3)) if case % 2 == 0 else 1.45
        dist = 2.0 + 0.7 * case
        cand = np.argwhere(lab == 1)[:, ::-1]  # (i, j, k)
        P = cand @ N + Cc
        band = cand[(P > -h) & (P <= 0)] if case % 3 == 0 else cand[(P > 0) & (P <= dist)] if case % 3 == 1 else cand
        seed = tuple(int(v) for v in band[rng.integers(0, len(band))])
        got = C.connectivity.component(lab, 1, seed, N, Cc, dist, h, A)
        want = _bfs_component(lab, 1, seed, N, Cc, dist, h)
        assert np.array_equal(got, want), (case, got.sum(), want.sum())
        nonempty += bool(want.any())
    assert nonempty >= 7, nonempty  # seeds in the band in 8 of the 12 cases


def test_connected_extrusion_keeps_only_the_picked_part(fab, tmp_out):
    """One label id on two separate rods crossing the plane: connected, only the seed's rod comes out of the cut;
    not connected, both do. GPU = reference."""
    n = 24
    arr = np.zeros((n, n, n), np.float32)
    lab = np.zeros((n, n, n), np.int32)
    arr[:, 6:10, 5:9] = lab[:, 6:10, 5:9] = 1
    arr[:, 6:10, 15:19] = lab[:, 6:10, 15:19] = 1
    arr[:, 14:18, 3:21] = 2    # a slab behind (label 2) so the cut has a face
    lab[:, 14:18, 3:21] = 2
    arr *= 500.0
    obj = add_volume(fab, arr, np.eye(4), tmp_out, name="rods", scale=0.05, labels=lab)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.3, (0.8, 0.8, 0.8, 0.9)), (1.0, (1, 0.9, 0.8, 0.9))], (0.0, 1000.0))
    c = centre_world(obj, arr.shape, np.eye(4))[:3]
    add_camera(tuple(c + np.array([0.4, -2.5, 0.9])), tuple(c))  # from the side: the rods stand up
    setup_render(40, 40, spv=1.5)
    cut(obj, c, normal=(0, 0, 1.0))  # removes the upper half (towards the camera)
    extrude(obj, 1, 1, 6.0, connected=True, seed=(6.0, 8.0, 11.0))
    desc = desc_from_scene(fab)
    one, _ = gpu_frame(fab, desc)
    compare_covered(fab, one, desc, min_cover=0.1, mean=1e-5, mx=3e-4, label="connected")
    m = _clip(fab).connectivity_mask(desc.volumes[0], desc.volumes[0].effects["clip"])
    assert m[12:18, 6:10, 5:9].all() and not m[:, :, 12:].any() and not m[:11].any()
    extrude(obj, 1, 1, 6.0, connected=False)
    desc = desc_from_scene(fab)
    both, _ = gpu_frame(fab, desc)
    compare_covered(fab, both, desc, min_cover=0.1, mean=1e-5, mx=3e-4, label="not connected")
    save_png(one, tmp_out / "connected.png")
    save_png(both, tmp_out / "both.png")
    assert np.abs(both - one).max() > 0.2


def test_connectivity_goes_through_the_cut_away_side_only(fab, tmp_out):
    """Issue 20: Prop. 3 follows connectivity only through voxels with 0 < Pi <= dist (thesis 7.1). Two rods of one
    label cross the plane Pi = z - 11.5 mm and touch only through a bridge on the kept side (z = 11, Pi = -0.5,
    within half a voxel diagonal of the plane) and a bridge just beyond the distance (z = 18, Pi = 6.5 > dist 6):
    the component of the seed's rod holds none of the other rod. The voxels next to the path in those bands (the
    cells a drawn sample's nearest voxel can be) stay: the seed's rod keeps its layer at the cut (z = 11) and at
    the end (z = 18)."""
    n = 24
    arr = np.zeros((n, n, n), np.float32)
    lab = np.zeros((n, n, n), np.int32)
    for x0 in (5, 15):
        arr[:, 6:10, x0:x0 + 4] = lab[:, 6:10, x0:x0 + 4] = 1
    arr[11, 6:10, 9:15] = lab[11, 6:10, 9:15] = 1   # kept-side bridge
    arr[18, 6:10, 9:15] = lab[18, 6:10, 9:15] = 1   # bridge beyond the distance
    arr *= 500.0
    obj = add_volume(fab, arr, np.eye(4), tmp_out, name="rods", scale=0.05, labels=lab)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.3, (0.8, 0.8, 0.8, 0.9)), (1.0, (1, 0.9, 0.8, 0.9))], (0.0, 1000.0))
    c = centre_world(obj, arr.shape, np.eye(4))[:3]
    add_camera(tuple(c + np.array([0.4, -2.5, 0.9])), tuple(c))
    setup_render(40, 40, spv=1.5)
    cut(obj, c, normal=(0, 0, 1.0))
    extrude(obj, 1, 1, 6.0, connected=True, seed=(6.0, 8.0, 12.0))
    desc = desc_from_scene(fab)
    m = _clip(fab).connectivity_mask(desc.volumes[0], desc.volumes[0].effects["clip"]).astype(bool)
    other = m[:, 6:10, 15:19]
    assert not other.any(), f"{int(other.sum())} voxels of the other rod are connected"
    assert not m[:, :, 9:15].any()  # neither bridge
    assert m[11:19, 6:10, 5:9].all()  # the seed's rod from the cut layer to the end layer
    assert not m[:11].any() and not m[19:].any()
    rgba, _ = gpu_frame(fab, desc)
    compare_covered(fab, rgba, desc, min_cover=0.1, mean=1e-5, mx=3e-4, label="kept-side bridge")


# ------------------------------------------------------------------------------------------ only what is needed
def test_no_plane_compiles_and_builds_nothing(fab, tmp_out):
    """Clip enabled but no plane: no define, no clip code, no labels, nothing built; a plane without extrusions
    compiles the cut but no label code; extrusions add the labels and the table row."""
    R = fab.addon.render
    obj, c, *_ = torso(fab, tmp_out)
    assert obj.data.fabrica.clip.enabled
    desc = desc_from_scene(fab)
    item = desc.volumes[0]
    d = R.gpu_raycast.variant_defines(item, desc.settings)
    assert "clip" not in item.effects and not any("CLIP" in k for k in d) and "USE_LABELS" not in d
    assert "clip_" not in R.gpu_raycast.fragment_source(d)
    R.derived.clear()
    before = set(R.gpu_util.cached_keys())
    gpu_frame(fab, desc)
    assert not any(k.startswith("clip") for k in R.derived.stats), dict(R.derived.stats)
    assert not any(k[0].startswith(("clip", "labels")) for k in set(R.gpu_util.cached_keys()) - before)
    cut(obj, c)
    desc = desc_from_scene(fab)
    d = R.gpu_raycast.variant_defines(desc.volumes[0], desc.settings)
    assert "USE_CLIP" in d and "USE_LABELS" not in d and "CLIP_EXTRUDE" not in d
    extrude(obj, 2, 1, 10.0)
    desc = desc_from_scene(fab)
    d = R.gpu_raycast.variant_defines(desc.volumes[0], desc.settings)
    assert {"USE_CLIP", "USE_LABELS_LAZY", "USE_LABEL_TABLE", "CLIP_EXTRUDE", "LABEL_ROW_CLIP"} <= set(d)
    assert "USE_LABELS" not in d  # kept samples never fetch their label
    assert "CLIP_CONNECTED" not in d and "CLIP_GHOST" not in d and "CLIP_TWO" not in d
    desc.settings.selection = True  # a pick needs every sample's label: the core fetches them
    d = R.gpu_raycast.variant_defines(desc.volumes[0], desc.settings)
    assert "USE_LABELS" in d and "USE_LABELS_LAZY" not in d and "LABEL_ROW_CLIP" in d


def test_moving_the_plane_keeps_the_extrusions(fab, tmp_out):
    """The Extrusion Distances table does not depend on the plane's position: moving the plane changes nothing in
    it, and the picture follows (GPU = reference at the new position)."""
    obj, c, *_ = torso(fab, tmp_out)
    emp = cut(obj, c)
    extrude(obj, 2, 1, 30.0)
    desc = desc_from_scene(fab)
    C = _clip(fab)
    T0 = C.gpu.label_row(desc.volumes[0], desc.volumes[0].effects["clip"], "clip", 8)
    a, _ = gpu_frame(fab, desc)
    emp.location.y += 0.04
    emp.rotation_euler.z += 0.3
    bpy.context.view_layer.update()
    desc = desc_from_scene(fab)
    T1 = C.gpu.label_row(desc.volumes[0], desc.volumes[0].effects["clip"], "clip", 8)
    assert np.array_equal(T0, T1) and T0[2, 0] == 30.0
    b, _ = gpu_frame(fab, desc)
    compare_covered(fab, b, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label="moved plane")
    assert np.abs(a - b).max() > 0.1


def test_keyframed_plane_renders_each_frame(fab, tmp_out):
    """A keyframed plane and a keyframed distance: F12 at frames 1 and 5 follows both (each = the reference)."""
    obj, c, *_ = torso(fab, tmp_out)
    emp = cut(obj, c)
    e = extrude(obj, 2, 1, 10.0)
    emp.keyframe_insert("location", frame=1)
    obj.data.keyframe_insert('fabrica.clip.extrusions[0].distance', frame=1)
    emp.location.y -= 0.05
    emp.keyframe_insert("location", frame=5)
    obj.data.fabrica.clip.extrusions[0].distance = 45.0
    obj.data.keyframe_insert('fabrica.clip.extrusions[0].distance', frame=5)
    out = []
    for f in (1, 5):
        bpy.context.scene.frame_set(f)
        rgba, _ = render(str(tmp_out / f"frame{f}.png"))
        desc = desc_from_scene(fab)
        assert abs(desc.volumes[0].effects["clip"]["extrusions"][0]["distance"] - (10.0 if f == 1 else 45.0)) < 1e-6
        compare_covered(fab, rgba, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label=f"frame {f}")
        out.append(rgba)
    assert np.abs(out[0] - out[1]).max() > 0.1


# ------------------------------------------------------------------------------------------ extreme cases
def test_rays_parallel_to_the_plane(fab, tmp_out):
    """An orthographic view along the plane (every ray parallel to it, some exactly in it): no NaN, the kept side
    drawn, the cut-away side empty, GPU = reference."""
    obj, c, aff, shape = _cube(fab, tmp_out, (1.0, 1.0, 1.0), labels=False)
    add_camera(tuple(c + np.array([0, -3.0, 0])), tuple(c), ortho_scale=0.2, clip=(0.1, 10.0))
    setup_render(20, 20, spv=1.0, transparent=True)
    # the cube covers pixel columns 2..17 (1 voxel each); the plane through the centre: 2..9 kept, 10..17 cut
    emp = cut(obj, c, normal=(1.0, 0, 0))
    desc = desc_from_scene(fab)
    rgba, _ = gpu_frame(fab, desc)
    assert np.isfinite(rgba).all()
    compare_covered(fab, rgba, desc, min_cover=0.3, mean=2e-6, mx=2e-5, label="parallel")
    assert rgba[:, 2:10, 3].min() > 0.1 and rgba[:, 10:, 3].max() == 0.0
    # moved half a voxel: column 10's rays lie in the plane (Pi = 0 along them: inside the interval's margin,
    # so not drawn, on both paths)
    emp.location.x += 0.005
    bpy.context.view_layer.update()
    desc = desc_from_scene(fab)
    rgba, _ = gpu_frame(fab, desc)
    assert np.isfinite(rgba).all()
    compare_covered(fab, rgba, desc, min_cover=0.3, mean=2e-6, mx=2e-5, label="in the plane")
    assert rgba[:, 2:10, 3].min() > 0.1 and rgba[:, 10:, 3].max() == 0.0


def test_far_from_the_origin_and_far_planes(fab, tmp_out):
    """The torso 1e4 units from the origin with its plane gives the picture at the origin; a plane beyond the
    volume cuts nothing, one in front of it removes everything; huge distances stay finite."""
    obj, c, *_ = torso(fab, tmp_out)
    emp = cut(obj, c)
    extrude(obj, 2, 1, 35.0)
    a, _ = gpu_frame(fab, desc_from_scene(fab))
    shift = np.array([1e4, -2e4, 5e3])
    for ob in (obj, emp, bpy.context.scene.camera):
        ob.location = tuple(np.array(ob.location) + shift)
    bpy.context.view_layer.update()
    desc = desc_from_scene(fab)
    b, _ = gpu_frame(fab, desc)
    compare_covered(fab, b, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label="1e4 units away")
    # Blender keeps object matrices in float32: 1e4 units moves each by up to ~1e-3 units (0.1 mm here)
    assert np.abs(a - b).mean() < 2e-3, np.abs(a - b).mean()
    for ob in (obj, emp, bpy.context.scene.camera):
        ob.location = tuple(np.array(ob.location) - shift)
    obj.data.fabrica.clip.plane_1 = None
    bpy.context.view_layer.update()
    full, _ = gpu_frame(fab, desc_from_scene(fab))
    nrm = np.array([0.25, -1.0, 0.15]) / np.linalg.norm([0.25, -1.0, 0.15])
    far = add_plane("far", tuple(c + 50.0 * nrm), tuple(nrm))  # the volume on its kept side
    obj.data.fabrica.clip.plane_1 = far
    bpy.context.view_layer.update()
    kept, _ = gpu_frame(fab, desc_from_scene(fab))
    assert np.abs(kept - full).max() < 1e-6
    far.location = tuple(c - 50.0 * nrm)  # the volume on its cut-away side
    extrude(obj, 2, 1, 1e30)  # a distance beyond any volume: everything of the ribs is drawn
    bpy.context.view_layer.update()
    desc = desc_from_scene(fab)
    gone, _ = gpu_frame(fab, desc)
    assert np.isfinite(gone).all()
    compare_covered(fab, gone, desc, min_cover=0.05, mean=1e-5, mx=3e-4, label="ribs only")


def test_zero_scale_plane_is_refused_with_a_message(fab, tmp_out):
    obj, c, *_ = torso(fab, tmp_out)
    emp = cut(obj, c, name="Flat Plane")
    emp.scale = (1.0, 1.0, 0.0)
    bpy.context.view_layer.update()
    with pytest.raises(RuntimeError) as e:
        render()
    assert "Flat Plane" in str(e.value) and "zero scale" in str(e.value)


# ------------------------------------------------------------------------------------------ real MRI
def test_mni_brain_white_matter_pulled_out(fab, tmp_out):
    """The MNI ICBM152 T1 with its grey / white matter labels (tests/mni.py), cut through the middle, the white
    matter (2) pulled 15 mm out of the section: GPU = reference."""
    import mni
    import nibabel as nib
    lab, aff = mni.mni_labels()
    lp = tmp_out / "mni_labels.nii.gz"
    nib.save(nib.Nifti1Image(lab, aff), str(lp))
    obj, _ = fab.addon.importer.import_volume(bpy.context, mni.mni_paths()["t1"], labels_path=str(lp),
                                              modality="MR", directory=str(tmp_out))
    bpy.context.view_layer.update()
    arr = fab.addon.readback.volume_arrays(obj)[0]
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.25, (0.6, 0.3, 0.25, 0.0)), (0.45, (0.85, 0.55, 0.5, 0.6)),
                   (0.7, (0.95, 0.9, 0.8, 0.9)), (1.0, (1, 1, 1, 1))], (0.0, 255.0))
    c = np.array(obj.matrix_world.translation) + np.array(obj.matrix_world.to_3x3()) @ (
        fab.addon.readback.read_cached(fab.addon.readback.vdb_path(obj.data)).grid_affine[:3, :3]
        @ (np.array(arr.shape[::-1]) / 2 - 0.5) + fab.addon.readback.read_cached(
            fab.addon.readback.vdb_path(obj.data)).grid_affine[:3, 3])
    add_camera(tuple(c + np.array([1.2, -2.6, 1.4])), tuple(c))
    setup_render(40, 40, spv=1.0)
    cut(obj, c, normal=(0.3, -1.0, 0.4))
    base, _ = gpu_frame(fab, desc_from_scene(fab))
    extrude(obj, 2, 1, 15.0)
    desc = desc_from_scene(fab)
    rgba, _ = gpu_frame(fab, desc)
    save_png(base, tmp_out / "mni_cut.png")
    save_png(rgba, tmp_out / "mni_wm.png")
    compare_covered(fab, rgba, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label="MNI white matter")
    assert np.abs(rgba - base).max() > 0.1


def test_viewport_draws_the_cut(fab, tmp_out):
    """The viewport's image (view_draw's frame, given view matrices) with a plane and an extrusion = the
    reference of the same view."""
    R = fab.addon.render
    obj, c, *_ = torso(fab, tmp_out)
    cut(obj, c)
    extrude(obj, 2, 1, 40.0)
    scene = bpy.context.scene
    vm = R.desc.look_at(tuple(c + np.array([-1.2, -3.5, 1.6])), tuple(c))
    pm = R.desc.perspective(0.7, 48 / 40, 0.1, 100.0)
    img = in_gpu_context(lambda dg: R.engine.draw_viewport_image(dg, vm, pm, 48, 40, coarse=False))
    save_png(img, tmp_out / "viewport.png")
    view = R.desc.View("", vm, pm, 48, 40)
    desc = R.snapshot.snapshot(None, bpy.context.evaluated_depsgraph_get(), views=[view])
    desc.settings = R.snapshot.render_settings(scene, viewport=True)
    assert "clip" in desc.volumes[0].effects
    compare_covered(fab, img, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label="viewport", view=view)
