"""The effects: each one a subclass of the core's interface ``render.effect.Effect`` (read its docstring: every
declaration and every method, with its no-op default), one instance registered here, in chain order.

The chain order is the order of CHAIN: unsharp before dsat (unsharp masking works on the Phong colour, thesis
4.2.1; DSAT then subtracts its occlusion from the enhanced colour, eq. 5.15; docs/unsharp.md); clip: the
cross-sections (ch. 7); the finish last: its post pass finishes what VOM has shaded (issue 11). meshdepth is
internal (the frame switches it on when there are meshes).

Adding an effect: its room (a module or package here exposing ``EFFECT``) and its name in CHAIN.
``register(effect)`` / ``unregister(effect)`` add or remove one at run time (tests add dummy effects that way).
"""
from __future__ import annotations

import importlib

from ..render.effect import (ALL, Effect, active, background_parts, by_name, in_defines, post_passes,  # noqa: F401
                             register, unregister, user_effects, wants_front, warnings)

CHAIN = ["meshdepth", "unsharp", "dsat", "extao", "vom", "clip", "finish"]

for _name in CHAIN:
    register(importlib.import_module(f".{_name}", __name__).EFFECT)
