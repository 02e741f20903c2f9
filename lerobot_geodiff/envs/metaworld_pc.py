"""Meta-World v3 with depth point clouds, as the LeRobot env type ``metaworld_pc``.

GeoDiff is evaluated on Meta-World with point-cloud observations (paper Sec. IV, Fig. 3). This module
wraps any of the 50 Meta-World v3 MT1 tasks in a gymnasium env whose observation is a fixed-size
world-frame point cloud computed from a rendered depth image (see
:mod:`lerobot_geodiff.envs.pointcloud`), plus the end-effector state, and registers an
:class:`~lerobot.envs.configs.EnvConfig` subclass so that::

    lerobot-eval  --env.type=metaworld_pc --env.task=pick-place-v3 --policy.path=...
    lerobot-train --env.type=metaworld_pc --env.task=pick-place-v3,push-v3 --env_eval_freq=...

work unchanged.

Tasks
-----
``task`` follows LeRobot's own ``metaworld`` env: a Meta-World v3 name such as ``pick-place-v3``
(an optional ``metaworld-`` prefix is stripped), a difficulty group of lerobot's
``metaworld_config.json`` (``easy``, ``medium``, ``hard``, ``very_hard``), or a comma-separated list
of either; ``make_env`` returns ``{group: {task_id: vector_env}}`` exactly like LeRobot's
metaworld env (the envs come from :mod:`lerobot_geodiff.envs.integration`). The task text given to
the policy is lerobot's description for the task (``TASK_DESCRIPTIONS`` in
``lerobot/sim/integrations/metaworld_config.json``): ``lerobot-eval`` reads it with
``env.call("task_description")`` and puts it in ``observation["task"]``.

Observations (a gymnasium ``Dict``)
-----------------------------------
- ``pointcloud``: (P, 3) float32 world-frame xyz in metres (P = ``num_points``, default 512), or
  (P, 6) with rgb in [0, 1] appended when ``pointcloud_rgb`` is set. LeRobot's
  ``preprocess_observation`` passes it through as ``observation.pointcloud``.
- ``agent_pos``: (4,) float32, Meta-World ``obs[:4]``: end-effector xyz and gripper opening
  (-> ``observation.state``).
- ``pixels`` (only with ``use_pixels``): (H, W, 3) uint8 RGB from the first camera, e.g. 84 x 84, so
  LeRobot's image ``diffusion`` policy runs on the same env (-> ``observation.image``). Images (and
  ``render()`` frames for eval videos) are drawn without shadows, reflections and multisampling:
  with software EGL that is ~25 ms instead of ~200 ms a frame.

``info["is_success"]`` is Meta-World's ``info["success"]``; an episode terminates on success (like
LeRobot's metaworld env) and is truncated after ``episode_length`` steps (default 500, Meta-World's
``max_path_length``). Actions are (4,) in [-1, 1] (xyz end-effector delta scaled by 0.01 m, and the
gripper command); they are clipped to [-1, 1] before being applied.

Layouts and seeds
-----------------
Each task is one Meta-World MT1 environment whose object/goal layout is redrawn at every reset from
the env's seeded RNG (LeRobot's recipe: ``_freeze_rand_vec = False``, ``seeded_rand_vec = True``).
``reset(seed=s)`` reseeds that RNG, so a seed *is* a layout: the same seed always gives the same
initial object and goal positions; ``reset()`` without a seed continues the RNG and draws a new
layout. ``lerobot-eval --seed=S --eval.batch_size=B`` resets rollout batch ``k`` with seeds
``S + k*B ... S + (k+1)*B - 1``, so an evaluation with ``--seed=S --eval.n_episodes=N`` sees the
layouts of seeds ``S .. S+N-1``. The dataset generator (:mod:`lerobot_geodiff.data`) records the seed
of every demonstration in ``meta/geodiff.json``; evaluate on a disjoint seed range.

Point clouds
------------
Depth only, 128 x 128, from Meta-World's ``corner2`` camera, moved by default to
(0.75, 0.075, 0.7) as LeRobot's metaworld env (and DP3) do, which brings it closer to the table.
Sites (goal markers) are not rendered, and neither is the table's 12 cm rim ("RetainingWall",
moved to a hidden geom group; it would otherwise be about half of the cropped points and is static
furniture, like the table top). The crop box is x in (-0.7, 0.7), y in (0.21, 1.2) (the table's
front face, at y = 0.2, is left out: it took 55-140 of the 512 points), z in (-0.1, 0.8) m, and the
table surface, |z - table top| <= 5 mm, is cut (what lies below the top, the inside of
pick-out-of-hole's hole, stays, and so does the top's rim around it: the surface points within
``rim_width`` = 2 cm of a point below the top, 28 / 19 / 19 of the 512 on pick-out-of-hole /
hand-insert / sweep-into at reset, none on a plain table), before farthest-point sampling. The
table top is found from the first depth frame (the dominant horizontal plane, see
:func:`~lerobot_geodiff.envs.pointcloud.estimate_table_height`): z = 0 for most tasks, 5 cm for
hand-insert and sweep-into, 5.4 cm for pick-out-of-hole (tables with a hole); ``table_z`` fixes it. The robot arm is part of the cloud, as in the paper's
Fig. 3.

Object visibility from ``corner2``: the task object (Meta-World ``obs[4:7]``) has a cloud point
within 3 cm at reset on 44 of 50 tasks (measured before the surface cut kept what lies below the
table top; pick-out-of-hole's peg, inside its hole, is now visible too). Asserted by
``tests/test_metaworld_env.py`` (pick-place, push, reach, sweep-into, pick-out-of-hole); the per-task distances
are measured and printed by ``benchmarks/bench_metaworld_data.py``.

Compatibility
-------------
Building the simulator applies :func:`lerobot_geodiff.patches.apply_metaworld_patches` (metaworld
3.0.0's mocap-weld reset on MuJoCo >= 3.3.1; see that module).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import metaworld
import mujoco
import numpy as np
from lerobot.envs.configs import EnvConfig
from lerobot.sim.integrations.metaworld import DIFFICULTY_TO_TASKS, TASK_DESCRIPTIONS, TASK_POLICY_MAPPING  # noqa: F401 (re-exported: the scripted experts)

from lerobot_geodiff.envs.base import MujocoPointCloudEnv, PointCloudEnvConfig, TaskNames
from lerobot_geodiff.patches import apply_metaworld_patches
from lerobot_geodiff.physics import METAWORLD_ACTION_SCALE  # noqa: F401 - SawyerXYZEnv.action_scale

logger = logging.getLogger(__name__)

ACTION_DIM = 4
AGENT_POS_DIM = 4
# Meta-World's goal position in its fully observable observation (39,).
GOAL_SLICE = slice(36, 39)
# Meta-World's own control rate (MujocoEnv metadata "render_fps"), also LeRobot's MetaworldEnv.fps.
METAWORLD_FPS = 80
# SawyerXYZEnv.max_path_length: every v3 task's horizon.
METAWORLD_MAX_PATH_LENGTH = 500
# LeRobot's MetaworldEnv (and DP3) move corner2 here: closer to the table than the xml default.
LEROBOT_CORNER2_POSITION = (0.75, 0.075, 0.7)
# Meta-World's MT1 benchmark seed used by LeRobot's MetaworldEnv; only fixes the first task's data.
MT1_BENCHMARK_SEED = 42
ALL_TASKS: tuple[str, ...] = tuple(sorted(TASK_DESCRIPTIONS))
# Meta-World's 12 cm rim around the table top (body "RetainingWall"). Its geoms are moved to this
# geom group, which the depth camera does not render (MuJoCo shows groups 0-2 by default) but the
# RGB images do.
TABLE_WALL_BODY = "RetainingWall"
HIDDEN_GEOM_GROUP = 5
# The Sawyer arm's root body: it and every body below it (links, wrist, hand, claws, pads) are the robot.
ROBOT_ROOT_BODY = "right_arm_base_link"
TABLE_BODY = "tablelink"


# ---------------------------------------------------------------------------------------------------
# task names


# Table III tasks whose goal (``obs[36:39]``) is drawn per layout and marked by nothing in the cloud
# (sites are not rendered): at reset it lies 10-35 cm from every non-robot cloud point, so a policy
# can place there only with ``goal_observable``. The others' goals are fixed (sweep-into,
# bin-picking) or sit at a fixture the cloud shows (shelf, hole, handle box, soccer net; 2-10 cm).
# Measured by ``benchmarks/bench_metaworld_data.py --goals``.
HIDDEN_GOAL_TASKS = frozenset({"pick-place-v3", "pick-out-of-hole-v3", "push-wall-v3", "stick-pull-v3"})


TASK_NAMES = TaskNames(
    suite="Meta-World", descriptions=TASK_DESCRIPTIONS, groups=DIFFICULTY_TO_TASKS, what="Meta-World task or difficulty group",
    valid=f"Valid tasks ({len(ALL_TASKS)}): {', '.join(ALL_TASKS)}; "
    f"or a difficulty group: {', '.join(DIFFICULTY_TO_TASKS)}; or a comma-separated list of these.",
    prefixes=("metaworld-",), case_sensitive=True,
)
# Parsed the way LeRobot's metaworld env does: ``"metaworld-pick-place-v3"`` / ``" pick-place-v3 "`` ->
# ``"pick-place-v3"`` (ValueError if unknown); ``"pick-place-v3,push-v3"`` ->
# ``{"pick-place-v3": ["pick-place-v3"], "push-v3": ["push-v3"]}``; ``"easy"`` -> ``{"easy": [... the easy tasks ...]}``.
# The task text is LeRobot's description of the task.
normalize_task_name = TASK_NAMES.normalize
resolve_task_groups = TASK_NAMES.resolve_groups
task_description = TASK_NAMES.description


# ---------------------------------------------------------------------------------------------------
# the gymnasium env


class MetaworldPointCloudEnv(MujocoPointCloudEnv):
    """One Meta-World v3 MT1 task with depth point-cloud observations (see the module docstring).

    The shared half (spaces, renderers, robot mask, contacts, step info, render / close) is
    :class:`~lerobot_geodiff.envs.base.MujocoPointCloudEnv`; this class adds the Meta-World
    simulator, its raw-observation fast path for the demo generator and the corner2 camera.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": METAWORLD_FPS}
    ROBOT_ROOT_BODY = ROBOT_ROOT_BODY
    TABLE_BODY = TABLE_BODY
    FAST_RGB = True

    DEFAULTS = {
        "camera_names": ("corner2",),
        "workspace_low": (-0.7, 0.21, -0.1),
        "workspace_high": (0.7, 1.2, 0.8),
        "episode_length": METAWORLD_MAX_PATH_LENGTH,
    }

    def __init__(self, task: str, *, lerobot_corner2_pose: bool = True, hide_table_walls: bool = True, **kwargs):
        """``task`` (module docstring), Meta-World's camera options, and the shared keyword
        arguments of :class:`~lerobot_geodiff.envs.base.MujocoPointCloudEnv` (defaults: ``DEFAULTS``)."""
        self.task = normalize_task_name(task)
        self.task_description = TASK_DESCRIPTIONS[self.task]
        super().__init__(action_dim=ACTION_DIM, state_dim=AGENT_POS_DIM, **{**self.DEFAULTS, **kwargs})
        self.lerobot_corner2_pose = lerobot_corner2_pose
        self.hide_table_walls = hide_table_walls
        self._scene_option.geomgroup[HIDDEN_GEOM_GROUP] = 1  # images keep the table walls

    # -- simulator -------------------------------------------------------------------------------

    def _build_simulator(self):
        apply_metaworld_patches()
        benchmark = metaworld.MT1(self.task, seed=MT1_BENCHMARK_SEED)
        env = benchmark.train_classes[self.task]()
        env.set_task(benchmark.train_tasks[0])
        # set_task freezes the layout; unfreeze and draw it from the seeded RNG so reset(seed=s) picks it.
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        # Meta-World raises if stepped past max_path_length; only ever extend it.
        env.max_path_length = max(env.max_path_length, self._max_episode_steps)
        # MT1's tasks are fully observable: obs[36:39] is the goal (the scripted experts read it; the
        # policies see obs[:4] only, plus obs[36:39] with goal_observable).
        if self.goal_observable and env._partially_observable:
            raise ValueError(f"{self.task}: Meta-World reports no goal (partially observable env).")
        if self.lerobot_corner2_pose:
            env.model.cam_pos[env.model.camera("corner2").id] = LEROBOT_CORNER2_POSITION
        if self.hide_table_walls:
            wall_body = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, TABLE_WALL_BODY)
            # Only the visual group changes: collisions (contype/conaffinity) are untouched.
            env.model.geom_group[env.model.geom_bodyid == wall_body] = HIDDEN_GEOM_GROUP
        return env

    # The underlying Meta-World ``SawyerXYZEnv`` (built on first use).
    unwrapped_metaworld = MujocoPointCloudEnv.simulator

    def object_position(self) -> np.ndarray:
        """(3,) true position of the task's main object, from the simulator (Meta-World ``obs[4:7]``).

        For diagnostics and labels only: policies must not see it.
        """
        return self.raw_observation[4:7].astype(np.float64).copy()

    def goal_position(self) -> np.ndarray:
        """(3,) the task's goal position from the simulator (``SawyerXYZEnv._target_pos``)."""
        self._ensure_env()
        return np.asarray(self._env._target_pos, dtype=np.float64).copy()

    # -- observations ----------------------------------------------------------------------------

    def _postprocess_image(self, image: np.ndarray, camera_name: str) -> np.ndarray:
        if camera_name == "corner2":
            # corner2's orientation renders upside down; LeRobot's metaworld env flips it the same way.
            image = np.ascontiguousarray(np.flip(image, (0, 1)))
        return image

    def agent_pos(self) -> np.ndarray:
        """(4,) float32 Meta-World ``obs[:4]``: end-effector xyz and gripper opening."""
        return np.asarray(self.raw_observation[:AGENT_POS_DIM], dtype=np.float32)

    def observed_goal(self) -> np.ndarray:
        """(3,) float32 goal position of Meta-World's fully observable observation, ``obs[36:39]``
        (``goal_observable``; the depth camera never shows the goal: sites are not rendered)."""
        if not self.goal_observable:
            return super().observed_goal()
        return np.asarray(self.raw_observation[GOAL_SLICE], dtype=np.float32)

    # -- gym API -----------------------------------------------------------------------------------

    def simulate_reset(self, seed: int | None = None) -> np.ndarray:
        """Reset the simulator only (no rendering) and return the raw (39,) Meta-World observation.

        Same layout and state as :meth:`reset` with the same seed; used to roll out many candidate
        demonstrations cheaply before rendering the chosen ones.
        """
        self._ensure_env()
        gym.Env.reset(self, seed=seed)
        if seed is not None:
            self._env.seed(int(seed))
        raw_obs, _ = self._env.reset()
        self._raw_obs = np.asarray(raw_obs, dtype=np.float64)
        self._reset_info = self._after_reset()
        return self._raw_obs

    def simulate_step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """:meth:`step` without rendering: (raw (39,) obs, reward, terminated, truncated, info)."""
        self._ensure_env()
        raw_obs, reward, _, _, metaworld_info = self._env.step(self._check_action(action))
        self._raw_obs = np.asarray(raw_obs, dtype=np.float64)
        terminated, truncated, info = self._step_info(metaworld_info, self._env.curr_path_length)
        return self._raw_obs, float(reward), terminated, truncated, info

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draw a new layout; ``seed`` (if given) fixes it (see "Layouts and seeds")."""
        self.simulate_reset(seed)
        return self.observation(), self._reset_info

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply a (4,) action (clipped to [-1, 1]); the observation is rendered after the step."""
        _, reward, terminated, truncated, info = self.simulate_step(action)
        return self.observation(), reward, terminated, truncated, info


# ---------------------------------------------------------------------------------------------------
# the LeRobot env config


@EnvConfig.register_subclass("metaworld_pc")
@dataclass
class MetaworldPointCloudEnvConfig(PointCloudEnvConfig):
    """``--env.type=metaworld_pc``: Meta-World v3 with depth point clouds (see the module docstring).

    The shared fields are :class:`~lerobot_geodiff.envs.base.PointCloudEnvConfig`'s; Meta-World adds:

    Attributes:
        task: task name(s), e.g. ``pick-place-v3``, ``pick-place-v3,push-v3`` or ``easy``.
        fps: Meta-World's control rate (80 Hz), used for videos and datasets.
        episode_length: Meta-World's horizon is 500.
        table_z: table-top height, metres; None estimates it from the first depth frame.
        lerobot_corner2_pose: move ``corner2`` to (0.75, 0.075, 0.7) like LeRobot's metaworld env.
        hide_table_walls: keep the table's 12 cm rim out of the point cloud (it stays in images).
    """

    task: str = "pick-place-v3"
    fps: int = METAWORLD_FPS
    episode_length: int = METAWORLD_MAX_PATH_LENGTH
    camera_names: str = "corner2"
    workspace_low: tuple[float, float, float] = (-0.7, 0.21, -0.1)
    workspace_high: tuple[float, float, float] = (0.7, 1.2, 0.8)
    table_z: float | None = None
    lerobot_corner2_pose: bool = True
    hide_table_walls: bool = True

    env_class = MetaworldPointCloudEnv
    resolve_task_groups = staticmethod(resolve_task_groups)
    control_mode = "delta"  # end-effector xyz deltas and the gripper command
    robot_type = "sawyer"

    def __post_init__(self):
        resolve_task_groups(self.task)  # fail at config time on an unknown task name
        self._set_features(ACTION_DIM, AGENT_POS_DIM)
