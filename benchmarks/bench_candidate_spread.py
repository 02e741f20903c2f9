#!/usr/bin/env python
"""What physics-aware selection had to choose from: the spread of GeoDiff's N candidates on every
recorded decision (``*-selection.npz``: the first held-out episode of each evaluated run) under a
records or results folder, with ``benchmarks.harness.report.candidate_spread``.

    python benchmarks/bench_candidate_spread.py [benchmarks/results]

Prints per file: the profile folder, task, variant and training seed, the recorded decisions, the
candidates' spread (median and p90, cm: a candidate's largest distance from the candidates' mean
path), the decisions with mixed collision verdicts (where best-of-N can avoid a predicted
collision) and those where all N collide. Reads files only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.harness.report import candidate_spread  # noqa: E402


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", nargs="?", default="benchmarks/results", type=Path)
    args = parser.parse_args(argv)
    print(f"{'file':<78} {'decisions':>9} {'spread cm median / p90':>23} {'mixed %':>8} {'all collide %':>13}")
    for path in sorted(args.root.rglob("*-selection.npz")):
        out = candidate_spread([path])
        if out is None:
            continue
        parts = path.relative_to(args.root).parts  # <profile>/records/runs/<task>/<method>/<run>/eval/<variant>/<file>
        profile = parts[0] if len(parts) > 7 else "."
        task, run, variant = (parts[-6], parts[-4], parts[-2]) if len(parts) >= 6 else ("?", "?", "?")
        name = f"{profile}: {task} {variant} {run.split('-')[0]} {path.name.removesuffix('-selection.npz')}"
        print(f"{name[:78]:<78} {out['decisions']:>9} {out['spread_cm_median']:>12.2f} / {out['spread_cm_p90']:<8.2f} "
              f"{out['mixed_verdicts'] * 100:>8.0f} {out['all_colliding'] * 100:>13.0f}")


if __name__ == "__main__":
    main()
