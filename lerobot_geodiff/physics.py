"""Physics-aware trajectory scoring (paper Sec. III-B, eqs. 6-11) and losses (Sec. III-C, eqs. 14-17).

Everything is batched torch over arbitrary leading dims and works on end-effector *positions*
in metres, shape (..., T, 3). Actions become positions with :func:`actions_to_positions`
(Meta-World actions are position deltas, :func:`delta_actions_to_positions`). The signed
distance field D(.) is any callable mapping (..., 3) -> (...), normally
:class:`lerobot_geodiff.geometry.PointCloudSDF`.

Scoring (inference, no gradient needed) and losses (training, differentiable) use the same
kappa (eq. 7) and the same D (eqs. 10, 17).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import torch

logger = logging.getLogger(__name__)

# Meta-World moves the mocap by action_scale = 1/100 m per unit of (clipped) action
# (SawyerXYZEnv.action_scale; the env, the generator and GeodiffConfig read it from here).
METAWORLD_ACTION_SCALE = 0.01
# How actions map to end-effector positions: Meta-World deltas, absolute positions, or joint
# targets through forward kinematics (Adroit, lerobot_geodiff.adroit_kinematics).
ACTION_SPACES = ("ee_delta", "ee_absolute", "joint")
# Smallest sigma_s (eq. 8) returned from data (m): straight-line, constant-velocity experts have
# kappa = 0, which would make S a step function; 1e-4 m is a second difference of 0.01 action
# units at Meta-World's scale, far below any real jitter.
SIGMA_S_FLOOR = 1e-4
# Meta-World's usual hand workspace (most tasks' hand_low / hand_high), with the table at z=0:
# the d_max (eq. 9) fallback is its diagonal (~1.25 m).
METAWORLD_WORKSPACE_LOW = (-0.5, 0.40, 0.0)
METAWORLD_WORKSPACE_HIGH = (0.5, 1.0, 0.5)

# Eq. (8) divides kappa by SMOOTHNESS_SCALE * sigma_s, not sigma_s: with sigma_s the median expert
# kappa, eq. 8 as printed scores the median expert chunk 0 and any chunk rougher than it 0 too.
# Measured on the Table III records (seed 0, 5 candidates a decision): candidate kappas are 1.2-4.3x
# sigma_s (chosen, median), the mean candidate S was 0.01-0.08 and S differed by > 0.1 between the
# candidates of 14-54 % of decisions; at 2 sigma_s, 21 % (pick-place), 44 % (soccer) and 85-100 %
# (shelf-place, push-wall, hand-insert, bin-picking). The median expert chunk scores 0.5.
SMOOTHNESS_SCALE = 2.0

SDFCallable = Callable[[torch.Tensor], torch.Tensor]


def _check_positions(positions: torch.Tensor, min_steps: int = 1) -> None:
    if positions.ndim < 2 or positions.shape[-1] != 3:
        raise ValueError(f"positions must have shape (..., T, 3), got {tuple(positions.shape)}")
    if positions.shape[-2] < min_steps:
        raise ValueError(f"positions need T >= {min_steps} steps, got shape {tuple(positions.shape)}")


# --------------------------------------------------------------------------- scoring (Sec. III-B)


def kappa(positions: torch.Tensor) -> torch.Tensor:
    """Mean second-difference norm, eq. (7): (..., T, 3) -> (...), T >= 3.

    kappa = 1/(T-2) * sum_{t=2}^{T-1} ||p[t+1] - 2 p[t] + p[t-1]||  (metres per step^2).
    The norm's gradient is undefined at exactly zero; torch returns 0 there (a subgradient).
    """
    _check_positions(positions, min_steps=3)
    second_difference = positions[..., 2:, :] - 2 * positions[..., 1:-1, :] + positions[..., :-2, :]
    return torch.linalg.vector_norm(second_difference, dim=-1).mean(dim=-1)


def smoothness_score(positions: torch.Tensor, sigma_s: float) -> torch.Tensor:
    """S(tau) = max(0, 1 - kappa / (SMOOTHNESS_SCALE * sigma_s)), eq. (8): (..., T, 3) -> (...), in [0, 1].

    Deviation from eq. 8's literal text (kappa / sigma_s): the factor :data:`SMOOTHNESS_SCALE` = 2
    puts the median expert chunk (kappa = sigma_s, the median expert kappa) at S = 0.5 instead of
    0, so S ranks candidates rougher than the median expert (the measurements at the constant).
    """
    if not sigma_s > 0:
        raise ValueError(f"sigma_s must be > 0, got {sigma_s!r}")
    return torch.clamp(1 - kappa(positions) / (SMOOTHNESS_SCALE * sigma_s), min=0.0)


def goal_score(positions: torch.Tensor, target: torch.Tensor, d_max: float) -> torch.Tensor:
    """G(tau) = clip(1 - ||p_T - c_target|| / D_max, 0, 1), eq. (9): (..., T, 3), (..., 3) -> (...).

    ``positions`` are the points that should reach the target: the grasp point (see
    ``GeodiffModel.future_positions``), not the hand body. Clipped to [0, 1] (eq. 9 as printed is
    not): an end point farther than D_max from the target would otherwise give G < 0 and a
    collision-free J below the J = 0 of a colliding candidate (eq. 6).
    """
    _check_positions(positions)
    if not d_max > 0:
        raise ValueError(f"d_max must be > 0, got {d_max!r}")
    distance = torch.linalg.vector_norm(positions[..., -1, :] - target, dim=-1)
    return torch.clamp(1 - distance / d_max, min=0.0, max=1.0)


def collision_mask(sdf_values: torch.Tensor, margin: float) -> torch.Tensor:
    """C(tau), eq. (10): (..., T) signed distances -> (...) bool, True = collides (any D < margin)."""
    return (sdf_values < margin).any(dim=-1)


class TrajectoryScores(NamedTuple):
    """Eq. (6) and its terms, each (...): score J, smoothness S, goal G, collides C (bool),
    kappa (eq. 7), and min_clearance = min_t D(p_t)."""

    score: torch.Tensor
    smoothness: torch.Tensor
    goal: torch.Tensor
    collides: torch.Tensor
    kappa: torch.Tensor
    min_clearance: torch.Tensor


def trajectory_score(
    positions: torch.Tensor,
    target: torch.Tensor,
    sdf: SDFCallable | torch.Tensor,
    *,
    alpha: float,
    beta: float,
    sigma_s: float,
    d_max: float,
    margin: float,
) -> TrajectoryScores:
    """J(tau) = alpha*S + beta*G if collision-free else exactly 0, eq. (6).

    Args:
        positions: (..., T, 3) end-effector positions of the candidates (m), T >= 3.
        target: (..., 3) target centroid c_target, broadcast against positions[..., -1, :].
        sdf: signed distance field, (..., T, 3) -> (..., T) (e.g. a batched PointCloudSDF
            called on (B, N, T, 3)), or the (..., T) signed clearances themselves (a body larger
            than a point: ``GeodiffModel.body_clearance``).
        alpha, beta: weights of S and G.
        sigma_s: eq. (8) scale (median expert kappa, see :func:`physics_stats_from_dataset`);
            S = max(0, 1 - kappa / (SMOOTHNESS_SCALE * sigma_s)) (:func:`smoothness_score`).
        d_max: eq. (9) normaliser (m).
        margin: safety margin epsilon of eq. (10) (m).

    Returns:
        :class:`TrajectoryScores`; ``.score`` is (...), 0 exactly where ``.collides``.
    """
    if not sigma_s > 0:
        raise ValueError(f"sigma_s must be > 0, got {sigma_s!r}")
    curvature = kappa(positions)
    smoothness = torch.clamp(1 - curvature / (SMOOTHNESS_SCALE * sigma_s), min=0.0)  # eq. (8), smoothness_score
    goal = goal_score(positions, target, d_max)
    sdf_values = sdf if isinstance(sdf, torch.Tensor) else sdf(positions)
    if sdf_values.shape != positions.shape[:-1]:
        raise ValueError(f"sdf must map {tuple(positions.shape)} to {tuple(positions.shape[:-1])}, got {tuple(sdf_values.shape)}")
    collides = collision_mask(sdf_values, margin)
    raw = alpha * smoothness + beta * goal
    score = torch.where(collides, torch.zeros_like(raw), raw)
    return TrajectoryScores(score, smoothness, goal, collides, curvature, sdf_values.min(dim=-1).values)


def select_best(
    scores: torch.Tensor, collides: torch.Tensor, min_clearance: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The candidate to execute, eq. (11): (..., N) scores J, (..., N) bool collisions -> (index, all_collide).

    A collision-free candidate always outranks a colliding one, whatever the scores (a colliding
    candidate's J = 0 may tie with, or exceed, a collision-free J when S = G = 0 or an unclipped
    G < 0). Among collision-free candidates the largest J wins (the first on exact ties). Where
    every candidate collides (``all_collide`` (...) bool, the paper then re-samples) the one with
    the largest ``min_clearance`` (..., N) is returned (the first one without ``min_clearance``).
    """
    if scores.shape != collides.shape:
        raise ValueError(f"scores {tuple(scores.shape)} and collides {tuple(collides.shape)} must have the same shape")
    collides = collides.to(torch.bool)
    ranked = torch.where(collides, torch.full_like(scores, -torch.inf), scores)
    best_valid = ranked.argmax(dim=-1)
    all_collide = collides.all(dim=-1)
    fallback = min_clearance.argmax(dim=-1) if min_clearance is not None else torch.zeros_like(best_valid)
    return torch.where(all_collide, fallback, best_valid), all_collide


# --------------------------------------------------------------------------- losses (Sec. III-C)


def _sample_weight(weight: torch.Tensor | None, batch_shape: torch.Size, like: torch.Tensor) -> torch.Tensor | None:
    """Per-sample weight broadcast to ``batch_shape`` (bool masks become 0/1 floats)."""
    if weight is None:
        return None
    weight = weight.to(device=like.device, dtype=like.dtype)
    if weight.shape != batch_shape:
        weight = weight.reshape(weight.shape + (1,) * (len(batch_shape) - weight.ndim)).expand(batch_shape)
    return weight


def _zero_excluded(values: torch.Tensor, weight: torch.Tensor | None, trailing_dims: int) -> torch.Tensor:
    """Replace the zero-weight samples of ``values`` (..., *trailing) by zeros *before* any
    arithmetic, so NaN/inf padding cannot reach the loss or its gradient (0 * NaN = NaN)."""
    if weight is None:
        return values
    keep = (weight > 0).reshape(weight.shape + (1,) * trailing_dims)
    return torch.where(keep, values, torch.zeros_like(values))


def _weighted_batch_mean(per_sample: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """Mean of (...) per-sample losses; with a weight, sum(w * l) / sum(w) (all-zero weights
    give a 0 loss that keeps the graph)."""
    if weight is None:
        return per_sample.mean()
    return (weight * per_sample).sum() / weight.sum().clamp_min(1e-12)


def continuity_loss(positions: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """L_cont = kappa(tau)^2, eq. (15), averaged over the batch: (..., T, 3) -> scalar.

    ``weight`` (...) (e.g. (B,)): per-sample float weights or a bool validity mask; the result
    is sum(w * loss) / sum(w), so padded / invalid samples (w = 0) are excluded, and their
    values are zeroed first, so even NaN padding gives a finite loss and gradient.
    """
    _check_positions(positions, min_steps=3)
    weight = _sample_weight(weight, positions.shape[:-2], positions)
    positions = _zero_excluded(positions, weight, trailing_dims=2)
    return _weighted_batch_mean(kappa(positions) ** 2, weight)


def goal_loss(
    positions: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | None = None,
    reference: torch.Tensor | None = None,
) -> torch.Tensor:
    """L_goal = ||p_T - c_target||^2, eq. (16): (..., T, 3), (..., 3) -> scalar batch mean.

    ``reference`` (...): a distance (same units) the end point may keep without cost; the term
    becomes max(0, ||p_T - c_target|| - reference)^2 (``GeodiffConfig.goal_loss_reference``:
    the demo chunk's own end distance, so a chunk that ends where its demo does costs 0).
    Weighting as in :func:`continuity_loss`.
    """
    _check_positions(positions)
    end_error = positions[..., -1, :] - target
    weight = _sample_weight(weight, end_error.shape[:-1], positions)
    end_error = _zero_excluded(end_error, weight, trailing_dims=1)
    if reference is None:
        return _weighted_batch_mean((end_error**2).sum(dim=-1), weight)
    if tuple(reference.shape) != tuple(end_error.shape[:-1]):
        raise ValueError(f"reference must have shape {tuple(end_error.shape[:-1])}, got {tuple(reference.shape)}")
    reference = _zero_excluded(reference.unsqueeze(-1), weight, trailing_dims=1).squeeze(-1)
    shortfall = torch.relu(torch.linalg.vector_norm(end_error, dim=-1) - reference)
    return _weighted_batch_mean(shortfall**2, weight)


def collision_loss(sdf_values: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """L_col = 1/T sum_t min(0, D(p_t))^2, eq. (17): (..., T) signed distances -> scalar batch mean.

    Only penetration (D < 0) is penalised; its gradient pushes the point out along grad D.
    Weighting as in :func:`continuity_loss` (excluded rows of ``sdf_values`` are zeroed; if they
    come from NaN positions, zero those positions before the SDF too).
    """
    if sdf_values.ndim < 1:
        raise ValueError(f"sdf_values must have shape (..., T), got {tuple(sdf_values.shape)}")
    weight = _sample_weight(weight, sdf_values.shape[:-1], sdf_values)
    sdf_values = _zero_excluded(sdf_values, weight, trailing_dims=1)
    per_sample = (torch.clamp(sdf_values, max=0.0) ** 2).mean(dim=-1)
    return _weighted_batch_mean(per_sample, weight)


# --------------------------------------------------------------------------- actions -> positions


class _ClampInward(torch.autograd.Function):
    """clamp(x, -1, 1) whose gradient also reaches a clipped entry when descending it moves the entry
    back inside (x > 1 with grad > 0, x < -1 with grad < 0); zero where it would push it further out."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        return x.clamp(-1.0, 1.0)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        passes = ((x >= -1.0) & (x <= 1.0)) | ((x > 1.0) & (grad > 0)) | ((x < -1.0) & (grad < 0))
        return torch.where(passes, grad, torch.zeros_like(grad))


def clamp_unit_inward(x: torch.Tensor) -> torch.Tensor:
    """clamp(x, -1, 1) with the inward gradient of :class:`_ClampInward`."""
    return _ClampInward.apply(x)


def delta_actions_to_positions(
    actions: torch.Tensor, start_position: torch.Tensor, scale: float = METAWORLD_ACTION_SCALE
) -> torch.Tensor:
    """End-effector positions reached by delta actions: (..., T, A), (..., 3) -> (..., T, 3).

    positions[t] = start + scale * sum_{s<=t} clip(a[s, :3], -1, 1), i.e. the position *after*
    each action (the start itself is not included). Mirrors Meta-World's ``set_xyz_action``
    (clip to [-1, 1], times action_scale = 1/100 m); it ignores the mocap workspace clip and the
    lag between mocap and hand, so it is the commanded, not the achieved, path.

    Gradient (L_goal, L_col, guidance): a clipped action still gets the gradient that pulls it back
    inside [-1, 1] (:func:`clamp_unit_inward`); a plain clamp gives it none, so a saturated chunk
    could never be steered.
    """
    if actions.ndim < 2 or actions.shape[-1] < 3:
        raise ValueError(f"actions must have shape (..., T, A>=3), got {tuple(actions.shape)}")
    if start_position.shape[-1] != 3:
        raise ValueError(f"start_position must have shape (..., 3), got {tuple(start_position.shape)}")
    deltas = scale * clamp_unit_inward(actions[..., :3])
    return start_position.unsqueeze(-2) + torch.cumsum(deltas, dim=-2)


def absolute_actions_to_positions(
    actions: torch.Tensor, start_position: torch.Tensor | None = None, scale: float = 1.0
) -> torch.Tensor:
    """Absolute end-effector position actions: the first 3 dims are the positions, (..., T, A) -> (..., T, 3).

    ``start_position`` and ``scale`` are accepted for a uniform signature and ignored.
    """
    if actions.ndim < 2 or actions.shape[-1] < 3:
        raise ValueError(f"actions must have shape (..., T, A>=3), got {tuple(actions.shape)}")
    return actions[..., :3]


def actions_to_positions(
    actions: torch.Tensor,
    start_position: torch.Tensor,
    action_space: str = "ee_delta",
    scale: float = METAWORLD_ACTION_SCALE,
    kinematics=None,
) -> torch.Tensor:
    """Dispatch on ``action_space``: "ee_delta" (:func:`delta_actions_to_positions`),
    "ee_absolute" (:func:`absolute_actions_to_positions`) or "joint" (``kinematics.positions``,
    an :class:`~lerobot_geodiff.adroit_kinematics.AdroitForwardKinematics`); anything else raises
    ValueError."""
    if action_space == "ee_delta":
        return delta_actions_to_positions(actions, start_position, scale)
    if action_space == "ee_absolute":
        return absolute_actions_to_positions(actions, start_position)
    if action_space == "joint":
        if kinematics is None:
            raise ValueError("action_space='joint' needs the forward kinematics (kinematics=...)")
        return kinematics.positions(actions)
    raise ValueError(f"action_space must be one of {ACTION_SPACES}, got {action_space!r}")


# --------------------------------------------------------------------------- statistics from data


def path_kappa(positions: np.ndarray) -> float:
    """:func:`kappa` (eq. 7) of one (T, 3) numpy path as a float; 0.0 when T < 3."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape[0] < 3:
        return 0.0
    return float(kappa(torch.from_numpy(positions)))


def window_kappas(positions: np.ndarray, horizon: int) -> np.ndarray:
    """Eq. (7) over every length-``horizon`` window (stride 1) of one (T, 3) path -> (T-horizon+1,).

    A path shorter than ``horizon`` (but T >= 3) yields one value, its whole-path kappa.
    """
    if horizon < 3:
        raise ValueError(f"horizon must be >= 3 for eq. (7), got {horizon}")
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape[0] < 3:
        return np.zeros(0)
    if positions.shape[0] <= horizon:
        return np.array([path_kappa(positions)])
    step_norms = np.linalg.norm(positions[2:] - 2 * positions[1:-1] + positions[:-2], axis=-1)
    # A window of H positions holds H-2 consecutive second differences: sliding mean via cumsum.
    cumulative = np.concatenate([[0.0], np.cumsum(step_norms)])
    per_window = horizon - 2
    return (cumulative[per_window:] - cumulative[:-per_window]) / per_window


def sigma_s_from_episodes(episode_positions: Sequence[np.ndarray], horizon: int | None = None) -> float:
    """sigma_s of eq. (8): median expert kappa (eq. 7).

    With ``horizon=None`` the median is over episodes (one whole-episode kappa each); with a
    horizon it is over all length-``horizon`` windows of all episodes. Episodes with T < 3 are
    skipped. A zero or undefined median (straight-line experts, no usable episode) falls back to
    :data:`SIGMA_S_FLOOR` with a warning.
    """
    if horizon is None:
        values = [path_kappa(p) for p in episode_positions if len(p) >= 3]
    else:
        chunks = [window_kappas(p, horizon) for p in episode_positions]
        values = np.concatenate(chunks).tolist() if chunks else []
    median = float(np.median(values)) if len(values) else 0.0
    if not (np.isfinite(median) and median >= SIGMA_S_FLOOR):
        logger.warning("sigma_s median %r below floor; using SIGMA_S_FLOOR=%g", median, SIGMA_S_FLOOR)
        return SIGMA_S_FLOOR
    return median


def _workspace_diagonal(low: Sequence[float], high: Sequence[float]) -> float:
    return float(np.linalg.norm(np.asarray(high, dtype=np.float64) - np.asarray(low, dtype=np.float64)))


def physics_stats_from_paths(
    episode_positions: Sequence[np.ndarray],
    start_to_target: Sequence[float] = (),
    *,
    horizon: int | None = None,
    d_max_floor: float = 0.0,
    d_max_fallback: float | None = None,
) -> dict:
    """sigma_s (eq. 8) and D_max (eq. 9) from expert end-effector paths: the one rule of both suites.

    sigma_s: the median over episodes of the whole-episode kappa (eq. 7), the paper's "median
    smoothness value measured from expert demonstration trajectories" (:func:`sigma_s_from_episodes`
    with ``horizon=None``). A per-step average, so on the scale of a candidate chunk's kappa. The
    median over ``horizon``-long windows is returned too (``sigma_s_window``, diagnostics only): it
    is dominated by the steady phases of long demonstrations (kappa ~ 0) and sat at the floor on
    Meta-World shelf-place and soccer, where S (eq. 8) then stops ranking candidates.

    d_max: the max over episodes of ||first position - target|| (``start_to_target``); below
    ``d_max_floor`` (or none given) it is ``d_max_fallback`` (default: the floor itself).

    Returns:
        dict(sigma_s, sigma_s_mode="episode", sigma_s_episode, sigma_s_window (None without
        horizon), d_max, d_max_source ("dataset" | "fallback"), n_episodes, horizon).
    """
    sigma_episode = sigma_s_from_episodes(episode_positions)
    sigma_window = sigma_s_from_episodes(episode_positions, horizon) if horizon is not None else None
    d_max, d_max_source = (float(max(start_to_target)), "dataset") if len(start_to_target) else (0.0, "fallback")
    if not (np.isfinite(d_max) and d_max > d_max_floor):
        d_max, d_max_source = float(d_max_floor if d_max_fallback is None else d_max_fallback), "fallback"
    return {
        "sigma_s": sigma_episode,
        "sigma_s_mode": "episode",
        "sigma_s_episode": sigma_episode,
        "sigma_s_window": sigma_window,
        "d_max": d_max,
        "d_max_source": d_max_source,
        "n_episodes": len(episode_positions),
        "horizon": horizon,
    }


def physics_stats_from_dataset(
    dataset,
    *,
    action_space: str = "ee_delta",
    scale: float = METAWORLD_ACTION_SCALE,
    state_position_slice: slice | tuple[int, int] = slice(0, 3),
    kinematics_task: str | None = None,
    horizon: int | None = None,
    target_key: str = "label.target_position",
    workspace_low: Sequence[float] = METAWORLD_WORKSPACE_LOW,
    workspace_high: Sequence[float] = METAWORLD_WORKSPACE_HIGH,
    d_max_floor: float = 0.0,
    d_max_fallback: float | None = None,
    joint_path: str = "commanded",
) -> dict:
    """:func:`physics_stats_from_paths` of a LeRobotDataset's expert episodes.

    Per episode, the end-effector path is rebuilt from the actions exactly as candidates are at
    inference (:func:`actions_to_positions`: deltas integrated from the episode's first
    ``observation.state[state_position_slice]``, or the forward kinematics of ``kinematics_task``
    for joint actions), so expert and candidate kappas are comparable. With ``joint_path="servo"``
    (joint actions, ``GeodiffConfig.joint_path``) the path is the palm of the servo model
    (``AdroitForwardKinematics.servo_positions``) rolled out over the whole episode from its first
    observed joints ``observation.state[3:3 + A]``, as the candidates are over a chunk (door demos:
    sigma_s 0.0029 against 0.0258 for the commanded path; the median of per-episode means over
    chunk-long rollouts from every frame's observed joints is within 3 percent of it). d_max uses the episode's
    first ``observation.state[state_position_slice]`` and ``target_key`` (when it is a dataset
    feature); at or below ``d_max_floor`` it is ``d_max_fallback``, by default the diagonal of
    [workspace_low, workspace_high] (Meta-World's: ~1.25 m), the "maximum possible distance within
    the workspace" (d_max_source "workspace").
    """
    if action_space not in ACTION_SPACES:
        raise ValueError(f"action_space must be one of {ACTION_SPACES}, got {action_space!r}")
    if joint_path not in ("commanded", "servo") or (joint_path == "servo" and action_space != "joint"):
        raise ValueError(f"joint_path must be 'commanded', or 'servo' with action_space='joint'; got {joint_path!r}")
    kinematics = None
    if action_space == "joint":
        if not kinematics_task:
            raise ValueError("action_space='joint' needs kinematics_task (door, hammer or pen) for the FK")
        from lerobot_geodiff.adroit_kinematics import AdroitForwardKinematics

        kinematics = AdroitForwardKinematics(kinematics_task)
    if not isinstance(state_position_slice, slice):
        state_position_slice = slice(*state_position_slice)
    columns = ["episode_index", "action", "observation.state"]
    has_target = target_key in dataset.features
    if has_target:
        columns.append(target_key)
    table = dataset.hf_dataset.select_columns(columns).with_format("numpy")[:]
    episode_index = np.asarray(table["episode_index"]).reshape(-1)
    actions = np.asarray(table["action"], dtype=np.float64)
    states = np.asarray(table["observation.state"], dtype=np.float64)
    targets = np.asarray(table[target_key], dtype=np.float64) if has_target else None
    if joint_path == "servo" and states.shape[-1] != 3 + kinematics.action_dim:
        raise ValueError(
            f"joint_path='servo' reads observation.state as palm xyz then {kinematics.action_dim} joints; it has "
            f"{states.shape[-1]} entries"
        )

    episode_positions: list[np.ndarray] = []
    start_to_target: list[float] = []
    for episode in np.unique(episode_index):
        rows = np.flatnonzero(episode_index == episode)  # frames are stored in time order
        start = states[rows[0], state_position_slice]
        with torch.no_grad():
            if joint_path == "servo":
                joints = torch.from_numpy(states[rows[0], 3 : 3 + kinematics.action_dim])
                positions = kinematics.servo_positions(torch.from_numpy(actions[rows]), joints).numpy()
            else:
                positions = actions_to_positions(
                    torch.from_numpy(actions[rows]), torch.from_numpy(start), action_space, scale, kinematics
                ).numpy()
        episode_positions.append(positions)
        if targets is not None:
            start_to_target.append(float(np.linalg.norm(start - targets[rows[0], :3])))
    workspace = d_max_fallback is None
    if workspace:
        d_max_fallback = _workspace_diagonal(workspace_low, workspace_high)
    stats = physics_stats_from_paths(
        episode_positions, start_to_target, horizon=horizon, d_max_floor=d_max_floor, d_max_fallback=d_max_fallback
    )
    if workspace and stats["d_max_source"] == "fallback":
        stats["d_max_source"] = "workspace"
    if joint_path == "servo":
        stats["joint_path"] = "servo"
    return stats
