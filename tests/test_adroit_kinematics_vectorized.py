"""Vectorized Adroit FK against the per-body loop it replaced, and device handling.

``LoopForwardKinematics`` is the previous implementation of ``AdroitForwardKinematics.site_positions``
(one Python iteration per body and joint), kept here as a second reference next to MuJoCo;
``benchmarks/bench_adroit.py --fk`` times both.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
import torch
from torch import Tensor

from lerobot_geodiff.adroit_kinematics import COLLISION_SITES, PALM_SITE, AdroitForwardKinematics


def _rotate(rot: Tensor, vec: Tensor) -> Tensor:
    return (rot * vec.unsqueeze(-2)).sum(-1)


def _compose(left: Tensor, right: Tensor) -> Tensor:
    return (left.unsqueeze(-1) * right.unsqueeze(-3)).sum(-2)


def _axis_angle_matrix(axis: Tensor, angle: Tensor) -> Tensor:
    x, y, z = axis[0], axis[1], axis[2]
    cos, sin = torch.cos(angle), torch.sin(angle)
    one_minus = 1 - cos
    rows = [
        [cos + x * x * one_minus, x * y * one_minus - z * sin, x * z * one_minus + y * sin],
        [y * x * one_minus + z * sin, cos + y * y * one_minus, y * z * one_minus - x * sin],
        [z * x * one_minus - y * sin, z * y * one_minus + x * sin, cos + z * z * one_minus],
    ]
    return torch.stack([torch.stack(row, dim=-1) for row in rows], dim=-2)


class LoopForwardKinematics:
    """The per-body loop FK of ``fk``'s model and sites: (..., A) -> (..., S, 3); actions map through ``fk.joint_targets``."""

    def __init__(self, fk: AdroitForwardKinematics):
        model = fk.model
        self.fk = fk
        joint_to_actuator = {int(j): i for i, j in enumerate(model.actuator_trnid[:, 0])}
        site_ids = [model.site(name).id for name in fk.site_names]
        chain: set[int] = set()
        for site_id in site_ids:
            body = int(model.site_bodyid[site_id])
            while body != 0:
                chain.add(body)
                body = int(model.body_parentid[body])
        self.bodies = sorted(chain)
        slot = {body: k for k, body in enumerate(self.bodies)}
        self.parent_slot = [slot.get(int(model.body_parentid[b]), -1) for b in self.bodies]
        self.body_pos = torch.from_numpy(model.body_pos[self.bodies].copy())
        rotations = []
        for body in self.bodies:
            matrix = np.empty(9)
            mujoco.mju_quat2Mat(matrix, model.body_quat[body])
            rotations.append(matrix.reshape(3, 3))
        self.body_rot = torch.from_numpy(np.stack(rotations))
        axes, anchors, self.joints = [], [], []
        for body in self.bodies:
            body_joints = []
            for joint in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
                hinge = int(model.jnt_type[joint]) == int(mujoco.mjtJoint.mjJNT_HINGE)
                qpos0 = float(model.qpos0[model.jnt_qposadr[joint]])
                body_joints.append(("hinge" if hinge else "slide", len(axes), joint_to_actuator.get(joint, -1), qpos0))
                axes.append(model.jnt_axis[joint].copy())
                anchors.append(model.jnt_pos[joint].copy())
            self.joints.append(body_joints)
        self.joint_axis = torch.from_numpy(np.array(axes).reshape(-1, 3))
        self.joint_anchor = torch.from_numpy(np.array(anchors).reshape(-1, 3))
        self.site_slots = [slot[int(model.site_bodyid[s])] for s in site_ids]
        self.site_pos = torch.from_numpy(model.site_pos[site_ids].copy())

    def site_positions(self, joint_actions: Tensor, normalized: bool = True) -> Tensor:
        q = self.fk.joint_targets(joint_actions) if normalized else joint_actions
        dtype, lead = q.dtype, q.shape[:-1]
        body_pos, body_rot = self.body_pos.to(dtype), self.body_rot.to(dtype)
        axes, anchors = self.joint_axis.to(dtype), self.joint_anchor.to(dtype)
        positions: list[Tensor] = []
        rotations: list[Tensor] = []
        for k, body_joints in enumerate(self.joints):
            parent = self.parent_slot[k]
            if parent < 0:
                pos = body_pos[k].expand(*lead, 3)
                rot = body_rot[k].expand(*lead, 3, 3)
            else:
                pos = positions[parent] + _rotate(rotations[parent], body_pos[k])
                rot = _compose(rotations[parent], body_rot[k])
            for kind, j, actuator, qpos0 in body_joints:
                angle = (q[..., actuator] if actuator >= 0 else torch.zeros(lead, dtype=dtype)) - qpos0
                if kind == "slide":
                    pos = pos + _rotate(rot, axes[j]) * angle.unsqueeze(-1)
                else:
                    anchor_world = pos + _rotate(rot, anchors[j])
                    rot = _compose(rot, _axis_angle_matrix(axes[j], angle))
                    pos = anchor_world - _rotate(rot, anchors[j])
            positions.append(pos)
            rotations.append(rot)
        site_pos = self.site_pos.to(dtype)
        out = [positions[slot] + _rotate(rotations[slot], site_pos[s]) for s, slot in enumerate(self.site_slots)]
        return torch.stack(out, dim=-2)


# Site lists for every evaluation path: the palm alone (one tail from the world, no shared node),
# the six collision sites (shared arm-wrist-palm, a site on it, five tails anchored at the palm),
# reversed (the output permutation), thumb + palm (tails of one), thumb + index tips (no site on a
# shared node, tails of 5 and 4).
SITE_LISTS = [(PALM_SITE,), COLLISION_SITES, tuple(reversed(COLLISION_SITES)), ("S_thtip", PALM_SITE), ("S_thtip", "S_fftip")]


@pytest.fixture(scope="module")
def kinematics():
    cache: dict = {}

    def get(task: str, sites: tuple[str, ...]) -> AdroitForwardKinematics:
        if task not in cache:
            cache[task] = AdroitForwardKinematics(task).model
        return AdroitForwardKinematics(task, sites=sites, model=cache[task])

    return get


@pytest.mark.parametrize("task", ["door", "hammer", "pen"])
@pytest.mark.parametrize("sites", SITE_LISTS, ids=["palm", "collision", "reversed", "thumb_palm", "thumb_index"])
def test_vectorized_fk_equals_the_body_loop_with_gradients(kinematics, task, sites):
    fk = kinematics(task, sites)
    loop = LoopForwardKinematics(fk)
    generator = torch.Generator().manual_seed(len(sites) + fk.action_dim)
    # (B, N, T, A) float64, partly outside [-1, 1] (clip) and past the joint limits (clamp).
    actions = (torch.rand(2, 3, 5, fk.action_dim, generator=generator, dtype=torch.float64) * 2.4 - 1.2).requires_grad_()
    weights = torch.randn(2, 3, 5, len(sites), 3, generator=generator, dtype=torch.float64)
    new, old = fk.site_positions(actions), loop.site_positions(actions)
    assert new.shape == old.shape == (2, 3, 5, len(sites), 3)
    torch.testing.assert_close(new, old, atol=1e-10, rtol=0)
    (grad_new,) = torch.autograd.grad((new * weights).sum(), actions)
    (grad_old,) = torch.autograd.grad((old * weights).sum(), actions)
    torch.testing.assert_close(grad_new, grad_old, atol=1e-10, rtol=0)
    assert grad_new.abs().sum() > 0

    # Joint targets in rad / m (normalized=False), (B, T, A) and a single (A,) vector.
    q = fk.joint_targets(actions.detach()[0])
    for joints in (q, q[0, 0]):
        expected = loop.site_positions(joints, normalized=False)
        torch.testing.assert_close(fk.site_positions(joints, normalized=False), expected, atol=1e-10, rtol=0)
    # float32 stays float32 and close to the float64 answer.
    new32 = fk.site_positions(actions.detach().float())
    assert new32.dtype == torch.float32
    torch.testing.assert_close(new32.double(), old.detach(), atol=2e-5, rtol=0)


def test_vectorized_fk_matches_mujoco_for_every_site_order(kinematics):
    fk = kinematics("door", tuple(reversed(COLLISION_SITES)))
    actions = np.random.default_rng(0).uniform(-1, 1, size=(4, 28))
    np.testing.assert_allclose(fk.site_positions(torch.from_numpy(actions)).numpy(), fk.mujoco_site_positions(actions), atol=1e-9)


def test_no_state_in_the_state_dict_and_constants_follow_the_module(kinematics):
    fk = kinematics("door", COLLISION_SITES)
    assert list(fk.state_dict()) == []  # every constant is a non-persistent buffer
    fk.to("meta")
    assert {buffer.device.type for buffer in fk.buffers()} == {"meta"}
    # Every tensor the FK touches is a buffer: a meta input gives a meta output of the right shape.
    out = fk.site_positions(torch.zeros(2, 7, 28, device="meta"))
    assert out.device.type == "meta" and out.shape == (2, 7, len(COLLISION_SITES), 3)


def test_mujoco_site_positions_with_buffers_on_another_device(kinematics):
    """The MuJoCo reference takes numpy on the CPU whatever device the module's buffers are on
    (before, ``joint_targets(torch.from_numpy(a))`` mixed a CPU tensor with the buffers' device)."""
    fk = kinematics("hammer", COLLISION_SITES)
    actions = np.random.default_rng(1).uniform(-1.2, 1.2, size=(3, 26))
    expected = fk.mujoco_site_positions(actions)
    np.testing.assert_allclose(expected, fk.site_positions(torch.from_numpy(actions)).numpy(), atol=1e-9)
    targets = fk.joint_targets(torch.from_numpy(actions)).numpy()
    fk.to("meta")  # stands in for a GPU: any non-CPU device
    np.testing.assert_array_equal(fk.mujoco_site_positions(actions), expected)
    np.testing.assert_array_equal(fk.mujoco_site_positions(targets, normalized=False), expected)
