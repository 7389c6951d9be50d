"""The drag of the Extrude Structure tool (thesis 7.2.1; docs/xsection.md).

Drag (``drag_axis``, ``drag_distance``): moving the picked point 1 mm along the plane's normal (in the scan's mm)
moves it ``s`` pixels along the unit screen direction ``u``; the distance follows the mouse's movement along
``u``: d = d0 + (m - m0) . u / s, so the extruded face stays under the mouse. A normal within 10 degrees of the
line of sight (the plane parallel to the view) gives no usable direction: refused with a message.
"""
from __future__ import annotations

import math

import numpy as np

from ...errors import FabricaError
from .planes import mm3

PARALLEL_DEG = 10.0   # a plane normal closer than this to the line of sight cannot be dragged along


def _project(view_matrix, window_matrix, width, height, w):
    h = np.asarray(window_matrix, np.float64) @ (np.asarray(view_matrix, np.float64) @ np.append(w, 1.0))
    if h[3] <= 0:
        raise FabricaError("the picked point is behind the view")
    return np.array([(h[0] / h[3] + 1) * 0.5 * width, (h[1] / h[3] + 1) * 0.5 * height])


def normal_step_world(item, N):
    """World displacement that raises Pi by 1 mm along the plane's normal in the scan's mm space."""
    A = mm3(item)
    m = np.linalg.solve(A.T, N)             # A^-T N: unit length by construction (Pi is in mm)
    dx = np.linalg.solve(A, m / np.linalg.norm(m))
    return np.asarray(item.index_to_world, np.float64)[:3, :3] @ dx


def drag_axis(item, N, p_index, view_matrix, window_matrix, width, height, name="the plane"):
    """(unit screen direction u (2,), pixels per mm s) of the plane's normal at index point p (module doc).
    FabricaError when the normal is within PARALLEL_DEG of the line of sight."""
    G = np.asarray(item.index_to_world, np.float64)
    w = G[:3, :3] @ p_index + G[:3, 3]
    dw = normal_step_world(item, N)
    V = np.asarray(view_matrix, np.float64)
    cam = np.linalg.inv(V)
    P = np.asarray(window_matrix, np.float64)
    ortho = abs(P[3, 3] - 1.0) < 1e-9
    sight = -cam[:3, 2] if ortho else (w - cam[:3, 3])
    sight = sight / np.linalg.norm(sight)
    cosang = abs(float(dw @ sight)) / float(np.linalg.norm(dw))
    if cosang > math.cos(math.radians(PARALLEL_DEG)):
        raise FabricaError(f"clipping plane '{name}' is parallel to the view: its normal points along the line of "
                           f"sight (within {PARALLEL_DEG:g} degrees), so a drag cannot be measured along it. Orbit "
                           "the view (or turn the plane) to see the cut at an angle")
    h = 1e-3
    a = _project(V, P, width, height, w)
    b = _project(V, P, width, height, w + h * dw)
    ds = (b - a) / h
    s = float(np.linalg.norm(ds))
    if not (np.isfinite(s) and s > 1e-9):
        raise FabricaError(f"clipping plane '{name}': the drag direction cannot be measured in this view")
    return ds / s, s


def drag_distance(d0, press, mouse, axis, pixels_per_mm):
    """d0 + (mouse - press) . u / s, clamped at 0 (mm)."""
    m = np.asarray(mouse, np.float64) - np.asarray(press, np.float64)
    return max(0.0, float(d0) + float(m @ np.asarray(axis, np.float64)) / float(pixels_per_mm))


# ----------------------------------------------------------------------------------------------- the tool's session
class DragSession:
    """One drag of the Extrude Structure tool (operators/xsection.py holds only the Blender class): the pick at the
    press, the plane being dragged (Space: the other candidate), the growth on demand, and what Esc restores.
    FabricaError from the constructor: nothing to drag there (nothing changed)."""

    def __init__(self, obj, view, press, depsgraph):
        from . import extrude as X
        from .pick import pick
        from .scene import item_and_plain
        self.obj, self.view = obj, view
        self.press = (float(press[0]), float(press[1]))
        self.pick = pick(obj, view, int(press[0]), int(press[1]), depsgraph=depsgraph)
        self.item, self.plain = item_and_plain(obj, depsgraph)
        self.saved = X.snapshot_state(obj)
        self.growth = None
        self.grown = []
        self.candidates = list(self.pick.planes)
        self.message = ""
        if self.pick.structure == 0 and not self.pick.on_section:
            raise FabricaError(f"the picked point of '{obj.name}' is not on a cross-section: click on the cut face "
                               "to grow a structure there")
        self.begin_plane(self.candidates[0])

    def begin_plane(self, slot):
        """Set up the drag for plane ``slot``: its screen axis, the structure's current distance, growth."""
        from . import extrude as X
        from .scene import check_cuts
        pk, obj = self.pick, self.obj
        name, N, C = check_cuts(self.item, self.plain, slot)
        v = self.view
        self.axis, self.ppmm = drag_axis(self.item, N, pk.position, v.view_matrix, v.proj_matrix, v.width,
                                         v.height, name)
        self.plane_name = name
        st = obj.data.fabrica.clip
        sid = pk.structure if pk.structure else (self.growth.structure if self.growth else 0)
        e = X.extrusion_entry(st, sid, slot, create=False) if sid else None
        self.d0 = float(e.distance) if e is not None else 0.0
        self.slot = slot
        if pk.structure == 0 or X.is_grown(st, pk.structure):
            # (switching planes: what grew stays, and the growth continues on the other plane)
            self.growth = X.Growth(obj, self.item, self.plain, slot, pk.position, structure=sid if sid else 0)
            self.grown.append(self.growth)
        self.distance = self.d0
        self.structure = self.growth.structure if self.growth is not None else pk.structure

    def header(self):
        """The header text: what is extruded from which plane, how far, the keys."""
        from .extrude import structure_name
        if self.growth is not None and self.growth.new:
            name = f"new structure {self.structure}"
        else:
            name = structure_name(self.obj.data.fabrica, self.structure)
        other = "  Space: other plane" if len(self.candidates) > 1 else ""
        return (f"Extrude {name} from {self.plane_name}: {self.distance:.1f} mm   (release: confirm, "
                f"Esc / right click: cancel{other})" + (f"   {self.message}" if self.message else ""))

    def move(self, mouse):
        """The mouse at ``mouse`` (region pixels): the distance follows it, growth reaches it. Returns a warning
        (a growth that stopped) or None."""
        from .extrude import set_extrusion
        self.distance = drag_distance(self.d0, self.press, mouse, self.axis, self.ppmm)
        warning = None
        if self.growth is not None and self.growth.stopped is None:
            try:
                self.growth.grow(self.distance)
            except FabricaError as e:
                self.message = warning = str(e)
        if self.structure:
            set_extrusion(self.obj, self.structure, self.slot, self.distance, self.pick.position)
        return warning

    def switch(self, mouse):
        """Space: hand the drag to the other candidate plane (the extrusion from this one as it was before)."""
        if len(self.candidates) < 2:
            return
        other = next(s for s in self.candidates if s != self.slot)
        try:
            self._restore_extrusion(self.structure, self.slot)
            self.press = (float(mouse[0]), float(mouse[1]))
            self.begin_plane(other)
            self.message = ""
        except FabricaError as e:
            self.message = str(e)

    def _restore_extrusion(self, sid, slot):
        from .extrude import extrusion_entry
        st = self.obj.data.fabrica.clip
        e = extrusion_entry(st, sid, slot, create=False)
        if e is None:
            return
        old = next((x for x in self.saved["ex"] if x[1] == sid and x[2] == slot), None)
        if old is None:
            st.extrusions.remove(list(st.extrusions).index(e))
        else:
            e.distance, e.connected, e.seed = old[3], old[4], old[5]
        self.obj.data.update_tag()

    def finish(self):
        """Release: keep every growth step. Returns False (everything restored) when a growth grew nothing."""
        from .extrude import restore_state
        for g in self.grown:
            g.confirm()
        if self.structure and self.growth is not None and not any(
                e.structure == self.structure for e in self.obj.data.fabrica.clip.edits):
            # nothing grew at all: a growth that did not reach the cut-away side leaves no structure
            restore_state(self.obj, self.saved)
            return False
        return True

    def cancel(self):
        """Esc / right click: every growth step dropped, the datablock as before the press."""
        from .extrude import restore_state
        for g in reversed(self.grown):
            g.cancel()
        restore_state(self.obj, self.saved)
