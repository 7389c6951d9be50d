"""The public scripting API (addon/api.py, docs/scripting.md): import with the operator's scene set-up and the
NIfTI / NRRD modality guess, the TF from control points / a preset / a window in data units, modes and effects,
clipping planes, extrusion and growth with the index order checked, pick at a pixel of the scene camera (against
the reference's selection buffer), the cut's voxel classes (against a brute-force classification written here),
and a render to a file. Every bad call: a FabricaError naming the reason, nothing changed."""
import os

import bpy
import numpy as np
import pytest
from mathutils import Vector

from helpers import desc_from_scene, run_gen
from xs_helpers import cut, torso

GEN = os.path.join(os.path.dirname(__file__), "gen", "nifti_nrrd.py")


def API(fab):
    return fab.api


def _write(tmp_out, name, arr, kind, descr=""):
    src = tmp_out / f"{name}.npy"
    np.save(src, arr)
    return run_gen(GEN, tmp_out, src, kind, descr).strip()


@pytest.fixture
def scans(tmp_out):
    """A CT in HU (the torso phantom: -1000 .. 1200) and an MR-like scan (0 .. 800, and one with a z-scored
    range -3 .. 5) as NIfTI and NRRD written by nibabel / pynrrd; a CT-range scan whose header says MR."""
    from samples import phantoms
    hu, _lab, _aff, _meta = phantoms.torso(16)
    rng = np.random.default_rng(0)
    mr = (rng.random((12, 10, 16)) * 800).astype(np.float32)
    z = (rng.standard_normal((8, 8, 8)) * 1.5).clip(-3, 5).astype(np.float32)
    return {
        "ct_nii": (_write(tmp_out, "ct_nii", hu.astype(np.int16), "nifti"), "CT", "CT_SKIN_BONE"),
        "ct_nrrd": (_write(tmp_out, "ct_nrrd", hu.astype(np.int16), "nrrd"), "CT", "CT_SKIN_BONE"),
        "mr_nii": (_write(tmp_out, "mr_nii", mr, "nifti"), "MR", "MRI_T1_HEAD"),
        "mr_nrrd": (_write(tmp_out, "mr_nrrd", mr, "nrrd"), "MR", "MRI_T1_HEAD"),
        "z_nii": (_write(tmp_out, "z_nii", z, "nifti"), "MR", "MRI_T1_HEAD"),
        "said_mr": (_write(tmp_out, "said_mr", hu.astype(np.int16), "nifti", "T1 MR head"), "MR", "MRI_T1_HEAD"),
    }


def test_import_sets_up_the_scene_and_guesses_the_modality(fab, scans, tmp_out):
    """api.import_volume does what File > Import does: the Fabrica engine, a camera made and aimed at the
    volume's centre (it projects to the image centre); a NIfTI / NRRD without a modality gets CT from a HU
    range, else MR, and the preset to match; a modality in the header wins over the guess."""
    api = API(fab)
    for key, (path, modality, preset) in scans.items():
        bpy.ops.wm.read_homefile(use_empty=True)
        obj = api.import_volume(path, directory=str(tmp_out))
        scene = bpy.context.scene
        assert scene.render.engine == "FABRICA", key
        assert scene.camera is not None, key
        vd = obj.data
        assert (vd["fabrica_modality"], vd.fabrica.preset) == (modality, preset), key
        assert bool(vd.get("fabrica_modality_guessed", False)) == (key != "said_mr"), key
        if modality == "CT":
            assert vd["fabrica_units"] == "HU"
        corners = [obj.matrix_world @ Vector(c) for c in obj.bound_box]
        centre = sum(corners, Vector()) / 8
        view = api.camera_view()
        h = view.proj_matrix @ view.view_matrix @ np.array([*centre, 1.0])
        assert np.abs(h[:2] / h[3]).max() < 1e-5, key  # NDC (0, 0); the camera's matrices are float32
    # the operator (File > Import) sets the scene up the same way: the same camera
    cam_api = np.array(bpy.context.scene.camera.matrix_world)
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.ops.fabrica.import_volume(filepath=scans["said_mr"][0]) == {"FINISHED"}
    assert bpy.context.scene.render.engine == "FABRICA"
    assert np.allclose(np.array(bpy.context.scene.camera.matrix_world), cam_api, atol=1e-6)
    # without set-up: the scene stays as it was
    bpy.ops.wm.read_homefile(use_empty=True)
    api.import_volume(scans["mr_nii"][0], directory=str(tmp_out), setup_scene=False)
    assert bpy.context.scene.camera is None and bpy.context.scene.render.engine != "FABRICA"


def test_modality_guess_extremes(fab):
    """The guess's edges: the HU range's bounds, other formats and named modalities untouched."""
    g = fab.addon.importer.guess_modality
    assert g({"format": "nifti", "modality": "OT", "value_min": -1024, "value_max": 3071}) == ("CT", True)
    assert g({"format": "nrrd", "modality": "OT", "value_min": -3024, "value_max": 200}) == ("CT", True)
    assert g({"format": "nifti", "modality": "OT", "value_min": -499.9, "value_max": 2000}) == ("MR", True)
    assert g({"format": "nifti", "modality": "OT", "value_min": -1000, "value_max": 199.9}) == ("MR", True)
    assert g({"format": "nifti", "modality": "OT", "value_min": -5000, "value_max": 2000}) == ("MR", True)
    assert g({"format": "nifti", "modality": "OT", "value_min": 0, "value_max": 0}) == ("MR", True)
    assert g({"format": "npy", "modality": "OT", "value_min": -1000, "value_max": 2000}) == ("OT", False)
    assert g({"format": "nifti", "modality": "PT", "value_min": -1000, "value_max": 2000}) == ("PT", False)
    assert g({"format": "nifti", "modality": "LABEL", "value_min": 0, "value_max": 7}) == ("LABEL", False)


def _ramp(obj):
    return obj.data.materials[0].node_tree.nodes["Fabrica TF"].color_ramp


def test_transfer_function_from_points_preset_window(fab, tmp_out):
    """Control points in HU become ramp stops over the window; the renderer's LUT and window are those; stops
    are moved in place (each keeps its index, so a keyframed stop stays keyframed), also when the new positions
    pass the old ones; a preset resets ramp and window; bad input refused, nothing changed."""
    api = API(fab)
    obj, *_ = torso(fab, tmp_out)
    E = fab.addon.errors.FabricaError
    pts = [(-1000.0, (0, 0, 0, 0)), (100.0, (0.9, 0.3, 0.25, 0.0)), (250.0, (0.9, 0.35, 0.3, 0.4)),
           (1500.0, (1, 1, 1, 1))]
    tfd = api.set_transfer_function(obj, pts)
    assert tfd["window"] == pytest.approx((-1000.0, 1500.0))
    assert [p for p, _c in tfd["points"]] == pytest.approx([v for v, _c in pts], abs=1e-3)
    els = _ramp(obj).elements
    assert [e.position for e in els] == pytest.approx([0.0, 0.44, 0.5, 1.0], abs=1e-6)
    bpy.context.view_layer.update()
    it = [i for i in desc_from_scene(fab).volumes if i.name == obj.name][0]
    assert it.window == pytest.approx((-1000.0, 1500.0))
    want = fab.addon.tf.lut_from_stops([(p, c) for p, c in zip([0.0, 0.44, 0.5, 1.0], [c for _v, c in pts])])
    assert np.abs(np.asarray(it.lut) - want).max() < 2e-3
    # in place: the same 4 elements, moved right past each other
    first = [e.as_pointer() for e in els]
    api.set_transfer_function(obj, [(600.0, (1, 0, 0, 0.1)), (700.0, (0, 1, 0, 0.2)), (800.0, (0, 0, 1, 0.3)),
                                    (900.0, (1, 1, 1, 0.4))], window=(-1000.0, 1500.0))
    els = _ramp(obj).elements
    assert [e.as_pointer() for e in els] == first
    assert [e.position for e in els] == pytest.approx([0.64, 0.68, 0.72, 0.76], abs=1e-6)
    assert [tuple(e.color)[3] for e in els] == pytest.approx([0.1, 0.2, 0.3, 0.4])
    # and left again past each other
    api.set_transfer_function(obj, [(-900.0, (1, 0, 0, 0.1)), (-800.0, (0, 1, 0, 0.2)), (-700.0, (0, 0, 1, 0.3)),
                                    (650.0, (1, 1, 1, 0.4))], window=(-1000.0, 1500.0))
    assert [e.as_pointer() for e in _ramp(obj).elements] == first
    assert [e.position for e in _ramp(obj).elements] == pytest.approx([0.04, 0.08, 0.12, 0.66], abs=1e-6)
    before = api.transfer_function(obj)
    for bad, match in (([(5.0, (0, 0, 0, 0)), (1.0, (1, 1, 1, 1))], "ascend"),
                       ([(5.0, (0, 0, 0, 2.0))], "alpha"), ([(float("nan"), (0, 0, 0, 0))], "finite"),
                       ([], "at least one")):
        with pytest.raises(E, match=match):
            api.set_transfer_function(obj, bad)
    with pytest.raises(E, match="outside the window"):
        api.set_transfer_function(obj, [(-2000.0, (0, 0, 0, 0)), (0.0, (1, 1, 1, 1))], window=(-1000, 1000))
    with pytest.raises(E, match="lo < hi"):
        api.set_transfer_function(obj, window=(10, 10))
    with pytest.raises(E, match="unknown transfer-function preset"):
        api.set_transfer_function(obj, preset="NOPE")
    assert api.transfer_function(obj)["points"][:3] == before["points"][:3]
    api.set_transfer_function(obj, preset="CT_BONE")
    assert obj.data.fabrica.preset == "CT_BONE"
    assert api.transfer_function(obj)["window"] == pytest.approx((700 - 900, 700 + 900))
    api.set_transfer_function(obj, window=(0, 100), opacity=0.5)
    assert api.transfer_function(obj)["window"] == pytest.approx((0, 100)) and obj.data.fabrica.opacity_scale == 0.5


def test_modes_and_effects(fab, tmp_out):
    api = API(fab)
    obj, *_ = torso(fab, tmp_out)
    E = fab.addon.errors.FabricaError
    api.set_mode(obj, "MIP", mip_colormap=True)
    assert obj.data.fabrica.mode == "MIP" and obj.data.fabrica.mip_colormap
    with pytest.raises(E, match="unknown mode"):
        api.set_mode(obj, "XRAY")
    with pytest.raises(E, match="no setting 'colourmap'"):
        api.set_mode(obj, "DVR", colourmap=True)
    st = api.set_effect("finish", contour_width=3.0)
    assert st == bpy.context.scene.fabrica.finish and st.enabled and st.contour_width == 3.0
    st = api.set_effect("unsharp", obj)
    assert st.enabled and st == obj.data.fabrica.unsharp
    api.set_effect("unsharp", obj, enabled=False)
    assert not obj.data.fabrica.unsharp.enabled
    with pytest.raises(E, match="belongs to a volume"):
        api.set_effect("dsat")
    with pytest.raises(E, match="unknown effect 'meshdepth'"):
        api.set_effect("meshdepth")
    with pytest.raises(E, match="no setting 'widht'"):
        api.set_effect("finish", widht=2)
    with pytest.raises(E, match="is not accepted"):
        api.set_effect("finish", contour_width="wide")


def _find_section_pixel(fab, obj, on_section=True, label=None, voxel_ok=None, accept=None):
    """A pixel (x, y) whose reference pick is on a section (label ``label`` if given), away from edges, and the
    reference's pick there (the selection buffer of the full camera frame). ``accept(x, y, pick)``: a last test
    that may act (the first pixel it accepts is returned)."""
    X = fab.addon.effects.clip.pick
    desc = desc_from_scene(fab)
    it = [i for i in desc.volumes if i.name == obj.name][0]
    ex = {}
    fab.addon.render.reference.render_item(X.pick_item(it), desc.views[0], X.pick_settings(desc.settings), extras=ex)
    pos, lab = ex["out_sel_pos"], ex["out_sel_label"]
    H, W = lab.shape
    for y in range(3, H - 3):
        for x in range(3, W - 3):
            if lab[y, x] < 0 or (label is not None and int(lab[y, x]) != label):
                continue
            if not all(int(lab[y + dy, x + dx]) == int(lab[y, x]) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))):
                continue
            pk = X.pick_from_buffers(it, it.effects["clip"], pos, lab, x, y)
            if pk.on_section == on_section and (voxel_ok is None or voxel_ok(pk.voxel)):
                if accept is None or accept(x, y, pk):
                    return x, y, pk
    raise AssertionError("no such pixel")


def test_pick_at_a_camera_pixel_and_grow_from_it(fab, tmp_out):
    """api.pick(x, y) (scene camera, render resolution, row 0 at the bottom) = the reference selection buffer's
    pick at that pixel; its voxel (x, y, z) seeds api.grow, and the grown structure holds labels[z, y, x] of that
    voxel: the index order is what the API says. A seed in array order (z, y, x) that falls outside is refused
    with a note, never transposed."""
    api = API(fab)
    E = fab.addon.errors.FabricaError
    obj, c, hu, _lab, _aff = torso(fab, tmp_out, labels=False, n=24, w=36, h=36)
    cut(obj, c)
    nz, ny, nx = hu.shape
    assert len({nx, ny, nz}) > 1  # the torso's grid is not a cube: a transposed index is detectable
    # a pixel of the cut on bone (>= 500 HU: the spine or a rib) whose bone runs on into the cut-away side: growth
    # connects only through 0 < Pi <= d (docs/numerics.md), so a rib that ends at the plane grows nothing (refused,
    # nothing written) and the next pixel is tried; every pixel tried must pick what the reference picks
    grown = {}

    def pick_and_grow(x, y, want):
        got = api.pick(x, y)
        assert got.voxel == want.voxel and got.planes == want.planes and got.on_section
        # the host walk (background mode) in float64 against the reference's float32 buffer: its rounding only
        assert np.abs(got.position - want.position).max() < 1e-5
        n = len(obj.data.fabrica.clip.edits)
        try:
            grown["sid"] = api.grow(obj, got.voxel, 1, 20.0)
        except E as e:
            assert "nothing grew" in str(e) and len(obj.data.fabrica.clip.edits) == n
            return False
        grown["voxel"] = got.voxel
        return True

    _find_section_pixel(fab, obj, voxel_ok=lambda v: hu[v[2], v[1], v[0]] >= 500, accept=pick_and_grow)
    with pytest.raises(E, match="outside the view"):
        api.pick(36, 0)
    with pytest.raises(E, match="integers"):
        api.pick(1.5, 2)
    vi, sid = grown["voxel"], grown["sid"]
    it, _plain = fab.addon.effects.clip.scene.item_and_plain(obj)
    assert it.labels[vi[2], vi[1], vi[0]] == sid and np.count_nonzero(it.labels == sid) > 1
    # the index check on a grid whose x and z extents differ (20 x 12 x 8): (x, y, z) in range passes untouched,
    # the array order (z, y, x) of a voxel is refused with the note, malformed seeds too; nothing grew
    from helpers import add_volume
    box = add_volume(fab, np.zeros((8, 12, 20), np.float32), np.diag([1.0, 1.0, 2.5, 1.0]), tmp_out, name="box")
    assert api.check_index(box, (19, 11, 7)) == (19.0, 11.0, 7.0)
    with pytest.raises(E, match=r"lies outside 'box'.*0 <= z < 8.*array order \[z, y, x\]"):
        api.grow(box, (2, 3, 15), 1, 10.0)
    with pytest.raises(E, match=r"lies outside 'box'") as ei:
        api.grow(box, (2, 3, 25), 1, 10.0)
    assert "array order" not in str(ei.value)  # its reverse is outside too: no note
    n_edits = len(obj.data.fabrica.clip.edits)
    for bad in ((1, 2), (1, 2, float("inf")), "abc"):
        with pytest.raises(E, match="three"):
            api.grow(obj, bad, 1, 10.0)
    assert len(obj.data.fabrica.clip.edits) == n_edits


def _brute_regions(obj, hu_shape, aff, labels, extr):
    """Every voxel centre's class from the planes' world matrices, the object's matrix and the scan affine:
    Pi = signed distance in the scan's mm; kept where some Pi <= 0; else extruded by slot j where the voxel's
    label S has an extrusion from j with Pi_j <= distance; else cut away."""
    nz, ny, nx = hu_shape
    k, j, i = np.mgrid[:nz, :ny, :nx]
    p = np.stack([i, j, k, np.ones_like(i)], -1).reshape(-1, 4).astype(np.float64)
    mm = p @ np.asarray(aff, np.float64).T                       # index -> scan mm
    W = np.array(obj.matrix_world, np.float64)                    # scan mm -> world (the import's scale)
    st = obj.data.fabrica.clip
    dist = {}
    for slot in (1, 2):
        emp = getattr(st, f"plane_{slot}")
        if emp is None:
            continue
        M = np.array(emp.matrix_world, np.float64)
        n_w = M[:3, 2] / np.linalg.norm(M[:3, 2])
        c_w = M[:3, 3]
        wpos = mm @ W.T
        # the distance in mm: the world distance divided by the (uniform) scale of the object
        dist[slot] = ((wpos[:, :3] - c_w) @ n_w) / np.cbrt(abs(np.linalg.det(W[:3, :3])))
    lab = labels.reshape(-1)
    kept = np.zeros(len(lab), bool)
    for d in dist.values():
        kept |= d <= 0
    state = np.full(len(lab), 4, np.uint8)
    ext = np.zeros(len(lab), np.uint8)
    for (s, slot), dmax in extr.items():
        ext |= ((lab == s) & (dist[slot] <= dmax)).astype(np.uint8) << (slot - 1)
    state = np.where(ext > 0, ext, state)
    state = np.where(kept, 0, state)
    margin = np.min([np.abs(d) for d in dist.values()], axis=0)
    for (s, slot), dmax in extr.items():
        margin = np.minimum(margin, np.where(lab == s, np.abs(dist[slot] - dmax), np.inf))
    return state.reshape(hu_shape), margin.reshape(hu_shape)


def test_cut_regions_against_brute_force(fab, tmp_out):
    """The voxels a cut keeps / extrudes / cuts away (api.cut_regions, the clip effect's reference per voxel
    centre) = a brute-force classification from the planes' world matrices, with one plane and with two
    (the overlap: extruded by both), on the anisotropic torso; voxels within 1e-6 mm of a boundary excluded."""
    api = API(fab)
    obj, c, hu, lab, aff = torso(fab, tmp_out, n=24)
    p1 = api.add_clipping_plane(obj, normal=(-0.5, -1.0, 0.1))
    E = fab.addon.errors.FabricaError
    with pytest.raises(E, match="not in the label volume"):
        api.extrude(obj, 99, 1, 10.0)
    api.extrude(obj, 2, 1, 30.0)
    api.extrude(obj, 5, p1, 12.5)
    r = api.cut_regions(obj)
    want, margin = _brute_regions(obj, hu.shape, aff, lab.astype(np.int64), {(2, 1): 30.0, (5, 1): 12.5})
    ok = margin > 1e-6
    assert r.state.shape == hu.shape and ok.mean() > 0.99
    assert np.array_equal(r.state[ok], want[ok])
    cnt = r.counts()
    assert cnt["kept"] > 0 and cnt["extruded"] > 0 and cnt["cut_away"] > 0
    assert np.array_equal(r.extruded_by(1), r.extruded)
    assert set(np.unique(lab[r.extruded])) <= {2, 5}
    api.add_clipping_plane(obj, normal=(0.3, 1.0, -0.2), point=tuple(Vector(c) + Vector((0.05, 0.05, 0.0))))
    api.extrude(obj, 2, 2, 40.0)
    r2 = api.cut_regions(obj)
    want2, margin2 = _brute_regions(obj, hu.shape, aff, lab.astype(np.int64),
                                    {(2, 1): 30.0, (5, 1): 12.5, (2, 2): 40.0})
    ok = margin2 > 1e-6
    assert np.array_equal(r2.state[ok], want2[ok])
    assert np.count_nonzero(r2.state == 3) > 0 and np.count_nonzero(r2.extruded_by(2)) > 0
    with pytest.raises(E, match="two clipping planes already"):
        api.add_clipping_plane(obj, normal=(0, 0, 1))
    with pytest.raises(E, match="slots are 1 and 2"):
        r2.extruded_by(3)


def test_render_to_a_file(fab, tmp_out):
    """api.render writes the still where it says (the '#'s become the frame) and the animation's frames."""
    api = API(fab)
    obj, *_ = torso(fab, tmp_out, n=16, w=16, h=16)
    scene = bpy.context.scene
    scene.render.image_settings.file_format = "PNG"
    p = api.render(str(tmp_out / "still_##.png"), frame=3)
    assert p == str(tmp_out / "still_03.png") and os.path.getsize(p) > 0
    scene.frame_start, scene.frame_end = 1, 2
    ps = api.render(str(tmp_out / "anim_"), animation=True)
    assert ps == [str(tmp_out / "anim_0001.png"), str(tmp_out / "anim_0002.png")]
    assert all(os.path.getsize(q) > 0 for q in ps)
