"""The point-cloud envs as a LeRobot 0.7 simulator integration, ``lerobot.sim.integrations.geodiff_pc``.

LeRobot 0.7's ``make_env`` builds every env from its config's ``sim_settings()``: a ``type`` naming
a module ``lerobot.sim.integrations.<type>`` that defines ``env_fns(task, n_envs, **kwargs)`` and
``canonical_observation(obs)``, run by ``lerobot.sim.LocalVectorEnv`` (no autoreset; one worker
process per env with ``use_async_envs``). LeRobot finds integrations by that module path only, so
:func:`register` (called when ``lerobot_geodiff.envs`` is imported, in every process that imports
the plugin) puts this module in ``sys.modules`` under that name. Every point-cloud suite
(``metaworld_pc``, ``adroit_pc``) shares it: ``kwargs["suite"]`` names the env config type whose
``env_class`` and ``resolve_task_groups`` build the envs.

Observations (:func:`canonical_observation`): LeRobot's own mapping (``agent_pos`` ->
``observation.state``, ``pixels`` -> ``observation.image``, every other array ->
``observation.<key>`` as float32: the cloud, its robot mask as 0/1), except the depth frames
``images.<camera>_depth``, which become channel-first (1, H, W) like a LeRobotDataset depth
frame, so a depth-trained checkpoint's feature shape matches the simulator's.

Metrics: a step's ``info["metrics"]`` carries the simulator contact metric of
:class:`~lerobot_geodiff.envs.robot_body.ContactMonitor` (``contact_steps``: steps so far with a
robot contact; ``contact_collided``: 1.0 once one happened; ``object_contact_steps`` /
``object_contact_collided``: the same for a carried object against a fixture); ``lerobot-eval``
keeps each episode's last value in ``eval_info.json``'s ``per_episode`` entries.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
from lerobot.envs.configs import EnvConfig
from lerobot.sim.integrations.utils import canonical_observation as lerobot_canonical_observation
from lerobot.utils.constants import OBS_STR

SIM_TYPE = "geodiff_pc"
MODULE_NAME = f"lerobot.sim.integrations.{SIM_TYPE}"
# The env observation keys of depth frames start with this (``base.depth_obs_key``).
_DEPTH_PREFIX = "images."
_DEPTH_SUFFIX = "_depth"

__all__ = ["MODULE_NAME", "SIM_TYPE", "canonical_observation", "env_fns", "register"]


def _suite_config(suite: str):
    try:
        return EnvConfig.get_choice_class(suite)
    except KeyError as err:
        raise ValueError(f"geodiff_pc: unknown point-cloud suite {suite!r}") from err


def env_fns(
    task: str, n_envs: int, suite: str, gym_kwargs: dict[str, Any] | None = None
) -> dict[str, dict[int, list[Callable[[], Any]]]]:
    """``{group: {task_id: [factory] * n_envs}}`` of ``suite``'s env class (LeRobot's metaworld
    layout; ``LocalVectorEnv`` builds a task's envs on first use, so only the task being evaluated
    holds simulators)."""
    if not isinstance(n_envs, int) or n_envs <= 0:
        raise ValueError(f"n_envs must be a positive int; got {n_envs}.")
    config_cls = _suite_config(suite)
    kwargs = dict(gym_kwargs or {})
    return {
        group: {task_id: [functools.partial(config_cls.env_class, task=name, **kwargs)] * n_envs
                for task_id, name in enumerate(tasks)}
        for group, tasks in config_cls.resolve_task_groups(task).items()
    }


def canonical_observation(obs: dict[str, Any]) -> dict[str, np.ndarray]:
    """One env's observation with LeRobot keys (module docstring); depth frames (1, H, W)."""
    result = lerobot_canonical_observation(obs)
    for key in obs:
        if key.startswith(_DEPTH_PREFIX) and key.endswith(_DEPTH_SUFFIX):
            name = f"{OBS_STR}.{key}"
            result[name] = np.ascontiguousarray(np.moveaxis(result[name], -1, 0))
    return result


def register() -> None:
    """Make this module importable as :data:`MODULE_NAME` (idempotent)."""
    module = sys.modules[__name__]
    if sys.modules.get(MODULE_NAME) is module:
        return
    import lerobot.sim.integrations as integrations

    sys.modules[MODULE_NAME] = module
    setattr(integrations, SIM_TYPE, module)
