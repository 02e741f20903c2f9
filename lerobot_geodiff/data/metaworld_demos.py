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
and the task text, LeRobot's Meta-World description (``lerobot/sim/integrations/metaworld_config.json``).
fps = 80 (Meta-World's control rate, LeRobot's MetaworldEnv.fps).

Layout seeds
------------
Candidate ``i`` of every task uses layout seed ``base_seed + i`` (``reset(seed=...)`` of the env,
see :mod:`lerobot_geodiff.envs.metaworld_pc`), i.e. seeds ``[base_seed, base_seed + 5N)``; the kept
seeds are recorded per task and per episode. ``lerobot-eval --seed=S --eval.n_episodes=E`` uses
seeds ``S .. S+E-1`` for every task: with the default ``base_seed=0`` and LeRobot's default
``--seed=1000``, evaluation layouts are held out as long as 5N <= 1000.

Work directory, ``resume``, ``overwrite``
-----------------------------------------
As every generator: :mod:`lerobot_geodiff.data.generator` (atomic episode files and progress in
``<output>.geodiff-work/``, atomic swap-in of the assembled dataset).

meta/geodiff.json
-----------------
Written and read through :mod:`lerobot_geodiff.dataset_meta` (:func:`load_geodiff_meta`). Keys
(all lengths in metres)::

    format_version       2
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
                         (the one rule of both suites: physics_stats_from_paths)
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
import logging
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from tqdm.auto import tqdm

from lerobot_geodiff.data import generator
from lerobot_geodiff.data.generator import (  # noqa: F401 - the first two re-exported (lerobot_geodiff.data)
    DatasetGenerationError,
    load_geodiff_meta,
    DemoConfig,
    DemoGenerator,
    GenerationReport,
)
from lerobot_geodiff.data.selection import SELECTION_RULE, coverage_report, greedy_coverage_selection
from lerobot_geodiff.envs.metaworld_pc import (
    ACTION_DIM,
    AGENT_POS_DIM,
    METAWORLD_ACTION_SCALE,
    METAWORLD_FPS,
    METAWORLD_MAX_PATH_LENGTH,
    OBSTACLE_KINDS,
    TASK_POLICY_MAPPING,
    MetaworldPointCloudEnv,
    resolve_task_groups,
    task_description,
)
from lerobot_geodiff.features import LABEL_TARGET_POSITION
from lerobot_geodiff.geometry import GeometryParams

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------------------
# configuration


@dataclass(kw_only=True)
class DemoGenerationConfig(DemoConfig):
    """What to generate and where (see the module docstring; shared fields: :class:`DemoConfig`).

    Attributes:
        tasks: Meta-World task names (``pick-place-v3``) or difficulty groups (``easy``, ...), a
            list or a comma-separated string (``--tasks=pick-place-v3,push-v3`` or
            ``--tasks='[pick-place-v3,push-v3]'``); a list after ``__post_init__``.
        max_steps: episode cap (Meta-World's horizon is 500); rollouts stop at success.
        geometry_params: ``GeometryParams()`` when None.
        distractor: None, or an obstacle kind ("post", "bar"): record the demos with that box as
            a distractor (``envs.metaworld_pc``, "Distractors": rendered in the cloud, never
            touched, placed at random near the path per layout seed). The expert, its rollouts and
            the kept seeds are the same as without; only the clouds and ``observation.geometry``
            show the box.
        distractor_prob: the share of layouts (resets) that have the distractor, in [0, 1].
    """

    tasks: list[str] | str
    repo_id: str = "local/metaworld_pc"
    max_steps: int = METAWORLD_MAX_PATH_LENGTH
    camera_names: str = "corner2"
    distractor: str | None = None
    distractor_prob: float = 0.5

    RESUME_SENSITIVE: ClassVar[tuple[str, ...]] = DemoConfig.RESUME_SENSITIVE + (
        "geometry_params", "distractor", "distractor_prob")

    def __post_init__(self):
        self._check_common()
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
        if self.geometry_params is None:
            self.geometry_params = GeometryParams()
        if self.distractor is not None and self.distractor not in OBSTACLE_KINDS:
            raise ValueError(f"distractor must be one of {', '.join(OBSTACLE_KINDS)} (or null), got {self.distractor!r}")
        if not 0.0 <= self.distractor_prob <= 1.0:
            raise ValueError(f"distractor_prob must be in [0, 1], got {self.distractor_prob!r}")

    def env_kwargs(self) -> dict[str, Any]:
        kwargs = super().env_kwargs()
        if self.distractor is not None:
            kwargs.update(obstacle=self.distractor, obstacle_ghost=True, obstacle_placement="random",
                          obstacle_prob=self.distractor_prob)
        return kwargs

    def resume_signature(self) -> dict[str, Any]:
        values = super().resume_signature()
        if self.distractor is None:  # the signature of datasets recorded before the option
            values.pop("distractor", None), values.pop("distractor_prob", None)
        return values


def dataset_features(config: DemoGenerationConfig) -> dict[str, dict]:
    """LeRobot feature spec of the demonstrations (see the module docstring)."""
    features = generator.observation_features(config, AGENT_POS_DIM, ["ee_x", "ee_y", "ee_z", "gripper"])
    image = features.pop("observation.image", None)
    features.update({
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": ["dx", "dy", "dz", "gripper"]},
        LABEL_TARGET_POSITION: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "label.goal_position": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        **generator.outcome_features(),
    })
    if image is not None:
        features["observation.image"] = image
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
    from lerobot_geodiff.physics import delta_actions_to_positions, path_kappa

    positions = delta_actions_to_positions(
        torch.from_numpy(actions.astype(np.float64)), torch.from_numpy(start.astype(np.float64))
    )
    return path_kappa(positions.numpy())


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
# the generator


class MetaworldDemoGenerator(DemoGenerator):
    """Runs :class:`DemoGenerationConfig`: Meta-World's hooks of :class:`DemoGenerator`."""

    config: DemoGenerationConfig
    ENV_CLASS = MetaworldPointCloudEnv
    FPS = METAWORLD_FPS
    ROBOT_TYPE = "sawyer"
    ENV_TYPE = "metaworld_pc"
    ACTION_SPACE = "ee_delta"
    ACTION_SCALE = METAWORLD_ACTION_SCALE
    SELECTION_RULE = SELECTION_RULE
    HUB_TAGS = ("metaworld", "point-cloud")

    def _features(self, task: str) -> dict[str, dict]:
        return dataset_features(self.config)

    def _task_description(self, task: str) -> str:
        return task_description(task)

    def _physics_kwargs(self, task: str) -> dict[str, Any]:
        return {"action_space": "ee_delta", "scale": METAWORLD_ACTION_SCALE}

    def _empty_dataset_message(self, progress: dict, tasks: list[str]) -> str:
        return "No successful scripted rollout to write: the dataset would be empty."

    def _episode_meta(self, task: str, candidate: dict) -> dict:
        return {"object_init": candidate["object_init"], "goal": candidate["goal"]}

    # -- per task --------------------------------------------------------------------------------

    def _collect_candidates(self, task: str, env: MetaworldPointCloudEnv, task_progress: dict) -> None:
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
        config, seed = self.config, candidate["seed"]
        started = time.perf_counter()
        policy = TASK_POLICY_MAPPING[task]()
        observation, _ = env.reset(seed=seed)
        goal = env.goal_position().astype(np.float32)
        depth_step = self._depth_step(env)
        columns: dict[str, list] = {key: [] for key in dataset_features(config)}
        while True:
            raw = env.raw_observation
            action = scripted_action(policy, raw)
            generator.append_observation(columns, observation, config.geometry_params, depth_step)
            columns["action"].append(action)
            columns[LABEL_TARGET_POSITION].append(raw[4:7].astype(np.float32))
            columns["label.goal_position"].append(goal)
            observation, reward, terminated, truncated, info = env.step(action)
            generator.append_outcome(columns, reward, info["is_success"], terminated or truncated)
            if terminated or truncated:
                break
        frames = len(columns["action"])
        if frames != candidate["length"] or bool(info["is_success"]) != candidate["success"]:
            raise RuntimeError(
                f"{task} seed {seed}: the recorded replay ({frames} steps, success={info['is_success']}) "
                f"differs from its candidate rollout ({candidate['length']} steps, "
                f"success={candidate['success']}); the simulation is not deterministic."
            )
        self._save_episode(task, seed, columns)
        return frames, time.perf_counter() - started

    def _after_recording(self, task: str, env: MetaworldPointCloudEnv, task_progress: dict) -> None:
        # the env's table estimate, for the policy's geometry (GeometryParams.table_z)
        if env.table_height is None:
            env.reset(seed=self.config.base_seed)
        task_progress["table_z"] = env.table_height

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


def generate_metaworld_dataset(config: DemoGenerationConfig) -> GenerationReport:
    """Generate (or resume) the dataset described by ``config``; see the module docstring."""
    return MetaworldDemoGenerator(config).run()


def push_dataset_to_hub(root: str | Path, repo_id: str, private: bool = False, tags: Sequence[str] = ()) -> None:
    """Upload a generated dataset with LeRobot's own ``LeRobotDataset.push_to_hub`` (card included)."""
    generator.push_to_hub(root, repo_id, [*MetaworldDemoGenerator.HUB_TAGS, *tags], private=private)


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
