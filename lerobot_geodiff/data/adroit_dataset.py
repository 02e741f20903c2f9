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
:data:`lerobot_geodiff.envs.adroit_pc.TASK_DESCRIPTIONS`. fps = 100 / ``action_repeat``.

Demos a policy can imitate (issue 44)
-------------------------------------
Plain MPPI demos replay open loop but not under small action noise, and part of each action
comes from the planner's internal plan, which no observation shows. Four levers, each a field of
:class:`AdroitSettings` (a flag of ``make_adroit_dataset.py``), all off by default (then the
demos are today's bit for bit and the generation signature is unchanged):

- ``--action_repeat=2``: each recorded action held for 2 env steps, planned at that period; the
  eval env must repeat alike (``--env.action_repeat=2``, checked against
  ``meta/geodiff.json["env"]["action_repeat"]`` by
  :func:`lerobot_geodiff.envs.adroit_pc.check_env_action_repeat`).
- ``--mppi.gap_cost=W``: an MPPI cost on the commanded-target / joint gap
  (:attr:`~lerobot_geodiff.data.adroit_expert.MPPIConfig.gap_cost`).
- ``--dart_noise=S``: DART, executed = planner action + N(0, S^2), label = the clean action
  (the candidate file also holds ``executed_actions``; the determinism check replays those).
- ``--require_noise_robust=S``: a success qualifies only if k of m open-loop replays with
  N(0, S^2) action noise succeed (``--noise_robust_successes`` k = 3, ``--noise_robust_replays``
  m = 5).

``benchmarks/bench_adroit.py --robustness DATASET`` measures a dataset's demos under noise.

Work directory, resume, overwrite, assembly: :class:`lerobot_geodiff.data.generator.DemoGenerator`
(this module provides its Adroit hooks): ``<output>.geodiff-work/`` holds ``progress.json``, the
saved candidates and per-episode ``.npz`` files written atomically; ``resume`` continues, an
existing output without ``resume``/``overwrite`` is an error.

meta/geodiff.json
-----------------
The Meta-World schema (:mod:`lerobot_geodiff.data.metaworld_demos`) with these Adroit values::

    generator        "lerobot_geodiff.data.adroit_dataset"
    env              {"type": "adroit_pc", "task": task, <AdroitPointCloudEnv kwargs>; "action_repeat"
                     only when > 1}
    fps              100 / action_repeat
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
    expert           {"type": "mppi", "config": MPPIConfig, "costs": cost class attributes,
                      "action_repeat", "dart_noise"}
    selection        {"rule", "candidate_factor", "tie_tolerance", "max_steps" (env steps), "require_success",
                      "require_head_strike", "expert_retries", "noise_robust" (with require_noise_robust:
                      {"noise_std", "replays", "successes", "extra_steps", "rule"})}
    seeds            {"base_seed", "candidate_seed_range", "expert_seed_rule", "note"}
    tasks            {task: {"description", "candidates", "successes", "first_try_successes",
                      "expert_success_rate", "first_try_success_rate", "attempts", "kept",
                      "kept_seeds", "kept_failures", "failed_seeds", "mean_length_kept",
                      "head_strikes" (hammer), "noise_robust_passed" (require_noise_robust),
                      "mppi_s_per_step", "frames", "bytes_estimate",
                      "candidate_rollout_s", "record_s", "coverage", "selection_order"}}
    episodes         [{"episode_index", "task", "seed", "length", "success", "first_success_step",
                       "layout", "expert_seed", "hammer_strike"?, "noise_robust"? ({"noise_std",
                       "replays", "successes", "first_success_steps", "passed"})}]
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

from lerobot_geodiff.data import adroit_expert
from lerobot_geodiff.data.adroit_expert import (
    REPLAY_EXTRA_STEPS,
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
    check_action_repeat,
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

    Demos a policy can imitate (issue 44; the defaults reproduce the plain MPPI demos bit for
    bit, and a lever at its default leaves the generation signature unchanged):

    Attributes:
        action_repeat: env steps each recorded action is held for (1; DP3's VRL3 expert: 2). The
            planner decides at that period (its horizon counts decisions), frame t+1 is k env
            steps after frame t, the dataset's fps is 100 / k (k must divide 100) and
            ``meta/geodiff.json["env"]["action_repeat"]`` records k: evaluate with
            ``lerobot-eval --env.action_repeat=k``. ``max_steps`` still counts env steps (100 Hz),
            so an episode has at most ``max_steps // k`` frames (the same 2 s).
        dart_noise: DART noise std (normalized action units; 0 = off): while recording, the
            simulator gets the planner's action plus N(0, dart_noise^2) noise (clipped), the
            recorded label is the clean action, so demos show the planner's recoveries from
            perturbed states. Observations are those of the perturbed run.
        require_noise_robust: None (off) or an action-noise std sigma: a successful attempt
            qualifies only if its executed actions (the recorded ones unless ``dart_noise``),
            replayed open loop on its layout with
            N(0, sigma^2) noise added to each action (then the last action held for
            ``adroit_expert.REPLAY_EXTRA_STEPS`` more decisions), succeed on at least
            ``noise_robust_successes`` (k) of ``noise_robust_replays`` (m) replays
            (:func:`~lerobot_geodiff.data.adroit_expert.replay_robustness`, replay i seeded
            ``[layout seed, i, round(1e6 sigma)]``). A failing attempt is retried like a failure
            (``expert_retries``); selection keeps only qualifying candidates under
            ``require_success``.
        noise_robust_replays: m, noisy replays per attempt (5).
        noise_robust_successes: k, successes needed of the m (3, a majority).
    """

    repo_id: str = "local/adroit_pc_{task}"
    max_steps: int = ADROIT_MAX_EPISODE_STEPS
    expert_retries: int = 2
    mppi: MPPIConfig = field(default_factory=MPPIConfig)
    camera_names: str = "fixed"
    geometry_preset: str | None = None
    require_success: bool = True
    require_head_strike: bool = True
    action_repeat: int = 1
    dart_noise: float = 0.0
    require_noise_robust: float | None = None
    noise_robust_replays: int = 5
    noise_robust_successes: int = 3

    # The issue-44 levers: in the generation signature only when not at these defaults.
    LEVER_DEFAULTS: ClassVar[dict[str, Any]] = {
        "action_repeat": 1, "dart_noise": 0.0, "require_noise_robust": None,
    }

    def _check_adroit(self) -> None:
        """The checks of :class:`AdroitSettings`' own fields (after ``repo_id`` is formatted)."""
        self._check_common()
        self.action_repeat = check_action_repeat(self.action_repeat)
        if ADROIT_FPS % self.action_repeat:
            raise ValueError(f"action_repeat must divide {ADROIT_FPS} (the dataset's fps is {ADROIT_FPS} / "
                             f"action_repeat), got {self.action_repeat}")
        if self.max_steps // self.action_repeat < 2:
            raise ValueError(f"max_steps ({self.max_steps} env steps) // action_repeat ({self.action_repeat}) "
                             "must leave >= 2 decisions")
        if not np.isfinite(self.dart_noise) or self.dart_noise < 0:
            raise ValueError(f"dart_noise must be a finite number >= 0 (0 = off), got {self.dart_noise}")
        if self.require_noise_robust is not None and (
            not np.isfinite(self.require_noise_robust) or self.require_noise_robust < 0
        ):
            raise ValueError(f"require_noise_robust must be None or a noise std >= 0, got {self.require_noise_robust}")
        if self.noise_robust_replays < 1 or not 1 <= self.noise_robust_successes <= self.noise_robust_replays:
            raise ValueError(
                f"noise_robust_successes (k={self.noise_robust_successes}) must be in 1..noise_robust_replays "
                f"(m={self.noise_robust_replays}), m >= 1"
            )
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

    def env_kwargs(self) -> dict[str, Any]:
        kwargs = super().env_kwargs()
        if self.action_repeat != 1:  # only when on: older datasets' env meta stays the same
            kwargs["action_repeat"] = self.action_repeat
        return kwargs

    def resume_signature(self) -> dict[str, Any]:
        values = super().resume_signature()
        # Thread count does not change results (each rollout is sequential): not part of the signature.
        values["mppi"] = self.mppi.signature()
        values["expert"] = "mppi" if self.expert is None else "custom"
        for name, default in self.LEVER_DEFAULTS.items():
            if getattr(self, name) != default:
                values[name] = getattr(self, name)
        if self.require_noise_robust is not None:
            values["noise_robust"] = {"replays": self.noise_robust_replays, "successes": self.noise_robust_successes,
                                      "extra_steps": REPLAY_EXTRA_STEPS}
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
    require_head_strike: bool = True, require_noise_robust: bool = False,
) -> tuple[list[int], dict]:
    """Seeds to keep (selection order) and the coverage report (rule: :data:`SELECTION_RULE`).

    ``candidates`` are progress.json records (keys seed, success, first_success_step, length,
    kappa, final_progress, layout, hammer_strike, noise_robust). ``require_noise_robust``: a
    success counts only if its record's ``noise_robust["passed"]``.
    """

    def eligible(c: dict) -> bool:
        if not c["success"]:
            return False
        if require_noise_robust and not c.get("noise_robust", {}).get("passed", False):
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

    def __init__(self, config: AdroitDemoConfig):
        super().__init__(config)
        self.FPS = ADROIT_FPS // config.action_repeat  # one frame per decision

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
        for key in ("hammer_strike", "noise_robust"):
            if key in record:
                entry[key] = record[key]
        return entry

    def _env_meta(self, tasks: list[str]) -> dict[str, Any]:
        (task,) = tasks
        return {"type": self.ENV_TYPE, "task": task, **self.config.env_kwargs()}

    def _selection_meta(self) -> dict[str, Any]:
        config = self.config
        meta = {**super()._selection_meta(), "require_success": config.require_success,
                "require_head_strike": config.require_head_strike, "expert_retries": config.expert_retries}
        if config.require_noise_robust is not None:
            meta["noise_robust"] = {
                "noise_std": config.require_noise_robust, "replays": config.noise_robust_replays,
                "successes": config.noise_robust_successes, "extra_steps": REPLAY_EXTRA_STEPS,
                "rule": "a success qualifies if its actions, replayed open loop on its layout with N(0, noise_std^2) "
                        "added to each, succeed on >= successes of replays noisy replays",
            }
        return meta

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
                "action_repeat": config.action_repeat,
                "dart_noise": config.dart_noise,
                "cost_weights": {
                    k: v for k, v in vars(cost_cls).items() if not k.startswith("_") and isinstance(v, (int, float))
                },
            },
        }

    def _candidate_path(self, task: str, seed: int) -> Path:
        return self.episodes_dir / task / "candidates" / f"seed-{seed:06d}.npz"

    def _expert(self, env: AdroitPointCloudEnv, seed: int, attempt: int) -> ExpertEpisode:
        config = self.config
        if config.expert is not None:
            return config.expert(env, seed, attempt)
        return run_expert_episode(
            env, seed, config.mppi, expert_seed=seed + RETRY_SEED_STRIDE * attempt,
            max_steps=config.max_steps // config.action_repeat, action_repeat=config.action_repeat,
            dart_noise=config.dart_noise,
        )

    def _noise_robustness(self, env: AdroitPointCloudEnv, episode: ExpertEpisode) -> dict[str, Any]:
        """The robustness filter's verdict on one successful attempt (``require_noise_robust``)."""
        config = self.config
        # The executed actions (the labels unless DART noise was injected): at noise 0 they
        # reproduce the attempt's own states, so the filter measures the recorded run's margin.
        report = adroit_expert.replay_robustness(
            env, episode.seed, episode.executed, config.require_noise_robust, config.noise_robust_replays,
            action_repeat=config.action_repeat,
        )
        report["passed"] = report["successes"] >= config.noise_robust_successes
        return report

    def _run_candidate(self, task: str, env: AdroitPointCloudEnv, seed: int, fk) -> dict:
        config = self.config
        attempts: list[ExpertEpisode] = []
        robust: dict[int, dict] = {}  # attempt index -> robustness report (successes only)
        for attempt in range(1 + config.expert_retries):
            episode = self._expert(env, seed, attempt)
            attempts.append(episode)
            if episode.success and (
                task != "hammer" or not config.require_head_strike
                or episode.extra.get("hammer_strike", {}).get("head_strike", False)
            ):
                if config.require_noise_robust is None:
                    break
                robust[attempt] = self._noise_robustness(env, episode)
                if robust[attempt]["passed"]:
                    break
        # Without the filter every attempt ranks as robust: the plain ranking, as before.
        best_index = max(range(len(attempts)), key=lambda i: (
            config.require_noise_robust is None or robust.get(i, {}).get("passed", False), attempts[i].ranking_key()))
        best = attempts[best_index]
        env.reset(seed=seed)
        layout, names = layout_vector(env)
        path = self._candidate_path(task, seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.stem + ".tmp.npz")
        arrays = {
            "actions": best.actions,
            "states": best.states,
            "successes": best.successes,
            "progress": best.progress,
            "rewards": best.extra.get("rewards", np.zeros(best.num_steps, dtype=np.float32)),
        }
        if best.executed_actions is not None:  # DART: what the simulator got (the labels are clean)
            arrays["executed_actions"] = best.executed_actions
        np.savez(partial, **arrays)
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
        if best_index in robust:
            record["noise_robust"] = robust[best_index]
        if config.require_noise_robust is not None:
            record["noise_robust_attempts"] = [robust[i]["successes"] if i in robust else None
                                               for i in range(len(attempts))]
        return record

    def _record_episode(self, task: str, env: AdroitPointCloudEnv, candidate: dict) -> tuple[int, float]:
        """Render the kept candidate's frames from its saved states and save them; (frames, seconds)."""
        config, seed = self.config, candidate["seed"]
        started = time.perf_counter()
        with np.load(self._candidate_path(task, seed)) as saved:
            actions, states = saved["actions"], saved["states"]
            successes, rewards = saved["successes"], saved["rewards"]
            executed = saved.get("executed_actions", actions)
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
                # Determinism check: the saved next state is what the executed action produces
                # (held for action_repeat env steps).
                mujoco.mj_setState(env.model, scratch, states[t], STATE_SPEC)
                scratch.ctrl[:] = simulator.act_mean + np.clip(executed[t], -1.0, 1.0) * simulator.act_rng
                mujoco.mj_step(env.model, scratch, nstep=simulator.frame_skip * config.action_repeat)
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
            config.require_head_strike, require_noise_robust=config.require_noise_robust is not None,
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
        if self.config.require_noise_robust is not None:
            meta["noise_robust_passed"] = sum(bool(r.get("noise_robust", {}).get("passed")) for r in successes)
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
