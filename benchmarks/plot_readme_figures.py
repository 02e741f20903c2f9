#!/usr/bin/env python
"""Draw the README's two figures from committed records (no training, no env):

    python benchmarks/plot_readme_figures.py        # -> docs/img/table3.png, docs/img/pipeline.png

``table3.png``: the report stage of ``--profile`` (default ``table3_v2``, the headline) rendered
from ``benchmarks/results/<profile>/records`` into a temporary directory (``run_benchmark.py
--stages report --import-records``, the same aggregation as ``results.md``), drawn as bars by
``plots.plot_table_iii``; tasks not yet run have no bars.

``pipeline.png`` (from ``--pipeline-records``, table3's): one decision of the table3 GeoDiff policy (pick-out-of-hole, training seed 0,
2000 steps at batch 64), recorded by the evaluation in ``heldout-step2000-selection.npz``
(episode 0, layout seed 100000), drawn by ``plots.plot_decision_pipeline``, which refuses it unless
the c_target it recomputes from the recorded cloud gives the recorded J of every candidate.
Decision 8 (step 64) is the episode's first whose candidates disagree on collisions while the
target is a cluster: the figure then shows each stage doing something.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

import numpy as np  # noqa: E402

from benchmarks.harness import plots  # noqa: E402

RESULTS = REPO_ROOT / "benchmarks" / "results"
OUT_DIR = REPO_ROOT / "docs" / "img"


def table3_results(records: Path, profile: str = "table3_v2") -> dict:
    """``results.json`` of ``profile``'s report rendered from ``records`` (in a temporary output)."""
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([sys.executable, str(REPO_ROOT / "benchmarks" / "run_benchmark.py"), "--profile", profile,
                        "--import-records", str(records), "--stages", "report", "--output", tmp],
                       check=True, cwd=REPO_ROOT, stdout=subprocess.DEVNULL)
        return json.loads((Path(tmp) / "results.json").read_text())


def selection_record(records: Path, task: str, seed: int) -> tuple[Path, dict]:
    """The final held-out GeoDiff evaluation of ``task`` / training ``seed``: its selection npz and record."""
    found = sorted(records.glob(f"runs/{task}/geodiff/seed{seed}-*/eval/geodiff/heldout-step*-selection.npz"))
    if len(found) != 1:
        raise SystemExit(f"expected one GeoDiff selection record for {task} seed {seed} under {records}, found {found}")
    npz = found[0]
    return npz, json.loads(npz.with_name(npz.name.replace("-selection.npz", ".json")).read_text())


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", default="table3_v2", help="the profile whose Table III bars are drawn")
    parser.add_argument("--records", type=Path, help="its records (default: benchmarks/results/<profile>/records)")
    parser.add_argument("--pipeline-records", type=Path, default=RESULTS / "table3" / "records",
                        help="the records holding --task's selection npz")
    parser.add_argument("--output", type=Path, default=OUT_DIR)
    parser.add_argument("--task", default="pick-out-of-hole-v3")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--decision", type=int, default=8, help="index of the recorded decision")
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    args.output.mkdir(parents=True, exist_ok=True)

    res = table3_results(args.records or RESULTS / args.profile / "records", args.profile)
    plots.plot_table_iii(res, args.output / "table3.png")

    npz, record = selection_record(args.pipeline_records, args.task, args.seed)
    data = dict(np.load(npz))
    k = args.decision
    item = record["item"]
    title = (f"GeoDiff's decision at step {int(data['step'][k])} of a held-out {item['task'].removesuffix('-v3')} "
             f"episode (layout seed {item['seeds'][0]}; policy trained {item['step']} steps, training seed "
             f"{item['seed']}; recorded by the table3 evaluation)")
    plots.plot_decision_pipeline(data, k, record, args.output / "pipeline.png", title)
    for name in ("table3.png", "pipeline.png"):
        print(args.output / name)


if __name__ == "__main__":
    main()
