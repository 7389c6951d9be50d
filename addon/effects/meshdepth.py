"""Meshes in the picture: the volumes' rays stop at the opaque mesh depth (issue 13; the meshes themselves are
drawn by render/meshes.py). An internal part of the frame, not a user effect: it has no Settings, the frame puts
it on every volume of a view that has meshes (``frame.render_frame`` / ``reference.render_frame``) with the mesh
depth of that view -- a GPU texture (``texture``) or, for the reference, an array (``depth``).

interval hook: t1 = min(t1, mesh camera depth * dlen) (t / dlen is the camera depth), every render mode; where no
mesh is the depth is BACKGROUND_DEPTH and nothing changes.
"""
from __future__ import annotations
from ..render.effect import Effect

import numpy as np

NAME = "meshdepth"
INTERNAL = True  # no Settings / panel: props, snapshot and ui skip it
DEFINE = "USE_MESH_DEPTH"
MODES = ("DVR", "MIP", "MINIP", "LMIP", "MIDA", "DEMIP", "DEMIP_SPHERE")
HOOKS = {"interval": "meshdepth_interval"}
SAMPLERS = [("FLOAT_2D", "u_mesh_depth")]
GLSL = """
void meshdepth_interval(FabRay ray, inout float t0, inout float t1)
{
  t1 = min(t1, texelFetch(u_mesh_depth, ivec2(gl_FragCoord.xy), 0).r * ray.dlen);
}
"""


def defines(plain) -> dict:
    return {DEFINE: "1"}


def bind(shader, item, plain, view):
    shader.uniform_sampler("u_mesh_depth", plain["texture"])


def reference_interval(item, plain, rays, t0, t1):
    return t0, np.minimum(t1, np.asarray(plain["depth"], np.float64) * rays.dlen)


# ----------------------------------------------------------------------------------------- the effect
class _MeshDepth(Effect):
    """Internal: rays end at the opaque meshes' depth (render/meshes.py)."""
    NAME = NAME
    INTERNAL = INTERNAL
    DEFINE = DEFINE
    MODES = MODES
    HOOKS = HOOKS
    SAMPLERS = SAMPLERS
    GLSL = GLSL
    bind = staticmethod(bind)
    reference_interval = staticmethod(reference_interval)

    def defines(self, plain, settings=None):
        return defines(plain)


EFFECT = _MeshDepth()
