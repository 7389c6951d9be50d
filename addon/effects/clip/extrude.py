"""Extrusions, growth on demand and the scripting call ``extrude`` (thesis 7.2.1-7.2.3; docs/xsection.md). The
ray-march side is gpu.py / reference.py; picking pick.py, the drag drag.py.

Growth (``Growth``): for a pick with no label (raw or partly segmented volumes) a new structure id (the smallest
free one) grows from the picked voxel, face-connected, over voxels whose density lies in the seed material's range
under the TF (``grow.tf_density_range`` of the LUT alpha and window at the seed's raw value), label 0, connected
through voxel centres with 0 < Pi <= d (the kept side never connects; nor does anything past the drag), plus their
rim: the voxels face-adjacent to that path with centres in -h < Pi <= 0 or d < Pi <= d + h (h = half the voxel
diagonal: the cells the extruded band touches; they connect nothing), slab by slab (2 voxel diagonals) only as far
as the drag reaches, keeping the active front; every call's new voxels go into the label volume's working copy
(edits.py) and reach the GPU as a patch. A structure grown earlier continues from the new pick (its voxels are
passable again). A drag that would add more than the volume's growth budget stops growing with a message (what was
grown stays).
"""
from __future__ import annotations

import math

import numpy as np

from ...errors import FabricaError
from . import edits, grow
from .planes import half_diagonal_mm, mm3
from .scene import check_cuts, item_and_plain, plane_geometry, plane_slot, volume_object  # noqa: F401 (scripts, tools)


def extrusion_entry(st, structure, slot, create=True):
    for e in st.extrusions:
        if e.structure == structure and e.plane == slot:
            return e
    if not create:
        return None
    e = st.extrusions.add()
    e.structure, e.plane = int(structure), int(slot)
    return e


def structure_name(fs, structure):
    for lab in fs.labels:
        if lab.label_id == structure:
            return lab.name or f"Label {structure}"
    return f"Label {structure}"


def is_grown(st, structure):
    return any(e.structure == structure for e in st.edits)


def snapshot_state(obj):
    """Everything an extrusion may change on the volume datablock (for Esc and failed calls)."""
    st = obj.data.fabrica.clip
    fs = obj.data.fabrica
    return {"ex": [(e.name, e.structure, e.plane, e.distance, e.connected, tuple(e.seed)) for e in st.extrusions],
            "edits": [(e.token, e.structure, e.voxels) for e in st.edits],
            "labels": [(lab.label_id, lab.name) for lab in fs.labels], "index": st.extrusions_index}


def restore_state(obj, s):
    st = obj.data.fabrica.clip
    fs = obj.data.fabrica
    st.extrusions.clear()
    for name, sid, pl, d, con, seed in s["ex"]:
        e = st.extrusions.add()
        e.name, e.structure, e.plane, e.distance, e.connected, e.seed = name, sid, pl, d, con, seed
    st.extrusions_index = s["index"]
    # growth only appends (edits, label entries): drop what came after (indexing a collection is linear in RNA,
    # so never scan a 65535-entry label list by index)
    while len(st.edits) > len(s["edits"]):
        st.edits.remove(len(st.edits) - 1)
    while len(fs.labels) > len(s["labels"]):
        fs.labels.remove(len(fs.labels) - 1)
    obj.data.update_tag()


# ----------------------------------------------------------------------------------------------- growth
class Growth:
    """On-demand region growing of one structure from one seed on one plane (module doc). ``grow(d)`` extends it
    to distance d (mm); ``confirm()`` keeps it (sidecar file, datablock entry), ``cancel()`` removes it."""

    def __init__(self, obj, item, plain, slot, seed_xyz, structure=0, budget=None):
        st = obj.data.fabrica.clip
        self.obj, self.item, self.slot = obj, item, slot
        self.key = tuple(item.key)
        self.vdb = item.key[0]
        name, N, C = check_cuts(item, plain, slot)
        self.plane_name = name
        self.budget = int(st.grow_budget if budget is None else budget)
        # item_and_plain synced the working copy with the datablock: item.labels is it, or the base labels when
        # no step is applied (then the working copy, made from them, holds the same ids)
        w = edits.work_for(self.key, item.labels, item.array.shape, obj.name)
        self.work = w
        nz, ny, nx = item.array.shape
        si = np.rint(np.asarray(seed_xyz, np.float64)).astype(np.int64)
        if np.any(si < 0) or np.any(si >= (nx, ny, nz)):
            raise FabricaError(f"the seed {tuple(seed_xyz)} lies outside the volume '{obj.name}'")
        self.seed = tuple(float(v) for v in si)
        seed_value = float(item.array[si[2], si[1], si[0]])
        from ...render import derived
        vmin, vmax = derived.value_range(item)
        if not item.opacity_scale > 0:
            raise FabricaError(grow._AIR.format(s=seed_value))
        self.range = grow.tf_density_range(np.asarray(item.lut, np.float64)[:, 3], item.window, vmin, vmax,
                                                  seed_value)
        self.new = structure == 0
        if self.new:
            try:
                structure = grow.first_free_id(w.labels)
            except FabricaError:
                raise FabricaError(f"'{obj.name}': no free structure id left: the label texture holds ids "
                                   f"1..{np.iinfo(np.uint16).max} and every one is used, so a new structure "
                                   "cannot be grown") from None
        self.structure = int(structure)
        self.h = half_diagonal_mm(item)
        p0 = -C * N / float(N @ N)  # the grower's editing side: Pi > 0
        if self.new:
            self.target = w.labels            # grows straight into the working copy
            self.existing = 0
        else:
            self.target = w.labels.copy()     # the structure's voxels passable again
            was = self.target == self.structure
            self.existing = int(np.count_nonzero(was))
            self.target[was] = 0
        self.grower = grow.RegionGrower(item.array, self.target, self.seed, self.range, p0, N, self.structure,
                                               index_to_mm=mm3(item), budget=self.budget + self.existing,
                                               rim_mm=self.h)
        self.token = edits.new_token()
        self.added = 0
        self.distance = 0.0
        self.stopped = None  # the message once over budget
        edits.begin_step(self.key, self.token, self.structure)
        edits._live.add(self.token)
        e = st.edits.add()
        e.token, e.structure, e.voxels = self.token, self.structure, 0
        obj.data.update_tag()

    def grow(self, d):
        """Grow to extrusion distance d (mm). Returns the voxels this call added; over the budget: stops (nothing of
        this call kept), remembers the message and raises FabricaError."""
        if self.stopped is not None:
            raise FabricaError(self.stopped)
        self.grower.budget = self.budget - self.added + (0 if self.new else self.existing)
        try:
            r = self.grower.grow_to(float(d))
        except FabricaError as e:
            self.stopped = f"'{self.obj.name}': {e}"
            raise FabricaError(self.stopped) from None
        idx = r.indices
        if not self.new and idx.size:
            idx = idx[self.work.labels.reshape(-1)[idx] == 0]
        edits.add_voxels(self.key, self.token, idx, written=self.new)
        self.added += int(idx.size)
        self.distance = max(self.distance, float(d))
        if idx.size:
            self.obj.data.update_tag()
        return int(idx.size)

    def confirm(self):
        """Keep the step (its file beside the .vdb, the datablock entry); a step that grew nothing is dropped, no
        file written. Returns the voxel count."""
        if self.added == 0:
            self.cancel()
            return 0
        st = self.obj.data.fabrica.clip
        edits._live.discard(self.token)
        n = edits.save_step(self.token, self.vdb)
        for e in st.edits:
            if e.token == self.token:
                e.voxels = n
        if self.new and n:
            fs = self.obj.data.fabrica
            if not any(lab.label_id == self.structure for lab in fs.labels):
                lab = fs.labels.add()
                lab.label_id, lab.name = self.structure, f"Grown {self.structure}"
        self.obj.data.update_tag()
        return n

    def _drop_entry(self):
        st = self.obj.data.fabrica.clip
        for i in range(len(st.edits) - 1, -1, -1):
            if st.edits[i].token == self.token:
                st.edits.remove(i)

    def cancel(self):
        edits._live.discard(self.token)
        edits.discard_step(self.key, self.token)
        self._drop_entry()
        self.obj.data.update_tag()


# ----------------------------------------------------------------------------------------------- scripting API
def set_extrusion(obj, structure, slot, distance, seed=None, connected=None):
    st = obj.data.fabrica.clip
    e = extrusion_entry(st, structure, slot, create=False)
    fresh = e is None
    if fresh:
        e = extrusion_entry(st, structure, slot)
    e.distance = float(distance)
    if seed is not None:
        e.seed = tuple(float(v) for v in seed)
    if connected is not None:
        e.connected = bool(connected)
    elif fresh:  # a new extrusion takes the volume's default (grown structures are connected by construction)
        e.connected = bool(st.connected) and not is_grown(st, structure)
    e.name = f"{structure_name(obj.data.fabrica, structure)} from Plane {slot}"
    st.extrusions_index = list(st.extrusions).index(e)
    obj.data.update_tag()
    return e


def extrude(volume, structure, plane, distance, seed=None, connected=None, depsgraph=None):
    """Pull ``structure`` (a label id) out of the cut of ``plane`` (1, 2 or the plane object) by ``distance`` mm,
    like a drag of the Extrude Structure tool without a mouse (scripts, batch). ``structure`` 0 with ``seed``
    (an index-space point (x, y, z) on the section) grows a new structure on demand (raw and partly segmented
    scans). A structure grown earlier continues growing from ``seed`` (or its stored seed). Returns the
    structure id. FabricaError (nothing changed) for a bad volume, plane, distance, structure or seed, a seed in
    air, a growth over the budget, or no free id."""
    obj = volume_object(volume)
    st = obj.data.fabrica.clip
    slot = plane_slot(st, plane)
    d = float(distance)
    if not (math.isfinite(d) and d >= 0):
        raise FabricaError(f"the extrusion distance must be a finite length >= 0 mm, got {distance}")
    item, plain = item_and_plain(obj, depsgraph)
    check_cuts(item, plain, slot)
    S = int(structure or 0)
    before = snapshot_state(obj)
    try:
        if S == 0:
            if d == 0:
                raise FabricaError(f"'{obj.name}': growing a new structure by 0 mm grows nothing: give the distance "
                                   "(> 0 mm) to pull it out of the cut")
            if seed is None:
                raise FabricaError("growing a new structure needs a seed: the index-space point (x, y, z) of a "
                                   "voxel on the cross-section")
            g = Growth(obj, item, plain, slot, seed)
            try:
                g.grow(d)
            except FabricaError:
                g.cancel()
                raise
            if g.confirm() == 0:
                raise FabricaError(f"nothing grew from the seed {tuple(seed)}: the picked material does not reach "
                                   "the cut-away side of the plane")
            S = g.structure
            set_extrusion(obj, S, slot, d, g.seed)
            return S
        lab = item.labels
        if lab is None or not 0 < S <= 65535 or not np.any(lab == S):
            raise FabricaError(f"structure {S} is not in the label volume of '{obj.name}'")
        e = extrusion_entry(st, S, slot, create=False)
        use_seed = seed if seed is not None else (tuple(e.seed) if e is not None else None)
        if e is None and d == 0:
            return S  # no extrusion to set back: nothing to write
        if is_grown(st, S) and use_seed is not None and d > 0:
            g = Growth(obj, item, plain, slot, use_seed, structure=S)
            try:
                g.grow(d)
            except FabricaError:
                g.cancel()
                raise
            g.confirm()
        set_extrusion(obj, S, slot, d, use_seed, connected)
        return S
    except FabricaError:
        restore_state(obj, before)
        raise
