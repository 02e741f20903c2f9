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
of either. ``create_envs`` returns ``{group: {task_id: vector_env}}`` exactly like LeRobot's
``create_metaworld_envs``. The task text given to the policy is lerobot's description for the task
(``TASK_DESCRIPTIONS`` in ``lerobot/envs/metaworld_config.json``): ``lerobot-eval`` reads it with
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
furniture, like the table top). The crop box is x in (-0.7, 0.7), y in (0.2, 1.2), z < 0.8 m and
z > table top + 5 mm, a cut that removes the table surface, before farthest-point sampling. The
table top is found from the first depth frame (the dominant horizontal plane, see
:func:`~lerobot_geodiff.envs.pointcloud.estimate_table_height`): z = 0 for most tasks, 5 cm for
hand-insert and sweep-into, 5.4 cm for pick-out-of-hole (tables with a hole); ``table_z`` fixes it. The robot arm is part of the cloud, as in the paper's
Fig. 3.

Object visibility from ``corner2`` (object = Meta-World ``obs[4:7]``, a reference point of the
task's main object, test/diagnostics only): nearest cloud point to it, 3 seeds per task, measured
on all 50 tasks at reset and every 10 scripted-policy steps (``tests/test_metaworld_env.py``
asserts it on pick-place, push, reach and sweep-into; ``benchmarks/bench_metaworld_data.py``
prints it for the ten Table III tasks):

- hidden at reset: **pick-out-of-hole** (16.8 cm): the peg starts inside the hole of the raised
  table, below the table-surface cut; it enters the cloud once lifted out;
- within 3 cm at reset for 44 other tasks (2.0 cm for the 2 cm-radius pucks of pick-place, push,
  reach, sweep-into..., whose centre cannot be closer than their radius to any surface point);
  3-5 cm where ``obs[4:7]`` is not on a visible surface: drawer-close (4.6-4.9 cm, inside the
  drawer), peg-unplug-side (4.0-4.3 cm), window-open (3.4-3.5 cm), handle-press-side and door-open
  (up to 3.5 cm);
- occluded mid-episode: soccer once the ball is in the goal (16 cm, behind the goal frame),
  hand-insert in a failed rollout (9 cm), window-close while the arm covers the handle (4-5 cm).

Compatibility
-------------
metaworld 3.0.0 writes 11 values into each weld constraint's ``eq_data`` row, but newer MuJoCo
(3.17.0 in this venv, and 4.x) rows have 12 entries, so building any Meta-World env raises a broadcast ``ValueError``.
Importing this module patches ``SawyerMocapBase.reset_mocap_welds`` to write the 11 values into the
first 11 slots and leave the rest at MuJoCo's defaults (the patch is a no-op on older MuJoCo). It also
fixes LeRobot's own ``metaworld`` env in the same process.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import metaworld
import mujoco
import numpy as np
from gymnasium import spaces
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig, _make_vec_env_cls
from lerobot.envs.metaworld import DIFFICULTY_TO_TASKS, TASK_DESCRIPTIONS, TASK_POLICY_MAPPING
from lerobot.envs.utils import _LazyAsyncVectorEnv
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE, OBS_STR
from metaworld.sawyer_xyz_env import SawyerMocapBase

from lerobot_geodiff.envs.pointcloud import DepthPointCloudRenderer, PointCloudCameraSpec
from lerobot_geodiff.envs.robot_body import ContactMonitor, RobotBody

logger = logging.getLogger(__name__)

OBS_POINTCLOUD = f"{OBS_STR}.pointcloud"
ACTION_DIM = 4
AGENT_POS_DIM = 4
# Meta-World's own control rate (MujocoEnv metadata "render_fps"), also LeRobot's MetaworldEnv.fps.
METAWORLD_FPS = 80
# SawyerXYZEnv.max_path_length: every v3 task's horizon.
METAWORLD_MAX_PATH_LENGTH = 500
# SawyerXYZEnv.action_scale: an action of 1 moves the mocap target 1 cm.
METAWORLD_ACTION_SCALE = 0.01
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
ROBOT_MASK_OBS = "pointcloud_robot_mask"


# ---------------------------------------------------------------------------------------------------
# metaworld 3.0.0 x MuJoCo >= 3.3.1 compatibility


_METAWORLD_WELD_EQ_DATA = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 5.0])


def _reset_mocap_welds(self: SawyerMocapBase) -> None:
    """Meta-World's weld reset, writing only the 11 values it knows (anchor, relpose, torquescale)."""
    if self.model.nmocap > 0 and self.model.eq_data is not None:
        for i in range(self.model.eq_data.shape[0]):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_data[i, : len(_METAWORLD_WELD_EQ_DATA)] = _METAWORLD_WELD_EQ_DATA
    mujoco.mj_forward(self.model, self.data)


if not getattr(SawyerMocapBase.reset_mocap_welds, "_geodiff_patched", False):
    _reset_mocap_welds._geodiff_patched = True  # type: ignore[attr-defined]
    SawyerMocapBase.reset_mocap_welds = _reset_mocap_welds


# ---------------------------------------------------------------------------------------------------
# task names


def normalize_task_name(task: str) -> str:
    """``"metaworld-pick-place-v3"`` / ``" pick-place-v3 "`` -> ``"pick-place-v3"``; ValueError if unknown."""
    name = task.strip().removeprefix("metaworld-")
    if name not in TASK_DESCRIPTIONS:
        raise ValueError(
            f"Unknown Meta-World task {task!r}. Valid tasks ({len(ALL_TASKS)}): {', '.join(ALL_TASKS)}; "
            f"or a difficulty group: {', '.join(DIFFICULTY_TO_TASKS)}; or a comma-separated list of these."
        )
    return name


def resolve_task_groups(task: str) -> dict[str, list[str]]:
    """Parse ``task`` the way LeRobot's metaworld env does: ``{group: [task names]}``.

    ``"pick-place-v3,push-v3"`` -> ``{"pick-place-v3": ["pick-place-v3"], "push-v3": ["push-v3"]}``;
    ``"easy"`` -> ``{"easy": [... the easy tasks ...]}``.
    """
    groups = [part.strip() for part in task.split(",") if part.strip()]
    if not groups:
        raise ValueError("`task` must name at least one Meta-World task or difficulty group.")
    resolved: dict[str, list[str]] = {}
    for group in groups:
        if group in DIFFICULTY_TO_TASKS:
            resolved[group] = [normalize_task_name(name) for name in DIFFICULTY_TO_TASKS[group]]
        else:
            resolved[group] = [normalize_task_name(group)]
    return resolved


def task_description(task: str) -> str:
    """LeRobot's natural-language description of a Meta-World task (the policy's task text)."""
    return TASK_DESCRIPTIONS[normalize_task_name(task)]


# ---------------------------------------------------------------------------------------------------
# the gymnasium env


class MetaworldPointCloudEnv(gym.Env):
    """One Meta-World v3 MT1 task with depth point-cloud observations (see the module docstring).

    The simulator and its GL renderers are created on first ``reset`` (not in ``__init__``), like
    LeRobot's MetaworldEnv, so that AsyncVectorEnv workers each build their own GL context after
    they start instead of inheriting the parent's.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": METAWORLD_FPS}

    def __init__(
        self,
        task: str,
        *,
        num_points: int = 512,
        camera_names: Sequence[str] | str = ("corner2",),
        depth_height: int = 128,
        depth_width: int = 128,
        workspace_low: Sequence[float] = (-0.7, 0.2, -0.1),
        workspace_high: Sequence[float] = (0.7, 1.2, 0.8),
        table_z: float | None = None,
        table_margin: float = 0.005,
        pointcloud_rgb: bool = False,
        use_pixels: bool = False,
        image_height: int = 84,
        image_width: int = 84,
        render_height: int = 256,
        render_width: int = 256,
        episode_length: int = METAWORLD_MAX_PATH_LENGTH,
        lerobot_corner2_pose: bool = True,
        hide_table_walls: bool = True,
        terminate_on_success: bool = True,
        render_mode: str = "rgb_array",
    ):
        super().__init__()
        self.task = normalize_task_name(task)
        self.task_description = TASK_DESCRIPTIONS[self.task]
        if isinstance(camera_names, str):
            camera_names = [name.strip() for name in camera_names.split(",") if name.strip()]
        self.cloud_spec = PointCloudCameraSpec(
            camera_names=tuple(camera_names),
            height=depth_height,
            width=depth_width,
            workspace_low=tuple(float(v) for v in workspace_low),
            workspace_high=tuple(float(v) for v in workspace_high),
            table_z=table_z,
            table_margin=table_margin,
            num_points=num_points,
            use_rgb=pointcloud_rgb,
        )
        self.use_pixels = use_pixels
        self.image_size = (image_height, image_width)
        self.render_size = (render_height, render_width)
        if episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        # lerobot-eval reads this through env.call("_max_episode_steps") to bound its rollout loop.
        self._max_episode_steps = episode_length
        self.lerobot_corner2_pose = lerobot_corner2_pose
        self.hide_table_walls = hide_table_walls
        self.terminate_on_success = terminate_on_success
        self.render_mode = render_mode

        observation_spaces = {
            "pointcloud": spaces.Box(
                low=-np.inf, high=np.inf, shape=(num_points, self.cloud_spec.channels), dtype=np.float32
            ),
            "agent_pos": spaces.Box(low=-np.inf, high=np.inf, shape=(AGENT_POS_DIM,), dtype=np.float32),
            ROBOT_MASK_OBS: spaces.Box(low=0.0, high=1.0, shape=(num_points,), dtype=np.float32),
        }
        if use_pixels:
            observation_spaces["pixels"] = spaces.Box(
                low=0, high=255, shape=(image_height, image_width, 3), dtype=np.uint8
            )
        self.observation_space = spaces.Dict(observation_spaces)
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(ACTION_DIM,), dtype=np.float32)

        self._env = None
        self._cloud_renderer: DepthPointCloudRenderer | None = None
        self._rgb_renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._scene_option = mujoco.MjvOption()
        self._scene_option.sitegroup[:] = 0  # no goal / end-effector marker sites in images either
        self._scene_option.geomgroup[HIDDEN_GEOM_GROUP] = 1  # images keep the table walls
        self._raw_obs: np.ndarray | None = None

    # -- simulator -------------------------------------------------------------------------------

    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        benchmark = metaworld.MT1(self.task, seed=MT1_BENCHMARK_SEED)
        env = benchmark.train_classes[self.task]()
        env.set_task(benchmark.train_tasks[0])
        # set_task freezes the layout; unfreeze and draw it from the seeded RNG so reset(seed=s) picks it.
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        # Meta-World raises if stepped past max_path_length; only ever extend it.
        env.max_path_length = max(env.max_path_length, self._max_episode_steps)
        if self.lerobot_corner2_pose:
            env.model.cam_pos[env.model.camera("corner2").id] = LEROBOT_CORNER2_POSITION
        if self.hide_table_walls:
            wall_body = mujoco.mj_name2id(env.model, mujoco.mjtObj.mjOBJ_BODY, TABLE_WALL_BODY)
            # Only the visual group changes: collisions (contype/conaffinity) are untouched.
            env.model.geom_group[env.model.geom_bodyid == wall_body] = HIDDEN_GEOM_GROUP
        self._env = env
        self._cloud_renderer = DepthPointCloudRenderer(env.model, self.cloud_spec)
        self._robot = RobotBody(env.model, [ROBOT_ROOT_BODY])
        self._contacts = ContactMonitor(env.model, self._robot, table_body=TABLE_BODY)

    @property
    def unwrapped_metaworld(self):
        """The underlying Meta-World ``SawyerXYZEnv`` (built on first use)."""
        self._ensure_env()
        return self._env

    @property
    def raw_observation(self) -> np.ndarray:
        """The last full (39,) Meta-World observation (what its scripted policies consume)."""
        if self._raw_obs is None:
            raise RuntimeError("Call reset() first.")
        return self._raw_obs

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

    def _rgb(self, size: tuple[int, int], camera_name: str) -> np.ndarray:
        renderer = self._rgb_renderers.get(size)
        if renderer is None:
            model = self._env.model
            # No multisampling: with software (Mesa) EGL it dominates the cost of small images.
            samples, model.vis.quality.offsamples = model.vis.quality.offsamples, 0
            renderer = mujoco.Renderer(model, height=size[0], width=size[1])
            model.vis.quality.offsamples = samples
            self._rgb_renderers[size] = renderer
        renderer.update_scene(self._env.data, camera=camera_name, scene_option=self._scene_option)
        # Shadows and reflections cost ~200 ms a frame with software EGL (~25 ms without) and carry
        # no information a policy needs.
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        image = renderer.render()
        if camera_name == "corner2":
            # corner2's orientation renders upside down; LeRobot's metaworld env flips it the same way.
            image = np.ascontiguousarray(np.flip(image, (0, 1)))
        return image

    @property
    def table_height(self) -> float | None:
        """Table-top z used by the cloud's surface cut (estimated on the first frame unless fixed)."""
        return None if self._cloud_renderer is None else self._cloud_renderer.table_z

    def point_cloud(self) -> np.ndarray:
        """(P, C) float32 point cloud of the current state."""
        self._ensure_env()
        return self._cloud_renderer(self._env.data)

    def robot_point_mask(self, cloud: np.ndarray) -> np.ndarray:
        """(P,) float32 1/0: the cloud points on the robot itself, from its own geoms' poses
        (:meth:`RobotBody.point_mask`; no object state is read)."""
        self._ensure_env()
        return self._robot.point_mask(self._env.data, cloud).astype(np.float32)

    def robot_contacts(self) -> list[tuple[str, str]]:
        """The robot's contacts with anything but the manipulated object(s) and their support
        (:class:`ContactMonitor`): [(robot body, other body), ...]. A metric, not a policy input."""
        self._ensure_env()
        return self._contacts.hits(self._env.data)

    def _format_obs(self, raw_obs: np.ndarray) -> dict[str, np.ndarray]:
        cloud = self.point_cloud()
        observation = {
            "pointcloud": cloud,
            "agent_pos": np.asarray(raw_obs[:AGENT_POS_DIM], dtype=np.float32),
            ROBOT_MASK_OBS: self.robot_point_mask(cloud),
        }
        if self.use_pixels:
            observation["pixels"] = self._rgb(self.image_size, self.cloud_spec.camera_names[0])
        return observation

    # -- gym API -----------------------------------------------------------------------------------

    def simulate_reset(self, seed: int | None = None) -> np.ndarray:
        """Reset the simulator only (no rendering) and return the raw (39,) Meta-World observation.

        Same layout and state as :meth:`reset` with the same seed; used to roll out many candidate
        demonstrations cheaply before rendering the chosen ones.
        """
        self._ensure_env()
        super().reset(seed=seed)
        if seed is not None:
            self._env.seed(int(seed))
        raw_obs, _ = self._env.reset()
        self._raw_obs = np.asarray(raw_obs, dtype=np.float64)
        self._contacts.reset(self._env.data)
        return self._raw_obs

    def simulate_step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """:meth:`step` without rendering: (raw (39,) obs, reward, terminated, truncated, info)."""
        self._ensure_env()
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (ACTION_DIM,):
            raise ValueError(f"Expected an action of shape ({ACTION_DIM},), got {action.shape}")
        action = np.clip(action, -1.0, 1.0)
        raw_obs, reward, _, _, metaworld_info = self._env.step(action)
        self._raw_obs = np.asarray(raw_obs, dtype=np.float64)
        is_success = bool(metaworld_info.get("success", 0.0))
        terminated = is_success and self.terminate_on_success
        truncated = self._env.curr_path_length >= self._max_episode_steps and not terminated
        info = dict(metaworld_info)
        hits = self._contacts.hits(self._env.data)
        # Evaluation metric (simulator contacts), never a policy input: see ContactMonitor.
        info.update({"task": self.task, "is_success": is_success, "robot_collision": bool(hits),
                     "robot_collision_bodies": ";".join(sorted({f"{a}>{b}" for a, b in hits}))})
        if terminated or truncated:
            # lerobot-eval reads success from info["final_info"] when an episode ends.
            info["final_info"] = {"task": self.task, "is_success": is_success}
        return self._raw_obs, float(reward), terminated, truncated, info

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Draw a new layout; ``seed`` (if given) fixes it (see "Layouts and seeds")."""
        raw_obs = self.simulate_reset(seed)
        return self._format_obs(raw_obs), {"is_success": False, "task": self.task}

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply a (4,) action (clipped to [-1, 1]); the observation is rendered after the step."""
        raw_obs, reward, terminated, truncated, info = self.simulate_step(action)
        return self._format_obs(raw_obs), reward, terminated, truncated, info

    def render(self) -> np.ndarray:
        """(render_height, render_width, 3) uint8 RGB frame from the first camera (eval videos)."""
        self._ensure_env()
        return self._rgb(self.render_size, self.cloud_spec.camera_names[0])

    def close(self) -> None:
        if self._cloud_renderer is not None:
            self._cloud_renderer.close()
            self._cloud_renderer = None
        for renderer in self._rgb_renderers.values():
            renderer.close()
        self._rgb_renderers.clear()
        if self._env is not None:
            self._env.close()
            self._env = None


def create_metaworld_pc_envs(
    task: str,
    n_envs: int,
    gym_kwargs: dict[str, Any] | None = None,
    env_cls: Callable[[Sequence[Callable[[], Any]]], Any] | None = None,
) -> dict[str, dict[int, Any]]:
    """``{group: {task_id: vector_env}}`` of ``n_envs`` copies per task (LeRobot's metaworld layout)."""
    if env_cls is None or not callable(env_cls):
        raise ValueError("env_cls must be a callable that wraps a list of environment factory callables.")
    if not isinstance(n_envs, int) or n_envs <= 0:
        raise ValueError(f"n_envs must be a positive int; got {n_envs}.")
    gym_kwargs = dict(gym_kwargs or {})
    task_groups = resolve_task_groups(task)
    is_async = env_cls is gym.vector.AsyncVectorEnv
    out: dict[str, dict[int, Any]] = defaultdict(dict)
    cached_spaces = None
    for group, tasks in task_groups.items():
        for task_id, task_name in enumerate(tasks):
            factories = [
                (lambda name=task_name: MetaworldPointCloudEnv(task=name, **gym_kwargs)) for _ in range(n_envs)
            ]
            if is_async:
                # Deferred like LeRobot's metaworld env: only the task being evaluated holds workers.
                lazy = _LazyAsyncVectorEnv(factories, *(cached_spaces or (None, None, None)))
                cached_spaces = cached_spaces or (lazy.observation_space, lazy.action_space, lazy.metadata)
                out[group][task_id] = lazy
            else:
                out[group][task_id] = env_cls(factories)
    return {group: dict(task_map) for group, task_map in out.items()}


# ---------------------------------------------------------------------------------------------------
# the LeRobot env config


@EnvConfig.register_subclass("metaworld_pc")
@dataclass
class MetaworldPointCloudEnvConfig(EnvConfig):
    """``--env.type=metaworld_pc``: Meta-World v3 with depth point clouds (see the module docstring).

    Attributes:
        task: task name(s), e.g. ``pick-place-v3``, ``pick-place-v3,push-v3`` or ``easy``.
        fps: Meta-World's control rate (80 Hz), used for videos and datasets.
        episode_length: steps before truncation (Meta-World's horizon is 500).
        num_points: P, points per cloud.
        camera_names: comma-separated MuJoCo camera names whose clouds are merged.
        depth_height, depth_width: depth image size per camera, pixels.
        workspace_low, workspace_high: world-frame crop box, metres.
        table_z: table-top height, metres; None estimates it from the first depth frame.
        table_margin: points less than this far above the table top are dropped, metres.
        pointcloud_rgb: append rgb in [0, 1] to every point, (P, 6).
        use_pixels: also return an RGB image ``pixels`` (-> ``observation.image``).
        image_height, image_width: size of that image.
        render_height, render_width: size of ``render()`` frames (lerobot-eval videos).
        lerobot_corner2_pose: move ``corner2`` to (0.75, 0.075, 0.7) like LeRobot's metaworld env.
        hide_table_walls: keep the table's 12 cm rim out of the point cloud (it stays in images).
        terminate_on_success: end the episode at the first success (LeRobot's metaworld behaviour).
    """

    task: str = "pick-place-v3"
    fps: int = METAWORLD_FPS
    episode_length: int = METAWORLD_MAX_PATH_LENGTH
    num_points: int = 512
    camera_names: str = "corner2"
    depth_height: int = 128
    depth_width: int = 128
    workspace_low: tuple[float, float, float] = (-0.7, 0.2, -0.1)
    workspace_high: tuple[float, float, float] = (0.7, 1.2, 0.8)
    table_z: float | None = None
    table_margin: float = 0.005
    pointcloud_rgb: bool = False
    use_pixels: bool = False
    image_height: int = 84
    image_width: int = 84
    render_height: int = 256
    render_width: int = 256
    lerobot_corner2_pose: bool = True
    hide_table_walls: bool = True
    terminate_on_success: bool = True
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        resolve_task_groups(self.task)  # fail at config time on an unknown task name
        channels = 6 if self.pointcloud_rgb else 3
        # Filled here (not as field defaults) because shapes depend on the other fields; a config
        # reloaded from JSON arrives with them already set and they are recomputed identically.
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(AGENT_POS_DIM,)),
            # Not an image and not the robot state: LeRobot's dataset_to_policy_features types every
            # other "observation.*" key as STATE, so the env says the same.
            "pointcloud": PolicyFeature(type=FeatureType.STATE, shape=(self.num_points, channels)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE, "pointcloud": OBS_POINTCLOUD}
        if self.use_pixels:
            self.features["pixels"] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(self.image_height, self.image_width, 3)
            )
            self.features_map["pixels"] = OBS_IMAGE

    @property
    def gym_kwargs(self) -> dict:
        return {
            "num_points": self.num_points,
            "camera_names": self.camera_names,
            "depth_height": self.depth_height,
            "depth_width": self.depth_width,
            "workspace_low": tuple(self.workspace_low),
            "workspace_high": tuple(self.workspace_high),
            "table_z": self.table_z,
            "table_margin": self.table_margin,
            "pointcloud_rgb": self.pointcloud_rgb,
            "use_pixels": self.use_pixels,
            "image_height": self.image_height,
            "image_width": self.image_width,
            "render_height": self.render_height,
            "render_width": self.render_width,
            "episode_length": self.episode_length,
            "lerobot_corner2_pose": self.lerobot_corner2_pose,
            "hide_table_walls": self.hide_table_walls,
            "terminate_on_success": self.terminate_on_success,
        }

    def create_envs(self, n_envs: int, use_async_envs: bool = False):
        return create_metaworld_pc_envs(
            task=self.task,
            n_envs=n_envs,
            gym_kwargs=self.gym_kwargs,
            env_cls=_make_vec_env_cls(use_async_envs, n_envs),
        )
