"""Training cost of GeoDiff from a depth dataset against the same demos stored as clouds, in one run.

Prints figures; not a test. Run (2 CPU cores; the datasets are generated once into ``--work``)::

    MUJOCO_GL=egl OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/bench_depth_training.py

What it does:

1. generates the same demos twice (``datasets_scripts/make_metaworld_dataset.py``, Meta-World
   pick-place, ``--episodes`` of 5x candidates, identical seeds and settings): ``--geometry_obs=cloud``
   (stored cloud + robot mask + geometry) and ``--geometry_obs=depth`` (128 x 128 float32
   depth TIFFs + calibration + geometry computed from the policy's depth step);
2. runs the real ``lerobot-train --policy.type=geodiff`` on each, one after the other, with the
   same seed, steps, batch, ``--num_workers`` (fork workers, as the benchmark profiles) and
   ``--log_freq=1``. The depth run builds every cloud in the preprocessor (main process), its
   cache (``depth_cache_size``) keeping each frame's cloud after its first use;
3. reads lerobot-train's per-step ``data_s`` (loading + preprocessor) and ``updt_s``
   (forward/backward/optimizer) and prints, per dataset, the median and the sum over all steps
   and over the first epoch (``ceil(frames / batch)`` steps: cold cache), and the ratios
   depth / cloud.

Wall times depend on the machine's load; both runs share it (``os.getloadavg`` is printed).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
STEP_LINE = re.compile(r"step:(\d+) .*?updt_s:([0-9.]+) data_s:([0-9.]+)")


def run(cmd: list[str], log: Path) -> float:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "OMP_WAIT_POLICY": "PASSIVE",
           "PYTHONPATH": os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])}
    started = time.perf_counter()
    with open(log, "w") as handle:
        rc = subprocess.run(cmd, stdout=handle, stderr=subprocess.STDOUT, env=env, cwd=REPO_ROOT).returncode
    if rc != 0:
        raise SystemExit(f"{cmd[0]} failed (rc {rc}); see {log}")
    return time.perf_counter() - started


def generate(work: Path, mode: str, episodes: int) -> tuple[Path, float | None]:
    root = work / f"pick-place-{mode}"
    if (root / "meta" / "geodiff.json").is_file():
        return root, None
    from lerobot_geodiff.data.cli import config_args

    flags = config_args({"tasks": "pick-place-v3", "episodes_per_task": episodes, "output": root,
                         "repo_id": f"local/bench_{mode}", "geometry_obs": mode, "show_progress": False,
                         "overwrite": True})
    seconds = run([sys.executable, str(REPO_ROOT / "datasets_scripts" / "make_metaworld_dataset.py"), *flags],
                  work / f"generate-{mode}.log")
    return root, seconds


def train(work: Path, root: Path, mode: str, args) -> list[tuple[float, float]]:
    out = work / f"train-{mode}"
    if out.exists():
        subprocess.run(["rm", "-rf", str(out)], check=True)
    log = work / f"train-{mode}.log"
    run([str(BIN / "lerobot-train"), "--policy.type=geodiff", f"--dataset.repo_id=local/bench_{mode}",
         f"--dataset.root={root}", "--policy.device=cpu", "--policy.push_to_hub=false", f"--steps={args.steps}",
         f"--batch_size={args.batch}", f"--num_workers={args.workers}", "--dataloader_multiprocessing_context=fork",
         "--log_freq=1", f"--save_freq={args.steps}", "--seed=0", "--trackio.enable=false",
         "--policy.scheduler_warmup_steps=30", f"--output_dir={out}"], log)
    steps = [(float(m[2]), float(m[3])) for m in STEP_LINE.finditer(log.read_text())]
    if len(steps) != args.steps:
        raise SystemExit(f"{log}: {len(steps)} step lines for {args.steps} steps")
    return steps


def frames_of(root: Path) -> int:
    import json

    return int(json.loads((root / "meta" / "info.json").read_text())["total_frames"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work", type=Path, default=REPO_ROOT / "outputs" / "bench_depth_training")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)

    results = {}
    for mode in ("cloud", "depth"):
        root, seconds = generate(args.work, mode, args.episodes)
        size = sum(f.stat().st_size for f in root.rglob("*") if f.is_file())
        frames = frames_of(root)
        made = "cached" if seconds is None else f"generated in {seconds:.0f} s"
        print(f"{mode:5s} dataset {root}: {frames} frames, {size / 1e6:.1f} MB ({size / frames / 1e3:.1f} kB/frame), {made}")
        results[mode] = (frames, train(args.work, root, mode, args), os.getloadavg()[0])

    print(f"\nlerobot-train, {args.steps} steps at batch {args.batch}, {args.workers} fork workers, seconds per step:")
    summary = {}
    for mode, (frames, steps, load) in results.items():
        epoch = min(len(steps), math.ceil(frames / args.batch))
        totals = [u + d for u, d in steps]
        summary[mode] = (sum(totals), sum(totals[:epoch]), sum(totals[epoch:]) / max(1, len(totals) - epoch))
        print(f"  {mode:5s} data_s median {statistics.median(d for _, d in steps):.3f}  updt_s median "
              f"{statistics.median(u for u, _ in steps):.3f}  step median {statistics.median(totals):.3f}  "
              f"first epoch ({epoch} steps) {summary[mode][1]:.1f} s  all {summary[mode][0]:.1f} s  "
              f"(load avg at end {load:.1f})")
    cloud, depth = summary["cloud"], summary["depth"]
    print(f"ratio depth / cloud: all steps {depth[0] / cloud[0]:.2f}x, first epoch {depth[1] / cloud[1]:.2f}x, "
          f"after it (per step) {depth[2] / cloud[2]:.2f}x")


if __name__ == "__main__":
    main()
