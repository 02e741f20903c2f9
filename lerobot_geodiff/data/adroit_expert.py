"""Sampling-based MPC (MPPI) experts for Adroit Door / Hammer / Pen, the simulator as its own model.

The paper's Adroit demonstrations come from VRL3 agents (Sec. IV, Table I); no checkpoint or D4RL /
Minari data can be downloaded here and gymnasium-robotics ships none, so demonstrations are made by
model-predictive path integral control (MPPI) with the MuJoCo simulator itself as the model.

Per control step (100 Hz, one env step = 5 MuJoCo steps):

1. The env's full physics state (``mj_getState(..., mjSTATE_FULLPHYSICS)``) is the initial state
   of K rollouts of a horizon of H control steps, run by ``mujoco.rollout`` on scratch ``MjData``
   (the env's own data is never touched). The model is shared, so the per-episode layout (door
   frame, nail board, pen goal, written into the model at reset) is the planner's too.
2. Candidates are the nominal plan U (H, A) (normalized actions in [-1, 1]) plus Gaussian noise
   drawn at a few knots and linearly interpolated over the horizon (smooth perturbations; 4 knots
   by default). The noise at t = 0 is zero: the first action is unperturbed, so the action about to
   be executed was already optimised at the previous step (no fresh jitter reaches the robot).
   Sample 0 is the nominal plan itself.
3. Each candidate goes through the same low-pass filter as executed actions,
   ``a_exec[t] = a_exec[t-1] + filter_alpha * (u[t] - a_exec[t-1])``, so rollouts predict what the
   robot will really do (filtering afterwards and replaying open loop lost every success in the
   feasibility study; filtering *in the loop* keeps closed-loop feedback).
4. Shaped per-task costs (:class:`DoorCost`, :class:`HammerCost`, :class:`PenCost`) are summed
   over the horizon; weights ``exp(-(c - min c) / (temperature * (max c - min c)))`` (the MPPI
   path-integral update with a temperature relative to the cost spread); U <- U + sum_k w_k eps_k.
5. The first filtered action is executed, U is shifted by one step.

Options for demos a policy can imitate (issue 44; all off by default, which reproduces the
planner bit for bit):

- ``action_repeat`` k (:class:`MPPIPlanner`, :func:`run_expert_episode`): each decision is held
  for k env steps (k x 5 MuJoCo steps), in the rollouts too, so the planner decides at 100 / k Hz
  (DP3's VRL3 expert: k = 2); the horizon counts decisions.
- :attr:`MPPIConfig.gap_cost`: a running cost on the gap between the commanded targets and the
  joints they command, so targets stay near what an observation shows.
- ``dart_noise`` (:func:`run_expert_episode`): DART, the executed action is the planner's action
  plus N(0, sigma) noise, the recorded label the clean one; the demo then shows recoveries.
- :func:`replay_open_loop`: a demo's actions replayed open loop with action noise (the
  generator's robustness filter and ``benchmarks/bench_adroit.py --robustness``).

The plan starts from the action that holds the current joint positions
(``AdroitForwardKinematics.actions_for_joint_positions``): a zero action is every servo's
*mid-range*, not "stay".

Costs are our own, not gymnasium-robotics' dense rewards: Door v1's dense reward pays
+0.1 x palm-to-handle distance (it rewards moving *away* from the handle), and success needs
more staging than its terms give. Door: reach the handle, turn the latch, swing the hinge. Hammer:
grasp and lift the hammer, bring the head (site ``tool``) to the nail head, keep the neck off the
nail, drive the nail; demos are checked afterwards to really strike with the head
(:func:`hammer_strike_report`). Pen: match the goal orientation while keeping the pen within 5 cm of
its goal position (steep penalty beyond), penalise dropping it.

``mujoco.rollout`` vs a Python loop of ``mj_step``: equally fast here (32 x 16 x 5 steps of Door in
~95 ms either way on one core; 2 rollout threads gave nothing on this shared 2-core machine), so the
library path is used and ``MPPIConfig.nthread`` spreads the rollouts over threads on bigger machines.
Costs need site positions, which rollouts do not return: each of the K x H end-of-step states is
restored into a scratch ``MjData`` and ``mj_kinematics`` recomputes them (~2 ms per control step).

Shapes: K samples, H horizon steps, A actuators, F measured features per state.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from typing import Any

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from lerobot_geodiff.envs.adroit_pc import PALM_SITE, AdroitPointCloudEnv, check_action_repeat, normalize_task_name

logger = logging.getLogger(__name__)

STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


@dataclasses.dataclass
class MPPIConfig:
    """MPPI hyper-parameters (defaults: the measured-feasible Door setting of issue #6).

    Attributes:
        horizon: H, control steps per rollout (16 = 0.16 s).
        num_samples: K rollouts per control step (sample 0 is the unperturbed plan).
        noise_sigma: standard deviation of the knot noise (normalized action units).
        num_knots: knots of the piecewise-linear noise over the horizon (knot 0 at t = 0 is zero).
        temperature: MPPI temperature as a fraction of the samples' cost spread.
        filter_alpha: low-pass weight of a new command (1 = no filter).
        iterations: MPPI updates per control step (more = better plan, proportionally slower).
        nthread: threads for ``mujoco.rollout`` (None or 0 = run in the calling thread; >= 0).
        gap_cost: weight of the target-joint gap term (0 = off, today's planner bit for bit): per
            rollout step, ``gap_cost * sqrt(mean_i (a_exec[t, i] - hold(q[t])_i) ** 2)``, the RMS
            over actuators of the executed (filtered) normalized action minus the normalized joint
            positions it is issued at (``hold(q) = clip((q - act_mean) / act_rng, -1, 1)``, what
            :meth:`MPPIPlanner.hold_action` gives; ``q[t]`` is the state before step t). In
            normalized action units: gap 0.1 on every joint costs 0.1 a step, the cost of 5 cm of
            door reach. Keeps the servo targets near the joints an observation shows.
    """

    horizon: int = 16
    num_samples: int = 32
    noise_sigma: float = 0.25
    num_knots: int = 4
    temperature: float = 0.1
    filter_alpha: float = 0.5
    iterations: int = 1
    nthread: int | None = None
    gap_cost: float = 0.0

    def __post_init__(self) -> None:
        if self.horizon < 2 or self.num_samples < 2 or self.num_knots < 2 or self.iterations < 1:
            raise ValueError(f"MPPIConfig needs horizon, num_samples, num_knots >= 2 and iterations >= 1: {self}")
        if not (0 < self.filter_alpha <= 1) or self.noise_sigma < 0 or self.temperature <= 0:
            raise ValueError(f"MPPIConfig: filter_alpha in (0, 1], noise_sigma >= 0, temperature > 0: {self}")
        if self.nthread is not None and self.nthread < 0:
            raise ValueError(f"MPPIConfig.nthread must be None or >= 0 (0 = the calling thread), got {self.nthread}")
        if not np.isfinite(self.gap_cost) or self.gap_cost < 0:
            raise ValueError(f"MPPIConfig.gap_cost must be a finite number >= 0 (0 = off), got {self.gap_cost}")

    def signature(self) -> dict[str, Any]:
        """The settings that change the planner's actions (a dataset's generation signature):
        ``nthread`` is left out (each rollout is sequential), ``gap_cost`` when 0 (the signature of
        datasets made before the option stays the same)."""
        values = {k: v for k, v in dataclasses.asdict(self).items() if k != "nthread"}
        if not self.gap_cost:
            del values["gap_cost"]
        return values


# ---------------------------------------------------------------------------------------------------
# task costs


class TaskCost:
    """A shaped running cost. ``measure`` reads F numbers from one simulator state (after
    ``mj_kinematics``); ``cost`` maps (K, H, F) measurements to (K, H) per-step costs;
    ``progress`` is a scalar in [0, 1] for logs and demo ranking."""

    feature_dim: int

    def __init__(self, model: mujoco.MjModel):
        self.model = model

    def measure(self, data: mujoco.MjData) -> np.ndarray:
        raise NotImplementedError

    def cost(self, features: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def progress(self, features: np.ndarray) -> float:
        raise NotImplementedError


class DoorCost(TaskCost):
    """Door: reach the handle, turn the latch (joint ``latch``, 0..1.8 rad), open the hinge
    (``door_hinge``, success at >= 1.35 rad, limit 1.57).

    Features: palm (3), handle (3), latch angle, hinge angle.
    """

    feature_dim = 8
    reach_weight = 2.0
    latch_weight = 1.0
    hinge_weight = 3.0
    latch_goal = 1.2

    def __init__(self, model: mujoco.MjModel):
        super().__init__(model)
        self.palm = model.site(PALM_SITE).id
        self.handle = model.site("S_handle").id
        self.latch = model.jnt_qposadr[model.joint("latch").id]
        self.hinge = model.jnt_qposadr[model.joint("door_hinge").id]

    def measure(self, data: mujoco.MjData) -> np.ndarray:
        return np.concatenate(
            [data.site_xpos[self.palm], data.site_xpos[self.handle], [data.qpos[self.latch], data.qpos[self.hinge]]]
        )

    def cost(self, features: np.ndarray) -> np.ndarray:
        reach = np.linalg.norm(features[..., 0:3] - features[..., 3:6], axis=-1)
        latch_gap = np.clip(self.latch_goal - features[..., 6], 0.0, None)
        hinge_gap = 1.57 - features[..., 7]
        return self.reach_weight * reach + self.latch_weight * latch_gap + self.hinge_weight * hinge_gap

    def progress(self, features: np.ndarray) -> float:
        return float(np.clip(features[7] / 1.35, 0.0, 1.0))


class HammerCost(TaskCost):
    """Hammer: grasp and lift the hammer, bring its head to the nail, drive the nail home
    (success: nail head within 1 cm of ``nail_goal``; the nail's full travel is 9 cm).

    Features: palm (3), hammer handle (body ``Object``) (3), head site ``tool`` (3), nail head
    ``S_target`` (3), nail-to-goal distance, clearance between the nail head and the hammer's neck.

    The neck term penalises the neck (the thin shaft between handle and head) coming within
    ``neck_clearance`` of the nail head: without it a third of the successful trial runs drove the
    nail by sweeping the neck across it (:func:`hammer_strike_report` credits the travel to the neck).

    Trials (layout 0, three planner seeds each, 150 steps) of variants of this cost: gating the
    head-to-nail term until the hammer is lifted, a finger-closure bonus near the handle, or a
    fingertip-to-handle term each *lowered* the lift rate (the head term, active from the start,
    is what makes the planner rotate the grasped hammer up; the fingertip term pulls the fingers
    to the handle and keeps the palm away), so the cost is the plain sum below.
    """

    feature_dim = 14
    reach_weight = 2.0
    lift_weight = 2.0
    head_weight = 2.0
    nail_weight = 30.0
    neck_weight = 20.0
    lift_height = 0.10
    neck_clearance = 0.05  # m, neck axis to nail-head centre: nail-head radius 3.5 cm + neck radius 0.7 cm + 0.8 cm

    def __init__(self, model: mujoco.MjModel):
        super().__init__(model)
        self.palm = model.site(PALM_SITE).id
        self.hammer = model.body("Object").id
        self.head = model.site("tool").id
        self.nail = model.site("S_target").id
        self.goal = model.site("nail_goal").id
        self.neck = model.geom("neck").id
        self.neck_half_length = float(model.geom_size[self.neck][1])

    def measure(self, data: mujoco.MjData) -> np.ndarray:
        nail = data.site_xpos[self.nail]
        # Distance from the nail head to the neck capsule's axis segment (geom frame z axis).
        axis = data.geom_xmat[self.neck].reshape(3, 3)[:, 2]
        along = np.clip(np.dot(nail - data.geom_xpos[self.neck], axis), -self.neck_half_length, self.neck_half_length)
        neck_distance = np.linalg.norm(nail - data.geom_xpos[self.neck] - along * axis)
        return np.concatenate(
            [
                data.site_xpos[self.palm],
                data.xpos[self.hammer],
                data.site_xpos[self.head],
                nail,
                [np.linalg.norm(nail - data.site_xpos[self.goal]), neck_distance],
            ]
        )

    def cost(self, features: np.ndarray) -> np.ndarray:
        reach = np.linalg.norm(features[..., 0:3] - features[..., 3:6], axis=-1)
        lift_gap = np.clip(self.lift_height - features[..., 5], 0.0, None)
        head_to_nail = np.linalg.norm(features[..., 6:9] - features[..., 9:12], axis=-1)
        return (
            self.reach_weight * reach
            + self.lift_weight * lift_gap
            + self.head_weight * head_to_nail
            + self.nail_weight * features[..., 12]
            + self.neck_weight * np.clip(self.neck_clearance - features[..., 13], 0.0, None)
        )

    def progress(self, features: np.ndarray) -> float:
        # The nail head starts ~9 cm from its goal (its full travel); success is < 1 cm.
        return float(np.clip((0.09 - features[12]) / 0.08, 0.0, 1.0))


class PenCost(TaskCost):
    """Pen: align the pen's axis with the target pen's (success: cosine > 0.95) while keeping it
    within 7.5 cm of ``eps_ball``; dropping it (z < 0.075 m) is penalised.

    Features: pen position (3), goal position (3), pen axis (3), goal axis (3).

    The pen rests on the palm and slips out when rotated far: failed trial runs reached cosine
    > 0.95 only after the pen had left the 7.5 cm ball. Hence a steep ``escape`` penalty beyond
    ``position_margin`` (5 cm). (A pen-speed penalty, 64 samples, noise 0.4 or a stronger filter
    did not rescue the two hardest trial layouts, which need ~120 degree turns.)
    """

    feature_dim = 12
    orientation_weight = 2.0
    position_weight = 2.0
    escape_weight = 50.0
    position_margin = 0.05  # m; success allows 0.075
    drop_weight = 5.0

    def __init__(self, model: mujoco.MjModel):
        super().__init__(model)
        self.pen = model.body("Object").id
        self.goal = model.site("eps_ball").id
        self.pen_top, self.pen_bottom = model.site("object_top").id, model.site("object_bottom").id
        self.goal_top, self.goal_bottom = model.site("target_top").id, model.site("target_bottom").id

    def measure(self, data: mujoco.MjData) -> np.ndarray:
        pen_axis = data.site_xpos[self.pen_top] - data.site_xpos[self.pen_bottom]
        goal_axis = data.site_xpos[self.goal_top] - data.site_xpos[self.goal_bottom]
        return np.concatenate(
            [
                data.xpos[self.pen],
                data.site_xpos[self.goal],
                pen_axis / max(np.linalg.norm(pen_axis), 1e-9),
                goal_axis / max(np.linalg.norm(goal_axis), 1e-9),
            ]
        )

    def cost(self, features: np.ndarray) -> np.ndarray:
        distance = np.linalg.norm(features[..., 0:3] - features[..., 3:6], axis=-1)
        cosine = np.sum(features[..., 6:9] * features[..., 9:12], axis=-1)
        escape = np.clip(distance - self.position_margin, 0.0, None)
        dropped = features[..., 2] < 0.075
        return (
            self.orientation_weight * (1 - cosine)
            + self.position_weight * distance
            + self.escape_weight * escape
            + self.drop_weight * dropped
        )

    def progress(self, features: np.ndarray) -> float:
        cosine = float(np.dot(features[6:9], features[9:12]))
        return float(np.clip((cosine + 1) / 1.95, 0.0, 1.0))


TASK_COSTS: dict[str, type[TaskCost]] = {"door": DoorCost, "hammer": HammerCost, "pen": PenCost}


# ---------------------------------------------------------------------------------------------------
# the planner


def low_pass(commands: np.ndarray, previous: np.ndarray, alpha: float) -> np.ndarray:
    """The executed-action filter over a horizon: (..., H, A) commands, (..., A) last executed -> (..., H, A)."""
    out = np.empty_like(commands)
    current = np.broadcast_to(previous, commands.shape[:-2] + commands.shape[-1:]).copy()
    for t in range(commands.shape[-2]):
        current = current + alpha * (commands[..., t, :] - current)
        out[..., t, :] = current
    return out


class MPPIPlanner:
    """MPPI over normalized joint-target sequences for one :class:`AdroitPointCloudEnv` (module docstring).

    ``action_repeat`` k: every planned action is held for k env steps (rollouts included), so one
    plan step is k x ``frame_skip`` MuJoCo steps.
    """

    def __init__(self, env: AdroitPointCloudEnv, config: MPPIConfig | None = None, seed: int = 0,
                 action_repeat: int = 1):
        self.env = env
        self.config = config or MPPIConfig()
        self.model = env.model
        self.simulator = env.unwrapped_adroit
        self.action_repeat = check_action_repeat(action_repeat)
        self.frame_skip = int(self.simulator.frame_skip)
        self.substeps = self.frame_skip * self.action_repeat  # MuJoCo steps a plan step holds its action
        self.act_mean = np.asarray(self.simulator.act_mean, dtype=np.float64)
        self.act_rng = np.asarray(self.simulator.act_rng, dtype=np.float64)
        self.cost_fn = TASK_COSTS[normalize_task_name(env.task)](self.model)
        self.rng = np.random.default_rng(seed)
        nthread = self.config.nthread or 1
        self._rollout = mj_rollout.Rollout(nthread=self.config.nthread or 0)
        self._rollout_datas = [mujoco.MjData(self.model) for _ in range(nthread)]
        self._scratch = mujoco.MjData(self.model)
        self._knot_times = np.linspace(0, self.config.horizon - 1, self.config.num_knots)
        self.plan: np.ndarray | None = None
        self.last_executed: np.ndarray | None = None

    def close(self) -> None:
        self._rollout.close()

    def hold_action(self) -> np.ndarray:
        """(A,) normalized action whose servo targets equal the current joint positions."""
        return self.normalized_joints(self.env.data.qpos[: self.model.nu])

    def normalized_joints(self, q: np.ndarray) -> np.ndarray:
        """(..., A) joint positions -> the normalized actions whose targets they are (clipped to [-1, 1])."""
        return np.clip((q - self.act_mean) / self.act_rng, -1.0, 1.0)

    def reset(self) -> None:
        """Start a plan from the hold action (call after ``env.reset``)."""
        hold = self.hold_action()
        self.plan = np.tile(hold, (self.config.horizon, 1))
        self.last_executed = hold.copy()

    def _sample_noise(self) -> np.ndarray:
        """(K, H, A) knot noise, linearly interpolated, zero at t = 0 and for sample 0."""
        cfg = self.config
        knots = self.rng.normal(0.0, cfg.noise_sigma, size=(cfg.num_samples, cfg.num_knots, self.model.nu))
        knots[:, 0] = 0.0
        knots[0] = 0.0
        steps = np.arange(cfg.horizon)
        # Piecewise-linear interpolation along the horizon, for all (sample, actuator) pairs at once.
        right = np.clip(np.searchsorted(self._knot_times, steps, side="right"), 1, cfg.num_knots - 1)
        left = right - 1
        span = self._knot_times[right] - self._knot_times[left]
        frac = ((steps - self._knot_times[left]) / span)[None, :, None]
        return knots[:, left] * (1 - frac) + knots[:, right] * frac

    def rollout_costs(self, state: np.ndarray, commands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Simulate (K, H, A) command sequences from ``state``; returns (K,) total cost, (K, H, F) features."""
        cfg = self.config
        executed = low_pass(commands, self.last_executed, cfg.filter_alpha)
        executed = np.clip(executed, -1.0, 1.0)
        ctrl = self.act_mean + executed * self.act_rng
        ctrl = np.repeat(ctrl, self.substeps, axis=1)  # zero-order hold over each plan step's substeps
        num_samples = commands.shape[0]
        states, _ = self._rollout.rollout(
            self.model, self._rollout_datas, np.tile(state, (num_samples, 1)), ctrl, skip_checks=False
        )
        step_states = states[:, self.substeps - 1 :: self.substeps]  # (K, H, nstate) after each plan step
        features = np.empty((num_samples, cfg.horizon, self.cost_fn.feature_dim))
        scratch = self._scratch
        for k in range(num_samples):
            for t in range(cfg.horizon):
                mujoco.mj_setState(self.model, scratch, step_states[k, t], STATE_SPEC)
                mujoco.mj_kinematics(self.model, scratch)
                features[k, t] = self.cost_fn.measure(scratch)
        costs = self.cost_fn.cost(features).sum(axis=1)
        if cfg.gap_cost:
            costs = costs + cfg.gap_cost * self.target_joint_gap(state, step_states, executed).sum(axis=1)
        return costs, features

    def target_joint_gap(self, state: np.ndarray, step_states: np.ndarray, executed: np.ndarray) -> np.ndarray:
        """(K, H) RMS over actuators of executed[t] - hold(q[t]), q[t] the joints before plan step t
        (``state``'s for t = 0, then those after each simulated step): :attr:`MPPIConfig.gap_cost`."""
        nu = self.model.nu
        # mjSTATE_FULLPHYSICS vectors: time, then qpos (the hand's joints first, actuator i -> qpos i).
        after = step_states[:, :, 1 : 1 + nu]
        before = np.concatenate([np.broadcast_to(state[1 : 1 + nu], after[:, :1].shape), after[:, :-1]], axis=1)
        return np.sqrt(np.mean((executed - self.normalized_joints(before)) ** 2, axis=-1))

    def act(self) -> tuple[np.ndarray, dict[str, Any]]:
        """One MPPI update from the env's current state; returns the (A,) filtered action to execute."""
        if self.plan is None:
            self.reset()
        cfg = self.config
        state = self.env.get_physics_state()
        for _ in range(cfg.iterations):
            noise = self._sample_noise()
            candidates = np.clip(self.plan[None] + noise, -1.0, 1.0)
            costs, _ = self.rollout_costs(state, candidates)
            spread = max(float(costs.max() - costs.min()), 1e-9)
            weights = np.exp(-(costs - costs.min()) / (cfg.temperature * spread))
            weights /= weights.sum()
            self.plan = np.clip(self.plan + np.einsum("k,kha->ha", weights, candidates - self.plan[None]), -1.0, 1.0)
        command = self.plan[0]
        action = self.last_executed + cfg.filter_alpha * (command - self.last_executed)
        self.last_executed = action.copy()
        self.plan = np.concatenate([self.plan[1:], self.plan[-1:]], axis=0)
        return action.astype(np.float32), {"best_cost": float(costs.min()), "nominal_cost": float(costs[0])}


# ---------------------------------------------------------------------------------------------------
# episodes

# The DART noise generator's seed is [planner seed, DART_SEED_SALT] (independent of the planner's).
DART_SEED_SALT = 44


def simulate_action(env: AdroitPointCloudEnv, action: np.ndarray, action_repeat: int = 1) -> tuple[float, bool]:
    """Apply ``action`` for ``action_repeat`` env steps of the simulator (no rendering):
    (summed reward, success at any of them)."""
    total, success = 0.0, False
    for _ in range(action_repeat):
        _, reward, _, _, info = env.unwrapped_adroit.step(action)
        total += reward
        success = success or bool(info.get("success", False))
    return total, success


@dataclasses.dataclass
class ExpertEpisode:
    """One expert attempt, enough to rebuild every frame (reset with ``seed``, then set ``states``).

    Attributes:
        task, seed: the layout (``env.reset(seed=seed)``).
        actions: (T, A) float32 executed (filtered) normalized actions.
        states: (T, nstate) float64 ``mjSTATE_FULLPHYSICS`` *before* each action.
        successes: (T,) bool ``info["is_success"]`` after each action.
        progress: (T,) task progress in [0, 1] after each action (ranking, logs).
        success: any success; first_success_step: index of the first, or -1.
        wall_time_s: planning + simulation time.
        expert_seed: the planner's noise seed (retries reseed it).
        extra: ``rewards`` (T,) gymnasium-robotics' dense reward (summed over a repeated action's
            env steps); ``hammer_strike`` (hammer).
        executed_actions: (T, A) float32 what was applied when it differs from ``actions`` (DART
            noise: ``actions`` are the planner's clean labels); None = ``actions``.
        action_repeat: env steps each action was held for (``states[t + 1]`` is the state after
            ``action_repeat`` env steps of ``executed[t]``).
    """

    task: str
    seed: int
    actions: np.ndarray
    states: np.ndarray
    successes: np.ndarray
    progress: np.ndarray
    success: bool
    first_success_step: int
    wall_time_s: float
    expert_seed: int
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)
    executed_actions: np.ndarray | None = None
    action_repeat: int = 1

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def executed(self) -> np.ndarray:
        """(T, A) the actions the simulator received (``actions`` unless DART noise was injected)."""
        return self.actions if self.executed_actions is None else self.executed_actions

    def ranking_key(self) -> tuple:
        """Higher is better: success, then earlier success, then final progress (Table I's "top N")."""
        early = -self.first_success_step if self.success else -np.inf
        return (bool(self.success), early, float(self.progress[-1]) if len(self.progress) else 0.0)


def run_expert_episode(
    env: AdroitPointCloudEnv,
    seed: int,
    config: MPPIConfig | None = None,
    *,
    expert_seed: int | None = None,
    max_steps: int | None = None,
    extra_steps_after_success: int = 0,
    step_callback: Callable[[int], None] | None = None,
    action_repeat: int = 1,
    dart_noise: float = 0.0,
) -> ExpertEpisode:
    """Run the MPPI expert on layout ``seed`` until success (+ ``extra_steps_after_success``) or ``max_steps``.

    Observations (clouds) are not rendered here: the dataset writer rebuilds them from the saved
    states of the episodes it keeps, which is far cheaper than rendering every candidate.

    ``max_steps`` counts decisions (recorded actions); ``action_repeat`` k holds each for k env
    steps (the planner plans at that period too; a step's reward is the sum, its success any).
    ``dart_noise`` sigma > 0 (DART): the simulator gets ``clip(a + N(0, sigma^2 I), -1, 1)`` while
    ``actions`` keep the planner's clean ``a`` (``executed_actions`` the noisy ones); the planner's
    filter continues from its clean action. The noise has its own generator (seed
    ``[expert_seed, DART_SEED_SALT]``): sigma = 0 draws nothing, the planner's samples are unchanged.
    """
    config = config or MPPIConfig()
    action_repeat = check_action_repeat(action_repeat)
    if not np.isfinite(dart_noise) or dart_noise < 0:
        raise ValueError(f"dart_noise must be a finite number >= 0, got {dart_noise}")
    max_steps = int(max_steps or env._max_episode_steps)
    start = time.perf_counter()
    planner_seed = int(seed if expert_seed is None else expert_seed)
    env.reset(seed=int(seed))
    planner = MPPIPlanner(env, config, seed=planner_seed, action_repeat=action_repeat)
    planner.reset()
    dart_rng = np.random.default_rng([planner_seed, DART_SEED_SALT])
    actions, executed_actions, states, successes, progress, rewards = [], [], [], [], [], []
    first_success, remaining_after = -1, None
    cost_fn = planner.cost_fn
    try:
        for step in range(max_steps):
            states.append(env.get_physics_state())
            action, _ = planner.act()
            executed = action
            if dart_noise > 0:
                noise = dart_rng.normal(0.0, dart_noise, size=action.shape)
                executed = np.clip(action + noise, -1.0, 1.0).astype(np.float32)
            # The simulator directly (not env.step): no cloud rendering per candidate step.
            reward, success = simulate_action(env, executed, action_repeat)
            rewards.append(reward)
            actions.append(action)
            executed_actions.append(executed)
            successes.append(success)
            progress.append(cost_fn.progress(cost_fn.measure(env.data)))
            if step_callback is not None:
                step_callback(step)
            if success and first_success < 0:
                first_success = step
                remaining_after = extra_steps_after_success
            if remaining_after is not None:
                if remaining_after <= 0:
                    break
                remaining_after -= 1
    finally:
        planner.close()
    episode = ExpertEpisode(
        task=env.task,
        seed=int(seed),
        actions=np.asarray(actions, dtype=np.float32),
        states=np.asarray(states, dtype=np.float64),
        successes=np.asarray(successes, dtype=bool),
        progress=np.asarray(progress, dtype=np.float64),
        success=first_success >= 0,
        first_success_step=first_success,
        wall_time_s=time.perf_counter() - start,
        expert_seed=planner_seed,
        extra={"rewards": np.asarray(rewards, dtype=np.float32)},
        executed_actions=np.asarray(executed_actions, dtype=np.float32) if dart_noise > 0 else None,
        action_repeat=action_repeat,
    )
    if env.task == "hammer":
        episode.extra["hammer_strike"] = hammer_strike_report(env, episode)
    return episode


# ---------------------------------------------------------------------------------------------------
# hammer check


def hammer_strike_report(env: AdroitPointCloudEnv, episode: ExpertEpisode) -> dict[str, Any]:
    """Did the nail go in because the hammer *head* hit it? Replays the episode's MuJoCo substeps.

    The nail keeps sliding after an impact (its joint has only friction loss), so most of its
    travel happens with nothing touching it. Every substep's nail travel (joint ``nail_dir``
    increasing) is therefore credited to the *last* set of geoms that touched the nail
    (``data.contact``): "head", "neck", "handle" (the hammer's geoms) or "hand" (any hand geom).
    ``head_fraction`` is the fraction of travel credited to a contact that includes the head,
    ``hand_fraction`` to one that includes the hand; a real strike has head_fraction near 1.
    """
    model = env.model
    data = mujoco.MjData(model)
    nail_body = model.body("nail").id
    hammer_body = model.body("Object").id
    board_body = model.body("nail_board").id
    hammer_names = {model.geom(g).name for g in range(model.ngeom) if model.geom_bodyid[g] == hammer_body}
    nail_qpos = model.jnt_qposadr[model.joint("nail_dir").id]
    simulator = env.unwrapped_adroit

    def toucher(geom: int) -> str | None:
        body = model.geom_bodyid[geom]
        if body == hammer_body:
            return model.geom(geom).name if model.geom(geom).name in hammer_names else "hammer"
        if body in (nail_body, board_body) or model.body(body).name == "table":
            return None
        return "hand"

    credit: dict[str, float] = {}
    last_touch: tuple[str, ...] = ()
    travel_total = 0.0
    for state, action in zip(episode.states, episode.executed, strict=True):
        mujoco.mj_setState(model, data, state, STATE_SPEC)
        data.ctrl[:] = simulator.act_mean + np.clip(action, -1, 1) * simulator.act_rng
        for _ in range(simulator.frame_skip * episode.action_repeat):
            before = data.qpos[nail_qpos]
            mujoco.mj_step(model, data)
            touching = set()
            for contact in data.contact[: data.ncon]:
                if model.geom_bodyid[contact.geom1] == nail_body:
                    name = toucher(contact.geom2)
                elif model.geom_bodyid[contact.geom2] == nail_body:
                    name = toucher(contact.geom1)
                else:
                    continue
                if name is not None:
                    touching.add(name)
            if touching:
                last_touch = tuple(sorted(touching))
            moved = data.qpos[nail_qpos] - before
            if moved > 0:
                travel_total += moved
                key = "+".join(last_touch) or "none"
                credit[key] = credit.get(key, 0.0) + float(moved)
    head = sum(v for k, v in credit.items() if "head" in k.split("+"))
    hand = sum(v for k, v in credit.items() if "hand" in k.split("+"))
    return {
        "nail_travel_m": float(travel_total),
        "head_fraction": head / travel_total if travel_total > 0 else 0.0,
        "hand_fraction": hand / travel_total if travel_total > 0 else 0.0,
        "credit_m": {k: round(v, 5) for k, v in sorted(credit.items())},
        "head_strike": bool(travel_total > 0.01 and head / travel_total > 0.9),
    }


# ---------------------------------------------------------------------------------------------------
# robustness


# Extra env steps a replay holds the last action for after a demo's actions run out: a demo ends
# at its first success, so noise that delays the success by a few steps still counts.
REPLAY_EXTRA_STEPS = 10


def replay_seed(layout_seed: int, replay: int, noise_std: float) -> list[int]:
    """The noise generator's seed of one noisy replay (``np.random.default_rng`` entropy)."""
    return [int(layout_seed), int(replay), round(float(noise_std) * 1e6)]


def replay_open_loop(
    env: AdroitPointCloudEnv,
    seed: int,
    actions: np.ndarray,
    noise_std: float = 0.0,
    rng: np.random.Generator | None = None,
    *,
    action_repeat: int = 1,
    extra_steps: int = REPLAY_EXTRA_STEPS,
) -> dict[str, Any]:
    """Replay a demo's (T, A) actions open loop on layout ``seed``, each plus N(0, noise_std^2)
    noise (clipped to [-1, 1]), then hold the last action (with fresh noise) for ``extra_steps``
    more; every action is held ``action_repeat`` env steps. Simulator only (one reset render).

    Returns ``{"success", "first_success_step" (decision index, -1 if none), "steps"}``.
    ``noise_std`` 0 replays the demo exactly (a deterministic simulation reaches its states).
    """
    action_repeat = check_action_repeat(action_repeat)
    actions = np.asarray(actions, dtype=np.float32)
    if noise_std < 0:
        raise ValueError(f"noise_std must be >= 0, got {noise_std}")
    if noise_std > 0 and rng is None:
        raise ValueError("replay_open_loop: a noisy replay needs its rng (replay_seed gives the benchmarks' seeds)")
    env.reset(seed=int(seed))
    schedule = list(actions) + [actions[-1]] * int(extra_steps) if len(actions) else []
    for step, action in enumerate(schedule):
        if noise_std > 0:
            action = np.clip(action + rng.normal(0.0, noise_std, size=action.shape), -1.0, 1.0).astype(np.float32)
        _, success = simulate_action(env, action, action_repeat)
        if success:
            return {"success": True, "first_success_step": step, "steps": step + 1}
    return {"success": False, "first_success_step": -1, "steps": len(schedule)}


def replay_robustness(
    env: AdroitPointCloudEnv,
    seed: int,
    actions: np.ndarray,
    noise_std: float,
    replays: int,
    *,
    action_repeat: int = 1,
    extra_steps: int = REPLAY_EXTRA_STEPS,
) -> dict[str, Any]:
    """``replays`` noisy open-loop replays of one demo (:func:`replay_open_loop`, seeds
    :func:`replay_seed`): ``{"noise_std", "replays", "successes", "first_success_steps"}``.
    Noise 0 is deterministic: one replay stands for all ``replays``."""
    runs = 1 if noise_std == 0 else int(replays)
    results = [
        replay_open_loop(env, seed, actions, noise_std, np.random.default_rng(replay_seed(seed, i, noise_std)),
                  action_repeat=action_repeat, extra_steps=extra_steps)
        for i in range(runs)
    ]
    if noise_std == 0:
        results = results * int(replays)
    return {
        "noise_std": float(noise_std),
        "replays": int(replays),
        "successes": int(sum(r["success"] for r in results)),
        "first_success_steps": [int(r["first_success_step"]) for r in results],
    }
