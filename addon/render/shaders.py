"""Build ray-march shader variants from gpu_shaders/ templates; compile only what a scene uses.

``get_shader(defines, includes)`` resolves ``#include "file"`` textually, adds the defines through
GPUShaderCreateInfo and caches the compiled shader per (defines, includes). Compile errors are raised with the
GLSL log captured from the C-level stderr, so the message says what is wrong.
"""
from __future__ import annotations

import os
import re
import tempfile

from ..errors import FabricaError

SHADER_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
                          "gpu_shaders")
_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"\s*$', re.M)
_COMMENT = re.compile(r"//[^\n]*|/\*.*?\*/", re.S)
_cache: dict = {}
compile_count = 0  # how many variants were compiled in this session (tests check reuse)


def load_source(name, _seen=None):
    """A file of gpu_shaders/ with its ``#include "file"`` lines resolved (each file once per ``_seen`` set)."""
    seen = _seen if _seen is not None else set()
    name = name.replace(os.sep, "/")
    if name in seen:
        return ""
    seen.add(name)
    with open(os.path.join(SHADER_DIR, name), encoding="utf-8") as f:
        return resolve_includes(f.read(), seen)


def resolve_includes(src, _seen=None):
    """GLSL text with its ``#include "file"`` lines (paths relative to gpu_shaders/) replaced by the files."""
    seen = _seen if _seen is not None else set()
    return _INCLUDE.sub(lambda m: load_source(m.group(1), seen), src)


def strip_comments(src):
    """GLSL text without its comments (C rules: the first of ``//`` or ``/*`` opens one), every line kept in place so
    the compiler's line numbers still point into the source. Blender 5's GLSL preprocessor needs it: it removes
    the block comments first and, when one of them has no end (a ``/*`` inside a line comment, as in
    ``modes/*.glsl``), stops before removing the line comments; then its rewrite of the argument qualifiers (a
    regex with no word boundary, across line breaks) turns a comment's last word ending in in/out (``origin``)
    and the next line's declaration into one comment line (docs/architecture.md)."""
    def blank(m):
        return re.sub(r"[^\n]", " ", m.group(0)) if "\n" in m.group(0) else " "
    return _COMMENT.sub(blank, src)


def _capture_stderr(fn):
    """Run fn() with the C-level stdout and stderr redirected into a temp file (Blender logs the GLSL compiler's
    messages there); return (result, exception or None, captured text). The text is echoed back afterwards."""
    import sys
    for s in (sys.stdout, sys.stderr):
        try:
            s.flush()
        except Exception:  # noqa: BLE001
            pass
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        for fd in saved:
            os.dup2(tmp.fileno(), fd)
        try:
            res, err = fn(), None
        except Exception as e:  # noqa: BLE001 - re-raised below with the log
            res, err = None, e
        finally:
            for fd, keep in saved.items():
                os.dup2(keep, fd)
                os.close(keep)
        tmp.seek(0)
        log = tmp.read().decode("utf-8", "replace")
    if log:
        os.write(2, log.encode())
    return res, err, log


def compile_pass(info, what):
    """Compile the GPUShaderCreateInfo ``info`` of one of Fabrica's own passes (compute passes and the like, cached
    by their callers); a compile error raises RuntimeError "<what> failed to compile: <the compiler's log tail>"."""
    import gpu
    sh, err, log = _capture_stderr(lambda: gpu.shader.create_from_info(info))
    if err is not None:
        raise RuntimeError(f"{what} failed to compile: {log[-2000:]}")
    return sh


def get_shader(key, make_info):
    """Cached compile. ``key`` identifies the variant; ``make_info()`` returns the GPUShaderCreateInfo."""
    global compile_count
    sh = _cache.get(key)
    if isinstance(sh, FabricaError):
        raise sh  # a variant that failed once fails again: do not recompile it at every viewport redraw
    if sh is not None:
        return sh
    import gpu
    info = make_info()
    sh, err, log = _capture_stderr(lambda: gpu.shader.create_from_info(info))
    if err is not None:
        lines = [ln.split("|")[-1].strip() for ln in log.splitlines() if "error" in ln.lower()]
        lines = [ln for ln in lines if ln and not ln.startswith("ERROR pyGPU_Shader")]
        _cache[key] = FabricaError("Fabrica shader failed to compile: " + ("; ".join(lines[:6]) or str(err)))
        raise _cache[key]
    _cache[key] = sh
    compile_count += 1
    return sh


def clear():
    _cache.clear()
