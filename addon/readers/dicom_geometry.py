"""Geometry checks shared by the DICOM readers: the classic series reader (dicom.py), the multi-frame reader
(dicom_multiframe.py) and the SEG reader (dicom_seg.py). A geometry tag holds n finite numbers (``numbers``),
ImageOrientationPatient two orthogonal unit vectors (``plane_axes``), the images of one stack are grey and of one
size (``grey_images``, ``image_size``), and the positions along the slice normal are distinct, without gaps and
evenly spaced (``check_steps``, ``stack_affine``)."""
from __future__ import annotations

import numpy as np

from ..errors import FabricaError


def fmt(v):
    return "(" + ", ".join(f"{x:.2f}" for x in v) + ")"


def numbers(v, n, where):
    """``v`` (a DICOM value: one number or a multi-value) as an array of ``n`` finite floats; ``where`` names
    the file and the tag in the messages ("<file>: the DICOM tag X")."""
    try:
        out = [float(x) for x in (v if n > 1 else [v])]
    except (TypeError, ValueError):
        raise FabricaError(f"{where} has an unreadable value {v!r}") from None
    if len(out) != n or not np.all(np.isfinite(out)):
        raise FabricaError(f"{where} should hold {n} numbers, got {out!r}")
    return np.array(out)


def plane_axes(iop, where):
    """Row and column cosines (made unit) and the normal row x column of an ImageOrientationPatient; it must
    be two orthogonal unit vectors (within 1e-2)."""
    r, c = iop[:3], iop[3:]
    if abs(np.linalg.norm(r) - 1) > 1e-2 or abs(np.linalg.norm(c) - 1) > 1e-2 or abs(np.dot(r, c)) > 1e-2:
        raise FabricaError(f"{where}: ImageOrientationPatient {fmt(iop)} is not two orthogonal unit vectors")
    r, c = r / np.linalg.norm(r), c / np.linalg.norm(c)
    return r, c, np.cross(r, c)


def grey_images(items):
    """Every file of ``items`` [(path, header)] holds one sample per pixel (a density volume, not colour)."""
    for f, ds in items:
        if int(ds.get("SamplesPerPixel", 1) or 1) != 1:
            raise FabricaError(f"{f}: colour DICOM images ({ds.get('PhotometricInterpretation')}) are not "
                               "supported as a density volume")


def image_size(items, what, planes, group, advice):
    """The one (Rows, Columns) of the files ``items`` [(path, header)]. When they differ: "<what>: the
    <planes> have different image sizes (<group(cols, rows, files)>, ... pixels); <advice>"."""
    sizes = {}
    for f, ds in items:
        sizes.setdefault((int(ds.Rows), int(ds.Columns)), []).append(f)
    if len(sizes) > 1:
        desc = ", ".join(group(c, r, v) for (r, c), v in sizes.items())
        raise FabricaError(f"{what}: the {planes} have different image sizes ({desc} pixels); {advice}")
    return next(iter(sizes))


def check_steps(d, ipp, what):
    """Check the sorted positions ``d`` along the normal; return the per-slice step array."""
    steps = np.diff(d)
    n = len(d)
    dup = np.nonzero(steps < 1e-3)[0]
    if dup.size:
        a = int(dup[0])
        raise FabricaError(
            f"{what}: {dup.size} pair{'s' if dup.size > 1 else ''} of slices share a position (e.g. slices "
            f"{a + 1} and {a + 2} of {n} both at {d[a]:.3f} mm along the slice normal, patient position "
            f"{fmt(ipp[a])}); the series probably holds several acquisitions, echoes or phases — "
            "split it or export one of them")
    base = float(np.median(steps[steps < 1.5 * steps.min()]))
    gaps, uneven = [], []
    for a, s in enumerate(steps):
        r = s / base
        if r > 1.5 and abs(r - round(r)) < 0.1:
            gaps.append((a, int(round(r)) - 1))
        elif abs(s - base) > 0.01 * base:
            uneven.append(a)
    if gaps:
        parts = []
        for a, missing in gaps[:5]:
            parts.append(f"{missing} slice{'s' if missing > 1 else ''} missing between slice {a + 1} and "
                         f"{a + 2} of {n} (positions {d[a]:.3f} and {d[a + 1]:.3f} mm along the slice normal, "
                         f"patient positions {fmt(ipp[a])} and {fmt(ipp[a + 1])}; a gap of "
                         f"{steps[a]:.3f} mm = {steps[a] / base:.1f} x the slice step {base:.3f} mm)")
        more = f" and {len(gaps) - 5} more gaps" if len(gaps) > 5 else ""
        raise FabricaError(f"{what}: the series is incomplete: " + "; ".join(parts) + more +
                           ". Export the whole series again")
    if uneven:
        shown = ", ".join(f"{steps[a]:.3f} (slices {a + 1}-{a + 2})" for a in uneven[:8])
        raise FabricaError(
            f"{what}: the slice spacing is uneven: the regular step is {base:.3f} mm but {len(uneven)} "
            f"step{'s differ' if len(uneven) > 1 else ' differs'} by more than 1%: {shown} mm "
            f"(all steps range {steps.min():.3f} .. {steps.max():.3f} mm). Fabrica needs evenly spaced "
            "slices; resample the series first")
    return steps


def stack_affine(d, ipps, row_cos, col_cos, ps, single_step, what, unit="slice"):
    """The index -> LPS mm affine of a stack sorted along its normal: ``d`` the positions along the normal,
    ``ipps`` the (n, 3) patient positions in that order, ``ps`` PixelSpacing (row, column), ``single_step`` the
    step vector to use when there is one plane. Checks the steps (check_steps) and that the positions lie on a
    straight line; ``unit`` names a plane in the messages ("slice" / "frame")."""
    n = len(d)
    if n > 1:
        check_steps(d, ipps, what)
        step_vec = (ipps[-1] - ipps[0]) / (n - 1)
        fit = ipps[0] + np.arange(n)[:, None] * step_vec
        dev = float(np.max(np.linalg.norm(ipps - fit, axis=1)))
        if dev > max(0.01 * float(np.linalg.norm(step_vec)), 1e-3 * float(ps.max()), 1e-3):
            what_s = "series" if unit == "slice" else "frames"
            raise FabricaError(f"{what}: the {unit} positions are not on a straight line (a {unit} is off by "
                               f"{dev:.3f} mm); the {what_s} cannot be stacked as a regular volume")
    else:
        step_vec = single_step
    aff = np.eye(4)
    aff[:3, 0] = row_cos * ps[1]
    aff[:3, 1] = col_cos * ps[0]
    aff[:3, 2] = step_vec
    aff[:3, 3] = ipps[0]
    return aff
