"""Test-only model of what Blender's GLSL preprocessor does to a Python shader's source before the GL compiler sees
it (Blender 4.5 .. 5.0, source/blender/gpu/glsl_preprocess/glsl_preprocess.hh: ``Preprocessor::process`` for
python shaders runs ``remove_comments`` and then ``argument_decorator_macro_injection``), written from the
measured behaviour (the dumped sources, docs/architecture.md "The shader source and Blender's preprocessor")
and used by tests/test_glsl_preprocessor.py. Never shipped in the zip."""
import re

#: Blender's argument-qualifier rewrite: ``in float x`` -> ``in float _in_sta x _in_end`` (macros that are empty on
#: OpenGL). No word boundary in front and ``\s`` spans line breaks, so a word that merely ends in in/out/shared
#: followed by two more words (``origin`` + the next line's ``vec3 dir``) matches too.
QUALIFIER = re.compile(r"(out|inout|in|shared)\s+(\w+)\s+(\w+)")


def remove_comments(src):
    """(text, complete): Blender's comment removal. Block comments first, each from ``/*`` to the next ``*/``
    wherever they stand (also inside a line comment); a ``/*`` without an end stops it there, before the line
    comments are removed (complete = False). Then every ``//`` to the end of its line; then trailing blanks."""
    s = src
    end = 0
    while True:
        start = s.find("/*", end)
        if start < 0:
            break
        end = s.find("*/", start + 2)
        if end < 0:
            return s, False
        s = s[:start] + re.sub(r"[^\n]", " ", s[start:end + 2]) + s[end + 2:]
    end = 0
    while True:
        start = s.find("//", end)
        if start < 0:
            break
        end = s.find("\n", start + 2)
        if end < 0:
            return s, False
        s = s[:start] + " " * (end - start) + s[end:]
    return re.sub(r" *\n", "\n", s), True


def preprocess(src):
    """The source as Blender hands it to the GL compiler (the parts that matter here)."""
    s, _complete = remove_comments(src)
    return QUALIFIER.sub(r"\1 \2 _\1_sta \3 _\1_end", s)


def hazards(src):
    """The qualifier rewrites that hit something other than a whole-word qualifier (``origin``, ``t_out``...) in
    ``src`` after Blender's comment removal: each a piece of text the rewrite would mangle."""
    s, _complete = remove_comments(src)
    return [m.group(0) for m in QUALIFIER.finditer(s)
            if m.start() > 0 and (s[m.start() - 1].isalnum() or s[m.start() - 1] == "_")]
