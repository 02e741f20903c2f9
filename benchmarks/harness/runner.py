"""Runs a benchmark profile: datasets -> ``lerobot-train`` per (method, task, seed) -> evaluations
-> report. Every stage is cached, so an interrupted benchmark resumes and a later invocation
(more seeds, tasks or methods) adds to the earlier ones.

Layout under ``output``::

    datasets/<task>-n<demos>-c<factor>-p<points>-m<max steps>[-x<args hash>]/
                              LeRobotDataset v3 with clouds + RGB (Adroit: in its <env task>/ subfolder)
    runs/<task>/<method>/seed<k>-<train key>/
        train/                lerobot-train --output_dir (checkpoints/<step>/pretrained_model)
        train.log, train.json log and done-marker (exact command, its paths portable: .paths; key, wall/CPU s)
        eval/<variant>/<split>-step<step>[<env tag>].json  one evaluation (key-checked; the tag names
                              the profile's evaluation-only env fields, e.g. -obstacle-post: eval_tag)
        eval/<variant>/heldout-step<step>[<env tag>]-selection.npz  GeoDiff's recorded candidates (episode 0)
    jobs/                     evaluation job specs and logs
    results.json, results.md, plots/*.png, last_invocation.json

Cache keys: a training run is identified by a hash of its exact ``lerobot-train`` arguments (minus
the output directory), the method's config file and the dataset's generation signature; its
``train.json`` is written only after lerobot-train succeeded and the final checkpoint exists. A
run directory without ``train.json`` but with a checkpoint is resumed (``lerobot-train
--resume=true``), otherwise restarted. An evaluation is identified by the training key, the
checkpoint step, its seeds, the env settings (the profile's ``eval_env_kwargs`` included), sigma_s,
the collision criterion and the inference-time overrides.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
import shutil
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from benchmarks.harness.executors import LocalExecutor, job_resources
from benchmarks.harness.jsonio import read_json
from benchmarks.harness.methods import METHODS, REPO_ROOT, Method, get_methods, trained_methods
from benchmarks.harness.paths import portable, portable_path, resolve, resolve_path
from benchmarks.harness.profiles import Profile
from benchmarks.harness.processes import (
    children_cpu_s,
    kill_children,
    log_tail,
    run_logged,
    subprocess_env,
    threads_per_job,
)
from benchmarks.harness.provenance import git_info
from benchmarks.harness.suites import Suite, check_tasks, suite_for_task
from lerobot_geodiff.data.cli import cli_value  # the one draccus flag format (dataset CLIs, lerobot-train)
from lerobot_geodiff.data.generator import WORK_SUFFIX
from lerobot_geodiff.dataset_meta import write_json_atomic
from lerobot_geodiff.geometry import TARGET_RULE_VERSION

BIN = Path(sys.executable).parent
# Bumped when what a cached evaluation / training run measures changes (2: the robot self-filter
# obstacle model, contact-based collisions, grasp-point goal, normalized physics loss; 4: LeRobot
# 0.7, the whole-gripper collision body, the held object freed, S scaled, contacts of every
# substep and the carried-object column, issue 26). Records of an earlier version render with the
# harness of their own commit (their results.md is committed beside them).
EVAL_FORMAT_VERSION = 4
TRAIN_FORMAT_VERSION = 2
# lerobot-train's tracker (LeRobot 0.7: trackio) is off for benchmark runs; LeRobot 0.6's flag, in the keys.
TRACKER_FLAG = "--trackio.enable=false"
LEGACY_TRACKER_FLAG = "--wandb.enable=false"
# Bumped when geometry.obstacle_mask changes; in the keys of the runs that train with it (the
# physics loss, eq. 17), so the others are kept (2: a grasp-point target's points, the held
# object, are not obstacles; 3: the gripper's boxes, the whole held object, the phase goal of
# issue 26; 4: the target's support is free, geometry.target_support_mask). EVAL_FORMAT_VERSION
# 3 / 4 are the changes of 2 / 3 for every evaluation; 4's support rule is not in the evaluation
# keys, so the model CR of a version-4 evaluation recorded before it (commit in its record) is the
# model without it.
OBSTACLE_MODEL_VERSION = 4
# Policy fields added after runs were keyed, with the behaviour those runs trained with: a config
# that spells one out hashes like a config written before the field existed (same run, same key).
LEGACY_POLICY_DEFAULTS = {"goal_loss_reference": "none"}
# Geometry fields' defaults before they changed (target rule 3: hold_distance 5 -> 6 cm). A dataset
# recorded with them now gets them as --policy.* overrides; their value is in the dataset's keyed
# signature already, so they stay out of the key and the runs keyed before the change keep theirs.
LEGACY_GEOMETRY_DEFAULTS = {"hold_distance": 0.05}
STAGES = ("data", "train", "eval", "report")


# ---------------------------------------------------------------------------------------------
# helpers


def stable_hash(payload: Any, length: int = 10) -> str:
    return hashlib.sha1(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:length]


class BenchmarkError(RuntimeError):
    pass


# ---------------------------------------------------------------------------------------------
# datasets


@dataclass
class DatasetInfo:
    task: str
    name: str
    root: Path
    repo_id: str
    meta: dict[str, Any]
    info: dict[str, Any]

    @property
    def suite(self) -> Suite:
        return suite_for_task(self.task)

    @property
    def env_task(self) -> str:
        return self.suite.env_task(self.task)

    @property
    def env_type(self) -> str:
        return self.suite.env_type

    @property
    def num_frames(self) -> int:
        return int(self.info["total_frames"])

    @property
    def num_points(self) -> int:
        return int(self.meta["num_points"])

    @property
    def sigma_s(self) -> float:
        return float(self.meta["sigma_s"])

    @property
    def kept_seeds(self) -> list[int]:
        return sorted(int(s) for s in self.meta["tasks"][self.env_task]["kept_seeds"])

    @property
    def candidate_seed_range(self) -> list[int]:
        return [int(v) for v in self.meta["seeds"]["candidate_seed_range"]]

    def env_kwargs(self, use_pixels: bool, episode_length: int) -> dict[str, Any]:
        env = self.meta.get("env", {})
        kwargs = {"task": self.env_task, "num_points": self.num_points, "use_pixels": bool(use_pixels),
                  "episode_length": min(int(episode_length), self.suite.max_episode_length)}
        for key in ("camera_names", "depth_height", "depth_width", "image_height", "image_width"):
            if key in env:
                kwargs[key] = env[key]
        if env.get("goal_observable"):  # a goal recording: the policy reads observation.goal
            kwargs["goal_observable"] = True
        if int(env.get("action_repeat", 1)) != 1:  # Adroit demos recorded with action repeat (DP3's 2)
            kwargs["action_repeat"] = int(env["action_repeat"])
        return kwargs

    def summary(self) -> dict[str, Any]:
        task_meta = self.meta["tasks"][self.env_task]
        return {
            "task": self.task, "suite": self.suite.name, "env_type": self.env_type, "root": str(self.root),
            "repo_id": self.repo_id, "frames": self.num_frames,
            "episodes": int(self.info["total_episodes"]), "num_points": self.num_points, "sigma_s": self.sigma_s,
            "d_max": self.meta.get("d_max"), "kept_seeds": self.kept_seeds,
            "candidate_seed_range": self.candidate_seed_range,
            "expert_success_rate": task_meta.get("expert_success_rate"),
            "mean_length_kept": task_meta.get("mean_length_kept"),
            "generation_signature": self.meta.get("generation_signature"),
        }


def target_rule(profile: Profile) -> int:
    """The target rule (``geometry.TARGET_RULE_VERSION``) of the profile's gripper demos."""
    return TARGET_RULE_VERSION if profile.target_rule is None else profile.target_rule


def dataset_name(profile: Profile, task: str, recording: str = "cloud") -> str:
    suite = suite_for_task(task)
    steps = min(profile.demo_max_steps, suite.max_episode_length)
    name = f"{task}-n{profile.demos}-c{profile.candidate_factor}-p{profile.num_points}-m{steps}"
    extra = profile.dataset_args.get(suite.name)
    name += f"-x{stable_hash(extra, 6)}" if extra else ""
    # Demos recorded under another target rule hold other observation.geometry: never the same name.
    name += f"-t{target_rule(profile)}" if suite.gripper_opening and target_rule(profile) > 1 else ""
    return name + ("" if recording == "cloud" else f"-{recording}")


def parse_recording(recording: str) -> tuple[str, bool, str | None]:
    """``methods.Method.recording_for`` -> (geometry_obs, goal_observable, distractor kind or None):
    "cloud-goal-dbar" -> ("cloud", True, "bar")."""
    geometry_obs, *rest = recording.split("-")
    goal = rest[:1] == ["goal"]
    rest = rest[1:] if goal else rest
    distractor = rest[0][1:] if len(rest) == 1 and rest[0].startswith("d") and len(rest[0]) > 1 else None
    if len(rest) > (distractor is not None):
        raise ValueError(f"unknown recording {recording!r} (expected <geometry_obs>[-goal][-d<distractor kind>])")
    return geometry_obs, goal, distractor


def split_recording(recording: str) -> tuple[str, bool]:
    """(geometry_obs, goal_observable) of a recording (:func:`parse_recording`): "cloud-goal" -> ("cloud", True)."""
    return parse_recording(recording)[:2]


def dataset_dir(output: Path, task: str, name: str) -> Path:
    return suite_for_task(task).dataset_root(output / "datasets" / name, task)


def load_dataset_info(task: str, name: str, root: Path) -> DatasetInfo | None:
    meta = read_json(root / "meta" / "geodiff.json")
    info = read_json(root / "meta" / "info.json")
    if not meta or not info or suite_for_task(task).env_task(task) not in meta.get("tasks", {}):
        return None
    return DatasetInfo(task, name, root, f"local/geodiff_bench_{name.replace('-', '_')}", meta, info)


def ensure_dataset(profile: Profile, task: str, output: Path, log: Callable[[str], None],
                   recording: str = "cloud") -> tuple[DatasetInfo, dict]:
    """The task's demos (the suite's generator with ``--image``; cached, resumable); another
    ``recording`` (``methods.Method.recording_for``: "depth", "cloud-goal", "cloud-goal-dbar", ...)
    records the same demos (same seeds and expert) as depth frames, with the goal position and / or
    with a distractor box in the clouds (``make_metaworld_dataset.py --distractor``)."""
    suite = suite_for_task(task)
    geometry_obs, goal_observable, distractor = parse_recording(recording)
    name = dataset_name(profile, task, recording)
    directory = output / "datasets" / name
    root = dataset_dir(output, task, name)
    cached = load_dataset_info(task, name, root)
    if cached is not None and (root / "data").is_dir():
        return cached, {"cached": True}
    if suite.gripper_opening and target_rule(profile) != TARGET_RULE_VERSION:
        raise BenchmarkError(f"profile {profile.name}'s demos were recorded under target rule {target_rule(profile)}, "
                             f"this checkout has {TARGET_RULE_VERSION}: its records render, demos are not recorded "
                             f"again under its name ({name})")
    imported = {}
    if cached is not None:
        # Imported records (benchmarks.harness.records) without frames: generate the frames again,
        # then keep the imported meta files, which the records' runs were keyed and evaluated on.
        extra = [p for p in root.rglob("*") if p.is_file() and not (p.parent.name == "meta" and p.suffix == ".json")]
        if extra:
            raise BenchmarkError(f"{root} has meta files but no data/ (and {extra[0].name}); remove it or restore its frames")
        imported = {p.relative_to(root): p.read_bytes() for p in root.rglob("*.json")}
        shutil.rmtree(root)
    work = root.parent / (root.name + WORK_SUFFIX)
    cmd = suite.dataset_command(task, directory, f"local/geodiff_bench_{name.replace('-', '_')}", demos=profile.demos,
                                candidate_factor=profile.candidate_factor, max_steps=profile.demo_max_steps,
                                num_points=profile.num_points,
                                extra={**profile.dataset_args.get(suite.name, {}),
                                       **({"distractor": distractor} if distractor else {})},
                                geometry_obs=geometry_obs, goal_observable=goal_observable)
    if root.exists() or work.exists():
        cmd.append("--resume=true")
    log(f"[data] {task}: generating {profile.demos} demos -> {root}")
    result = run_logged(cmd, output / "datasets" / f"{name}.log")
    dataset = load_dataset_info(task, name, root)
    if result["rc"] != 0 or dataset is None:
        raise BenchmarkError(f"dataset generation for {task} failed:\n{log_tail(output / 'datasets' / f'{name}.log')}")
    for rel, old in imported.items():
        path = root / rel
        if path.is_file() and _without_costs(json.loads(path.read_bytes())) != _without_costs(json.loads(old)):
            raise BenchmarkError(f"{path} generated again differs from the imported record (beyond generation times); "
                                 "the records' runs were trained on other demos")
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(old)
    if imported:
        dataset = load_dataset_info(task, name, root)
    return dataset, {"cached": False, **result}


# The generators' wall times in meta/geodiff.json: the only fields two generations of the same demos differ in.
GENERATION_COST_KEYS = frozenset({"candidate_rollout_s", "record_s", "mppi_s_per_step"})


def _without_costs(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_costs(v) for k, v in value.items() if k not in GENERATION_COST_KEYS}
    if isinstance(value, list):
        return [_without_costs(v) for v in value]
    return value


# ---------------------------------------------------------------------------------------------
# training


def checkpoint_dir(train_dir: Path, step: int, steps: int, ema: bool = False) -> Path:
    """lerobot-train's ``checkpoints/<step, zero-padded>/pretrained_model`` of a ``steps``-step run
    (``pretrained_model_ema``, the averaged weights, with ``ema``)."""
    name = "pretrained_model_ema" if ema else "pretrained_model"
    return train_dir / "checkpoints" / f"{step:0{max(6, len(str(steps)))}d}" / name


@dataclass
class TrainRun:
    method: Method
    task: str
    seed: int
    steps: int
    key: str
    run_dir: Path
    command: list[str]
    ema: str | None = None  # lerobot-train --ema.type; evaluations then roll out the averaged weights
    stale: str | None = None  # why this run must not be trained by this checkout (Profile.obstacle_model)
    output: Path | None = None  # the benchmark's --output (its records name paths under it as $OUTPUT/...)

    @property
    def train_dir(self) -> Path:
        return self.run_dir / "train"

    @property
    def record_path(self) -> Path:
        return self.run_dir / "train.json"

    def checkpoint(self, step: int) -> Path:
        """The weights evaluations roll out: ``pretrained_model``, or ``pretrained_model_ema`` with EMA."""
        return checkpoint_dir(self.train_dir, step, self.steps, ema=self.ema is not None)

    def record(self, require_weights: bool = True) -> dict | None:
        """The finished run's train.json record; None when absent, keyed otherwise, or (with
        ``require_weights``) its final weights are not here (a run imported as records only)."""
        record = read_json(self.record_path)
        if not record or record.get("key") != self.key:
            return None
        if require_weights and not (self.checkpoint(self.steps) / "model.safetensors").is_file():
            return None
        return record


def policy_overrides(profile: Profile, method: Method, dataset: DatasetInfo) -> dict[str, Any]:
    policy_type = method.policy_type
    # The profile's warm-up serves the configs that set none; a recipe that names its own keeps it.
    warmup = {} if "scheduler_warmup_steps" in method.config()["policy"] else {"scheduler_warmup_steps": profile.warmup_steps}
    overrides = {**warmup, **profile.policy_overrides, **profile.type_overrides.get(policy_type, {})}
    if policy_type == "geodiff":
        overrides["pointcloud_num_points"] = dataset.num_points
        overrides.update(dataset.suite.geodiff_overrides(dataset.meta))
    return overrides


def keyed_config(config: dict[str, Any]) -> dict[str, Any]:
    """A method's config as its training key hashes it: without the policy fields that equal
    :data:`LEGACY_POLICY_DEFAULTS` (what runs keyed before those fields existed trained with)."""
    policy = {k: v for k, v in config["policy"].items() if LEGACY_POLICY_DEFAULTS.get(k, object()) != v}
    return {**config, "policy": policy}


def plan_train_run(profile: Profile, method: Method, dataset: DatasetInfo, seed: int, output: Path) -> TrainRun:
    steps = profile.train_steps(dataset.num_frames)
    args = [
        f"--config_path={method.config_path}",
        f"--dataset.repo_id={dataset.repo_id}",
        f"--dataset.root={dataset.root}",
        f"--policy.device={profile.device}",
        "--policy.push_to_hub=false",
        f"--steps={steps}",
        f"--batch_size={profile.batch_size}",
        f"--num_workers={profile.num_workers}",
        f"--save_freq={profile.save_freq(steps)}",
        f"--log_freq={profile.log_freq}",
        f"--seed={seed}",
        TRACKER_FLAG,
    ]
    if method.ema is not None:
        args.append(f"--ema.type={method.ema}")
    if profile.device == "cpu":
        # PNG-image datasets (no video decoder), so forked workers are safe and start ~20 s faster.
        args.append("--dataloader_multiprocessing_context=fork")
    overrides = {**policy_overrides(profile, method, dataset), **method.train_overrides}
    args += [f"--policy.{k}={cli_value(v)}" for k, v in overrides.items()]
    policy = method.config()["policy"]
    trains_with_obstacles = policy["type"] == "geodiff" and policy.get("use_physics_loss", True)

    def train_key(config_path: str | None) -> str:
        # The config's content is in the key; its path is the checkout's (None: left out). The
        # tracker flag is no training setting: it keeps LeRobot 0.6's spelling, so the keys of
        # runs recorded then stay valid.
        legacy = {f"--policy.{k}={cli_value(v)}" for k, v in LEGACY_GEOMETRY_DEFAULTS.items()}
        kept = [LEGACY_TRACKER_FLAG if a == TRACKER_FLAG else a for a in args
                if not a.startswith(("--dataset.root=", "--config_path=")) and a not in legacy]
        if config_path is not None:
            kept.insert(0, f"--config_path={config_path}")
        payload = {"version": TRAIN_FORMAT_VERSION, "args": kept, "config": keyed_config(method.config()),
                   "dataset": dataset.meta.get("generation_signature")}
        if trains_with_obstacles:
            payload["obstacle_model"] = profile.obstacle_model or OBSTACLE_MODEL_VERSION
        return stable_hash(payload)

    key = train_key(None)
    method_dir = output / "runs" / dataset.task / method.key
    run_dir = method_dir / f"seed{seed}-{key}"
    if not (run_dir / "train.json").is_file():
        # A run keyed by an earlier layout that hashed the checkout's absolute config path: the
        # same settings trained from another checkout (or before this layout) are the same run.
        for record_path in sorted(method_dir.glob(f"seed{seed}-*/train.json")):
            record = read_json(record_path) or {}
            paths = [a.split("=", 1)[1] for a in record.get("command", []) if a.startswith("--config_path=")]
            # As recorded (absolute: a record of the earlier form) or, portable, this checkout's.
            candidates = dict.fromkeys(paths[:1] + [str(resolve_path(p, output)) for p in paths[:1]])
            if paths and record.get("key") == record_path.parent.name.split("-", 1)[1] and any(
                    train_key(p) == record["key"] for p in candidates):
                key, run_dir = record["key"], record_path.parent
                break
    command = [str(BIN / "lerobot-train"), *args, f"--output_dir={run_dir / 'train'}"]
    stale = None
    if trains_with_obstacles and profile.obstacle_model not in (None, OBSTACLE_MODEL_VERSION):
        stale = (f"profile {profile.name}'s runs were trained with obstacle model {profile.obstacle_model}, this "
                 f"checkout has {OBSTACLE_MODEL_VERSION}: its records render, a missing one is not trained here "
                 f"({run_dir.relative_to(output)})")
    return TrainRun(method, dataset.task, seed, steps, key, run_dir, command, ema=method.ema, stale=stale, output=output)


def existing_checkpoints(run: TrainRun) -> list[int]:
    root = run.train_dir / "checkpoints"
    if not root.is_dir():
        return []
    return sorted(int(p.name) for p in root.iterdir()
                  if p.name.isdigit() and (p / "pretrained_model" / "model.safetensors").is_file())


def ensure_trained(run: TrainRun, profile: Profile, log: Callable[[str], None], jobs: int = 1,
                   executor: Any = None) -> tuple[dict, bool]:
    """Train (or resume) one run; returns (train.json record, trained_now). ``jobs``: runs training
    side by side with it (locally each gets the usable cores / jobs threads; 1: torch's default);
    ``executor``: where lerobot-train runs (``benchmarks.harness.executors``; None: here)."""
    record = run.record()
    if record is not None:
        return record, False
    executor = executor or LocalExecutor()
    resources = job_resources(profile, "train")
    threads = executor.threads(jobs, resources)
    env = subprocess_env(threads)
    # The same items, read once (lerobot_geodiff.patches); for a GeoDiff policy already the default.
    env["GEODIFF_PATCH_DATASET_READS"] = "1"
    git = git_info()  # the checkout lerobot-train starts from (HEAD may move while it trains)
    run.run_dir.mkdir(parents=True, exist_ok=True)
    log_path = run.run_dir / "train.log"
    resume_config = run.train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    result = None
    resumed = False
    if resume_config.is_file():
        log(f"[train] {run.method.key} {run.task} seed {run.seed}: resuming from {resume_config.parent.parent.name}")
        cmd = [str(BIN / "lerobot-train"), f"--config_path={resume_config}", "--resume=true"]
        result = executor.run(f"train-{run.run_dir.name}", cmd, log_path, env, resources, append=True)
        resumed = result["rc"] == 0
    if not resumed:
        if run.train_dir.exists():
            shutil.rmtree(run.train_dir)
        log(f"[train] {run.method.key} {run.task} seed {run.seed}: {run.steps} steps")
        result = executor.run(f"train-{run.run_dir.name}", run.command, log_path, env, resources)
    if result["rc"] != 0 or not (run.checkpoint(run.steps) / "model.safetensors").is_file():
        raise BenchmarkError(f"lerobot-train failed for {run.run_dir}:\n{log_tail(log_path)}")
    checkpoints = existing_checkpoints(run)
    # Optimiser states of intermediate checkpoints are only needed to resume from them.
    for step in checkpoints[:-1]:
        shutil.rmtree(run.checkpoint(step).parent / "training_state", ignore_errors=True)
    record = {
        "key": run.key,
        "method": run.method.key,
        "task": run.task,
        "seed": run.seed,
        "steps": run.steps,
        "checkpoints": checkpoints,
        "command": portable(run.command, run.output),  # paths portable: $OUTPUT/..., configs/... (.paths)
        "resumed": resumed,
        "ema": run.ema,  # lerobot-train --ema.type (None: none); evaluations roll out pretrained_model_ema
        "wall_s": result["wall_s"],
        "cpu_s": result["cpu_s"],
        "train_jobs": jobs,  # runs trained side by side, each with `threads` (None: torch's default)
        "threads": threads,
        **executor.describe(),  # where it ran (not in any key: every executor runs the same command)
        "dataset_read_patches": True,  # GEODIFF_PATCH_DATASET_READS=1 (absent: only GeoDiff policies' reads)
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "load_avg_end": os.getloadavg()[0],
        "git": git,
    }
    write_json_atomic(run.record_path, record)
    return record, True


def run_pooled(calls: list[tuple[Callable, tuple]], workers: int, executor) -> list:
    """Run ``fn(*args)`` of each call on ``workers`` threads and wait for all; the futures, in
    order. An interrupt (Ctrl-C) cancels the calls not started and the executor's running jobs."""
    from concurrent.futures import ThreadPoolExecutor, wait

    pool = ThreadPoolExecutor(max_workers=workers)
    futures = [pool.submit(fn, *args) for fn, args in calls]
    try:
        wait(futures)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        executor.cancel_all()
        raise
    finally:
        pool.shutdown(wait=True)
    return futures


def reuse_trained(run: TrainRun, output: Path, others: tuple[Path, ...], log: Callable[[str], None]) -> bool:
    """Link a finished run of the same key from another output directory (``--reuse-runs``) instead of
    training it: ``train/`` becomes a link to that run's (weights shared, never written here: this
    output's evaluations go to its own ``eval/``) and ``train.json`` a copy naming ``reused_from``.
    True when linked; ``run`` must not be trained here yet."""
    relative = run.run_dir.relative_to(output)
    for other in others:
        source = other / relative
        record = dataclasses.replace(run, run_dir=source).record()  # same key, final weights there
        if record is None:
            continue
        run.run_dir.mkdir(parents=True, exist_ok=True)
        if run.train_dir.is_symlink() or run.train_dir.exists():
            raise BenchmarkError(f"{run.train_dir} exists but has no finished record; remove it to reuse {source}")
        run.train_dir.symlink_to((source / "train").resolve(), target_is_directory=True)
        # The source's record, its paths portable from this output ($OUTPUT/../<other>/runs/...).
        record = portable(resolve(record, Path(other).resolve()), output)
        write_json_atomic(run.record_path, {**record, "reused_from": portable_path(str(source.resolve()), output)})
        log(f"[train] {run.method.key} {run.task} seed {run.seed}: reused {source} (same key {run.key})")
        return True
    return False


def train_runs(runs: list[tuple[Any, TrainRun]], profile: Profile, log: Callable[[str], None],
               executor: Any = None) -> dict[Any, tuple[dict, bool]]:
    """:func:`ensure_trained` on every ``(key, run)``, up to ``profile.train_jobs`` at a time
    (another executor: its own limit); returns key -> (record, trained_now). When one fails, the
    others still finish (their records are kept), then the first failure is raised; an interrupt
    (Ctrl-C) kills (cancels) the running trainings and starts no more."""

    executor = executor or LocalExecutor()
    pending = [run for _, run in runs if run.record() is None]
    refused = [run.stale for run in pending if run.stale]
    if refused:
        raise BenchmarkError("; ".join(refused))
    jobs = executor.parallel(profile.train_jobs, len(pending))
    if jobs <= 1:
        return {key: ensure_trained(run, profile, log, executor=executor) for key, run in runs}
    lock = threading.Lock()

    def one_line_at_a_time(msg: str) -> None:
        with lock:
            log(msg)

    calls = [(ensure_trained, (run, profile, one_line_at_a_time, jobs, executor)) for _, run in runs]
    futures = list(zip([key for key, _ in runs], run_pooled(calls, jobs, executor), strict=True))
    errors = [f.exception() for _, f in futures if f.exception() is not None]
    if errors:
        raise errors[0]
    return {key: f.result() for key, f in futures}


# ---------------------------------------------------------------------------------------------
# evaluation


@dataclass
class EvalItem:
    variant: str
    task: str
    seed: int
    step: int
    final: bool
    split: str  # "heldout" | "demo"
    seeds: list[int]
    checkpoint: Path
    out: Path
    record_selection: bool
    env_kwargs: dict[str, Any]
    env_type: str
    sigma_s: float
    criterion: dict[str, Any]
    overrides: dict[str, Any]
    key: str = ""

    @property
    def selection_path(self) -> Path:
        """Where ``evaluate_job`` saves the recorded decisions (``record_selection``)."""
        return self.out.with_name(self.out.stem + "-selection.npz")

    def cached(self) -> dict | None:
        result = read_json(self.out)
        return result if result and result.get("key") == self.key else None

    def spec(self) -> dict[str, Any]:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}


def criterion_dict(dataset: DatasetInfo) -> dict[str, Any]:
    from lerobot_geodiff.evaluation import CollisionCriterion
    from lerobot_geodiff.geometry import GeometryParams

    params = GeometryParams(**dataset.meta["geometry_params"]) if dataset.meta.get("geometry_params") else GeometryParams()
    # The policy's own collision body and held rule: Meta-World's Sawyer gripper as boxes; Adroit's
    # palm and fingertips by FK of the observed joints, its grasp point the palm site itself
    # (GeodiffModel.goal_point_offset is zero for joint actions).
    if dataset.suite.name == "metaworld":
        return CollisionCriterion(geometry_params=params).to_dict()
    from lerobot_geodiff.envs.adroit_pc import normalize_task_name

    return CollisionCriterion(geometry_params=params, grasp_offset=(0.0, 0.0, 0.0), collision_body="fk_sites",
                              kinematics_task=normalize_task_name(dataset.task)).to_dict()


def eval_tag(extra_env: dict[str, Any]) -> str:
    """The file-name tag of evaluations with extra env fields (``Profile.eval_env_kwargs``):
    ``{"obstacle": "post"}`` -> ``"-obstacle-post"``; "" for none, so plain evaluations keep their names."""
    def clean(value: Any) -> str:
        return "".join(c if c.isalnum() or c in "._" else "_" for c in str(cli_value(value)))

    return "".join(f"-{clean(k)}-{clean(v)}" for k, v in sorted(extra_env.items()))


def unsupported_guidance(methods: list[Method]) -> str | None:
    """Why variants that guide a lone candidate (``Method.guides_without_selection``) are not
    evaluated by this checkout, or None: unless its GeodiffModel does so
    (``modeling_geodiff.GUIDES_WITHOUT_SELECTION``), it samples one candidate without a scene when
    selection is off, so the variant would evaluate as w/o selection and keep that record under its
    key after the model changed."""
    from lerobot_geodiff import modeling_geodiff

    refused = [m.key for m in methods if m.guides_without_selection]
    if refused and not getattr(modeling_geodiff, "GUIDES_WITHOUT_SELECTION", False):
        return (f"{', '.join(refused)} not evaluated: this checkout's GeodiffModel applies guidance only inside "
                "physics-aware selection (a lone candidate is sampled unguided)")
    return None


def plan_evals(profile: Profile, method: Method, run: TrainRun, record: dict, dataset: DatasetInfo) -> list[EvalItem]:
    steps = record["checkpoints"]
    final = steps[-1]
    heldout = list(range(profile.eval_seed, profile.eval_seed + profile.eval_episodes))
    demo = dataset.kept_seeds[: profile.demo_episodes]
    overlap = set(heldout) & set(range(*dataset.candidate_seed_range))
    if overlap:
        raise BenchmarkError(f"held-out seeds overlap the demos' candidate range: {sorted(overlap)[:5]}...")
    env_kwargs = dataset.env_kwargs(method.needs_pixels, profile.episode_length)
    if method.geometry_obs != "cloud":
        # Depth frames for the policy's preprocessor, the env cloud for the evaluator's metric.
        env_kwargs["geometry_obs"] = "both"
    # The profile's evaluation-only env fields (an obstacle no demo had): in the key (env) and the name.
    extra_env = profile.eval_env(run.task)
    env_kwargs.update(extra_env)
    tag = eval_tag(extra_env)
    records_selection = method.records_selection or method.key in profile.record_selection
    criterion = criterion_dict(dataset)
    items = []
    plan = [(final, True, "heldout", heldout), (final, True, "demo", demo)]
    if profile.wants_convergence(run.task, method.key):
        plan += [(s, False, "heldout", heldout[: profile.convergence_episodes]) for s in steps[:-1]]
    for step, is_final, split, seeds in plan:
        if not seeds:
            continue
        out = run.run_dir / "eval" / method.key / f"{split}-step{step}{tag}.json"
        item = EvalItem(
            variant=method.key, task=run.task, seed=run.seed, step=step, final=is_final, split=split, seeds=seeds,
            checkpoint=run.checkpoint(step), out=out,
            record_selection=is_final and split == "heldout" and records_selection,
            env_kwargs=env_kwargs, env_type=dataset.env_type, sigma_s=dataset.sigma_s, criterion=criterion, overrides=dict(method.eval_overrides),
        )
        key_payload = {
            "version": EVAL_FORMAT_VERSION, "train": run.key, "step": step, "seeds": seeds, "env": env_kwargs,
            "sigma_s": dataset.sigma_s, "criterion": criterion, "overrides": item.overrides,
            "device": profile.device, "record": item.record_selection,
        }
        if dataset.env_type != "metaworld_pc":  # Meta-World keys predate suites; keep them (and caches) valid
            key_payload["env_type"] = dataset.env_type
        item.key = stable_hash(key_payload)
        items.append(item)
    return items


def run_eval_jobs(items: list[EvalItem], profile: Profile, output: Path, log: Callable[[str], None],
                  executor: Any = None) -> dict:
    """Evaluate ``items``, one job per run+variant, ``profile.eval_jobs`` at a time (another
    executor: its own limit). When one fails, the others still finish, then every failure is raised."""

    executor = executor or LocalExecutor()
    groups: dict[tuple, list[EvalItem]] = {}
    for item in items:
        groups.setdefault((item.variant, item.task, item.seed, str(item.checkpoint.parents[3])), []).append(item)
    jobs_dir = output / "jobs"
    jobs_dir.mkdir(parents=True, exist_ok=True)
    resources = job_resources(profile, "eval")
    parallel = max(1, executor.parallel(profile.eval_jobs, len(groups)))
    # Locally the eval_jobs processes share the usable cores (also one job: all of them); a
    # scheduler's job has its own.
    local = isinstance(executor, LocalExecutor)
    env = subprocess_env(threads_per_job(profile.eval_jobs) if local else executor.threads(parallel, resources))
    lock = threading.Lock()

    def one_job(name: str, group: list[EvalItem]) -> str | None:
        spec_path = jobs_dir / f"{name}.json"
        # Written at launch: "git" is the checkout the job starts from (HEAD may move meanwhile).
        # "output": the job writes the paths under it as $OUTPUT/... (benchmarks.harness.paths).
        write_json_atomic(spec_path, {"device": profile.device, "git": git_info(), "output": str(output),
                                      "items": [i.spec() for i in group]})
        cmd = [sys.executable, "-m", "benchmarks.harness.evaluate_job", str(spec_path)]
        with lock:
            log(f"[eval] {group[0].variant} {group[0].task} seed {group[0].seed}: "
                f"{len(group)} evaluation(s), {sum(len(i.seeds) for i in group)} episodes")
        result = executor.run(name, cmd, jobs_dir / f"{name}.log", env, resources)
        missing = [i for i in group if i.cached() is None]
        if result["rc"] != 0 or missing:
            return f"{name} (rc {result['rc']}):\n{log_tail(jobs_dir / f'{name}.log')}"
        return None

    wall0 = time.perf_counter()
    calls = [(one_job, (f"eval-{task}-{variant}-seed{seed}-{stable_hash([i.key for i in group], 8)}", group))
             for (variant, task, seed, _), group in groups.items()]
    futures = run_pooled(calls, parallel, executor)
    failures = [f"{f.exception()!r}" if f.exception() is not None else f.result() for f in futures]
    failures = [f for f in failures if f]
    if failures:
        raise BenchmarkError("evaluation job(s) failed:\n" + "\n".join(failures))
    return {"wall_s": time.perf_counter() - wall0}


# ---------------------------------------------------------------------------------------------
# the whole benchmark


@dataclass
class Invocation:
    trained: int = 0
    train_cached: int = 0
    evaluated: int = 0
    eval_cached: int = 0
    datasets_generated: int = 0
    datasets_cached: int = 0
    cost: dict[str, dict[str, float]] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)


def run_benchmark(
    profile: Profile,
    output: Path,
    *,
    stages: tuple[str, ...] = STAGES,
    log: Callable[[str], None] = print,
    executor: Any = None,
    reuse_runs: tuple[Path, ...] = (),
) -> Invocation:
    """Run (or resume) ``profile`` into ``output``; returns what this invocation did. ``executor``
    (``benchmarks.harness.executors``; None: local processes) runs the training and evaluation
    jobs; datasets are generated here (CPU work, once per task, before any job needs them).
    ``reuse_runs``: other output directories whose finished runs of the same key are linked
    instead of trained (:func:`reuse_trained`)."""
    unknown = set(stages) - set(STAGES)
    if unknown:
        raise ValueError(f"unknown stage(s) {sorted(unknown)}; stages: {', '.join(STAGES)}")
    check_tasks(profile.tasks)
    output = Path(output).resolve()
    output.mkdir(parents=True, exist_ok=True)
    methods = get_methods(profile.methods)
    to_train = trained_methods(methods)
    inv = Invocation()
    # A report-only invocation reads finished (atomically written) results and may run beside a
    # running part; every other stage takes the output's lock.
    report_only = set(stages) <= {"report"}
    lock = open(output / ".lock", "w")
    try:
        if not report_only:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError as err:
        lock.close()
        raise BenchmarkError(f"another benchmark is running in {output}") from err
    try:
        # 1. datasets (needed by every later stage to know seeds, sigma_s and the frame counts)
        t0, c0 = time.perf_counter(), children_cpu_s()
        datasets: dict[str, DatasetInfo] = {}
        # Other recordings of the same demos ((task, recording) -> dataset), for depth / goal methods.
        variants: dict[tuple[str, str], DatasetInfo] = {}
        for task in profile.tasks:
            for recording in ["cloud"] + sorted({m.recording_for(task) for m in to_train} - {"cloud"}):
                if "data" in stages:
                    dataset, info = ensure_dataset(profile, task, output, log, recording)
                    inv.datasets_cached += int(info["cached"])
                    inv.datasets_generated += int(not info["cached"])
                else:
                    name = dataset_name(profile, task, recording)
                    dataset = load_dataset_info(task, name, dataset_dir(output, task, name))
                    if dataset is None and report_only:
                        log(f"[report] {task}: no {recording} dataset yet; reported as not run")
                        continue
                    if dataset is None:
                        raise BenchmarkError(f"no {recording} dataset for {task} in {output}; run the 'data' stage")
                variants[(task, recording)] = dataset
            if (task, "cloud") in variants:
                datasets[task] = variants[(task, "cloud")]
        inv.cost["data"] = {"wall_s": time.perf_counter() - t0, "cpu_s": children_cpu_s() - c0}

        # 2. training
        t0, c0 = time.perf_counter(), children_cpu_s()
        records: dict[tuple[str, str, int], tuple[TrainRun, dict | None]] = {}
        to_ensure: list[tuple[tuple[str, str, int], TrainRun]] = []
        for task in profile.tasks:
            for method in to_train:
                if not any(profile.runs_on(m.key, task) for m in methods if m.train_key == method.key):
                    continue
                if (task, method.recording_for(task)) not in variants:
                    continue  # report-only, no dataset yet
                for seed in profile.seeds_for(task, method.key):
                    run = plan_train_run(profile, method, variants[(task, method.recording_for(task))], seed, output)
                    if "train" in stages:
                        record = run.record(require_weights=False)
                        users = [m for m in methods if m.train_key == method.key and profile.runs_on(m.key, task)
                                 and seed in profile.seeds_for(task, m.key)]
                        # A run known by its records alone, every evaluation of it done, is not trained again.
                        records_only = (record is not None and run.record() is None and all(
                            item.cached() for m in users
                            for item in plan_evals(profile, m, run, record, variants[(task, m.recording_for(task))])))
                        if records_only:
                            inv.train_cached += 1
                        else:  # train_runs trains it, or finds its weights and returns its record
                            to_ensure.append(((method.key, task, seed), run))
                            record = None  # filled in below
                    else:
                        record = run.record(require_weights="eval" in stages)
                        if record is None:
                            continue
                    records[(method.key, task, seed)] = (run, record)
        for _, run in to_ensure if reuse_runs else ():
            if run.record() is None:
                reuse_trained(run, output, tuple(reuse_runs), log)  # then found by train_runs as trained
        for key, (record, trained) in train_runs(to_ensure, profile, log, executor).items():
            records[key] = (records[key][0], record)
            inv.trained += int(trained)
            inv.train_cached += int(not trained)
        inv.cost["train"] = {"wall_s": time.perf_counter() - t0, "cpu_s": children_cpu_s() - c0}

        # 3. evaluation
        t0, c0 = time.perf_counter(), children_cpu_s()
        items: list[EvalItem] = []
        for task in profile.tasks:
            for method in methods:
                if not profile.runs_on(method.key, task):
                    continue
                for seed in profile.seeds_for(task, method.key):
                    if (method.train_key, task, seed) not in records:
                        continue
                    run, record = records[(method.train_key, task, seed)]
                    items += plan_evals(profile, method, run, record, variants[(task, method.recording_for(task))])
        pending = [i for i in items if i.cached() is None]
        inv.eval_cached = len(items) - len(pending)
        if "eval" in stages and pending:
            refused = unsupported_guidance([METHODS[k] for k in dict.fromkeys(i.variant for i in pending)])
            if refused:  # the others run; the report names these as not evaluated
                log(f"[eval] {refused}")
                pending = [i for i in pending if not METHODS[i.variant].guides_without_selection]
        if "eval" in stages and pending:
            run_eval_jobs(pending, profile, output, log, executor)
            inv.evaluated = len(pending)
        inv.cost["eval"] = {"wall_s": time.perf_counter() - t0, "cpu_s": children_cpu_s() - c0}

        # 4. report
        if "report" in stages:
            from benchmarks.harness.report import write_report

            inv.files = write_report(profile, output, methods, datasets, records, items, inv, log)
        write_json_atomic(output / "last_invocation.json", dataclasses.asdict(inv))
        return inv
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()


__all__ = ["METHODS", "run_benchmark", "Invocation", "BenchmarkError", "STAGES"]
