"""Rollout metrics for any LeRobot policy: success (Wilson 95 %), smoothness S(tau), collision
rate and time per decision -- the metrics of the paper's Tables II-IV, measured the same way for
every method (GeoDiff, LeRobot's ``diffusion``, the DP3-style baseline, the ablations).

Rollout
-------
:func:`evaluate_checkpoint` runs ``lerobot-eval``'s rollout loop (``lerobot.scripts.lerobot_eval
.rollout``) with batch size 1, using LeRobot's own pieces in the same order: ``set_seed(seeds[0])``,
the env (:func:`evaluation_env`: the same env class and arguments ``make_env`` builds), ``make_policy`` (config from the checkpoint, optional inference-time overrides such
as ``use_physics_selection=False``), ``make_pre_post_processors(cfg, pretrained_path=...)``,
``make_env_pre_post_processors``, then per episode ``policy.reset()``, ``env.reset(seed=[seed])``
and per step ``preprocess_observation`` -> task text -> env preprocessor -> policy preprocessor ->
``policy.select_action`` (under ``torch.inference_mode``) -> postprocessors -> ``env.step``.
Success is lerobot-eval's: any step whose ``final_info`` / ``info`` reports ``is_success``. For
contiguous seeds ``S .. S+E-1`` an evaluation therefore repeats ``lerobot-eval --seed=S
--eval.n_episodes=E --eval.batch_size=1`` episode for episode (same policy noise, same layouts;
the benchmark's tests compare the per-episode reward sums); it also accepts any seed list, e.g.
the demonstrations' own layouts, which lerobot-eval's contiguous seeding cannot express.

Decisions and chunks
--------------------
A *decision* is a ``select_action`` call that samples a new action chunk (for LeRobot's
``DiffusionPolicy`` family, GeoDiff included: the action queue is empty before the call; a policy
without an action queue decides at every step). The *executed chunk path* of a decision is the
observed end-effector position (``observation.state[:3]``, Meta-World's hand position) at the
decision followed by its position after each step executed from that chunk (n_action_steps + 1
points, fewer if the episode ends).

Metrics (per episode, then aggregated by :func:`summarize`)
-----------------------------------------------------------
- success: lerobot-eval's; the rate gets a Wilson score 95 % interval (:func:`wilson_interval`).
- S(tau): eq. 8, ``max(0, 1 - kappa/sigma_s)`` with kappa of eq. 7 on each executed chunk path
  (>= 3 points), ``sigma_s`` the dataset's (``meta/geodiff.json``), identical for all methods.
  An episode's S is the mean over its chunks; a method's S is the mean over episodes.
- collision: :class:`CollisionCriterion`: a chunk collides when a point of its executed path
  (after the decision) violates eq. 10, ``D(p) < epsilon``, for the point-cloud SDF of the
  *decision-time* cloud with the target region, the gripper and the arm removed
  (``geometry.geometric_features_batch`` + ``geometry.obstacle_mask`` + ``PointCloudSDF``: the
  obstacle model of GeoDiff's own selection, with GeodiffConfig's default margins), computed by
  the evaluator for every method, DP included (the env always renders the cloud). An episode
  collides when any of its chunks does; the collision rate (CR) is the share of such episodes.
- contacts (simulator, never a policy input): ``contact_*`` (a robot contact,
  ``info["robot_collision"]``), ``object_contact_*`` (a carried object against a fixture) and,
  on an env with an added obstacle (``metaworld_pc``'s ``obstacle``), ``obstacle_contact_*``:
  anything touched the obstacle (``info["obstacle_collision"]``; also counted in the two before);
  None where the env does not report them.
- time per decision: wall time from the raw observation to the env action (env/policy
  preprocessors, ``select_action``, postprocessors) on decision steps; ``step_ms`` is the same
  averaged over every step (GeoDiff clusters the cloud at every step, not only at decisions).
  Wall times depend on the machine and its load; :func:`evaluate_checkpoint` records both.

Usage::

    from lerobot_geodiff.evaluation import evaluate_checkpoint, summarize
    from lerobot_geodiff.envs.metaworld_pc import MetaworldPointCloudEnvConfig
    result = evaluate_checkpoint("outputs/train/x/checkpoints/last/pretrained_model",
                                 MetaworldPointCloudEnvConfig(task="pick-place-v3"),
                                 seeds=range(100_000, 100_050), sigma_s=meta["sigma_s"])
    print(result["summary"]["success_rate"], result["summary"]["success_ci95"])
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from collections import Counter
import math
import os
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from lerobot_geodiff import geometry, physics
from lerobot_geodiff.configuration_geodiff import COLLISION_BODIES
from lerobot_geodiff.features import OBS_POINTCLOUD, OBS_POINTCLOUD_ROBOT_MASK

def _geodiff_default(name: str):
    """A GeodiffConfig field's default (the obstacle model of its physics-aware selection)."""
    from lerobot_geodiff.configuration_geodiff import GeodiffConfig

    return GeodiffConfig.__dataclass_fields__[name].default


DEFAULT_COLLISION_MARGIN = _geodiff_default("collision_margin")
DEFAULT_SDF_POINT_RADIUS = _geodiff_default("sdf_point_radius")
DEFAULT_GRIPPER_EXCLUSION_RADIUS = _geodiff_default("gripper_exclusion_radius")
DEFAULT_TARGET_EXCLUSION_MARGIN = _geodiff_default("target_exclusion_margin")


# ---------------------------------------------------------------------------------------------
# Statistics


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (default 95 %): (low, high) in [0, 1].

    ``n = 0`` gives ``(0.0, 1.0)`` (nothing is known).
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return low, high


def chunk_smoothness(path: np.ndarray, sigma_s: float) -> tuple[float, float] | None:
    """(S, kappa) of one executed path (T, 3), eqs. 7-8; None when T < 3."""
    path = np.asarray(path, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != 3:
        raise ValueError(f"path must have shape (T, 3), got {path.shape}")
    if path.shape[0] < 3:
        return None
    positions = torch.from_numpy(path)
    k = float(physics.kappa(positions))
    s = float(physics.smoothness_score(positions, sigma_s))
    return s, k


def expert_chunk_smoothness(
    episode_states: Sequence[np.ndarray], chunk_steps: int, sigma_s: float
) -> dict[str, float | int | None]:
    """S of the demonstrations' own end-effector paths, chunked like a policy's (reference row).

    Each episode's observed positions (T, 3) are cut into windows of ``chunk_steps + 1`` points
    with stride ``chunk_steps`` (a decision every ``chunk_steps`` steps); S and kappa as for
    policies (:func:`chunk_smoothness`), averaged per episode, then over episodes.
    """
    per_episode_s, per_episode_k = [], []
    for states in episode_states:
        states = np.asarray(states, dtype=np.float64)
        values = [
            chunk_smoothness(states[start : start + chunk_steps + 1], sigma_s)
            for start in range(0, max(len(states) - 1, 0), chunk_steps)
        ]
        values = [v for v in values if v is not None]
        if values:
            per_episode_s.append(float(np.mean([v[0] for v in values])))
            per_episode_k.append(float(np.mean([v[1] for v in values])))
    return {
        "episodes": len(per_episode_s),
        "smoothness": float(np.mean(per_episode_s)) if per_episode_s else None,
        "kappa": float(np.mean(per_episode_k)) if per_episode_k else None,
    }


# ---------------------------------------------------------------------------------------------
# Collision criterion (eq. 10 on executed paths)


# The policy's end-effector bodies (GeodiffConfig.collision_body) and Adroit's FK sites.
CRITERION_BODIES = (*COLLISION_BODIES, "fk_sites")


@functools.lru_cache(maxsize=4)
def _hand_kinematics(task: str):
    """Adroit's palm and fingertip FK (the policy's ``collision_kinematics``), built once per task."""
    from lerobot_geodiff.adroit_kinematics import COLLISION_SITES, AdroitForwardKinematics

    return AdroitForwardKinematics(task, sites=COLLISION_SITES)


@dataclass(frozen=True)
class CollisionCriterion:
    """Model-based collision check: eq. 10 against the point-cloud SDF of a decision-time cloud,
    with GeoDiff's own obstacle model (``geometry.obstacle_mask``: the robot's points from the
    env's self-filter and the perceived target removed). Second column beside the simulator's
    contact-based rate (``info["robot_collision"]``); it sees only what the camera sees.

    Attributes:
        margin: epsilon of eq. 10 (m).
        sdf_point_radius: sphere radius around each obstacle point (m).
        target_exclusion_margin: points within target radius + this of the perceived target
            centroid are the target (m).
        gripper_exclusion_radius: fallback robot model when the env gives no robot mask (m).
        grasp_offset: end-effector -> grasp point (m); the target counts as held within
            ``hold_distance`` of the grasp point (then its whole object is no obstacle).
        geometry_params: clustering that finds the target (the dataset's).
        collision_body: what is checked along the executed path, the policy's own body
            (``GeodiffModel.body_clearance``): ``"sawyer_gripper"`` (the gripper's boxes,
            ``gripper_model``, fingers opened by the observed opening of each step),
            ``"grasp_points"`` (the hand and grasp points: other robots) or ``"fk_sites"`` (Adroit:
            the palm and five fingertips, ``adroit_kinematics.COLLISION_SITES``, by forward
            kinematics of the observed joint positions of each step).
        kinematics_task: the Adroit task whose hand ``"fk_sites"`` moves (``door`` / ``hammer`` /
            ``pen``); None for the other bodies.
    """

    margin: float = DEFAULT_COLLISION_MARGIN
    sdf_point_radius: float = DEFAULT_SDF_POINT_RADIUS
    target_exclusion_margin: float = DEFAULT_TARGET_EXCLUSION_MARGIN
    gripper_exclusion_radius: float = DEFAULT_GRIPPER_EXCLUSION_RADIUS
    grasp_offset: tuple[float, float, float] = geometry.GeometryParams().grasp_offset
    geometry_params: geometry.GeometryParams = field(default_factory=geometry.GeometryParams)
    collision_body: str = "sawyer_gripper"
    kinematics_task: str | None = None

    def __post_init__(self) -> None:
        if self.collision_body not in CRITERION_BODIES:
            raise ValueError(f"collision_body must be one of {CRITERION_BODIES}, got {self.collision_body!r}")
        if (self.collision_body == "fk_sites") != (self.kinematics_task is not None):
            raise ValueError(f"kinematics_task names the Adroit hand of collision_body='fk_sites' and only it; got "
                             f"collision_body={self.collision_body!r}, kinematics_task={self.kinematics_task!r}")

    def obstacle_field(
        self,
        cloud: np.ndarray,
        ee_position: np.ndarray,
        robot_mask: np.ndarray | None = None,
        gripper_opening: float | None = None,
    ) -> dict[str, Any]:
        """The obstacle SDF of one cloud (P, 3) seen from ``ee_position`` (3,), plus its masks.

        ``gripper_opening``: the decision-time ``state[geometry_params.gripper_state_index]``, so
        the target (and with it the obstacles) is the one the policy's features name; None turns
        the held rule off."""
        points = torch.as_tensor(np.asarray(cloud, dtype=np.float32)[None, :, :3])
        ee = torch.as_tensor(np.asarray(ee_position, dtype=np.float32)[None])
        robot = None if robot_mask is None else torch.as_tensor(np.asarray(robot_mask, dtype=np.float32)[None])
        opening = None if gripper_opening is None else torch.tensor([float(gripper_opening)])
        features = geometry.geometric_features_batch(points, ee, self.geometry_params, robot, opening)
        parts = geometry.split_geometric_features(features, self.geometry_params.max_clusters)
        mask = geometry.obstacle_mask(
            points,
            parts["target"],
            parts["target_radius"],
            target_margin=self.target_exclusion_margin,
            robot_mask=robot,
            ee_position=ee,
            ee_radius=self.gripper_exclusion_radius,
            grasp_offset=torch.tensor(self.grasp_offset, dtype=points.dtype),
            held_radius=self.geometry_params.max_target_radius,
        )
        sdf = geometry.PointCloudSDF(points, radius=self.sdf_point_radius, mask=mask)
        return {
            "sdf": sdf,
            "obstacle_mask": mask[0].numpy(),
            "target": parts["target"][0].numpy().astype(np.float64),
            "target_valid": bool(parts["target_valid"][0] > 0.5),
        }

    def check(
        self,
        cloud: np.ndarray,
        ee_position: np.ndarray,
        path: np.ndarray,
        robot_mask: np.ndarray | None = None,
        gripper_opening: float | None = None,
        path_openings: np.ndarray | None = None,
        path_joints: np.ndarray | None = None,
    ) -> tuple[bool, float]:
        """(collides, min signed distance) of the collision body along the executed hand positions
        ``path`` (T, 3) against the cloud (obstacles as in :meth:`obstacle_field`);
        ``path_openings`` (T,): the observed gripper opening at each of them (None: open);
        ``path_joints`` (T, A): the observed joint positions at each of them ("fk_sites", required)."""
        from lerobot_geodiff import gripper_model

        path = np.asarray(path, dtype=np.float32)
        if path.size == 0:
            return False, float("inf")
        if self.collision_body == "fk_sites" and (path_joints is None or len(path_joints) != len(path)):
            raise ValueError(f"collision_body='fk_sites' needs path_joints (T, A) for the {len(path)} path steps, got "
                             f"{None if path_joints is None else np.shape(path_joints)}")
        sdf = self.obstacle_field(cloud, ee_position, robot_mask, gripper_opening)["sdf"]
        hand = torch.from_numpy(path)[None]
        if self.collision_body == "fk_sites":
            joints = torch.as_tensor(np.asarray(path_joints, dtype=np.float64))
            sites = _hand_kinematics(self.kinematics_task).site_positions(joints, normalized=False)  # (T, S, 3)
            distances = sdf(sites.to(torch.float32)[None])[0].amin(dim=-1)
        elif self.collision_body == "sawyer_gripper":
            openings = None if path_openings is None else torch.as_tensor(np.asarray(path_openings, np.float32))[None]
            distances = sdf.box_distance(*gripper_model.gripper_boxes(hand, openings))[0]
        else:
            grasp = hand + torch.tensor(self.grasp_offset, dtype=hand.dtype)
            distances = torch.minimum(sdf(hand), sdf(grasp))[0]
        return bool((distances < self.margin).any()), float(distances.min())

    def to_dict(self) -> dict[str, Any]:
        out = json_ready(dataclasses.asdict(self))
        if out["kinematics_task"] is None:  # absent before "fk_sites": earlier criteria (and the keys hashing them) stay as they were
            del out["kinematics_task"]
        return out


# ---------------------------------------------------------------------------------------------
# Rollout


@dataclass
class _Chunk:
    start_step: int
    ee: np.ndarray
    cloud: np.ndarray | None
    robot_mask: np.ndarray | None
    gripper_opening: float | None
    path: list[np.ndarray]
    decision_s: float
    openings: list[float] = field(default_factory=list)  # observed gripper opening at each path point
    joints: list[np.ndarray] = field(default_factory=list)  # observed joint positions at each ("fk_sites")


def _will_decide(policy) -> bool:
    """Whether the next ``select_action`` samples a new chunk (LeRobot action-queue policies)."""
    queues = getattr(policy, "_queues", None)
    if isinstance(queues, dict) and "action" in queues:
        return len(queues["action"]) == 0
    return True


def _count_contact(info: dict[str, Any], key: str, bodies: Counter) -> int:
    """1 when the env's ``info[key]`` flags a contact this step (adding its ``<key>_bodies``
    "a>b;c>d" pairs to ``bodies``), else 0."""
    if key not in info or not bool(np.asarray(info[key]).reshape(-1)[0]):
        return 0
    names = info.get(f"{key}_bodies")
    if names is not None:
        bodies.update(b for b in str(np.asarray(names).reshape(-1)[0]).split(";") if b)
    return 1


def _successes(info: dict, num_envs: int) -> list[bool]:
    """lerobot-eval's reading of success from a vector env's info."""
    if "final_info" in info:
        final_info = info["final_info"]
        if isinstance(final_info, dict):
            is_success = final_info.get("is_success", [False] * num_envs)
            return is_success.tolist() if hasattr(is_success, "tolist") else [bool(is_success)] * num_envs
        out = []
        for item in final_info:
            out.append(bool(item["is_success"]) if isinstance(item, dict) and "is_success" in item else False)
        return out
    if "is_success" in info:
        is_success = info["is_success"]
        return is_success.tolist() if hasattr(is_success, "tolist") else [bool(is_success)] * num_envs
    return [False] * num_envs


def _task_text(env) -> list[str]:
    try:
        return list(env.call("task_description"))
    except (AttributeError, NotImplementedError):
        try:
            return list(env.call("task"))
        except (AttributeError, NotImplementedError):
            return [""] * env.num_envs


def rollout_episode(
    env,
    policy,
    env_preprocessor,
    env_postprocessor,
    preprocessor,
    postprocessor,
    seed: int,
    *,
    sigma_s: float,
    criterion: CollisionCriterion,
    record_selection: bool = False,
) -> dict[str, Any]:
    """One episode of lerobot-eval's rollout on a 1-env vector env, with the metrics above.

    Returns a dict: seed, success, steps, sum_reward, max_reward, decisions, smoothness, kappa,
    collided, colliding_chunks, chunks, min_clearance, decision_ms (list), step_ms (mean),
    selection (counts of resamples / fallbacks when the policy reports them) and, with
    ``record_selection``, ``selection_record``: per decision the cloud, the end-effector, the
    gripper opening (None without ``gripper_state_index``), the candidates' end-effector
    positions, scores, collision flags and the chosen index (``GeodiffPolicy.last_selection``),
    and the executed path.
    """
    from lerobot.envs.utils import preprocess_observation
    from lerobot.utils.constants import ACTION, OBS_STATE

    if env.num_envs != 1:
        raise ValueError(f"rollout_episode needs a 1-env vector env, got {env.num_envs}")
    policy.reset()
    preprocessor.reset()
    postprocessor.reset()
    observation, _ = env.reset(seed=[int(seed)])
    max_steps = int(env.call("_max_episode_steps")[0])
    stats_before = dict(getattr(policy, "selection_stats", {}) or {})
    opening_index = criterion.geometry_params.gripper_state_index

    chunks: list[_Chunk] = []
    step_times: list[float] = []
    rewards: list[float] = []
    success = False
    record: list[dict[str, Any]] = []
    contact_steps, contact_bodies = 0, Counter()
    object_steps, object_bodies = 0, Counter()  # a carried object against a fixture
    obstacle_steps, obstacle_bodies = 0, Counter()  # anything against the env's added obstacle
    reports_contacts = reports_obstacle = None
    step = 0
    done = False
    while not done and step < max_steps:
        observation = preprocess_observation(observation)
        observation["task"] = _task_text(env)
        ee = observation[OBS_STATE][0, :3].double().numpy()
        cloud = observation[OBS_POINTCLOUD][0, :, :3].numpy().copy() if OBS_POINTCLOUD in observation else None
        robot_mask = observation[OBS_POINTCLOUD_ROBOT_MASK][0].numpy().copy() if OBS_POINTCLOUD_ROBOT_MASK in observation else None
        if opening_index is not None and opening_index >= observation[OBS_STATE].shape[-1]:
            raise ValueError(
                f"the criterion's geometry_params.gripper_state_index={opening_index} is outside the "
                f"{observation[OBS_STATE].shape[-1]}-entry state; use the dataset's geometry params."
            )
        opening = None if opening_index is None else float(observation[OBS_STATE][0, opening_index])
        deciding = _will_decide(policy)
        if deciding and record_selection and hasattr(policy, "last_selection"):
            policy.last_selection = {}

        start = time.perf_counter()
        observation = env_preprocessor(observation)
        observation = preprocessor(observation)
        with torch.inference_mode():
            action = policy.select_action(observation)
        action = postprocessor(action)
        action = env_postprocessor({ACTION: action})[ACTION]
        action_numpy = action.to("cpu").numpy()
        elapsed = time.perf_counter() - start
        step_times.append(elapsed)
        if action_numpy.ndim != 2:
            raise ValueError(f"Action dimensions should be (batch, action_dim), got {action_numpy.shape}")

        if deciding:
            chunks.append(_Chunk(step, ee, cloud, robot_mask, opening, [ee], elapsed))
            if record_selection:
                selection = getattr(policy, "last_selection", None) or {}
                entry = {"step": step, "ee": ee, "cloud": cloud, "robot_mask": robot_mask, "gripper_opening": opening}
                for key in ("positions", "chosen", "score", "collides", "smoothness", "goal"):
                    if key in selection:
                        entry[key] = selection[key][0].numpy()
                record.append(entry)

        observation, reward, terminated, truncated, info = env.step(action_numpy)
        reports_contacts = "robot_collision" in info if reports_contacts is None else reports_contacts
        reports_obstacle = "obstacle_collision" in info if reports_obstacle is None else reports_obstacle
        rewards.append(float(np.asarray(reward)[0]))
        success = success or bool(_successes(info, 1)[0])
        contact_steps += _count_contact(info, "robot_collision", contact_bodies)
        object_steps += _count_contact(info, "object_collision", object_bodies)
        obstacle_steps += _count_contact(info, "obstacle_collision", obstacle_bodies)
        agent_pos = np.asarray(observation["agent_pos"], dtype=np.float64)[0]
        chunks[-1].path.append(agent_pos[:3].copy())
        if opening_index is not None:
            chunks[-1].openings.append(float(agent_pos[opening_index]))
        if criterion.collision_body == "fk_sites":  # Adroit's agent_pos: palm xyz, then qpos[:A]
            chunks[-1].joints.append(agent_pos[3:].copy())
        done = bool(np.asarray(terminated)[0] or np.asarray(truncated)[0])
        step += 1

    smooth, kappas, colliding, clearances = [], [], 0, []
    for chunk in chunks:
        path = np.stack(chunk.path)
        value = chunk_smoothness(path, sigma_s)
        if value is not None:
            smooth.append(value[0])
            kappas.append(value[1])
        if chunk.cloud is not None and len(path) > 1:
            collides, clearance = criterion.check(
                chunk.cloud, chunk.ee, path[1:], chunk.robot_mask, chunk.gripper_opening,
                path_openings=chunk.openings or None, path_joints=np.stack(chunk.joints) if chunk.joints else None,
            )
            colliding += int(collides)
            clearances.append(clearance)
    stats_after = dict(getattr(policy, "selection_stats", {}) or {})
    selection = {k: int(stats_after.get(k, 0) - stats_before.get(k, 0)) for k in stats_after}

    result: dict[str, Any] = {
        "seed": int(seed),
        "success": bool(success),
        "steps": step,
        "sum_reward": float(np.sum(rewards)),
        "max_reward": float(np.max(rewards)) if rewards else 0.0,
        "decisions": len(chunks),
        "smoothness": float(np.mean(smooth)) if smooth else None,
        "kappa": float(np.mean(kappas)) if kappas else None,
        "chunks_scored": len(smooth),
        "collided": colliding > 0,
        "colliding_chunks": colliding,
        # Simulator contacts (ContactMonitor): None when the env does not report them.
        "contact_collided": (contact_steps > 0) if reports_contacts else None,
        "contact_steps": contact_steps if reports_contacts else None,
        "contact_bodies": dict(contact_bodies),
        # The carried object against a fixture (block into shelf): its own column, not a robot contact.
        "object_contact_collided": (object_steps > 0) if reports_contacts else None,
        "object_contact_steps": object_steps if reports_contacts else None,
        "object_contact_bodies": dict(object_bodies),
        # The env's obstacle (metaworld_pc ``obstacle``): anything touching it, its own column (those
        # contacts also count above); None when the env has no obstacle.
        "obstacle_contact_collided": (obstacle_steps > 0) if reports_obstacle else None,
        "obstacle_contact_steps": obstacle_steps if reports_obstacle else None,
        "obstacle_contact_bodies": dict(obstacle_bodies),
        "chunks_checked": len(clearances),
        "min_clearance": float(np.min(clearances)) if clearances else None,
        "decision_ms": [1000 * c.decision_s for c in chunks],
        "step_ms": 1000 * float(np.mean(step_times)) if step_times else None,
        "selection": selection,
    }
    if record_selection:
        for entry, chunk in zip(record, chunks, strict=True):
            entry["executed"] = np.stack(chunk.path)
        result["selection_record"] = record
    return result


def load_policy(
    pretrained_path: str | Path,
    env_cfg,
    *,
    device: str = "cpu",
    policy_overrides: dict[str, Any] | None = None,
):
    """lerobot-eval's policy loading: (policy, preprocessor, postprocessor, policy_cfg).

    Before the rollout it also refuses, with the fix named: a missing checkpoint path or an
    unreadable config.json; for GeoDiff, an env whose cloud differs from the checkpoint's
    ``(pointcloud_num_points, 3)`` (``--env.num_points``, ``--env.pointcloud_rgb``) and a
    preprocessor whose clustering differs from the policy config.
    """
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.utils import env_to_policy_features
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    import lerobot_geodiff  # noqa: F401  (registers geodiff + its processor steps)
    from lerobot_geodiff.checkpoint import check_pretrained_config
    from lerobot_geodiff.configuration_geodiff import GeodiffConfig
    from lerobot_geodiff.input_checks import check_env_features
    from lerobot_geodiff.processor_geodiff import GeometricFeaturesProcessorStep, check_geometry_step_matches

    pretrained_path = str(pretrained_path)
    check_pretrained_config(pretrained_path)
    policy_cfg = PreTrainedConfig.from_pretrained(pretrained_path)
    policy_cfg.pretrained_path = pretrained_path
    policy_cfg.device = device
    for name, value in (policy_overrides or {}).items():
        if not hasattr(policy_cfg, name):
            raise ValueError(f"{type(policy_cfg).__name__} has no field {name!r} to override")
        setattr(policy_cfg, name, value)
    policy = make_policy(cfg=policy_cfg, env_cfg=env_cfg)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=policy_cfg,
        pretrained_path=pretrained_path,
        preprocessor_overrides={"device_processor": {"device": str(policy.config.device)}},
    )
    if isinstance(policy_cfg, GeodiffConfig):
        check_env_features(policy_cfg, env_to_policy_features(env_cfg))
        for step in preprocessor.steps:
            if isinstance(step, GeometricFeaturesProcessorStep):
                check_geometry_step_matches(step.get_config(), policy_cfg, f"{pretrained_path} (preprocessor)")
    return policy, preprocessor, postprocessor, policy_cfg


def evaluation_env(env_cfg) -> gym.vector.SyncVectorEnv:
    """A 1-env vector env of ``env_cfg``'s first task, built in this process, whose ``info`` keeps
    every entry of the env's own (the contact bodies included, which LeRobot 0.7's
    ``LocalVectorEnv`` drops) and that draws no video frame (``video=False``)."""
    from lerobot_geodiff.envs.base import PointCloudEnvConfig

    if not isinstance(env_cfg, PointCloudEnvConfig):
        raise TypeError(f"evaluate_checkpoint needs a point-cloud env config (metaworld_pc, adroit_pc), got {type(env_cfg).__name__}")
    task = next(iter(env_cfg.resolve_task_groups(env_cfg.task).values()))[0]
    make = functools.partial(env_cfg.env_class, task=task, **{**env_cfg.gym_kwargs, "video": False})
    return gym.vector.SyncVectorEnv([make])


def evaluate_checkpoint(
    pretrained_path: str | Path,
    env_cfg,
    seeds: Iterable[int],
    *,
    sigma_s: float,
    criterion: CollisionCriterion | None = None,
    device: str = "cpu",
    policy_overrides: dict[str, Any] | None = None,
    record_selection_episodes: Sequence[int] = (),
    progress: bool = False,
) -> dict[str, Any]:
    """Evaluate one checkpoint on ``seeds`` (one episode each, in order); see the module docstring.

    Args:
        pretrained_path: a ``.../pretrained_model`` directory (config, weights, processors).
        env_cfg: a LeRobot ``EnvConfig`` (e.g. ``MetaworldPointCloudEnvConfig``); its first task
            is evaluated.
        seeds: layout seeds, one episode each.
        sigma_s: eq. 8 scale for S (the dataset's).
        criterion: collision criterion (default: :class:`CollisionCriterion`()).
        policy_overrides: inference-time config fields (e.g. ``{"use_physics_selection": False}``).
        record_selection_episodes: indices (into ``seeds``) of episodes whose decisions are recorded.

    Returns:
        dict(episodes=[per-episode dicts], summary=:func:`summarize`, policy_config (the config
        the policy ran with), env (env config), wall_s, cpu_s, load_avg (start, end)).
    """
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.utils.random_utils import set_seed

    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValueError("evaluate_checkpoint needs at least one seed")
    criterion = criterion or CollisionCriterion()
    record_set = set(record_selection_episodes)
    load_start = os.getloadavg()
    wall_start, cpu_start = time.perf_counter(), time.process_time()

    set_seed(seeds[0])
    env = evaluation_env(env_cfg)
    try:
        policy, preprocessor, postprocessor, policy_cfg = load_policy(
            pretrained_path, env_cfg, device=device, policy_overrides=policy_overrides
        )
        env_preprocessor, env_postprocessor = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy_cfg)
        episodes = []
        with torch.no_grad():
            for index, seed in enumerate(seeds):
                episode = rollout_episode(
                    env, policy, env_preprocessor, env_postprocessor, preprocessor, postprocessor, seed,
                    sigma_s=sigma_s, criterion=criterion, record_selection=index in record_set,
                )
                if progress:
                    print(f"    episode {index + 1}/{len(seeds)} seed {seed}: success={episode['success']} "
                          f"steps={episode['steps']}", flush=True)
                episodes.append(episode)
    finally:
        env.close()
    return {
        "episodes": episodes,
        "summary": summarize(episodes),
        "policy_config": json_ready(dataclasses.asdict(policy_cfg)) if dataclasses.is_dataclass(policy_cfg) else {},
        "policy_overrides": json_ready(policy_overrides or {}),
        "criterion": criterion.to_dict(),
        "sigma_s": float(sigma_s),
        "wall_s": time.perf_counter() - wall_start,
        "cpu_s": time.process_time() - cpu_start,
        "load_avg": [load_start[0], os.getloadavg()[0]],
    }


# ---------------------------------------------------------------------------------------------
# Aggregation


def summarize(episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Aggregate per-episode results: success rate + Wilson 95 %, S, CR (+ Wilson), timings."""
    n = len(episodes)
    wins = sum(bool(e["success"]) for e in episodes)
    collided = sum(bool(e["collided"]) for e in episodes if e.get("chunks_checked"))
    contact_known = [e for e in episodes if e.get("contact_collided") is not None]
    contact_collided = sum(bool(e["contact_collided"]) for e in contact_known)
    object_known = [e for e in episodes if e.get("object_contact_collided") is not None]
    object_collided = sum(bool(e["object_contact_collided"]) for e in object_known)
    obstacle_known = [e for e in episodes if e.get("obstacle_contact_collided") is not None]
    obstacle_collided = sum(bool(e["obstacle_contact_collided"]) for e in obstacle_known)
    both_known = [e for e in contact_known if e.get("chunks_checked")]
    agree = sum(bool(e["collided"]) == bool(e["contact_collided"]) for e in both_known)
    checked = sum(1 for e in episodes if e.get("chunks_checked"))
    smooth = [e["smoothness"] for e in episodes if e.get("smoothness") is not None]
    decision_ms = [t for e in episodes for t in e.get("decision_ms", [])]
    step_ms = [e["step_ms"] for e in episodes if e.get("step_ms") is not None]
    chunks = sum(e.get("chunks_checked", 0) for e in episodes)
    colliding_chunks = sum(e.get("colliding_chunks", 0) for e in episodes)
    # GeoDiff's physics-aware selection (GeodiffPolicy.selection_stats per episode; other policies: none).
    selection = [e["selection"] for e in episodes if (e.get("selection") or {}).get("decisions")]
    decisions = sum(s["decisions"] for s in selection)
    return {
        "n_episodes": n,
        "successes": wins,
        "success_rate": wins / n if n else None,
        "success_ci95": list(wilson_interval(wins, n)),
        "smoothness": float(np.mean(smooth)) if smooth else None,
        "smoothness_std": float(np.std(smooth)) if smooth else None,
        "collision_rate": collided / checked if checked else None,
        "collision_ci95": list(wilson_interval(collided, checked)),
        "contact_collision_rate": contact_collided / len(contact_known) if contact_known else None,
        "contact_collision_ci95": list(wilson_interval(contact_collided, len(contact_known))),
        "contact_bodies": dict(sum((Counter(e.get("contact_bodies") or {}) for e in episodes), Counter())),
        # None where no episode recorded it (records written before the column existed).
        "object_contact_collision_rate": object_collided / len(object_known) if object_known else None,
        "object_contact_collision_ci95": list(wilson_interval(object_collided, len(object_known))),
        "object_contact_bodies": dict(sum((Counter(e.get("object_contact_bodies") or {}) for e in episodes), Counter())),
        # Episodes that touched the env's obstacle (metaworld_pc ``obstacle``); None without one.
        "obstacle_contact_collision_rate": obstacle_collided / len(obstacle_known) if obstacle_known else None,
        "obstacle_contact_collision_ci95": list(wilson_interval(obstacle_collided, len(obstacle_known))),
        "obstacle_contact_bodies": dict(sum((Counter(e.get("obstacle_contact_bodies") or {}) for e in episodes), Counter())),
        # Share of episodes where the model-based verdict (eq. 10 on the cloud) equals the contact one.
        "verdict_agreement": agree / len(both_known) if both_known else None,
        "colliding_chunk_share": colliding_chunks / chunks if chunks else None,
        # Shares of selection decisions where a candidate collided and all were sampled again (eq. 10's
        # resample), and where every candidate still collided (the largest clearance ran).
        "resampled_share": sum(s.get("resampled", 0) for s in selection) / decisions if decisions else None,
        "fallback_share": sum(s.get("fallback", 0) for s in selection) / decisions if decisions else None,
        "decision_ms_mean": float(np.mean(decision_ms)) if decision_ms else None,
        "decision_ms_median": float(np.median(decision_ms)) if decision_ms else None,
        "step_ms_mean": float(np.mean(step_ms)) if step_ms else None,
        "mean_steps": float(np.mean([e["steps"] for e in episodes])) if n else None,
    }


def json_ready(value: Any) -> Any:
    """Tuples, paths, numpy scalars/arrays and enums -> JSON-serialisable values."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, enum.Enum):
        return json_ready(value.value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return json_ready(dataclasses.asdict(value))
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
