"""Training step and decision time of this tree against a baseline commit, in one run (prints
figures; not a test). Issue 42's benchmark.

Each measurement runs in a fresh worker process whose ``PYTHONPATH`` puts one code tree's
``lerobot_geodiff`` first: this checkout, or ``git archive <baseline>`` of the package unpacked
into a temporary folder. LeRobot, torch and the dataset are the same for both. The workers of
the two trees alternate round by round, so machine load falls on both alike; the figures are
medians over rounds and the ratios are new / baseline.

- ``train``: lerobot-train's step as lerobot-train runs it (``lerobot_train.make_dataloaders``,
  ``_preprocess_dataset_batch``, ``update_policy``; the config parsed by
  ``TrainPipelineConfig.from_pretrained`` from ``configs/policy/<method>.json`` as
  ``lerobot-train --config_path`` does), GeoDiff and DP3-style at the recipe on a pick-place
  dataset, seed 0: wall and CPU seconds per step (median over the steps after ``--warmup``), and
  the losses of the first ``--steps`` steps, which must equal the baseline's to float rounding;
  for each ``--threads`` count (torch's intra-op threads: 2 is lerobot-train's default here, 1 what
  each of two side-by-side runs gets). ``--side-by-side`` also times this tree's GeoDiff and
  DP3-style trained at once, one thread each (how the benchmark harness fills the 2 cores). The
  worker saves its trained policy for ``decide``.
- ``decide``: one decision on one thread (a fresh action chunk: the preprocessor with clustering,
  N candidates, selection), on the dataset's observations with ``observation.geometry`` dropped
  (so the preprocessor computes it from the cloud, as in ``lerobot-eval``): GeoDiff N = 1 and
  N = 5, DP3-style, at DDIM 10 and at the config's shipped ``num_inference_steps``; ms mean and
  median, the weights those ``train`` saved.

    python benchmarks/bench_speed.py [--baseline 6de3605] [--dataset outputs/bench/mw_pp_goal]
        [--rounds 2] [--steps 50] [--warmup 10] [--threads 2,1] [--decisions 60] [--ddim 4]
        [--only train|decide] [--side-by-side]

Without ``--dataset`` a 10-demo pick-place dataset with the goal observable (the recipe's
recording of the hidden-goal tasks) is made under ``outputs/bench/mw_pp_goal``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATASET = REPO_ROOT / "outputs" / "bench" / "mw_pp_goal"
REPO_ID = "local/mw_pp_goal"
METHODS = {"geodiff": "geodiff.json", "dp3": "dp3_style.json"}
PACKAGES = ("lerobot_geodiff", "lerobot_policy_geodiff")


# ---- workers (run inside one code tree) ------------------------------------------------------


def _train_config(args: dict):
    from lerobot.configs.train import TrainPipelineConfig

    cli = [f"--dataset.repo_id={REPO_ID}", f"--dataset.root={args['dataset']}", "--policy.device=cpu",
           "--policy.push_to_hub=false", f"--batch_size={args['batch_size']}", "--num_workers=0", "--seed=0",
           f"--steps={args['steps']}", "--trackio.enable=false", f"--output_dir={args['output_dir']}"]
    cfg = TrainPipelineConfig.from_pretrained(str(REPO_ROOT / "configs" / "policy" / METHODS[args["method"]]), cli_args=cli)
    cfg.validate()
    return cfg


def worker_train(args: dict) -> dict:
    """``args["steps"]`` lerobot-train steps: per-step wall / CPU seconds and losses; saves the policy."""
    import torch

    from lerobot.datasets.factory import make_train_eval_datasets
    from lerobot.distributed import ParallelDims, make_accelerator
    from lerobot.optim.factory import make_optimizer_and_scheduler
    from lerobot.policies import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_train import _preprocess_dataset_batch, make_dataloaders, update_policy
    from lerobot.utils.logging_utils import AverageMeter, MetricsTracker
    from lerobot.utils.random_utils import set_seed

    cfg = _train_config(args)
    accelerator = make_accelerator(cfg)
    set_seed(cfg.seed, accelerator=accelerator)
    dataset, _ = make_train_eval_datasets(cfg)
    policy = make_policy(cfg=cfg.policy, ds_meta=dataset.meta)
    preprocessor, postprocessor = make_pre_post_processors(policy_cfg=cfg.policy, dataset_stats=dataset.meta.stats)
    optimizer, scheduler = make_optimizer_and_scheduler(cfg, policy)
    parallel_dims = ParallelDims.from_config(cfg.parallelism, 1, "cpu")
    loader = make_dataloaders(cfg, dataset, None, 0, parallel_dims)[0]
    policy, optimizer, scheduler = accelerator.prepare(policy, optimizer, scheduler)
    policy.train()
    meters = {name: AverageMeter(name, ":.3f") for name in ("loss", "grad_norm", "lr", "update_s", "dataloading_s")}
    tracker = MetricsTracker(cfg.batch_size, dataset.num_frames, dataset.num_episodes, meters)
    iterator = iter(loader)
    wall, cpu, system, losses = [], [], [], []
    for _ in range(cfg.steps):
        start, times_start = time.perf_counter(), os.times()
        try:
            batch = next(iterator)
        except StopIteration:
            iterator = iter(loader)
            batch = next(iterator)
        batch = _preprocess_dataset_batch(batch, dataset.meta.camera_keys, cfg.rename_map, preprocessor)
        tracker, _ = update_policy(tracker, policy, batch, optimizer, cfg.optimizer.grad_clip_norm,
                                   accelerator=accelerator, lr_scheduler=scheduler)
        wall.append(time.perf_counter() - start)
        times = os.times()
        cpu.append(times.user + times.system - times_start.user - times_start.system)
        system.append(times.system - times_start.system)
        losses.append(float(tracker.loss.val))
    save_dir = Path(args["output_dir"]) / "pretrained_model"
    accelerator.unwrap_model(policy).save_pretrained(save_dir)
    preprocessor.save_pretrained(save_dir)
    postprocessor.save_pretrained(save_dir)
    measured = slice(args["warmup"], None)
    return {"wall_s": statistics.median(wall[measured]), "cpu_s": statistics.median(cpu[measured]),
            "sys_share": sum(system[measured]) / max(sum(cpu[measured]), 1e-9), "losses": losses, "threads": torch.get_num_threads(), "frames": dataset.num_frames}


def worker_decide(args: dict) -> dict:
    """ms per decision on one thread, for each ``args["variants"]`` entry (config overrides)."""
    import torch

    from lerobot.datasets import LeRobotDataset
    from lerobot.policies import get_policy_class, make_pre_post_processors
    from lerobot.configs import PreTrainedConfig
    from lerobot.utils.constants import ACTION

    torch.set_num_threads(1)
    dataset = LeRobotDataset(REPO_ID, root=args["dataset"])
    episode = dataset.meta.episodes[0]
    frames = []
    for index in range(episode["dataset_from_index"], episode["dataset_from_index"] + args["decisions"] + 1):
        item = dataset[index]
        frame = {k: v.unsqueeze(0) for k, v in item.items()
                 if k.startswith("observation.") and k != "observation.geometry" and hasattr(v, "unsqueeze")}
        frame["task"] = [item["task"]]
        frames.append(frame)
    results = {}
    for name, overrides in args["variants"].items():
        config = PreTrainedConfig.from_pretrained(args["checkpoint"])
        for key, value in overrides.items():
            setattr(config, key, value)
        policy = get_policy_class(config.type).from_pretrained(args["checkpoint"], config=config)
        policy.eval()
        preprocessor, _ = make_pre_post_processors(policy_cfg=config, pretrained_path=args["checkpoint"])
        policy.reset()
        times = []
        with torch.inference_mode():
            for i, frame in enumerate(frames):
                start = time.perf_counter()
                policy.select_action(preprocessor(dict(frame)))
                elapsed = time.perf_counter() - start
                policy._queues[ACTION].clear()  # every call decides a fresh chunk
                if i >= 2:  # the first decisions fill the observation queue and any trace
                    times.append(elapsed * 1e3)
        results[name] = {"mean_ms": statistics.fmean(times), "median_ms": statistics.median(times)}
    return results


# ---- driver -----------------------------------------------------------------------------------


def baseline_tree(commit: str, into: Path) -> Path:
    """The package at ``commit`` (``git archive``), unpacked under ``into``."""
    archive = subprocess.run(["git", "-C", str(REPO_ROOT), "archive", commit, *PACKAGES], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def run_worker(tree: Path, mode: str, args: dict, threads: int | None = None) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    if threads:
        env["OMP_NUM_THREADS"] = str(threads)
    code = ("import json, sys; sys.path.insert(1, {bench!r}); import bench_speed as b; "
            "import lerobot_geodiff; assert lerobot_geodiff.__file__.startswith({tree!r}), lerobot_geodiff.__file__; "
            "print('RESULT ' + json.dumps(getattr(b, 'worker_' + {mode!r})(json.loads(sys.argv[1]))))")
    code = code.format(bench=str(Path(__file__).parent), tree=str(tree), mode=mode)
    proc = subprocess.run([sys.executable, "-P", "-c", code, json.dumps(args)], env=env, capture_output=True, text=True,
                          cwd=REPO_ROOT)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"{mode} worker in {tree} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def ensure_dataset(root: Path | None) -> Path:
    if root is not None:
        return root
    if not (DEFAULT_DATASET / "meta" / "info.json").is_file():
        subprocess.run([sys.executable, str(REPO_ROOT / "datasets_scripts" / "make_metaworld_dataset.py"),
                        "--tasks=pick-place-v3", "--episodes_per_task=10", f"--output={DEFAULT_DATASET}",
                        f"--repo_id={REPO_ID}", "--goal_observable=true"], check=True)
    return DEFAULT_DATASET


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", default="6de3605")
    parser.add_argument("--dataset", type=Path, default=None)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--decisions", type=int, default=60)
    parser.add_argument("--methods", default="geodiff,dp3")
    parser.add_argument("--only", choices=("train", "decide"), default=None)
    parser.add_argument("--threads", default="2,1", type=lambda text: [int(k) for k in text.split(",")],
                        help="torch threads of the training workers (OMP_NUM_THREADS), each timed")
    parser.add_argument("--ddim", default="4", type=lambda text: [int(k) for k in text.split(",")],
                        help="DDIM step counts timed beside 10 and the shipped default")
    parser.add_argument("--side-by-side", action="store_true",
                        help="also run the new tree's GeoDiff and DP3-style trainings together, one thread each")
    args = parser.parse_args(argv)
    dataset = ensure_dataset(args.dataset).resolve()
    methods = args.methods.split(",")
    from lerobot_geodiff.configuration_geodiff import GeodiffConfig

    shipped = GeodiffConfig.__dataclass_fields__["num_inference_steps"].default
    with tempfile.TemporaryDirectory(prefix="bench_speed_") as tmp:
        (Path(tmp) / "baseline_tree").mkdir()
        trees = {"baseline": baseline_tree(args.baseline, Path(tmp) / "baseline_tree"), "new": REPO_ROOT}
        head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--", *PACKAGES],
                                    capture_output=True, text=True).stdout.strip())
        print(f"baseline {args.baseline} vs new {head}{' + uncommitted changes' if dirty else ''}; dataset {dataset}; "
              f"batch {args.batch_size}; {args.rounds} rounds; {os.cpu_count()} CPUs", flush=True)
        checkpoints: dict[tuple[str, str], Path] = {}
        # --only decide: one short training per tree, for the weights the decisions load.
        train_rounds, train_steps = (1, 2) if args.only == "decide" else (args.rounds, args.steps)
        train: dict[tuple[str, int, str], list[dict]] = {}
        thread_counts = args.threads if args.only != "decide" else args.threads[:1]
        for r in range(train_rounds):
            order = ("baseline", "new") if r % 2 == 0 else ("new", "baseline")
            for method in methods:
                for threads in thread_counts:
                    for version in order:
                        out = Path(tmp) / f"{version}_{method}_t{threads}_r{r}"
                        result = run_worker(trees[version], "train", {
                            "method": method, "dataset": str(dataset), "batch_size": args.batch_size,
                            "steps": train_steps, "warmup": min(args.warmup, train_steps - 1), "output_dir": str(out)},
                            threads)
                        train.setdefault((method, threads, version), []).append(result)
                        checkpoints.setdefault((method, version), out / "pretrained_model")
                        print(f"round {r} train {method:8s} {threads} thread(s) {version:8s}: {result['wall_s']:.3f} s/step "
                              f"wall, {result['cpu_s']:.3f} CPU s/step (load {os.getloadavg()[0]:.1f})", flush=True)
        if args.only != "decide":
            print(f"\ntraining step (lerobot-train's, batch {args.batch_size}, {train[next(iter(train))][0]['frames']} "
                  "frames; median over rounds)")
            print(f"{'method':8s} {'threads':>7s} {'baseline s':>10s} {'new s':>8s} {'ratio':>6s} {'CPU s':>11s} "
                  f"{'CPU ratio':>9s} {'sys share':>9s} {'max |loss diff|':>15s} {'max rel':>8s}")
            for method in methods:
                for threads in thread_counts:
                    base, new = train[method, threads, "baseline"], train[method, threads, "new"]
                    wall_b, wall_n = (statistics.median(x["wall_s"] for x in runs) for runs in (base, new))
                    cpu_b, cpu_n = (statistics.median(x["cpu_s"] for x in runs) for runs in (base, new))
                    diffs = [abs(a - b) for a, b in zip(base[0]["losses"], new[0]["losses"], strict=True)]
                    rel = [d / max(abs(a), 1e-12) for d, a in zip(diffs, base[0]["losses"], strict=True)]
                    shares = "/".join(f"{statistics.median(x['sys_share'] for x in runs):.2f}" for runs in (base, new))
                    print(f"{method:8s} {threads:7d} {wall_b:10.3f} {wall_n:8.3f} {wall_n / wall_b:6.2f} "
                          f"{cpu_b:5.3f}/{cpu_n:5.3f} {cpu_n / cpu_b:9.2f} {shares:>9s} {max(diffs):15.2e} {max(rel):8.1e}")
            print(f"(CPU s and sys share: baseline/new, sys share = system / (user + system) CPU time; losses of the first "
                  f"{args.steps} steps at seed 0, baseline vs new)")
        if args.side_by_side:
            from concurrent.futures import ThreadPoolExecutor

            with ThreadPoolExecutor(len(methods)) as pool:
                futures = {method: pool.submit(run_worker, REPO_ROOT, "train", {
                    "method": method, "dataset": str(dataset), "batch_size": args.batch_size, "steps": args.steps,
                    "warmup": min(args.warmup, args.steps - 1), "output_dir": str(Path(tmp) / f"pair_{method}")}, 1)
                    for method in methods}
            pair = {method: future.result()["wall_s"] for method, future in futures.items()}
            print("side by side (new tree, one thread each): "
                  + ", ".join(f"{method} {seconds:.3f} s/step" for method, seconds in pair.items()))
        if args.only == "train":
            return
        one = {"num_candidates": 1, "use_physics_selection": False}
        steps = sorted({10, shipped, *args.ddim}, reverse=True)
        variants = {"geodiff": {**{f"N=5 DDIM {k}": {"num_inference_steps": k} for k in steps},
                                **{f"N=1 DDIM {k}": {"num_inference_steps": k, **one} for k in steps}},
                    "dp3": {f"N=1 DDIM {k}": {"num_inference_steps": k} for k in steps}}
        decide: dict[tuple[str, str, str], list[float]] = {}
        for r in range(args.rounds):
            order = ("baseline", "new") if r % 2 == 0 else ("new", "baseline")
            for method in methods:
                for version in order:
                    checkpoint = checkpoints[method, version]
                    result = run_worker(trees[version], "decide", {
                        "dataset": str(dataset), "checkpoint": str(checkpoint), "decisions": args.decisions,
                        "variants": variants[method]}, threads=1)
                    for name, figures in result.items():
                        decide.setdefault((method, name, version), []).append(figures["mean_ms"])
                    print(f"round {r} decide {method:8s} {version:8s}: "
                          + ", ".join(f"{n} {f['mean_ms']:.1f} ms" for n, f in result.items()), flush=True)
        print("\ndecision (one thread, ms mean per fresh chunk: preprocessor + select_action; median over rounds)")
        print(f"{'method':8s} {'variant':24s} {'baseline':>8s} {'new':>8s} {'ratio':>6s}")
        table = {}
        for (method, name, version), values in decide.items():
            table.setdefault((method, name), {})[version] = statistics.median(values)
        for (method, name), row in table.items():
            print(f"{method:8s} {name:24s} {row['baseline']:8.1f} {row['new']:8.1f} {row['new'] / row['baseline']:6.2f}")
        if "geodiff" in methods:
            for k in steps:
                for version in ("baseline", "new"):
                    n5, n1 = table["geodiff", f"N=5 DDIM {k}"][version], table["geodiff", f"N=1 DDIM {k}"][version]
                    line = f"{version:8s} DDIM {k:2d}{' (shipped)' if k == shipped else ''}: GeoDiff N=5 / N=1 = {n5 / n1:.2f}"
                    if "dp3" in methods:
                        line += f"; GeoDiff N=5 / DP3-style = {n5 / table['dp3', f'N=1 DDIM {k}'][version]:.2f}"
                    print(line)


if __name__ == "__main__":
    main()
