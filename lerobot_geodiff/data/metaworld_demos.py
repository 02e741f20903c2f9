"""Meta-World expert demonstrations with point clouds, written as a LeRobotDataset v3.

Paper Sec. IV: "For Meta-World ... expert trajectories are collected using built-in scripted
policies ... we first generate 5N trajectories when N samples are required for training, then
select the top N" (Table I: 10 kept out of 50 per task). For each task this module

1. rolls out Meta-World's scripted policy (``metaworld.policies``, LeRobot's task -> policy map)
   from ``candidate_factor * N`` distinct layout seeds, simulator only (no rendering, ~1 ms/step);
2. keeps N of the successful candidates so that they cover the spread of initial object/goal
   layouts (:mod:`lerobot_geodiff.data.selection`; ranking successes by length would keep only
   easy layouts);
3. replays the kept seeds in :class:`~lerobot_geodiff.envs.metaworld_pc.MetaworldPointCloudEnv`
   -- the env ``lerobot-eval --env.type=metaworld_pc`` evaluates on, so train and eval clouds come
   from the same pipeline -- and records every frame: the observation at frame t is the one the
   scripted policy chose the action of frame t from (LeRobot convention).

Features
--------
``observation.pointcloud`` float32 (P, 3) world-frame metres (P = 512 by default);
``observation.state`` float32 (4,) end-effector xyz + gripper (Meta-World ``obs[:4]``);
``observation.geometry`` float32 (D,) = ``geometric_feature_vector(cloud, ee_xyz,
GeometryParams()).vector`` (eq. 2; D = 9 + 5K); optional ``observation.image`` uint8 (84, 84, 3)
stored as dtype "image" (PNG in the parquet files; no video decoder needed); ``action`` float32
(4,) the scripted action clipped to [-1, 1], as executed; ``label.target_position`` float32 (3,)
and ``label.goal_position`` float32 (3,) the true object and goal positions from the simulator
(diagnostics only: LeRobot's ``dataset_to_policy_features`` ignores keys outside ``observation.*``
/ ``action``); ``next.reward`` float32 (1,), ``next.success`` bool (1,), ``next.done`` bool (1,);
and the task text, LeRobot's Meta-World description (``lerobot/envs/metaworld_config.json``).
fps = 80 (Meta-World's control rate, LeRobot's MetaworldEnv.fps).

Layout seeds
------------
Candidate ``i`` of every task uses layout seed ``base_seed + i`` (``reset(seed=...)`` of the env,
see :mod:`lerobot_geodiff.envs.metaworld_pc`), i.e. seeds ``[base_seed, base_seed + 5N)``; the kept
seeds are recorded per task and per episode. ``lerobot-eval --seed=S --eval.n_episodes=E`` uses
seeds ``S .. S+E-1`` for every task: with the default ``base_seed=0`` and LeRobot's default
``--seed=1000``, evaluation layouts are held out as long as 5N <= 1000.

Crash safety and ``--resume``
-----------------------------
LeRobot's writer keeps one parquet file open across episodes and buffers episode metadata until
``finalize()``, so a recording killed mid-way loses or corrupts every episode of the open file
(and ``aggregate_datasets`` cannot merge per-episode datasets with 2-D features such as the
(P, 3) cloud: its pandas round trip rejects them). Work therefore happens in a sibling directory
``<output>.geodiff-work/``:

- ``progress.json`` (replaced atomically) holds, per task, the candidates' outcomes, the selection
  and the recorded episodes, so a resumed run never re-rolls, re-selects or re-records;
- every kept episode's frames are saved to ``episodes/<task>/seed-<seed>.npz`` through a temporary
  file and an atomic rename: an episode file exists complete or not at all;
- when every task is recorded, the LeRobotDataset is assembled in ``assemble/`` with LeRobot's
  writer (``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``; to extend
  an existing output, a copy of it is reopened with ``LeRobotDataset.resume``),
  ``meta/geodiff.json`` is written there, and the directory is renamed to ``<output>`` (the
  previous output is moved aside first and restored on the next start if a kill hit between the
  two renames). The work directory is then removed.

A rerun with ``resume=True`` skips recorded episodes, selected tasks and tasks already in the
output; an existing output or work directory without ``resume``/``overwrite`` is an error and
nothing is deleted; ``overwrite`` deletes both (only if the output looks like a LeRobot dataset).

meta/geodiff.json
-----------------
Read it with :func:`load_geodiff_meta`. Keys (all lengths in metres)::

    format_version       1
    generator            "lerobot_geodiff.data.metaworld_demos"
    generation_signature the settings a --resume must repeat (episodes, seeds, cloud, geometry...)
    env                  {"type": "metaworld_pc", <MetaworldPointCloudEnv kwargs used>}
    num_points, camera   P and the camera name(s)
    fps                  80
    action_space         "ee_delta" (Meta-World moves the mocap by action * action_scale)
    action_scale         0.01
    sigma_s, d_max       eq. 8 scale (median kappa of the kept demos, per episode) and eq. 9 D_max
                         (max start-to-object distance), what GeodiffConfig reads; from
                         lerobot_geodiff.physics.physics_stats_from_dataset on the whole dataset
    physics              its full output (sigma_s_mode, sigma_s_episode, sigma_s_window, horizon,
                         d_max_source, n_episodes)
    geometry_params      dataclasses.asdict(GeometryParams) used for observation.geometry
    selection            {"rule", "candidate_factor", "tie_tolerance", "max_steps"}
    seeds                {"base_seed", "candidate_seed_range": [lo, hi) per task, "note"}
    tasks                {task: {"description", "table_z", "candidates", "successes",
                                 "expert_success_rate", "kept", "kept_seeds", "selection_order",
                                 "failed_seeds", "mean_length_successes", "mean_length_kept",
                                 "kappa_median_kept", "coverage",
                                 "frames", "bytes_estimate", "candidate_rollout_s", "record_s"}}
                         (bytes_estimate = frames * the dataset's bytes per frame)
                         coverage: selection.coverage_report (ranges of all successes / kept /
                         the N shortest, and k-center radii)
    episodes             [{"episode_index", "task", "seed", "length", "object_init", "goal"}]
    dataset              {"total_episodes", "total_frames", "bytes_on_disk", "bytes_per_frame"}
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from lerobot_geodiff.envs.metaworld_pc import (
    ACTION_DIM,
    AGENT_POS_DIM,
    METAWORLD_ACTION_SCALE,
    METAWORLD_FPS,
    METAWORLD_MAX_PATH_LENGTH,
    TASK_POLICY_MAPPING,
    MetaworldPointCloudEnv,
    resolve_task_groups,
    task_description,
)
from lerobot_geodiff.dataset_meta import GEODIFF_META_RELPATH, read_geodiff_meta
from lerobot_geodiff.data.selection import SELECTION_RULE, coverage_report, greedy_coverage_selection

logger = logging.getLogger(__name__)

FORMAT_VERSION = 2
WORK_SUFFIX = ".geodiff-work"
# Settings that change what a recorded episode contains: a resumed run must use the same ones.
_RESUME_SENSITIVE = (
    "episodes_per_task",
    "candidate_factor",
    "base_seed",
    "max_steps",
    "num_points",
    "camera_names",
    "depth_size",
    "with_image",
    "image_size",
    "tie_tolerance",
    "geometry_params",
)


class DatasetGenerationError(RuntimeError):
    """A problem with the requested generation (bad output path, existing output, settings)."""


# ---------------------------------------------------------------------------------------------------
# configuration


@dataclass
class DemoGenerationConfig:
    """What to generate and where (see the module docstring).

    Attributes:
        tasks: Meta-World task names (``pick-place-v3``; difficulty groups are not accepted here).
        output: dataset root directory (``LeRobotDataset(repo_id, root=output)``).
        repo_id: dataset id (``ORG/NAME``), used for the Hub push and in the dataset's metadata.
        episodes_per_task: N, demonstrations kept per task.
        candidate_factor: rollouts per kept demo (paper: 5, i.e. 5N candidates).
        base_seed: first layout seed; candidate i uses ``base_seed + i``.
        max_steps: episode cap (Meta-World's horizon is 500); rollouts stop at success.
        num_points, camera_names, depth_size: point-cloud settings of the env.
        with_image: also store an RGB ``observation.image`` of ``image_size`` x ``image_size``.
        geometry_params: GeometryParams for ``observation.geometry``; None = GeometryParams().
        tie_tolerance: relative distance slack of a near-tie in the coverage selection.
        sigma_s_horizon: window length of the additional windowed kappa median stored as
            ``physics["sigma_s_window"]`` (the policy's future chunk length, 16 - 2 + 1 for
            GeodiffConfig's defaults); ``sigma_s`` itself is physics_stats_from_dataset's default,
            the per-episode median (paper eq. 8). None: no windowed median.
        resume / overwrite: see the module docstring.
        keep_work_dir: keep ``<output>.geodiff-work`` (episode files, progress) after success.
        show_progress: tqdm bars.
    """

    tasks: Sequence[str]
    output: Path
    repo_id: str = "local/metaworld_pc"
    episodes_per_task: int = 10
    candidate_factor: int = 5
    base_seed: int = 0
    max_steps: int = METAWORLD_MAX_PATH_LENGTH
    num_points: int = 512
    camera_names: str = "corner2"
    depth_size: int = 128
    with_image: bool = False
    image_size: int = 84
    geometry_params: Any = None
    tie_tolerance: float = 0.1
    sigma_s_horizon: int | None = 15
    resume: bool = False
    overwrite: bool = False
    keep_work_dir: bool = False
    show_progress: bool = True

    def __post_init__(self):
        self.output = Path(self.output).expanduser().absolute()
        if isinstance(self.tasks, str):
            self.tasks = [t for t in self.tasks.split(",") if t.strip()]
        if not self.tasks:
            raise ValueError("No task given.")
        # Task names or difficulty groups (easy, medium, ...), as the env's --env.task; the
        # ValueError of an unknown name lists both.
        groups = resolve_task_groups(",".join(self.tasks))
        self.tasks = [task for names in groups.values() for task in names]
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"Duplicate task in {self.tasks}")
        for task in self.tasks:
            if task not in TASK_POLICY_MAPPING:
                raise ValueError(
                    f"Task {task!r} has no Meta-World scripted policy (tasks with one: "
                    f"{', '.join(sorted(TASK_POLICY_MAPPING))})."
                )
        if self.episodes_per_task < 1:
            raise ValueError(f"episodes_per_task must be >= 1, got {self.episodes_per_task}")
        if self.candidate_factor < 1:
            raise ValueError(f"candidate_factor must be >= 1, got {self.candidate_factor}")
        if self.max_steps < 2:
            raise ValueError(f"max_steps must be >= 2, got {self.max_steps}")
        if self.resume and self.overwrite:
            raise ValueError("Pass either resume or overwrite, not both.")
        if self.geometry_params is None:
            from lerobot_geodiff.geometry import GeometryParams

            self.geometry_params = GeometryParams()

    @property
    def num_candidates(self) -> int:
        return self.episodes_per_task * self.candidate_factor

    @property
    def work_dir(self) -> Path:
        return self.output.with_name(self.output.name + WORK_SUFFIX)

    def env_kwargs(self) -> dict[str, Any]:
        """Kwargs of the :class:`MetaworldPointCloudEnv` episodes are recorded in."""
        return {
            "num_points": self.num_points,
            "camera_names": self.camera_names,
            "depth_height": self.depth_size,
            "depth_width": self.depth_size,
            "use_pixels": self.with_image,
            "image_height": self.image_size,
            "image_width": self.image_size,
            "episode_length": self.max_steps,
            "terminate_on_success": True,
        }

    def resume_signature(self) -> dict[str, Any]:
        values = {name: getattr(self, name) for name in _RESUME_SENSITIVE}
        values["geometry_params"] = dataclasses.asdict(self.geometry_params)
        return json.loads(json.dumps(values))


def dataset_features(config: DemoGenerationConfig) -> dict[str, dict]:
    """LeRobot feature spec of the demonstrations (see the module docstring)."""
    from lerobot_geodiff.geometry import geometric_feature_dim

    features = {
        "observation.pointcloud": {"dtype": "float32", "shape": (config.num_points, 3), "names": None},
        # 1.0 where the cloud point lies on the robot (its own geoms' poses; RobotBody.point_mask).
        "observation.pointcloud_robot_mask": {"dtype": "float32", "shape": (config.num_points,), "names": None},
        "observation.state": {
            "dtype": "float32",
            "shape": (AGENT_POS_DIM,),
            "names": ["ee_x", "ee_y", "ee_z", "gripper"],
        },
        "observation.geometry": {
            "dtype": "float32",
            "shape": (geometric_feature_dim(config.geometry_params.max_clusters),),
            "names": None,
        },
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": ["dx", "dy", "dz", "gripper"]},
        "label.target_position": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "label.goal_position": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    if config.with_image:
        features["observation.image"] = {
            "dtype": "image",
            "shape": (config.image_size, config.image_size, 3),
            "names": ["height", "width", "channels"],
        }
    return features


# ---------------------------------------------------------------------------------------------------
# rollouts


@dataclass
class CandidateRollout:
    """Outcome of one scripted rollout (simulator only)."""

    seed: int
    success: bool
    length: int
    kappa: float
    object_init: list[float]
    goal: list[float]
    episode_return: float

    @property
    def layout(self) -> np.ndarray:
        return np.asarray(self.object_init + self.goal, dtype=np.float64)


def scripted_action(policy, raw_observation: np.ndarray) -> np.ndarray:
    """The scripted policy's (4,) action, clipped to [-1, 1] as the env executes it."""
    with warnings.catch_warnings():
        # Meta-World warns on every call whose raw action exceeds [-1, 1]; clipping is the point.
        warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
        action = policy.get_action(raw_observation)
    return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


def _path_kappa(actions: np.ndarray, start: np.ndarray) -> float:
    """Eq. (7) on the commanded end-effector path of a (T, 4) delta-action sequence."""
    from lerobot_geodiff.physics import delta_actions_to_positions, kappa

    if len(actions) < 3:
        return 0.0
    positions = delta_actions_to_positions(
        torch.from_numpy(actions.astype(np.float64)), torch.from_numpy(start.astype(np.float64))
    )
    return float(kappa(positions))


def rollout_candidate(env: MetaworldPointCloudEnv, policy, seed: int) -> CandidateRollout:
    """Roll the scripted policy out from layout ``seed`` without rendering."""
    raw = env.simulate_reset(seed)
    start = raw[:3].copy()
    object_init = [float(v) for v in raw[4:7]]
    goal = [float(v) for v in env.goal_position()]
    actions, episode_return, success = [], 0.0, False
    while True:
        action = scripted_action(policy, raw)
        raw, reward, terminated, truncated, info = env.simulate_step(action)
        actions.append(action)
        episode_return += reward
        if terminated or truncated:
            success = bool(info["is_success"])
            break
    return CandidateRollout(
        seed=int(seed),
        success=success,
        length=len(actions),
        kappa=_path_kappa(np.stack(actions), start),
        object_init=object_init,
        goal=goal,
        episode_return=float(episode_return),
    )


def select_candidates(
    candidates: Sequence[CandidateRollout], num_keep: int, tie_tolerance: float
) -> tuple[list[int], dict]:
    """Seeds to keep (selection order) and the coverage report (see :mod:`.selection`)."""
    successes = [c for c in candidates if c.success]
    if not successes:
        return [], {}
    layouts = np.stack([c.layout for c in successes])
    quality = np.array([[c.length, c.kappa] for c in successes], dtype=np.float64)
    chosen = greedy_coverage_selection(layouts, quality, num_keep, tie_tolerance)
    report = coverage_report(layouts, chosen, quality[:, 0])
    return [successes[i].seed for i in chosen], report


# ---------------------------------------------------------------------------------------------------
# filesystem helpers


def directory_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def _write_json_atomic(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    os.replace(tmp, path)


def _looks_like_lerobot_dataset(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def load_geodiff_meta(root: str | Path) -> dict:
    """The dataset's ``meta/geodiff.json`` (schema in the module docstring) as a dict.

    Validated by :func:`lerobot_geodiff.dataset_meta.read_geodiff_meta`.

    Raises:
        FileNotFoundError: with a clear message when the dataset has none.
        GeodiffMetaError: invalid JSON or a field against the schema (file and field named).
    """
    return read_geodiff_meta(root)


# ---------------------------------------------------------------------------------------------------
# the generator


@dataclass
class TaskReport:
    task: str
    candidates: int = 0
    successes: int = 0
    kept: int = 0
    frames: int = 0
    bytes_estimate: int = 0
    candidate_rollout_s: float = 0.0
    candidate_steps: int = 0
    record_s: float = 0.0
    skipped: bool = False

    @property
    def expert_success_rate(self) -> float:
        return self.successes / self.candidates if self.candidates else float("nan")

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.record_s if self.record_s > 0 else float("nan")


@dataclass
class GenerationReport:
    output: Path
    tasks: list[TaskReport] = field(default_factory=list)
    total_frames: int = 0
    bytes_on_disk: int = 0
    wall_s: float = 0.0

    def table(self) -> str:
        """Per-task summary: episodes generated, kept, expert success rate, frames, bytes, frames/s."""
        header = (
            f"{'task':<26} {'generated':>9} {'success':>8} {'kept':>5} {'frames':>7} "
            f"{'MB':>7} {'rec fr/s':>8} {'cand st/s':>9}"
        )
        lines = [header, "-" * len(header)]
        for r in self.tasks:
            note = "  (already in output)" if r.skipped else ""
            cand_rate = r.candidate_steps / r.candidate_rollout_s if r.candidate_rollout_s > 0 else float("nan")
            lines.append(
                f"{r.task:<26} {r.candidates:>9} {100 * r.expert_success_rate:>7.0f}% {r.kept:>5} {r.frames:>7} "
                f"{r.bytes_estimate / 1e6:>7.2f} {r.frames_per_s:>8.1f} {cand_rate:>9.0f}{note}"
            )
        per_frame = self.bytes_on_disk / self.total_frames if self.total_frames else float("nan")
        lines.append("-" * len(header))
        lines.append(
            f"dataset {self.output}: {self.total_frames} frames, {self.bytes_on_disk / 1e6:.2f} MB "
            f"({per_frame:.0f} B/frame), wall {self.wall_s:.1f} s"
        )
        return "\n".join(lines)


class MetaworldDemoGenerator:
    """Runs :class:`DemoGenerationConfig` (see the module docstring for the procedure)."""

    def __init__(self, config: DemoGenerationConfig):
        self.config = config
        self.work = config.work_dir
        self.progress_path = self.work / "progress.json"
        self.episodes_dir = self.work / "episodes"
        self.assemble_dir = self.work / "assemble"
        self.previous_dir = self.work / "previous-output"

    # -- directory state -------------------------------------------------------------------------

    def _prepare_directories(self) -> dict:
        """Check the output path, apply resume/overwrite, and return the progress record."""
        config, output, work = self.config, self.config.output, self.work
        if output.exists() and not output.is_dir():
            raise DatasetGenerationError(f"Output {output} exists and is not a directory.")
        if output.parent.exists() and not output.parent.is_dir():
            raise DatasetGenerationError(f"Output parent {output.parent} is not a directory.")
        # A kill between "move old output aside" and "move new output in" left the old one aside.
        if not output.exists() and self.previous_dir.exists():
            os.replace(self.previous_dir, output)
        existing = [p for p in (output, work) if p.exists()]
        if existing and not (config.resume or config.overwrite):
            raise DatasetGenerationError(
                f"{' and '.join(map(str, existing))} already exist(s). Pass --resume to continue or "
                "extend it, or --overwrite to delete and regenerate it. Nothing was deleted."
            )
        if config.overwrite:
            if output.exists() and any(output.iterdir()) and not _looks_like_lerobot_dataset(output):
                raise DatasetGenerationError(
                    f"--overwrite refused: {output} is not empty and is not a LeRobot dataset "
                    "(no meta/info.json). Remove it yourself or choose another --output."
                )
            for path in existing:
                shutil.rmtree(path)
        if config.resume and output.exists() and any(output.iterdir()):
            if not (output / GEODIFF_META_RELPATH).is_file():
                raise DatasetGenerationError(
                    f"--resume: {output} exists but has no {GEODIFF_META_RELPATH}; it was not "
                    "written by this generator. Use --overwrite or another --output."
                )
        try:
            self.episodes_dir.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise DatasetGenerationError(f"Cannot create the working directory {work}: {err}") from err
        if self.assemble_dir.exists():
            shutil.rmtree(self.assemble_dir)  # unfinished assembly of a killed run
        for partial in self.episodes_dir.rglob("*.tmp.npz"):
            partial.unlink()  # unfinished episode file of a killed run

        progress = {"format_version": FORMAT_VERSION, "signature": config.resume_signature(), "tasks": {}}
        if self.progress_path.is_file():
            progress = json.loads(self.progress_path.read_text())
        signature_sources = [progress.get("signature")]
        if (output / GEODIFF_META_RELPATH).is_file():
            signature_sources.append(load_geodiff_meta(output).get("generation_signature"))
        for recorded in signature_sources:
            if recorded is not None and recorded != config.resume_signature():
                differing = {
                    k: (recorded.get(k), v) for k, v in config.resume_signature().items() if recorded.get(k) != v
                }
                raise DatasetGenerationError(
                    f"--resume with settings that differ from the existing run (existing, requested): "
                    f"{differing}. Use the original settings, or --overwrite."
                )
        _write_json_atomic(self.progress_path, progress)
        return progress

    def _tasks_in_output(self) -> dict:
        if (self.config.output / GEODIFF_META_RELPATH).is_file():
            return load_geodiff_meta(self.config.output).get("tasks", {})
        return {}

    def _episode_path(self, task: str, seed: int) -> Path:
        return self.episodes_dir / task / f"seed-{seed:06d}.npz"

    # -- per task --------------------------------------------------------------------------------

    def _roll_out_candidates(self, task: str, env: MetaworldPointCloudEnv, task_progress: dict) -> None:
        config = self.config
        policy = TASK_POLICY_MAPPING[task]()
        seeds = range(config.base_seed, config.base_seed + config.num_candidates)
        env.unwrapped_metaworld  # build the simulator and renderers outside the timed loop
        started = time.perf_counter()
        candidates = []
        for seed in tqdm(seeds, desc=f"{task}: candidates", unit="ep", leave=False, disable=not config.show_progress):
            candidates.append(rollout_candidate(env, policy, seed))
        task_progress["candidate_rollout_s"] = time.perf_counter() - started
        task_progress["candidates"] = [dataclasses.asdict(c) for c in candidates]
        kept_seeds, coverage = select_candidates(candidates, config.episodes_per_task, config.tie_tolerance)
        task_progress["kept_seeds"] = sorted(kept_seeds)
        task_progress["selection_order"] = kept_seeds
        task_progress["coverage"] = coverage
        successes = sum(c.success for c in candidates)
        if successes < config.episodes_per_task:
            logger.warning(
                "%s: only %d of %d scripted rollouts succeeded; keeping %d instead of %d.",
                task, successes, len(candidates), successes, config.episodes_per_task,
            )

    def _record_episode(self, task: str, env: MetaworldPointCloudEnv, candidate: dict) -> tuple[int, float]:
        """Replay one kept seed with observations and save its frames; returns (frames, seconds)."""
        from lerobot_geodiff.geometry import geometric_feature_vector

        config, seed = self.config, candidate["seed"]
        started = time.perf_counter()
        policy = TASK_POLICY_MAPPING[task]()
        observation, _ = env.reset(seed=seed)
        goal = env.goal_position().astype(np.float32)
        columns: dict[str, list] = {key: [] for key in dataset_features(config)}
        while True:
            raw = env.raw_observation
            action = scripted_action(policy, raw)
            cloud = observation["pointcloud"]
            ee_xyz = observation["agent_pos"][:3]
            columns["observation.pointcloud"].append(cloud)
            columns["observation.pointcloud_robot_mask"].append(observation["pointcloud_robot_mask"])
            columns["observation.state"].append(observation["agent_pos"])
            columns["observation.geometry"].append(
                geometric_feature_vector(cloud[:, :3], ee_xyz, config.geometry_params).vector
            )
            if config.with_image:
                columns["observation.image"].append(observation["pixels"])
            columns["action"].append(action)
            columns["label.target_position"].append(raw[4:7].astype(np.float32))
            columns["label.goal_position"].append(goal)
            observation, reward, terminated, truncated, info = env.step(action)
            columns["next.reward"].append(np.array([reward], dtype=np.float32))
            columns["next.success"].append(np.array([info["is_success"]], dtype=bool))
            columns["next.done"].append(np.array([terminated or truncated], dtype=bool))
            if terminated or truncated:
                break
        frames = len(columns["action"])
        if frames != candidate["length"] or bool(info["is_success"]) != candidate["success"]:
            raise RuntimeError(
                f"{task} seed {seed}: the recorded replay ({frames} steps, success={info['is_success']}) "
                f"differs from its candidate rollout ({candidate['length']} steps, "
                f"success={candidate['success']}); the simulation is not deterministic."
            )
        path = self._episode_path(task, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.stem + ".tmp.npz")
        np.savez(partial, **{key: np.stack(values) for key, values in columns.items()})
        os.replace(partial, path)  # atomic: an episode file is complete or absent
        return frames, time.perf_counter() - started

    def _run_task(self, task: str, progress: dict, report: TaskReport) -> None:
        config = self.config
        task_progress = progress["tasks"].setdefault(task, {})
        env = MetaworldPointCloudEnv(task, **config.env_kwargs())
        try:
            if "kept_seeds" not in task_progress:
                self._roll_out_candidates(task, env, task_progress)
                _write_json_atomic(self.progress_path, progress)
            candidates = {c["seed"]: c for c in task_progress["candidates"]}
            report.candidates = len(candidates)
            report.successes = sum(c["success"] for c in candidates.values())
            report.candidate_rollout_s = task_progress["candidate_rollout_s"]
            report.candidate_steps = sum(c["length"] for c in candidates.values())
            recorded = task_progress.setdefault("recorded", {})
            pending = [seed for seed in task_progress["kept_seeds"] if not self._episode_path(task, seed).is_file()]
            bar = tqdm(
                total=len(task_progress["kept_seeds"]),
                initial=len(task_progress["kept_seeds"]) - len(pending),
                desc=f"{task}: recording",
                unit="ep",
                leave=False,
                disable=not config.show_progress,
            )
            for seed in pending:
                frames, seconds = self._record_episode(task, env, candidates[seed])
                recorded[str(seed)] = {"frames": frames, "seconds": seconds}
                _write_json_atomic(self.progress_path, progress)
                bar.update()
            bar.close()
            # the env's table estimate, for the policy's geometry (GeometryParams.table_z)
            if env.table_height is None:
                env.reset(seed=config.base_seed)
            task_progress["table_z"] = env.table_height
            _write_json_atomic(self.progress_path, progress)
        finally:
            env.close()
        report.kept = len(task_progress["kept_seeds"])
        report.frames = sum(r["frames"] for r in recorded.values())
        report.record_s = sum(r["seconds"] for r in recorded.values())

    # -- aggregation -----------------------------------------------------------------------------

    def _task_meta(self, task: str, task_progress: dict) -> dict:
        candidates = task_progress["candidates"]
        successes = [c for c in candidates if c["success"]]
        kept = set(task_progress["kept_seeds"])
        recorded = task_progress.get("recorded", {})
        return {
            "description": task_description(task),
            "table_z": task_progress.get("table_z"),
            "candidates": len(candidates),
            "successes": len(successes),
            "expert_success_rate": len(successes) / len(candidates) if candidates else None,
            "kept": len(kept),
            "kept_seeds": sorted(kept),
            "selection_order": task_progress["selection_order"],
            "failed_seeds": [c["seed"] for c in candidates if not c["success"]],
            "mean_length_successes": float(np.mean([c["length"] for c in successes])) if successes else None,
            "mean_length_kept": float(np.mean([c["length"] for c in successes if c["seed"] in kept]))
            if kept
            else None,
            "kappa_median_kept": float(np.median([c["kappa"] for c in successes if c["seed"] in kept]))
            if kept
            else None,
            "coverage": task_progress["coverage"],
            "frames": sum(r["frames"] for r in recorded.values()),
            "candidate_rollout_s": task_progress["candidate_rollout_s"],
            "record_s": sum(r["seconds"] for r in recorded.values()),
        }

    def _assemble(self, progress: dict, new_tasks: list[str]) -> None:
        """Write the LeRobotDataset (existing output + new episodes) and swap it in atomically."""
        from lerobot.datasets import LeRobotDataset

        from lerobot_geodiff.physics import physics_stats_from_dataset

        config, output = self.config, self.config.output
        previous_meta = load_geodiff_meta(output) if (output / GEODIFF_META_RELPATH).is_file() else None
        if previous_meta is not None:
            # Extend a copy: the original stays intact until the final rename.
            shutil.copytree(output, self.assemble_dir)
            dataset = LeRobotDataset.resume(config.repo_id, root=self.assemble_dir)
        else:
            dataset = LeRobotDataset.create(
                repo_id=config.repo_id,
                fps=METAWORLD_FPS,
                features=dataset_features(config),
                root=self.assemble_dir,
                robot_type="sawyer",
                use_videos=False,
            )
        episodes_meta = list(previous_meta["episodes"]) if previous_meta else []
        tasks_meta = dict(previous_meta["tasks"]) if previous_meta else {}
        feature_keys = [key for key in dataset_features(config)]
        total = sum(len(progress["tasks"][task]["kept_seeds"]) for task in new_tasks)
        bar = tqdm(total=total, desc="writing LeRobotDataset", unit="ep", leave=False, disable=not config.show_progress)
        for task in new_tasks:
            task_progress = progress["tasks"][task]
            candidates = {c["seed"]: c for c in task_progress["candidates"]}
            description = task_description(task)
            for seed in task_progress["kept_seeds"]:
                with np.load(self._episode_path(task, seed)) as episode:
                    columns = {key: episode[key] for key in feature_keys}
                for t in range(len(columns["action"])):
                    dataset.add_frame({**{key: columns[key][t] for key in feature_keys}, "task": description})
                dataset.save_episode()
                candidate = candidates[seed]
                episodes_meta.append(
                    {
                        "episode_index": len(episodes_meta),
                        "task": task,
                        "seed": seed,
                        "length": candidate["length"],
                        "object_init": candidate["object_init"],
                        "goal": candidate["goal"],
                    }
                )
                bar.update()
            tasks_meta[task] = self._task_meta(task, task_progress)
        bar.close()
        dataset.finalize()
        if not episodes_meta:
            raise DatasetGenerationError("No successful scripted rollout to write: the dataset would be empty.")

        dataset = LeRobotDataset(config.repo_id, root=self.assemble_dir)
        if len(episodes_meta) != dataset.meta.total_episodes:
            raise RuntimeError(
                f"episode bookkeeping out of sync: {len(episodes_meta)} recorded vs "
                f"{dataset.meta.total_episodes} in the dataset"
            )
        physics = physics_stats_from_dataset(
            dataset,
            action_space="ee_delta",
            scale=METAWORLD_ACTION_SCALE,
            horizon=config.sigma_s_horizon,
            target_key="label.target_position",
        )
        total_frames = dataset.meta.total_frames
        bytes_on_disk = directory_bytes(self.assemble_dir)
        bytes_per_frame = bytes_on_disk / total_frames if total_frames else 0.0
        for task_meta in tasks_meta.values():
            task_meta["bytes_estimate"] = int(round(task_meta["frames"] * bytes_per_frame))
        meta = {
            "format_version": FORMAT_VERSION,
            "generator": __name__,
            "generation_signature": config.resume_signature(),
            "env": {"type": "metaworld_pc", **config.env_kwargs()},
            "num_points": config.num_points,
            "camera": config.camera_names,
            "fps": METAWORLD_FPS,
            "action_space": "ee_delta",
            "action_scale": METAWORLD_ACTION_SCALE,
            "sigma_s": physics["sigma_s"],
            "d_max": physics["d_max"],
            "physics": physics,
            "geometry_params": dataclasses.asdict(config.geometry_params),
            "selection": {
                "rule": SELECTION_RULE,
                "candidate_factor": config.candidate_factor,
                "tie_tolerance": config.tie_tolerance,
                "max_steps": config.max_steps,
            },
            "seeds": {
                "base_seed": config.base_seed,
                "candidate_seed_range": [config.base_seed, config.base_seed + config.num_candidates],
                "note": "same range for every task; evaluate on seeds outside it "
                "(lerobot-eval --seed=S uses S..S+n_episodes-1; its default S=1000)",
            },
            "tasks": tasks_meta,
            "episodes": episodes_meta,
            "dataset": {
                "total_episodes": dataset.meta.total_episodes,
                "total_frames": total_frames,
                "bytes_on_disk": bytes_on_disk,
                "bytes_per_frame": bytes_per_frame,
            },
        }
        _write_json_atomic(self.assemble_dir / GEODIFF_META_RELPATH, meta)
        # Swap in: old output aside, new one in, old one deleted (recovered at start if killed between).
        if output.exists():
            os.replace(output, self.previous_dir)
        output.parent.mkdir(parents=True, exist_ok=True)
        os.replace(self.assemble_dir, output)
        if self.previous_dir.exists():
            shutil.rmtree(self.previous_dir)

    # -- entry point -----------------------------------------------------------------------------

    def run(self) -> GenerationReport:
        started = time.perf_counter()
        config = self.config
        progress = self._prepare_directories()
        already_in_output = self._tasks_in_output()
        report = GenerationReport(output=config.output)
        new_tasks = []
        for task in tqdm(config.tasks, desc="tasks", unit="task", disable=not config.show_progress):
            task_report = TaskReport(task=task)
            report.tasks.append(task_report)
            if task in already_in_output:
                done = already_in_output[task]
                task_report.skipped = True
                task_report.candidates, task_report.successes = done["candidates"], done["successes"]
                task_report.kept, task_report.frames = done["kept"], done["frames"]
                task_report.bytes_estimate, task_report.record_s = done["bytes_estimate"], done["record_s"]
                task_report.candidate_rollout_s = done["candidate_rollout_s"]
                continue
            self._run_task(task, progress, task_report)
            new_tasks.append(task)
        if new_tasks:
            self._assemble(progress, new_tasks)
            if not config.keep_work_dir:
                shutil.rmtree(self.work)
        elif self.work.exists() and not config.keep_work_dir:
            shutil.rmtree(self.work)
        meta = load_geodiff_meta(config.output)
        for task_report in report.tasks:
            task_report.bytes_estimate = meta["tasks"][task_report.task]["bytes_estimate"]
        report.total_frames = meta["dataset"]["total_frames"]
        report.bytes_on_disk = directory_bytes(config.output)
        report.wall_s = time.perf_counter() - started
        return report


def generate_metaworld_dataset(config: DemoGenerationConfig) -> GenerationReport:
    """Generate (or resume) the dataset described by ``config``; see the module docstring."""
    return MetaworldDemoGenerator(config).run()


def push_dataset_to_hub(root: str | Path, repo_id: str, private: bool = False, tags: Sequence[str] = ()) -> None:
    """Upload a generated dataset with LeRobot's own ``LeRobotDataset.push_to_hub`` (card included)."""
    from lerobot.datasets import LeRobotDataset

    if repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise ValueError(f"--repo-id must look like ORG/NAME to push to the Hub, got {repo_id!r}")
    dataset = LeRobotDataset(repo_id, root=root)
    dataset.push_to_hub(
        tags=["lerobot", "geodiff", "metaworld", "point-cloud", *tags],
        private=private,
    )


__all__ = [
    "DemoGenerationConfig",
    "DatasetGenerationError",
    "GenerationReport",
    "generate_metaworld_dataset",
    "load_geodiff_meta",
    "push_dataset_to_hub",
    "dataset_features",
    "rollout_candidate",
    "select_candidates",
]
