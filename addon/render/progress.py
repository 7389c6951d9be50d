"""What the renderer is building right now, for the user: Blender's render status line (F12, batch) and the
viewport's header text. Builders call ``note(text)``; the engine routes the notes into
``RenderEngine.update_stats`` while it renders (``with reporting(sink): ...``), and in a background render (a farm,
``blender -b``, where no status line is drawn) onto the console as ``Fabrica: <text>`` lines. Outside a render:
nothing."""
from __future__ import annotations

from contextlib import contextmanager

_sink = None

LABELS = {"range": "the value range", "unorm16": "the density", "bricks": "the empty-space bricks",
          "occupancy": "the occupancy of the transfer function", "dsat": "the DSAT summed-area table",
          "dsat_q": "the DSAT quantised densities", "dsat_ref": "the reference's summed-area table",
          "label_max": "the label ids"}


def note(text):
    if _sink is not None:
        try:
            _sink(text)
        except Exception:  # noqa: BLE001 - a status line must never stop a render
            pass


def building(kind):
    note(f"Building {LABELS.get(kind, kind)}")


@contextmanager
def reporting(sink):
    global _sink
    old = _sink
    _sink = sink
    try:
        yield
    finally:
        _sink = old
