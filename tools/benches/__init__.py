"""The sections of ``make bench`` (tools/bench.py). One module per section; shared helpers in ``common``.

A section module exports:

- ``NAME``: the id used by ``--only`` and in ``meta['section_seconds']``;
- ``TARGETS``: ``{key: (op, target, source text)}`` with op ``'<='`` or ``'>='``; bench.py collects every
  section's targets into the one table at the top of docs/bench.md (in SECTIONS order);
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
