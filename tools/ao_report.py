"""DSAT ambient-occlusion error report: DSAT occ vs exact mean-opacity truth and Monte-Carlo sphere/hemisphere AO,
vicinity sizes 5, 10, 20, 40, 1 box vs 8 octants, with timings (numpy; no GPU needed).

    .venv/bin/python tools/ao_report.py [--n 64] [--points 1500] [--rays 64] [--out out/ao_report.md]

Imports the source tree as the package ``fabrica`` (or the installed extension when FABRICA_ZIP is set and
the caller installed it); the functions live in tools/ao_truth.py (``report_item``, ``ao_report``,
``format_report``), bound to the package with ``ao_truth.bind``.
"""
import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_package():
    spec = importlib.util.spec_from_file_location("fabrica", ROOT / "__init__.py",
                                                  submodule_search_locations=[str(ROOT)])
    mod = importlib.util.module_from_spec(spec)
    sys.modules["fabrica"] = mod
    spec.loader.exec_module(mod)
    return mod


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--points", type=int, default=1500)
    ap.add_argument("--rays", type=int, default=64)
    ap.add_argument("--sizes", default="5,10,20,40")
    ap.add_argument("--out", default=str(ROOT / "out" / "ao_report.md"))
    a = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))  # samples/
    fab = load_package()
    for m in ("addon.tf", "addon.render.desc", "addon.render.derived", "addon.render.reference"):
        importlib.import_module(f"fabrica.{m}")  # what ao_truth uses (register() would load them)
    sys.path.insert(0, str(ROOT / "tools"))
    import ao_truth as D
    D.bind(fab)
    t = time.perf_counter()
    item = D.report_item(a.n)
    rows = D.ao_report(item, sizes=tuple(int(s) for s in a.sizes.split(",")), points=a.points, rays=a.rays)
    text = (f"DSAT AO error, torso({a.n}) {item.array.shape[::-1]} voxels, {rows[0]['points']} surface points, "
            f"{a.rays} MC rays, total {time.perf_counter() - t:.1f} s\n\n" + D.format_report(rows))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    print(text)
    return rows


if __name__ == "__main__":
    main()
