"""The main job on a small default (``make demo``): demos -> lerobot-train -> lerobot-eval.

1. Meta-World scripted-expert demonstrations with point clouds, as a LeRobotDataset v3
   (``datasets_scripts/make_metaworld_dataset.py``; 5N generated, best N kept; resumable).
2. ``lerobot-train --policy.type=geodiff`` on it (CPU-sized defaults of ``GeodiffConfig``).
3. ``lerobot-eval`` of the final checkpoint on ``metaworld_pc`` layouts that no demo used
   (seeds from ``EVAL_SEED`` on; the demos use small seeds, see ``meta/geodiff.json``).

On a task whose goal the cloud does not show (``envs.metaworld_pc.HIDDEN_GOAL_TASKS``, pick-place
among them) the demos record the goal position and the evaluation gives it
(``--goal_observable=true`` / ``--env.goal_observable=true``), as the recipe does; ``--goal off``
trains and evaluates goal-blind.

Each stage is skipped when its output exists, so an interrupted demo resumes.

    python -m lerobot_geodiff.demo --task pick-place-v3 --episodes 10 --steps 2000 --eval-episodes 10
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
EVAL_SEED = 100_000


def run(cmd: list[str], threads: int | None = None) -> None:
    print("+ " + " ".join(cmd), flush=True)
    env = {"OMP_WAIT_POLICY": "PASSIVE", "MUJOCO_GL": "egl", **os.environ, "HF_HUB_OFFLINE": "1"}
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    subprocess.run(cmd, check=True, env=env)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="pick-place-v3")
    parser.add_argument("--episodes", type=int, default=10, help="demonstrations kept (5x are generated)")
    parser.add_argument("--steps", type=int, default=2000, help="training steps")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--output", type=Path, default=Path("outputs/demo"))
    # 0: GeoDiff's frame cache (lerobot_geodiff.patches) serves batches in 0.01-0.03 s in-process; DataLoader
    # workers only add processes, IPC and CPU beside the update (benchmarks/bench_training_step.py).
    parser.add_argument("--num-workers", type=int, default=0, help="lerobot-train --num_workers")
    parser.add_argument("--goal", choices=("auto", "on", "off"), default="auto",
                        help="give the goal position: auto = on the tasks whose goal the cloud does not show")
    args = parser.parse_args(argv)
    from lerobot_geodiff.envs.metaworld_pc import HIDDEN_GOAL_TASKS

    goal = args.goal == "on" or (args.goal == "auto" and args.task in HIDDEN_GOAL_TASKS)
    goal_flag = "true" if goal else "false"

    output = args.output.resolve()
    dataset_root = output / "dataset"
    repo_id = f"local/metaworld_pc_{args.task.replace('-', '_')}"
    train_dir = output / "train"
    eval_dir = output / "eval"
    timings = {}

    start = time.perf_counter()
    if not (dataset_root / "meta" / "info.json").is_file() or not (dataset_root / "meta" / "geodiff.json").is_file():
        run([sys.executable, str(REPO_ROOT / "datasets_scripts" / "make_metaworld_dataset.py"),
             f"--tasks={args.task}", f"--episodes_per_task={args.episodes}", f"--output={dataset_root}",
             f"--repo_id={repo_id}", f"--goal_observable={goal_flag}"] + (["--resume=true"] if dataset_root.exists() else []))
    timings["dataset_s"] = time.perf_counter() - start

    start = time.perf_counter()
    model_dir = train_dir / "checkpoints" / "last" / "pretrained_model"
    if not (model_dir / "model.safetensors").is_file():
        run([str(BIN / "lerobot-train"), "--policy.type=geodiff", f"--dataset.repo_id={repo_id}",
             f"--dataset.root={dataset_root}", "--policy.device=cpu", "--policy.push_to_hub=false",
             f"--steps={args.steps}", f"--batch_size={args.batch_size}", f"--num_workers={args.num_workers}",
             f"--save_freq={args.steps}", "--log_freq=100", "--trackio.enable=false", f"--output_dir={train_dir}"])
    timings["train_s"] = time.perf_counter() - start

    start = time.perf_counter()
    run([str(BIN / "lerobot-eval"), f"--policy.path={model_dir}", "--policy.device=cpu",
         "--env.type=metaworld_pc", f"--env.task={args.task}", f"--env.goal_observable={goal_flag}",
         f"--eval.n_episodes={args.eval_episodes}",
         "--eval.batch_size=1", f"--seed={EVAL_SEED}", f"--output_dir={eval_dir}"],
        # One batch-1 decision is many tiny ops: with sleeping (passive) OpenMP waits a second
        # thread costs more than it gives (bench_policy: N=5 decision 107 ms on 1 thread, 261 ms on 2).
        threads=1)
    timings["eval_s"] = time.perf_counter() - start

    info = json.loads((eval_dir / "eval_info.json").read_text())
    overall = info.get("overall", info)
    summary = {"task": args.task, "goal_given": goal, "demos": args.episodes, "train_steps": args.steps,
               "eval_episodes": overall["n_episodes"], "success_rate_pct": overall["pc_success"], **timings}
    (output / "demo_summary.json").write_text(json.dumps(summary, indent=2))
    print("\nGeoDiff demo summary (held-out layouts, seeds from %d):" % EVAL_SEED)
    for key, value in summary.items():
        print(f"  {key:18s} {value:.1f}" if isinstance(value, float) else f"  {key:18s} {value}")
    return summary


if __name__ == "__main__":
    main()
