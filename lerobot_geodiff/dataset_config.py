"""What a GeoDiff config takes from, and checks against, its training dataset when the policy is
created (``GeodiffPolicy.__init__``): depth inputs and their calibration, sigma_s and d_max
(eqs. 8-9), and the recording's action space, clustering parameters and target rule, so that the
stored ``observation.geometry`` is what the policy computes at inference."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any

from lerobot_geodiff import geometry, physics
from lerobot_geodiff.configuration_geodiff import GeodiffConfig
from lerobot_geodiff.dataset_meta import GEODIFF_META_RELPATH, read_geodiff_meta

logger = logging.getLogger(__name__)


def detect_depth_inputs(config: GeodiffConfig, dataset_meta: Any | None) -> None:
    """A depth-only dataset needs no ``--policy.depth_keys``: when the config names none and the
    dataset has no ``pointcloud_key`` feature but depth maps (``LeRobotDatasetMetadata.depth_keys``),
    those become ``depth_keys`` (in the dataset's feature order, the fusion order)."""
    features = getattr(dataset_meta, "features", None) or {}
    dataset_depth_keys = list(getattr(dataset_meta, "depth_keys", []) or [])
    if config.use_pointcloud and not config.depth_keys and config.pointcloud_key not in features and dataset_depth_keys:
        config.depth_keys = tuple(dataset_depth_keys)
        logger.info("GeoDiff: no %s in the dataset; building it from its depth maps %s.", config.pointcloud_key,
                    dataset_depth_keys)


def check_stored_geometry_source(config: GeodiffConfig, meta: dict[str, Any] | None) -> None:
    """A depth-only dataset's ``observation.geometry`` was computed from the clouds of the depth
    step recorded in ``meta/geodiff.json["depth_cloud"]["geometry_from_depth_step"]``
    (``data.generator.append_observation``); the policy's depth step must build the same clouds,
    or the stored features would describe other clouds than the model sees. Compared: every field
    of the step but ``cache_size`` and ``depth_unit`` (mm and m frames give the same cloud up to
    float rounding), the calibration included."""
    recorded = ((meta or {}).get("depth_cloud") or {}).get("geometry_from_depth_step")
    if not recorded or not (config.use_pointcloud and config.depth_keys) or not config.needs_geometry:
        return
    from lerobot_geodiff.data.generator import depth_step_signature
    from lerobot_geodiff.processor_geodiff import depth_step

    ours = depth_step_signature(depth_step(config).get_config())
    if "support_plane" in recorded:  # recorded before hole rims were kept: the whole plane was cut
        recorded = {**recorded, "support_plane": {"rim_width": 0.0, **recorded["support_plane"]}}
    flag_of = {"num_points": "pointcloud_num_points", "workspace_low": "workspace_low", "workspace_high": "workspace_high",
              "support_plane_removal": "support_plane_removal", "depth_keys": "depth_keys",
              "calibration": "calibration_path"}
    differing = {name: (ours.get(name), value) for name, value in recorded.items()
                 if name not in ("depth_unit",) and ours.get(name) != value}
    if differing:
        flags = {flag_of.get(name, f"support_plane_* ({name})"): value for name, (_, value) in differing.items()}
        raise ValueError(
            "The dataset's observation.geometry was computed from the clouds of another depth step than this "
            f"policy's (fields differing: {sorted(differing)}; dataset values: {json.dumps(flags)[:600]}). Use the "
            "dataset's settings, the dataset's meta/geodiff_calibration.json, or regenerate the dataset."
        )


def resolve_depth_inputs(config: GeodiffConfig, dataset_meta: Any | None) -> None:
    """Depth configs: find the calibration and check it and the dataset's depth features.

    ``calibration_path`` unset: ``<dataset root>/meta/geodiff_calibration.json`` when it exists
    (written into the config, so the checkpoint names it). The file must calibrate every depth key
    at its feature's (H, W); each depth key must be a depth map of the dataset
    (``info["is_depth_map"]``, ``LeRobotDatasetMetadata.depth_keys``). A feature without a recorded
    ``depth_unit`` is read as stored, so ``depth_unit`` is trusted for it (warning).
    """
    if not (config.use_pointcloud and config.depth_keys):
        return
    from lerobot_geodiff.calibration import CALIBRATION_RELPATH, Calibration

    root = getattr(dataset_meta, "root", None)
    if config.calibration_path is None and root is not None and (Path(root) / CALIBRATION_RELPATH).is_file():
        config.calibration_path = str(Path(root) / CALIBRATION_RELPATH)
    if config.calibration_path is not None:
        Calibration.read(config.calibration_path).check_depth_features(config.depth_image_sizes(), config.calibration_path)
    features = getattr(dataset_meta, "features", None)
    if not features:
        return
    dataset_depth_keys = set(getattr(dataset_meta, "depth_keys", []) or [])
    for key in config.depth_keys:
        if key not in dataset_depth_keys:
            raise ValueError(
                f"`depth_keys` names {key!r}, which the dataset does not mark as a depth map "
                f"(features[{key!r}]['info']['is_depth_map']); its depth features: {sorted(dataset_depth_keys)}."
            )
        if (features[key].get("info") or {}).get("depth_unit") is None:
            logger.warning(
                "GeoDiff: depth feature %s records no depth_unit; LeRobot returns it as stored, read as %r "
                "(--policy.depth_unit).", key, config.depth_unit,
            )


def resolve_physics_constants(config: GeodiffConfig, dataset_meta: Any | None) -> None:
    """Fill ``sigma_s`` (eq. 8) and ``d_max`` (eq. 9) from the dataset when the config leaves them None.

    Source, in order: the config; the dataset's ``meta/geodiff.json`` (written by the demo
    scripts); ``physics.physics_stats_from_dataset`` on the local dataset. The values are written
    into the config, so they are saved with the checkpoint. With ``joint_path="servo"`` sigma_s is always
    computed from the local dataset's servo paths (``physics_stats_from_dataset(joint_path="servo")``;
    ``meta/geodiff.json`` stores the commanded path's).
    """
    stats: dict[str, Any] = {}
    root = getattr(dataset_meta, "root", None)
    meta = read_geodiff_meta(root, required=False) if root is not None else None  # schema-checked
    if meta is not None:
        stats = meta
        _check_action_space(config, stats)
        _check_geometry_params(config, stats.get("geometry_params"))
        _check_target_rule(config, stats)
        check_stored_geometry_source(config, meta)
    if config.sigma_s is not None and config.d_max is not None:
        return
    if config.joint_path == "servo" and config.sigma_s is None and root is not None and config.needs_geometry:
        # meta/geodiff.json's sigma_s is the commanded path's (~9x the servo path's on door): the
        # servo path's comes from the demos themselves; d_max (start palm to target) is the same.
        from lerobot.datasets import LeRobotDataset

        dataset = LeRobotDataset(dataset_meta.repo_id, root=root)
        servo = physics.physics_stats_from_dataset(
            dataset, action_space=config.action_space, kinematics_task=config.kinematics_task,
            state_position_slice=tuple(config.state_position_slice), horizon=config.future_steps, joint_path="servo",
        )
        logger.info("GeoDiff: joint_path='servo': sigma_s=%.4g from the servo paths of the demos (commanded: %s).",
                    servo["sigma_s"], stats.get("sigma_s"))
        stats = {**stats, "sigma_s": servo["sigma_s"]} if stats else servo
    if not stats and root is not None and config.needs_geometry:
        from lerobot.datasets import LeRobotDataset

        logger.info("GeoDiff: %s missing, computing sigma_s and d_max from the dataset.", GEODIFF_META_RELPATH)
        dataset = LeRobotDataset(dataset_meta.repo_id, root=root)
        stats = physics.physics_stats_from_dataset(
            dataset, action_space=config.action_space, scale=config.action_position_scale,
            state_position_slice=tuple(config.state_position_slice), kinematics_task=config.kinematics_task,
            horizon=config.future_steps,
        )
    source = Path(root) / GEODIFF_META_RELPATH if meta is not None else "physics_stats_from_dataset"
    for name in ("sigma_s", "d_max"):
        value = stats.get(name)
        if getattr(config, name) is None and value is not None:
            # The config's own > 0 check ran in __post_init__; check what is copied in after it.
            try:
                number = float(value)
            except (TypeError, ValueError):
                number = math.nan
            if not (math.isfinite(number) and number > 0):
                raise ValueError(f"{source}: {name}={value!r} is not a finite number > 0; set --policy.{name}.")
            setattr(config, name, number)
    if config.physics_selection_active and (config.sigma_s is None or config.d_max is None):
        raise ValueError(
            "GeoDiff physics-aware selection needs `sigma_s` and `d_max` (eqs. 8-9): set "
            "--policy.sigma_s/--policy.d_max or train on a dataset with meta/geodiff.json."
        )


def _check_action_space(config: GeodiffConfig, meta: dict[str, Any]) -> None:
    """The physics terms read actions as the dataset's action space (Adroit: joint targets)."""
    recorded = meta.get("action_space")
    if recorded is None:
        return
    task = (meta.get("kinematics") or {}).get("task")
    if recorded != config.action_space:
        fix = f" (--policy.action_space=joint --policy.kinematics_task={task})" if recorded == "joint" else ""
        raise ValueError(
            f"The dataset's actions are {recorded!r} but the policy reads them as {config.action_space!r}; "
            f"physics-aware scoring and the physics loss would integrate the wrong positions. Set "
            f"action_space={recorded!r}{fix}."
        )
    if recorded == "joint" and task and task != config.kinematics_task:
        raise ValueError(
            f"The dataset's forward kinematics are for {task!r}, the policy's kinematics_task is "
            f"{config.kinematics_task!r}; set --policy.kinematics_task={task}."
        )


def _check_target_rule(config: GeodiffConfig, meta: dict) -> None:
    """The stored observation.geometry of a gripper with an opening was made under this version's
    target rule (``geometry.TARGET_RULE_VERSION``, in the generation signature; absent: rule 1)."""
    signature = meta.get("generation_signature")
    recorded = (meta.get("geometry_params") or {}).get("gripper_state_index")
    if not config.use_clusters or not isinstance(signature, dict) or recorded is None:
        return
    rule = signature.get("target_rule", 1)
    if rule != geometry.TARGET_RULE_VERSION:
        raise ValueError(
            f"The dataset's observation.geometry was recorded under target rule {rule}; this version computes rule "
            f"{geometry.TARGET_RULE_VERSION} at inference (geometry.TARGET_RULE_VERSION), so closed-gripper frames "
            "would differ between training and evaluation. Record the demos again with this version."
        )


def _check_geometry_params(config: GeodiffConfig, recorded: dict | None) -> None:
    """The stored observation.geometry was computed with the dataset's clustering parameters."""
    if not recorded or not config.use_clusters:
        return
    needed = config.geometry_overrides(recorded)
    if needed:
        mismatched = {name: (getattr(config, name), value) for name, value in needed.items()}
        flags = " ".join(f"--policy.{name}={json.dumps(value).replace(' ', '')}" for name, value in needed.items())
        raise ValueError(
            "The dataset's observation.geometry was built with other clustering parameters "
            f"(policy vs dataset): {mismatched}. Use the dataset's values ({flags}) or rebuild the dataset."
        )
