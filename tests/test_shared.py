"""Analytic tests of the host-side code the GPU path and the numpy reference share (render/shared.py and the
shared helpers that live with their data: labels.table, maps.core_needs, the LUT bake, the effects' reach,
connectivity mask, DSAT bit depth and SAT quantisation), and of the reference's own ray set-up and classification.

A bug in any of these would pass every GPU-vs-reference test, so none of them is compared with the other path:
every expected number below is computed on paper (hand-placed cameras, boxes and corners, exact quantisation).
"""
import math

import bpy
import numpy as np
import pytest

_KEY = iter(range(10 ** 6))


@pytest.fixture
def S(fab):
    return fab.addon.render.shared


def _item(fab, shape=(8, 8, 8), G=None, **kw):
    d = fab.addon.render.desc
    kw.setdefault("lut", np.array([[0.0, 0, 0, 0], [1.0, 1, 1, 1]]))
    kw.setdefault("window", (0.0, 1.0))
    return d.VolumeItem(key=("test_shared", next(_KEY)), array=kw.pop("array", np.zeros(shape, np.float32)),
                        index_to_world=np.eye(4) if G is None else np.asarray(G, np.float64), **kw)


def _view(fab, V, P, w=5, h=3):
    return fab.addon.render.desc.View("v", np.asarray(V, np.float64), np.asarray(P, np.float64), w, h)


# G: index -> world, 2 units per voxel, index (5, 5, 15) at the world origin
G2 = np.array([[2.0, 0, 0, -10], [0, 2, 0, -10], [0, 0, 2, -30], [0, 0, 0, 1]])


def _close(a, b, tol=1e-12):
    np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), rtol=0, atol=tol)


# ----------------------------------------------------------------------------------------------- rays
def test_rays_perspective_hand_camera(fab, S):
    """Camera at the world origin looking down -z, 90 degrees across, aspect 2, clip 1..100: the camera-space
    direction per unit depth at NDC (x, y) is (x tan 45, y tan 45 / 2, -1); in index space (G2^-1: halve, shift)
    the origin is the eye's index (5, 5, 15)."""
    d = fab.addon.render.desc
    P = d.perspective(math.pi / 2, 2.0, 1.0, 100.0)
    _close(P, [[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, -101 / 99, -200 / 99], [0, 0, -1, 0]])
    r = S.rays_for(_view(fab, np.eye(4), P), G2)
    assert not r.ortho and r.near == pytest.approx(1.0, abs=1e-12) and r.far == pytest.approx(100.0, rel=1e-12)
    _close(r.O0, [5, 5, 15]), _close(r.Ox, [0, 0, 0]), _close(r.Oy, [0, 0, 0])
    _close(r.D0, [0, 0, -0.5]), _close(r.Dx, [0.5, 0, 0]), _close(r.Dy, [0, 0.25, 0])


def test_rays_turned_camera(fab, S):
    """look_at from (0, -10, 0) to the origin, z up: the camera's x is world x, its y world z, it looks along +y.
    90 degrees, aspect 1, identity index -> world: D0 = (0, 1, 0), Dx = (1, 0, 0), Dy = (0, 0, 1)."""
    d = fab.addon.render.desc
    V = d.look_at((0, -10, 0), (0, 0, 0))
    _close(V[:3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]])
    r = S.rays_for(_view(fab, V, d.perspective(math.pi / 2, 1.0, 0.1, 10.0)), np.eye(4))
    _close(r.O0, [0, -10, 0], 1e-12), _close(r.D0, [0, 1, 0]), _close(r.Dx, [1, 0, 0]), _close(r.Dy, [0, 0, 1])


def test_rays_orthographic_hand_camera(fab, S):
    """Orthographic, 4 units across, aspect 2, clip 0.5..50: origins on the camera plane move 2 units per NDC x
    and 1 per NDC y, every direction is (0, 0, -1)."""
    d = fab.addon.render.desc
    r = S.rays_for(_view(fab, np.eye(4), d.orthographic(4.0, 2.0, 0.5, 50.0)), np.eye(4))
    assert r.ortho and r.near == pytest.approx(0.5) and r.far == pytest.approx(50.0)
    _close(r.O0, [0, 0, 0]), _close(r.Ox, [2, 0, 0]), _close(r.Oy, [0, 1, 0])
    _close(r.D0, [0, 0, -1]), _close(r.Dx, [0, 0, 0]), _close(r.Dy, [0, 0, 0])


def test_reference_rays_centre_and_corner_pixel(fab):
    """The reference's own ray set-up (unprojection per pixel, not rays_for) on the hand camera of
    test_rays_perspective_hand_camera, a 5 x 3 image over an 8^3 box: the centre pixel (NDC 0, 0) runs down the
    index z axis from (5, 5, 15), 0.5 index units per unit of depth, into the box at z = 7.5 (t = 7.5) and out at
    z = -0.5 (t = 15.5); the corner pixel (NDC -0.8, -2/3) has the direction (-0.4, -1/6, -0.5) per unit depth."""
    d = fab.addon.render.desc
    rc = fab.addon.render.reference_core
    it = _item(fab, (8, 8, 8), G2)
    o, dirn, dlen, t0, t1 = rc.ray_geometry(it, _view(fab, np.eye(4), d.perspective(math.pi / 2, 2.0, 1.0, 100.0)))
    assert o.shape == (3, 5, 3)
    _close(o[1, 2], [5, 5, 15], 1e-9), _close(dirn[1, 2], [0, 0, -1]), _close(dlen[1, 2], 0.5)
    _close(t0[1, 2], 7.5, 1e-9), _close(t1[1, 2], 15.5, 1e-9)
    dc = np.array([-0.4, -1 / 6, -0.5])
    _close(o[0, 0], [5, 5, 15], 1e-9), _close(dirn[0, 0], dc / np.linalg.norm(dc)), _close(dlen[0, 0], np.linalg.norm(dc))
    # the clip range cuts the centre ray: depth 20..25 is t = 10..12.5 (t / dlen = camera depth)
    o, dirn, dlen, t0, t1 = rc.ray_geometry(it, _view(fab, np.eye(4), d.perspective(math.pi / 2, 2.0, 20.0, 25.0)))
    _close(t0[1, 2], 10.0, 1e-9), _close(t1[1, 2], 12.5, 1e-9)


def test_reference_rays_orthographic_and_turned(fab):
    d = fab.addon.render.desc
    rc = fab.addon.render.reference_core
    it = _item(fab, (4, 4, 4))
    o, dirn, dlen, t0, t1 = rc.ray_geometry(it, _view(fab, np.eye(4), d.orthographic(4.0, 2.0, 0.5, 50.0)))
    _close(o[0, 0], [-1.6, -2 / 3, 0], 1e-9), _close(dirn[0, 0], [0, 0, -1]), _close(dlen[0, 0], 1.0)
    _close(o[2, 4], [1.6, 2 / 3, 0], 1e-9)
    V = d.look_at((0, -10, 0), (0, 0, 0))
    o, dirn, dlen, t0, t1 = rc.ray_geometry(it, _view(fab, V, d.perspective(math.pi / 2, 1.0, 0.1, 100.0), 3, 3))
    _close(o[1, 1], [0, -10, 0], 1e-9), _close(dirn[1, 1], [0, 1, 0]), _close(dlen[1, 1], 1.0)
    _close(t0[1, 1], 9.5, 1e-9), _close(t1[1, 1], 13.5, 1e-9)  # the box y = -0.5 .. 3.5
    c = np.array([-2 / 3, 1.0, -2 / 3])  # pixel (0, 0) of 3 x 3: NDC (-2/3, -2/3)
    _close(dirn[0, 0], c / np.linalg.norm(c)), _close(dlen[0, 0], np.linalg.norm(c))


# ------------------------------------------------------------------------------------------- data mapping
def test_tf_mapping_exact(S):
    # values 0..100, window 20..70: LUT position 0 at density 0.2, 1 at 0.7
    assert S.tf_mapping(0.0, 100.0, (20.0, 70.0)) == pytest.approx((2.0, -0.4), abs=1e-15)
    s, o = S.tf_mapping(0.0, 100.0, (70.0, 20.0))  # reversed: 1 at 0.2, 0 at 0.7
    assert (s, o) == pytest.approx((-2.0, 1.4), abs=1e-15) and 0.2 * s + o == pytest.approx(1.0)
    assert S.tf_mapping(-1000.0, 3000.0, (-1000.0, 3000.0)) == (1.0, 0.0)  # the window is the value range
    assert S.tf_mapping(5.0, 5.0, (0.0, 10.0)) == (0.0, 0.5)  # constant volume: every density at 0.5
    s, o = S.tf_mapping(0.0, 1.0, (0.3, 0.3))  # a zero-width window: 1e-12 wide, a step at 0.3
    assert s == pytest.approx(1e12) and o == pytest.approx(-0.3e12)
    assert S.tf_mapping(0.0, 1e30, (0.0, 1e-20)) == (1e30, 0.0)  # clipped: finite in the float32 uniforms
    for bad in ((float("nan"), 1.0), (0.0, float("inf")), (float("-inf"), float("nan"))):
        assert S.tf_mapping(0.0, 100.0, bad) == (0.0, 0.0)
    assert S.tf_mapping(float("nan"), 100.0, (0.0, 1.0)) == (0.0, 0.0)


def test_quantize_unorm16_exact(S):
    # the integer range 0..65535 maps onto itself
    x = np.array([0, 1, 2, 32767, 32768, 65534, 65535], np.float32)
    assert S.quantize_unorm16(x, 0.0, 65535.0).tolist() == x.astype(int).tolist()
    # a span of 2 * 65535: k = 0.5 exactly, ties to even (rint), clamped outside, +-inf to the ends, NaN to 0
    x = np.array([-5, 0, 1, 3, 5, 7, 131069, 131070, 1e9, np.inf, -np.inf, np.nan], np.float32)
    assert S.unorm16_scale(0.0, 131070.0) == (0.0, 0.5)
    assert S.quantize_unorm16(x, 0.0, 131070.0).tolist() == [0, 0, 0, 2, 2, 4, 65534, 65535, 65535, 65535, 0, 0]
    # a constant volume (or an empty / non-finite range) maps to 0
    assert not S.quantize_unorm16(np.full((2, 3, 4), 7.0, np.float32), 7.0, 7.0).any()
    assert not S.quantize_unorm16(np.ones(5, np.float32), 0.0, float("nan")).any()
    assert S.unorm16_scale(float("nan"), 1.0) == (0.0, 0.0)
    # slabs: a volume larger than one slab gives the same values as element by element
    big = (np.arange(3 * 300 * 1000, dtype=np.float32) % 70000).reshape(3, 300, 1000)
    q = S.quantize_unorm16(big, 0.0, 65535.0)
    assert q.dtype == np.uint16 and q.max() == 65535 and (q[big <= 65535] == big[big <= 65535]).all()


def test_opacity_lengths(fab, S):
    """index -> mm of a 0.5 x 0.5 x 4 mm scan turned about z: spacing (0.5, 0.5, 4), reference 0.5 (the
    smallest) unless set; a bad setting falls back; degenerate axes do not count; none at all gives 1."""
    c, s = math.cos(0.3), math.sin(0.3)
    A = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ np.diag([0.5, 0.5, 4.0])
    it = _item(fab, (2, 2, 2), index_to_mm=A)
    _close(S.index_to_mm(it), A), _close(S.spacing_mm(it), [0.5, 0.5, 4.0], 1e-15)
    assert S.opacity_reference_mm(it) == pytest.approx(0.5, abs=1e-15)
    it.opacity_reference = 2.0
    assert S.opacity_reference_mm(it) == 2.0
    for bad in (float("nan"), float("inf"), -1.0):
        it.opacity_reference = bad
        assert S.opacity_reference_mm(it) == pytest.approx(0.5, abs=1e-15)
    it2 = _item(fab, (2, 2, 2), G=np.diag([3.0, 0.0, 2.0, 1.0]))  # no index_to_mm: index -> world; y degenerate
    assert S.opacity_reference_mm(it2) == 2.0
    assert S.opacity_reference_mm(_item(fab, (2, 2, 2), index_to_mm=np.zeros((3, 3)))) == 1.0


# ------------------------------------------------------------------------------------- the modes' geometry
def test_depth_range_hand_sphere(fab, S):
    """A 8 x 6 x 4 voxel box of 2-unit voxels centred at the world origin: half extents (8, 6, 4), bounding
    radius sqrt(116); seen from 20 units away: 20 -+ R (perspective and orthographic); from inside: near 0."""
    d = fab.addon.render.desc
    G = np.array([[2.0, 0, 0, -7], [0, 2, 0, -5], [0, 0, 2, -3], [0, 0, 0, 1]])
    shape = (4, 6, 8)
    _close(G[:3, :3] @ S.box_center(shape) + G[:3, 3], [0, 0, 0])
    R = math.sqrt(116.0)
    V = d.look_at((0, 0, 20), (0, 0, 0), up=(0, 1, 0))
    persp = _view(fab, V, d.perspective(0.8, 1.0, 0.1, 100.0))
    assert S.depth_range(shape, G, persp) == pytest.approx((20 - R, 20 + R), abs=1e-12)
    ortho = _view(fab, V, d.orthographic(30.0, 1.0, 0.1, 100.0))
    assert S.depth_range(shape, G, ortho) == pytest.approx((20 - R, 20 + R), abs=1e-12)
    inside = _view(fab, d.look_at((0, 0, 5), (0, 0, 0), up=(0, 1, 0)), d.perspective(0.8, 1.0, 0.1, 100.0))
    assert S.depth_range(shape, G, inside) == pytest.approx((0.0, 5 + R), abs=1e-12)


def test_sphere_and_legend_matrices(fab, S):
    """The camera of test_rays_turned_camera (axes x = (1,0,0), y = (0,0,1), z = (0,-1,0) in world), G = diag(2,
    3, 4): the default sphere frame is the camera's, R^T G has rows (2,0,0), (0,0,4), (0,-3,0); an explicit
    rotation drops its scale; the legend's R^T C is the identity for the camera's frame, C^T for the world's."""
    d = fab.addon.render.desc
    view = _view(fab, d.look_at((0, -10, 0), (0, 0, 0)), np.eye(4))
    C = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # columns: the camera's axes in world
    _close(S.camera_rotation(view), C)
    G = np.diag([2.0, 3.0, 4.0, 1.0])
    _close(S.sphere_matrix(G, None, view), [[2, 0, 0], [0, 0, 4], [0, -3, 0]])
    _close(S.sphere_matrix(G, (5 * np.eye(3)).tolist(), view), np.diag([2.0, 3.0, 4.0]))
    _close(S.legend_matrix(None, view), np.eye(3))
    _close(S.legend_matrix(np.eye(3).tolist(), view), C)


@pytest.mark.parametrize("w, h, size, corner, want", [
    # r = size * min / 2; margin max(2, 0.03 min); the centre moved down to a pixel centre
    (96, 64, 0.3, "BOTTOM_LEFT", (11.5, 11.5, 9.6)),      # 2 + 9.6 = 11.6
    (96, 64, 0.3, "BOTTOM_RIGHT", (84.5, 11.5, 9.6)),     # 96 - 2 - 9.6 = 84.4
    (96, 64, 0.45, "TOP_LEFT", (16.5, 47.5, 14.4)),       # 64 - 2 - 14.4 = 47.6
    (400, 200, 0.2, "TOP_RIGHT", (374.5, 174.5, 20.0)),   # margin 6: 400 - 6 - 20 = 374, 200 - 26 = 174
    (10, 10, 0.01, "BOTTOM_LEFT", (3.5, 3.5, 1.0)),       # r at least 1 px: 2 + 1 = 3
])
def test_legend_geometry_hand_corners(S, w, h, size, corner, want):
    assert S.legend_geometry(w, h, size, corner) == pytest.approx(want, abs=1e-12)


def test_legend_geometry_through_the_item(fab):
    """modes.legend_geometry reads the item's legend_size / legend_corner (and the defaults: 0.2, bottom
    right): a 96 x 64 frame, r = 6.4, x = 96 - 2 - 6.4 = 87.6 -> 87.5, y = 8.4 -> 8.5."""
    m = fab.addon.render.modes
    assert m.legend_geometry(_item(fab, mode="DEMIP_SPHERE"), 96, 64) == pytest.approx((87.5, 8.5, 6.4))
    it = _item(fab, mode="DEMIP_SPHERE", mode_params={"legend_size": 0.45, "legend_corner": "TOP_LEFT"})
    assert m.legend_geometry(it, 96, 64) == pytest.approx((16.5, 47.5, 14.4))


# ----------------------------------------------------------------------------------- the reference's classify
def test_reference_classify_exact(fab):
    """LUT (0,0,0,0) -> (1,0,0,0.5) -> (1,1,1,1), mapping 2 v - 0.5, opacity x 1.5: v = 0.5 is the middle entry
    (alpha 0.75), v = 0.625 a quarter past it (alpha 1.125 -> 1), v = 0 clamps to the first; the label colour
    (0, 0, 1) with weight 0.5 on label 1 mixes half of it in."""
    sp = fab.addon.render.sampling
    lut = np.array([[0.0, 0, 0, 0], [1, 0, 0, 0.5], [1, 1, 1, 1]])
    it = _item(fab, (1, 1, 2), lut=lut, opacity_scale=1.5, labels=np.array([[[0, 1]]], np.uint16),
               label_style={"color": {1: (0.0, 0.0, 1.0, 0.5)}})
    v = np.array([0.0, 0.5, 0.625, 0.5])
    c = sp.classify(it, v, (2.0, -0.5))
    _close(c, [[0, 0, 0, 0], [1, 0, 0, 0.75], [1, 0.5, 0.5, 1], [1, 0, 0, 0.75]])
    c = sp.classify(it, v, (2.0, -0.5), labels=np.array([0, 0, 1, 1]))
    _close(c, [[0, 0, 0, 0], [1, 0, 0, 0.75], [0.5, 0.25, 0.75, 1], [0.5, 0, 0.5, 0.75]])
    assert sp.tf_of(_item(fab, array=np.array([[[0.0, 100.0]]], np.float32), window=(20.0, 70.0))) == \
        pytest.approx((2.0, -0.4))


# ------------------------------------------------------------------------- shared, living with their data
def test_label_table_exact(fab):
    """Ids 0..3; colours on 1 (kept), 3 (negative rgb clipped to 0, weight capped at 1) and 2 (weight 0: no
    colour); 2 and 7 hidden (7 is beyond the largest id: ignored); an effect's row after the core's."""
    L = fab.addon.render.labels
    it = _item(fab, (1, 1, 4), labels=np.array([[[0, 1, 2, 3]]], np.uint16),
               label_style={"color": {1: (0.2, 0.4, 0.6, 0.5), 3: (2.0, -1.0, 0.5, 1.5), 2: (1.0, 1.0, 1.0, 0.0)},
                            "hidden": [2, 7]})

    class Part(fab.addon.render.effect.Effect):  # an effect that adds a label-table row
        NAME = "test_shared_rows"
        LABEL_ROWS = ("extra",)

        def label_row(self, item, plain, name, n):
            assert name == "extra" and n == 4 and plain == {"k": 1}
            return np.arange(n * 4, dtype=np.float64).reshape(n, 4)

    part = Part()
    T = L.table(it, [(part, {"k": 1})])
    assert T.shape == (3, 4, 4) and T.dtype == np.float32
    assert L.table_rows(it, [(part, {})]) == ["COLOR", "VISIBLE", "EXTRA"]
    _close(T[L.ROW_COLOR], [[0, 0, 0, 0], [0.2, 0.4, 0.6, 0.5], [0, 0, 0, 0], [2.0, 0, 0.5, 1.0]], 1e-7)
    _close(T[L.ROW_VISIBLE], [[1, 0, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0]])
    _close(T[2], np.arange(16).reshape(4, 4))
    assert L.table(_item(fab, (1, 1, 1)), []).shape == (2, 1, 4)  # no labels: one id


def test_core_needs(fab):
    m = fab.addon.render.maps
    d = fab.addon.render.desc
    it = _item(fab)
    assert m.core_needs(it, d.RenderSettings()) == set()
    assert m.core_needs(it, d.RenderSettings(selection=True)) == {"selection"}
    assert m.core_needs(it, d.RenderSettings(normals=True, selection=True)) == {"selection", "normals"}
    ext = {"planes": [], "extrusions": [{"plane": 1, "structure": 1, "distance": 1.0, "connected": False}]}
    assert m.core_needs(_item(fab, effects={"clip": ext}), d.RenderSettings()) == {"label_table"}
    assert m.core_needs(_item(fab, effects={"clip": {"planes": [], "extrusions": []}}), d.RenderSettings()) == set()


def test_lut_bake_exact(fab):
    """Stops (0: clear), (0.5: green, a = 0.5), (1: (1, 0.5, 0.25, 1)) sampled at 5 positions: the stops and the
    midpoints between them; a Blender ColorRamp with the same stops (linear, RGB) gives the same rows."""
    tf = fab.addon.tf
    stops = [(0.0, (0, 0, 0, 0)), (0.5, (0, 1, 0, 0.5)), (1.0, (1, 0.5, 0.25, 1))]
    want = [[0, 0, 0, 0], [0, 0.5, 0, 0.25], [0, 1, 0, 0.5], [0.5, 0.75, 0.125, 0.75], [1, 0.5, 0.25, 1]]
    _close(tf.lut_from_stops(stops, n=5), want)
    assert tf.lut_from_stops(stops).shape == (tf.LUT_SIZE, 4)
    tree = bpy.data.node_groups.new("lut test", "ShaderNodeTree")
    ramp = tree.nodes.new("ShaderNodeValToRGB").color_ramp
    ramp.interpolation, ramp.color_mode = "LINEAR", "RGB"
    ramp.elements[0].position, ramp.elements[0].color = 0.0, stops[0][1]
    ramp.elements[1].position, ramp.elements[1].color = 1.0, stops[2][1]
    e = ramp.elements.new(0.5)
    e.color = stops[1][1]
    _close(tf.lut_from_ramp(ramp, n=5), want, 1e-6)


def test_clip_reach(fab):
    clip = fab.addon.effects.clip
    plain = {"extrusions": [{"plane": 1, "distance": 3.0}, {"plane": 1, "distance": 7.5}, {"plane": 2, "distance": 2.0},
                            {"plane": 3, "distance": 9.0}]}
    planes = [(2, "b", None, None), (1, "a", None, None), (4, "d", None, None)]  # (slot, name, N, C)
    assert clip.reach(plain, planes) == [2.0, 7.5, 0.0]
    assert clip.reach({}, planes) == [0.0, 0.0, 0.0]


def test_clip_connectivity_mask_hand_row(fab):
    """A row of label 1 at x = 0..3 and 5..9 (a gap at 4), the plane x = 1.5 (normal +x), extrusion 5 mm seeded
    at x = 2: Pi = x - 1.5; the component is x = 2, 3 (0 < Pi <= 5, face-connected to the seed), plus its rim
    x = 1 (-h < Pi <= 0, h = half the voxel diagonal 0.87); x = 5, 6 lie in the band but not connected."""
    clip = fab.addon.effects.clip
    lab = np.zeros((1, 3, 10), np.uint16)
    lab[0, 1, [0, 1, 2, 3, 5, 6, 7, 8, 9]] = 1
    M = np.eye(4)
    M[:3, :3] = [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]  # local +z = world +x
    M[:3, 3] = (1.5, 0, 0)
    plain = {"planes": [{"slot": 1, "name": "P", "matrix": M.tolist()}],
             "extrusions": [{"plane": 1, "structure": 1, "distance": 5.0, "connected": True, "seed": (2.0, 1.0, 0.0)}]}
    it = _item(fab, (1, 3, 10), labels=lab, index_to_mm=np.eye(3))
    ((slot, _n, N, C),) = clip.index_planes(it, plain)
    _close(N, [1, 0, 0]), _close(C, -1.5)
    m = clip.connectivity_mask(it, plain)
    want = np.zeros((1, 3, 10), np.uint8)
    want[0, 1, [1, 2, 3]] = 1
    assert m.dtype == np.uint8 and m.tolist() == want.tolist()


@pytest.mark.parametrize("plain, bits", [
    ({"size": 9}, 16),                                       # octants of 4^3 = 64 voxels
    ({"size": 101, "octants": False}, 12),                   # 100^3 = 1e6 > 524352 (13 bits), <= 1048832 (12)
    ({"size": 80, "octants": False, "volume": True}, 12),    # 81^3 = 531441 > 524352
    ({"size": 78, "octants": False, "volume": True}, 13),    # 79^3 = 493039 <= 524352 = (2^32 - 1) // (2^13 - 1)
])
def test_dsat_bits_for(fab, plain, bits):
    assert fab.addon.effects.dsat.bits_for(plain) == bits


def test_sat_quantize_densities_exact(fab, FabricaError):
    """8 bits over 0..255: scale 1, t = x + 0.5 truncated (round half up), clipped to 0..255, NaN -> 0."""
    sat = fab.addon.effects.sat
    x = np.array([0.0, 0.49, 0.5, 1.49, 2.5, 254.6, 300.0, -3.0, np.nan], np.float32)
    q, scale = sat.quantize_densities(x, 0.0, 255.0, 8)
    assert scale == 1.0 and q.dtype == np.uint32 and q.tolist() == [0, 0, 1, 1, 3, 255, 255, 0, 0]
    q, scale = sat.quantize_densities(np.array([-1.0, 0.0, 1.0]), -1.0, 1.0, 1)  # a 1-bit mask: ties go up
    assert scale == 2.0 and q.tolist() == [0, 1, 1]
    for lo, hi in ((1.0, 1.0), (0.0, float("nan")), (2.0, 1.0)):
        with pytest.raises(FabricaError, match="empty or invalid"):
            sat.quantize_densities(x, lo, hi, 8)
