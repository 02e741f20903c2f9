"""Checks of what enters and leaves the GeoDiff policy (README, "Validated inputs and fallbacks").

Shapes: B batch, S n_obs_steps, P points, C channels per point, D geometric-feature dim.

- :func:`check_pointcloud_shape`: a batched (B, P, 3) or (B, S, P, 3) cloud, B >= 1, P >= 1
  (and P = ``pointcloud_num_points`` where the policy knows it). Non-finite *values* are allowed:
  the geometry drops such points and the encoder masks them.
- :func:`check_policy_observation`: every input feature of a policy batch, by name: shape,
  batch size, finite state and geometric features.
- :func:`check_env_features`: an env's observation features against a checkpoint's.
- :func:`check_finite_actions`: what leaves the policy is finite (raises otherwise).

Every failure is a :class:`GeodiffInputError` (a ValueError) whose message names the feature,
the expected and the received shape and, where one exists, the flag that fixes it.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from lerobot.utils.constants import OBS_STATE

from lerobot_geodiff.features import OBS_POINTCLOUD_ROBOT_MASK


class GeodiffInputError(ValueError):
    """An observation the GeoDiff policy refuses (wrong shape, missing or non-finite feature)."""


class NonFiniteActionError(RuntimeError):
    """A non-finite action was about to leave the policy (a bug: inputs are checked before)."""


def _shape(value: Any) -> tuple[int, ...] | None:
    return tuple(value.shape) if hasattr(value, "shape") else None


def _rows(bad: Tensor) -> list[int]:
    """Indices of the True rows of a (B, ...) bool tensor (first 8)."""
    return bad.reshape(bad.shape[0], -1).any(dim=1).nonzero().flatten()[:8].tolist()


def check_pointcloud_shape(
    cloud: Any, key: str, *, num_points: int | None = None, stacked: bool | None = None, allow_empty: bool = False
) -> None:
    """Refuse a cloud that is not (B, P, 3) / (B, S, P, 3) with B, P >= 1 (P = ``num_points`` if given).

    ``stacked``: True requires the S axis, False forbids it, None accepts both. ``allow_empty``
    accepts P = 0 (the geometry step: it has an empty-cloud fallback and leaves the refusal,
    with the expected P, to the policy).
    """
    shape = _shape(cloud)
    expected = {True: "(B, S, P, 3)", False: "(B, P, 3)", None: "(B, P, 3) or (B, S, P, 3)"}[stacked]
    if num_points is not None:
        expected = expected.replace("P", str(num_points))
    if shape is None:
        raise GeodiffInputError(f"`{key}` must be a tensor of shape {expected}, got {type(cloud).__name__}.")
    ndims = {True: (4,), False: (3,), None: (3, 4)}[stacked]
    if len(shape) == 2:
        raise GeodiffInputError(
            f"`{key}` has shape {shape}, an unbatched cloud; expected {expected}. Add the batch dimension "
            f"(`cloud[None]`): LeRobot's batch step adds it to the state and images only."
        )
    if len(shape) not in ndims:
        raise GeodiffInputError(f"`{key}` has shape {shape}; expected {expected}.")
    if shape[0] == 0:
        raise GeodiffInputError(f"`{key}` has shape {shape}: a batch of 0 observations; expected {expected}, B >= 1.")
    if shape[-1] != 3:
        fix = (
            " The env appends rgb with --env.pointcloud_rgb=true: set --env.pointcloud_rgb=false for this xyz policy."
            if shape[-1] == 6
            else " Pass the xyz channels only."
        )
        raise GeodiffInputError(f"`{key}` has {shape[-1]} channels per point, shape {shape}; expected {expected}.{fix}")
    if shape[-2] == 0 and not allow_empty:
        fix = f" Set --env.num_points={num_points}." if num_points else ""
        raise GeodiffInputError(f"`{key}` has 0 points, shape {shape}; expected {expected}.{fix}")
    if num_points is not None and shape[-2] != num_points:
        raise GeodiffInputError(
            f"`{key}` has {shape[-2]} points, shape {shape}, but the policy was trained on clouds of "
            f"pointcloud_num_points={num_points}; expected {expected}. Set --env.num_points={num_points}."
        )


def check_policy_observation(batch: dict[str, Any], config, *, stacked: bool) -> int:
    """Check a policy batch by feature name; returns B.

    ``stacked=False``: one env step, features (B, ...) (``select_action``); ``stacked=True``: the
    n_obs_steps history, (B, S, ...) (``predict_action_chunk`` on a dataset batch).
    Refused: a missing feature; a wrong shape or batch size; a non-finite ``observation.state``
    (the controller must not guess where the robot is) or geometric feature vector.
    """
    lead = "(B, S, " if stacked else "(B, "
    s = config.n_obs_steps
    state_dim = config.robot_state_feature.shape[0]
    if OBS_STATE not in batch:
        raise GeodiffInputError(f"`{OBS_STATE}` is missing from the observation; keys: {sorted(map(str, batch))}.")
    state = batch[OBS_STATE]
    shape = _shape(state)
    expected = (f"(B, {s}, {state_dim})" if stacked else f"(B, {state_dim})")
    ndim = 3 if stacked else 2
    if shape is None or len(shape) != ndim or shape[-1] != state_dim or (stacked and shape[1] != s) or shape[0] == 0:
        raise GeodiffInputError(f"`{OBS_STATE}` has shape {shape}; expected {expected} with B >= 1.")
    bsize = shape[0]
    if not torch.isfinite(state).all():
        raise GeodiffInputError(
            f"`{OBS_STATE}` is not finite (NaN/inf) in batch rows {_rows(~torch.isfinite(state))}: the policy "
            "does not guess the robot's state; no action is produced. Fix the state source."
        )
    if config.goal_feature is not None:
        goal = batch.get(config.goal_key)
        want = (bsize, s, 3) if stacked else (bsize, 3)
        if goal is None:
            raise GeodiffInputError(
                f"`{config.goal_key}` is missing from the observation: this policy was trained with the goal "
                "position as an input (use --env.goal_observable=true)."
            )
        if _shape(goal) != want or not torch.isfinite(goal).all():
            raise GeodiffInputError(f"`{config.goal_key}` has shape {_shape(goal)}; expected {want}, finite (metres).")
    if not config.use_pointcloud:
        return bsize
    key = config.pointcloud_key
    if key not in batch:
        raise GeodiffInputError(
            f"`{key}` is missing from the observation (keys: {sorted(map(str, batch))}); this policy was "
            "trained on point clouds (use an env with a point-cloud observation, e.g. --env.type=metaworld_pc)."
        )
    cloud = batch[key]
    check_pointcloud_shape(cloud, key, num_points=config.pointcloud_num_points, stacked=stacked)
    if cloud.shape[0] != bsize or (stacked and cloud.shape[1] != s):
        raise GeodiffInputError(
            f"`{key}` has shape {tuple(cloud.shape)} but `{OBS_STATE}` has {tuple(state.shape)}: "
            f"expected {lead}{config.pointcloud_num_points}, 3) with the same leading dims."
        )
    if config.needs_geometry:
        from lerobot_geodiff.geometry import geometric_feature_dim

        geo_key, dim = config.geometry_key, geometric_feature_dim(config.max_clusters)
        if geo_key not in batch:
            raise GeodiffInputError(
                f"`{geo_key}` is missing: run the policy's preprocessor (its GeometricFeaturesProcessorStep "
                f"computes it from `{key}` and `{OBS_STATE}`)."
            )
        geo = batch[geo_key]
        geo_shape = _shape(geo)
        want = tuple(shape[:-1]) + (dim,)
        if geo_shape != want:
            raise GeodiffInputError(f"`{geo_key}` has shape {geo_shape}; expected {want} (D = 9 + 5 * max_clusters).")
        if not torch.isfinite(geo).all():
            raise GeodiffInputError(
                f"`{geo_key}` is not finite in batch rows {_rows(~torch.isfinite(geo))}; the preprocessor's "
                "features are always finite: recompute them with the policy's preprocessor."
            )
    if OBS_POINTCLOUD_ROBOT_MASK in batch:
        mask_shape = _shape(batch[OBS_POINTCLOUD_ROBOT_MASK])
        want = tuple(cloud.shape[:-1])
        mask = batch[OBS_POINTCLOUD_ROBOT_MASK]
        if mask_shape != want or not ((mask == 0) | (mask == 1)).all():
            raise GeodiffInputError(
                f"`{OBS_POINTCLOUD_ROBOT_MASK}` has shape {mask_shape}; expected {want} with 0/1 (or bool) entries "
                "(the env's robot self-filter, one entry per cloud point)."
            )
    return bsize


def check_env_features(config, env_features: dict[str, Any]) -> None:
    """Refuse an env whose point cloud (or state) does not match the checkpoint's input features.

    ``env_features``: policy-keyed features of the env (``lerobot.envs.utils.env_to_policy_features``).
    """
    if config.use_pointcloud and config.pointcloud_key in env_features:
        env_shape = tuple(env_features[config.pointcloud_key].shape)
        if len(env_shape) != 2 or env_shape[0] != config.pointcloud_num_points or env_shape[1] != 3:
            fixes = []
            if len(env_shape) == 2 and env_shape[0] != config.pointcloud_num_points:
                fixes.append(f"--env.num_points={config.pointcloud_num_points}")
            if len(env_shape) == 2 and env_shape[1] == 6:
                fixes.append("--env.pointcloud_rgb=false")
            raise GeodiffInputError(
                f"The env's `{config.pointcloud_key}` has shape {env_shape}, the checkpoint was trained on "
                f"({config.pointcloud_num_points}, 3). Set {' '.join(fixes) or 'an xyz (P, 3) cloud'}."
            )
    if config.use_pointcloud and not config.depth_keys and config.pointcloud_key not in env_features:
        raise GeodiffInputError(
            f"The checkpoint reads `{config.pointcloud_key}`, which the env does not emit (its features: "
            f"{sorted(env_features)}). Set --env.geometry_obs=cloud (or both)."
        )
    if config.use_pointcloud and config.depth_keys:
        # A depth-trained checkpoint builds its cloud from the env's raw depth frames.
        missing = [key for key in config.depth_keys if key not in env_features]
        if missing:
            raise GeodiffInputError(
                f"The checkpoint builds its cloud from the depth maps {list(config.depth_keys)}, but the env does not "
                f"emit {missing} (its features: {sorted(env_features)}). Set --env.geometry_obs=depth (or both)."
            )
        for key in config.depth_keys:
            ours, theirs = tuple(config.input_features[key].shape), tuple(env_features[key].shape)
            if ours != theirs:
                raise GeodiffInputError(
                    f"The env's `{key}` has shape {theirs}, the checkpoint was trained on {ours} (--env.depth_height / "
                    "--env.depth_width: the calibration holds only that size)."
                )
    if config.goal_feature is not None and config.goal_key not in env_features:
        raise GeodiffInputError(
            f"The checkpoint reads the goal position `{config.goal_key}`, which the env does not emit "
            "(set --env.goal_observable=true)."
        )
    state = config.robot_state_feature
    if state is not None and OBS_STATE in env_features:
        env_shape = tuple(env_features[OBS_STATE].shape)
        if env_shape != tuple(state.shape):
            raise GeodiffInputError(
                f"The env's `{OBS_STATE}` has shape {env_shape}, the checkpoint was trained on {tuple(state.shape)}."
            )


def check_finite_actions(actions: Tensor, where: str) -> None:
    """Raise :class:`NonFiniteActionError` if ``actions`` (B, ...) holds a NaN or inf."""
    finite = torch.isfinite(actions)
    if not finite.all():
        raise NonFiniteActionError(
            f"GeoDiff {where}: non-finite action in batch rows {_rows(~finite)}; refusing to return it "
            "(inputs are validated before, so this is a bug: please report it with the observation)."
        )
