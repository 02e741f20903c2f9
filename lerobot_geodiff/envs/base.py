"""What every MuJoCo point-cloud env of this package shares: the LeRobot-facing half.

:class:`MujocoPointCloudEnv` is a gymnasium env around one MuJoCo simulator whose observation is a
depth point cloud (:mod:`lerobot_geodiff.envs.pointcloud`), the robot's self-filter mask and
proprioception (``agent_pos``), optionally an RGB image; it owns the renderers, ``render`` /
``close``, the robot body and its contact metric (:mod:`lerobot_geodiff.envs.robot_body`) and the
``info`` of a step. A suite (``metaworld_pc``, ``adroit_pc``) adds only what differs: how its
simulator is built, stepped and reset, its proprioception, its camera tweaks, and its constants
(:attr:`ROBOT_ROOT_BODY`, :attr:`TABLE_BODY`).

:class:`PointCloudEnvConfig` is the shared :class:`~lerobot.envs.configs.EnvConfig` half: the
observation fields, the features LeRobot maps to ``observation.*``, ``gym_kwargs`` (every field the
env accepts, named once) and ``sim_settings`` (LeRobot 0.7's ``make_env`` builds the envs from it
through the simulator integration :mod:`lerobot_geodiff.envs.integration`).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE, OBS_STR

from lerobot_geodiff.calibration import Calibration, mujoco_depth_calibration
from lerobot_geodiff import depth_cloud  # a module object: depth_cloud imports envs.pointcloud
from lerobot_geodiff.features import (
    OBS_GOAL,
    OBS_POINTCLOUD,
    OBS_POINTCLOUD_ROBOT_MASK,
    camera_list,
    check_geometry_obs,
    depth_feature_key,
)
from lerobot_geodiff.envs import integration
from lerobot_geodiff.envs.pointcloud import RIM_WIDTH, DepthPointCloudRenderer, PointCloudCameraSpec
from lerobot_geodiff.envs.robot_body import ContactMonitor, RobotBody

# The env's name of the self-filter mask (LeRobot maps it to features.OBS_POINTCLOUD_ROBOT_MASK).
ROBOT_MASK_OBS = OBS_POINTCLOUD_ROBOT_MASK.removeprefix(f"{OBS_STR}.")


def depth_obs_key(camera_name: str) -> str:
    """The env observation of a camera's depth frame, ``images.<camera>_depth``:
    ``preprocess_observation`` passes it through as ``features.depth_feature_key(camera)``."""
    return depth_feature_key(camera_name).removeprefix(f"{OBS_STR}.")


def split_task_groups(
    task: str, groups: dict[str, Sequence[str]], normalize: Callable[[str], str], what: str
) -> dict[str, list[str]]:
    """Parse an ``--env.task`` string the way LeRobot's metaworld env does: ``{group: [task names]}``.

    A comma-separated list of task names (each its own group, normalized by ``normalize``) or
    group names (keys of ``groups``, any case); ``what`` names the accepted values in the error.
    """
    parts = [part.strip() for part in task.split(",") if part.strip()]
    if not parts:
        raise ValueError(f"`task` must name at least one {what}.")
    resolved: dict[str, list[str]] = {}
    for part in parts:
        members = groups.get(part, groups.get(part.lower()))
        resolved[part] = [normalize(name) for name in members] if members is not None else [normalize(part)]
    return resolved


@dataclass(frozen=True)
class TaskNames:
    """A suite's ``--env.task`` vocabulary: the task names it accepts and what they stand for.

    :meth:`normalize` strips white space, lower-cases unless ``case_sensitive``, returns the task of
    an ``aliases`` spelling, else removes ``prefixes`` in order; a name that is then no key of
    ``descriptions`` is a ValueError ``Unknown <suite> task '<task>'. <valid>``.
    :meth:`resolve_groups` is :func:`split_task_groups` over ``groups``; :meth:`description` is the
    task text given to the policy (``env.call("task_description")``).

    Attributes:
        suite: the suite's name in errors ("Adroit", "Meta-World").
        descriptions: task name -> its task text; the keys are the valid names.
        groups: group name -> its tasks (matched as written or lower-cased).
        valid: the error's sentence naming what is accepted.
        what: the accepted values in the error for an empty ``task``.
        prefixes: removed in this order (after the alias look-up).
        aliases: a stripped (and lower-cased) spelling -> its task name.
        case_sensitive: keep the name's case.
    """

    suite: str
    descriptions: Mapping[str, str]
    groups: Mapping[str, Sequence[str]]
    valid: str
    what: str
    prefixes: tuple[str, ...] = ()
    aliases: Mapping[str, str] = field(default_factory=dict)
    case_sensitive: bool = False

    def normalize(self, task: str) -> str:
        """The task name of one spelling (class docstring); ValueError if unknown."""
        name = task.strip() if self.case_sensitive else task.strip().lower()
        if name in self.aliases:
            return self.aliases[name]
        for prefix in self.prefixes:
            name = name.removeprefix(prefix)
        if name not in self.descriptions:
            raise ValueError(f"Unknown {self.suite} task {task!r}. {self.valid}")
        return name

    def resolve_groups(self, task: str) -> dict[str, list[str]]:
        """``{group: [task names]}`` of an ``--env.task`` string (:func:`split_task_groups`)."""
        return split_task_groups(task, self.groups, self.normalize, self.what)

    def description(self, task: str) -> str:
        """The natural-language text of a task (the policy's ``task`` input)."""
        return self.descriptions[self.normalize(task)]


class MujocoPointCloudEnv(gym.Env):
    """One MuJoCo task with depth point-cloud observations (see the module docstring).

    Subclasses implement :meth:`_build_simulator` (returning an object with ``.model`` / ``.data``
    and ``close()``), :meth:`agent_pos`, ``reset`` and ``step`` (calling :meth:`_after_reset` and
    :meth:`_step_info`). The simulator and its GL renderers are created on first use (not in
    ``__init__``), so AsyncVectorEnv workers each build their own GL context after they start.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}
    # The robot's root body (it and every body below it are the robot) and the table's body.
    ROBOT_ROOT_BODY: ClassVar[str]
    TABLE_BODY: ClassVar[str]
    # Draw RGB images without multisampling, shadows and reflections (~25 ms instead of ~200 ms a
    # frame with software EGL); False keeps MuJoCo's default look.
    FAST_RGB: ClassVar[bool] = False

    # The suite's defaults of the keyword arguments below (camera, crop box, horizon, ...).
    DEFAULTS: ClassVar[dict[str, Any]] = {}

    def __init__(
        self,
        *,
        action_dim: int,
        state_dim: int,
        num_points: int = 512,
        camera_names: Sequence[str] | str,
        depth_height: int = 128,
        depth_width: int = 128,
        workspace_low: Sequence[float],
        workspace_high: Sequence[float],
        table_z: float | None = None,
        table_margin: float = 0.005,
        rim_width: float = RIM_WIDTH,
        pointcloud_rgb: bool = False,
        geometry_obs: str = "cloud",
        depth_unit: str = "mm",
        use_pixels: bool = False,
        image_height: int = 84,
        image_width: int = 84,
        render_height: int = 256,
        render_width: int = 256,
        episode_length: int,
        terminate_on_success: bool = True,
        video: bool = False,
        goal_observable: bool = False,
        render_mode: str = "rgb_array",
    ):
        """Args (all keyword): action_dim, state_dim (the suite's sizes); num_points (P);
        camera_names (MuJoCo cameras whose clouds are merged, a sequence or comma-separated);
        depth_height / depth_width (pixels); workspace_low / workspace_high (crop box, m); table_z
        (table top, m; None = estimated on the first frame); table_margin (surface cut above it, m);
        rim_width (hole rims kept in that cut, m; 0: none);
        pointcloud_rgb (P, 6 clouds); geometry_obs ("cloud": ``pointcloud`` + the robot mask,
        "depth": the raw depth frames ``images.<camera>_depth`` (H, W, 1) float32 in
        ``depth_unit`` instead, "both"); depth_unit ("mm", what LeRobotDataset returns by default
        and GeoDiff's ``depth_unit`` default, or "m"); use_pixels + image_height / image_width (an RGB ``pixels``
        observation); render_height / render_width (``render()`` frames); episode_length
        (truncation); terminate_on_success; video (a ``pixels`` RGB frame of the render size in
        every observation, for LeRobot 0.7's eval videos; with ``use_pixels`` that image serves);
        goal_observable (a ``goal`` (3,) observation, the suite's :meth:`observed_goal`);
        render_mode ("rgb_array")."""
        super().__init__()
        self.geometry_obs = check_geometry_obs(geometry_obs)
        if depth_unit not in depth_cloud.DEPTH_UNITS:
            raise ValueError(f"`depth_unit` must be one of {sorted(depth_cloud.DEPTH_UNITS)}, got {depth_unit!r}.")
        self.depth_unit = depth_unit
        if isinstance(camera_names, str):
            camera_names = camera_list(camera_names)
        self.cloud_spec = PointCloudCameraSpec(
            camera_names=tuple(camera_names),
            height=depth_height,
            width=depth_width,
            workspace_low=tuple(float(v) for v in workspace_low),
            workspace_high=tuple(float(v) for v in workspace_high),
            table_z=table_z,
            table_margin=table_margin,
            rim_width=rim_width,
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
        self.terminate_on_success = terminate_on_success
        self.render_mode = render_mode
        self.action_dim = action_dim
        self.state_dim = state_dim

        observation_spaces = {"agent_pos": spaces.Box(low=-np.inf, high=np.inf, shape=(state_dim,), dtype=np.float32)}
        if self.geometry_obs != "depth":
            observation_spaces["pointcloud"] = spaces.Box(
                low=-np.inf, high=np.inf, shape=(num_points, self.cloud_spec.channels), dtype=np.float32
            )
            observation_spaces[ROBOT_MASK_OBS] = spaces.Box(low=0.0, high=1.0, shape=(num_points,), dtype=np.float32)
        if self.geometry_obs != "cloud":
            for name in self.cloud_spec.camera_names:
                observation_spaces[depth_obs_key(name)] = spaces.Box(
                    low=0.0, high=np.inf, shape=(depth_height, depth_width, 1), dtype=np.float32
                )
        self.goal_observable = goal_observable
        if goal_observable and type(self).observed_goal is MujocoPointCloudEnv.observed_goal:
            raise ValueError(f"goal_observable=true: {type(self).__name__} reports no goal position (its tasks' "
                             "goals are visible or have none).")
        if goal_observable:
            observation_spaces["goal"] = spaces.Box(low=-np.inf, high=np.inf, shape=(3,), dtype=np.float32)
        # The RGB ``pixels`` frame: the policy's image (use_pixels) or a video frame (video).
        self.pixels_size = self.image_size if use_pixels else self.render_size if video else None
        if self.pixels_size is not None:
            observation_spaces["pixels"] = spaces.Box(low=0, high=255, shape=(*self.pixels_size, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict(observation_spaces)
        self.action_space = spaces.Box(low=-1.0, high=1.0, shape=(action_dim,), dtype=np.float32)

        self._env = None
        self._cloud_renderer: DepthPointCloudRenderer | None = None
        self._rgb_renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._scene_option = mujoco.MjvOption()
        self._scene_option.sitegroup[:] = 0  # no goal / marker sites in images either
        self._raw_obs: np.ndarray | None = None

    # -- simulator -------------------------------------------------------------------------------

    def _build_simulator(self):
        """The suite's simulator (with ``.model``, ``.data``, ``close()``), built on first use."""
        raise NotImplementedError

    def _ensure_env(self) -> None:
        if self._env is not None:
            return
        env = self._build_simulator()
        self._env = env
        self._cloud_renderer = DepthPointCloudRenderer(env.model, self.cloud_spec)
        self._robot = RobotBody(env.model, [self.ROBOT_ROOT_BODY])
        self._contacts = ContactMonitor(env.model, self._robot, table_body=self.TABLE_BODY)
        self._contacts.watch_substeps(env)  # contacts of every simulator substep, not the last only

    @property
    def simulator(self):
        """The suite's simulator (:meth:`_build_simulator`'s object), built on first use; each
        suite also names it (``unwrapped_metaworld``, ``unwrapped_adroit``)."""
        self._ensure_env()
        return self._env

    @property
    def model(self) -> mujoco.MjModel:
        return self.simulator.model

    @property
    def data(self) -> mujoco.MjData:
        return self.simulator.data

    @property
    def raw_observation(self) -> np.ndarray:
        """The suite's last full observation (what its experts consume; diagnostics only)."""
        if self._raw_obs is None:
            raise RuntimeError("Call reset() first.")
        return self._raw_obs

    # -- observations ----------------------------------------------------------------------------

    def _postprocess_image(self, image: np.ndarray, camera_name: str) -> np.ndarray:
        """Hook for a camera whose image needs fixing (Meta-World's upside-down corner2)."""
        return image

    def _rgb(self, size: tuple[int, int], camera_name: str) -> np.ndarray:
        renderer = self._rgb_renderers.get(size)
        if renderer is None:
            model = self._env.model
            samples = model.vis.quality.offsamples
            if self.FAST_RGB:
                # No multisampling: with software (Mesa) EGL it dominates the cost of small images.
                model.vis.quality.offsamples = 0
            renderer = mujoco.Renderer(model, height=size[0], width=size[1])
            model.vis.quality.offsamples = samples
            self._rgb_renderers[size] = renderer
        renderer.update_scene(self._env.data, camera=camera_name, scene_option=self._scene_option)
        if self.FAST_RGB:
            # Shadows and reflections carry no information a policy needs.
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        return self._postprocess_image(renderer.render(), camera_name)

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

    def depth_frames(self, rendered: bool = False) -> dict[str, np.ndarray]:
        """``images.<camera>_depth`` -> (H, W, 1) float32 planar depth in ``depth_unit`` of the
        current state, the frames the cloud is unprojected from (``rendered``: the ones the last
        :meth:`point_cloud` call rendered, no second render)."""
        self._ensure_env()
        renderer = self._cloud_renderer
        scale = np.float32(1.0 / depth_cloud.DEPTH_UNITS[self.depth_unit])
        frames = {}
        for name, camera_id in zip(self.cloud_spec.camera_names, renderer.camera_ids, strict=True):
            depth = renderer.last_depth[camera_id] if rendered else renderer.depth_frame(self._env.data, camera_id)
            frames[depth_obs_key(name)] = (depth.astype(np.float32) * scale)[..., None]
        return frames

    def depth_calibration(self) -> Calibration:
        """The calibration of the depth frames (``calibration.mujoco_depth_calibration``, keyed by
        ``observation.images.<camera>_depth``, world frame): the file a depth dataset of this env
        carries and a depth-trained policy's preprocessor holds. Needs a reset env."""
        if self._raw_obs is None:
            raise RuntimeError("Call reset() first: the camera poses are read from the simulator state.")
        spec = self.cloud_spec
        return mujoco_depth_calibration(self._env.model, self._env.data, spec.camera_names, spec.height, spec.width)

    def agent_pos(self) -> np.ndarray:
        """(state_dim,) float32 proprioception of the current state."""
        raise NotImplementedError

    def observation(self) -> dict[str, np.ndarray]:
        """The observation dict of the current simulator state (``geometry_obs`` picks the cloud,
        the depth frames or both; "both" renders once)."""
        observation = {"agent_pos": self.agent_pos()}
        if self.geometry_obs != "depth":
            cloud = self.point_cloud()
            observation.update({"pointcloud": cloud, ROBOT_MASK_OBS: self.robot_point_mask(cloud)})
        if self.geometry_obs != "cloud":
            observation.update(self.depth_frames(rendered=self.geometry_obs == "both"))
        if self.goal_observable:
            observation["goal"] = self.observed_goal()
        if self.pixels_size is not None:
            observation["pixels"] = self._rgb(self.pixels_size, self.cloud_spec.camera_names[0])
        return observation

    def observed_goal(self) -> np.ndarray:
        """(3,) float32 goal position the suite's observation reports (``goal_observable``)."""
        raise ValueError(f"{type(self).__name__} has no observable goal position (goal_observable=False).")

    # -- gym API helpers -------------------------------------------------------------------------

    def _check_action(self, action: np.ndarray) -> np.ndarray:
        """The (A,) float32 action clipped to [-1, 1]; ValueError on another shape."""
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (self.action_dim,):
            raise ValueError(f"Expected an action of shape ({self.action_dim},), got {action.shape}")
        return np.clip(action, -1.0, 1.0)

    def _after_reset(self) -> dict[str, Any]:
        """Called by a suite's reset once the simulator is reset: fixes the contact metric's
        allowed geoms and returns the reset ``info``."""
        self._contacts.reset(self._env.data)
        self._contact_steps = 0
        self._object_contact_steps = 0
        return {"is_success": False, "task": self.task}

    def _step_info(self, sim_info: dict[str, Any], elapsed_steps: int) -> tuple[bool, bool, dict[str, Any]]:
        """(terminated, truncated, info) of a step from the simulator's ``info`` (its ``success``)."""
        is_success = bool(sim_info.get("success", False))
        terminated = is_success and self.terminate_on_success
        truncated = elapsed_steps >= self._max_episode_steps and not terminated
        info = dict(sim_info)
        hits = self._contacts.hits(self._env.data)
        # Evaluation metric (simulator contacts), never a policy input: see ContactMonitor.
        carried = self._contacts.object_hits(self._env.data)  # a carried object against a fixture
        self._contact_steps += bool(hits)
        self._object_contact_steps += bool(carried)
        info.update({"task": self.task, "is_success": is_success, "robot_collision": bool(hits),
                     "robot_collision_bodies": ";".join(sorted({f"{a}>{b}" for a, b in hits})),
                     "object_collision": bool(carried),
                     "object_collision_bodies": ";".join(sorted({f"{a}>{b}" for a, b in carried})),
                     # LeRobot 0.7 keeps each episode's last value of these (integration module docstring).
                     "metrics": {"contact_steps": float(self._contact_steps),
                                 "contact_collided": float(self._contact_steps > 0),
                                 "object_contact_steps": float(self._object_contact_steps),
                                 "object_contact_collided": float(self._object_contact_steps > 0)}})
        if terminated or truncated:
            # lerobot-eval reads success from info["final_info"] when an episode ends.
            info["final_info"] = {"task": self.task, "is_success": is_success}
        return terminated, truncated, info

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


@dataclass
class PointCloudEnvConfig(EnvConfig):
    """The shared fields of a point-cloud env type (each suite sets its own defaults).

    Attributes:
        episode_length: steps before truncation.
        num_points: P, points per cloud.
        camera_names: comma-separated MuJoCo camera names whose clouds are merged.
        depth_height, depth_width: depth image size per camera, pixels.
        workspace_low, workspace_high: world-frame crop box, metres.
        table_margin: points less than this far above the table top are dropped, metres.
        rim_width: except the surface points within this xy distance of a hole in it (its rim,
            ``envs.pointcloud.surface_cut_mask``), metres; 0 drops the whole surface.
        pointcloud_rgb: append rgb in [0, 1] to every point, (P, 6).
        geometry_obs: "cloud" (``observation.pointcloud`` + robot mask), "depth" (the raw depth
            frames ``observation.images.<camera>_depth``, (H, W, 1) float32 in ``depth_unit``, for
            a policy whose preprocessor builds the cloud, e.g. GeoDiff trained on a depth
            dataset) or "both".
        depth_unit: "mm" (LeRobotDataset's default depth output, GeoDiff's default) or "m".
        use_pixels: also return an RGB image ``pixels`` (-> ``observation.image``).
        image_height, image_width: size of that image.
        render_height, render_width: size of ``render()`` frames (lerobot-eval videos).
        terminate_on_success: end the episode at the first success.
        video: add an RGB frame of ``render_height`` x ``render_width`` to every observation
            (``pixels`` -> ``observation.image``; with ``use_pixels`` the policy's image
            (``image_height`` x ``image_width``) is the video frame). LeRobot 0.7's ``lerobot-eval`` draws its episode videos (10 a run) from
            the observation's RGB frame, so the config's default is on; the env class's is off.
        goal_observable: add the task's goal position, ``goal`` (3,) -> ``observation.goal``
            (:meth:`MujocoPointCloudEnv.observed_goal` says where each suite reads it).
    """

    episode_length: int = 200
    num_points: int = 512
    camera_names: str = ""
    depth_height: int = 128
    depth_width: int = 128
    workspace_low: tuple[float, float, float] = (-0.5, -0.5, -0.1)
    workspace_high: tuple[float, float, float] = (0.5, 0.5, 0.9)
    table_margin: float = 0.005
    rim_width: float = RIM_WIDTH
    pointcloud_rgb: bool = False
    geometry_obs: str = "cloud"
    depth_unit: str = "mm"
    use_pixels: bool = False
    image_height: int = 84
    image_width: int = 84
    render_height: int = 256
    render_width: int = 256
    terminate_on_success: bool = True
    video: bool = True
    goal_observable: bool = False
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    # The suite's gym env class and how its task string resolves into groups (set per suite).
    env_class: ClassVar[type[MujocoPointCloudEnv]]
    # What an action commands (LeRobot's SimConfig.control_mode: "delta", "position", "eef_pose")
    # and the body a sim robot records in a dataset.
    control_mode: ClassVar[str]
    robot_type: ClassVar[str]

    @staticmethod
    def resolve_task_groups(task: str) -> dict[str, list[str]]:
        raise NotImplementedError

    def _set_features(self, action_dim: int, state_dim: int) -> None:
        """Fill ``features`` / ``features_map`` (shapes depend on the other fields; a config
        reloaded from JSON arrives with them set and they are recomputed identically)."""
        channels = 6 if self.pointcloud_rgb else 3
        check_geometry_obs(self.geometry_obs)
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
        }
        self.features_map = {ACTION: ACTION, "agent_pos": OBS_STATE}
        if self.geometry_obs != "depth":
            # Not an image and not the robot state: LeRobot's dataset_to_policy_features types every
            # other "observation.*" key as STATE, so the env says the same.
            self.features["pointcloud"] = PolicyFeature(type=FeatureType.STATE, shape=(self.num_points, channels))
            self.features_map["pointcloud"] = OBS_POINTCLOUD
        if self.geometry_obs != "cloud":
            for name in camera_list(self.camera_names):
                self.features[depth_obs_key(name)] = PolicyFeature(
                    type=FeatureType.VISUAL, shape=(self.depth_height, self.depth_width, 1)
                )
                self.features_map[depth_obs_key(name)] = depth_feature_key(name)
        if self.goal_observable:
            self.features["goal"] = PolicyFeature(type=FeatureType.STATE, shape=(3,))
            self.features_map["goal"] = OBS_GOAL
        if self.use_pixels or self.video:
            size = (self.image_height, self.image_width) if self.use_pixels else (self.render_height, self.render_width)
            self.features["pixels"] = PolicyFeature(type=FeatureType.VISUAL, shape=(*size, 3))
            self.features_map["pixels"] = OBS_IMAGE

    @property
    def gym_kwargs(self) -> dict:
        """Every field the env's constructor accepts (tuples for the crop box)."""
        accepted = set(inspect.signature(MujocoPointCloudEnv.__init__).parameters)
        accepted |= set(inspect.signature(self.env_class.__init__).parameters)
        kwargs = {f.name: getattr(self, f.name) for f in fields(self) if f.name in accepted and f.name != "task"}
        for name in ("workspace_low", "workspace_high"):
            if name in kwargs:
                kwargs[name] = tuple(kwargs[name])
        return kwargs

    def sim_settings(self) -> dict[str, Any]:
        """LeRobot 0.7's simulator settings of this config (``lerobot.envs.make_env`` builds every
        env from them): the integration :data:`~lerobot_geodiff.envs.integration.SIM_TYPE`, the
        task string, the suite's control rate and mode, and the env's keyword arguments."""
        return {
            "type": integration.SIM_TYPE,
            "task": self.task,
            "fps": self.fps,
            "control_mode": self.control_mode,
            "robot_type": self.robot_type,
            "kwargs": {"suite": self.type, "gym_kwargs": self.gym_kwargs},
        }
