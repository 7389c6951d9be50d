"""Edits of a volume's label volume: structures grown on demand (thesis 7.2.2), kept consistent with undo and
saved with the .blend.

Model. A *step* is one confirmed growth: (token, structure id, the flat voxel indices it labelled, C order of
the (nz, ny, nx) array). Growth only writes voxels whose label was 0 and a later step never writes an earlier
step's voxels, so the labels are ``base`` with the listed steps applied in order, and removing any suffix of
steps is exact (its voxels go back to 0).

Where it lives:
- the list of applied steps (token, structure, voxel count) is a collection on the volume datablock
  (``fabrica.clip.edits``): saved in the .blend, restored by undo / redo (Blender restores datablocks, never
  Python arrays);
- each step's voxel indices are a sidecar file beside the volume's .vdb, ``<vdb path>.edit-<token>.npy``
  (uint32, or int64 beyond 2^32 voxels), written when the step is confirmed (release of the drag, or the
  scripting call); the .vdb itself is never rewritten (that would change its key and rebuild every derived
  texture). A saved .blend therefore needs its .vdb and these files, both in ``//fabrica_cache`` when the .blend
  was saved before the import;
- in memory: per volume (its data key) one writable uint16 working copy of the labels and the steps it holds,
  and a change log, so a redraw after an edit re-uploads only the voxels that changed (``gpu_patch``, registered
  with render/labels.py).

``working_labels`` turns the datablock's list into the labels the renderer uses, undoing / applying only the
difference from what the working copy holds.
"""
from __future__ import annotations

import itertools
import os
import uuid
from dataclasses import dataclass, field

import numpy as np

from ...errors import FabricaError
from ...render import derived
from ...render import labels as labels_mod

_version = itertools.count(1)  # global, so a labels_key is never reused for different contents
LOG_LIMIT = 8_000_000          # voxels of change log kept per volume (older changes: full re-upload)


@dataclass
class Step:
    token: str
    structure: int
    parts: list = field(default_factory=list)  # int64 index arrays, in growth order

    @property
    def indices(self):
        if not self.parts:
            return np.zeros(0, np.int64)
        if len(self.parts) > 1:
            self.parts = [np.concatenate(self.parts)]
        return self.parts[0]

    @property
    def voxels(self):
        return int(sum(p.size for p in self.parts))


@dataclass
class Work:
    labels: np.ndarray               # uint16 (nz, ny, nx), writable
    applied: list                    # tokens, in order
    version: int
    base_version: int                # the version whose contents equal the base labels
    log: list = field(default_factory=list)  # (version, indices int64, value) in order
    dropped_upto: int = 0            # the newest version whose change was dropped from the log


_steps: dict = {}   # token -> Step
_work: dict = {}    # data key -> Work
_live: set = set()  # tokens of steps a drag is still growing (owned by xsection.Growth, never undone here)


def new_token() -> str:
    return uuid.uuid4().hex[:16]


def sidecar_path(vdb_path, token) -> str:
    return f"{vdb_path}.edit-{token}.npy"


def forget(mentions):
    """Drop the working copies of dead data (Effect.forget)."""
    derived.drop_keys(_work, mentions)


def clear():
    """Forget every working copy and every step held in memory (they are reloaded from the sidecars)."""
    _steps.clear()
    _work.clear()
    _live.clear()


def has_work(key) -> bool:
    return tuple(key) in _work


def _base_uint16(base, shape, name):
    if base is None:
        return np.zeros(shape, np.uint16)
    b = np.asarray(base)
    if b.shape != tuple(shape):
        raise FabricaError(f"{name}: the label volume {b.shape[::-1]} does not match the density grid "
                           f"{tuple(shape)[::-1]} (x, y, z voxels)")
    if b.size and (int(b.min()) < 0 or int(b.max()) > labels_mod.MAX_ID):
        raise FabricaError(f"{name}: label ids must lie in 0..{labels_mod.MAX_ID} (found {int(b.min())}.."
                           f"{int(b.max())}); the label texture holds 16-bit ids")
    return np.ascontiguousarray(b, dtype=np.uint16).copy()


def work_for(key, base, shape, name="the volume") -> Work:
    """The working copy of a volume's labels (created from ``base``, or zeros when the scan has none)."""
    w = _work.get(key)
    if w is None or w.labels.shape != tuple(shape):
        v = next(_version)
        w = Work(_base_uint16(base, shape, name), [], v, v)
        _work[key] = w
    return w


def labels_key(key, w: Work):
    if w.version == w.base_version:
        return None  # the base labels as they are: the core's own key
    return ("labels",) + tuple(key) + ("edits", w.version)


def _change(w: Work, idx, value):
    w.version = next(_version)
    w.log.append((w.version, idx, int(value)))
    total = 0
    for i in range(len(w.log) - 1, -1, -1):  # bound the log: keep the newest LOG_LIMIT voxels
        total += w.log[i][1].size
        if total > LOG_LIMIT:
            w.dropped_upto = w.log[i][0]
            del w.log[:i + 1]
            break


def _load(token, structure, voxels, vdb_path, n, name):
    st = _steps.get(token)
    if st is not None:
        return st
    path = sidecar_path(vdb_path, token)
    if not os.path.isfile(path):
        raise FabricaError(f"{name}: the label edit file '{path}' is missing, so structure {structure} (grown on "
                           "demand) cannot be restored; keep the files beside the .vdb together")
    try:
        idx = np.load(path, allow_pickle=False).astype(np.int64, copy=False).ravel()
    except (OSError, ValueError) as e:
        raise FabricaError(f"{name}: the label edit file '{path}' cannot be read: {e}") from None
    if idx.size != voxels or (idx.size and (int(idx.min()) < 0 or int(idx.max()) >= n)):
        raise FabricaError(f"{name}: the label edit file '{path}' does not match the volume (expected {voxels} "
                           f"voxels inside its {n})")
    st = Step(token, int(structure), [idx])
    _steps[token] = st
    return st


def working_labels(key, base, shape, steps, vdb_path, name="the volume"):
    """(labels, labels_key or None) for the datablock's list ``steps`` [(token, structure, voxels)]: the working
    copy, or ``base`` itself (key None) when no step is applied. Steps a drag is still growing stay on top."""
    w = work_for(key, base, shape, name)
    steps = [s for s in steps if s[0] not in _live]
    want = [t for t, _s, _v in steps]
    live = [t for t in w.applied if t in _live]
    w.applied = [t for t in w.applied if t not in _live]
    p = 0
    while p < min(len(want), len(w.applied)) and want[p] == w.applied[p]:
        p += 1
    flat = w.labels.reshape(-1)
    for tok in reversed(w.applied[p:]):  # undo what the list no longer has (exact: those voxels were 0)
        st = _steps.get(tok)
        if st is not None and st.voxels:
            idx = st.indices
            flat[idx] = 0
            _change(w, idx, 0)
    del w.applied[p:]
    for tok, sid, vox in steps[p:]:
        st = _load(tok, sid, vox, vdb_path, flat.size, name)
        idx = st.indices
        if idx.size:
            flat[idx] = np.uint16(st.structure)
            _change(w, idx, st.structure)
        w.applied.append(tok)
    w.applied += live
    if not w.applied:
        return base, None
    return w.labels, labels_key(key, w)


# ----------------------------------------------------------------------------------------------- live steps
def begin_step(key, token, structure):
    """Start a step (a drag's growth) on the working copy of volume ``key`` (work_for must have made it)."""
    w = _work[key]
    _steps[token] = Step(token, int(structure))
    w.applied.append(token)
    return _steps[token]


def add_voxels(key, token, idx, written=False):
    """Add voxels (flat indices, label 0 before) to a live step: written into the working copy unless the grower
    already did (``written``), logged for the GPU patch."""
    idx = np.asarray(idx, np.int64).ravel()
    if not idx.size:
        return
    w = _work[key]
    st = _steps[token]
    if not written:
        w.labels.reshape(-1)[idx] = np.uint16(st.structure)
    st.parts.append(idx)
    _change(w, idx, st.structure)


def discard_step(key, token):
    """Remove a live step (a cancelled drag): its voxels go back to 0."""
    w = _work.get(key)
    st = _steps.pop(token, None)
    if w is None or st is None:
        return
    if st.voxels:
        idx = st.indices
        w.labels.reshape(-1)[idx] = 0
        _change(w, idx, 0)
    if token in w.applied:
        i = w.applied.index(token)
        if i != len(w.applied) - 1:
            raise RuntimeError("only the last step can be discarded")
        w.applied.pop()


def save_step(token, vdb_path):
    """Write a confirmed step's indices beside the .vdb; returns its voxel count."""
    st = _steps[token]
    idx = st.indices
    dt = np.uint32 if (not idx.size or int(idx.max()) < 2 ** 32) else np.int64
    path = sidecar_path(vdb_path, token)
    tmp = path + ".tmp.npy"
    try:
        np.save(tmp, idx.astype(dt))
        os.replace(tmp, path)
    except OSError as e:
        try:
            os.remove(tmp)  # nothing half-made stays beside the .vdb
        except OSError:
            pass
        raise FabricaError(f"cannot write the label edit file '{path}': {e.strerror}") from None
    return int(idx.size)


def changes_since(key, old_key):
    """(flat indices, values) turning the labels uploaded under ``old_key`` into the current working copy, the
    last change of a voxel winning; None when unknown (another volume's key, a version from before the working
    copy was made, or changes dropped from the bounded log): then a full upload is needed."""
    w = _work.get(key)
    if w is None:
        return None
    base = ("labels",) + tuple(key)
    old_key = tuple(old_key)
    if old_key == base:
        v_old = w.base_version
    elif len(old_key) == len(base) + 2 and old_key[:len(base)] == base and old_key[-2] == "edits":
        v_old = int(old_key[-1])
    else:
        return None
    if not (w.base_version <= v_old <= w.version) or v_old < w.dropped_upto:
        return None
    newer = [(i, x) for v, i, x in w.log if v > v_old]
    if not newer:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    idx = np.concatenate([i for i, _x in newer])
    val = np.concatenate([np.full(i.size, x, np.int64) for i, x in newer])
    u, first = np.unique(idx[::-1], return_index=True)  # the last change of each voxel
    return u, val[::-1][first]


# ----------------------------------------------------------------------------------------------- GPU patch
PATCH_WIDTH = 4096      # changes per row of the change texture
PATCH_MAX_FRACTION = 0.25  # beyond this share of the volume a full upload is cheaper
_PATCH_SRC = """
void main()
{
  ivec2 q = ivec2(gl_GlobalInvocationID.xy);
  if (q.y * PATCH_WIDTH + q.x >= u_count) {
    return;
  }
  vec4 c = texelFetch(u_changes, q, 0);  // voxel (x, y, z) and its new id, exact in float32
  imageStore(u_labels_img, ivec3(c.xyz), vec4(c.w / 65535.0));  // R16 unorm: id / 65535, as the upload
}
"""
_patch_shader = []


def _shader():
    if _patch_shader:
        return _patch_shader[0]
    import gpu
    from ...render import shaders
    info = gpu.types.GPUShaderCreateInfo()
    info.local_group_size(64, 1, 1)
    info.define("PATCH_WIDTH", str(PATCH_WIDTH))
    info.sampler(0, "FLOAT_2D", "u_changes")
    info.image(0, "R16", "FLOAT_3D", "u_labels_img", qualifiers={"WRITE"})
    info.push_constant("INT", "u_count")
    info.compute_source(_PATCH_SRC)
    sh = shaders.compile_pass(info, "the label patch pass")
    _patch_shader.append(sh)
    return sh


def _release():
    _patch_shader.clear()


def gpu_patch(item, old_key, tex):
    """render/labels.py's patcher: write the voxels changed since ``old_key`` into the uploaded label texture."""
    w = _work.get(tuple(item.key))
    if w is None or item.labels is not w.labels:
        return False
    ch = changes_since(tuple(item.key), old_key)
    if ch is None:
        return False
    idx, val = ch
    if idx.size > PATCH_MAX_FRACTION * w.labels.size:
        return False
    if idx.size:
        import gpu
        from ...render import gpu_util
        nz, ny, nx = w.labels.shape
        rows = -(-idx.size // PATCH_WIDTH)
        c = np.zeros((rows * PATCH_WIDTH, 4), np.float32)
        c[:idx.size, 0] = idx % nx
        c[:idx.size, 1] = (idx // nx) % ny
        c[:idx.size, 2] = idx // (nx * ny)
        c[:idx.size, 3] = val
        ctex = gpu_util.texture_2d(c.reshape(rows, PATCH_WIDTH, 4), "RGBA32F")
        sh = _shader()
        sh.bind()
        sh.uniform_sampler("u_changes", ctex)
        sh.image("u_labels_img", tex)
        sh.uniform_int("u_count", int(idx.size))
        gpu.compute.dispatch(sh, PATCH_WIDTH // 64, rows, 1)
    return True


labels_mod.add_patcher(gpu_patch)
try:
    from ...render import gpu_util as _gu
    _gu.on_release(_release)
except ImportError:  # pragma: no cover
    pass
