"""Adroit forward kinematics (joint-target actions -> palm / fingertip positions) against MuJoCo."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import pytest
import torch

from lerobot_geodiff import physics
from lerobot_geodiff.adroit_kinematics import FINGERTIP_SITES, PALM_SITE, AdroitForwardKinematics
from lerobot_geodiff.envs.adroit_pc import make_adroit_simulator

SITES = (PALM_SITE, *FINGERTIP_SITES)


@pytest.mark.parametrize("task", ["door", "hammer", "pen"])
def test_fk_of_known_joint_vector_equals_mujoco_sites(task):
    simulator = make_adroit_simulator(task)
    simulator.reset(seed=3)
    model, data = simulator.model, simulator.data
    fk = AdroitForwardKinematics(task, sites=SITES, model=model)
    # A known, deliberately non-trivial joint vector: 30% / 70% of each joint's range, alternating.
    low, high = model.jnt_range[: model.nu, 0], model.jnt_range[: model.nu, 1]
    fraction = np.where(np.arange(model.nu) % 2 == 0, 0.3, 0.7)
    joints = low + fraction * (high - low)
    data.qpos[: model.nu] = joints
    mujoco.mj_forward(model, data)
    expected = np.stack([data.site_xpos[model.site(name).id] for name in SITES])

    got = fk.site_positions(torch.from_numpy(joints), normalized=False).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-9)
    np.testing.assert_allclose(fk.mujoco_site_positions(joints, normalized=False), expected, atol=1e-12)
    # positions() is the first site; float32 inputs stay float32 and close.
    palm32 = fk.positions(torch.from_numpy(joints).float(), normalized=False)
    assert palm32.dtype == torch.float32
    np.testing.assert_allclose(palm32.numpy(), expected[0], atol=1e-5)


def test_normalized_actions_map_through_the_env_ctrlrange_like_gymnasium_robotics():
    simulator = make_adroit_simulator("door")
    fk = AdroitForwardKinematics("door", model=simulator.model)
    actions = torch.linspace(-1.5, 1.5, 28, dtype=torch.float64)
    targets = fk.joint_targets(actions).numpy()
    # gymnasium-robotics: clip to [-1, 1], then act_mean + a * act_rng; we also clamp to joint limits.
    expected = simulator.act_mean + np.clip(actions.numpy(), -1, 1) * simulator.act_rng
    expected = np.clip(expected, simulator.model.jnt_range[:28, 0], simulator.model.jnt_range[:28, 1])
    np.testing.assert_allclose(targets, expected, atol=1e-12)
    # A zero action is the mid-range, not "hold": the hold action is the inverse map of qpos.
    q = torch.from_numpy(simulator.data.qpos[:28].copy())
    np.testing.assert_allclose(fk.joint_targets(fk.actions_for_joint_positions(q)).numpy(), q.numpy(), atol=1e-12)


def test_batched_trajectories_feed_physics_and_are_differentiable():
    fk = AdroitForwardKinematics("hammer")
    generator = torch.Generator().manual_seed(0)
    actions = (torch.rand(2, 3, 16, 26, generator=generator, dtype=torch.float64) * 1.6 - 0.8).requires_grad_()
    positions = fk.positions(actions)  # (B, N, T, 3)
    assert positions.shape == (2, 3, 16, 3)
    sdf = lambda q: torch.full(q.shape[:-1], 1.0, dtype=q.dtype)  # noqa: E731  (no obstacle)
    scores = physics.trajectory_score(
        positions, positions[:, :, -1].detach(), sdf, alpha=0.5, beta=0.5, sigma_s=0.01, d_max=1.0, margin=0.01
    )
    assert scores.score.shape == (2, 3) and torch.isfinite(scores.score).all()
    loss = physics.continuity_loss(positions) + physics.goal_loss(positions, torch.zeros(2, 3, 3, dtype=torch.float64))
    loss.backward()
    assert torch.isfinite(actions.grad).all() and actions.grad.abs().sum() > 0

    # The analytic gradient of FK matches finite differences (inside the joint limits).
    small = (torch.rand(2, 26, generator=generator, dtype=torch.float64) * 1.2 - 0.6).requires_grad_()
    assert torch.autograd.gradcheck(lambda a: fk.positions(a), (small,), eps=1e-6, atol=1e-6)


def test_servo_tracks_the_commanded_fk_in_free_space():
    """Holding one action, the achieved palm settles near the FK of its joint targets (the
    documented "commanded path" choice): pen's hand only moves its wrist, so no contact interferes."""
    simulator = make_adroit_simulator("pen")
    simulator.reset(seed=0)
    fk = AdroitForwardKinematics("pen", model=simulator.model)
    action = np.zeros(24)
    action[:2] = [0.6, -0.5]  # wrist flexion / deviation
    for _ in range(60):
        simulator.step(action.astype(np.float32))
    palm = simulator.data.site_xpos[simulator.model.site(PALM_SITE).id]
    commanded = fk.positions(torch.from_numpy(action)).numpy()
    start = fk.mujoco_site_positions(np.zeros(24), normalized=False)[0]
    assert np.linalg.norm(commanded - start) > 0.02  # the command really moves the palm
    assert np.linalg.norm(palm - commanded) < 0.01
