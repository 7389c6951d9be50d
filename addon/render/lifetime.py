"""What Fabrica holds in memory for a volume lives as long as a datablock reads it: ``collect()`` (the engine
calls it at each frame, inside the GPU context) drops the read-back arrays of files no live datablock reads any
more (``readback.prune``), the derived arrays, the GPU textures and the gradient-w bookkeeping keyed by them,
and what each effect holds (``Effect.forget``: clip's edited label volumes)."""
from __future__ import annotations

from .. import readback
from . import derived, effect, gpu_raycast, gpu_util


def collect():
    """Drop everything keyed by data no live datablock reads any more. Returns how many files went."""
    dead = readback.prune()
    if not dead:
        return 0
    dead = set(dead)

    def mentions(k):
        if isinstance(k, str):
            return k in dead
        if isinstance(k, tuple):
            return any(mentions(x) for x in k)
        return False
    derived.drop(mentions)
    gpu_util.drop(mentions)
    gpu_raycast.forget(mentions)
    for eff in effect.ALL:
        eff.forget(mentions)
    return len(dead)
