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

Sites: ``S_grasp`` (the palm point that the Adroit rewards and ``agent_pos[:3]`` use; the default,
eqs. 6-17's "end-effector") and the five fingertips ``S_fftip`` ... ``S_thtip``.

Usage::

    fk = AdroitForwardKinematics("door")               # an nn.Module: .to(device) moves its constants
    palm = fk.positions(actions)                       # (..., T, A) in [-1, 1] -> (..., T, 3)
    tips = fk.site_positions(actions)                  # (..., T, S, 3) for fk.site_names
    palm = fk.positions(q, normalized=False)           # joint targets in rad / m instead
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np
import torch
from torch import Tensor, nn

from lerobot_geodiff.envs.adroit_pc import FINGERTIP_SITES, PALM_SITE, TASKS, make_adroit_simulator, normalize_task_name

__all__ = ["AdroitForwardKinematics", "COLLISION_SITES", "FINGERTIP_SITES", "PALM_SITE"]

# The hand's collision body for eqs. 10 / 17 and the evaluator's model-based rate: palm and fingertips.
COLLISION_SITES = (PALM_SITE, *FINGERTIP_SITES)


def _quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    matrix = np.empty(9)
    mujoco.mju_quat2Mat(matrix, np.asarray(quat, dtype=np.float64))
    return matrix.reshape(3, 3)


def _rotate(rot: Tensor, vec: Tensor) -> Tensor:
    """(..., 3, 3) @ (..., 3) -> (..., 3), elementwise (batched 3x3 matmuls are slow on CPU)."""
    return (rot * vec.unsqueeze(-2)).sum(-1)


def _compose(left: Tensor, right: Tensor) -> Tensor:
    """(..., 3, 3) @ (..., 3, 3), elementwise."""
    return (left.unsqueeze(-1) * right.unsqueeze(-3)).sum(-2)


def _axis_angle_matrix(axis: Tensor, angle: Tensor) -> Tensor:
    """Rodrigues: unit ``axis`` (3,), ``angle`` (...) -> (..., 3, 3) rotation matrices."""
    x, y, z = axis[0], axis[1], axis[2]
    cos, sin = torch.cos(angle), torch.sin(angle)
    one_minus = 1 - cos
    rows = [
        [cos + x * x * one_minus, x * y * one_minus - z * sin, x * z * one_minus + y * sin],
        [y * x * one_minus + z * sin, cos + y * y * one_minus, y * z * one_minus - x * sin],
        [z * x * one_minus - y * sin, z * y * one_minus + x * sin, cos + z * z * one_minus],
    ]
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)


class AdroitForwardKinematics(nn.Module):
    """Differentiable FK of an Adroit task's hand, from (normalized) joint-target actions.

    Args:
        task: ``door`` / ``hammer`` / ``pen`` (any name :func:`normalize_task_name` accepts).
        sites: MuJoCo site names to return; the first is what :meth:`positions` returns.
            Default ``("S_grasp",)``, the palm; add :data:`FINGERTIP_SITES` for the fingertips.
        model: an ``MjModel`` of the task (default: a fresh gymnasium-robotics one).

    Constants are float64 non-persistent buffers (``.to(device)`` moves them; nothing is saved in
    a policy checkpoint); computation runs in the input's dtype.
    """

    def __init__(self, task: str, sites: Sequence[str] = (PALM_SITE,), model: mujoco.MjModel | None = None):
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
        self._bodies = sorted(chain)
        slot = {body: k for k, body in enumerate(self._bodies)}
        self._parent_slot = [slot.get(int(model.body_parentid[b]), -1) for b in self._bodies]  # -1 = world
        # Per body: fixed offset in the parent frame, then its joints in MuJoCo's order.
        self.register_buffer("body_pos", torch.from_numpy(model.body_pos[self._bodies].copy()), persistent=False)
        self.register_buffer(
            "body_rot", torch.from_numpy(np.stack([_quat_to_matrix(model.body_quat[b]) for b in self._bodies])), persistent=False
        )
        joint_axes, joint_anchors, self._joints = [], [], []
        for k, body in enumerate(self._bodies):
            if model.body_mocapid[body] >= 0:
                raise ValueError(f"body {model.body(body).name!r} is a mocap body; its pose is not kinematic")
            body_joints = []
            for joint in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
                joint_type = int(model.jnt_type[joint])
                if joint_type not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                    raise ValueError(f"joint {model.joint(joint).name!r}: only hinge/slide joints are supported")
                # (kind, slot in the axis/anchor buffers, actuator index or -1, reference qpos0)
                body_joints.append(
                    (
                        "hinge" if joint_type == int(mujoco.mjtJoint.mjJNT_HINGE) else "slide",
                        len(joint_axes),
                        joint_to_actuator.get(joint, -1),
                        float(model.qpos0[model.jnt_qposadr[joint]]),
                    )
                )
                joint_axes.append(model.jnt_axis[joint].copy())
                joint_anchors.append(model.jnt_pos[joint].copy())
            self._joints.append(body_joints)
        self.register_buffer("joint_axis", torch.from_numpy(np.array(joint_axes).reshape(-1, 3)), persistent=False)
        self.register_buffer("joint_anchor", torch.from_numpy(np.array(joint_anchors).reshape(-1, 3)), persistent=False)
        self._site_slots = [slot[int(model.site_bodyid[s])] for s in site_ids]
        self.register_buffer("site_pos", torch.from_numpy(model.site_pos[site_ids].copy()), persistent=False)
        self._site_ids = site_ids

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
        dtype = q.dtype
        lead = q.shape[:-1]
        body_pos, body_rot = self.body_pos.to(dtype), self.body_rot.to(dtype)
        axes, anchors = self.joint_axis.to(dtype), self.joint_anchor.to(dtype)
        positions: list[Tensor] = []
        rotations: list[Tensor] = []
        for k, body_joints in enumerate(self._joints):
            parent = self._parent_slot[k]
            if parent < 0:  # child of the world body (at the origin, identity rotation)
                pos = body_pos[k].expand(*lead, 3)
                rot = body_rot[k].expand(*lead, 3, 3)
            else:
                parent_pos, parent_rot = positions[parent], rotations[parent]
                pos = parent_pos + _rotate(parent_rot, body_pos[k])
                rot = _compose(parent_rot, body_rot[k])
            # mj_kinematics: joints of one body compose in order; a hinge rotates about its anchor.
            for kind, j, actuator, qpos0 in body_joints:
                angle = (q[..., actuator] if actuator >= 0 else torch.zeros(lead, dtype=dtype, device=q.device)) - qpos0
                if kind == "slide":
                    pos = pos + _rotate(rot, axes[j]) * angle.unsqueeze(-1)
                else:
                    anchor_world = pos + _rotate(rot, anchors[j])
                    rot = _compose(rot, _axis_angle_matrix(axes[j], angle))
                    pos = anchor_world - _rotate(rot, anchors[j])
            positions.append(pos)
            rotations.append(rot)
        site_pos = self.site_pos.to(dtype)
        out = [
            positions[slot] + _rotate(rotations[slot], site_pos[s])
            for s, slot in enumerate(self._site_slots)
        ]
        return torch.stack(out, dim=-2)

    def positions(self, joint_actions: Tensor, normalized: bool = True) -> Tensor:
        """Position of the first site (the palm by default): (..., T, A) -> (..., T, 3).

        This is the ``actions -> positions`` map for ``action_space="joint"``: feed its output to
        ``physics.trajectory_score`` (eq. 6) and the losses of eqs. 15-17.
        """
        return self.site_positions(joint_actions, normalized=normalized)[..., 0, :]

    # -- reference implementation ------------------------------------------------------------------

    def mujoco_site_positions(self, joint_actions: np.ndarray, normalized: bool = True) -> np.ndarray:
        """MuJoCo's own answer on a scratch ``MjData``: (..., A) -> (..., S, 3) float64, via ``mj_kinematics``.

        The reference for tests and a non-torch path for scoring; loops in Python (about 10 us per
        configuration), so prefer :meth:`site_positions` for batches.
        """
        joint_actions = np.asarray(joint_actions, dtype=np.float64)
        q = self.joint_targets(torch.from_numpy(joint_actions)).numpy() if normalized else joint_actions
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
