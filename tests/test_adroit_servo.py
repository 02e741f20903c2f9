"""The first-order servo model of Adroit's position servos (issue 44): ``servo_rollout`` on crafted
cases (k = 1, k = 0, a constant target's geometric approach, exact values), gradients, the
(B, N, T, J) shapes of ``AdroitForwardKinematics.servo_*``, the stored gains, and one simulator
check (a tiny MPPI door rollout) that the servo path is closer to the palm's path than the commanded
one."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
import torch

from lerobot_geodiff.adroit_kinematics import (
    COLLISION_SITES,
    PALM_SITE,
    SERVO_GAINS,
    SERVO_GAINS_SOURCE,
    AdroitForwardKinematics,
    servo_rollout,
)
from lerobot_geodiff.data.adroit_expert import (
    STATE_SPEC,
    MPPIConfig,
    run_expert_episode,
)
from lerobot_geodiff.envs.adroit_pc import TASKS, AdroitPointCloudEnv


def _random(*shape, seed=0):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * 2 - 1


def test_gain_one_gives_the_targets_and_gain_zero_holds_the_observed_joints():
    # (B, 1, J) observed joints, (B, N, T, J) targets.
    q0, targets = _random(2, 1, 5, seed=1), _random(2, 3, 7, 5, seed=2)
    held = q0[:, :, None].expand(2, 3, 7, 5)
    ones, zeros = torch.ones(5, dtype=torch.float64), torch.zeros(5, dtype=torch.float64)
    assert servo_rollout(q0, targets, ones).shape == (2, 3, 7, 5)
    torch.testing.assert_close(servo_rollout(q0, targets, ones), targets, rtol=0, atol=0)
    torch.testing.assert_close(servo_rollout(q0, targets, zeros), held, rtol=0, atol=0)
    # Mixed per joint: each joint follows its own gain.
    mixed = torch.tensor([1.0, 0.0, 1.0, 0.0, 1.0], dtype=torch.float64)
    out = servo_rollout(q0, targets, mixed)
    torch.testing.assert_close(out[..., ::2], targets[..., ::2], rtol=0, atol=0)
    torch.testing.assert_close(out[..., 1::2], held[..., 1::2], rtol=0, atol=0)


def test_constant_target_converges_geometrically_with_the_exact_values():
    # Gains 1/2 and 1/4, q0 = 0, target 1: q_t = 1 - (1 - k)^(t+1), exact in binary floating point.
    gains = torch.tensor([0.5, 0.25], dtype=torch.float64)
    out = servo_rollout(torch.zeros(2, dtype=torch.float64), torch.ones(6, 2, dtype=torch.float64), gains)
    expected = np.stack([[1 - 0.5 ** (t + 1), 1 - 0.75 ** (t + 1)] for t in range(6)])
    np.testing.assert_array_equal(out.numpy(), expected)
    assert out[:3, 0].tolist() == [0.5, 0.75, 0.875]
    # From q0 = 3 towards c = -1 with k = 0.1: c + 0.9^(t+1) (q0 - c).
    k = torch.tensor([0.1], dtype=torch.float64)
    out = servo_rollout(torch.tensor([3.0], dtype=torch.float64), torch.full((40, 1), -1.0, dtype=torch.float64), k)
    np.testing.assert_allclose(out[:, 0].numpy(), -1 + 0.9 ** np.arange(1, 41) * 4, rtol=1e-13, atol=1e-13)


def test_gradients_flow_to_targets_observed_joints_and_gains():
    q0 = _random(2, 4, seed=3).requires_grad_()
    targets = _random(2, 6, 4, seed=4).requires_grad_()
    gains = (torch.rand(4, generator=torch.Generator().manual_seed(5), dtype=torch.float64) * 0.8 + 0.1).requires_grad_()
    assert torch.autograd.gradcheck(servo_rollout, (q0, targets, gains), eps=1e-6, atol=1e-8)
    out = servo_rollout(q0, targets, gains)
    assert out.shape == (2, 6, 4)
    out[:, -1].sum().backward()
    # d q_T / d q0 = (1 - k)^T; d q_T / d target_s = k (1 - k)^(T - 1 - s).
    decay = (1 - gains).detach()
    torch.testing.assert_close(q0.grad, decay.pow(6).expand(2, 4))
    expected = torch.stack([gains.detach() * decay.pow(5 - s) for s in range(6)])
    torch.testing.assert_close(targets.grad, expected.expand(2, 6, 4))


def test_servo_paths_of_the_fk_module_shapes_and_limits():
    fk = AdroitForwardKinematics("door", sites=COLLISION_SITES)
    assert fk.servo_gains.shape == (28,) and fk.servo_gains.dtype == torch.float64
    B, N, T, A = 2, 3, 16, 28
    actions = (_random(B, N, T, A, seed=6) * 0.8).requires_grad_()
    observed = fk.joint_targets(_random(B, A, seed=7) * 0.5)  # (B, A): one observation per batch row
    joints = fk.servo_joint_path(actions, observed)
    assert joints.shape == (B, N, T, A)
    assert fk.servo_positions(actions, observed).shape == (B, N, T, 3)
    sites = fk.servo_site_positions(actions, observed)
    assert sites.shape == (B, N, T, len(COLLISION_SITES), 3)
    # Same as observed (B, 1, A) and as a per-candidate (B, N, A); the palm is the first site.
    torch.testing.assert_close(fk.servo_joint_path(actions, observed[:, None]), joints)
    torch.testing.assert_close(fk.servo_joint_path(actions, observed[:, None].expand(B, N, A)), joints)
    torch.testing.assert_close(fk.servo_positions(actions, observed), sites[..., 0, :])
    # Every candidate starts from the same observed joints: its first step is q0 + k (target_0 - q0).
    targets = fk.joint_targets(actions)
    torch.testing.assert_close(joints[:, :, 0], observed[:, None] + fk.servo_gains * (targets[:, :, 0] - observed[:, None]))
    # A convex combination of in-limit joints and clamped targets stays inside the joint limits.
    assert (joints >= fk.joint_low - 1e-12).all() and (joints <= fk.joint_high + 1e-12).all()
    sites.sum().backward()
    assert torch.isfinite(actions.grad).all() and actions.grad.abs().sum() > 0
    # Raw targets (normalized=False) give the same path.
    torch.testing.assert_close(fk.servo_joint_path(targets.detach(), observed, normalized=False), joints.detach())

    # Gains 1 / 0: the commanded FK / the observed palm held.
    palm = AdroitForwardKinematics("door", model=fk.model, servo_gains=[1.0] * A)
    torch.testing.assert_close(palm.servo_positions(actions, observed), palm.positions(actions))
    still = AdroitForwardKinematics("door", model=fk.model, servo_gains=[0.0] * A)
    torch.testing.assert_close(still.servo_positions(actions, observed),
                               palm.positions(observed, normalized=False)[:, None, None].expand(B, N, T, 3))


def test_invalid_gains_and_observed_shapes_are_refused():
    fk = AdroitForwardKinematics("pen")
    with pytest.raises(ValueError, match="servo_gains"):
        AdroitForwardKinematics("pen", model=fk.model, servo_gains=[0.5] * 23)
    with pytest.raises(ValueError, match="servo_gains"):
        AdroitForwardKinematics("pen", model=fk.model, servo_gains=[1.5] * 24)
    actions = torch.zeros(2, 3, 4, 24, dtype=torch.float64)
    with pytest.raises(ValueError, match="do not lead"):
        fk.servo_joint_path(actions, torch.zeros(3, 24, dtype=torch.float64))  # (N, A) is not (B, A)
    with pytest.raises(ValueError, match="time dim"):
        fk.servo_joint_path(torch.zeros(24, dtype=torch.float64), torch.zeros(24, dtype=torch.float64))
    with pytest.raises(ValueError, match="servo_rollout"):
        servo_rollout(torch.zeros(3), torch.zeros(4, 3), torch.zeros(2))


def test_stored_gains_cover_every_task():
    for task, spec in TASKS.items():
        gains = np.asarray(SERVO_GAINS[task])
        assert gains.shape == (spec.action_dim,) and ((gains > 0) & (gains <= 1)).all(), task
        assert SERVO_GAINS_SOURCE[task]


def test_servo_path_is_closer_to_the_palm_path_of_an_mppi_rollout_than_the_commanded_path():
    """A tiny-budget MPPI door rollout (the expert's filtered actions, 40 steps, no rendering): over
    every 16-step window, FK(servo rollout from the observed joints) is closer to the palm's real
    path than FK(commanded targets), and than the palm held still. Measured: 27.5 / 12.2 / 14.3 cm."""
    env = AdroitPointCloudEnv("door", num_points=64, depth_height=32, depth_width=32)
    try:
        episode = run_expert_episode(env, 0, MPPIConfig(num_samples=8, horizon=8), max_steps=40)
        model = env.model
    finally:
        env.close()
    data, palm_site = mujoco.MjData(model), model.site(PALM_SITE).id
    joints, palm = [], []
    for state in episode.states:  # the state before each action
        mujoco.mj_setState(model, data, state, STATE_SPEC)
        mujoco.mj_kinematics(model, data)
        joints.append(data.qpos[:28].copy())
        palm.append(data.site_xpos[palm_site].copy())
    joints, palm = np.array(joints), np.array(palm)
    fk = AdroitForwardKinematics("door", model=model)
    horizon = 16
    starts = np.arange(len(joints) - horizon)
    window = starts[:, None] + np.arange(horizon)
    chunks, truth = torch.from_numpy(episode.actions.astype(np.float64)[window]), palm[window + 1]
    commanded = np.linalg.norm(fk.positions(chunks).numpy() - truth, axis=-1).mean()
    servo = np.linalg.norm(fk.servo_positions(chunks, torch.from_numpy(joints[starts])).numpy() - truth, axis=-1).mean()
    held = np.linalg.norm(palm[starts][:, None] - truth, axis=-1).mean()
    assert commanded > 0.1  # the command runs far ahead of the palm
    assert servo < 0.6 * commanded and servo < held, (servo, commanded, held)
