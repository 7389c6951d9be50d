"""Host-side timing of VOM's post pass for the bench and the report (tool-only: the add-on keeps no timings).

``with post_timer(fab) as runs:`` wraps the room's GPU functions (``effects.vom.gpu``: ``vom_table_gpu``, the
maps pass and the scans; ``post_gpu``, the whole pass) for the duration; every post pass appends
{"table", "shade", "total"} seconds to ``runs`` (what the add-on's ``last_timing`` recorded before)."""
from __future__ import annotations

import contextlib
import time


@contextlib.contextmanager
def post_timer(fab):
    G = fab.addon.effects.vom.gpu
    table_fn, post_fn = G.vom_table_gpu, G.post_gpu
    runs, cur = [], {}

    def vom_table_gpu(frame, plain):
        t0 = time.perf_counter()
        try:
            return table_fn(frame, plain)
        finally:
            cur["table"] = time.perf_counter() - t0

    def post_gpu(frame, plain):
        cur.clear()
        t0 = time.perf_counter()
        post_fn(frame, plain)
        if "table" in cur:  # the pass ran (settings that draw nothing return at once)
            total = time.perf_counter() - t0
            runs.append({"table": cur["table"], "shade": total - cur["table"], "total": total})
    G.vom_table_gpu, G.post_gpu = vom_table_gpu, post_gpu
    try:
        yield runs
    finally:
        G.vom_table_gpu, G.post_gpu = table_fn, post_fn
