"""Pre/post-processor pipelines of the GeoDiff policy.

Preprocessor: rename -> add batch dim -> [depth maps -> point cloud, when the config names
``depth_keys``] -> geometric features (computed from the cloud when the observation lacks them,
i.e. in a live env; datasets store them) -> device -> normalize.
Postprocessor: unnormalize -> cpu.

The depth maps, the point cloud, its robot mask and the geometric features are excluded from
LeRobot's normalizer on purpose (depth: the cloud step needs metric depth):
its stats for a (P, 3) cloud are per point *index*, which is meaningless for an unordered set,
and the physics terms need metres. The model normalizes them per xyz channel itself.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.configs.types import FeatureType
from lerobot.processor import (
    NormalizerProcessorStep,
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.utils.constants import OBS_STATE

from lerobot_geodiff import depth_cloud, geometry
from lerobot_geodiff.calibration import CALIBRATION_RELPATH, Calibration
from lerobot_geodiff.configuration_geodiff import GEOMETRY_CONFIG_FIELDS, GeodiffConfig, check_ee_source
from lerobot_geodiff.features import OBS_GEOMETRY, OBS_POINTCLOUD, OBS_POINTCLOUD_ROBOT_MASK
from lerobot_geodiff.input_checks import GeodiffInputError, check_pointcloud_shape

logger = logging.getLogger(__name__)



DEPTH_STEP_NAME = "geodiff_depth_to_pointcloud"


def _depth_frames(value: Any, key: str, height: int, width: int) -> tuple[tuple[int, ...], np.ndarray]:
    """Split a depth tensor into its leading dims and (F, H, W) frames (numpy, input dtype).

    Accepted: (..., H, W), (..., 1, H, W) (LeRobot's channel-first image features) and
    (..., H, W, 1) (cameras' HWC frames), with >= 1 leading dim (the batch): a size-1 dim right
    before (H, W) is the channel. Integer depth (RealSense uint16 millimetres) is read exactly.
    """
    tensor = torch.as_tensor(value).detach().cpu()
    shape = tuple(tensor.shape)
    if shape[-2:] == (height, width):
        lead = shape[:-3] if len(shape) >= 4 and shape[-3] == 1 else shape[:-2]
    elif shape[-3:] == (height, width, 1):
        lead = shape[:-3]
    else:
        raise GeodiffInputError(
            f"`{key}` has shape {shape}; its calibration is {width} x {height} (W x H), so it must be "
            f"(B, [S,] {height}, {width}), (B, [S,] 1, {height}, {width}) or (B, [S,] {height}, {width}, 1)."
        )
    if len(lead) == 0 or math.prod(lead) == 0:
        raise GeodiffInputError(f"`{key}` has shape {shape}: it needs a batch dim B >= 1 before the image.")
    if tensor.dtype.is_floating_point:
        array = tensor.float().numpy() if tensor.dtype in (torch.bfloat16, torch.float16) else tensor.numpy()
    else:
        array = tensor.to(torch.int64).numpy()
    return lead, array.reshape(-1, height, width)


@ProcessorStepRegistry.register(name=DEPTH_STEP_NAME)
@dataclass
class DepthToPointCloudProcessorStep(ObservationProcessorStep):
    """Writes ``pointcloud_key`` (B, [S,] P, 3) float32, robot-base metres, from depth features.

    Per frame: ``depth_cloud.depth_frames_to_cloud`` (unproject with each camera's calibration,
    fuse the cameras in ``depth_keys`` order, crop to ``workspace_low < p < workspace_high``, remove
    the support plane, farthest-point sample ``num_points``). Depth tensors: see
    :func:`_depth_frames`; every key must share the leading dims. ``depth_unit`` ("m" or "mm") is
    the unit of the frames as they reach the policy: LeRobotDataset returns depth in
    ``--dataset.depth_output_unit`` (default "mm") when the feature info records its
    ``depth_unit``, and LeRobot's cameras read uint16 millimetres.

    The cloud replaces a cloud already in the observation (a dataset storing both); the stored
    ``observation.pointcloud_robot_mask`` and ``geometry_key`` then belong to the other cloud and
    are dropped, so the geometry step recomputes the features from this cloud.

    ``calibration`` is the calibration file's content (``Calibration.to_dict()``), so the saved
    preprocessor carries it and a rollout uses the training calibration. ``cache_size`` > 0 keeps
    the clouds of that many distinct frames (keyed by a BLAKE2b digest of the raw frames of all
    cameras; about 12 * P bytes each), so training pays the conversion once per frame.
    """

    depth_keys: tuple[str, ...] = ()
    calibration: dict[str, Any] = field(default_factory=dict)
    depth_unit: str = "mm"
    pointcloud_key: str = "observation.pointcloud"
    geometry_key: str = "observation.geometry"
    num_points: int = 512
    workspace_low: tuple[float, float, float] = (-0.7, 0.21, -0.1)
    workspace_high: tuple[float, float, float] = (0.7, 1.2, 0.8)
    support_plane_removal: bool = True
    # ``dataclasses.asdict(depth_cloud.SupportPlaneParams)``.
    support_plane: dict[str, Any] = field(default_factory=lambda: dataclasses.asdict(depth_cloud.SupportPlaneParams()))
    cache_size: int = 0

    def __post_init__(self):
        self.depth_keys = tuple(self.depth_keys)
        if not self.depth_keys:
            raise ValueError(f"{type(self).__name__} needs at least one depth key.")
        if self.depth_unit not in depth_cloud.DEPTH_UNITS:
            raise ValueError(f"`depth_unit` must be one of {sorted(depth_cloud.DEPTH_UNITS)}, got {self.depth_unit!r}.")
        if self.num_points < 1 or self.cache_size < 0:
            raise ValueError(f"`num_points` must be >= 1 and `cache_size` >= 0, got {self.num_points}, {self.cache_size}.")
        self.workspace_low = tuple(float(v) for v in self.workspace_low)
        self.workspace_high = tuple(float(v) for v in self.workspace_high)
        if len(self.workspace_low) != 3 or len(self.workspace_high) != 3 or not all(
            lo < hi for lo, hi in zip(self.workspace_low, self.workspace_high)
        ):
            raise ValueError(f"workspace box needs low < high per axis, got {self.workspace_low}..{self.workspace_high}.")
        self._calibration = Calibration.from_dict(self.calibration, "the depth step's calibration")
        for key in self.depth_keys:
            self._calibration.camera(key, "the depth step's calibration")
        params = {k: tuple(v) if isinstance(v, list) else v for k, v in self.support_plane.items()}
        params.setdefault("rim_width", 0.0)  # a step saved before hole rims were kept cut the whole plane
        self._plane = depth_cloud.SupportPlaneParams(**params)
        self._cache: OrderedDict[bytes, np.ndarray] = OrderedDict()

    def frame_cloud(self, frames: dict[str, np.ndarray]) -> np.ndarray:
        """(P, 3) float32 cloud of one frame; ``frames``: key -> (H, W) depth in ``depth_unit``."""
        digest = None
        if self.cache_size:
            hasher = hashlib.blake2b(digest_size=16)
            for key in self.depth_keys:
                hasher.update(frames[key].dtype.str.encode())
                hasher.update(np.ascontiguousarray(frames[key]).data)
            digest = hasher.digest()
            cached = self._cache.get(digest)
            if cached is not None:
                self._cache.move_to_end(digest)
                return cached
        depths_m = {key: depth_cloud.depth_to_metres(frames[key], self.depth_unit) for key in self.depth_keys}
        cloud = depth_cloud.depth_frames_to_cloud(
            depths_m, self._calibration, self.num_points, self.workspace_low, self.workspace_high,
            self._plane if self.support_plane_removal else None,
        )
        if digest is not None:
            self._cache[digest] = cloud
            if len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return cloud

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        missing = [key for key in self.depth_keys if key not in observation]
        if missing:
            raise GeodiffInputError(
                f"GeoDiff's depth step needs {missing} (depth_keys {list(self.depth_keys)}); observation keys: "
                f"{sorted(k for k in observation if isinstance(k, str))}. In a point-cloud env: --env.geometry_obs=depth."
            )
        lead, frames = None, {}
        for key in self.depth_keys:
            camera = self._calibration.cameras[key]
            key_lead, frames[key] = _depth_frames(observation[key], key, camera.height, camera.width)
            if lead is not None and key_lead != lead:
                raise GeodiffInputError(
                    f"Depth features disagree on their leading dims: `{self.depth_keys[0]}` has {lead}, `{key}` {key_lead}."
                )
            lead = key_lead
        clouds = np.stack([
            self.frame_cloud({key: frames[key][index] for key in self.depth_keys}) for index in range(math.prod(lead))
        ])
        observation = dict(observation)
        if self.pointcloud_key in observation:
            observation.pop(OBS_POINTCLOUD_ROBOT_MASK, None)
            observation.pop(self.geometry_key, None)
        # On the CPU, where the geometry step clusters it; the pipeline's device step moves it once
        # (depth maps on a GPU, e.g. after lerobot-train's GPU augmentation, came down once above).
        observation[self.pointcloud_key] = torch.from_numpy(clouds).reshape(*lead, self.num_points, 3)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {
            "depth_keys": list(self.depth_keys),
            "calibration": self._calibration.to_dict(),
            "depth_unit": self.depth_unit,
            "pointcloud_key": self.pointcloud_key,
            "geometry_key": self.geometry_key,
            "num_points": self.num_points,
            "workspace_low": list(self.workspace_low),
            "workspace_high": list(self.workspace_high),
            "support_plane_removal": self.support_plane_removal,
            "support_plane": json.loads(json.dumps(dataclasses.asdict(self._plane))),
            "cache_size": self.cache_size,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = features.setdefault(PipelineFeatureType.OBSERVATION, {})
        obs[self.pointcloud_key] = PolicyFeature(type=FeatureType.STATE, shape=(self.num_points, 3))
        return features


@ProcessorStepRegistry.register(name="geodiff_geometric_features")
@dataclass
class GeometricFeaturesProcessorStep(ObservationProcessorStep):
    """Adds ``geometry_key`` = ``geometry.geometric_features_batch(cloud, ee xyz)`` when absent.

    Runs before normalization, so the cloud and the state are in metres. Clustering runs on the
    CPU (scikit-learn DBSCAN); the cloud is (B, P, 3) from a vector env or (B, S, P, 3).
    Datasets store ``geometry_key`` per frame, so in training this step passes batches through.

    End-effector xyz (metres, the cloud's frame), ``ee_from``:
        ``"state"``: ``observation.state[..., state_position_slice]``.
        ``"kinematics"``: forward kinematics of the joint positions
            ``observation.state[..., ee_joint_slice]`` (degrees, LeRobot's motor convention) with
            ``lerobot.model.kinematics.RobotKinematics(ee_urdf_path, ee_frame, ee_joint_names)``
            (needs placo: ``pip install 'lerobot[placo-dep]'``); translation of the frame's pose.

    ``target_rule``: the target rule (``geometry.TARGET_RULE_VERSION``) the policy's training
    features were made under, saved with the checkpoint; None: a checkpoint saved before the field
    (rule 1). With a gripper opening in the state, another rule than this version's is logged as a
    warning: closed-gripper frames with a fixture at the claws get other features than in training.
    """

    pointcloud_key: str = OBS_POINTCLOUD
    geometry_key: str = OBS_GEOMETRY
    state_position_slice: tuple[int, int] = (0, 3)
    # ``dataclasses.asdict(GeometryParams)``; saved with the checkpoint, so eval clusters exactly
    # like the dataset did.
    geometry_params: dict[str, Any] = field(default_factory=lambda: dataclasses.asdict(geometry.GeometryParams()))
    ee_from: str = "state"
    ee_urdf_path: str | None = None
    ee_frame: str = "gripper_frame_link"
    ee_joint_names: tuple[str, ...] | None = None
    ee_joint_slice: tuple[int, int] | None = None
    target_rule: int | None = None

    def __post_init__(self):
        params = {k: tuple(v) if isinstance(v, list) else v for k, v in self.geometry_params.items()}
        self._params = geometry.GeometryParams(**params)
        trained = 1 if self.target_rule is None else int(self.target_rule)
        if self._params.gripper_state_index is not None and trained != geometry.TARGET_RULE_VERSION:
            logger.warning(
                "GeoDiff: this policy's geometry features were trained under target rule %d, this version computes "
                "rule %d (geometry.TARGET_RULE_VERSION): a closed gripper with a fixture at its claws gets another "
                "c_target than in training. Retrain on demos recorded with this version for the same features.",
                trained, geometry.TARGET_RULE_VERSION,
            )
        check_ee_source(self.ee_from, self.ee_urdf_path, self.ee_joint_slice)
        self.state_position_slice = tuple(self.state_position_slice)
        self.ee_joint_names = None if self.ee_joint_names is None else tuple(self.ee_joint_names)
        self.ee_joint_slice = None if self.ee_joint_slice is None else tuple(self.ee_joint_slice)
        self._kinematics = None

    def _state_columns(self) -> tuple[int, int]:
        return self.state_position_slice if self.ee_from == "state" else self.ee_joint_slice

    def end_effector_positions(self, state: torch.Tensor) -> torch.Tensor:
        """(R, 3) end-effector xyz of (R, state_dim) states (see the class docstring)."""
        start, stop = self._state_columns()
        if self.ee_from == "state":
            return state[:, start:stop]
        if self._kinematics is None:
            self._kinematics = make_robot_kinematics(self.ee_urdf_path, self.ee_frame, self.ee_joint_names)
        joints = state[:, start:stop].detach().cpu().double().numpy()
        positions = np.stack([np.asarray(self._kinematics.forward_kinematics(q))[:3, 3] for q in joints])
        return torch.as_tensor(positions, dtype=state.dtype, device=state.device)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if self.geometry_key in observation:
            return observation
        if self.pointcloud_key not in observation:
            raise GeodiffInputError(
                f"GeoDiff needs `{self.pointcloud_key}` to compute `{self.geometry_key}`; observation keys: "
                f"{sorted(k for k in observation if isinstance(k, str))}."
            )
        if OBS_STATE not in observation:
            raise GeodiffInputError(f"GeoDiff needs `{OBS_STATE}` (end-effector position) to compute `{self.geometry_key}`.")
        cloud = torch.as_tensor(observation[self.pointcloud_key])
        check_pointcloud_shape(cloud, self.pointcloud_key, allow_empty=True)  # (B, [S,] P, 3), B >= 1
        state = torch.as_tensor(observation[OBS_STATE])
        start, stop = self._state_columns()
        if tuple(state.shape[:-1]) != tuple(cloud.shape[:-2]) or state.ndim == 0 or state.shape[-1] < stop:
            raise GeodiffInputError(
                f"`{OBS_STATE}` has shape {tuple(state.shape)}; with `{self.pointcloud_key}` of shape "
                f"{tuple(cloud.shape)} it must be {tuple(cloud.shape[:-2])} + (state_dim >= {stop},)."
            )
        lead_shape, num_points = cloud.shape[:-2], cloud.shape[-2]
        rows = math.prod(lead_shape)  # explicit sizes: a 0-point cloud has 0 elements
        flat_cloud = cloud.reshape(rows, num_points, 3)
        flat_state = state.reshape(rows, state.shape[-1])
        flat_ee = self.end_effector_positions(flat_state)
        robot_mask = observation.get(OBS_POINTCLOUD_ROBOT_MASK)
        if robot_mask is not None:
            robot_mask = torch.as_tensor(robot_mask)
            if tuple(robot_mask.shape) != tuple(cloud.shape[:-1]):
                raise GeodiffInputError(
                    f"`{OBS_POINTCLOUD_ROBOT_MASK}` has shape {tuple(robot_mask.shape)}; it must be one flag per "
                    f"point of `{self.pointcloud_key}` {tuple(cloud.shape)}: {tuple(cloud.shape[:-1])}."
                )
            robot_mask = robot_mask.reshape(rows, num_points)
        index = self._params.gripper_state_index
        if index is not None and index >= flat_state.shape[-1]:
            raise GeodiffInputError(
                f"gripper_state_index={index} but `{OBS_STATE}` has {flat_state.shape[-1]} entries; set "
                "--policy.gripper_state_index to the gripper's entry, or null when the state has none."
            )
        opening = None if index is None else flat_state[:, index]
        features = geometry.geometric_features_batch(flat_cloud, flat_ee, self._params, robot_mask, opening)
        observation = dict(observation)
        observation[self.geometry_key] = features.reshape(*lead_shape, features.shape[-1]).to(cloud.device)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {
            "pointcloud_key": self.pointcloud_key,
            "geometry_key": self.geometry_key,
            "state_position_slice": list(self.state_position_slice),
            "geometry_params": json.loads(json.dumps(dataclasses.asdict(self._params))),
            "ee_from": self.ee_from,
            "ee_urdf_path": self.ee_urdf_path,
            "ee_frame": self.ee_frame,
            "ee_joint_names": None if self.ee_joint_names is None else list(self.ee_joint_names),
            "ee_joint_slice": None if self.ee_joint_slice is None else list(self.ee_joint_slice),
            "target_rule": self.target_rule,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = features.get(PipelineFeatureType.OBSERVATION, {})
        if self.pointcloud_key in obs and self.geometry_key not in obs:
            obs[self.geometry_key] = PolicyFeature(
                type=FeatureType.STATE, shape=(geometry.geometric_feature_dim(self._params.max_clusters),)
            )
        return features


def make_robot_kinematics(urdf_path: str, frame: str, joint_names: tuple[str, ...] | None):
    """``lerobot.model.kinematics.RobotKinematics`` with an ImportError that says what to install."""
    from lerobot.model import kinematics

    if not Path(urdf_path).is_file():
        raise FileNotFoundError(f"`ee_urdf_path` {urdf_path} does not exist (GeoDiff's end-effector kinematics).")
    try:
        return kinematics.RobotKinematics(urdf_path, target_frame_name=frame,
                                          joint_names=None if joint_names is None else list(joint_names))
    except ImportError as err:
        raise ImportError(
            f"GeoDiff `ee_from='kinematics'` uses lerobot.model.kinematics.RobotKinematics, which needs placo: "
            f"pip install 'lerobot[placo-dep]'. Or record the end-effector xyz in observation.state and use "
            f"`ee_from='state'` with `state_position_slice`. ({err})"
        ) from err


def geometry_step(config: GeodiffConfig) -> GeometricFeaturesProcessorStep:
    """The GeometricFeaturesProcessorStep that ``config`` describes."""
    return GeometricFeaturesProcessorStep(
        pointcloud_key=config.pointcloud_key,
        geometry_key=config.geometry_key,
        state_position_slice=tuple(config.state_position_slice),
        geometry_params=dataclasses.asdict(config.geometry_params()),
        ee_from=config.ee_from,
        ee_urdf_path=config.ee_urdf_path,
        ee_frame=config.ee_frame,
        ee_joint_names=config.ee_joint_names,
        ee_joint_slice=config.ee_joint_slice,
        target_rule=geometry.TARGET_RULE_VERSION,
    )


def geometry_step_config(config: GeodiffConfig) -> dict[str, Any]:
    """The ``get_config()`` of the GeometricFeaturesProcessorStep that ``config`` describes."""
    return geometry_step(config).get_config()


def geometry_step_mismatches(step_config: dict[str, Any], config: GeodiffConfig) -> dict[str, tuple[Any, Any]]:
    """Policy-config fields on which a saved geometry step config disagrees with ``config``:
    ``{config field: (config value, step value)}`` (JSON values: lists for tuples)."""
    ours = geometry_step_config(config)
    theirs = json.loads(json.dumps(step_config))
    out: dict[str, tuple[Any, Any]] = {}
    # Not ee_urdf_path: the URDF may live elsewhere on the deployment machine.
    for name in ("pointcloud_key", "geometry_key", "state_position_slice", "ee_from", "ee_frame", "ee_joint_slice"):
        if name in theirs and theirs[name] != ours[name]:
            out[name] = (ours[name], theirs[name])
    for name, value in (theirs.get("geometry_params") or {}).items():
        if name in ours["geometry_params"] and value != ours["geometry_params"][name]:
            out[GEOMETRY_CONFIG_FIELDS[name]] = (ours["geometry_params"][name], value)
    return out


def check_geometry_step_matches(step_config: dict[str, Any], config: GeodiffConfig, source: str) -> None:
    """The policy config is the one source of truth for the clustering: refuse a geometry step
    (saved in ``source``) that clusters otherwise.

    The checkpoint's step holds the clustering of the dataset the model was trained on (training
    refuses a config that differs from the dataset's ``meta/geodiff.json``), and its features are
    model inputs: an override at evaluation (``--policy.cluster_eps=...``) would feed the model
    features it never saw while the printed config claimed otherwise.
    """
    mismatched = geometry_step_mismatches(step_config, config)
    if mismatched:
        flags = " ".join(f"--policy.{name}={json.dumps(theirs).replace(' ', '')}" for name, (_, theirs) in mismatched.items())
        raise ValueError(
            f"The policy config and the geometry preprocessor saved in {source} disagree (config vs "
            f"preprocessor): {mismatched}. The preprocessor clusters like the dataset the model was "
            f"trained on and GeoDiff does not re-cluster at evaluation: drop the override ({flags} "
            "restores the trained values) or retrain on a dataset built with the new parameters."
        )


def make_geodiff_pre_post_processors(
    config: GeodiffConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Builds GeoDiff's pipelines (see the module docstring for the step order)."""
    steps = make_default_policy_processor_steps(config, dataset_stats)
    # Positions in metres the model normalizes itself (or uses as they are, in the physics).
    metric_keys = {config.pointcloud_key, config.geometry_key, config.goal_key, OBS_POINTCLOUD_ROBOT_MASK, *config.depth_keys}
    steps.normalize = NormalizerProcessorStep(
        features={k: v for k, v in {**config.input_features, **config.output_features}.items() if k not in metric_keys},
        norm_map=config.normalization_mapping,
        stats=dataset_stats,
    )
    input_steps = [steps.rename_observations, steps.add_batch_dim]
    if config.use_pointcloud and config.depth_keys:
        input_steps.append(depth_step(config))
    if config.needs_geometry:
        input_steps.append(geometry_step(config))
    input_steps += [steps.to_device, steps.normalize]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=[steps.unnormalize, steps.to_cpu])


def depth_step(config: GeodiffConfig) -> DepthToPointCloudProcessorStep:
    """The DepthToPointCloudProcessorStep that ``config`` describes; reads ``config.calibration_path``."""
    if not config.calibration_path:
        raise ValueError(
            f"GeoDiff with depth inputs {list(config.depth_keys)} needs a calibration file: set "
            f"--policy.calibration_path or put it at <dataset root>/{CALIBRATION_RELPATH}."
        )
    return DepthToPointCloudProcessorStep(
        depth_keys=tuple(config.depth_keys),
        calibration=Calibration.read(config.calibration_path).to_dict(),
        depth_unit=config.depth_unit,
        pointcloud_key=config.pointcloud_key,
        geometry_key=config.geometry_key,
        num_points=config.pointcloud_num_points,
        workspace_low=tuple(config.workspace_low),
        workspace_high=tuple(config.workspace_high),
        support_plane_removal=config.support_plane_removal,
        support_plane=dataclasses.asdict(config.support_plane_params()),
        cache_size=config.depth_cache_size,
    )
