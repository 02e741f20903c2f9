"""Where a ``lerobot-train`` GeoDiff step goes on the CPU (prints figures; not a test).

Prints, for the default GeoDiff config at ``--batch-size`` on a point-cloud dataset:

- in-process update: LeRobot's own ``lerobot_train.update_policy`` (forward, backward, grad clip,
  Adam, scheduler) on preprocessed batches already in memory, timed before and after the rest;
- data path per batch: ``next()`` on the DataLoader built as ``lerobot-train`` builds it
  (``EpisodeAwareSampler``, its worker options) plus the preprocessor, for each ``--workers``
  count, steady state (after two passes over the dataset, so a cache is filled);
- a real ``lerobot-train`` run per worker count: wall time per step between its first and last
  log line (start-up, worker spawn and the first log window excluded) and its logged
  ``updt_s`` / ``data_s`` over the same windows;
- the ratio lerobot-train s/step / in-process update (target: <= 1.3).

Every timing is given as wall seconds and as CPU seconds (user + system of the process, and of
the lerobot-train process tree: trainer and DataLoader workers). Wall time is the target; CPU
time per step is what this job consumes, and stays comparable when other jobs load the machine
(the 1-minute load average is printed beside each run).

Each figure is printed for each ``--variants`` entry: ``cache`` = this package's patches as a
GeoDiff training applies them (``patches.patch_dataset_reads``: single-column queries and the
frame cache); ``no-cache`` = the same with ``GEODIFF_NO_FRAME_CACHE=1`` (single-column queries
only). Both variants run in the same invocation, so their ratio is measured under the same load.

    python benchmarks/bench_training_step.py [--dataset data/mw_pp] [--workers 0,2]
        [--variants no-cache,cache] [--train-steps 300] [--log-freq 50] [--batch-size 64]

Without ``--dataset`` a 10-demo pick-place dataset is made under
``outputs/bench_training_step/dataset`` (``datasets_scripts/make_metaworld_dataset.py``).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the Makefile and demo.py run lerobot-train

import torch

REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATASET = REPO_ROOT / "outputs" / "bench_training_step" / "dataset"
REPO_ID = "local/bench_training_step"
# lerobot-train's log line (0.7: "step:N ... data_s:X prep_s:Y updt_s:Z ..."; fields in any order).
LOG_LINE = re.compile(r"step:(\S+) (?=.*updt_s:([0-9.]+))(?=.*data_s:([0-9.]+))")
NO_CACHE_ENV = "GEODIFF_NO_FRAME_CACHE"


def ensure_dataset(root: Path | None) -> Path:
    if root is not None:
        if not (root / "meta" / "info.json").is_file():
            raise FileNotFoundError(f"--dataset {root}: no meta/info.json (not a LeRobot dataset)")
        return root
    if not (DEFAULT_DATASET / "meta" / "info.json").is_file():
        subprocess.run([sys.executable, str(REPO_ROOT / "datasets_scripts" / "make_metaworld_dataset.py"),
                        "--tasks=pick-place-v3", "--episodes_per_task=10", f"--output={DEFAULT_DATASET}",
                        f"--repo_id={REPO_ID}"] + (["--resume=true"] if DEFAULT_DATASET.exists() else []),
                       check=True)
    return DEFAULT_DATASET


def set_variant(variant: str) -> None:
    """Make this process (and the DataLoader workers it spawns, which inherit os.environ) read
    the dataset as ``variant`` says."""
    from lerobot.datasets.dataset_reader import DatasetReader

    from lerobot_geodiff import patches

    get_items = DatasetReader.get_items
    if getattr(get_items, patches._PATCHED_ATTR, False):
        DatasetReader.get_items = get_items.__wrapped__
    if variant == "no-cache":
        os.environ[NO_CACHE_ENV] = "1"
    else:
        os.environ.pop(NO_CACHE_ENV, None)
    active = patches.patch_dataset_reads()
    if active["frame_cache"] != (variant == "cache"):
        raise RuntimeError(f"variant {variant}: frame cache active={active['frame_cache']} (patches not applicable?)")


def train_config(dataset_root: Path, batch_size: int, num_workers: int, output_dir: Path):
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_geodiff.configuration_geodiff import GeodiffConfig

    cfg = TrainPipelineConfig(
        dataset=DatasetConfig(repo_id=REPO_ID, root=str(dataset_root)),
        policy=GeodiffConfig(device="cpu", push_to_hub=False),
        batch_size=batch_size, num_workers=num_workers, output_dir=output_dir, steps=1,
    )
    cfg.validate()
    return cfg


class Trainer:
    """What lerobot-train builds before its loop, from LeRobot's own factories."""

    def __init__(self, dataset_root: Path, batch_size: int):
        from lerobot.datasets.factory import make_train_eval_datasets
        from lerobot.distributed import ParallelDims
        from lerobot.distributed import make_accelerator
        from lerobot.optim.factory import make_optimizer_and_scheduler
        from lerobot.policies import make_policy, make_pre_post_processors

        self.tmp = tempfile.TemporaryDirectory(prefix="bench_training_step_")
        self.cfg = train_config(dataset_root, batch_size, 0, Path(self.tmp.name) / "unused")
        self.dataset, _ = make_train_eval_datasets(self.cfg)
        self.policy = make_policy(cfg=self.cfg.policy, ds_meta=self.dataset.meta)
        self.preprocessor, _ = make_pre_post_processors(policy_cfg=self.cfg.policy, dataset_stats=self.dataset.meta.stats)
        self.optimizer, self.scheduler = make_optimizer_and_scheduler(self.cfg, self.policy)
        self.accelerator = make_accelerator(self.cfg)
        self.parallel_dims = ParallelDims.from_config(self.cfg.parallelism, 1, "cpu")

    def dataloader(self, num_workers: int):
        from lerobot.scripts.lerobot_train import make_dataloaders

        self.cfg.num_workers = num_workers
        return make_dataloaders(self.cfg, self.dataset, None, 0, self.parallel_dims)[0]  # lerobot-train's own

    def update_s(self, batches: list[dict], repeats: int, warmup: int = 3) -> tuple[float, float]:
        """Median wall seconds and mean CPU seconds of ``lerobot_train.update_policy`` over ``repeats`` calls."""
        from lerobot.scripts.lerobot_train import update_policy
        from lerobot.utils.logging_utils import AverageMeter, MetricsTracker

        meters = {name: AverageMeter(name, ":.3f") for name in ("loss", "grad_norm", "lr", "update_s", "dataloading_s")}
        tracker = MetricsTracker(self.cfg.batch_size, self.dataset.num_frames, self.dataset.num_episodes, meters)
        times, cpu = [], 0.0
        for i in range(warmup + repeats):
            cpu_start = time.process_time()
            tracker, _ = update_policy(tracker, self.policy, batches[i % len(batches)], self.optimizer,
                                       self.cfg.optimizer.grad_clip_norm, accelerator=self.accelerator,
                                       lr_scheduler=self.scheduler)
            if i >= warmup:
                times.append(tracker.update_s.val)
                cpu += time.process_time() - cpu_start
        return float(sorted(times)[len(times) // 2]), cpu / repeats

    def data_s(self, num_workers: int, batches: int) -> tuple[float, list[dict]]:
        """Steady-state wall seconds per batch of next(loader) + preprocessor, and the last batches."""
        loader = self.dataloader(num_workers)
        warmup = 2 * math.ceil(len(self.dataset) / self.cfg.batch_size)
        iterator = iter(_cycle(loader))
        for _ in range(warmup):
            next(iterator)
        kept = []
        start = time.perf_counter()
        for _ in range(batches):
            kept.append(self.preprocessor(next(iterator)))
        seconds = (time.perf_counter() - start) / batches
        del iterator, loader  # stops persistent workers
        return seconds, kept[-8:]


def _cycle(loader):
    while True:
        yield from loader


def tree_cpu_s(process) -> float:
    """User + system CPU seconds of ``process`` and its live children."""
    import psutil

    total = 0.0
    for p in [process, *process.children(recursive=True)]:
        try:
            t = p.cpu_times()
        except psutil.NoSuchProcess:
            continue
        total += t.user + t.system
    return total


def lerobot_train(dataset_root: Path, batch_size: int, num_workers: int, steps: int, log_freq: int,
                  variant: str) -> dict:
    """A real lerobot-train run; wall and CPU s/step and logged updt_s/data_s after its first log window."""
    import psutil

    env = dict(os.environ)
    env.pop(NO_CACHE_ENV, None)
    if variant == "no-cache":
        env[NO_CACHE_ENV] = "1"
    with tempfile.TemporaryDirectory(prefix="bench_training_step_") as tmp:
        cmd = [str(Path(sys.executable).parent / "lerobot-train"), "--policy.type=geodiff",
               f"--dataset.repo_id={REPO_ID}", f"--dataset.root={dataset_root}", "--policy.device=cpu",
               "--policy.push_to_hub=false", f"--steps={steps}", f"--batch_size={batch_size}",
               f"--num_workers={num_workers}", f"--log_freq={log_freq}", "--save_checkpoint=false",
               "--trackio.enable=false", f"--output_dir={Path(tmp) / 'train'}"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        process = psutil.Process(proc.pid)
        logs, tail = [], []
        for line in proc.stdout:
            match = LOG_LINE.search(line)
            if match:
                logs.append((time.perf_counter(), float(match.group(2)), float(match.group(3)), tree_cpu_s(process),
                             os.getloadavg()[0]))
            tail = (tail + [line])[-40:]
        if proc.wait() != 0:
            raise RuntimeError(f"lerobot-train failed ({proc.returncode}):\n{''.join(tail)}")
    if len(logs) < 2:
        raise RuntimeError(f"lerobot-train logged {len(logs)} windows; need >= 2 (--train-steps >= 2 * --log-freq)")
    measured = logs[1:]
    return {"wall_s": (logs[-1][0] - logs[0][0]) / (log_freq * len(measured)),
            "cpu_s": (logs[-1][3] - logs[0][3]) / (log_freq * len(measured)),
            "updt_s": sum(m[1] for m in measured) / len(measured),
            "data_s": sum(m[2] for m in measured) / len(measured),
            "load": sum(m[4] for m in measured) / len(measured)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, default=None)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--workers", default="0,2", help="DataLoader worker counts, comma-separated")
    parser.add_argument("--variants", default="no-cache,cache", help="subset of no-cache,cache")
    parser.add_argument("--update-repeats", type=int, default=15)
    parser.add_argument("--data-batches", type=int, default=16)
    parser.add_argument("--train-steps", type=int, default=300, help="per lerobot-train run; 0 skips the runs")
    parser.add_argument("--log-freq", type=int, default=50)
    args = parser.parse_args(argv)
    workers = [int(w) for w in args.workers.split(",")]
    variants = args.variants.split(",")
    if not set(variants) <= {"no-cache", "cache"} or not variants:
        parser.error("--variants: a subset of no-cache,cache")
    if args.train_steps and args.train_steps < 2 * args.log_freq:
        parser.error("--train-steps must be >= 2 * --log-freq (the first log window is excluded)")

    dataset_root = ensure_dataset(args.dataset)
    trainer = Trainer(dataset_root, args.batch_size)
    print(f"dataset {dataset_root}: {trainer.dataset.num_frames} frames; batch {args.batch_size}; "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads, OMP_WAIT_POLICY="
          f"{os.environ.get('OMP_WAIT_POLICY')}, {os.cpu_count()} CPUs", flush=True)

    set_variant("cache")
    _, batches = trainer.data_s(0, 8)
    update_before, cpu_before = trainer.update_s(batches, args.update_repeats)
    print(f"in-process update (update_policy, batches in memory): {update_before:.3f} s/step wall, "
          f"{cpu_before:.3f} CPU s/step (load {os.getloadavg()[0]:.1f})", flush=True)

    data, train = {}, {}
    for variant in variants:
        set_variant(variant)
        for w in workers:
            data[variant, w] = trainer.data_s(w, args.data_batches)[0]
            print(f"data path [{variant}, {w} workers]: {data[variant, w]:.4f} s/batch", flush=True)
    if args.train_steps:
        for variant in variants:
            for w in workers:
                train[variant, w] = lerobot_train(dataset_root, args.batch_size, w, args.train_steps,
                                                  args.log_freq, variant)
                r = train[variant, w]
                print(f"lerobot-train [{variant}, {w} workers]: {r['wall_s']:.3f} s/step wall, {r['cpu_s']:.3f} CPU "
                      f"s/step (updt_s {r['updt_s']:.3f}, data_s {r['data_s']:.3f}; load {r['load']:.1f})", flush=True)
    update_after, cpu_after = trainer.update_s(batches, args.update_repeats)
    update, cpu = (update_before + update_after) / 2, (cpu_before + cpu_after) / 2
    print(f"in-process update again: {update_after:.3f} s/step wall, {cpu_after:.3f} CPU s/step "
          f"(load {os.getloadavg()[0]:.1f}); means {update:.3f} / {cpu:.3f}\n")

    print(f"{'variant':9s} {'workers':>7s} {'data s/batch':>12s} {'train s/step':>12s} {'CPU s/step':>10s} "
          f"{'updt_s':>7s} {'data_s':>7s} {'load':>5s} {'wall ratio':>10s} {'CPU ratio':>9s}")
    for variant in variants:
        for w in workers:
            r = train.get((variant, w))
            row = f"{variant:9s} {w:7d} {data[variant, w]:12.4f}"
            if r:
                row += (f" {r['wall_s']:12.3f} {r['cpu_s']:10.3f} {r['updt_s']:7.3f} {r['data_s']:7.3f} "
                        f"{r['load']:5.1f} {r['wall_s'] / update:10.2f} {r['cpu_s'] / cpu:9.2f}")
            print(row)
    print("ratios: lerobot-train s/step / in-process update s/step (target: wall ratio <= 1.3)")


if __name__ == "__main__":
    main()
