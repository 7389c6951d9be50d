"""The sections of ``make bench`` (tools/bench.py). One module per section; shared helpers in ``common``.

A section module exports:

- ``NAME``: the id used by ``--only`` and in ``meta['section_seconds']``;
- ``TARGETS``: ``{key: (op, target, source text)}`` with op ``'<='`` or ``'>='``, written as a table through
  ``targets`` (below: one target a line, checked); bench.py collects every section's targets into the one table at
  the top of docs/bench.md (in SECTIONS order);
- ``run(res, meta, quick)``: measures, writing flat numbers into ``res`` and anything else into ``meta``;
- ``docs(res, meta) -> list of markdown lines``: its part of docs/bench.md (empty when it did not run); it must
  work from docs/bench.json alone (``--docs-only``) and tolerate missing keys (older runs, ``--only``).

Adding a section: one new file here and one line in ``SECTIONS`` in tools/bench.py.

The rule for every overhead or ratio key (common.interleave): the variants alternate within rounds (>= 7 rounds
in a full run where a frame takes < 1 s), and the key gets a sibling ``<key>_noise``, this run's own noise floor
for that comparison (``common.noise``: the larger of the baseline measured twice in every round, |median(A) /
median(B) - 1|, and the ratio's standard error from both sides' spread). Where the F12
time (``bpy.ops.render.render``, what the user feels) and a core time (``render_item`` / ``render_view``) both
exist, the target applies to the F12 key and the core key is kept beside it, labelled as the core figure.
"""


def targets(table):
    """A section's ``TARGETS`` from a text table, one target a line: the key, ``<=`` or ``>=``, the target (a
    number or a fraction ``a/b``) and the source text (an indented line continues the text above). Refuses a
    malformed line or a key given twice. Returns ``{key: (op, target, source text)}`` in the table's order."""
    out, last = {}, None
    for ln in table.splitlines():
        if not ln.strip():
            continue
        if ln[0].isspace():
            if last is None:
                raise ValueError(f"bench targets: a continuation line before any target: {ln!r}")
            op, tgt, src = out[last]
            out[last] = (op, tgt, f"{src} {ln.strip()}")
            continue
        parts = ln.split(None, 3)
        if len(parts) < 4 or parts[1] not in ("<=", ">="):
            raise ValueError(f"bench targets: expected 'key <=|>= number source', got {ln!r}")
        key, op, num, src = parts
        if key in out:
            raise ValueError(f"bench targets: {key} given twice")
        a, _, b = num.partition("/")
        out[key] = (op, float(a) / float(b) if b else float(num), src.strip())
        last = key
    return out
