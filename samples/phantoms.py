"""Synthetic phantoms: pure numpy, deterministic, fast (vectorised; slab-wise over z to bound memory).

Conventions (docs/architecture.md): arrays are C-ordered ``(nz, ny, nx)`` indexed ``[k, j, i]``; ``affine`` maps
the voxel-centre index ``(i, j, k, 1)`` to patient millimetres in **LPS** (+x patient left, +y posterior,
+z superior). Every affine here is diagonal with positive spacing and puts the volume centre at (0, 0, 0) mm,
so +i = patient left, +j = posterior, +k = superior.

Every generator returns ``(array, affine, meta)`` (``torso`` returns ``(array, labels, affine, meta)``); ``meta``
is JSON-able: ``modality``, ``units``, ``description`` and, for label volumes, ``labels`` (id -> name) and
``label_colors`` (id -> [r, g, b] in 0..1). Extra keys document geometry that tests rely on (``marker``,
``bars``, ``sphere`` ...), always in LPS millimetres and/or voxel indices.

Generators:
  shepp_logan_3d  CT head (int16 HU) from the 3D modified Shepp-Logan table + a dense marker bead (LAS).
  mri_head        T1-like MR head (uint16) on the same geometry + a bright vitamin-E-capsule-like marker (LAS).
  torso           CT torso (int16 HU) + uint8 labels (TORSO_LABELS).
  vessel_tree     CT-angiography-like branching vessels (int16 HU) for MIP.
  corner_marker, two_bars, sphere   tiny float32 test volumes for renderer tests.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["shepp_logan_3d", "mri_head", "torso", "vessel_tree", "corner_marker", "two_bars", "sphere",
           "sphere_value", "TORSO_LABELS", "TORSO_LABEL_COLORS", "TORSO_HU_RANGES", "SHEPP_LOGAN_MODIFIED",
           "lps_to_index"]

_MAX_SLAB_VOXELS = 1 << 21  # ~2 M voxels per slab: a few float32 temporaries of 8 MB each


# ----------------------------------------------------------------------------------------------- helpers
def _grid(shape, spacing):
    """Diagonal LPS affine centring the volume at the origin, and the 1D mm coordinates of each axis."""
    nz, ny, nx = shape
    sx, sy, sz = (float(s) for s in spacing)
    origin = (-(nx - 1) / 2 * sx, -(ny - 1) / 2 * sy, -(nz - 1) / 2 * sz)
    aff = np.eye(4)
    aff[0, 0], aff[1, 1], aff[2, 2] = sx, sy, sz
    aff[:3, 3] = origin
    xs = origin[0] + sx * np.arange(nx)
    ys = origin[1] + sy * np.arange(ny)
    zs = origin[2] + sz * np.arange(nz)
    return aff, xs, ys, zs


def _slabs(shape):
    nz, ny, nx = shape
    step = max(1, _MAX_SLAB_VOXELS // max(1, ny * nx))
    for k0 in range(0, nz, step):
        yield k0, min(nz, k0 + step)


def lps_to_index(affine, p):
    """(i, j, k) (float) of an LPS point in mm."""
    q = np.linalg.solve(np.asarray(affine, float), np.array([p[0], p[1], p[2], 1.0]))
    return q[:3]


def _smoothstep(e0, e1, x):
    t = np.clip((np.asarray(x, dtype=np.float64) - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _noise(rng, shape, sigma, clip=4.0):
    """Gaussian noise, truncated at +-clip sigma so value ranges stay guaranteed."""
    return np.clip(rng.standard_normal(shape, dtype=np.float32), -clip, clip) * np.float32(sigma)


def _tube(out, xs, ys, zs, p0, p1, r0, r1, v0=1.0, v1=None, profile="hard", support=1.0):
    """Max-composite one capsule (segment p0->p1, radius r0->r1, value v0->v1) into ``out`` in place.

    ``out`` has shape (len(zs), len(ys), len(xs)); xs, ys, zs are ascending mm coordinates. ``profile``:
    'hard' (value inside the radius) or 'gauss' (value * exp(-0.5 (d/sigma)^2), half maximum at the radius,
    evaluated out to ``support`` radii). Only the capsule's bounding box is touched.
    """
    p0 = np.asarray(p0, np.float64)
    p1 = np.asarray(p1, np.float64)
    v1 = v0 if v1 is None else v1
    reach = max(r0, r1) * support
    lo = np.minimum(p0, p1) - reach
    hi = np.maximum(p0, p1) + reach
    i0, i1 = np.searchsorted(xs, lo[0]), np.searchsorted(xs, hi[0], "right")
    j0, j1 = np.searchsorted(ys, lo[1]), np.searchsorted(ys, hi[1], "right")
    k0, k1 = np.searchsorted(zs, lo[2]), np.searchsorted(zs, hi[2], "right")
    if i0 >= i1 or j0 >= j1 or k0 >= k1:
        return
    X = (xs[i0:i1] - p0[0])[None, None, :]
    Y = (ys[j0:j1] - p0[1])[None, :, None]
    Z = (zs[k0:k1] - p0[2])[:, None, None]
    d = p1 - p0
    L2 = float(d @ d)
    t = np.clip((X * d[0] + Y * d[1] + Z * d[2]) / L2, 0.0, 1.0) if L2 > 0 else np.zeros((1, 1, 1))
    dist2 = (X - t * d[0]) ** 2 + (Y - t * d[1]) ** 2 + (Z - t * d[2]) ** 2
    r = r0 + (r1 - r0) * t
    if profile == "hard":
        val = np.where(dist2 <= r * r, v0 + (v1 - v0) * t, 0.0)
    else:
        sigma2 = (r / math.sqrt(2 * math.log(2))) ** 2
        val = (v0 + (v1 - v0) * t) * np.exp(-0.5 * dist2 / sigma2)
        val[dist2 > (support * r) ** 2] = 0.0
    sub = out[k0:k1, j0:j1, i0:i1]
    np.maximum(sub, val.astype(out.dtype, copy=False), out=sub)


def _json_colors(d):
    return {int(k): [float(c) for c in v] for k, v in d.items()}


# -------------------------------------------------------------------------------------- Shepp-Logan head
SHEPP_LOGAN_MODIFIED = (
    # A (additive, modified SL), a, b, c (semi-axes), x0, y0, z0 (centre), phi (deg, about the axial axis)
    (1.0, .6900, .920, .810, 0.0, 0.0, 0.0, 0.0),          # 1 skull outer surface
    (-.8, .6624, .874, .780, 0.0, -.0184, 0.0, 0.0),       # 2 brain (skull inner surface)
    (-.2, .1100, .310, .220, .22, 0.0, 0.0, -18.0),        # 3 ventricle (patient left)
    (-.2, .1600, .410, .280, -.22, 0.0, 0.0, 18.0),        # 4 ventricle (patient right)
    (.1, .2100, .250, .410, 0.0, .35, -.15, 0.0),          # 5 large anterior blob
    (.1, .0460, .046, .050, 0.0, .1, .25, 0.0),            # 6 small lesion
    (.1, .0460, .046, .050, 0.0, -.1, .25, 0.0),           # 7 small lesion
    (.1, .0460, .023, .050, -.08, -.605, 0.0, 0.0),        # 8 tiny posterior lesions (asymmetric in x)
    (.1, .0230, .023, .020, 0.0, -.606, 0.0, 0.0),         # 9
    (.1, .0230, .046, .020, .06, -.605, 0.0, 0.0),         # 10
)
"""The 3D modified Shepp-Logan ellipsoids (Toft's 'modified' intensities, phantom3d / phantominator table).
Phantom coordinates X, Y, Z in [-1, 1]: X = patient left, Y = anterior (the 2D phantom's 'up'), Z = superior.
The table's second Euler angles (theta, psi) are dropped: rotations are phi about Z only, as in the 2D phantom."""

# HU added by each ellipsoid (same role as A): air -1000 -> skull +1200 -> brain 35 -> ventricles 5, lesions 70
_SL_HU = (2200.0, -1165.0, -30.0, -30.0, 35.0, 35.0, 35.0, 35.0, 35.0, 35.0)
_SL_SCALE_MM = 145.0  # mm per phantom unit at the default spacing: skull width 1.38 * 145 = 200 mm
_SL_MARKER_DIR = (0.55, 0.55, 0.63)  # phantom (X left, Y anterior, Z superior): left-anterior-superior
_SL_MARKER_RADIUS = 0.05             # phantom units (7.25 mm at the default spacing)
CT_MARKER_HU = 2000
MR_MARKER_VALUE = 1000


def _sl_axes(n, spacing):
    if spacing is None:
        spacing = 2.0 * _SL_SCALE_MM / n
    spacing = float(spacing)
    aff, xs, ys, zs = _grid((n, n, n), (spacing,) * 3)
    scale = spacing * n / 2.0  # mm per phantom unit: the grid spans exactly [-1, 1] in phantom units
    # phantom coordinates of the voxel centres: X = x / scale, Y = -y / scale (anterior), Z = z / scale
    return aff, xs / scale, -ys / scale, zs / scale, scale


def _ellipsoid_q(X, Y, Z, e, grow=1.0):
    """Normalised radius^2 of ellipsoid e (<= 1 inside), broadcasting X (1,1,nx), Y (1,ny,1), Z (nz,1,1)."""
    _, a, b, c, x0, y0, z0, phi = e
    a, b, c = a * grow, b * grow, c * grow
    dx, dy, dz = X - x0, Y - y0, Z - z0
    if phi:
        cp, sp = math.cos(math.radians(phi)), math.sin(math.radians(phi))
        dx, dy = dx * cp + dy * sp, -dx * sp + dy * cp
    return (dx / a) ** 2 + (dy / b) ** 2 + (dz / c) ** 2


def _marker_centre(grow=1.0):
    """Phantom coordinates of the marker bead's centre: on the surface of ellipsoid 1 (scaled by grow)."""
    d = np.asarray(_SL_MARKER_DIR, float)
    d /= np.linalg.norm(d)
    a, b, c = (v * grow for v in SHEPP_LOGAN_MODIFIED[0][1:4])
    t = 1.0 / math.sqrt((d[0] / a) ** 2 + (d[1] / b) ** 2 + (d[2] / c) ** 2)
    return d * t


def _marker_meta(aff, scale, centre_ph, radius_ph, value):
    lps = [float(centre_ph[0] * scale), float(-centre_ph[1] * scale), float(centre_ph[2] * scale)]
    return {"lps_mm": lps, "index_ijk": [float(v) for v in lps_to_index(aff, lps)],
            "radius_mm": float(radius_ph * scale), "value": value,
            "where": "patient left-anterior-superior, on the outer surface of the head"}


def _in_bead(X, Y, Z, centre_ph):
    """The marker bead (radius _SL_MARKER_RADIUS around centre_ph, phantom coordinates) at the points X, Y, Z."""
    return (X - centre_ph[0]) ** 2 + (Y - centre_ph[1]) ** 2 + (Z - centre_ph[2]) ** 2 <= _SL_MARKER_RADIUS ** 2


def _head_meta(modality, units, description, aff, scale, centre_ph, marker_value, **more):
    """The meta of a Shepp-Logan head: modality, units, description, its marker bead (``marker_value`` at
    centre_ph), ``more`` (the tissue values...) and the phantom's scale."""
    return {"modality": modality, "units": units, "description": description,
            "marker": _marker_meta(aff, scale, centre_ph, _SL_MARKER_RADIUS, marker_value), **more,
            "phantom_scale_mm": float(scale)}


def _supersampled(fn, X1, Y1, Z1, k0, k1, antialias):
    """fn(X, Y, Z) -> float32 slab; with antialias, the mean over 2x2x2 sub-voxel positions (partial-volume
    effect of a real scanner: smooth edges instead of voxel terraces in gradient-shaded renders)."""
    X, Y, Z = X1[None, None, :], Y1[None, :, None], Z1[k0:k1, None, None]
    if not antialias:
        return fn(X, Y, Z)
    hx, hy, hz = (abs(float(a[1] - a[0])) / 4 if len(a) > 1 else 0.0 for a in (X1, Y1, Z1))
    acc = None
    for sx in (-hx, hx):
        for sy in (-hy, hy):
            for sz in (-hz, hz):
                v = fn(X + sx, Y + sy, Z + sz)
                acc = v if acc is None else acc + v
    return acc * np.float32(0.125)


def shepp_logan_3d(n=128, spacing=None, antialias=False):
    """3D modified Shepp-Logan head as CT: int16 HU, shape (n, n, n), isotropic ``spacing`` mm.

    Default spacing 290/n mm makes the skull 200 mm wide (x), 267 mm long (y), 235 mm tall (z).
    Values: air -1000, skull +1200, brain 35, ventricles 5, lesions 70 (105 where two overlap), and a dense bead
    (``CT_MARKER_HU`` = 2000) centred on the skull's outer surface at the patient's left-anterior-superior
    (``meta['marker']``): the table itself is only subtly asymmetric, the bead makes flips obvious.
    No noise (analytic). ``antialias`` averages 2x2x2 sub-voxel samples (partial-volume edges).
    """
    n = int(n)
    aff, X1, Y1, Z1, scale = _sl_axes(n, spacing)
    out = np.empty((n, n, n), np.int16)
    mc = _marker_centre()

    def slab(X, Y, Z):
        hu = np.full(np.broadcast_shapes(X.shape, Y.shape, Z.shape), -1000.0, np.float32)
        for e, add in zip(SHEPP_LOGAN_MODIFIED, _SL_HU):
            hu[_ellipsoid_q(X, Y, Z, e) <= 1.0] += add
        hu[_in_bead(X, Y, Z, mc)] = CT_MARKER_HU
        return hu
    for k0, k1 in _slabs(out.shape):
        out[k0:k1] = np.rint(_supersampled(slab, X1, Y1, Z1, k0, k1, antialias)).astype(np.int16)
    return out, aff, _head_meta(
        "CT", "HU", "3D modified Shepp-Logan head phantom in HU (air -1000, skull 1200, brain 35, ventricles 5, "
        "lesions 70) with a 2000 HU marker bead at the patient's left-anterior-superior", aff, scale, mc, CT_MARKER_HU,
        hu={"air": -1000, "skull": 1200, "brain": 35, "ventricles": 5, "lesions": 70})


def mri_head(n=128, seed=0, spacing=None, antialias=False):
    """T1-weighted-like MR head on the Shepp-Logan geometry: uint16, shape (n, n, n), modality 'MR'.

    Layers from outside in: air ~0 (Rician noise floor), skin 350, scalp fat 800, skull 60 (dark),
    CSF 120 (dark), cortex gray matter 520, folded white matter 780, ventricles (CSF) 120, deep gray (table
    ellipsoid 5) 600, lesions (ellipsoids 6-10) 900, and a bright 1000 bead (a vitamin-E-capsule-like skin
    marker, ``meta['marker']``) on the scalp at the patient's left-anterior-superior. Rician noise sigma 10.
    """
    n = int(n)
    rng = np.random.default_rng(seed)
    aff, X1, Y1, Z1, scale = _sl_axes(n, spacing)
    skull, brain = SHEPP_LOGAN_MODIFIED[0], SHEPP_LOGAN_MODIFIED[1]
    out = np.empty((n, n, n), np.uint16)
    scalp_grow = 1.07
    mc = _marker_centre(scalp_grow)
    sigma = 10.0

    def slab(X, Y, Z):
        s = np.zeros(np.broadcast_shapes(X.shape, Y.shape, Z.shape), np.float32)
        q_scalp = _ellipsoid_q(X, Y, Z, skull, scalp_grow)
        s[q_scalp <= 1.0] = 350.0
        s[_ellipsoid_q(X, Y, Z, skull, 1.035) <= 1.0] = 800.0
        s[_ellipsoid_q(X, Y, Z, skull) <= 1.0] = 60.0
        s[_ellipsoid_q(X, Y, Z, brain) <= 1.0] = 120.0
        qb = _ellipsoid_q(X, Y, Z, brain, 0.95)
        s[qb <= 1.0] = 520.0
        # white matter: a shrunken brain ellipsoid whose surface is folded (gyri) by a smooth angular pattern
        dx, dy, dz = X - brain[4], Y - brain[5], Z - brain[6]
        az = np.arctan2(dy, dx)
        el = np.arctan2(dz, np.sqrt(dx * dx + dy * dy))
        fold = 0.045 * np.sin(11 * az) * np.cos(9 * el) + 0.025 * np.sin(17 * el + 3 * az)
        s[np.sqrt(qb) <= 0.87 + fold] = 780.0
        for e in SHEPP_LOGAN_MODIFIED[2:4]:
            s[_ellipsoid_q(X, Y, Z, e) <= 1.0] = 120.0
        s[_ellipsoid_q(X, Y, Z, SHEPP_LOGAN_MODIFIED[4]) <= 1.0] = 600.0
        for e in SHEPP_LOGAN_MODIFIED[5:]:
            s[_ellipsoid_q(X, Y, Z, e) <= 1.0] = 900.0
        s[_in_bead(X, Y, Z, mc)] = MR_MARKER_VALUE
        s *= (1.0 + 0.04 * Z).astype(np.float32)  # a mild receive-coil bias field along z
        return s
    for k0, k1 in _slabs(out.shape):
        shape = (k1 - k0, n, n)
        s = _supersampled(slab, X1, Y1, Z1, k0, k1, antialias)
        re = s + _noise(rng, shape, sigma)
        im = _noise(rng, shape, sigma)
        out[k0:k1] = np.rint(np.sqrt(re * re + im * im)).astype(np.uint16)
    return out, aff, _head_meta(
        "MR", "", "T1-like MR head on the Shepp-Logan geometry: scalp fat bright, skull and CSF dark, gray 520 / "
        "white 780, bright lesions, a bright skin marker at the patient's left-anterior-superior; Rician noise",
        aff, scale, mc, MR_MARKER_VALUE, intensities={"air": 0, "skin": 350, "fat": 800, "skull": 60, "csf": 120,
                                                      "gray": 520, "white": 780, "deep_gray": 600, "lesions": 900},
        seed=int(seed))


# ------------------------------------------------------------------------------------------------ torso
TORSO_LABELS = {0: "background", 1: "body", 2: "ribs", 3: "spine", 4: "heart", 5: "aorta", 6: "kidneys",
                7: "lungs"}
TORSO_LABEL_COLORS = {0: [0.0, 0.0, 0.0], 1: [0.93, 0.76, 0.64], 2: [0.95, 0.93, 0.85],
                      3: [0.90, 0.86, 0.70], 4: [0.80, 0.20, 0.20], 5: [0.90, 0.10, 0.15],
                      6: [0.60, 0.30, 0.55], 7: [0.55, 0.75, 0.95]}
TORSO_HU_RANGES = {0: (-1024, -950), 1: (-150, 110), 2: (650, 1250), 3: (40, 950), 4: (0, 300),
                   5: (260, 340), 6: (90, 190), 7: (-920, -760)}
"""Guaranteed HU range of each label's voxels (noise is truncated at 4 sigma = 24 HU)."""

_TORSO_NOISE = 6.0
_RIB_DROP = 75.0  # mm a rib descends from the spine to its anterior end


def _body_shape(z):
    """Body cross-section (semi-axes a, b and y-centre) as the trunk narrows into the neck above z=140."""
    t = _smoothstep(140.0, 195.0, z)
    return 160 - 100 * t, 110 - 55 * t, 15 * t


def _spine_y(z):
    """y (mm, posterior +) of the vertebral-body axis: straight in the trunk, coming forward in the neck."""
    return 42.0 - 14.0 * _smoothstep(120.0, 200.0, z)


def _aorta_segments():
    """Centre-line capsules (p0, p1, r0, r1) of the aorta: ascending, arch, descending and three arch branches."""
    A = np.array([-10.0, -15.0, 95.0])  # top of the ascending aorta (patient right, anterior)
    D = np.array([30.0, 26.0, 95.0])    # top of the descending aorta (patient left, posterior)
    segs = [((-4.0, -22.0, 20.0), tuple(A), 14.0, 14.0)]
    C = (A + D) / 2
    e1 = (D - A) / np.linalg.norm(D - A)
    R = float(np.linalg.norm(D - A) / 2)
    ez = np.array([0.0, 0.0, 1.0])
    taus = np.linspace(0, math.pi, 13)
    arch = [C - R * math.cos(t) * e1 + R * math.sin(t) * ez for t in taus]
    for i in range(12):
        r0 = 14.0 - 2.0 * i / 12
        segs.append((tuple(arch[i]), tuple(arch[i + 1]), r0, r0 - 2.0 / 12))
    zs = np.linspace(95.0, -260.0, 12)
    w = _smoothstep(60.0, -120.0, zs)
    xs, ys = 30.0 + (13.0 - 30.0) * w, 26.0 + (4.0 - 26.0) * w
    rs = 12.0 - 1.5 * w
    for i in range(11):
        segs.append(((xs[i], ys[i], zs[i]), (xs[i + 1], ys[i + 1], zs[i + 1]), rs[i], rs[i + 1]))
    # brachiocephalic (to patient right), left common carotid, left subclavian: up into the neck
    for tau, top, r in ((0.33 * math.pi, (-22.0, 12.0, 260.0), 6.0), (0.5 * math.pi, (8.0, 5.0, 260.0), 4.5),
                        (0.66 * math.pi, (42.0, 22.0, 200.0), 4.5)):
        p = C - R * math.cos(tau) * e1 + R * math.sin(tau) * ez
        segs.append((tuple(p), top, r, r * 0.85))
    return segs


def _kidney(x, y, z, side, centre, semi=(30.0, 22.0, 55.0), tilt=15.0, hilum=30.0):
    """(inside, normalised radius) of a bean-shaped kidney; side +1 = patient left, -1 = right."""
    cx, cy, cz = centre
    dx, dy, dz = (x - cx) * side, y - cy, z - cz  # +dx is lateral for both sides
    t = math.radians(tilt)  # upper pole medial
    dx, dz = dx * math.cos(t) + dz * math.sin(t), -dx * math.sin(t) + dz * math.cos(t)
    h = math.radians(hilum)  # hilum (medial side) turned to face anteriorly
    dx, dy = dx * math.cos(h) + dy * math.sin(h), -dx * math.sin(h) + dy * math.cos(h)
    a, b, c = semi
    rho = np.sqrt((dx / a) ** 2 + (dy / b) ** 2 + (dz / c) ** 2)
    notch = ((dx + a * 0.95) / (0.5 * a)) ** 2 + (dy / (0.6 * b)) ** 2 + (dz / (0.45 * c)) ** 2 <= 1.0
    return (rho <= 1.0) & ~notch, rho


def torso(n=128, seed=0):
    """Synthetic chest/abdomen CT with labels: returns (hu int16, labels uint8, affine, meta).

    Shape (nz, ny, nx) = (n, 3n/4, n); in-plane spacing 380/n mm (380 x 285 mm field of view), slices
    1.25x thicker (475 mm along z, from the kidneys to the neck). Structures and HU (plus truncated Gaussian
    noise, sigma 6 HU, seeded): air -1000; body (label 1): skin 20, subcutaneous fat -100, muscle 45, soft tissue
    35, liver 60, spleen 50, spinal canal 10 / cord 30; ribs (2): 10 pairs of sloping curved bars, marrow 700 ->
    cortex 1200; spine (3): vertebral bodies 250 with 900 rims, 80 HU discs, arches/processes 700; heart (4):
    myocardium 45 around a 250 HU contrast blood pool, anterior-left; aorta (5): 300 HU tube with the arch and
    three arch branches; kidneys (6): cortex 160 / medulla 120, posterior-lateral, the right one lower;
    lungs (7): -850 (a slight anterior-posterior gradient). ``TORSO_HU_RANGES`` holds each label's HU bounds.
    """
    n = int(n)
    nx, ny, nz = n, max(2, (3 * n) // 4), n
    s = 380.0 / n
    aff, xs, ys, zs = _grid((nz, ny, nx), (s, s, 1.25 * s))
    rng = np.random.default_rng(seed)
    hu_out = np.empty((nz, ny, nx), np.int16)
    lab_out = np.empty((nz, ny, nx), np.uint8)
    aorta_segs = _aorta_segments()
    rib_levels = np.linspace(172.0, -8.0, 10)  # z of each rib pair at the spine
    X, Y = xs[None, None, :], ys[None, :, None]
    for k0, k1 in _slabs(hu_out.shape):
        z1 = zs[k0:k1]
        Z = z1[:, None, None]
        shape = (k1 - k0, ny, nx)
        hu = np.full(shape, -1000.0, np.float32)
        lab = np.zeros(shape, np.uint8)

        def paint(mask, value, label):
            hu[mask] = value if np.isscalar(value) else value[mask]
            lab[mask] = label

        # body, with depth below the skin from the ellipse (approximate normal distance)
        a, b, cy = (v[:, None, None] for v in _body_shape(z1))
        dyb = Y - cy
        rho = np.sqrt((X / a) ** 2 + (dyb / b) ** 2)
        rloc = np.sqrt(X ** 2 + dyb ** 2) / np.maximum(rho, 1e-6)
        depth = (1.0 - rho) * rloc
        body = rho <= 1.0
        fat_t = 14.0 + 4.0 * np.cos(3.0 * np.arctan2(dyb, X)) + 6.0 * _smoothstep(-20.0, -150.0, Z)
        paint(body, 35.0, 1)
        hu[body & (depth < fat_t + 14.0)] = 45.0    # muscle
        hu[body & (depth < fat_t)] = -100.0          # subcutaneous fat
        hu[body & (depth < 2.5)] = 20.0              # skin
        # liver (right upper abdomen) and spleen (left, posterior)
        liver = ((X + 55) / 85) ** 2 + ((Y - 0) / 80) ** 2 + ((Z + 95) / 75) ** 2 <= 1.0
        hu[liver & body & (depth > fat_t + 14)] = 60.0
        spleen = ((X - 85) / 35) ** 2 + ((Y - 35) / 45) ** 2 + ((Z + 80) / 50) ** 2 <= 1.0
        hu[spleen & body & (depth > fat_t + 14)] = 50.0

        # lungs: the thoracic cavity inside the rib cage, lateral to the mediastinum, above the diaphragm
        ar, br = a - 45.0, b - 42.0
        cav = (X / ar) ** 2 + ((Y - cy - 3.0) / br) ** 2 <= 1.0
        lungs = np.zeros(shape, bool)
        z_apex = 185.0 - 0.014 * (np.abs(X) - 45.0) ** 2
        for side, dome in ((-1.0, -20.0), (1.0, -35.0)):
            zd = dome - 70.0 * (((X - side * 70.0) / 70.0) ** 2 + (Y / 80.0) ** 2)
            medial = 14.0 + 22.0 * np.exp(-((Y + 30.0) / 45.0) ** 2)  # the mediastinum widens anteriorly
            lungs |= cav & (X * side > medial) & (Z > zd) & (Z < z_apex)
        grad = -875.0 + 50.0 * _smoothstep(-80.0, 80.0, Y)  # dependent (posterior) lung slightly denser
        # heart: a rotated ellipsoid (long axis to the left-anterior-inferior), myocardium around blood pools
        hx, hy, hz = X - 25.0, Y + 25.0, Z - 25.0
        c1, s1 = math.cos(math.radians(35)), math.sin(math.radians(35))
        u, v = hx * c1 + hy * (-s1), hx * s1 + hy * c1
        c2, s2 = math.cos(math.radians(-25)), math.sin(math.radians(-25))
        u, w = u * c2 + hz * s2, -u * s2 + hz * c2
        hrho = np.sqrt((u / 58.0) ** 2 + (v / 42.0) ** 2 + (w / 46.0) ** 2)
        heart = hrho <= 1.0
        lungs &= hrho > 1.12  # a rim of mediastinal tissue round the heart
        paint(lungs, np.broadcast_to(grad, shape), 7)
        paint(heart, 45.0, 4)
        hu[heart & (hrho < 0.8) & (np.abs(v + 0.15 * u) > 5.0)] = 250.0  # chambers either side of the septum

        # aorta
        ao = np.zeros(shape, np.float32)
        for p0, p1, r0, r1 in aorta_segs:
            _tube(ao, xs, ys, z1, p0, p1, r0, r1)
        paint((ao > 0) & body, 300.0, 5)

        # kidneys (right lower than left)
        for side, centre in ((1.0, (75.0, 55.0, -140.0)), (-1.0, (-72.0, 58.0, -158.0))):
            kid, krho = _kidney(X, Y, Z, side, centre)
            kid &= body
            paint(kid, np.where(krho > 0.72, 160.0, 120.0).astype(np.float32), 6)

        # spine: vertebral bodies and discs along z, canal, arches, spinous and transverse processes
        sy = _spine_y(Z)
        rv = 19.0 - 6.0 * _smoothstep(120.0, 200.0, Z)         # smaller cervical vertebrae
        period, disc = 27.0, 6.0
        phase = np.mod(Z + 3.0, period)
        is_disc = phase < disc
        r_sp = np.sqrt(X ** 2 + (Y - sy) ** 2)
        vb = r_sp <= rv
        vert = np.where(r_sp > rv - 3.0, 900.0, 250.0).astype(np.float32)
        paint(vb & ~is_disc, np.broadcast_to(vert, shape), 3)
        paint(vb & is_disc, 80.0, 3)
        ccy = sy + rv + 8.0
        r_c = np.sqrt(X ** 2 + (Y - ccy) ** 2)
        arch_z = (~is_disc) & (phase > disc + 2.0)
        arch = (r_c >= 8.5) & (r_c <= 14.0) & arch_z
        spinous = (np.abs(X) <= 4.0) & (Y > ccy + 12.0) & (Y < ccy + 32.0) & arch_z & (phase > disc + 6)
        transverse = (np.abs(X) >= 8.0) & (np.abs(X) <= 40.0) & (np.abs(Y - ccy + 2.0 + 0.15 * np.abs(X)) <= 4.0) & arch_z \
            & (phase > disc + 5.0) & (phase < period - 4.0)
        paint((arch | spinous | transverse) & body, 700.0, 3)
        canal = r_c < 8.5
        paint(canal & body, 10.0, 1)
        hu[(r_c < 5.0) & body] = 30.0

        # ribs: sloping tubes on an ellipse inside the muscle layer, from the spine round to near the sternum
        rib = np.zeros(shape, np.float32)
        ae, be = a - 38.0, b - 37.0
        ue, ve = X / ae, (Y - cy - 2.0) / be
        alpha = np.abs(np.arctan2(ue, -ve))       # 0 anterior, pi posterior
        erho = np.sqrt(ue ** 2 + ve ** 2)
        rloc_r = np.sqrt(X ** 2 + (Y - cy - 2.0) ** 2) / np.maximum(erho, 1e-6)
        d_r = (erho - 1.0) * rloc_r
        for z0 in rib_levels:
            if z1[-1] < z0 - _RIB_DROP - 10 or z1[0] > z0 + 10:
                continue
            zr = z0 - _RIB_DROP * (1.0 - alpha / math.pi) ** 1.3
            q = (d_r / 4.5) ** 2 + ((Z - zr) / 6.0) ** 2
            on = (q <= 1.0) & (alpha > 0.42) & (alpha < 2.72)
            rib = np.maximum(rib, np.where(on, 1.0 + q, 0.0).astype(np.float32))
        ribm = (rib > 0) & body
        paint(ribm, (700.0 + 500.0 * (rib - 1.0)).astype(np.float32), 2)

        hu += _noise(rng, shape, _TORSO_NOISE)
        hu_out[k0:k1] = np.rint(np.clip(hu, -1024, 3071)).astype(np.int16)
        lab_out[k0:k1] = lab
    meta = {
        "modality": "CT", "units": "HU",
        "description": "synthetic chest/abdomen CT: body (fat, muscle, liver, spleen), ribs, spine, heart with "
                       "contrast, aorta with arch, kidneys, lungs; seeded noise sigma 6 HU",
        "labels": {int(k): v for k, v in TORSO_LABELS.items()},
        "label_colors": _json_colors(TORSO_LABEL_COLORS),
        "label_hu_ranges": {int(k): [int(v[0]), int(v[1])] for k, v in TORSO_HU_RANGES.items()},
        "seed": int(seed),
    }
    return hu_out, lab_out, aff, meta


# ------------------------------------------------------------------------------------------ vessel tree
def _rotate(v, axis, ang):
    axis = axis / np.linalg.norm(axis)
    return v * math.cos(ang) + np.cross(axis, v) * math.sin(ang) + axis * (axis @ v) * (1 - math.cos(ang))


def _unit(v):
    return v / np.linalg.norm(v)


def _grow_tree(rng, start, direction, length, radius, peak, levels, half_extent, segs, level=0):
    """Recursive bifurcation: each branch is 3 slightly bent capsules; children get r * 0.79 (Murray's law)."""
    p = np.asarray(start, float)
    d = _unit(np.asarray(direction, float))
    r_end = radius * 0.92
    v_end = peak * 0.94
    for s in range(3):
        d = _unit(d + rng.normal(0.0, 0.12, 3))
        # steer back towards the middle when a branch wanders near the edge
        d = _unit(d - 0.5 * max(0.0, np.linalg.norm(p) / half_extent - 0.6) * _unit(p + 1e-9))
        q = p + d * length / 3
        t0, t1 = s / 3, (s + 1) / 3
        segs.append((p, q, radius + (r_end - radius) * t0, radius + (r_end - radius) * t1,
                     peak + (v_end - peak) * t0, peak + (v_end - peak) * t1))
        p = q
    if level + 1 >= levels:
        return
    axis = _unit(np.cross(d, _unit(rng.normal(size=3))))
    rc = r_end * 2 ** (-1 / 3)
    for sgn in (1.0, -1.0):
        ang = math.radians(rng.uniform(25.0, 42.0))
        child = _rotate(d, axis, sgn * ang)
        _grow_tree(rng, p, child, length * rng.uniform(0.68, 0.85), rc, v_end * 0.95, levels, half_extent,
                   segs, level + 1)


def vessel_tree(n=128, seed=7, levels=7):
    """CT-angiography-like branching vessels for MIP: int16 HU, shape (n, n, n), 120 mm field of view.

    Two seeded bifurcating trees with Gaussian cross-sections (half maximum at the radius): an 'arterial' tree
    entering from the top (root radius 4.5 mm, peak ~480 HU at the root falling to ~300 HU in the thinnest
    branches) and a fainter 'venous' tree entering from the bottom (peak ~250 HU, root 3.5 mm). They interleave
    in depth, so in a MIP the crossing order is ambiguous without depth cues. Background soft tissue 40 HU with
    truncated Gaussian noise (sigma 8 HU). Geometry does not depend on n (only the sampling does).
    """
    n = int(n)
    fov = 120.0
    aff, xs, ys, zs = _grid((n, n, n), (fov / n,) * 3)
    rng = np.random.default_rng(seed)
    segs_a, segs_v = [], []
    _grow_tree(rng, (0.0, 0.0, 60.0), (0.1, 0.05, -1.0), 34.0, 4.5, 440.0, levels, 55.0, segs_a)
    _grow_tree(rng, (-5.0, 8.0, -60.0), (0.0, -0.1, 1.0), 30.0, 3.5, 210.0, levels - 1, 55.0, segs_v)
    out = np.empty((n, n, n), np.int16)
    noise_rng = np.random.default_rng([seed, 1])
    for k0, k1 in _slabs(out.shape):
        z1 = zs[k0:k1]
        acc = np.zeros((k1 - k0, n, n), np.float32)
        for p0, p1, r0, r1, v0, v1 in segs_a + segs_v:
            _tube(acc, xs, ys, z1, p0, p1, r0, r1, v0, v1, profile="gauss", support=2.6)
        hu = 40.0 + acc + _noise(noise_rng, acc.shape, 8.0)
        out[k0:k1] = np.rint(hu).astype(np.int16)
    meta = {
        "modality": "CT", "units": "HU",
        "description": "synthetic CT angiography: two interleaved bifurcating vessel trees (arterial ~300-480 HU "
                       "from the top, venous ~200-250 HU from the bottom) in 40 HU soft tissue with noise",
        "seed": int(seed), "levels": int(levels),
        "segments": {"arterial": len(segs_a), "venous": len(segs_v)},
        "root_lps_mm": {"arterial": [0.0, 0.0, 60.0], "venous": [-5.0, 8.0, -60.0]},
    }
    return out, aff, meta


# ------------------------------------------------------------------------------------- tiny test volumes
def _unit_grid(n):
    """1 mm isotropic, centred at the origin."""
    return _grid((n, n, n), (1.0, 1.0, 1.0))


def corner_marker(n=32):
    """float32 (n, n, n), 1 mm, centred. Zero except:

    - a cube of value 1.0 at the corner (high i, low j, high k) = patient left, anterior, superior:
      ``[k, j, i]`` in ``[n - n//4 : n, 0 : n//4, n - n//4 : n]``;
    - a bead (ball, value 0.5, radius max(1.5, n/16) voxels) centred at index (i, j, k) =
      (n - 1 - n/8, n/8, n/8): high i, low j, **low** k (left, anterior, inferior).
    Any flip of an axis moves the cube; a swap of i and k moves the bead; any other swap moves the cube.
    """
    n = int(n)
    aff, _, _, _ = _unit_grid(n)
    a = np.zeros((n, n, n), np.float32)
    c = max(1, n // 4)
    a[n - c:, :c, n - c:] = 1.0
    bc = np.array([n - 1 - n / 8, n / 8, n / 8])
    br = max(1.5, n / 16)
    k, j, i = np.ogrid[:n, :n, :n]
    a[(i - bc[0]) ** 2 + (j - bc[1]) ** 2 + (k - bc[2]) ** 2 <= br * br] = 0.5
    meta = {"modality": "OT", "units": "",
            "description": "orientation test: 1.0 cube at (high i, low j, high k) = left-anterior-superior, "
                           "0.5 bead at (high i, low j, low k) = left-anterior-inferior",
            "cube": {"slices_kji": [[n - c, n], [0, c], [n - c, n]], "value": 1.0},
            "bead": {"centre_ijk": [float(v) for v in bc], "radius_vox": float(br), "value": 0.5}}
    return a, aff, meta


def two_bars(n=64):
    """float32 (n, n, n), 1 mm, centred: two bars that cross when seen along z, at different depths.

    t = n//8, m = n//2:
    - 'front' bar (nearer a camera above the volume looking down -z, i.e. at higher k), value 0.5, along x:
      k in [5n/8, 5n/8 + t), j in [m - t/2, m + t/2), i in [n/8, 7n/8);
    - 'back' bar (lower k), value 1.0, along y: k in [n/4, n/4 + t), i in [m - t/2, m + t/2), j in [n/8, 7n/8).
    A MIP along z shows the back (brighter) bar over the crossing; front-to-back compositing of an opaque
    transfer function shows the front bar there. Index ranges are in ``meta['bars']``.
    """
    n = int(n)
    aff, _, _, _ = _unit_grid(n)
    a = np.zeros((n, n, n), np.float32)
    t = max(1, n // 8)
    m = n // 2
    lo, hi = n // 8, n - n // 8
    cross = [m - t // 2, m - t // 2 + t]
    front = {"k": [5 * n // 8, 5 * n // 8 + t], "j": cross, "i": [lo, hi], "value": 0.5}
    back = {"k": [n // 4, n // 4 + t], "j": [lo, hi], "i": cross, "value": 1.0}
    for bar in (front, back):
        a[bar["k"][0]:bar["k"][1], bar["j"][0]:bar["j"][1], bar["i"][0]:bar["i"][1]] = bar["value"]
    meta = {"modality": "OT", "units": "",
            "description": "depth test: a 0.5 'front' bar along x at high k over a 1.0 'back' bar along y at "
                           "low k; they cross at the centre when viewed along z",
            "bars": {"front": front, "back": back}}
    return a, aff, meta


def sphere_value(r, radius, falloff):
    """The sphere phantom's analytic profile at distance r (voxels/mm) from the centre:
    1 inside ``radius - falloff``, falling linearly to 0 at ``radius``."""
    return np.clip((radius - np.asarray(r, dtype=np.float64)) / falloff, 0.0, 1.0)


def sphere(n=32, radius=None, falloff=None):
    """float32 (n, n, n), 1 mm, centred at the volume centre (index (n-1)/2 on each axis, LPS (0,0,0)).

    value = ``sphere_value(r, radius, falloff)``: 1 in the core, a linear ramp to 0 at ``radius``.
    Defaults: radius 0.375 n, falloff n/8 (so the 0.5 iso-surface is at 0.3125 n).
    """
    n = int(n)
    radius = 0.375 * n if radius is None else float(radius)
    falloff = n / 8.0 if falloff is None else float(falloff)
    aff, xs, ys, zs = _unit_grid(n)
    r = np.sqrt(xs[None, None, :] ** 2 + ys[None, :, None] ** 2 + zs[:, None, None] ** 2)
    a = sphere_value(r, radius, falloff).astype(np.float32)
    meta = {"modality": "OT", "units": "",
            "description": f"solid sphere, value 1 within r={radius - falloff:g} falling linearly to 0 at "
                           f"r={radius:g} (voxels = mm)",
            "sphere": {"centre_ijk": [(n - 1) / 2] * 3, "centre_lps_mm": [0.0, 0.0, 0.0],
                       "radius": radius, "falloff": falloff}}
    return a, aff, meta
