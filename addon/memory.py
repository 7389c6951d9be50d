"""Return freed heap memory to the system after big temporary allocations (import, first-frame builds).

OpenVDB's grids and numpy's temporaries are freed at once, but glibc keeps the freed heap pages mapped: after a
512^3 import the process held ~550 MB of free heap (measured). ``trim()`` calls glibc's malloc_trim(0), which
releases them (a few ms); elsewhere it does nothing.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

_libc = None


def trim() -> bool:
    global _libc
    if not sys.platform.startswith("linux"):
        return False
    try:
        if _libc is None:
            _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return bool(_libc.malloc_trim(0))
    except (OSError, AttributeError):  # not glibc
        _libc = False
        return False
