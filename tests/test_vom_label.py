"""VOM halos around one label of a segmentation (thesis 5.2, issue 5): the chosen label's first-hit depth alone
builds the halo's VOM; structures nearer than the label occlude the halo. GPU == numpy reference, where the halo
lands, and the label depth not depending on what lies in front of it."""
import bpy
import numpy as np
import pytest

from helpers import add_camera, desc_from_scene, render, set_ramp, setup_render
from test_vom import SPHERE_RAMP, _call_in_gpu_context, _dilate, compare, set_vom

N = 48
# (centre x, y, z as fractions, radius, label): the camera looks along +y (y small = near)
SPHERES = [
    ((0.50, 0.55, 0.50), 0.17, 2),  # the chosen structure
    ((0.25, 0.20, 0.50), 0.13, 1),  # nearer, overlapping its left edge on screen: occludes the halo there
    ((0.75, 0.85, 0.50), 0.13, 3),  # farther, overlapping its right edge: the halo is drawn over it
    ((0.50, 0.50, 0.12), 0.08, 4),  # far away on screen: gets no halo
]
SIZE = (11, 11)
HALF = 5


def spheres_with_labels(n=N, drop=()):
    """Density (smooth 1-voxel rim, 0.5 at the radius) and nearest-voxel labels; ``drop``: densities of these
    labels removed (labels kept)."""
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float64)
    a = np.zeros((n, n, n))
    lab = np.zeros((n, n, n), np.int32)
    for (cx, cy, cz), r, l in SPHERES:
        d = np.sqrt((x - cx * n) ** 2 + (y - cy * n) ** 2 + (z - cz * n) ** 2)
        if l not in drop:
            a = np.maximum(a, np.clip((r * n - d) / 2.0 + 0.5, 0, 1))
        lab[d < r * n + 1.0] = l
    return a.astype(np.float32), lab


def add_labeled_volume(fab, array, labels, affine_lps, tmpdir, name, scale, modality="OT"):
    """Import a density with its label volume like a user would (two NIfTI files, File > Import's path)."""
    import nibabel as nib
    ras = np.diag([-1.0, -1.0, 1.0, 1.0]) @ np.asarray(affine_lps, float)
    pd, pl = tmpdir / f"{name}.nii", tmpdir / f"{name}_labels.nii"
    nib.save(nib.Nifti1Image(np.asarray(array).transpose(2, 1, 0), ras), str(pd))
    nib.save(nib.Nifti1Image(np.asarray(labels).transpose(2, 1, 0).astype(np.int16), ras), str(pl))
    obj, _ = fab.addon.importer.import_volume(bpy.context, str(pd), labels_path=str(pl), scale=scale, name=name,
                                              preset="LINEAR_GREY", modality=modality, directory=str(tmpdir))
    bpy.context.view_layer.update()
    return obj


def scene(fab, tmp_out, w=96, h=96, drop=(), transparent=False, name="lab"):
    a, lab = spheres_with_labels(drop=drop)
    aff = np.eye(4)
    aff[:3, 3] = -(np.array(a.shape[::-1]) - 1) / 2
    obj = add_labeled_volume(fab, a, lab, aff, tmp_out, name, 0.02)
    set_ramp(obj, SPHERE_RAMP, (0.0, 1.0))
    add_camera((0.0, -1.7, 0.0), (0.0, 0.0, 0.0), lens=50.0)
    setup_render(w, h, spv=1.0, transparent=transparent)
    return obj


def ref_maps(fab, desc=None):
    """The reference's VOM maps and each volume's pass-1 outputs."""
    fr = fab.addon.render.reference.render_frame(desc or desc_from_scene(fab))
    return fab.addon.effects.vom.vom_maps(fr), [l.outputs for l in fr.layers]


def label_cfg(label=2, **kw):
    cfg = dict(ao=False, halo_external=True, halo_internal=False, factor_halo=3.0, size=SIZE, label=label)
    cfg.update(kw)
    return cfg


CASES = {
    "label2": label_cfg(2),
    "label3_ao": label_cfg(3, ao=True),
    "label1_internal_flag": label_cfg(1, halo_external=False, halo_internal=True),
    "absent_label": label_cfg(9),
}


@pytest.mark.parametrize("case", list(CASES))
def test_label_halo_matches_reference(fab, tmp_out, case):
    scene(fab, tmp_out)
    set_vom(enabled=False)
    off, _ = render(str(tmp_out / "off.png"))
    set_vom(**CASES[case])
    on, _ = render(str(tmp_out / f"{case}.png"))
    compare(fab, on, label=f"label/{case}")
    diff = np.abs(on - off)[..., :3].max(-1)
    if case == "absent_label":
        assert diff.max() < 1e-6  # no structure has that label: no halo
    else:
        assert diff.max() > 0.1


def test_label_halo_film_transparent(fab, tmp_out):
    scene(fab, tmp_out, transparent=True)
    set_vom(**label_cfg(2, ao=True))
    on, _ = render(str(tmp_out / "transparent.png"))
    compare(fab, on, label="label/transparent")


def test_label_halo_torso(fab, tmp_out):
    """An imported CT with its label volume: halo around the aorta (label 5) only; GPU == reference."""
    from samples import phantoms
    from test_vom import RAMP, WINDOW
    hu, labels, aff, meta = phantoms.torso(40)
    obj = add_labeled_volume(fab, hu.astype(np.int16), labels, aff, tmp_out, "torso", 0.01, modality="CT")
    set_ramp(obj, RAMP, WINDOW)
    c = np.array(obj.matrix_world) @ aff @ np.array([*(np.array(hu.shape[::-1]) / 2 - 0.5), 1.0])
    add_camera(tuple(c[:3] + np.array([2.4, -6.0, 2.0])), tuple(c[:3]))
    setup_render(64, 64, spv=1.0)
    desc = desc_from_scene(fab)
    assert desc.volumes[0].labels is not None and (desc.volumes[0].labels == 5).any()
    set_vom(**label_cfg(5, size=(9, 9), opacity=0.5))
    on, _ = render(str(tmp_out / "torso_aorta_halo.png"))
    compare(fab, on, label="label/torso aorta")
    m, _ = ref_maps(fab)
    assert m["covl"].sum() > 10


def test_halo_only_around_label_and_occluded_by_nearer(fab, tmp_out):
    scene(fab, tmp_out)
    set_vom(enabled=False)
    off, _ = render(str(tmp_out / "off.png"))
    set_vom(**label_cfg(0))
    all_halo, _ = render(str(tmp_out / "all_structures.png"))
    set_vom(**label_cfg(2))
    halo, _ = render(str(tmp_out / "label2.png"))
    m, _ = ref_maps(fab)
    cov, covl = m["cov"].astype(bool), m["covl"].astype(bool)
    assert 0.02 < covl.mean() < cov.mean() < 0.8
    dh = np.abs(halo - off)[..., :3].max(-1)
    da = np.abs(all_halo - off)[..., :3].max(-1)
    near_label = _dilate(covl, HALF)
    # 1. around the label's silhouette, over the background: a halo
    ring = _dilate(covl, 2) & ~covl & ~cov
    assert ring.sum() > 20 and dh[ring].mean() > 0.15, dh[ring].mean()
    # 2. nowhere beyond the label's vicinity, although the plain halo rings the other structures there
    other_ring = _dilate(cov, 2) & ~cov & ~_dilate(covl, HALF + 1)
    assert other_ring.sum() > 20 and da[other_ring].mean() > 0.1
    assert dh[~near_label].max() < 1e-6
    # 3. on the label itself nothing changes
    assert dh[covl].max() < 1e-6
    # which structure is visible where: first-hit maps of the occluder (label 1) and the farther sphere (label 3)
    vis = {}
    for l in (1, 3):
        set_vom(**label_cfg(l))
        ml, _ = ref_maps(fab)
        vis[l] = ml["covl"].astype(bool) & cov & (np.abs(ml["dl"] - m["d"]) < 0.05)
    set_vom(**label_cfg(2))
    # 4. where the nearer structure covers the label's vicinity: no halo
    occl = vis[1] & near_label & ~covl
    assert occl.sum() > 10, occl.sum()
    assert dh[occl].max() < 1e-6
    # 5. over the farther structure next to the label: a halo (the label's VOM alone decides, not 'covered')
    behind = vis[3] & _dilate(covl, 2) & ~covl
    assert behind.sum() > 5, behind.sum()
    assert dh[behind].mean() > 0.1, dh[behind].mean()
    hc = np.array(bpy.context.scene.fabrica.vom.color_halo)
    closer = np.linalg.norm(halo[..., :3] - hc, axis=-1) - np.linalg.norm(off[..., :3] - hc, axis=-1)
    assert closer[behind].max() < 1e-5  # towards the (bluish) halo colour


def test_label_depth_ignores_structures_in_front(fab, tmp_out):
    """The label's first-hit depth is the same with and without the nearer structure (rays stopped early by it
    march on to the label), on the GPU and in the reference."""
    scene(fab, tmp_out, name="full")
    set_vom(**label_cfg(2))
    desc_full = desc_from_scene(fab)
    bpy.ops.wm.read_homefile(use_empty=True)
    scene(fab, tmp_out, drop=(1, 3, 4), name="alone")
    set_vom(**label_cfg(2))
    desc_alone = desc_from_scene(fab)
    R = fab.addon.render
    gpu_ex = {}

    def run():
        for k, d in (("full", desc_full), ("alone", desc_alone)):
            ex = {}
            R.gpu_raycast.render_item(d.volumes[0], d.views[0], d.settings, extras=ex)
            gpu_ex[k] = ex
    _call_in_gpu_context(run)
    mf, exf = ref_maps(fab, desc_full)
    ma, exa = ref_maps(fab, desc_alone)
    zf, za = exf[0]["out_vom_label"], exa[0]["out_vom_label"]
    assert np.array_equal(zf[..., 1], za[..., 1])
    assert np.allclose(zf[..., 0], za[..., 0], rtol=0, atol=1e-9)
    # the occluder really stops rays in front of the label (the continuation is exercised)
    hidden = (zf[..., 1] > 0) & (exf[0]["out_vom"][..., 1] > 0) & (exf[0]["out_vom"][..., 0] < zf[..., 0] - 0.1)
    assert hidden.sum() > 10, hidden.sum()
    for k, ex in (("full", exf), ("alone", exa)):
        g, r = gpu_ex[k]["out_vom_label"], ex[0]["out_vom_label"]
        same = g[..., 1] == r[..., 1]
        print(f"label depth {k}: coverage equal at {same.mean() * 100:.2f} % of pixels, max |dz| "
              f"{np.abs(g[..., 0] - r[..., 0])[same & (r[..., 1] > 0)].max():.2e}")
        assert same.mean() > 0.995
        both = same & (r[..., 1] > 0)
        assert np.mean(np.abs(g[..., 0] - r[..., 0])[both] > 1e-3) < 0.005
    # without the label setting the variant has no label resources
    set_vom(label=0)
    d = R.gpu_raycast.variant_defines(desc_from_scene(fab).volumes[0], desc_alone.settings)
    assert "USE_VOM_LABEL" not in d and "USE_LABELS" not in d
    assert [o[1] for o in R.gpu_raycast.outputs(d)] == ["out_vom"]
    vom = fab.addon.effects.vom
    assert R.gpu_raycast.effect_resources(vom.EFFECT, "PUSH", d) == vom.PUSH
