"""samples/phantoms.py: shapes, determinism, value ranges, label anatomy, documented markers, NIfTI output."""
import time

import numpy as np
import pytest

from samples import generate, phantoms


@pytest.fixture(scope="module")
def torso128():
    return phantoms.torso(128)


def _world(aff, idx_kji):
    """LPS mm of (k, j, i) index rows."""
    ijk = np.asarray(idx_kji, float)[:, ::-1]
    return ijk @ aff[:3, :3].T + aff[:3, 3]


def _centroid_lps(aff, mask):
    return _world(aff, np.argwhere(mask)).mean(axis=0)


def _check_affine_centred(aff, shape):
    assert aff.shape == (4, 4)
    assert np.allclose(aff[3], [0, 0, 0, 1])
    assert np.all(np.diag(aff)[:3] > 0)
    assert np.allclose(aff[:3, :3], np.diag(np.diag(aff)[:3]))
    centre = np.array([(s - 1) / 2 for s in shape[::-1]] + [1.0])
    assert np.allclose((aff @ centre)[:3], 0.0)


@pytest.mark.parametrize("n", [32, 64])
def test_shapes_dtypes_meta(n):
    for fn in (phantoms.shepp_logan_3d, phantoms.mri_head, phantoms.vessel_tree):
        a, aff, meta = fn(n)
        assert a.shape == (n, n, n)
        _check_affine_centred(aff, a.shape)
        assert {"modality", "units", "description"} <= set(meta)
    assert phantoms.shepp_logan_3d(n)[0].dtype == np.int16
    assert phantoms.mri_head(n)[0].dtype == np.uint16
    assert phantoms.vessel_tree(n)[0].dtype == np.int16
    hu, lab, aff, meta = phantoms.torso(n)
    assert hu.shape == lab.shape == (n, (3 * n) // 4, n)
    assert hu.dtype == np.int16 and lab.dtype == np.uint8
    _check_affine_centred(aff, hu.shape)
    sx, sy, sz = np.diag(aff)[:3]
    assert sx == sy and sz > sx  # thicker slices, like a clinical CT
    assert meta["modality"] == "CT" and meta["units"] == "HU"
    assert set(meta["labels"]) == set(range(8)) == set(meta["label_colors"])
    assert all(len(c) == 3 and all(0 <= v <= 1 for v in c) for c in meta["label_colors"].values())


def test_head_spacing_default_makes_a_200mm_skull():
    a, aff, meta = phantoms.shepp_logan_3d(128)
    skull = a > -500
    cols = np.nonzero(skull.any(axis=(0, 1)))[0]
    assert 190 <= (cols.max() - cols.min() + 1) * aff[0, 0] <= 210
    a2, aff2, _ = phantoms.shepp_logan_3d(64, spacing=3.0)
    assert np.allclose(np.diag(aff2)[:3], 3.0)


def test_determinism():
    for fn in (phantoms.mri_head, phantoms.vessel_tree, phantoms.shepp_logan_3d):
        a1, f1, _ = fn(48)
        a2, f2, _ = fn(48)
        assert np.array_equal(a1, a2) and np.array_equal(f1, f2)
    t1, l1, _, _ = phantoms.torso(48, seed=3)
    t2, l2, _, _ = phantoms.torso(48, seed=3)
    assert np.array_equal(t1, t2) and np.array_equal(l1, l2)
    t3, l3, _, _ = phantoms.torso(48, seed=4)
    assert not np.array_equal(t1, t3) and np.array_equal(l1, l3)  # noise changes, anatomy does not
    assert not np.array_equal(phantoms.vessel_tree(48, seed=1)[0], phantoms.vessel_tree(48, seed=2)[0])
    assert not np.array_equal(phantoms.mri_head(48, seed=1)[0], phantoms.mri_head(48, seed=2)[0])


def test_shepp_logan_values():
    a, aff, meta = phantoms.shepp_logan_3d(128)
    assert meta["modality"] == "CT" and meta["units"] == "HU"
    assert a.min() == -1000 and a.max() == phantoms.CT_MARKER_HU
    values = set(np.unique(a).tolist())
    assert values <= {-1000, 1200, 35, 5, 70, 105, 140, 40, phantoms.CT_MARKER_HU}
    n = a.shape[0]
    assert a[n // 2, n // 2, n // 2] == 35 or a[n // 2, n // 2, n // 2] == 5  # centre: brain/ventricle edge
    scale = meta["phantom_scale_mm"]

    def at(X, Y, Z):  # phantom coordinates (X left, Y anterior, Z superior) -> voxel value
        i, j, k = np.rint(phantoms.lps_to_index(aff, (X * scale, -Y * scale, Z * scale))).astype(int)
        return a[k, j, i]
    assert at(0.22, 0.0, 0.0) == 5        # left ventricle
    assert at(-0.22, 0.0, 0.0) == 5       # right ventricle
    assert at(0.0, 0.35, -0.15) == 70     # anterior blob
    assert at(0.0, 0.1, 0.25) == 70
    assert at(0.0, -0.5, 0.0) == 35       # brain
    assert at(0.68, 0.0, 0.0) == 1200     # skull, patient left
    assert at(0.0, 0.0, 0.95) == -1000    # air above the head
    assert (a == 1200).sum() > 0.02 * a.size


@pytest.mark.parametrize("which", ["ct", "mr"])
def test_head_marker_is_left_anterior_superior(which):
    if which == "ct":
        a, aff, meta = phantoms.shepp_logan_3d(128)
        mask = a >= phantoms.CT_MARKER_HU
    else:
        a, aff, meta = phantoms.mri_head(128)
        mask = a >= 985
    m = meta["marker"]
    c = _centroid_lps(aff, mask)
    assert c[0] > 30 and c[1] < -30 and c[2] > 30          # +x left, -y anterior, +z superior
    assert np.linalg.norm(c - np.array(m["lps_mm"])) < 0.35 * m["radius_mm"] + aff[0, 0]
    i, j, k = np.rint(m["index_ijk"]).astype(int)
    assert a[k, j, i] >= (phantoms.CT_MARKER_HU if which == "ct" else 950)
    # the mirror image of the marker (patient right) holds no such bead
    im = a.shape[2] - 1 - i
    assert a[k, j, im] < (1500 if which == "ct" else 950)


def test_mri_head_contrast():
    a, aff, meta = phantoms.mri_head(128)
    assert meta["modality"] == "MR" and meta["units"] == ""
    assert a.dtype == np.uint16 and a.max() <= 1100
    scale = meta["phantom_scale_mm"]

    def at(X, Y, Z, r=1):
        i, j, k = np.rint(phantoms.lps_to_index(aff, (X * scale, -Y * scale, Z * scale))).astype(int)
        return float(a[k - r:k + r + 1, j - r:j + r + 1, i - r:i + r + 1].mean())
    air, ventricle, white = at(0.0, 0.0, 0.97), at(0.22, 0.0, 0.0), at(0.0, -0.3, 0.3)
    skull, fat = at(0.0, 0.0, 0.795, 0), at(0.0, 0.0, 0.83, 0)
    assert air < 40 and ventricle < 200 and skull < 200
    assert white > 700 and fat > 700
    gray = np.median(a[(a > 460) & (a < 580)])
    assert gray < white - 150


def test_torso_labels_and_hu(torso128):
    hu, lab, aff, meta = torso128
    present = set(np.unique(lab).tolist())
    assert present == set(range(8))
    for lid, (lo, hi) in phantoms.TORSO_HU_RANGES.items():
        v = hu[lab == lid]
        assert v.size > 50, lid
        assert lo <= v.min() and v.max() <= hi, (lid, meta["labels"][lid], v.min(), v.max())
    assert hu[lab == 1].mean() > -80   # mostly soft tissue, some fat
    assert -870 < hu[lab == 7].mean() < -820
    counts = np.bincount(lab.ravel(), minlength=8)
    assert counts[7] > counts[4] > counts[6] and counts[1] > counts[7]


def test_torso_anatomy(torso128):
    hu, lab, aff, meta = torso128
    heart = _centroid_lps(aff, lab == 4)
    assert heart[0] > 10 and heart[1] < -5        # left and anterior
    spine = _centroid_lps(aff, lab == 3)
    assert abs(spine[0]) < 3 and spine[1] > 30    # midline, posterior
    assert spine[1] > heart[1] + 40
    lungs = np.argwhere(lab == 7)
    lx = _world(aff, lungs)[:, 0]
    assert (lx > 20).sum() > 0.3 * len(lx) and (lx < -20).sum() > 0.3 * len(lx)
    kid = np.argwhere(lab == 6)
    kw = _world(aff, kid)
    left, right = kw[kw[:, 0] > 0], kw[kw[:, 0] < 0]
    assert len(left) > 100 and len(right) > 100
    assert right[:, 2].mean() < left[:, 2].mean()   # the right kidney sits lower
    assert kw[:, 1].mean() > 20                      # posterior
    aorta = _world(aff, np.argwhere(lab == 5))
    assert aorta[:, 2].max() > heart[2] + 60         # arch and branches above the heart
    assert aorta[:, 2].min() < -150                  # descends into the abdomen
    # ribs at several heights, on both sides
    rz = _world(aff, np.argwhere(lab == 2))
    assert len(np.unique(np.round(rz[:, 2]))) > 20
    assert (rz[:, 0] > 60).any() and (rz[:, 0] < -60).any()
    # outside the body is air
    assert lab[:, 0, 0].max() == 0 and hu[:, 0, 0].max() <= -950


def test_vessel_tree_values_and_depth_overlap():
    a, aff, meta = phantoms.vessel_tree(128)
    assert meta["modality"] == "CT" and meta["units"] == "HU"
    assert 0 <= a.min() and a.max() <= 520
    bg = np.median(a)
    assert 35 <= bg <= 45
    vessel = a > 200
    assert 0.002 < vessel.mean() < 0.1
    assert a.max() > 400
    # overlapping in depth: many rays along y (AP) cross two or more separate vessels
    v = a > 150
    runs = (np.diff(v.astype(np.int8), axis=1) == 1).sum(axis=1) + v[:, 0, :]
    assert (runs >= 2).sum() > 200
    # the thin branches are fainter than the trunk (as in CTA: values 200-500 HU)
    assert np.percentile(a[vessel], 10) < 300


def test_corner_marker():
    n = 32
    a, aff, meta = phantoms.corner_marker(n)
    assert a.dtype == np.float32 and a.shape == (n, n, n)
    c = n // 4
    assert np.all(a[n - c:, :c, n - c:] == 1.0)
    assert a[n - 1, 0, n - 1] == 1.0 and a[0, 0, 0] == 0.0 and a[n - 1, 0, 0] == 0.0 and a[0, n - 1, n - 1] == 0
    bead = a == 0.5
    k, j, i = np.argwhere(bead).mean(axis=0)
    assert i > 0.75 * n and j < 0.25 * n and k < 0.25 * n
    assert np.allclose([i, j, k], meta["bead"]["centre_ijk"], atol=0.5)
    assert bead.sum() < (a == 1.0).sum()
    # no flip or axis swap maps the volume onto itself
    for t in (a[::-1], a[:, ::-1], a[:, :, ::-1], a.transpose(2, 1, 0), a.transpose(1, 0, 2), a.transpose(0, 2, 1)):
        assert not np.array_equal(t, a)
    cube = _centroid_lps(aff, a == 1.0)
    assert cube[0] > 0 and cube[1] < 0 and cube[2] > 0  # left-anterior-superior


def test_two_bars():
    n = 64
    a, aff, meta = phantoms.two_bars(n)
    front, back = meta["bars"]["front"], meta["bars"]["back"]
    assert front["value"] < back["value"]
    assert front["k"][0] > back["k"][1]  # the front bar is nearer +z
    for bar in (front, back):
        sl = a[bar["k"][0]:bar["k"][1], bar["j"][0]:bar["j"][1], bar["i"][0]:bar["i"][1]]
        assert np.all(sl == bar["value"])
    assert set(np.unique(a).tolist()) == {0.0, 0.5, 1.0}
    mip = a.max(axis=0)
    m = n // 2
    assert mip[m, m] == 1.0                        # back bar wins the MIP at the crossing
    assert mip[m, n // 8 + 1] == 0.5 and mip[n // 8 + 1, m] == 1.0
    # front-to-back along -z: the first non-zero sample at the crossing is the front bar
    col = a[::-1, m, m]
    assert col[np.nonzero(col)[0][0]] == 0.5


def test_sphere_analytic():
    """The sphere against its definition written out here (not phantoms.sphere_value): at each voxel centre, r mm
    from the centre index (n-1)/2 (1 mm voxels), 1 for r <= R - f, (R - r)/f on the ramp, 0 beyond R; and its
    mass (the voxel sum, 1 mm^3 each) against the exact integral of that profile, 4/3 pi R0^3 + (4 pi / f)
    [R r^3/3 - r^4/4] from R0 = R - f to R (the lattice sum differs by 3e-5 at n = 32, 1e-4 at n = 33)."""
    for n in (32, 33):
        a, aff, meta = phantoms.sphere(n)
        R, f = 0.375 * n, n / 8.0
        assert (meta["sphere"]["radius"], meta["sphere"]["falloff"]) == (R, f)
        c = (n - 1) / 2.0
        assert np.allclose(aff @ np.array([c, c, c, 1.0]), [0, 0, 0, 1]) and np.allclose(np.abs(aff[:3, :3]), np.eye(3))
        k, j, i = np.indices(a.shape, dtype=np.float64)
        r = np.sqrt((i - c) ** 2 + (j - c) ** 2 + (k - c) ** 2)
        want = np.where(r <= R - f, 1.0, np.where(r >= R, 0.0, (R - r) / f))
        assert np.abs(a - want).max() < 1e-6, n
        R0 = R - f
        exact = 4 / 3 * np.pi * R0 ** 3 + 4 * np.pi / f * ((R ** 4 / 3 - R ** 4 / 4) - (R * R0 ** 3 / 3 - R0 ** 4 / 4))
        assert abs(a.astype(np.float64).sum() / exact - 1.0) < 3e-4, (n, a.sum(), exact)
        assert a.max() == 1.0 and a[0, 0, 0] == 0.0
        assert np.array_equal(a, a[::-1]) and np.array_equal(a, a.transpose(2, 1, 0))


def test_generate_writes_nifti_round_trip(tmp_path):
    import nibabel as nib
    files = generate.main(tmp_path, n=32)
    names = {p.name for p in files}
    assert {"shepp_logan.nii.gz", "torso.nii.gz", "torso_labels.nii.gz", "vessels.nii.gz",
            "mri_head.nii.gz", "corner_marker.nii.gz", "two_bars.nii.gz", "sphere.nii.gz"} <= names
    for p in files:
        assert p.exists() and p.with_name(p.name.replace(".nii.gz", ".json")).exists()
    ras_to_lps = np.diag([-1.0, -1.0, 1.0, 1.0])

    def load(name):
        img = nib.load(str(tmp_path / name))
        return np.asarray(img.dataobj).transpose(2, 1, 0), ras_to_lps @ img.affine, img
    a, aff, img = load("shepp_logan.nii.gz")
    a0, aff0, _ = phantoms.shepp_logan_3d(32, antialias=True)
    assert np.array_equal(a, a0) and np.allclose(aff, aff0) and a.dtype == np.int16
    assert nib.aff2axcodes(img.affine) == ("L", "P", "S")
    l, laff, limg = load("torso_labels.nii.gz")
    assert np.array_equal(l, phantoms.torso(32)[1]) and l.dtype == np.uint8
    assert limg.header.get_intent()[0] == "label"
    c, caff, _ = load("corner_marker.nii.gz")
    assert np.array_equal(c, phantoms.corner_marker()[0])


def test_generators_at_128():
    """Each generator at 128: the requested grid, finite values (the time is printed, not asserted)."""
    for name, fn in (("shepp_logan_3d", phantoms.shepp_logan_3d), ("mri_head", phantoms.mri_head),
                     ("torso", phantoms.torso), ("vessel_tree", phantoms.vessel_tree)):
        t = time.perf_counter()
        arr = np.asarray(fn(128)[0])
        print(f"{name}(128): {time.perf_counter() - t:.2f} s")
        assert arr.ndim == 3 and max(arr.shape) == 128 and np.isfinite(arr).all(), (name, arr.shape)


def test_antialias_is_partial_volume_of_the_same_phantom():
    """The anti-aliased head is the sub-voxel mean of the sharp one: same interior values, smooth edges."""
    sharp = phantoms.shepp_logan_3d(48)[0].astype(np.float64)
    aa = phantoms.shepp_logan_3d(48, antialias=True)[0].astype(np.float64)
    interior = np.ones_like(sharp, bool)
    for ax in range(3):  # voxels whose 6 neighbours share their value keep it exactly
        for sh in (-1, 1):
            interior &= np.roll(sharp, sh, axis=ax) == sharp
    # (a sub-voxel sample may still cross a surface that passes a voxel diagonally: allow a few)
    assert np.mean(aa[interior] == sharp[interior]) > 0.995
    edges = ~interior
    assert np.mean(aa[edges] != sharp[edges]) > 0.3   # edges take intermediate values
    assert aa.min() >= sharp.min() and aa.max() <= sharp.max()
