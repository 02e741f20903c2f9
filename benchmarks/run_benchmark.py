#!/usr/bin/env python
"""Train and evaluate GeoDiff, LeRobot's Diffusion Policy (image), a DP3-style baseline and the
paper's ablations on the same demos, seeds and episodes; write tables and plots.

    python benchmarks/run_benchmark.py --profile quick                 # ~30 min on 2 idle CPU cores
    python benchmarks/run_benchmark.py --profile smoke                 # every method, ~35 min
    python benchmarks/run_benchmark.py --profile paper --output results/paper   # GPU machine
    python benchmarks/run_benchmark.py --profile quick --seeds 0,1      # adds seed 1 to the cache
    python benchmarks/run_benchmark.py --profile quick --stages report  # re-render from the cache
    python benchmarks/run_benchmark.py --list                            # profiles and methods
    python benchmarks/run_benchmark.py --profile paper --executor submitit --plan   # jobs and resources
    python benchmarks/run_benchmark.py --profile paper --executor submitit --slurm partition=gpu  # on Slurm

Tasks: Meta-World v3 names (pick-place-v3) and adroit-door / adroit-hammer / adroit-pen.
Stages: data (make_metaworld_dataset.py: 5N scripted rollouts, or make_adroit_dataset.py: 5N
MPPI rollouts; best N kept, clouds + RGB) ->
train (lerobot-train --config_path=configs/policy/<method>.json, one run per method, task,
seed) -> eval (lerobot_geodiff.evaluation: lerobot-eval's rollout with success, S(tau), collision
rate and time per decision, on held-out layouts and on the demos' own layouts, final checkpoint
plus intermediate ones for convergence) -> report (results.json, results.md, plots/*.png).
Each training run and each evaluation is cached under --output; rerunning resumes. A profile run
in parts on machines that do not keep --output pools its parts through --export-records /
--import-records (benchmarks/harness/records.py).
On a shared machine run it under ``nice -n 10``. ``--executor submitit`` hands every training
and evaluation job to submitit (Slurm, or its local executor; benchmarks/harness/executors.py)
instead of local processes: same commands, cache, records and report.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported anywhere
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from benchmarks.harness.executors import EXECUTORS, job_plan, make_executor  # noqa: E402
from benchmarks.harness.methods import METHODS  # noqa: E402
from benchmarks.harness.profiles import PROFILES, get_profile  # noqa: E402
from benchmarks.harness.records import copy_records  # noqa: E402
from benchmarks.harness.runner import STAGES, BenchmarkError, run_benchmark  # noqa: E402


def _csv(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", default="quick", choices=sorted(PROFILES))
    parser.add_argument("--output", type=Path, help="results directory (default: results/<profile>)")
    parser.add_argument("--tasks", type=_csv, help="comma-separated tasks: Meta-World v3 names, adroit-door, adroit-hammer, adroit-pen "
                        "(default: the profile's)")
    parser.add_argument("--methods", type=_csv, help=f"comma-separated methods from: {', '.join(METHODS)}")
    parser.add_argument("--seeds", type=lambda s: tuple(int(v) for v in _csv(s)), help="training seeds, e.g. 0,1,2")
    parser.add_argument("--steps", type=int, help="training steps (replaces the profile's steps/epochs)")
    parser.add_argument("--epochs", type=int, help="training epochs (replaces the profile's steps/epochs)")
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--eval-episodes", type=int, help="held-out episodes per (method, task, seed)")
    parser.add_argument("--demo-episodes", type=int, help="episodes on the demos' own layouts")
    parser.add_argument("--episode-length", type=int)
    parser.add_argument("--device", help="cpu / cuda, for training and evaluation")
    parser.add_argument("--eval-jobs", type=int, help="parallel evaluation processes")
    parser.add_argument("--train-jobs", type=int, help="parallel lerobot-train processes (cores shared among them)")
    parser.add_argument("--num-workers", type=int, help="lerobot-train dataloader workers")
    parser.add_argument("--stages", type=_csv, default=STAGES, help=f"subset of {','.join(STAGES)}")
    parser.add_argument("--import-records", type=Path, metavar="DIR",
                        help="first copy the records (benchmarks.harness.records) in DIR into --output where it lacks them")
    parser.add_argument("--export-records", type=Path, metavar="DIR",
                        help="last copy --output's records into DIR where it lacks them (e.g. benchmarks/results/<profile>/records)")
    parser.add_argument("--reuse-runs", type=Path, metavar="DIR", action="append", default=[],
                        help="another output directory whose finished runs of the same key (same command, demos and "
                        "config) are linked instead of trained again (repeatable)")
    parser.add_argument("--executor", default="local", choices=EXECUTORS,
                        help="where training and evaluation jobs run: local processes (train/eval-jobs at a time) or "
                        "submitit jobs (Slurm / submitit's local executor; pip install -e '.[cluster]')")
    parser.add_argument("--cluster", choices=("auto", "slurm", "local"), default="auto",
                        help="submitit's cluster (auto: Slurm where sbatch is found, else local processes)")
    parser.add_argument("--max-jobs", type=int, default=256, help="submitit jobs in flight at once")
    parser.add_argument("--slurm", action="append", default=[], metavar="KEY=VALUE",
                        help="a Slurm parameter for every job, e.g. partition=gpu, account=lab, qos=normal (repeatable)")
    parser.add_argument("--plan", action="store_true",
                        help="print how many training / evaluation jobs the profile submits and their resources, then exit")
    parser.add_argument("--list", action="store_true", help="print profiles and methods, then exit")
    return parser.parse_args(argv)


def build_profile(args: argparse.Namespace):
    profile = get_profile(args.profile)
    changes = {}
    for name, attr in (("tasks", "tasks"), ("methods", "methods"), ("seeds", "train_seeds"),
                       ("batch_size", "batch_size"), ("eval_episodes", "eval_episodes"),
                       ("demo_episodes", "demo_episodes"), ("episode_length", "episode_length"),
                       ("device", "device"), ("eval_jobs", "eval_jobs"), ("train_jobs", "train_jobs"),
                       ("num_workers", "num_workers")):
        value = getattr(args, name)
        if value is not None:
            changes[attr] = value
    if args.seeds is not None:
        changes["task_seeds"] = {}  # explicit seeds replace the profile's per-task and per-method ones too
        changes["method_seeds"] = {}
    if args.steps is not None:
        changes.update(steps=args.steps, epochs=None)
    if args.epochs is not None:
        changes.update(epochs=args.epochs, steps=None)
    if "eval_episodes" in changes:
        changes["convergence_episodes"] = min(profile.convergence_episodes, changes["eval_episodes"])
    if "tasks" in changes or "methods" in changes or "train_seeds" in changes:
        pass  # the label still describes the scale; the tables list what was run
    if changes:
        shown = {k: v for k, v in changes.items() if k not in ("tasks", "methods", "train_seeds", "task_seeds", "method_seeds",
                                                               "eval_jobs", "train_jobs", "num_workers", "convergence_episodes")}
        label = profile.label + (f" [overridden: {shown}]" if shown else "")
        profile = profile.replace(label=label, **changes)
    return profile


def _export(output: Path, records: Path) -> None:
    copied = copy_records(output, records)
    print(f"exported {len(copied)} record file(s) to {records}", flush=True)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.list:
        for p in PROFILES.values():
            print(f"{p.name}: {p.label}\n  tasks={list(p.tasks)}\n  methods={list(p.methods)} seeds={list(p.train_seeds)}"
                  + (f"\n  evaluated with env {p.eval_env_kwargs}" if p.eval_env_kwargs else ""))
        for m in METHODS.values():
            print(f"method {m.key}: {m.label} ({m.config_file}" + (f", evaluates {m.trained_as}'s checkpoints "
                  f"with {m.eval_overrides}" if m.trained_as else "") + ")")
        return 0
    profile = build_profile(args)
    output = args.output or REPO_ROOT / "results" / profile.name
    if args.plan:
        print(json.dumps({"profile": profile.name, "executor": args.executor, **job_plan(profile)}, indent=1))
        return 0
    slurm = {}
    for entry in args.slurm:
        key, sep, value = entry.partition("=")
        if not sep or not key:
            print(f"error: --slurm takes KEY=VALUE, got {entry!r}", file=sys.stderr)
            return 2
        slurm[key.removeprefix("slurm_")] = value
    try:
        executor = make_executor(args.executor, output, cluster=None if args.cluster == "auto" else args.cluster,
                                 max_jobs=args.max_jobs, slurm=slurm)
    except ImportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    start = time.perf_counter()
    try:
        if args.import_records:
            copied = copy_records(args.import_records, output)
            print(f"imported {len(copied)} record file(s) from {args.import_records}", flush=True)
        try:
            inv = run_benchmark(profile, output, stages=tuple(args.stages), executor=executor,
                                reuse_runs=tuple(args.reuse_runs),
                                log=lambda msg: print(f"[{time.perf_counter() - start:7.0f}s] {msg}", flush=True))
        except BaseException:
            # What the run finished is exported also when a later stage fails (records are whole
            # files); an export problem then is a warning, the stage's error is the one raised.
            if args.export_records and output.is_dir():
                try:
                    _export(output, args.export_records)
                except (ValueError, OSError) as err:
                    print(f"warning: records not exported: {err}", file=sys.stderr)
            raise
        if args.export_records:
            _export(output, args.export_records)
    except (BenchmarkError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({"output": str(output), "trained": inv.trained, "train_cached": inv.train_cached,
                      "evaluated": inv.evaluated, "eval_cached": inv.eval_cached,
                      "wall_s": round(time.perf_counter() - start, 1)}, indent=1))
    if inv.files:
        print("files:\n  " + "\n  ".join(inv.files))
    return 0


if __name__ == "__main__":
    sys.exit(main())
