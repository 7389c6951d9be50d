"""Render a SceneDesc view on the GPU: every volume, composited, plus the effects' screen-space passes."""
from __future__ import annotations

from . import gpu_raycast, modes
from .. import effects


def render_view(desc, view, spv=None):
    extras = [{} for _ in desc.volumes]  # per volume: the effects' extra ray-march outputs (e.g. VOM depth)
    layers = [gpu_raycast.render_item(it, view, desc.settings, spv=spv, extras=ex)
              for it, ex in zip(desc.volumes, extras)]
    rgba, depth = gpu_raycast.composite(layers, desc.background, desc.film_transparent,
                                        order=gpu_raycast.volume_order(desc.volumes, view),
                                        size=(view.height, view.width))
    # Post passes: screen-space effects on the composited image, in the order of effects.ALL
    for eff, st in effects.post_passes(desc):
        rgba = eff.post_gpu(desc, view, st, rgba, depth, extras)
    for it in desc.volumes:  # per-volume post passes (the DeMIP colour-sphere legend), in volume order
        for gpu_fn, _ref in modes.post_passes(it):
            rgba = gpu_fn(it, view, rgba)
    return rgba, depth
