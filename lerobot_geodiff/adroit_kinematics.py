"""Forward kinematics of the Adroit hand: joint-target actions -> palm / fingertip positions.

GeoDiff's physics-aware scoring (paper Sec. III-B, eqs. 6-11) and physical-consistency loss
(Sec. III-C, eqs. 14-17) work on end-effector *positions* (..., T, 3). Meta-World actions are
Cartesian deltas and become positions by integration (``physics.delta_actions_to_positions``), but
Adroit actions are joint targets of position servos. This module maps them to Cartesian positions
by forward kinematics, after which the same ``lerobot_geodiff.physics`` functions apply unchanged.

Action -> joint target
----------------------
gymnasium-robotics' Adroit envs clip an action ``a`` in [-1, 1]^A and send
``q_target = act_mean + a * act_rng`` to A position actuators, where ``act_mean`` / ``act_rng`` are
the mid-point and half-width of each actuator's ``ctrlrange``. Actuator i drives joint i
(``actuator_trnid[i, 0] == i``) in all three models (door: 3 arm slide/hinge + 1 arm rotation, 2
wrist, 22 finger joints, A = 28; hammer: 2 arm rotations + 24, A = 26; pen: 24 wrist/finger joints,
A = 24). A zero action is therefore the *mid-range* of every joint, not "stay where you are".
:meth:`AdroitForwardKinematics.joint_targets` does this map and then clamps the targets to the
joint limits (``jnt_range``; a servo cannot drive a joint past its limit, and the ctrlranges
exceed the limits by up to 0.03 rad).

Choice: FK of the commanded targets
-----------------------------------
Positions are the FK of the joint *targets* at each step, i.e. where the palm would be if the
servos tracked perfectly: the commanded path, exactly as ``delta_actions_to_positions`` gives
Meta-World's commanded (not achieved) mocap path. The achieved path lags the targets (servo
dynamics) and stops at contacts; a rollout of the simulator would give it, but it needs the full
state of every candidate and is not differentiable. Kinematics alone is exact for the command:
this module is a differentiable re-implementation of MuJoCo's ``mj_kinematics`` for the hand's
kinematic chain (hinge and slide joints, fixed body offsets read from the ``MjModel``), in torch,
so ONE function serves scoring (no gradient) and the loss (gradient through ``a``). It equals
MuJoCo's own ``site_xpos`` to float precision (:meth:`mujoco_site_positions` is the reference
implementation on a scratch ``MjData``; ``tests/test_adroit_kinematics.py`` checks both agree).
The clamp to joint limits has zero gradient outside the limits (like ``torch.clamp`` elsewhere).

Only hand joints move the hand: object joints (door hinge, hammer, pen) are not in the chain, and
the per-episode randomisation only moves object bodies, so the FK needs no simulator state.

Evaluation
----------
One node per joint on the paths world -> sites (door 28, hammer 26, pen 24 for all six sites).
A node's transform from its parent node is ``fixed prefix o joint(theta)``: the prefix folds the
body offsets (``body_pos``, ``body_quat``; jointless bodies such as pen's forearm included) and is
combined with the joint at init, so each node's 4x4 transform is a constant linear map of
``[1, cos(theta), sin(theta), theta]`` (hinge: Rodrigues about the axis through the anchor; slide:
``theta * axis``), theta = q - qpos0. Per call, with the batch (all leading dims, M) as the last,
contiguous dim:

- all local transforms in one ``bmm``: (J, 16, F) @ (J, F, M);
- nodes on the paths of >= 2 sites (the six sites: door's 4 arm + 2 wrist joints) get world
  transforms top-down, nodes of one depth together (3x4 o 4x4 per node);
- every other node lies on one site's tail below its last shared node; tails run right to left
  on the site's point (4x4 @ 4-vector per joint, the five fingers side by side: door 5 steps of
  5, 5, 5, 5, 2 nodes), then the shared node's world transform applies. The palm alone is one
  tail of 6 joints (door), no matrix products.

Every constant is a buffer, so any device works.

Servo response (issue 44)
-------------------------
The commanded path is not where the palm goes: the position servos lag far behind the targets
(door: the commanded palm is ~27 cm from the palm one step later, which moves ~1.5 cm a step).
:func:`servo_rollout` is a per-joint first-order model of the servos' response,
``q[t+1] = q[t] + k_j (target[t] - q[t])`` (one 10 ms env step), rolled out from the *observed*
joints over a chunk of commanded targets; its FK (:meth:`AdroitForwardKinematics.servo_positions`,
``servo_site_positions``) is much closer to the path the hand takes (door demos, 16-step windows:
8.3 cm mean from the observed palm against 30.1 cm for the commanded path; ``benchmarks/bench_adroit_servo.py``
prints both). The servos are second-order (the arm accelerates over several steps, sags under
gravity), so the first-order model is an approximation. The gains :data:`SERVO_GAINS` are constants, least-squares fits on
recorded MPPI demos (``bench_adroit_servo.py --fit``), so the model needs no simulator state.
The rollout is linear in the observed joints and the targets (differentiable, any leading dims).
GeoDiff scores, guides and penalises this path instead of the commanded one with
``GeodiffConfig.joint_path="servo"`` (the observed joints from ``observation.state[3:3 + A]``);
the default stays ``"commanded"``.

Sites: ``S_grasp`` (the palm point that the Adroit rewards and ``agent_pos[:3]`` use; the default,
eqs. 6-17's "end-effector") and the five fingertips ``S_fftip`` ... ``S_thtip``.

Usage::

    fk = AdroitForwardKinematics("door")               # an nn.Module: .to(device) moves its constants
    palm = fk.positions(actions)                       # (..., T, A) in [-1, 1] -> (..., T, 3)
    tips = fk.site_positions(actions)                  # (..., T, S, 3) for fk.site_names
    palm = fk.positions(q, normalized=False)           # joint targets in rad / m instead
    palm = fk.servo_positions(actions, q_observed)     # the servo model's palm path from the observed joints
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from torch import Tensor, nn

from lerobot_geodiff.envs.adroit_pc import (
    FINGERTIP_SITES,
    PALM_SITE,
    TASKS,
    make_adroit_simulator,
    normalize_task_name,
)

__all__ = [
    "COLLISION_SITES",
    "FINGERTIP_SITES",
    "PALM_SITE",
    "SERVO_GAINS",
    "SERVO_GAINS_SOURCE",
    "AdroitForwardKinematics",
    "servo_rollout",
]

# The hand's collision body for eqs. 10 / 17 and the evaluator's model-based rate: palm and fingertips.
COLLISION_SITES = (PALM_SITE, *FINGERTIP_SITES)

# Per-joint gains k_j of the first-order servo model q[t+1] = q[t] + k_j (target[t] - q[t]) (one env
# step, 10 ms), actuator order (= qpos[:A]); least squares over every step of recorded MPPI demos,
# printed by ``python benchmarks/bench_adroit_servo.py --dataset <dataset> --task <task> --fit``.
# SERVO_GAINS_SOURCE says which demos.
SERVO_GAINS: dict[str, tuple[float, ...]] = {
    "door": (
        0.0242, 0.0802, 0.0898, 0.0605, 0.0118, 0.0042, 0.0334,
        0.0518, 0.0466, 0.0390, 0.0153, 0.0297, 0.0284, 0.0418,
        0.0114, 0.0312, 0.0377, 0.0279, 0.0482, 0.0572, 0.0583,
        0.0507, 0.0546, 0.0371, 0.0357, 0.0428, 0.0460, 0.1178,
    ),
    "hammer": (
        0.0796, 0.0313, 0.0598, 0.0557, 0.0444, 0.0970, 0.0774,
        0.0733, 0.0469, 0.0563, 0.0433, 0.0319, 0.0349, 0.0718,
        0.0428, 0.0854, 0.0293, 0.0524, 0.0646, 0.0418, 0.0579,
        0.1112, 0.0950, 0.0900, 0.0353, 0.1115,
    ),
    "pen": (
        0.1196, 0.1251, 0.0905, 0.1192, 0.0405, 0.0449, 0.0787,
        0.1215, 0.0363, 0.0279, 0.0702, 0.1172, 0.0757, 0.0863,
        0.0454, 0.1450, 0.1318, 0.0162, 0.0596, 0.1313, 0.1087,
        0.1264, 0.1329, 0.1443,
    ),
}
SERVO_GAINS_SOURCE: dict[str, str] = {
    "door": "6 MPPI door demos (seeds 0-5, MPPIConfig() defaults, all successes; 474 frames), 2026-12-25",
    "hammer": "4 MPPI hammer demos (seeds 0-3, MPPIConfig() defaults, capped at 120 steps, 2 successes; 438 frames), 2026-12-25",
    "pen": "4 MPPI pen demos (seeds 0-3, MPPIConfig() defaults, capped at 120 steps, 1 success; 373 frames), 2026-12-25",
}


def servo_rollout(initial_joints: Tensor, targets: Tensor, gains: Tensor) -> Tensor:
    """The first-order servo model rolled out over a chunk: (..., J) joints now, (..., T, J) targets,
    (J,) gains -> (..., T, J) joints after each step, ``q[t+1] = q[t] + k (target[t] - q[t])``.

    ``initial_joints`` broadcasts against ``targets.shape[:-2]`` (e.g. (B, 1, J) with (B, N, T, J)).
    Output t is the joints after target t (where ``FK(target[t])`` puts the commanded palm). k = 1
    gives the targets, k = 0 the initial joints throughout; a constant target c is approached as
    ``c + (1 - k)^(t+1) (q0 - c)``. Linear in the joints and targets, differentiable in all three.
    """
    if targets.ndim < 2 or initial_joints.shape[-1] != targets.shape[-1] or gains.shape != targets.shape[-1:]:
        raise ValueError(
            f"servo_rollout: joints (..., J), targets (..., T, J), gains (J,); got {tuple(initial_joints.shape)}, "
            f"{tuple(targets.shape)}, {tuple(gains.shape)}"
        )
    gains = gains.to(targets.dtype)
    current = initial_joints.to(targets.dtype)
    steps = []
    for target in targets.unbind(-2):
        current = current + gains * (target - current)
        steps.append(current)
    return torch.stack(steps, dim=-2)


def _quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat, dtype=np.float64))
    return matrix.reshape(3, 3)


# Init-time (numpy, float64) rigid transforms are 3x4 ``[R | t]``: x -> R x + t.
_IDENTITY = np.concatenate([np.eye(3), np.zeros((3, 1))], axis=1)


def _affine(rot: np.ndarray, pos: np.ndarray) -> np.ndarray:
    return np.concatenate([rot, np.asarray(pos, dtype=np.float64).reshape(3, 1)], axis=1)


def _then(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """3x4 ``first`` o ``second`` (apply ``second``, then ``first``)."""
    return _affine(first[:, :3] @ second[:, :3], first[:, :3] @ second[:, 3] + first[:, 3])


def _joint_coefficients(hinge: bool, axis: np.ndarray, anchor: np.ndarray, prefix: np.ndarray) -> np.ndarray:
    """(4, 4, 4) coefficients of ``[1, cos(theta), sin(theta), theta]`` in the 4x4 transform ``prefix o joint(theta)``.

    Hinge (unit ``axis`` through ``anchor``): R = a a^T + cos (I - a a^T) + sin [a]_x (Rodrigues),
    t = anchor - R anchor. Slide: R = I, t = theta a. Row 3 is ``[0, 0, 0, 1]`` (constant term).
    """
    axis, anchor = np.asarray(axis, dtype=np.float64), np.asarray(anchor, dtype=np.float64)
    terms = np.zeros((4, 3, 4))
    if hinge:
        outer = np.outer(axis, axis)
        cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
        terms[0] = _affine(outer, anchor - outer @ anchor)
        terms[1] = _affine(np.eye(3) - outer, -(np.eye(3) - outer) @ anchor)
        terms[2] = _affine(cross, -cross @ anchor)
    else:
        terms[0] = _IDENTITY
        terms[3] = _affine(np.zeros((3, 3)), axis)
    # prefix o X = R_prefix X + [0 | t_prefix]; the offset belongs to the constant term.
    out = np.zeros((4, 4, 4))
    out[:, :3] = np.einsum("ik,nkj->nij", prefix[:, :3], terms)
    out[0, :3, 3] += prefix[:, 3]
    out[0, 3, 3] = 1.0
    return out


class AdroitForwardKinematics(nn.Module):
    """Differentiable FK of an Adroit task's hand, from (normalized) joint-target actions.

    Args:
        task: ``door`` / ``hammer`` / ``pen`` (any name :func:`normalize_task_name` accepts).
        sites: MuJoCo site names to return; the first is what :meth:`positions` returns.
            Default ``("S_grasp",)``, the palm; add :data:`FINGERTIP_SITES` for the fingertips.
        model: an ``MjModel`` of the task (default: a fresh gymnasium-robotics one).
        servo_gains: (A,) per-joint gains of the servo model in [0, 1] (:meth:`servo_joint_path`;
            default :data:`SERVO_GAINS` of the task).

    Constants are non-persistent buffers, float64 and int64 index tensors (``.to(device)`` moves
    them; nothing is saved in a policy checkpoint); computation runs in the input's dtype.
    """

    def __init__(self, task: str, sites: Sequence[str] = (PALM_SITE,), model: mujoco.MjModel | None = None,
                 servo_gains: Sequence[float] | None = None):
        super().__init__()
        self.task = normalize_task_name(task)
        if model is None:
            simulator = make_adroit_simulator(self.task)
            model = simulator.model
        self._model = model
        self.action_dim = TASKS[self.task].action_dim
        if model.nu != self.action_dim:
            raise ValueError(f"model has {model.nu} actuators, {self.task} expects {self.action_dim}")
        self.site_names = tuple(sites)
        if not self.site_names:
            raise ValueError("sites must name at least one MuJoCo site")

        ctrl_low, ctrl_high = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
        actuated_joint = model.actuator_trnid[:, 0].copy()
        joint_low = np.where(model.jnt_limited[actuated_joint], model.jnt_range[actuated_joint, 0], -np.inf)
        joint_high = np.where(model.jnt_limited[actuated_joint], model.jnt_range[actuated_joint, 1], np.inf)
        self.register_buffer("act_mean", torch.from_numpy((ctrl_low + ctrl_high) / 2), persistent=False)
        self.register_buffer("act_rng", torch.from_numpy((ctrl_high - ctrl_low) / 2), persistent=False)
        self.register_buffer("joint_low", torch.from_numpy(joint_low), persistent=False)
        self.register_buffer("joint_high", torch.from_numpy(joint_high), persistent=False)
        gains = np.asarray(SERVO_GAINS[self.task] if servo_gains is None else servo_gains, dtype=np.float64)
        if gains.shape != (self.action_dim,) or not np.all((gains >= 0) & (gains <= 1)):
            raise ValueError(f"servo_gains must be {self.action_dim} values in [0, 1], got shape {gains.shape}")
        self.register_buffer("servo_gains", torch.from_numpy(gains.copy()), persistent=False)
        joint_to_actuator = {int(j): i for i, j in enumerate(actuated_joint)}

        # Bodies on the paths world -> each site's body. MuJoCo numbers bodies so that a parent's id
        # is smaller than its children's: sorting the ids gives a valid evaluation order.
        site_ids = [model.site(name).id for name in self.site_names]
        chain: set[int] = set()
        for site_id in site_ids:
            body = int(model.site_bodyid[site_id])
            while body != 0:
                chain.add(body)
                body = int(model.body_parentid[body])
        # One node per joint. A node's frame is its body's frame after the body's joints up to that one
        # (mj_kinematics composes a body's joints in order); its transform from the parent node's frame
        # is ``fixed prefix o joint(theta)``, the prefix holding the body offsets (body_pos, body_quat)
        # since the parent node. frame[body] = (node of the body's last joint, -1 = world; fixed 3x4
        # transform from that node's frame to the body's frame).
        frame: dict[int, tuple[int, np.ndarray]] = {0: (-1, _IDENTITY)}
        parents, coefficients, actuators, qpos0, slides = [], [], [], [], []
        for body in sorted(chain):
            if model.body_mocapid[body] >= 0:
                raise ValueError(f"body {model.body(body).name!r} is a mocap body; its pose is not kinematic")
            node, offset = frame[int(model.body_parentid[body])]
            offset = _then(offset, _affine(_quat_to_matrix(model.body_quat[body]), model.body_pos[body]))
            for joint in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
                joint_type = int(model.jnt_type[joint])
                if joint_type not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                    raise ValueError(f"joint {model.joint(joint).name!r}: only hinge/slide joints are supported")
                hinge = joint_type == int(mujoco.mjtJoint.mjJNT_HINGE)
                coefficients.append(_joint_coefficients(hinge, model.jnt_axis[joint], model.jnt_pos[joint], offset))
                parents.append(node)
                actuators.append(joint_to_actuator.get(joint, -1))
                qpos0.append(float(model.qpos0[model.jnt_qposadr[joint]]))
                slides.append(not hinge)
                node, offset = len(parents) - 1, _IDENTITY
            frame[body] = (node, offset)

        # Sites: frame node (-1: fixed in the world) and homogeneous point in that node's frame.
        site_frame, site_points = [], []
        for site_id in site_ids:
            node, offset = frame[int(model.site_bodyid[site_id])]
            site_frame.append(node)
            site_points.append(np.append(offset[:, :3] @ model.site_pos[site_id] + offset[:, 3], 1.0))
        # A node on the paths of >= 2 sites is shared: its world transform is composed top-down, level
        # by level (nodes of one depth together). Every other node is on one site's tail: the chain
        # below the site's last shared node (its anchor; -1 = the world), applied right to left to the
        # site's point (a 4x4 times a 4-vector per joint; tails side by side, bottom first).
        uses = [0] * len(parents)
        for node in site_frame:
            while node >= 0:
                uses[node] += 1
                node = parents[node]
        shared = [k for k in range(len(parents)) if uses[k] >= 2]  # ancestors before descendants
        tails: dict[int, list[int]] = {}  # site -> tail nodes, bottom first
        anchors: dict[int, int] = {}
        for s, node in enumerate(site_frame):
            if node >= 0 and uses[node] < 2:
                tails[s] = []
                while node >= 0 and uses[node] < 2:
                    tails[s].append(node)
                    node = parents[node]
                anchors[s] = node
        depth: dict[int, int] = {}
        for k in shared:
            depth[k] = 0 if parents[k] < 0 else depth[parents[k]] + 1
        shared_order = sorted(shared, key=lambda k: depth[k])
        self._level_sizes = [sum(depth[k] == d for k in shared) for d in range(max(depth.values(), default=-1) + 1)]
        level_start = [int(x) for x in np.cumsum([0, *self._level_sizes])]
        position = {node: i for i, node in enumerate(shared_order)}  # index in the concatenated levels
        in_level = [i - level_start[depth[node]] for i, node in enumerate(shared_order)]
        node_parent = [0 if parents[node] < 0 else in_level[position[parents[node]]] for node in shared_order]
        self._level_start = level_start
        # Tails longest first; step k holds the k-th node from the bottom of every tail longer than k.
        tail_sites = sorted(tails, key=lambda s: -len(tails[s]))
        longest = max((len(t) for t in tails.values()), default=0)
        self._tail_sizes = [sum(len(tails[s]) > k for s in tail_sites) for k in range(longest)]
        order = shared_order + [tails[s][k] for k in range(longest) for s in tail_sites if len(tails[s]) > k]
        assert sorted(order) == list(range(len(parents)))

        self._all_actuated = all(actuator >= 0 for actuator in actuators)
        self._has_slide = any(slides)
        # (J, 16, F): node, row-major 4x4 entry, term [1, cos, sin] (+ theta with a slide joint).
        coef = np.array([coefficients[k] for k in order]).reshape(len(order), 4, 16).transpose(0, 2, 1)
        coef = coef[:, :, : 4 if self._has_slide else 3]
        self.register_buffer("joint_coef", torch.from_numpy(coef.copy()), persistent=False)
        actuator_index = [max(actuators[k], 0) for k in order]
        self.register_buffer("joint_actuator", torch.tensor(actuator_index, dtype=torch.long), persistent=False)
        # (J, 1): 1 for an actuated joint, 0 for one held at 0 (theta = -qpos0); qpos0 of each joint.
        actuated = [float(actuators[k] >= 0) for k in order]
        self.register_buffer("joint_actuated", torch.tensor(actuated, dtype=torch.float64).reshape(-1, 1), persistent=False)
        joint_qpos0 = torch.tensor([qpos0[k] for k in order], dtype=torch.float64).reshape(-1, 1)
        self.register_buffer("joint_qpos0", joint_qpos0, persistent=False)
        self.register_buffer("node_parent", torch.tensor(node_parent, dtype=torch.long), persistent=False)

        # Output groups, in this order: sites fixed in the world, sites on a shared node, tail sites.
        fixed_sites = [s for s, node in enumerate(site_frame) if node < 0]
        shared_sites = [s for s, node in enumerate(site_frame) if node >= 0 and uses[node] >= 2]
        grouped = fixed_sites + shared_sites + tail_sites
        self._site_counts = (len(fixed_sites), len(shared_sites), len(tail_sites))
        self._site_order_identity = grouped == list(range(len(site_ids)))
        # (S, 1, 4, 1) homogeneous points, grouped order; site_order maps it back to site_names'.
        points = np.array([site_points[s] for s in grouped]).reshape(-1, 1, 4, 1)
        self.register_buffer("site_point", torch.from_numpy(points), persistent=False)
        self.register_buffer("site_order", torch.tensor(np.argsort(grouped), dtype=torch.long), persistent=False)
        site_node = [position[site_frame[s]] for s in shared_sites]  # index in the concatenated levels
        self.register_buffer("site_node", torch.tensor(site_node, dtype=torch.long), persistent=False)
        # Tail anchors: index into the shared nodes' world transforms, with an identity (the world)
        # appended at index len(shared) for tails that hang from the world.
        tail_anchor = [anchors[s] for s in tail_sites]
        self._anchor_identity = -1 in tail_anchor
        anchor_index = [position[a] if a >= 0 else len(shared) for a in tail_anchor]
        self.register_buffer("tail_anchor", torch.tensor(anchor_index, dtype=torch.long), persistent=False)
        self.register_buffer("identity", torch.from_numpy(_IDENTITY.reshape(1, 3, 4, 1).copy()), persistent=False)
        self._site_ids = site_ids
        # numpy copies of the action map for mujoco_site_positions (valid whatever device the buffers are on).
        self._numpy_action_map = tuple(
            np.array(x, dtype=np.float64) for x in ((ctrl_low + ctrl_high) / 2, (ctrl_high - ctrl_low) / 2, joint_low, joint_high)
        )

    @property
    def model(self) -> mujoco.MjModel:
        """The ``MjModel`` the chain was read from (also used by :meth:`mujoco_site_positions`)."""
        return self._model

    # -- action <-> joint target -------------------------------------------------------------------

    def joint_targets(self, actions: Tensor) -> Tensor:
        """(..., A) normalized actions -> (..., A) servo targets: clamp(act_mean + clip(a, -1, 1) * act_rng, limits)."""
        self._check_actions(actions)
        mean, rng = self.act_mean.to(actions.dtype), self.act_rng.to(actions.dtype)
        targets = mean + torch.clamp(actions, -1.0, 1.0) * rng
        return torch.maximum(torch.minimum(targets, self.joint_high.to(actions.dtype)), self.joint_low.to(actions.dtype))

    def actions_for_joint_positions(self, joint_positions: Tensor) -> Tensor:
        """Inverse map: (..., A) joint positions -> the normalized (..., A) action that targets them (clipped to [-1, 1]).

        This is the "hold still" action (the servo target equals the current joint position).
        """
        self._check_actions(joint_positions)
        mean, rng = self.act_mean.to(joint_positions.dtype), self.act_rng.to(joint_positions.dtype)
        return torch.clamp((joint_positions - mean) / rng, -1.0, 1.0)

    def _check_actions(self, actions: Tensor) -> None:
        if actions.ndim < 1 or actions.shape[-1] != self.action_dim:
            raise ValueError(f"{self.task} actions must have shape (..., {self.action_dim}), got {tuple(actions.shape)}")

    # -- forward kinematics -------------------------------------------------------------------------

    def site_positions(self, joint_actions: Tensor, normalized: bool = True) -> Tensor:
        """World positions of ``site_names``: (..., A) -> (..., S, 3), e.g. (B, N, T, A) -> (B, N, T, S, 3).

        Args:
            joint_actions: normalized actions in [-1, 1] (``normalized=True``, the env's action space)
                or joint targets in rad / m (``normalized=False``; not clamped).
        """
        self._check_actions(joint_actions)
        q = self.joint_targets(joint_actions) if normalized else joint_actions
        dtype, lead = q.dtype, q.shape[:-1]
        flat = q.reshape(-1, self.action_dim)  # (M, A)
        batch = flat.shape[0]
        site_point = self.site_point.to(dtype)
        fixed, on_shared, on_tails = self._site_counts
        parts: list[Tensor] = []  # (s, 3, M) per output group
        if fixed:
            parts.append(site_point[:fixed, 0, :3].expand(fixed, 3, batch))
        if self.joint_coef.shape[0]:
            # Every joint at once: theta (J, M); local 4x4 transforms (J, 4, 4, M) = coef @ [1, cos, sin(, theta)].
            theta = flat.T.index_select(0, self.joint_actuator)  # contiguous: the batch is the fast dim
            if not self._all_actuated:
                theta = theta * self.joint_actuated.to(dtype)
            theta = theta - self.joint_qpos0.to(dtype)
            terms = [torch.ones_like(theta), torch.cos(theta), torch.sin(theta)] + ([theta] if self._has_slide else [])
            local = torch.bmm(self.joint_coef.to(dtype), torch.stack(terms, dim=1)).view(theta.shape[0], 4, 4, batch)
            chunks = local.split(self._level_sizes + self._tail_sizes)
            # Shared nodes: world 3x4 transforms (n, 3, 4, M), level by level: world = parent_world o local.
            worlds: list[Tensor] = []
            for d in range(len(self._level_sizes)):
                if d == 0:  # children of the world
                    worlds.append(chunks[d][:, :3])
                    continue
                parent = worlds[-1].index_select(0, self.node_parent[self._level_start[d] : self._level_start[d + 1]])
                worlds.append((parent.unsqueeze(-2) * chunks[d].unsqueeze(1)).sum(2))
            if self._anchor_identity:
                worlds.append(self.identity.to(dtype).expand(1, 3, 4, batch))
            shared = torch.cat(worlds) if len(worlds) > 1 else (worlds[0] if worlds else None)
            if on_shared:
                point = site_point[fixed : fixed + on_shared]
                parts.append((shared.index_select(0, self.site_node) * point).sum(2))
            if on_tails:
                # Tails, bottom first: v = local @ v (n, 4, M); tails that end drop off the back.
                steps = chunks[len(self._level_sizes) :]
                v = (steps[0] * site_point[fixed + on_shared :]).sum(2)
                ended: list[Tensor] = []
                for step in steps[1:]:
                    if step.shape[0] < v.shape[0]:
                        v, done = v.split([step.shape[0], v.shape[0] - step.shape[0]])
                        ended.append(done)
                    v = (step * v.unsqueeze(1)).sum(2)
                v = torch.cat([v, *reversed(ended)]) if ended else v
                anchor = shared.index_select(0, self.tail_anchor)
                parts.append((anchor * v.unsqueeze(1)).sum(2))
        out = torch.cat(parts) if len(parts) > 1 else parts[0]
        if not self._site_order_identity:
            out = out.index_select(0, self.site_order)
        return out.permute(2, 0, 1).reshape(*lead, len(self._site_ids), 3)

    def positions(self, joint_actions: Tensor, normalized: bool = True) -> Tensor:
        """Position of the first site (the palm by default): (..., T, A) -> (..., T, 3).

        This is the ``actions -> positions`` map for ``action_space="joint"``: feed its output to
        ``physics.trajectory_score`` (eq. 6) and the losses of eqs. 15-17.
        """
        return self.site_positions(joint_actions, normalized=normalized)[..., 0, :]

    # -- the servo model's path ----------------------------------------------------------------------

    def servo_joint_path(self, joint_actions: Tensor, observed_joints: Tensor, normalized: bool = True) -> Tensor:
        """Joints the servo model reaches: (..., T, A) commanded actions (or targets, ``normalized=False``)
        and the observed joints ``qpos[:A]`` now -> (..., T, A) joints after each step (:func:`servo_rollout`
        with :attr:`servo_gains`).

        ``observed_joints`` has the leading dims of the actions' first ones, e.g. (B, A) with (B, N, T, A)
        candidates; missing dims are inserted after them.
        """
        self._check_actions(joint_actions)
        self._check_actions(observed_joints)
        if joint_actions.ndim < 2:
            raise ValueError(f"joint actions need a time dim (..., T, {self.action_dim}), got {tuple(joint_actions.shape)}")
        lead = joint_actions.shape[:-2]
        given = observed_joints.shape[:-1]
        if len(given) > len(lead) or any(g not in (1, n) for g, n in zip(given, lead)):
            raise ValueError(
                f"observed joints {tuple(observed_joints.shape)} do not lead the actions {tuple(joint_actions.shape)}"
            )
        start = observed_joints.reshape(*given, *(1,) * (len(lead) - len(given)), self.action_dim)
        targets = self.joint_targets(joint_actions) if normalized else joint_actions
        return servo_rollout(start, targets, self.servo_gains)

    def servo_site_positions(self, joint_actions: Tensor, observed_joints: Tensor, normalized: bool = True) -> Tensor:
        """FK of :meth:`servo_joint_path`: (..., T, A) -> (..., T, S, 3) for ``site_names``."""
        path = self.servo_joint_path(joint_actions, observed_joints, normalized=normalized)
        return self.site_positions(path, normalized=False)

    def servo_positions(self, joint_actions: Tensor, observed_joints: Tensor, normalized: bool = True) -> Tensor:
        """The first site's (the palm's) servo-model path: (..., T, A) -> (..., T, 3)."""
        return self.servo_site_positions(joint_actions, observed_joints, normalized=normalized)[..., 0, :]

    # -- reference implementation ------------------------------------------------------------------

    def mujoco_site_positions(self, joint_actions: np.ndarray, normalized: bool = True) -> np.ndarray:
        """MuJoCo's own answer on a scratch ``MjData``: (..., A) -> (..., S, 3) float64, via ``mj_kinematics``.

        The reference for tests and a non-torch path for scoring; loops in Python (about 10 us per
        configuration), so prefer :meth:`site_positions` for batches.
        """
        joint_actions = np.asarray(joint_actions, dtype=np.float64)
        if joint_actions.ndim < 1 or joint_actions.shape[-1] != self.action_dim:
            raise ValueError(f"{self.task} actions must have shape (..., {self.action_dim}), got {joint_actions.shape}")
        q = joint_actions
        if normalized:  # joint_targets on the CPU copies (the buffers may be on any device)
            mean, rng, low, high = self._numpy_action_map
            q = np.maximum(np.minimum(mean + np.clip(joint_actions, -1.0, 1.0) * rng, high), low)
        flat = q.reshape(-1, self.action_dim)
        data = mujoco.MjData(self._model)
        actuated_qpos = self._model.jnt_qposadr[self._model.actuator_trnid[:, 0]]
        out = np.empty((flat.shape[0], len(self._site_ids), 3))
        for row, targets in enumerate(flat):
            data.qpos[:] = self._model.qpos0
            data.qpos[actuated_qpos] = targets
            mujoco.mj_kinematics(self._model, data)
            out[row] = data.site_xpos[self._site_ids]
        return out.reshape(*q.shape[:-1], len(self._site_ids), 3)
