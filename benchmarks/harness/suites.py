"""Benchmark suites: what differs between Meta-World and Adroit tasks in the harness.

A benchmark task name picks its suite: Meta-World v3 names (``pick-place-v3``) or ``adroit-door``,
``adroit-hammer``, ``adroit-pen`` (Adroit tasks carry the prefix so tables stay unambiguous). Per
suite the harness needs four things, and only these:

- the demo generator (``datasets_scripts/make_metaworld_dataset.py`` with scripted experts, or
  ``make_adroit_dataset.py`` with the MPPI expert) and its arguments;
- the LeRobot env type the evaluation builds (``metaworld_pc`` / ``adroit_pc``, both registered by
  the plugin import) and the name of the task inside the env and the dataset's ``meta/geodiff.json``;
- the episode cap (Meta-World 500 steps, gymnasium-robotics' Adroit 200);
- the geodiff-policy fields the dataset dictates: Adroit actions are joint targets, so GeoDiff
  scores and trains through forward kinematics (``action_space=joint``, ``kinematics_task``), and
  its ``observation.geometry`` was clustered with Adroit parameters
  (``data.adroit_dataset.adroit_geometry_params``) that the policy must repeat
  (``dataset_config._check_geometry_params`` refuses a mismatch).

Everything else (methods, seeds, protocol, metrics, report) is shared.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from benchmarks.harness.methods import REPO_ROOT

ADROIT_PREFIX = "adroit-"


@dataclass(frozen=True)
class Suite:
    """Per-benchmark facts (see the module docstring).

    Attributes:
        name: ``metaworld`` or ``adroit`` (keys of ``Profile.dataset_args``).
        label: column name in the overall table (the paper's Table II columns).
        env_type: LeRobot ``EnvConfig`` type used for evaluation.
        dataset_script: the demo generator CLI.
        max_episode_length: the benchmark's own horizon; episodes and demos are capped to it.
        output_is_parent: the generator writes task ``T`` to ``--output/T`` (Adroit) instead of
            ``--output`` itself (Meta-World).
        task_prefix: what the benchmark task name adds to the env's task name.
        gripper_opening: the state carries a gripper opening, so the target rule's closed-gripper
            branches apply and ``geometry.TARGET_RULE_VERSION`` is in its dataset names
            (``runner.dataset_name``) and generation signatures.
    """

    name: str
    label: str
    env_type: str
    dataset_script: Path
    max_episode_length: int
    output_is_parent: bool
    task_prefix: str = ""
    gripper_opening: bool = False

    def env_task(self, task: str) -> str:
        """The task's name inside the env and ``meta/geodiff.json`` (``adroit-door`` -> ``door``)."""
        return task.removeprefix(self.task_prefix)

    def dataset_root(self, directory: Path, task: str) -> Path:
        return directory / self.env_task(task) if self.output_is_parent else directory

    def dataset_command(self, task: str, directory: Path, repo_id: str, *, demos: int, candidate_factor: int,
                        max_steps: int, num_points: int, extra: dict[str, Any], geometry_obs: str = "cloud",
                        goal_observable: bool = False) -> list[str]:
        """The generator's command line: ``--field=value`` of the generator's config dataclass
        (:mod:`lerobot_geodiff.data.cli`). ``extra`` adds fields by name (dotted for nested ones,
        e.g. ``{"mppi.num_samples": 8, "require_success": False}``); the fields set from the
        arguments here cannot be repeated in it (ValueError). ``geometry_obs="depth"``: the same
        demos as depth frames + calibration, no RGB image; ``goal_observable``: with the goal position
        ``observation.goal`` (``--goal_observable=true``)."""
        from lerobot_geodiff.data.cli import config_args

        values = {"tasks": self.env_task(task), "episodes_per_task": demos, "candidate_factor": candidate_factor,
                  "max_steps": min(max_steps, self.max_episode_length), "num_points": num_points,
                  "output": directory, "repo_id": repo_id, "show_progress": False}
        if geometry_obs == "cloud":
            values["with_image"] = True
        else:
            values["geometry_obs"] = geometry_obs
        if goal_observable:
            values["goal_observable"] = True
        clash = sorted(set(values) & set(extra))
        if clash:
            raise ValueError(f"dataset_args of {self.name} set {clash}, which the profile's own fields "
                             "(demos, candidate_factor, demo_max_steps, num_points) or the harness decide")
        return [sys.executable, str(self.dataset_script), *config_args({**values, **extra})]

    def geodiff_overrides(self, meta: dict[str, Any]) -> dict[str, Any]:
        """``--policy.*`` values a geodiff-type policy needs for this suite's dataset.

        Only fields that differ from ``GeodiffConfig``'s defaults are returned, so Meta-World runs
        (whose datasets use the default clustering) keep their command lines and cache keys.
        """
        from lerobot_geodiff.configuration_geodiff import GeodiffConfig

        overrides: dict[str, Any] = {}
        if meta.get("action_space") == "joint":
            overrides["action_space"] = "joint"
            overrides["kinematics_task"] = (meta.get("kinematics") or {}).get("task") or meta["env"]["task"]
        overrides.update(GeodiffConfig().geometry_overrides(meta.get("geometry_params") or {}))
        return overrides


METAWORLD = Suite(
    name="metaworld",
    label="Meta-World",
    env_type="metaworld_pc",
    dataset_script=REPO_ROOT / "datasets_scripts" / "make_metaworld_dataset.py",
    max_episode_length=500,
    output_is_parent=False,
    gripper_opening=True,
)
ADROIT = Suite(
    name="adroit",
    label="Adroit",
    env_type="adroit_pc",
    dataset_script=REPO_ROOT / "datasets_scripts" / "make_adroit_dataset.py",
    max_episode_length=200,
    output_is_parent=True,
    task_prefix=ADROIT_PREFIX,
)
SUITES = {s.name: s for s in (METAWORLD, ADROIT)}


def suite_for_task(task: str) -> Suite:
    """The suite of a benchmark task name; unknown Adroit names are refused here, unknown
    Meta-World names by the generator (which knows Meta-World's task list)."""
    from lerobot_geodiff.envs.adroit_pc import ALL_TASKS as ADROIT_TASKS  # the env's own task list

    if task.startswith(ADROIT_PREFIX):
        if ADROIT.env_task(task) not in ADROIT_TASKS:
            raise ValueError(f"unknown Adroit task {task!r}; known: {', '.join(ADROIT_PREFIX + t for t in ADROIT_TASKS)}")
        return ADROIT
    if task in ADROIT_TASKS:
        raise ValueError(f"Adroit tasks are named {ADROIT_PREFIX}{task} in the benchmark (got {task!r})")
    return METAWORLD


def check_tasks(tasks) -> None:
    """ValueError naming every unknown benchmark task (before any stage runs)."""
    from lerobot_geodiff.envs.metaworld_pc import normalize_task_name

    problems = []
    for task in tasks:
        try:
            if suite_for_task(task) is METAWORLD and normalize_task_name(task) != task:
                problems.append(f"{task!r}: write it as {normalize_task_name(task)!r}")
        except ValueError as err:
            problems.append(str(err).split(". Valid tasks")[0])
    if problems:
        raise ValueError("unknown benchmark task(s): " + "; ".join(problems)
                         + " (Meta-World v3 names such as pick-place-v3, or adroit-door / adroit-hammer / adroit-pen)")


def env_config(env_type: str, kwargs: dict[str, Any]):
    """The registered LeRobot ``EnvConfig`` of ``env_type`` built from ``kwargs``."""
    import lerobot_geodiff  # noqa: F401  (registers metaworld_pc and adroit_pc)
    from lerobot.envs.configs import EnvConfig

    cls = EnvConfig.get_choice_class(env_type)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {unknown}")
    return cls(**kwargs)
