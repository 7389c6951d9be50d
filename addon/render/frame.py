"""Render a SceneDesc view on the GPU: every volume, composited, plus the effects' screen-space passes."""
from __future__ import annotations

import numpy as np

from . import gpu_raycast, modes
from .. import effects
from .desc import BACKGROUND_DEPTH


def render_view(desc, view, spv=None):
    extras = [{} for _ in desc.volumes]  # per volume: the effects' extra ray-march outputs (e.g. VOM depth)
    layers = [gpu_raycast.render_item(it, view, desc.settings, spv=spv, extras=ex)
              for it, ex in zip(desc.volumes, extras)]
    if not layers:
        H, W = view.height, view.width
        layers = [(np.zeros((H, W, 4), np.float32), np.full((H, W), BACKGROUND_DEPTH, np.float32))]
    rgba, depth = gpu_raycast.composite(layers, desc.background, desc.film_transparent)
    # Post passes: screen-space effects on the composited image, in the order of effects.ALL
    for eff, st in effects.post_passes(desc):
        rgba = eff.post_gpu(desc, view, st, rgba, depth, extras)
    for it in desc.volumes:  # per-volume post passes (the DeMIP colour-sphere legend), in volume order
        for gpu_fn, _ref in modes.post_passes(it):
            rgba = gpu_fn(it, view, rgba)
    return rgba, depth
