"""Compare two bench runs key by key: is any target key worse than its run-to-run noise?

    python3 tools/bench_compare.py OLD.json NEW.json [--all]

For every key that has a target (the sections' TARGETS, read from tools/benches/*.py without importing them, so no
Blender is needed) and is in both files: the old and new value, the change in the target's "worse" direction, the
noise floor of each run (``<key>_noise``; the larger one is used) and a verdict: *worse* when the change exceeds
the noise, *better*, or *same*. ``--all`` also compares every other ratio-like key both runs hold (``*_over_*``,
``*_speedup*``, ``*_overhead*``). Absolute times (ms, s) are not compared: they follow the machine's load, the
ratios within one run do not (docs/bench.md).
"""
from __future__ import annotations

import argparse
import ast
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def targets():
    out = {}
    for f in sorted((HERE / "benches").glob("*.py")):
        tree = ast.parse(f.read_text())
        for node in tree.body:
            if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "TARGETS" for t in node.targets):
                try:
                    val = ast.literal_eval(node.value)
                except ValueError:
                    continue
                for k, (op, tgt, _src) in val.items():
                    out[k] = (op, float(tgt), f.stem)
    return out


def ratio_like(k):
    return any(s in k for s in ("_over_", "_speedup", "_overhead")) and not k.endswith("_noise")


def compare(old, new, keys):
    rows = []
    for k, op in keys:
        a, b = old.get(k), new.get(k)
        if not isinstance(a, (int, float)) or not isinstance(b, (int, float)):
            continue
        noise = max(float(old.get(f"{k}_noise", 0.0) or 0.0), float(new.get(f"{k}_noise", 0.0) or 0.0))
        worse = (b - a) if op == "<=" else (a - b)  # > 0: moved away from the target
        verdict = "same"
        if worse > noise:
            verdict = "worse"
        elif -worse > noise:
            verdict = "better"
        rows.append((k, a, b, worse, noise, verdict))
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--all", action="store_true")
    a = ap.parse_args(argv)
    old, new = json.loads(Path(a.old).read_text()), json.loads(Path(a.new).read_text())
    t = targets()
    keys = [(k, op) for k, (op, _tgt, _s) in t.items()]
    if a.all:
        keys += [(k, ">=" if "speedup" in k else "<=") for k in sorted(new) if ratio_like(k) and k not in t]
    rows = compare(old, new, keys)
    print("| key | old | new | change (worse +) | noise | verdict |")
    print("|---|---|---|---|---|---|")
    for k, x, y, w, n, v in rows:
        print(f"| `{k}` | {x:.4g} | {y:.4g} | {w:+.3g} | {n:.3g} | {v} |")
    bad = [r for r in rows if r[5] == "worse"]
    print(f"\n{len(rows)} keys compared; {len(bad)} worse than the noise" + (": " + ", ".join(r[0] for r in bad)
                                                                          if bad else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
