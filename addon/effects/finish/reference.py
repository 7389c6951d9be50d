"""The finish's numpy reference (float64, written apart from the GLSL): the canvas (``reference_background``:
``canvas_paper`` of paper.py or ``canvas_image_numpy``) and the post pass (``post_reference``: ``lit_spheres_numpy``,
``contour_edges`` with Lab through addon/colour.py and its own bilinear taps). It reads the same SphereSet and the
same canvas image array as the GPU (spheres.py, images.py).
"""
from __future__ import annotations

import numpy as np

from .images import canvas_source
from .paper import canvas_paper
from .spheres import sphere_set, spheres_on


def bilinear(img, x, y):
    """Bilinear read with clamp-to-edge of img (H, W, C) at texel coordinates (x, y) (texel centres at
    integers), the way a GPU's LINEAR filter reads it."""
    H, W = img.shape[:2]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xa, xb = np.clip(x0, 0, W - 1), np.clip(x0 + 1, 0, W - 1)
    ya, yb = np.clip(y0, 0, H - 1), np.clip(y0 + 1, 0, H - 1)
    img = np.asarray(img, np.float64)
    top = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
    bot = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
    return bot * (1 - fy) + top * fy


def canvas_image_numpy(img, width, height):
    """An image canvas (cover fit, centred, bilinear) for a width x height frame: (H, W, 3)."""
    ih, iw = img.shape[:2]
    k = max(width / iw, height / ih)
    X, Y = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    tx = (X - 0.5 * width) / k + 0.5 * iw
    ty = (Y - 0.5 * height) / k + 0.5 * ih
    return bilinear(img, tx - 0.5, ty - 0.5)


def reference_background(plain, bg, view):
    H, W = bg.shape[:2]
    (kind, img), _w = canvas_source(plain)
    c = canvas_image_numpy(img, W, H) if kind == "IMAGE" else canvas_paper(W, H, plain)
    o = float(plain["canvas_opacity"])
    return o * np.concatenate([c, np.ones((H, W, 1))], axis=-1) + (1.0 - o) * np.asarray(bg, np.float64)


# ----------------------------------------------------------------------------------------------- post (numpy)
def matcap_uv(I, N):
    """Blender's matcap_uv_compute (workbench) for unit view vectors I (towards the eye) and unit view-space
    normals N, arrays (..., 3) -> uv (..., 2)."""
    a = 1.0 / (1.0 + I[..., 2])
    b = -I[..., 0] * I[..., 1] * a
    b1 = np.stack([1.0 - I[..., 0] ** 2 * a, b, -I[..., 0]], axis=-1)
    b2 = np.stack([b, 1.0 - I[..., 1] ** 2 * a, -I[..., 1]], axis=-1)
    return np.stack([np.sum(b1 * N, -1), np.sum(b2 * N, -1)], axis=-1) * 0.496 + 0.5


def view_vectors(view, pixels=None):
    """Unit vectors (H, W, 3) from each pixel's point towards the eye, in camera space: the camera ray through the
    pixel centre, from unprojecting its near and far points with the inverse projection. ``pixels`` = (rows,
    cols): only those pixels, (N, 3)."""
    W, H = view.width, view.height
    if pixels is None:
        X, Y = np.meshgrid((np.arange(W) + 0.5) / W * 2 - 1, (np.arange(H) + 0.5) / H * 2 - 1)
    else:
        Y = (np.asarray(pixels[0], np.float64) + 0.5) / H * 2 - 1
        X = (np.asarray(pixels[1], np.float64) + 0.5) / W * 2 - 1
    Pi = np.linalg.inv(np.asarray(view.proj_matrix, np.float64))

    def unproject(z):
        q = np.stack([X, Y, np.full_like(X, z), np.ones_like(X)], axis=-1) @ Pi.T
        return q[..., :3] / q[..., 3:4]
    d = unproject(1.0) - unproject(-1.0)
    return -d / np.linalg.norm(d, axis=-1, keepdims=True)


def lit_spheres_numpy(front, normal, view, plain, spheres, pixels=None):
    """S (H, W, 3): eq. 7.1's blend of the front colour with the structures' spheres (premultiplied); ``normal``
    is the merged map (H, W, 2) = (structure id, packed normal). With ``pixels`` = (rows, cols) the maps are
    (N, ...) arrays of those pixels of the view."""
    from ...render import normals
    F = np.asarray(front, np.float64)
    S = F[..., :3].copy()
    m = np.asarray(normal, np.float64)
    has = normals.has_normal(m)
    if not has.any():
        return S
    V3 = np.asarray(view.view_matrix, np.float64)[:3, :3]
    N = normals.unpack_normals(m[has][:, 1]) @ np.linalg.inv(V3)  # (inverse transpose) applied to row vectors
    N /= np.linalg.norm(N, axis=-1, keepdims=True)
    I = view_vectors(view)[has] if pixels is None else view_vectors(view, pixels)[has]
    uv = matcap_uv(I, N)
    ids = np.rint(m[has][:, 0]).astype(np.int64)
    layer = np.array([spheres.layer_of.get(int(i), 0) for i in ids], np.int64)
    R = spheres.stack.shape[1]
    ls = np.zeros((len(ids), 3))
    for li in np.unique(layer):
        sel = layer == li
        ls[sel] = bilinear(spheres.stack[li], uv[sel, 0] * R - 0.5, uv[sel, 1] * R - 0.5)
    w = float(plain["weight"])
    S[has] = w * F[has, :3] + (1.0 - w) * F[has, 3:4] * ls
    return S


def contour_edges(color, depth, plain, space):
    """The contour strength (H, W) in float64: Sobel on the CIELab L of ``color`` (and ln depth with depth
    contours), taps at +-width/2 pixels reading the L (ln depth) image bilinearly with clamp to edge."""
    from ... import colour
    color = np.asarray(color, np.float64)
    H, W = color.shape[:2]
    s = 0.5 * float(plain["width"])
    X, Y = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    use_d = bool(plain.get("depth_contours"))
    Lz = colour.rgb_to_lab(color[..., :3], space)[..., :1] / 100.0  # L once per pixel, then read bilinearly
    if use_d:
        Lz = np.concatenate([Lz, np.log(np.maximum(np.asarray(depth, np.float64), 1e-30))[..., None]], axis=-1)

    def tap(dx, dy):
        t = bilinear(Lz, X + dx * s, Y + dy * s)
        return (t[..., 0], t[..., 1] if use_d else None)
    k = {(dx, dy): tap(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1) if (dx, dy) != (0, 0)}

    def sobel(i):
        gx = (k[1, -1][i] + 2 * k[1, 0][i] + k[1, 1][i]) - (k[-1, -1][i] + 2 * k[-1, 0][i] + k[-1, 1][i])
        gy = (k[-1, 1][i] + 2 * k[0, 1][i] + k[1, 1][i]) - (k[-1, -1][i] + 2 * k[0, -1][i] + k[1, -1][i])
        return 0.25 * np.hypot(gx, gy)

    def ramp(x, t):
        return np.clip((x - t) / max(t, 1e-3), 0.0, 1.0)
    edge = ramp(sobel(0), float(plain["threshold"]) / 100.0)
    if use_d:
        edge = np.maximum(edge, ramp(sobel(1), float(plain["depth_threshold"])))
    return edge


def post_reference(frame, plain):
    space = frame.desc.settings.working_space
    spheres = sphere_set(plain, space) if spheres_on(plain) else None
    use_s = spheres is not None and spheres.ok and "normal" in frame.extra
    if not (use_s or plain.get("contours")):
        return
    C = np.asarray(frame.color, np.float64)
    pre = np.array(C, copy=True)
    if use_s:
        F = np.asarray(frame.extra["front"], np.float64)
        S = lit_spheres_numpy(F, frame.extra["normal"], frame.view, plain, spheres)
        pre[..., :3] += S - F[..., :3]
    if plain.get("contours"):
        edge = contour_edges(C, frame.depth, plain, space)
        wgt = (1.0 - float(plain["strength"]) * edge)[..., None]
        pre = wgt * pre + (1.0 - wgt) * np.array([*map(float, plain["contour_color"]), 1.0])
        frame.extra["contour_edge"] = edge
    frame.color = pre
