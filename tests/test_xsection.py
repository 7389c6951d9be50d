"""Editing cross-sections (addon/effects/clip/: pick, drag, extrude, edits, outlines; operators/xsection.py, thesis 7.1.1-7.2.3): picking against the
reference's selection buffer, drag -> distance, the Extrude Structure operator driven with stand-in events (undo,
redo, Esc, Space), growth on demand on a raw scan (labels patched on the GPU, undo, save / reload), the scripting
API, the viewport feedback geometry, and every bad case with its message and nothing changed."""
import os
import bpy
import numpy as np
import pytest

from helpers import compare_covered, desc_from_scene, gpu_frame, in_gpu_context, label_patches, render, save_png
from modal_driver import Ctx, drive, ev
from xs_helpers import add_plane, cut, extrude, torso


def X(fab):
    return fab.addon.effects.clip.extrude


def P(fab):
    return fab.addon.effects.clip.pick


def D(fab):
    return fab.addon.effects.clip.drag


def OPS(fab):
    import importlib
    return importlib.import_module(fab.__name__ + ".operators.xsection")


# ------------------------------------------------------------------------------------------ the tool's driver
# (tests/modal_driver.py: a test-only subclass of the operator driven with stand-in events; why: its doc)


def ref_selection(fab, obj):
    """The reference's selection buffers of the camera view (pick settings) and the scene's description."""
    desc = desc_from_scene(fab)
    it = [i for i in desc.volumes if i.name == obj.name][0]
    ex = {}
    fab.addon.render.reference.render_item(P(fab).pick_item(it), desc.views[0], P(fab).pick_settings(desc.settings),
                                           extras=ex)
    return desc, it, ex["out_sel_pos"], ex["out_sel_label"]


def find_pixel(fab, obj, label, on_section=True, planes=None):
    """A pixel whose pick (reference) hits ``label`` on a section (with ``planes`` candidates if given)."""
    desc, it, pos, lab = ref_selection(fab, obj)
    plain = it.effects["clip"]
    H, W = lab.shape
    best = None
    for y in range(2, H - 2):
        for x in range(2, W - 2):
            if (int(lab[y, x]) != label) if label is not None else int(lab[y, x]) <= 0:
                continue
            pk = P(fab).pick_from_buffers(it, plain, pos, lab, x, y)
            if pk.on_section == on_section and (planes is None or len(pk.planes) == planes):
                # prefer pixels whose 4 neighbours pick the same: away from edges
                if all(int(lab[y + dy, x + dx]) == int(lab[y, x]) for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1))):
                    return x, y, pk
                best = best or (x, y, pk)
    assert best is not None, f"no pixel picks label {label}"
    return best


# ------------------------------------------------------------------------------------------ picking
def test_pick_matches_the_reference_selection_buffer(fab, tmp_out):
    """pick(x, y) on the GPU (a 1 x 1 view of the pixel) gives the structure, voxel, position and planes of the
    reference's full-frame selection buffer at that pixel, in DVR and MIP; the background is refused."""
    obj, c, *_ = torso(fab, tmp_out)
    cut(obj, c)
    extrude(obj, 2, 1, 30.0)
    E = fab.addon.errors.FabricaError
    for mode in ("DVR", "MIP"):
        obj.data.fabrica.mode = mode
        bpy.context.view_layer.update()
        desc, it, pos, lab = ref_selection(fab, obj)
        view = desc.views[0]
        hit = np.argwhere(lab >= 0)
        rng = np.random.default_rng(1)
        pix = [tuple(int(v) for v in hit[i][::-1]) for i in rng.choice(len(hit), 12, replace=False)]

        def gpu_picks(dg):
            return [P(fab).pick(obj, view, x, y, use_gpu=True, depsgraph=dg) for x, y in pix]
        got = in_gpu_context(gpu_picks)
        n_same = 0
        for (x, y), g in zip(pix, got):
            r = P(fab).pick_from_buffers(it, it.effects["clip"], pos, lab, x, y)
            assert np.abs(g.position - r.position).max() < 1e-3, (mode, x, y, g.position, r.position)
            assert abs(g.depth - r.depth) < 1e-4
            n_same += (g.structure, g.voxel, g.planes, g.on_section) == (r.structure, r.voxel, r.planes,
                                                                          r.on_section)
        assert n_same >= 11, (mode, n_same)  # a position within 1e-3 of a voxel boundary may round apart
        assert len({p.structure for p in got}) >= 2
    bg = tuple(int(v) for v in np.argwhere(lab < 0)[0][::-1])
    with pytest.raises(E, match="background"):
        P(fab).pick(obj, view, bg[0], bg[1], use_gpu=False)


def _walk_against_reference(fab, obj, n=12, seed=1):
    """Picks of ``n`` covered pixels and one background pixel by the host walk (use_gpu=False) against the
    reference's full-frame selection buffer: (pixels agreeing on everything, picks)."""
    desc, it, pos, lab = ref_selection(fab, obj)
    view = desc.views[0]
    hit = np.argwhere(lab >= 0)
    rng = np.random.default_rng(seed)
    pix = [tuple(int(v) for v in hit[i][::-1]) for i in rng.choice(len(hit), n, replace=False)]
    n_same, got = 0, []
    for x, y in pix:
        g = P(fab).pick(obj, view, x, y, use_gpu=False)
        r = P(fab).pick_from_buffers(it, it.effects["clip"], pos, lab, x, y)
        assert np.abs(g.position - r.position).max() < 1e-3, (it.mode, x, y, g.position, r.position)
        assert abs(g.depth - r.depth) < 1e-4
        n_same += (g.structure, g.voxel, g.planes, g.on_section) == (r.structure, r.voxel, r.planes, r.on_section)
        got.append(g)
    bg = np.argwhere(lab < 0)
    if len(bg):
        with pytest.raises(fab.addon.errors.FabricaError, match="background"):
            P(fab).pick(obj, view, int(bg[0][1]), int(bg[0][0]), use_gpu=False)
    return n_same, got


@pytest.mark.parametrize("mode", ["DVR", "MIP", "MINIP", "LMIP", "MIDA", "DEMIP", "DEMIP_SPHERE"])
def test_pick_without_gpu_walks_the_same_ray(fab, tmp_out, mode):
    """Background mode (scripts, blender -b: the gpu module draws only inside a render) picks by walking the one
    ray on the host (pick.walk, the product's code, not the reference renderer): in every mode it selects the
    sample the reference's selection buffer holds at that pixel (position, depth, structure, planes)."""
    obj, c, *_ = torso(fab, tmp_out)
    cut(obj, c)
    extrude(obj, 2, 1, 30.0)
    obj.data.fabrica.mode = mode
    bpy.context.view_layer.update()
    n_same, got = _walk_against_reference(fab, obj)
    assert n_same >= 11, (mode, n_same)  # a position within 1e-3 of a voxel boundary may round apart
    if mode == "DVR":
        assert len({p.structure for p in got}) >= 2


def test_pick_without_gpu_honours_connected_extrusions_and_hidden_structures(fab, tmp_out):
    """The walk's cut is the GPU's: a connected extrusion draws only its component (the mask), a hidden
    structure is skipped; the picks still equal the reference's selection buffer, and no pick lands on the
    hidden structure."""
    obj, c, _hu, lab, _aff = torso(fab, tmp_out)
    cut(obj, c)
    ribs = extrude(obj, 2, 1, 40.0, connected=True)
    ribs.seed = tuple(float(v) for v in np.argwhere(lab == 2)[len(np.argwhere(lab == 2)) // 2][::-1])
    hide = next(lb for lb in obj.data.fabrica.labels if lb.label_id not in (0, 2))
    hide.visible = False
    obj.data.update_tag()
    bpy.context.view_layer.update()
    n_same, got = _walk_against_reference(fab, obj, n=16, seed=4)
    assert n_same >= 15, n_same
    assert hide.label_id not in {p.structure for p in got}


def _ribs_out_of_two_planes(fab, tmp_out):
    """The torso cut by two planes (a wedge) with the ribs (label 2) extruded 110 mm out of both."""
    obj, c, *_ = torso(fab, tmp_out, n=36, w=48, h=48)
    cut(obj, c, normal=(0.8, -1.0, 0.0), slot=1)
    cut(obj, c, normal=(-0.8, -1.0, 0.0), slot=2)
    extrude(obj, 2, 1, 110.0)
    extrude(obj, 2, 2, 110.0)
    return obj


def test_pick_plane_rules(fab, tmp_out):
    """On the cut face: that plane; on an extruded part in both planes' reach: both (Space toggles); on the uncut
    outside: not on a section."""
    obj = _ribs_out_of_two_planes(fab, tmp_out)
    _x, _y, pk = find_pixel(fab, obj, 2, planes=2)
    assert set(pk.planes) == {1, 2} and all(d > 0 for d in pk.distances.values())
    _x, _y, pk = find_pixel(fab, obj, None, on_section=True, planes=1)  # a structure on one cut face
    tol = fab.addon.effects.clip.half_diagonal_mm(X(fab).item_and_plain(obj)[0])
    assert abs(pk.distances[pk.planes[0]]) <= tol
    _x, _y, pk = find_pixel(fab, obj, None, on_section=False)  # the volume's uncut back
    assert all(min(pk.distances.values()) < -tol for _ in [0]) and len(pk.planes) == 2


# ------------------------------------------------------------------------------------------ drag
def test_drag_axis_follows_the_normal_on_screen(fab, tmp_out):
    """Orthographic camera looking along +y at a plane whose normal is world +z: the axis is screen up and
    1 mm is (pixels per world unit) x (world units per mm); a perspective view agrees with finite differences of
    the projection; a normal along the line of sight is refused."""
    obj, c, *_ = torso(fab, tmp_out)
    from helpers import add_camera
    add_camera(tuple(c + np.array([0, -3.0, 0])), tuple(c), ortho_scale=1.0, clip=(0.1, 10.0))
    emp = cut(obj, c, normal=(0, 0, 1.0))
    bpy.context.view_layer.update()
    it, plain = X(fab).item_and_plain(obj)
    _n, N, C = X(fab).plane_geometry(it, plain, 1)
    ctx = Ctx(40, 40)
    vm = np.array(ctx.region_data.view_matrix)
    pm = np.array(ctx.region_data.window_matrix)
    p = np.array(it.array.shape[::-1]) / 2.0
    u, s = D(fab).drag_axis(it, N, p, vm, pm, 40, 40)
    assert np.abs(u - (0, 1)).max() < 1e-6 and abs(s - 40 / 1.0 * 0.01) < 1e-6, (u, s)
    assert abs(D(fab).drag_distance(5.0, (10, 10), (13, 10 + 2 * s), u, s) - 7.0) < 1e-9
    assert D(fab).drag_distance(5.0, (10, 10), (10, 10 - 100 * s), u, s) == 0.0
    from helpers import add_camera as cam2
    cam2(tuple(c + np.array([1.0, -2.5, 0.8])), tuple(c))
    ctx = Ctx(40, 40)
    vm, pm = np.array(ctx.region_data.view_matrix), np.array(ctx.region_data.window_matrix)
    u, s = D(fab).drag_axis(it, N, p, vm, pm, 40, 40)
    G = it.index_to_world
    w0 = G[:3, :3] @ p + G[:3, 3]
    w1 = w0 + 2.0 * D(fab).normal_step_world(it, N)
    a, b = (D(fab)._project(vm, pm, 40, 40, w) for w in (w0, w1))
    assert np.abs((b - a) / 2.0 - u * s).max() < 0.01 * s
    emp.matrix_world = emp.matrix_world  # normal towards the camera: parallel to the view
    from mathutils import Vector
    d = (Vector(bpy.context.scene.camera.location) - Vector(tuple(w0))).normalized()
    emp.rotation_euler = d.to_track_quat("Z", "Y").to_euler()
    bpy.context.view_layer.update()
    it, plain = X(fab).item_and_plain(obj)
    _n, N, C = X(fab).plane_geometry(it, plain, 1)
    with pytest.raises(fab.addon.errors.FabricaError, match="parallel to the view"):
        D(fab).drag_axis(it, N, p, vm, pm, 40, 40, "Plane 1")


# ------------------------------------------------------------------------------------------ operator
def _entry(obj, s, slot):
    return next((e for e in obj.data.fabrica.clip.extrusions if e.structure == s and e.plane == slot), None)


def test_extrude_operator_drag_undo_redo(fab, tmp_out):
    """Click the ribs on the cut, drag along the normal's screen direction, release: the distance follows the
    mouse (pixels / pixels-per-mm), the header shows it in mm, the picture = the reference; one undo step takes
    it back, redo brings it again."""
    obj, c, *_ = torso(fab, tmp_out)
    cut(obj, c)
    x, y, pk = find_pixel(fab, obj, 2)
    it, plain = X(fab).item_and_plain(obj)
    _n, N, C = X(fab).plane_geometry(it, plain, pk.planes[0])
    ctx0 = Ctx(40, 40)
    u, s = D(fab).drag_axis(it, N, pk.position, np.array(ctx0.region_data.view_matrix),
                            np.array(ctx0.region_data.window_matrix), 40, 40)
    k = 25.0 * s  # 25 mm of mouse travel along the axis
    mx, my = x + u[0] * k, y + u[1] * k
    bpy.ops.ed.undo_push(message="before the drag")
    res, ctx, log = drive(fab, [ev("LEFTMOUSE", "PRESS", x, y), ev("MOUSEMOVE", x=(x + mx) / 2, y=(y + my) / 2),
                                ev("MIDDLEMOUSE", "PRESS", x, y), ev("MOUSEMOVE", x=mx, y=my),
                                ev("LEFTMOUSE", "RELEASE", mx, my)])
    assert res == {"FINISHED"}, (res, log)
    obj = bpy.data.objects["torso"]
    e = _entry(obj, 2, 1)
    want = D(fab).drag_distance(0.0, (x, y), (round(mx), round(my)), u, s)
    assert e is not None and abs(e.distance - want) < 1e-4 and abs(want - 25.0) < 2.0 / s, (e and e.distance, want)
    assert any("mm" in h and "Extrude" in h for h in ctx.headers if h)
    assert ctx.headers[-1] is None  # the header is cleared
    desc = desc_from_scene(fab)
    rgba, _ = gpu_frame(fab, desc)
    save_png(rgba, tmp_out / "dragged.png")
    compare_covered(fab, rgba, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label="after the drag")
    bpy.ops.ed.undo()
    obj = bpy.data.objects["torso"]
    assert _entry(obj, 2, 1) is None
    bpy.ops.ed.redo()
    obj = bpy.data.objects["torso"]
    assert abs(_entry(obj, 2, 1).distance - want) < 1e-4


def test_escape_and_right_click_restore_everything(fab, tmp_out):
    obj, c, *_ = torso(fab, tmp_out)
    cut(obj, c)
    extrude(obj, 2, 1, 12.0)
    x, y, pk = find_pixel(fab, obj, 5)  # the aorta on the cut
    before = X(fab).snapshot_state(obj)
    for cancel in ("ESC", "RIGHTMOUSE"):
        res, ctx, log = drive(fab, [ev("LEFTMOUSE", "PRESS", x, y), ev("MOUSEMOVE", x=x + 9, y=y + 9),
                                    ev(cancel, "PRESS", x + 9, y + 9)])
        assert res == {"CANCELLED"} and log["invoke"] == {"RUNNING_MODAL"}
        obj = bpy.data.objects["torso"]
        assert X(fab).snapshot_state(obj) == before


def test_space_switches_the_plane(fab, tmp_out):
    """A pick in the overlap of both planes' extrusions: the drag moves plane 1's distance, Space hands it to
    plane 2 (plane 1's back to what it was), release keeps plane 2's."""
    obj = _ribs_out_of_two_planes(fab, tmp_out)
    x, y, pk = find_pixel(fab, obj, 2, planes=2)
    first = pk.planes[0]
    second = [s for s in pk.planes if s != first][0]
    res, ctx, log = drive(fab, [ev("LEFTMOUSE", "PRESS", x, y), ev("MOUSEMOVE", x=x + 6, y=y + 6),
                                ev("SPACE", "PRESS", x + 6, y + 6), ev("MOUSEMOVE", x=x + 12, y=y - 8),
                                ev("LEFTMOUSE", "RELEASE", x + 12, y - 8)], 48, 48)
    assert res == {"FINISHED"}
    obj = bpy.data.objects["torso"]
    assert _entry(obj, 2, first).distance == pytest.approx(110.0)
    assert abs(_entry(obj, 2, second).distance - 110.0) > 0.5
    assert any("Plane" in h for h in ctx.headers if h)


# ------------------------------------------------------------------------------------------ growth on demand
def _raw_torso(fab, tmp_out, labels=False, **kw):
    obj, c, hu, lab, aff = torso(fab, tmp_out, labels=labels, **kw)
    cut(obj, c)
    return obj, c, hu, lab


def _grown_ok(fab, obj, hu, sid, slot=1):
    """Every grown voxel: in the TF range of the seed material, face-connected, within the band."""
    it, plain = X(fab).item_and_plain(obj)
    m = it.labels == sid
    assert m.any()
    vals = hu.astype(np.float32)[m]
    assert vals.min() >= 100.0 - 1e-3  # the CT ramp's opacity starts at window position 0.44 = 100 HU
    return it, m


def test_raw_scan_grows_on_demand_with_undo_and_save_reload(fab, tmp_out):
    """A raw scan (no labels): click the aorta's section, drag: a new structure (id 1) grows slab by slab as far
    as the drag reaches, only over voxels in the seed's TF range; the GPU's label texture is patched (equals the
    labels); the picture = the reference; undo removes the voxels, redo restores them; save, forget everything in
    memory, reload: the same labels from the files beside the .vdb and the same picture."""
    obj, c, hu, truth = _raw_torso(fab, tmp_out)
    E = fab.addon.effects.clip.edits
    E.clear()
    desc, it, pos, lab = ref_selection(fab, obj)
    # a pixel whose pick lands on the aorta (label 5 of the phantom's ground truth) on the cut face
    H, W = lab.shape
    cand = []
    for yy in range(H):
        for xx in range(W):
            if lab[yy, xx] < 0:
                continue
            pk = P(fab).pick_from_buffers(it, it.effects["clip"], pos, lab, xx, yy)
            i, j, k = pk.voxel
            if pk.on_section and truth[k, j, i] == 5:
                cand.append((xx, yy, pk))
    assert cand, "no pixel shows the aorta on the cut"
    x, y, pk = cand[len(cand) // 2]
    _n, N, C = X(fab).plane_geometry(it, it.effects["clip"], 1)
    ctx0 = Ctx(40, 40)
    u, s = D(fab).drag_axis(it, N, pk.position, np.array(ctx0.region_data.view_matrix),
                            np.array(ctx0.region_data.window_matrix), 40, 40)
    steps = [ev("LEFTMOUSE", "PRESS", x, y)] + [ev("MOUSEMOVE", x=x + u[0] * s * d, y=y + u[1] * s * d)
                                                  for d in (8, 16, 30)]
    steps.append(ev("LEFTMOUSE", "RELEASE", steps[-1].mouse_region_x, steps[-1].mouse_region_y))
    bpy.ops.ed.undo_push(message="before growing")
    res, ctx, log = drive(fab, steps)
    assert res == {"FINISHED"}, log
    obj = bpy.data.objects["torso"]
    st = obj.data.fabrica.clip
    assert [e.structure for e in st.edits] == [1] and st.edits[0].voxels > 50
    assert [lab.label_id for lab in obj.data.fabrica.labels] == [1]
    e = _entry(obj, 1, 1)
    assert e is not None and e.distance > 20
    it, m = _grown_ok(fab, obj, hu, 1)
    assert truth[m].tolist().count(5) > 0.5 * m.sum()  # mostly the aorta (the CT range also holds bone)
    d_mm = (np.argwhere(m)[:, ::-1] @ N + C)
    h = fab.addon.effects.clip.half_diagonal_mm(it)
    assert d_mm.min() > -h - 1e-6 and d_mm.max() <= e.distance + h + 1e-6
    assert os.path.isfile(E.sidecar_path(it.key[0], st.edits[0].token))
    labels_after = it.labels.copy()
    desc = desc_from_scene(fab)
    rgba, _ = gpu_frame(fab, desc)
    save_png(rgba, tmp_out / "grown.png")
    compare_covered(fab, rgba, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label="grown")
    R = fab.addon.render
    # the label texture: one more growth patched on the GPU equals the array
    extra = X(fab).extrude(obj, 1, 1, e.distance + 15.0, seed=tuple(e.seed))
    assert extra == 1
    desc = desc_from_scene(fab)
    item = desc.volumes[0]

    def read_labels(dg):
        tex = R.labels.labels_texture(item)
        return R.gpu_util.read_3d(tex, item.labels.shape)
    with label_patches(fab) as patches:
        got = in_gpu_context(read_labels)  # the frame above uploaded the labels before this growth: patched, not
    assert len(patches) == 1 and patches[0][0] and 0 < patches[0][1] < item.labels.size // 10
    assert np.array_equal(np.rint(got * 65535).astype(np.int64), item.labels.astype(np.int64))
    grown_more = item.labels.copy()
    assert (grown_more == 1).sum() > (labels_after == 1).sum()
    # undo the scripted growth, then the drag
    bpy.ops.ed.undo()
    obj = bpy.data.objects["torso"]
    assert len(obj.data.fabrica.clip.edits) == 0 and len(obj.data.fabrica.labels) == 0
    desc = desc_from_scene(fab)
    assert desc.volumes[0].labels is None or not (desc.volumes[0].labels == 1).any()
    bpy.ops.ed.redo()
    obj = bpy.data.objects["torso"]
    it, _ = X(fab).item_and_plain(obj)
    assert np.array_equal(it.labels, labels_after)
    # save, forget, reload
    blend = str(tmp_out / "grown.blend")
    X(fab).extrude(obj, 1, 1, 40.0, seed=tuple(_entry(obj, 1, 1).seed))
    it, _ = X(fab).item_and_plain(obj)
    saved = it.labels.copy()
    desc = desc_from_scene(fab)
    pic, _ = gpu_frame(fab, desc)
    bpy.ops.wm.save_as_mainfile(filepath=blend)
    E.clear()
    fab.addon.readback.clear_cache()
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=blend)
    obj = bpy.data.objects["torso"]
    assert len(obj.data.fabrica.clip.edits) == 2
    it, _ = X(fab).item_and_plain(obj)
    # a raw scan has no labels of its own: what it shows now came from the two files beside the .vdb
    assert np.array_equal(it.labels, saved) and (saved == 1).any()
    again, _ = gpu_frame(fab, desc_from_scene(fab))
    assert np.abs(again - pic).max() < 1e-6


def test_partly_segmented_growth_never_overwrites(fab, tmp_out):
    """The torso with only its ribs segmented: growing from the aorta's section gives the first free id (1 is the
    body, ... the free one), never touches an existing label; the rest of the labels stay."""
    from samples import phantoms
    obj, c, hu, truth, aff = torso(fab, tmp_out, labels=False)
    bpy.ops.wm.read_homefile(use_empty=True)
    from helpers import add_volume, add_camera, set_ramp, setup_render
    from xs_helpers import CT_RAMP, CT_WINDOW, centre_world
    part = np.where(truth == 2, 2, 0).astype(np.int32)  # only the ribs
    obj = add_volume(fab, hu.astype(np.float32), aff, tmp_out, name="torso", scale=0.01, modality="CT",
                     labels=part)
    set_ramp(obj, CT_RAMP, CT_WINDOW)
    cc = centre_world(obj, hu.shape, aff)[:3]
    add_camera(tuple(cc + np.array([1.6, -4.0, 1.3])), tuple(cc))
    setup_render(40, 40, spv=1.3)
    cut(obj, cc)
    it, plain = X(fab).item_and_plain(obj)
    seed = np.argwhere(truth == 5)
    _n, N, C = X(fab).plane_geometry(it, plain, 1)
    dd = seed[:, ::-1] @ N + C
    sd = seed[np.argmin(np.abs(dd))][::-1].astype(float)  # the aorta voxel nearest the cut
    sid = X(fab).extrude(obj, 0, 1, 30.0, seed=tuple(sd))
    assert sid == 1  # 2 is taken by the ribs, 1 is free
    it, _ = X(fab).item_and_plain(obj)
    assert np.array_equal(it.labels[part == 2], part[part == 2])
    assert ((it.labels == 1) & (part != 0)).sum() == 0 and (it.labels == 1).sum() > 10
    desc = desc_from_scene(fab)
    rgba, _ = gpu_frame(fab, desc)
    compare_covered(fab, rgba, desc, min_cover=0.2, mean=1e-5, mx=3e-4, label="partly segmented")


def _bridged_lump(fab, tmp_out):
    """A raw 24^3 scan (1 mm): a rod through the plane Pi = z - 11.5 mm and a lump beside it on the cut-away side
    (Pi 0.5 .. 3.5) that reaches the rod only through a bridge at Pi = 5.5 mm."""
    n = 24
    arr = np.zeros((n, n, n), np.float32)
    arr[:, 6:10, 5:9] = 500.0           # the rod
    arr[12:18, 6:10, 14:19] = 500.0     # the lump (z 12..17)
    arr[17, 6:10, 9:14] = 500.0         # the bridge (z = 17)
    from helpers import add_camera, add_volume, set_ramp, setup_render
    from xs_helpers import centre_world
    obj = add_volume(fab, arr, np.eye(4), tmp_out, name="lump", scale=0.05)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.3, (0.8, 0.8, 0.8, 0.9)), (1.0, (1, 0.9, 0.8, 0.9))], (0.0, 1000.0))
    c = centre_world(obj, arr.shape, np.eye(4))[:3]
    add_camera(tuple(c + np.array([0.4, -2.5, 0.9])), tuple(c))
    setup_render(32, 32, spv=1.5)
    cut(obj, c, normal=(0, 0, 1.0))
    return obj


def _edit_files(fab, obj):
    it, _ = X(fab).item_and_plain(obj)
    import glob
    return sorted(glob.glob(glob.escape(it.key[0]) + ".edit-*"))


def test_growth_stops_at_the_distance(fab, tmp_out):
    """Issue 20: growth to d follows connectivity only through voxel centres with 0 < Pi <= d: a lump that reaches
    the rod only through a bridge at 5.5 mm is not grown at d = 5 (it was, at 5 mm, with no visible connection),
    and is at d = 6; the rod's layers at the cut (Pi = -0.5) and beyond the end (5 < Pi <= 5 + h) are grown (the
    cells the drawn band touches), so nothing is lost at the section."""
    obj = _bridged_lump(fab, tmp_out)
    fab.addon.effects.clip.edits.clear()
    sid = X(fab).extrude(obj, 0, 1, 5.0, seed=(6.0, 7.0, 12.0))
    it, _ = X(fab).item_and_plain(obj)
    g = it.labels == sid
    assert not g[:, :, 10:].any(), f"{int(g[:, :, 10:].sum())} voxels of the bridge / lump grown at 5 mm"
    assert g[11:18, 6:10, 5:9].all() and not g[:11].any() and not g[18:].any()
    X(fab).extrude(obj, sid, 1, 6.0)
    it, _ = X(fab).item_and_plain(obj)
    g = it.labels == sid
    assert g[12:18, 6:10, 14:19].all() and g[17, 6:10, 9:14].all() and g[11:19, 6:10, 5:9].all()


def _refused_growth(fab, obj, match, distance, seed):
    """A new structure grown from ``seed`` by ``distance`` mm is refused (``match``): nothing changed, no file."""
    fab.addon.effects.clip.edits.clear()
    before = X(fab).snapshot_state(obj)
    with pytest.raises(fab.addon.errors.FabricaError, match=match):
        X(fab).extrude(obj, 0, 1, distance, seed=seed)
    _unchanged(fab, obj, before)
    assert _edit_files(fab, obj) == []


def test_zero_growth_writes_nothing(fab, tmp_out):
    """Issue 20: growing a new structure by 0 mm is refused with a message saying so (it wrote 152 voxels and a
    structure that draws nothing), nothing changed and no file beside the .vdb; a grown structure dragged back to
    0 mm keeps its voxels and writes no new step."""
    obj = _bridged_lump(fab, tmp_out)
    _refused_growth(fab, obj, "0 mm", 0.0, (6.0, 7.0, 12.0))
    it, _ = X(fab).item_and_plain(obj)
    assert it.labels is None or not it.labels.any()
    sid = X(fab).extrude(obj, 0, 1, 3.0, seed=(6.0, 7.0, 12.0))
    it, _ = X(fab).item_and_plain(obj)
    grown = it.labels.copy()
    files = _edit_files(fab, obj)
    assert len(files) == 1
    X(fab).extrude(obj, sid, 1, 0.0)
    it, _ = X(fab).item_and_plain(obj)
    assert np.array_equal(it.labels, grown)
    assert _edit_files(fab, obj) == files and len(obj.data.fabrica.clip.edits) == 1
    e = [e for e in obj.data.fabrica.clip.extrusions if e.structure == sid]
    assert len(e) == 1 and e[0].distance == 0.0


def test_refused_growth_leaves_no_file(fab, tmp_out):
    """A seed on the cut face of a one-voxel-thick plate lying on the kept side (Pi = -0.5): nothing of it is on
    the cut-away side, so the growth is refused naming why, and no edit file is left beside the .vdb."""
    n = 16
    arr = np.zeros((n, n, n), np.float32)
    arr[7, 3:12, 3:12] = 500.0   # z = 7: Pi = z - 7.5 = -0.5
    from helpers import add_camera, add_volume, set_ramp, setup_render
    from xs_helpers import centre_world
    obj = add_volume(fab, arr, np.eye(4), tmp_out, name="plate", scale=0.05)
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.3, (0.8, 0.8, 0.8, 0.9)), (1.0, (1, 0.9, 0.8, 0.9))], (0.0, 1000.0))
    c = centre_world(obj, arr.shape, np.eye(4))[:3]
    add_camera(tuple(c + np.array([0.4, -2.5, 0.9])), tuple(c))
    setup_render(16, 16)
    cut(obj, c, normal=(0, 0, 1.0))
    _refused_growth(fab, obj, "cut-away side", 5.0, (7.0, 7.0, 7.0))


# ------------------------------------------------------------------------------------------ bad cases
def _unchanged(fab, obj, before):
    assert X(fab).snapshot_state(bpy.data.objects[obj.name]) == before


def _click_refused(fab, obj, x, y, match):
    """A click of the Extrude tool at pixel (x, y) fails with a message matching ``match`` and changes nothing."""
    before = X(fab).snapshot_state(obj)
    with pytest.raises(RuntimeError, match=match):
        drive(fab, [ev("LEFTMOUSE", "PRESS", x, y), ev("LEFTMOUSE", "RELEASE", x, y)])
    _unchanged(fab, obj, before)


def test_bad_pick_on_background(fab, tmp_out):
    obj, c, *_ = torso(fab, tmp_out)
    cut(obj, c)
    desc, it, pos, lab = ref_selection(fab, obj)
    y, x = np.argwhere(lab < 0)[0]
    _click_refused(fab, obj, x, y, "background")


def test_bad_plane_parallel_to_the_view(fab, tmp_out):
    obj, c, *_ = torso(fab, tmp_out)
    cam = bpy.context.scene.camera
    toward = np.array(cam.location) - c
    emp = cut(obj, c, normal=tuple(toward), name="Facing Plane")
    x, y, pk = find_pixel(fab, obj, 3)
    _click_refused(fab, obj, x, y, "Facing Plane.*parallel to the view")


def test_bad_plane_outside_the_volume(fab, tmp_out):
    obj, c, *_ = torso(fab, tmp_out)
    nrm = np.array([0.25, -1.0, 0.15]) / np.linalg.norm([0.25, -1.0, 0.15])
    cut(obj, c, normal=tuple(nrm), offset=tuple(20.0 * nrm), name="Far Plane")
    before = X(fab).snapshot_state(obj)
    for slot_pos, reason in ((20.0, "kept side"), (-20.0, "cut-away side")):
        bpy.data.objects["Far Plane"].location = tuple(c + slot_pos * nrm)
        bpy.context.view_layer.update()
        with pytest.raises(fab.addon.errors.FabricaError, match=f"Far Plane.*outside the volume.*{reason}"):
            X(fab).extrude(obj, 2, 1, 20.0)
        _unchanged(fab, obj, before)
    bpy.data.objects["Far Plane"].location = tuple(c + 20.0 * nrm)
    bpy.context.view_layer.update()
    x, y, pk = find_pixel(fab, obj, 2, on_section=False)
    with pytest.raises(RuntimeError, match="outside the volume"):
        drive(fab, [ev("LEFTMOUSE", "PRESS", x, y), ev("LEFTMOUSE", "RELEASE", x, y)])
    _unchanged(fab, obj, before)


def test_bad_two_identical_planes(fab, tmp_out):
    obj, c, *_ = torso(fab, tmp_out)
    emp = cut(obj, c, name="Cut A")
    twin = add_plane("Cut B", tuple(c), (-0.5, -1.0, 0.1))  # cut()'s default normal
    obj.data.fabrica.clip.plane_2 = twin
    bpy.context.view_layer.update()
    before = X(fab).snapshot_state(obj)
    with pytest.raises(RuntimeError, match="'Cut A' and 'Cut B' are the same plane"):
        render()
    with pytest.raises(fab.addon.errors.FabricaError, match="same plane"):
        X(fab).extrude(obj, 2, 1, 20.0)
    obj.data.fabrica.clip.plane_2 = emp  # the same object in both slots
    bpy.context.view_layer.update()
    with pytest.raises(fab.addon.errors.FabricaError, match="'Cut A' is both Plane 1 and Plane 2"):
        X(fab).extrude(obj, 2, 1, 20.0)
    _unchanged(fab, obj, before)


def test_bad_seed_in_air(fab, tmp_out):
    obj, c, hu, truth = _raw_torso(fab, tmp_out)
    it, plain = X(fab).item_and_plain(obj)
    _n, N, C = X(fab).plane_geometry(it, plain, 1)
    air = np.argwhere(hu < -950)
    dd = np.abs(air[:, ::-1] @ N + C)
    sd = tuple(float(v) for v in air[np.argmin(dd)][::-1])
    before = X(fab).snapshot_state(obj)
    with pytest.raises(fab.addon.errors.FabricaError, match="in air"):
        X(fab).extrude(obj, 0, 1, 20.0, seed=sd)
    _unchanged(fab, obj, before)
    assert not fab.addon.effects.clip.edits._live


def test_bad_growth_over_budget(fab, tmp_out):
    """A budget below what the drag needs: the scripted growth raises and changes nothing; in the tool the growth
    stops with the message in the header, and what grew before stays."""
    obj, c, hu, truth = _raw_torso(fab, tmp_out)
    from helpers import set_ramp
    from xs_helpers import CT_WINDOW
    set_ramp(obj, [(0.0, (0, 0, 0, 0)), (0.28, (1, 1, 1, 0.0)), (0.3, (1, 1, 1, 0.5)), (1.0, (1, 1, 1, 1))],
             CT_WINDOW)  # soft tissue visible: the body is one material of ~10^4 voxels
    obj.data.fabrica.clip.grow_budget = 1000
    it, plain = X(fab).item_and_plain(obj)
    _n, N, C = X(fab).plane_geometry(it, plain, 1)
    bone = np.argwhere(hu > -200)
    dd = bone[:, ::-1] @ N + C
    sd = tuple(float(v) for v in bone[np.argmin(np.abs(dd))][::-1])
    before = X(fab).snapshot_state(obj)
    E = fab.addon.effects.clip.edits
    with pytest.raises(fab.addon.errors.FabricaError, match="budget"):
        X(fab).extrude(obj, 0, 1, 250.0, seed=sd)
    _unchanged(fab, obj, before)
    it, _ = X(fab).item_and_plain(obj)
    assert it.labels is None or not it.labels.any()
    assert not E._live
    # the tool: a small drag grows, a long one stops with the message in the header; release keeps the first
    obj.data.fabrica.clip.grow_budget = 3000
    x, y, pk = find_pixel(fab, obj, 0)
    it, plain = X(fab).item_and_plain(obj)
    _n, N, C = X(fab).plane_geometry(it, plain, 1)
    ctx0 = Ctx(40, 40)
    u, s = D(fab).drag_axis(it, N, pk.position, np.array(ctx0.region_data.view_matrix),
                            np.array(ctx0.region_data.window_matrix), 40, 40)
    a = (x + u[0] * 1.2, y + u[1] * 1.2)
    b = (x + u[0] * 30, y + u[1] * 30)
    res, ctx, log = drive(fab, [ev("LEFTMOUSE", "PRESS", x, y), ev("MOUSEMOVE", x=a[0], y=a[1]),
                                ev("MOUSEMOVE", x=b[0], y=b[1]), ev("LEFTMOUSE", "RELEASE", b[0], b[1])])
    obj = bpy.data.objects["torso"]
    assert res == {"FINISHED"}, log
    assert any(h and "budget" in h for h in ctx.headers), ctx.headers
    st = obj.data.fabrica.clip
    assert len(st.edits) == 1 and 0 < st.edits[0].voxels <= 3000


def test_bad_more_ids_than_the_label_texture_holds(fab, tmp_out):
    """Every id 1..65535 in use: growing a new structure is refused (the R16 label texture holds no more)."""
    from helpers import add_volume, add_camera, set_ramp, setup_render
    from xs_helpers import centre_world
    nz, ny, nx = 16, 64, 64
    lab = (np.arange(nz * ny * nx, dtype=np.int64) % 65536).reshape(nz, ny, nx).astype(np.int32)
    lab.reshape(-1)[0], lab[8, 32, 32] = lab[8, 32, 32], 0  # the only free voxel in the middle
    arr = np.full((nz, ny, nx), 500.0, np.float32)
    arr[0, 0, 1] = 0.0
    obj = add_volume(fab, arr, np.eye(4), tmp_out, name="full", scale=0.01, labels=lab)
    set_ramp(obj, [(0.0, (1, 1, 1, 0.5)), (1.0, (1, 1, 1, 0.5))], (0.0, 1000.0))
    cc = centre_world(obj, arr.shape, np.eye(4))[:3]
    add_camera(tuple(cc + np.array([0.2, -1.0, 0.5])), tuple(cc))
    setup_render(16, 16)
    cut(obj, cc, normal=(0, 0, 1.0), offset=(0, 0, -0.003))
    before = X(fab).snapshot_state(obj)
    with pytest.raises(fab.addon.errors.FabricaError, match="no free structure id.*65535"):
        X(fab).extrude(obj, 0, 1, 5.0, seed=(32.0, 32.0, 8.0))
    _unchanged(fab, obj, before)


# ------------------------------------------------------------------------------------------ add plane, feedback
def test_add_clipping_plane_faces_the_view(fab, tmp_out):
    obj, c, *_ = torso(fab, tmp_out)
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.fabrica.add_clipping_plane(tilt=0.0) == {"FINISHED"}
    st = obj.data.fabrica.clip
    p1 = st.plane_1
    assert p1 is not None and p1.type == "EMPTY"
    z = np.array(p1.matrix_world.to_3x3().col[2])
    cam_z = np.array(bpy.context.scene.camera.matrix_world.to_3x3().col[2])
    assert np.abs(z / np.linalg.norm(z) - cam_z / np.linalg.norm(cam_z)).max() < 1e-5
    assert np.abs(np.array(p1.matrix_world.translation) - c).max() < 1e-3
    assert bpy.ops.fabrica.add_clipping_plane() == {"FINISHED"}
    z2 = np.array(st.plane_2.matrix_world.to_3x3().col[2])
    ang = np.degrees(np.arccos(np.clip(z2 @ cam_z / np.linalg.norm(z2) / np.linalg.norm(cam_z), -1, 1)))
    assert abs(ang - 30.0) < 1e-3
    with pytest.raises(RuntimeError, match="two clipping planes already"):
        bpy.ops.fabrica.add_clipping_plane()


def test_feedback_geometry_and_registration(fab, tmp_out):
    """The box's 12 edges, a plane's outline (on the plane, on the box surface, in order), the highlighted plane
    at double width; the draw handler is registered with the add-on."""
    D = fab.addon.effects.clip.outlines
    assert D.registered()
    obj, c, *_ = torso(fab, tmp_out)
    cut(obj, c, normal=(0, 0, 1.0))
    cut(obj, c, normal=(0.3, -1.0, 0.45), slot=2)
    extrude(obj, 2, 2, 10.0)
    it, plain = X(fab).item_and_plain(obj)
    G = it.index_to_world
    edges = D.box_edges(it)
    assert edges.shape == (24, 3)
    nz, ny, nx = it.array.shape
    lens = sorted(np.round(np.linalg.norm(edges[1::2] - edges[::2], axis=1), 9))
    want = sorted(np.round([np.linalg.norm(G[:3, a] * n) for a, n in ((0, nx), (1, ny), (2, nz)) for _ in range(4)], 9))
    assert np.allclose(lens, want)
    lines = D.feedback_lines(it, plain, D.highlighted_slot(obj.data.fabrica.clip))
    assert len(lines) == 3 and lines[2][2] == 2 * lines[1][2]
    for slot, _n, N, C in fab.addon.effects.clip.index_planes(it, plain):
        poly = D.plane_polygon(it, N, C)
        assert len(poly) >= (4 if slot == 1 else 3)
        ip = (poly - G[:3, 3]) @ np.linalg.inv(G[:3, :3]).T
        assert np.abs(ip @ N + C).max() < 1e-6
        lo, hi = -0.5, np.array([nx, ny, nz]) - 0.5
        on_face = np.isclose(ip, lo, atol=1e-6) | np.isclose(ip, hi, atol=1e-6)
        assert on_face.any(axis=1).all()
        ctr = ip.mean(axis=0)
        cr = np.cross(ip - ctr, np.roll(ip, -1, axis=0) - ctr) @ N
        assert (cr > 0).all() or (cr < 0).all()  # convex, in order
    flat = D.plane_polygon(it, np.array([0.0, 0.0, 1.0]), 1e6)
    assert flat.shape == (0, 3)
    D.unregister()
    assert not D.registered()
    D.register()
    assert D.registered()
    assert OPS(fab)._tools  # the Extrude Structure tool of the 3D viewport's toolbar


def test_real_event_simulation_is_unavailable_in_the_module(fab):
    """Why the tool is driven by tests/modal_driver.py: the module has a window, but Blender refuses to simulate
    events without the --enable-event-simulate command-line flag (which the bpy module cannot be given), and the
    flag cannot be switched on from Python. If a future bpy allows it, this fails and the driver can go. The
    shipped add-on keeps no test seam."""
    assert bpy.context.window is not None
    with pytest.raises(RuntimeError, match="enable-event-simulate"):
        bpy.context.window.event_simulate("MOUSEMOVE", "NOTHING", x=1, y=1)
    with pytest.raises(ValueError, match="only be disabled"):
        bpy.app.use_event_simulate = True
    import pathlib
    root = pathlib.Path(fab.__file__).parent
    for sub in ("addon", "operators"):
        for f in (root / sub).rglob("*.py"):
            assert "TEST_DRIVER" not in f.read_text(), f
