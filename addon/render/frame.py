"""Render a SceneDesc view on the GPU: every volume, composited, plus the effects' screen-space passes."""
from __future__ import annotations

import numpy as np

from . import gpu_raycast
from .desc import BACKGROUND_DEPTH


def render_view(desc, view, spv=None):
    layers = [gpu_raycast.render_item(it, view, desc.settings, spv=spv) for it in desc.volumes]
    if not layers:
        H, W = view.height, view.width
        layers = [(np.zeros((H, W, 4), np.float32), np.full((H, W), BACKGROUND_DEPTH, np.float32))]
    return gpu_raycast.composite(layers, desc.background, desc.film_transparent)
