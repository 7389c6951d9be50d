"""Render modes other than DVR (MIP family, DeMIP): defines, uniforms and numpy references.

The GLSL side is gpu_shaders/modes.glsl (included only for non-DVR modes).
"""
from __future__ import annotations


def defines(item, settings) -> dict:
    """Extra defines for item.mode (besides MODE_<mode>)."""
    return {}


def bind(shader, item, view, settings, set_uniform):
    """Set the mode's uniforms; set_uniform(shader, name, value) ignores names optimised out."""


def reference_item(item, view, settings, spv=None):
    """Numpy reference for item.mode; returns (premultiplied RGBA (H, W, 4), depth (H, W))."""
    raise NotImplementedError(f"no reference for mode {item.mode}")
