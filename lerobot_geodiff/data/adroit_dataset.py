"""Adroit (Door / Hammer / Pen) MPPI expert demonstrations with point clouds, as LeRobotDataset v3.

Paper Sec. IV / Table I: Adroit demos come from VRL3 agents, 10 kept out of 5 x 10 generated per
task. Here the expert is MPPI with the simulator as its model (:mod:`lerobot_geodiff.data.adroit_expert`;
nothing can be downloaded). For one task this module

1. runs the expert from ``candidate_factor * N`` layout seeds (``base_seed + i``), simulator only
   (no rendering); a failed attempt is retried with a reseeded planner (``expert_retries`` times,
   planner seed ``seed + 100003 * attempt``) and the best attempt is the candidate. Every finished
   candidate is saved at once (actions + the full MuJoCo state before every action), so a killed
   run loses at most the candidate in progress;
2. keeps N of them (:func:`select_demos`): with ``require_success`` (default) only successes --
   for Hammer only successes whose nail travel is credited to the hammer head
   (:func:`~lerobot_geodiff.data.adroit_expert.hammer_strike_report`, ``require_head_strike``) --
   chosen to cover the spread of initial layouts like the Meta-World generator
   (:mod:`lerobot_geodiff.data.selection`: farthest-point in layout space, near-ties broken by
   earlier success, then lower kappa); without it, the best failures (highest final progress)
   fill up to N;
3. records the kept episodes in :class:`~lerobot_geodiff.envs.adroit_pc.AdroitPointCloudEnv` (the env
   ``lerobot-eval --env.type=adroit_pc`` evaluates) by restoring each saved state
   (``mj_setState``) and rendering its observation, so frame t holds the observation the expert
   chose action t from, exactly (no open-loop replay). Each restored step is also re-simulated and
   compared with the next saved state (a determinism check).

Different tasks have different action sizes (28 / 26 / 24), so every task is its own dataset.
:class:`AdroitDatasetsConfig` (what ``datasets_scripts/make_adroit_dataset.py`` parses) describes
several, one :class:`AdroitDemoConfig` each, and :func:`generate_adroit_datasets` builds them:
``<output>/<task>`` with repo id ``repo_id.format(task=task)``.

Features
--------
``observation.pointcloud`` float32 (P, 3) world-frame metres; ``observation.state`` float32
(3 + A,) palm xyz (site ``S_grasp``) then the A actuated joint positions (names in the feature);
``observation.geometry`` float32 (D,) = ``geometric_feature_vector(cloud, palm_xyz,
adroit_geometry_params(preset)).vector`` (eq. 2; presets documented there); optional
``observation.image`` uint8 (84, 84, 3) (dtype "image"); ``action`` float32 (A,) the executed (low-pass filtered) normalized joint-target
action in [-1, 1] (names = actuator names); ``label.target_position`` float32 (3,) door handle /
nail head / pen goal position from the simulator (diagnostics only); ``next.reward`` float32 (1,)
gymnasium-robotics' dense reward; ``next.success`` bool (1,); ``next.done`` bool (1,); task text =
:data:`lerobot_geodiff.envs.adroit_pc.TASK_DESCRIPTIONS`. fps = 100.

Work directory, resume, overwrite, assembly: :class:`lerobot_geodiff.data.generator.DemoGenerator`
(this module provides its Adroit hooks): ``<output>.geodiff-work/`` holds ``progress.json``, the
saved candidates and per-episode ``.npz`` files written atomically; ``resume`` continues, an
existing output without ``resume``/``overwrite`` is an error.

meta/geodiff.json
-----------------
The Meta-World schema (:mod:`lerobot_geodiff.data.metaworld_demos`) with these Adroit values::

    generator        "lerobot_geodiff.data.adroit_dataset"
    env              {"type": "adroit_pc", "task": task, <AdroitPointCloudEnv kwargs>}
    fps              100
    action_space     "joint" (normalized joint targets; positions by forward kinematics)
    action_scale     null
    kinematics       {"module", "class", "task", "site": "S_grasp", "action_to_joint_target"}
    sigma_s, d_max   eq. 8 / eq. 9 constants, the Meta-World rule (physics_stats_from_paths):
                     sigma_s = per-episode median kappa (eq. 7) of the kept demos' palm paths, the
                     palm path being the FK of the executed actions (what the policy's candidates
                     are scored on); d_max = max over kept demos of ||palm_0 - target_0||,
                     D_MAX_FLOOR below it
    physics          physics_stats_from_dataset's output (sigma_s_episode, sigma_s_window
                     (diagnostics), horizon, d_max, d_max_source, n_episodes)
    geometry_params  dataclasses.asdict(GeometryParams) used for observation.geometry
    state_names      names of observation.state entries
    expert           {"type": "mppi", "config": MPPIConfig, "costs": cost class attributes}
    selection        {"rule", "candidate_factor", "tie_tolerance", "max_steps", "require_success",
                      "require_head_strike", "expert_retries"}
    seeds            {"base_seed", "candidate_seed_range", "expert_seed_rule", "note"}
    tasks            {task: {"description", "candidates", "successes", "first_try_successes",
                      "expert_success_rate", "first_try_success_rate", "attempts", "kept",
                      "kept_seeds", "kept_failures", "failed_seeds", "mean_length_kept",
                      "head_strikes" (hammer), "mppi_s_per_step", "frames", "bytes_estimate",
                      "candidate_rollout_s", "record_s", "coverage", "selection_order"}}
    episodes         [{"episode_index", "task", "seed", "length", "success", "first_success_step",
                       "layout", "expert_seed", "hammer_strike"?}]
    dataset          {"total_episodes", "total_frames", "bytes_on_disk", "bytes_per_frame"}
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import mujoco
import numpy as np
import torch
from tqdm.auto import tqdm

from lerobot_geodiff.data.adroit_expert import (
    STATE_SPEC,
    TASK_COSTS,
    ExpertEpisode,
    MPPIConfig,
    run_expert_episode,
)
from lerobot_geodiff.data import generator
from lerobot_geodiff.data.generator import DemoConfig, DemoGenerator, GenerationReport, load_geodiff_meta
from lerobot_geodiff.data.selection import coverage_report, greedy_coverage_selection
from lerobot_geodiff.dataset_meta import write_json_atomic
from lerobot_geodiff.envs.adroit_pc import (
    ADROIT_FPS,
    ADROIT_MAX_EPISODE_STEPS,
    PALM_SITE,
    TASKS,
    AdroitPointCloudEnv,
    normalize_task_name,
    resolve_task_groups,
    task_description,
)
from lerobot_geodiff.features import LABEL_TARGET_POSITION
from lerobot_geodiff.physics import path_kappa

logger = logging.getLogger(__name__)

# d_max (eq. 9) floor, m: Pen's palm barely moves (only the wrist is actuated) and sits ~1 cm from
# the pen's goal position, which would make G (eq. 9) swing by 1 per centimetre.
D_MAX_FLOOR = 0.05
RETRY_SEED_STRIDE = 100003
SELECTION_RULE = (
    "successes only (hammer: and head strike) when require_success; greedy farthest-point (k-center) "
    "selection in layout space (door: frame xyz; hammer: nail-board xyz; pen: goal axis), near-ties "
    "(within tie_tolerance) broken by earlier first success, then lower kappa (eq. 7, FK palm path); "
    "without require_success the best failures (highest final progress) fill up to N"
)

# A test or a caller may replace the MPPI expert: (env, layout seed, attempt) -> ExpertEpisode.
ExpertFn = Callable[[AdroitPointCloudEnv, int, int], ExpertEpisode]


GEOMETRY_PRESETS = ("policy", "table")


def adroit_geometry_params(preset: str = "table"):
    """GeometryParams for Adroit clouds (``observation.geometry``; the policy must cluster alike).

    Two presets, both with eps 0.05 m / min_samples 3 (the 512-point FPS clouds have median
    nearest-neighbour spacing 0.9 cm (pen), 1.2 cm (hammer), 2.2 cm (door), so eps must clearly
    exceed 2.2 cm), ee_exclusion_radius 0.10 m (Adroit's palm point ``S_grasp`` is 9-11 cm from
    the fingertips; Meta-World's 0.07 leaves finger fragments as "objects") and the held rule off
    (the state has joint angles, no gripper opening):

    - ``"table"`` (default): target region = the Adroit table top (|x|, |y| < 0.45 m, z < 0.45 m),
      max_target_radius 0.15 m (the hammer is 33 cm long), grasp_offset 0 (``S_grasp`` already is
      the grasp point, as ``GeodiffModel.goal_point_offset`` has it for joint actions). c_target
      is a cluster on every expert frame and lies within 3 cm of the door handle / hammer / pen on
      78 / 89 / 33 % of them (``benchmarks/bench_adroit.py``; the pen and the held hammer often
      fall inside the exclusion sphere).
    - ``"policy"`` (the default before 2026-12-23, when GeodiffConfig could express only eps /
      min_samples / ee_exclusion_radius / max_clusters): every other field at
      ``GeometryParams()``'s, whose target region is Meta-World's hand workspace (y in
      [0.35, 0.95]), which no Adroit object is in: c_target is always the grasp-point fallback
      (target_valid = 0), on the object on 12 / 37 / 14 % of frames, and the K other centroids
      carry the scene.

    A policy repeats the dataset's values (``GeodiffConfig.geometry_overrides`` names the fields;
    the harness passes them). Fields this version of :class:`GeometryParams` does not have are
    skipped (logged).
    """
    from lerobot_geodiff.geometry import GeometryParams

    if preset not in GEOMETRY_PRESETS:
        raise ValueError(f"geometry preset must be one of {GEOMETRY_PRESETS}, got {preset!r}")
    # Adroit's state holds joint angles, no gripper opening: the held rule is off.
    wanted: dict[str, Any] = {
        "eps": 0.05, "min_samples": 3, "ee_exclusion_radius": 0.10, "max_clusters": 4, "gripper_state_index": None,
    }
    if preset == "table":
        wanted.update(
            max_target_radius=0.15,
            target_region_low=(-0.45, -0.45, 0.0),
            target_region_high=(0.45, 0.45, 0.45),
            grasp_offset=(0.0, 0.0, 0.0),
        )
    known = {f.name for f in dataclasses.fields(GeometryParams)}
    skipped = sorted(set(wanted) - known)
    if skipped:
        logger.info("adroit_geometry_params: GeometryParams has no %s; using its defaults there", skipped)
    return GeometryParams(**{k: v for k, v in wanted.items() if k in known})


# ---------------------------------------------------------------------------------------------------
# configuration


@dataclass(kw_only=True)
class AdroitSettings(DemoConfig):
    """The Adroit settings of one task's dataset, less the task (shared fields: :class:`DemoConfig`).

    :class:`AdroitDemoConfig` (one task, what the generator runs) and :class:`AdroitDatasetsConfig`
    (several tasks, what ``datasets_scripts/make_adroit_dataset.py`` parses) both extend it, so a
    setting is declared once.

    Attributes:
        repo_id: ``{task}`` is replaced by the task.
        max_steps: episode cap (gymnasium-robotics: 200); an episode ends at its first success.
        expert_retries: extra reseeded planner attempts for a failed candidate (>= 0).
        mppi: the planner's settings (``--mppi.num_samples=32``; checks: :class:`MPPIConfig`).
        geometry_params: for observation.geometry (None: ``adroit_geometry_params(geometry_preset)``).
        geometry_preset: ``"table"`` or ``"policy"`` (see :func:`adroit_geometry_params`); None =
            ``"table"``. Only for ``geometry_params=None``: passing both is an error.
        require_success: keep successes only (may keep fewer than N); False: fill with the best
            failures (lets tiny test budgets produce a dataset).
        require_head_strike: hammer successes must be head strikes to count (hammer only).
    """

    repo_id: str = "local/adroit_pc_{task}"
    max_steps: int = ADROIT_MAX_EPISODE_STEPS
    expert_retries: int = 2
    mppi: MPPIConfig = field(default_factory=MPPIConfig)
    camera_names: str = "fixed"
    geometry_preset: str | None = None
    require_success: bool = True
    require_head_strike: bool = True

    def _check_adroit(self) -> None:
        """The checks of :class:`AdroitSettings`' own fields (after ``repo_id`` is formatted)."""
        self._check_common()
        if self.expert_retries < 0:
            raise ValueError(f"expert_retries must be >= 0, got {self.expert_retries}")
        if self.geometry_preset is not None and self.geometry_preset not in GEOMETRY_PRESETS:
            raise ValueError(f"geometry_preset must be one of {GEOMETRY_PRESETS}, got {self.geometry_preset!r}")
        if self.geometry_preset is not None and self.geometry_params is not None:
            raise ValueError(
                f"Pass geometry_params or geometry_preset, not both (geometry_preset={self.geometry_preset!r} "
                "only chooses the GeometryParams when geometry_params is None)."
            )


@dataclass(kw_only=True)
class AdroitDemoConfig(AdroitSettings):
    """One Adroit task's dataset (see the module docstring and :class:`AdroitSettings`).

    Attributes:
        task: ``door`` / ``hammer`` / ``pen``.
        expert: replaces the MPPI expert (tests; Python only, not a command-line flag); not part
            of the resume signature.
    """

    task: str
    expert: ExpertFn | None = None

    RESUME_SENSITIVE: ClassVar[tuple[str, ...]] = DemoConfig.RESUME_SENSITIVE + (
        "task", "expert_retries", "require_success", "require_head_strike",
    )

    def __post_init__(self):
        self.task = normalize_task_name(self.task)
        self.repo_id = self.repo_id.format(task=self.task)
        self._check_adroit()
        if self.geometry_params is None:
            self.geometry_params = adroit_geometry_params(self.geometry_preset or "table")

    @property
    def tasks(self) -> list[str]:
        return [self.task]

    def resume_signature(self) -> dict[str, Any]:
        values = super().resume_signature()
        # Thread count does not change results (each rollout is sequential): not part of the signature.
        values["mppi"] = {k: v for k, v in dataclasses.asdict(self.mppi).items() if k != "nthread"}
        values["expert"] = "mppi" if self.expert is None else "custom"
        return json.loads(json.dumps(values))


@dataclass(kw_only=True)
class AdroitDatasetsConfig(AdroitSettings):
    """Several Adroit tasks, one dataset each (action sizes differ): what
    ``datasets_scripts/make_adroit_dataset.py`` parses (``--tasks=door,hammer,pen``).

    Every field but ``tasks`` is :class:`AdroitSettings`' and applies to each task, except:

    Attributes:
        tasks: Adroit tasks (``door``, ``hammer``, ``pen``, gymnasium-robotics ids, or ``all``),
            a list or a comma-separated string; a list of task names after ``__post_init__``.
        output: parent directory: task ``T`` is written to ``output/T``.
        repo_id: needs a ``{task}`` placeholder when there are several tasks.

    ``__post_init__`` builds (and so checks) every task's :class:`AdroitDemoConfig`:
    :attr:`task_configs`.
    """

    tasks: list[str] | str
    task_configs: list[AdroitDemoConfig] = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        names = self.tasks.split(",") if isinstance(self.tasks, str) else list(self.tasks)
        names = [name for name in names if name.strip()]
        if not names:
            raise ValueError("No task given: tasks must name at least one of door, hammer, pen (or all).")
        self.tasks = [task for group in resolve_task_groups(",".join(names)).values() for task in group]
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"Duplicate task in {self.tasks}")
        if len(self.tasks) > 1 and "{task}" not in self.repo_id:
            raise ValueError(f"repo_id {self.repo_id!r} needs a '{{task}}' placeholder for several tasks")
        self._check_common()
        settings = {f.name: getattr(self, f.name) for f in dataclasses.fields(AdroitSettings) if f.name != "output"}
        self.task_configs = [AdroitDemoConfig(task=task, output=self.output / task, **settings) for task in self.tasks]


def dataset_features(config: AdroitDemoConfig, model: mujoco.MjModel) -> dict[str, dict]:
    """LeRobot feature spec of one task's demonstrations (module docstring)."""
    action_dim = TASKS[config.task].action_dim
    actuator_names = [model.actuator(i).name for i in range(action_dim)]
    features = generator.observation_features(config, 3 + action_dim, state_names(model, action_dim))
    image = features.pop("observation.image", None)
    features.update({
        "action": {"dtype": "float32", "shape": (action_dim,), "names": actuator_names},
        LABEL_TARGET_POSITION: {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        **generator.outcome_features(),
    })
    if image is not None:
        features["observation.image"] = image
    return features


def state_names(model: mujoco.MjModel, action_dim: int) -> list[str]:
    """``observation.state`` names: palm xyz, then the actuated joints."""
    joints = [model.joint(int(model.actuator_trnid[i, 0])).name for i in range(action_dim)]
    return ["palm_x", "palm_y", "palm_z", *joints]


def layout_vector(env: AdroitPointCloudEnv) -> tuple[np.ndarray, tuple[str, ...]]:
    """(3,) what the seed randomised (after ``reset``): door frame xyz, nail board xyz, or the
    pen goal's axis (unit vector), and its names (for the coverage selection)."""
    model, data = env.model, env.data
    if env.task == "door":
        return model.body_pos[model.body("frame").id].copy(), ("frame_x", "frame_y", "frame_z")
    if env.task == "hammer":
        return model.body_pos[model.body("nail_board").id].copy(), ("board_x", "board_y", "board_z")
    axis = data.site_xpos[model.site("target_top").id] - data.site_xpos[model.site("target_bottom").id]
    return axis / np.linalg.norm(axis), ("goal_axis_x", "goal_axis_y", "goal_axis_z")


def fk_palm_path(task: str, actions: np.ndarray, fk=None) -> np.ndarray:
    """(T, A) normalized actions -> (T, 3) commanded palm path (:class:`AdroitForwardKinematics`)."""
    from lerobot_geodiff.adroit_kinematics import AdroitForwardKinematics

    fk = fk or AdroitForwardKinematics(task)
    with torch.no_grad():
        return fk.positions(torch.from_numpy(np.asarray(actions, dtype=np.float64))).numpy()


# ---------------------------------------------------------------------------------------------------
# selection


def select_demos(
    candidates: Sequence[dict], num_keep: int, tie_tolerance: float, require_success: bool, task: str,
    require_head_strike: bool = True,
) -> tuple[list[int], dict]:
    """Seeds to keep (selection order) and the coverage report (rule: :data:`SELECTION_RULE`).

    ``candidates`` are progress.json records (keys seed, success, first_success_step, length,
    kappa, final_progress, layout, hammer_strike).
    """

    def eligible(c: dict) -> bool:
        if not c["success"]:
            return False
        if task == "hammer" and require_head_strike:
            return bool(c.get("hammer_strike", {}).get("head_strike", False))
        return True

    good = [c for c in candidates if eligible(c)]
    chosen: list[int] = []
    report: dict = {}
    if good:
        layouts = np.array([c["layout"] for c in good], dtype=np.float64)
        quality = np.array([[c["first_success_step"], c["kappa"]] for c in good], dtype=np.float64)
        picks = greedy_coverage_selection(layouts, quality, num_keep, tie_tolerance)
        names = tuple(good[0].get("layout_names", [f"layout_{i}" for i in range(layouts.shape[1])]))
        report = coverage_report(layouts, picks, quality[:, 0], names=names)
        chosen = [good[i]["seed"] for i in picks]
    if not require_success and len(chosen) < num_keep:
        rest = [c for c in candidates if c["seed"] not in set(chosen)]
        rest.sort(key=lambda c: (-c["final_progress"], c["length"]))
        chosen += [c["seed"] for c in rest[: num_keep - len(chosen)]]
    return chosen, report


# ---------------------------------------------------------------------------------------------------
# the generator


class AdroitDemoGenerator(DemoGenerator):
    """Runs an :class:`AdroitDemoConfig`: Adroit's hooks of :class:`DemoGenerator`."""

    config: AdroitDemoConfig
    ENV_CLASS = AdroitPointCloudEnv
    FPS = ADROIT_FPS
    ROBOT_TYPE = "adroit_hand"
    ENV_TYPE = "adroit_pc"
    ACTION_SPACE = "joint"
    ACTION_SCALE = None
    SELECTION_RULE = SELECTION_RULE

    def _features(self, task: str) -> dict[str, dict]:
        from lerobot_geodiff.adroit_kinematics import AdroitForwardKinematics

        return dataset_features(self.config, AdroitForwardKinematics(task).model)

    def _task_description(self, task: str) -> str:
        return task_description(task)

    def _physics_kwargs(self, task: str) -> dict[str, Any]:
        # Palm paths: the FK of the executed actions (what the policy's candidates are scored on).
        return {"action_space": "joint", "kinematics_task": task, "d_max_floor": D_MAX_FLOOR,
                "d_max_fallback": D_MAX_FLOOR}

    def _hub_tags(self) -> list[str]:
        return adroit_hub_tags(self.config.task)

    def _empty_dataset_message(self, progress: dict, tasks: list[str]) -> str:
        (task,) = tasks
        candidates = progress["tasks"][task]["candidates"]
        return (
            f"{task}: no candidate qualifies ({sum(r['success'] for r in candidates)} successes of "
            f"{len(candidates)}); the dataset would be empty. Raise candidate_factor or "
            "expert_retries, or pass require_success=false (--require_success=false)."
        )

    def _episode_meta(self, task: str, record: dict) -> dict:
        entry = {
            "success": record["success"],
            "first_success_step": record["first_success_step"] if record["success"] else None,
            "layout": record["layout"],
            "expert_seed": record["expert_seed"],
        }
        if "hammer_strike" in record:
            entry["hammer_strike"] = record["hammer_strike"]
        return entry

    def _env_meta(self, tasks: list[str]) -> dict[str, Any]:
        (task,) = tasks
        return {"type": self.ENV_TYPE, "task": task, **self.config.env_kwargs()}

    def _selection_meta(self) -> dict[str, Any]:
        config = self.config
        return {**super()._selection_meta(), "require_success": config.require_success,
                "require_head_strike": config.require_head_strike, "expert_retries": config.expert_retries}

    def _seeds_meta(self) -> dict[str, Any]:
        return {**super()._seeds_meta(),
                "expert_seed_rule": f"planner seed = layout seed + {RETRY_SEED_STRIDE} * attempt"}

    def _suite_meta(self, tasks: list[str]) -> dict[str, Any]:
        (task,) = tasks
        config = self.config
        cost_cls = TASK_COSTS[task]
        return {
            "kinematics": {
                "module": "lerobot_geodiff.adroit_kinematics",
                "class": "AdroitForwardKinematics",
                "task": task,
                "site": PALM_SITE,
                "action_to_joint_target": "clamp(act_mean + clip(a, -1, 1) * act_rng, jnt_range) (actuator ctrlrange)",
            },
            "state_names": self._features(task)["observation.state"]["names"],
            "expert": {
                "type": "mppi",
                "module": "lerobot_geodiff.data.adroit_expert",
                "config": dataclasses.asdict(config.mppi) if config.expert is None else "custom expert",
                "cost": cost_cls.__name__,
                "cost_weights": {
                    k: v for k, v in vars(cost_cls).items() if not k.startswith("_") and isinstance(v, (int, float))
                },
            },
        }

    def _candidate_path(self, task: str, seed: int) -> Path:
        return self.episodes_dir / task / "candidates" / f"seed-{seed:06d}.npz"

    def _expert(self, env: AdroitPointCloudEnv, seed: int, attempt: int) -> ExpertEpisode:
        if self.config.expert is not None:
            return self.config.expert(env, seed, attempt)
        return run_expert_episode(
            env, seed, self.config.mppi, expert_seed=seed + RETRY_SEED_STRIDE * attempt, max_steps=self.config.max_steps
        )

    def _run_candidate(self, task: str, env: AdroitPointCloudEnv, seed: int, fk) -> dict:
        config = self.config
        attempts: list[ExpertEpisode] = []
        for attempt in range(1 + config.expert_retries):
            episode = self._expert(env, seed, attempt)
            attempts.append(episode)
            if episode.success and (
                task != "hammer" or not config.require_head_strike
                or episode.extra.get("hammer_strike", {}).get("head_strike", False)
            ):
                break
        best = max(attempts, key=lambda e: e.ranking_key())
        env.reset(seed=seed)
        layout, names = layout_vector(env)
        path = self._candidate_path(task, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.stem + ".tmp.npz")
        np.savez(
            partial,
            actions=best.actions,
            states=best.states,
            successes=best.successes,
            progress=best.progress,
            rewards=best.extra.get("rewards", np.zeros(best.num_steps, dtype=np.float32)),
        )
        os.replace(partial, path)  # atomic: a candidate file is complete or absent
        record = {
            "seed": int(seed),
            "success": bool(best.success),
            "first_try_success": bool(attempts[0].success),
            "attempts": len(attempts),
            "expert_seed": int(best.expert_seed),
            "length": best.num_steps,
            "first_success_step": int(best.first_success_step) if best.success else best.num_steps,
            "final_progress": float(best.progress[-1]) if best.num_steps else 0.0,
            "kappa": path_kappa(fk_palm_path(task, best.actions, fk)),
            "layout": [float(v) for v in layout],
            "layout_names": list(names),
            "wall_s": float(sum(e.wall_time_s for e in attempts)),
            "steps_planned": int(sum(e.num_steps for e in attempts)),
        }
        if "hammer_strike" in best.extra:
            record["hammer_strike"] = best.extra["hammer_strike"]
        return record

    def _record_episode(self, task: str, env: AdroitPointCloudEnv, candidate: dict) -> tuple[int, float]:
        """Render the kept candidate's frames from its saved states and save them; (frames, seconds)."""
        config, seed = self.config, candidate["seed"]
        started = time.perf_counter()
        with np.load(self._candidate_path(task, seed)) as saved:
            actions, states = saved["actions"], saved["states"]
            successes, rewards = saved["successes"], saved["rewards"]
        env.reset(seed=seed)  # the layout lives in the model
        depth_step = self._depth_step(env)
        features = dataset_features(config, env.model)
        columns: dict[str, list] = {key: [] for key in features}
        simulator = env.unwrapped_adroit
        scratch = mujoco.MjData(env.model)
        next_state = np.empty(mujoco.mj_stateSize(env.model, STATE_SPEC))
        worst_drift = 0.0
        for t in range(len(actions)):
            env.set_physics_state(states[t])
            generator.append_observation(columns, env.observation(), config.geometry_params, depth_step)
            columns["action"].append(actions[t])
            columns[LABEL_TARGET_POSITION].append(env.target_position().astype(np.float32))
            generator.append_outcome(columns, rewards[t], successes[t], t == len(actions) - 1)
            if t + 1 < len(actions):
                # Determinism check: the saved next state is what this action produces.
                mujoco.mj_setState(env.model, scratch, states[t], STATE_SPEC)
                scratch.ctrl[:] = simulator.act_mean + np.clip(actions[t], -1.0, 1.0) * simulator.act_rng
                mujoco.mj_step(env.model, scratch, nstep=simulator.frame_skip)
                mujoco.mj_getState(env.model, scratch, next_state, STATE_SPEC)
                worst_drift = max(worst_drift, float(np.abs(next_state[1:] - states[t + 1][1:]).max()))
        if worst_drift > 1e-6:
            raise RuntimeError(
                f"{task} seed {seed}: re-simulating a saved step differs from the next saved state by "
                f"{worst_drift:.3g}; the simulation is not deterministic here."
            )
        self._save_episode(task, seed, columns)
        return len(actions), time.perf_counter() - started

    def _collect_candidates(self, task: str, env: AdroitPointCloudEnv, task_progress: dict) -> None:
        """Run the expert from every candidate seed (each finished candidate is saved at once, so a
        kill loses at most the one in progress), then select."""
        from lerobot_geodiff.adroit_kinematics import AdroitForwardKinematics

        config = self.config
        records = task_progress.setdefault("candidates", [])
        fk = AdroitForwardKinematics(task, model=env.model)
        done = {r["seed"] for r in records}
        seeds = [config.base_seed + i for i in range(config.num_candidates)]
        bar = tqdm(
            total=len(seeds), initial=len(done), desc=f"{task}: MPPI expert", unit="ep",
            leave=False, disable=not config.show_progress,
        )
        for seed in seeds:
            if seed in done:
                continue
            records.append(self._run_candidate(task, env, seed, fk))
            write_json_atomic(self.progress_path, self._progress)
            bar.update()
            bar.set_postfix(success=f"{sum(r['success'] for r in records)}/{len(records)}")
        bar.close()
        kept, coverage = select_demos(
            records, config.episodes_per_task, config.tie_tolerance, config.require_success, task,
            config.require_head_strike,
        )
        task_progress.update(kept_seeds=kept, selection_order=kept, coverage=coverage,
                             candidate_rollout_s=float(sum(r["wall_s"] for r in records)))

    def _candidate_steps(self, task_progress: dict) -> int:
        return int(sum(r["steps_planned"] for r in task_progress["candidates"]))

    def _task_meta(self, task: str, task_progress: dict) -> dict:
        records = task_progress["candidates"]
        successes = [r for r in records if r["success"]]
        kept = task_progress["kept_seeds"]
        by_seed = {r["seed"]: r for r in records}
        recorded = task_progress.get("recorded", {})
        steps = sum(r["steps_planned"] for r in records)
        meta = {
            "description": task_description(task),
            "candidates": len(records),
            "successes": len(successes),
            "first_try_successes": sum(r["first_try_success"] for r in records),
            "expert_success_rate": len(successes) / len(records) if records else None,
            "first_try_success_rate": sum(r["first_try_success"] for r in records) / len(records) if records else None,
            "attempts": sum(r["attempts"] for r in records),
            "kept": len(kept),
            "kept_seeds": sorted(kept),
            "kept_failures": sorted(s for s in kept if not by_seed[s]["success"]),
            "selection_order": task_progress["selection_order"],
            "failed_seeds": [r["seed"] for r in records if not r["success"]],
            "mean_length_kept": float(np.mean([by_seed[s]["length"] for s in kept])) if kept else None,
            "mppi_s_per_step": sum(r["wall_s"] for r in records) / steps if steps else None,
            "coverage": task_progress["coverage"],
            "frames": sum(r["frames"] for r in recorded.values()),
            "candidate_rollout_s": float(sum(r["wall_s"] for r in records)),
            "record_s": sum(r["seconds"] for r in recorded.values()),
        }
        if task == "hammer":
            meta["head_strikes"] = sum(bool(r.get("hammer_strike", {}).get("head_strike")) for r in successes)
        return meta


def generate_adroit_dataset(config: AdroitDemoConfig) -> GenerationReport:
    """Generate (or resume) one Adroit task's dataset; see the module docstring."""
    return AdroitDemoGenerator(config).run()


def generate_adroit_datasets(config: AdroitDatasetsConfig) -> list[GenerationReport]:
    """One dataset per task of ``config`` at ``<output>/<task>`` (action sizes differ), repo id
    ``repo_id.format(task=...)``, each uploaded when ``push_to_hub``."""
    return [generate_adroit_dataset(task_config) for task_config in config.task_configs]


def adroit_hub_tags(task: str) -> list[str]:
    """The Hub tags of one Adroit task's dataset (after ``lerobot``, ``geodiff``)."""
    return ["adroit", f"adroit-{task}", "point-cloud"]


def push_adroit_dataset_to_hub(root: str | Path, repo_id: str, private: bool = False, tags: Sequence[str] = ()) -> None:
    """Upload a generated dataset with LeRobot's ``LeRobotDataset.push_to_hub`` (dataset card included)."""
    meta = load_geodiff_meta(root)
    generator.push_to_hub(root, repo_id, [*adroit_hub_tags(meta["env"]["task"]), *tags], private=private)


__all__ = [
    "AdroitDatasetsConfig",
    "AdroitDemoConfig",
    "AdroitSettings",
    "AdroitDemoGenerator",
    "D_MAX_FLOOR",
    "GEOMETRY_PRESETS",
    "adroit_geometry_params",
    "adroit_hub_tags",
    "dataset_features",
    "generate_adroit_dataset",
    "generate_adroit_datasets",
    "push_adroit_dataset_to_hub",
    "select_demos",
]
