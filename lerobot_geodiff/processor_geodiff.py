"""Pre/post-processor pipelines of the GeoDiff policy.

Preprocessor: rename -> add batch dim -> geometric features (computed from the cloud when the
observation lacks them, i.e. in a live env; datasets store them) -> device -> normalize.
Postprocessor: unnormalize -> cpu.

The point cloud, its robot mask and the geometric features are excluded from LeRobot's normalizer on purpose:
its stats for a (P, 3) cloud are per point *index*, which is meaningless for an unordered set,
and the physics terms need metres. The model normalizes them per xyz channel itself.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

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

from lerobot_geodiff import geometry
from lerobot_geodiff.features import OBS_GEOMETRY, OBS_POINTCLOUD, OBS_POINTCLOUD_ROBOT_MASK
from lerobot_geodiff.configuration_geodiff import GEOMETRY_CONFIG_FIELDS, GeodiffConfig
from lerobot_geodiff.input_checks import GeodiffInputError, check_pointcloud_shape

# (B, [S,] P) 0/1, the robot's own points in the cloud, from the env's self-filter (its own geoms
# at its joint state, ``envs.robot_body``); datasets store it per frame. Not obstacles
# (``geometry.obstacle_mask``).
ROBOT_MASK_KEY = OBS_POINTCLOUD_ROBOT_MASK


@ProcessorStepRegistry.register(name="geodiff_geometric_features")
@dataclass
class GeometricFeaturesProcessorStep(ObservationProcessorStep):
    """Adds ``geometry_key`` = ``geometry.geometric_features_batch(cloud, ee xyz)`` when absent.

    Runs before normalization, so the cloud and the state are in metres. Clustering runs on the
    CPU (scikit-learn DBSCAN); the cloud is (B, P, 3) from a vector env or (B, S, P, 3).
    Datasets store ``geometry_key`` per frame, so in training this step passes batches through.
    """

    pointcloud_key: str = OBS_POINTCLOUD
    geometry_key: str = OBS_GEOMETRY
    state_position_slice: tuple[int, int] = (0, 3)
    # ``dataclasses.asdict(GeometryParams)``; saved with the checkpoint, so eval clusters exactly
    # like the dataset did.
    geometry_params: dict[str, Any] = field(default_factory=lambda: dataclasses.asdict(geometry.GeometryParams()))

    def __post_init__(self):
        params = {k: tuple(v) if isinstance(v, list) else v for k, v in self.geometry_params.items()}
        self._params = geometry.GeometryParams(**params)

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
        start, stop = self.state_position_slice
        if tuple(state.shape[:-1]) != tuple(cloud.shape[:-2]) or state.ndim == 0 or state.shape[-1] < stop:
            raise GeodiffInputError(
                f"`{OBS_STATE}` has shape {tuple(state.shape)}; with `{self.pointcloud_key}` of shape "
                f"{tuple(cloud.shape)} it must be {tuple(cloud.shape[:-2])} + (state_dim >= {stop},)."
            )
        lead_shape, num_points = cloud.shape[:-2], cloud.shape[-2]
        rows = math.prod(lead_shape)  # explicit sizes: a 0-point cloud has 0 elements
        flat_cloud = cloud.reshape(rows, num_points, 3)
        flat_ee = state[..., start:stop].reshape(rows, 3)
        features = geometry.geometric_features_batch(flat_cloud, flat_ee, self._params)
        observation = dict(observation)
        observation[self.geometry_key] = features.reshape(*lead_shape, features.shape[-1]).to(cloud.device)
        return observation

    def get_config(self) -> dict[str, Any]:
        return {
            "pointcloud_key": self.pointcloud_key,
            "geometry_key": self.geometry_key,
            "state_position_slice": list(self.state_position_slice),
            "geometry_params": json.loads(json.dumps(dataclasses.asdict(self._params))),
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


def geometry_step_config(config: GeodiffConfig) -> dict[str, Any]:
    """The ``get_config()`` of the GeometricFeaturesProcessorStep that ``config`` describes."""
    return GeometricFeaturesProcessorStep(
        pointcloud_key=config.pointcloud_key,
        geometry_key=config.geometry_key,
        state_position_slice=tuple(config.state_position_slice),
        geometry_params=dataclasses.asdict(config.geometry_params()),
    ).get_config()


def geometry_step_mismatches(step_config: dict[str, Any], config: GeodiffConfig) -> dict[str, tuple[Any, Any]]:
    """Policy-config fields on which a saved geometry step config disagrees with ``config``:
    ``{config field: (config value, step value)}`` (JSON values: lists for tuples)."""
    ours = geometry_step_config(config)
    theirs = json.loads(json.dumps(step_config))
    out: dict[str, tuple[Any, Any]] = {}
    for name in ("pointcloud_key", "geometry_key", "state_position_slice"):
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
    metric_keys = {config.pointcloud_key, config.geometry_key, ROBOT_MASK_KEY}
    steps.normalize = NormalizerProcessorStep(
        features={k: v for k, v in {**config.input_features, **config.output_features}.items() if k not in metric_keys},
        norm_map=config.normalization_mapping,
        stats=dataset_stats,
    )
    input_steps = [steps.rename_observations, steps.add_batch_dim]
    if config.needs_geometry:
        input_steps.append(
            GeometricFeaturesProcessorStep(
                pointcloud_key=config.pointcloud_key,
                geometry_key=config.geometry_key,
                state_position_slice=tuple(config.state_position_slice),
                geometry_params=dataclasses.asdict(config.geometry_params()),
            )
        )
    input_steps += [steps.to_device, steps.normalize]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=[steps.unnormalize, steps.to_cpu])
