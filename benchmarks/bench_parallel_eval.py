#!/usr/bin/env python
"""Episodes per hour of ``lerobot-eval --eval.batch_size=K --eval.use_async_envs=true`` for K = 1, 2, 4.

    python benchmarks/bench_parallel_eval.py                       # regression checkpoint, metaworld_pc
    python benchmarks/bench_parallel_eval.py --checkpoint outputs/demo/train/checkpoints/last/pretrained_model \
        --episodes 20 --episode-length 200 --batch-sizes 1,2,4,8

One ``lerobot-eval`` per K on the same seeds (episode j: seed ``--seed`` + j for every K). Printed
per K: LeRobot's own ``eval_s`` (env construction, worker start-up and the rollouts) and the
command's wall time (plus Python start-up and the policy load), episodes per hour from each,
the success rate and mean return, and how the episodes compare with K = 1: the seeds are the
same; the returns differ only through the policy's sampling noise, which GeoDiff draws for the K
rows of a batch at once (tests/test_parallel_eval.py pins everything else exactly).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def run_eval(args: argparse.Namespace, batch_size: int, out: Path) -> dict:
    cmd = [str(BIN / "lerobot-eval"), f"--policy.path={args.checkpoint}", f"--policy.device={args.device}",
           f"--env.type={args.env_type}", f"--env.task={args.task}", f"--env.num_points={args.num_points}",
           f"--env.episode_length={args.episode_length}", f"--eval.n_episodes={args.episodes}",
           f"--eval.batch_size={batch_size}", "--eval.use_async_envs=true", f"--seed={args.seed}", f"--output_dir={out}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
           "OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO_ROOT)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"lerobot-eval (K={batch_size}) failed:\n{proc.stderr[-4000:]}")
    info = json.loads((out / "eval_info.json").read_text())
    episodes = [e for task in info["per_task"] for e in task["metrics"]["per_episode"]]
    return {"K": batch_size, "wall_s": wall, "eval_s": info["overall"]["eval_s"], "episodes": episodes,
            "pc_success": info["overall"]["pc_success"], "avg_sum_reward": info["overall"]["avg_sum_reward"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, default=REPO_ROOT / "tests" / "artifacts" / "regression_checkpoint",
                        help="a pretrained_model directory (default: the tests' tiny regression checkpoint)")
    parser.add_argument("--env-type", default="metaworld_pc")
    parser.add_argument("--task", default="pick-place-v3")
    parser.add_argument("--num-points", type=int, help="default: the checkpoint's pointcloud_num_points")
    parser.add_argument("--episodes", type=int, default=8, help="episodes per K (a multiple of every K)")
    parser.add_argument("--episode-length", type=int, default=40)
    parser.add_argument("--batch-sizes", default="1,2,4")
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--output", type=Path, help="keep each K's lerobot-eval output here (default: a temp dir)")
    args = parser.parse_args(argv)
    if args.num_points is None:
        args.num_points = json.loads((args.checkpoint / "config.json").read_text())["pointcloud_num_points"]
    sizes = [int(k) for k in args.batch_sizes.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        root = args.output or Path(tmp)
        results = [run_eval(args, k, root / f"K{k}") for k in sizes]
    base = results[0]
    print(f"{args.env_type} {args.task}: {args.episodes} episodes x {args.episode_length} steps, seeds {args.seed}.., "
          f"checkpoint {args.checkpoint.name}, {len(os.sched_getaffinity(0))} cores, load {os.getloadavg()[0]:.1f}")
    print(f"{'K':>3} {'eval_s':>8} {'wall_s':>8} {'ep/h (eval)':>12} {'ep/h (wall)':>12} {'success %':>10} "
          f"{'mean return':>12} {'seeds = K1':>11} {'max |dR| vs K1':>15}")
    for r in results:
        same_seeds = [e["seed"] for e in r["episodes"]] == [e["seed"] for e in base["episodes"]]
        diff = max(abs(a["sum_reward"] - b["sum_reward"]) for a, b in zip(r["episodes"], base["episodes"], strict=True))
        n = len(r["episodes"])
        print(f"{r['K']:>3} {r['eval_s']:>8.1f} {r['wall_s']:>8.1f} {3600 * n / r['eval_s']:>12.0f} "
              f"{3600 * n / r['wall_s']:>12.0f} {r['pc_success']:>10.1f} {r['avg_sum_reward']:>12.3f} "
              f"{str(same_seeds):>11} {diff:>15.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
