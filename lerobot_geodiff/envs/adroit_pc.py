"""Adroit hand (Door, Hammer, Pen) with depth point clouds, as the LeRobot env type ``adroit_pc``.

GeoDiff's second benchmark (paper Sec. IV, Table III) is Adroit: a 24-DoF Shadow-like hand (plus 2-4
arm DoF) opening a door, hammering a nail and reorienting a pen. This module wraps
gymnasium-robotics' ``AdroitHand{Door,Hammer,Pen}-v1`` in a gymnasium env whose observation is a
fixed-size world-frame point cloud from a rendered depth image (the same pipeline as
``metaworld_pc``, :mod:`lerobot_geodiff.envs.pointcloud`) plus proprioception, and registers an
:class:`~lerobot.envs.configs.EnvConfig` subclass so that::

    lerobot-eval  --env.type=adroit_pc --env.task=door --policy.path=...
    lerobot-train --env.type=adroit_pc --env.task=hammer --env_eval_freq=...

work unchanged.

Tasks
-----
``task`` is ``door``, ``hammer`` or ``pen`` (an ``adroit-`` prefix, any case, and the
gymnasium-robotics ids ``AdroitHandDoor-v1`` ... are accepted), the group ``all``, or a
comma-separated list. ``make_env`` returns ``{group: {task_id: vector_env}}`` like ``metaworld_pc``.
The task text given to the policy is :data:`TASK_DESCRIPTIONS` (``lerobot-eval`` reads it with
``env.call("task_description")`` and puts it in ``observation["task"]``).

Observations (a gymnasium ``Dict``)
-----------------------------------
- ``pointcloud``: (P, 3) float32 world-frame xyz in metres (P = ``num_points``, default 512), or
  (P, 6) with rgb in [0, 1] (``pointcloud_rgb``) -> ``observation.pointcloud``.
- ``agent_pos``: (3 + A,) float32 proprioception -> ``observation.state``: ``[0:3]`` the palm
  position (MuJoCo site ``S_grasp``, the point the Adroit rewards call "palm_pos"), then ``[3:3+A]``
  the A actuated joint positions ``qpos[:A]`` (arm + wrist + fingers; actuator i drives joint i in all
  three models). A = 28 (door), 26 (hammer), 24 (pen), so the state is 31 / 29 / 27-d. The palm
  comes first so GeoDiff's default ``state_position_slice=(0, 3)`` is the end-effector. No object
  state: the policy sees the object only through the cloud (the pen's goal orientation is the
  translucent target pen, which is in the cloud).
- ``pixels`` (only with ``use_pixels``): (H, W, 3) uint8 RGB from the first camera.

``info["is_success"]`` is gymnasium-robotics' ``info["success"]`` (door: hinge >= 1.35 rad;
hammer: nail within 1 cm of its goal; pen: within 7.5 cm of the goal position with orientation
cosine > 0.95). An episode terminates at the first success (``terminate_on_success``, like
``metaworld_pc``) and is truncated after ``episode_length`` steps (default 200, the gymnasium-robotics
``max_episode_steps``). ``action_repeat`` k (default 1; DP3's Adroit setting is 2) holds each
action for k env steps: the policy acts at 100 / k Hz, a step's reward is the sum of the k, its
success any of them, and ``episode_length`` still counts 100 Hz env steps (the policy gets
``episode_length // k`` actions, the same 2 s); a dataset recorded with k says so in
``meta/geodiff.json["env"]["action_repeat"]`` (absent: 1), and the env it is evaluated in must
repeat alike (``--env.action_repeat=k``; :func:`check_env_action_repeat`). Actions are (A,) in [-1, 1]: gymnasium-robotics maps them to position-servo
targets ``act_mean + a * act_rng`` (the actuator ``ctrlrange`` mid-point and half-range), see
:mod:`lerobot_geodiff.adroit_kinematics`. Control runs at 100 Hz (``frame_skip`` 5 x 2 ms).

Layouts and seeds
-----------------
``reset(seed=s)`` reseeds gymnasium-robotics' ``np_random``, which draws the layout in
``reset_model``: door frame position (x, y, z), nail-board height, or pen goal orientation. The
same seed always gives the same layout; ``reset()`` without a seed continues the RNG. The
randomisation is written into the *model* (``body_pos`` / ``body_quat``), so a full snapshot of a
scene is the seed (layout) plus :meth:`AdroitPointCloudEnv.get_physics_state` (MuJoCo's
``mjSTATE_FULLPHYSICS``); the dataset generator replays episodes that way.

Point clouds
------------
Depth only, 128 x 128, from the models' ``fixed`` camera (0, -0.7, 0.7), 45 degrees down over the
hand toward the table, which sees the door handle, the hammer and nail, and both pens. Sites are
not rendered. Crop box x in (-0.5, 0.5),
y in (-0.5, 0.6), z in (0.005, 0.9) m: the table (top at z = 0, half-size 0.45 m) with a 5 mm cut
that removes its surface, the forearm clipped at the table edge. The hand is in the cloud (paper
Fig. 3). Visibility of the task object at reset (some cloud point within 2 cm of the object's
surface, :func:`distance_to_geoms`) is checked by ``tests/test_adroit_env.py`` for all three tasks.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from lerobot.envs.configs import EnvConfig

from lerobot_geodiff.envs.base import MujocoPointCloudEnv, PointCloudEnvConfig, TaskNames

logger = logging.getLogger(__name__)

# The Adroit hand's root body (forearm -> wrist -> palm -> fingers): the robot.
ROBOT_ROOT_BODY = "forearm"
TABLE_BODY = "table"
# gymnasium-robotics' MujocoEnv metadata: frame_skip 5 x timestep 2 ms.
ADROIT_FPS = 100
# gymnasium.spec("AdroitHand*-v1").max_episode_steps for all three tasks.
ADROIT_MAX_EPISODE_STEPS = 200
PALM_SITE = "S_grasp"
FINGERTIP_SITES = ("S_fftip", "S_mftip", "S_rftip", "S_lftip", "S_thtip")


@dataclass(frozen=True)
class AdroitTaskSpec:
    """Static facts about one Adroit task.

    Attributes:
        name: short name (``door`` / ``hammer`` / ``pen``).
        gym_id: gymnasium-robotics id.
        env_class: ``module:Class`` of the gymnasium-robotics env (built directly, without gym.make's
            wrappers: this env does its own time limit and success handling).
        action_dim: A, number of actuators (= actuated hand/arm joints, ``qpos[:A]``).
        description: the task text given to the policy.
        object_body: body whose geoms are "the object" for visibility checks.
        object_geoms: names of those geoms (``None``: every geom of ``object_body``).
        target_site: site whose position is ``label.target_position`` (diagnostics only).
    """

    name: str
    gym_id: str
    env_class: str
    action_dim: int
    description: str
    object_body: str
    object_geoms: tuple[int | str, ...] | None
    target_site: str


TASKS: dict[str, AdroitTaskSpec] = {
    "door": AdroitTaskSpec(
        name="door",
        gym_id="AdroitHandDoor-v1",
        env_class="gymnasium_robotics.envs.adroit_hand.adroit_door:AdroitHandDoorEnv",
        action_dim=28,
        description="Open the door: grasp the handle, turn it to unlatch the door and pull the door open",
        object_body="latch",
        # The latch body holds the lock cylinder, the handle bar (capsule r=2 cm, geom index 1 in the
        # body) and the inner knob; the handle bar is what the hand grasps.
        object_geoms=(1,),
        target_site="S_handle",
    ),
    "hammer": AdroitTaskSpec(
        name="hammer",
        gym_id="AdroitHandHammer-v1",
        env_class="gymnasium_robotics.envs.adroit_hand.adroit_hammer:AdroitHandHammerEnv",
        action_dim=26,
        description="Pick up the hammer and drive the nail into the board with the hammer head",
        object_body="Object",
        object_geoms=None,
        target_site="S_target",  # the nail head
    ),
    "pen": AdroitTaskSpec(
        name="pen",
        gym_id="AdroitHandPen-v1",
        env_class="gymnasium_robotics.envs.adroit_hand.adroit_pen:AdroitHandPenEnv",
        action_dim=24,
        description="Rotate the pen in the hand to match the orientation of the target pen",
        object_body="Object",
        object_geoms=None,
        target_site="eps_ball",  # the pen's goal position (its goal orientation is shown by the target pen)
    ),
}
ALL_TASKS: tuple[str, ...] = tuple(TASKS)
TASK_GROUPS: dict[str, tuple[str, ...]] = {"all": ALL_TASKS}
TASK_DESCRIPTIONS: dict[str, str] = {name: spec.description for name, spec in TASKS.items()}


# ---------------------------------------------------------------------------------------------------
# task names


TASK_NAMES = TaskNames(
    suite="Adroit", descriptions=TASK_DESCRIPTIONS, groups=TASK_GROUPS, what="Adroit task (door, hammer, pen) or 'all'",
    valid=f"Valid tasks: {', '.join(ALL_TASKS)} (or their gymnasium-robotics ids "
    f"{', '.join(s.gym_id for s in TASKS.values())}); or the group 'all'; or a comma-separated list.",
    prefixes=("adroit-", "adroit_"), aliases={spec.gym_id.lower(): name for name, spec in TASKS.items()},
)
# ``"Adroit-Door"`` / ``"AdroitHandDoor-v1"`` / ``" door "`` -> ``"door"`` (ValueError if unknown);
# ``"door,pen"`` -> ``{"door": ["door"], "pen": ["pen"]}``; ``"all"`` -> ``{"all": [door, hammer, pen]}``.
normalize_task_name = TASK_NAMES.normalize
resolve_task_groups = TASK_NAMES.resolve_groups
task_description = TASK_NAMES.description


def make_adroit_simulator(task: str):
    """A fresh gymnasium-robotics Adroit env (unwrapped MujocoEnv, dense reward, no renderer)."""
    import importlib

    spec = TASKS[normalize_task_name(task)]
    module_name, class_name = spec.env_class.split(":")
    return getattr(importlib.import_module(module_name), class_name)()


# ---------------------------------------------------------------------------------------------------
# geometry diagnostics


def distance_to_geoms(points: np.ndarray, model: mujoco.MjModel, data: mujoco.MjData, geom_ids: Sequence[int]) -> np.ndarray:
    """(N,) unsigned distance (m) from each world point to the nearest surface of the given geoms.

    Analytic for the primitive types Adroit's objects use (sphere, capsule, cylinder, box), in each
    geom's frame (``data.geom_xpos`` / ``geom_xmat``); points inside a geom get 0. Independent of the
    renderer, so it checks the depth unprojection too. Meshes raise NotImplementedError.
    """
    points = np.asarray(points, dtype=np.float64)[:, :3]
    best = np.full(points.shape[0], np.inf)
    for geom_id in geom_ids:
        local = (points - data.geom_xpos[geom_id]) @ data.geom_xmat[geom_id].reshape(3, 3)
        size = model.geom_size[geom_id]
        geom_type = model.geom_type[geom_id]
        if geom_type == mujoco.mjtGeom.mjGEOM_SPHERE:
            distance = np.linalg.norm(local, axis=1) - size[0]
        elif geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE:
            axial = np.clip(local[:, 2], -size[1], size[1])
            distance = np.linalg.norm(local - np.stack([0 * axial, 0 * axial, axial], 1), axis=1) - size[0]
        elif geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER:
            radial = np.linalg.norm(local[:, :2], axis=1) - size[0]
            axial = np.abs(local[:, 2]) - size[1]
            outside = np.linalg.norm(np.stack([np.maximum(radial, 0), np.maximum(axial, 0)], 1), axis=1)
            distance = outside + np.minimum(np.maximum(radial, axial), 0)
        elif geom_type == mujoco.mjtGeom.mjGEOM_BOX:
            excess = np.abs(local) - size[:3]
            distance = np.linalg.norm(np.maximum(excess, 0), axis=1) + np.minimum(excess.max(axis=1), 0)
        else:
            raise NotImplementedError(f"distance_to_geoms: geom type {mujoco.mjtGeom(geom_type).name} not supported")
        best = np.minimum(best, np.maximum(distance, 0.0))
    return best


# ---------------------------------------------------------------------------------------------------
# the gymnasium env


class AdroitPointCloudEnv(MujocoPointCloudEnv):
    """One Adroit task with depth point-cloud observations (see the module docstring).

    The shared half (spaces, renderers, robot mask, contacts, step info, render / close) is
    :class:`~lerobot_geodiff.envs.base.MujocoPointCloudEnv`; this class adds the gymnasium-robotics
    simulator, the palm + joint proprioception and full-physics snapshots.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": ADROIT_FPS}
    ROBOT_ROOT_BODY = ROBOT_ROOT_BODY
    TABLE_BODY = TABLE_BODY

    DEFAULTS = {
        "camera_names": ("fixed",),
        "workspace_low": (-0.5, -0.5, -0.1),
        "workspace_high": (0.5, 0.6, 0.9),
        "table_z": 0.0,  # the Adroit table top
        "episode_length": ADROIT_MAX_EPISODE_STEPS,
    }

    def __init__(self, task: str, action_repeat: int = 1, **kwargs):
        """``task`` (module docstring), ``action_repeat`` (env steps an action is held for, >= 1;
        ``episode_length`` counts env steps, so an episode has ``episode_length // action_repeat``
        actions) and the shared keyword arguments of
        :class:`~lerobot_geodiff.envs.base.MujocoPointCloudEnv` (defaults: ``DEFAULTS``)."""
        self.task = normalize_task_name(task)
        self.spec_task = TASKS[self.task]
        self.task_description = self.spec_task.description
        self.action_repeat = check_action_repeat(action_repeat)
        action_dim = self.spec_task.action_dim
        super().__init__(action_dim=action_dim, state_dim=3 + action_dim, **{**self.DEFAULTS, **kwargs})
        self.episode_env_steps = self._max_episode_steps
        if self.episode_env_steps < self.action_repeat:
            raise ValueError(f"episode_length ({self.episode_env_steps} env steps) must be >= action_repeat "
                             f"({self.action_repeat})")
        # lerobot-eval bounds its loop by _max_episode_steps: the policy's steps.
        self._max_episode_steps = self.episode_env_steps // self.action_repeat
        if self.action_repeat > 1:
            self.metadata = {**self.metadata, "render_fps": ADROIT_FPS / self.action_repeat}
        self._elapsed_steps = 0

    # -- simulator -------------------------------------------------------------------------------

    def _build_simulator(self):
        env = make_adroit_simulator(self.task)
        if env.model.nu != self.action_dim:
            raise RuntimeError(f"{self.spec_task.gym_id} has {env.model.nu} actuators, expected {self.action_dim}")
        self._palm_site = env.model.site(PALM_SITE).id
        self._target_site = env.model.site(self.spec_task.target_site).id
        body_id = env.model.body(self.spec_task.object_body).id
        body_geoms = [g for g in range(env.model.ngeom) if env.model.geom_bodyid[g] == body_id]
        if self.spec_task.object_geoms is None:
            self._object_geoms = body_geoms
        else:
            self._object_geoms = [body_geoms[i] if isinstance(i, int) else env.model.geom(i).id for i in self.spec_task.object_geoms]
        return env

    # The underlying gymnasium-robotics ``AdroitHand*Env`` (built on first use).
    unwrapped_adroit = MujocoPointCloudEnv.simulator

    def palm_position(self) -> np.ndarray:
        """(3,) world position of the palm site ``S_grasp`` (= ``agent_pos[:3]``)."""
        return self.data.site_xpos[self._palm_site].copy()

    def target_position(self) -> np.ndarray:
        """(3,) door handle / nail head / pen goal position, from the simulator (labels only)."""
        return self.data.site_xpos[self._target_site].copy()

    def object_geom_ids(self) -> list[int]:
        """Geom ids of the task object (door handle bar, hammer, pen) for visibility checks."""
        self._ensure_env()
        return list(self._object_geoms)

    def get_physics_state(self) -> np.ndarray:
        """MuJoCo ``mjSTATE_FULLPHYSICS`` vector of the current state (time, qpos, qvel, act, ...)."""
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        return state

    def set_physics_state(self, state: np.ndarray) -> None:
        """Restore a :meth:`get_physics_state` vector (same layout/seed) and recompute derived quantities."""
        mujoco.mj_setState(self.model, self.data, np.asarray(state, dtype=np.float64), mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_forward(self.model, self.data)

    # -- observations ----------------------------------------------------------------------------

    def agent_pos(self) -> np.ndarray:
        """(3 + A,) float32: palm xyz, then the actuated joint positions ``qpos[:A]``."""
        data = self.data
        return np.concatenate([data.site_xpos[self._palm_site], data.qpos[: self.action_dim]]).astype(np.float32)

    # -- gym API -----------------------------------------------------------------------------------

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draw a new layout; ``seed`` (if given) fixes it (see "Layouts and seeds")."""
        self._ensure_env()
        gym.Env.reset(self, seed=seed)
        raw_obs, _ = self._env.reset(seed=None if seed is None else int(seed))
        self._raw_obs = np.asarray(raw_obs, dtype=np.float64)
        self._elapsed_steps = 0
        info = self._after_reset()
        return self.observation(), info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        self._ensure_env()
        action = self._check_action(action)
        reward, success = 0.0, False
        for _ in range(self.action_repeat):  # one env step unless action_repeat > 1
            raw_obs, step_reward, _, _, adroit_info = self._env.step(action)
            reward += step_reward
            success = success or bool(adroit_info.get("success", False))
        if self.action_repeat > 1:
            adroit_info = {**adroit_info, "success": success}
        self._raw_obs = np.asarray(raw_obs, dtype=np.float64)
        self._elapsed_steps += 1
        terminated, truncated, info = self._step_info(adroit_info, self._elapsed_steps)
        # gymnasium-robotics' step ends on ``mj_step``, whose positions (site_xpos, geom poses: the
        # palm in ``agent_pos``, the rendered cloud, its robot mask) are those of the last substep's start, 2 ms
        # behind ``qpos`` (the palm up to ~8 mm). Recompute them, as the dataset recorder does
        # (``set_physics_state``), so an observation is the same function of the state in both.
        # After ``_step_info``: the contact metric stays that of the substeps. ``mj_forward`` writes
        # no state (``qacc_warmstart`` is set by ``mj_step`` only): the next step is unchanged.
        mujoco.mj_forward(self.model, self.data)
        return self.observation(), float(reward), terminated, truncated, info


def check_action_repeat(action_repeat: int) -> int:
    """``action_repeat`` as an int >= 1 (ValueError otherwise)."""
    if isinstance(action_repeat, bool) or int(action_repeat) != action_repeat or action_repeat < 1:
        raise ValueError(f"action_repeat must be an integer >= 1, got {action_repeat!r}")
    return int(action_repeat)


def check_env_action_repeat(dataset_env: dict[str, Any], action_repeat: int) -> None:
    """ValueError unless an env's ``action_repeat`` is the one a dataset was recorded with
    (``meta/geodiff.json["env"]``, where an absent ``action_repeat`` means 1)."""
    recorded = int(dataset_env.get("action_repeat", 1))
    if int(action_repeat) != recorded:
        raise ValueError(
            f"The dataset's actions were each held for {recorded} env step(s) (meta/geodiff.json env.action_repeat), "
            f"the env holds them for {action_repeat}: evaluate with --env.action_repeat={recorded}."
        )


# ---------------------------------------------------------------------------------------------------
# the LeRobot env config


@EnvConfig.register_subclass("adroit_pc")
@dataclass
class AdroitPointCloudEnvConfig(PointCloudEnvConfig):
    """``--env.type=adroit_pc``: Adroit Door / Hammer / Pen with depth point clouds (module docstring).

    The shared fields are :class:`~lerobot_geodiff.envs.base.PointCloudEnvConfig`'s; Adroit sets:

    Attributes:
        task: ``door``, ``hammer``, ``pen``, ``all`` or a comma-separated list (one action size per
            run: features are sized from the first task).
        fps: the policy's control rate: 100 Hz / ``action_repeat`` (set from it when left at 100).
        episode_length: env steps (100 Hz) before truncation (200); the policy acts
            ``episode_length // action_repeat`` times.
        action_repeat: env steps each action is held for (1; DP3's Adroit setting 2; must divide
            100). A dataset's ``meta/geodiff.json["env"]["action_repeat"]`` (absent: 1) says what
            its demos used; evaluate with the same.
        table_margin: above the table top at z = 0.
    """

    task: str = "door"
    fps: int = ADROIT_FPS
    episode_length: int = ADROIT_MAX_EPISODE_STEPS
    camera_names: str = "fixed"
    workspace_low: tuple[float, float, float] = (-0.5, -0.5, -0.1)
    workspace_high: tuple[float, float, float] = (0.5, 0.6, 0.9)
    action_repeat: int = 1

    env_class = AdroitPointCloudEnv
    resolve_task_groups = staticmethod(resolve_task_groups)
    control_mode = "position"  # joint position targets
    robot_type = "adroit_hand"

    def __post_init__(self):
        self.action_repeat = check_action_repeat(self.action_repeat)
        if ADROIT_FPS % self.action_repeat:
            raise ValueError(f"action_repeat must divide {ADROIT_FPS} (the env's rate, Hz), got {self.action_repeat}")
        if self.fps == ADROIT_FPS:
            self.fps = ADROIT_FPS // self.action_repeat
        groups = resolve_task_groups(self.task)  # fail at config time on an unknown task name
        action_dims = {TASKS[name].action_dim for names in groups.values() for name in names}
        if len(action_dims) > 1:
            raise ValueError(
                f"adroit_pc tasks {self.task!r} have different action sizes {sorted(action_dims)}: "
                "one policy (and one env config) handles one action size; evaluate them separately."
            )
        action_dim = action_dims.pop()
        self._set_features(action_dim, 3 + action_dim)
