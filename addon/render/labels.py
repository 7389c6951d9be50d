"""Labels in the core: the label (segmentation) volume as a GPU texture and small per-label tables.

- The label volume reaches the ray march as an R16 unorm texture holding ``id / 65535`` (exact: every id in
  0..MAX_ID decodes as ``int(v * 65535 + 0.5)``), read at the nearest voxel (``fab_label(p)`` in the template).
  Ids above MAX_ID (or negative, or non-integer) are refused with a message.
- Per-label tables: one RGBA32F texture, 256 ids per texture row; table row ``r`` of id ``i`` is the texel
  ``(i % 256, i // 256 + r * rows)`` with ``rows = ceil((max_id + 1) / 256)`` (``fab_label_row(label, r)``).
  Core rows: ``LABEL_ROW_COLOR`` (rgb, weight: the TF colour becomes ``mix(tf.rgb, rgb, weight)``, DVR) and
  ``LABEL_ROW_VISIBLE`` (x < 0.5: the label's samples are skipped in every mode). Effects add rows by declaring
  ``LABEL_ROWS = ("name", ...)`` and ``label_row(item, plain, name, n_ids) -> (n_ids, 4)``; each gets the define
  ``LABEL_ROW_<NAME>`` with its row index.
- Overlapping structures (docs/segmentations.md): the label volume holds one id per voxel, the import's
  resolution (the smaller structure on top). ``resolve_overlaps`` re-resolves the overlap voxels kept beside the
  .vdb (``<vdb>.segments.npz``) by the list's "On Top" values and visibility (a hidden structure gives way to
  the next) into a patched copy under a new ``labels_key``: every effect then reads the one answer.
- ``item.label_style`` (plain, from the volume's label list): ``{"color": {id: (r, g, b, weight)},
  "hidden": [ids]}``. Only a style that changes something compiles the label code (USE_LABEL_COLOR / _HIDE).
"""
from __future__ import annotations

import numpy as np

from ..errors import FabricaError

MAX_ID = 65535
ROW_COLOR = 0
ROW_VISIBLE = 1
CORE_ROWS = ("COLOR", "VISIBLE")


def overlaps(vdb_path):
    """(overlap_index, overlap_ids) kept beside a .vdb, or None (cached by the file's identity)."""
    import os
    from . import derived
    side = str(vdb_path) + ".segments.npz"
    try:
        st = os.stat(side)
    except OSError:
        return None

    def load():
        with np.load(side, allow_pickle=False) as z:
            return z["overlap_index"].astype(np.int64), np.asarray(z["overlap_ids"])
    return derived.cached(("label_overlaps", side, st.st_mtime_ns, st.st_size), load)


def resolve_overlaps(item, fs, vdb_path):
    """Re-resolve the overlap voxels of ``item.labels`` by the label list (``fs.labels``: priority, visible). A
    voxel a growth step has changed (its label is none of its overlap ids) keeps its edit. No change: no copy."""
    ov = overlaps(vdb_path)
    if ov is None or item.labels is None or ov[0].size == 0:
        return
    index, ids = ov
    if int(index[-1]) >= item.labels.size:
        return  # not this grid (a foreign file of the same name): leave it
    from ..readers.segmentation import resolve
    rank = {int(lab.label_id): int(lab.priority) for lab in fs.labels}
    hidden = [int(lab.label_id) for lab in fs.labels if not lab.visible]
    win = resolve(ids, rank, hidden)
    cur = item.labels.reshape(-1)[index]
    mine = np.any(ids == cur[:, None].astype(ids.dtype), axis=1)
    if np.array_equal(cur[mine], win[mine]):
        return
    base = tuple(labels_key(item))
    key = base + ("overlaps", hash(win.tobytes()))
    hit = _resolved.get(base)
    if hit is None or hit[0] != key:  # one resolved copy per label volume: a new order replaces it
        lab = item.labels.copy()
        lab.reshape(-1)[index[mine]] = win[mine]
        _resolved[base] = hit = (key, lab)
        while len(_resolved) > 4:
            _resolved.pop(next(iter(_resolved)))
    item.labels, item.labels_key = hit[1], key


_resolved = {}  # labels key of the source -> (resolved key, resolved labels)


def check(item):
    """FabricaError unless the item's labels are a valid id volume on its grid."""
    lab = item.labels
    if lab is None:
        return
    if lab.shape != item.array.shape:
        raise FabricaError(f"{item.name or 'the volume'}: the label volume {lab.shape[::-1]} does not match the "
                           f"density grid {item.array.shape[::-1]} (x, y, z voxels)")
    if lab.size == 0:
        return
    lo, hi = int(lab.min()), int(lab.max())
    if lo < 0 or hi > MAX_ID:
        raise FabricaError(f"{item.name or 'the volume'}: label ids must lie in 0..{MAX_ID} (found {lo}..{hi}); "
                           "the label texture holds 16-bit ids")


def max_id(item) -> int:
    from . import derived
    if item.labels is None or item.labels.size == 0:
        return 0
    return derived.cached(("label_max", labels_key(item)), lambda: int(item.labels.max()))


def labels_key(item):
    return getattr(item, "labels_key", None) or ("labels",) + tuple(item.key)


def style(item):
    st = getattr(item, "label_style", None) or {}
    colors = {int(k): tuple(float(x) for x in v) for k, v in (st.get("color") or {}).items()
              if len(v) == 4 and float(v[3]) > 0.0}
    hidden = sorted({int(i) for i in (st.get("hidden") or [])})
    return colors, hidden


def uses_color(item) -> bool:
    return item.labels is not None and bool(style(item)[0])


def uses_hide(item) -> bool:
    return item.labels is not None and bool(style(item)[1])


def table_rows(item, parts):
    """Row names of the item's label table: the core's, then each part's LABEL_ROWS (in registry order)."""
    rows = list(CORE_ROWS)
    for part, _plain in parts:
        rows += [r.upper() for r in part.LABEL_ROWS]
    return rows


def table(item, parts):
    """The per-label table: float32 (n_rows, n_ids, 4) with n_ids = max id + 1 (at least 1)."""
    n = max_id(item) + 1
    names = table_rows(item, parts)
    T = np.zeros((len(names), n, 4), np.float32)
    T[ROW_VISIBLE, :, 0] = 1.0
    colors, hidden = style(item)
    for i, c in colors.items():
        if 0 <= i < n:
            T[ROW_COLOR, i] = np.clip(c, 0.0, None)
            T[ROW_COLOR, i, 3] = min(c[3], 1.0)
    for i in hidden:
        if 0 <= i < n:
            T[ROW_VISIBLE, i, 0] = 0.0
    r = len(CORE_ROWS)
    for part, plain in parts:
        for name in part.LABEL_ROWS:
            T[r] = np.asarray(part.label_row(item, plain, name, n), np.float32).reshape(n, 4)
            r += 1
    return T


def table_layout(n_ids):
    """Texture rows per table row (256 ids per texture row)."""
    return max(1, -(-int(n_ids) // 256))


def table_image(T):
    """The table as a 2D RGBA image (rows * tex_rows, 256, 4) in the texel layout documented above."""
    n_rows, n, _ = T.shape
    tr = table_layout(n)
    img = np.zeros((n_rows * tr, 256, 4), np.float32)
    ids = np.arange(n)
    for r in range(n_rows):
        img[ids // 256 + r * tr, ids % 256] = T[r]
    return img


def reference_table_lookup(T, label, row):
    """numpy fab_label_row: T (n_rows, n_ids, 4), label ids (N,) -> (N, 4) (ids clamped like the GLSL)."""
    n = T.shape[1]
    return T[row, np.clip(np.asarray(label, np.int64), 0, n - 1)]


def nearest_label(labels, p):
    """numpy fab_label: label id of the nearest voxel of index-space points p[..., (x, y, z)] (clamped)."""
    nz, ny, nx = labels.shape
    q = np.floor(np.asarray(p, np.float64) + 0.5).astype(np.int64)
    return labels[np.clip(q[..., 2], 0, nz - 1), np.clip(q[..., 1], 0, ny - 1),
                  np.clip(q[..., 0], 0, nx - 1)].astype(np.int64)


# ----------------------------------------------------------------------------------------------- GPU
#: Incremental updates of an uploaded label volume. An editor of the labels (region growing on demand:
#: addon/label_edits.py) registers ``fn(item, old_key, texture) -> bool`` with ``add_patcher``: given the labels
#: key of a cached upload of the same volume, it writes only the voxels that changed since into ``texture`` (in
#: place, GPU context) and returns True; the texture is then kept under the item's new key. False: full upload.
_patchers = []


def add_patcher(fn):
    if fn not in _patchers:
        _patchers.append(fn)
    return fn


def _patched(item, key, base, depth):
    from . import gpu_util
    for k in gpu_util.cached_keys():
        if k[0] != "labels" or k[1] is None or k[1] == key or tuple(k[1][:len(base)]) != base:
            continue
        tex = gpu_util.peek(k)
        if any(p(item, k[1], tex) for p in _patchers):
            gpu_util.take(k)
            return gpu_util.texture(("labels", key), lambda: tex, depth=depth)
    return None


def labels_texture(item):
    """The label volume as a cached R16 unorm texture (a 1^3 zero texture when the item has none)."""
    from . import gpu_util
    import gpu
    lab = item.labels
    if lab is None:
        return gpu_util.texture(("labels", None), lambda: gpu.types.GPUTexture(
            (1, 1, 1), format="R16", data=gpu_util.buf(np.zeros(1))))
    check(item)
    key = tuple(labels_key(item))
    base = ("labels",) + tuple(item.key)

    def make():
        gpu_util.check_texture_size(lab.shape, "the label volume")
        # the ids themselves (v0 = 0, k = 1), stored by the GPU build slab by slab (render/uploads.py): no
        # volume-sized float copy. (An upload of floats would be converted to unorm16 by Blender's Vulkan backend
        # with truncation -- bpy 5.3.1 on lavapipe: id 257 became 256; the shader's store rounds, like the density's.)
        from . import uploads
        return uploads.unorm16_texture(lab, 0.0, 1.0)
    if _patchers and gpu_util.peek(("labels", key)) is None:  # an edit of an uploaded volume: patch it
        tex = _patched(item, key, base, lab.shape[0])
        if tex is not None:
            return tex
    # an edited label volume (a new labels_key of the same data) supersedes the older upload
    return gpu_util.texture(("labels", key), make, depth=lab.shape[0],
                            replaces=lambda k: k[0] == "labels" and k[1] is not None and k[1] != key
                            and tuple(k[1][:len(base)]) == base)


def table_texture(item, parts):
    from . import gpu_util
    T = table(item, parts)
    img = table_image(T)
    key = ("label_table", hash(img.tobytes()), img.shape)
    return gpu_util.texture(key, lambda: gpu_util.texture_2d(img, "RGBA32F")), table_layout(T.shape[1]), T.shape[1] - 1
